"""A whole take solved on the device: one upload of the markers, one download of the results.

:func:`solve_on_device` runs the solve stages of :func:`lgi_gpu.pipeline.solve` with every
intermediate array on the device, using the stage kernels of ``lgi_gpu.kernels`` (containment,
projection, choice, blend) and, between them, small kernels of this module in place of the
host-side glue of the staged path:

1. pairs from the present mask: exclusive scan of the (F * J) mask -> pair id of each
   (frame, bundle), and each pair's frame and bundle (frame-major, the order of ``np.nonzero``);
2. span projection and the local frames, in float64 as the staged path computes them on the host
   (``x - N @ f32(x - origin)``, then ``f32(spanned - anchor)``), so the kernels get identical inputs;
3. containment (count / scan / fill, :func:`lgi_gpu.kernels.containment.containing_simplices`);
4. outside pairs (no candidate) flagged and compacted by a scan; hull projection for them
   (:func:`lgi_gpu.kernels.projection.project_outside`);
5. one candidate list per pair in ascending simplex id: an inside pair has only containment
   candidates, an outside pair only hull candidates, so a per-pair copy (count / scan / copy)
   gives the staged path's lexsorted order;
6. reproduced points, own distance (float64, as the host computes it) and neighbour-fit costs;
7. the choice along time (one thread per bundle);
8. the chosen simplex, shape ids, weights and residual gathered into (F, J) arrays;
9. the dense blend: frames whose present mask is all-present with the index's CSR, every other
   distinct mask with its own CSR (given by ``weights_for_mask``), frames with no marker left as
   the neutral.

Host <-> device traffic: markers (float64) and the present mask up; three scalar reads (the
totals that size the candidate arrays: containment candidates, outside pairs, hull candidates);
the CSR of each distinct partial mask up; the (F, J) results and float32 vertices down.

Results equal the staged Warp path (same kernels on the same float32 inputs): choices, shape ids
and inside flags identical, weights identical, residuals and vertices identical up to the
floating-point contraction a compiler may apply differently in these kernels (float32 ulps).
"""

from __future__ import annotations

import numpy as np
import warp as wp

from lgi_gpu.fallback.solve import TIE_RELATIVE, TIE_TOLERANCE
from lgi_gpu.kernels import blend, choice, containment, projection
from lgi_gpu.kernels.blend import blended_vertex
from lgi_gpu.kernels.containment import CONTAINMENT_TOLERANCE_F32, exclusive_offsets
from lgi_gpu.kernels.device_index import DeviceIndex
from lgi_gpu.kernels.projection import PROJECTION_TOLERANCE_F32

__all__ = ["solve_on_device", "BLEND_BYTES_PER_LAUNCH"]

# The dense output is blended and downloaded in chunks of frames of at most this many bytes.
BLEND_BYTES_PER_LAUNCH = 1 << 30


# ------------------------------------------------------------------------------------------
# Kernels: the glue between the stages
# ------------------------------------------------------------------------------------------

@wp.kernel
def pair_index_kernel(present: wp.array(dtype=wp.int32), scan: wp.array(dtype=wp.int32), n_bundles: int,
                      pair_of: wp.array2d(dtype=wp.int32), pair_frame: wp.array(dtype=wp.int32),
                      pair_bundle: wp.array(dtype=wp.int32)):
    i = wp.tid()
    f = i // n_bundles
    j = i - f * n_bundles
    if present[i] != 0:
        p = scan[i]
        pair_of[f, j] = p
        pair_frame[p] = f
        pair_bundle[p] = j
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
def span_local_kernel(markers: wp.array2d(dtype=wp.vec3d), pair_frame: wp.array(dtype=wp.int32),
                      pair_bundle: wp.array(dtype=wp.int32), span_origin: wp.array(dtype=wp.vec3d),
                      span_normal: wp.array(dtype=wp.mat33f), anchor: wp.array(dtype=wp.vec3d),
                      pair_markers: wp.array(dtype=wp.vec3d), points: wp.array(dtype=wp.vec3f),
                      spanned: wp.array(dtype=wp.vec3d)):
    """Each pair's marker (float64) and its span projection in its bundle's local frame (float32)
    and in global float64 coordinates (for the containment weights), computed as
    WarpBackend.project_to_span and DeviceIndex.to_local do it."""
    p = wp.tid()
    j = pair_bundle[p]
    x = markers[pair_frame[p], j]
    pair_markers[p] = x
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
                        frames: wp.array(dtype=wp.int32), first_frame: int, out: wp.array2d(dtype=wp.vec3f)):
    """:func:`lgi_gpu.kernels.blend.blend_vertices_kernel` for a listed subset of frames, written at
    row ``frames[k] - first_frame`` of ``out``."""
    k, v = wp.tid()
    f = frames[k]
    out[f - first_frame, v] = blended_vertex(f, v, neutral, shapes, shape_ids, weights, residual, stitch_offsets,
                                             stitch_bundles, stitch_weights)


# ------------------------------------------------------------------------------------------
# Host side
# ------------------------------------------------------------------------------------------

def _device_extras(dindex: DeviceIndex, index):
    """Float64 anchors and span origins, the all-present stitching CSR: cached on the DeviceIndex."""
    extras = getattr(dindex, "_batch_extras", None)
    if extras is None:
        up = lambda a, t: wp.array(a, dtype=t, device=dindex.device)  # noqa: E731
        extras = dict(
            anchor=up(np.ascontiguousarray(dindex.anchor, dtype=np.float64), wp.vec3d),
            span_origin=up(np.ascontiguousarray(index.span_origin, dtype=np.float64), wp.vec3d),
            span_normal=up(np.ascontiguousarray(np.eye(3)[None] - index.span_projector, dtype=np.float32),
                           wp.mat33f),
            full_csr=_upload_csr((index.stitch_offsets, index.stitch_bundles, index.stitch_weights), dindex.device),
        )
        dindex._batch_extras = extras
    return extras


def _upload_csr(csr, device):
    offsets, bundles, weights = csr
    return (wp.array(np.ascontiguousarray(offsets, dtype=np.int32), dtype=wp.int32, device=device),
            wp.array(np.ascontiguousarray(bundles, dtype=np.int32), dtype=wp.int32, device=device),
            wp.array(np.ascontiguousarray(weights, dtype=np.float32), dtype=wp.float32, device=device))


def _scan(flags: wp.array) -> wp.array:
    out = wp.empty_like(flags)
    wp.utils.array_scan(flags, out, inclusive=False)
    return out


def _total(offsets: wp.array) -> int:
    return int(offsets[offsets.shape[0] - 1:].numpy()[0])


def solve_on_device(index, dindex: DeviceIndex, markers: np.ndarray, present: np.ndarray, *,
                    temporal_weight: float, tie_tolerance: float = TIE_TOLERANCE, tie_relative: float = TIE_RELATIVE,
                    weights_for_mask=None, vertices: bool = True,
                    containment_tolerance: float = CONTAINMENT_TOLERANCE_F32,
                    projection_tolerance: float = PROJECTION_TOLERANCE_F32) -> dict:
    """Solve a whole take on ``dindex.device``; see the module docstring for the stages.

    Parameters
    ----------
    index : LgiIndex
    dindex : DeviceIndex
        ``index`` on the device (:func:`lgi_gpu.kernels.device_index.device_index`).
    markers : (F, J, 3) float array, NaN where missing ; present : (F, J) bool
    temporal_weight, tie_tolerance, tie_relative : float
        As in :func:`lgi_gpu.fallback.solve.choose_over_time`.
    weights_for_mask : callable or None
        ``mask (J,) bool -> (offsets, bundles, weights)``: the stitching CSR of a partial mask.
        Frames with all markers use the index's CSR (uploaded once, cached). When None, frames
        with some (not all) markers missing are not blended: their rows of ``vertices`` are NaN
        and they are listed in ``unblended_frames``.
    vertices : bool
        Skip the blend when False (``vertices`` is then (0, V, 3)).

    Returns
    -------
    dict of NumPy arrays: simplex (F, J) int64, shape_ids (F, J, 4) int64, weights (F, J, 4)
    float64, residual (F, J, 3) float64, inside (F, J) bool, vertices (F, V, 3) float32,
    unblended_frames (K,) int64, n_outside (int), n_candidates (int).
    """
    device = dindex.device
    markers = np.asarray(markers, dtype=np.float64)
    present = np.asarray(present, dtype=bool)
    n_frames, n_bundles = present.shape
    n_pairs = int(np.count_nonzero(present))
    extras = _device_extras(dindex, index)
    anchor = extras["anchor"]

    # Upload: the markers (float64) and the mask (flat, one trailing 0 for the scan).
    markers_d = wp.array(np.ascontiguousarray(markers), dtype=wp.vec3d, device=device)
    present_flat = np.zeros(n_frames * n_bundles + 1, dtype=np.int32)
    present_flat[:-1] = present.ravel()
    present_flat_d = wp.array(present_flat, dtype=wp.int32, device=device)
    present_d = present_flat_d[:n_frames * n_bundles].reshape((n_frames, n_bundles))

    # 1. Pairs.
    pair_of = wp.empty((n_frames, n_bundles), dtype=wp.int32, device=device)
    pair_frame = wp.empty(n_pairs, dtype=wp.int32, device=device)
    pair_bundle = wp.empty(n_pairs, dtype=wp.int32, device=device)
    wp.launch(pair_index_kernel, dim=n_frames * n_bundles, inputs=[present_flat_d, _scan(present_flat_d), n_bundles],
              outputs=[pair_of, pair_frame, pair_bundle], device=device)

    out_simplex = wp.empty((n_frames, n_bundles), dtype=wp.int32, device=device)
    out_shapes = wp.empty((n_frames, n_bundles), dtype=wp.vec4i, device=device)
    out_weights = wp.empty((n_frames, n_bundles), dtype=wp.vec4f, device=device)
    out_residual = wp.empty((n_frames, n_bundles), dtype=wp.vec3d, device=device)
    out_residual32 = wp.empty((n_frames, n_bundles), dtype=wp.vec3f, device=device)
    out_inside = wp.empty((n_frames, n_bundles), dtype=wp.int32, device=device)
    n_outside = n_candidates = 0
    if n_pairs:
        # 2. Span projection, local frames.
        pair_markers = wp.empty(n_pairs, dtype=wp.vec3d, device=device)
        points = wp.empty(n_pairs, dtype=wp.vec3f, device=device)
        spanned = wp.empty(n_pairs, dtype=wp.vec3d, device=device)
        wp.launch(span_local_kernel, dim=n_pairs,
                  inputs=[markers_d, pair_frame, pair_bundle, extras["span_origin"], extras["span_normal"], anchor],
                  outputs=[pair_markers, points, spanned], device=device)
        # 3. Containment (float32 preselection, the oracle's float64 test and weights).
        in_offsets, in_simplex, in_weights = containment.containing_simplices(
            points, pair_bundle, dindex, float(containment_tolerance),
            exact=(spanned, *containment.exact_weights_arguments(index, device)),
            exact_tolerance=float(containment_tolerance) - CONTAINMENT_TOLERANCE_F32)
        n_inside_candidates = int(in_simplex.shape[0])
        # 4. Outside pairs: flagged, compacted, projected onto the hull.
        flags = wp.zeros(n_pairs + 1, dtype=wp.int32, device=device)
        wp.launch(outside_flag_kernel, dim=n_pairs, inputs=[in_offsets], outputs=[flags], device=device)
        slot, n_outside = exclusive_offsets(flags)
        if n_outside:
            o_pair = wp.empty(n_outside, dtype=wp.int32, device=device)
            o_points = wp.empty(n_outside, dtype=wp.vec3f, device=device)
            o_bundle = wp.empty(n_outside, dtype=wp.int32, device=device)
            o_spanned = wp.empty(n_outside, dtype=wp.vec3d, device=device)
            wp.launch(compact_outside_kernel, dim=n_pairs, inputs=[flags, slot, points, pair_bundle, spanned],
                      outputs=[o_pair, o_points, o_bundle, o_spanned], device=device)
            _, o_offsets, o_simplex, o_weights, _ = projection.project_outside(
                o_points, o_bundle, dindex, float(projection_tolerance),
                exact=(o_spanned, *projection.exact_projection_arguments(index, dindex)))
            # 5. One list per pair, ascending simplex id.
            counts = wp.zeros(n_pairs + 1, dtype=wp.int32, device=device)
            wp.launch(merged_count_kernel, dim=n_pairs, inputs=[in_offsets, flags, slot, o_offsets],
                      outputs=[counts], device=device)
            offsets = _scan(counts)
            n_candidates = n_inside_candidates + int(o_simplex.shape[0])
            simplex = wp.empty(n_candidates, dtype=wp.int32, device=device)
            weights = wp.empty(n_candidates, dtype=wp.vec4f, device=device)
            cand_pair = wp.empty(n_candidates, dtype=wp.int32, device=device)
            cand_bundle = wp.empty(n_candidates, dtype=wp.int32, device=device)
            wp.launch(merged_fill_kernel, dim=n_pairs,
                      inputs=[in_offsets, in_simplex, in_weights, flags, slot, o_offsets, o_simplex, o_weights,
                              offsets, pair_bundle],
                      outputs=[simplex, weights, cand_pair, cand_bundle], device=device)
        else:
            offsets, simplex, weights, n_candidates = in_offsets, in_simplex, in_weights, n_inside_candidates
            cand_pair = wp.empty(n_candidates, dtype=wp.int32, device=device)
            cand_bundle = wp.empty(n_candidates, dtype=wp.int32, device=device)
            wp.launch(candidate_pairs_kernel, dim=n_pairs, inputs=[offsets, pair_bundle],
                      outputs=[cand_pair, cand_bundle], device=device)
        # 6. Costs: reproduced points, own distance, neighbour fit.
        reproduced = choice.reproduced_points(simplex, weights, cand_bundle, dindex)
        local_markers = wp.empty((n_frames, n_bundles), dtype=wp.vec3f, device=device)
        wp.launch(local_markers_kernel, dim=(n_frames, n_bundles), inputs=[markers_d, anchor],
                  outputs=[local_markers], device=device)
        fit = choice.neighbour_fit_costs(cand_pair, simplex, weights, pair_frame, pair_bundle, local_markers,
                                         present_d, dindex)
        cost = wp.empty(n_candidates, dtype=wp.float32, device=device)
        wp.launch(total_cost_kernel, dim=n_candidates,
                  inputs=[reproduced, fit, cand_pair, cand_bundle, pair_markers, anchor], outputs=[cost],
                  device=device)
        # 7. The choice along time.
        chosen = choice.choose_over_time(offsets, simplex, cost, pair_of, dindex, float(temporal_weight),
                                         float(tie_tolerance), float(tie_relative))
    else:  # no marker at all: every output is the "missing" value
        chosen = simplex = cand_pair = wp.zeros(1, dtype=wp.int32, device=device)
        weights = wp.zeros(1, dtype=wp.vec4f, device=device)
        reproduced = wp.zeros(1, dtype=wp.vec3f, device=device)
        pair_markers = wp.zeros(1, dtype=wp.vec3d, device=device)
        flags = wp.zeros(1, dtype=wp.int32, device=device)
    # 8. Gather into (F, J).
    wp.launch(gather_kernel, dim=(n_frames, n_bundles),
              inputs=[pair_of, chosen, simplex, weights, reproduced, pair_markers, anchor, flags,
                      dindex.simplex_shapes],
              outputs=[out_simplex, out_shapes, out_weights, out_residual, out_residual32, out_inside], device=device)

    # 9. The blend, and the download.
    dense, unblended = _blend(index, dindex, extras, present, out_shapes, out_weights, out_residual32,
                              weights_for_mask, vertices)
    return dict(simplex=out_simplex.numpy().astype(np.int64), shape_ids=out_shapes.numpy().astype(np.int64),
                weights=out_weights.numpy().astype(np.float64), residual=out_residual.numpy(),
                inside=out_inside.numpy().astype(bool), vertices=dense, unblended_frames=unblended,
                n_outside=int(n_outside), n_candidates=int(n_candidates))


def _blend(index, dindex, extras, present, shape_ids, weights, residual, weights_for_mask, vertices):
    """(F, V, 3) float32 host array and the frames left unblended (see :func:`solve_on_device`)."""
    n_frames, n_bundles = present.shape
    n_vertices = index.n_vertices
    if not vertices:
        return np.zeros((0, n_vertices, 3), np.float32), np.zeros(0, np.int64)
    device = dindex.device
    neutral, shapes = dindex.mesh()
    dense = np.empty((n_frames, n_vertices, 3), dtype=np.float32)
    if n_frames == 0:
        return dense, np.zeros(0, np.int64)
    full = present.all(axis=1)
    # Groups of frames sharing a present mask: (frames, device CSR). All-present frames first.
    groups, unblended, empty = [], [], np.flatnonzero(~present.any(axis=1))
    if full.all():
        groups.append((None, extras["full_csr"]))  # every frame: the blend kernel on frame ranges
    else:
        if full.any():
            groups.append((np.flatnonzero(full), extras["full_csr"]))
        partial = np.flatnonzero(~full & present.any(axis=1))
        if partial.size:
            masks, inverse = np.unique(present[partial], axis=0, return_inverse=True)
            inverse = inverse.ravel()
            for m, mask in enumerate(masks):
                frames = partial[inverse == m]
                if weights_for_mask is None:
                    unblended.append(frames)
                else:
                    groups.append((frames, _upload_csr(weights_for_mask(mask), device)))
    frame_lists = [(None if frames is None else wp.array(frames.astype(np.int32), dtype=wp.int32, device=device),
                    frames, csr) for frames, csr in groups]

    chunk = max(1, BLEND_BYTES_PER_LAUNCH // (12 * n_vertices))
    buffer = wp.empty((min(chunk, n_frames), n_vertices), dtype=wp.vec3f, device=device)
    host = wp.array(dense.reshape(n_frames * n_vertices, 3), dtype=wp.vec3f, device="cpu", copy=False)
    for start in range(0, n_frames, chunk):
        stop = min(start + chunk, n_frames)
        out = buffer[:stop - start]
        for frames_d, frames, csr in frame_lists:
            if frames is None:
                blend.blend_vertices(neutral, shapes, shape_ids[start:stop], weights[start:stop],
                                     residual[start:stop], *csr, out=out)
                continue
            lo, hi = np.searchsorted(frames, [start, stop])
            if hi > lo:
                wp.launch(blend_frames_kernel, dim=(int(hi - lo), n_vertices),
                          inputs=[neutral, shapes, shape_ids, weights, residual, *csr, frames_d[int(lo):int(hi)],
                                  start],
                          outputs=[out], device=device)
        wp.copy(host, out, dest_offset=start * n_vertices, src_offset=0, count=(stop - start) * n_vertices)
    wp.synchronize_device(device)
    if empty.size:
        dense[empty] = index.neutral  # no marker at all: nothing to reconstruct from
    unblended = np.concatenate(unblended) if unblended else np.zeros(0, np.int64)
    if unblended.size:
        dense[unblended] = np.nan
    return dense, np.sort(unblended).astype(np.int64)
