"""Rigid alignment of one frame of markers to a face mesh, from wherever the capture put them.

A capture exports markers in its own coordinates: the face may sit most of a metre from the origin,
turned any way. :func:`align_markers` finds the rigid pose that lays the markers on the mesh (the
face area, for a layout) without a starting guess:

1. **Starting poses.** The markers' centroid on the surface's centroid, their principal axes on the
   surface's, with every proper assignment of axes and signs (the 24 rotations of the octahedral
   group), and a search over rotations on top of that frame (the 60 of the icosahedral group, at
   most about 40 degrees from any rotation). Optionally the user's landmark pairs (marker ->
   vertex) give one more start by a Kabsch fit.
2. **Coarse ICP** from each start: closest surface samples (``scipy.spatial.cKDTree``), a Kabsch
   fit (``Rotation.align_vectors``) of the closest 75 % of the pairs (trimmed: a few markers off
   the face do not pull), scored by the trimmed mean distance; a few iterations from every start,
   then more from the best few.
3. **Fine ICP** from the best start, on the whole skin the markers sit on (the head: a forehead
   marker above the face area is on it too): exact closest points on the triangles (libigl), point-to-plane
   residuals with a weak point-to-point term, solved by ``scipy.optimize.least_squares`` with a
   robust (Cauchy) loss whose scale is ``robust_scale`` (1 mm): a marker a centimetre off the
   surface weighs about 1 % of one on it. Then once more on the markers within 3 mm of the surface
   alone (trimmed), so even that 1 % does not tilt the pose.

The caller judges the distances left (:class:`Alignment`); :func:`align_markers` refuses only a
pose that leaves most markers far from the surface, saying what it tried and what to check.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

__all__ = ["Alignment", "align_markers", "closest_points", "principal_frame", "starting_rotations", "refine_alignment",
           "triangulate"]

#: Share of the marker-surface pairs the coarse ICP fits and scores (the rest may be off the face).
TRIM_SHARE = 0.75
#: Coarse ICP iterations from every starting pose, then from the best few (``KEEP_STARTS``).
SCREEN_ITERATIONS, COARSE_ITERATIONS, KEEP_STARTS = 4, 16, 6
#: A pose whose median marker distance exceeds this (dataset units, 1.5 cm) is refused.
MEDIAN_LIMIT = 1.5


def triangulate(faces: np.ndarray) -> np.ndarray:
    """(T, 3) triangles of a triangle or quad mesh's faces (each quad split along its 0-2 diagonal)."""
    faces = np.asarray(faces, dtype=np.int64)
    if faces.shape[1] == 3:
        return faces
    return np.concatenate([faces[:, [0, 1, 2]], faces[:, [0, 2, 3]]])


def closest_points(points, vertices, triangles) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest surface point of each point: (distance (N,), triangle id (N,), barycentric (N, 3))."""
    import igl  # heavy, imported on use: loads libigl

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


@dataclass(frozen=True, eq=False)
class Alignment:
    """A rigid pose of markers on a mesh: ``mesh frame = rotation @ marker + translation``.

    Attributes
    ----------
    rotation : (3, 3) float64
    translation : (3,) float64
    distances : (J,) float64
        Each marker's distance to the skin (the fine ICP's surface) after alignment (NaN where
        missing), dataset units.
    start : str
        Which starting pose won ("principal axes", "rotation search", "landmarks", "given").
    n_starts : int
        Starting poses tried.
    """

    rotation: np.ndarray
    translation: np.ndarray
    distances: np.ndarray
    start: str
    n_starts: int

    def apply(self, points) -> np.ndarray:
        """(..., 3) marker positions in the mesh frame."""
        return np.asarray(points, dtype=np.float64) @ self.rotation.T + self.translation


def principal_frame(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroid (3,) and principal axes (3, 3) of (N, 3) points: columns by falling variance, a proper
    rotation (determinant +1)."""
    points = np.asarray(points, dtype=np.float64)
    centroid = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - centroid, full_matrices=False)
    axes = vt.T
    if np.linalg.det(axes) < 0:
        axes[:, 2] = -axes[:, 2]
    return centroid, axes


def starting_rotations(marker_axes: np.ndarray, surface_axes: np.ndarray) -> list[tuple[str, np.ndarray]]:
    """Rotations taking the markers' principal frame onto the surface's: the 24 proper axis
    assignments (sign and order ambiguities of principal axes), then the 60 rotations of the
    icosahedral group about that frame (a search over rotations)."""
    starts = []
    for group, label in (("O", "principal axes"), ("I", "rotation search")):
        for g in Rotation.create_group(group).as_matrix():
            starts.append((label, surface_axes @ g @ marker_axes.T))
    return starts


def _kabsch(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    cs, ct = source.mean(axis=0), target.mean(axis=0)
    rotation, _ = Rotation.align_vectors(target - ct, source - cs)
    r = rotation.as_matrix()
    return r, ct - r @ cs


def _trimmed(distances: np.ndarray) -> np.ndarray:
    keep = max(3, int(np.ceil(TRIM_SHARE * len(distances))))
    return np.argsort(distances)[:keep]


def _coarse_icp(points, tree, samples, rotation, translation, iterations):
    for _ in range(iterations):
        distances, nearest = tree.query(points @ rotation.T + translation)
        keep = _trimmed(distances)
        rotation, translation = _kabsch(points[keep], samples[nearest[keep]])
    distances, _ = tree.query(points @ rotation.T + translation)
    return rotation, translation, float(distances[_trimmed(distances)].mean())


def _surface_samples(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """The used vertices and the triangle centroids: dense enough for the coarse ICP."""
    return np.concatenate([vertices[np.unique(triangles)], vertices[triangles].mean(axis=1)])


def refine_alignment(points, vertices, triangles, rotation, translation, *, robust_scale: float = 0.1,
                     iterations: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """Fine ICP: point-to-plane with a weak point-to-point term, robust loss, from a pose.

    Parameters
    ----------
    points : (N, 3) float array
        Present markers only.
    vertices : (V, 3) ; triangles : (T, 3) int
        The mesh.
    rotation : (3, 3) ; translation : (3,)
        Starting pose.
    robust_scale : float
        Dataset units: ``least_squares``' ``f_scale``; residuals beyond it grow only linearly.
    iterations : int
        Closest-point updates.

    Returns
    -------
    rotation (3, 3), translation (3,)
    """

    points = np.asarray(points, dtype=np.float64)
    normals = np.cross(vertices[triangles[:, 1]] - vertices[triangles[:, 0]],
                       vertices[triangles[:, 2]] - vertices[triangles[:, 0]])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
    # Point-to-point weight: enough to stop the markers sliding along a flat patch, small enough that
    # point-to-plane sets the pose (it converges where point-to-point crawls on a smooth surface).
    along = np.sqrt(0.05)
    pose = np.concatenate([Rotation.from_matrix(rotation).as_rotvec(), translation])
    for _ in range(max(1, iterations)):
        moved = points @ Rotation.from_rotvec(pose[:3]).as_matrix().T + pose[3:]
        _, tri, bary = closest_points(moved, vertices, triangles)
        target = np.einsum("nc,ncd->nd", bary, vertices[triangles[tri]])
        n = normals[tri]

        def residuals(x, target=target, n=n):
            p = points @ Rotation.from_rotvec(x[:3]).as_matrix().T + x[3:]
            gap = p - target
            return np.concatenate([np.einsum("nd,nd->n", n, gap), along * gap.ravel()])

        new = least_squares(residuals, pose, loss="cauchy", f_scale=robust_scale, x_scale="jac").x
        step = np.abs(new - pose).max()
        pose = new
        if step < 1e-9:
            break
    return Rotation.from_rotvec(pose[:3]).as_matrix(), pose[3:].copy()


def align_markers(points, vertices, triangles, *, skin_triangles=None, names=None, initial=None, landmarks=None,
                  robust_scale: float = 0.1, inlier_distance: float = 0.3,
                  units_per_mm: float = 0.1) -> Alignment:
    """Rigidly align one frame of markers to a mesh, from any starting pose.

    Parameters
    ----------
    points : (J, 3) float array
        Markers, dataset units, in any rigid frame; NaN rows (missing markers) are left out.
    vertices : (V, 3) float array ; triangles : (T, 3) int array
        The mesh the pose is searched on (for a layout: the face area's triangles).
    skin_triangles : (T', 3) int array, optional
        The whole skin the markers sit on (the head), for the fine ICP: markers off the face area
        (a forehead row) then lie on the surface too and place the pose instead of biasing it.
        Default: ``triangles``.
    names : sequence of J str, optional
        For the messages.
    initial : (rotation (3, 3), translation (3,)), optional
        A known pose: only the fine ICP runs from it (no search).
    landmarks : dict of int -> int, optional
        Marker row -> mesh vertex it sits on: one more starting pose, by a Kabsch fit (at least 3).
    robust_scale : float
        Dataset units (0.1 cm = 1 mm, a few times a marker's noise): residual scale of the robust loss.
    inlier_distance : float
        Dataset units (0.3 cm = 3 mm): after the robust fit, the pose is refitted on the markers
        this close to the surface (when they are at least half), so the far ones do not bias it.
    units_per_mm : float
        For the messages.

    Returns
    -------
    Alignment

    Raises
    ------
    ValueError
        Fewer than 3 markers present, bad landmarks, or no pose that lays most markers on the surface
        (saying what was tried and what to check).
    """
    points = np.asarray(points, dtype=np.float64)
    vertices = np.asarray(vertices, dtype=np.float64)
    triangles = np.asarray(triangles, dtype=np.int64)
    names = [str(n) for n in names] if names is not None else [f"marker {j}" for j in range(len(points))]
    use = ~np.isnan(points).any(axis=1)
    if use.sum() < 3:
        raise ValueError(f"only {int(use.sum())} markers present in the frame: aligning them to the mesh needs 3")
    src = points[use]
    if initial is not None:
        rotation, translation = (np.asarray(a, dtype=np.float64) for a in initial)
        start, n_starts = "given", 1
    else:
        samples = _surface_samples(vertices, triangles)
        tree = cKDTree(samples)
        marker_centroid, marker_axes = principal_frame(src)
        surface_centroid, surface_axes = principal_frame(samples)
        starts = starting_rotations(marker_axes, surface_axes)
        poses = [(label, r, surface_centroid - r @ marker_centroid) for label, r in starts]
        if landmarks:
            poses.insert(0, ("landmarks", *_landmark_pose(points, vertices, landmarks, names)))
        screened = [(label, *_coarse_icp(src, tree, samples, r, t, SCREEN_ITERATIONS)) for label, r, t in poses]
        screened.sort(key=lambda entry: entry[3])
        finished = [(label, *_coarse_icp(src, tree, samples, r, t, COARSE_ITERATIONS))
                    for label, r, t, _ in screened[:KEEP_STARTS]]
        start, rotation, translation, _ = min(finished, key=lambda entry: entry[3])
        n_starts = len(poses)

    skin = triangles if skin_triangles is None else np.asarray(skin_triangles, dtype=np.int64)
    rotation, translation = refine_alignment(src, vertices, skin, rotation, translation, robust_scale=robust_scale)
    # Even down-weighted, markers well off the surface (a helmet marker, one off the skin) bias the
    # pose a little: refit on the markers near the surface alone, when most of them are.
    near = closest_points(src @ rotation.T + translation, vertices, skin)[0] <= inlier_distance
    if near.sum() >= max(3, 0.5 * len(src)) and not near.all():
        rotation, translation = refine_alignment(src[near], vertices, skin, rotation, translation,
                                                 robust_scale=robust_scale)
    distances = np.full(len(points), np.nan)
    distances[use] = closest_points(src @ rotation.T + translation, vertices, skin)[0]
    median = float(np.median(distances[use]))
    if median > MEDIAN_LIMIT:
        tried = ("the pose given" if initial is not None else
                 f"{n_starts} starting poses (centroid and principal axes with every axis order and sign, a "
                 f"search over rotations{', the landmarks' if landmarks else ''}), each refined by robust ICP")
        raise ValueError(
            f"cannot lay the {int(use.sum())} markers on the face: after trying {tried}, the best pose leaves "
            f"half the markers more than {median / units_per_mm:.0f} mm from the surface; check the units "
            "(--units mm|cm|m), that --frame is a neutral pose with the markers on the face, and the labels; "
            "or give landmark pairs (--landmarks)")
    return Alignment(rotation=rotation, translation=translation, distances=distances, start=start,
                     n_starts=n_starts)


def _landmark_pose(points, vertices, landmarks, names) -> tuple[np.ndarray, np.ndarray]:
    rows = [int(j) for j in landmarks]
    targets = [int(v) for v in landmarks.values()]
    if len(rows) < 3:
        raise ValueError(f"{len(rows)} landmark pairs given: a pose needs at least 3 (marker, vertex) pairs")
    bad = [v for v in targets if not 0 <= v < len(vertices)]
    if bad:
        raise ValueError(f"landmark vertices {bad[:5]} are outside the mesh's {len(vertices)} vertices")
    missing = [names[j] for j in rows if np.isnan(points[j]).any()]
    if missing:
        raise ValueError(f"landmark markers {missing[:5]} are missing in the frame; pick others or another frame")
    return _kabsch(points[rows], vertices[targets])
