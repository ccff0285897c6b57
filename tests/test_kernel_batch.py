"""The batch path (a whole take on the device, lgi_gpu.kernels.batch) against the staged Warp
path (NumPy in and out per stage) and the NumPy oracle.

Batch == staged: the same kernels on the same float32 inputs, so choices, shape ids, inside flags
and weights must be identical, residuals too (float64 differences of the same values); vertices
agree to 4 float32 ulps of the largest coordinate (identical in practice: the batch blend is the
same arithmetic, a compiler could only contract it differently). Batch == oracle: within the
tolerances of tests/test_kernel_parity.py (test_solve_end_to_end).

Cases on the small grid dataset (tests/conftest.py): missing markers, bundles outside every
simplex, a frame with no marker and one with a single marker; all markers present; one frame;
a one-bundle index. Each on warp-cpu and, where there is a CUDA device, warp-cuda.
"""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from lgi_gpu import pipeline
from lgi_gpu.fallback import solve as oracle
from lgi_gpu.kernels import stages
from lgi_gpu.kernels.device_index import device_index
from lgi_gpu.model import BundleLayout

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


def staged_solve(index, markers, backend):
    """The staged Warp path: pipeline.solve without vertices, then the per-mask blend it did."""
    result = pipeline.solve(index, markers, backend=backend, vertices=False, params=PAPER)
    stage_fns = stages.make_backend(backend.split("-", 1)[1])
    dense = np.zeros((markers.shape[0], index.n_vertices, 3))
    masks, inverse = np.unique(result.present, axis=0, return_inverse=True)
    for m, mask in enumerate(masks):
        frames = np.flatnonzero(inverse.ravel() == m)
        if not mask.any():
            dense[frames] = index.neutral
            continue
        csr = pipeline.present_weights(index, mask)
        dense[frames] = stage_fns.blend_vertices(index, result.shape_ids[frames], result.weights[frames],
                                                 result.residual[frames], *csr)
    return result, dense


def assert_batch_equals_staged(batch, staged, staged_vertices):
    for key in ("present", "simplex", "shape_ids", "inside", "weights", "residual"):
        got, want = getattr(batch, key), getattr(staged, key)
        assert got.dtype == want.dtype, f"{key}: dtype {got.dtype}, staged {want.dtype}"
        np.testing.assert_array_equal(got, want, err_msg=f"{key}: batch differs from the staged path")
    assert batch.vertices.dtype == np.float32 and batch.vertices.shape == staged_vertices.shape
    tol = 4 * ULP * float(np.abs(staged_vertices).max())
    np.testing.assert_allclose(batch.vertices, staged_vertices, rtol=0, atol=tol,
                               err_msg="vertices: batch differs from the staged path")


def assert_batch_matches_oracle(index, batch, want):
    """test_kernel_parity.test_solve_end_to_end's criteria, on whole frames."""
    rounding = device_index(index, "cpu").rounding
    np.testing.assert_array_equal(batch.present, want.present)
    differ = (batch.simplex != want.simplex) | (batch.inside != want.inside)
    assert differ.mean() <= 0.05, f"{differ.mean():.1%} of the choices differ from the oracle"
    same = ~differ.any(axis=1)
    assert same.mean() >= 0.5, f"only {same.sum()} of {same.size} frames have the oracle's choices"
    keep = ~differ & want.present
    np.testing.assert_array_less(np.abs(batch.weights[keep] - want.weights[keep]).max(axis=1),
                                 2 * rounding[want.simplex[keep]] + 1e-6 + 1e-300)
    scale = float(np.abs(index.bundle_points - index.bundle_points[:1]).max()) + 1e-3
    tol = 4 * ULP * float(np.abs(want.vertices).max()) + 2e-6 * scale
    np.testing.assert_allclose(batch.vertices[same], want.vertices[same], rtol=0, atol=tol)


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
def test_batch_equals_staged_and_oracle(warp_device, name, small_index, one_bundle_index):
    index, markers = case_markers(name, small_index, one_bundle_index)
    backend = f"warp-{warp_device}"
    batch = pipeline.solve(index, markers, backend=backend, params=PAPER)  # routed through solve_take
    staged, staged_vertices = staged_solve(index, markers, backend)
    assert_batch_equals_staged(batch, staged, staged_vertices)
    assert_batch_matches_oracle(index, batch, pipeline.solve(index, markers, backend="numpy", params=PAPER))
    present = batch.present
    if name == "mixed":  # the case covers what it claims
        assert (present & ~batch.inside).sum() > 0, "no outside bundle"
        assert (present.any(axis=1) & ~present.all(axis=1)).sum() >= 3, "too few frames with missing markers"
        np.testing.assert_array_equal(batch.vertices[-2], index.neutral)  # no marker: the neutral


def test_solve_take_counts_and_unblended(warp_device, small_index):
    """Without weights_for_mask, frames with missing markers are listed and left NaN; the rest
    equal the full solve. The counts (outside pairs, candidates) are those of the staged path."""
    index = small_index
    markers = take_markers(index, np.random.default_rng(5), 10, missing=0.05)
    markers[0] = take_markers(index, np.random.default_rng(6), 1, missing=0.0, edge_frames=False)[0]
    present = ~np.isnan(markers).any(axis=2)
    backend = stages.make_backend(warp_device)
    out = backend.solve_take(index, markers, present, 0.01)
    partial = np.flatnonzero(present.any(axis=1) & ~present.all(axis=1))
    np.testing.assert_array_equal(out["unblended_frames"], partial)
    assert np.isnan(out["vertices"][partial]).all()
    full = pipeline.solve(index, markers, backend=f"warp-{warp_device}", params=PAPER)
    done = np.setdiff1d(np.arange(markers.shape[0]), partial)
    np.testing.assert_array_equal(out["vertices"][done], full.vertices[done])
    np.testing.assert_array_equal(out["simplex"], full.simplex)

    pair_frame, pair_bundle = np.nonzero(present)
    spanned = backend.project_to_span(markers[pair_frame, pair_bundle], pair_bundle, index.span_origin,
                                      index.span_projector)
    pair, simplex, _ = backend.containing_simplices(spanned, pair_bundle, index)
    outside = np.setdiff1d(np.arange(pair_frame.size), pair)
    _, o_pair, _, _ = backend.project_outside(spanned[outside], pair_bundle[outside], index)
    assert out["n_outside"] == outside.size > 0
    assert out["n_candidates"] == simplex.size + o_pair.size

    no_vertices = backend.solve_take(index, markers, present, 0.01, vertices=False)
    assert no_vertices["vertices"].shape == (0, index.n_vertices, 3)
    np.testing.assert_array_equal(no_vertices["simplex"], out["simplex"])


def test_solve_take_without_markers(warp_device, small_index):
    """A take with no marker at all: every bundle missing, every frame the neutral."""
    markers = np.full((3, small_index.n_bundles, 3), np.nan)
    result = pipeline.solve(small_index, markers, backend=f"warp-{warp_device}", params=PAPER)
    assert (result.simplex == -1).all() and not result.inside.any()
    np.testing.assert_array_equal(result.weights[..., 0], 1.0)
    np.testing.assert_array_equal(result.vertices, np.broadcast_to(small_index.neutral, result.vertices.shape))
    want = pipeline.solve(small_index, markers, backend="numpy", params=PAPER)
    np.testing.assert_array_equal(result.shape_ids, want.shape_ids)
    np.testing.assert_array_equal(result.residual, want.residual)


def test_tolerance_defaults_are_the_staged_ones():
    """The batch path uses the staged stages' float32 tolerances and the oracle's tie tolerance."""
    import inspect

    from lgi_gpu.kernels import batch

    params = inspect.signature(batch.solve_on_device).parameters
    assert params["tie_tolerance"].default == oracle.TIE_TOLERANCE
    staged = inspect.signature(stages.WarpBackend.containing_simplices).parameters
    assert params["containment_tolerance"].default == staged["tolerance"].default
    staged = inspect.signature(stages.WarpBackend.project_outside).parameters
    assert params["projection_tolerance"].default == staged["tolerance"].default
