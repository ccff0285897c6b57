"""Tests of the NumPy stitching weights (lgi_gpu.fallback.stitching)."""

from __future__ import annotations

import os

import numpy as np
import pytest
import scipy.sparse as sp

from lgi_gpu.core.model import BundleLayout, Dataset
from lgi_gpu.fallback import sibson
from lgi_gpu.fallback import stitching as st


def dense(offsets, ids, weights, n_cols):
    """CSR rows -> (rows, n_cols) dense array (duplicate ids summed)."""
    out = np.zeros((len(offsets) - 1, n_cols))
    np.add.at(out, (np.repeat(np.arange(len(offsets) - 1), np.diff(offsets)), ids), weights)
    return out


def grid_mesh(n=31, hole=None):
    """Unit-square grid of n x n vertices, triangulated; ``hole`` = (x0, x1, y0, y1) drops the
    triangles whose centroid lies inside, leaving no edge across it."""
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    vertices = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    triangles = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    if hole is not None:
        centre = vertices[triangles].mean(axis=1)
        x0, x1, y0, y1 = hole
        inside = (centre[:, 0] > x0) & (centre[:, 0] < x1) & (centre[:, 1] > y0) & (centre[:, 1] < y1)
        triangles = triangles[~inside]
    return vertices, triangles


def grid_dataset(vertices, triangles):
    """A Dataset whose uv is the grid's xy (one chart, no seams) and one dummy shape."""
    return Dataset(vertices, triangles, vertices[:, :2], triangles, np.zeros((1, len(vertices), 3)), ("dummy",))


def nearest_vertex(vertices, point):
    return int(np.argmin(np.linalg.norm(vertices[:, :2] - np.asarray(point), axis=1)))


# ------------------------------------------------------------------------------------------
# Sibson coordinates, hand-checkable
# ------------------------------------------------------------------------------------------

def test_two_sites_bisector_gets_half():
    sites = [[0.25, 0.5], [0.75, 0.5]]
    offsets, ids, w = st.sibson_weights(sites, [[0.5, 0.5], [0.5, 0.1], [0.5, 0.9]])
    np.testing.assert_allclose(dense(offsets, ids, w, 2), 0.5, atol=1e-14)


def test_two_sites_hand_computed_areas():
    # Box (-1,-1)-(2,1), sites at x=0 and x=1, query at x=0.25: q's new cell is the strip
    # 0.125 <= x <= 0.625; it steals 0.375 x 2 from site 0 and 0.125 x 2 from site 1.
    offsets, ids, w = st.sibson_weights([[0.0, 0.0], [1.0, 0.0]], [[0.25, 0.0]], domain=(-1, -1, 2, 1))
    np.testing.assert_allclose(dense(offsets, ids, w, 2), [[0.75, 0.25]], atol=1e-14)


def test_query_on_site_gets_one():
    rng = np.random.default_rng(1)
    sites = rng.random((12, 2))
    offsets, ids, w = st.sibson_weights(sites, sites[[3, 7]])
    np.testing.assert_array_equal(dense(offsets, ids, w, 12), np.eye(12)[[3, 7]])


def test_symmetric_configurations():
    # Centroid of an equilateral triangle: 1/3 each (q's new cell is bounded, so the box is moot).
    angles = np.pi / 2 + 2 * np.pi * np.arange(3) / 3
    tri = 0.5 + 0.3 * np.stack([np.cos(angles), np.sin(angles)], 1)
    offsets, ids, w = st.sibson_weights(tri, [[0.5, 0.5]])
    np.testing.assert_allclose(dense(offsets, ids, w, 3), 1 / 3, atol=1e-12)
    # Centre of a square (cocircular sites, a degenerate Delaunay): 1/4 each.
    square = [[0.2, 0.2], [0.8, 0.2], [0.8, 0.8], [0.2, 0.8]]
    offsets, ids, w = st.sibson_weights(square, [[0.5, 0.5]])
    np.testing.assert_allclose(dense(offsets, ids, w, 4), 0.25, atol=1e-12)
    # Square with a centre site, query halfway from the centre to the middle of the right edge:
    # the mirror symmetry y -> 1 - y gives equal weights to the two right corners.
    five = np.array(square + [[0.5, 0.5]])
    offsets, ids, w = st.sibson_weights(five, [[0.65, 0.5]], domain=(-10, -10, 11, 11))
    row = dense(offsets, ids, w, 5)[0]
    assert row[1] == pytest.approx(row[2], abs=1e-12)
    assert row[0] == pytest.approx(row[3], abs=1e-12)
    np.testing.assert_allclose(row @ five, [0.65, 0.5], atol=1e-12)


def test_collinear_and_single_sites():
    # Delaunay fails on collinear sites; the all-pairs fallback still gives the exact cells.
    sites = [[0.1, 0.5], [0.5, 0.5], [0.9, 0.5]]
    # On the line every cell is a strip and the stolen areas are 1-D: [0.2, 0.3] | [0.3, 0.4], etc.
    offsets, ids, w = st.sibson_weights(sites, [[0.3, 0.5], [0.7, 0.5], [0.2, 0.5]], domain=(0, 0, 1, 1))
    expect = [[0.5, 0.5, 0], [0, 0.5, 0.5], [0.75, 0.25, 0]]
    np.testing.assert_allclose(dense(offsets, ids, w, 3), expect, atol=1e-14)
    offsets, ids, w = st.sibson_weights([[0.5, 0.5]], [[0.1, 0.9]])
    np.testing.assert_array_equal(w, [1.0])


def test_linear_precision_random():
    # Sibson coordinates reproduce linear functions: sum_i w_i s_i == q wherever q's new cell
    # stays inside the domain (true for q inside the sites' hull and a big enough box).
    rng = np.random.default_rng(0)
    corners = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
    sites = np.concatenate([corners, rng.random((60, 2))])
    queries = 0.05 + 0.9 * rng.random((500, 2))
    offsets, ids, w = st.sibson_weights(sites, queries, domain=(-100, -100, 101, 101))
    weights = dense(offsets, ids, w, len(sites))
    assert np.all(weights >= 0)
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-13)
    np.testing.assert_allclose(weights @ sites, queries, atol=1e-11)


def test_candidates_nonnegative_normalised():
    rng = np.random.default_rng(2)
    sites = rng.random((30, 2))
    queries = rng.random((200, 2))
    rows = [rng.choice(30, size=rng.integers(1, 8), replace=False) for _ in range(200)]
    offsets = np.concatenate([[0], np.cumsum([len(r) for r in rows])])
    ids_in = np.concatenate(rows)
    offsets_out, ids, w = st.sibson_weights(sites, queries, (offsets, ids_in))
    np.testing.assert_array_equal(offsets_out, offsets)
    np.testing.assert_array_equal(ids, ids_in)
    assert np.all(np.isfinite(w)) and np.all(w >= 0)
    np.testing.assert_allclose(np.add.reduceat(w, offsets[:-1]), 1.0, atol=1e-13)


def test_candidate_restriction_and_degenerate_fallback():
    sites = [[0.2, 0.5], [0.8, 0.5]]
    # Restricted to site 0 only: all the weight goes there.
    _, ids, w = st.sibson_weights(sites, [[0.55, 0.5]], ([0, 1], [0]))
    np.testing.assert_array_equal(w, [1.0])
    # q = (0.1, 0.5) steals nothing from site 1's cell (x > 0.5): the row falls back to its first
    # candidate.
    _, ids, w = st.sibson_weights(sites, [[0.1, 0.5]], ([0, 2], [1, 0]))
    np.testing.assert_array_equal(ids, [1, 0])
    np.testing.assert_array_equal(w, [0.0, 1.0])
    _, ids, w = st.sibson_weights(sites, [[0.1, 0.5]], ([0, 1], [1]))
    np.testing.assert_array_equal(w, [1.0])


# ------------------------------------------------------------------------------------------
# Geodesics and the geodesic Voronoi diagram
# ------------------------------------------------------------------------------------------

# ------------------------------------------------------------------------------------------
# Sibson cells clipped to a UV chart
# ------------------------------------------------------------------------------------------

def holed_chart(hole=(0.3, 0.7, 0.4, 0.6)):
    """(T, 3, 2) uv triangles of the unit square's grid without a rectangular hole."""
    vertices, triangles = grid_mesh(11, hole=hole)
    return vertices[triangles][..., :2]


def test_chart_clip_matches_polygon_intersection():
    # Each weight is the stolen polygon's area inside the chart, normalised: against Shapely's own
    # intersection of the stolen polygon (cell of s, on q's side of their bisector) with the chart.
    import shapely

    rng = np.random.default_rng(5)
    sites, queries = rng.random((25, 2)), rng.random((40, 2))
    domain = (-0.1, -0.1, 1.1, 1.1)
    chart = st.uv_chart(holed_chart())
    offsets, ids, w = st.sibson_weights(sites, queries, domain=domain, chart=chart)
    cells = sibson.voronoi_cells(sites, domain)
    row = np.repeat(np.arange(len(queries)), np.diff(offsets))
    want = np.empty(ids.size)
    for k, (q, i) in enumerate(zip(queries[row], ids)):
        normal = (sites[i] - q) / np.linalg.norm(sites[i] - q)
        along = np.array([-normal[1], normal[0]]) * 10.0  # the side: a 20 x 10 rectangle off the bisector
        mid = 0.5 * (q + sites[i])
        side = shapely.Polygon([mid + along, mid + along - 10 * normal, mid - along - 10 * normal, mid - along])
        want[k] = shapely.intersection(shapely.intersection(shapely.Polygon(cells[i]), side), chart).area
    total = np.bincount(row, weights=want)
    # Float64 areas of polygons of area ~0.01 summed from a few edges: 1e-12 leaves room for rounding.
    np.testing.assert_allclose(w, want / total[row], rtol=0, atol=1e-12)
    assert np.any((w == 0) & (want == 0) & (st.sibson_weights(sites, queries, domain=domain)[2] > 0.01)), \
        "no weight the hole swallows: the test would not see a missing clip"


def test_chart_covering_the_box_changes_nothing():
    rng = np.random.default_rng(6)
    sites, queries = rng.random((30, 2)), rng.random((50, 2))
    domain = (-0.1, -0.1, 1.1, 1.1)
    box = np.array([[[-0.1, -0.1], [1.1, -0.1], [1.1, 1.1]], [[-0.1, -0.1], [1.1, 1.1], [-0.1, 1.1]]])
    plain = st.sibson_weights(sites, queries, domain=domain)[2]
    clipped = st.sibson_weights(sites, queries, domain=domain, chart=st.uv_chart(box))[2]
    np.testing.assert_allclose(clipped, plain, rtol=0, atol=1e-12)


def test_stitching_clips_to_its_chart_by_default():
    vertices, triangles = grid_mesh(21, hole=(0.3, 0.7, 0.45, 0.55))
    dataset = grid_dataset(vertices, triangles)
    layout = BundleLayout.from_vertices([f"b{k}" for k in range(6)], [nearest_vertex(vertices, p) for p in
                                        ([0.2, 0.2], [0.5, 0.3], [0.8, 0.2], [0.2, 0.8], [0.5, 0.7], [0.8, 0.8])])
    clipped = st.StitchingData.build(dataset, layout)
    boxed = st.StitchingData.build(dataset, layout, distances=clipped.distances, clip_to_chart=False)
    assert clipped.chart is not None and boxed.chart is None
    assert abs(clipped.chart.area - (1.0 - 0.4 * 0.1)) < 1e-9  # the unit square less the hole's triangles
    a, b = dense(*clipped.weights(), 6), dense(*boxed.weights(), 6)
    assert np.abs(a - b).max() > 0.01  # the hole's and the border's neighbourhoods differ
    np.testing.assert_allclose(a.sum(axis=1), 1.0, atol=1e-12)


def test_clipping_a_polygon_without_its_padding_gives_the_same_area():
    """sibson_weights clips each cell with only its own vertices (polygon_sizes): the padded and
    the trimmed polygon must clip to the same area, whatever the half-plane."""
    rng = np.random.default_rng(5)
    polygons, sizes = [], []
    for n in rng.integers(3, 10, size=300):
        angles = np.sort(rng.uniform(0, 2 * np.pi, n))
        ring = rng.uniform(-1, 1, 2) + rng.uniform(0.2, 2) * np.stack([np.cos(angles), np.sin(angles)], 1)
        polygons.append(np.concatenate([ring, np.repeat(ring[-1:], 12 - n, axis=0)]))  # padded to 12
        sizes.append(n)
    polygons = np.stack(polygons)
    polygons[0] = 0.0  # an empty cell (all zeros) has no vertex before its padding but one point
    sizes[0] = 1
    np.testing.assert_array_equal(sibson.polygon_sizes(polygons), sizes)
    normal, point = rng.normal(size=(300, 2)), rng.uniform(-1.5, 1.5, (300, 2))
    padded = sibson.clipped_area(polygons, normal, point)
    trimmed = np.array([sibson.clipped_area(polygons[k:k + 1, :n], normal[k:k + 1], point[k:k + 1])[0]
                        for k, n in enumerate(sizes)])
    np.testing.assert_allclose(trimmed, padded, rtol=0, atol=1e-14)
    assert 50 < np.count_nonzero(padded > 1e-3) < 290  # the clips cut: neither all kept nor all gone


def test_present_diagram_is_the_diagram_of_the_present_bundles():
    """present_diagram re-assigns only the vertices of missing bundles: it must equal the geodesic
    Voronoi diagram computed afresh over the present ones (a hole and an unreachable island too)."""
    vertices, triangles = grid_mesh(21, hole=(0.3, 0.7, 0.3, 0.7))
    island = np.array([[2.0, 2.0, 0.0], [2.1, 2.0, 0.0], [2.0, 2.1, 0.0]])  # no bundle reaches it
    triangles = np.concatenate([triangles, [[len(vertices), len(vertices) + 1, len(vertices) + 2]]])
    vertices = np.concatenate([vertices, island])
    dataset = grid_dataset(vertices, triangles)
    rng = np.random.default_rng(8)
    spots = rng.uniform(0.05, 0.95, (12, 2))
    spots = spots[~((np.abs(spots - 0.5) < 0.25).all(axis=1))]
    corners = [triangles[np.argmin(np.linalg.norm(vertices[triangles].mean(1)[:, :2] - p, axis=1))] for p in spots]
    layout = BundleLayout(tuple(f"b{k}" for k in range(len(corners))), np.array(corners),
                          np.tile([0.5, 0.3, 0.2], (len(corners), 1)))
    data = st.StitchingData.build(dataset, layout)
    assert np.all(data.owner[-3:] == -1)  # the island has no owner in the full diagram
    for n_missing in (1, 2, 4):
        present = np.ones(layout.n_bundles, dtype=bool)
        present[rng.choice(layout.n_bundles, n_missing, replace=False)] = False
        live = np.flatnonzero(present)
        owner, (offsets, neighbours), lost = data.present_diagram(live)
        want_owner, (want_offsets, want_neighbours) = st.geodesic_voronoi(data.distances[live], triangles)
        np.testing.assert_array_equal(lost, want_owner < 0)
        np.testing.assert_array_equal(owner[~lost], want_owner[~lost])
        np.testing.assert_array_equal(offsets, want_offsets)
        np.testing.assert_array_equal(neighbours, want_neighbours)
        assert np.any(np.isin(data.owner, np.flatnonzero(~present)))  # some vertices did move


def test_geodesic_distances_flat_grid():
    # Heat method on a 31 x 31 unit grid (spacing h = 1/30): within 2h of Euclidean distance.
    vertices, triangles = grid_mesh(31)
    sources = [nearest_vertex(vertices, p) for p in [(0.5, 0.5), (0, 0), (0.7, 0.2)]]
    distances = st.geodesic_distances(vertices, triangles, sources)
    euclid = np.linalg.norm(vertices[None, :, :] - vertices[sources][:, None, :], axis=2)
    assert distances.shape == (3, len(vertices)) and distances.dtype == np.float64
    assert np.abs(distances - euclid).max() < 2 / 30
    assert np.abs(distances - euclid).mean() < 0.5 / 30


def test_geodesic_unreferenced_and_disconnected():
    vertices, triangles = grid_mesh(11)
    far = vertices + [5.0, 0, 0]
    lonely = [[9.0, 9.0, 9.0]]
    both = np.concatenate([vertices, far, lonely])
    tris = np.concatenate([triangles, triangles + len(vertices)])
    distances = st.geodesic_distances(both, tris, [0, len(vertices)])
    n = len(vertices)
    assert np.all(np.isfinite(distances[0, :n])) and np.all(np.isinf(distances[0, n:]))
    assert np.all(np.isfinite(distances[1, n:2 * n])) and np.all(np.isinf(distances[1, :n]))
    assert np.isinf(distances[:, -1]).all()
    owner, (offsets, neighbours) = st.geodesic_voronoi(distances, tris)
    assert owner[-1] == -1 and np.all(owner[:n] == 0) and np.all(owner[n:2 * n] == 1)
    assert neighbours.size == 0


def test_voronoi_adjacency_does_not_cross_hole():
    # A mouth-like hole across the middle; bundles above and below it and at both ends.
    vertices, triangles = grid_mesh(31, hole=(0.2, 0.8, 0.45, 0.55))
    points = {"up": (0.5, 0.65), "down": (0.5, 0.35), "left": (0.08, 0.5), "right": (0.92, 0.5)}
    sources = [nearest_vertex(vertices, p) for p in points.values()]
    distances = st.geodesic_distances(vertices, triangles, sources)
    owner, (offsets, neighbours) = st.geodesic_voronoi(distances, triangles)
    adjacency = {i: set(neighbours[offsets[i]:offsets[i + 1]].tolist()) for i in range(4)}
    up, down, left, right = range(4)
    assert down not in adjacency[up] and up not in adjacency[down]
    assert adjacency[up] == {left, right} and adjacency[left] == {up, down}
    # CSR properties: symmetric, sorted, no self loops.
    for i in range(4):
        row = neighbours[offsets[i]:offsets[i + 1]]
        assert np.all(np.diff(row) > 0) and i not in row
        assert all(i in adjacency[j] for j in row)

    # The stitching weights: a vertex just above the hole takes nothing from the lower bundle,
    # although in UV (no hole there) its natural-neighbour cell would reach it.
    dataset = grid_dataset(vertices, triangles)
    layout = BundleLayout.from_vertices(list(points), sources)
    offsets, ids, w = st.natural_neighbour_weights(dataset, layout)
    weights = dense(offsets, ids, w, 4)
    above = (vertices[:, 1] > 0.55) & (vertices[:, 0] > 0.3) & (vertices[:, 0] < 0.7)
    below = (vertices[:, 1] < 0.45) & (vertices[:, 0] > 0.3) & (vertices[:, 0] < 0.7)
    assert np.all(weights[above, down] == 0) and np.all(weights[below, up] == 0)
    unrestricted = dense(*st.sibson_weights(vertices[sources, :2], vertices[above, :2]), 4)
    assert unrestricted[:, down].max() > 0.05  # the restriction is what keeps the lips apart


# ------------------------------------------------------------------------------------------
# Mesh weights: pinning, missing bundles, unreferenced vertices
# ------------------------------------------------------------------------------------------

def _small_layout(vertices, triangles):
    """Bundles: one inside a triangle, one on an edge, three on vertices."""
    t_in = int(np.argmin(np.linalg.norm(vertices[triangles].mean(1)[:, :2] - [0.3, 0.3], axis=1)))
    t_edge = int(np.argmin(np.linalg.norm(vertices[triangles].mean(1)[:, :2] - [0.7, 0.7], axis=1)))
    on_vertex = [nearest_vertex(vertices, p) for p in [(0.1, 0.9), (0.9, 0.1), (0.5, 0.5)]]
    tris = np.array([triangles[t_in], triangles[t_edge]] + [[v, v, v] for v in on_vertex])
    bary = np.array([[0.2, 0.3, 0.5], [0.5, 0.5, 0.0]] + [[1.0, 0, 0]] * 3)
    return BundleLayout(tuple("abcde"), tris, bary)


def test_pinning_and_rows():
    vertices, triangles = grid_mesh(21)
    dataset = grid_dataset(vertices, triangles)
    layout = _small_layout(vertices, triangles)
    layout.check_against(dataset)
    offsets, ids, w = st.natural_neighbour_weights(dataset, layout)
    weights = dense(offsets, ids, w, layout.n_bundles)
    assert np.all(np.isfinite(w)) and np.all(w > 0)
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-13)
    for j in range(layout.n_bundles):
        for vertex, b in zip(layout.triangles[j], layout.barycentric[j]):
            if b > 0:
                assert weights[vertex, j] == 1.0
    # The blended surface passes through each bundle: its pinned corners carry only it.
    assert weights[layout.triangles[1, 2], 1] < 1.0  # the edge bundle's third corner is free


def test_missing_bundles():
    vertices, triangles = grid_mesh(21)
    dataset = grid_dataset(vertices, triangles)
    layout = _small_layout(vertices, triangles)
    data = st.StitchingData.build(dataset, layout)
    present = np.array([True, False, True, False, True])
    offsets, ids, w = data.weights(present)
    weights = dense(offsets, ids, w, layout.n_bundles)
    assert set(np.unique(ids).tolist()) <= {0, 2, 4}
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-13)
    assert weights[layout.triangles[0, 0], 0] == 1.0  # present bundles stay pinned
    # Same as a layout holding only the present bundles.
    sub = BundleLayout(tuple("ace"), layout.triangles[present], layout.barycentric[present])
    offsets2, ids2, w2 = st.natural_neighbour_weights(dataset, sub, data.distances[present])
    np.testing.assert_allclose(weights[:, present], dense(offsets2, ids2, w2, 3), atol=1e-14)
    # The cached-distance path matches the full one.
    full = st.natural_neighbour_weights(dataset, layout, present=present)
    np.testing.assert_allclose(dense(*full, 5), weights, atol=1e-12)


def test_unreferenced_vertex_takes_nearest_bundle():
    vertices, triangles = grid_mesh(11)
    extra = np.array([[0.95, 0.05, 0.3]])  # near the bundle at (0.9, 0.1)
    vertices = np.concatenate([vertices, extra])
    dataset = grid_dataset(vertices, triangles)
    sources = [nearest_vertex(vertices[:-1], p) for p in [(0.1, 0.1), (0.9, 0.1), (0.5, 0.9)]]
    layout = BundleLayout.from_vertices("abc", sources)
    offsets, ids, w = st.natural_neighbour_weights(dataset, layout)
    assert np.all(np.isfinite(w))
    last = slice(offsets[-2], offsets[-1])
    np.testing.assert_array_equal(ids[last], [1])
    np.testing.assert_array_equal(w[last], [1.0])


# ------------------------------------------------------------------------------------------
# The ICT face
# ------------------------------------------------------------------------------------------

def _ict_path():
    for path in ["/work/main/lgi_gpu/data/ict_face.npz", "/work/shared/data/ict_facekit/ict_face.npz"]:
        if os.path.exists(path):
            return path
    return None


def farthest_points(points, count):
    chosen = [0]
    gap = np.linalg.norm(points - points[0], axis=1)
    for _ in range(count - 1):
        chosen.append(int(np.argmax(gap)))
        gap = np.minimum(gap, np.linalg.norm(points - points[chosen[-1]], axis=1))
    return np.array(chosen)


@pytest.fixture(scope="module")
def ict():
    path = _ict_path()
    if path is None:
        pytest.skip("the ICT face data is not available")
    data = np.load(path)
    neutral = data["neutral"]
    dataset = Dataset(neutral, data["faces"], data["uv"], data["face_uv"], np.zeros((1,) + neutral.shape),
                      ("dummy",), marker_region=int(data["narrow_face_vertex_count"]))
    vertices = farthest_points(neutral[:6706].astype(np.float64), 150)
    layout = BundleLayout.from_vertices([f"b{k}" for k in range(150)], vertices)
    stitching = st.StitchingData.build(dataset, layout)
    return dataset, layout, stitching


def test_ict_weights(ict):
    """The full weights of the ICT face (their time: perf/bench_unit_timings.py)."""
    dataset, layout, stitching = ict
    offsets, ids, w = stitching.weights()
    n = dataset.n_vertices
    assert offsets.shape == (n + 1,) and np.all(np.diff(offsets) >= 1)  # every vertex covered
    assert np.all(np.isfinite(w)) and np.all(w > 0)
    np.testing.assert_allclose(np.add.reduceat(w, offsets[:-1]), 1.0, atol=1e-12)
    # No reaching across the mouth or eyelids: a bundle weighting a vertex is never much
    # further (geodesically) than the vertex's own bundle plus the bundle spacing. Across
    # the mouth the geodesic detour around the corners breaks this (unrestricted Sibson in UV
    # gives ratios near 3 there; the restricted weights stay under 2).
    row = np.repeat(np.arange(n), np.diff(offsets))
    dominant = layout.triangles[:, 0]
    between = stitching.distances[:, dominant]
    np.fill_diagonal(between, np.inf)
    spacing = np.median(between.min(axis=1))
    d_weight = stitching.distances[ids, row]
    d_owner = stitching.distances[stitching.owner[row], row]
    assert np.max(d_weight / (d_owner + spacing)) < 2.5
    # Neighbours: symmetric CSR, as bundle_neighbours gives it from cached distances.
    nb_off, nb = st.bundle_neighbours(dataset, layout, stitching.distances)
    np.testing.assert_array_equal(nb_off, stitching.adjacency[0])
    np.testing.assert_array_equal(nb, stitching.adjacency[1])
    pairs = {(i, int(j)) for i in range(layout.n_bundles) for j in nb[nb_off[i]:nb_off[i + 1]]}
    assert all((j, i) in pairs and i != j for i, j in pairs)


def test_ict_missing_bundles(ict):
    """Re-weighting with 10 bundles missing (its time: perf/bench_unit_timings.py)."""
    dataset, layout, stitching = ict
    present = np.ones(layout.n_bundles, dtype=bool)
    present[np.random.default_rng(3).choice(layout.n_bundles, 10, replace=False)] = False
    offsets, ids, w = stitching.weights(present)
    assert np.all(present[ids])
    assert np.all(np.isfinite(w)) and np.all(w > 0)
    np.testing.assert_allclose(np.add.reduceat(w, offsets[:-1]), 1.0, atol=1e-12)


def test_incremental_reweighting_equals_a_full_recompute(monkeypatch):
    """Missing markers: the incremental path (copy untouched rows) must equal recomputing all."""
    import lgi_gpu.fallback.stitching as stitching_module
    from lgi_gpu.fallback import reweighting

    dataset, layout = _ict_case_for_incremental()
    state = stitching_module.StitchingData.build(dataset, layout)
    rng = np.random.default_rng(11)
    masks = []
    for n_missing in (1, 3, 8, 15):
        mask = np.ones(layout.n_bundles, dtype=bool)
        mask[rng.choice(layout.n_bundles, n_missing, replace=False)] = False
        masks.append(mask)
    incremental = [state.weights(m) for m in masks]
    monkeypatch.setattr(reweighting, "INCREMENTAL_MIN_PRESENT", 1.01)  # force full recomputes
    fresh = stitching_module.StitchingData.build(dataset, layout, distances=state.distances)
    for mask, got in zip(masks, incremental):
        want = fresh.weights(mask)
        a = sp.csr_matrix((got[2], got[1], got[0]), shape=(dataset.n_vertices, layout.n_bundles)).toarray()
        b = sp.csr_matrix((want[2], want[1], want[0]), shape=(dataset.n_vertices, layout.n_bundles)).toarray()
        assert np.abs(a - b).max() <= 1e-12, f"{(~mask).sum()} missing: max difference {np.abs(a - b).max():.3g}"
        assert not a[:, ~mask].any()


def _ict_case_for_incremental():
    from lgi_gpu.datasets.ict import load_ict_face
    from lgi_gpu.datasets.layouts import default_layout

    face = load_ict_face()
    dataset = Dataset(neutral=face.neutral, faces=face.faces, uv=face.uv, face_uv=face.face_uv,
                      shapes=np.zeros((1, face.neutral.shape[0], 3), np.float32), names=("zero",),
                      marker_region=int(face.narrow_face_vertex_count))
    return dataset, default_layout(dataset)


def test_an_index_of_the_box_clipped_weights_is_refused(small_index, tmp_path):
    # Format 1 stitched with Sibson cells clipped to a box; its weights are not this version's.
    from lgi_gpu.core.index import IndexFileError, load_index, save_index

    path = save_index(small_index, tmp_path / "index.npz")
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    arrays["format_version"] = np.array(1)
    np.savez(path, **arrays)
    with pytest.raises(IndexFileError, match=r"format version 1; .* reads versions 2, 3: rebuild it with `lgi build`") as err:
        load_index(path)
    assert "\n" not in str(err.value)
