"""Index build stages on hand-checkable clouds (the NumPy oracle)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from lgi_gpu.fallback import index_build
from lgi_gpu.fallback.index_build import TetParams
from lgi_gpu.fallback.solve import barycentric_weights


def test_bundle_point_clouds_is_barycentric_position_on_each_shape():
    neutral = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    shapes = np.array([[[0.0, 0, 1], [0, 0, 1], [0, 0, 1]], [[1.0, 0, 0], [0, 0, 0], [0, 0, 0]]])
    points = index_build.bundle_point_clouds(shapes, np.array([[0, 1, 2]]), np.array([[0.5, 0.25, 0.25]]), neutral)
    assert points.shape == (3, 1, 3)
    np.testing.assert_allclose(points[0, 0], [0.25, 0.25, 0.0])
    np.testing.assert_allclose(points[1, 0], [0.25, 0.25, 1.0])
    np.testing.assert_allclose(points[2, 0], [0.75, 0.25, 0.0])  # half of vertex 0's displacement


def test_prune_drops_unmoving_and_duplicate_shapes_but_keeps_neighbour_ambiguity():
    # 2 bundles; bundle 1 is bundle 0's neighbour. Rows: neutral, then shapes.
    points = np.zeros((6, 2, 3))
    points[2, 0] = [1, 0, 0]          # moves bundle 0
    points[3, 0] = [1, 0, 0]          # duplicate of shape 2 at both bundles -> pruned
    points[4, 1] = [0, 1, 0]          # moves only the neighbour: same as neutral at bundle 0, kept
    # shape 1 (row 1) and shape 5 (row 5) move nothing -> pruned
    kept = index_build.prune_point_cloud(points, 0, np.array([1]), tolerance=1e-9)
    assert kept.tolist() == [0, 2, 4]


@pytest.mark.parametrize("rank", [0, 1, 2, 3])
def test_cloud_subspace_rank(rank):
    rng = np.random.default_rng(rank)
    basis = np.linalg.qr(rng.normal(size=(3, 3)))[0][:, :rank]
    cloud = np.array([1.0, 2.0, 3.0]) + rng.normal(size=(12, rank)) @ basis.T
    found, origin, projector, _ = index_build.cloud_subspace(cloud, 1e-6, 1e-12)
    assert found == rank
    projected = origin + (cloud - origin) @ projector.T
    np.testing.assert_allclose(projected, cloud, atol=1e-9)


def _contains(corners, points, tol=1e-9):
    ranks = np.full(len(corners), 3)
    matrices = index_build.simplex_barycentric_matrices(corners, ranks)
    ids = np.repeat(np.arange(len(corners)), len(points))
    w = barycentric_weights(np.tile(points, (len(corners), 1)), ids, corners, matrices)
    return (w.min(axis=1) >= -tol).reshape(len(corners), len(points))


def test_tetrahedralisation_covers_the_hull_and_every_point_is_a_vertex():
    rng = np.random.default_rng(1)
    cloud = np.concatenate([np.zeros((1, 3)), rng.normal(size=(60, 3))])
    result = index_build.tetrahedralise_cloud(cloud, TetParams(), 1e-9)
    assert result["rank"] == 3
    simplices = result["simplices"]
    assert set(np.unique(simplices)) == set(range(len(cloud)))
    # Random points inside the hull (convex combinations) are each inside some simplex.
    mix = rng.dirichlet(np.ones(len(cloud)) * 0.3, size=300)
    inside = _contains(cloud[simplices], mix @ cloud)
    assert inside.any(axis=0).all()
    # Non-manifold: the alternatives overlap, so many points lie in more than one simplex.
    assert np.mean(inside.sum(axis=0) > 1) > 0.5
    # Hull facets lie on the hull: every other point is on one side of each facet's plane.
    for facet in result["facets"][:20]:
        a, b, c = cloud[facet]
        normal = np.cross(b - a, c - a)
        side = (cloud - a) @ normal
        assert (side >= -1e-9).all() or (side <= 1e-9).all()


def test_small_cloud_gets_every_combination():
    rng = np.random.default_rng(2)
    cloud = rng.normal(size=(6, 3))
    result = index_build.tetrahedralise_cloud(cloud, TetParams(all_combinations_max_points=10, min_quality=0.0), 1e-9)
    got = {tuple(sorted(s)) for s in result["simplices"]}
    assert got == set(itertools.combinations(range(6), 4))


def test_coincident_points_each_get_their_own_simplices():
    rng = np.random.default_rng(3)
    cloud = rng.normal(size=(30, 3))
    cloud[7] = cloud[3]  # same position at this bundle (differs at a neighbour)
    result = index_build.tetrahedralise_cloud(cloud, TetParams(all_combinations_max_points=4), 1e-9)
    has = lambda p: np.any(result["simplices"] == p, axis=1)  # noqa: E731
    assert has(3).any() and has(7).any()
    assert not np.any(has(3) & has(7))  # never both: that simplex would be degenerate


def test_flat_cloud_gets_padded_triangles():
    rng = np.random.default_rng(4)
    cloud = np.zeros((25, 3))
    cloud[:, :2] = rng.normal(size=(25, 2))
    result = index_build.tetrahedralise_cloud(cloud, TetParams(), 1e-9)
    assert result["rank"] == 2
    s = result["simplices"]
    assert np.all(s[:, 3] == s[:, 2])  # padded by repeating the last id
    assert np.all(result["facets"][:, 2] == result["facets"][:, 1])  # hull edges, padded


def test_single_point_cloud():
    result = index_build.tetrahedralise_cloud(np.zeros((1, 3)), TetParams(), 1e-9)
    assert result["rank"] == 0 and result["simplices"].tolist() == [[0, 0, 0, 0]]


def test_barycentric_matrices_reproduce_points_and_project_for_lower_rank():
    rng = np.random.default_rng(5)
    tet = rng.normal(size=(1, 4, 3))
    x = rng.normal(size=(1, 3))
    w = barycentric_weights(x, np.array([0]), tet, index_build.simplex_barycentric_matrices(tet, np.array([3])))
    np.testing.assert_allclose(w.sum(), 1.0)
    np.testing.assert_allclose(w @ tet[0], x, atol=1e-12)
    # A triangle in z=0 padded to 4 corners: the weights reproduce x projected onto the plane.
    tri = np.array([[[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 1, 0]]])
    m = index_build.simplex_barycentric_matrices(tri, np.array([2]))
    w = barycentric_weights(np.array([[0.25, 0.25, 5.0]]), np.array([0]), tri, m)
    np.testing.assert_allclose(w, [[0.5, 0.25, 0.25, 0.0]], atol=1e-12)


def test_grid_lists_every_simplex_in_every_cell_its_box_overlaps():
    rng = np.random.default_rng(6)
    lower = rng.uniform(0, 1, size=(200, 3))
    upper = lower + rng.uniform(0, 0.3, size=(200, 3))
    owner = np.repeat([0, 1], 100)
    grid = index_build.build_uniform_grid(lower, upper, owner, 2, target_per_cell=3)
    from lgi_gpu.fallback.solve import grid_cells

    # Any point inside a simplex's box must find that simplex in its cell.
    for t in rng.choice(200, 40, replace=False):
        point = lower[t] + rng.uniform(0, 1, 3) * (upper[t] - lower[t])
        cell = grid_cells(point[None], owner[t:t + 1], grid["origin"], grid["cell_size"], grid["dims"],
                          grid["cell_offset"])[0]
        listed = grid["cell_simplices"][grid["cell_start"][cell]:grid["cell_start"][cell + 1]]
        assert t in listed
        assert np.all(owner[listed] == owner[t])  # a cell only lists its own bundle's simplices
        assert np.all(np.diff(listed) > 0)  # ascending ids: deterministic candidate order


def test_patch_overlap_neighbours_is_symmetric_without_self_loops():
    offsets = np.array([0, 2, 4, 5])
    bundles = np.array([0, 1, 1, 2, 3])  # vertex 0: {0,1}; vertex 1: {1,2}; vertex 2: {3}
    off, nbr = index_build.patch_overlap_neighbours(offsets, bundles, 4)
    rows = [nbr[off[j]:off[j + 1]].tolist() for j in range(4)]
    assert rows == [[1], [0, 2], [1], []]
