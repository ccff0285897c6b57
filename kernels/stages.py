"""The Warp backend: the solve stages of :mod:`lgi_gpu.fallback.solve`, NumPy in and NumPy out.

Every stage function has the oracle's signature (tolerances default to their float32 values) and
is upload -> kernels -> download; the kernels' launchers (``lgi_gpu.kernels.containment`` ...)
take and return device arrays, so a whole take can also stay on the device between stages.
The index is uploaded once per (index, device) and cached in ``index._derived``.

Precision: float32 positions in per-bundle local frames, int32 ids
(see :mod:`lgi_gpu.kernels.device_index`). Results come back as float64 / int64. Containment and
hull candidates get the oracle's float64 weights (and hull points), rounded to float32
(:func:`lgi_gpu.kernels.containment.containing_simplices`, ``exact``).
"""

from __future__ import annotations

import weakref

import numpy as np
import warp as wp
from tqdm.auto import tqdm

from lgi_gpu.fallback.solve import TIE_RELATIVE, TIE_TOLERANCE
from lgi_gpu.fallback.temporal import start_variance
from lgi_gpu.kernels import blend, choice, containment, local_fit, projection, temporal
from lgi_gpu.kernels.containment import CONTAINMENT_TOLERANCE_F32
from lgi_gpu.kernels.device_index import device_index
from lgi_gpu.kernels.projection import PROJECTION_TOLERANCE_F32

__all__ = ["WarpBackend", "make_backend", "quiet_warp"]

# Frames per blend launch are chosen so one launch's output stays below this many bytes.
_BLEND_BYTES_PER_LAUNCH = 1 << 30


def quiet_warp() -> None:
    """Keep Warp's init and module-load lines off stdout (log level in 1.19, ``quiet`` before)."""
    if hasattr(wp, "LOG_WARNING"):
        wp.config.log_level = wp.LOG_WARNING
    else:
        wp.config.quiet = True


def _i32(array) -> np.ndarray:
    return np.ascontiguousarray(array, dtype=np.int32)


def _f32(array) -> np.ndarray:
    return np.ascontiguousarray(array, dtype=np.float32)


def _ragged_pairs(offsets: np.ndarray) -> np.ndarray:
    """(C,) int64 pair of each row of a CSR with (N + 1,) ``offsets``."""
    offsets = np.asarray(offsets, dtype=np.int64)
    return np.repeat(np.arange(offsets.size - 1), np.diff(offsets))


class WarpBackend:
    """The stage functions on one Warp device ("cpu" or "cuda")."""

    def __init__(self, device: str) -> None:
        quiet_warp()
        wp.init()
        self.device = wp.get_device(device)
        self.name = "warp-cuda" if self.device.is_cuda else "warp-cpu"

    def __repr__(self) -> str:
        return f"WarpBackend({str(self.device)!r})"

    def _up(self, array, dtype) -> wp.array:
        return wp.array(array, dtype=dtype, device=self.device)

    def device_index(self, index):
        """The index's device arrays (uploaded on first use, then cached)."""
        return device_index(index, self.device)

    # Stage 1 ---------------------------------------------------------------------------------
    def project_to_span(self, markers, bundle, origin, projector) -> np.ndarray:
        """See :func:`lgi_gpu.fallback.solve.project_to_span`: ``x - N @ (x - origin)`` with N the
        complement's projector, from float32 offsets (exact for full-rank clouds, N = 0)."""
        markers = np.asarray(markers, dtype=np.float64)
        bundle = np.asarray(bundle, dtype=np.int64)
        origin = np.asarray(origin, dtype=np.float64)
        if markers.shape[0] == 0:
            return np.zeros((0, 3))
        normal = np.eye(3)[None] - np.asarray(projector, dtype=np.float64)
        offset = self._up(_f32(markers - origin[bundle]), wp.vec3f)
        zero = wp.zeros(origin.shape[0], dtype=wp.vec3f, device=self.device)
        removed = containment.span_correction(offset, self._up(_i32(bundle), wp.int32), zero,
                                              self._up(_f32(normal), wp.mat33f))
        return markers - removed.numpy().astype(np.float64)

    # Stage 2 ---------------------------------------------------------------------------------
    def containing_simplices(self, points, bundle, index, tolerance: float = CONTAINMENT_TOLERANCE_F32):
        """See :func:`lgi_gpu.fallback.solve.containing_simplices` (float32 tolerance by default)."""
        dindex = self.device_index(index)
        bundle = np.asarray(bundle, dtype=np.int64)
        if bundle.size == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 4))
        exact = (self._up(np.ascontiguousarray(points, dtype=np.float64), wp.vec3d),
                 *containment.exact_weights_arguments(index, self.device))
        offsets, simplex, weights = containment.containing_simplices(
            self._up(dindex.to_local(points, bundle), wp.vec3f), self._up(_i32(bundle), wp.int32), dindex,
            float(tolerance), exact=exact, exact_tolerance=float(tolerance) - CONTAINMENT_TOLERANCE_F32)
        return (_ragged_pairs(offsets.numpy()), simplex.numpy().astype(np.int64),
                weights.numpy().astype(np.float64))

    # Stage 3 ---------------------------------------------------------------------------------
    def project_outside(self, points, bundle, index, tolerance: float = PROJECTION_TOLERANCE_F32):
        """See :func:`lgi_gpu.fallback.solve.project_outside` (float32 tolerance by default)."""
        dindex = self.device_index(index)
        bundle = np.asarray(bundle, dtype=np.int64)
        if bundle.size == 0:
            return np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 4))
        exact = (self._up(np.ascontiguousarray(points, dtype=np.float64), wp.vec3d),
                 *projection.exact_projection_arguments(index, dindex))
        _, offsets, simplex, weights, closest = projection.project_outside(
            self._up(dindex.to_local(points, bundle), wp.vec3f), self._up(_i32(bundle), wp.int32), dindex,
            float(tolerance), exact=exact)
        return (closest.numpy().astype(np.float64), _ragged_pairs(offsets.numpy()),
                simplex.numpy().astype(np.int64), weights.numpy().astype(np.float64))

    # Stage 4 ---------------------------------------------------------------------------------
    def reproduced_points(self, simplex, weights, index, bundles) -> np.ndarray:
        """See :func:`lgi_gpu.fallback.solve.reproduced_points`."""
        dindex = self.device_index(index)
        bundles = np.asarray(bundles, dtype=np.int64)
        if bundles.size == 0:
            return np.zeros(bundles.shape + (3,))
        simplex_d = self._up(_i32(simplex), wp.int32)
        weights_d = self._up(_f32(weights), wp.vec4f)
        if bundles.ndim == 1:
            local = choice.reproduced_points(simplex_d, weights_d, self._up(_i32(bundles), wp.int32), dindex)
        else:
            local = choice.reproduced_points_at(simplex_d, weights_d, self._up(_i32(bundles), wp.int32), dindex)
        return dindex.to_global(local.numpy(), bundles)

    def neighbour_fit_costs(self, pair, simplex, weights, pair_frame, pair_bundle, markers, present,
                            index) -> np.ndarray:
        """See :func:`lgi_gpu.fallback.solve.neighbour_fit_costs`."""
        dindex = self.device_index(index)
        if np.asarray(pair).size == 0:
            return np.zeros(0)
        markers = np.asarray(markers, dtype=np.float64)
        local = _f32(markers - dindex.anchor[None])  # missing markers stay NaN and are never read
        costs = choice.neighbour_fit_costs(
            self._up(_i32(pair), wp.int32), self._up(_i32(simplex), wp.int32), self._up(_f32(weights), wp.vec4f),
            self._up(_i32(pair_frame), wp.int32), self._up(_i32(pair_bundle), wp.int32),
            self._up(local, wp.vec3f), self._up(_i32(present), wp.int32), dindex)
        return costs.numpy().astype(np.float64)

    # Stage 5 ---------------------------------------------------------------------------------
    def choose_over_time(self, pair, simplex, fit_cost, pair_frame, pair_bundle, n_frames: int, n_bundles: int,
                         index, temporal_weight: float, *, tie_tolerance: float = TIE_TOLERANCE,
                         tie_relative: float = TIE_RELATIVE) -> np.ndarray:
        """See :func:`lgi_gpu.fallback.solve.choose_over_time` (the same greedy rule, same tolerance)."""
        dindex = self.device_index(index)
        pair = np.asarray(pair, dtype=np.int64)
        n_pairs = np.asarray(pair_frame).shape[0]
        if n_pairs == 0:
            return np.zeros(0, np.int64)
        offsets = np.searchsorted(pair, np.arange(n_pairs + 1))
        pair_of = np.full((n_frames, n_bundles), -1, dtype=np.int32)
        pair_of[np.asarray(pair_frame), np.asarray(pair_bundle)] = np.arange(n_pairs)
        chosen = choice.choose_over_time(
            self._up(_i32(offsets), wp.int32), self._up(_i32(simplex), wp.int32), self._up(_f32(fit_cost), wp.float32),
            self._up(pair_of, wp.int32), dindex, float(temporal_weight), float(tie_tolerance), float(tie_relative))
        return chosen.numpy().astype(np.int64)

    # Stage 6 ---------------------------------------------------------------------------------
    def blend_vertices(self, index, shape_ids, weights, residual, stitch_offsets, stitch_bundles, stitch_weights,
                       progress: bool = False) -> np.ndarray:
        """See :func:`lgi_gpu.fallback.solve.blend_vertices`; launches of at most ~1 GiB of output."""
        dindex = self.device_index(index)
        neutral, shapes = dindex.mesh()
        n_frames = np.asarray(shape_ids).shape[0]
        out = np.empty((n_frames, index.n_vertices, 3))
        if n_frames == 0:
            return out
        csr = (self._up(_i32(stitch_offsets), wp.int32), self._up(_i32(stitch_bundles), wp.int32),
               self._up(_f32(stitch_weights), wp.float32))
        chunk = max(1, _BLEND_BYTES_PER_LAUNCH // (12 * index.n_vertices))
        for start in tqdm(range(0, n_frames, chunk), disable=not progress, leave=False, mininterval=0.5,
                          desc="blending", unit="chunk"):
            sl = slice(start, min(start + chunk, n_frames))
            dense = blend.blend_vertices(neutral, shapes, self._up(_i32(shape_ids[sl]), wp.vec4i),
                                         self._up(_f32(weights[sl]), wp.vec4f),
                                         self._up(_f32(residual[sl]), wp.vec3f), *csr)
            out[sl] = dense.numpy()
        return out

    # A whole take -------------------------------------------------------------------------
    def solve_take(self, index, markers, present, temporal_weight: float, *, tie_tolerance: float = TIE_TOLERANCE,
                   tie_relative: float = TIE_RELATIVE, weights_for_mask=None, vertices: bool = True) -> dict:
        """Every solve stage on the device, one upload and one download: see
        :func:`lgi_gpu.kernels.batch.solve_on_device` (same kernels as the stages above).

        Returns a dict of NumPy arrays: simplex, shape_ids, weights, residual, inside (F, J ...),
        vertices (F, V, 3) float32, unblended_frames (frames with missing markers, when
        ``weights_for_mask`` is None), n_outside, n_candidates.
        """
        from lgi_gpu.kernels.batch import solve_on_device

        return solve_on_device(index, self.device_index(index), markers, present, temporal_weight=temporal_weight,
                               tie_tolerance=tie_tolerance, tie_relative=tie_relative,
                               weights_for_mask=weights_for_mask, vertices=vertices)


    # The neighbourhood fit ----------------------------------------------------------------------
    def _fit_arrays(self, model):
        """The fit model's device arrays (uploaded on first use, then cached with the model)."""
        key = (id(model), str(self.device))
        cached = _FIT_ARRAYS.get(key)
        if cached is None:
            n_vertices = model.cross.shape[0]
            cross = np.ascontiguousarray(np.transpose(model.cross, (2, 0, 1)))  # (3J, V, 3)
            cached = ({
                "gram": wp.array(model.gram, dtype=wp.float64, device=self.device),
                "cross": wp.array(cross.reshape(-1, n_vertices, 3), dtype=wp.vec3d, device=self.device),
                "rows": self._up(_i32(model.rows), wp.int32),
            },)
            _FIT_ARRAYS[key] = cached
            weakref.finalize(model, _FIT_ARRAYS.pop, key, None)  # the device copy dies with its model
        return cached[0]

    def global_coefficients(self, global_inverse, operator, displacement) -> np.ndarray:
        """See :func:`lgi_gpu.fallback.local_fit.global_coefficients`."""
        displacement = np.ascontiguousarray(displacement, dtype=np.float64)
        if displacement.shape[0] == 0:
            return np.zeros(displacement.shape)
        beta = local_fit.global_coefficients(self._up(np.ascontiguousarray(global_inverse, dtype=np.float64), wp.float64),
                                             self._up(_i32(operator), wp.int32), self._up(displacement, wp.float64))
        return beta.numpy()

    def local_coefficients(self, model, local_blocks, block_of, operator, displacement, beta,
                           global_prior: float) -> np.ndarray:
        """See :func:`lgi_gpu.fallback.local_fit.local_coefficients`."""
        arrays = self._fit_arrays(model)
        displacement = np.ascontiguousarray(displacement, dtype=np.float64)
        if displacement.shape[0] == 0:
            return np.zeros((0,) + model.rows.shape)
        alpha = local_fit.local_coefficients(
            arrays["gram"], self._up(np.ascontiguousarray(local_blocks, dtype=np.float64), wp.float64),
            self._up(_i32(block_of), wp.int32), self._up(_i32(operator), wp.int32), arrays["rows"],
            self._up(displacement, wp.float64), self._up(np.ascontiguousarray(beta, dtype=np.float64), wp.float64),
            float(global_prior))
        return alpha.numpy()

    def blend_fit(self, model, beta, alpha, global_prior: float, local_prior: float, neutral, stitch_offsets,
                  stitch_bundles, stitch_weights) -> np.ndarray:
        """See :func:`lgi_gpu.fallback.local_fit.blend_fit`."""
        arrays = self._fit_arrays(model)
        beta = np.ascontiguousarray(beta, dtype=np.float64)
        if beta.shape[0] == 0:
            return np.zeros((0, model.cross.shape[0], 3))
        dense = local_fit.blend_fit(
            arrays["cross"], arrays["rows"], self._up(beta, wp.float64),
            self._up(np.ascontiguousarray(alpha, dtype=np.float64), wp.float64), float(global_prior),
            float(local_prior), self._up(np.ascontiguousarray(neutral, dtype=np.float64), wp.vec3d),
            self._up(_i32(stitch_offsets), wp.int32), self._up(_i32(stitch_bundles), wp.int32),
            self._up(np.ascontiguousarray(stitch_weights, dtype=np.float64), wp.float64))
        return dense.numpy()


    # The temporal filter ----------------------------------------------------------------------
    def _chains(self, z, variance, q):
        return (self._up(np.ascontiguousarray(z, dtype=np.float64), wp.float64),
                self._up(np.ascontiguousarray(variance, dtype=np.float64), wp.float64),
                self._up(np.ascontiguousarray(q, dtype=np.float64), wp.float64))

    def chain_log_likelihood(self, z, variance, q, dt: float) -> np.ndarray:
        """See :func:`lgi_gpu.fallback.temporal.chain_log_likelihood`."""
        if np.asarray(z).size == 0:
            return np.zeros(np.asarray(z).shape[1])
        return temporal.chain_log_likelihood(*self._chains(z, variance, q), float(dt), start_variance(variance)).numpy()

    def smooth_chains(self, z, variance, q, dt: float):
        """See :func:`lgi_gpu.fallback.temporal.smooth_chains`."""
        z = np.asarray(z, dtype=np.float64)
        if z.size == 0:
            return z.copy(), z.copy(), np.zeros(z.shape[1])
        smoothed, var, ll = temporal.smooth_chains(*self._chains(z, variance, q), float(dt), start_variance(variance))
        return smoothed.numpy(), var.numpy(), ll.numpy()


# Device copies of fit models, keyed by (id(model), device), each dropped when its model dies.
_FIT_ARRAYS: dict = {}


def make_backend(device: str) -> WarpBackend:
    """The Warp backend on ``device`` ("cpu" or "cuda"): the only place a device is chosen."""
    if device not in ("cpu", "cuda"):
        raise ValueError(f"device must be 'cpu' or 'cuda', got {device!r}")
    return WarpBackend(device)
