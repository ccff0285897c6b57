"""The index: everything the solve needs, precomputed by the build, saved as one NPZ file.

The file holds plain arrays only (``np.load(..., allow_pickle=False)``), a format version, and
fingerprints of the dataset and layout it was built from. It is written to a temporary file and
renamed, so an interrupted save never leaves a half-written index.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from lgi_gpu.core.model import BundleLayout, Dataset
from lgi_gpu.fallback.index_build import simplex_barycentric_matrices
from lgi_gpu.io.atomic import atomic_open
from lgi_gpu.io.npz import NPZ_READ_ERRORS, read_error_text, require_npz_archive, write_npz_stream

# 2: the stitching weights' Sibson cells are clipped to the UV chart (1 clipped them to a box).
# 3: bundle_offsets (markers off the marker region); a version-2 file reads as having none.
FORMAT_VERSION = 3
READABLE_VERSIONS = (2, 3)
FORMAT_MAGIC = "lgi_gpu-index"

__all__ = ["LgiIndex", "FORMAT_VERSION", "save_index", "load_index", "validate_index", "IndexFileError"]


class IndexFileError(ValueError):
    """An index file that is not one, is truncated, of another version, or stale."""


@dataclass(eq=False)
class LgiIndex:
    """Precomputed local geometric index (see ``lgi_gpu.core.pipeline.build_index``).

    Shapes
    ------
    V vertices, S+1 shapes (id 0 the neutral), J bundles, T simplices, H hull facets,
    C grid cells, E grid entries.

    Attributes
    ----------
    neutral : (V, 3) float32
    triangles : (Tr, 3) int64
        Mesh triangles (for OBJ output and geodesics).
    faces, face_uv, uv : the dataset's mesh and UVs, kept for output.
    shapes : (S + 1, V, 3) float32
        Displacements, row 0 zero (the neutral).
    shape_names : (S + 1,) str
    bundle_names : (J,) str
    bundle_triangles : (J, 3) int64
    bundle_barycentric : (J, 3) float64
    bundle_points : (S + 1, J, 3) float64
        Every bundle on every shape (the clouds before pruning).
    bundle_offsets : (J, 3) float64
        Each marker's place relative to its bundle's surface point (``BundleLayout.offsets``): zero
        but for markers off the marker region; the solve's readers take them off the markers.
    cloud_offsets : (J + 1,) int64 ; cloud_shapes : (P,) int64
        Kept shape ids per bundle.
    bundle_rank : (J,) int64 ; span_origin : (J, 3) ; span_projector : (J, 3, 3)
        Affine rank of each cloud and the projector onto its span (identity for rank 3).
    simplex_offsets : (J + 1,) int64 ; simplex_shapes : (T, 4) int64
        Global simplex ids are rows of ``simplex_shapes``; bundle j owns rows
        ``simplex_offsets[j]:simplex_offsets[j+1]``.
    facet_offsets : (J + 1,) int64 ; facet_shapes : (H, 3) int64 ; facet_owner : (H,) int64
        Hull facets per bundle and a global simplex holding each.
    grid_origin, grid_cell_size : (J, 3) float64 ; grid_dims : (J, 3) int64
    grid_cell_offset : (J + 1,) int64 ; grid_cell_start : (C + 1,) int64 ;
    grid_cell_simplices : (E,) int64
    neighbour_offsets : (J + 1,) int64 ; neighbours : (K,) int64
        Bundles whose fit decides between overlapping simplices (geodesic Voronoi adjacency).
    geodesic_distances : (J, V) float32
        From each bundle, for re-weighting when markers are missing.
    stitch_offsets : (V + 1,) int64 ; stitch_bundles : (W,) int64 ; stitch_weights : (W,) float64
        Natural-neighbour weights with every bundle present.
    marker_region : int
    params : dict
        Build parameters (JSON in the file).
    dataset_fingerprint, layout_fingerprint : str
    """

    neutral: np.ndarray
    triangles: np.ndarray
    faces: np.ndarray
    face_uv: np.ndarray
    uv: np.ndarray
    shapes: np.ndarray
    shape_names: np.ndarray
    bundle_names: np.ndarray
    bundle_triangles: np.ndarray
    bundle_barycentric: np.ndarray
    bundle_points: np.ndarray
    bundle_offsets: np.ndarray
    cloud_offsets: np.ndarray
    cloud_shapes: np.ndarray
    bundle_rank: np.ndarray
    span_origin: np.ndarray
    span_projector: np.ndarray
    simplex_offsets: np.ndarray
    simplex_shapes: np.ndarray
    facet_offsets: np.ndarray
    facet_shapes: np.ndarray
    facet_owner: np.ndarray
    grid_origin: np.ndarray
    grid_cell_size: np.ndarray
    grid_dims: np.ndarray
    grid_cell_offset: np.ndarray
    grid_cell_start: np.ndarray
    grid_cell_simplices: np.ndarray
    neighbour_offsets: np.ndarray
    neighbours: np.ndarray
    geodesic_distances: np.ndarray
    stitch_offsets: np.ndarray
    stitch_bundles: np.ndarray
    stitch_weights: np.ndarray
    marker_region: int
    params: dict
    dataset_fingerprint: str
    layout_fingerprint: str
    _derived: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def n_bundles(self) -> int:
        return int(self.bundle_names.shape[0])

    @property
    def n_vertices(self) -> int:
        return int(self.neutral.shape[0])

    @property
    def n_shapes(self) -> int:
        """Shapes including the neutral (S + 1)."""
        return int(self.shapes.shape[0])

    @property
    def n_simplices(self) -> int:
        return int(self.simplex_shapes.shape[0])

    @property
    def simplex_bundle(self) -> np.ndarray:
        """(T,) int64: the bundle owning each simplex."""
        if "simplex_bundle" not in self._derived:
            counts = np.diff(self.simplex_offsets)
            self._derived["simplex_bundle"] = np.repeat(np.arange(self.n_bundles), counts)
        return self._derived["simplex_bundle"]

    @property
    def simplex_corners(self) -> np.ndarray:
        """(T, 4, 3) float64: corner positions (the bundle's position on each corner shape)."""
        if "simplex_corners" not in self._derived:
            self._derived["simplex_corners"] = self.bundle_points[
                self.simplex_shapes, self.simplex_bundle[:, None], :]
        return self._derived["simplex_corners"]

    @property
    def simplex_matrices(self) -> np.ndarray:
        """(T, 3, 3) float64 barycentric matrices (derived, not stored)."""
        if "simplex_matrices" not in self._derived:
            ranks = self.bundle_rank[self.simplex_bundle]
            self._derived["simplex_matrices"] = simplex_barycentric_matrices(self.simplex_corners, ranks)
        return self._derived["simplex_matrices"]

    def stitching(self):
        """The natural-neighbour stitching state, for re-weighting when markers are missing."""
        if "stitching" not in self._derived:
            self._derived["stitching"] = mesh_stitching(
                self.neutral, self.faces, self.uv, self.face_uv, self.marker_region, self.bundle_names,
                self.bundle_triangles, self.bundle_barycentric, self.geodesic_distances)
        return self._derived["stitching"]

    def summary(self) -> dict:
        counts = np.diff(self.simplex_offsets)
        points = np.diff(self.cloud_offsets)
        return {
            "bundles": self.n_bundles,
            "shapes": self.n_shapes - 1,
            "vertices": self.n_vertices,
            "points_kept": int(points.sum()),
            "points_per_bundle_mean": float(points.mean()),
            "simplices": self.n_simplices,
            "simplices_per_bundle_max": int(counts.max()),
            "ranks": {int(r): int((self.bundle_rank == r).sum()) for r in np.unique(self.bundle_rank)},
            "grid_entries": int(self.grid_cell_simplices.size),
        }


def mesh_stitching(neutral, faces, uv, face_uv, marker_region, bundle_names, bundle_triangles,
                   bundle_barycentric, geodesic_distances):
    """The stitching state from the arrays an index stores (float32 mesh and distances).

    The build and a loaded index both come through here, so both stitch bit-identically.
    """
    from lgi_gpu.fallback.stitching import StitchingData  # heavy, imported on use: loads potpourri3d

    mesh = Dataset(neutral=np.asarray(neutral, np.float32), faces=faces, uv=np.asarray(uv, np.float32),
                   face_uv=face_uv, shapes=np.zeros((1, len(neutral), 3), np.float32), names=("neutral",),
                   marker_region=marker_region)
    layout = BundleLayout(tuple(str(n) for n in bundle_names), bundle_triangles, bundle_barycentric)
    return StitchingData.build(mesh, layout, distances=np.asarray(geodesic_distances, np.float32))


_STRING_FIELDS = {"params", "dataset_fingerprint", "layout_fingerprint"}


def save_index(index: LgiIndex, path: str | os.PathLike) -> Path:
    """Write ``index`` to ``path`` atomically (temporary file in the same folder, then rename)."""
    path = Path(path)
    arrays = {"format_magic": np.array(FORMAT_MAGIC), "format_version": np.array(FORMAT_VERSION)}
    for f in fields(LgiIndex):
        if f.name.startswith("_"):
            continue
        value = getattr(index, f.name)
        if f.name == "params":
            value = json.dumps(value, sort_keys=True)
        value = np.asarray(value)
        # Index arrays are int64 in memory; int32 on disk halves the file (ids stay < 2**31).
        if value.dtype == np.int64 and value.size and np.abs(value).max() < 2**31:
            value = value.astype(np.int32)
        arrays[f.name] = value
    with atomic_open(path) as stream:
        write_npz_stream(stream, arrays)
    return path


def load_index(path: str | os.PathLike, *, dataset_fingerprint: str | None = None,
               layout_fingerprint: str | None = None) -> LgiIndex:
    """Read an index file, refusing anything that is not a complete index of this version.

    Parameters
    ----------
    path : path-like
    dataset_fingerprint, layout_fingerprint : str, optional
        When given, the index must have been built from exactly these inputs (else it is stale).

    Raises
    ------
    IndexFileError
        Not an index, truncated or corrupt, another format version, or stale.
    """
    path = Path(path)
    if not path.is_file():
        raise IndexFileError(f"index file {str(path)!r} does not exist")
    # np.load would read a .npy array, or refuse a pickle in words that suggest loading one.
    require_npz_archive(path, "an lgi_gpu index file", "build one with `lgi build`", IndexFileError)
    try:
        # Our own handle: np.load leaks its file when the zip is corrupt.
        with open(path, "rb") as stream, np.load(stream, allow_pickle=False) as data:
            if "format_magic" not in data.files or str(data["format_magic"]) != FORMAT_MAGIC:
                raise IndexFileError(f"{str(path)!r} is not an lgi_gpu index file")
            version = int(data["format_version"])
            if version not in READABLE_VERSIONS:
                raise IndexFileError(
                    f"index file {str(path)!r} has format version {version}; this lgi_gpu reads versions "
                    f"{', '.join(map(str, READABLE_VERSIONS))}: rebuild it with `lgi build`")
            values = {}
            for f in fields(LgiIndex):
                if f.name.startswith("_"):
                    continue
                if f.name == "bundle_offsets" and version == 2:   # every marker on the surface then
                    values[f.name] = np.zeros((len(values["bundle_names"]), 3))
                    continue
                if f.name not in data.files:
                    raise IndexFileError(f"index file {str(path)!r} lacks {f.name!r}: rebuild it")
                # One member at a time: a thread pool over the members passed on Python 3.11 but
                # failed on Python 3.12 with BadZipFile "Overlapped entries".
                value = data[f.name]
                if f.name == "params":
                    value = json.loads(str(value))
                elif f.name in _STRING_FIELDS:
                    value = str(value)
                elif f.name == "marker_region":
                    value = int(value)
                elif value.dtype == np.int32:
                    value = value.astype(np.int64)
                values[f.name] = value
    except IndexFileError:
        raise
    except (*NPZ_READ_ERRORS, ValueError) as exc:
        raise IndexFileError(f"index file {str(path)!r} is truncated or corrupt ({read_error_text(exc)})") from None
    index = LgiIndex(**values)
    validate_index(index, f"index file {str(path)!r}")
    if dataset_fingerprint is not None and dataset_fingerprint != index.dataset_fingerprint:
        raise IndexFileError(f"index file {str(path)!r} is stale: it was built from another dataset; rebuild it")
    if layout_fingerprint is not None and layout_fingerprint != index.layout_fingerprint:
        raise IndexFileError(f"index file {str(path)!r} is stale: it was built for another marker layout; rebuild it")
    return index


class _Corrupt(Exception):
    pass


def _shape(name, array, shape):
    if array.ndim != len(shape) or any(want is not None and have != want for have, want in zip(array.shape, shape)):
        want = "(" + ", ".join("*" if w is None else str(w) for w in shape) + ")"
        raise _Corrupt(f"{name} has shape {array.shape}, expected {want}")


def _ints(name, array, shape, upper, lower=0):
    _shape(name, array, shape)
    if array.dtype.kind not in "iu":
        raise _Corrupt(f"{name} holds {array.dtype} values, expected integer ids")
    if array.size and (array.min() < lower or array.max() >= upper):
        bad = int(array.max()) if array.max() >= upper else int(array.min())
        raise _Corrupt(f"{name} holds id {bad}, outside [{lower}, {upper})")


def _floats(name, array, shape, allow_inf=False):
    _shape(name, array, shape)
    if array.dtype.kind != "f":
        raise _Corrupt(f"{name} holds {array.dtype} values, expected floats")
    bad = np.isnan(array) if allow_inf else ~np.isfinite(array)
    if bad.any():
        raise _Corrupt(f"{name} holds {int(bad.sum())} NaN{'' if allow_inf else ' or infinite'} values")


def _offsets(name, array, groups, total):
    _ints(name, array, (groups + 1,), total + 1)
    if array[0] != 0 or array[-1] != total or np.any(np.diff(array) < 0):
        raise _Corrupt(f"{name} is not a run of offsets from 0 to {total} (first {int(array[0])}, last "
                       f"{int(array[-1])}{', decreasing somewhere' if np.any(np.diff(array) < 0) else ''})")


def _within_owner(name, ids, owner, offsets):
    """Every id of ``ids`` lies in the range ``offsets[owner]:offsets[owner + 1]`` of its owner."""
    if ids.size and np.any((ids < offsets[owner]) | (ids >= offsets[owner + 1])):
        k = int(np.flatnonzero((ids < offsets[owner]) | (ids >= offsets[owner + 1]))[0])
        raise _Corrupt(f"{name}[{k}] = {int(ids[k])} is not a simplex of its own bundle {int(owner[k])}")


def validate_index(index: LgiIndex, source: str = "index") -> None:
    """Check an index's arrays against each other: shapes, finite values, ids in range, offsets that
    run from 0 to the length of what they index. Raises IndexFileError naming ``source`` and the first
    array that is wrong (a corrupt or hand-edited file), so a solve never indexes out of range or
    reconstructs from NaN."""
    try:
        v, j = index.neutral.shape[0] if index.neutral.ndim == 2 else -1, index.bundle_names.shape[0]
        _floats("neutral", index.neutral, (None, 3))
        s1 = index.shapes.shape[0] if index.shapes.ndim == 3 else -1
        _floats("shapes", index.shapes, (None, v, 3))
        if s1 < 1:
            raise _Corrupt("shapes is empty: it must hold at least the neutral")
        _shape("shape_names", index.shape_names, (s1,))
        _shape("bundle_names", index.bundle_names, (j,))
        if j < 1:
            raise _Corrupt("the index has no bundle")
        _ints("triangles", index.triangles, (None, 3), v)
        _ints("faces", index.faces, (None, None), v)
        _floats("uv", index.uv, (None, 2))
        _ints("face_uv", index.face_uv, index.faces.shape, index.uv.shape[0])
        _ints("bundle_triangles", index.bundle_triangles, (j, 3), v)
        _floats("bundle_barycentric", index.bundle_barycentric, (j, 3))
        _floats("bundle_points", index.bundle_points, (s1, j, 3))
        _floats("bundle_offsets", index.bundle_offsets, (j, 3))
        _offsets("cloud_offsets", index.cloud_offsets, j, index.cloud_shapes.shape[0])
        _ints("cloud_shapes", index.cloud_shapes, (None,), s1)
        _ints("bundle_rank", index.bundle_rank, (j,), 4)
        _floats("span_origin", index.span_origin, (j, 3))
        _floats("span_projector", index.span_projector, (j, 3, 3))
        t = index.simplex_shapes.shape[0]
        _ints("simplex_shapes", index.simplex_shapes, (None, 4), s1)
        _offsets("simplex_offsets", index.simplex_offsets, j, t)
        h = index.facet_shapes.shape[0]
        _ints("facet_shapes", index.facet_shapes, (None, 3), s1)
        _offsets("facet_offsets", index.facet_offsets, j, h)
        _ints("facet_owner", index.facet_owner, (h,), t)
        _within_owner("facet_owner", index.facet_owner, np.repeat(np.arange(j), np.diff(index.facet_offsets)),
                      index.simplex_offsets)
        _floats("grid_origin", index.grid_origin, (j, 3))
        _floats("grid_cell_size", index.grid_cell_size, (j, 3))
        if np.any(index.grid_cell_size <= 0):
            raise _Corrupt("grid_cell_size holds a size <= 0")
        _ints("grid_dims", index.grid_dims, (j, 3), 2**31, lower=1)
        cells = np.prod(index.grid_dims, axis=1)
        _offsets("grid_cell_offset", index.grid_cell_offset, j, int(cells.sum()))
        if np.any(np.diff(index.grid_cell_offset) != cells):
            raise _Corrupt("grid_cell_offset does not match grid_dims")
        c, e = int(cells.sum()), index.grid_cell_simplices.shape[0]
        _offsets("grid_cell_start", index.grid_cell_start, c, e)
        _ints("grid_cell_simplices", index.grid_cell_simplices, (e,), t)
        cell_bundle = np.repeat(np.arange(j), cells)
        entry_bundle = np.repeat(cell_bundle, np.diff(index.grid_cell_start))
        _within_owner("grid_cell_simplices", index.grid_cell_simplices, entry_bundle, index.simplex_offsets)
        _ints("neighbours", index.neighbours, (None,), j)
        _offsets("neighbour_offsets", index.neighbour_offsets, j, index.neighbours.shape[0])
        _floats("geodesic_distances", index.geodesic_distances, (j, v), allow_inf=True)
        w = index.stitch_bundles.shape[0]
        _ints("stitch_bundles", index.stitch_bundles, (w,), j)
        _offsets("stitch_offsets", index.stitch_offsets, v, w)
        _floats("stitch_weights", index.stitch_weights, (w,))
        if np.any(index.stitch_weights < 0):
            raise _Corrupt("stitch_weights holds negative weights")
        if not 0 < index.marker_region <= v:
            raise _Corrupt(f"marker_region {index.marker_region} is outside (0, {v}]")
    except _Corrupt as exc:
        raise IndexFileError(f"{source} is corrupt: {exc}; rebuild it with `lgi build`") from None
