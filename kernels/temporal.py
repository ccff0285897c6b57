"""The temporal filter as Warp kernels (twins of :mod:`lgi_gpu.fallback.temporal`): one thread per
chain (a coordinate of a marker under one candidate motion density), frames in order inside it.

The recursion is the oracle's, component by component, in float64: a chain's filter is sequential
in time, and thousands of chains (markers x coordinates x candidates) make the parallelism.

Compiled without floating-point contraction: the vague start makes a chain's first covariances
differences of numbers far larger than themselves, so how each product is rounded shows in the first
frames' smoothed variance (the float64 oracle is itself only good to 2.4e-4 relative there, against
extended precision, on the parity test's chains). With CUDA's default fused multiply-adds the
kernels differed from the oracle by that much; unfused, each operation rounds as NumPy's does.
"""

from __future__ import annotations

import numpy as np
import warp as wp

__all__ = ["chain_log_likelihood", "smooth_chains", "to_modes", "from_modes", "column_median", "present_median"]

wp.set_module_options({"fuse_fp": False})


@wp.func
def _first_observation(z: wp.array2d(dtype=wp.float64), c: int) -> wp.float64:
    for f in range(z.shape[0]):
        if not wp.isnan(z[f, c]):
            return z[f, c]
    return wp.float64(0.0)


@wp.func
def _store_state(states: wp.array3d(dtype=wp.float64), f: int, c: int, x0: wp.float64, x1: wp.float64,
                 p00: wp.float64, p01: wp.float64, p11: wp.float64):
    states[0, f, c] = x0
    states[1, f, c] = x1
    states[2, f, c] = p00
    states[3, f, c] = p01
    states[4, f, c] = p11


@wp.kernel
def filter_chains_kernel(z: wp.array2d(dtype=wp.float64), r: wp.array(dtype=wp.float64),
                         q: wp.array(dtype=wp.float64), dt: wp.float64, start_var: wp.float64, store: int,
                         log_likelihood: wp.array(dtype=wp.float64), filtered: wp.array3d(dtype=wp.float64),
                         predicted: wp.array3d(dtype=wp.float64)):
    chain = wp.tid()
    c = chain % z.shape[1]   # the column it observes: candidates of one column share it
    rc = r[chain % r.shape[0]]   # its column's variance, or its own (one per chain)
    x0 = _first_observation(z, c)
    x1 = wp.float64(0.0)
    p00 = start_var
    p01 = wp.float64(0.0)
    p11 = wp.float64(1.0e6)
    q00 = q[chain] * dt * dt * dt / wp.float64(3.0)
    q01 = q[chain] * dt * dt / wp.float64(2.0)
    q11 = q[chain] * dt
    ll = wp.float64(0.0)
    seen = int(0)
    for f in range(z.shape[0]):
        if f > 0:
            x0 = x0 + dt * x1
            n00 = p00 + wp.float64(2.0) * dt * p01 + dt * dt * p11 + q00
            n01 = p01 + dt * p11 + q01
            n11 = p11 + q11
            p00 = n00
            p01 = n01
            p11 = n11
        if store != 0:
            _store_state(predicted, f, chain, x0, x1, p00, p01, p11)
        obs = z[f, c]
        if not wp.isnan(obs):
            s = p00 + rc
            innovation = obs - x0
            k0 = p00 / s
            k1 = p01 / s
            x0 = x0 + k0 * innovation
            x1 = x1 + k1 * innovation
            u11 = p11 - k1 * p01
            u01 = p01 - k0 * p01
            u00 = p00 - k0 * p00
            p00 = u00
            p01 = u01
            p11 = u11
            if seen != 0:
                ll -= wp.float64(0.5) * (wp.log(wp.float64(6.283185307179586) * s) + innovation * innovation / s)
            seen = 1
        if store != 0:
            _store_state(filtered, f, chain, x0, x1, p00, p01, p11)
    log_likelihood[chain] = ll


@wp.kernel
def smooth_backward_kernel(filtered: wp.array3d(dtype=wp.float64), predicted: wp.array3d(dtype=wp.float64),
                           dt: wp.float64, smoothed: wp.array2d(dtype=wp.float64),
                           smoothed_var: wp.array2d(dtype=wp.float64)):
    c = wp.tid()
    last = filtered.shape[1] - 1
    x0 = filtered[0, last, c]
    x1 = filtered[1, last, c]
    s00 = filtered[2, last, c]
    s01 = filtered[3, last, c]
    s11 = filtered[4, last, c]
    smoothed[last, c] = x0
    smoothed_var[last, c] = s00
    for step in range(last):
        f = last - 1 - step
        f00 = filtered[2, f, c]
        f01 = filtered[3, f, c]
        f11 = filtered[4, f, c]
        a00 = predicted[2, f + 1, c]
        a01 = predicted[3, f + 1, c]
        a11 = predicted[4, f + 1, c]
        det = a00 * a11 - a01 * a01
        m00 = f00 + dt * f01
        m01 = f01
        m10 = f01 + dt * f11
        m11 = f11
        g00 = (m00 * a11 - m01 * a01) / det
        g01 = (m01 * a00 - m00 * a01) / det
        g10 = (m10 * a11 - m11 * a01) / det
        g11 = (m11 * a00 - m10 * a01) / det
        d0 = x0 - predicted[0, f + 1, c]
        d1 = x1 - predicted[1, f + 1, c]
        x0 = filtered[0, f, c] + g00 * d0 + g01 * d1
        x1 = filtered[1, f, c] + g10 * d0 + g11 * d1
        e00 = s00 - a00
        e01 = s01 - a01
        e11 = s11 - a11
        t00 = g00 * e00 + g01 * e01
        t01 = g00 * e01 + g01 * e11
        t10 = g10 * e00 + g11 * e01
        t11 = g10 * e01 + g11 * e11
        n00 = f00 + t00 * g00 + t01 * g01
        n01 = f01 + t00 * g10 + t01 * g11
        n11 = f11 + t10 * g10 + t11 * g11
        s00 = n00
        s01 = n01
        s11 = n11
        smoothed[f, c] = x0
        smoothed_var[f, c] = s00


def chain_log_likelihood(z: wp.array, r: wp.array, q: wp.array, dt: float, start_variance: float) -> wp.array:
    """(G C,) float64 log-likelihood per chain. z : (F, C) float64 (NaN missing); r : (C,) or (G C,)
    float64, per column or per chain; q : (G C,) float64, G candidate densities of every column
    (chain i observes column i mod C, so the take goes up once for all candidates);
    ``start_variance``: the position variance before the first observation
    (:func:`lgi_gpu.fallback.temporal.start_variance`)."""
    device = z.device
    ll = wp.empty(q.shape[0], dtype=wp.float64, device=device)
    empty = wp.empty((5, 0, 0), dtype=wp.float64, device=device)
    wp.launch(filter_chains_kernel, dim=q.shape[0],
              inputs=[z, r, q, wp.float64(dt), wp.float64(start_variance), 0], outputs=[ll, empty, empty],
              device=device)
    return ll


def smooth_chains(z: wp.array, r: wp.array, q: wp.array, dt: float, start_variance: float):
    """Smoothed positions (F, C), their variances (F, C) and the log-likelihood (C,), float64
    (arguments as :func:`chain_log_likelihood`)."""
    device = z.device
    n_frames, n_chains = z.shape
    ll = wp.empty(n_chains, dtype=wp.float64, device=device)
    filtered = wp.empty((5, n_frames, n_chains), dtype=wp.float64, device=device)
    predicted = wp.empty((5, n_frames, n_chains), dtype=wp.float64, device=device)
    wp.launch(filter_chains_kernel, dim=n_chains,
              inputs=[z, r, q, wp.float64(dt), wp.float64(start_variance), 1], outputs=[ll, filtered, predicted],
              device=device)
    smoothed = wp.empty((n_frames, n_chains), dtype=wp.float64, device=device)
    smoothed_var = wp.empty((n_frames, n_chains), dtype=wp.float64, device=device)
    wp.launch(smooth_backward_kernel, dim=n_chains, inputs=[filtered, predicted, wp.float64(dt)],
              outputs=[smoothed, smoothed_var], device=device)
    return smoothed, smoothed_var, ll


@wp.kernel
def to_modes_kernel(z: wp.array2d(dtype=wp.float64), scale: wp.array(dtype=wp.float64),
                    axes: wp.array2d(dtype=wp.float64), out: wp.array2d(dtype=wp.float64)):
    # Thread (f, m): frame f's whitened coordinates along eigenvector m, ``(z / scale) @ axes``.
    f, m = wp.tid()
    acc = wp.float64(0.0)
    for c in range(z.shape[1]):
        acc += z[f, c] / scale[c] * axes[c, m]
    out[f, m] = acc


@wp.kernel
def from_modes_kernel(smoothed: wp.array2d(dtype=wp.float64), smoothed_var: wp.array2d(dtype=wp.float64),
                      axes: wp.array2d(dtype=wp.float64), scale: wp.array(dtype=wp.float64),
                      out: wp.array2d(dtype=wp.float64), out_var: wp.array2d(dtype=wp.float64)):
    # Thread (f, c): coordinate c back from the modes, ``(s @ axes.T) * scale`` and the variance's
    # diagonal ``(v @ axes.T ** 2) * scale ** 2``.
    f, c = wp.tid()
    acc = wp.float64(0.0)
    acc_var = wp.float64(0.0)
    for m in range(axes.shape[1]):
        a = axes[c, m]
        acc += smoothed[f, m] * a
        acc_var += smoothed_var[f, m] * (a * a)
    out[f, c] = acc * scale[c]
    out_var[f, c] = acc_var * (scale[c] * scale[c])


def to_modes(z: wp.array, scale: wp.array, axes: wp.array) -> wp.array:
    """(F, C) float64 ``(z / scale) @ axes``: z (F, C), scale (C,), axes (C, C), on their device."""
    out = wp.empty(z.shape, dtype=wp.float64, device=z.device)
    wp.launch(to_modes_kernel, dim=z.shape, inputs=[z, scale, axes], outputs=[out], device=z.device)
    return out


def from_modes(smoothed: wp.array, smoothed_var: wp.array, axes: wp.array, scale: wp.array):
    """(F, C) ``(smoothed @ axes.T) * scale`` and (F, C) ``(smoothed_var @ axes.T ** 2) * scale ** 2``, float64."""
    device = smoothed.device
    out = wp.empty(smoothed.shape, dtype=wp.float64, device=device)
    out_var = wp.empty(smoothed.shape, dtype=wp.float64, device=device)
    wp.launch(from_modes_kernel, dim=smoothed.shape, inputs=[smoothed, smoothed_var, axes, scale],
              outputs=[out, out_var], device=device)
    return out, out_var


def column_median(values: wp.array) -> tuple:
    """Each column's order statistics (F - 1) // 2 and F // 2, (C,) float64 each, of ``values``
    (F, C) float64 without NaN: their mean is the median, as :func:`lgi_gpu.fallback.temporal.nan_median`'s
    (:func:`present_median` with every sample present)."""
    every_sample = wp.zeros((values.shape[0], 1), dtype=wp.int32, device=values.device)
    return present_median(values, every_sample, group=max(values.shape[1], 1))


# The filter's per-sample steps (twins of lgi_gpu.fallback.temporal.filter_markers' array steps,
# operation for operation, so they round as NumPy does). Column c is coordinate c % 3 of marker
# c // 3; ``seen`` (J,) and ``missing`` (F, J) are int32 flags.

@wp.func
def _nan_to_num(x: wp.float64) -> wp.float64:
    if wp.isnan(x):
        return wp.float64(0.0)
    if wp.isinf(x):
        if x > wp.float64(0.0):
            return wp.float64(1.7976931348623157e308)
        return wp.float64(-1.7976931348623157e308)
    return x


@wp.kernel
def estimates_kernel(z: wp.array2d(dtype=wp.float64), smoothed: wp.array2d(dtype=wp.float64),
                     smoothed_var: wp.array2d(dtype=wp.float64), seen: wp.array(dtype=wp.int32),
                     estimated: wp.array2d(dtype=wp.float64), frame_variance: wp.array2d(dtype=wp.float64),
                     completed: wp.array2d(dtype=wp.float64)):
    # Each marker's own estimate and its variance (NaN for a marker never seen, or a variance the
    # recursion rounded to zero or below), and the take with its missing samples filled by them.
    f, c = wp.tid()
    nan = wp.float64(wp.nan)
    estimate = nan
    variance = nan
    if seen[c // 3] != 0:
        estimate = smoothed[f, c]
        if smoothed_var[f, c] > wp.float64(0.0):
            variance = smoothed_var[f, c]
    estimated[f, c] = estimate
    frame_variance[f, c] = variance
    sample = z[f, c]
    if wp.isnan(sample):
        sample = _nan_to_num(estimate)
    completed[f, c] = sample


@wp.kernel
def blend_models_kernel(in_modes: wp.array2d(dtype=wp.float64), in_modes_var: wp.array2d(dtype=wp.float64),
                        smoothed: wp.array2d(dtype=wp.float64), smoothed_var: wp.array2d(dtype=wp.float64),
                        weight: wp.float64, rest: wp.float64, seen: wp.array(dtype=wp.int32),
                        missing: wp.array2d(dtype=wp.int32), markers: wp.array2d(dtype=wp.float64),
                        estimated: wp.array2d(dtype=wp.float64), variance: wp.array2d(dtype=wp.float64)):
    # The blend of the modes' estimate (``weight``) and each marker's own (``rest`` = 1 - weight):
    # the filtered markers (NaN where missing), the occlusion fill, and their variance.
    f, c = wp.tid()
    blended = weight * in_modes[f, c] + rest * smoothed[f, c]
    variance[f, c] = weight * in_modes_var[f, c] + rest * smoothed_var[f, c]
    estimate = wp.float64(wp.nan)
    if seen[c // 3] != 0:
        estimate = blended
    estimated[f, c] = estimate
    if missing[f, c // 3] != 0:
        blended = wp.float64(wp.nan)
    markers[f, c] = blended


@wp.kernel
def mask_missing_kernel(smoothed: wp.array2d(dtype=wp.float64), missing: wp.array2d(dtype=wp.int32),
                        markers: wp.array2d(dtype=wp.float64)):
    f, c = wp.tid()
    value = smoothed[f, c]
    if missing[f, c // 3] != 0:
        value = wp.float64(wp.nan)
    markers[f, c] = value


@wp.kernel
def count_present_kernel(values: wp.array2d(dtype=wp.float64), missing: wp.array2d(dtype=wp.int32), group: int,
                         count: wp.array(dtype=wp.int32)):
    f, c = wp.tid()
    if missing[f, c // group] == 0 and not wp.isnan(values[f, c]):
        wp.atomic_add(count, c, 1)


@wp.kernel
def present_median_kernel(values: wp.array2d(dtype=wp.float64), missing: wp.array2d(dtype=wp.int32), group: int,
                          count: wp.array(dtype=wp.int32), low: wp.array(dtype=wp.float64),
                          high: wp.array(dtype=wp.float64)):
    # Thread (i, c): whether sample i of column c is its order statistic (n - 1) // 2 or n // 2 among
    # its n = count[c] present (missing[i, c // group] zero), non-NaN samples, counting those below
    # and equal to it. Equal values write the same number.
    i, c = wp.tid()
    v = values[i, c]
    if missing[i, c // group] != 0 or wp.isnan(v):
        return
    below = int(0)
    equal = int(0)
    for j in range(values.shape[0]):
        w = values[j, c]
        if missing[j, c // group] == 0 and not wp.isnan(w):
            if w < v:
                below += 1
            elif w == v:
                equal += 1
    k_low = (count[c] - 1) // 2
    k_high = count[c] // 2
    if below <= k_low and k_low < below + equal:
        low[c] = v
    if below <= k_high and k_high < below + equal:
        high[c] = v


@wp.kernel
def scale_columns_kernel(values: wp.array2d(dtype=wp.float64), factor: wp.array(dtype=wp.float64),
                         out: wp.array2d(dtype=wp.float64)):
    f, c = wp.tid()
    out[f, c] = values[f, c] * factor[c]


@wp.kernel
def typical_variance_kernel(measured: wp.array2d(dtype=wp.float64), pair_of_column: wp.array(dtype=wp.int32),
                            variance: wp.array(dtype=wp.float64), median: wp.array(dtype=wp.float64),
                            out: wp.array2d(dtype=wp.float64)):
    # A measured sample's variance at each frame, at the take's level: its (noise, motion) pair's
    # chain relative to that chain's median.
    f, c = wp.tid()
    p = pair_of_column[c]
    out[f, c] = variance[c] * measured[f, p] / median[p]


def present_median(values: wp.array, missing: wp.array, group: int = 3) -> tuple:
    """Each column's order statistics (n - 1) // 2 and n // 2 over its n present, non-NaN samples
    ((C,) float64 each, NaN where n is 0): their mean is the median. values : (F, C) float64 ;
    missing : (F, C // group) int32, nonzero where the ``group`` columns of a marker (its x, y, z)
    are missing in a frame."""
    device = values.device
    n_columns = values.shape[1]
    count = wp.zeros(n_columns, dtype=wp.int32, device=device)
    low = wp.full(n_columns, wp.float64(np.nan), dtype=wp.float64, device=device)
    high = wp.full(n_columns, wp.float64(np.nan), dtype=wp.float64, device=device)
    wp.launch(count_present_kernel, dim=values.shape, inputs=[values, missing, int(group)], outputs=[count],
              device=device)
    wp.launch(present_median_kernel, dim=values.shape, inputs=[values, missing, int(group), count],
              outputs=[low, high], device=device)
    return low, high
