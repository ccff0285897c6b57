"""The baselines that LGI is judged against (docs/BENCHMARK.md, the paper's section 7 and Fig. 4).

- :class:`BlendshapeFit`: a linear rig fitted to the markers per frame, with a ridge term on the
  weights and a soft penalty keeping them in [0, 1] (the paper's Fig. 4 Middle).
- :class:`RbfInterpolation`: the marker displacements interpolated smoothly over the neutral
  (Fig. 4 Middle Left), with a radial basis function over the 3-D neutral positions.
- :func:`tune_ridge` / :func:`tune_parameter`: pick a baseline's strength on a take other than
  the one reported, as a careful user would; an untuned baseline is a strawman.

Markers are ``(F, J, 3)`` float arrays in the dataset's units, NaN where missing. Both baselines
return ``(F, V, 3)`` meshes in the dtype of their inputs (float32 in, float32 out: the meshes are
large and a float32 centimetre is far finer than any error reported).

Speed: both baselines do many small dense solves. On a small shared machine OpenBLAS's threads
make those 10-100x slower than one thread (measured on a 2-core box: RBF 15 vs 270 frames/s);
run with ``OPENBLAS_NUM_THREADS=1`` there (``perf/heldout_benchmark.py`` sets it).
"""

from __future__ import annotations

from typing import Callable, Iterable, Sequence

import numpy as np
import scipy.linalg
from scipy.interpolate import RBFInterpolator

from lgi_gpu.core.model import BundleLayout
from lgi_gpu.evaluation.metrics import vertex_errors

__all__ = ["BlendshapeFit", "RbfInterpolation", "tune_ridge", "tune_parameter"]


def _check_markers(markers, n_bundles: int) -> np.ndarray:
    array = np.asarray(markers, dtype=np.float64)
    if array.ndim == 2:
        array = array[None]
    if array.ndim != 3 or array.shape[1:] != (n_bundles, 3):
        raise ValueError(f"markers must be an (F, {n_bundles}, 3) array, got shape {np.shape(markers)}")
    return array


def _spd_inverse(matrix: np.ndarray) -> np.ndarray:
    inverse = scipy.linalg.cho_solve(scipy.linalg.cho_factor(matrix), np.eye(matrix.shape[0]))
    return 0.5 * (inverse + inverse.T)


def _line_minimum(w, d, slope0, curv, c) -> float:
    """Exact minimiser in [0, 1] of t -> objective(w + t d) for the box-penalised quadratic.

    Its derivative ``slope0 + t curv + c d.(min(w + t d, 0) + max(w + t d - 1, 0))`` is piecewise
    linear and non-decreasing in t, with breakpoints where a weight crosses 0 or 1: evaluate it at
    the breakpoints and interpolate linearly inside the bracketing piece.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        crossings = np.concatenate([-w / d, (1.0 - w) / d])
    knots = np.unique(np.concatenate([[0.0, 1.0], crossings[(crossings > 0.0) & (crossings < 1.0)]]))
    points = w[None, :] + knots[:, None] * d[None, :]
    slopes = slope0 + knots * curv + c * ((np.minimum(points, 0.0) + np.maximum(points - 1.0, 0.0)) @ d)
    if slopes[-1] <= 0.0:
        return 1.0
    if slopes[0] >= 0.0:
        return 0.0
    k = int(np.searchsorted(slopes, 0.0))  # slopes[k - 1] < 0 <= slopes[k]
    t0, t1, s0, s1 = knots[k - 1], knots[k], slopes[k - 1], slopes[k]
    return float(t0 + (t1 - t0) * (-s0) / (s1 - s0))


def _present_groups(present: np.ndarray):
    """Yield (frame indices, present mask (J,)) for each distinct set of present markers."""
    patterns, inverse = np.unique(present, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    order = np.argsort(inverse, kind="stable")
    bounds = np.searchsorted(inverse[order], np.arange(patterns.shape[0] + 1))
    for g in range(patterns.shape[0]):
        yield order[bounds[g]:bounds[g + 1]], patterns[g]


class BlendshapeFit:
    """Per-frame fit of a linear rig to the markers, with ridge and a soft [0, 1] box on the weights.

    For each frame the weights ``w`` (K,) minimise::

        sum_j |b_j(w) - m_j|^2  +  ridge * |w|^2  +  box_weight * sum_k (min(w_k, 0)^2 + max(w_k - 1, 0)^2)

    over the present markers ``m_j``, where ``b_j(w) = p_j(neutral) + sum_k w_k p_j(rig_k)`` is
    bundle j's surface point on the rigged mesh (a bundle point is linear in the vertices, so the
    rig's bundle points make a fixed ``(3J, K)`` matrix A). The objective is convex and piecewise
    quadratic; it is minimised exactly by a semi-smooth Newton (active-set) iteration with an exact
    line search. All frames share one factorisation of ``A'A + ridge I``: a frame's missing markers
    and out-of-box weights enter as a low-rank (Woodbury) update, and each frame starts from the
    previous frame's solution, so thousands of frames take seconds.

    Parameters
    ----------
    neutral : (V, 3) float array
        Neutral mesh.
    rig : (K, V, 3) float array
        Rig targets as displacements from ``neutral``.
    layout : BundleLayout
        Where the markers sit.
    ridge : float
        Strength of the ridge term, in squared dataset units (cm^2 for ICT) like the data term. It
        trades marker fit for plausible weights; tune it on another take (:func:`tune_ridge`).
    box_weight : float
        Strength of the soft box penalty, same units. The default makes a weight's excursion out of
        [0, 1] cost more than the marker misfit it could buy (on ICT one rig target moves the bundles
        by 0.3 to 200 cm^2 in summed squares), so weights stay close to the box, yet, as in the
        paper, it is not a hard constraint.
    max_iter : int
        Newton iterations per frame. A warm-started frame needs one or two; a cold start (the first
        frame) a few dozen when the ridge is weak.
    """

    def __init__(self, neutral, rig, layout: BundleLayout, *, ridge: float, box_weight: float = 1000.0,
                 max_iter: int = 200) -> None:
        neutral = np.asarray(neutral)
        rig = np.asarray(rig)
        if neutral.ndim != 2 or neutral.shape[1] != 3:
            raise ValueError(f"neutral must be a (V, 3) array, got shape {neutral.shape}")
        if rig.ndim != 3 or rig.shape[1:] != neutral.shape or rig.shape[0] == 0:
            raise ValueError(f"rig must be a non-empty (K, {neutral.shape[0]}, 3) array, got shape {rig.shape}")
        if not np.all(np.isfinite(rig)) or not np.all(np.isfinite(neutral)):
            raise ValueError("neutral and rig must be finite")
        if layout.triangles.max() >= neutral.shape[0]:
            raise ValueError("the bundle layout refers to vertices beyond the neutral mesh")
        if not ridge >= 0 or not box_weight >= 0:
            raise ValueError(f"ridge and box_weight must be non-negative, got {ridge} and {box_weight}")
        self.neutral = neutral
        self.rig = rig
        self.layout = layout
        self.ridge = float(ridge)
        self.box_weight = float(box_weight)
        self.max_iter = int(max_iter)
        self.dtype = np.result_type(neutral.dtype, rig.dtype, np.float32)
        # Bundle points of the neutral (J, 3) and of each target (K, J, 3) -> A (J, 3, K).
        self._b0 = layout.positions(neutral)
        self._A = np.ascontiguousarray(np.moveaxis(layout.positions(rig), 0, -1))
        self._rig_flat = rig.reshape(rig.shape[0], -1)
        scale = float(np.einsum("jdk,jdk->", self._A, self._A)) / rig.shape[0]
        # With ridge 0 and more targets than marker coordinates the normal equations are singular;
        # a vanishing diagonal shift picks the minimum-norm solution without changing any other.
        self._shift = 1e-10 * max(scale, 1e-30)

    @property
    def n_targets(self) -> int:
        return self.rig.shape[0]

    def solve_weights(self, markers) -> np.ndarray:
        """Rig weights per frame.

        Frames are solved in their given order, each warm-started from the previous frame's
        solution (consecutive frames of a take share nearly all of their active set, so a frame
        typically needs one or two Newton steps). The result does not depend on the order: the
        objective is strictly convex for ``ridge > 0`` and each frame's minimiser is found exactly.

        Parameters
        ----------
        markers : (F, J, 3) float array, NaN where missing

        Returns
        -------
        (F, K) float64 array
        """
        markers = _check_markers(markers, self.layout.n_bundles)
        n_frames = markers.shape[0]
        K = self.n_targets
        missing_rows = np.repeat(np.any(np.isnan(markers), axis=2), 3, axis=1)  # (F, 3J)
        target = np.nan_to_num(markers - self._b0).reshape(n_frames, -1)
        target[missing_rows] = 0.0
        A = self._A.reshape(-1, K)
        # Right-hand sides of every frame in one product: a missing marker's rows are zero in target.
        g = target @ A  # (F, K)
        # Two factorisations serve all frames: a frame's Hessian is H minus its missing markers' rows
        # plus c on its out-of-box weights. With few weights out of the box that is a low-rank update
        # of H; with most of them out (typical: redundant targets all pressed to -0) it is a low-rank
        # update of H + c I on the few free weights. Either goes through the Woodbury identity, so a
        # Newton step costs a small solve instead of a K x K factorisation.
        H = A.T @ A + (self.ridge + self._shift) * np.eye(K)
        Hinv = _spd_inverse(H)
        Ginv = _spd_inverse(H + self.box_weight * np.eye(K)) if self.box_weight > 0 else None
        weights = np.zeros((n_frames, K))
        cache: dict[bytes, tuple] = {}
        previous = None
        for f in range(n_frames):
            rows = np.flatnonzero(missing_rows[f])
            if rows.size == A.shape[0]:
                previous = None  # nothing seen: zero weights, the ridge's answer
                continue
            key = rows.tobytes()
            if key not in cache:
                if len(cache) > 64:
                    cache.clear()
                A_m = A[rows]  # (R, K)
                P = Hinv @ A_m.T  # (K, R)
                PG = Ginv @ A_m.T if Ginv is not None else None
                cache[key] = (A_m, P, A_m @ P, PG, A_m @ PG if PG is not None else None)
            weights[f] = previous = self._solve_frame(H, Hinv, Ginv, g[f], cache[key], previous)
        return weights

    def _solve_frame(self, H, Hinv, Ginv, g, missing, start) -> np.ndarray:
        """Minimise one frame's objective.

        ``Hinv`` = H^-1, ``Ginv`` = (H + c I)^-1; ``missing`` = (A_m, Hinv A_m', A_m Hinv A_m',
        Ginv A_m', A_m Ginv A_m') for the frame's missing rows A_m.
        """
        c = self.box_weight
        A_m, P, Q, PG, QG = missing
        R = A_m.shape[0]
        K = g.size

        def hess(v):  # the frame's Hessian (rows of missing markers removed) times v
            return H @ v - A_m.T @ (A_m @ v) if R else H @ v

        def newton(low, high):
            # Minimiser of the quadratic that equals the objective on this active set:
            # (H - A_m'A_m + c E_S E_S') w = g + c 1_high.
            active = low | high
            rhs = g + c * high
            n_active = int(np.count_nonzero(active))
            if min(n_active, K - n_active) + R > K // 3:
                M = H - A_m.T @ A_m if R else H.copy()
                M[np.diag_indices(K)] += c * active
                return scipy.linalg.cho_solve(scipy.linalg.cho_factor(M), rhs)
            if n_active <= K - n_active:
                # Update of H: + c on the active weights, - the missing rows.
                inv, P_, Q_, idx, sign = Hinv, P, Q, np.flatnonzero(active), 1.0
            else:
                # Update of H + c I: - c on the free weights, - the missing rows.
                inv, P_, Q_, idx, sign = Ginv, PG, QG, np.flatnonzero(~active), -1.0
            y = inv @ rhs
            if R == 0 and idx.size == 0:
                return y
            # M = inv^-1 + U C U' with U = [A_m', E_idx], C = diag(-1 (rows), sign * c (weights)):
            # M^-1 r = y - inv U (C^-1 + U' inv U)^-1 U' y.
            small = np.empty((R + idx.size,) * 2)
            small[:R, :R] = Q_ - np.eye(R)
            small[:R, R:] = P_[idx].T
            small[R:, :R] = P_[idx]
            small[R:, R:] = inv[np.ix_(idx, idx)] + np.eye(idx.size) * (sign / c)
            U_inv = np.concatenate([P_, inv[:, idx]], axis=1)  # inv U
            return y - U_inv @ np.linalg.solve(small, np.concatenate([A_m @ y, y[idx]]))

        if c == 0.0:
            return newton(np.zeros(g.size, bool), np.zeros(g.size, bool))
        if start is None:
            # Cold start: the unconstrained minimiser clipped into the box.
            w = np.clip(newton(np.zeros(g.size, bool), np.zeros(g.size, bool)), 0.0, 1.0)
        else:
            w = start.copy()
        for _ in range(self.max_iter):
            low, high = w < 0.0, w > 1.0
            x = newton(low, high)
            if np.array_equal(x < 0.0, low) and np.array_equal(x > 1.0, high):
                return x  # stationary on its own active set: the minimiser (convex objective)
            # Otherwise step towards it with an exact line search on the piecewise-quadratic
            # objective, which keeps the iteration convergent where plain active-set steps cycle.
            d = x - w
            Hd = hess(d)
            slope0 = d @ (hess(w) - g)
            curv = d @ Hd

            def viol(p):
                return float(np.sum(np.minimum(p, 0.0) ** 2 + np.maximum(p - 1.0, 0.0) ** 2))

            # A full step is taken whenever it descends (the active-set method's fast path);
            # only a step that would climb is shortened to the exact minimiser along d.
            gain = slope0 + 0.5 * curv + 0.5 * c * (viol(x) - viol(w))
            t = 1.0 if gain < 0.0 else _line_minimum(w, d, slope0, curv, c)
            w = w + t * d
            if t * np.abs(d).max() < 1e-13:
                break
        return w

    def solve(self, markers) -> np.ndarray:
        """Reconstruct meshes from markers.

        Parameters
        ----------
        markers : (F, J, 3) float array, NaN where missing

        Returns
        -------
        (F, V, 3) array in the inputs' float dtype: ``neutral + sum_k w_k rig_k``.
        """
        weights = self.solve_weights(markers)
        flat = weights.astype(self.dtype) @ self._rig_flat.astype(self.dtype, copy=False)
        flat += self.neutral.reshape(1, -1).astype(self.dtype, copy=False)
        return flat.reshape(weights.shape[0], *self.neutral.shape)


# Kernels of scipy.interpolate.RBFInterpolator evaluated here directly (r already scaled by epsilon),
# and scipy's default polynomial degree (its minimum degree, at least 0). Others, and degrees above 1
# (the quintic's minimum is 2), go through scipy itself.
_KERNELS = {
    "thin_plate_spline": lambda r: np.where(r > 0.0, r * r * np.log(np.maximum(r, 1e-300)), 0.0),
    "cubic": lambda r: r ** 3,
    "linear": lambda r: -r,
    "multiquadric": lambda r: -np.sqrt(1.0 + r * r),
    "inverse_multiquadric": lambda r: 1.0 / np.sqrt(1.0 + r * r),
    "gaussian": lambda r: np.exp(-r * r),
}
_DEFAULT_DEGREE = {"thin_plate_spline": 1, "cubic": 1}


class RbfInterpolation:
    """Marker displacements interpolated smoothly over the neutral with a radial basis function.

    The displacement field ``d(x)`` over 3-D neutral positions interpolates (or, with smoothing,
    approximates) each present marker's displacement from its bundle point on the neutral; every
    vertex moves by ``d`` at its neutral position. This carries no detail beyond the neutral's: it is
    the paper's Fig. 4 Middle Left (interpolation as in its [6]). The interpolant is that of
    :class:`scipy.interpolate.RBFInterpolator` with the same kernel, smoothing, epsilon and degree.

    For the kernels of scipy with a polynomial of degree at most 1 (the thin-plate spline among
    them) the kernel matrices between the vertices and the markers are computed once; each distinct
    set of present markers then costs one small (J' + 4) solve, and each frame one product.
    Because bundles sit inside triangles, the surface point of a bundle is a blend of its corners'
    interpolated positions and so misses the marker by a little (exact for bundles on vertices).

    Parameters
    ----------
    neutral : (V, 3) float array
    layout : BundleLayout
    kernel : str
        A :class:`scipy.interpolate.RBFInterpolator` kernel; the thin-plate spline is scale-free and
        needs no shape parameter.
    smoothing : float
        Added to the kernel matrix's diagonal, as in scipy (0 interpolates the markers; more trades
        fit for less noise).
    epsilon : float, optional
        Shape parameter (scipy's default 1 for the scale-free kernels).
    degree : int, optional
        Degree of the added polynomial (scipy's default for the kernel when None).
    """

    def __init__(self, neutral, layout: BundleLayout, *, kernel: str = "thin_plate_spline",
                 smoothing: float = 0.0, epsilon: float | None = None, degree: int | None = None) -> None:
        neutral = np.asarray(neutral)
        if neutral.ndim != 2 or neutral.shape[1] != 3:
            raise ValueError(f"neutral must be a (V, 3) array, got shape {neutral.shape}")
        if layout.triangles.max() >= neutral.shape[0]:
            raise ValueError("the bundle layout refers to vertices beyond the neutral mesh")
        if not smoothing >= 0:
            raise ValueError(f"smoothing must be non-negative, got {smoothing}")
        self.neutral = neutral
        self.layout = layout
        self.kernel = kernel
        self.smoothing = float(smoothing)
        self.epsilon = epsilon
        self.degree = degree
        self.dtype = np.result_type(neutral.dtype, np.float32)
        self._centres = layout.positions(neutral)  # (J, 3) float64
        self._points = neutral.astype(np.float64)
        self._fast = None
        if kernel in _KERNELS:
            function = _KERNELS[kernel]
            deg = _DEFAULT_DEGREE.get(kernel, 0) if degree is None else int(degree)
            if deg <= 1 and not (epsilon is None and kernel in ("multiquadric", "inverse_multiquadric", "gaussian")):
                eps = 1.0 if epsilon is None else float(epsilon)
                # The polynomial on shifted and scaled coordinates (as scipy does, for conditioning;
                # the interpolant does not depend on it).
                shift = self._centres.mean(axis=0)
                scale = max(float(np.ptp(self._centres, axis=0).max()) / 2.0, 1e-30)

                def poly(x):
                    cols = [np.ones((x.shape[0], 1))] if deg >= 0 else []
                    if deg >= 1:
                        cols.append((x - shift) / scale)
                    return np.concatenate(cols, axis=1) if cols else np.zeros((x.shape[0], 0))

                def kmat(x, y):
                    return function(eps * np.sqrt(((x[:, None, :] - y[None, :, :]) ** 2).sum(-1)))

                kvc = np.concatenate([kmat(self._points[s:s + 2048], self._centres)
                                      for s in range(0, self._points.shape[0], 2048)])
                self._fast = (kvc, kmat(self._centres, self._centres), poly(self._points), poly(self._centres))

    def _coefficients(self, present: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Kernel and polynomial coefficients for data ``values`` (J', n) at the present markers."""
        kvc, kcc, pv, pc = self._fast
        p = np.flatnonzero(present)
        m = pc.shape[1]
        system = np.zeros((p.size + m, p.size + m))
        system[:p.size, :p.size] = kcc[np.ix_(p, p)]
        system[np.arange(p.size), np.arange(p.size)] += self.smoothing
        system[:p.size, p.size:] = pc[p]
        system[p.size:, :p.size] = pc[p].T
        rhs = np.zeros((p.size + m, values.shape[1]))
        rhs[:p.size] = values
        try:
            sol = np.linalg.solve(system, rhs)
        except np.linalg.LinAlgError:
            raise ValueError(f"the RBF system of {p.size} present markers is singular (too few markers "
                             "for the polynomial, or markers on one plane)") from None
        return sol[:p.size], sol[p.size:]

    def evaluation_matrix(self, present: np.ndarray) -> np.ndarray:
        """(V, J') float64: vertex displacement per unit displacement of each present marker."""
        present = np.asarray(present, dtype=bool)
        if self._fast is not None:
            alpha, beta = self._coefficients(present, np.eye(int(present.sum())))
            return self._fast[0][:, present] @ alpha + self._fast[2] @ beta
        kwargs = {"kernel": self.kernel, "smoothing": self.smoothing}
        if self.epsilon is not None:
            kwargs["epsilon"] = self.epsilon
        if self.degree is not None:
            kwargs["degree"] = self.degree
        centres = self._centres[present]
        # Interpolating the identity gives the cardinal functions of the present markers.
        return RBFInterpolator(centres, np.eye(centres.shape[0]), **kwargs)(self._points)

    def solve(self, markers) -> np.ndarray:
        """Reconstruct meshes from markers.

        Parameters
        ----------
        markers : (F, J, 3) float array, NaN where missing

        Returns
        -------
        (F, V, 3) array in the neutral's float dtype (at least float32). A frame with no marker
        present is the neutral.
        """
        markers = _check_markers(markers, self.layout.n_bundles)
        present = ~np.any(np.isnan(markers), axis=2)
        n_vertices = self.neutral.shape[0]
        out = np.empty((markers.shape[0], n_vertices, 3), dtype=self.dtype)
        out[:] = self.neutral
        displacement = markers - self._centres
        for frames, mask in _present_groups(present):
            if not mask.any():
                continue
            d = displacement[frames][:, mask]  # (n, J', 3)
            n_present = d.shape[1]
            # Apply the interpolant to the data directly while that is cheaper than forming the
            # (V, J') evaluation matrix, which pays off only for many frames with one marker set.
            if self._fast is not None and 3 * frames.size < n_present:
                values = d.transpose(1, 0, 2).reshape(n_present, -1)  # (J', n * 3)
                alpha, beta = self._coefficients(mask, values)
                field = self._fast[0][:, mask] @ alpha + self._fast[2] @ beta  # (V, n * 3)
                out[frames] += field.reshape(n_vertices, frames.size, 3).transpose(1, 0, 2).astype(self.dtype)
            else:
                E = self.evaluation_matrix(mask)
                out[frames] += np.einsum("vj,fjd->fvd", E, d).astype(self.dtype)
        return out


def tune_parameter(factory: Callable[[float], object], markers, truth, grid: Iterable[float], *,
                   region: int | None = None, units_per_mm: float = 0.1, score: str = "mean",
                   return_scores: bool = False):
    """Pick the value in ``grid`` whose reconstruction of a tuning take has the least error.

    Parameters
    ----------
    factory : callable
        ``factory(value)`` returns an object with ``.solve(markers) -> (F, V, 3)``.
    markers : (F, J, 3) float array
        Markers of the tuning take (NaN where missing), corrupted like the reported takes.
    truth : (F, V, 3) float array
        Its ground-truth meshes.
    grid : iterable of float
        Candidate values.
    region : int, optional
        Vertices ``[0, region)`` count (the narrow face area).
    units_per_mm : float
    score : {"mean", "p95", "max"}
        Which vertex error to minimise.
    return_scores : bool
        Also return ``{value: score}``.

    Returns
    -------
    best : float
    scores : dict, only when ``return_scores``
    """
    grid = [float(v) for v in grid]
    if not grid:
        raise ValueError("the tuning grid is empty")
    if score not in ("mean", "p95", "max"):
        raise ValueError(f"score must be 'mean', 'p95' or 'max', got {score!r}")
    scores = {}
    for value in grid:
        pred = factory(value).solve(markers)
        scores[value] = vertex_errors(pred, truth, region, units_per_mm=units_per_mm)[score]
    best = min(scores, key=scores.get)
    return (best, scores) if return_scores else best


def tune_ridge(fit_factory: Callable[[float], BlendshapeFit], markers, truth,
               grid: Sequence[float] = tuple(10.0 ** np.arange(-4.0, 2.5, 0.5)), *,
               region: int | None = None, units_per_mm: float = 0.1, score: str = "mean",
               return_scores: bool = False):
    """Pick a blendshape fit's ridge on a tuning take (see :func:`tune_parameter`).

    ``fit_factory(ridge)`` returns a :class:`BlendshapeFit`; the tuning take must not be the one
    reported. The default grid spans 1e-4 to 1e2 squared dataset units in half decades.
    """
    return tune_parameter(fit_factory, markers, truth, grid, region=region, units_per_mm=units_per_mm,
                          score=score, return_scores=return_scores)
