"""Reconstruction quality numbers of docs/BENCHMARK.md, in millimetres.

All inputs are in the dataset's units (the ICT face is in centimetres: ``units_per_mm=0.1``).
``region`` is the number of leading vertices that count (the dataset's ``marker_region``, the
narrow face area); ``None`` counts every vertex.
"""

from __future__ import annotations

from typing import Iterable, Mapping, Sequence

import numpy as np

from lgi_gpu.core.model import BundleLayout

__all__ = ["vertex_errors", "bundle_residual", "jitter", "triangle_normals", "folded_triangles", "fold_counts",
           "never_flipped_triangles", "motion_statistics", "dominated_vertices", "format_table"]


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
                    units_per_mm: float = 0.1) -> dict:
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
    dict with ``max`` and ``mean`` in mm (NaN when no marker is present), and ``frame_max`` (F,) the
    largest of each frame (NaN in a frame without a marker).
    """
    pred = _meshes("pred", pred, None)
    markers = np.asarray(markers, dtype=np.float64)
    if markers.shape != (pred.shape[0], layout.n_bundles, 3):
        raise ValueError(f"markers must have shape {(pred.shape[0], layout.n_bundles, 3)}, got {markers.shape}")
    present = ~np.any(np.isnan(markers), axis=2)
    if not np.any(present):
        return {"max": float("nan"), "mean": float("nan"), "frame_max": np.full(pred.shape[0], np.nan)}
    distance = np.linalg.norm(layout.positions(pred) - markers, axis=2) / units_per_mm    # (F, J), NaN where missing
    frame_max = np.where(present.any(axis=1), np.where(present, distance, -np.inf).max(axis=1), np.nan)
    return {"max": float(distance[present].max()), "mean": float(distance[present].mean()), "frame_max": frame_max}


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


def triangle_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Unnormalised triangle normals (cross product of two edges, float64).

    Parameters
    ----------
    vertices : (..., V, 3) float array
    triangles : (T, 3) int array

    Returns
    -------
    (..., T, 3) float64 array
    """
    p = np.asarray(vertices, dtype=np.float64)
    a, b, c = (p[..., triangles[:, k], :] for k in range(3))
    return np.cross(b - a, c - a)


def _triangles(triangles, n_vertices: int) -> np.ndarray:
    tris = np.asarray(triangles)
    if tris.ndim != 2 or tris.shape[1] != 3 or tris.dtype.kind not in "iu":
        raise ValueError(f"triangles must be a (T, 3) int array (split quads first: Dataset.triangles()), "
                         f"got {tris.dtype} {tris.shape}")
    if tris.size and (tris.min() < 0 or tris.max() >= n_vertices):
        raise ValueError(f"triangles index vertices outside [0, {n_vertices})")
    return tris


def folded_triangles(vertices: np.ndarray, neutral: np.ndarray, triangles: np.ndarray, *,
                     chunk: int = 64) -> np.ndarray:
    """Which triangles are folded in each frame: their normal points against the neutral's.

    A triangle of zero area on the neutral has no orientation to flip and is never folded.

    Parameters
    ----------
    vertices : (F, V, 3) float array
        Meshes.
    neutral : (V, 3) float array
        The rest mesh the orientation is judged against.
    triangles : (T, 3) int array
    chunk : int
        Frames per block (bounds the float64 temporaries).

    Returns
    -------
    (F, T) bool array
    """
    vertices = _meshes("vertices", vertices, None)
    neutral = np.asarray(neutral, dtype=np.float64)
    if neutral.shape != vertices.shape[1:]:
        raise ValueError(f"neutral must have shape {vertices.shape[1:]}, got {neutral.shape}")
    tris = _triangles(triangles, neutral.shape[0])
    rest = triangle_normals(neutral, tris)
    oriented = np.einsum("td,td->t", rest, rest) > 0
    folded = np.zeros((vertices.shape[0], tris.shape[0]), dtype=bool)
    for start in range(0, vertices.shape[0], chunk):
        normals = triangle_normals(vertices[start:start + chunk], tris)
        folded[start:start + chunk] = (np.einsum("ftd,td->ft", normals, rest) < 0) & oriented
    return folded


def fold_counts(vertices: np.ndarray, neutral: np.ndarray, triangles: np.ndarray, counted: np.ndarray) -> np.ndarray:
    """(F,) int: the triangles folded in each frame (:func:`folded_triangles`) among ``counted`` (T,)
    bool, usually :func:`never_flipped_triangles`: the folds a dataset itself never shows."""
    return folded_triangles(vertices, neutral, triangles)[:, counted].sum(axis=1)


def never_flipped_triangles(neutral: np.ndarray, displacements: np.ndarray, triangles: np.ndarray, *,
                            chunk: int = 64) -> np.ndarray:
    """The triangles that no shape of a dataset folds (:func:`folded_triangles` of every
    ``neutral + displacement``), and that have an orientation on the neutral.

    A reconstruction that folds one of these makes a fold the dataset never shows; the others
    fold in some captured shape, so folding them is not by itself a defect.

    Parameters
    ----------
    neutral : (V, 3) float array
    displacements : (S, V, 3) float array
        The dataset's shapes as displacements from ``neutral``.
    triangles : (T, 3) int array

    Returns
    -------
    (T,) bool array
    """
    neutral = np.asarray(neutral, dtype=np.float64)
    displacements = _meshes("displacements", displacements, None)
    tris = _triangles(triangles, neutral.shape[0])
    rest = triangle_normals(neutral, tris)
    stable = np.einsum("td,td->t", rest, rest) > 0
    for start in range(0, displacements.shape[0], chunk):
        shapes = neutral[None] + np.asarray(displacements[start:start + chunk], dtype=np.float64)
        stable &= ~folded_triangles(shapes, neutral, tris, chunk=chunk).any(axis=0)
    return stable


def motion_statistics(windows, *, units_per_mm: float = 0.1) -> dict[str, float]:
    """How fast points move and accelerate from frame to frame, pooled over windows.

    Each window is its own sequence of consecutive frames (no difference spans two windows). A step
    or a second difference counts only where the point is present (finite) in every frame it uses,
    so markers with occlusion gaps can be measured as they were given.

    Parameters
    ----------
    windows : (F, N, 3) float array, or a sequence of (F_i, N, 3) float arrays
        Point trajectories (mesh vertices or markers); NaN where missing.
    units_per_mm : float

    Returns
    -------
    dict with, in mm, ``mean_acceleration`` (mean norm of ``x[t+1] - 2 x[t] + x[t-1]``, mm per frame
    squared), ``max_acceleration``, ``max_step`` (the largest ``|x[t+1] - x[t]|``: the largest
    single-frame jump) and ``mean_step``; NaN where no window has enough frames.
    """
    if isinstance(windows, np.ndarray) and windows.ndim == 3:
        windows = [windows]
    total_acc, count_acc, max_acc = 0.0, 0, float("nan")
    total_step, count_step, max_step = 0.0, 0, float("nan")
    for window in windows:
        x = _meshes("window", window, None).astype(np.float64)
        if x.shape[0] >= 2:
            step = np.linalg.norm(np.diff(x, axis=0), axis=2)
            step = step[np.isfinite(step)]
            if step.size:
                total_step += float(step.sum())
                count_step += step.size
                max_step = float(np.nanmax([max_step, step.max()]))
        if x.shape[0] >= 3:
            acc = np.linalg.norm(x[2:] - 2.0 * x[1:-1] + x[:-2], axis=2)
            acc = acc[np.isfinite(acc)]
            if acc.size:
                total_acc += float(acc.sum())
                count_acc += acc.size
                max_acc = float(np.nanmax([max_acc, acc.max()]))
    scale = 1.0 / units_per_mm
    return {"mean_acceleration": total_acc / count_acc * scale if count_acc else float("nan"),
            "max_acceleration": max_acc * scale,
            "mean_step": total_step / count_step * scale if count_step else float("nan"),
            "max_step": max_step * scale}


def dominated_vertices(displacements: np.ndarray, selected, *, min_displacement: float,
                       dominance: float = 1.0) -> np.ndarray:
    """Vertices that some of the shapes move most: a region such as the eyelids, found from a rig.

    Parameters
    ----------
    displacements : (S, V, 3) float array
        The rig's shapes (e.g. the ICT expressions).
    selected : sequence of int
        Which shapes define the region (e.g. eyeBlink_L and eyeBlink_R).
    min_displacement : float
        A vertex counts only where a selected shape moves it at least this far (dataset units).
    dominance : float
        ... and at least ``dominance`` times as far as any other shape does.

    Returns
    -------
    (n,) int64 array of vertex ids, ascending
    """
    displacements = _meshes("displacements", displacements, None)
    selected = np.unique(np.asarray(selected, dtype=np.int64))
    n_shapes = displacements.shape[0]
    if selected.size == 0 or selected.min() < 0 or selected.max() >= n_shapes:
        raise ValueError(f"selected must name shapes in [0, {n_shapes}), got {selected.tolist()}")
    length = np.linalg.norm(np.asarray(displacements, dtype=np.float64), axis=2)   # (S, V)
    others = np.setdiff1d(np.arange(n_shapes), selected)
    own = length[selected].max(axis=0)
    rest = length[others].max(axis=0) if others.size else np.zeros_like(own)
    return np.flatnonzero((own >= min_displacement) & (own >= dominance * rest)).astype(np.int64)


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
