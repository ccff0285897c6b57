"""Projection onto the clouds' spans, grid lookup, barycentric weights and the containment test.

All (frame, bundle) pairs go in one launch per pass. The candidate lists are ragged (a pair lies
in any number of overlapping simplices), written by a count pass, an exclusive prefix sum and a
fill pass, one kernel run twice (the same test, the same rows): exact sizes, no capacity to guess and no atomics, and
each pair's candidates come out in ascending simplex id (a grid cell lists its simplices
ascending), the oracle's (pair, simplex) order, without a sort. The price is the test done twice
and one read of the total back to the host to allocate the output.

Positions are float32 in the bundles' local frames (see :mod:`lgi_gpu.kernels.device_index`).
"""

from __future__ import annotations

import warp as wp

__all__ = ["CONTAINMENT_TOLERANCE_F32", "span_correction", "containing_simplices", "exclusive_offsets",
           "grid_cell", "barycentric", "clip_convex"]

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


def exclusive_offsets(counts: wp.array) -> tuple[wp.array, int]:
    """CSR offsets (N + 1,) int32 of per-row counts (N + 1,) whose last entry is 0, and the total."""
    offsets = wp.empty_like(counts)
    wp.utils.array_scan(counts, offsets, inclusive=False)
    total = int(offsets[offsets.shape[0] - 1:].numpy()[0])
    return offsets, total


def containing_simplices(points: wp.array, bundle: wp.array, dindex, tolerance: float, owner: wp.array | None = None):
    """Every simplex of each point's bundle that contains it, with clipped convex weights.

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
    nothing = (wp.empty(0, dtype=wp.int32, device=device), wp.empty(0, dtype=wp.vec4f, device=device))
    # Count: offsets unread (counts stands in), nothing written but the counts.
    wp.launch(candidates_kernel, dim=n, inputs=[points, bundle, owner, *grid, tolerance, 0, counts],
              outputs=[counts, *nothing], device=device)
    offsets, total = exclusive_offsets(counts)
    simplex = wp.empty(total, dtype=wp.int32, device=device)
    weights = wp.empty(total, dtype=wp.vec4f, device=device)
    wp.launch(candidates_kernel, dim=n, inputs=[points, bundle, owner, *grid, tolerance, 1, offsets],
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
                      counts: wp.array(dtype=wp.int32), simplex: wp.array(dtype=wp.int32),
                      weights: wp.array(dtype=wp.vec4f)):
    """Pair i's candidates: with ``fill`` 0 their number into ``counts[i]``; with ``fill`` 1 the
    rows themselves from ``offsets[i]`` on. One body for both passes, so their rows always agree."""
    i = wp.tid()
    j = bundle[i]
    p = points[i]
    o = owner[i]
    owner_weights = wp.vec4f(0.0, 0.0, 0.0, 0.0)
    owner_written = int(1)  # no owner: nothing to merge
    if o >= 0:
        owner_written = 0
        if fill != 0:
            owner_weights = clip_convex(barycentric(p, simplex_p0[o], simplex_matrix[o]))
    row = int(0)
    if fill != 0:
        row = offsets[i]
    cell = grid_cell(p, grid_origin[j], grid_cell_size[j], grid_dims[j], grid_cell_offset[j])
    if cell >= 0:
        for e in range(grid_cell_start[cell], grid_cell_start[cell + 1]):
            s = grid_cell_simplices[e]
            w = barycentric(p, simplex_p0[s], simplex_matrix[s])
            if min4(w) >= -(tolerance + simplex_rounding[s]):
                if owner_written == 0 and o < s:  # the owner goes in its place in id order
                    if fill != 0:
                        simplex[row] = o
                        weights[row] = owner_weights
                    row += 1
                    owner_written = 1
                if fill != 0:
                    simplex[row] = s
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
