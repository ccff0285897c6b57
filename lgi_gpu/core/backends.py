"""Backends: the solve stages of :class:`lgi_gpu.core.stages.SolveStages`, computed by the NumPy oracle or by Warp.

:class:`NumpyStages` wraps the float64 oracle (:mod:`lgi_gpu.fallback`); the Warp one is
:class:`lgi_gpu.kernels.stages.WarpStages`. :func:`lgi_gpu.core.pipeline.solve` calls either in the same order.
"""

from __future__ import annotations

import functools

import numpy as np

from lgi_gpu.core.stages import (
    Candidates,
    Costs,
    HullCandidates,
    LocalGeometry,
    PaperChoice,
    SolveStages,
    Spanned,
    TakePairs,
    frame_run,
)
from lgi_gpu.fallback import local_fit, temporal
from lgi_gpu.fallback import solve as oracle

__all__ = ["BACKENDS", "NumpyStages", "as_stages", "get_backend", "warp_available"]

BACKENDS = ("numpy", "warp-cpu", "warp-cuda", "auto")
BLEND_CHUNK_FRAMES = 64  # frames per NumPy blend call: bounds memory, paces the progress bar


@functools.cache
def warp_available(device: str) -> bool:
    """Whether Warp imports and has ``device`` ("cpu" or "cuda"); asked once per process and device
    (every solve asks for its backend, and Warp's answer cost a solve ~25 ms on a GPU host)."""
    try:
        import warp as wp  # heavy, imported on use: loads Warp
    except ImportError:
        return False
    from lgi_gpu.kernels.stages import init_warp  # heavy, imported on use: loads Warp

    init_warp()
    if device == "cuda":
        return wp.is_cuda_available()
    return wp.is_cpu_available()


class NumpyStages:
    """The solve stages in NumPy float64 (:mod:`lgi_gpu.fallback`): every native array is a NumPy array."""

    name = "numpy"
    vertex_dtype = np.float64

    def __repr__(self) -> str:
        return "NumpyStages()"

    # Transfers: nothing to move --------------------------------------------------------------------
    def upload_take(self, markers: np.ndarray, present: np.ndarray) -> TakePairs:
        pair_frame, pair_bundle = np.nonzero(present)  # pairs ordered by frame, then bundle
        return TakePairs(n_frames=int(present.shape[0]), n_bundles=int(present.shape[1]), n_pairs=int(pair_frame.size),
                         markers=markers, present=present, pair_frame=pair_frame, pair_bundle=pair_bundle,
                         pair_markers=markers[pair_frame, pair_bundle])

    def upload_pairs(self, pair_markers: np.ndarray, pair_bundle: np.ndarray) -> TakePairs:
        pair_bundle = np.asarray(pair_bundle, dtype=np.int64)
        return TakePairs(n_frames=0, n_bundles=0, n_pairs=int(pair_bundle.size), markers=None, present=None,
                         pair_frame=None, pair_bundle=pair_bundle, pair_markers=np.asarray(pair_markers, np.float64))

    def upload_geometry(self, shape_ids, weights, residual) -> LocalGeometry:
        return LocalGeometry(shape_ids=shape_ids, weights=weights, residual=residual, n_frames=int(shape_ids.shape[0]))

    def to_host(self, array, out=None) -> np.ndarray:
        if out is None:
            return array
        out[...] = array
        return out

    def start_to_host(self, array, out):
        self.to_host(array, out=out)
        return lambda: out

    # The paper's solve -------------------------------------------------------------------------
    def project_to_span(self, take: TakePairs, index) -> Spanned:
        return Spanned(oracle.project_to_span(take.pair_markers, take.pair_bundle, index.span_origin,
                                              index.span_projector))

    def containing_simplices(self, spanned: Spanned, take: TakePairs, index) -> Candidates:
        pair, simplex, weights = oracle.containing_simplices(spanned.points, take.pair_bundle, index)
        return Candidates(simplex=simplex, weights=weights, pair=pair)

    def project_outside(self, spanned: Spanned, inside: Candidates, take: TakePairs, index) -> HullCandidates:
        outside = np.setdiff1d(np.arange(take.n_pairs), inside.pair)
        if not outside.size:
            return HullCandidates(n_outside=0, outside=outside, candidates=None)
        closest, o_pair, o_simplex, o_weights = oracle.project_outside(spanned.points[outside],
                                                                       take.pair_bundle[outside], index)
        return HullCandidates(n_outside=int(outside.size), outside=outside,
                              candidates=Candidates(simplex=o_simplex, weights=o_weights, pair=outside[o_pair]),
                              closest=closest)

    def merge_candidates(self, inside: Candidates, hull: HullCandidates, take: TakePairs) -> Candidates:
        if hull.candidates is None:
            return inside
        pair = np.concatenate([inside.pair, hull.candidates.pair])
        simplex = np.concatenate([inside.simplex, hull.candidates.simplex])
        weights = np.concatenate([inside.weights, hull.candidates.weights])
        order = np.lexsort((simplex, pair))
        return Candidates(simplex=simplex[order], weights=weights[order], pair=pair[order])

    def costs(self, candidates: Candidates, take: TakePairs, index) -> Costs:
        pair, simplex, weights = candidates.pair, candidates.simplex, candidates.weights
        reproduced = oracle.reproduced_points(simplex, weights, index, take.pair_bundle[pair])
        own = np.linalg.norm(take.pair_markers[pair] - reproduced, axis=1)
        fit = oracle.neighbour_fit_costs(pair, simplex, weights, take.pair_frame, take.pair_bundle, take.markers,
                                         take.present, index)
        return Costs(total=fit + own, reproduced=reproduced)

    def choose_over_time(self, candidates: Candidates, costs: Costs, take: TakePairs, index,
                         temporal_weight: float) -> np.ndarray:
        return oracle.choose_over_time(candidates.pair, candidates.simplex, costs.total, take.pair_frame,
                                       take.pair_bundle, take.n_frames, take.n_bundles, index, temporal_weight)

    def gather(self, take: TakePairs, index, candidates, hull, costs, chosen) -> PaperChoice:
        n_frames, n_bundles = take.n_frames, take.n_bundles
        simplex = np.full((n_frames, n_bundles), -1, dtype=np.int64)
        shape_ids = np.zeros((n_frames, n_bundles, 4), dtype=np.int64)
        weights = np.zeros((n_frames, n_bundles, 4))
        weights[..., 0] = 1.0  # missing bundles: the neutral, never blended (weight 0)
        residual = np.zeros((n_frames, n_bundles, 3))
        inside = np.zeros((n_frames, n_bundles), dtype=bool)
        if take.n_pairs:
            frame, bundle = take.pair_frame, take.pair_bundle
            inside_pair = np.ones(take.n_pairs, dtype=bool)
            inside_pair[hull.outside] = False
            simplex[frame, bundle] = candidates.simplex[chosen]
            shape_ids[frame, bundle] = index.simplex_shapes[candidates.simplex[chosen]]
            weights[frame, bundle] = candidates.weights[chosen]
            residual[frame, bundle] = take.pair_markers - costs.reproduced[chosen]
            inside[frame, bundle] = inside_pair
        return PaperChoice(simplex=simplex, inside=inside, residual=residual,
                           geometry=LocalGeometry(shape_ids, weights, residual, n_frames))

    # The blend ---------------------------------------------------------------------------------
    def blend_chunk_frames(self, n_vertices: int) -> int:
        return BLEND_CHUNK_FRAMES

    def blend_vertices(self, mesh, geometry: LocalGeometry, frames: np.ndarray, stitching: tuple) -> np.ndarray:
        n_pairs = geometry.shape_ids.shape[2]
        # The gather holds frames x entries x K shapes: fewer frames at once for longer rows.
        return oracle.blend_vertices(mesh, geometry.shape_ids[frames], geometry.weights[frames],
                                     geometry.residual[frames], *stitching,
                                     frames_per_chunk=max(1, 32 // max(4, n_pairs)))

    # The neighbourhood fit and the temporal filter ----------------------------------------------------
    def fit_operators(self, model, variance, global_prior, local_prior, covariance=None):
        return local_fit.fit_operators(model, np.ones(model.n_bundles, dtype=bool), variance, global_prior,
                                       local_prior, covariance)

    def upload_fit_rows(self, displacement):
        return displacement

    def global_coefficients(self, full_global, corrections, operator, displacement):
        return local_fit.global_coefficients(full_global, corrections, operator, displacement)

    def local_coefficients(self, model, full_local, corrections, operator, displacement, beta, global_prior):
        return local_fit.local_coefficients(model, full_local, corrections, operator, displacement, beta, global_prior)

    def blend_fit(self, model, beta, alpha, frames, global_prior, local_prior, neutral, stitch_offsets,
                  stitch_bundles, stitch_weights):
        rows = frame_run(frames)   # a run of frames reads alpha (f, J, M) as a view, not a copy
        return local_fit.blend_fit(model, beta[rows], alpha[rows], global_prior, local_prior, neutral,
                                   stitch_offsets, stitch_bundles, stitch_weights)

    def bundle_residual(self, meshes, triangles, barycentric, markers):
        return local_fit.bundle_residual(meshes, triangles, barycentric, markers)

    def filter_markers(self, markers, noise_variance, fps, motion_scale=1.0, modes=None, mode_weight=1.0):
        return temporal.filter_markers(markers, noise_variance, fps, motion_scale=motion_scale, modes=modes,
                                       mode_weight=mode_weight)

    def chain_log_likelihood(self, z, variance, q, dt):
        return temporal.chain_log_likelihood(z, variance, q, dt)

    def smooth_chains(self, z, variance, q, dt):
        return temporal.smooth_chains(z, variance, q, dt)


def get_backend(name: str) -> SolveStages:
    """The solve stages of backend ``name``.

    "auto" picks warp-cuda when a CUDA device is present, else the NumPy oracle (faster than
    Warp's single-threaded CPU backend).
    """
    if name not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {name!r}")
    if name == "auto":
        name = "warp-cuda" if warp_available("cuda") else "numpy"
    if name == "numpy":
        return NumpyStages()
    device = name.split("-", 1)[1]
    if not warp_available(device):
        raise ValueError(f"backend {name!r} is not available here: Warp found no {device} device")
    from lgi_gpu.kernels.stages import WarpStages  # heavy, imported on use: loads Warp

    return WarpStages(device)


def as_stages(backend) -> SolveStages:
    """``backend`` as stages: a backend name (:data:`BACKENDS`) or stages already made."""
    return get_backend(backend) if isinstance(backend, str) else backend

