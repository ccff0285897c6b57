"""Dataset augmentation with in-betweens that are not linear blends (paper, section 3).

A linear blend ``(1 - t) A + t B`` of two captured shapes moves every vertex on a straight line:
where the skin rotates (the jaw opening about its hinge, a lip rolling) the chord shortens the
surface and the in-between loses volume - the "well-known linear blendshape artifacts". The paper
adds simulated in-betweens; here the in-betweens come from **as-rigid-as-possible shape
interpolation** (Alexa, Cohen-Or and Levin 2000, on triangle meshes as in Xu et al. 2005):

1. per triangle, the deformation gradient ``J`` from A to B (Sumner and Popovic's frame: two edges
   and the scaled normal), split by polar decomposition into a rotation and a stretch, ``J = R S``;
2. at time ``t`` the triangle's target map is ``R^t ((1 - t) I + t S)``: the rotation is
   interpolated along its geodesic (the rotation vector scaled by ``t``), only the stretch linearly;
3. the vertices are the least-squares fit of every triangle's edges to their targets (area
   weighted), with a weak pull to the linear blend that fixes the translation. The sparse normal
   matrix does not depend on ``t``: it is factorised once per pair (scipy's SuperLU).

At ``t = 0`` and ``t = 1`` this gives A and B exactly. libigl's ARAP (``igl.ARAP``) is an ARAP
*deformation* (handles moved, the rest ARAP-relaxed from one rest pose), not an interpolation
between two poses, so the interpolation is written here with scipy sparse.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu
from scipy.spatial.transform import Rotation

from lgi_gpu.capture.alignment import triangulate
from lgi_gpu.core.model import Dataset

__all__ = ["arap_interpolate", "linear_interpolate", "edge_length_error", "augment_dataset"]


def _frames(vertices: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per triangle the 3x3 frame [e1, e2, n / sqrt|n|] (columns) and twice the area."""
    p = vertices[triangles]
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    n = np.cross(e1, e2)
    double_area = np.linalg.norm(n, axis=1)
    n = n / np.sqrt(np.where(double_area > 0, double_area, 1.0))[:, None]
    return np.stack([e1, e2, n], axis=2), double_area


def _edge_operator(triangles: np.ndarray, n_vertices: int) -> tuple[sp.csr_matrix, np.ndarray, np.ndarray]:
    """(3T, V) edge difference operator (x_j - x_i per triangle edge) and the edges' (i, j)."""
    i = triangles[:, [0, 1, 2]].ravel()
    j = triangles[:, [1, 2, 0]].ravel()
    rows = np.arange(i.size)
    operator = sp.csr_matrix((np.concatenate([-np.ones(i.size), np.ones(i.size)]),
                              (np.concatenate([rows, rows]), np.concatenate([i, j]))), shape=(i.size, n_vertices))
    return operator, i, j


def linear_interpolate(vertices_a, vertices_b, ts) -> np.ndarray:
    """(len(ts), V, 3) linear blends ``(1 - t) A + t B``."""
    a, b = np.asarray(vertices_a, np.float64), np.asarray(vertices_b, np.float64)
    ts = np.atleast_1d(np.asarray(ts, dtype=np.float64))
    return (1.0 - ts)[:, None, None] * a[None] + ts[:, None, None] * b[None]


def arap_interpolate(vertices_a, vertices_b, faces, ts, *, anchor_weight: float = 1e-7) -> np.ndarray:
    """As-rigid-as-possible in-betweens of two poses of one mesh.

    Parameters
    ----------
    vertices_a, vertices_b : (V, 3) float arrays
        The two poses (positions, not displacements).
    faces : (F, 3) or (F, 4) int array
        Quads are split into triangles.
    ts : float or sequence of float
        Interpolation times (0: A, 1: B).
    anchor_weight : float
        Weight of the pull towards the linear blend, relative to the mean triangle's edge term;
        it only has to fix the translation.

    Returns
    -------
    (len(ts), V, 3) float64
    """
    a = np.asarray(vertices_a, dtype=np.float64)
    b = np.asarray(vertices_b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"the two poses must be (V, 3) arrays of one shape, got {a.shape} and {b.shape}")
    triangles = triangulate(faces)
    ts = np.atleast_1d(np.asarray(ts, dtype=np.float64))
    frame_a, area2 = _frames(a, triangles)
    frame_b, area2_b = _frames(b, triangles)
    good = (area2 > 1e-12 * max(area2.max(), 1e-300)) & (area2_b > 1e-12 * max(area2_b.max(), 1e-300))
    jac = np.tile(np.eye(3), (len(triangles), 1, 1))
    jac[good] = frame_b[good] @ np.linalg.inv(frame_a[good])
    u, _, vt = np.linalg.svd(jac)
    flip = np.linalg.det(u @ vt) < 0
    u[flip, :, 2] *= -1.0
    rotation = u @ vt
    stretch = np.transpose(rotation, (0, 2, 1)) @ jac
    rotvec = Rotation.from_matrix(rotation).as_rotvec()

    operator, i, j = _edge_operator(triangles, a.shape[0])
    weight = np.repeat(np.where(good, area2, 0.0) / area2[good].mean(), 3)
    normal = (operator.T @ sp.diags(weight) @ operator + anchor_weight * sp.identity(a.shape[0])).tocsc()
    solver = splu(normal)
    edges_a = (a[j] - a[i]).reshape(len(triangles), 3, 3)  # (T, edge, xyz)
    eye = np.eye(3)
    out = np.empty((len(ts), a.shape[0], 3))
    for k, t in enumerate(ts):
        rot_t = Rotation.from_rotvec(t * rotvec).as_matrix()
        target_map = rot_t @ ((1.0 - t) * eye + t * stretch)  # (T, 3, 3)
        targets = np.einsum("tij,tej->tei", target_map, edges_a).reshape(-1, 3)
        linear = (1.0 - t) * a + t * b
        rhs = operator.T @ (weight[:, None] * targets) + anchor_weight * linear
        out[k] = np.stack([solver.solve(rhs[:, d]) for d in range(3)], axis=1)
    return out


def edge_length_error(vertices, vertices_a, vertices_b, faces, t: float) -> float:
    """Mean relative deviation of an in-between's edge lengths from ``(1 - t) |e_A| + t |e_B|``.

    An in-between that neither stretches nor shrinks the surface more than its ends do scores 0; a
    linear blend through a rotation shortens the rotating edges (the chord).
    """
    triangles = triangulate(faces)
    i, j = triangles[:, [0, 1, 2]].ravel(), triangles[:, [1, 2, 0]].ravel()

    def lengths(v):
        v = np.asarray(v, dtype=np.float64)
        return np.linalg.norm(v[j] - v[i], axis=1)

    ideal = (1.0 - t) * lengths(vertices_a) + t * lengths(vertices_b)
    keep = ideal > 0
    return float(np.mean(np.abs(lengths(vertices)[keep] - ideal[keep]) / ideal[keep]))


def augment_dataset(dataset: Dataset, pairs, steps: int = 1, *, method: str = "arap") -> Dataset:
    """A dataset with in-betweens of shape pairs added.

    Parameters
    ----------
    dataset : Dataset
    pairs : sequence of (str, str)
        Shape names; ``"neutral"`` is the neutral.
    steps : int
        In-betweens per pair, at ``t = k / (steps + 1)``; named ``"<a>~<b>@<t>"``.
    method : {"arap", "linear"}

    Returns
    -------
    Dataset
        The original shapes first, then the new ones; ``jaw`` interpolated linearly, ``tags``
        true where both ends have the tag.
    """
    if method not in ("arap", "linear"):
        raise ValueError(f"augmentation method must be 'arap' or 'linear', got {method!r}")
    if int(steps) < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    names = list(dataset.names)
    neutral = np.asarray(dataset.neutral, dtype=np.float64)
    ts = np.arange(1, int(steps) + 1) / (int(steps) + 1)

    def shape(name):
        if name == "neutral":
            return np.zeros_like(neutral), None
        if name not in names:
            raise ValueError(f"no shape named {name!r} in the dataset (pairs name dataset shapes or 'neutral')")
        k = names.index(name)
        return np.asarray(dataset.shapes[k], dtype=np.float64), k

    new_shapes, new_names, new_jaw, new_tags = [], [], [], {key: [] for key in dataset.tags}
    for a_name, b_name in pairs:
        if a_name == b_name:
            raise ValueError(f"pair ({a_name!r}, {b_name!r}) has the same shape twice")
        (da, ka), (db, kb) = shape(a_name), shape(b_name)
        if method == "arap":
            frames = arap_interpolate(neutral + da, neutral + db, dataset.faces, ts)
        else:
            frames = linear_interpolate(neutral + da, neutral + db, ts)
        for t, frame in zip(ts, frames):
            new_shapes.append(frame - neutral)
            new_names.append(f"{a_name}~{b_name}@{t:.3f}")
            if dataset.jaw is not None:
                ja = np.zeros(dataset.jaw.shape[1]) if ka is None else dataset.jaw[ka]
                jb = np.zeros(dataset.jaw.shape[1]) if kb is None else dataset.jaw[kb]
                new_jaw.append((1.0 - t) * ja + t * jb)
            for key, mask in dataset.tags.items():
                new_tags[key].append((ka is None or mask[ka]) and (kb is None or mask[kb]))
    if not new_shapes:
        return dataset
    dtype = dataset.shapes.dtype
    return Dataset(
        neutral=dataset.neutral, faces=dataset.faces, uv=dataset.uv, face_uv=dataset.face_uv,
        shapes=np.concatenate([dataset.shapes, np.asarray(new_shapes).astype(dtype)]),
        names=tuple(names + new_names),
        tags={key: np.concatenate([mask, np.array(new_tags[key], dtype=bool)]) for key, mask in dataset.tags.items()},
        jaw=None if dataset.jaw is None else np.concatenate([dataset.jaw, np.array(new_jaw)]),
        marker_region=dataset.marker_region,
    )
