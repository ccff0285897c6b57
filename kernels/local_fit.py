"""The neighbourhood fit's per-frame stages as Warp kernels (twins of :mod:`lgi_gpu.fallback.local_fit`).

Every (frame, row), (frame, bundle, row) and (frame, vertex) is one thread writing one output, so
results do not depend on scheduling. Float64 throughout: the dual coefficients ``beta`` and
``alpha`` scale like 1 / noise and cancel in the blend, so float32 would lose the clean-marker
accuracy (see the oracle's docstring). The inverses themselves are computed on the host in float64,
once per set of present markers (:func:`lgi_gpu.fallback.local_fit.fit_operators`).
"""

from __future__ import annotations

import warp as wp

__all__ = ["global_coefficients", "local_coefficients", "blend_fit"]


@wp.kernel
def all_present_product_kernel(full_global: wp.array2d(dtype=wp.float64), frame_operator: wp.array(dtype=wp.int32),
                               row_present: wp.array2d(dtype=wp.int32), displacement: wp.array2d(dtype=wp.float64),
                               y: wp.array2d(dtype=wp.float64)):
    f, i = wp.tid()
    o = frame_operator[f]
    acc = wp.float64(0.0)
    for k in range(displacement.shape[1]):
        if row_present[o, k] != 0:
            acc += full_global[i, k] * displacement[f, k]
    y[f, i] = acc


@wp.kernel
def global_schur_kernel(y: wp.array2d(dtype=wp.float64), frame_operator: wp.array(dtype=wp.int32),
                        offsets: wp.array(dtype=wp.int64), missing_rows: wp.array(dtype=wp.int64),
                        schur_offsets: wp.array(dtype=wp.int64), schur: wp.array(dtype=wp.float64),
                        z: wp.array2d(dtype=wp.float64)):
    f, a = wp.tid()
    o = frame_operator[f]
    start = offsets[o]
    k = int(offsets[o + 1] - start)
    acc = wp.float64(0.0)
    if a < k:
        base = schur_offsets[o] + wp.int64(a * k)
        for b in range(k):
            acc += schur[base + wp.int64(b)] * y[f, int(missing_rows[start + wp.int64(b)])]
    z[f, a] = acc


@wp.kernel
def global_correction_kernel(full_global: wp.array2d(dtype=wp.float64), y: wp.array2d(dtype=wp.float64),
                             z: wp.array2d(dtype=wp.float64), frame_operator: wp.array(dtype=wp.int32),
                             row_present: wp.array2d(dtype=wp.int32), offsets: wp.array(dtype=wp.int64),
                             missing_rows: wp.array(dtype=wp.int64), beta: wp.array2d(dtype=wp.float64)):
    f, i = wp.tid()
    o = frame_operator[f]
    value = wp.float64(0.0)
    if row_present[o, i] != 0:
        value = y[f, i]
        start = offsets[o]
        k = int(offsets[o + 1] - start)
        for a in range(k):
            value -= full_global[int(missing_rows[start + wp.int64(a)]), i] * z[f, a]
    beta[f, i] = value


def global_coefficients(full_global: wp.array, frame_operator: wp.array, row_present: wp.array, offsets: wp.array,
                        missing_rows: wp.array, schur_offsets: wp.array, schur: wp.array, max_missing: int,
                        displacement: wp.array) -> wp.array:
    """``beta[f] = y_p - H_mp^T inv(H_mm) y_m`` with ``y = H b[f]`` over the present rows p of the
    frame's set and its missing rows m (:class:`lgi_gpu.fallback.local_fit.Downdates`' global part).

    Parameters
    ----------
    full_global : (3J, 3J) float64 ; frame_operator : (F,) int32 ; row_present : (S, 3J) int32
    offsets, schur_offsets : (S + 1,) int64 ; missing_rows : (max(G, 1),) int64 ; schur : (max(.., 1),) float64
    max_missing : int
        The most missing rows of any set (the width of the per-frame scratch).
    displacement : (F, 3J) float64

    Returns
    -------
    (F, 3J) float64 on the inputs' device, zero in missing rows
    """
    device = displacement.device
    y = wp.empty(displacement.shape, dtype=wp.float64, device=device)
    wp.launch(all_present_product_kernel, dim=displacement.shape,
              inputs=[full_global, frame_operator, row_present, displacement], outputs=[y], device=device)
    z = wp.zeros((displacement.shape[0], max(1, max_missing)), dtype=wp.float64, device=device)
    if max_missing:
        wp.launch(global_schur_kernel, dim=z.shape, inputs=[y, frame_operator, offsets, missing_rows, schur_offsets,
                                                            schur], outputs=[z], device=device)
    beta = wp.empty(displacement.shape, dtype=wp.float64, device=device)
    wp.launch(global_correction_kernel, dim=displacement.shape,
              inputs=[full_global, y, z, frame_operator, row_present, offsets, missing_rows], outputs=[beta],
              device=device)
    return beta


@wp.kernel
def misfit_kernel(gram: wp.array2d(dtype=wp.float64), displacement: wp.array2d(dtype=wp.float64),
                  beta: wp.array2d(dtype=wp.float64), global_prior_sq: wp.float64,
                  frame_operator: wp.array(dtype=wp.int32), row_present: wp.array2d(dtype=wp.int32),
                  misfit: wp.array2d(dtype=wp.float64)):
    f, i = wp.tid()
    value = wp.float64(0.0)
    if row_present[frame_operator[f], i] != 0:
        acc = wp.float64(0.0)
        for k in range(beta.shape[1]):
            acc += gram[i, k] * beta[f, k]
        value = displacement[f, i] - global_prior_sq * acc
    misfit[f, i] = value


@wp.kernel
def local_product_kernel(full_local: wp.array3d(dtype=wp.float64), rows: wp.array2d(dtype=wp.int32),
                         misfit: wp.array2d(dtype=wp.float64), y: wp.array3d(dtype=wp.float64)):
    f, j, m = wp.tid()
    acc = wp.float64(0.0)
    for n in range(rows.shape[1]):
        r = rows[j, n]
        if r >= 0:
            acc += full_local[j, m, n] * misfit[f, r]
    y[f, j, m] = acc


@wp.kernel
def local_schur_kernel(y: wp.array3d(dtype=wp.float64), frame_operator: wp.array(dtype=wp.int32),
                       offsets: wp.array(dtype=wp.int64), positions: wp.array(dtype=wp.int64),
                       schur_offsets: wp.array(dtype=wp.int64), schur: wp.array(dtype=wp.float64),
                       z: wp.array3d(dtype=wp.float64)):
    f, j, a = wp.tid()
    e = frame_operator[f] * y.shape[1] + j
    start = offsets[e]
    k = int(offsets[e + 1] - start)
    acc = wp.float64(0.0)
    if a < k:
        base = schur_offsets[e] + wp.int64(a * k)
        for b in range(k):
            acc += schur[base + wp.int64(b)] * y[f, j, int(positions[start + wp.int64(b)])]
    z[f, j, a] = acc


@wp.kernel
def local_correction_kernel(full_local: wp.array3d(dtype=wp.float64), y: wp.array3d(dtype=wp.float64),
                            z: wp.array3d(dtype=wp.float64), frame_operator: wp.array(dtype=wp.int32),
                            row_present: wp.array2d(dtype=wp.int32), rows: wp.array2d(dtype=wp.int32),
                            offsets: wp.array(dtype=wp.int64), positions: wp.array(dtype=wp.int64),
                            alpha: wp.array3d(dtype=wp.float64)):
    f, j, m = wp.tid()
    o = frame_operator[f]
    r = rows[j, m]
    value = wp.float64(0.0)
    if r >= 0:
        if row_present[o, r] != 0:
            value = y[f, j, m]
            e = o * y.shape[1] + j
            start = offsets[e]
            k = int(offsets[e + 1] - start)
            for a in range(k):
                value -= full_local[j, int(positions[start + wp.int64(a)]), m] * z[f, j, a]
    alpha[f, j, m] = value


def local_coefficients(gram: wp.array, full_local: wp.array, frame_operator: wp.array, row_present: wp.array,
                       rows: wp.array, offsets: wp.array, positions: wp.array, schur_offsets: wp.array,
                       schur: wp.array, max_lost: int, displacement: wp.array, beta: wp.array,
                       global_prior: float) -> wp.array:
    """``alpha[f, j] = y_p - H_lp^T inv(H_ll) y_l`` with ``y = H_j (b - tg^2 gram beta)[f, rows[j]]``
    over bundle j's kept neighbourhood rows p and the rows l its frame's set lost
    (:class:`lgi_gpu.fallback.local_fit.Downdates`' local part).

    Parameters
    ----------
    gram : (3J, 3J) float64 ; full_local : (J, M, M) float64
    frame_operator : (F,) int32 ; row_present : (S, 3J) int32 ; rows : (J, M) int32, -1 padded
    offsets, schur_offsets : (S J + 1,) int64 ; positions, schur : flat, at least one entry
    max_lost : int
        The most rows any bundle lost under any set.
    displacement, beta : (F, 3J) float64

    Returns
    -------
    (F, J, M) float64 on the inputs' device, zero in missing and padded rows
    """
    device = displacement.device
    misfit = wp.empty(displacement.shape, dtype=wp.float64, device=device)
    wp.launch(misfit_kernel, dim=displacement.shape,
              inputs=[gram, displacement, beta, wp.float64(global_prior ** 2), frame_operator, row_present],
              outputs=[misfit], device=device)
    n_frames = displacement.shape[0]
    shape = (n_frames, rows.shape[0], rows.shape[1])
    y = wp.empty(shape, dtype=wp.float64, device=device)
    wp.launch(local_product_kernel, dim=shape, inputs=[full_local, rows, misfit], outputs=[y], device=device)
    z = wp.zeros((n_frames, rows.shape[0], max(1, max_lost)), dtype=wp.float64, device=device)
    if max_lost:
        wp.launch(local_schur_kernel, dim=z.shape, inputs=[y, frame_operator, offsets, positions, schur_offsets, schur],
                  outputs=[z], device=device)
    alpha = wp.empty(shape, dtype=wp.float64, device=device)
    wp.launch(local_correction_kernel, dim=shape,
              inputs=[full_local, y, z, frame_operator, row_present, rows, offsets, positions], outputs=[alpha],
              device=device)
    return alpha


@wp.kernel
def blend_fit_kernel(cross: wp.array2d(dtype=wp.vec3d), rows: wp.array2d(dtype=wp.int32),
                     beta: wp.array2d(dtype=wp.float64), alpha: wp.array3d(dtype=wp.float64),
                     global_prior_sq: wp.float64, local_prior_sq: wp.float64, neutral: wp.array(dtype=wp.vec3d),
                     stitch_offsets: wp.array(dtype=wp.int32), stitch_bundles: wp.array(dtype=wp.int32),
                     stitch_weights: wp.array(dtype=wp.float64), out: wp.array2d(dtype=wp.vec3d)):
    f, v = wp.tid()
    glob = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
    for r in range(beta.shape[1]):
        glob += beta[f, r] * cross[r, v]
    local = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
    for e in range(stitch_offsets[v], stitch_offsets[v + 1]):
        b = stitch_bundles[e]
        patch = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
        for m in range(rows.shape[1]):
            r = rows[b, m]
            if r >= 0:
                patch += alpha[f, b, m] * cross[r, v]
        local += stitch_weights[e] * patch
    out[f, v] = neutral[v] + global_prior_sq * glob + local_prior_sq * local


def blend_fit(cross: wp.array, rows: wp.array, beta: wp.array, alpha: wp.array, global_prior: float,
              local_prior: float, neutral: wp.array, stitch_offsets: wp.array, stitch_bundles: wp.array,
              stitch_weights: wp.array) -> wp.array:
    """The stitched dense meshes of every frame.

    Parameters
    ----------
    cross : (3J, V) vec3d
        The oracle's ``cross`` transposed, so neighbouring threads (vertices) read neighbouring memory.
    rows : (J, M) int32 ; beta : (F, 3J) float64 ; alpha : (F, J, M) float64 ; neutral : (V,) vec3d
    stitch_offsets : (V + 1,) int32 ; stitch_bundles : (W,) int32 ; stitch_weights : (W,) float64

    Returns
    -------
    (F, V) vec3d on the inputs' device
    """
    device = beta.device
    out = wp.empty((beta.shape[0], neutral.shape[0]), dtype=wp.vec3d, device=device)
    wp.launch(blend_fit_kernel, dim=out.shape,
              inputs=[cross, rows, beta, alpha, wp.float64(global_prior ** 2), wp.float64(local_prior ** 2), neutral,
                      stitch_offsets, stitch_bundles, stitch_weights], outputs=[out], device=device)
    return out
