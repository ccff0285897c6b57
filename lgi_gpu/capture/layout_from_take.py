"""A bundle layout from a take: where a marker set sits on the neutral mesh.

A capture team paints its own markers; the layout the index needs (triangle + barycentric
coordinates per bundle) is found from a frame of the take where the actor holds the neutral pose:
the frame is rigidly aligned to the neutral mesh from wherever the capture put it
(:mod:`lgi_gpu.capture.alignment`: a search of starting poses, then ICP with a robust loss), then
each marker is projected onto its closest point on the mesh (libigl's ``point_mesh_squared_distance``).
A real marker set has markers just off the face area (a forehead marker above it): those up to
``max_distance`` (1 cm) are accepted, their bundle on the nearest point of the area, and the ones
beyond ``near_distance`` (3 mm) are named in :attr:`LayoutFit.far`. A marker beyond ``max_distance``
is refused: it is not on the face (a helmet marker, a mislabel) or the frame is not the neutral pose.
A far marker's layout entry keeps its offset from its bundle's point (``BundleLayout.offsets``): the
solve then fits the surface point under it, not the surface onto it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lgi_gpu.capture.alignment import align_markers, closest_points, triangulate
from lgi_gpu.capture.takes import Take, read_take
from lgi_gpu.core.model import BundleLayout

__all__ = ["LayoutFit", "layout_from_points", "layout_from_take"]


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
    far : tuple of (str, float)
        The markers farther than the near distance from the surface (accepted up to the maximum):
        name and distance in mm, farthest first.
    alignment : Alignment or None
        How the pose was found (None: the markers were in the mesh frame already).
    """

    layout: BundleLayout
    distances: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    aligned: np.ndarray
    far: tuple = ()
    alignment: object = None

    def far_summary(self) -> str:
        """One clause naming the far markers ('' when there is none)."""
        if not self.far:
            return ""
        listing = ", ".join(f"{name} {mm:.1f} mm" for name, mm in self.far[:12])
        return (f"{len(self.far)} markers lie off the face area (accepted, each bundle on the nearest point of the "
                f"area, the marker's offset from it kept in the layout): {listing}"
                f"{', ...' if len(self.far) > 12 else ''}")


def layout_from_points(points, names, vertices, faces, *, marker_region: int | None = None,
                       max_distance: float = 1.0, near_distance: float = 0.3, align: bool = True, initial=None,
                       landmarks=None, snap_to_vertex: bool = False, units_per_mm: float = 0.1) -> LayoutFit:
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
        Dataset units (1 cm): markers farther from the surface after alignment are refused.
    near_distance : float
        Dataset units (0.3 cm = 3 mm): markers farther than this are accepted but named (``far``).
    align : bool
        Rigidly align the markers to the mesh first (:func:`lgi_gpu.capture.alignment.align_markers`);
        False if they are in its frame already.
    initial : (rotation, translation), optional
        A known pose: the alignment only refines it (no search).
    landmarks : dict of str -> int, optional
        Marker name -> mesh vertex it sits on: one more starting pose for the search.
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
    skin = triangulate(faces)
    triangles = skin if marker_region is None else skin[np.all(skin < int(marker_region), axis=1)]
    alignment = None
    if align:

        rows = None
        if landmarks:
            unknown = [n for n in landmarks if n not in names]
            if unknown:
                raise ValueError(f"landmark markers {unknown[:5]} are not in the take's markers {names[:5]}...")
            rows = {names.index(n): int(v) for n, v in landmarks.items()}
        alignment = align_markers(points, vertices, triangles, skin_triangles=skin, names=names, initial=initial,
                                  landmarks=rows, units_per_mm=units_per_mm)
        rotation, translation = alignment.rotation, alignment.translation
    else:
        rotation, translation = np.eye(3), np.zeros(3)
    aligned = points @ rotation.T + translation
    dist, tri, bary = closest_points(aligned, vertices, triangles)
    refused = np.flatnonzero(dist > max_distance)
    if refused.size:
        listing = ", ".join(f"{names[j]} {dist[j] / units_per_mm:.1f} mm"
                            for j in refused[np.argsort(-dist[refused])][:8])
        how = (f"the pose was searched from {alignment.n_starts} starts and refined by robust ICP"
               if alignment is not None and alignment.n_starts > 1 else "after alignment")
        raise ValueError(f"{refused.size} of {len(names)} markers are farther than {max_distance / units_per_mm:.1f} mm "
                         f"from the face area ({how}): {listing}; they are not on the face (a helmet or "
                         "mislabelled marker: map it to null in --mapping), the frame is not a neutral pose "
                         "(--frame), or give --max-distance-mm to accept them")
    near = np.flatnonzero(dist > near_distance)
    far = tuple((names[j], float(dist[j] / units_per_mm)) for j in near[np.argsort(-dist[near])])
    corners = triangles[tri]
    if snap_to_vertex:
        nearest = corners[np.arange(len(names)), np.argmax(bary, axis=1)]
        layout = BundleLayout.from_vertices(names, nearest)
    else:
        layout = BundleLayout(tuple(names), corners, bary)
    # A marker beyond the near distance keeps where it is relative to its bundle's point: fitted as if
    # on the area's edge, a forehead marker 5-9 mm above it would pull the whole face toward itself.
    offsets = np.where((dist > near_distance)[:, None], aligned - layout.positions(vertices), 0.0)
    layout = BundleLayout(layout.names, layout.triangles, layout.barycentric, offsets)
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
    return LayoutFit(layout=layout, distances=dist, rotation=rotation, translation=translation, aligned=aligned,
                     far=far, alignment=alignment)


def layout_from_take(path_or_take, frame: int, vertices, faces, *, mapping=None, units=None,
                     dataset_units: str = "cm", **options) -> LayoutFit:
    """:func:`layout_from_points` of one frame of a take file (or a read :class:`Take`), named by its labels.

    ``mapping`` renames labels (and a label mapped to null is left out); other options as
    :func:`layout_from_points`.
    """

    take = path_or_take if isinstance(path_or_take, Take) else read_take(
        path_or_take, mapping=mapping, units=units, dataset_units=dataset_units)
    if not -take.n_frames <= frame < take.n_frames:
        raise ValueError(f"{take.path}: frame {frame} is outside the take's {take.n_frames} frames")
    return layout_from_points(take.markers[frame], take.bundle_names, vertices, faces, **options)
