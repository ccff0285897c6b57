"""Solve stages in NumPy, float64: the oracle every kernel is checked against.

Stages, in order (``lgi_gpu.core.pipeline.solve`` calls them, or their kernel twins):

1. :func:`project_to_span`       markers onto each cloud's affine span (flat clouds)
2. :func:`containing_simplices`  grid lookup + convex barycentric weights (Eq. 1)
3. :func:`project_outside`       closest point on the hull for bundles no simplex contains
4. :func:`neighbour_fit_costs`   how well each candidate's local geometry fits the neighbours
5. :func:`choose_over_time`      per bundle, frame after frame, with the previous-frame bias
6. :func:`blend_vertices`        natural-neighbour blend of every bundle's local geometry

Candidates are kept as flat arrays sorted by (pair, simplex id), where a pair is one
(frame, bundle) with a marker present: ``pair`` (C,), ``simplex`` (C,), ``weights`` (C, 4).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "CONTAINMENT_TOLERANCE",
    "TIE_TOLERANCE",
    "TIE_RELATIVE",
    "project_to_span",
    "grid_cells",
    "containing_simplices",
    "merge_candidates",
    "closest_point_on_triangles",
    "project_outside",
    "reproduced_points",
    "neighbour_fit_costs",
    "choose_over_time",
    "local_geometry",
    "blend_vertices",
]

# Barycentric coordinates down to -(1e-9 + rounding bound) count as inside, so a bundle exactly on
# a shared face or vertex is inside every simplex that has it. The rounding bound of simplex s is
# 8 eps ||M_s||_inf max|corner|: thin simplices have large matrices and amplify the float64
# rounding of (x - P0) well past 1e-9 (measured up to 2.6e-8 on the ICT index).
CONTAINMENT_TOLERANCE = 1e-9
FLOAT64_BARYCENTRIC_ROUNDING = 8.0 * np.finfo(np.float64).eps  # relative: times ||M_s|| max|corner|


def simplex_tolerances(index) -> np.ndarray:
    """(T,) float64: each simplex's containment tolerance on barycentric coordinates."""
    if "simplex_tolerances" not in index._derived:
        norm = np.abs(index.simplex_matrices).sum(axis=2).max(axis=1)
        scale = np.abs(index.simplex_corners).max(axis=(1, 2))
        index._derived["simplex_tolerances"] = CONTAINMENT_TOLERANCE + FLOAT64_BARYCENTRIC_ROUNDING * norm * scale
    return index._derived["simplex_tolerances"]
# Fit costs (dataset units) this close to a pair's lowest count as tied (see choose_over_time).
# A tie is a difference no backend can resolve, not a near-equal cost: the band is the float32
# resolution of the data (the dataset's displacements are float32; a 1 cm displacement is known to
# an ulp of 1.2e-7 cm) and of the kernels' costs, which on the other-identity ICT index (5.8 M
# candidates) differ from the float64 ones by 3e-8 at the 99.9th percentile and 4e-7 at most.
# Candidates with the same local geometry (a bundle on a face two simplices share) cost the same up
# to that rounding and tie; a candidate that explains the neighbours measurably worse (by 4e-7 cm
# RMS on the other-identity verification, where the exact shape costs 0) never wins by its id.
# The band was 1e-5, wider than the build's prune tolerance (1e-6: positions the index keeps
# apart), and let lower-id shapes win over the exact one: verification failed on in-betweens.
TIE_TOLERANCE = 1e-7
# Plus this fraction of the lowest cost: float32 rounds a cost relative to its size, and markers
# far outside every simplex cost up to ~20 cm (measured float32 error there: 1.1e-6 at 13 cm,
# 1.4e-7 at 2, i.e. up to ~1.4 ulps). 2**-20 is 16 float32 ulps.
TIE_RELATIVE = 2.0**-20
# Bounded candidate expansion: pairs are processed in chunks so memory stays flat.
_CHUNK = 4096


def project_to_span(markers: np.ndarray, bundle: np.ndarray, origin: np.ndarray, projector: np.ndarray) -> np.ndarray:
    """Project each marker onto its bundle cloud's affine span.

    Parameters
    ----------
    markers : (N, 3) float array
    bundle : (N,) int array
    origin : (J, 3) float array
    projector : (J, 3, 3) float array (identity for full-rank clouds)

    Returns
    -------
    (N, 3) float64 array
    """
    offset = markers - origin[bundle]
    return origin[bundle] + np.einsum("nij,nj->ni", projector[bundle], offset)


def grid_cells(points: np.ndarray, bundle: np.ndarray, grid_origin, grid_cell_size, grid_dims, grid_cell_offset):
    """Global grid cell of each point in its bundle's grid, -1 outside the grid.

    Parameters
    ----------
    points : (N, 3) float array
    bundle : (N,) int array

    Returns
    -------
    (N,) int64 array
    """
    coords = np.floor((points - grid_origin[bundle]) / grid_cell_size[bundle]).astype(np.int64)
    dims = grid_dims[bundle]
    inside = np.all((coords >= 0) & (coords < dims), axis=1)
    cell = grid_cell_offset[bundle] + (coords[:, 0] * dims[:, 1] + coords[:, 1]) * dims[:, 2] + coords[:, 2]
    return np.where(inside, cell, -1)


def barycentric_weights(points: np.ndarray, simplex: np.ndarray, corners: np.ndarray, matrices: np.ndarray) -> np.ndarray:
    """Barycentric weights of each point in each listed simplex.

    Parameters
    ----------
    points : (C, 3) float array
    simplex : (C,) int array of global simplex ids
    corners : (T, 4, 3) float array
    matrices : (T, 3, 3) float array

    Returns
    -------
    (C, 4) float64 array, summing to 1 (padded slots 0)
    """
    lam = np.einsum("cij,cj->ci", matrices[simplex], points - corners[simplex, 0])
    return np.concatenate([1.0 - lam.sum(axis=1, keepdims=True), lam], axis=1)


def _expand_cells(cell: np.ndarray, cell_start: np.ndarray, cell_simplices: np.ndarray):
    """(pair, simplex) for every simplex listed in each pair's cell."""
    valid = np.flatnonzero(cell >= 0)
    starts = cell_start[cell[valid]]
    counts = cell_start[cell[valid] + 1] - starts
    pair = np.repeat(valid, counts)
    offsets = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    return pair, cell_simplices[np.repeat(starts, counts) + offsets]


def containing_simplices(points: np.ndarray, bundle: np.ndarray, index, tolerance: float = 0.0):
    """Every simplex of each point's bundle that contains it, with convex weights.

    Parameters
    ----------
    points : (N, 3) float array
        Markers already projected onto their clouds' spans.
    bundle : (N,) int array
    index : LgiIndex
    tolerance : float
        Extra slack on the barycentric coordinates, beyond each simplex's own rounding tolerance
        (:func:`simplex_tolerances`).

    Returns
    -------
    pair : (C,) int64, simplex : (C,) int64, weights : (C, 4) float64
        Sorted by (pair, simplex); weights clipped to >= 0 and renormalised.
    """
    pairs, simplices, weights = [], [], []
    for start in range(0, points.shape[0], _CHUNK):
        stop = min(start + _CHUNK, points.shape[0])
        cell = grid_cells(points[start:stop], bundle[start:stop], index.grid_origin, index.grid_cell_size,
                          index.grid_dims, index.grid_cell_offset)
        pair, simplex = _expand_cells(cell, index.grid_cell_start, index.grid_cell_simplices)
        w = barycentric_weights(points[start:stop][pair], simplex, index.simplex_corners, index.simplex_matrices)
        keep = w.min(axis=1) >= -(tolerance + simplex_tolerances(index)[simplex])
        pairs.append(pair[keep] + start)
        simplices.append(simplex[keep])
        weights.append(w[keep])
    pair = np.concatenate(pairs) if pairs else np.zeros(0, np.int64)
    simplex = np.concatenate(simplices) if simplices else np.zeros(0, np.int64)
    weights = np.concatenate(weights) if weights else np.zeros((0, 4))
    return pair, simplex, _clip_convex(weights)


def _clip_convex(weights: np.ndarray) -> np.ndarray:
    weights = np.clip(weights, 0.0, None)
    return weights / weights.sum(axis=1, keepdims=True)


def closest_point_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Closest point to ``p`` on each triangle (a, b, c), degenerate triangles included.

    Ericson's region tests (Real-Time Collision Detection, 5.1.5); a triangle with repeated
    corners (a padded segment or point) falls into its vertex and edge regions correctly.

    Parameters
    ----------
    p, a, b, c : (N, 3) float arrays

    Returns
    -------
    (N, 3) float64 array
    """
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4

    result = np.empty_like(p)
    done = np.zeros(p.shape[0], dtype=bool)

    def assign(mask, value):
        mask = mask & ~done
        result[mask] = value[mask]
        done[mask] = True

    with np.errstate(divide="ignore", invalid="ignore"):
        assign((d1 <= 0) & (d2 <= 0), a)
        assign((d3 >= 0) & (d4 <= d3), b)
        t = np.where(d1 - d3 != 0, d1 / (d1 - d3), 0.0)
        assign((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + t[:, None] * ab)
        assign((d6 >= 0) & (d5 <= d6), c)
        t = np.where(d2 - d6 != 0, d2 / (d2 - d6), 0.0)
        assign((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + t[:, None] * ac)
        denom_bc = (d4 - d3) + (d5 - d6)
        t = np.where(denom_bc != 0, (d4 - d3) / denom_bc, 0.0)
        assign((va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0), b + t[:, None] * (c - b))
        denom = va + vb + vc
        v = np.where(denom != 0, vb / denom, 0.0)
        w = np.where(denom != 0, vc / denom, 0.0)
        assign(np.ones_like(done), a + v[:, None] * ab + w[:, None] * ac)
    return result


def project_outside(points: np.ndarray, bundle: np.ndarray, index, tolerance: float = 1e-7):
    """Closest point on each bundle's tetrahedralised volume, and the simplices holding it.

    The union of a bundle's simplices is its cloud's convex hull, so the closest point lies on a
    hull facet. Every simplex containing that point (within ``tolerance``) is a candidate, and the
    facet's owner always is, so no pair is left without one.

    Parameters
    ----------
    points : (N, 3) float array
        Markers projected onto their spans, for pairs no simplex contains.
    bundle : (N,) int array
    index : LgiIndex
    tolerance : float

    Returns
    -------
    closest : (N, 3) float64
    pair, simplex, weights : candidates as in :func:`containing_simplices`
    """
    counts = np.diff(index.facet_offsets)[bundle]
    pair = np.repeat(np.arange(points.shape[0]), counts)
    facet = np.repeat(index.facet_offsets[bundle], counts) + (
        np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts))
    corners = index.bundle_points[index.facet_shapes[facet], bundle[pair][:, None], :]  # (E, 3, 3)
    nearest = closest_point_on_triangles(points[pair], corners[:, 0], corners[:, 1], corners[:, 2])
    distance = np.linalg.norm(nearest - points[pair], axis=1)
    order = np.lexsort((facet, distance, pair))  # first per pair = nearest facet, lowest id on ties
    first = order[np.r_[True, pair[order][1:] != pair[order][:-1]]]
    closest = nearest[first]
    best_facet = facet[first]

    near_pair, near_simplex, near_weights = containing_simplices(closest, bundle, index, tolerance)
    owner_simplex = index.facet_owner[best_facet]
    owner_weights = barycentric_weights(closest, owner_simplex, index.simplex_corners, index.simplex_matrices)
    return (closest, *merge_candidates(near_pair, near_simplex, near_weights, np.arange(points.shape[0]),
                                       owner_simplex, _clip_convex(owner_weights)))


def merge_candidates(pair, simplex, weights, extra_pair, extra_simplex, extra_weights):
    """Candidates (pair, simplex, weights) plus extra ones, sorted by (pair, simplex); a simplex
    listed twice for a pair is kept once (its first copy).

    Parameters
    ----------
    pair, simplex : (C,) int ; weights : (C, 4) float
    extra_pair, extra_simplex : (X,) int ; extra_weights : (X, 4) float

    Returns
    -------
    pair, simplex : (M,) int64 ; weights : (M, 4) float64, M <= C + X
    """
    pair_all = np.concatenate([pair, extra_pair]).astype(np.int64)
    simplex_all = np.concatenate([simplex, extra_simplex]).astype(np.int64)
    weights_all = np.concatenate([weights, extra_weights]).astype(np.float64)
    order = np.lexsort((simplex_all, pair_all))
    pair_all, simplex_all, weights_all = pair_all[order], simplex_all[order], weights_all[order]
    unique = np.r_[True, (pair_all[1:] != pair_all[:-1]) | (simplex_all[1:] != simplex_all[:-1])]
    return pair_all[unique], simplex_all[unique], weights_all[unique]


def reproduced_points(simplex: np.ndarray, weights: np.ndarray, index, bundles: np.ndarray) -> np.ndarray:
    """Position of ``bundles`` on the local geometry of each candidate.

    Parameters
    ----------
    simplex : (C,) int array
    weights : (C, 4) float array
    index : LgiIndex
    bundles : (C,) or (C, K) int array
        Which bundle to evaluate, per candidate (its own, or neighbours).

    Returns
    -------
    (C, 3) or (C, K, 3) float64 array
    """
    shape_ids = index.simplex_shapes[simplex]  # (C, 4)
    if bundles.ndim == 1:
        positions = index.bundle_points[shape_ids, bundles[:, None], :]  # (C, 4, 3)
        return np.einsum("ck,ckd->cd", weights, positions)
    positions = index.bundle_points[shape_ids[:, None, :], bundles[:, :, None], :]  # (C, K, 4, 3)
    return np.einsum("ck,cnkd->cnd", weights, positions)


def neighbour_fit_costs(pair: np.ndarray, simplex: np.ndarray, weights: np.ndarray, pair_frame: np.ndarray,
                        pair_bundle: np.ndarray, markers: np.ndarray, present: np.ndarray, index) -> np.ndarray:
    """Root-mean-square distance from the neighbouring markers to each candidate's surface.

    The paper's criterion (5.1): the local geometry that best explains the neighbouring bundles.
    Missing neighbours are left out; a bundle with no neighbour present costs 0.

    Parameters
    ----------
    pair, simplex : (C,) int arrays ; weights : (C, 4) float array
    pair_frame, pair_bundle : (N,) int arrays, the frame and bundle of each pair
    markers : (F, J, 3) float array
    present : (F, J) bool array
    index : LgiIndex

    Returns
    -------
    (C,) float64 array
    """
    bundle = pair_bundle[pair]
    frame = pair_frame[pair]
    counts = np.diff(index.neighbour_offsets)
    costs = np.zeros(pair.shape[0])
    for start in range(0, pair.shape[0], _CHUNK):
        sl = slice(start, min(start + _CHUNK, pair.shape[0]))
        n = counts[bundle[sl]]
        cand = np.repeat(np.arange(sl.start, sl.stop), n)
        nbr = index.neighbours[np.repeat(index.neighbour_offsets[bundle[sl]], n) +
                               (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n))]
        live = present[frame[cand], nbr]
        cand, nbr = cand[live], nbr[live]
        surface = reproduced_points(simplex[cand], weights[cand], index, nbr)
        squared = np.sum((surface - markers[frame[cand], nbr]) ** 2, axis=1)
        total = np.bincount(cand - sl.start, weights=squared, minlength=sl.stop - sl.start)
        used = np.bincount(cand - sl.start, minlength=sl.stop - sl.start)
        costs[sl] = np.sqrt(np.where(used > 0, total / np.maximum(used, 1), 0.0))
    return costs


def shared_shape_fraction(shape_ids: np.ndarray, previous: np.ndarray) -> np.ndarray:
    """Fraction of each simplex's distinct shapes that the previous frame's simplex also uses.

    Parameters
    ----------
    shape_ids : (C, 4) int array
    previous : (C, 4) int array, -1 where there is no previous choice

    Returns
    -------
    (C,) float64 in [0, 1]
    """
    distinct = np.ones(shape_ids.shape, dtype=bool)
    for k in range(1, 4):
        distinct[:, k] = np.all(shape_ids[:, k:k + 1] != shape_ids[:, :k], axis=1)
    shared = np.any(shape_ids[:, :, None] == previous[:, None, :], axis=2) & distinct
    return shared.sum(axis=1) / distinct.sum(axis=1)


def choose_over_time(pair: np.ndarray, simplex: np.ndarray, fit_cost: np.ndarray, pair_frame: np.ndarray,
                     pair_bundle: np.ndarray, n_frames: int, n_bundles: int, index,
                     temporal_weight: float, *, tie_tolerance: float = TIE_TOLERANCE,
                     tie_relative: float = TIE_RELATIVE) -> np.ndarray:
    """Pick one candidate per pair, frame after frame (the paper's greedy temporal bias).

    cost = fit_cost + temporal_weight * (1 - shared fraction with the previous frame's simplex of
    the same bundle). The lowest cost wins. Costs within ``tie_tolerance + tie_relative * min(cost)``
    of the pair's lowest cost tie, and ties go to the lowest simplex id: the chosen row is the first
    (lowest simplex id) with ``cost <= min(cost) * (1 + tie_relative) + tie_tolerance``. The band is
    the float resolution of the costs (:data:`TIE_TOLERANCE`, :data:`TIE_RELATIVE`), so a tie is a
    difference neither float64 nor float32 can order: candidates with the same local geometry,
    where any of them gives the same surface (the kernels give such candidates the oracle's float64
    weights, so their costs agree to float32 rounding). A candidate that costs more than the band
    above the lowest never wins by its id. A bundle missing in a frame keeps its last choice as the
    reference for the next present frame.

    Parameters
    ----------
    pair, simplex : (C,) int arrays sorted by (pair, simplex)
    fit_cost : (C,) float array
    pair_frame, pair_bundle : (N,) int arrays (pairs ordered by frame, then bundle)
    n_frames, n_bundles : int
    index : LgiIndex
    temporal_weight : float
        In dataset units (a cost in the same units as ``fit_cost``).
    tie_tolerance : float
        In dataset units. Candidates with identical local geometry (a bundle on a face shared by
        two simplices) have equal costs only up to rounding, which differs between float64 and
        the float32 kernels; treating costs within the rounding as equal makes both pick the same
        one. It must stay below the cost gaps that matter: a wider band lets a candidate that
        fits the neighbours worse win by its lower id.
    tie_relative : float
        Added to the band per unit of the lowest cost (float rounding is relative).

    Returns
    -------
    (N,) int64 array: the chosen row of the candidate arrays for each pair
    """
    chosen = np.full(pair_frame.shape[0], -1, dtype=np.int64)
    previous_simplex = np.full(n_bundles, -1, dtype=np.int64)
    pair_start = np.searchsorted(pair, np.arange(pair_frame.shape[0] + 1))
    frame_start = np.searchsorted(pair_frame, np.arange(n_frames + 1))
    for f in range(n_frames):
        lo, hi = pair_start[frame_start[f]], pair_start[frame_start[f + 1]]
        if lo == hi:
            continue
        rows = np.arange(lo, hi)
        bundles = pair_bundle[pair[rows]]
        cost = fit_cost[rows].copy()
        if temporal_weight > 0:
            prev = previous_simplex[bundles]
            prev_ids = np.where(prev[:, None] >= 0, index.simplex_shapes[np.maximum(prev, 0)], -1)
            cost += temporal_weight * (1.0 - shared_shape_fraction(index.simplex_shapes[simplex[rows]], prev_ids))
        # Rows are sorted by (pair, simplex): per pair, the first row within the tolerance of the
        # pair's lowest cost is the lowest simplex id among the tied ones.
        starts = np.r_[0, np.flatnonzero(pair[rows][1:] != pair[rows][:-1]) + 1]
        lowest = np.minimum.reduceat(cost, starts)
        run = np.repeat(np.arange(starts.size), np.diff(np.r_[starts, rows.size]))
        tied = np.flatnonzero(cost <= lowest[run] + (tie_tolerance + tie_relative * lowest[run]))
        first = tied[np.r_[True, run[tied][1:] != run[tied][:-1]]]
        chosen[pair[rows][first]] = rows[first]
        previous_simplex[bundles[first]] = simplex[rows][first]
    return chosen


def local_geometry(index, shape_ids: np.ndarray, weights: np.ndarray, residual: np.ndarray,
                   vertices: np.ndarray) -> np.ndarray:
    """Local geometry (displacement) of some bundles at some vertices.

    d = sum_k w_k * shapes[s_k, v] + residual: the blend of the chosen simplex's shapes (Eq. 1)
    plus the projection residual, so the bundle's own surface point lands on the marker.

    Parameters
    ----------
    index : LgiIndex
    shape_ids : (..., E, 4) int ; weights : (..., E, 4) float ; residual : (..., E, 3) float
    vertices : (E,) int array

    Returns
    -------
    (..., E, 3) float64 array
    """
    gathered = index.shapes[shape_ids, vertices[:, None], :].astype(np.float64)  # (..., E, 4, 3)
    return np.einsum("...ek,...ekd->...ed", weights, gathered) + residual


def blend_vertices(index, shape_ids: np.ndarray, weights: np.ndarray, residual: np.ndarray,
                   stitch_offsets: np.ndarray, stitch_bundles: np.ndarray, stitch_weights: np.ndarray,
                   frames_per_chunk: int = 8) -> np.ndarray:
    """Stitch every bundle's local geometry with natural-neighbour weights.

    x[f, v] = x0[v] + sum_b W[v, b] * d[f, b](v).

    Parameters
    ----------
    index : LgiIndex
    shape_ids : (F, J, 4) int ; weights : (F, J, 4) float ; residual : (F, J, 3) float
        The chosen local geometry of every bundle in every frame (a missing bundle is never read:
        the stitching weights of its frames give it weight 0).
    stitch_offsets : (V + 1,) int ; stitch_bundles, stitch_weights : (W,) arrays
        CSR natural-neighbour weights, the same for all F frames.
    frames_per_chunk : int
        Bounds the memory of the gather.

    Returns
    -------
    (F, V, 3) float64 array
    """
    vertex = np.repeat(np.arange(index.n_vertices), np.diff(stitch_offsets))
    out = np.empty((shape_ids.shape[0], index.n_vertices, 3))
    neutral = index.neutral.astype(np.float64)
    for start in range(0, shape_ids.shape[0], frames_per_chunk):
        sl = slice(start, min(start + frames_per_chunk, shape_ids.shape[0]))
        d = local_geometry(index, shape_ids[sl][:, stitch_bundles], weights[sl][:, stitch_bundles],
                           residual[sl][:, stitch_bundles], vertex)  # (f, W, 3)
        weighted = stitch_weights[None, :, None] * d
        # Sum entries per vertex: entries are grouped by vertex (CSR), so a cumulative sum works.
        csum = np.concatenate([np.zeros((d.shape[0], 1, 3)), np.cumsum(weighted, axis=1)], axis=1)
        out[sl] = neutral + csum[:, stitch_offsets[1:]] - csum[:, stitch_offsets[:-1]]
    return out
