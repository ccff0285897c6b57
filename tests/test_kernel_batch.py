"""The driver on Warp (lgi_gpu.kernels.stages.WarpStages: a whole take on the device, the glue
kernels of lgi_gpu.kernels.batch) against the NumPy oracle, on whole takes.

Warp == oracle within the tolerances of tests/test_kernel_parity.py (test_solve_end_to_end): the
same choices, shape ids and inside flags (the float64 test decides), weights to the simplex's
float32 rounding, vertices to 4 float32 ulps of the largest coordinate plus 2e-6 of the scale.
Also: the device take's counts (outside pairs, candidates) are the oracle's; a solve without
vertices has the same choices; a take with no marker; the blend of K != 4 (shape, weight) pairs;
both backends implement the stage protocol (lgi_gpu.core.stages.SolveStages).

Cases on the small grid dataset (tests/conftest.py): missing markers, bundles outside every
simplex, a frame with no marker and one with a single marker; all markers present; one frame;
a one-bundle index. Each on warp-cpu and, where there is a CUDA device, warp-cuda.
"""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from lgi_gpu.core import pipeline
from lgi_gpu.core.backends import NumpyStages, warp_available
from lgi_gpu.core.model import BundleLayout
from lgi_gpu.fallback import solve as oracle
from lgi_gpu.kernels import stages, transfers
from lgi_gpu.kernels.device_index import device_index

PAPER = pipeline.SolveParams(method="paper")  # the paper's solve, whose internals these tests check

stages.quiet_warp()
wp.init()

ULP = 2.0**-24


def take_markers(index, rng, n_frames: int, *, missing: float = 0.1, edge_frames: bool = True) -> np.ndarray:
    """Random blends of 3 shapes, pushed out by up to 40 % (outside bundles), plus noise; then a
    frame with no marker and a frame with one marker; ``missing`` of the other samples NaN."""
    points = index.bundle_points
    scale = float(np.abs(points - points[:1]).max())
    ids = rng.integers(0, points.shape[0], (n_frames, 3))
    w = rng.dirichlet(np.ones(3), n_frames) * rng.uniform(0.8, 1.4, (n_frames, 1))
    markers = points[0][None] + np.einsum("fk,fkjd->fjd", w, points[ids] - points[0][None, None])
    markers += rng.normal(0, 0.01 * scale, markers.shape)
    gone = rng.random(markers.shape[:2]) < missing
    if edge_frames and n_frames >= 3:
        gone[-2] = True  # no marker at all
        gone[-1] = True
        gone[-1, 0] = False  # a single marker
    markers[gone] = np.nan
    return markers


def assert_matches_oracle(index, got, want):
    """test_kernel_parity.test_solve_end_to_end's criteria, on whole frames."""
    rounding = device_index(index, "cpu").rounding
    np.testing.assert_array_equal(got.present, want.present)
    differ = (got.simplex != want.simplex) | (got.inside != want.inside)
    assert differ.mean() <= 0.05, f"{differ.mean():.1%} of the choices differ from the oracle"
    same = ~differ.any(axis=1)
    assert same.mean() >= 0.5, f"only {same.sum()} of {same.size} frames have the oracle's choices"
    keep = ~differ & want.present
    np.testing.assert_array_less(np.abs(got.weights[keep] - want.weights[keep]).max(axis=1),
                                 2 * rounding[want.simplex[keep]] + 1e-6 + 1e-300)
    scale = float(np.abs(index.bundle_points - index.bundle_points[:1]).max()) + 1e-3
    tol = 4 * ULP * float(np.abs(want.vertices).max()) + 2e-6 * scale
    np.testing.assert_allclose(got.vertices[same], want.vertices[same], rtol=0, atol=tol)


@pytest.fixture(scope="module")
def one_bundle_index(factories):
    dataset = factories.grid_dataset(n_shapes=12, seed=3)
    return pipeline.build_index(dataset, BundleLayout.from_vertices(["only"], np.array([84])), log=None)


def case_markers(name, small_index, one_bundle_index):
    rng = np.random.default_rng({"mixed": 1, "all_present": 2, "one_frame": 3, "one_bundle": 4}[name])
    if name == "mixed":
        return small_index, take_markers(small_index, rng, 24)
    if name == "all_present":
        return small_index, take_markers(small_index, rng, 12, missing=0.0, edge_frames=False)
    if name == "one_frame":
        return small_index, take_markers(small_index, rng, 1, missing=0.2, edge_frames=False)
    return one_bundle_index, take_markers(one_bundle_index, rng, 16, missing=0.2)


@pytest.mark.parametrize("name", ["mixed", "all_present", "one_frame", "one_bundle"])
def test_warp_take_matches_oracle(warp_device, name, small_index, one_bundle_index):
    index, markers = case_markers(name, small_index, one_bundle_index)
    got = pipeline.solve(index, markers, backend=f"warp-{warp_device}", params=PAPER)
    assert got.vertices.dtype == np.float32
    assert_matches_oracle(index, got, pipeline.solve(index, markers, backend="numpy", params=PAPER))
    without = pipeline.solve(index, markers, backend=f"warp-{warp_device}", params=PAPER, vertices=False)
    assert without.vertices.shape == (0, index.n_vertices, 3)
    for key in ("simplex", "shape_ids", "inside", "weights", "residual"):
        np.testing.assert_array_equal(getattr(without, key), getattr(got, key), err_msg=key)
    present = got.present
    if name == "mixed":  # the case covers what it claims
        assert (present & ~got.inside).sum() > 0, "no outside bundle"
        assert (present.any(axis=1) & ~present.all(axis=1)).sum() >= 3, "too few frames with missing markers"
        np.testing.assert_array_equal(got.vertices[-2], index.neutral)  # no marker: the neutral


def test_device_take_counts_are_the_oracles(warp_device, small_index):
    """The device take's pairs, outside pairs and candidate count equal the oracle's (the same driver)."""
    index = small_index
    markers = take_markers(index, np.random.default_rng(5), 10, missing=0.05)
    present = ~np.isnan(markers).any(axis=2)
    traces = {}
    for name, backend in (("oracle", NumpyStages()), ("warp", stages.WarpStages(warp_device))):
        traces[name] = (backend, pipeline.paper_stages(backend, index, backend.upload_take(markers, present), 0.01))
    (np_stages, want), (warp_stages, got) = traces["oracle"], traces["warp"]
    assert got.take.n_pairs == want.take.n_pairs == int(present.sum())
    assert got.hull.n_outside == want.hull.n_outside > 0
    np.testing.assert_array_equal(warp_stages.to_host(got.hull.outside), want.hull.outside)
    assert got.candidates.simplex.shape[0] == want.candidates.simplex.shape[0]
    # The host-pair entry to the candidate stages gives the same lists on both backends.
    pair_frame, pair_bundle = np.nonzero(present)
    for backend in (np_stages, warp_stages):
        pair, simplex, _, outside = pipeline.candidate_simplices(backend, index, markers[pair_frame, pair_bundle],
                                                                 pair_bundle)
        np.testing.assert_array_equal(pair, want.candidates.pair)
        np.testing.assert_array_equal(simplex, want.candidates.simplex)
        np.testing.assert_array_equal(outside, want.hull.outside)


def test_take_without_markers(warp_device, small_index):
    """A take with no marker at all: every bundle missing, every frame the neutral."""
    markers = np.full((3, small_index.n_bundles, 3), np.nan)
    result = pipeline.solve(small_index, markers, backend=f"warp-{warp_device}", params=PAPER)
    assert (result.simplex == -1).all() and not result.inside.any()
    np.testing.assert_array_equal(result.weights[..., 0], 1.0)
    np.testing.assert_array_equal(result.vertices, np.broadcast_to(small_index.neutral, result.vertices.shape))
    want = pipeline.solve(small_index, markers, backend="numpy", params=PAPER)
    np.testing.assert_array_equal(result.shape_ids, want.shape_ids)
    np.testing.assert_array_equal(result.residual, want.residual)


@pytest.mark.parametrize("n_pairs", [1, 4, 7])
def test_blend_of_any_number_of_pairs(warp_device, small_index, n_pairs):
    """blend_take on Warp with K (shape, weight) pairs per bundle (K = 4: the solve's kernel, else the
    K-general one) equals the oracle's blend: float32 sums of float32 shapes, 4 ulps of the largest
    coordinate plus 1e-6 of the shapes' scale (test_kernel_parity.test_blend_vertices's bound)."""
    index = small_index
    rng = np.random.default_rng(n_pairs)
    n_frames = 9
    shape_ids = rng.integers(0, index.n_shapes, (n_frames, index.n_bundles, n_pairs))
    weights = rng.dirichlet(np.ones(n_pairs), (n_frames, index.n_bundles))
    residual = rng.normal(0, 0.01, (n_frames, index.n_bundles, 3))
    present = rng.random((n_frames, index.n_bundles)) > 0.1
    present[0] = True
    present[1] = False
    weights_for_mask = lambda mask: pipeline.present_weights(index, mask)  # noqa: E731
    results = {}
    for name, backend in (("oracle", NumpyStages()), ("warp", stages.WarpStages(warp_device))):
        geometry = backend.upload_geometry(shape_ids, weights, residual)
        results[name] = pipeline.blend_take(backend, index, geometry, present, weights_for_mask)
    want, got = results["oracle"], results["warp"]
    assert got.dtype == np.float32 and want.dtype == np.float64
    np.testing.assert_array_equal(got[1], np.broadcast_to(index.neutral, got[1].shape))
    scale = float(np.abs(index.shapes).max())
    np.testing.assert_allclose(got, want, rtol=0, atol=4 * ULP * float(np.abs(want).max()) + 1e-6 * scale)


@pytest.mark.parametrize("staging_rows", [1, 5, 37, 100])
def test_staged_download_brings_every_row(warp_device, staging_rows):
    """Results come down a block of rows at a time through two reused page-locked buffers (plain
    host buffers on warp-cpu): every row lands in place, whether the take is one block, a few, or
    ends in a part-block; a second download through the same buffers is not mixed with the first;
    downloads left pending are finished right, in any order."""
    rng = np.random.default_rng(staging_rows)
    n_rows, n_vertices = 37, 11
    for seed in range(2):
        host = rng.standard_normal((n_rows, n_vertices, 3)).astype(np.float32) + seed
        out = np.full_like(host, np.nan)
        got = transfers.download(wp.array(host, dtype=wp.vec3f, device=warp_device), out,
                                      staging_bytes=staging_rows * n_vertices * 12)
        assert got is out
        np.testing.assert_array_equal(out, host)
    # Left pending, as the blend loop leaves a chunk while the next one's kernels run: three takes
    # through two buffers, finished out of order or not at all until the buffer is needed again.
    takes = [rng.standard_normal((n_rows, n_vertices, 3)).astype(np.float32) for _ in range(3)]
    outs = [np.full_like(take, np.nan) for take in takes]
    finishers = [transfers.download(wp.array(take, dtype=wp.vec3f, device=warp_device), out,
                                         staging_bytes=100 * n_vertices * 12, wait=False)
                 for take, out in zip(takes, outs)]
    np.testing.assert_array_equal(outs[0], takes[0])   # its buffer was refilled by the third: emptied first
    assert finishers[2]() is outs[2] and finishers[1]() is outs[1] and finishers[0]() is outs[0]
    for take, out in zip(takes, outs):
        np.testing.assert_array_equal(out, take)
    # Small downloads (a chunk's residual beside its meshes) have buffers of their own: they come
    # down without emptying a pending mesh download, which is finished only when asked.
    big = rng.standard_normal((4, transfers.SMALL_STAGING_BYTES // 48 + 1, 3)).astype(np.float32)
    big_out = np.full_like(big, np.nan)
    finish_big = transfers.download(wp.array(big, dtype=wp.vec3f, device=warp_device), big_out, wait=False)
    for take, out in zip(takes, outs):
        out[...] = np.nan
        assert transfers.download(wp.array(take, dtype=wp.vec3f, device=warp_device), out) is out
        np.testing.assert_array_equal(out, take)
    assert finish_big in transfers.Staging.of(wp.get_device(warp_device), transfers.STAGING_BYTES).pending
    assert finish_big() is big_out
    np.testing.assert_array_equal(big_out, big)
    assert transfers.same_layout(wp.zeros((3, 4), dtype=wp.vec3f, device=warp_device), np.zeros((3, 4, 3), np.float32))
    assert not transfers.same_layout(wp.zeros((3, 4), dtype=wp.vec3f, device=warp_device), np.zeros((3, 4, 3)))
    assert not transfers.same_layout(wp.zeros((3, 4), dtype=wp.vec3f, device=warp_device),
                                   np.zeros((3, 8, 3), np.float32)[:, ::2])


def test_uploads_through_the_ring_arrive_whole(warp_device):
    """Uploads through the page-locked ring (plain host memory on warp-cpu): each arrives as
    ``wp.array`` would make it (dtype cast, vector dtypes, shapes), also when the ring comes round
    and reuses the memory of earlier uploads while they are still referenced on the device."""
    device = wp.get_device(warp_device)
    ring = transfers.UploadRing(device, 4096)
    rng = np.random.default_rng(6)
    kept = []
    for k in range(40):
        n = int(rng.integers(1, 60))
        kind = k % 3
        if kind == 0:
            host, dtype = rng.standard_normal(n), wp.float64
        elif kind == 1:
            host, dtype = rng.integers(-5, 5, n), wp.int32
        else:
            host, dtype = rng.standard_normal((n, 3)), wp.vec3f
        if kind == 1:
            host = host.astype(np.int32)
        elif kind == 2:
            host = host.astype(np.float32)
        kept.append((ring.upload(host, dtype, device), wp.array(host, dtype=dtype, device=device)))
    assert ring.head < 4096 and len(ring.in_flight) < 40, "the ring came round"
    for got, want in kept:
        assert got.shape == want.shape and got.dtype == want.dtype
        np.testing.assert_array_equal(got.numpy(), want.numpy())
    got = transfers.upload(np.arange(5, dtype=np.int64), wp.int32, device)
    np.testing.assert_array_equal(got.numpy(), np.arange(5))


def test_frame_ids_of_a_run_need_no_upload(warp_device):
    """The blend's frame ids: a run is a view of one kept device range (the same memory each time),
    other ids are uploaded; both read back as the ids."""
    backend = stages.WarpStages(warp_device)
    run, later, scattered = np.arange(5, 300), np.arange(2000, 2300), np.array([3, 9, 10, 40])
    got = [backend._frame_ids(ids) for ids in (run, later, run, scattered)]
    for ids, array in zip((run, later, run, scattered), got):
        np.testing.assert_array_equal(array.numpy(), ids)
    assert got[2].ptr == backend._frame_ids(run).ptr


def test_cuda_memory_pool_keeps_what_a_take_frees():
    """Warp's start raises each CUDA device's pool release threshold, so freed blocks stay mapped for
    the next take; a higher threshold the caller set is kept."""
    import warp as wp

    if not wp.is_cuda_available():
        pytest.skip("warp.is_cuda_available() is False: no CUDA device here")
    stages.init_warp()
    device = wp.get_device("cuda")
    if not wp.is_mempool_enabled(device):
        pytest.skip(f"{device} has no memory pool enabled")
    keep = int(min(stages.POOL_KEEP_BYTES, stages.POOL_KEEP_SHARE * device.total_memory))
    before = wp.get_mempool_release_threshold(device)
    assert before >= keep
    try:
        wp.set_mempool_release_threshold(device, before + keep)
        stages.keep_pool_memory(device)
        assert wp.get_mempool_release_threshold(device) == before + keep
    finally:
        wp.set_mempool_release_threshold(device, before)


def test_large_copies_split_over_threads_land_whole():
    """The copy out of a staging buffer is split by rows over threads when large (here 2 or more
    threads for 12 MB): every row lands, the row split uneven included."""
    rng = np.random.default_rng(5)
    source = rng.standard_normal((1001, 1000, 3)).astype(np.float32)
    out = np.full_like(source, np.nan)
    transfers.copy_rows(out, source)
    np.testing.assert_array_equal(out, source)


def test_tolerance_defaults_are_the_per_stage_ones():
    """The driver's Warp stages use the per-stage kernels' float32 tolerances and the oracle's tie band."""
    import inspect

    for name in ("containing_simplices", "project_outside"):
        driver = inspect.signature(getattr(stages.WarpStages, name)).parameters
        per_stage = inspect.signature(getattr(stages.WarpBackend, name)).parameters
        assert driver["tolerance"].default == per_stage["tolerance"].default, name
    params = inspect.signature(stages.WarpStages.choose_over_time).parameters
    assert params["tie_tolerance"].default == oracle.TIE_TOLERANCE
    assert params["tie_relative"].default == oracle.TIE_RELATIVE


def test_both_backends_implement_the_stage_protocol(warp_device):
    """NumpyStages and WarpStages have every SolveStages method, with the protocol's positional
    parameters in its order (a backend may add keyword-only or defaulted tolerances after them)."""
    import inspect

    from lgi_gpu.core.stages import SolveStages

    methods = [name for name, value in vars(SolveStages).items() if inspect.isfunction(value)
               and not name.startswith("_")]
    assert len(methods) >= 17
    for backend in (NumpyStages(), stages.WarpStages(warp_device)):
        assert isinstance(backend, SolveStages), backend
        for name in methods:
            want = [p for p in inspect.signature(getattr(SolveStages, name)).parameters if p != "self"]
            got = list(inspect.signature(getattr(backend, name)).parameters)[:len(want)]
            assert got == want, f"{backend!r}.{name}{got} is not the protocol's {want}"


def test_a_cpu_run_prints_no_warp_cuda_warning():
    """Warp's native library writes "CUDA driver not found" to stderr on a machine without a GPU; a warp-cpu
    run must not pass that on (a user who asked for CUDA gets the backend's own error instead)."""
    import subprocess
    import sys

    if not warp_available("cpu"):
        pytest.skip("Warp has no CPU device here (a build without its CPU compiler, as packed for the GPU machine)")
    code = "from lgi_gpu.core.backends import get_backend; get_backend('warp-cpu'); get_backend('auto')"
    # -P: the installed package, not a folder of that name in the working directory.
    done = subprocess.run([sys.executable, "-P", "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "CUDA warning" not in done.stderr and "CUDA warning" not in done.stdout
