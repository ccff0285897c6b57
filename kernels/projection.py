"""Bundles outside every simplex: the closest point on the hull, then the candidates there.

One thread per outside pair scans its bundle's hull facets (Ericson's closest point on a
triangle, padded facets included); then the containment passes of
:func:`lgi_gpu.kernels.containment.containing_simplices`, given the nearest facet's owner, list
every simplex containing the closest point plus that owner, merged in ascending simplex id
without a sort.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import warp as wp

from lgi_gpu.kernels.containment import containing_simplices, exact_weights_arguments


def exact_projection_arguments(index, dindex) -> tuple:
    """(bundle_points64, anchor64, corners0, matrices) on ``dindex.device``, the index's float64
    arrays :func:`project_outside` needs for ``exact`` (cached with the index)."""
    key = ("warp_exact_projection", str(dindex.device))
    if key not in index._derived:
        index._derived[key] = (
            wp.array(np.ascontiguousarray(index.bundle_points, dtype=np.float64), dtype=wp.vec3d, device=dindex.device),
            wp.array(np.ascontiguousarray(dindex.anchor, dtype=np.float64), dtype=wp.vec3d, device=dindex.device))
    return (*index._derived[key], *exact_weights_arguments(index, dindex.device))

__all__ = ["PROJECTION_TOLERANCE_F32", "project_outside", "closest_point_on_triangle", "exact_projection_arguments"]

# The closest point lies on a hull facet: a barycentric coordinate that is exactly 0 in the
# facet's owner and in every simplex sharing that facet. Its float32 rounding is that of
# containment, covered by each simplex's rounding bound; on top of it, the oracle's 1e-7.
PROJECTION_TOLERANCE_F32 = 1.0e-7


# Generic over the precision (typing.Any, resolved per call): the float32 kernel and the float64
# one share these; constants take the arguments' type, as Warp's strict typing needs.
@wp.func
def safe_ratio(num: Any, den: Any):
    t = type(num)(0.0)
    if den != type(den)(0.0):
        t = num / den
    return t


@wp.func
def closest_point_on_triangle(p: Any, a: Any, b: Any, c: Any):
    """Ericson's region tests (Real-Time Collision Detection 5.1.5), in the oracle's order.

    One if/elif chain over precomputed region tests and a single return. For proper triangles
    only: padded facets go through :func:`closest_point_on_facet`. Points are ``vec3f`` or
    ``vec3d``, all four the same.
    """
    ab = b - a
    ac = c - a
    ap = p - a
    bp = p - b
    cp = p - c
    d1 = wp.dot(ab, ap)
    d2 = wp.dot(ac, ap)
    d3 = wp.dot(ab, bp)
    d4 = wp.dot(ac, bp)
    d5 = wp.dot(ab, cp)
    d6 = wp.dot(ac, cp)
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4
    denom = va + vb + vc
    zero = type(d1)(0.0)
    result = a + safe_ratio(vb, denom) * ab + safe_ratio(vc, denom) * ac  # the face region
    if d1 <= zero and d2 <= zero:
        result = a
    elif d3 >= zero and d4 <= d3:
        result = b
    elif vc <= zero and d1 >= zero and d3 <= zero:
        result = a + safe_ratio(d1, d1 - d3) * ab
    elif d6 >= zero and d5 <= d6:
        result = c
    elif vb <= zero and d2 >= zero and d6 <= zero:
        result = a + safe_ratio(d2, d2 - d6) * ac
    elif va <= zero and (d4 - d3) >= zero and (d5 - d6) >= zero:
        result = b + safe_ratio(d4 - d3, (d4 - d3) + (d5 - d6)) * (c - b)
    return result


@wp.func
def closest_point_on_facet(p: Any, ids: wp.vec3i, a: Any, b: Any, c: Any):
    """Closest point on a hull facet, its padding read from the ids (``vec3f`` or ``vec3d`` points).

    Padded facets (segments ``(a, b, b)`` of flat clouds, points ``(a, a, a)`` of linear ones) get
    their own exact formulas: in Ericson's tests their region determinants are exactly 0 only
    without fused multiply-adds, and CUDA contracts ``d1 * d4 - d3 * d2`` into an FMA whose
    rounding residue sends a segment's points into the face branch (0/0 weights).
    """
    result = a
    if ids[1] == ids[2] and ids[0] != ids[1]:
        ab = b - a
        t = safe_ratio(wp.dot(p - a, ab), wp.dot(ab, ab))
        t = wp.clamp(t, type(t)(0.0), type(t)(1.0))
        result = a + t * ab
    elif ids[0] != ids[1]:
        result = closest_point_on_triangle(p, a, b, c)
    return result


def project_outside(points: wp.array, bundle: wp.array, dindex, tolerance: float, exact: tuple | None = None):
    """Closest hull point of each (outside) pair and the candidate simplices holding it.

    Parameters
    ----------
    points : (N,) vec3f local, bundle : (N,) int32
    dindex : DeviceIndex
    tolerance : float
    exact : (points64, bundle_points64, anchor64, corners0, matrices, tolerances), optional
        The same points in global float64 coordinates (N,) vec3d, the index's bundle points
        (S + 1, J) vec3d and anchors (J,) vec3d, and
        :func:`lgi_gpu.kernels.containment.exact_weights_arguments`: the closest point is then
        found in float64, as the oracle finds it, and the candidates' weights computed there in
        float64 (``tolerance`` is then the oracle's too). A float32 closest point lies off the hull facet, edge or vertex it projects on by
        float32 rounding, and the weights the simplices sharing that facet give it (the same
        local geometry: a tie) then differ by up to the simplex's rounding bound.

    Returns
    -------
    closest : (N,) vec3f local
    offsets : (N + 1,) int32 ; simplex : (C,) int32 ; weights : (C,) vec4f
        As :func:`lgi_gpu.kernels.containment.containing_simplices`; every pair has >= 1.
    closest64 : (N,) vec3d global, or None without ``exact``
    """
    device = points.device
    n = points.shape[0]
    closest = wp.empty(n, dtype=wp.vec3f, device=device)
    owner = wp.empty(n, dtype=wp.int32, device=device)
    if exact is None:
        wp.launch(nearest_facet_kernel, dim=n,
                  inputs=[points, bundle, dindex.points, dindex.facet_offsets, dindex.facet_shapes, dindex.facet_owner],
                  outputs=[closest, owner], device=device)
        offsets, simplex, weights = containing_simplices(closest, bundle, dindex, tolerance, owner=owner)
        return closest, offsets, simplex, weights, None
    points64, bundle_points64, anchor64, corners0, matrices, tolerances = exact
    closest64 = wp.empty(n, dtype=wp.vec3d, device=device)
    wp.launch(nearest_facet_f64_kernel, dim=n,
              inputs=[points64, bundle, bundle_points64, anchor64, dindex.facet_offsets, dindex.facet_shapes,
                      dindex.facet_owner],
              outputs=[closest64, closest, owner], device=device)
    offsets, simplex, weights = containing_simplices(closest, bundle, dindex, tolerance, owner=owner,
                                                     exact=(closest64, corners0, matrices, tolerances),
                                                     exact_tolerance=tolerance)
    return closest, offsets, simplex, weights, closest64


@wp.func
def nearest_facet(p: Any, j: wp.int32, bundle_points: wp.array2d(dtype=Any), facet_offsets: wp.array(dtype=wp.int32),
                  facet_shapes: wp.array(dtype=wp.vec3i), far: Any):
    """The closest point to ``p`` on bundle ``j``'s hull facets, and that facet's id.

    ``far`` (in the points' precision) exceeds every distance, so the first facet always replaces it.
    """
    best = far
    best_point = p
    best_facet = int(-1)
    for h in range(facet_offsets[j], facet_offsets[j + 1]):
        ids = facet_shapes[h]
        q = closest_point_on_facet(p, ids, bundle_points[ids[0], j], bundle_points[ids[1], j], bundle_points[ids[2], j])
        d = wp.length(q - p)
        if d < best:  # strict: the lowest facet id wins ties, as in the oracle
            best = d
            best_point = q
            best_facet = h
    return best_point, best_facet


@wp.kernel
def nearest_facet_f64_kernel(points: wp.array(dtype=wp.vec3d), bundle: wp.array(dtype=wp.int32),
                             bundle_points: wp.array2d(dtype=wp.vec3d), anchor: wp.array(dtype=wp.vec3d),
                             facet_offsets: wp.array(dtype=wp.int32), facet_shapes: wp.array(dtype=wp.vec3i),
                             facet_owner: wp.array(dtype=wp.int32), closest64: wp.array(dtype=wp.vec3d),
                             closest: wp.array(dtype=wp.vec3f), owner: wp.array(dtype=wp.int32)):
    """:func:`nearest_facet_kernel` in float64, global coordinates; also the closest point local, float32."""
    i = wp.tid()
    j = bundle[i]
    p = points[i]
    best_point, best_facet = nearest_facet(p, j, bundle_points, facet_offsets, facet_shapes, wp.float64(1.0e300))
    closest64[i] = best_point
    local = best_point - anchor[j]
    closest[i] = wp.vec3f(wp.float32(local[0]), wp.float32(local[1]), wp.float32(local[2]))
    owner[i] = facet_owner[best_facet]


@wp.kernel
def nearest_facet_kernel(points: wp.array(dtype=wp.vec3f), bundle: wp.array(dtype=wp.int32),
                         bundle_points: wp.array2d(dtype=wp.vec3f), facet_offsets: wp.array(dtype=wp.int32),
                         facet_shapes: wp.array(dtype=wp.vec3i), facet_owner: wp.array(dtype=wp.int32),
                         closest: wp.array(dtype=wp.vec3f), owner: wp.array(dtype=wp.int32)):
    i = wp.tid()
    j = bundle[i]
    p = points[i]
    best_point, best_facet = nearest_facet(p, j, bundle_points, facet_offsets, facet_shapes, float(3.0e38))
    closest[i] = best_point
    owner[i] = facet_owner[best_facet]
