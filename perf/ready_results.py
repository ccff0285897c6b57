"""Results of the real size made without solving, for benchmarks of what surrounds a solve
(``perf/bench_batch_driver.py``): imported by name in Ray's workers, so what each makes is kept from
task to task."""

from __future__ import annotations

import numpy as np

from lgi_gpu.core.model import SolveResult

_MESHES: dict = {}   # (frames, vertices) -> random float32 meshes, made once per process


def ready_meshes(n_frames: int, n_vertices: int) -> np.ndarray:
    """(n_frames, n_vertices, 3) random float32 meshes, made once per process: a write then costs
    what a real result's does (zeros are pages never written, which read and write faster)."""
    key = (n_frames, n_vertices)
    if key not in _MESHES:
        _MESHES[key] = np.random.default_rng(0).random((n_frames, n_vertices, 3), dtype=np.float32)
    return _MESHES[key]


def instant_solve(index, markers, backend=None, params=None, fps=None) -> SolveResult:
    """A fit result of ``markers``' shape with ready random meshes, made without solving."""
    n, j = markers.shape[:2]
    return SolveResult(simplex=np.full((n, j), -1, dtype=np.int64), shape_ids=np.zeros((n, j, 4), dtype=np.int64),
                       weights=np.tile(np.array([1.0, 0.0, 0.0, 0.0]), (n, j, 1)), inside=np.zeros((n, j), dtype=bool),
                       residual=np.zeros((n, j, 3)), present=~np.isnan(markers).any(axis=2),
                       vertices=ready_meshes(n, index.n_vertices), method="fit",
                       noise_mm=(0.5, 1.0), fitted_markers=np.array(markers))
