"""The whole data flow: build stages, then solve stages, in order.

Build (once per dataset and marker layout)::

    dataset, layout
      -> stitching: geodesic distances, Voronoi neighbours, natural-neighbour weights in UV
      -> point clouds: every bundle on every shape
      -> pruning, simplices (overlapping tetrahedra), hull facets, per bundle
      -> uniform grid over each bundle's simplices
      -> LgiIndex (saved with lgi_gpu.core.index.save_index)

Solve (per take). Every stage is a method of a backend (:class:`lgi_gpu.core.stages.SolveStages`:
:class:`lgi_gpu.core.backends.NumpyStages` or :class:`lgi_gpu.kernels.stages.WarpStages`), and this module
is the only place their order is written: :func:`solve_fit` for the fit, :func:`paper_stages` for
the paper's stages 1-5, :func:`blend_take` for the blend of both (the jaw, tag and smoothing paths
blend through it too, :class:`lgi_gpu.variants.index_set.Blender`). The default, the neighbourhood
fit (``SolveParams.method = "fit"``, :mod:`lgi_gpu.fallback.local_fit`)::

    markers (F, J, 3), NaN = missing
      -> noise: given, or estimated from the take (Kalman likelihood)
      -> temporal filter (filter_markers): Kalman + RTS smoother per marker and per shape mode, its
         motion chosen by likelihood; occlusions filled with its estimate, weighted by its variance
      -> the all-present inverses (fit_operators: the local blocks and the global one, on the backend)
      -> per set of fitted markers: the corrections of the all-present inverses (host float64; their
         small inverses where the all-present ones are)
      -> global coefficients: a ridge fit of every shape to every marker
      -> local coefficients: per bundle, every shape fitted to its neighbourhood's markers
      -> natural-neighbour blend of the local fits into dense meshes (each chunk's download left
         pending while the next chunk's kernels run, start_to_host; its bundle residual as it lands)

The paper's solve (``method = "paper"``)::

    markers (F, J, 3), NaN = missing
      -> the present (frame, bundle) pairs (upload_take: on Warp the take goes up once)
      -> project onto each cloud's span (project_to_span)
      -> containing simplices (containing_simplices: grid lookup + barycentric weights)
      -> projection onto the hull for bundles outside every simplex (project_outside),
         one candidate list per pair (merge_candidates)
      -> neighbour-fit cost of every candidate (costs)
      -> choice along time per bundle, gathered into (F, J) arrays (choose_over_time, gather)
      -> natural-neighbour blend of the local geometry into dense meshes (blend_vertices per set of
         present markers; results and vertices come down once, to_host)
"""

from __future__ import annotations

import hashlib
import time
import weakref
from collections import OrderedDict
from dataclasses import asdict, dataclass

import numpy as np
import scipy.sparse as sp
from tqdm.auto import tqdm

from lgi_gpu.core import build_workers
from lgi_gpu.core.backends import as_stages, get_backend
from lgi_gpu.core.index import LgiIndex, mesh_stitching
from lgi_gpu.core.model import BundleLayout, Dataset, SolveResult, missing_markers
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
from lgi_gpu.fallback import index_build, local_fit, temporal
from lgi_gpu.fallback.index_build import TetParams
from lgi_gpu.fallback.stitching import StitchingData
from lgi_gpu.stitching.nn_weights import natural_neighbour_weights

__all__ = ["BuildParams", "SolveParams", "build_index", "solve", "solve_fit", "paper_stages", "blend_take",
           "candidate_simplices", "get_backend", "validate_markers"]


@dataclass(frozen=True)
class BuildParams:
    """Index build options.

    Attributes
    ----------
    tets : TetParams
        Pruning and tetrahedralisation (:class:`lgi_gpu.fallback.index_build.TetParams`).
    grid_target_per_cell : float
        Roughly how many simplices each grid cell lists.
    weight_method : {"exact", "moderngl", "opencl", "auto"}
        How natural-neighbour weights are computed, at build time and whenever markers drop out:
        exact Sibson coordinates (NumPy), or rasterised in UV by a GL or OpenCL device
        (:mod:`lgi_gpu.stitching.nn_weights`). "auto" uses a GPU rasteriser when one exists, else exact.
    weight_resolution : int
        Pixels per side of the rasterised UV chart.
    """

    tets: TetParams = TetParams()
    grid_target_per_cell: float = 4.0
    weight_method: str = "exact"
    weight_resolution: int = 1024


SOLVE_METHODS = ("fit", "paper")
SOLVE_FPS = 30.0  # a take's frame rate when none is given (the ARKit takes')


@dataclass(frozen=True)
class SolveParams:
    """Solve options.

    Attributes
    ----------
    method : {"fit", "paper"}
        "fit" (default): each bundle's local geometry is every dataset shape fitted to its own and
        its neighbours' markers, weighted by their noise, pulled toward a global fit
        (:mod:`lgi_gpu.fallback.local_fit`), on markers filtered over time. "paper": the paper's
        solve, four shapes of a tetrahedron through each marker, exact through every marker.
    noise_mm : (float, float) or None
        Marker noise standard deviation in mm, across and along the depth axis. None estimates
        it from the take (:func:`lgi_gpu.fallback.temporal.estimate_noise`). (0, 0) means exact
        markers: the fit then passes through every present marker. "fit" only.
    depth_axis : int
        The capture's depth axis (0, 1 or 2) in dataset coordinates. "fit" only.
    temporal_filter : bool
        Smooth the markers over time before the fit ("fit" only; needs the frame rate).
    gap_estimates : bool
        With the temporal filter: fit an occluded marker at the filter's estimate, weighted by that
        estimate's variance (growing into the gap), so a marker dropping out or coming back fades
        out and in instead of changing the surface at once. Off: missing markers are left out.
    motion_scale : float
        With the temporal filter: smooth each marker with this multiple of its most likely motion
        density (:func:`lgi_gpu.fallback.temporal.filter_markers`). Above 1 it smooths less than the
        markers alone ask (the fit denoises them again with its shape prior), so fast motion lags
        less. 1 by default: tuned with the priors on one held-out take, a larger scale did not carry
        over to the other (README, "Accuracy").
    mode_weight : float
        With the temporal filter: the filtered markers are this blend (0 to 1) of the markers smoothed
        together in the dataset's shape modes, each mode with its own motion density, and of each
        marker smoothed alone (:func:`lgi_gpu.fallback.temporal.filter_markers`). The modes follow
        fast expressions with less lag; each marker alone spreads what noise is left evenly over
        the markers, where the modes' is where the fit's response is largest. Chosen on the
        held-out take alex_rom_4 with the priors.
    global_prior, local_prior : float
        Prior standard deviation of a shape weight in the global fit, and of a bundle's deviation
        from it. Chosen on the held-out take alex_rom_4 (``perf/heldout_benchmark.py``).
    rings : int
        A bundle's neighbourhood: itself and its stitching neighbours out to this many rings.
    units_per_mm : float
        Dataset units per millimetre (0.1: the ICT face is in centimetres).
    temporal_weight : float
        "paper" only: cost (dataset units, like the neighbour fit RMS) of switching to a simplex
        sharing no shape with the previous frame's; 0 turns the temporal criterion off.
    """

    method: str = "fit"
    noise_mm: tuple | None = None
    depth_axis: int = 2
    temporal_filter: bool = True
    gap_estimates: bool = True
    motion_scale: float = 1.0
    mode_weight: float = 0.75
    global_prior: float = 0.03
    local_prior: float = 0.01
    rings: int = 2
    units_per_mm: float = 0.1
    temporal_weight: float = 0.01

    def __post_init__(self):
        if self.method not in SOLVE_METHODS:
            raise ValueError(f"method must be one of {SOLVE_METHODS}, got {self.method!r}")
        # A negative weight would reward switching shapes; NaN would make every choice compare false.
        if not (np.isfinite(self.temporal_weight) and self.temporal_weight >= 0):
            raise ValueError(f"temporal_weight must be a finite number >= 0, got {self.temporal_weight}")
        for name in ("global_prior", "local_prior", "units_per_mm", "motion_scale"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value}")
        if not (np.isfinite(self.mode_weight) and 0.0 <= self.mode_weight <= 1.0):
            raise ValueError(f"mode_weight must be a number from 0 to 1, got {self.mode_weight}")
        if self.noise_mm is not None:
            noise = np.asarray(self.noise_mm, dtype=np.float64)
            if noise.shape != (2,) or not np.all(np.isfinite(noise)) or np.any(noise < 0):
                raise ValueError(f"noise_mm must be two finite numbers >= 0 (across, along depth), got {self.noise_mm}")
        if self.depth_axis not in (0, 1, 2):
            raise ValueError(f"depth_axis must be 0, 1 or 2, got {self.depth_axis}")
        if int(self.rings) != self.rings or self.rings < 0:
            raise ValueError(f"rings must be an integer >= 0, got {self.rings}")


WEIGHTS_CACHE_SIZE = 64  # distinct sets of present markers kept per index (occlusions come in runs)


def clear_weight_cache(stitching: StitchingData | None = None, *, tables: bool = False) -> None:
    """Forget the cached re-weightings of ``stitching`` (default: of every stitching state), for a
    benchmark's fresh start; solves then re-weight anew. ``tables`` drops the locality tables of
    ``stitching`` too (each marker's removal, built once per state: the build-time part)."""
    caches = _WEIGHTS_CACHE.values() if stitching is None else [_WEIGHTS_CACHE.get(id(stitching), {})]
    for cache in caches:
        cache.clear()
    if tables and stitching is not None:
        stitching._cache.pop("removal_tables", None)


def stitching_weights(stitching: StitchingData, present: np.ndarray, method: str, resolution: int, *,
                      backend: str | None = None):
    """Natural-neighbour weights over the present bundles: CSR (offsets, bundle ids, weights).

    ``present`` (J,) gives one CSR. ``present`` (S, J) gives a list of S, re-weighting every set not
    cached in one batched pass (the exact method: :meth:`StitchingData.weights_many`, its area pass
    on ``backend``'s device for ``warp-cpu``/``warp-cuda``; a rasterised method: one set after
    another through its session), all kept in the cache, however many.

    The last WEIGHTS_CACHE_SIZE results (or the last batch, if larger) are kept per stitching state,
    so a preview session that solves frame after frame re-weights once per new set of missing
    markers, not once per frame.
    """

    if id(stitching) not in _WEIGHTS_CACHE:
        _WEIGHTS_CACHE[id(stitching)] = OrderedDict()
        weakref.finalize(stitching, _WEIGHTS_CACHE.pop, id(stitching), None)  # dies with its state
    cache = _WEIGHTS_CACHE[id(stitching)]
    masks = np.asarray(present, dtype=bool)
    batch = masks.ndim == 2
    masks = masks.reshape(-1, masks.shape[-1]) if masks.ndim else masks
    keys = [(m.tobytes(), method, int(resolution)) for m in masks]
    todo = [k for k, key in enumerate(keys) if key not in cache and key not in {keys[i] for i in range(k)}]
    if todo and method == "exact" and batch:
        areas = None  # the NumPy oracle's area pass
        if backend in ("warp-cpu", "warp-cuda"):
            from lgi_gpu.kernels.reweight import half_plane_areas  # Warp loads only for a Warp backend

            device = "cpu" if backend == "warp-cpu" else "cuda:0"
            areas = lambda *pairs: half_plane_areas(*pairs, device=device)  # noqa: E731
        computed = stitching.weights_many(masks[todo], areas=areas)
    else:
        computed = [tuple(natural_neighbour_weights(stitching, masks[k], method=method, resolution=resolution))
                    for k in todo]
    for k, csr in zip(todo, computed):
        cache[keys[k]] = tuple(csr)
    for key in keys:
        cache.move_to_end(key)
    # Only a call that added results evicts, and never its own: a prepared batch stays whole while
    # the frames look it up.
    while todo and len(cache) > max(WEIGHTS_CACHE_SIZE, len(keys)):
        cache.popitem(last=False)
    out = [cache[key] for key in keys]
    return out if batch else out[0]


_WEIGHTS_CACHE: dict[int, OrderedDict] = {}


def present_weights(index: LgiIndex, present: np.ndarray, *, backend: str | None = None):
    """The stitching CSR of one frame's present markers: the index's own when all are present,
    else re-weighted by the index's weight method (cached, :func:`stitching_weights`).

    ``present`` (S, J), say every distinct set of a take or chunk, gives a list of S CSRs from one
    batched re-weighting, and leaves them all in the cache: call it once before the solve's other
    stages and the per-frame calls that follow only look up.
    """
    masks = np.asarray(present, dtype=bool)
    method = index.params.get("weight_method", "exact")
    resolution = index.params.get("weight_resolution", 1024)
    own = (index.stitch_offsets, index.stitch_bundles, index.stitch_weights)
    if masks.ndim == 1:
        return own if masks.all() else stitching_weights(index.stitching(), masks, method, resolution)
    partial = np.flatnonzero(~masks.all(axis=1))
    out = [own] * len(masks)
    if partial.size:
        for k, csr in zip(partial, stitching_weights(index.stitching(), masks[partial], method, resolution,
                                                     backend=backend)):
            out[k] = csr
    return out


def distinct_rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(rows, axis=0, return_inverse=True)``, for a take's per-frame rows (F, K).

    The same sorted distinct rows and per-row index, but sorted over the runs of repeated rows only
    (a take keeps its set of present markers for many frames at once), not over every frame.

    Returns
    -------
    distinct : (S, K) ; inverse : (F,) int64
    """
    rows = np.asarray(rows)
    if rows.shape[0] == 0:
        return rows[:0], np.zeros(0, dtype=np.int64)
    starts = np.concatenate([[0], 1 + np.flatnonzero((rows[1:] != rows[:-1]).any(axis=1))])
    if starts.size == 1:   # one run (a one-frame solve, a take without gaps)
        return rows[:1].copy(), np.zeros(rows.shape[0], dtype=np.int64)
    # np.unique(axis=0)'s order (rows sorted lexicographically), by one lexsort of the runs' rows:
    # np.unique compares them as structured records, ~30x slower on a take's hundreds of sets.
    run_rows = rows[starts]
    # Columns equal in every run decide no comparison: sorting by the others gives the same order.
    varying = np.flatnonzero((run_rows != run_rows[:1]).any(axis=0))
    order = np.lexsort(run_rows[:, varying].T[::-1])
    ordered = run_rows[order]
    first = np.concatenate([[True], (ordered[1:] != ordered[:-1]).any(axis=1)])
    of_run = np.empty(starts.size, dtype=np.int64)
    of_run[order] = np.cumsum(first) - 1
    return ordered[first], np.repeat(of_run, np.diff(np.append(starts, rows.shape[0])))


def prepare_present_weights(index: LgiIndex, present: np.ndarray, stages: SolveStages) -> None:
    """Re-weight every distinct set of present markers of a take (F, J) in one batched pass, on the
    solve's backend, before the blend: its per-set calls of :func:`present_weights` then only look up."""
    partial = present[~present.all(axis=1) & present.any(axis=1)]
    if partial.size:
        present_weights(index, distinct_rows(partial)[0], backend=stages.name)


def _progress(iterable, enabled: bool, **kwargs):
    return tqdm(iterable, disable=not enabled, leave=False, mininterval=0.5, **kwargs)


def build_index(dataset: Dataset, layout: BundleLayout, *, params: BuildParams | None = None,
                progress: bool = False, log=print, workers: int | None = 1) -> LgiIndex:
    """Build the local geometric index of ``dataset`` for the markers of ``layout``.

    Parameters
    ----------
    dataset : Dataset
    layout : BundleLayout
    params : BuildParams, optional
    progress : bool
        Show a progress bar over the bundles.
    log : callable or None
        Receives one line of counts (points kept, simplices kept and removed, seconds, workers).
    workers : int or None
        Processes tetrahedralising bundles (stage 3 and the grid): 1 builds in this process;
        None or 0 uses every core this process may run on. The index is identical whatever the
        number (each bundle is built alone and the results are gathered in bundle order), so it
        is not recorded in the index. Workers are spawned processes that import the main
        script: a script building with workers != 1 must do so under ``if __name__ == "__main__":``.

    Returns
    -------
    LgiIndex
    """
    params = params or BuildParams()
    layout.check_against(dataset)
    start = time.perf_counter()
    n_bundles = layout.n_bundles
    workers = build_workers.resolve_workers(workers, n_bundles)

    # Stage 1: stitching. Natural-neighbour weights in UV over the geodesic Voronoi diagram;
    # bundles whose patches overlap are each other's neighbours.
    distances = StitchingData.build(dataset, layout).distances.astype(np.float32)
    # Rebuilt from the float32 arrays the index stores, so a loaded index stitches identically.
    stitching = mesh_stitching(dataset.neutral, dataset.faces, dataset.uv, dataset.face_uv, dataset.marker_region,
                               layout.names, layout.triangles, layout.barycentric, distances)
    stitch_offsets, stitch_bundles, stitch_weights = stitching_weights(
        stitching, np.ones(n_bundles, dtype=bool), params.weight_method, params.weight_resolution)
    neighbour_offsets, neighbours = index_build.patch_overlap_neighbours(stitch_offsets, stitch_bundles, n_bundles)

    # Stage 2: point clouds. Every bundle on every shape (row 0: the neutral).
    # From the float32 arrays the index stores, so the blend reproduces every bundle exactly.
    neutral32, shapes32 = dataset.neutral.astype(np.float32), dataset.shapes.astype(np.float32)
    bundle_points = index_build.bundle_point_clouds(shapes32, layout.triangles, layout.barycentric, neutral32)
    extent = float(np.ptp(dataset.neutral, axis=0).max())
    absolute_tolerance = max(params.tets.prune_tolerance, 1e-7 * extent)

    # Stage 3: per bundle, pruning, simplices and hull facets (and stage 4's grid over them).
    bar = _progress(None, progress, total=n_bundles, desc="tetrahedralising", unit="bundle")
    parts = build_workers.map_bundles(bundle_points, neighbour_offsets, neighbours, absolute_tolerance, params.tets,
                                      params.grid_target_per_cell, workers, bar)
    bar.close()

    def offsets(arrays):
        return np.concatenate([[0], np.cumsum([len(a) for a in arrays])]).astype(np.int64)

    simplex_offsets = offsets([p["simplices"] for p in parts])
    facet_owner = np.concatenate([p["facet_owner"] + simplex_offsets[j] for j, p in enumerate(parts)])
    ranks = np.array([p["rank"] for p in parts], dtype=np.int64)
    origins = np.array([p["origin"] for p in parts], dtype=np.float64).reshape(n_bundles, 3)
    projectors = np.array([p["projector"] for p in parts], dtype=np.float64).reshape(n_bundles, 3, 3)
    removed_degenerate = sum(p["removed_degenerate"] for p in parts)
    removed_quality = sum(p["removed_quality"] for p in parts)

    # Stage 4: a uniform grid per bundle over its simplices' bounding boxes (built with stage 3).
    grid = index_build.concatenate_grids([p["grid"] for p in parts], simplex_offsets)

    index = LgiIndex(
        neutral=neutral32,
        triangles=dataset.triangles(),
        faces=dataset.faces, face_uv=dataset.face_uv, uv=dataset.uv.astype(np.float32),
        shapes=np.concatenate([np.zeros((1,) + shapes32.shape[1:], np.float32), shapes32]),
        shape_names=np.array(("neutral",) + dataset.names),
        bundle_names=np.array(layout.names),
        bundle_triangles=layout.triangles, bundle_barycentric=layout.barycentric,
        bundle_points=bundle_points, bundle_offsets=layout.offsets,
        cloud_offsets=offsets([p["kept"] for p in parts]),
        cloud_shapes=np.concatenate([p["kept"] for p in parts]),
        bundle_rank=ranks, span_origin=origins, span_projector=projectors,
        simplex_offsets=simplex_offsets, simplex_shapes=np.concatenate([p["simplices"] for p in parts]),
        facet_offsets=offsets([p["facets"] for p in parts]),
        facet_shapes=np.concatenate([p["facets"] for p in parts]),
        facet_owner=facet_owner,
        grid_origin=grid["origin"], grid_cell_size=grid["cell_size"], grid_dims=grid["dims"],
        grid_cell_offset=grid["cell_offset"], grid_cell_start=grid["cell_start"],
        grid_cell_simplices=grid["cell_simplices"],
        neighbour_offsets=neighbour_offsets, neighbours=neighbours,
        geodesic_distances=distances,
        stitch_offsets=stitch_offsets, stitch_bundles=stitch_bundles, stitch_weights=stitch_weights,
        marker_region=int(dataset.marker_region),
        params={"tets": asdict(params.tets), "grid_target_per_cell": params.grid_target_per_cell,
                "weight_method": params.weight_method, "weight_resolution": params.weight_resolution},
        dataset_fingerprint=dataset.fingerprint(), layout_fingerprint=layout.fingerprint(),
    )
    index._derived["stitching"] = stitching
    if log is not None:
        summary = index.summary()
        log(f"index: {n_bundles} bundles, {dataset.n_shapes} shapes, points kept {summary['points_kept']} "
            f"(mean {summary['points_per_bundle_mean']:.1f}/bundle), simplices kept {index.n_simplices}, "
            f"removed {removed_degenerate} degenerate + {removed_quality} badly shaped, "
            f"cloud ranks {summary['ranks']}, {time.perf_counter() - start:.1f} s "
            f"({workers} worker{'s' if workers > 1 else ''})")
    return index


def validate_markers(markers, n_bundles: int, names=None, bundle_names=None) -> np.ndarray:
    """Check a take's markers; return (F, J, 3) float64 with NaN for missing samples.

    A marker with any NaN coordinate is missing. Infinite values, a coordinate beyond any plausible
    face extent (more than 1e6 dataset units from the origin), a wrong shape or wrong names raise
    ValueError naming the markers.
    """
    max_coordinate = 1e6  # dataset units: 10 km for a face in centimetres, 1 km in millimetres
    try:
        markers = np.asarray(markers, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"markers are not a numeric array: {exc}") from None
    if markers.ndim == 2 and markers.shape[1] == 3:
        markers = markers[None]
    if markers.ndim != 3 or markers.shape[2] != 3:
        raise ValueError(f"markers must have shape (frames, bundles, 3), got {markers.shape}")
    if markers.shape[0] == 0:
        raise ValueError("markers hold no frames")
    if markers.shape[1] != n_bundles:
        raise ValueError(f"markers have {markers.shape[1]} bundles but the index has {n_bundles}")
    if np.isinf(markers).any():
        frame, bundle = np.argwhere(np.isinf(markers).any(axis=2))[0]
        raise ValueError(f"markers hold infinite values (first at frame {frame}, bundle {bundle}); "
                         "use NaN for a missing marker")
    with np.errstate(invalid="ignore"):
        huge = np.abs(markers) > max_coordinate  # NaN compares false: missing samples pass
    if huge.any():
        frame, bundle = np.argwhere(huge.any(axis=2))[0]
        raise ValueError(f"markers hold {int(huge.any(axis=2).sum())} samples beyond any plausible face extent "
                         f"(|coordinate| > {max_coordinate:g} dataset units; first at frame {frame}, bundle "
                         f"{bundle}: {markers[frame, bundle].tolist()}); fix them or use NaN for a missing marker")
    if names is not None and bundle_names is not None:
        names = [str(n) for n in names]
        if names != [str(n) for n in bundle_names]:
            missing = sorted(set(map(str, bundle_names)) - set(names))
            extra = sorted(set(names) - set(map(str, bundle_names)))
            raise ValueError(f"marker names do not match the index's bundles: missing {missing[:5]}, "
                             f"unknown {extra[:5]}" + ("" if missing or extra else " (order differs)"))
    missing = missing_markers(markers)
    partly = missing & ~(np.isnan(markers[..., 0]) & np.isnan(markers[..., 1]) & np.isnan(markers[..., 2]))
    if partly.any():   # a copy: the caller's array stays as given
        markers = markers.copy()
        markers[partly] = np.nan
    return markers


def candidate_simplices(stages: SolveStages, index: LgiIndex, pair_markers: np.ndarray, pair_bundle: np.ndarray):
    """The paper solve's candidate stages (1-3) alone, for pairs given without their take.

    Parameters
    ----------
    stages : SolveStages (:func:`lgi_gpu.core.backends.get_backend`)
    index : LgiIndex
    pair_markers : (N, 3) float array ; pair_bundle : (N,) int array

    Returns
    -------
    pair, simplex : (C,) int64 ; weights : (C, 4) float64
        Sorted by (pair, simplex); every pair has at least one candidate.
    outside : (K,) int64
        Pairs no simplex contained (their candidates hold the closest hull point).
    """
    take = stages.upload_pairs(np.asarray(pair_markers, dtype=np.float64), np.asarray(pair_bundle, dtype=np.int64))
    if take.n_pairs == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 4)), np.zeros(0, np.int64)
    trace = paper_stages(stages, index, take, temporal_weight=0.0, candidates_only=True)
    host = stages.to_host
    return (np.asarray(host(trace.candidates.pair), dtype=np.int64),
            np.asarray(host(trace.candidates.simplex), dtype=np.int64),
            np.asarray(host(trace.candidates.weights), dtype=np.float64),
            np.asarray(host(trace.hull.outside), dtype=np.int64))


@dataclass(eq=False)
class PaperStages:
    """What each stage of the paper's solve returned (backend-native, :mod:`lgi_gpu.core.stages`); the
    candidate stages' fields only when the take has a present marker."""

    take: TakePairs
    spanned: Spanned | None = None
    inside: Candidates | None = None
    hull: HullCandidates | None = None
    candidates: Candidates | None = None
    costs: Costs | None = None
    chosen: object | None = None
    choice: PaperChoice | None = None


def paper_stages(stages: SolveStages, index: LgiIndex, take: TakePairs, temporal_weight: float, *,
                 candidates_only: bool = False) -> PaperStages:
    """The paper's solve, stages 1-5, in order: the one place their order is written.

    Parameters
    ----------
    stages : SolveStages
    index : LgiIndex
    take : TakePairs
        From ``stages.upload_take`` (or ``stages.upload_pairs`` with ``candidates_only``).
    temporal_weight : float
        :attr:`SolveParams.temporal_weight`.
    candidates_only : bool
        Stop after the candidates (stages 1-3): ``costs``, ``chosen`` and ``choice`` stay None.

    Returns
    -------
    PaperStages
    """
    trace = PaperStages(take=take)
    if take.n_pairs:
        # Stage 1: onto each cloud's span (identity for full-rank clouds).
        trace.spanned = stages.project_to_span(take, index)
        # Stage 2: containing simplices, via the grid.
        trace.inside = stages.containing_simplices(trace.spanned, take, index)
        # Stage 3: pairs no simplex contains are projected onto the hull; one candidate list per pair.
        trace.hull = stages.project_outside(trace.spanned, trace.inside, take, index)
        trace.candidates = stages.merge_candidates(trace.inside, trace.hull, take)
        if candidates_only:
            return trace
        # Stage 4: how well each candidate's local geometry fits the neighbouring markers, plus the
        # candidate's own distance to its marker (non-zero only for projected bundles).
        trace.costs = stages.costs(trace.candidates, take, index)
        # Stage 5: one candidate per pair, along time, gathered into (F, J) arrays.
        trace.chosen = stages.choose_over_time(trace.candidates, trace.costs, take, index, temporal_weight)
    trace.choice = stages.gather(take, index, trace.candidates, trace.hull, trace.costs, trace.chosen)
    return trace


def blend_take(stages: SolveStages, mesh, geometry: LocalGeometry, present: np.ndarray, weights_for_mask, *,
               progress: bool = False) -> np.ndarray:
    """Stage 6 of both solves: the natural-neighbour blend, one stitching per set of present markers.

    Parameters
    ----------
    stages : SolveStages
    mesh : LgiIndex or lgi_gpu.core.stages.BlendMesh
        What the shape ids index (``neutral``, ``shapes``, ``n_vertices``).
    geometry : LocalGeometry
        Backend-native, (F, J, K).
    present : (F, J) bool
    weights_for_mask : callable
        ``mask (J,) bool -> (offsets, bundles, weights)``, the stitching CSR over the present bundles.
    progress : bool

    Returns
    -------
    (F, V, 3) host array in ``stages.vertex_dtype``; frames with no marker are the neutral.
    """
    dense = np.zeros((present.shape[0], mesh.n_vertices, 3), dtype=stages.vertex_dtype)

    def blend_set(mask):
        stitching = weights_for_mask(mask)
        def blend_chunk(chunk, out):
            meshes = stages.blend_vertices(mesh, geometry, chunk, stitching)
            return stages.to_host(meshes) if out is None else stages.start_to_host(meshes, out)
        return blend_chunk

    masks, set_of_frame = distinct_rows(present)
    blend_by_set(dense, masks, set_of_frame, stages.blend_chunk_frames(mesh.n_vertices), mesh.neutral,
                 blend_set, progress=progress)
    return dense


def blend_by_set(dense: np.ndarray, masks: np.ndarray, set_of_frame: np.ndarray, chunk_frames: int, neutral,
                 blend_set, *, progress: bool = False, bar=None, pending=None, finish: bool = True):
    """The blend loop of both solves: one stitching per set of present markers, frames in chunks.

    Parameters
    ----------
    dense : (F, V, 3) array, written in place
    masks : (S, J) bool
        The distinct sets of present markers.
    set_of_frame : (F,) int
        Each frame's set.
    chunk_frames : int
        Frames per blend call (bounds memory, paces the bar).
    neutral : (V, 3)
        Frames with no marker at all are the neutral: nothing to reconstruct from.
    blend_set : callable
        ``mask (J,) -> blend_chunk``, called once per set with a marker; ``blend_chunk(frame ids (f,),
        out)`` returns the chunk's (f, V, 3) meshes, written into ``out`` (a view of ``dense``, or None
        where the frames are not a run) when given; or, with ``out``, the function that finishes
        writing them there (:meth:`lgi_gpu.core.stages.SolveStages.start_to_host`), which the loop
        calls once the next chunk is begun.
    progress : bool
        Show a bar over the frames.
    bar : tqdm, optional
        A bar of the caller's to advance instead (left open).
    pending : callable, optional
        A caller's chunk still coming down (as ``blend_chunk`` returns them), finished after this
        call's first chunk is begun.
    finish : bool
        Finish the last chunk before returning (else it is returned, still pending, or None).
    """
    own_bar = bar is None
    if own_bar:
        bar = tqdm(total=dense.shape[0], disable=not progress, leave=False, mininterval=0.5, desc="blending",
                   unit="frame")
    for m, mask in enumerate(masks):
        frames = np.flatnonzero(set_of_frame == m)
        if not mask.any():
            dense[frames] = neutral
            bar.update(frames.size)
            continue
        blend_chunk = blend_set(mask)
        for chunk in np.array_split(frames, -(-frames.size // chunk_frames)):
            run = frame_run(chunk)
            out = dense[run] if isinstance(run, slice) else None   # a view: the chunk comes down into it
            result = blend_chunk(chunk, out)
            if callable(result):   # coming down into out: finished after the next chunk is begun
                if pending is not None:
                    pending()
                pending = result
            elif result is not out:
                dense[run] = result
            bar.update(chunk.size)
    if finish and pending is not None:
        pending()
        pending = None
    if own_bar:
        bar.close()
    return pending


def solve(index: LgiIndex, markers, *, backend: str | SolveStages = "numpy", params: SolveParams | None = None,
          progress: bool = False, vertices: bool = True, fps: float = SOLVE_FPS) -> SolveResult:
    """Reconstruct a dense mesh per frame from the markers of a take.

    Parameters
    ----------
    index : LgiIndex
    markers : (F, J, 3) float array
        Bundle positions per frame; NaN marks a missing marker (the fit fills it with the temporal
        filter's estimate, ``SolveParams.gap_estimates``, or solves without it; the paper's solves without it).
    backend : {"numpy", "warp-cpu", "warp-cuda", "auto"} or SolveStages
    params : SolveParams, optional
    progress : bool
        Show a progress bar over the blend.
    vertices : bool
        Skip the dense blend when False (the result's ``vertices`` is then empty).
    fps : float
        The take's frames per second: the temporal filter's clock (the ARKit takes are 30).

    Returns
    -------
    SolveResult
        Vertices are float64 on NumPy, float32 on Warp.
    """
    params = params or SolveParams()
    stages = as_stages(backend)
    markers = validate_markers(markers, index.n_bundles)
    if params.method == "fit":
        if not (np.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be a finite number > 0, got {fps}")
        return solve_fit(stages, index, markers, params, fps=float(fps), progress=progress, vertices=vertices)
    present = ~missing_markers(markers)
    take = stages.upload_take(markers, present)
    choice = paper_stages(stages, index, take, params.temporal_weight).choice
    if vertices:
        prepare_present_weights(index, present, stages)
    dense = (blend_take(stages, index, choice.geometry, present, lambda mask: present_weights(index, mask),
                        progress=progress) if vertices else np.zeros((0, index.n_vertices, 3)))
    host = stages.to_host
    return SolveResult(simplex=np.asarray(host(choice.simplex), dtype=np.int64),
                       shape_ids=np.asarray(host(choice.geometry.shape_ids), dtype=np.int64),
                       weights=np.asarray(host(choice.geometry.weights), dtype=np.float64),
                       inside=np.asarray(host(choice.inside), dtype=bool),
                       residual=np.asarray(host(choice.residual), dtype=np.float64), present=present, vertices=dense)


# Noise assumed for takes too short to estimate their own (under a second): a typical optical
# capture's, mm across and along depth.
SHORT_TAKE_NOISE_MM = (0.3, 0.6)
# Added to every marker variance (mm): keeps the fit's inverses well conditioned with exact markers,
# far below any capture's noise. With exact markers the residual it leaves is carried (see solve_fit).
NOISE_FLOOR_MM = 0.01
OPERATOR_CACHE_SIZE = 4  # noise levels whose all-present fit inverses (~50 MB each on the ICT face) are kept
FIT_BLEND_CHUNK_FRAMES = 256  # frames per blend_fit call: bounds memory (~60 MB of vertices), paces the progress bar
# Frames per pass of the coefficient stages: bounds alpha (F, J, M), ~240 MB on the ICT face. A pass has
# a fixed host cost (its sets, corrections, uploads, launches): on the H100 a 1000-frame take in one
# pass solved in 90 ms against 110 ms in two (best of 4 each, interleaved).
FIT_CHUNK_FRAMES = 1024
# An occluded marker is filled while the filter's estimate of it is surer than this (mm, standard
# deviation, any axis). Past it the estimate weighs under ~1/25 of a measured marker's pull where
# the fit's own prediction is within a millimetre, so leaving it out there changes the surface by
# little; and a prediction that far out is no estimate to show in the result.
FILL_MAX_MM = 5.0
# A sample whose smoothed variance is within this factor above a measured sample's counts as measured
# (fill_occlusions). On the folds benchmark's worst case (alex_rom_4 at 60 Hz, 0.5 / 1 mm, a marker
# dropping out) the largest single-frame jump beyond the truth's is 0.18 mm at 1 (1.16 mm with no
# fade), 0.09 mm at 0.25 and 0.39 mm at 2. At 0.25 a take with gaps solves at 0.6x the rate it
# has at 1 (more distinct sets of variances).
VARIANCE_RISE_FREE = 1.0


def fit_model(index: LgiIndex, rings: int) -> local_fit.FitModel:
    """The index's fit matrices for neighbourhoods of ``rings`` rings (derived once, cached)."""
    key = ("fit_model", int(rings))
    if key not in index._derived:
        index._derived[key] = local_fit.fit_model(index.bundle_points, index.shapes, index.neighbour_offsets,
                                                  index.neighbours, int(rings))
    return index._derived[key]


_OPERATOR_CACHE: dict[int, OrderedDict] = {}


def all_present_operators(stages: SolveStages, model: local_fit.FitModel, variance: np.ndarray, params: SolveParams,
                          covariance: np.ndarray | None = None) -> tuple:
    """The backend's ``fit_operators`` stage (:func:`lgi_gpu.fallback.local_fit.fit_operators` with
    every marker present): the global (3J, 3J) and local (J, M, M) inverses every set of present
    markers is corrected from, cached per backend, noise (variance and covariance) and priors (the
    last OPERATOR_CACHE_SIZE of a model)."""
    if id(model) not in _OPERATOR_CACHE:
        _OPERATOR_CACHE[id(model)] = OrderedDict()
        weakref.finalize(model, _OPERATOR_CACHE.pop, id(model), None)
    cache = _OPERATOR_CACHE[id(model)]
    noise = hashlib.sha1(np.asarray(variance, np.float64).tobytes())
    if covariance is not None:
        noise.update(np.asarray(covariance, np.float64).tobytes())
    key = (stages.name, noise.hexdigest(), params.global_prior, params.local_prior)
    if key not in cache:
        cache[key] = stages.fit_operators(model, variance, params.global_prior, params.local_prior, covariance)
        while len(cache) > OPERATOR_CACHE_SIZE:
            cache.popitem(last=False)
    cache.move_to_end(key)
    return cache[key]


def clear_fit_cache() -> None:
    """Forget every cached fit inverse (for a benchmark's fresh start; solves then compute them anew)."""
    for cache in _OPERATOR_CACHE.values():
        cache.clear()


def fit_variance(noise_mm: tuple[float, float], n_bundles: int, params: SolveParams) -> np.ndarray:
    """(J, 3) variance of each marker coordinate (dataset units squared) for noise ``noise_mm``
    (mm across, along depth), before any temporal filter and without the noise floor."""
    axis_noise = np.full(3, noise_mm[0])
    axis_noise[params.depth_axis] = noise_mm[1]
    return np.tile((axis_noise * params.units_per_mm) ** 2, (n_bundles, 1))


def prepare_frame_solves(index: LgiIndex, present: np.ndarray, *, backend: str | SolveStages = "numpy",
                         params: SolveParams | None = None) -> None:
    """Compute now what one-frame solves (``solve(index, markers[f:f + 1], ...)``) of these sets of
    present markers will look up: the stitching re-weighting of each, in one batched pass, and for
    the fit its all-present inverses under the noise a one-frame solve assumes. A session that
    solves frame by frame (a preview re-solving edited frames, playback of a take) calls it once when
    it opens the take, with the take's sets: a new set then costs its frame only the fit's small
    corrections (:func:`lgi_gpu.fallback.local_fit.downdates`). All the re-weightings stay cached.

    Parameters
    ----------
    index : LgiIndex
    present : (S, J) or (F, J) bool
        Sets of present markers (repeats are solved once; a set with none present needs nothing).
    backend, params
        As the one-frame solves will pass them to :func:`solve`.
    """
    params = params or SolveParams()
    stages = as_stages(backend)
    masks = distinct_rows(np.asarray(present, dtype=bool).reshape(-1, index.n_bundles))[0]
    masks = masks[masks.any(axis=1)]
    prepare_present_weights(index, masks, stages)
    if params.method == "fit" and masks.size:
        # The noise a one-frame solve assumes (too short to estimate its own; no filter either).
        noise_mm = marker_noise_mm(stages, np.zeros((1, index.n_bundles, 3)), params, fps=SOLVE_FPS)
        variance = fit_variance(noise_mm, index.n_bundles, params) + (NOISE_FLOOR_MM * params.units_per_mm) ** 2
        all_present_operators(stages, fit_model(index, params.rings), variance, params)


def marker_noise_mm(stages: SolveStages, markers: np.ndarray, params: SolveParams, fps: float) -> tuple[float, float]:
    """The noise (mm, across and along depth) the fit assumes: given, estimated, or for a short take assumed."""
    if params.noise_mm is not None:
        return float(params.noise_mm[0]), float(params.noise_mm[1])
    if markers.shape[0] < fps:
        return SHORT_TAKE_NOISE_MM
    return temporal.estimate_noise(markers, fps, units_per_mm=params.units_per_mm, depth_axis=params.depth_axis,
                                   chains=stages)


def fill_occlusions(present: np.ndarray, filtered: temporal.FilteredMarkers, params: SolveParams):
    """The markers the fit uses with occlusions filled by the temporal filter's estimate.

    Parameters
    ----------
    present : (F, J) bool
    filtered : FilteredMarkers
    params : SolveParams

    Returns
    -------
    fitted : (F, J, 3) float64
        The filtered markers, and where a marker is missing its estimate while that is surer than
        :data:`FILL_MAX_MM`; NaN elsewhere.
    in_fit : (F, J) bool
        Present or filled.
    added_variance : (F, J, 3) float64
        What a sample's own smoothed variance (``filtered.frame_variance``) exceeds
        ``1 + VARIANCE_RISE_FREE`` times a measured sample's (``filtered.typical_variance``) by, >= 0:
        filled samples, and present ones beside gaps; zero out of the fit.
    """
    if present.all():   # nothing to fill
        fitted, in_fit = filtered.markers, present
    else:
        limit = (FILL_MAX_MM * params.units_per_mm) ** 2
        with np.errstate(invalid="ignore"):
            sure = np.all(filtered.frame_variance <= limit, axis=2)       # NaN (no estimate) compares False
        filled = ~present & sure & np.isfinite(filtered.estimated).all(axis=2)
        fitted = np.where(filled[..., None], filtered.estimated, filtered.markers)
        in_fit = present | filled
    # Up to VARIANCE_RISE_FREE times a measured sample's variance above it (filtered.typical_variance),
    # a sample counts as measured (so most frames share their inverses); beyond, the excess is added,
    # so the fit's trust in a marker falls continuously from full, with the smoother's variance,
    # instead of dropping by the sample's whole variance at a gap's first frame. A take's ends, where
    # every marker's variance rises alike, do not count as gaps.
    with np.errstate(invalid="ignore"):
        excess = filtered.frame_variance - (1.0 + VARIANCE_RISE_FREE) * filtered.typical_variance
        added = np.where(in_fit[..., None] & (excess > 0), excess, 0.0)   # NaN (no estimate) compares False
    return fitted, in_fit, added


def solve_fit(stages: SolveStages, index: LgiIndex, markers: np.ndarray, params: SolveParams, *, fps: float,
              progress: bool = False, vertices: bool = True) -> SolveResult:
    """The neighbourhood fit (``SolveParams.method == "fit"``) of validated markers; see :func:`solve`."""
    n_frames, n_bundles = markers.shape[:2]
    present = ~missing_markers(markers)
    noise_mm = marker_noise_mm(stages, markers, params, fps)
    exact = noise_mm == (0.0, 0.0)
    noise_variance = fit_variance(noise_mm, n_bundles, params)

    # Temporal filter: the markers smoothed over the take, their variance after smoothing (and how
    # it co-varies along the shape modes), and the occlusions filled with its estimate (each filled
    # sample's own variance added).
    model = fit_model(index, params.rings)
    fitted, in_fit, added = markers, present, np.zeros(markers.shape)
    variance, covariance = noise_variance, None
    if params.temporal_filter and not exact and n_frames >= 3 and present.any():
        filtered = stages.filter_markers(markers, noise_variance, fps, params.motion_scale, model.gram,
                                         params.mode_weight)
        fitted, variance, covariance = filtered.markers, filtered.variance, filtered.covariance
        if params.gap_estimates:
            fitted, in_fit, added = fill_occlusions(present, filtered, params)
    variance = variance + (NOISE_FLOOR_MM * params.units_per_mm) ** 2

    full_global, full_local = all_present_operators(stages, model, variance, params, covariance)
    displacement = np.where(in_fit[..., None], fitted - model.rest[None], 0.0).reshape(n_frames, 3 * n_bundles)
    # The meshes in the backend's vertex dtype (float32 on Warp: half the bytes to bring down and
    # write; the fit's sums are float64 on every backend and round once, at the end).
    dense = np.zeros((n_frames if vertices else 0, index.n_vertices, 3), dtype=stages.vertex_dtype)
    if vertices:
        prepare_present_weights(index, in_fit, stages)   # every stitching the take needs, in one pass
    bar = tqdm(total=n_frames, disable=not progress, leave=False, mininterval=0.5, desc="blending", unit="frame")
    # Each present marker's miss, measured on the result's meshes as each chunk lands (measured).
    residual, measured = np.zeros((n_frames, n_bundles, 3)), np.zeros(n_frames, dtype=bool)
    pending = None
    # Without vertices the result holds nothing the coefficients would make: no stage runs.
    for start in range(0, n_frames if vertices else 0, FIT_CHUNK_FRAMES):
        chunk = slice(start, min(start + FIT_CHUNK_FRAMES, n_frames))
        # Stage: each set's corrections of the all-present inverses (host, float64). A set is the
        # markers in the fit and the variance added to the filled ones (mostly one set per frame
        # inside an occlusion, as the filled variance changes from frame to frame).
        keys = np.concatenate([in_fit[chunk], added[chunk].reshape(-1, 3 * n_bundles)], axis=1)
        sets, operator = distinct_rows(keys)
        corrections = local_fit.downdates(model, sets[:, :n_bundles] > 0, full_global, full_local,
                                          sets[:, n_bundles:].reshape(-1, n_bundles, 3))
        # Stages: global, then local coefficients of every frame (on the backend, where they stay).
        rows = stages.upload_fit_rows(displacement[chunk])
        beta = stages.global_coefficients(full_global, corrections, operator, rows)
        alpha = stages.local_coefficients(model, full_local, corrections, operator, rows, beta, params.global_prior)
        # Stage: the natural-neighbour blend, one stitching per set of markers in the fit.
        # The last chunk's meshes may still be coming down: the next chunk's stages run meanwhile.
        pending = _blend_fit_chunk(stages, index, model, params, dense[chunk], markers[chunk],
                                   in_fit[chunk], beta, alpha, exact, bar, residual[chunk], measured[chunk], pending)
    if pending is not None:
        pending()
    bar.close()
    if vertices and not measured.all():   # chunks the blend left unmeasured (not a run of frames; exact markers)
        rest = ~measured
        residual[rest] = local_fit.bundle_residual(dense[rest], index.bundle_triangles, index.bundle_barycentric,
                                                   markers[rest])
    return SolveResult(simplex=np.full((n_frames, n_bundles), -1, dtype=np.int64),
                       shape_ids=np.zeros((n_frames, n_bundles, 4), dtype=np.int64),
                       weights=np.tile(np.array([1.0, 0.0, 0.0, 0.0]), (n_frames, n_bundles, 1)),
                       inside=np.zeros((n_frames, n_bundles), dtype=bool), residual=residual, present=present,
                       vertices=dense, method="fit", noise_mm=noise_mm,
                       fitted_markers=np.where(in_fit[..., None], fitted, np.nan))


def _blend_fit_chunk(stages, index, model, params, dense, markers, in_fit, beta, alpha, exact, bar,
                     residual, measured, pending):
    """The blend stage of :func:`solve_fit` for one chunk of frames, into ``dense`` (f, V, 3). A run
    of frames that comes down into ``dense`` has its bundle residual measured on the backend and
    brought down with it into ``residual`` (f, J, 3), and is marked in ``measured`` (f,).
    ``pending``: the previous chunk's last download (:func:`blend_by_set`); returns this one's."""
    n_bundles = index.n_bundles
    masks, stitching_of_frame = distinct_rows(in_fit)

    def blend_set(mask):
        offsets, bundles, weights = present_weights(index, mask)
        stitch = sp.csr_matrix((weights, bundles, offsets), shape=(index.n_vertices, n_bundles)) if exact else None

        def blend_chunk(frames, out):
            meshes = stages.blend_fit(model, beta, alpha, frames, params.global_prior, params.local_prior,
                                      index.neutral, offsets, bundles, weights)
            if not exact:
                if out is None:
                    return stages.to_host(meshes)
                run = frame_run(frames)
                misses = stages.bundle_residual(meshes, index.bundle_triangles, index.bundle_barycentric, markers[run])
                finish = stages.start_to_host(meshes, out)
                finish_misses = stages.start_to_host(misses, residual[run])

                def finish_and_measure():
                    finish()
                    finish_misses()
                    measured[run] = True
                    return out
                return finish_and_measure
            # Exact markers: carry what the noise floor left, so the surface passes through each
            # present marker (its triangle is stitched to it alone); float64 until the result.
            chunk_dense = np.asarray(stages.to_host(meshes), dtype=np.float64)
            frames = frame_run(frames)
            carried = local_fit.bundle_residual(chunk_dense, index.bundle_triangles, index.bundle_barycentric,
                                                markers[frames])   # (f, J, 3)
            spread = stitch @ carried.transpose(1, 0, 2).reshape(n_bundles, -1)
            chunk_dense += spread.reshape(index.n_vertices, -1, 3).transpose(1, 0, 2)
            return chunk_dense
        return blend_chunk

    return blend_by_set(dense, masks, stitching_of_frame, FIT_BLEND_CHUNK_FRAMES, index.neutral, blend_set, bar=bar,
                        pending=pending, finish=False)


