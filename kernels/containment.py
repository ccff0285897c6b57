"""Projection onto the clouds' spans, grid lookup, barycentric weights and the containment test.

All (frame, bundle) pairs go in one launch per pass. The candidate lists are ragged (a pair lies
in any number of overlapping simplices), written by a count pass, an exclusive prefix sum and a
fill pass, one kernel run twice (the same test, the same rows): exact sizes, no capacity to guess and no atomics, and
each pair's candidates come out in ascending simplex id (a grid cell lists its simplices
ascending), the oracle's (pair, simplex) order, without a sort. The price is the test done twice
and one read of the total back to the host to allocate the output.

Positions are float32 in the bundles' local frames (see :mod:`lgi_gpu.kernels.device_index`).
The solve (staged stages and the batch path) passes the points in float64 too: the test stays
float32, and each admitted candidate's weights are computed in float64 from the index's float64
corners and matrices (``exact``, 96 bytes a simplex on the device), the oracle's weights rounded
to float32. Ties in the choice are candidates with the same local geometry; float32 weights would
make their costs differ by up to the simplex's rounding bound and the choice between them differ.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from lgi_gpu.fallback.solve import simplex_tolerances

__all__ = ["CONTAINMENT_TOLERANCE_F32", "span_correction", "containing_simplices", "exclusive_offsets",
           "grid_cell", "barycentric", "clip_convex", "exact_weights_arguments"]

# Smallest barycentric coordinate still counted as inside, on top of each simplex's float32
# rounding bound (DeviceIndex.simplex_rounding): the kernels accept w >= -(tolerance + rounding[s]).
# The oracle uses 1e-9 in float64. A fixed float32 tolerance cannot work: a coordinate that is
# exactly 0 (a bundle on a face or vertex shared by several simplices) comes out of float32 as
# +-|M| * 1e-7 cm, from 1e-7 for a regular simplex to 5e-3 for the thinnest of the ICT index, so
# any fixed value either drops such bundles from thin simplices or, for regular ones, admits
# points a hundred ulps outside (which then win the choice where the oracle never saw them).
# With the per-simplex bound the band where kernel and oracle may disagree is a few float32 ulps
# of the coordinates wide for every simplex; the base tolerance is the oracle's.
CONTAINMENT_TOLERANCE_F32 = 1.0e-9


def span_correction(points: wp.array, bundle: wp.array, origin: wp.array, normal: wp.array) -> wp.array:
    """What projecting onto the bundle clouds' affine spans removes from each point.

    ``x - N @ (x - origin)`` is the projection, with N = I - projector the projector onto the
    span's complement. Computing the removed part rather than ``origin + P @ (x - origin)`` keeps
    full-rank clouds (N = 0) exact and limits the rounding elsewhere to that of a small vector.

    Parameters
    ----------
    points : (N,) vec3f, bundle : (N,) int32, origin : (J,) vec3f (same frame as the points),
    normal : (J,) mat33f

    Returns
    -------
    (N,) vec3f on the points' device: subtract it from the points
    """
    out = wp.empty(points.shape[0], dtype=wp.vec3f, device=points.device)
    wp.launch(span_correction_kernel, dim=points.shape[0], inputs=[points, bundle, origin, normal],
              outputs=[out], device=points.device)
    return out


@wp.kernel
def span_correction_kernel(points: wp.array(dtype=wp.vec3f), bundle: wp.array(dtype=wp.int32),
                           origin: wp.array(dtype=wp.vec3f), normal: wp.array(dtype=wp.mat33f),
                           out: wp.array(dtype=wp.vec3f)):
    i = wp.tid()
    j = bundle[i]
    out[i] = normal[j] @ (points[i] - origin[j])


@wp.func
def grid_cell(p: wp.vec3f, origin: wp.vec3f, cell_size: wp.vec3f, dims: wp.vec3i, offset: wp.int32) -> wp.int32:
    """Global grid cell holding ``p``, -1 outside the bundle's grid (floats compared before any
    conversion, so points far away cannot overflow an int)."""
    q = wp.cw_div(p - origin, cell_size)
    for a in range(3):
        if not (q[a] >= 0.0 and q[a] < float(dims[a])):  # also false for NaN
            return -1
    ix = wp.min(int(wp.floor(q[0])), dims[0] - 1)
    iy = wp.min(int(wp.floor(q[1])), dims[1] - 1)
    iz = wp.min(int(wp.floor(q[2])), dims[2] - 1)
    return offset + (ix * dims[1] + iy) * dims[2] + iz


@wp.func
def barycentric(p: wp.vec3f, p0: wp.vec3f, matrix: wp.mat33f) -> wp.vec4f:
    """``lam = M @ (p - P0)``, ``w0 = 1 - sum(lam)`` (padded slots of lower-rank simplices get 0)."""
    lam = matrix @ (p - p0)
    return wp.vec4f(1.0 - lam[0] - lam[1] - lam[2], lam[0], lam[1], lam[2])


@wp.func
def clip_convex(w: wp.vec4f) -> wp.vec4f:
    c = wp.vec4f(wp.max(w[0], 0.0), wp.max(w[1], 0.0), wp.max(w[2], 0.0), wp.max(w[3], 0.0))
    return c / (c[0] + c[1] + c[2] + c[3])


@wp.func
def min4(w: wp.vec4f) -> float:
    return wp.min(wp.min(w[0], w[1]), wp.min(w[2], w[3]))


@wp.func
def barycentric_f64(p: wp.vec3d, p0: wp.vec3d, matrix: wp.mat33d) -> wp.vec4d:
    """The oracle's barycentric coordinates, float64 from float64 inputs (global coordinates):
    ``lam = M @ (p - P0)``, ``w0 = 1 - sum(lam)``."""
    lam = matrix @ (p - p0)
    return wp.vec4d(wp.float64(1.0) - lam[0] - lam[1] - lam[2], lam[0], lam[1], lam[2])


@wp.func
def barycentric_exact(p: wp.vec3d, p0: wp.vec3d, matrix: wp.mat33d) -> wp.vec4f:
    """The oracle's weights (:func:`barycentric_f64`) clipped convex, then rounded to float32."""
    w = barycentric_f64(p, p0, matrix)
    zero = wp.float64(0.0)
    c = wp.vec4d(wp.max(w[0], zero), wp.max(w[1], zero), wp.max(w[2], zero), wp.max(w[3], zero))
    c = c / (c[0] + c[1] + c[2] + c[3])
    return wp.vec4f(wp.float32(c[0]), wp.float32(c[1]), wp.float32(c[2]), wp.float32(c[3]))


def exact_weights_arguments(index, device) -> tuple[wp.array, wp.array, wp.array]:
    """Float64 first corners, barycentric matrices and the oracle's containment tolerances
    (:func:`lgi_gpu.fallback.solve.simplex_tolerances`) of every simplex, global coordinates, on
    ``device``; uploaded on first use and cached with the index: 104 bytes a simplex."""

    key = ("warp_exact_weights", str(wp.get_device(device)))
    if key not in index._derived:
        index._derived[key] = (
            wp.array(np.ascontiguousarray(index.simplex_corners[:, 0], dtype=np.float64), dtype=wp.vec3d, device=device),
            wp.array(np.ascontiguousarray(index.simplex_matrices, dtype=np.float64), dtype=wp.mat33d, device=device),
            wp.array(np.ascontiguousarray(simplex_tolerances(index), dtype=np.float64), dtype=wp.float64,
                     device=device))
    return index._derived[key]


def exclusive_offsets(counts: wp.array) -> tuple[wp.array, int]:
    """CSR offsets (N + 1,) int32 of per-row counts (N + 1,) whose last entry is 0, and the total."""
    offsets = wp.empty_like(counts)
    wp.utils.array_scan(counts, offsets, inclusive=False)
    total = int(offsets[offsets.shape[0] - 1:].numpy()[0])
    return offsets, total


def containing_simplices(points: wp.array, bundle: wp.array, dindex, tolerance: float, owner: wp.array | None = None,
                         exact: tuple | None = None, exact_tolerance: float = 0.0):
    """Every simplex of each point's bundle that contains it, with clipped convex weights.

    The test and the weights are float32, unless ``exact`` gives the points in float64: then the
    oracle decides and weighs. A simplex whose float32 coordinates are within twice its float32
    rounding bound of the float32 test (a superset of what the oracle admits) is tested again in
    float64 with the oracle's arithmetic and tolerance (``exact_tolerance`` plus the oracle's
    per-simplex tolerance), and an admitted candidate gets the oracle's float64 weights, rounded
    to float32. The candidates are then the oracle's but for float64 summation order. Float32
    weights err by up to the simplex's rounding bound (5e-3 for the thinnest ICT simplices), so
    two simplices sharing the face a point lies on get visibly different weights and costs, and
    the choice between them (a tie) would differ from the oracle's; and a float32 test admits or
    drops simplices whose boundary the point is on.

    Parameters
    ----------
    points : (N,) vec3f local, bundle : (N,) int32
    dindex : DeviceIndex
    tolerance : float
        Added to each simplex's rounding bound.
    owner : (N,) int32, optional
        A simplex that is a candidate of its pair whether or not the test admits it (the facet owner
        of a closest hull point, :func:`lgi_gpu.kernels.projection.project_outside`), merged in its
        place in id order; -1 or None: none.
    exact : (points64, corners0, matrices, tolerances), optional
        (N,) vec3d the same points in global float64 coordinates, and
        :func:`exact_weights_arguments` of the index.
    exact_tolerance : float
        With ``exact``: the oracle's ``tolerance`` (0 for containment, its 1e-7 for hull points).

    Returns
    -------
    offsets : (N + 1,) int32 CSR over pairs ; simplex : (C,) int32 ; weights : (C,) vec4f
        Pair i's candidates are rows offsets[i]:offsets[i+1], ascending simplex id.
    """
    device = points.device
    n = points.shape[0]
    if owner is None:
        owner = wp.full(n, -1, dtype=wp.int32, device=device)
    counts = wp.zeros(n + 1, dtype=wp.int32, device=device)
    grid = dindex.grid_arguments()
    if exact is None:
        exact = (wp.empty(0, dtype=wp.vec3d, device=device), wp.empty(0, dtype=wp.vec3d, device=device),
                 wp.empty(0, dtype=wp.mat33d, device=device), wp.empty(0, dtype=wp.float64, device=device))
        use_exact = 0
    else:
        use_exact = 1
    nothing = (wp.empty(0, dtype=wp.int32, device=device), wp.empty(0, dtype=wp.vec4f, device=device))
    # Count: offsets unread (counts stands in), nothing written but the counts.
    wp.launch(candidates_kernel, dim=n, inputs=[points, bundle, owner, *grid, tolerance, 0, counts,
                                                use_exact, *exact, wp.float64(exact_tolerance)],
              outputs=[counts, *nothing], device=device)
    offsets, total = exclusive_offsets(counts)
    simplex = wp.empty(total, dtype=wp.int32, device=device)
    weights = wp.empty(total, dtype=wp.vec4f, device=device)
    wp.launch(candidates_kernel, dim=n, inputs=[points, bundle, owner, *grid, tolerance, 1, offsets, use_exact, *exact,
                                                wp.float64(exact_tolerance)],
              outputs=[counts, simplex, weights], device=device)
    return offsets, simplex, weights


@wp.kernel
def candidates_kernel(points: wp.array(dtype=wp.vec3f), bundle: wp.array(dtype=wp.int32),
                      owner: wp.array(dtype=wp.int32),
                      grid_origin: wp.array(dtype=wp.vec3f), grid_cell_size: wp.array(dtype=wp.vec3f),
                      grid_dims: wp.array(dtype=wp.vec3i), grid_cell_offset: wp.array(dtype=wp.int32),
                      grid_cell_start: wp.array(dtype=wp.int32),
                      grid_cell_simplices: wp.array(dtype=wp.int32),
                      simplex_p0: wp.array(dtype=wp.vec3f), simplex_matrix: wp.array(dtype=wp.mat33f),
                      simplex_rounding: wp.array(dtype=wp.float32),
                      tolerance: float, fill: int, offsets: wp.array(dtype=wp.int32),
                      exact: int, exact_points: wp.array(dtype=wp.vec3d), exact_p0: wp.array(dtype=wp.vec3d),
                      exact_matrix: wp.array(dtype=wp.mat33d), exact_simplex_tolerance: wp.array(dtype=wp.float64),
                      exact_tolerance: wp.float64,
                      counts: wp.array(dtype=wp.int32), simplex: wp.array(dtype=wp.int32),
                      weights: wp.array(dtype=wp.vec4f)):
    """Pair i's candidates: with ``fill`` 0 their number into ``counts[i]``; with ``fill`` 1 the
    rows themselves from ``offsets[i]`` on. One body for both passes, so their rows always agree.
    With ``exact`` 1 the float32 test only preselects (with twice the rounding bound) and the
    oracle's float64 test and weights, from the ``exact_*`` arrays, decide."""
    i = wp.tid()
    j = bundle[i]
    p = points[i]
    o = owner[i]
    owner_weights = wp.vec4f(0.0, 0.0, 0.0, 0.0)
    owner_written = int(1)  # no owner: nothing to merge
    if o >= 0:
        owner_written = 0
        if fill != 0:
            if exact != 0:
                owner_weights = barycentric_exact(exact_points[i], exact_p0[o], exact_matrix[o])
            else:
                owner_weights = clip_convex(barycentric(p, simplex_p0[o], simplex_matrix[o]))
    row = int(0)
    if fill != 0:
        row = offsets[i]
    cell = grid_cell(p, grid_origin[j], grid_cell_size[j], grid_dims[j], grid_cell_offset[j])
    if cell >= 0:
        for e in range(grid_cell_start[cell], grid_cell_start[cell + 1]):
            s = grid_cell_simplices[e]
            w = barycentric(p, simplex_p0[s], simplex_matrix[s])
            admitted = int(0)
            if exact != 0:
                if min4(w) >= -(tolerance + wp.float32(exact_tolerance) + 2.0 * simplex_rounding[s]):
                    w64 = barycentric_f64(exact_points[i], exact_p0[s], exact_matrix[s])
                    lowest = wp.min(wp.min(w64[0], w64[1]), wp.min(w64[2], w64[3]))
                    if lowest >= -(exact_tolerance + exact_simplex_tolerance[s]):
                        admitted = 1
            elif min4(w) >= -(tolerance + simplex_rounding[s]):
                admitted = 1
            if admitted != 0:
                if owner_written == 0 and o < s:  # the owner goes in its place in id order
                    if fill != 0:
                        simplex[row] = o
                        weights[row] = owner_weights
                    row += 1
                    owner_written = 1
                if fill != 0:
                    simplex[row] = s
                    if exact != 0:
                        weights[row] = barycentric_exact(exact_points[i], exact_p0[s], exact_matrix[s])
                    else:
                        weights[row] = clip_convex(w)
                row += 1
                if s == o:
                    owner_written = 1
    if owner_written == 0:
        if fill != 0:
            simplex[row] = o
            weights[row] = owner_weights
        row += 1
    if fill == 0:
        counts[i] = row
