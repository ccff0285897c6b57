"""Head stabilisation: remove the rigid head motion from a take's markers.

The dataset's shapes are stabilised (paper, section 3: each captured shape is stored relative to the
cranium), so a take must be too before it is indexed. Each frame's markers are rigidly aligned to
the bundles on the neutral, using the markers that move least with expression (nose bridge,
forehead, temples) and weighting each by how non-rigid it is (paper, section 7: "rigidly aligned to
the neutral mesh using ... the bundles on the nose bridge, forehead, and the cheeks with varying
weights based on the amount of non-rigid motion in those regions").

How non-rigid a marker is comes from the dataset itself: the spread of its bundle's point cloud
(the RMS distance of the bundle over all shapes from its neutral position). A bundle that no shape
moves is skull-fixed; one that every expression drags (lips, chin) is useless for stabilisation.

Per frame: weighted Kabsch (Umeyama without scale) of the present stable markers onto their neutral
positions, with weights ``1 / (spread^2 + floor^2)``, re-weighted a few times with a Cauchy function
of the residual so that a marker pushed by an expression (a brow raise on the forehead), or a bad
sample, counts less.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial.transform import Rotation

from lgi_gpu.core.model import missing_markers

__all__ = ["HeadMotion", "bundle_spread", "spread_from_dataset", "stable_weights", "rigid_fit", "stabilise_markers", "stabilise_take"]


@dataclass(frozen=True, eq=False)
class HeadMotion:
    """The rigid head motion found in each frame of a take.

    The head pose maps the stabilised (dataset) frame to the capture frame:
    ``captured = rotations[f] @ stabilised + translations[f]``.

    Attributes
    ----------
    rotations : (F, 3, 3) float64
    translations : (F, 3) float64
        Dataset units.
    rotation_degrees : (F,) float64
        Angle of each rotation.
    rms : (F,) float64
        Weighted RMS distance of the stabilisation markers to their neutral positions after
        alignment (dataset units): how rigid the frame's stable markers were.
    valid : (F,) bool
        Frames with at least 3 stabilisation markers present; the others take the nearest valid
        frame's pose.
    weights : (J,) float64
        Each bundle's stabilisation weight (0: not used).
    centre : (3,) float64
        The face's centre in the stabilised frame (the neutral bundles' centroid): where the head's
        own motion is measured, so a rotation about a far capture origin does not read as translation.
    """

    rotations: np.ndarray
    translations: np.ndarray
    rotation_degrees: np.ndarray
    rms: np.ndarray
    valid: np.ndarray
    weights: np.ndarray
    centre: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def n_frames(self) -> int:
        return self.rotations.shape[0]

    def translation_norm(self) -> np.ndarray:
        return np.linalg.norm(self.translations, axis=1)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Stabilised -> captured, for (F, N, 3) points (e.g. solved vertices back into the capture)."""
        return np.einsum("fij,fnj->fni", self.rotations, points) + self.translations[:, None]

    def remove(self, points: np.ndarray) -> np.ndarray:
        """Captured -> stabilised, for (F, N, 3) points."""
        return np.einsum("fji,fnj->fni", self.rotations, points - self.translations[:, None])

    def usd_transforms(self) -> np.ndarray:
        """(F, 4, 4) head poses in USD's row-vector convention (``[p, 1] @ T``)."""
        out = np.tile(np.eye(4), (self.n_frames, 1, 1))
        out[:, :3, :3] = self.rotations.transpose(0, 2, 1)
        out[:, 3, :3] = self.translations
        return out

    def median_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The take's typical head pose: the mean rotation (``scipy`` ``Rotation.mean``) of the valid
        frames and the per-axis median of their translations; (3, 3), (3,)."""

        frames = self.valid if self.valid.any() else np.ones(self.n_frames, dtype=bool)
        return (Rotation.from_matrix(self.rotations[frames]).mean().as_matrix(),
                np.median(self.translations[frames], axis=0))

    def relative_motion(self) -> tuple[np.ndarray, np.ndarray]:
        """Each frame's head motion from the median pose: rotation angle (F,) in degrees and the
        displacement (F,) of the face's centre, dataset units."""
        rotation, translation = self.median_pose()
        relative = np.einsum("fij,kj->fik", self.rotations, rotation)  # R_f R_median^T
        centre_path = self.rotations @ self.centre + self.translations
        return _angle_degrees(relative), np.linalg.norm(centre_path - (rotation @ self.centre + translation), axis=1)

    def summary(self, units_per_mm: float = 0.1) -> str:
        """What was removed, in one line: the head's own motion within the take (from its median pose,
        at the face's centre), then where the capture frame put the face."""

        degrees, moved = self.relative_motion()
        moved = moved / units_per_mm
        rotation, translation = self.median_pose()
        offset = np.linalg.norm(rotation @ self.centre + translation - self.centre) / units_per_mm
        turn = np.degrees(np.linalg.norm(Rotation.from_matrix(rotation).as_rotvec()))
        return (f"head motion removed: the head moves up to {moved.max():.1f} mm (mean {moved.mean():.1f}) and "
                f"{degrees.max():.2f} deg (mean {degrees.mean():.2f}) from its median pose; the capture frame puts "
                f"the face {offset:.0f} mm and {turn:.0f} deg from the dataset's; stable-marker RMS after alignment mean "
                f"{self.rms[self.valid].mean() / units_per_mm if self.valid.any() else float('nan'):.2f} mm"
                + (f"; {int((~self.valid).sum())} frames without 3 stable markers took a neighbour's pose"
                   if not self.valid.all() else ""))


def bundle_spread(bundle_points: np.ndarray) -> np.ndarray:
    """How far each bundle moves over the dataset: RMS distance of its cloud from the neutral point.

    Parameters
    ----------
    bundle_points : (S + 1, J, 3) float array
        Every bundle on every shape, row 0 the neutral (``LgiIndex.bundle_points``; for a dataset,
        ``layout.positions(neutral + shapes)`` with the neutral prepended).

    Returns
    -------
    (J,) float64, dataset units
    """
    points = np.asarray(bundle_points, dtype=np.float64)
    return np.sqrt(np.mean(np.sum((points[1:] - points[0]) ** 2, axis=2), axis=0))


def spread_from_dataset(dataset, layout) -> np.ndarray:
    """:func:`bundle_spread` of a dataset's shapes at a layout's bundles."""
    neutral = np.asarray(dataset.neutral, dtype=np.float64)
    shapes = neutral[None] + np.asarray(dataset.shapes, dtype=np.float64)
    return bundle_spread(np.concatenate([layout.positions(neutral)[None], layout.positions(shapes)]))


def stable_weights(spread: np.ndarray, *, fraction: float = 0.3, min_count: int = 6,
                   floor: float = 0.05) -> np.ndarray:
    """Stabilisation weight of each bundle: ``1 / (spread^2 + floor^2)`` on the least moving ones.

    Parameters
    ----------
    spread : (J,) float array
        From :func:`bundle_spread`.
    fraction : float
        Share of the bundles used (the least moving), at least ``min_count``.
    floor : float
        Dataset units (0.05 cm = 0.5 mm, about a marker's noise): below it, moving less does not make
        a marker more trustworthy.

    Returns
    -------
    (J,) float64, 0 for the bundles not used
    """
    spread = np.asarray(spread, dtype=np.float64)
    count = int(min(len(spread), max(min_count, round(fraction * len(spread)))))
    chosen = np.argsort(spread, kind="stable")[:count]
    weights = np.zeros(len(spread))
    weights[chosen] = 1.0 / (spread[chosen] ** 2 + floor**2)
    return weights / weights.max()


def rigid_fit(source: np.ndarray, target: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted Kabsch: rotation R and translation t minimising sum w |R source + t - target|^2."""
    w = weights / weights.sum()
    cs, ct = w @ source, w @ target
    cov = ((source - cs) * w[:, None]).T @ (target - ct)
    u, _, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    rotation = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return rotation, ct - rotation @ cs


def _angle_degrees(rotation: np.ndarray) -> np.ndarray:
    trace = np.trace(rotation, axis1=-2, axis2=-1)
    return np.degrees(np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0)))


def stabilise_markers(markers, reference, spread, *, fraction: float = 0.3, min_count: int = 6,
                      floor: float = 0.05, robust_scale: float = 0.15,
                      iterations: int = 4) -> tuple[np.ndarray, HeadMotion]:
    """Rigidly align each frame's markers to the neutral bundles.

    Parameters
    ----------
    markers : (F, J, 3) float array
        Captured markers, NaN = missing.
    reference : (J, 3) float array
        The bundles on the dataset's neutral.
    spread : (J,) float array
        Per-bundle non-rigidity (:func:`bundle_spread`).
    fraction, min_count, floor
        See :func:`stable_weights`.
    robust_scale : float
        Residual (dataset units; 0.15 cm = 1.5 mm) at which a marker's weight is halved in the
        re-weighting.
    iterations : int
        Fits per frame (the first plain, the others re-weighted).

    Returns
    -------
    stabilised : (F, J, 3) float64
        The markers in the dataset's frame (NaN kept).
    motion : HeadMotion
    """
    markers = np.asarray(markers, dtype=np.float64)
    reference = np.asarray(reference, dtype=np.float64)
    if markers.ndim != 3 or markers.shape[1:] != reference.shape:
        raise ValueError(f"markers {markers.shape} do not match the reference bundles {reference.shape}")
    base = stable_weights(spread, fraction=fraction, min_count=min_count, floor=floor)
    n_frames = markers.shape[0]
    rotations = np.tile(np.eye(3), (n_frames, 1, 1))
    translations = np.zeros((n_frames, 3))
    rms = np.full(n_frames, np.nan)
    valid = np.zeros(n_frames, dtype=bool)
    present = ~missing_markers(markers)
    for f in range(n_frames):
        use = present[f] & (base > 0)
        if use.sum() < 3:
            continue
        src, dst, w0 = markers[f, use], reference[use], base[use]
        w = w0.copy()
        for _ in range(max(1, iterations)):
            rot, trans = rigid_fit(src, dst, w)
            residual = np.linalg.norm(src @ rot.T + trans - dst, axis=1)
            w = w0 / (1.0 + (residual / robust_scale) ** 2)
        # captured = R^T (stabilised - t): the head pose is the inverse of the aligning motion.
        rotations[f], translations[f] = rot.T, -rot.T @ trans
        rms[f] = np.sqrt(np.sum(w * residual**2) / np.sum(w))
        valid[f] = True
    if not valid.any():
        raise ValueError("no frame has 3 of the stabilisation markers present; cannot stabilise the take")
    if not valid.all():  # frames without enough stable markers: the nearest valid frame's pose
        good = np.flatnonzero(valid)
        nearest = good[np.abs(np.arange(n_frames)[:, None] - good[None]).argmin(axis=1)]
        rotations, translations = rotations[nearest], translations[nearest]
    motion = HeadMotion(rotations=rotations, translations=translations, rotation_degrees=_angle_degrees(rotations),
                        rms=rms, valid=valid, weights=base, centre=reference.mean(axis=0))
    return motion.remove(markers), motion


def stabilise_take(take, index, **options):
    """:func:`stabilise_markers` of a :class:`~lgi_gpu.capture.takes.Take` against where an index's
    markers sit on its neutral (``index.bundle_points[0]`` plus ``index.bundle_offsets``) with the
    index's per-bundle spread; returns a new Take whose ``head_motion`` is set."""
    points = np.asarray(index.bundle_points, dtype=np.float64) + np.asarray(index.bundle_offsets, np.float64)[None]
    stabilised, motion = stabilise_markers(take.markers, points[0], bundle_spread(points), **options)
    return replace(take, markers=stabilised, head_motion=motion)
