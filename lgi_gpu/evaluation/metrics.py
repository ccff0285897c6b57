"""Reconstruction quality numbers of docs/BENCHMARK.md, in millimetres.

All inputs are in the dataset's units (the ICT face is in centimetres: ``units_per_mm=0.1``).
``region`` is the number of leading vertices that count (the dataset's ``marker_region``, the
narrow face area); ``None`` counts every vertex.
"""

from __future__ import annotations

from typing import Iterable, Mapping, Sequence

import numpy as np

from lgi_gpu.core.model import BundleLayout

__all__ = ["vertex_errors", "bundle_residual", "jitter", "format_table"]


def _meshes(name: str, value, region: int | None) -> np.ndarray:
    array = np.asarray(value)
    if array.ndim != 3 or array.shape[2] != 3:
        raise ValueError(f"{name} must be an (F, V, 3) array, got shape {array.shape}")
    if region is not None:
        region = int(region)
        if not 0 < region <= array.shape[1]:
            raise ValueError(f"region must be in (0, {array.shape[1]}], got {region}")
        array = array[:, :region]
    return array


def vertex_errors(pred: np.ndarray, truth: np.ndarray, region: int | None = None, *,
                  units_per_mm: float = 0.1, chunk: int = 256) -> dict[str, float]:
    """Per-vertex Euclidean error over all frames and the region's vertices.

    Parameters
    ----------
    pred, truth : (F, V, 3) float arrays
        Reconstructed and true meshes.
    region : int, optional
        Count vertices ``[0, region)`` only.
    units_per_mm : float
        Dataset units per millimetre.
    chunk : int
        Frames per block (bounds the float64 temporaries).

    Returns
    -------
    dict with ``mean``, ``p95`` and ``max`` in mm.
    """
    pred = _meshes("pred", pred, region)
    truth = _meshes("truth", truth, region)
    if pred.shape != truth.shape:
        raise ValueError(f"pred {pred.shape} and truth {truth.shape} must have the same shape")
    if pred.shape[0] == 0:
        raise ValueError("pred has no frames")
    errors = np.empty(pred.shape[:2], dtype=np.float64)
    for start in range(0, pred.shape[0], chunk):
        block = slice(start, start + chunk)
        diff = np.asarray(pred[block], dtype=np.float64) - np.asarray(truth[block], dtype=np.float64)
        errors[block] = np.linalg.norm(diff, axis=2)
    errors /= units_per_mm
    return {"mean": float(errors.mean()), "p95": float(np.percentile(errors, 95)), "max": float(errors.max())}


def bundle_residual(layout: BundleLayout, pred: np.ndarray, markers: np.ndarray, *,
                    units_per_mm: float = 0.1) -> dict[str, float]:
    """Distance from each present marker to its bundle's surface point on the reconstruction.

    An interpolating method (LGI) must give zero here; a fit or a smoothed interpolation does not.

    Parameters
    ----------
    layout : BundleLayout
    pred : (F, V, 3) float array
        Reconstructed meshes.
    markers : (F, J, 3) float array
        The markers the reconstruction was given; NaN where missing (not counted).
    units_per_mm : float

    Returns
    -------
    dict with ``max`` and ``mean`` in mm (NaN when no marker is present).
    """
    pred = _meshes("pred", pred, None)
    markers = np.asarray(markers, dtype=np.float64)
    if markers.shape != (pred.shape[0], layout.n_bundles, 3):
        raise ValueError(f"markers must have shape {(pred.shape[0], layout.n_bundles, 3)}, got {markers.shape}")
    present = ~np.any(np.isnan(markers), axis=2)
    if not np.any(present):
        return {"max": float("nan"), "mean": float("nan")}
    distance = np.linalg.norm(layout.positions(pred) - markers, axis=2)[present] / units_per_mm
    return {"max": float(distance.max()), "mean": float(distance.mean())}


def jitter(vertices: np.ndarray, region: int | None = None, *, units_per_mm: float = 0.1,
           chunk: int = 256) -> float:
    """Temporal jitter: mean norm of the vertex second difference ``v[t+1] - 2 v[t] + v[t-1]``.

    Compare with the ground truth's own jitter: real motion has some, noise adds more.

    Parameters
    ----------
    vertices : (F, V, 3) float array, F >= 3
        Consecutive frames.
    region : int, optional
    units_per_mm : float

    Returns
    -------
    float, mm per frame squared.
    """
    vertices = _meshes("vertices", vertices, region)
    n = vertices.shape[0]
    if n < 3:
        raise ValueError(f"jitter needs at least 3 consecutive frames, got {n}")
    total = 0.0
    count = 0
    # Blocks overlap by two frames so that every second difference is counted exactly once.
    for start in range(0, n - 2, chunk):
        block = np.asarray(vertices[start:min(n, start + chunk + 2)], dtype=np.float64)
        second = block[2:] - 2.0 * block[1:-1] + block[:-2]
        norms = np.linalg.norm(second, axis=2)
        total += float(norms.sum())
        count += norms.size
    return total / count / units_per_mm


def format_table(rows: Iterable[Mapping[str, object]], columns: Sequence[str | tuple[str, str]], *,
                 floatfmt: str = ".3f") -> str:
    """A markdown table.

    Parameters
    ----------
    rows : iterable of mappings
        One row each; a missing key prints as an empty cell.
    columns : sequence of str or (key, header) pairs
        Which keys to show, in order, and their headers.
    floatfmt : str
        Format spec for floats; ints and strings print as they are, NaN as ``nan``.

    Returns
    -------
    str, the table with a trailing newline.
    """
    cols = [(c, c) if isinstance(c, str) else (str(c[0]), str(c[1])) for c in columns]
    if not cols:
        raise ValueError("format_table needs at least one column")

    def cell(value) -> str:
        if value is None:
            return ""
        if isinstance(value, (float, np.floating)):
            return "nan" if np.isnan(value) else format(float(value), floatfmt)
        return str(value).replace("|", "\\|")

    lines = ["| " + " | ".join(h for _, h in cols) + " |",
             "|" + "|".join("---" for _ in cols) + "|"]
    for row in rows:
        lines.append("| " + " | ".join(cell(row.get(k)) for k, _ in cols) + " |")
    return "\n".join(lines) + "\n"
