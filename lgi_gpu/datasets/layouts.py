"""Marker ("bundle") layouts: the default one on the ICT face, and layout files.

The default layout imitates what a capture team paints on an actor: markers spread evenly over the
narrow face area, none on the eyelids (a blink would hide them and they would track the lid, not the
face) and none inside the lips (the inner lip surface disappears into the mouth and is not seen by
the cameras when the lips close). Optionally one marker more on each upper lid: then the solve sees
the lids, which no other marker does (``default_layout(eyelid_markers=True)``).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from lgi_gpu.core.model import BundleLayout
from lgi_gpu.datasets.ict import load_ict_face, vertex_normals
from lgi_gpu.io.atomic import atomic_open

__all__ = ["default_layout", "default_layout_exclusions", "load_layout", "save_layout"]

#: Markers in the default layout.
DEFAULT_MARKER_COUNT = 150
#: A vertex is on an eyelid if eyeBlink_L or eyeBlink_R moves it by more than this fraction of the
#: shape's largest displacement (5% is about 0.5 mm on the ICT face), or if it neighbours such a vertex.
EYELID_FRACTION = 0.05
#: The inner-lip landmark contour is scaled by this about its centroid, in UV, before testing which
#: vertices lie inside it, so the lip-contact line itself (and a thin band past it) is excluded too.
INNER_LIP_DILATION = 1.15


def _vertex_uv(n_vertices: int, faces: np.ndarray, face_uv: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(V, 2) one uv per vertex: the mean of a seam vertex's uvs."""
    pairs = np.unique(np.stack([faces.ravel(), face_uv.ravel()], axis=1), axis=0)
    sums = np.zeros((n_vertices, 2))
    counts = np.zeros(n_vertices)
    np.add.at(sums, pairs[:, 0], uv[pairs[:, 1]].astype(np.float64))
    np.add.at(counts, pairs[:, 0], 1.0)
    return sums / np.maximum(counts, 1.0)[:, None]


def _inside_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """(P,) bool: even-odd ray casting of 2-d ``points`` (P, 2) against a closed ``polygon`` (K, 2)."""
    x, y = points[:, 0:1], points[:, 1:2]
    ax, ay = polygon[:, 0][None], polygon[:, 1][None]
    bx, by = np.roll(polygon[:, 0], -1)[None], np.roll(polygon[:, 1], -1)[None]
    crosses = (ay > y) != (by > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = ax + (y - ay) * (bx - ax) / (by - ay)
    return (np.count_nonzero(crosses & (x < x_cross), axis=1) % 2) == 1


def _one_ring_dilate(mask: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Grow a vertex mask by every face touching it."""
    touched = np.any(mask[faces], axis=1)
    grown = mask.copy()
    grown[faces[touched].ravel()] = True
    return grown


def default_layout_exclusions(face=None) -> dict[str, np.ndarray]:
    """Where the default layout puts no marker, on the ICT topology.

    Parameters
    ----------
    face : IctFace, optional
        Defaults to the shipped ICT face.

    Returns
    -------
    dict with ``eyelid`` and ``inner_lip``, each a (V,) bool array
        ``eyelid``: moved by eyeBlink_L/R by more than ``EYELID_FRACTION`` of that shape's maximum,
        plus one ring. ``inner_lip``: inside the inner-lip landmark contour (Multi-PIE 60-67) in
        UV, scaled by ``INNER_LIP_DILATION``; the ICT mouth hole lies within it and the mesh between
        the lip-contact line and the hole is the inner lip surface, hidden when the lips close.
    """

    face = load_ict_face() if face is None else face
    eyelid = np.zeros(face.n_vertices, dtype=bool)
    for name in ("eyeBlink_L", "eyeBlink_R"):
        moved = np.linalg.norm(face.expression(name), axis=1)
        eyelid |= moved > EYELID_FRACTION * moved.max()
    eyelid = _one_ring_dilate(eyelid, face.faces)
    vuv = _vertex_uv(face.n_vertices, face.faces, face.face_uv, face.uv)
    contour = vuv[face.landmarks_68[60:68]]
    centre = contour.mean(axis=0)
    inner_lip = _inside_polygon(vuv, centre + INNER_LIP_DILATION * (contour - centre))
    return {"eyelid": eyelid, "inner_lip": inner_lip}


def _ray_hits(origins: np.ndarray, direction: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """(P,) bool: does the ray from each origin along ``direction`` hit any triangle (T, 3, 3)?

    Moller-Trumbore, vectorised over triangles, chunked over rays.
    """
    e1 = corners[:, 1] - corners[:, 0]
    e2 = corners[:, 2] - corners[:, 0]
    pvec = np.cross(direction, e2)
    det = np.einsum("td,td->t", e1, pvec)
    ok = np.abs(det) > 1e-12
    e1, e2, pvec, det, base = e1[ok], e2[ok], pvec[ok], det[ok], corners[ok, 0]
    # The direction is fixed, so u, v and t are each a dot product of (origin - base) with one
    # per-triangle vector: (tvec x e1) . d = tvec . (e1 x d) and (tvec x e1) . e2 = tvec . (e1 x e2).
    axes = np.stack([pvec, np.cross(e1, direction), np.cross(e1, e2)]) / det[None, :, None]  # (3, T, 3)
    offsets = np.einsum("ktd,td->kt", axes, base)
    hits = np.zeros(origins.shape[0], dtype=bool)
    for start in range(0, origins.shape[0], 256):
        u, v, t = (origins[start : start + 256] @ axes[k].T - offsets[k] for k in range(3))
        hits[start : start + 256] = np.any((u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-4), axis=1)
    return hits


def _seen_by_cameras(vertices: np.ndarray, normals: np.ndarray, triangles: np.ndarray,
                     test: np.ndarray) -> np.ndarray:
    """(V,) bool: a far camera (front, or 50 degrees to either side) sees the vertex face-on enough.

    Only vertices in ``test`` get the occlusion ray test (the nose and mouth, where the face is
    not convex: nostril insides); the others only need to face a camera.
    """
    seen = np.zeros(vertices.shape[0], dtype=bool)
    # Occluders of a tested vertex lie near it (the nose over its nostrils): keep the triangles
    # within 3 cm of the tested set's bounding box, which makes the test cheap.
    corners = vertices[triangles]
    if np.any(test):
        low, high = vertices[test].min(axis=0) - 3.0, vertices[test].max(axis=0) + 3.0
        near = np.all((corners.min(axis=1) <= high) & (corners.max(axis=1) >= low), axis=1)
        corners = corners[near]
    for yaw in (0.0, 50.0, -50.0):
        direction = np.array([np.sin(np.radians(yaw)), 0.0, np.cos(np.radians(yaw))])
        facing = normals @ direction > 0.3
        need = np.flatnonzero(facing & test & ~seen)
        blocked = np.zeros(vertices.shape[0], dtype=bool)
        if need.size:
            blocked[need] = _ray_hits(vertices[need] + 1e-3 * normals[need], direction, corners)
        seen |= facing & ~blocked
    return seen


def _region(p: np.ndarray, in_lips: bool, upper: bool) -> str:
    """Readable region of a neutral position (ICT frame: cm, +x is the actor's left, +y up)."""
    x, y = float(p[0]), float(p[1])
    side = "L" if x >= 0 else "R"
    if in_lips:
        return "lip_upper" if upper else "lip_lower"
    if abs(x) < 1.2 and -2.6 < y <= -1.4:  # the philtrum belongs to the upper lip
        return "lip_upper"
    if abs(x) < 1.9 and -1.4 < y < 3.2:
        return "nose"
    if y > 6.5 or (y > 4.2 and abs(x) < 1.0):
        return "forehead"
    if y > 4.2:
        return f"brow_{side}"
    if y > 1.0:
        return f"eye_{side}"
    if y < -4.6 and abs(x) < 3.2:
        return "chin"
    if abs(x) > 5.0 or y < -4.6:
        return f"jaw_{side}"
    return f"cheek_{side}"


def _farthest_vertices(points: np.ndarray, count: int, first: int) -> np.ndarray:
    min_dist = np.full(points.shape[0], np.inf)
    chosen = []
    current = first
    for _ in range(min(count, points.shape[0])):
        chosen.append(current)
        min_dist = np.minimum(min_dist, np.linalg.norm(points - points[current], axis=1))
        current = int(np.argmax(min_dist))
    return np.array(chosen, dtype=np.int64)


def default_layout(face_or_dataset=None, *, count: int = DEFAULT_MARKER_COUNT,
                   eyelid_markers: bool = False) -> BundleLayout:
    """The default marker layout on the ICT face.

    ``count`` vertices of the narrow face area, chosen by farthest-point sampling (Euclidean, on the
    neutral) from the allowed vertices, starting at the nose tip: an even spread whose minimum
    spacing is as large as the count allows (about 1 cm for 150 markers), far more than an edge, so
    no two markers share a face. Not allowed: eyelids and the inner lips (see
    :func:`default_layout_exclusions`), and vertices no camera sees (a far camera in front or 50
    degrees to a side must face the vertex within about 72 degrees, unoccluded: this removes the
    nostril insides).
    Names are a region and a number, numbered top to bottom then right to left:
    ``forehead_03``, ``cheek_L_07``, ``lip_upper_02``.

    Parameters
    ----------
    face_or_dataset : IctFace or Dataset, optional
        Whose neutral the spacing is measured on; must have the ICT topology. Defaults to the ICT face.
    count : int
        Number of markers spread over the face.
    eyelid_markers : bool
        Also one marker on each upper lid, ``eyelid_L_01`` and ``eyelid_R_01`` after the ``count``
        others (which stay as they are): the vertex that eyeBlink_L or eyeBlink_R moves most. The
        dataset's full blink closes the lid by 9 mm and moves no other marker by more than 0.27 mm.

    Returns
    -------
    BundleLayout
        Bundles exactly on vertices (``BundleLayout.from_vertices``).
    """

    ict = load_ict_face()
    target = ict if face_or_dataset is None else face_or_dataset
    neutral = np.asarray(target.neutral, dtype=np.float64)
    faces = np.asarray(target.faces)
    if neutral.shape[0] != ict.n_vertices or faces.shape != ict.faces.shape or np.any(faces != ict.faces):
        raise ValueError(
            f"default_layout needs the ICT face topology ({ict.n_vertices} vertices, "
            f"{ict.faces.shape[0]} quads); got {neutral.shape[0]} vertices and faces {faces.shape}. "
            "Load a layout file for other meshes."
        )
    region = int(getattr(target, "marker_region", None) or ict.narrow_face_vertex_count)
    region = min(region, ict.narrow_face_vertex_count)
    excluded = default_layout_exclusions(ict)
    normals = vertex_normals(neutral, ict.faces)
    allowed = ~excluded["eyelid"] & ~excluded["inner_lip"]
    allowed[region:] = False
    # Markers must be seen: ray-test the non-convex middle of the face (nose, mouth) for occlusion.
    middle = allowed & (np.abs(neutral[:, 0]) < 2.6) & (neutral[:, 1] > -5.0) & (neutral[:, 1] < 3.5)
    triangles = np.concatenate([faces[:, [0, 1, 2]], faces[:, [0, 2, 3]]])
    allowed &= _seen_by_cameras(neutral, normals, triangles, middle)
    candidates = np.flatnonzero(allowed)
    if candidates.size < count:
        raise ValueError(f"only {candidates.size} vertices may hold markers; asked for {count}")
    nose_tip = int(ict.landmarks_68[30])
    first = int(np.argmin(np.linalg.norm(neutral[candidates] - neutral[nose_tip], axis=1)))
    chosen = candidates[_farthest_vertices(neutral[candidates], int(count), first)]

    # Regions and names. Lip markers: inside the outer-lip landmark contour in UV (slightly grown).
    vuv = _vertex_uv(ict.n_vertices, ict.faces, ict.face_uv, ict.uv)
    outer = vuv[ict.landmarks_68[48:60]]
    centre = outer.mean(axis=0)
    in_lips = _inside_polygon(vuv[chosen], centre + 1.1 * (outer - centre))
    mouth_y = float(ict.neutral[ict.landmarks_68[[48, 54]], 1].mean())
    labels = [_region(ict.neutral[v], bool(lip), bool(ict.neutral[v, 1] > mouth_y))
              for v, lip in zip(chosen, in_lips)]
    order = sorted(range(len(chosen)), key=lambda i: (labels[i], -round(float(ict.neutral[chosen[i], 1]), 1),
                                                      float(ict.neutral[chosen[i], 0])))
    counters: dict[str, int] = {}
    names, vertices = [], []
    for i in order:
        counters[labels[i]] = counters.get(labels[i], 0) + 1
        names.append(f"{labels[i]}_{counters[labels[i]]:02d}")
        vertices.append(int(chosen[i]))
    if eyelid_markers:
        for side in ("L", "R"):
            moved = np.linalg.norm(ict.expression(f"eyeBlink_{side}")[:region], axis=1)
            names.append(f"eyelid_{side}_01")
            vertices.append(int(np.argmax(moved)))
    return BundleLayout.from_vertices(names, np.array(vertices, dtype=np.int64))


# --------------------------------------------------------------------------------------------------
# Layout files


def _offset_from_entry(source: str, where: str, name: str, entry) -> np.ndarray:
    """(3,) a JSON entry's optional ``"offset"`` [x, y, z] (dataset units; default zero)."""
    offset = entry.get("offset")
    if offset is None:
        return np.zeros(3)
    try:
        values = np.array([float(v) for v in offset]) if isinstance(offset, (list, tuple)) else None
    except (TypeError, ValueError):
        values = None
    if values is None or values.shape != (3,) or not np.all(np.isfinite(values)):
        raise ValueError(f"{source}, {where} ({name!r}): offset must be three finite numbers [x, y, z], "
                         f"got {offset!r}")
    return values


def _bundle_from_entry(source: str, where: str, entry, n_vertices: int | None):
    """(name, triangle (3,), barycentric (3,)) from one JSON entry or CSV row (as a dict)."""
    if not isinstance(entry, dict):
        raise ValueError(f"{source}, {where}: expected an object with 'name' and 'vertex' or "
                         f"'triangle'/'barycentric', got {type(entry).__name__}")
    name = entry.get("name")
    if not isinstance(name, str) or not name.strip():
        raise ValueError(f"{source}, {where}: missing or empty 'name'")
    name = name.strip()

    def index(value, label):
        if isinstance(value, bool):
            raise ValueError(f"{source}, {where} ({name!r}): {label} must be an integer, got {value!r}")
        try:
            number = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"{source}, {where} ({name!r}): {label} must be an integer, got {value!r}") from None
        if not np.isfinite(number) or number != int(number):
            raise ValueError(f"{source}, {where} ({name!r}): {label} must be an integer, got {value!r}")
        number = int(number)
        if number < 0 or (n_vertices is not None and number >= n_vertices):
            bound = f"[0, {n_vertices})" if n_vertices is not None else ">= 0"
            raise ValueError(f"{source}, {where} ({name!r}): {label} {number} is outside {bound}")
        return number

    if "vertex" in entry and entry["vertex"] not in (None, ""):
        vertex = index(entry["vertex"], "vertex")
        return name, np.array([vertex] * 3), np.array([1.0, 0.0, 0.0])
    triangle, bary = entry.get("triangle"), entry.get("barycentric")
    if not isinstance(triangle, (list, tuple)) or not isinstance(bary, (list, tuple)) \
            or len(triangle) != 3 or len(bary) != 3:
        raise ValueError(f"{source}, {where} ({name!r}): needs 'vertex', or 'triangle' [a, b, c] with "
                         "'barycentric' [u, v, w]")
    tri = np.array([index(v, "triangle vertex") for v in triangle])
    try:
        weights = np.array([float(b) for b in bary])
    except (TypeError, ValueError):
        raise ValueError(f"{source}, {where} ({name!r}): barycentric must be numbers, got {bary!r}") from None
    # Hand-typed coordinates (0.333, 0.333, 0.333) are accepted and renormalised; nonsense is not.
    if not np.all(np.isfinite(weights)) or np.any(weights < -1e-9) or abs(weights.sum() - 1.0) > 1e-3:
        raise ValueError(f"{source}, {where} ({name!r}): barycentric {bary!r} must be non-negative and sum to 1")
    weights = np.clip(weights, 0.0, None)
    return name, tri, weights / weights.sum()


def load_layout(path, n_vertices: int | None = None) -> BundleLayout:
    """Read a marker layout from JSON or CSV.

    JSON: a list of ``{"name": ..., "vertex": i}`` or ``{"name": ..., "triangle": [a, b, c],
    "barycentric": [u, v, w]}`` (or an object whose ``"bundles"`` holds such a list); an entry may add
    ``"offset": [x, y, z]``, the marker's place relative to its surface point (:class:`BundleLayout`).
    CSV: header ``name,vertex`` or ``name,v0,v1,v2,b0,b1,b2``.

    Parameters
    ----------
    path : str or path-like
        ``.json`` or ``.csv`` (other suffixes: sniffed from the first character).
    n_vertices : int, optional
        If given, vertex indices must be below it.

    Returns
    -------
    BundleLayout

    Raises
    ------
    ValueError
        Naming the file and the entry (JSON, 1-based) or line (CSV) at fault.
    """
    path = Path(path)
    source = str(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{source}: cannot read layout: {exc}") from None
    is_json = path.suffix.lower() == ".json" or (path.suffix.lower() != ".csv" and text.lstrip()[:1] in "[{")
    bundles = []
    if is_json:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{source}: not valid JSON: {exc}") from None
        if isinstance(data, dict) and "bundles" in data:
            data = data["bundles"]
        if not isinstance(data, list):
            raise ValueError(f"{source}: expected a JSON list of bundles, got {type(data).__name__}")
        for number, entry in enumerate(data, start=1):
            bundle = _bundle_from_entry(source, f"entry {number}", entry, n_vertices)
            bundles.append(bundle + (_offset_from_entry(source, f"entry {number}", bundle[0], entry),))
    else:
        reader = csv.reader(text.splitlines())
        header = [h.strip() for h in next(reader, [])]
        if header not in (["name", "vertex"], ["name", "v0", "v1", "v2", "b0", "b1", "b2"]):
            raise ValueError(f"{source}, line 1: header must be 'name,vertex' or 'name,v0,v1,v2,b0,b1,b2', "
                             f"got {','.join(header)!r}")
        for line, row in enumerate(reader, start=2):
            if not row or all(not cell.strip() for cell in row):
                continue
            if len(row) != len(header):
                raise ValueError(f"{source}, line {line}: expected {len(header)} fields, got {len(row)}")
            cells = [cell.strip() for cell in row]
            if len(header) == 2:
                entry = {"name": cells[0], "vertex": cells[1] or None}
                if entry["vertex"] is None:
                    raise ValueError(f"{source}, line {line} ({cells[0]!r}): empty vertex")
            else:
                entry = {"name": cells[0], "triangle": cells[1:4], "barycentric": cells[4:7]}
            bundles.append(_bundle_from_entry(source, f"line {line}", entry, n_vertices) + (np.zeros(3),))
    if not bundles:
        raise ValueError(f"{source}: the layout holds no bundle")
    try:
        return BundleLayout(tuple(b[0] for b in bundles), np.stack([b[1] for b in bundles]),
                            np.stack([b[2] for b in bundles]), np.stack([b[3] for b in bundles]))
    except ValueError as exc:
        raise ValueError(f"{source}: {exc}") from None


def save_layout(layout: BundleLayout, path) -> None:
    """Write ``layout`` as JSON (the format :func:`load_layout` reads), atomically.

    Bundles sitting on a vertex are written as ``{"name", "vertex"}``, others with their triangle
    and barycentric coordinates (full float precision); a marker off the surface adds its
    ``"offset"`` [x, y, z].
    """
    path = Path(path)
    entries = []
    for name, tri, bary, offset in zip(layout.names, layout.triangles, layout.barycentric, layout.offsets):
        corner = int(np.argmax(bary))
        if bary[corner] == 1.0:
            entries.append({"name": name, "vertex": int(tri[corner])})
        else:
            entries.append({"name": name, "triangle": [int(v) for v in tri],
                            "barycentric": [float(b) for b in bary]})
        if offset.any():
            entries[-1]["offset"] = [float(v) for v in offset]
    text = json.dumps(entries, indent=1) + "\n"
    with atomic_open(path, "w", encoding="utf-8") as out:
        out.write(text)
