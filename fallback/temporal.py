"""Markers filtered over time by their noise and their motion: Kalman filters with
Rauch-Tung-Striebel smoothers, in NumPy, float64.

Each chain is a particle of constant velocity driven by white acceleration of spectral density
``q`` (length^2 / s^3), observed with noise of variance ``r``. The smoother gives the most probable
trajectory given the whole take, and its variance, which the fit then uses as the markers' noise.
The chains are of two kinds, whose results the filter blends (:func:`filter_markers`): each marker
coordinate alone, ``q`` chosen per marker by the take's own likelihood (the jaw's markers
accelerate far more than the forehead's); and the markers together in the dataset's shape modes
(:func:`smooth_in_modes`), ``q`` chosen per mode, where a mode that moves the whole face carries
every marker's motion against one marker's noise and so lags little in fast expressions. The noise
is chosen by likelihood too when the user does not give it. Every setting is in seconds, never in
frames, so a take at 30, 60 or 120 Hz is filtered alike. Missing samples (NaN) are predicted
through: they stay missing in the filtered markers, and the prediction and its variance are given
beside them (``estimated``, ``frame_variance``), with which the fit fills occlusions.
"""

from __future__ import annotations

import sys
import weakref
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from lgi_gpu.core.model import missing_markers

__all__ = ["MOTION_GRID", "MODE_MOTION_GRID", "NOISE_GRID_MM", "FilteredMarkers", "start_variance",
           "chain_log_likelihood", "smooth_chains", "filter_markers", "smooth_in_modes", "whitened_axes", "mode_motion",
           "mode_scale", "modes_covariance", "check_filter_settings", "noise_motion_pairs", "estimate_noise",
           "nan_median"]

# Candidate white-acceleration densities, dataset units^2 / s^3 (cm for ICT): from a marker that
# barely moves (forehead) to a jaw snapping open; the likelihood picks one per marker.
MOTION_GRID = 10.0 ** np.arange(-1.0, 6.01, 0.5)
# Candidate noise standard deviations (mm) when the take's own noise is estimated.
NOISE_GRID_MM = np.array([0.01, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.7, 1.0, 1.4, 2.0])
# Candidate densities of a shape mode's chain, in units of its noise (variance 1) per s^3: from a
# mode the shapes barely use to the one that opens the jaw (its motion is every marker's at once).
MODE_MOTION_GRID = 10.0 ** np.arange(-2.0, 10.01, 0.5)


def start_variance(variance: np.ndarray) -> float:
    """The position variance a chain starts from: vague enough that its first observation decides."""
    return 1e4 * float(np.max(variance, initial=1.0)) + 1.0


def _forward(z, r, q, dt, store: bool, vague: float | None = None):
    """The Kalman filter over frames, the 2 x 2 algebra written out per component so that every
    chain advances in one vectorised step. Returns the log-likelihood (C,) and, when ``store``,
    the per-frame filtered and predicted states (x0, x1, p00, p01, p11 each (F, C)). ``vague``:
    the position variance before the first observation (default :func:`start_variance` of ``r``)."""
    n_frames, n_chains = z.shape
    observed = ~np.isnan(z)
    first = np.where(observed.any(axis=0), observed.argmax(axis=0), 0)
    start = z[first, np.arange(n_chains)]
    x0, x1 = np.where(np.isfinite(start), start, 0.0), np.zeros(n_chains)
    # Vague start: the first observation decides the position, the next ones the velocity.
    p00, p01, p11 = (np.full(n_chains, start_variance(r) if vague is None else vague), np.zeros(n_chains),
                     np.full(n_chains, 1e6))
    q00, q01, q11 = q * dt ** 3 / 3.0, q * dt ** 2 / 2.0, q * dt
    log_likelihood = np.zeros(n_chains)
    seen = np.zeros(n_chains, dtype=bool)
    names = ("x0", "x1", "p00", "p01", "p11")
    filtered = {k: np.empty((n_frames, n_chains)) for k in names} if store else None
    predicted = {k: np.empty((n_frames, n_chains)) for k in names} if store else None
    for f in range(n_frames):
        if f:
            x0 = x0 + dt * x1
            p00, p01, p11 = p00 + 2 * dt * p01 + dt * dt * p11 + q00, p01 + dt * p11 + q01, p11 + q11
        if store:
            for k, v in zip(names, (x0, x1, p00, p01, p11)):
                predicted[k][f] = v
        obs = observed[f]
        s = p00 + r
        innovation = np.where(obs, z[f] - x0, 0.0)
        k0, k1 = np.where(obs, p00 / s, 0.0), np.where(obs, p01 / s, 0.0)
        x0, x1 = x0 + k0 * innovation, x1 + k1 * innovation
        p00, p01, p11 = p00 - k0 * p00, p01 - k0 * p01, p11 - k1 * p01
        counted = obs & seen
        log_likelihood -= np.where(counted, 0.5 * (np.log(2 * np.pi * s) + innovation ** 2 / s), 0.0)
        seen |= obs
        if store:
            for k, v in zip(names, (x0, x1, p00, p01, p11)):
                filtered[k][f] = v
    return log_likelihood, filtered, predicted


def chain_log_likelihood(z: np.ndarray, variance: np.ndarray, q: np.ndarray, dt: float) -> np.ndarray:
    """(G C,) log-likelihood of each chain's observations after its first, under the filter's model
    (the forward pass alone: no per-frame storage). Arguments as :func:`smooth_chains`, except that
    ``q`` (G C,) may give G candidate densities of every column: chain i observes column i mod C,
    with ``variance[i mod C]``, or with ``variance[i]`` when ``variance`` is (G C,) as ``q`` is. Every
    chain starts from the one vague :func:`start_variance` of all the variances given."""
    z = np.asarray(z, dtype=np.float64)
    q = np.asarray(q, np.float64)
    n_columns = max(z.shape[1], 1)
    variance = np.asarray(variance, np.float64)
    per_chain = variance if variance.size == q.size else np.tile(variance, q.size // n_columns)
    vague = start_variance(variance)
    # Candidates in groups, so the tiled observations stay near CHAIN_GROUP_VALUES values: chains
    # are independent, so grouping does not change a result.
    group = max(1, CHAIN_GROUP_VALUES // max(z.size, 1)) * n_columns
    return np.concatenate([
        _forward(np.tile(z, (1, (stop - first) // n_columns)), per_chain[first:stop], q[first:stop], float(dt),
                 store=False, vague=vague)[0]
        for first, stop in ((g, min(g + group, q.size)) for g in range(0, q.size, group))] or [np.zeros(0)])


CHAIN_GROUP_VALUES = 1 << 22   # observation values (32 MB) the oracle tiles for one pass of candidate chains


def smooth_chains(z: np.ndarray, variance: np.ndarray, q: np.ndarray, dt: float):
    """Filter and smooth independent 1-D chains.

    Parameters
    ----------
    z : (F, C) float array
        Observations, NaN where missing.
    variance : (C,) float array
        Observation noise variance per chain (> 0).
    q : (C,) float array
        White-acceleration spectral density per chain.
    dt : float
        Seconds between frames.

    Returns
    -------
    smoothed : (F, C) float64
        Smoothed positions (predicted through missing samples).
    smoothed_variance : (F, C) float64
    log_likelihood : (C,) float64
        Of each chain's observations after its first (the innovations' Gaussian log density).
    """
    z = np.asarray(z, dtype=np.float64)
    dt = float(dt)
    log_likelihood, fil, pre = _forward(z, np.asarray(variance, np.float64), np.asarray(q, np.float64), dt, store=True)
    n_frames = z.shape[0]
    x0, x1 = fil["x0"][-1].copy(), fil["x1"][-1].copy()
    s00, s01, s11 = fil["p00"][-1].copy(), fil["p01"][-1].copy(), fil["p11"][-1].copy()
    smoothed, smoothed_var = np.empty_like(z), np.empty_like(z)
    smoothed[-1], smoothed_var[-1] = x0, s00
    for f in range(n_frames - 2, -1, -1):
        f00, f01, f11 = fil["p00"][f], fil["p01"][f], fil["p11"][f]
        a00, a01, a11 = pre["p00"][f + 1], pre["p01"][f + 1], pre["p11"][f + 1]
        # G = P_f A^T P_pred^-1, with P_f A^T = [[f00 + dt f01, f01], [f01 + dt f11, f11]].
        det = a00 * a11 - a01 * a01
        m00, m01, m10, m11 = f00 + dt * f01, f01, f01 + dt * f11, f11
        g00, g01 = (m00 * a11 - m01 * a01) / det, (m01 * a00 - m00 * a01) / det
        g10, g11 = (m10 * a11 - m11 * a01) / det, (m11 * a00 - m10 * a01) / det
        d0, d1 = x0 - pre["x0"][f + 1], x1 - pre["x1"][f + 1]
        x0, x1 = fil["x0"][f] + g00 * d0 + g01 * d1, fil["x1"][f] + g10 * d0 + g11 * d1
        e00, e01, e11 = s00 - a00, s01 - a01, s11 - a11
        # P_s = P_f + G E G^T
        t00, t01 = g00 * e00 + g01 * e01, g00 * e01 + g01 * e11
        t10, t11 = g10 * e00 + g11 * e01, g10 * e01 + g11 * e11
        s00, s01, s11 = f00 + t00 * g00 + t01 * g01, f01 + t00 * g10 + t01 * g11, f11 + t10 * g10 + t11 * g11
        smoothed[f], smoothed_var[f] = x0, s00
    return smoothed, smoothed_var, log_likelihood


@dataclass(frozen=True)
class FilteredMarkers:
    """Markers after the temporal filter.

    Attributes
    ----------
    markers : (F, J, 3) float64
        Smoothed positions, NaN where the input was missing.
    variance : (J, 3) float64
        Each coordinate's noise variance after smoothing (median over its present frames).
    noise_variance : (J, 3) float64
        The measurement noise the filter assumed (given or estimated).
    motion : (J,) float64
        The white-acceleration density each marker was smoothed with (its most likely one times
        ``motion_scale``).
    estimated : (F, J, 3) float64
        The smoother's estimate of every sample, occlusion gaps included: from both sides inside a
        gap, predicted from the nearest side before a marker's first and after its last present
        sample. NaN only for a marker never seen. A fit that uses them keeps the same markers from
        frame to frame, so a marker that drops out or comes back does not change the solve at once.
    frame_variance : (F, J, 3) float64
        The smoothed variance of every sample of ``estimated``: it grows toward a gap's middle and
        away from a take's seen part. NaN where there is no estimate, and where the smoother's
        covariance recursion rounds it to zero or below (a gap right after a marker's first
        sample, when the velocity is still vague: a difference of large numbers).
    typical_variance : (F, J, 3) float64
        What ``frame_variance`` would be had the marker been measured in every frame: ``variance``
        in the take's middle, rising toward its ends, where the smoother sees one side only. Beyond
        it, a sample's variance says a gap is near.
    covariance : (3J, 3J) float64 or None
        How the smoothed markers' errors co-vary in a measured frame (rows x, y, z of each marker):
        ``variance`` on the diagonal, and off it the modes' smoothed covariance times the mode
        weight, blended as the variances are. The modes' chains smooth each mode by its own amount,
        so the error left is large along the modes that move fast and small along those smoothed
        hard, which the diagonal alone cannot say. None without modes (each marker's chains are
        independent).
    """

    markers: np.ndarray
    variance: np.ndarray
    noise_variance: np.ndarray
    motion: np.ndarray
    estimated: np.ndarray
    frame_variance: np.ndarray
    typical_variance: np.ndarray
    covariance: np.ndarray | None = None


def _best_motion(z, variance, dt, n_markers, grid, chains):
    """For each marker (its coordinates together), the grid density of highest likelihood and
    that likelihood. Every candidate is one more set of chains of a single filter pass.

    z : (F, n_markers * c) ; variance : (n_markers * c,) ; grid : (G,)
    """
    n_chains = z.shape[1]
    per_marker = n_chains // n_markers
    log_likelihood = chains.chain_log_likelihood(z, variance, np.repeat(grid, n_chains), dt)
    scores = log_likelihood.reshape(grid.size, n_markers, per_marker).sum(axis=2)   # (G, n_markers)
    return grid[scores.argmax(axis=0)], scores.max(axis=0)


def nan_median(values: np.ndarray) -> np.ndarray:
    """``np.nanmedian(values, axis=0)`` of columns with a value each, by one sort (NaN sorts last):
    NumPy's goes column by column once any NaN is present, ~10x slower on a take; without NaN it
    is ``np.median(values, axis=0)``, ~2.5x faster (a sort of a take's columns against NumPy's
    partition of each)."""
    ordered = np.sort(values, axis=0)
    count = (~np.isnan(values)).sum(axis=0)
    low = np.take_along_axis(ordered, ((count - 1) // 2)[None], axis=0)[0]
    high = np.take_along_axis(ordered, (count // 2)[None], axis=0)[0]
    return (low + high) / 2


def check_filter_settings(motion_scale: float, mode_weight: float) -> None:
    """Raise ValueError, naming the setting, for a motion scale not > 0 or a mode weight not in 0..1."""
    if not (np.isfinite(motion_scale) and motion_scale > 0):
        raise ValueError(f"motion_scale must be a finite number > 0, got {motion_scale}")
    if not (np.isfinite(mode_weight) and 0.0 <= mode_weight <= 1.0):
        raise ValueError(f"mode_weight must be a number from 0 to 1, got {mode_weight}")


def noise_motion_pairs(noise: np.ndarray, motion: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct (noise variance, motion density) pairs of a take's J x 3 chains, (U, 2), and
    each chain's pair (3J,): ``noise`` (J, 3), ``motion`` (J,) (a marker's coordinates share it)."""
    noise_motion = np.stack([np.asarray(noise).ravel(), np.repeat(motion, 3)], axis=1)
    pairs, pair_of_column = np.unique(noise_motion, axis=0, return_inverse=True)
    return pairs, pair_of_column.ravel()


def filter_markers(markers: np.ndarray, noise_variance: np.ndarray, fps: float, *,
                   motion_grid: np.ndarray = MOTION_GRID, motion_scale: float = 1.0, modes: np.ndarray | None = None,
                   mode_weight: float = 1.0, chains=None) -> FilteredMarkers:
    """Smooth the markers' trajectories, each with its own motion density chosen by likelihood.

    Two models of the motion, which the result may blend:

    * each marker alone: every coordinate is a chain of its marker's most likely density;
    * the markers together, in the dataset's shape modes (``modes``): the markers' noise-whitened
      coordinates are turned into the eigenvectors of the shapes' covariance, which decouples the
      smoother exactly when the motion's covariance has those axes, and each mode is smoothed with
      its own most likely density (the shapes' null space with one density for all of its modes). A
      mode that moves the whole face gathers the motion of every marker against the noise of one, so
      fast expressions are smoothed with little lag, while modes the shapes barely use, mostly noise,
      are smoothed hard. Occluded samples enter as the first model's estimate (a mode mixes every marker).

    Parameters
    ----------
    markers : (F, J, 3) float array
        NaN marks a missing marker.
    noise_variance : (J, 3) or (3,) float array
        Measurement noise variance per coordinate (dataset units squared), > 0.
    fps : float
        Frames per second of the take.
    motion_grid : (G,) float array
        Candidate white-acceleration densities of a marker coordinate (dataset units^2 / s^3).
    motion_scale : float
        Smooth with this multiple of each marker's (and mode's) most likely density (> 0). Above 1
        the filter smooths less than the markers alone ask.
    modes : (3J, 3J) float array, optional
        How the markers' coordinates co-vary over the dataset's shapes (``FitModel.gram``: A A^T,
        rows x, y, z of each marker). None: each marker alone.
    mode_weight : float
        With ``modes``: the smoothed markers are this blend of the modes' estimate and each marker's
        own (0 to 1; 1 the modes alone). Their variance is blended alike.
    chains : object with ``smooth_chains`` and ``chain_log_likelihood``, optional
        Who runs the chains: a backend (:func:`lgi_gpu.core.backends.get_backend`); default this module.

    Returns
    -------
    FilteredMarkers
        ``estimated`` (the occlusion fill) is the same blend as ``markers``, given in every frame;
        ``frame_variance`` is each marker's own smoothed variance, scaled to the blend's median.
    """
    chains = chains or _THIS
    markers = np.asarray(markers, dtype=np.float64)
    n_frames, n_markers, _ = markers.shape
    noise = np.broadcast_to(np.asarray(noise_variance, dtype=np.float64), (n_markers, 3)).copy()
    z = markers.reshape(n_frames, 3 * n_markers)
    dt = 1.0 / float(fps)
    check_filter_settings(motion_scale, mode_weight)
    motion, _ = _best_motion(z, noise.ravel(), dt, n_markers, np.asarray(motion_grid, dtype=np.float64), chains)
    motion = motion * float(motion_scale)
    # Beside the take's chains, the same chains over a take without gaps (the variance recursion does
    # not depend on the data, so zeros do): what a measured sample's variance is at each frame. It
    # depends on a chain's noise and motion alone, so one chain per distinct pair (a few dozen for
    # the J x 3 coordinates) runs, in the same pass (the chains are independent).
    pairs, pair_of_column = noise_motion_pairs(noise, motion)
    n_columns = z.shape[1]
    both, both_var, _ = chains.smooth_chains(np.concatenate([z, np.zeros((n_frames, pairs.shape[0]))], axis=1),
                                             np.concatenate([noise.ravel(), pairs[:, 0]]),
                                             np.concatenate([np.repeat(motion, 3), pairs[:, 1]]), dt)
    smoothed, smoothed_var, measured_pairs = both[:, :n_columns], both_var[:, :n_columns], both_var[:, n_columns:]
    missing = missing_markers(markers)
    seen = (~missing).any(axis=0)      # a marker missing in every frame keeps its measurement noise
    estimated = np.where(seen[None, :, None], smoothed.reshape(n_frames, n_markers, 3), np.nan)
    frame_variance = np.where(seen[None, :, None] & (smoothed_var.reshape(estimated.shape) > 0),
                              smoothed_var.reshape(estimated.shape), np.nan)
    covariance = None
    if modes is not None and mode_weight > 0:
        completed = np.where(np.isnan(z), np.nan_to_num(estimated.reshape(z.shape)), z)
        in_modes, in_modes_var, in_modes_cov = smooth_in_modes(completed, noise.ravel(), modes, dt, motion_scale,
                                                               chains)
        smoothed = mode_weight * in_modes + (1.0 - mode_weight) * smoothed
        smoothed_var = mode_weight * in_modes_var + (1.0 - mode_weight) * smoothed_var
        # The occlusion fill is the same blend, so a marker dropping out or coming back does not switch
        # from one model's estimate to the other's in one frame.
        estimated = np.where(seen[None, :, None], smoothed.reshape(estimated.shape), np.nan)
    smoothed = smoothed.reshape(n_frames, n_markers, 3)
    smoothed[missing] = np.nan

    def over_present_frames(sample_variance):
        """(J, 3): the median over each marker's present frames; a marker never seen keeps its noise."""
        median = noise.copy()
        if seen.any():
            median[seen] = nan_median(np.where(missing[..., None], np.nan, sample_variance)[:, seen])
        return median

    variance = over_present_frames(smoothed_var.reshape(estimated.shape))
    if modes is not None and mode_weight > 0:
        # The marker's own variance over time (how it grows toward a gap) at the blend's level: the
        # modes' variance does not see the gaps (they took the fill as a measurement).
        own = over_present_frames(frame_variance)
        frame_variance = frame_variance * np.where(own > 0, variance / np.where(own > 0, own, 1.0), 1.0)[None]
        # Off the diagonal only the modes' chains co-vary; on it, the blend's own variance.
        covariance = mode_weight * in_modes_cov
        covariance[np.diag_indices_from(covariance)] = variance.ravel()
    measured_var = measured_pairs[:, pair_of_column].reshape(estimated.shape)
    measured_median = np.maximum(nan_median(measured_pairs), 1e-300)[pair_of_column].reshape(variance.shape)
    typical_variance = variance[None] * measured_var / measured_median[None]
    return FilteredMarkers(markers=smoothed, variance=variance, noise_variance=noise, motion=motion,
                           estimated=estimated, frame_variance=frame_variance, typical_variance=typical_variance,
                           covariance=covariance)


_AXES_CACHE: OrderedDict = OrderedDict()   # (id of modes, noise scale) -> (eigenvectors, null), the last few
AXES_CACHE_SIZE = 8
# Whitened modes whose eigenvalue is below this fraction of the largest are the shapes' null space at
# the markers: their eigenvectors are whatever basis LAPACK picks (it changes with its thread count),
# so they share one motion density and one chain setting, which makes their smoothing the same in any basis.
NULL_MODE_RTOL = 1e-9


def whitened_axes(modes: np.ndarray, scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The eigenvectors of ``modes`` whitened by ``scale`` (C, C), and which of them span its null
    space (C,) bool (:data:`NULL_MODE_RTOL`). A batch's takes share the modes (the index's) and
    mostly their noise, so the last few are kept: each is an eigendecomposition of a 3J x 3J matrix
    (~17 ms for the ICT face's 450 rows on 2 cores), the same for every take."""
    key = (id(modes), np.shape(modes), np.asarray(scale, np.float64).tobytes())
    entry = _AXES_CACHE.get(key)
    if entry is None:
        whitened = np.asarray(modes, dtype=np.float64) / scale[:, None] / scale[None, :]
        eigenvalues, axes = np.linalg.eigh(0.5 * (whitened + whitened.T))
        entry = (axes, eigenvalues <= NULL_MODE_RTOL * max(float(eigenvalues.max(initial=0.0)), 1e-300))
        if isinstance(modes, np.ndarray):   # an entry lives no longer than its modes (ids are reused)
            _AXES_CACHE[key] = entry
            weakref.finalize(modes, _AXES_CACHE.pop, key, None)
            while len(_AXES_CACHE) > AXES_CACHE_SIZE:
                _AXES_CACHE.popitem(last=False)
    return entry


def mode_motion(log_likelihood: np.ndarray, null: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """(C,) each whitened mode's density: the grid's likeliest for it alone, and for the null-space
    modes together (``null`` (C,) bool) the likeliest for all of them, by their summed likelihood.
    ``log_likelihood`` (G, C): each grid density's chain log-likelihood per mode."""
    motion = grid[log_likelihood.argmax(axis=0)]
    if null.any():
        motion[null] = grid[log_likelihood[:, null].sum(axis=1).argmax()]
    return motion


def mode_scale(variance: np.ndarray) -> np.ndarray:
    """(C,) each coordinate's noise standard deviation, by which the modes are whitened; a coordinate
    given without noise is floored far below the others, so the whitening stays finite."""
    variance = np.asarray(variance, dtype=np.float64)
    return np.sqrt(np.maximum(variance, 1e-6 * float(np.max(variance, initial=0.0)) + 1e-300))


def modes_covariance(axes: np.ndarray, typical: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """(C, C) the coordinates' posterior covariance from each whitened mode's typical posterior
    variance ``typical`` (C,): :func:`smooth_in_modes`' third result."""
    covariance = (axes * typical[None]) @ axes.T * scale[:, None] * scale[None, :]
    return 0.5 * (covariance + covariance.T)


def smooth_in_modes(z: np.ndarray, variance: np.ndarray, modes: np.ndarray, dt: float, motion_scale: float = 1.0,
                    chains=None) -> tuple[np.ndarray, np.ndarray]:
    """Smooth complete trajectories in the noise-whitened eigenvectors of ``modes``, each
    eigenvector's chain with its own most likely density (:data:`MODE_MOTION_GRID`), those of the
    null space with one density for all (:func:`mode_motion`), so the result does not depend on the
    basis LAPACK picks for it.

    Parameters
    ----------
    z : (F, C) float array
        Every coordinate of every frame (no NaN).
    variance : (C,) float array
        Each coordinate's noise variance (>= 0; floored at 1e-6 of the largest).
    modes : (C, C) float array
        Symmetric positive semi-definite: how the coordinates co-vary (their motion's axes).
    dt : float ; motion_scale : float ; chains : as :func:`filter_markers`

    Returns
    -------
    smoothed : (F, C) float64
    smoothed_variance : (F, C) float64
        Each coordinate's posterior variance (the diagonal of the whitened modes' posterior, back).
    covariance : (C, C) float64
        The coordinates' posterior covariance in a typical frame: each mode's median posterior
        variance over the frames, turned back from the whitened modes.
    """
    chains = chains or _THIS
    scale = mode_scale(variance)
    axes, null = whitened_axes(modes, scale)                          # (C, C) orthonormal
    coordinates = (np.asarray(z, dtype=np.float64) / scale[None]) @ axes   # unit noise in every mode
    unit = np.ones(coordinates.shape[1])
    grid = MODE_MOTION_GRID
    log_likelihood = chains.chain_log_likelihood(coordinates, unit, np.repeat(grid, unit.size), dt)
    motion = mode_motion(log_likelihood.reshape(grid.size, unit.size), null, grid)
    smoothed, smoothed_var, _ = chains.smooth_chains(coordinates, unit, motion * float(motion_scale), dt)
    typical = nan_median(smoothed_var)                                    # (C,) per mode
    return ((smoothed @ axes.T) * scale[None], (smoothed_var @ (axes.T ** 2)) * (scale ** 2)[None],
            modes_covariance(axes, typical, scale))


def estimate_noise(markers: np.ndarray, fps: float, *, units_per_mm: float, depth_axis: int = 2,
                   noise_grid_mm: np.ndarray = NOISE_GRID_MM, motion_grid: np.ndarray = MOTION_GRID,
                   chains=None) -> tuple[float, float]:
    """The take's marker noise (mm) across and along depth, by likelihood of the filter's model.

    Every marker's likelihood is maximised over its own motion density for each candidate noise;
    the image axes share one noise and the depth axis has its own, as a triangulating capture's
    noise does, so the candidates summed over all markers decide.

    Parameters
    ----------
    markers : (F, J, 3) float array ; fps : float
    units_per_mm : float
        Dataset units per millimetre (0.1 for centimetres).
    depth_axis : int
    chains : as :func:`filter_markers`

    Returns
    -------
    (noise across depth, noise along depth), in mm
    """
    chains = chains or _THIS
    markers = np.asarray(markers, dtype=np.float64)
    n_frames, n_markers, _ = markers.shape
    dt = 1.0 / float(fps)
    grid = np.asarray(motion_grid, dtype=np.float64)
    noise_grid_mm = np.asarray(noise_grid_mm, dtype=np.float64)
    best = []
    for axes in ([a for a in range(3) if a != depth_axis], [depth_axis]):
        z = markers[:, :, axes].reshape(n_frames, n_markers * len(axes))
        n_chains = z.shape[1]
        # Every (noise, motion) candidate of every column in one pass of chains: noise-major, then
        # motion, then column, as chain_log_likelihood reads them.
        variance = np.repeat((noise_grid_mm * units_per_mm) ** 2, grid.size * n_chains)
        density = np.tile(np.repeat(grid, n_chains), noise_grid_mm.size)
        log_likelihood = chains.chain_log_likelihood(z, variance, density, dt)
        scores = log_likelihood.reshape(noise_grid_mm.size, grid.size, n_markers, -1).sum(axis=3)
        # Each candidate noise scores every marker at its own best motion; the sum over markers decides.
        best.append(float(noise_grid_mm[int(np.argmax(scores.max(axis=1).sum(axis=1)))]))
    return best[0], best[1]


_THIS = sys.modules[__name__]  # the default runner of the chains: the functions above
