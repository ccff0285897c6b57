"""Metrics on hand-computed cases, and the markdown table."""

import numpy as np
import pytest

from lgi_gpu.core.model import BundleLayout
from lgi_gpu.evaluation.metrics import (
    bundle_residual,
    dominated_vertices,
    folded_triangles,
    format_table,
    jitter,
    motion_statistics,
    never_flipped_triangles,
    triangle_normals,
    vertex_errors,
)


def test_vertex_errors_in_mm_over_the_region():
    truth = np.zeros((2, 4, 3))
    pred = truth.copy()
    pred[0, 0, 0] = 0.1   # 1 mm at 0.1 units per mm
    pred[1, 1, 1] = 0.3   # 3 mm
    pred[:, 3] = 100.0    # outside the region: ignored
    e = vertex_errors(pred, truth, region=3)
    assert e["max"] == pytest.approx(3.0)
    assert e["mean"] == pytest.approx(4.0 / 6.0)
    assert e["p95"] == pytest.approx(np.percentile([1, 0, 0, 0, 3, 0], 95))
    assert vertex_errors(pred, truth, None, units_per_mm=1.0)["max"] == pytest.approx(np.sqrt(3) * 100)


def test_vertex_errors_chunks_agree():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(2, 9, 5, 3))
    assert vertex_errors(a, b, chunk=2) == pytest.approx(vertex_errors(a, b, chunk=100))


def test_bundle_residual_skips_missing():
    layout = BundleLayout.from_vertices(["a", "b"], [0, 2])
    pred = np.zeros((1, 3, 3))
    markers = np.array([[[0.0, 0.0, 0.2], [np.nan, np.nan, np.nan]]])
    r = bundle_residual(layout, pred, markers)
    assert r["max"] == pytest.approx(2.0) and r["mean"] == pytest.approx(2.0)
    markers[0, 1] = [0.0, 0.1, 0.0]
    r = bundle_residual(layout, pred, markers)
    assert r["max"] == pytest.approx(2.0) and r["mean"] == pytest.approx(1.5)
    assert np.isnan(bundle_residual(layout, pred, np.full((1, 2, 3), np.nan))["max"])
    with pytest.raises(ValueError, match="markers"):
        bundle_residual(layout, pred, np.zeros((2, 2, 3)))


def test_jitter_of_constant_velocity_is_zero_and_of_a_kink_is_known():
    t = np.arange(6, dtype=float)
    v = np.zeros((6, 2, 3))
    v[:, :, 0] = 0.1 * t[:, None]  # uniform motion: no second difference
    assert jitter(v) == pytest.approx(0.0)
    v[3, 0, 1] = 0.1  # one vertex jumps 1 mm in one frame: second differences 1, -2, 1 mm
    expected = (1 + 2 + 1) / (4 * 2)
    assert jitter(v) == pytest.approx(expected)
    assert jitter(v, chunk=1) == pytest.approx(expected)
    assert jitter(v, region=1) == pytest.approx(4 / 4)
    with pytest.raises(ValueError, match="3 consecutive frames"):
        jitter(v[:2])


def test_format_table():
    rows = [{"take": "S07-001", "method": "LGI", "mean": 0.12345, "n": 3},
            {"take": "S07-001", "method": "a|b", "mean": float("nan")}]
    text = format_table(rows, ["take", ("method", "Method"), ("mean", "mean (mm)"), "n"])
    lines = text.splitlines()
    assert lines[0] == "| take | Method | mean (mm) | n |"
    assert lines[1] == "|---|---|---|---|"
    assert lines[2] == "| S07-001 | LGI | 0.123 | 3 |"
    assert lines[3] == "| S07-001 | a\\|b | nan |  |"
    with pytest.raises(ValueError):
        format_table(rows, [])


# A unit square in the z = 0 plane, split into two triangles that both face +z.
SQUARE = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
SQUARE_TRIS = np.array([[0, 1, 2], [0, 2, 3]])


def test_triangle_normals_follow_the_winding():
    normals = triangle_normals(SQUARE, SQUARE_TRIS)
    assert np.allclose(normals, [[0, 0, 1], [0, 0, 1]])
    assert np.allclose(triangle_normals(SQUARE, SQUARE_TRIS[:, ::-1]), [[0, 0, -1], [0, 0, -1]])


def test_folded_triangles_flags_a_vertex_pushed_through_its_opposite_edge():
    frames = np.stack([SQUARE, SQUARE, SQUARE])
    frames[1, 1] = [1.0, 0.0, 0.9]       # lifted out of the plane, not folded
    frames[2, 1] = [0.8, 1.5, 0.0]       # pushed across the 0-2 diagonal: triangle 0 faces -z
    folded = folded_triangles(frames, SQUARE, SQUARE_TRIS)
    assert folded.tolist() == [[False, False], [False, False], [True, False]]
    degenerate = SQUARE.copy()
    degenerate[3] = degenerate[2]        # triangle 1 has no area on the rest mesh: never folded
    assert not folded_triangles(frames, degenerate, SQUARE_TRIS)[:, 1].any()
    assert folded_triangles(frames, SQUARE, SQUARE_TRIS, chunk=1).tolist() == folded.tolist()
    with pytest.raises(ValueError, match="neutral"):
        folded_triangles(frames, SQUARE[:3], SQUARE_TRIS)
    with pytest.raises(ValueError, match="triangles"):
        folded_triangles(frames, SQUARE, np.array([[0, 1, 2, 3]]))
    with pytest.raises(ValueError, match="outside"):
        folded_triangles(frames, SQUARE, np.array([[0, 1, 4]]))


def test_never_flipped_triangles_leaves_out_what_any_shape_folds():
    shapes = np.zeros((3, 4, 3))
    shapes[1, 1, 2] = 0.5                      # lifts a corner: no fold
    shapes[2, 3] = [1.5, -0.2, 0.0]            # vertex 3 across the 0-2 diagonal: triangle 1 folds
    assert never_flipped_triangles(SQUARE, shapes, SQUARE_TRIS).tolist() == [True, False]
    assert never_flipped_triangles(SQUARE, shapes[:2], SQUARE_TRIS).tolist() == [True, True]
    assert never_flipped_triangles(SQUARE, shapes, SQUARE_TRIS, chunk=1).tolist() == [True, False]


def test_motion_statistics_of_known_steps_skips_missing_and_pools_windows():
    x = np.zeros((4, 2, 3))
    x[:, 0, 0] = [0.0, 0.1, 0.3, 0.6]          # steps 1, 2, 3 mm; second differences 1, 1 mm
    x[:, 1, 1] = [0.0, 0.0, 0.0, 0.0]          # still
    stats = motion_statistics(x)
    assert stats["max_step"] == pytest.approx(3.0)
    assert stats["mean_step"] == pytest.approx((1 + 2 + 3) / 6)
    assert stats["mean_acceleration"] == pytest.approx((1 + 1) / 4)
    assert stats["max_acceleration"] == pytest.approx(1.0)
    gap = x.copy()
    gap[2, 1] = np.nan                          # the still point is missing in frame 2: its steps 1-2, 2-3 drop
    stats = motion_statistics(gap)
    assert stats["mean_step"] == pytest.approx((1 + 2 + 3) / 4)
    assert stats["mean_acceleration"] == pytest.approx(2 / 2)
    # Two windows: no step across their boundary (a 10 mm jump between them is not counted).
    second = x[:2] + 1.0
    pooled = motion_statistics([x, second])
    assert pooled["max_step"] == pytest.approx(3.0)
    assert pooled["mean_step"] == pytest.approx((1 + 2 + 3 + 1) / 8)
    assert pooled["mean_acceleration"] == pytest.approx(2 / 4)   # the 2-frame window has no second difference
    assert np.isnan(motion_statistics(x[:1])["max_step"])
    assert motion_statistics(x, units_per_mm=1.0)["max_step"] == pytest.approx(0.3)


def test_dominated_vertices_finds_the_region_one_shape_moves_most():
    shapes = np.zeros((3, 5, 3))
    shapes[0, [0, 1], 2] = [0.5, 0.2]          # the selected shape moves vertices 0 and 1
    shapes[1, 1, 0] = 0.3                      # another moves vertex 1 further
    shapes[2, 2, 1] = 0.05                     # a third moves vertex 2 a little
    shapes[0, 2, 1] = 0.04                     # ... more than the selected shape does
    shapes[0, 3, 0] = 0.01                     # the selected shape alone, but below the threshold
    assert dominated_vertices(shapes, [0], min_displacement=0.02).tolist() == [0]
    assert dominated_vertices(shapes, [0, 1], min_displacement=0.02).tolist() == [0, 1]
    assert dominated_vertices(shapes, [0], min_displacement=0.005).tolist() == [0, 3]
    assert dominated_vertices(shapes, [0], min_displacement=0.02, dominance=0.5).tolist() == [0, 1, 2]
    with pytest.raises(ValueError, match="selected"):
        dominated_vertices(shapes, [3], min_displacement=0.02)


def test_temporal_filter_estimates_gaps_and_ends_with_growing_variance():
    # The solve's marker filter (fallback/temporal.py), whose gap estimates the fit fills occlusions
    # with: one marker moving at constant velocity 1 cm/s with 0.01 cm noise, missing in frames 0-4
    # (before it is first seen), 20-29 (an occlusion) and 55-59 (after it is last seen).
    from lgi_gpu.fallback.temporal import filter_markers

    fps, n = 30.0, 60
    t = np.arange(n) / fps
    clean = np.zeros((n, 1, 3))
    clean[:, 0, 0] = t
    noisy = clean + np.random.default_rng(3).normal(scale=0.01, size=clean.shape)
    missing = np.zeros(n, dtype=bool)
    missing[[*range(0, 5), *range(20, 30), *range(55, 60)]] = True
    noisy[missing] = np.nan
    out = filter_markers(noisy, np.full(3, 0.01 ** 2), fps)
    assert np.isnan(out.markers[missing]).all() and np.isfinite(out.markers[~missing]).all()
    assert np.isfinite(out.estimated).all() and np.isfinite(out.frame_variance).all()
    assert np.array_equal(out.estimated[~missing], out.markers[~missing])
    # Across the occlusion the estimate follows the line: within a few noise deviations (the smoother
    # interpolates the velocity measured on both sides; a held last position would be 0.3 cm off).
    gap = slice(20, 30)
    assert np.abs(out.estimated[gap, 0, 0] - clean[gap, 0, 0]).max() < 0.03
    # Its uncertainty grows toward the middle of the gap and is larger there than where observed.
    std = np.sqrt(out.frame_variance[:, 0, 0])
    assert std[gap].argmax() in (4, 5)
    assert std[gap].min() > std[10]
    # Before the first and after the last sample the estimate is the line extended, less sure the
    # farther it reaches (a held position would be 0.17 cm off five frames out).
    ends = np.r_[0:5, 55:60]
    assert np.abs(out.estimated[ends, 0, 0] - clean[ends, 0, 0]).max() < 0.05
    assert np.all(np.diff(std[:6]) < 0) and np.all(np.diff(std[54:]) > 0)


def test_temporal_filter_gives_no_variance_where_its_recursion_rounds_below_zero():
    # Seen once, then missing for four frames: the velocity is still vague across the gap and the
    # smoother's covariance recursion (a difference of large numbers) rounds the variance of the last
    # gap frame below zero at the smallest motion density (measured: -7.5e-5 at frame 4).
    from lgi_gpu.fallback.temporal import filter_markers, smooth_chains

    fps, n = 30.0, 20
    z = np.cumsum(np.random.default_rng(0).normal(scale=0.01, size=(n, 1)), axis=0)
    z[1:5] = np.nan
    _, raw_variance, _ = smooth_chains(z, np.array([0.025 ** 2]), np.array([0.1]), 1.0 / fps)
    assert raw_variance[4, 0] <= 0          # the rounding the filter guards against
    markers = np.zeros((n, 1, 3))
    markers[:, 0, :] = z
    out = filter_markers(markers, np.full(3, 0.025 ** 2), fps, motion_grid=np.array([0.1]))
    assert np.isnan(out.frame_variance[4, 0]).all()           # no variance: the fit will not fill it
    keep = np.ones(n, dtype=bool)
    keep[4] = False
    assert np.all(out.frame_variance[keep] > 0)


def test_fold_counts_and_the_largest_residual_per_frame(small_index):
    """lgi report's per-frame columns: a frame with one vertex pushed through the surface folds the
    triangles around it, the neutral none; the largest residual is the marker moved farthest."""
    from lgi_gpu.evaluation.metrics import fold_counts, never_flipped_triangles
    from lgi_gpu.viz import methods

    neutral = small_index.neutral.astype(np.float64)
    counted = never_flipped_triangles(neutral, small_index.shapes[1:], small_index.triangles)
    pushed = neutral.copy()
    vertex = int(small_index.triangles[len(small_index.triangles) // 2, 0])
    normal = np.cross(*(neutral[small_index.triangles[len(small_index.triangles) // 2, 1:]] - neutral[vertex]))
    around = np.flatnonzero((small_index.triangles == vertex).any(axis=1) & counted)
    pushed[vertex] -= 50.0 * normal / np.linalg.norm(normal) * np.linalg.norm(np.ptp(neutral, axis=0))
    folds = fold_counts(np.stack([neutral, pushed]), neutral, small_index.triangles, counted)
    assert folds[0] == 0 and 0 < folds[1] <= around.size

    layout = methods.index_layout(small_index)
    markers = np.repeat(layout.positions(neutral)[None], 3, axis=0)
    markers[1, 2] += [0.0, 0.0, 0.3]          # 3 mm (centimetre data)
    markers[1, 4] += [0.1, 0.0, 0.0]
    markers[2] = np.nan                       # no marker present: no residual to report
    residual = bundle_residual(layout, np.stack([neutral] * 3), markers)["frame_max"]
    np.testing.assert_allclose(residual[:2], [0.0, 3.0], atol=1e-5)
    assert np.isnan(residual[2])
