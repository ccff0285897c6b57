"""Marker trajectories: evaluate them on meshes, corrupt them like a capture would, read and write them.

A marker array is ``(F, J, 3)`` float: frame, bundle, xyz, in the dataset's units (the ICT face is in
centimetres). A missing sample (an occluded marker) is NaN in all three coordinates.

Files are NPZ (keys ``markers`` and ``names``, readable without pickle) or CSV with the header
``frame,<name>_x,<name>_y,<name>_z,...``, where an empty field or ``nan`` is missing.
"""

from __future__ import annotations

import csv
import io
import zipfile
import zlib
from pathlib import Path

import numpy as np

from lgi_gpu.atomic import write_bytes

from lgi_gpu.model import BundleLayout

__all__ = ["bundle_positions", "corrupt_markers", "read_markers", "read_markers_for", "write_markers"]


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


def read_markers(path) -> tuple[np.ndarray, tuple[str, ...]]:
    """Read marker trajectories written by :func:`write_markers` (or by hand, for CSV).

    A marker sample with any coordinate missing is treated as missing in all three.

    Parameters
    ----------
    path : str or Path
        A .npz or .csv file.

    Returns
    -------
    markers : (F, J, 3) float64 array
        NaN where missing.
    names : tuple of J str
    """
    path = Path(path)
    fmt = _format_of(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such marker file")
    if fmt == "npz":
        _check_npz_archive(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                if "markers" not in data or "names" not in data:
                    raise ValueError(f"{path}: NPZ must hold keys 'markers' and 'names', has {sorted(data.files)}")
                markers = np.asarray(data["markers"])
                names = tuple(str(n) for n in np.asarray(data["names"]).reshape(-1))
        except ValueError as exc:
            if str(path) in str(exc):
                raise
            raise ValueError(f"{path}: not a readable marker NPZ ({exc})") from None
        except (OSError, EOFError, zipfile.BadZipFile, zlib.error, KeyError) as exc:
            raise ValueError(f"{path}: not a markers file: its NPZ archive is unreadable ({type(exc).__name__}: "
                             f"{exc})") from None
        markers = _as_markers(f"{path}: markers", markers)
        if len(names) != markers.shape[1]:
            raise ValueError(f"{path}: {len(names)} names for {markers.shape[1]} markers")
    else:
        markers, names = _read_csv(path)
    if len(set(names)) != len(names):
        raise ValueError(f"{path}: marker names must be unique")
    markers = markers.copy()
    markers[np.any(np.isnan(markers), axis=2)] = np.nan
    return markers, names


def _check_npz_archive(path: Path) -> None:
    """Refuse, naming the file, what is not a ZIP archive (an NPZ is one) before numpy sees it: numpy
    would read anything else as a pickle, and an empty file as an EOFError."""
    try:
        size = path.stat().st_size
        with open(path, "rb") as stream:
            head = stream.read(4)
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the markers file ({exc.strerror or exc})") from None
    if size == 0:
        raise ValueError(f"{path}: not a markers file: it is empty (0 bytes)")
    if head not in (b"PK\x03\x04", b"PK\x05\x06") or not zipfile.is_zipfile(path):
        raise ValueError(f"{path}: not a markers file: not an NPZ archive (keys 'markers' and 'names')")


def _read_csv(path: Path) -> tuple[np.ndarray, tuple[str, ...]]:
    with open(path, newline="") as handle:
        rows = list(csv.reader(handle))
    if not rows:
        raise ValueError(f"{path}: empty marker CSV; expected a header frame,<name>_x,<name>_y,<name>_z,...")
    header = [h.strip() for h in rows[0]]
    if not header or header[0] != "frame" or (len(header) - 1) % 3 != 0 or len(header) == 1:
        raise ValueError(
            f"{path}: bad header; expected frame,<name>_x,<name>_y,<name>_z,... got {','.join(header[:7])}"
        )
    names = []
    for j in range((len(header) - 1) // 3):
        cols = header[1 + 3 * j: 4 + 3 * j]
        stem = cols[0][:-2]
        if not stem or [c for c in cols] != [f"{stem}_x", f"{stem}_y", f"{stem}_z"]:
            raise ValueError(f"{path}: bad header columns {cols}; expected <name>_x,<name>_y,<name>_z")
        names.append(stem)
    n_cols = len(header)
    data = np.empty((len(rows) - 1, n_cols - 1))
    for i, row in enumerate(rows[1:], start=2):
        if len(row) != n_cols:
            raise ValueError(f"{path}: line {i} has {len(row)} fields, the header has {n_cols}")
        try:
            int(row[0])
        except ValueError:
            raise ValueError(f"{path}: line {i}: frame {row[0]!r} is not an integer") from None
        for k, field in enumerate(row[1:]):
            field = field.strip()
            if field == "" or field.lower() == "nan":
                data[i - 2, k] = np.nan
                continue
            try:
                data[i - 2, k] = float(field)
            except ValueError:
                raise ValueError(f"{path}: line {i}, column {header[k + 1]}: {field!r} is not a number") from None
    return data.reshape(data.shape[0], -1, 3), tuple(names)


def read_markers_for(index, path) -> np.ndarray:
    """A marker file's (F, J, 3) markers in ``index``'s bundle order, validated (NaN: missing).

    A file whose names are the index's bundles in another order is reordered; other names raise
    ValueError.
    """
    from lgi_gpu.pipeline import validate_markers  # pipeline imports the stages; markers stays light

    markers, names = read_markers(path)
    bundle_names = [str(n) for n in index.bundle_names]
    names = [str(n) for n in names]
    if names and names != bundle_names:
        if sorted(names) != sorted(bundle_names):
            missing = sorted(set(bundle_names) - set(names))
            unknown = sorted(set(names) - set(bundle_names))
            raise ValueError(f"markers in {str(path)!r} do not match the index's bundles: "
                             f"missing {missing[:5]}, unknown {unknown[:5]}")
        markers = markers[:, [names.index(n) for n in bundle_names]]
    return validate_markers(markers, index.n_bundles)
