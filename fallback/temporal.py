"""Markers filtered over time by their noise and their motion: a Kalman filter with a
Rauch-Tung-Striebel smoother per marker coordinate, in NumPy, float64.

Each coordinate of each marker is a particle of constant velocity driven by white acceleration of
spectral density ``q`` (length^2 / s^3), observed with noise of variance ``r``. The smoother gives
the most probable trajectory given the whole take, and its variance, which the fit then uses as
the markers' noise. ``q`` is chosen per marker by the take's own likelihood (marker motion differs
a lot: the jaw's markers accelerate far more than the forehead's), and so is the noise when the
user does not give it. Every setting is in seconds, never in frames, so a take at 30, 60 or
120 Hz is filtered alike. Missing samples (NaN) are predicted through and stay missing in the
output: the solve treats them as it treats any missing marker.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["MOTION_GRID", "NOISE_GRID_MM", "FilteredMarkers", "smooth_chains", "filter_markers", "estimate_noise"]

# Candidate white-acceleration densities, dataset units^2 / s^3 (cm for ICT): from a marker that
# barely moves (forehead) to a jaw snapping open; the likelihood picks one per marker.
MOTION_GRID = 10.0 ** np.arange(-1.0, 6.01, 0.5)
# Candidate noise standard deviations (mm) when the take's own noise is estimated.
NOISE_GRID_MM = np.array([0.01, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.7, 1.0, 1.4, 2.0])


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
    n_frames, n_chains = z.shape
    r = np.asarray(variance, dtype=np.float64)
    transition = np.array([[1.0, dt], [0.0, 1.0]])
    process = np.asarray(q, dtype=np.float64)[:, None, None] * np.array([[dt ** 3 / 3, dt ** 2 / 2],
                                                                         [dt ** 2 / 2, dt]])[None]
    observed = ~np.isnan(z)
    first = np.where(observed.any(axis=0), observed.argmax(axis=0), 0)
    start = z[first, np.arange(n_chains)]
    state = np.stack([np.where(np.isfinite(start), start, 0.0), np.zeros(n_chains)], axis=1)
    cov = np.zeros((n_chains, 2, 2))
    cov[:, 0, 0] = 1e4 * r.max(initial=1.0) + 1.0  # vague: the first observation decides
    cov[:, 1, 1] = 1e6
    filtered, filtered_cov = np.empty((n_frames, n_chains, 2)), np.empty((n_frames, n_chains, 2, 2))
    predicted, predicted_cov = np.empty_like(filtered), np.empty_like(filtered_cov)
    log_likelihood = np.zeros(n_chains)
    seen = np.zeros(n_chains, dtype=bool)
    for f in range(n_frames):
        if f:
            state = state @ transition.T
            cov = transition[None] @ cov @ transition.T[None] + process
        predicted[f], predicted_cov[f] = state, cov
        obs = observed[f]
        innovation_var = cov[:, 0, 0] + r
        innovation = np.where(obs, z[f] - state[:, 0], 0.0)
        gain = np.where(obs[:, None], cov[:, :, 0] / innovation_var[:, None], 0.0)
        state = state + gain * innovation[:, None]
        cov = cov - gain[:, :, None] * cov[:, None, 0, :]
        counted = obs & seen
        log_likelihood -= np.where(counted, 0.5 * (np.log(2 * np.pi * innovation_var)
                                                   + innovation ** 2 / innovation_var), 0.0)
        seen |= obs
        filtered[f], filtered_cov[f] = state, cov
    smoothed, smoothed_cov = filtered.copy(), filtered_cov.copy()
    for f in range(n_frames - 2, -1, -1):
        gain = filtered_cov[f] @ transition.T[None] @ np.linalg.inv(predicted_cov[f + 1])
        smoothed[f] = filtered[f] + np.einsum("cij,cj->ci", gain, smoothed[f + 1] - predicted[f + 1])
        smoothed_cov[f] = filtered_cov[f] + gain @ (smoothed_cov[f + 1] - predicted_cov[f + 1]) @ np.swapaxes(gain, 1, 2)
    return smoothed[..., 0], smoothed_cov[..., 0, 0], log_likelihood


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
        The white-acceleration density chosen for each marker.
    """

    markers: np.ndarray
    variance: np.ndarray
    noise_variance: np.ndarray
    motion: np.ndarray


def _per_marker_motion(z, variance, dt, n_markers, grid):
    """The grid density of highest likelihood for each marker (its three coordinates together)."""
    scores = np.stack([smooth_chains(z, variance, np.full(z.shape[1], q), dt)[2].reshape(n_markers, 3).sum(axis=1)
                       for q in grid])
    return grid[scores.argmax(axis=0)], scores.max(axis=0)


def filter_markers(markers: np.ndarray, noise_variance: np.ndarray, fps: float, *,
                   motion_grid: np.ndarray = MOTION_GRID) -> FilteredMarkers:
    """Smooth each marker's trajectory with its own motion density, chosen by likelihood.

    Parameters
    ----------
    markers : (F, J, 3) float array
        NaN marks a missing marker.
    noise_variance : (J, 3) or (3,) float array
        Measurement noise variance per coordinate (dataset units squared), > 0.
    fps : float
        Frames per second of the take.
    motion_grid : (G,) float array
        Candidate white-acceleration densities (dataset units^2 / s^3).

    Returns
    -------
    FilteredMarkers
    """
    markers = np.asarray(markers, dtype=np.float64)
    n_frames, n_markers, _ = markers.shape
    noise = np.broadcast_to(np.asarray(noise_variance, dtype=np.float64), (n_markers, 3)).copy()
    z = markers.reshape(n_frames, 3 * n_markers)
    dt = 1.0 / float(fps)
    motion, _ = _per_marker_motion(z, noise.ravel(), dt, n_markers, np.asarray(motion_grid, dtype=np.float64))
    smoothed, smoothed_var, _ = smooth_chains(z, noise.ravel(), np.repeat(motion, 3), dt)
    smoothed = smoothed.reshape(n_frames, n_markers, 3)
    missing = np.isnan(markers).any(axis=2)
    smoothed[missing] = np.nan
    smoothed_var = smoothed_var.reshape(n_frames, n_markers, 3)
    var = np.where(missing[..., None], np.nan, smoothed_var)
    with np.errstate(all="ignore"):
        median = np.nanmedian(var, axis=0) if (~missing).any() else np.full((n_markers, 3), np.nan)
    variance = np.where(np.isfinite(median), median, noise)
    return FilteredMarkers(markers=smoothed, variance=variance, noise_variance=noise, motion=motion)


def estimate_noise(markers: np.ndarray, fps: float, *, units_per_mm: float, depth_axis: int = 2,
                   noise_grid_mm: np.ndarray = NOISE_GRID_MM, motion_grid: np.ndarray = MOTION_GRID) -> tuple[float, float]:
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

    Returns
    -------
    (noise across depth, noise along depth), in mm
    """
    markers = np.asarray(markers, dtype=np.float64)
    n_frames, n_markers, _ = markers.shape
    dt = 1.0 / float(fps)
    grid = np.asarray(motion_grid, dtype=np.float64)
    best = []
    for axes in ([a for a in range(3) if a != depth_axis], [depth_axis]):
        z = markers[:, :, axes].reshape(n_frames, n_markers * len(axes))
        totals = []
        for sigma in noise_grid_mm:
            var = np.full(z.shape[1], (sigma * units_per_mm) ** 2)
            scores = np.stack([smooth_chains(z, var, np.full(z.shape[1], q), dt)[2].reshape(n_markers, len(axes)).sum(axis=1)
                               for q in grid])
            totals.append(scores.max(axis=0).sum())
        best.append(float(noise_grid_mm[int(np.argmax(totals))]))
    return best[0], best[1]
