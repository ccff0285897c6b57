"""Solve stages (the NumPy oracle) and the whole pipeline on hand-checkable cases."""

from __future__ import annotations

import numpy as np
import pytest

from lgi_gpu.core import pipeline
from lgi_gpu.evaluation.verify import verify_index
from lgi_gpu.fallback import solve as oracle
from lgi_gpu.fallback import temporal

PAPER = pipeline.SolveParams(method="paper")  # the paper's solve, whose internals these tests check


def _on_surface(index, vertices):
    return np.einsum("fjcd,jc->fjd", vertices[:, index.bundle_triangles], index.bundle_barycentric)


def test_closest_point_on_triangles_matches_dense_sampling():
    rng = np.random.default_rng(0)
    for degenerate in (False, True):
        a, b, c = rng.normal(size=(3, 50, 3))
        if degenerate:
            c = b.copy()  # a padded segment
        p = rng.normal(size=(50, 3)) * 2
        got = oracle.closest_point_on_triangles(p, a, b, c)
        u, v = np.meshgrid(np.linspace(0, 1, 201), np.linspace(0, 1, 201))
        keep = u + v <= 1
        u, v = u[keep], v[keep]
        samples = a[:, None] + u[None, :, None] * (b - a)[:, None] + v[None, :, None] * (c - a)[:, None]
        brute = np.linalg.norm(samples - p[:, None], axis=2).min(axis=1)
        exact = np.linalg.norm(got - p, axis=1)
        assert np.all(exact <= brute + 1e-12)
        assert np.all(brute - exact < 0.02 * np.linalg.norm(b - a, axis=1).max() + 1e-9)


def test_closest_point_known_regions():
    a, b, c = np.array([[0.0, 0, 0]]), np.array([[1.0, 0, 0]]), np.array([[0.0, 1, 0]])
    cases = {(0.2, 0.2, 3.0): (0.2, 0.2, 0.0),  # face
             (-1.0, -1.0, 0.0): (0.0, 0.0, 0.0),  # vertex a
             (0.5, -2.0, 1.0): (0.5, 0.0, 0.0),  # edge ab
             (1.0, 1.0, 0.0): (0.5, 0.5, 0.0)}  # edge bc
    for p, want in cases.items():
        np.testing.assert_allclose(oracle.closest_point_on_triangles(np.array([p]), a, b, c)[0], want, atol=1e-12)


def test_containment_inside_outside_and_on_a_shared_face(small_index):
    index = small_index
    j = 0
    rows = np.arange(index.simplex_offsets[j], index.simplex_offsets[j + 1])
    corners = index.simplex_corners[rows]
    centroid = corners[0].mean(axis=0)
    face_point = corners[0, 1:].mean(axis=0)  # on the face opposite corner 0
    vertex_point = corners[0, 2]
    far = centroid + 100.0
    points = np.stack([centroid, face_point, vertex_point, far])
    pair, simplex, weights = oracle.containing_simplices(points, np.zeros(4, dtype=np.int64), index)
    found = {p: set(simplex[pair == p].tolist()) for p in range(4)}
    assert rows[0] in found[0] and rows[0] in found[1] and rows[0] in found[2]
    assert not found[3]
    # Brute force over all the bundle's simplices agrees with the grid lookup.
    for p in range(3):
        w = oracle.barycentric_weights(np.repeat(points[p:p + 1], rows.size, 0), rows, index.simplex_corners,
                                       index.simplex_matrices)
        assert found[p] == set(rows[w.min(axis=1) >= -oracle.simplex_tolerances(index)[rows]].tolist())
    # Weights are convex and reproduce the point.
    np.testing.assert_allclose(weights.sum(axis=1), 1.0)
    assert weights.min() >= 0
    reproduced = np.einsum("ck,ckd->cd", weights, index.simplex_corners[simplex])
    np.testing.assert_allclose(reproduced, points[pair], atol=1e-9)


def test_projection_finds_the_closest_hull_point(small_index):
    index = small_index
    j = 1
    rng = np.random.default_rng(3)
    cloud = index.bundle_points[index.cloud_shapes[index.cloud_offsets[j]:index.cloud_offsets[j + 1]], j]
    centre = cloud.mean(axis=0)
    directions = rng.normal(size=(20, 3))
    points = centre + 5 * np.ptp(cloud, axis=0).max() * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    closest, pair, simplex, weights = oracle.project_outside(points, np.full(20, j), index)
    # The closest point is on the hull: the distance to it is at most the distance to any cloud point,
    # and every candidate reproduces it.
    distance = np.linalg.norm(points - closest, axis=1)
    to_points = np.linalg.norm(points[:, None] - cloud[None], axis=2).min(axis=1)
    assert np.all(distance <= to_points + 1e-12)
    assert set(pair.tolist()) == set(range(20))
    reproduced = np.einsum("ck,ckd->cd", weights, index.simplex_corners[simplex])
    np.testing.assert_allclose(reproduced, closest[pair], atol=1e-6)


def test_choice_prefers_previous_frame_shapes_and_breaks_ties_by_lowest_id(small_index):
    index = small_index
    lo = index.simplex_offsets[0]
    s = index.simplex_shapes
    # Two frames, one bundle; frame 1 has two candidates with equal fit: one sharing shapes with
    # frame 0's choice, one not.
    first = lo
    sharing = next(t for t in range(lo + 1, index.simplex_offsets[1]) if len(set(s[t]) & set(s[first])) == 3)
    disjoint = next(t for t in range(lo + 1, index.simplex_offsets[1]) if not set(s[t]) & set(s[first]))
    a, b = sorted([sharing, disjoint])
    pair = np.array([0, 1, 1])
    simplex = np.array([first, a, b])
    fit = np.array([0.0, 1.0, 1.0])
    pair_frame, pair_bundle = np.array([0, 1]), np.array([0, 0])
    chosen = oracle.choose_over_time(pair, simplex, fit, pair_frame, pair_bundle, 2, 1, index, temporal_weight=0.1)
    assert simplex[chosen[1]] == sharing
    chosen = oracle.choose_over_time(pair, simplex, fit, pair_frame, pair_bundle, 2, 1, index, temporal_weight=0.0)
    assert simplex[chosen[1]] == a  # a tie: the lowest id


def test_verification_reconstructs_every_shape(small_index):
    report = verify_index(small_index, threshold=1e-6)
    assert report.max_error.max() < 1e-6, report.lines(1.0)
    assert report.max_bundle_residual < 1e-9
    assert len(report.failures) == 0


def test_bundles_outside_every_tet_still_pass_through_their_markers(small_index):
    index = small_index
    rng = np.random.default_rng(7)
    rest = index.bundle_points[0]
    markers = rest + rng.normal(scale=2.0, size=(5,) + rest.shape)  # far beyond the range of motion
    result = pipeline.solve(index, markers, params=PAPER)
    assert not result.inside.all()
    assert np.isfinite(result.vertices).all()
    np.testing.assert_allclose(_on_surface(index, result.vertices), markers, atol=1e-9)
    assert np.all(result.weights >= 0) and np.allclose(result.weights.sum(axis=2), 1.0)


def test_missing_markers_are_solved_without_them(small_index):
    index = small_index
    rng = np.random.default_rng(8)
    shapes = rng.integers(1, index.n_shapes, size=6)
    markers = index.bundle_points[shapes].copy()
    markers[1, 4] = np.nan
    markers[2, [0, 3]] = np.nan
    markers[3] = np.nan  # a frame with no marker at all
    result = pipeline.solve(index, markers, params=PAPER)
    assert np.isfinite(result.vertices).all()
    present = ~np.isnan(markers).any(axis=2)
    assert (result.present == present).all()
    assert (result.simplex[~present] == -1).all()
    on = _on_surface(index, result.vertices)
    np.testing.assert_allclose(on[present], markers[present], atol=1e-9)
    np.testing.assert_allclose(result.vertices[3], index.neutral)


def test_reweightings_are_cached_per_missing_set_and_can_be_cleared(small_index, small_dataset, small_layout,
                                                                   monkeypatch):
    from lgi_gpu.fallback.stitching import StitchingData
    from lgi_gpu.stitching import nn_weights

    calls = []  # one entry per set re-weighted, alone or in the solve's batched pass
    real = nn_weights.natural_neighbour_weights
    monkeypatch.setattr(nn_weights, "natural_neighbour_weights", lambda *a, **k: calls.append(1) or real(*a, **k))
    real_many = StitchingData.weights_many
    monkeypatch.setattr(StitchingData, "weights_many",
                        lambda self, masks, **k: calls.extend([1] * len(masks)) or real_many(self, masks, **k))
    markers = small_index.bundle_points[[1, 2]].copy()
    markers[:, 4] = np.nan  # the same missing set in both frames
    pipeline.clear_weight_cache()
    first = pipeline.solve(small_index, markers, params=PAPER)
    assert len(calls) == 1  # re-weighted once for the set, reused for the second frame
    pipeline.solve(small_index, markers, params=PAPER)
    assert len(calls) == 1  # and for the next solve
    pipeline.clear_weight_cache()
    again = pipeline.solve(small_index, markers, params=PAPER)
    assert len(calls) == 2
    np.testing.assert_array_equal(first.vertices, again.vertices)
    # Clearing another stitching state's cache keeps this one's; clearing this one's re-weights.
    pipeline.clear_weight_cache(StitchingData.build(small_dataset, small_layout))
    pipeline.solve(small_index, markers, params=PAPER)
    assert len(calls) == 2
    pipeline.clear_weight_cache(small_index.stitching())
    pipeline.solve(small_index, markers, params=PAPER)
    assert len(calls) == 3


def test_one_frame_and_one_bundle(factories):
    dataset = factories.grid_dataset(n=9, n_shapes=8, seed=3)
    from lgi_gpu.core.model import BundleLayout

    layout = BundleLayout.from_vertices(["only"], [40])
    index = pipeline.build_index(dataset, layout, log=None)
    result = pipeline.solve(index, index.bundle_points[3, :, :], params=PAPER)  # (J, 3): one frame
    assert result.vertices.shape == (1, dataset.n_vertices, 3)
    np.testing.assert_allclose(_on_surface(index, result.vertices)[0], index.bundle_points[3], atol=1e-9)


def test_lower_dimensional_clouds(factories):
    """A bundle the dataset moves only in a plane, only along a line, or never."""
    neutral, faces, uv, face_uv = factories.grid_mesh(9)
    from lgi_gpu.core.model import BundleLayout, Dataset

    layout = BundleLayout.from_vertices(["plane", "line", "still"], [10, 40, 70])
    rng = np.random.default_rng(9)
    shapes = np.zeros((12, neutral.shape[0], 3))
    weight = lambda v: np.exp(-np.sum((neutral - neutral[v]) ** 2, axis=1) / 0.3)  # noqa: E731
    for s in range(12):
        shapes[s] += weight(10)[:, None] * np.array([*rng.normal(size=2), 0.0])  # in the xy plane
        shapes[s] += weight(40)[:, None] * np.array([0.0, 0.0, rng.normal()])  # along z
    dataset = Dataset(neutral=neutral, faces=faces, uv=uv, face_uv=face_uv, shapes=shapes,
                      names=tuple(f"s{i}" for i in range(12)))
    index = pipeline.build_index(dataset, layout, log=None)
    assert index.bundle_rank.tolist() == [2, 1, 0]
    report = verify_index(index, threshold=1e-6)
    assert report.max_bundle_residual < 1e-6
    # Off-plane and off-line markers: projected, the residual carried, surface through them.
    markers = index.bundle_points[1:4] + rng.normal(scale=0.05, size=(3, 3, 3))
    result = pipeline.solve(index, markers, params=PAPER)
    np.testing.assert_allclose(_on_surface(index, result.vertices), markers, atol=1e-9)


@pytest.mark.parametrize("bad, message", [
    (np.zeros((2, 5, 3)), "bundles"),
    (np.zeros((2, 9, 2)), "shape"),
    (np.full((2, 9, 3), np.inf), "infinite"),
    (np.zeros((0, 9, 3)), "no frames"),
    ([["a"]], "numeric"),
])
def test_bad_markers_are_refused_naming_them(small_index, bad, message):
    with pytest.raises(ValueError, match=message):
        pipeline.solve(small_index, bad, params=PAPER)


def test_unknown_backend_is_refused(small_index):
    with pytest.raises(ValueError, match="backend"):
        pipeline.solve(small_index, small_index.bundle_points[1:2], backend="tpu", params=PAPER)


def test_solve_params_refuse_a_temporal_weight_that_is_not_a_cost():
    """Negative would reward switching shapes and NaN would make every comparison false."""
    for bad in (float("nan"), float("inf"), -0.01):
        with pytest.raises(ValueError, match="temporal_weight must be a finite number >= 0"):
            pipeline.SolveParams(method="paper", temporal_weight=bad)
    assert pipeline.SolveParams(method="paper", temporal_weight=0.0).temporal_weight == 0.0  # off is allowed


def test_distinct_rows_equal_numpy_unique_on_runs_and_scattered_rows():
    """The run-first distinct rows give np.unique's rows and inverse, on takes of long runs, on
    rows that change every frame and on rows that come back after others."""
    rng = np.random.default_rng(5)
    runs = np.repeat(rng.random((6, 4)) < 0.5, rng.integers(1, 30, 6), axis=0)
    cases = [runs, rng.random((50, 4)) < 0.5, np.concatenate([runs, runs[::-1]]),
             np.round(rng.random((40, 3)), 1), runs[:1], np.repeat(runs[2:3], 7, axis=0), runs[:0]]
    for rows in cases:
        distinct, inverse = pipeline.distinct_rows(rows)
        if rows.shape[0] == 0:
            assert distinct.shape == (0, rows.shape[1]) and inverse.size == 0
            continue
        expected, expected_inverse = np.unique(rows, axis=0, return_inverse=True)
        np.testing.assert_array_equal(distinct, expected)
        np.testing.assert_array_equal(inverse, expected_inverse.ravel())
        np.testing.assert_array_equal(distinct[inverse], rows)


def test_the_filter_median_equals_numpy_nanmedian():
    rng = np.random.default_rng(6)
    for shape in [(301, 40), (2, 7), (1, 3), (6, 5)]:
        values = rng.random(shape)
        values[rng.random(shape) < 0.4] = np.nan
        values[0] = np.where(np.isnan(values[0]), 0.25, values[0])     # every column has a value
        np.testing.assert_array_equal(temporal.nan_median(values), np.nanmedian(values, axis=0))
