"""Datasets from folders of OBJ files, and OBJ output.

A small parser of ``v``, ``vt`` and ``f`` records is used rather than an OBJ library. trimesh 5.2
on the ICT face: ``process=False`` splits the 138 UV-seam vertices (9547 vertices for the file's
9409); adding ``maintain_order=True`` keeps the 9409 but drops the uvs (with warnings); the default
``process=True`` merges vertices and may reorder them. None keeps both the file's vertex order and
per-corner uvs. Here the file's ``v`` records are the vertices, exactly, and the per-corner uv
indices of ``f v/vt`` records are kept as ``face_uv``.

A dataset folder may hold ``face_area.json``, the face area (the dataset's ``marker_region``: where
markers go, what the index covers and renders frame): ``{"vertex_count": V, "face_area_vertices": N}``
says vertices ``[0, N)`` of the V are the face area (``lgi fit-actor --dataset-out`` writes it).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lgi_gpu.core.model import Dataset
from lgi_gpu.io.atomic import atomic_open

__all__ = ["read_obj", "load_obj_folder", "write_obj", "write_face_area", "read_face_area", "FACE_AREA_FILE"]

FACE_AREA_FILE = "face_area.json"


def write_face_area(folder, face_area_vertices: int, vertex_count: int) -> Path:
    """Write a dataset folder's ``face_area.json``: vertices ``[0, face_area_vertices)`` are the face area."""
    path = Path(folder) / FACE_AREA_FILE
    with atomic_open(path, "w", encoding="utf-8") as stream:
        json.dump({"vertex_count": int(vertex_count), "face_area_vertices": int(face_area_vertices),
                   "description": "vertices [0, face_area_vertices) are the face area: where markers go, what the "
                                  "index covers and renders frame"}, stream, indent=1)
    return path


def read_face_area(folder, vertex_count: int) -> int | None:
    """The face area of a dataset folder (``face_area.json``) as a vertex count, or None without the file.

    Raises
    ------
    ValueError
        Naming the file: unreadable, not the format, or for another vertex count than the neutral's.
    """
    path = Path(folder) / FACE_AREA_FILE
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a readable face area ({exc}); rewrite it or delete it to use every "
                         "vertex") from None
    count = data.get("face_area_vertices") if isinstance(data, dict) else None
    total = data.get("vertex_count") if isinstance(data, dict) else None
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in (count, total)):
        raise ValueError(f"{path}: expected {{\"vertex_count\": V, \"face_area_vertices\": N}} with whole numbers")
    if total != vertex_count:
        raise ValueError(f"{path}: written for {total} vertices, but neutral.obj has {vertex_count}; rewrite it or "
                         "delete it to use every vertex")
    if not 0 < count <= vertex_count:
        raise ValueError(f"{path}: face_area_vertices {count} is outside (0, {vertex_count}]")
    return count


def _resolve(raw: int, count: int, source: str, what: str) -> int:
    """A 1-based (or negative, relative) OBJ index as a 0-based one, range-checked."""
    index = raw - 1 if raw > 0 else count + raw
    if raw == 0 or not 0 <= index < count:
        raise ValueError(f"{source}: face {what} index {raw} out of range (the file has {count} {what}s)")
    return index


def read_obj(path) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """Read the ``v``, ``vt`` and ``f`` records of an OBJ file, keeping the file's vertex order.

    Faces that all have 3 (or all 4) corners are returned as they are; mixed or larger polygons
    are fan-triangulated. Normals, groups and materials are ignored.

    Parameters
    ----------
    path : str or path-like

    Returns
    -------
    vertices : (V, 3) float64
    faces : (F, 3) or (F, 4) int64, or None if the file has no ``f`` record
    uv : (U, 2) float64, or None if the file has no ``vt`` record
    face_uv : (F, 3) or (F, 4) int64 per-corner index into ``uv``, or None if the faces carry none

    Raises
    ------
    ValueError
        Naming the file: unreadable, malformed records, indices out of range, faces of which only
        some carry uv indices.
    """
    path = Path(path)
    source = str(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise ValueError(f"{source}: cannot read OBJ: {exc}") from None
    v_rows, vt_rows, f_rows = [], [], []
    for number, line in enumerate(text.splitlines(), start=1):
        if line.startswith("v "):
            v_rows.append((number, line))
        elif line.startswith("vt "):
            vt_rows.append((number, line))
        elif line.startswith("f "):
            f_rows.append((number, line))

    def floats(rows, width, what):
        out = np.empty((len(rows), width))
        for k, (number, line) in enumerate(rows):
            parts = line.split()
            try:
                out[k] = [float(p) for p in parts[1 : width + 1]]
            except ValueError:
                raise ValueError(f"{source}, line {number}: malformed {what} record {line.strip()!r}") from None
            if len(parts) < width + 1:
                raise ValueError(f"{source}, line {number}: {what} record needs {width} numbers")
        return out

    vertices = floats(v_rows, 3, "v")
    if not np.all(np.isfinite(vertices)):
        raise ValueError(f"{source}: vertex positions hold NaN or infinite values")
    uv = floats(vt_rows, 2, "vt") if vt_rows else None
    if not f_rows:
        return vertices, None, uv, None
    polys, poly_uvs = [], []
    for number, line in f_rows:
        corners = line.split()[1:]
        if len(corners) < 3:
            raise ValueError(f"{source}, line {number}: a face needs at least 3 corners")
        vi, ti = [], []
        for corner in corners:
            fields = corner.split("/")
            try:
                vi.append(_resolve(int(fields[0]), len(vertices), source, "vertex"))
                if len(fields) > 1 and fields[1]:
                    ti.append(_resolve(int(fields[1]), 0 if uv is None else len(uv), source, "uv"))
            except ValueError as exc:
                if "out of range" in str(exc):
                    raise ValueError(f"{exc} (line {number})") from None
                raise ValueError(f"{source}, line {number}: malformed face corner {corner!r}") from None
        if ti and len(ti) != len(vi):
            raise ValueError(f"{source}, line {number}: some corners of the face have uv indices, some not")
        polys.append(vi)
        poly_uvs.append(ti)
    with_uv = sum(1 for t in poly_uvs if t)
    if 0 < with_uv < len(polys):
        raise ValueError(f"{source}: {with_uv} of {len(polys)} faces carry uv indices; all or none must")
    sizes = {len(p) for p in polys}
    if sizes in ({3}, {4}):
        faces = np.array(polys, dtype=np.int64)
        face_uv = np.array(poly_uvs, dtype=np.int64) if with_uv else None
    else:  # mixed or n-gons: fan-triangulate so every face has the same corner count
        fan = lambda p: [[p[0], p[k], p[k + 1]] for k in range(1, len(p) - 1)]  # noqa: E731
        faces = np.array([t for p in polys for t in fan(p)], dtype=np.int64)
        face_uv = np.array([t for p in poly_uvs for t in fan(p)], dtype=np.int64) if with_uv else None
    return vertices, faces, uv, face_uv


def load_obj_folder(path, *, marker_region: int | None = None, progress: bool = False) -> Dataset:
    """A dataset from a folder holding ``neutral.obj`` and one OBJ per shape (same topology).

    Shape names are the file stems, in sorted order; vertex order and count are each file's, exactly
    (UV seams are kept as per-corner uv indices, not split vertices). Shape files may omit faces;
    faces they do carry must equal the neutral's.

    Parameters
    ----------
    path : str or path-like
        The folder.
    marker_region : int, optional
        Vertices ``[0, marker_region)`` may hold markers (the face area); defaults to the folder's
        ``face_area.json``, else all.
    progress : bool
        A progress bar (tqdm) over the shape files.

    Returns
    -------
    Dataset
        Shapes as displacements from the neutral. A neutral without ``vt`` records gets one (0, 0) uv
        that every corner uses.

    Raises
    ------
    ValueError
        Naming the folder or file: not a folder, empty, no ``neutral.obj``, no shape file, a shape
        with another vertex count or other faces, a face index out of range.
    """
    folder = Path(path)
    if not folder.is_dir():
        raise ValueError(f"{folder}: not a folder (expected a folder of OBJ files)")
    objs = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() == ".obj")
    if not objs:
        raise ValueError(f"{folder}: empty folder, no OBJ file (expected neutral.obj and one OBJ per shape)")
    neutral_path = next((p for p in objs if p.name == "neutral.obj"), None)
    if neutral_path is None:
        raise ValueError(f"{folder}: missing neutral.obj (found {len(objs)} other OBJ files)")
    neutral, faces, uv, face_uv = read_obj(neutral_path)
    if faces is None:
        raise ValueError(f"{neutral_path}: the neutral has no faces")
    if uv is None or face_uv is None:
        uv = np.zeros((1, 2))
        face_uv = np.zeros_like(faces)
    shape_paths = [p for p in objs if p != neutral_path]
    if not shape_paths:
        raise ValueError(f"{folder}: no shape OBJ besides neutral.obj")
    if marker_region is None:
        marker_region = read_face_area(folder, neutral.shape[0])

    shapes = np.empty((len(shape_paths), neutral.shape[0], 3))
    for k, shape_path in enumerate(tqdm(shape_paths, desc=f"reading {folder.name}", unit="OBJ", disable=not progress)):
        vertices, shape_faces, _, _ = read_obj(shape_path)
        if vertices.shape[0] != neutral.shape[0]:
            raise ValueError(f"{shape_path}: has {vertices.shape[0]} vertices but neutral.obj has "
                             f"{neutral.shape[0]}; every shape must have the neutral's topology")
        if shape_faces is not None and (shape_faces.shape != faces.shape or np.any(shape_faces != faces)):
            raise ValueError(f"{shape_path}: its faces differ from neutral.obj's; every shape must have "
                             "the neutral's topology")
        shapes[k] = vertices - neutral
    try:
        return Dataset(neutral=neutral, faces=faces, uv=uv, face_uv=face_uv, shapes=shapes,
                       names=tuple(p.stem for p in shape_paths), marker_region=marker_region)
    except ValueError as exc:
        raise ValueError(f"{folder}: {exc}") from None


def write_obj(path, vertices, faces, uv=None, face_uv=None) -> None:
    """Write a mesh as OBJ, atomically (temp file in the same folder, then ``os.replace``).

    Positions and uvs are written with enough digits to read back bit-exactly.

    Parameters
    ----------
    path : str or path-like
    vertices : (V, 3) float array
    faces : (F, 3) or (F, 4) int array, 0-based
    uv : (U, 2) float array, optional
    face_uv : (F, 3) or (F, 4) int array, optional
        Per-corner index into ``uv``; required with ``uv``.
    """
    path = Path(path)
    vertices = np.asarray(vertices)
    faces = np.asarray(faces, dtype=np.int64)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"{path}: vertices must be (V, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] < 3:
        raise ValueError(f"{path}: faces must be (F, 3) or (F, 4), got {faces.shape}")
    if faces.size and (faces.min() < 0 or faces.max() >= vertices.shape[0]):
        raise ValueError(f"{path}: face indices outside [0, {vertices.shape[0]})")
    if (uv is None) != (face_uv is None):
        raise ValueError(f"{path}: uv and face_uv go together")
    # repr is the shortest text that reads back as the same float64, so float32 input also reads
    # back bit-exactly (as the float64 holding that float32 value).
    parts = ["\n".join(f"v {x!r} {y!r} {z!r}" for x, y, z in vertices.astype(np.float64).tolist())]
    one = faces + 1
    if uv is not None:
        uv = np.asarray(uv)
        face_uv = np.asarray(face_uv, dtype=np.int64)
        if face_uv.shape != faces.shape:
            raise ValueError(f"{path}: face_uv must have the shape of faces {faces.shape}, got {face_uv.shape}")
        if face_uv.size and (face_uv.min() < 0 or face_uv.max() >= len(uv)):
            raise ValueError(f"{path}: face_uv indices outside [0, {len(uv)})")
        parts.append("\n".join(f"vt {u!r} {v!r}" for u, v in uv.astype(np.float64).tolist()))
        uv_one = face_uv + 1
        parts.append("\n".join("f " + " ".join(f"{a}/{b}" for a, b in zip(fv, ft))
                               for fv, ft in zip(one.tolist(), uv_one.tolist())))
    else:
        parts.append("\n".join("f " + " ".join(str(a) for a in fv) for fv in one.tolist()))
    text = "\n".join(p for p in parts if p) + "\n"
    with atomic_open(path, "w", encoding="utf-8") as out:
        out.write(text)
