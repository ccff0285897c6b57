"""An actor's neutral from the ICT identity modes, fitted to a neutral-pose frame of markers.

The paper's dataset is per actor (section 3): captured shapes of *that* actor, as displacements from
*their* neutral. A marker set from another person is solved by fitting their neutral and moving the
dataset onto it:

* the identity model: ``neutral(c) = ict_neutral + sum_i c_i mode_i`` with ``c_i ~ N(0, 1)``; its
  bundles are linear in ``c``: ``b(c) = b0 + A c``;
* the fit: ``min_{R, t, c} |R x + t - b0 - A c|^2 / sigma^2 + |c|^2`` (ridge regression, the prior as
  the regulariser, ``sigma`` the marker noise), solved jointly for the pose and ``c`` by Gauss-Newton
  (linear in ``c``; a few steps for the rotation);
* :func:`retarget_dataset`: the dataset's displacements on the fitted neutral (kept as they are).

:func:`fit_actor_to_take` does the whole job for a marker set whose layout is not known yet: it
alternates finding the layout on the current neutral (:mod:`lgi_gpu.capture.layout_from_take`) with
fitting the neutral to those bundles.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from lgi_gpu.capture.alignment import closest_points, triangulate
from lgi_gpu.capture.layout_from_take import layout_from_points
from lgi_gpu.capture.stabilise import rigid_fit
from lgi_gpu.core.model import BundleLayout, Dataset
from lgi_gpu.datasets.ict import load_ict_face, vertex_normals

__all__ = ["ActorFit", "fit_actor_neutral", "fit_actor_to_take", "retarget_dataset"]


@dataclass(frozen=True, eq=False)
class ActorFit:
    """A fitted actor neutral.

    Attributes
    ----------
    neutral : (V, 3) float64
    coefficients : (I,) float64
        Identity coefficients (``c_i ~ N(0, 1)`` a priori).
    rotation : (3, 3) ; translation : (3,)
        Markers to the model's frame: ``rotation @ marker + translation``.
    residual : (J, 3) float64
        Aligned marker minus the fitted bundle (NaN where missing), dataset units.
    layout : BundleLayout or None
        The layout found (by :func:`fit_actor_to_take`), else the one given.
    far : tuple of (str, float)
        Markers found off the face area (by :func:`fit_actor_to_take`): name and distance in mm,
        farthest first. Their bundle is the nearest point of the face area; those on the skin
        outside the area are left out of the identity fit.
    """

    neutral: np.ndarray
    coefficients: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    residual: np.ndarray
    layout: BundleLayout | None = None
    far: tuple = ()

    def rms(self) -> float:
        present = ~np.isnan(self.residual).any(axis=1)
        return float(np.sqrt(np.mean(np.sum(self.residual[present] ** 2, axis=1))))


def _bundle_basis(layout: BundleLayout, base: np.ndarray, modes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bundles of the base neutral (J, 3) and of each mode (I, J, 3)."""
    return layout.positions(base), layout.positions(modes)


def _bundle_normals(layout: BundleLayout, vertices: np.ndarray) -> np.ndarray:
    """(J, 3) unit normals of the layout's triangles on ``vertices`` (a bundle on a vertex: the
    vertex normal)."""

    normals = vertex_normals(vertices, load_ict_face().faces)
    n = np.einsum("jc,jcd->jd", layout.barycentric, normals[layout.triangles])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def fit_actor_neutral(markers, layout: BundleLayout, *, face=None, n_modes: int | None = None,
                      noise: float = 0.05, iterations: int = 10, rigid: bool = True,
                      initial=None, tangential_weight: float = 1.0) -> ActorFit:
    """Fit the identity coefficients of the ICT face to one neutral-pose frame of markers.

    Parameters
    ----------
    markers : (J, 3) float array
        The actor's markers in a neutral pose (dataset units; NaN = missing), in any rigid frame
        when ``rigid`` (else already aligned to the ICT frame).
    layout : BundleLayout
        Where each marker sits on the ICT topology.
    face : IctFace, optional
        Defaults to :func:`lgi_gpu.datasets.ict.load_ict_face`.
    n_modes : int, optional
        Leading identity modes used (default all).
    noise : float
        Marker noise, dataset units (0.05 cm = 0.5 mm): the ridge weight is ``noise^2``, the prior
        ``c ~ N(0, 1)``. Larger trusts the generic face more.
    iterations : int
        Gauss-Newton steps (the fit is linear in the coefficients; the steps are for the pose).
    rigid : bool
        Also fit the rigid pose of the markers.
    initial : (rotation, translation), optional
    tangential_weight : float
        Weight of the residual along the surface relative to across it (1: plain distances). Below
        1 where the layout itself was found by projecting the markers onto a face that was not the
        actor's: where on the surface a marker sits is then uncertain, how far off it is is not.

    Returns
    -------
    ActorFit
    """

    face = load_ict_face() if face is None else face
    markers = np.asarray(markers, dtype=np.float64)
    if markers.shape != (layout.n_bundles, 3):
        raise ValueError(f"markers must be ({layout.n_bundles}, 3) for the layout's bundles, got {markers.shape}")
    modes = face.identities[: n_modes if n_modes is not None else face.identities.shape[0]].astype(np.float64)
    base = face.neutral.astype(np.float64)
    b0, mode_bundles = _bundle_basis(layout, base, modes)
    present = ~np.isnan(markers).any(axis=1)
    if present.sum() < 4:
        raise ValueError(f"only {int(present.sum())} markers present: an actor fit needs more")
    design = mode_bundles[:, present].reshape(len(modes), -1).T  # (3P, I)
    x = markers[present]
    rotation, translation = (np.eye(3), np.zeros(3)) if initial is None else (np.asarray(a, float) for a in initial)
    if rigid and initial is None:
        rotation, translation = rigid_fit(x, b0[present], np.ones(len(x)))
    n_modes_used = len(modes)
    # Gauss-Newton on (rotation increment w, translation t, coefficients c); the prior |c|^2 (weighed
    # against the noise) regularises c only, the pose is free. Joint, since some identity modes are
    # nearly rigid motions and an alternation between pose and shape would crawl.
    prior = np.zeros(6 + n_modes_used)
    prior[6:] = noise**2
    if not rigid:
        prior[:6] = 1e12  # pose fixed
    coefficients = np.zeros(n_modes_used)
    for _ in range(max(1, iterations)):
        moved = x @ rotation.T + translation
        residual = (moved - b0[present]).ravel() - design @ coefficients
        skew = np.zeros((len(x), 3, 3))  # d(moved)/dw = -[moved]x
        skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = moved[:, 2], -moved[:, 1], moved[:, 0]
        skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = -moved[:, 2], moved[:, 1], -moved[:, 0]
        jacobian = np.concatenate([skew.reshape(-1, 3), np.tile(np.eye(3), (len(x), 1)), -design], axis=1)
        if tangential_weight != 1.0:  # rows weighted by W^(1/2) = n n^T + sqrt(tw) (I - n n^T)
            normals = _bundle_normals(layout, base + np.tensordot(coefficients, modes, 1))[present]
            nn = normals[:, :, None] * normals[:, None, :]
            root = nn + np.sqrt(tangential_weight) * (np.eye(3) - nn)  # (P, 3, 3)
            jacobian = np.einsum("pij,pjk->pik", root, jacobian.reshape(len(x), 3, -1)).reshape(3 * len(x), -1)
            residual = np.einsum("pij,pj->pi", root, residual.reshape(-1, 3)).ravel()
        gram = jacobian.T @ jacobian + np.diag(prior)
        gradient = jacobian.T @ residual
        gradient[6:] += noise**2 * coefficients
        step = -np.linalg.solve(gram, gradient)
        omega = step[:3]
        angle = np.linalg.norm(omega)
        if angle > 0:
            k = omega / angle
            cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
            increment = np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross
        else:
            increment = np.eye(3)
        rotation = increment @ rotation
        translation = increment @ translation + step[3:6]
        coefficients = coefficients + step[6:]
        if np.abs(step).max() < 1e-10:
            break
    neutral = base + np.tensordot(coefficients, modes, 1)
    residual = np.full(markers.shape, np.nan)
    residual[present] = x @ rotation.T + translation - layout.positions(neutral)[present]
    return ActorFit(neutral=neutral, coefficients=coefficients, rotation=rotation, translation=translation,
                    residual=residual, layout=layout)


def fit_actor_to_take(points, names, *, face=None, rounds: int = 4, max_distance: float = 1.5,
                      near_distance: float = 0.3, snap_to_vertex: bool = False, tangential_weight: float = 0.01,
                      landmarks=None, **options) -> ActorFit:
    """Fit an actor's neutral and their marker layout together, from a neutral-pose frame.

    Round 1 aligns the markers to the generic ICT neutral from wherever the capture put them
    (:func:`lgi_gpu.capture.alignment.align_markers`), finds the layout on its face area (markers
    of another face are up to a centimetre off it, so no distance is refused yet) and fits the
    identity to it; each next round starts from the last pose, finds the layout again on the neutral
    fitted last and refits, leaving out of the identity fit the markers on the skin but off the
    face area (by more than ``near_distance``). Last, the layout is found once more on the fitted
    neutral: markers farther than ``near_distance`` from its face area are named (``far``), those
    farther than ``max_distance`` refused.

    Parameters
    ----------
    points : (J, 3) float array
        Dataset units, any rigid frame.
    names : sequence of J str
    face : IctFace, optional
    rounds : int
    max_distance, near_distance : float
        Dataset units (1 cm, 3 mm): see :func:`lgi_gpu.capture.layout_from_take.layout_from_points`.
    landmarks : dict of str -> int, optional
        Marker name -> ICT vertex it sits on: one more starting pose for the first alignment.
    tangential_weight : float
        See :func:`fit_actor_neutral`: the layout is found by projection, so the fit trusts the
        markers' distance across the surface more than their place along it.
    snap_to_vertex : bool
        See :func:`lgi_gpu.capture.layout_from_take.layout_from_points`.
    options
        For :func:`fit_actor_neutral` (``n_modes``, ``noise``, ...).

    Returns
    -------
    ActorFit
        ``layout`` is the marker layout on the fitted neutral (on the ICT topology).
    """

    face = load_ict_face() if face is None else face
    points = np.asarray(points, dtype=np.float64)
    neutral = face.neutral.astype(np.float64)
    region = face.narrow_face_vertex_count
    initial = None
    rounds = max(1, int(rounds))
    skin = triangulate(face.faces)
    for round_ in range(rounds):
        found = layout_from_points(points, names, neutral, face.faces, marker_region=region, max_distance=np.inf,
                                   near_distance=near_distance, initial=initial,
                                   landmarks=landmarks if initial is None else None)
        # A marker on the skin but off the face area (a forehead row above it) is left out of the
        # identity fit once the neutral is the actor's: fitted to the area's edge, it would stretch the
        # area towards itself. A marker about as far from the skin as from the area (where the identity
        # is still off) stays in.
        used = points.copy()
        if round_ > 0:
            on_skin = closest_points(found.aligned, neutral, skin)[0]
            off_area = found.distances > np.maximum(near_distance, on_skin + near_distance)
            if (~off_area).sum() >= 4:
                used[off_area] = np.nan
        fit = fit_actor_neutral(used, found.layout, face=face, initial=(found.rotation, found.translation),
                                tangential_weight=tangential_weight, **options)
        neutral, initial = fit.neutral, (fit.rotation, fit.translation)
    # The index's layout: on the fitted neutral's face area, where bundles may go.
    found = layout_from_points(points, names, neutral, face.faces, marker_region=region, max_distance=max_distance,
                               near_distance=near_distance, initial=initial, snap_to_vertex=snap_to_vertex)
    return replace(fit, layout=found.layout, far=found.far)


def retarget_dataset(dataset: Dataset, neutral) -> Dataset:
    """The dataset's shapes on another neutral of the same topology: the displacements are kept.

    The paper's dataset is per actor; this moves a generic (or another actor's) dataset onto an
    actor's fitted neutral, the usual starting point before the actor's own shapes are captured.
    """
    neutral = np.asarray(neutral)
    if neutral.shape != dataset.neutral.shape:
        raise ValueError(f"the new neutral has shape {neutral.shape}; the dataset's is {dataset.neutral.shape}")
    return Dataset(neutral=neutral.astype(dataset.neutral.dtype), faces=dataset.faces, uv=dataset.uv,
                   face_uv=dataset.face_uv, shapes=dataset.shapes, names=dataset.names, tags=dataset.tags,
                   jaw=dataset.jaw, marker_region=dataset.marker_region)
