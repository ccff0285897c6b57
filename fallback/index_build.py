"""Index build stages in NumPy/SciPy: point clouds, simplices, hull facets, uniform grid.

Conventions shared with the solve and the kernels:

* shape id 0 is the neutral (zero displacement); shape id k >= 1 is dataset shape k-1.
* every simplex is stored as 4 shape ids. A bundle whose cloud has affine rank r < 3 (a flat
  cloud, a line, a single point) gets r-simplices padded by repeating their last id; the padded
  slots always get weight 0.
* hull facets are 3 shape ids (padded the same way): the boundary of the union of a bundle's
  simplices, which is the convex hull of its cloud because a Delaunay tetrahedralisation is part
  of every bundle's simplex set.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial import Delaunay, QhullError, cKDTree

__all__ = [
    "TetParams",
    "bundle_point_clouds",
    "prune_point_cloud",
    "cloud_subspace",
    "tetrahedralise_cloud",
    "simplex_barycentric_matrices",
    "build_uniform_grid",
    "bundle_simplices",
    "concatenate_grids",
]


@dataclass(frozen=True)
class TetParams:
    """How each bundle's cloud is pruned and tetrahedralised.

    Attributes
    ----------
    prune_tolerance : float
        Points closer than this (dataset units) to the neutral at the bundle and at all its
        neighbours are shapes that do not move it: pruned. Also the duplicate tolerance.
    rank_tolerance : float
        Relative singular value below which a cloud direction is flat (lower-dimensional cloud).
    all_combinations_max_points : int
        Clouds with at most this many points get every (r+1)-point combination.
    knn : int
        Otherwise each point also gets all simplices with r of its ``knn`` nearest points: local
        alternatives that make the index non-manifold.
    subset_delaunay : int
        Number of extra Delaunay tetrahedralisations of random half-subsets (overlapping,
        hull-covering alternatives).
    min_quality : float
        Local-combination simplices with normalised volume below this are dropped as badly shaped
        (1 for a regular simplex). Delaunay simplices are kept unless degenerate.
    seed : int
        Seed of the subset draws.
    """

    prune_tolerance: float = 1e-6
    rank_tolerance: float = 1e-4
    all_combinations_max_points: int = 10
    knn: int = 6
    subset_delaunay: int = 2
    min_quality: float = 0.05
    seed: int = 0


def bundle_point_clouds(shapes: np.ndarray, triangles: np.ndarray, barycentric: np.ndarray,
                        neutral: np.ndarray) -> np.ndarray:
    """Position of every bundle on every shape, neutral first.

    Parameters
    ----------
    shapes : (S, V, 3) float array
        Displacements from the neutral.
    triangles : (J, 3) int array
    barycentric : (J, 3) float array
    neutral : (V, 3) float array

    Returns
    -------
    (S + 1, J, 3) float64 array
        Row 0 is the neutral; row k is dataset shape k-1.
    """
    rest = np.einsum("jcd,jc->jd", neutral[triangles].astype(np.float64), barycentric)
    moved = np.einsum("sjcd,jc->sjd", shapes[:, triangles].astype(np.float64), barycentric)
    return np.concatenate([rest[None], rest[None] + moved], axis=0)


def prune_point_cloud(points: np.ndarray, bundle: int, neighbours: np.ndarray,
                      tolerance: float, allowed: np.ndarray | None = None) -> np.ndarray:
    """Shape ids kept in one bundle's cloud.

    A shape is pruned when it moves neither the bundle nor any of its neighbours (it cannot be
    told from the neutral there), or when it duplicates an earlier kept shape at the bundle and at
    all its neighbours. Shapes that coincide at the bundle but differ at a neighbour are both kept:
    that is exactly the ambiguity the neighbour criterion resolves.

    Parameters
    ----------
    points : (S + 1, J, 3) float array
        All bundles on all shapes (:func:`bundle_point_clouds`).
    bundle : int
    neighbours : (K,) int array
    tolerance : float
    allowed : (S + 1,) bool array, optional
        Shapes eligible for this cloud (criteria such as tags); the neutral is always kept.

    Returns
    -------
    (P,) int64 array
        Kept shape ids, ascending, starting with 0 (the neutral).
    """
    columns = np.concatenate([[bundle], np.asarray(neighbours, dtype=np.int64)])
    signature = points[:, columns, :].reshape(points.shape[0], -1)
    candidates = np.arange(points.shape[0]) if allowed is None else np.flatnonzero(allowed)
    candidates = candidates[candidates != 0]
    # Greedy in id order: a shape is kept unless an earlier kept shape (the neutral first) is
    # within the tolerance (max-norm over the signature). Comparing each shape with every kept
    # one costs O(S^2) per bundle (most shapes are kept); instead only the close pairs a k-d tree
    # finds are examined, which gives the same answer: a pruned shape never prunes another.
    rows = np.concatenate([[0], candidates]).astype(np.int64)
    keep = np.ones(rows.size, dtype=bool)
    # Shapes at the neutral (not moving this patch): pruned by the neutral, and kept out of the tree.
    keep[1:] = _max_distance(signature[rows[1:]], signature[:1]) > tolerance
    live = np.flatnonzero(keep)
    if tolerance >= 0 and live.size > 1:
        live_signature = signature[rows[live]]
        # The tree's radius has a margin; each pair is then re-tested with the exact comparison.
        pairs = cKDTree(live_signature).query_pairs(r=2 * tolerance, p=np.inf, output_type="ndarray")
        pairs = np.sort(pairs.reshape(-1, 2), axis=1)
        close = np.zeros(len(pairs), dtype=bool)
        for start in range(0, len(pairs), 1 << 16):  # bounds the (pairs, signature) temporaries
            chunk = pairs[start:start + (1 << 16)]
            close[start:start + len(chunk)] = ~(
                _max_distance(live_signature[chunk[:, 0]], live_signature[chunk[:, 1]]) > tolerance)
        pairs = live[pairs[close]]  # rows, earlier first
        pairs = pairs[np.lexsort((pairs[:, 0], pairs[:, 1]))]
        later, first = np.unique(pairs[:, 1], return_index=True)
        ends = np.append(first[1:], len(pairs))
        for row, a, b in zip(later, first, ends):  # ascending: earlier rows are final
            if keep[pairs[a:b, 0]].any():
                keep[row] = False
    return rows[keep]


def _max_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Max-norm distance of the rows of a to those of b (broadcast), (N, D) -> (N,)."""
    return np.max(np.abs(a - b), axis=1)


def cloud_subspace(cloud: np.ndarray, rank_tolerance: float, absolute_tolerance: float):
    """Affine rank of a cloud and the projector onto its affine hull.

    Parameters
    ----------
    cloud : (P, 3) float array
    rank_tolerance : float
        Relative to the largest singular value.
    absolute_tolerance : float
        Singular values (per point, RMS) below this count as flat whatever the cloud's size.

    Returns
    -------
    rank : int
        0, 1, 2 or 3.
    origin : (3,) float64
    projector : (3, 3) float64
        ``origin + projector @ (x - origin)`` is the closest point of the hull's affine span.
    basis : (3, rank) float64
        Orthonormal directions of the span.
    """
    origin = cloud.mean(axis=0)
    centred = cloud - origin
    if cloud.shape[0] < 2:
        return 0, origin, np.zeros((3, 3)), np.zeros((3, 0))
    _, sigma, vt = np.linalg.svd(centred, full_matrices=False)
    rms = sigma / np.sqrt(cloud.shape[0])
    threshold = max(rank_tolerance * rms[0], absolute_tolerance)
    rank = int(np.count_nonzero(rms > threshold))
    basis = vt[:rank].T
    projector = basis @ basis.T if rank < 3 else np.eye(3)
    return rank, origin, projector, basis


def _delaunay(coordinates: np.ndarray):
    try:
        return Delaunay(coordinates)
    except QhullError:
        return Delaunay(coordinates, qhull_options="QJ")


def _simplex_volumes(coordinates: np.ndarray, simplices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unsigned volumes (lengths, areas) and normalised quality of r-simplices in r dimensions."""
    r = coordinates.shape[1]
    corners = coordinates[simplices]  # (N, r+1, r)
    edges = corners[:, 1:, :] - corners[:, :1, :]
    volume = np.abs(np.linalg.det(edges)) / float(np.prod(np.arange(1, r + 1)))
    pairs = list(itertools.combinations(range(r + 1), 2))
    lengths = np.stack([np.linalg.norm(corners[:, a] - corners[:, b], axis=1) for a, b in pairs], axis=1)
    rms = np.sqrt(np.mean(lengths**2, axis=1))
    regular = {1: 1.0, 2: np.sqrt(3) / 4, 3: 1.0 / (6 * np.sqrt(2))}[r]
    with np.errstate(divide="ignore", invalid="ignore"):
        quality = np.where(rms > 0, volume / (regular * rms**r), 0.0)
    return volume, quality


def _pad(simplices: np.ndarray, width: int) -> np.ndarray:
    if simplices.shape[1] >= width:
        return simplices
    pad = np.repeat(simplices[:, -1:], width - simplices.shape[1], axis=1)
    return np.concatenate([simplices, pad], axis=1)


def _boundary_facets(delaunay: Delaunay, rank: int) -> tuple[np.ndarray, np.ndarray]:
    """Hull facets (local point indices) of a Delaunay triangulation and the simplex owning each."""
    # Facet k of a simplex (all its vertices but the k-th) is on the hull where it has no
    # neighbour; ordered by simplex, then k.
    owners, k = np.nonzero(delaunay.neighbors == -1)
    others = np.arange(rank + 1)[None, :] != k[:, None]
    facets = delaunay.simplices[owners][others].astype(np.int64).reshape(-1, rank)
    return facets, owners.astype(np.int64)


def tetrahedralise_cloud(cloud: np.ndarray, params: TetParams, absolute_tolerance: float):
    """Overlapping simplices over one bundle's cloud.

    A Delaunay tetrahedralisation guarantees that the simplices cover the cloud's convex hull;
    subset Delaunays, local k-nearest combinations (or every combination for small clouds) and
    copies for coincident points add the overlapping alternatives that make the index
    non-manifold. Degenerate simplices are removed everywhere, badly shaped ones among the
    alternatives.

    Parameters
    ----------
    cloud : (P, 3) float array
        The kept points; index 0 is the neutral.
    params : TetParams
    absolute_tolerance : float
        Distance below which two points coincide and a direction is flat.

    Returns
    -------
    dict with
        ``rank`` (int), ``origin`` (3,), ``projector`` (3, 3),
        ``simplices`` (N, 4) int64 local point ids, Delaunay ones first,
        ``facets`` (H, 3) int64 local point ids, ``facet_owner`` (H,) int64 rows of ``simplices``,
        ``removed_degenerate`` and ``removed_quality`` counts.
    """
    n_points = cloud.shape[0]
    rank, origin, projector, basis = cloud_subspace(cloud, params.rank_tolerance, absolute_tolerance)
    if rank == 0:
        return dict(rank=0, origin=origin, projector=projector, simplices=np.zeros((1, 4), np.int64),
                    facets=np.zeros((1, 3), np.int64), facet_owner=np.zeros(1, np.int64),
                    removed_degenerate=0, removed_quality=0)

    local = (cloud - origin) @ basis  # (P, rank)
    representative = _coincident_representatives(local, absolute_tolerance)
    distinct = np.flatnonzero(representative == np.arange(n_points))
    delaunay_simplices, facets, facet_owner = _hull_covering_simplices(local, distinct, rank)
    if n_points <= params.all_combinations_max_points:
        alternatives = [np.array(list(itertools.combinations(range(n_points), rank + 1)), dtype=np.int64)]
        twins = []
    else:
        alternatives = _overlapping_alternatives(local, distinct, rank, params)
        twins = _coincident_twins(representative, delaunay_simplices)

    # Twins of Delaunay simplices are as essential as the Delaunay itself: exempt from quality.
    simplices = np.concatenate([delaunay_simplices] + [t.reshape(-1, rank + 1) for t in twins], axis=0)
    n_delaunay = len(simplices)
    if alternatives:
        extra = np.concatenate([a.reshape(-1, rank + 1) for a in alternatives], axis=0)
        simplices = np.concatenate([simplices, extra], axis=0)
    keep_rows = _first_occurrences(simplices, n_points)  # no repeats; of each, the first: a Delaunay one
    is_delaunay = keep_rows < n_delaunay
    simplices = simplices[keep_rows]
    keep, removed_degenerate, removed_quality = _well_shaped(local, simplices, is_delaunay, params.min_quality)
    old_rows = np.flatnonzero(keep)
    simplices = simplices[keep]
    facets, facet_owner = _repoint_facets(facets, facet_owner, simplices, keep_rows[old_rows], n_delaunay, rank)
    return dict(rank=rank, origin=origin, projector=projector, simplices=_pad(simplices, 4),
                facets=facets, facet_owner=facet_owner, removed_degenerate=removed_degenerate,
                removed_quality=removed_quality)


def _coincident_representatives(local: np.ndarray, absolute_tolerance: float) -> np.ndarray:
    """(P,) int: each point's lowest-numbered coincident point (itself when it coincides with none).

    Coincident points (same position at this bundle, different at a neighbour) share one
    representative in the Delaunay; each gets its own copies of the representative's simplices.
    """
    representative = np.arange(local.shape[0])
    for a, b in sorted(cKDTree(local).query_pairs(absolute_tolerance)):
        representative[b] = min(representative[b], representative[a])
    return representative


def _hull_covering_simplices(local: np.ndarray, distinct: np.ndarray, rank: int):
    """The Delaunay simplices of the distinct points (segments along a line) and their hull facets.

    Returns
    -------
    simplices : (N, rank + 1) int, facets : (H, rank) int
        Local point ids.
    facet_owner : (H,) int
        The row of ``simplices`` each facet bounds.
    """
    if rank == 1:
        order = distinct[np.argsort(local[distinct, 0], kind="stable")]
        simplices = np.stack([order[:-1], order[1:]], axis=1)
        return simplices, np.array([[order[0]], [order[-1]]]), np.array([0, len(simplices) - 1])
    delaunay = _delaunay(local[distinct])
    local_facets, facet_owner = _boundary_facets(delaunay, rank)
    return distinct[delaunay.simplices], distinct[local_facets], facet_owner


def _overlapping_alternatives(local: np.ndarray, distinct: np.ndarray, rank: int, params: TetParams) -> list:
    """Simplices of a large cloud beside its Delaunay: Delaunays of random half-subsets (each with
    the neutral) and every simplex of a point with ``rank`` of its ``knn`` nearest points."""
    alternatives = []
    rng = np.random.default_rng(params.seed)
    if rank >= 2:
        for _ in range(params.subset_delaunay):
            others = distinct[1:]
            take = others[rng.random(others.size) < 0.5]
            subset = np.concatenate([distinct[:1], take])
            if subset.size > rank + 1:
                try:
                    alternatives.append(subset[_delaunay(local[subset]).simplices])
                except (QhullError, ValueError):
                    pass  # a flat subset adds nothing
    k = min(params.knn, distinct.size - 1)
    if k >= rank:
        _, nearest = cKDTree(local[distinct]).query(local[distinct], k=k + 1)
        combos = np.array(list(itertools.combinations(range(1, k + 1), rank)), dtype=np.int64)
        local_combos = np.concatenate(
            [nearest[:, :1].repeat(len(combos), 0).reshape(-1, 1),
             nearest[:, combos].reshape(-1, rank)], axis=1)
        alternatives.append(distinct[local_combos])
    return alternatives


def _coincident_twins(representative: np.ndarray, delaunay_simplices: np.ndarray) -> list:
    """Copies of the Delaunay simplices for every coincident point, so that each shape is the
    vertex of some simplex (its own position must be able to give weight 1 to it)."""
    twins = []
    for point in np.flatnonzero(representative != np.arange(representative.size)):
        rep = representative[point]
        touching = delaunay_simplices[np.any(delaunay_simplices == rep, axis=1)]
        twins.append(np.where(touching == rep, point, touching))
    return twins


def _first_occurrences(simplices: np.ndarray, n_points: int) -> np.ndarray:
    """Sorted rows of ``simplices`` that are the first of their point set (order inside a row aside)."""
    canonical = np.sort(simplices, axis=1)
    if n_points ** canonical.shape[1] < 2**62:  # one integer key per row: much faster to sort than rows
        key = np.zeros(len(canonical), dtype=np.int64)
        for column in canonical.T:
            key = key * n_points + column
        _, first = np.unique(key, return_index=True)  # first occurrences: the same rows as by rows
    else:
        _, first = np.unique(canonical, axis=0, return_index=True)
    return np.sort(first)


def _well_shaped(local: np.ndarray, simplices: np.ndarray, is_delaunay: np.ndarray, min_quality: float):
    """(N,) bool of the simplices kept, and the counts removed as degenerate and as badly shaped.

    Scale-free degeneracy: a normalised volume of 1e-6 is a simplex flattened a million-fold, whose
    barycentric matrix would amplify rounding beyond any tolerance. Only alternatives (not
    Delaunay simplices) are removed for a quality below ``min_quality``.
    """
    _, quality = _simplex_volumes(local, simplices)
    degenerate = quality < 1e-6
    bad_shape = (~is_delaunay) & (quality < min_quality) & ~degenerate
    return ~(degenerate | bad_shape), int(degenerate.sum()), int(bad_shape.sum())


def _repoint_facets(facets: np.ndarray, facet_owner: np.ndarray, simplices: np.ndarray, source_rows: np.ndarray,
                    n_delaunay: int, rank: int):
    """Hull facets with owners re-pointed to the kept ``simplices``, padded to 3 ids.

    ``source_rows[i]`` is the row that kept simplex i had before deduplication and filtering (rows
    below ``n_delaunay`` are Delaunay ones, which ``facet_owner`` names). A facet whose owner was
    removed goes to any kept simplex holding it; with none left, the facet is dropped.
    """
    delaunay_row_of = {int(old): new for new, old in enumerate(source_rows) if old < n_delaunay}
    kept_facets, kept_owner = [], []
    for facet, owner in zip(facets, facet_owner):
        row = delaunay_row_of.get(int(owner))
        if row is None:
            holders = np.flatnonzero(np.all([np.any(simplices == f, axis=1) for f in facet], axis=0))
            if holders.size == 0:
                continue
            row = int(holders[0])
        kept_facets.append(facet)
        kept_owner.append(row)
    return (_pad(np.asarray(kept_facets, dtype=np.int64).reshape(-1, rank), 3),
            np.asarray(kept_owner, dtype=np.int64))


def simplex_barycentric_matrices(corners: np.ndarray, ranks: np.ndarray) -> np.ndarray:
    """Matrices mapping a point to the barycentric coordinates of each simplex.

    For a simplex with corners P0..P3 and rank r, ``lam = M @ (x - P0)`` gives
    (w1, w2, w3) and ``w0 = 1 - sum(lam)``; rows beyond r are zero. For r < 3 the matrix is the
    pseudo-inverse of the edge vectors, so ``x`` is first projected onto the simplex's span.

    Parameters
    ----------
    corners : (N, 4, 3) float array
    ranks : (N,) int array

    Returns
    -------
    (N, 3, 3) float64 array
    """
    corners = np.asarray(corners, dtype=np.float64)
    edges = np.transpose(corners[:, 1:, :] - corners[:, :1, :], (0, 2, 1))  # (N, 3 coords, 3 edges)
    matrices = np.zeros((corners.shape[0], 3, 3))
    for r in (1, 2, 3):
        rows = np.flatnonzero(ranks == r)
        if rows.size:
            matrices[rows, :r, :] = np.linalg.pinv(edges[rows][:, :, :r]) if r < 3 else np.linalg.inv(edges[rows])
    return matrices


def build_uniform_grid(lower: np.ndarray, upper: np.ndarray, owner: np.ndarray, n_bundles: int,
                       target_per_cell: float = 4.0, max_cells_per_axis: int = 48):
    """A uniform grid per bundle listing the simplices whose bounding boxes overlap each cell.

    Parameters
    ----------
    lower, upper : (N, 3) float arrays
        Bounding boxes of every simplex.
    owner : (N,) int array
        Bundle of every simplex (ascending).
    n_bundles : int
    target_per_cell : float
        Roughly how many simplices a cell should list.
    max_cells_per_axis : int

    Returns
    -------
    dict with ``origin`` (J, 3), ``cell_size`` (J, 3), ``dims`` (J, 3) int64,
    ``cell_offset`` (J + 1,) first global cell of each bundle, ``cell_start`` (C + 1,) CSR into
    ``cell_simplices`` (E,) int64 global simplex ids, ascending within a cell.
    """
    origin = np.zeros((n_bundles, 3))
    cell_size = np.ones((n_bundles, 3))
    dims = np.ones((n_bundles, 3), dtype=np.int64)
    for j in range(n_bundles):
        rows = owner == j
        lo, hi = lower[rows].min(axis=0), upper[rows].max(axis=0)
        extent = hi - lo
        pad = 1e-6 * max(float(extent.max()), 1e-3) + 1e-9
        lo, hi = lo - pad, hi + pad
        extent = hi - lo
        n_cells = max(1.0, rows.sum() / target_per_cell)
        flat = extent < 1e-3 * extent.max()
        live = max(1, int((~flat).sum()))
        side = (np.prod(extent[~flat]) / n_cells) ** (1.0 / live) if (~flat).any() else extent.max()
        d = np.where(flat, 1, np.clip(np.ceil(extent / side), 1, max_cells_per_axis)).astype(np.int64)
        origin[j], dims[j], cell_size[j] = lo, d, extent / d
    cell_offset = np.concatenate([[0], np.cumsum(np.prod(dims, axis=1))])

    first = np.floor((lower - origin[owner]) / cell_size[owner]).astype(np.int64)
    last = np.floor((upper - origin[owner]) / cell_size[owner]).astype(np.int64)
    first = np.clip(first, 0, dims[owner] - 1)
    last = np.clip(last, 0, dims[owner] - 1)
    span = last - first + 1
    count = np.prod(span, axis=1)
    simplex_of_entry = np.repeat(np.arange(lower.shape[0]), count)
    local = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    sy, sz = span[simplex_of_entry, 1], span[simplex_of_entry, 2]
    ix = first[simplex_of_entry, 0] + local // (sy * sz)
    iy = first[simplex_of_entry, 1] + (local // sz) % sy
    iz = first[simplex_of_entry, 2] + local % sz
    b = owner[simplex_of_entry]
    cell = cell_offset[b] + (ix * dims[b, 1] + iy) * dims[b, 2] + iz
    order = np.lexsort((simplex_of_entry, cell))
    cell_simplices = simplex_of_entry[order]
    cell_start = np.concatenate([[0], np.cumsum(np.bincount(cell[order], minlength=cell_offset[-1]))])
    return dict(origin=origin, cell_size=cell_size, dims=dims, cell_offset=cell_offset,
                cell_start=cell_start, cell_simplices=cell_simplices)


def timed(fn, *args, **kwargs):
    """Call ``fn`` and return (result, seconds)."""
    start = time.perf_counter()
    result = fn(*args, **kwargs)
    return result, time.perf_counter() - start


def patch_overlap_neighbours(stitch_offsets: np.ndarray, stitch_bundles: np.ndarray, n_bundles: int):
    """Bundles whose stitching patches overlap: both weigh on some common vertex.

    These are the neighbours whose markers judge a candidate's local geometry (5.1) and that a
    shape must leave unmoved to be pruned from a cloud: wherever a bundle's local geometry is
    blended in, some neighbour's marker can see it.

    Parameters
    ----------
    stitch_offsets : (V + 1,) int array
    stitch_bundles : (W,) int array
        CSR natural-neighbour weights (non-zero entries only).
    n_bundles : int

    Returns
    -------
    offsets : (J + 1,) int64, neighbours : (K,) int64
        Symmetric, sorted, without self loops.
    """
    counts = np.diff(stitch_offsets)
    vertex = np.repeat(np.arange(counts.size), counts)
    incidence = np.zeros((counts.size, n_bundles), dtype=bool)
    incidence[vertex, stitch_bundles] = True
    overlap = incidence.T.astype(np.int32) @ incidence.astype(np.int32) > 0
    np.fill_diagonal(overlap, False)
    rows, cols = np.nonzero(overlap)
    offsets = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=n_bundles))]).astype(np.int64)
    return offsets, cols.astype(np.int64)


def bundle_simplices(bundle_points: np.ndarray, bundle: int, neighbours: np.ndarray, tolerance: float,
                     tets: TetParams, target_per_cell: float) -> dict:
    """Stage 3 for one bundle, and its part of stage 4 (each bundle's grid is its own).

    Parameters
    ----------
    bundle_points : (S + 1, J, 3) float64 array
    bundle : int
    neighbours : (K,) int array
    tolerance : float
    tets : TetParams
    target_per_cell : float

    Returns
    -------
    dict with ``kept`` (P,) shape ids; ``simplices`` (N, 4), ``facets`` (H, 3) shape ids;
    ``facet_owner`` (H,) rows of ``simplices``; ``rank``, ``origin`` (3,), ``projector`` (3, 3);
    the two removal counts; ``grid``: :func:`build_uniform_grid` over this bundle alone
    (local simplex rows and cells).
    """
    kept = prune_point_cloud(bundle_points, bundle, neighbours, tolerance)
    cloud = tetrahedralise_cloud(bundle_points[kept, bundle], tets, tolerance)
    simplices = kept[cloud["simplices"]]
    corners = bundle_points[simplices, bundle]  # (N, 4, 3)
    # The grid of a bundle depends on its simplices alone and its cells are a contiguous block of
    # the global grid, so the per-bundle grids concatenate to exactly the grid built over all of them.
    grid = build_uniform_grid(corners.min(axis=1), corners.max(axis=1),
                                          np.zeros(len(simplices), dtype=np.int64), 1,
                                          target_per_cell=target_per_cell)
    return dict(kept=kept, simplices=simplices, facets=kept[cloud["facets"]], facet_owner=cloud["facet_owner"],
                rank=cloud["rank"], origin=cloud["origin"], projector=cloud["projector"],
                removed_degenerate=cloud["removed_degenerate"], removed_quality=cloud["removed_quality"],
                grid=grid)


def concatenate_grids(grids: list[dict], simplex_offsets: np.ndarray) -> dict:
    """Per-bundle grids (each over its own simplices, one bundle) as one grid over all bundles:
    the same arrays :func:`build_uniform_grid` builds over all simplices at once."""
    dims = np.concatenate([g["dims"] for g in grids])
    cell_offset = np.concatenate([[0], np.cumsum(np.prod(dims, axis=1))])
    entries = np.concatenate([[0], np.cumsum([g["cell_simplices"].size for g in grids])]).astype(np.int64)
    cell_start = np.empty(cell_offset[-1] + 1, dtype=np.int64)
    cell_simplices = np.empty(entries[-1], dtype=np.int64)
    for j, g in enumerate(grids):  # filled in place: the entries are the index's largest array
        np.add(g["cell_start"][:-1], entries[j], out=cell_start[cell_offset[j]:cell_offset[j + 1]])
        np.add(g["cell_simplices"], simplex_offsets[j], out=cell_simplices[entries[j]:entries[j + 1]])
    cell_start[-1] = entries[-1]
    return dict(origin=np.concatenate([g["origin"] for g in grids]),
                cell_size=np.concatenate([g["cell_size"] for g in grids]), dims=dims,
                cell_offset=cell_offset, cell_start=cell_start, cell_simplices=cell_simplices)
