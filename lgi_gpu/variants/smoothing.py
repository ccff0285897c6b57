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

The blend is linear in the weights, so on the NumPy backend the re-blend averages each bundle's local
geometry (its displacement at the vertices it is stitched to) instead of blending the averaged weights:
a window of W frames merges up to 4W shapes per bundle, and blending those costs about W times the
solve's own blend, whereas each frame's four-shape local geometry is evaluated once and averaged by
running sums. The GPU backends blend the averaged weights (:meth:`Blender.blend`); both give the same
surface up to float rounding.

The command line gives the window in seconds (:class:`SmoothingWindow`), so a take's frame rate scales
it: :func:`window_frames` turns seconds into an odd number of frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse
from tqdm.auto import tqdm

from lgi_gpu.core.backends import NumpyStages, as_stages
from lgi_gpu.core.model import SolveResult
from lgi_gpu.core.stages import SolveStages

__all__ = ["moving_average_weights", "merge_pairs", "smooth_solve", "average_local_geometry_blend", "window_frames",
           "SmoothingWindow"]

# Frames of output per step of the NumPy re-blend: bounds the memory of the averaged local geometry
# (frames x stitched (vertex, bundle) pairs x 3 float64) and sets the progress bar's step.
SMOOTH_CHUNK_FRAMES = 32
# Frames per gather of the four-shape local geometry (frames x pairs x 4 x 3 float64 at once).
GATHER_CHUNK_FRAMES = 8
# Frames per jaw re-skinning call (as Blender.blend does).
REPOSE_CHUNK_FRAMES = 32


def window_frames(seconds: float, fps: float) -> int:
    """The odd number of frames nearest to ``seconds`` at ``fps`` (at least 1).

    A central moving average needs an odd window; where two odd numbers are equally near (an even
    number of frames exactly) the larger is taken.

    Parameters
    ----------
    seconds : float
        Window length, > 0.
    fps : float
        The take's frame rate, > 0.

    Returns
    -------
    int
        1, 3, 5, ...; ``window / fps`` is within one frame of ``seconds``.
    """
    seconds, fps = float(seconds), float(fps)
    if not (math.isfinite(seconds) and seconds > 0):
        raise ValueError(f"the smoothing window must be a finite number of seconds > 0, got {seconds!r}")
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"the take's frame rate must be a finite number > 0, got {fps!r}")
    length = round(seconds * fps, 9)  # 0.1 s x 30 fps is 3.0000000000000004
    return 2 * int(math.floor(length / 2.0)) + 1


@dataclass(frozen=True)
class SmoothingWindow:
    """A smoothing window as the command line gives it: seconds (``0.1``) or frames (``5f``).

    Exactly one of ``seconds`` and ``frames`` is set.
    """

    seconds: float | None = None
    frames: int | None = None

    @classmethod
    def parse(cls, text: str) -> "SmoothingWindow":
        """``"0.1"`` (seconds, > 0) or ``"5f"`` (an odd whole number of frames >= 1).

        Raises
        ------
        ValueError
            One line saying what was wrong and what is accepted.
        """
        text = str(text).strip()
        if text.lower().endswith("f"):
            try:
                frames = int(text[:-1])
            except ValueError:
                raise ValueError(f"{text!r} is not a number of frames: give seconds (0.1) or an odd number "
                                 "of frames (5f)") from None
            if frames < 1 or frames % 2 == 0:
                raise ValueError(f"a window in frames must be odd and >= 1 (a central average), got {text!r}")
            return cls(frames=frames)
        try:
            seconds = float(text)
        except ValueError:
            raise ValueError(f"{text!r} is neither seconds (e.g. 0.1) nor frames (e.g. 5f)") from None
        if not (math.isfinite(seconds) and seconds > 0):
            raise ValueError(f"the window must be a finite number of seconds > 0 (e.g. 0.1), got {text!r}")
        return cls(seconds=seconds)

    def frames_at(self, fps: float) -> int:
        """The window in frames for a take at ``fps`` (:func:`window_frames`; frames as given)."""
        if self.frames is not None:
            return int(self.frames)
        return window_frames(self.seconds, fps)

    def describe(self, fps: float) -> str:
        """``"7 frames (0.117 s at 60 fps)"``: what the window became for the take."""
        frames = self.frames_at(fps)
        text = f"{frames} frame{'s' if frames != 1 else ''} ({frames / float(fps):.3g} s at {float(fps):g} fps)"
        if frames == 1:
            text += ", which does not smooth"
        return text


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
                 jaw=None, backend: str | SolveStages = "numpy", progress: bool = False) -> SolveResult:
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
        Odd number of frames of the central moving average (:func:`window_frames` from seconds).
    recarry : bool
        Replace the averaged residual by marker minus the smoothed local geometry's bundle point
        (unskinned on the jaw path), so the surface passes through the markers again.
    jaw : (F, P) float array, optional
        The jaw parameters of a jaw solve (``JawSolve.jaw``); the blend is skinned by them.
    backend : {"numpy", "warp-cpu", "warp-cuda", "auto"} or SolveStages
        Who blends: NumPy averages the local geometry (:func:`average_local_geometry_blend`), a Warp
        backend blends the averaged weights (:meth:`lgi_gpu.variants.index_set.Blender.blend`).
    progress : bool
        A progress bar over the re-blend's frames.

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
    stages = as_stages(backend)
    n_frames = present.shape[0]
    bar = tqdm(total=n_frames, disable=not progress, leave=False, mininterval=0.5, desc="smoothing", unit="frame")
    if isinstance(stages, NumpyStages):
        vertices = average_local_geometry_blend(blender, result.shape_ids, result.weights, res, present, window,
                                                on_frames=bar.update)
        if jaw is not None and blender.rig is not None:  # skinned after the blend, as Blender.blend does
            from lgi_gpu.variants.index_set import nudge_to_markers  # heavy, imported on use: loads potpourri3d

            jaw = np.asarray(jaw, dtype=np.float64)
            for start in range(0, n_frames, REPOSE_CHUNK_FRAMES):
                chunk = slice(start, start + REPOSE_CHUNK_FRAMES)
                vertices[chunk] = blender.rig.repose(vertices[chunk], target=jaw[chunk])
            if recarry:
                vertices = nudge_to_markers(vertices, blender.layout, markers)
    else:
        vertices = np.empty((n_frames, blender.n_vertices, 3))
        for start in range(0, n_frames, SMOOTH_CHUNK_FRAMES):  # chunks only for the progress bar
            chunk = slice(start, start + SMOOTH_CHUNK_FRAMES)
            vertices[chunk] = blender.blend(ids[chunk], w[chunk], res[chunk], present[chunk],
                                            None if jaw is None else np.asarray(jaw)[chunk],
                                            markers=markers[chunk] if recarry else None,
                                            exact_bundles=recarry, backend=stages)
            bar.update(vertices[chunk].shape[0])
    bar.close()
    return SolveResult(simplex=result.simplex, shape_ids=ids, weights=w, inside=result.inside, residual=res,
                       present=present, vertices=vertices)


def average_local_geometry_blend(blender, shape_ids, weights, residual, present, window: int, *,
                                 on_frames=None) -> np.ndarray:
    """The natural-neighbour blend of each bundle's local geometry averaged over a central window.

    ``x[f, v] = x0[v] + sum_b W_f[v, b] (mean_{g in window(f), b present in g} L[g, b](v) + r[f, b])``
    with ``L[g, b](v) = sum_k w[g, b, k] basis[s[g, b, k], v]``: the same surface as blending the
    averaged weights of :func:`moving_average_weights` (the blend is linear in them), at the cost of
    one evaluation of each frame's own K pairs instead of a blend of up to K x window merged pairs.
    ``L`` is evaluated only at the (vertex, bundle) pairs that some frame's stitching uses, and the
    window sums are differences of running sums over frames.

    Parameters
    ----------
    blender : lgi_gpu.variants.index_set.Blender
        ``neutral`` (V, 3), ``basis`` (S + 1, V, 3) and ``stitch_weights(mask)`` (the CSR over the
        present bundles ``mask`` (J,)).
    shape_ids : (F, J, K) int ; weights : (F, J, K) float
        The solve's own (unsmoothed) local geometry per frame and bundle.
    residual : (F, J, 3) float
        Added per frame, not averaged (average it beforehand, as :func:`moving_average_weights` does).
    present : (F, J) bool
        Only frames where a bundle is present enter its average; a frame's stitching uses its own
        present bundles.
    window : int
        Odd number of frames, cut short at the ends of the take.
    on_frames : callable, optional
        Called with the number of frames finished after each step (a progress bar's ``update``).

    Returns
    -------
    (F, V, 3) float64; frames with no marker are the neutral (unskinned).
    """
    window = int(window)
    if window < 1 or window % 2 == 0:
        raise ValueError(f"window must be an odd number of frames >= 1, got {window}")
    shape_ids = np.asarray(shape_ids, dtype=np.int64)
    weights = np.asarray(weights, dtype=np.float64)
    residual = np.asarray(residual, dtype=np.float64)
    present = np.asarray(present, dtype=bool)
    n_frames, n_bundles = present.shape
    n_vertices = blender.n_vertices
    neutral = np.asarray(blender.neutral, dtype=np.float64)
    half = window // 2
    out = np.empty((n_frames, n_vertices, 3))

    # One stitching per set of present bundles; every (vertex, bundle) pair any of them uses.
    masks, mask_of_frame = np.unique(present, axis=0, return_inverse=True)
    mask_of_frame = mask_of_frame.ravel()
    stitchings = {}
    for m, mask in enumerate(masks):
        if mask.any():
            offsets, bundles, stitch_w = blender.stitch_weights(mask)
            vertex = np.repeat(np.arange(n_vertices), np.diff(offsets))
            stitchings[m] = (vertex * n_bundles + np.asarray(bundles, dtype=np.int64), vertex,
                             np.asarray(bundles, dtype=np.int64), np.asarray(stitch_w, dtype=np.float64))
    if not stitchings:
        out[:] = neutral
        if on_frames is not None:
            on_frames(n_frames)
        return out
    pair_keys = np.unique(np.concatenate([keys for keys, *_ in stitchings.values()]))
    pair_vertex, pair_bundle = pair_keys // n_bundles, pair_keys % n_bundles
    n_pairs = pair_keys.size
    # Per stitching: (V, pairs) and (V, J) sparse maps of the weighted local geometry and residual.
    operators = {}
    for m, (keys, vertex, bundles, stitch_w) in stitchings.items():
        columns = np.searchsorted(pair_keys, keys)
        operators[m] = (scipy.sparse.csr_matrix((stitch_w, (vertex, columns)), shape=(n_vertices, n_pairs)),
                        scipy.sparse.csr_matrix((stitch_w, (vertex, bundles)), shape=(n_vertices, n_bundles)))
    # Frames present per bundle up to each frame: the window's count is a difference.
    count_before = np.concatenate([np.zeros((1, n_bundles)), np.cumsum(present, axis=0)])
    basis_rows = np.asarray(blender.basis).reshape(-1, 3)  # row s * V + v is shape s at vertex v

    def local_geometry(lo: int, hi: int) -> np.ndarray:
        """L[g, b](v) at every pair for frames lo..hi-1, zero where the bundle is missing: (hi-lo, P, 3)."""
        values = np.empty((hi - lo, n_pairs, 3))
        for start in range(lo, hi, GATHER_CHUNK_FRAMES):
            stop = min(start + GATHER_CHUNK_FRAMES, hi)
            rows = shape_ids[start:stop][:, pair_bundle] * n_vertices + pair_vertex[:, None]  # (f, P, K)
            gathered = np.take(basis_rows, rows, axis=0).astype(np.float64)  # (f, P, K, 3)
            # (1, K) @ (K, 3) per pair: a batched matmul, several times faster than the same einsum.
            local = np.matmul(weights[start:stop][:, pair_bundle][:, :, None, :], gathered)[:, :, 0]
            values[start - lo:stop - lo] = local * present[start:stop][:, pair_bundle, None]
        return values

    # Stream over chunks of output frames, keeping the window's frames of local geometry evaluated once.
    cached_lo, cached = 0, np.empty((0, n_pairs, 3))
    for lo in range(0, n_frames, SMOOTH_CHUNK_FRAMES):
        hi = min(lo + SMOOTH_CHUNK_FRAMES, n_frames)
        need_lo, need_hi = max(0, lo - half), min(n_frames, hi + half)
        cached_hi = cached_lo + cached.shape[0]
        kept = cached[max(0, need_lo - cached_lo):]
        cached = np.concatenate([kept, local_geometry(max(cached_hi, need_lo), need_hi)])
        cached_lo = need_lo
        running = np.concatenate([np.zeros((1, n_pairs, 3)), np.cumsum(cached, axis=0)])
        frames = np.arange(lo, hi)
        first, last = np.maximum(frames - half, 0), np.minimum(frames + half + 1, n_frames)
        sums = running[last - cached_lo] - running[first - cached_lo]  # (C, P, 3)
        counts = count_before[last] - count_before[first]  # (C, J)
        averaged = sums / np.maximum(counts[:, pair_bundle], 1.0)[..., None]
        for i, f in enumerate(frames):
            m = mask_of_frame[f]
            if m not in operators:
                out[f] = neutral  # no marker at all: nothing to reconstruct from
                continue
            to_vertices, residual_to_vertices = operators[m]
            out[f] = neutral + to_vertices @ averaged[i] + residual_to_vertices @ residual[f]
        if on_frames is not None:
            on_frames(hi - lo)
    return out
