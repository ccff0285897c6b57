"""Reading a captured take: C3D, TRC, CSV or NPZ marker trajectories, as the index's bundles.

A take's markers come out as ``(F, J, 3)`` float64 in the dataset's units (the ICT face is in
centimetres), one column per bundle in the order asked for, NaN where a sample is missing.

Formats (picked by the file suffix):

* ``.c3d`` (read with ezc3d): labels from ``POINT:LABELS`` (and ``LABELS2``...), the rate from the
  header, units from ``POINT:UNITS``. A sample is missing when it is NaN, exactly (0, 0, 0), or its
  residual is negative (the C3D convention for an invalid point).
* ``.trc`` (OpenSim / Motion Analysis): the tab-separated header gives ``DataRate`` and ``Units``;
  empty fields, and a marker at exactly (0, 0, 0), are missing.
* ``.csv``: a header ``frame,<label>_x,<label>_y,<label>_z,...`` (the project's format, see
  :mod:`lgi_gpu.io.markers`); the axis may also be upper case or joined by ``.``, ``:`` or a space, a
  ``time`` column (seconds) gives the rate, and ``# units: mm`` / ``# fps: 120`` comment lines
  before the header are read. Empty fields and ``nan`` are missing.
* ``.npz``: keys ``markers`` (F, J, 3) and ``names`` (the project's format), optionally ``fps``
  and ``units``.

Labels become bundle names through a mapping (a JSON object ``{"label": "bundle"}`` or a two-column
CSV ``label,bundle``; a label mapped to ``null`` or an empty field is ignored), else by equal name;
a ``Subject:`` prefix (Vicon) is dropped when the full label does not match. Units: those the file
states, else ``units``, else the dataset's own (CSV and NPZ are the project's formats, written in
dataset units); an explicit ``units`` overrides the file.
"""

from __future__ import annotations

import csv
import io
import json
import re
import zipfile
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from lgi_gpu.core.model import missing_markers
from lgi_gpu.io.export import write_bytes
from lgi_gpu.io.npz import NPZ_READ_ERRORS, is_npz_archive, read_error_text

__all__ = ["Take", "read_take", "read_take_for_index", "markers_to_skin", "read_mapping", "unit_scale", "check_plausible",
           "write_trc", "UNITS_IN_METRES", "MARKER_SUFFIXES", "DATASET_UNITS"]

#: The units of the embedded dataset and the ICT face.
DATASET_UNITS = "cm"

#: Length units understood, in metres.
UNITS_IN_METRES = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}
_UNIT_ALIASES = {
    "mm": "mm", "millimeter": "mm", "millimeters": "mm", "millimetre": "mm", "millimetres": "mm",
    "cm": "cm", "centimeter": "cm", "centimeters": "cm", "centimetre": "cm", "centimetres": "cm",
    "m": "m", "meter": "m", "meters": "m", "metre": "m", "metres": "m",
}
#: Labels ignored without a mapping entry: Vicon's unlabelled trajectories (``*12``) and Motive's
#: (``Unlabeled 1003``).
UNLABELLED = re.compile(r"^(\*\d+|unlabell?ed[ _]?\d*)$", re.IGNORECASE)


@dataclass(frozen=True, eq=False)
class Take:
    """Marker trajectories of one take, as the index's bundles.

    Attributes
    ----------
    markers : (F, J, 3) float64
        Bundle positions in the dataset's units; NaN where missing.
    fps : float
        Frames per second.
    source_labels : tuple of J str
        The file's label read into each bundle.
    head_motion : HeadMotion or None
        The rigid head motion removed by :func:`lgi_gpu.capture.stabilise.stabilise_take` (None if the
        take was not stabilised).
    bundle_names : tuple of J str
    units : str
        The units the file's coordinates were in (before conversion).
    path : str
    """

    markers: np.ndarray
    fps: float
    source_labels: tuple[str, ...]
    head_motion: object = None
    bundle_names: tuple[str, ...] = ()
    units: str = ""
    path: str = ""

    @property
    def n_frames(self) -> int:
        return self.markers.shape[0]

    @property
    def present(self) -> np.ndarray:
        """(F, J) bool: samples that are not missing."""
        return ~missing_markers(self.markers)


def _norm_unit(value, source: str) -> str:
    text = str(value).strip().lower()
    if text not in _UNIT_ALIASES:
        raise ValueError(f"{source}: unknown length unit {value!r}; use one of mm, cm, m")
    return _UNIT_ALIASES[text]


def unit_scale(from_units: str, to_units: str) -> float:
    """Factor turning lengths in ``from_units`` into ``to_units`` (mm, cm or m)."""
    return UNITS_IN_METRES[_norm_unit(from_units, "units")] / UNITS_IN_METRES[_norm_unit(to_units, "units")]


# ------------------------------------------------------------------------------------ the formats

def _read_c3d(path: Path) -> tuple[np.ndarray, list[str], float, str | None]:
    try:
        import ezc3d  # heavy, imported on use: loads ezc3d
    except ImportError:  # pragma: no cover - a dependency
        raise ValueError(f"{path}: reading C3D needs the ezc3d package (pip install ezc3d)") from None
    try:
        c3d = ezc3d.c3d(str(path))
    except Exception as exc:  # ezc3d raises RuntimeError / IOError on bad files
        raise ValueError(f"{path}: not a readable C3D file ({exc})") from None
    point = c3d["parameters"].get("POINT", {})
    points = np.asarray(c3d["data"]["points"], dtype=np.float64)  # (4, N, F)
    if points.ndim != 3 or points.shape[0] < 3:
        raise ValueError(f"{path}: C3D point data has shape {points.shape}, expected (4, points, frames)")
    n_points = points.shape[1]
    labels: list[str] = []
    for key in ["LABELS"] + [f"LABELS{k}" for k in range(2, 10)]:
        if key in point and len(labels) < n_points:
            labels.extend(str(label).strip() for label in point[key]["value"])
    labels = labels[:n_points]
    if len(labels) < n_points:
        labels += [f"point{k:03d}" for k in range(len(labels), n_points)]
    xyz = points[:3].transpose(2, 1, 0).copy()  # (F, N, 3)
    missing = missing_markers(xyz) | np.all(xyz == 0.0, axis=2)
    residuals = c3d["data"].get("meta_points", {}).get("residuals")
    if residuals is not None and np.size(residuals):
        residuals = np.asarray(residuals, dtype=np.float64)
        if residuals.shape[-2:] == (n_points, xyz.shape[0]):
            missing |= (residuals.reshape(-1, n_points, xyz.shape[0])[0] < 0).T
    xyz[missing] = np.nan
    rate = float(c3d["header"]["points"]["frame_rate"])
    if not rate > 0 and "RATE" in point:
        rate = float(np.asarray(point["RATE"]["value"]).ravel()[0])
    units = None
    if "UNITS" in point:
        value = [str(v).strip() for v in np.asarray(point["UNITS"]["value"]).ravel() if str(v).strip()]
        units = _norm_unit(value[0], f"{path}: POINT:UNITS") if value else None
    return xyz, labels, rate, units


def _read_export_text(path: Path, what: str) -> str:
    """The text of a capture system's export: UTF-8 (with or without a BOM), else Latin-1; newlines as ``\\n``.

    Windows exporters write labels in the system's code page; Latin-1 decodes any byte, so a file
    that is not text at all reaches the format's own check, which says what the file lacks.
    """
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ValueError(f"{path}: cannot read {what}: {exc.strerror or exc}") from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = data.decode("latin-1")
    return text.replace("\r\n", "\n").replace("\r", "\n")   # universal newlines, as read_text gives


def _read_trc(path: Path) -> tuple[np.ndarray, list[str], float | None, str | None]:
    lines = _read_export_text(path, "TRC file").splitlines()
    if len(lines) < 5 or not lines[0].startswith("PathFileType"):
        raise ValueError(f"{path}: not a TRC file (the first line must start with 'PathFileType')")
    keys = [k.strip() for k in lines[1].split("\t")]
    values = [v.strip() for v in lines[2].split("\t")]
    header = dict(zip(keys, values))
    rate = None
    for key in ("DataRate", "CameraRate"):
        try:
            rate = float(header[key])
            break
        except (KeyError, ValueError):
            continue
    units = _norm_unit(header["Units"], f"{path}: Units") if header.get("Units") else None
    names_row = lines[3].split("\t")
    if len(names_row) < 3 or names_row[0].strip().lower() not in ("frame#", "frame"):
        raise ValueError(f"{path}, line 4: expected 'Frame#<TAB>Time<TAB><marker>...', got {lines[3][:60]!r}")
    labels = [n.strip() for n in names_row[2:] if n.strip()]
    try:
        declared = int(header.get("NumMarkers", len(labels)))
    except ValueError:
        declared = len(labels)
    if declared != len(labels):
        raise ValueError(f"{path}: the header declares {declared} markers but line 4 names {len(labels)}")
    width = 2 + 3 * len(labels)
    rows = []
    for number, line in enumerate(lines[5:], start=6):
        if not line.strip():
            continue
        fields = line.split("\t")
        if len(fields) > width and any(f.strip() for f in fields[width:]):
            raise ValueError(f"{path}, line {number}: {len(fields)} fields, more than the {width} of "
                             f"{len(labels)} markers")
        fields = (fields + [""] * width)[:width]  # trailing missing markers may be left off
        row = np.full(3 * len(labels), np.nan)
        for k, field in enumerate(fields[2:]):
            field = field.strip()
            if field and field.lower() != "nan":
                try:
                    row[k] = float(field)
                except ValueError:
                    raise ValueError(f"{path}, line {number}: {field!r} is not a number") from None
        rows.append(row)
    if not rows:
        raise ValueError(f"{path}: the TRC file holds no frame")
    xyz = np.array(rows).reshape(len(rows), len(labels), 3)
    xyz[np.all(xyz == 0.0, axis=2)] = np.nan  # some exporters write an occluded marker as 0 0 0
    return xyz, labels, rate, units


_AXIS_COLUMN = re.compile(r"^(?P<label>.+?)[_.: ](?P<axis>[xyzXYZ])$")


def _read_csv(path: Path) -> tuple[np.ndarray, list[str], float | None, str | None]:
    lines = _read_export_text(path, "marker CSV").splitlines()
    meta: dict[str, str] = {}
    start = 0
    while start < len(lines) and (lines[start].startswith("#") or not lines[start].strip()):
        match = re.match(r"#\s*(\w+)\s*[:=]\s*(\S+)", lines[start])
        if match:
            meta[match.group(1).lower()] = match.group(2)
        start += 1
    try:
        rows = list(csv.reader(io.StringIO("\n".join(lines[start:]))))
    except csv.Error as exc:
        raise ValueError(f"{path}: not a marker CSV ({exc})") from None
    if not rows:
        raise ValueError(f"{path}: empty marker CSV; expected a header frame,<label>_x,<label>_y,<label>_z,...")
    header = [h.strip() for h in rows[0]]
    if not header or header[0].lower().rstrip("#") != "frame":
        raise ValueError(f"{path}: bad header; the first column must be 'frame', got {','.join(header[:4])!r}")
    time_column = None
    columns: dict[str, dict[str, int]] = {}
    for k, name in enumerate(header[1:], start=1):
        if name.lower() in ("time", "time_s", "seconds", "timestamp"):
            time_column = k
            continue
        match = _AXIS_COLUMN.match(name)
        if not match:
            raise ValueError(f"{path}: bad header column {name!r}; expected <label>_x, <label>_y, <label>_z")
        axes = columns.setdefault(match.group("label"), {})
        axis = match.group("axis").lower()
        if axis in axes:
            raise ValueError(f"{path}: column {name!r} repeats label {match.group('label')!r} axis {axis}")
        axes[axis] = k
    if not columns:
        raise ValueError(f"{path}: the header names no marker column")
    incomplete = [label for label, axes in columns.items() if len(axes) != 3]
    if incomplete:
        raise ValueError(f"{path}: labels {incomplete[:5]} lack an x, y or z column")
    labels = list(columns)
    order = np.array([[columns[label][a] for a in "xyz"] for label in labels])
    data = np.full((len(rows) - 1, len(header)), np.nan)
    for i, row in enumerate(rows[1:], start=start + 2):
        if len(row) != len(header):
            if not any(cell.strip() for cell in row):
                continue
            raise ValueError(f"{path}, line {i}: {len(row)} fields, the header has {len(header)}")
        for k, field in enumerate(row):
            field = field.strip()
            if field == "" or field.lower() == "nan":
                continue
            try:
                data[i - start - 2, k] = float(field)
            except ValueError:
                raise ValueError(f"{path}, line {i}, column {header[k]}: {field!r} is not a number") from None
    data = data[~np.all(np.isnan(data), axis=1)]
    if data.shape[0] == 0:
        raise ValueError(f"{path}: the marker CSV holds no frame")
    rate = float(meta["fps"]) if "fps" in meta else None
    if rate is None and time_column is not None:
        steps = np.diff(data[:, time_column])
        steps = steps[np.isfinite(steps) & (steps > 0)]
        rate = float(1.0 / np.median(steps)) if steps.size else None
    units = _norm_unit(meta["units"], f"{path}: '# units'") if "units" in meta else None
    return data[:, order], labels, rate, units


def _check_npz_archive(path: Path) -> None:
    """Refuse, naming the file, what is not a ZIP archive (an NPZ is one) before numpy sees it: numpy
    would read anything else as a pickle, and an empty file as an EOFError."""
    try:
        size = path.stat().st_size
        is_zip = is_npz_archive(path)
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the markers file ({exc.strerror or exc})") from None
    if size == 0:
        raise ValueError(f"{path}: not a markers file: it is empty (0 bytes)")
    if not is_zip or not zipfile.is_zipfile(path):
        raise ValueError(f"{path}: not a markers file: not an NPZ archive (keys 'markers' and 'names')")


def _read_npz(path: Path) -> tuple[np.ndarray, list[str], float | None, str | None]:
    _check_npz_archive(path)
    try:
        # Our own handle: np.load leaks the file it opened when the zip is corrupt.
        with open(path, "rb") as stream, np.load(stream, allow_pickle=False) as data:
            if "markers" not in data.files or "names" not in data.files:
                raise ValueError(f"{path}: NPZ must hold keys 'markers' and 'names', has {sorted(data.files)}")
            markers = np.asarray(data["markers"])
            labels = [str(n) for n in np.asarray(data["names"]).reshape(-1)]
            rate = float(np.asarray(data["fps"]).ravel()[0]) if "fps" in data.files else None
            units = str(np.asarray(data["units"]).ravel()[0]) if "units" in data.files else None
    except (ValueError, IndexError, TypeError) as exc:  # IndexError, TypeError: an empty or odd fps / units
        if str(path) in str(exc):
            raise
        raise ValueError(f"{path}: not a readable marker NPZ ({read_error_text(exc)})") from None
    except NPZ_READ_ERRORS as exc:
        raise ValueError(f"{path}: not a markers file: its NPZ archive is unreadable ({read_error_text(exc)})") \
            from None
    if markers.dtype.kind not in "fiu":
        raise ValueError(f"{path}: markers must be numeric, got dtype {markers.dtype}")
    if markers.ndim != 3 or markers.shape[2] != 3:
        raise ValueError(f"{path}: markers must be an (F, J, 3) array, got shape {markers.shape}")
    if len(labels) != markers.shape[1]:
        raise ValueError(f"{path}: {len(labels)} names for {markers.shape[1]} markers")
    units = _norm_unit(units, f"{path}: units") if units is not None else None
    return markers.astype(np.float64), labels, rate, units


_READERS = {".c3d": _read_c3d, ".trc": _read_trc, ".csv": _read_csv, ".npz": _read_npz}
#: The suffixes of the marker files every command reads.
MARKER_SUFFIXES = tuple(_READERS)


# ------------------------------------------------------------------------------------ the mapping

def read_mapping(path) -> dict[str, str | None]:
    """Read a label mapping: source label -> bundle name (None: ignore the label).

    JSON: ``{"label": "bundle", ...}`` or a list of ``{"label": ..., "bundle": ...}``.
    CSV: two columns ``label,bundle`` (a header row naming them is skipped); an empty bundle
    ignores the label.
    """
    path = Path(path)
    try:   # written by hand or by a script: UTF-8, as JSON is
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: cannot read marker mapping: {exc}; write it as UTF-8 text") from None
    mapping: dict[str, str | None] = {}

    def add(label, bundle, where):
        if not isinstance(label, str) or not label.strip():
            raise ValueError(f"{path}, {where}: empty or non-text label {label!r}")
        if bundle is not None and not isinstance(bundle, str):
            raise ValueError(f"{path}, {where}: bundle for {label!r} must be text or null, got {bundle!r}")
        label = label.strip()
        if label in mapping:
            raise ValueError(f"{path}, {where}: label {label!r} is mapped twice")
        bundle = bundle.strip() if bundle else None
        mapping[label] = bundle or None

    if path.suffix.lower() == ".json" or text.lstrip()[:1] in "[{":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not valid JSON: {exc}") from None
        if isinstance(data, dict):
            for label, bundle in data.items():
                add(label, bundle, f"key {label!r}")
        elif isinstance(data, list):
            for number, entry in enumerate(data, start=1):
                if not isinstance(entry, dict) or "label" not in entry:
                    raise ValueError(f"{path}, entry {number}: expected {{'label': ..., 'bundle': ...}}")
                add(entry["label"], entry.get("bundle"), f"entry {number}")
        else:
            raise ValueError(f"{path}: a mapping is a JSON object or list, got {type(data).__name__}")
    else:
        try:
            rows = list(csv.reader(io.StringIO(text)))
        except csv.Error as exc:
            raise ValueError(f"{path}: not a marker mapping CSV ({exc}); write a line 'label,bundle' per marker") \
                from None
        for number, row in enumerate(rows, start=1):
            if not row or all(not c.strip() for c in row) or row[0].lstrip().startswith("#"):
                continue
            if len(row) not in (1, 2):
                raise ValueError(f"{path}, line {number}: expected 'label,bundle', got {len(row)} fields")
            cells = [c.strip() for c in row] + [""]
            if number == 1 and cells[0].lower() in ("label", "source", "marker", "source_label") \
                    and cells[1].lower() in ("bundle", "target", "name", "bundle_name"):
                continue
            add(cells[0], cells[1], f"line {number}")
    if not mapping:
        raise ValueError(f"{path}: the marker mapping is empty")
    return mapping


def _resolve_labels(source: str, labels: list[str], bundle_names: list[str], mapping, ignore_unknown: bool,
                    allow_missing: bool) -> tuple[list[int | None], list[str]]:
    """Per bundle, the column of the file read into it (None: missing), and its label."""
    bundle_set = set(bundle_names)
    mapping = dict(mapping or {})
    bad_targets = sorted({b for b in mapping.values() if b is not None and b not in bundle_set})
    if bad_targets:
        raise ValueError(f"{source}: the mapping names bundles the index does not have: {bad_targets[:5]}")
    column_of: dict[str, int] = {}
    label_of: dict[str, str] = {}
    unknown = []
    for k, label in enumerate(labels):
        candidates = [label] + ([label.rsplit(":", 1)[1]] if ":" in label else [])
        target, known = None, False
        for candidate in candidates:
            if candidate in mapping:
                target, known = mapping[candidate], True
                break
            if candidate in bundle_set:
                target, known = candidate, True
                break
        if not known:
            if not UNLABELLED.match(label):
                unknown.append(label)
            continue
        if target is None:
            continue  # mapped to null: ignored on purpose
        if target in column_of:
            raise ValueError(f"{source}: labels {label_of[target]!r} and {label!r} both map to bundle {target!r}")
        column_of[target] = k
        label_of[target] = label
    if unknown and not ignore_unknown:
        raise ValueError(f"{source}: {len(unknown)} labels are neither bundles of the index nor in the mapping: "
                         f"{unknown[:8]}; map them in a mapping file (to null to ignore a label)")
    missing = [name for name in bundle_names if name not in column_of]
    if missing and not allow_missing:
        raise ValueError(f"{source}: {len(missing)} of the index's {len(bundle_names)} bundles have no marker in "
                         f"the take: {missing[:8]}" + ("" if mapping else "; give a mapping file if the labels differ"))
    return [column_of.get(name) for name in bundle_names], [label_of.get(name, "") for name in bundle_names]


SPREAD_FRAMES = 128


def _spread_ratio(markers: np.ndarray, reference: np.ndarray) -> float:
    """Median over frames (up to SPREAD_FRAMES of them, evenly spaced) of the markers' spread (RMS
    distance from their centroid) over the spread of the same bundles on the reference: only the
    bundles present in each frame are compared.
    markers : (F, J, 3) with NaN rows for missing samples ; reference : (J, 3)."""
    markers = markers[::max(1, -(-markers.shape[0] // SPREAD_FRAMES))]   # a check of units: evenly spaced frames suffice
    present = ~missing_markers(markers)
    counted = present.sum(axis=1) >= 3
    present, count = present[counted], present[counted].sum(axis=1)[:, None]

    def spread(points):   # (G, J, 3) per frame over its present bundles
        points = np.where(present[..., None], points, 0.0)
        centred = np.where(present[..., None], points - points.sum(axis=1, keepdims=True) / count[..., None], 0.0)
        return np.sqrt((centred ** 2).sum(axis=(1, 2)) / count[:, 0])

    below = spread(np.broadcast_to(reference, (present.shape[0],) + reference.shape))
    above = spread(markers[counted])
    values = above[below > 0] / below[below > 0]
    return float(np.median(values)) if values.size else float("nan")


#: A sample farther than this many face extents from the reference face is no marker of it.
IMPLAUSIBLE_EXTENTS = 50.0
#: Fewest markers a frame needs (and this share of the bundles) for the take to be solved.
MIN_MARKERS, MIN_MARKER_SHARE = 4, 0.1


def check_plausible(markers: np.ndarray, reference: np.ndarray, source: str, bundle_names, units: str = "") -> None:
    """Refuse a take that cannot be markers of the ``reference`` face (the bundles on the neutral): a
    sample beyond any plausible face extent (refused like an infinite one), or too few markers in
    every frame to reconstruct a face from."""
    low, high = reference.min(axis=0), reference.max(axis=0)
    centre, extent = 0.5 * (low + high), float(np.linalg.norm(high - low)) or 1.0
    present = ~missing_markers(markers)
    with np.errstate(over="ignore", invalid="ignore"):
        distance = np.linalg.norm(markers - centre, axis=2)
    implausible = present & ~(distance <= IMPLAUSIBLE_EXTENTS * extent)
    if implausible.any():
        frame, bundle = (int(v) for v in np.argwhere(implausible)[0])
        raise ValueError(
            f"{source}: {int(implausible.sum())} marker samples lie beyond any plausible face extent (first: frame "
            f"{frame}, marker {bundle_names[bundle]!r} at {np.array2string(markers[frame, bundle], precision=3)}, "
            f"{distance[frame, bundle]:.3g} {units} from a face {extent:.3g} {units} across); fix or delete those "
            "samples (NaN is a missing marker)")
    counts = present.sum(axis=1)
    need = min(len(bundle_names), max(MIN_MARKERS, int(np.ceil(MIN_MARKER_SHARE * len(bundle_names)))))
    if counts.max() < need:
        with_marker = int(present.any(axis=0).sum())
        raise ValueError(
            f"{source}: too few markers: at most {int(counts.max())} of the index's {len(bundle_names)} bundles have "
            f"a marker in any frame ({with_marker} in the whole take), and a face needs at least {need}; are the "
            "take's labels mapped to the bundles (--mapping)?")


def read_take(path, *, bundle_names=None, mapping=None, units: str | None = None, dataset_units: str = DATASET_UNITS,
              fps: float | None = None, reference=None, ignore_unknown: bool = False,
              allow_missing_bundles: bool = False) -> Take:
    """Read a take's marker trajectories as the given bundles.

    Parameters
    ----------
    path : str or path-like
        ``.c3d``, ``.trc``, ``.csv`` or ``.npz``.
    bundle_names : sequence of J str, optional
        The index's bundles, in the order wanted. Default: every labelled marker of the file, in
        the file's order, named by the mapping where it names them (for a new marker set, e.g.
        :func:`lgi_gpu.capture.layout_from_take.layout_from_take`).
    mapping : dict, str or path-like, optional
        Source label -> bundle name (None ignores the label), or a mapping file (see
        :func:`read_mapping`). Labels equal to a bundle name need no entry.
    units : {"mm", "cm", "m"}, optional
        Units of the file's coordinates; overrides what the file states. Needed for files that do
        not state them unless they are in ``dataset_units``.
    dataset_units : str
        The dataset's units (the ICT face: cm).
    fps : float, optional
        Frame rate; overrides the file's (files without one default to 30).
    reference : (J, 3) float array, optional
        The bundles on the dataset's neutral (dataset units): if given, a take whose marker spread is
        more than 3x off it is refused as being in the wrong units.
    ignore_unknown : bool
        Skip labels that are neither bundles nor in the mapping instead of refusing the file.
    allow_missing_bundles : bool
        Let bundles without a marker in the file be missing (NaN) in every frame.

    Returns
    -------
    Take

    Raises
    ------
    ValueError
        Naming the file: unknown format, unreadable or malformed file, unknown labels, bundles
        without a marker, two labels for one bundle, unknown units, no frame.
    """
    path = Path(path)
    source = str(path)
    suffix = path.suffix.lower()
    if suffix not in _READERS:
        raise ValueError(f"{source}: unknown marker file format {suffix!r}; use {', '.join(MARKER_SUFFIXES)}")
    if not path.is_file():
        raise ValueError(f"{source}: no such marker file")
    if mapping is not None and not isinstance(mapping, dict):
        mapping = read_mapping(mapping)
    xyz, labels, rate, file_units = _READERS[suffix](path)
    if xyz.shape[0] == 0:
        raise ValueError(f"{source}: the take holds no frame")
    if len(set(labels)) != len(labels):
        dupes = sorted({label for label in labels if labels.count(label) > 1})
        raise ValueError(f"{source}: labels {dupes[:5]} appear more than once")
    if bundle_names is None:
        mapped = mapping or {}
        bundle_names = []
        for label in labels:
            bare = label.rsplit(":", 1)[-1]
            key = label if label in mapped else bare
            if key in mapped:
                if mapped[key] is not None:
                    bundle_names.append(mapped[key])
            elif not UNLABELLED.match(label):
                bundle_names.append(bare if ":" in label and bare not in labels else label)
        if len(set(bundle_names)) != len(bundle_names):
            dupes = sorted({n for n in bundle_names if bundle_names.count(n) > 1})
            raise ValueError(f"{source}: markers {dupes[:5]} appear more than once (after the mapping)")
    bundle_names = [str(n) for n in bundle_names]
    columns, source_labels = _resolve_labels(source, labels, bundle_names, mapping, ignore_unknown,
                                             allow_missing_bundles)
    if units is not None:
        take_units = _norm_unit(units, source)
    elif file_units is not None:
        take_units = file_units
    elif suffix == ".c3d":
        take_units = "mm"  # the C3D default
    else:
        take_units = _norm_unit(dataset_units, "dataset_units")
    scale = unit_scale(take_units, dataset_units)
    markers = np.full((xyz.shape[0], len(bundle_names), 3), np.nan)
    for j, column in enumerate(columns):
        if column is not None:
            markers[:, j] = xyz[:, column] * scale
    markers[missing_markers(markers)] = np.nan
    infinite = np.isinf(markers).any(axis=2)
    if infinite.any():
        frame, marker = np.argwhere(infinite)[0]
        raise ValueError(f"{source}: {int(infinite.sum())} marker samples hold infinite coordinates (first: "
                         f"frame {frame}, marker {bundle_names[marker]!r}); write them as NaN, a missing marker")
    if np.isnan(markers).all():
        raise ValueError(f"{source}: every marker sample of the take is missing")
    if reference is not None:
        reference = np.asarray(reference, dtype=np.float64)
        check_plausible(markers, reference, source, bundle_names, dataset_units)
        ratio = _spread_ratio(markers, reference)
        if np.isfinite(ratio) and not 1 / 3 < ratio < 3:
            raise ValueError(f"{source}: the markers span {ratio:.3g} times the index's bundles after reading "
                             f"them as {take_units}; are the units wrong? (give the units: mm, cm or m)")
    rate = float(fps) if fps is not None else (rate if rate and rate > 0 else 30.0)
    return Take(markers=markers, fps=rate, source_labels=tuple(source_labels), bundle_names=tuple(bundle_names),
                units=take_units, path=source)


def read_take_for_index(index, path, *, mapping=None, units: str | None = None, fps: float | None = None,
                        on_skin: bool = True) -> Take:
    """A take read as an index's bundles: the reader of every command that solves or shows a take.

    Every option of :func:`read_take` that the index knows is taken from it: the bundles wanted, in
    the index's order, and their positions on its neutral, against which a take in the wrong units or
    beyond any plausible face is refused.

    Parameters
    ----------
    index : LgiIndex or an object with ``bundle_names`` (J,), ``bundle_points`` (S + 1, J, 3) and
        ``bundle_offsets`` (J, 3). Its dataset is in :data:`DATASET_UNITS`.
    path : str or path-like
        ``.c3d``, ``.trc``, ``.csv`` or ``.npz``.
    mapping, units, fps
        As for :func:`read_take`.
    on_skin : bool
        Move the markers off the marker region onto the skin point under them
        (:func:`markers_to_skin`): what the solve fits, for a take in the index's frame. False for a
        take still in its capture frame (the caller removes the head motion first, then moves them).

    Returns
    -------
    Take
        ``markers`` (F, J, 3) float64 in the index's bundle order, NaN where missing.

    Raises
    ------
    ValueError
        One line naming the file (see :func:`read_take`).
    """
    take = read_take(path, bundle_names=[str(n) for n in index.bundle_names], mapping=mapping, units=units,
                     dataset_units=DATASET_UNITS, fps=fps,
                     reference=np.asarray(index.bundle_points[0], dtype=np.float64))
    return replace(take, markers=markers_to_skin(index, take.markers, log=None)) if on_skin else take


def markers_to_skin(index, markers: np.ndarray, log=print, units_per_mm: float = 0.1) -> np.ndarray:
    """(F, J, 3) markers in the index's frame, each moved by its layout offset (``index.bundle_offsets``,
    a marker off the marker region) onto its bundle's surface point: what the solve fits. ``log`` gets
    one line naming the moved markers (None: silent). Without offsets the markers come back as given."""
    offsets = np.asarray(index.bundle_offsets, dtype=np.float64)
    moved = np.flatnonzero(np.abs(offsets).sum(axis=1) > 0)
    if not moved.size:
        return markers
    if log is not None:
        far = moved[np.argsort(-np.linalg.norm(offsets[moved], axis=1))]
        listing = ", ".join(f"{index.bundle_names[j]} {np.linalg.norm(offsets[j]) / units_per_mm:.1f} mm"
                            for j in far[:6])
        log(f"{moved.size} markers off the face area fitted at the skin point under them (their layout offsets: "
            f"{listing}{', ...' if moved.size > 6 else ''})")
    return markers - offsets[None]


def write_trc(path, markers, labels, fps: float, units: str = "mm") -> None:
    """Write marker trajectories (F, N, 3) as a TRC file (empty fields where NaN), atomically."""

    path = Path(path)
    markers = np.asarray(markers, dtype=np.float64)
    labels = [str(label) for label in labels]
    n_frames, n_markers = markers.shape[:2]
    lines = [f"PathFileType\t4\t(X/Y/Z)\t{path.name}",
             "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
             f"{fps:g}\t{fps:g}\t{n_frames}\t{n_markers}\t{units}\t{fps:g}\t1\t{n_frames}",
             "Frame#\tTime\t" + "\t\t\t".join(labels) + "\t\t",
             "\t\t" + "\t".join(f"{a}{k + 1}" for k in range(n_markers) for a in "XYZ"),
             ""]
    for f in range(n_frames):
        values = ["" if np.isnan(v) else repr(float(v)) for v in markers[f].ravel()]
        lines.append("\t".join([str(f + 1), f"{f / fps:.6f}"] + values))
    write_bytes(path, ("\n".join(lines) + "\n").encode())
