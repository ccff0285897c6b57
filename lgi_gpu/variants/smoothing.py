"""Temporal smoothing of the chosen local geometry (the paper's section 7, "Temporal Smoothing").

Each bundle's local geometry in a frame is a sparse vector of shape weights (the chosen simplex's
shape ids and convex weights, :class:`lgi_gpu.core.model.SolveResult`). Smoothing takes a central moving
average of these vectors over ``window`` frames (only frames where the bundle's marker is present
count), merges repeated shape ids, and re-blends with :class:`lgi_gpu.variants.index_set.Blender`, which
accepts any number K of (shape, weight) pairs per bundle on every backend (shorter rows are padded
with weight 0).

On the jaw path the weights are over the *unskinned* basis and each frame keeps its own jaw
parameters: the average is relative to the jaw-skinned neutral, so the jaw animation itself is not
smoothed (``x = T(theta_f)(x0 + blend of averaged weights)``).

The projection residual is averaged with the weights (``recarry=False``), or replaced by the marker
minus the smoothed local geometry's bundle point (``recarry=True``), so the surface passes through
every present marker again (exact for bundles on vertices and, on the plain path, for triangle
bundles; on the jaw path triangle bundles are nudged onto their markers after skinning).
"""

from __future__ import annotations

import numpy as np

from lgi_gpu.core.model import SolveResult
from lgi_gpu.core.stages import SolveStages

__all__ = ["moving_average_weights", "merge_pairs", "smooth_solve"]


def merge_pairs(shape_ids: np.ndarray, weights: np.ndarray, *, tolerance: float = 0.0):
    """Sum the weights of repeated shape ids per row and drop zero weights.

    Parameters
    ----------
    shape_ids : (..., M) int array ; weights : (..., M) float array
    tolerance : float
        Weights at or below this after merging are dropped.

    Returns
    -------
    shape_ids : (..., K) int64 ; weights : (..., K) float64
        K is the largest number of distinct shapes with weight above ``tolerance`` in any row;
        shorter rows are padded with (0, 0.0).
    """
    lead = shape_ids.shape[:-1]
    m = shape_ids.shape[-1]
    ids = np.asarray(shape_ids, dtype=np.int64).reshape(-1, m)
    w = np.asarray(weights, dtype=np.float64).reshape(-1, m)
    order = np.argsort(ids, axis=1, kind="stable")
    ids = np.take_along_axis(ids, order, axis=1)
    w = np.take_along_axis(w, order, axis=1)
    new_run = np.ones(ids.shape, dtype=bool)
    new_run[:, 1:] = ids[:, 1:] != ids[:, :-1]
    run = np.cumsum(new_run, axis=1) - 1  # run index per row
    rows = np.repeat(np.arange(ids.shape[0]), m)
    summed = np.zeros(ids.shape)
    np.add.at(summed, (rows, run.ravel()), w.ravel())
    run_ids = np.zeros(ids.shape, dtype=np.int64)
    run_ids[rows[new_run.ravel()], run[new_run]] = ids[new_run]
    keep = summed > tolerance
    k = max(1, int(keep.sum(axis=1).max(initial=1)))
    # Kept runs first (stable: by shape id), then padding.
    order = np.argsort(~keep, axis=1, kind="stable")[:, :k]
    out_ids = np.take_along_axis(np.where(keep, run_ids, 0), order, axis=1)
    out_w = np.take_along_axis(np.where(keep, summed, 0.0), order, axis=1)
    return out_ids.reshape(lead + (k,)), out_w.reshape(lead + (k,))


def moving_average_weights(shape_ids, weights, present, window: int, residual=None):
    """Central moving average of each bundle's sparse shape-weight vector over time.

    Parameters
    ----------
    shape_ids : (F, J, K) int ; weights : (F, J, K) float
    present : (F, J) bool
        Only frames where the bundle's marker is present are averaged (a missing one has no local
        geometry); a bundle missing in frame f keeps its input row.
    window : int
        Odd number of frames (1 = no smoothing); at the ends of the take the window is cut short.
    residual : (F, J, 3) float, optional
        Averaged the same way when given.

    Returns
    -------
    shape_ids : (F, J, K') int64 ; weights : (F, J, K') float64 ; residual : (F, J, 3) or None
        Rows of present bundles sum to 1 (the inputs' convex weights stay convex).
    """
    window = int(window)
    if window < 1 or window % 2 == 0:
        raise ValueError(f"window must be an odd number of frames >= 1, got {window}")
    shape_ids = np.asarray(shape_ids, dtype=np.int64)
    weights = np.asarray(weights, dtype=np.float64)
    present = np.asarray(present, dtype=bool)
    n_frames = shape_ids.shape[0]
    half = window // 2
    ids_parts, w_parts = [], []
    count = np.zeros(present.shape)
    res_sum = None if residual is None else np.zeros(np.shape(residual))
    for offset in range(-half, half + 1):
        src = np.clip(np.arange(n_frames) + offset, 0, n_frames - 1)
        valid = present[src] & (np.arange(n_frames) + offset >= 0)[:, None] & \
            (np.arange(n_frames) + offset < n_frames)[:, None]
        ids_parts.append(shape_ids[src])
        w_parts.append(weights[src] * valid[..., None])
        count += valid
        if residual is not None:
            res_sum += np.asarray(residual, dtype=np.float64)[src] * valid[..., None]
    ids = np.concatenate(ids_parts, axis=2)
    w = np.concatenate(w_parts, axis=2) / np.maximum(count, 1.0)[..., None]
    ids, w = merge_pairs(ids, w)
    missing = ~present
    if missing.any():
        k = max(ids.shape[2], shape_ids.shape[2])
        ids = np.pad(ids, ((0, 0), (0, 0), (0, k - ids.shape[2])))
        w = np.pad(w, ((0, 0), (0, 0), (0, k - w.shape[2])))
        pad_ids = np.pad(shape_ids, ((0, 0), (0, 0), (0, k - shape_ids.shape[2])))
        pad_w = np.pad(weights, ((0, 0), (0, 0), (0, k - weights.shape[2])))
        ids[missing], w[missing] = pad_ids[missing], pad_w[missing]
    res = None
    if residual is not None:
        res = res_sum / np.maximum(count, 1.0)[..., None]
        res[missing] = np.asarray(residual, dtype=np.float64)[missing]
    return ids, w, res


def smooth_solve(blender, result: SolveResult, markers, *, window: int, recarry: bool = False,
                 jaw=None, backend: str | SolveStages = "numpy") -> SolveResult:
    """Smooth a solve's local geometry over time and re-blend it.

    Parameters
    ----------
    blender : lgi_gpu.variants.index_set.Blender
        ``Blender.from_index(index)`` for a plain solve (its shape ids are the index's), or
        ``index_set.blender()`` for a jaw solve (basis ids, unskinned residuals).
    result : SolveResult
    markers : (F, J, 3) float array, NaN where missing
        The markers that were solved (for ``recarry``).
    window : int
        Odd number of frames of the central moving average.
    recarry : bool
        Replace the averaged residual by marker minus the smoothed local geometry's bundle point
        (unskinned on the jaw path), so the surface passes through the markers again.
    jaw : (F, P) float array, optional
        The jaw parameters of a jaw solve (``JawSolve.jaw``); the blend is skinned by them.
    backend : {"numpy", "warp-cpu", "warp-cuda", "auto"} or SolveStages
        Who blends (:meth:`lgi_gpu.variants.index_set.Blender.blend`).

    Returns
    -------
    SolveResult
        ``shape_ids``/``weights`` are the smoothed (F, J, K') pairs, ``residual`` what was blended;
        ``simplex`` and ``inside`` are the input's.
    """
    markers = np.asarray(markers, dtype=np.float64)
    present = result.present
    ids, w, res = moving_average_weights(result.shape_ids, result.weights, present, window,
                                         residual=None if recarry else result.residual)
    if recarry:
        target = markers
        if jaw is not None and blender.rig is not None:
            target = blender.rig.unskin(markers, jaw, skin=blender.rig.bundle_skin(blender.layout))
        res = np.where(present[..., None], target - blender.bundle_points(ids, w), 0.0)
    vertices = blender.blend(ids, w, res, present, jaw, markers=markers if recarry else None,
                             exact_bundles=recarry, backend=backend)
    return SolveResult(simplex=result.simplex, shape_ids=ids, weights=w, inside=result.inside, residual=res,
                       present=present, vertices=vertices)
