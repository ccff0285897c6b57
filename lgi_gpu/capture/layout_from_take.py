"""A bundle layout from a take: where a marker set sits on the neutral mesh.

A capture team paints its own markers; the layout the index needs (triangle + barycentric
coordinates per bundle) is found from a frame of the take where the actor holds the neutral pose:
the frame is rigidly aligned to the neutral mesh (ICP: closest points on the triangle mesh and a
weighted Kabsch, the far ones trimmed), then each marker is projected onto its closest point on the
mesh (libigl's ``point_mesh_squared_distance``). A marker farther from the surface than
``max_distance`` after alignment is refused: it is not on the face (a helmet marker, a mislabel) or
the frame is not the neutral pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from lgi_gpu.model import BundleLayout

__all__ = ["LayoutFit", "closest_points", "align_to_surface", "layout_from_points", "layout_from_take"]


@dataclass(frozen=True, eq=False)
class LayoutFit:
    """A layout found from marker positions, and how the markers were aligned to the mesh.

    Attributes
    ----------
    layout : BundleLayout
    distances : (J,) float64
        Each marker's distance to the surface after alignment (dataset units).
    rotation : (3, 3) ; translation : (3,)
        The alignment: ``mesh frame = rotation @ marker + translation``.
    aligned : (J, 3) float64
        The markers in the mesh frame.
    """

    layout: BundleLayout
    distances: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    aligned: np.ndarray


def _triangles(faces: np.ndarray) -> np.ndarray:
    faces = np.asarray(faces, dtype=np.int64)
    if faces.shape[1] == 3:
        return faces
    return np.concatenate([faces[:, [0, 1, 2]], faces[:, [0, 2, 3]]])


def closest_points(points, vertices, triangles) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest surface point of each point: (distance (N,), triangle id (N,), barycentric (N, 3))."""
    import igl

    vertices = np.ascontiguousarray(vertices, dtype=np.float64)
    triangles = np.ascontiguousarray(triangles, dtype=np.int64)
    sq, tri, closest = igl.point_mesh_squared_distance(np.ascontiguousarray(points, dtype=np.float64),
                                                       vertices, triangles)
    corners = vertices[triangles[tri]]  # (N, 3, 3)
    # Barycentric coordinates of the closest point (it lies in the triangle, up to rounding).
    e0, e1, d = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0], closest - corners[:, 0]
    d00, d01, d11 = (e0 * e0).sum(1), (e0 * e1).sum(1), (e1 * e1).sum(1)
    d20, d21 = (d * e0).sum(1), (d * e1).sum(1)
    denom = np.where(np.abs(d00 * d11 - d01**2) > 0, d00 * d11 - d01**2, 1.0)
    v = (d11 * d20 - d01 * d21) / denom
    w = (d00 * d21 - d01 * d20) / denom
    bary = np.clip(np.stack([1.0 - v - w, v, w], axis=1), 0.0, None)
    bary /= bary.sum(axis=1, keepdims=True)
    return np.sqrt(sq), tri, bary


def align_to_surface(points, vertices, triangles, *, initial=None, iterations: int = 30,
                     trim: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Rigid ICP (point-to-plane) of marker positions onto a triangle mesh.

    Parameters
    ----------
    points : (J, 3) float array
        NaN rows are ignored.
    vertices, triangles : the mesh
    initial : (rotation (3, 3), translation (3,)), optional
        Starting guess; default: the identity rotation, the markers' centroid moved onto the
        centroid of their closest surface points.
    iterations : int
    trim : float
        Dataset units (0.5 cm): closest-point pairs farther than this, or than 3x the median
        distance, get a weight that falls off (Cauchy), so a few stray markers do not pull.

    Returns
    -------
    rotation (3, 3), translation (3,)
    """
    points = np.asarray(points, dtype=np.float64)
    use = ~np.isnan(points).any(axis=1)
    if use.sum() < 3:
        raise ValueError("fewer than 3 markers present: cannot align them to the mesh")
    src = points[use]
    if initial is None:
        rotation = np.eye(3)
        _, tri, bary = closest_points(src, vertices, triangles)
        target = np.einsum("nc,ncd->nd", bary, np.asarray(vertices, np.float64)[np.asarray(triangles)[tri]])
        translation = target.mean(axis=0) - src.mean(axis=0)
    else:
        rotation, translation = (np.asarray(a, dtype=np.float64) for a in initial)
    vertices = np.asarray(vertices, dtype=np.float64)
    triangles = np.asarray(triangles, dtype=np.int64)
    face_normals = np.cross(vertices[triangles[:, 1]] - vertices[triangles[:, 0]],
                            vertices[triangles[:, 2]] - vertices[triangles[:, 0]])
    face_normals /= np.maximum(np.linalg.norm(face_normals, axis=1, keepdims=True), 1e-300)
    for _ in range(iterations):
        moved = src @ rotation.T + translation
        dist, tri, bary = closest_points(moved, vertices, triangles)
        target = np.einsum("nc,ncd->nd", bary, vertices[triangles[tri]])
        scale = max(trim, 3.0 * float(np.median(dist)))
        weights = 1.0 / (1.0 + (dist / scale) ** 2)
        # Point-to-plane Gauss-Newton step (fast on a smooth surface, where point-to-point ICP
        # crawls), with a weak point-to-point term so the surface cannot slide freely.
        normals = face_normals[tri]
        rows = [np.concatenate([np.cross(moved, normals), normals], axis=1)]  # d(n.(p + w x p + t))/d(w, t)
        rhs = [np.einsum("nd,nd->n", normals, target - moved)]
        row_weights = [weights]
        for axis in range(3):
            unit = np.zeros(3)
            unit[axis] = 1.0
            rows.append(np.concatenate([np.cross(moved, unit), np.tile(unit, (len(moved), 1))], axis=1))
            rhs.append(target[:, axis] - moved[:, axis])
            row_weights.append(0.05 * weights)
        a, b, w = np.concatenate(rows), np.concatenate(rhs), np.concatenate(row_weights)
        step = np.linalg.solve((a * w[:, None]).T @ a + 1e-12 * np.eye(6), (a * w[:, None]).T @ b)
        increment = Rotation.from_rotvec(step[:3]).as_matrix()
        rotation = increment @ rotation
        translation = increment @ translation + step[3:]
        if np.abs(step).max() < 1e-9:
            break
    return rotation, translation


def layout_from_points(points, names, vertices, faces, *, marker_region: int | None = None,
                       max_distance: float = 0.3, align: bool = True, initial=None, snap_to_vertex: bool = False,
                       units_per_mm: float = 0.1) -> LayoutFit:
    """A bundle layout from markers on a neutral-pose face.

    Parameters
    ----------
    points : (J, 3) float array
        One frame of markers (a neutral pose), dataset units.
    names : sequence of J str
        The markers' labels: the bundle names.
    vertices : (V, 3) float array ; faces : (F, 3) or (F, 4) int array
        The neutral mesh (the dataset's, or an actor's fitted neutral).
    marker_region : int, optional
        Only triangles whose vertices are all below it are candidates (the narrow face).
    max_distance : float
        Dataset units (0.3 cm = 3 mm): markers farther from the surface after alignment are refused.
    align : bool
        Rigidly align the markers to the mesh first (ICP); False if they are in its frame already.
    initial : (rotation, translation), optional
        ICP starting guess.
    snap_to_vertex : bool
        Put each bundle on the nearest vertex of its triangle (like the default layout) instead of
        its exact barycentric point.
    units_per_mm : float
        For the messages.

    Returns
    -------
    LayoutFit

    Raises
    ------
    ValueError
        A marker missing in the frame, markers too far from the surface (named, with distances),
        two markers on one triangle or sharing a vertex.
    """
    points = np.asarray(points, dtype=np.float64)
    names = [str(n) for n in names]
    if points.shape != (len(names), 3):
        raise ValueError(f"points must be ({len(names)}, 3) for {len(names)} names, got {points.shape}")
    absent = [n for n, p in zip(names, points) if np.isnan(p).any()]
    if absent:
        raise ValueError(f"markers {absent[:8]} are missing in the neutral frame; pick a frame where every "
                         "marker is seen")
    vertices = np.asarray(vertices, dtype=np.float64)
    triangles = _triangles(faces)
    if marker_region is not None:
        triangles = triangles[np.all(triangles < int(marker_region), axis=1)]
    if align:
        rotation, translation = align_to_surface(points, vertices, triangles, initial=initial)
    else:
        rotation, translation = np.eye(3), np.zeros(3)
    aligned = points @ rotation.T + translation
    dist, tri, bary = closest_points(aligned, vertices, triangles)
    far = np.flatnonzero(dist > max_distance)
    if far.size:
        listing = ", ".join(f"{names[j]} {dist[j] / units_per_mm:.1f} mm" for j in far[np.argsort(-dist[far])][:8])
        raise ValueError(f"{far.size} markers are farther than {max_distance / units_per_mm:.1f} mm from the neutral "
                         f"surface after alignment: {listing}; they are not on the face, mislabelled, or the frame "
                         "is not a neutral pose")
    corners = triangles[tri]
    if snap_to_vertex:
        nearest = corners[np.arange(len(names)), np.argmax(bary, axis=1)]
        layout = BundleLayout.from_vertices(names, nearest)
    else:
        layout = BundleLayout(tuple(names), corners, bary)
    # Each bundle pins its triangle's vertices: two bundles may not share one.
    used = np.where(layout.barycentric > 0, layout.triangles, -1)
    owner: dict[int, int] = {}
    for j in range(len(names)):
        for vertex in set(used[j][used[j] >= 0].tolist()):
            if vertex in owner:
                gap = np.linalg.norm(aligned[j] - aligned[owner[vertex]]) / units_per_mm
                raise ValueError(f"markers {names[owner[vertex]]!r} and {names[j]!r} ({gap:.1f} mm apart) land on "
                                 f"the same mesh vertex {vertex}; markers closer than the mesh's edge length cannot "
                                 "both be bundles (drop one)")
            owner[vertex] = j
    return LayoutFit(layout=layout, distances=dist, rotation=rotation, translation=translation, aligned=aligned)


def layout_from_take(path_or_take, frame: int, vertices, faces, *, mapping=None, units=None,
                     dataset_units: str = "cm", **options) -> LayoutFit:
    """:func:`layout_from_points` of one frame of a take file (or a read :class:`Take`), named by its labels.

    ``mapping`` renames labels (and a label mapped to null is left out); other options as
    :func:`layout_from_points`.
    """
    from lgi_gpu.capture.takes import Take, read_take

    take = path_or_take if isinstance(path_or_take, Take) else read_take(
        path_or_take, mapping=mapping, units=units, dataset_units=dataset_units)
    if not -take.n_frames <= frame < take.n_frames:
        raise ValueError(f"{take.path}: frame {frame} is outside the take's {take.n_frames} frames")
    return layout_from_points(take.markers[frame], take.bundle_names, vertices, faces, **options)
