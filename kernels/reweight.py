"""The area pass of the batched re-weighting: one thread per (query, candidate) pair, float64.

Every missing set of a take (or chunk) that the locality tables cannot compose is re-weighted
exactly over its rows (:mod:`lgi_gpu.fallback.locality`); the Sibson area of all those rows' pairs,
over every set, is this one launch. Pair k sums, over the oriented edges of its candidate's cell
clipped to the UV chart, ``(a x b + (b - a) x p)`` times the fraction of the edge on its bisector's
side, in edge order: the terms and order of :func:`lgi_gpu.fallback.sibson.half_plane_areas`.
"""

from __future__ import annotations

import numpy as np
import warp as wp

__all__ = ["half_plane_areas"]


def half_plane_areas(edge_off: np.ndarray, edges: np.ndarray, cell_of: np.ndarray, normal: np.ndarray,
                     point: np.ndarray, *, device: str = "cpu") -> np.ndarray:
    """:func:`lgi_gpu.fallback.sibson.half_plane_areas` on a Warp device.

    Parameters
    ----------
    edge_off : (K + 1,) int64 array ; edges : (E, 2, 2) float64 array ; cell_of : (C,) int64 array
    normal, point : (C, 2) float64 arrays
    device : str
        A Warp device (``"cpu"``, ``"cuda:0"``).

    Returns
    -------
    (C,) float64 NumPy array
    """
    n_pairs = int(np.size(cell_of))
    if n_pairs == 0:
        return np.zeros(0)
    edges = np.ascontiguousarray(np.asarray(edges, dtype=np.float64).reshape(-1, 4))
    if edges.shape[0] == 0:
        edges = np.zeros((1, 4))  # Warp wants a non-empty array; no pair reads it
    out = wp.empty(n_pairs, dtype=wp.float64, device=device)
    wp.launch(half_plane_areas_kernel, dim=n_pairs,
              inputs=[wp.array(np.asarray(edge_off, dtype=np.int64), dtype=wp.int64, device=device),
                      wp.array(edges, dtype=wp.vec4d, device=device),
                      wp.array(np.asarray(cell_of, dtype=np.int64), dtype=wp.int64, device=device),
                      wp.array(np.ascontiguousarray(normal, dtype=np.float64), dtype=wp.vec2d, device=device),
                      wp.array(np.ascontiguousarray(point, dtype=np.float64), dtype=wp.vec2d, device=device)],
              outputs=[out], device=device)
    return out.numpy()


@wp.kernel
def half_plane_areas_kernel(edge_off: wp.array(dtype=wp.int64), edges: wp.array(dtype=wp.vec4d),
                            cell_of: wp.array(dtype=wp.int64), normal: wp.array(dtype=wp.vec2d),
                            point: wp.array(dtype=wp.vec2d), area: wp.array(dtype=wp.float64)):
    k = wp.tid()
    c = cell_of[k]
    n = normal[k]
    p = point[k]
    offset = p[0] * n[0] + p[1] * n[1]
    total = wp.float64(0.0)
    for e in range(int(edge_off[c]), int(edge_off[c + wp.int64(1)])):
        ab = edges[e]
        da = ab[0] * n[0] + ab[1] * n[1] - offset
        db = ab[2] * n[0] + ab[3] * n[1] - offset
        kept = wp.float64(0.0)
        if da <= wp.float64(0.0) and db <= wp.float64(0.0):
            kept = wp.float64(1.0)
        elif da <= wp.float64(0.0):
            kept = da / (da - db)
        elif db <= wp.float64(0.0):
            kept = wp.float64(1.0) - da / (da - db)
        cross = ab[0] * ab[3] - ab[1] * ab[2] + (ab[2] - ab[0]) * p[1] - (ab[3] - ab[1]) * p[0]
        total += cross * kept
    area[k] = wp.float64(0.5) * total
