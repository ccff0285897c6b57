"""The Warp backend's glue kernels: what keeps a whole take on the device between the solve stages.

:class:`lgi_gpu.kernels.stages.WarpStages` runs the paper's solve stages
(:func:`lgi_gpu.core.pipeline.paper_stages`) on device arrays, with the stage kernels of
``lgi_gpu.kernels`` (containment, projection, choice, blend) and, between them, these kernels in
place of the NumPy glue of :class:`lgi_gpu.core.backends.NumpyStages`:

* pairs from the present mask: exclusive scan of the (F * J) mask -> pair id of each (frame, bundle),
  each pair's frame, bundle and marker (frame-major, the order of ``np.nonzero``);
* span projection and the local frames, in float64 as the oracle's inputs are formed
  (``x - N @ f32(x - origin)``, then ``f32(spanned - anchor)``);
* outside pairs (no candidate) flagged and compacted by a scan, for the hull projection;
* one candidate list per pair in ascending simplex id: an inside pair has only containment
  candidates, an outside pair only hull candidates, so a per-pair copy (count / scan / copy)
  gives the oracle's lexsorted order;
* the own distance (float64, as the oracle computes it) added to the neighbour-fit cost;
* the chosen simplex, shape ids, weights and residual gathered into (F, J) arrays;
* the dense blend of a listed subset of frames (those sharing one set of present markers), with
  four (shape, weight) pairs per bundle or any number K.

Host <-> device traffic of a take: markers (float64) and the present mask up; three scalar reads
(the totals that size the candidate arrays: containment candidates, outside pairs, hull
candidates); each distinct stitching CSR up once; the (F, J) results and float32 vertices down.
"""

from __future__ import annotations

import warp as wp

from lgi_gpu.kernels.blend import blended_vertex

__all__ = ["pair_index_kernel", "span_local_kernel", "local_markers_kernel", "outside_flag_kernel",
           "compact_outside_kernel", "merged_count_kernel", "merged_fill_kernel", "candidate_pairs_kernel",
           "total_cost_kernel", "gather_kernel", "blend_frames_kernel", "blend_frames_any_kernel"]


# ------------------------------------------------------------------------------------------
# Kernels: the glue between the stages
# ------------------------------------------------------------------------------------------

@wp.kernel
def pair_index_kernel(present: wp.array(dtype=wp.int32), scan: wp.array(dtype=wp.int32), n_bundles: int,
                      markers: wp.array2d(dtype=wp.vec3d), pair_of: wp.array2d(dtype=wp.int32),
                      pair_frame: wp.array(dtype=wp.int32), pair_bundle: wp.array(dtype=wp.int32),
                      pair_markers: wp.array(dtype=wp.vec3d)):
    i = wp.tid()
    f = i // n_bundles
    j = i - f * n_bundles
    if present[i] != 0:
        p = scan[i]
        pair_of[f, j] = p
        pair_frame[p] = f
        pair_bundle[p] = j
        pair_markers[p] = markers[f, j]
    else:
        pair_of[f, j] = -1


@wp.func
def to_f32(x: wp.vec3d) -> wp.vec3f:
    return wp.vec3f(wp.float32(x[0]), wp.float32(x[1]), wp.float32(x[2]))


@wp.func
def to_f64(x: wp.vec3f) -> wp.vec3d:
    return wp.vec3d(wp.float64(x[0]), wp.float64(x[1]), wp.float64(x[2]))


@wp.kernel
def local_markers_kernel(markers: wp.array2d(dtype=wp.vec3d), anchor: wp.array(dtype=wp.vec3d),
                         local: wp.array2d(dtype=wp.vec3f)):
    """Markers in the bundles' local frames, f32(x - anchor[j]) (NaN stays NaN, never read)."""
    f, j = wp.tid()
    local[f, j] = to_f32(markers[f, j] - anchor[j])


@wp.kernel
def span_local_kernel(pair_markers: wp.array(dtype=wp.vec3d), pair_bundle: wp.array(dtype=wp.int32),
                      span_origin: wp.array(dtype=wp.vec3d), span_normal: wp.array(dtype=wp.mat33f),
                      anchor: wp.array(dtype=wp.vec3d), points: wp.array(dtype=wp.vec3f),
                      spanned: wp.array(dtype=wp.vec3d)):
    """Each pair's span projection in global float64 coordinates (for the containment weights) and
    in its bundle's local float32 frame: ``x - N @ f32(x - origin)``, then ``f32(spanned - anchor)``."""
    p = wp.tid()
    j = pair_bundle[p]
    x = pair_markers[p]
    offset = to_f32(x - span_origin[j])
    removed = span_normal[j] @ offset
    spanned[p] = x - to_f64(removed)
    points[p] = to_f32(spanned[p] - anchor[j])


@wp.kernel
def outside_flag_kernel(offsets: wp.array(dtype=wp.int32), flags: wp.array(dtype=wp.int32)):
    p = wp.tid()
    flag = int(0)
    if offsets[p + 1] == offsets[p]:
        flag = 1
    flags[p] = flag


@wp.kernel
def compact_outside_kernel(flags: wp.array(dtype=wp.int32), slot: wp.array(dtype=wp.int32),
                           points: wp.array(dtype=wp.vec3f), pair_bundle: wp.array(dtype=wp.int32),
                           spanned: wp.array(dtype=wp.vec3d),
                           o_pair: wp.array(dtype=wp.int32), o_points: wp.array(dtype=wp.vec3f),
                           o_bundle: wp.array(dtype=wp.int32), o_spanned: wp.array(dtype=wp.vec3d)):
    p = wp.tid()
    if flags[p] != 0:
        k = slot[p]
        o_pair[k] = p
        o_points[k] = points[p]
        o_bundle[k] = pair_bundle[p]
        o_spanned[k] = spanned[p]


@wp.kernel
def merged_count_kernel(in_offsets: wp.array(dtype=wp.int32), flags: wp.array(dtype=wp.int32),
                        slot: wp.array(dtype=wp.int32), o_offsets: wp.array(dtype=wp.int32),
                        counts: wp.array(dtype=wp.int32)):
    p = wp.tid()
    if flags[p] != 0:
        k = slot[p]
        counts[p] = o_offsets[k + 1] - o_offsets[k]
    else:
        counts[p] = in_offsets[p + 1] - in_offsets[p]


@wp.kernel
def merged_fill_kernel(in_offsets: wp.array(dtype=wp.int32), in_simplex: wp.array(dtype=wp.int32),
                       in_weights: wp.array(dtype=wp.vec4f), flags: wp.array(dtype=wp.int32),
                       slot: wp.array(dtype=wp.int32), o_offsets: wp.array(dtype=wp.int32),
                       o_simplex: wp.array(dtype=wp.int32), o_weights: wp.array(dtype=wp.vec4f),
                       offsets: wp.array(dtype=wp.int32), pair_bundle: wp.array(dtype=wp.int32),
                       simplex: wp.array(dtype=wp.int32), weights: wp.array(dtype=wp.vec4f),
                       cand_pair: wp.array(dtype=wp.int32), cand_bundle: wp.array(dtype=wp.int32)):
    p = wp.tid()
    row = offsets[p]
    j = pair_bundle[p]
    if flags[p] != 0:
        k = slot[p]
        for r in range(o_offsets[k], o_offsets[k + 1]):
            simplex[row] = o_simplex[r]
            weights[row] = o_weights[r]
            cand_pair[row] = p
            cand_bundle[row] = j
            row += 1
    else:
        for r in range(in_offsets[p], in_offsets[p + 1]):
            simplex[row] = in_simplex[r]
            weights[row] = in_weights[r]
            cand_pair[row] = p
            cand_bundle[row] = j
            row += 1


@wp.kernel
def candidate_pairs_kernel(offsets: wp.array(dtype=wp.int32), pair_bundle: wp.array(dtype=wp.int32),
                           cand_pair: wp.array(dtype=wp.int32), cand_bundle: wp.array(dtype=wp.int32)):
    """(pair, bundle) of every candidate row of a CSR (when no pair is outside)."""
    p = wp.tid()
    j = pair_bundle[p]
    for r in range(offsets[p], offsets[p + 1]):
        cand_pair[r] = p
        cand_bundle[r] = j


@wp.kernel
def total_cost_kernel(reproduced: wp.array(dtype=wp.vec3f), fit: wp.array(dtype=wp.float32),
                      cand_pair: wp.array(dtype=wp.int32), cand_bundle: wp.array(dtype=wp.int32),
                      pair_markers: wp.array(dtype=wp.vec3d), anchor: wp.array(dtype=wp.vec3d),
                      cost: wp.array(dtype=wp.float32)):
    """fit + own distance, as the staged path adds them on the host: float64, then float32."""
    c = wp.tid()
    d = pair_markers[cand_pair[c]] - (to_f64(reproduced[c]) + anchor[cand_bundle[c]])
    own = wp.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    cost[c] = wp.float32(wp.float64(fit[c]) + own)


@wp.kernel
def gather_kernel(pair_of: wp.array2d(dtype=wp.int32), chosen: wp.array(dtype=wp.int32),
                  simplex: wp.array(dtype=wp.int32), weights: wp.array(dtype=wp.vec4f),
                  reproduced: wp.array(dtype=wp.vec3f), pair_markers: wp.array(dtype=wp.vec3d),
                  anchor: wp.array(dtype=wp.vec3d), inside_flags: wp.array(dtype=wp.int32),
                  simplex_shapes: wp.array(dtype=wp.vec4i),
                  out_simplex: wp.array2d(dtype=wp.int32), out_shapes: wp.array2d(dtype=wp.vec4i),
                  out_weights: wp.array2d(dtype=wp.vec4f), out_residual: wp.array2d(dtype=wp.vec3d),
                  out_residual32: wp.array2d(dtype=wp.vec3f), out_inside: wp.array2d(dtype=wp.int32)):
    f, j = wp.tid()
    p = pair_of[f, j]
    if p >= 0:
        r = chosen[p]
        s = simplex[r]
        residual = pair_markers[p] - (to_f64(reproduced[r]) + anchor[j])
        out_simplex[f, j] = s
        out_shapes[f, j] = simplex_shapes[s]
        out_weights[f, j] = weights[r]
        out_residual[f, j] = residual
        out_residual32[f, j] = to_f32(residual)
        out_inside[f, j] = 1 - inside_flags[p]
    else:  # missing: the neutral with weight 1, never blended
        out_simplex[f, j] = -1
        out_shapes[f, j] = wp.vec4i(0, 0, 0, 0)
        out_weights[f, j] = wp.vec4f(1.0, 0.0, 0.0, 0.0)
        out_residual[f, j] = wp.vec3d(0.0, 0.0, 0.0)
        out_residual32[f, j] = wp.vec3f(0.0, 0.0, 0.0)
        out_inside[f, j] = 0


@wp.kernel
def blend_frames_kernel(neutral: wp.array(dtype=wp.vec3f), shapes: wp.array2d(dtype=wp.vec3f),
                        shape_ids: wp.array2d(dtype=wp.vec4i), weights: wp.array2d(dtype=wp.vec4f),
                        residual: wp.array2d(dtype=wp.vec3f), stitch_offsets: wp.array(dtype=wp.int32),
                        stitch_bundles: wp.array(dtype=wp.int32), stitch_weights: wp.array(dtype=wp.float32),
                        frames: wp.array(dtype=wp.int32), out: wp.array2d(dtype=wp.vec3f)):
    """:func:`lgi_gpu.kernels.blend.blend_vertices_kernel` for a listed subset of frames: row k of
    ``out`` is frame ``frames[k]``."""
    k, v = wp.tid()
    out[k, v] = blended_vertex(frames[k], v, neutral, shapes, shape_ids, weights, residual, stitch_offsets,
                               stitch_bundles, stitch_weights)


@wp.kernel
def blend_frames_any_kernel(neutral: wp.array(dtype=wp.vec3f), shapes: wp.array2d(dtype=wp.vec3f),
                            shape_ids: wp.array3d(dtype=wp.int32), weights: wp.array3d(dtype=wp.float32),
                            residual: wp.array2d(dtype=wp.vec3f), stitch_offsets: wp.array(dtype=wp.int32),
                            stitch_bundles: wp.array(dtype=wp.int32), stitch_weights: wp.array(dtype=wp.float32),
                            frames: wp.array(dtype=wp.int32), out: wp.array2d(dtype=wp.vec3f)):
    """:func:`blend_frames_kernel` with any number K of (shape, weight) pairs per bundle (the
    smoothed local geometry): ``d = sum_k w_k shapes[s_k, v] + residual``."""
    k, v = wp.tid()
    f = frames[k]
    acc = wp.vec3f(0.0, 0.0, 0.0)
    for e in range(stitch_offsets[v], stitch_offsets[v + 1]):
        b = stitch_bundles[e]
        local = residual[f, b]
        for q in range(shape_ids.shape[2]):
            local += weights[f, b, q] * shapes[shape_ids[f, b, q], v]
        acc += stitch_weights[e] * local
    out[k, v] = neutral[v] + acc
