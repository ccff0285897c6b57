"""LGI and the baselines on one take, with the same inputs (docs/BENCHMARK.md).

The baselines are those of :mod:`lgi_gpu.evaluation.baselines`, built from what an index file holds (the
neutral, the dataset shapes, the bundle layout) and, where the index is on the ICT topology, the 53
ICT expressions. Their parameters were tuned on a take other than the reported one (see
:data:`TUNED` and :func:`tune_baselines`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from lgi_gpu.core.backends import get_backend
from lgi_gpu.core.model import BundleLayout
from lgi_gpu.core.pipeline import SolveParams, solve
from lgi_gpu.datasets.ict import ActorFace, load_embedded_take, load_ict_face
from lgi_gpu.evaluation.baselines import BlendshapeFit, RbfInterpolation, tune_parameter, tune_ridge
from lgi_gpu.io.markers import corrupt_markers

__all__ = ["METHODS", "LABELS", "TUNED", "TUNING", "Take", "index_layout", "make_baselines",
           "tune_baselines", "embedded_take", "run_methods"]

UNITS_PER_MM = SolveParams().units_per_mm  # the ICT face is in centimetres

#: Method keys, in the order they are shown.
METHODS = ("lgi", "blendshape-dataset", "blendshape-ict", "rbf")
LABELS = {
    "lgi": "LGI",
    "blendshape-dataset": "Blendshape fit (dataset shapes)",
    "blendshape-ict": "Blendshape fit (53 ICT expressions)",
    "rbf": "RBF interpolation",
    "truth": "Ground truth",
}
SHORT_LABELS = {"lgi": "LGI", "blendshape-dataset": "Fit: dataset", "blendshape-ict": "Fit: ICT 53",
                "rbf": "RBF", "truth": "Truth"}

#: Baseline parameters tuned with :func:`tune_baselines` on the embedded default (300-pose dataset
#: from alex_rom_3, default layout): tuning take ``alex_rom_4``, 30 frames spread over the take,
#: markers corrupted with :func:`lgi_gpu.io.markers.corrupt_markers` (seed 1), score = mean vertex error
#: over the narrow face. ``lgi report --tune`` repeats the tuning.
TUNED = {
    "blendshape-dataset": {"ridge": 1.0},
    "blendshape-ict": {"ridge": 0.1},
    "rbf": {"smoothing": 3.0},
}
#: How :data:`TUNED` was obtained (shown in reports).
TUNING = ("tuned on take alex_rom_4 (30 frames spread over the take, noisy markers, seed 1), minimising the "
          "mean vertex error: the ridge in half decades over 1e-1..3e2 for the dataset-shape fit (scores 0.38, "
          "0.358, 0.357, 0.377, 0.43 mm for 0.1..10) and over 1e-4..1e2 for the ICT fit (0.62, 0.57, 0.55, 0.58, "
          "0.68 mm for 0.01..1), the RBF smoothing over 0..100 (1.35 mm at 0, 1.25 at 1, 1.22 at 3, 1.25 at 10)")

RIDGE_GRID_DATASET = tuple(10.0 ** np.arange(-1.0, 2.6, 0.5))
RIDGE_GRID_ICT = tuple(10.0 ** np.arange(-4.0, 2.5, 0.5))
SMOOTHING_GRID = (0.0, 0.01, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0)


def index_layout(index) -> BundleLayout:
    """The bundle layout an index was built for."""
    return BundleLayout(tuple(str(n) for n in index.bundle_names), index.bundle_triangles,
                        index.bundle_barycentric)


def _ict_expressions(n_vertices: int):
    face = load_ict_face()
    return face.expressions if face.n_vertices == n_vertices else None


def make_baselines(index, params: dict | None = None, methods=METHODS) -> dict:
    """Baseline solvers (objects with ``.solve(markers) -> (F, V, 3)``) for an index.

    Parameters
    ----------
    index : LgiIndex
    params : dict, optional
        Per method key, keyword arguments (``ridge``, ``smoothing``); defaults to :data:`TUNED`.
    methods : sequence of str
        Which baselines (keys of :data:`METHODS` other than ``lgi``); the ICT fit is skipped
        when the index is not on the ICT topology.

    Returns
    -------
    dict of method key to solver
    """

    params = {**TUNED, **(params or {})}
    layout = index_layout(index)
    neutral = np.asarray(index.neutral)
    solvers = {}
    if "blendshape-dataset" in methods:
        solvers["blendshape-dataset"] = BlendshapeFit(neutral, np.asarray(index.shapes[1:]), layout,
                                                      **params["blendshape-dataset"])
    if "blendshape-ict" in methods:
        rig = _ict_expressions(index.n_vertices)
        if rig is not None:
            solvers["blendshape-ict"] = BlendshapeFit(neutral, rig, layout, **params["blendshape-ict"])
    if "rbf" in methods:
        solvers["rbf"] = RbfInterpolation(neutral, layout, **params["rbf"])
    return solvers


def tune_baselines(index, markers, truth, *, log=print) -> tuple[dict, dict]:
    """Tune every baseline on a tuning take (never the reported one).

    Returns
    -------
    params : dict
        Per method key, the chosen keyword arguments.
    scores : dict
        Per method key, ``{value: mean error in mm}``.
    """

    layout = index_layout(index)
    neutral = np.asarray(index.neutral)
    region = index.marker_region
    params, scores = {}, {}
    start = time.perf_counter()
    best, s = tune_parameter(lambda v: RbfInterpolation(neutral, layout, smoothing=v), markers, truth,
                             SMOOTHING_GRID, region=region, units_per_mm=UNITS_PER_MM, return_scores=True)
    params["rbf"], scores["rbf"] = {"smoothing": best}, s
    rig = _ict_expressions(index.n_vertices)
    if rig is not None:
        best, s = tune_ridge(lambda r: BlendshapeFit(neutral, rig, layout, ridge=r), markers, truth,
                             RIDGE_GRID_ICT, region=region, units_per_mm=UNITS_PER_MM, return_scores=True)
        params["blendshape-ict"], scores["blendshape-ict"] = {"ridge": best}, s
    shapes = np.asarray(index.shapes[1:])
    best, s = tune_ridge(lambda r: BlendshapeFit(neutral, shapes, layout, ridge=r), markers, truth,
                         RIDGE_GRID_DATASET, region=region, units_per_mm=UNITS_PER_MM, return_scores=True)
    params["blendshape-dataset"], scores["blendshape-dataset"] = {"ridge": best}, s
    if log is not None:
        log(f"tuned baselines in {time.perf_counter() - start:.0f} s: {params}")
    return params, scores


@dataclass(eq=False)
class Take:
    """A take to reconstruct: ground truth (when known), clean and corrupted markers."""

    name: str
    markers: np.ndarray  # (F, J, 3), NaN = missing
    truth: np.ndarray | None = None  # (F, V, 3)
    clean: np.ndarray | None = None  # (F, J, 3)
    fps: float = 30.0
    frames: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # frame numbers in the source take


def embedded_take(index, name: str = "S07-001", *, frames: int = 120, start: int = 0, step: int = 1,
                  seed: int = 0) -> Take:
    """An embedded ARKit take through the non-linear actor, with noisy, occluded markers.

    Ground truth is ``ActorFace`` (generic identity) on the index's neutral, as in ``lgi demo``;
    the index must be on the ICT topology.
    """

    actor = ActorFace()
    if actor.n_vertices != index.n_vertices or not np.allclose(actor.neutral, index.neutral, atol=1e-5):
        raise ValueError("the embedded takes' ground truth is the ICT actor: this index is not on the ICT "
                         "neutral (build it from the default dataset)")
    take = load_embedded_take(name)
    numbers = np.arange(start, take.n_frames, max(1, int(step)))[: max(1, int(frames))]
    if numbers.size == 0:
        raise ValueError(f"take {name} has {take.n_frames} frames; start {start} is past its end")
    truth = np.asarray(index.neutral, np.float64)[None] + actor.displacements(take.weights[numbers])
    clean = index_layout(index).positions(truth)
    markers = corrupt_markers(clean, seed=seed)
    return Take(name=name, markers=markers, truth=truth, clean=clean, fps=take.fps / max(1, int(step)),
                frames=numbers)


def run_methods(index, markers, *, methods=METHODS, params: dict | None = None, backend: str = "auto",
                lgi_result=None, log=print) -> dict:
    """Reconstruct ``markers`` with each method.

    Parameters
    ----------
    lgi_result : SolveResult, optional
        An LGI solve already done (its time is then unknown).

    Returns
    -------
    dict of method key to ``{"vertices": (F, V, 3) float32, "seconds": float or NaN, "result": SolveResult
    (LGI only)}``
    """

    out = {}
    if "lgi" in methods:
        if lgi_result is None:
            start = time.perf_counter()
            lgi_result = solve(index, markers, backend=backend)
            seconds = time.perf_counter() - start
        else:
            seconds = float("nan")

        out["lgi"] = {"vertices": lgi_result.vertices.astype(np.float32), "seconds": seconds,
                      "result": lgi_result, "backend": get_backend(backend).name}
        if log is not None:
            log(f"  {LABELS['lgi']}: {seconds:.1f} s")
    for key, solver in make_baselines(index, params, methods).items():
        start = time.perf_counter()
        vertices = solver.solve(markers)
        seconds = time.perf_counter() - start
        out[key] = {"vertices": np.asarray(vertices, np.float32), "seconds": seconds}
        if log is not None:
            log(f"  {LABELS[key]}: {seconds:.1f} s")
    return {k: out[k] for k in METHODS if k in out}
