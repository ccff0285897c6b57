"""Marker trajectories: evaluate them on meshes, corrupt them like a capture would, write them.

A marker array is ``(F, J, 3)`` float: frame, bundle, xyz, in the dataset's units (the ICT face is in
centimetres). A missing sample (an occluded marker) is NaN in all three coordinates.

Files are written as NPZ (keys ``markers`` and ``names``, readable without pickle) or CSV with the header
``frame,<name>_x,<name>_y,<name>_z,...``, where an empty field is missing. Every command reads them, and
C3D and TRC captures, with one reader: :func:`lgi_gpu.capture.takes.read_take` (an index's bundles:
:func:`lgi_gpu.capture.takes.read_take_for_index`).
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from lgi_gpu.core.model import BundleLayout
from lgi_gpu.io.atomic import write_bytes

__all__ = ["bundle_positions", "corrupt_markers", "write_markers"]


def bundle_positions(layout: BundleLayout, vertices: np.ndarray) -> np.ndarray:
    """Clean marker positions: each bundle's surface point on each mesh.

    Parameters
    ----------
    layout : BundleLayout
        Where the J bundles sit on the mesh.
    vertices : (F, V, 3) or (V, 3) float array
        Meshes on the layout's topology.

    Returns
    -------
    (F, J, 3) or (J, 3) float64 array
    """
    return layout.positions(vertices)


def _as_markers(name: str, markers) -> np.ndarray:
    array = np.asarray(markers)
    if array.dtype.kind not in "fiu":
        raise ValueError(f"{name} must be numeric, got dtype {array.dtype}")
    if array.ndim != 3 or array.shape[2] != 3:
        raise ValueError(f"{name} must be an (F, J, 3) array, got shape {array.shape}")
    return array.astype(np.float64)


def corrupt_markers(
    clean: np.ndarray,
    *,
    noise_mm: float = 0.5,
    depth_noise_mm: float = 1.0,
    depth_axis: int = 2,
    missing_fraction: float = 0.03,
    mean_gap_frames: float = 15.0,
    seed: int = 0,
    units_per_mm: float = 0.1,
) -> np.ndarray:
    """Add capture noise and occlusion gaps to clean marker trajectories.

    Noise is independent Gaussian per axis: ``noise_mm`` standard deviation on the two image axes and
    ``depth_noise_mm`` along ``depth_axis``, because a triangulated marker is least certain along the
    camera's viewing direction. Missing samples come in runs of frames per marker (an occlusion hides
    a marker for a while, not for one random frame): gap lengths are geometric with mean
    ``mean_gap_frames`` and gaps are placed at random until exactly
    ``round(missing_fraction * F * J)`` samples are missing.

    Parameters
    ----------
    clean : (F, J, 3) float array
        Marker positions in the dataset's units. NaN entries stay NaN.
    noise_mm, depth_noise_mm : float
        Per-axis noise standard deviations, in millimetres.
    depth_axis : int
        Axis (0, 1 or 2) of the camera's depth direction.
    missing_fraction : float
        Share of (frame, marker) samples to drop, in [0, 1).
    mean_gap_frames : float
        Mean length of one occlusion, in frames (>= 1).
    seed : int
        Seed of the random generator; the same seed gives the same corruption.
    units_per_mm : float
        Dataset units per millimetre (0.1 for centimetres).

    Returns
    -------
    (F, J, 3) float64 array
        The corrupted markers, NaN where missing.
    """
    markers = _as_markers("clean markers", clean)
    if depth_axis not in (0, 1, 2):
        raise ValueError(f"depth_axis must be 0, 1 or 2, got {depth_axis}")
    if not 0.0 <= missing_fraction < 1.0:
        raise ValueError(f"missing_fraction must be in [0, 1), got {missing_fraction}")
    if mean_gap_frames < 1.0:
        raise ValueError(f"mean_gap_frames must be at least 1, got {mean_gap_frames}")
    if noise_mm < 0 or depth_noise_mm < 0 or units_per_mm <= 0:
        raise ValueError("noise levels must be non-negative and units_per_mm positive")
    rng = np.random.default_rng(seed)
    n_frames, n_markers, _ = markers.shape
    sigma = np.full(3, noise_mm * units_per_mm)
    sigma[depth_axis] = depth_noise_mm * units_per_mm
    noisy = markers + rng.standard_normal(markers.shape) * sigma
    missing = _occlusion_mask(rng, n_frames, n_markers, missing_fraction, mean_gap_frames)
    noisy[missing] = np.nan
    return noisy


def _occlusion_mask(rng, n_frames: int, n_markers: int, fraction: float, mean_gap: float) -> np.ndarray:
    """(F, J) bool: runs of missing frames per marker, exactly round(fraction * F * J) True."""
    mask = np.zeros((n_markers, n_frames), dtype=bool)  # marker-major so a run is contiguous
    target = int(round(fraction * n_frames * n_markers))
    count = 0
    # Gaps are drawn in batches; each is clipped so the total lands exactly on the target. Overlaps
    # merge into longer occlusions, as two occluders in a row would.
    p = 1.0 / mean_gap
    while count < target:
        batch = max(16, int((target - count) / mean_gap) + 1)
        lengths = rng.geometric(p, size=batch)
        markers = rng.integers(0, n_markers, size=batch)
        starts = rng.integers(0, n_frames, size=batch)
        for j, start, length in zip(markers, starts, lengths):
            run = mask[j, start:start + length]
            free = int(run.size - np.count_nonzero(run))
            if free == 0:
                continue
            if count + free > target:
                # Fill only the first free slots of this run.
                idx = np.flatnonzero(~run)[: target - count]
                run[idx] = True
                count = target
                break
            run[:] = True
            count += free
    return mask.T


# ----------------------------------------------------------------------------------------- files

def _format_of(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in (".npz", ".csv"):
        raise ValueError(f"{path}: unknown marker file format {suffix!r}; use .npz or .csv")
    return suffix[1:]


def write_markers(path, markers: np.ndarray, names) -> None:
    """Write marker trajectories to ``path`` (.npz or .csv), atomically.

    Parameters
    ----------
    path : str or Path
        Target file; its suffix picks the format.
    markers : (F, J, 3) float array
        NaN where missing.
    names : sequence of J str
        Marker names, unique; for CSV they may not contain commas, quotes or line breaks.
    """
    path = Path(path)
    fmt = _format_of(path)
    markers = _as_markers(f"{path}: markers", markers)
    names = [str(n) for n in names]
    if len(names) != markers.shape[1]:
        raise ValueError(f"{path}: {len(names)} names for {markers.shape[1]} markers")
    if len(set(names)) != len(names):
        raise ValueError(f"{path}: marker names must be unique")
    if fmt == "npz":
        buffer = io.BytesIO()
        np.savez(buffer, markers=markers, names=np.array(names, dtype=str))
        write_bytes(path, buffer.getvalue())
        return
    bad = [n for n in names if not n or any(c in n for c in ',"\r\n')]
    if bad:
        raise ValueError(f"{path}: marker names {bad[:5]} cannot be written to CSV")
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(["frame"] + [f"{n}_{a}" for n in names for a in "xyz"])
    flat = markers.reshape(markers.shape[0], -1)
    for frame, row in enumerate(flat):
        # repr-precision floats round-trip exactly; an empty field is a missing sample.
        writer.writerow([frame] + ["" if np.isnan(v) else repr(float(v)) for v in row])
    write_bytes(path, text.getvalue().encode())
