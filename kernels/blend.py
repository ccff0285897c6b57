"""The dense blend: every vertex of every frame in one launch, one output per thread.

x[f, v] = x0[v] + sum_e W[e] * (sum_k w[f, b_e, k] * shapes[s[f, b_e, k], v] + residual[f, b_e])
over the natural-neighbour entries e of vertex v (CSR). The launch is (frames, vertices) with the
vertex fastest, so neighbouring threads read neighbouring rows of the same shapes.
"""

from __future__ import annotations

import warp as wp

__all__ = ["blend_vertices"]


def blend_vertices(neutral: wp.array, shapes: wp.array, shape_ids: wp.array, weights: wp.array,
                   residual: wp.array, stitch_offsets: wp.array, stitch_bundles: wp.array,
                   stitch_weights: wp.array, out: wp.array | None = None) -> wp.array:
    """Blend the chosen local geometry of every bundle into dense meshes.

    Parameters
    ----------
    neutral : (V,) vec3f ; shapes : (S + 1, V) vec3f
    shape_ids : (F, J) vec4i ; weights : (F, J) vec4f ; residual : (F, J) vec3f
    stitch_offsets : (V + 1,) int32 ; stitch_bundles : (W,) int32 ; stitch_weights : (W,) float32
    out : (F, V) vec3f, optional
        Written in place when given.

    Returns
    -------
    (F, V) vec3f on the inputs' device
    """
    device = shape_ids.device
    n_frames, n_vertices = shape_ids.shape[0], neutral.shape[0]
    if out is None:
        out = wp.empty((n_frames, n_vertices), dtype=wp.vec3f, device=device)
    wp.launch(blend_vertices_kernel, dim=(n_frames, n_vertices),
              inputs=[neutral, shapes, shape_ids, weights, residual, stitch_offsets, stitch_bundles,
                      stitch_weights], outputs=[out], device=device)
    return out


@wp.func
def blended_vertex(f: int, v: int, neutral: wp.array(dtype=wp.vec3f), shapes: wp.array2d(dtype=wp.vec3f),
                   shape_ids: wp.array2d(dtype=wp.vec4i), weights: wp.array2d(dtype=wp.vec4f),
                   residual: wp.array2d(dtype=wp.vec3f), stitch_offsets: wp.array(dtype=wp.int32),
                   stitch_bundles: wp.array(dtype=wp.int32), stitch_weights: wp.array(dtype=wp.float32)) -> wp.vec3f:
    """Vertex ``v`` of frame ``f``: the neutral plus its stitching-weighted sum of the bundles' local
    geometry (four blended shapes and the bundle's residual)."""
    acc = wp.vec3f(0.0, 0.0, 0.0)
    for e in range(stitch_offsets[v], stitch_offsets[v + 1]):
        b = stitch_bundles[e]
        ids = shape_ids[f, b]
        w = weights[f, b]
        local = (w[0] * shapes[ids[0], v] + w[1] * shapes[ids[1], v] + w[2] * shapes[ids[2], v]
                 + w[3] * shapes[ids[3], v] + residual[f, b])
        acc += stitch_weights[e] * local
    return neutral[v] + acc


@wp.kernel
def blend_vertices_kernel(neutral: wp.array(dtype=wp.vec3f), shapes: wp.array2d(dtype=wp.vec3f),
                          shape_ids: wp.array2d(dtype=wp.vec4i), weights: wp.array2d(dtype=wp.vec4f),
                          residual: wp.array2d(dtype=wp.vec3f), stitch_offsets: wp.array(dtype=wp.int32),
                          stitch_bundles: wp.array(dtype=wp.int32), stitch_weights: wp.array(dtype=wp.float32),
                          out: wp.array2d(dtype=wp.vec3f)):
    f, v = wp.tid()
    out[f, v] = blended_vertex(f, v, neutral, shapes, shape_ids, weights, residual, stitch_offsets,
                               stitch_bundles, stitch_weights)
