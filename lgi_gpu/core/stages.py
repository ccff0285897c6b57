"""The solve stages every backend implements, and the arrays they pass between them.

:func:`lgi_gpu.core.pipeline.solve` is the one place the stages are called in order; a backend only says
how each stage is computed. Two backends implement :class:`SolveStages`:
:class:`lgi_gpu.core.backends.NumpyStages` (the float64 oracle, :mod:`lgi_gpu.fallback`) and
:class:`lgi_gpu.kernels.stages.WarpStages` (Warp kernels on "cpu" or "cuda").

The paper's stages take and return *backend-native* arrays (NumPy arrays for the oracle, device
``warp.array`` for Warp), held in the small containers below, so a whole take on a GPU costs one
upload (:meth:`SolveStages.upload_take`) and one download (:meth:`SolveStages.to_host` of the
results and of each blended chunk). Which backend-native form a container field has is the
backend's business; the driver only hands the containers from one stage to the next.

The neighbourhood fit's coefficients stay native from stage to stage; its all-present local and
global inverses are native too (the bookkeeping of each set's corrections is host float64; their
small inverses are computed where the all-present ones are), and the noise estimate's motion search
(:mod:`lgi_gpu.fallback.temporal`) calls its chains stage from the host.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["Native", "TakePairs", "Spanned", "Candidates", "HullCandidates", "Costs", "LocalGeometry",
           "PaperChoice", "BlendMesh", "SolveStages", "frame_run"]

Native = Any  # a backend's array: numpy.ndarray (NumpyStages) or warp.array (WarpStages)


@dataclass(eq=False)
class TakePairs:
    """A take's present (frame, bundle) pairs, ordered by frame then bundle (``np.nonzero``'s order).

    Attributes
    ----------
    n_frames, n_bundles, n_pairs : int
    markers : (F, J, 3) float64, native, or None
        The take (NaN where missing); None for pairs given without their take (only the candidate
        stages may then run).
    present : (F, J) native or None
    pair_frame, pair_bundle : (N,) native
    pair_markers : (N, 3) float64 native
    pair_of : (F, J) native or None
        Each (frame, bundle)'s pair id, -1 where missing (the Warp stages' lookup).
    """

    n_frames: int
    n_bundles: int
    n_pairs: int
    markers: Native | None
    present: Native | None
    pair_frame: Native | None
    pair_bundle: Native
    pair_markers: Native
    pair_of: Native | None = None


@dataclass(eq=False)
class Spanned:
    """Each pair's marker projected onto its cloud's affine span.

    Attributes
    ----------
    points : (N, 3) float64 native
    local : native or None
        The same points in the bundles' float32 local frames (Warp), else None.
    """

    points: Native
    local: Native | None = None


@dataclass(eq=False)
class Candidates:
    """Candidate simplices of the pairs, sorted by (pair, simplex id).

    Attributes
    ----------
    simplex : (C,) native ; weights : (C, 4) native
    pair : (C,) native or None
        The pair of each candidate (NumPy; Warp sets it after the merge).
    offsets : (N + 1,) native or None
        The same lists as CSR rows per pair (Warp).
    bundle : (C,) native or None
        The bundle of each candidate (Warp, after the merge).
    """

    simplex: Native
    weights: Native
    pair: Native | None = None
    offsets: Native | None = None
    bundle: Native | None = None


@dataclass(eq=False)
class HullCandidates:
    """The pairs no simplex contains and their candidates on the hull.

    Attributes
    ----------
    n_outside : int
    outside : (K,) native
        The outside pairs' ids, ascending.
    candidates : Candidates or None
        Their candidates (None when no pair is outside). NumPy: ``pair`` holds take pair ids;
        Warp: CSR rows per outside pair, in pair order.
    closest : (K, 3) float64 native or None
        The closest hull point of each outside pair (None when no pair is outside).
    flags, slot : (N + 1,) native or None
        Warp: 1 for an outside pair (0 inside; one trailing 0), and each pair's row among the
        outside pairs (an exclusive scan of the flags).
    """

    n_outside: int
    outside: Native
    candidates: Candidates | None
    closest: Native | None = None
    flags: Native | None = None
    slot: Native | None = None


@dataclass(eq=False)
class Costs:
    """What each candidate costs.

    Attributes
    ----------
    total : (C,) native
        Neighbour-fit RMS plus the candidate's own distance to its marker (dataset units).
    reproduced : (C, 3) native
        The candidate's local geometry at its own bundle (the residual's reference).
    """

    total: Native
    reproduced: Native


@dataclass(eq=False)
class LocalGeometry:
    """Every bundle's local geometry in every frame, as the blend reads it.

    ``d[f, b](v) = sum_k weights[f, b, k] * shapes[shape_ids[f, b, k], v] + residual[f, b]``.

    Attributes
    ----------
    shape_ids : (F, J, K) native ; weights : (F, J, K) native ; residual : (F, J, 3) native
    n_frames : int
    """

    shape_ids: Native
    weights: Native
    residual: Native
    n_frames: int


@dataclass(eq=False)
class PaperChoice:
    """The paper's solve per (frame, bundle): the chosen simplex and its local geometry.

    Attributes
    ----------
    simplex : (F, J) native, -1 where missing
    inside : (F, J) native
    residual : (F, J, 3) float64 native
        Marker minus the chosen local geometry's bundle point (0 where missing).
    geometry : LocalGeometry
        Shape ids and weights of the chosen simplex (K = 4), the residual in the blend's precision.
    """

    simplex: Native
    inside: Native
    residual: Native
    geometry: LocalGeometry


@dataclass(eq=False)
class BlendMesh:
    """The mesh a blend adds local geometry to: a neutral and the shapes that shape ids index.

    Attributes
    ----------
    neutral : (V, 3) array
    shapes : (S + 1, V, 3) array, row 0 zero
    """

    neutral: np.ndarray
    shapes: np.ndarray

    @property
    def n_vertices(self) -> int:
        return int(self.neutral.shape[0])


def frame_run(frames: np.ndarray):
    """Sorted frame ids (f,) as a slice where they are a run (host arrays then index views, not
    copies), else as they are."""
    frames = np.asarray(frames)
    if frames.size and frames[-1] - frames[0] + 1 == frames.size:
        return slice(int(frames[0]), int(frames[-1]) + 1)
    return frames


@runtime_checkable
class SolveStages(Protocol):
    """The stages of the solves, one method each; :func:`lgi_gpu.core.pipeline.solve` calls them in order.

    Attributes
    ----------
    name : str
        "numpy", "warp-cpu" or "warp-cuda".
    vertex_dtype : numpy dtype
        The dtype blended vertices come back in (float64 NumPy, float32 Warp).
    """

    name: str
    vertex_dtype: type

    # Transfers ---------------------------------------------------------------------------------
    def upload_take(self, markers: np.ndarray, present: np.ndarray) -> TakePairs:
        """The take's markers (F, J, 3) float64 and mask (F, J) bool onto the backend, and its present
        pairs (frame-major)."""

    def upload_pairs(self, pair_markers: np.ndarray, pair_bundle: np.ndarray) -> TakePairs:
        """Pairs given directly, (N, 3) markers and (N,) bundles, without their take: enough for the
        candidate stages (span, containment, hull, merge)."""

    def upload_geometry(self, shape_ids: np.ndarray, weights: np.ndarray, residual: np.ndarray) -> LocalGeometry:
        """Host local geometry (F, J, K) ids and weights, (F, J, 3) residual, onto the backend."""

    def to_host(self, array: Native, out: np.ndarray | None = None) -> np.ndarray:
        """A backend array as a NumPy array (vector dtypes become a trailing axis); with ``out`` (a
        contiguous host array of that shape) copied into it and ``out`` returned, so a take's meshes
        come down straight into the result."""

    def start_to_host(self, array: Native, out: np.ndarray) -> Callable[[], np.ndarray]:
        """:meth:`to_host` into ``out``, begun: returns the function that waits for it and returns
        ``out``. The blend loop calls it after the next chunk's kernels are launched, so a GPU
        computes one chunk while the host receives the last. A backend may finish at once."""

    # The paper's solve -------------------------------------------------------------------------
    def project_to_span(self, take: TakePairs, index) -> Spanned:
        """Stage 1: every pair's marker onto its cloud's affine span, ``x - N (x - origin)`` with N the
        projector onto the span's complement (identity for full-rank clouds)."""

    def containing_simplices(self, spanned: Spanned, take: TakePairs, index) -> Candidates:
        """Stage 2: the simplices containing each spanned point (grid lookup, barycentric test with
        the oracle's tolerance), with their convex weights (Eq. 1)."""

    def project_outside(self, spanned: Spanned, inside: Candidates, take: TakePairs, index) -> HullCandidates:
        """Stage 3: the pairs with no containing simplex, projected onto the closest point of their
        cloud's hull; their candidates are the simplices containing that point (and the facet's owner)."""

    def merge_candidates(self, inside: Candidates, hull: HullCandidates, take: TakePairs) -> Candidates:
        """Stage 3 (end): one candidate list per pair, sorted by (pair, simplex id). A pair is inside
        or outside, never both, so its list is one of the two."""

    def costs(self, candidates: Candidates, take: TakePairs, index) -> Costs:
        """Stage 4: each candidate's neighbour fit (the RMS distance from the present neighbouring
        markers to its local geometry, the paper's 5.1) plus its own distance to its marker."""

    def choose_over_time(self, candidates: Candidates, costs: Costs, take: TakePairs, index,
                         temporal_weight: float) -> Native:
        """Stage 5: one candidate per pair, frame after frame, with the previous frame's bias
        (:func:`lgi_gpu.fallback.solve.choose_over_time`: the rule, its tie band). Returns (N,) rows."""

    def gather(self, take: TakePairs, index, candidates: Candidates | None, hull: HullCandidates | None,
               costs: Costs | None, chosen: Native | None) -> PaperChoice:
        """Stage 5 (end): the chosen candidates as (F, J) arrays; missing bundles get simplex -1, the
        neutral with weight 1 and a zero residual. With no pair at all the other arguments are None."""

    # The blend ---------------------------------------------------------------------------------
    def blend_chunk_frames(self, n_vertices: int) -> int:
        """How many frames one :meth:`blend_vertices` call should take (memory, progress)."""

    def blend_vertices(self, mesh, geometry: LocalGeometry, frames: np.ndarray, stitching: tuple) -> Native:
        """Stage 6: ``x[f, v] = x0[v] + sum_b W[v, b] d[f, b](v)`` for the listed ``frames`` (host ints)
        of ``geometry``, with one CSR ``stitching`` (offsets (V + 1,), bundles (W,), weights (W,), host)
        for all of them. ``mesh`` has ``neutral``, ``shapes``, ``n_vertices`` (an LgiIndex or a
        :class:`BlendMesh`). Returns (len(frames), V, 3) in :attr:`vertex_dtype`."""

    # The neighbourhood fit: the displacements up once, the coefficients stay, the meshes come down ---
    # (each set's corrections are host arrays, uploaded once and kept while they live)
    def fit_operators(self, model, variance: np.ndarray, global_prior: float, local_prior: float,
                      covariance: np.ndarray | None = None) -> tuple:
        """The all-present global and local inverses (:func:`lgi_gpu.fallback.local_fit.fit_operators`
        with every marker present). Returns (global (3J, 3J), local (J, M, M)) float64, both native
        (``np.asarray`` brings them to the host), as the coefficient stages and the corrections
        (:func:`lgi_gpu.fallback.local_fit.downdates`) read them."""

    def upload_fit_rows(self, displacement: np.ndarray) -> Native:
        """The frames' marker displacements from the fit's rest (f, 3J) float64 onto the backend."""

    def global_coefficients(self, full_global, corrections, operator: np.ndarray,
                            displacement: Native) -> Native:
        """The ridge fit of every shape to every present marker, per frame: the all-present inverse
        corrected for each frame's missing markers (:func:`lgi_gpu.fallback.local_fit.global_coefficients`).
        Returns beta (f, 3J)."""

    def local_coefficients(self, model, full_local: np.ndarray, corrections, operator: np.ndarray,
                           displacement: Native, beta: Native, global_prior: float) -> Native:
        """Per bundle, every shape fitted to its neighbourhood's markers, pulled toward the global fit
        (:func:`lgi_gpu.fallback.local_fit.local_coefficients`). Returns alpha (f, J, M)."""

    def blend_fit(self, model, beta: Native, alpha: Native, frames: np.ndarray, global_prior: float,
                  local_prior: float, neutral: np.ndarray, stitch_offsets: np.ndarray, stitch_bundles: np.ndarray,
                  stitch_weights: np.ndarray) -> Native:
        """The natural-neighbour blend of the local fits of the listed ``frames`` (host ints, rows of
        beta and alpha) with one stitching (host CSR) (:func:`lgi_gpu.fallback.local_fit.blend_fit`).
        Returns (len(frames), V, 3) float64."""

    def bundle_residual(self, meshes: Native, triangles: np.ndarray, barycentric: np.ndarray,
                        markers: np.ndarray) -> Native:
        """Each present marker minus its bundle's point on ``meshes`` (n, V, 3) as :meth:`blend_fit`
        made them, measured in the vertex dtype they come down in
        (:func:`lgi_gpu.fallback.local_fit.bundle_residual`): ``triangles`` (J, 3), ``barycentric``
        (J, 3) and ``markers`` (n, J, 3) host arrays, NaN missing. Returns (n, J, 3) float64, zero
        where missing, for :meth:`start_to_host`."""

    # The temporal filter (host arrays) ----------------------------------------------------------
    def filter_markers(self, markers: np.ndarray, noise_variance: np.ndarray, fps: float, motion_scale: float = 1.0,
                       modes: np.ndarray | None = None, mode_weight: float = 1.0):
        """The temporal filter of a take (:func:`lgi_gpu.fallback.temporal.filter_markers`, its default
        motion grid): markers (F, J, 3), NaN missing; returns its ``FilteredMarkers`` (host arrays)."""

    def chain_log_likelihood(self, z: np.ndarray, variance: np.ndarray, q: np.ndarray, dt: float) -> np.ndarray:
        """Each chain's Kalman log-likelihood (:func:`lgi_gpu.fallback.temporal.chain_log_likelihood`):
        z (F, C), variance (C,) or one per chain (G C,), q (G C,), G candidate densities of every column;
        returns (G C,)."""

    def smooth_chains(self, z: np.ndarray, variance: np.ndarray, q: np.ndarray, dt: float):
        """Kalman filter and RTS smoother per chain (:func:`lgi_gpu.fallback.temporal.smooth_chains`)."""
