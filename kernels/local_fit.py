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
def global_coefficients_kernel(global_inverse: wp.array3d(dtype=wp.float64), frame_operator: wp.array(dtype=wp.int32),
                               displacement: wp.array2d(dtype=wp.float64), beta: wp.array2d(dtype=wp.float64)):
    f, i = wp.tid()
    o = frame_operator[f]
    acc = wp.float64(0.0)
    for k in range(displacement.shape[1]):
        acc += global_inverse[o, i, k] * displacement[f, k]
    beta[f, i] = acc


def global_coefficients(global_inverse: wp.array, frame_operator: wp.array, displacement: wp.array) -> wp.array:
    """``beta[f] = global_inverse[frame_operator[f]] @ displacement[f]``.

    Parameters
    ----------
    global_inverse : (O, 3J, 3J) float64 ; frame_operator : (F,) int32 ; displacement : (F, 3J) float64

    Returns
    -------
    (F, 3J) float64 on the inputs' device
    """
    device = displacement.device
    beta = wp.empty(displacement.shape, dtype=wp.float64, device=device)
    wp.launch(global_coefficients_kernel, dim=displacement.shape, inputs=[global_inverse, frame_operator, displacement],
              outputs=[beta], device=device)
    return beta


@wp.kernel
def misfit_kernel(gram: wp.array2d(dtype=wp.float64), displacement: wp.array2d(dtype=wp.float64),
                  beta: wp.array2d(dtype=wp.float64), global_prior_sq: wp.float64, misfit: wp.array2d(dtype=wp.float64)):
    f, i = wp.tid()
    acc = wp.float64(0.0)
    for k in range(beta.shape[1]):
        acc += gram[i, k] * beta[f, k]
    misfit[f, i] = displacement[f, i] - global_prior_sq * acc


@wp.kernel
def local_coefficients_kernel(full_local: wp.array3d(dtype=wp.float64), changed_blocks: wp.array3d(dtype=wp.float64),
                              block_of: wp.array2d(dtype=wp.int32), frame_operator: wp.array(dtype=wp.int32),
                              rows: wp.array2d(dtype=wp.int32), misfit: wp.array2d(dtype=wp.float64),
                              alpha: wp.array3d(dtype=wp.float64)):
    f, j, m = wp.tid()
    blk = block_of[frame_operator[f], j]
    acc = wp.float64(0.0)
    for n in range(rows.shape[1]):
        r = rows[j, n]
        if r >= 0:
            if blk < 0:
                acc += full_local[j, m, n] * misfit[f, r]
            else:
                acc += changed_blocks[blk, m, n] * misfit[f, r]
    alpha[f, j, m] = acc


def local_coefficients(gram: wp.array, full_local: wp.array, changed_blocks: wp.array, block_of: wp.array,
                       frame_operator: wp.array, rows: wp.array, displacement: wp.array, beta: wp.array,
                       global_prior: float) -> wp.array:
    """``alpha[f, j] = B @ (b - tg^2 gram beta)[f, rows[j]]`` with ``B`` bundle j's block under the
    frame's set: ``full_local[j]`` where ``block_of[frame_operator[f], j]`` is -1, else
    ``changed_blocks[block_of[...]]``.

    Parameters
    ----------
    gram : (3J, 3J) float64 ; full_local : (J, M, M) float64
    changed_blocks : (max(U, 1), M, M) float64 ; block_of : (O, J) int32
    frame_operator : (F,) int32
    rows : (J, M) int32, -1 padded ; displacement, beta : (F, 3J) float64

    Returns
    -------
    (F, J, M) float64 on the inputs' device
    """
    device = displacement.device
    misfit = wp.empty(displacement.shape, dtype=wp.float64, device=device)
    wp.launch(misfit_kernel, dim=displacement.shape, inputs=[gram, displacement, beta, wp.float64(global_prior ** 2)],
              outputs=[misfit], device=device)
    n_frames = displacement.shape[0]
    alpha = wp.empty((n_frames, rows.shape[0], rows.shape[1]), dtype=wp.float64, device=device)
    wp.launch(local_coefficients_kernel, dim=alpha.shape,
              inputs=[full_local, changed_blocks, block_of, frame_operator, rows, misfit], outputs=[alpha],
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
