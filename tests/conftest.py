"""Shared input factories: small seeded datasets whose answers can be checked by hand."""

from __future__ import annotations

import os

import numpy as np
import pytest

from lgi_gpu.core.model import BundleLayout, Dataset


def grid_mesh(n: int = 13, size: float = 4.0):
    """A gently curved n x n grid of quads in the xy plane, UVs = normalised xy.

    Returns
    -------
    neutral (n*n, 3), faces (F, 4), uv (n*n, 2), face_uv (F, 4)
    """
    xs = np.linspace(0.0, size, n)
    x, y = np.meshgrid(xs, xs, indexing="ij")
    z = 0.2 * np.sin(x / size * np.pi) * np.sin(y / size * np.pi)
    neutral = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    ids = np.arange(n * n).reshape(n, n)
    faces = np.stack([ids[:-1, :-1].ravel(), ids[1:, :-1].ravel(), ids[1:, 1:].ravel(), ids[:-1, 1:].ravel()], axis=1)
    uv = neutral[:, :2] / size
    return neutral, faces, uv, faces.copy()


def smooth_shapes(neutral: np.ndarray, n_shapes: int, seed: int, amplitude: float = 0.3) -> np.ndarray:
    """Random smooth displacement fields: a few Gaussian bumps each, with random 3-D directions.

    Returns
    -------
    (n_shapes, V, 3) float64
    """
    rng = np.random.default_rng(seed)
    span = np.ptp(neutral[:, :2], axis=0).max()
    shapes = np.zeros((n_shapes, neutral.shape[0], 3))
    for s in range(n_shapes):
        for _ in range(3):
            centre = neutral[rng.integers(neutral.shape[0])]
            radius = span * rng.uniform(0.15, 0.4)
            falloff = np.exp(-np.sum((neutral - centre) ** 2, axis=1) / (2 * radius**2))
            shapes[s] += falloff[:, None] * rng.normal(scale=amplitude, size=3)
    return shapes


def grid_dataset(n: int = 13, n_shapes: int = 24, seed: int = 0) -> Dataset:
    neutral, faces, uv, face_uv = grid_mesh(n)
    shapes = smooth_shapes(neutral, n_shapes, seed)
    return Dataset(neutral=neutral, faces=faces, uv=uv, face_uv=face_uv, shapes=shapes,
                   names=tuple(f"shape_{i:02d}" for i in range(n_shapes)))


def grid_layout(n: int = 13, step: int = 4) -> BundleLayout:
    """Bundles on a regular sub-grid of vertices (never sharing a triangle)."""
    rows = np.arange(step // 2, n, step)
    vertices = [int(i * n + j) for i in rows for j in rows]
    return BundleLayout.from_vertices([f"b{k:02d}" for k in range(len(vertices))], vertices)


@pytest.fixture(scope="session")
def small_dataset() -> Dataset:
    return grid_dataset()


@pytest.fixture(scope="session")
def small_layout() -> BundleLayout:
    return grid_layout()


@pytest.fixture(scope="session")
def small_index(small_dataset, small_layout):
    from lgi_gpu.core.pipeline import build_index

    return build_index(small_dataset, small_layout, log=None)


@pytest.fixture(scope="session")
def factories():
    """The factory functions above, for tests that need variants (tests cannot import conftest)."""
    from types import SimpleNamespace

    return SimpleNamespace(grid_mesh=grid_mesh, smooth_shapes=smooth_shapes, grid_dataset=grid_dataset,
                           grid_layout=grid_layout)


# The sweep (Gauss-Jordan on the diagonal) and LAPACK's LU inverse differ by rounding times the
# blocks' condition number (up to ~1e3 for the local blocks of the test faces and the ICT face):
# 1e-10 of the largest entry bounds it with a hundredfold margin; a wrong row, sign or prior is off
# by order one. The global block, over every marker, is worse conditioned (~7e6 on the ICT face at
# the noise floor): both inverses are within about cond x eps of the true one, so they may differ by
# that, and 10 cond eps (at least 1e-10) is allowed there.
INVERSE_RTOL = 1e-10


def _inverse_tolerance(matrix: np.ndarray) -> float:
    """The relative tolerance (of the largest entry) of a swept inverse of SPD ``matrix`` against LAPACK's."""
    return max(INVERSE_RTOL, 10 * np.linalg.cond(matrix) * np.finfo(np.float64).eps)


@pytest.fixture(scope="session")
def inverse_tolerance():
    """:func:`_inverse_tolerance`, for tests (which cannot import conftest)."""
    return _inverse_tolerance


@pytest.fixture
def check_tiled_blend(monkeypatch):
    """Check the tiled blend (``lgi_gpu.kernels.local_fit.blend_fit`` from FRAME_TILE frames on:
    threads of a few vertices or stitching entries by a few frames) on a Warp device against the
    oracle's ``blend_fit``, on seeded coefficients of ``index``'s fit: frames not a whole number of
    tiles and listed out of order, vertices and bundles' entries not whole groups, all markers present
    and some missing (another stitching). ``patch_tiles``: the patches that many tiles at a time.
    Tolerance 1e-10 of the largest coordinate: the same float64 sums in another order."""
    def check(index, warp_device, blend_shape=(4, 4), patch_tiles=None):
        import warp as wp

        from lgi_gpu.core import pipeline
        from lgi_gpu.core.backends import get_backend
        from lgi_gpu.kernels import local_fit as kernels

        monkeypatch.setattr(kernels, "BLEND_SHAPE", blend_shape)
        oracle, warp = get_backend("numpy"), get_backend(f"warp-{warp_device}")
        rng = np.random.default_rng(12)
        model = pipeline.fit_model(index, 2)
        n_frames = 23
        beta = rng.normal(size=(n_frames, 3 * index.n_bundles))
        alpha = rng.normal(size=(n_frames,) + model.rows.shape) * (model.rows >= 0)
        beta_w, alpha_w = warp._up(beta, wp.float64), warp._up(alpha, wp.float64)
        for mask in (np.ones(index.n_bundles, dtype=bool), rng.random(index.n_bundles) > 0.3):
            csr = pipeline.present_weights(index, mask)
            if patch_tiles:
                monkeypatch.setattr(kernels, "PATCH_BYTES", patch_tiles * 24 * blend_shape[1] * csr[1].size)
            entries = np.bincount(csr[1], minlength=index.n_bundles)
            assert (entries[entries > 0] % blend_shape[0]).any()   # some bundle's last group is partial
            for frames in (np.arange(n_frames), np.array([20, 3, 4, 5, 9, 10, 11, 12, 0, 1, 2, 17, 16])):
                assert frames.size >= kernels.FRAME_TILE and frames.size % blend_shape[1]
                want = oracle.blend_fit(model, beta, alpha, frames, 0.3, 0.1, index.neutral, *csr)
                got = warp.to_host(warp.blend_fit(model, beta_w, alpha_w, frames, 0.3, 0.1, index.neutral, *csr))
                assert got.shape == want.shape == (frames.size, index.n_vertices, 3)
                np.testing.assert_allclose(got, want, rtol=0, atol=1e-10 * np.abs(want).max())
    return check


@pytest.fixture(scope="session")
def check_local_inverses():
    """Check the inverse kernel (``lgi_gpu.kernels.local_fit.block_inverses``) on a Warp device
    against the oracle's (``fallback.local_fit.fit_operators``, every marker present): the local
    blocks, and the global inverse as one block over every row."""
    def check(model, variance, warp_device, covariance=None, local_prior=0.1, global_prior=0.3):
        import warp as wp

        from lgi_gpu.fallback import local_fit
        from lgi_gpu.kernels import local_fit as kernels
        from lgi_gpu.kernels.stages import WarpStages

        stages = WarpStages(warp_device)
        arrays = stages._fit_arrays(model)
        noise_matrix = local_fit.noise_matrix(variance, covariance)
        noise = wp.array(noise_matrix, dtype=wp.float64, device=wp.get_device(warp_device))
        got = kernels.block_inverses(arrays["gram"], noise, arrays["rows"], (model.rows >= 0).sum(axis=1),
                                     local_prior).numpy()
        want_global, want = local_fit.fit_operators(model, np.ones(model.n_bundles, dtype=bool), variance,
                                                    global_prior, local_prior, covariance)
        assert got.shape == want.shape
        np.testing.assert_allclose(got, want, rtol=0, atol=INVERSE_RTOL * np.abs(want).max())
        padded = model.rows < 0
        assert not got[np.broadcast_to(padded[:, :, None], got.shape)].any()
        assert not got[np.broadcast_to(padded[:, None, :], got.shape)].any()
        n_rows = noise_matrix.shape[0]
        got_global = kernels.block_inverses(arrays["gram"], noise, stages._all_rows(n_rows), [n_rows], global_prior).numpy()
        assert got_global.shape == (1, n_rows, n_rows)
        tolerance = _inverse_tolerance(global_prior ** 2 * model.gram + noise_matrix)
        np.testing.assert_allclose(got_global[0], want_global, rtol=0, atol=tolerance * np.abs(want_global).max())
    return check


@pytest.fixture(scope="session")
def check_filter_stage():
    """Check the temporal filter stage on a Warp device (``WarpStages.filter_markers``: the take on
    the device from the chains to the medians) against the oracle's (``NumpyStages.filter_markers``):
    the same densities chosen, every field within the chains' tolerance (1e-9 relative, float64
    recursions summed in another order), NaN in the same places."""
    def check(markers, noise, warp_device, modes=None, motion_scale=1.0, mode_weight=1.0, fps=30.0):
        from lgi_gpu.core.backends import get_backend

        want = get_backend("numpy").filter_markers(markers, noise, fps, motion_scale, modes, mode_weight)
        got = get_backend(f"warp-{warp_device}").filter_markers(markers, noise, fps, motion_scale, modes, mode_weight)
        np.testing.assert_array_equal(got.motion, want.motion)
        for field in ("markers", "variance", "noise_variance", "estimated", "frame_variance", "typical_variance",
                      "covariance"):
            a, b = getattr(got, field), getattr(want, field)
            if b is None:
                assert a is None, field
                continue
            assert a.shape == b.shape, field
            np.testing.assert_array_equal(np.isnan(a), np.isnan(b), err_msg=field)
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12 * np.nanmax(np.abs(b)), err_msg=field)
    return check


@pytest.fixture
def run_lgi(capsys):
    """``lgi`` run in process, its output taken from ``capsys``.

    Returns
    -------
    run : callable
        ``run(argv) -> (exit status, stdout, stderr)``. Arguments go through ``str`` (paths may be
        passed as they are); argparse's refusals (SystemExit) come back as their exit status, as a
        shell would see them.
    """
    from lgi_gpu.cli.main import main

    def run(argv):
        try:
            code = main([str(a) for a in argv])
        except SystemExit as exc:
            code = exc.code
        captured = capsys.readouterr()
        return code, captured.out, captured.err

    return run


@pytest.fixture(params=[pytest.param("cpu", id="warp-cpu"), pytest.param("cuda", id="warp-cuda")])
def warp_device(request):
    """Every Warp device a parity test runs on: warp-cpu always, warp-cuda where there is a GPU.

    Warp is imported here, not at the top, so tests that never ask for a device do not load it.
    """
    import warp as wp

    if request.param == "cuda" and not wp.is_cuda_available():
        pytest.skip("warp.is_cuda_available() is False: no CUDA device here")
    return request.param


# ------------------------------------------------------------------------------------ system components

# Renders need a headless OpenGL (Mesa's EGL), the preview page a Chromium: system packages, not pip's.
# Where one is missing its tests skip, saying which, unless CI or LGI_REQUIRE_RASTER asks for it.
REQUIRE_SYSTEM = bool(os.environ.get("CI") or os.environ.get("LGI_REQUIRE_RASTER"))


def _missing_component(component: str, why: str, install: str):
    message = f"{component} unavailable: {why} (Debian: apt-get install -y {install})"
    if REQUIRE_SYSTEM:
        pytest.fail(f"{message}; CI/LGI_REQUIRE_RASTER is set, so it must run here")
    pytest.skip(message)


@pytest.fixture(scope="session")
def missing_component():
    """``missing_component(component, why, install)``: skip (or fail, where CI requires the component)
    naming what is missing and how to install it."""
    return _missing_component


@pytest.fixture(scope="session")
def egl():
    """A headless OpenGL context can be made (the renders); else skip, or fail where CI requires it."""
    from lgi_gpu.viz.render import MeshRenderer, RenderError

    try:
        with MeshRenderer(np.array([[0, 1, 2]]), width=16, height=16, supersample=1):
            pass
    except RenderError as exc:
        _missing_component("headless OpenGL (EGL)", str(exc).split(";")[0],
                          "libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri")


# ------------------------------------------------------------------------------------ the fast subset

# `pytest -m "not slow"` is the edit loop's subset (README, "Tests"): it leaves out what takes seconds
# a test on 2 cores, for the reason given. The whole suite stays the README's test command and CI's.
SLOW_MODULES = {
    "test_batch.py": "starts local Ray clusters and worker processes",
    "test_real_face.py": "builds and verifies an index of the full ICT face",
    "test_parallel_build.py": "spawns build worker processes",
    "test_capture_tools.py": "fits actors and rigs on the ICT face",
    "test_jaw.py": "builds jaw index sets of the ICT actor",
    "test_viz.py": "builds a 30-pose ICT index, renders it and serves the preview",
}
SLOW_TESTS = {
    ("test_nn_raster.py", "test_incremental_equals_full_ict"): "rasterises the full ICT face, twice",
    ("test_nn_raster.py", "test_ict_box_converges_to_oracle"): "rasterises the full ICT face at rising sizes",
    ("test_nn_raster.py", "test_ict_chart_converges_to_oracle"): "rasterises the full ICT face at rising sizes",
    ("test_locality.py", "test_another_identity"): "builds the stitching of another identity's face",
    ("test_capture_alignment.py", "test_end_to_end_layout_and_actor"):
        "fits an actor, builds its index and solves a capture (the module's shared end-to-end run)",
    ("test_capture_alignment.py", "test_end_to_end_surface"): "reads the shared end-to-end run",
    ("test_capture_alignment.py", "test_end_to_end_report"): "reads the shared end-to-end run",
    ("test_capture_alignment.py", "test_end_to_end_render"): "reads the shared end-to-end run and renders it",
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        module = item.path.name
        reason = SLOW_MODULES.get(module) or SLOW_TESTS.get((module, getattr(item, "originalname", item.name)))
        if reason:
            item.add_marker(pytest.mark.slow(reason=reason))
