"""Choosing one candidate per pair: reproduced points, neighbour-fit costs, the choice along time.

The costs are one launch over all candidates of all pairs (one output per thread). The choice is
one launch parallel over bundles, each thread walking its frames in order: the oracle's greedy
rule, whose only dependence is on the same bundle's previous choice.
"""

from __future__ import annotations

import warp as wp

__all__ = ["reproduced_points", "reproduced_points_at", "neighbour_fit_costs", "choose_over_time",
           "shared_shape_fraction"]


def reproduced_points(simplex: wp.array, weights: wp.array, bundle: wp.array, dindex) -> wp.array:
    """Position (local frame of ``bundle``) of each candidate's bundle on its local geometry.

    Parameters
    ----------
    simplex : (C,) int32 ; weights : (C,) vec4f ; bundle : (C,) int32
    dindex : DeviceIndex

    Returns
    -------
    (C,) vec3f
    """
    out = wp.empty(simplex.shape[0], dtype=wp.vec3f, device=simplex.device)
    wp.launch(reproduced_points_kernel, dim=simplex.shape[0],
              inputs=[simplex, weights, bundle, dindex.simplex_shapes, dindex.points], outputs=[out],
              device=simplex.device)
    return out


@wp.kernel
def reproduced_points_kernel(simplex: wp.array(dtype=wp.int32), weights: wp.array(dtype=wp.vec4f),
                             bundle: wp.array(dtype=wp.int32), simplex_shapes: wp.array(dtype=wp.vec4i),
                             points: wp.array2d(dtype=wp.vec3f), out: wp.array(dtype=wp.vec3f)):
    c = wp.tid()
    out[c] = surface_point(simplex_shapes[simplex[c]], weights[c], bundle[c], points)


@wp.func
def surface_point(ids: wp.vec4i, w: wp.vec4f, j: wp.int32, points: wp.array2d(dtype=wp.vec3f)) -> wp.vec3f:
    return (w[0] * points[ids[0], j] + w[1] * points[ids[1], j] + w[2] * points[ids[2], j]
            + w[3] * points[ids[3], j])


def reproduced_points_at(simplex: wp.array, weights: wp.array, bundles: wp.array, dindex) -> wp.array:
    """Like :func:`reproduced_points` for K bundles per candidate: bundles (C, K) int32 -> (C, K) vec3f."""
    out = wp.empty(bundles.shape, dtype=wp.vec3f, device=simplex.device)
    wp.launch(reproduced_points_at_kernel, dim=bundles.shape,
              inputs=[simplex, weights, bundles, dindex.simplex_shapes, dindex.points], outputs=[out],
              device=simplex.device)
    return out


@wp.kernel
def reproduced_points_at_kernel(simplex: wp.array(dtype=wp.int32), weights: wp.array(dtype=wp.vec4f),
                                bundles: wp.array2d(dtype=wp.int32), simplex_shapes: wp.array(dtype=wp.vec4i),
                                points: wp.array2d(dtype=wp.vec3f), out: wp.array2d(dtype=wp.vec3f)):
    c, k = wp.tid()
    out[c, k] = surface_point(simplex_shapes[simplex[c]], weights[c], bundles[c, k], points)


def neighbour_fit_costs(pair: wp.array, simplex: wp.array, weights: wp.array, pair_frame: wp.array,
                        pair_bundle: wp.array, markers: wp.array, present: wp.array, dindex) -> wp.array:
    """RMS distance from the present neighbouring markers to each candidate's local geometry.

    Parameters
    ----------
    pair, simplex : (C,) int32 ; weights : (C,) vec4f
    pair_frame, pair_bundle : (N,) int32
    markers : (F, J) vec3f, local frames ; present : (F, J) int32 (1 = present)
    dindex : DeviceIndex

    Returns
    -------
    (C,) float32 (0 where no neighbour is present)
    """
    out = wp.empty(pair.shape[0], dtype=wp.float32, device=pair.device)
    wp.launch(neighbour_fit_costs_kernel, dim=pair.shape[0],
              inputs=[pair, simplex, weights, pair_frame, pair_bundle, markers, present,
                      dindex.neighbour_offsets, dindex.neighbours, dindex.simplex_shapes, dindex.points],
              outputs=[out], device=pair.device)
    return out


@wp.kernel
def neighbour_fit_costs_kernel(pair: wp.array(dtype=wp.int32), simplex: wp.array(dtype=wp.int32),
                               weights: wp.array(dtype=wp.vec4f), pair_frame: wp.array(dtype=wp.int32),
                               pair_bundle: wp.array(dtype=wp.int32), markers: wp.array2d(dtype=wp.vec3f),
                               present: wp.array2d(dtype=wp.int32), neighbour_offsets: wp.array(dtype=wp.int32),
                               neighbours: wp.array(dtype=wp.int32), simplex_shapes: wp.array(dtype=wp.vec4i),
                               points: wp.array2d(dtype=wp.vec3f), out: wp.array(dtype=wp.float32)):
    c = wp.tid()
    p = pair[c]
    f = pair_frame[p]
    j = pair_bundle[p]
    ids = simplex_shapes[simplex[c]]
    w = weights[c]
    total = float(0.0)
    used = int(0)
    for e in range(neighbour_offsets[j], neighbour_offsets[j + 1]):
        n = neighbours[e]
        if present[f, n] != 0:
            d = surface_point(ids, w, n, points) - markers[f, n]
            total += wp.dot(d, d)
            used += 1
    cost = float(0.0)
    if used > 0:
        cost = wp.sqrt(total / float(used))
    out[c] = cost


@wp.func
def uses(ids: wp.vec4i, s: wp.int32) -> wp.int32:
    """1 if ``s`` is one of the four ids."""
    if ids[0] == s or ids[1] == s or ids[2] == s or ids[3] == s:
        return 1
    return 0


@wp.func
def shared_shape_fraction(ids: wp.vec4i, previous: wp.vec4i) -> float:
    """Fraction of the distinct shapes of ``ids`` that ``previous`` also uses (-1 ids: none).

    Slot k counts when no earlier slot repeats its id (padded simplices repeat their last id).
    """
    distinct = 1
    shared = uses(previous, ids[0])
    if ids[1] != ids[0]:
        distinct += 1
        shared += uses(previous, ids[1])
    if ids[2] != ids[0] and ids[2] != ids[1]:
        distinct += 1
        shared += uses(previous, ids[2])
    if ids[3] != ids[0] and ids[3] != ids[1] and ids[3] != ids[2]:
        distinct += 1
        shared += uses(previous, ids[3])
    return float(shared) / float(distinct)


def choose_over_time(candidate_offsets: wp.array, simplex: wp.array, cost: wp.array, pair_of: wp.array,
                     dindex, temporal_weight: float, tie_tolerance: float, tie_relative: float) -> wp.array:
    """The greedy choice along time: one thread per bundle walks its frames.

    Parameters
    ----------
    candidate_offsets : (N + 1,) int32 CSR of the candidates of each pair (ascending simplex id)
    simplex : (C,) int32 ; cost : (C,) float32 (fit + own distance)
    pair_of : (F, J) int32, the pair of each frame and bundle, -1 where the marker is missing
    dindex : DeviceIndex
    temporal_weight, tie_tolerance, tie_relative : float
        As in :func:`lgi_gpu.fallback.solve.choose_over_time`.

    Returns
    -------
    (N,) int32: the chosen candidate row of each pair
    """
    n_pairs = candidate_offsets.shape[0] - 1
    chosen = wp.full(n_pairs, -1, dtype=wp.int32, device=simplex.device)
    wp.launch(choose_over_time_kernel, dim=pair_of.shape[1],
              inputs=[candidate_offsets, simplex, cost, pair_of, dindex.simplex_shapes, temporal_weight,
                      tie_tolerance, tie_relative], outputs=[chosen], device=simplex.device)
    return chosen


@wp.func
def temporal_cost(cost: float, ids: wp.vec4i, previous: wp.vec4i, temporal_weight: float) -> float:
    return cost + temporal_weight * (1.0 - shared_shape_fraction(ids, previous))


@wp.kernel
def choose_over_time_kernel(candidate_offsets: wp.array(dtype=wp.int32), simplex: wp.array(dtype=wp.int32),
                            cost: wp.array(dtype=wp.float32), pair_of: wp.array2d(dtype=wp.int32),
                            simplex_shapes: wp.array(dtype=wp.vec4i), temporal_weight: float,
                            tie_tolerance: float, tie_relative: float, chosen: wp.array(dtype=wp.int32)):
    j = wp.tid()
    previous = wp.vec4i(-1, -1, -1, -1)
    for f in range(pair_of.shape[0]):
        p = pair_of[f, j]
        if p >= 0:
            lo = candidate_offsets[p]
            hi = candidate_offsets[p + 1]
            lowest = float(3.0e38)
            for r in range(lo, hi):
                lowest = wp.min(lowest, temporal_cost(cost[r], simplex_shapes[simplex[r]], previous, temporal_weight))
            # Candidates are in ascending simplex id: the first within the band of the lowest wins.
            bound = lowest + (tie_tolerance + tie_relative * lowest)
            pick = int(hi - 1)
            for r in range(lo, hi):
                if temporal_cost(cost[r], simplex_shapes[simplex[r]], previous, temporal_weight) <= bound:
                    pick = r
                    break
            chosen[p] = pick
            previous = simplex_shapes[simplex[pick]]
