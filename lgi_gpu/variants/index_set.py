"""Several local geometric indexes over one face, kept together: jaw bins or tag clouds.

The paper (sections 4.1 and 6) gives a bundle more than one point cloud: one per range of the jaw
parameters, or one per criterion such as a tag (happy, angry, ...). An :class:`IndexSet` holds one
:class:`lgi_gpu.core.index.LgiIndex` per cloud ("entry"), each built by :func:`lgi_gpu.core.pipeline.build_index`
on a sub-dataset, plus what every entry shares:

* ``basis``: every dataset shape once, as displacements from the rest ``neutral`` (row 0 zero);
  for jaw bins the shapes are *unskinned* (jaw at rest, Eq. 2). Entry k's shape ``i`` is basis
  shape ``shape_maps[k][i]`` (re-posed to the entry's reference jaw for jaw bins), so a solve
  through any entry can be stated in the basis' global shape ids, and frames solved through
  different entries can be blended (and smoothed) together.
* the rest stitching: geodesic distances from the bundles on the rest neutral and the
  natural-neighbour weights with every bundle present, for blending in the basis space.
* an optional :class:`lgi_gpu.core.model.JawRig` (origin, axis, skin weights).

File format: ONE NPZ (no pickle), written to a temporary file and renamed. Key ``manifest`` is a
JSON document (magic, format version, the LgiIndex format version, kind, entries, the key of every
logical array); all other keys are blobs ``b00000``... Logical arrays are the LgiIndex fields of
each entry (``entry<k>/<field>``, the field list of :class:`lgi_gpu.core.index.LgiIndex`), the set's own
arrays (``set/<name>``) and the rig's (``rig/<name>``). Identical arrays are stored once (tag clouds
share their mesh, stitching and distances), and an entry's ``shapes`` are not stored at all: they
are re-derived from the basis on load, with the same float operations as at build, so a loaded
set is bit-identical to the built one.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from lgi_gpu.core.backends import as_stages
from lgi_gpu.core.index import FORMAT_VERSION as INDEX_FORMAT_VERSION
from lgi_gpu.core.index import IndexFileError, LgiIndex, mesh_stitching
from lgi_gpu.core.model import BundleLayout, JawRig, missing_markers
from lgi_gpu.core.pipeline import BuildParams, blend_take, clear_weight_cache, stitching_weights
from lgi_gpu.core.stages import BlendMesh, SolveStages
from lgi_gpu.fallback.stitching import StitchingData
from lgi_gpu.io.atomic import atomic_open
from lgi_gpu.io.npz import NPZ_READ_ERRORS, read_error_text, require_npz_archive, write_npz_stream

__all__ = ["IndexEntry", "IndexSet", "Blender", "entry_neutral_and_shapes", "save_index_set", "load_index_set",
           "IndexFileError", "SET_FORMAT_VERSION"]

SET_FORMAT_MAGIC = "lgi_gpu-index-set"
SET_FORMAT_VERSION = 1
_LGI_FIELDS = tuple(f.name for f in fields(LgiIndex) if not f.name.startswith("_"))
_LGI_STRING_FIELDS = {"params", "dataset_fingerprint", "layout_fingerprint"}
_SET_ARRAYS = ("neutral", "basis", "basis_jaw", "rest_geodesic_distances", "rest_stitch_offsets",
               "rest_stitch_bundles", "rest_stitch_weights")
_RIG_ARRAYS = ("origin", "axis", "skin_weights")


@dataclass(eq=False)
class IndexEntry:
    """One point cloud per bundle: an index over a subset of the basis shapes.

    Attributes
    ----------
    name : str
    index : LgiIndex
    shape_map : (S_k + 1,) int64
        Basis shape id of each of the index's shape ids (0 -> 0, the neutral).
    reference : (P,) float64 or None
        Jaw parameters the entry's shapes are re-posed to (jaw bins), None for tag clouds.
    core : (2,) float64 or None
        Jaw angle range whose frames use this entry (jaw bins; half-open, the last one closed).
    members : (2,) float64 or None
        Jaw angle range of the shapes the entry holds (the core widened by the overlap).
    tag : str or None
        The tag of a tag cloud.
    """

    name: str
    index: LgiIndex
    shape_map: np.ndarray
    reference: np.ndarray | None = None
    core: np.ndarray | None = None
    members: np.ndarray | None = None
    tag: str | None = None


@dataclass(eq=False)
class IndexSet:
    """Several indexes over one face (see the module docstring).

    Attributes
    ----------
    kind : {"jaw", "tags"}
    entries : list of IndexEntry
    neutral : (V, 3) float32
        The rest neutral (jaw closed).
    basis : (S + 1, V, 3) float32
        Every dataset shape, row 0 zero; unskinned for jaw bins.
    basis_names : tuple of S + 1 str
    basis_jaw : (S + 1, P) float64 or None
        Jaw parameters of every shape (jaw bins).
    rest_geodesic_distances : (J, V) float32
    rest_stitch : (offsets (V + 1,), bundles (W,), weights (W,))
        Natural-neighbour weights on the rest neutral with every bundle present.
    rig : JawRig or None
    params : dict
        How the set was built (JSON in the file).
    dataset_fingerprint, layout_fingerprint : str
    """

    kind: str
    entries: list
    neutral: np.ndarray
    basis: np.ndarray
    basis_names: tuple
    basis_jaw: np.ndarray | None
    rest_geodesic_distances: np.ndarray
    rest_stitch: tuple
    rig: object | None = None
    params: dict = field(default_factory=dict)
    dataset_fingerprint: str = ""
    layout_fingerprint: str = ""
    _derived: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def n_entries(self) -> int:
        return len(self.entries)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(e.name for e in self.entries)

    @property
    def first(self) -> LgiIndex:
        return self.entries[0].index

    @property
    def n_bundles(self) -> int:
        return self.first.n_bundles

    @property
    def n_vertices(self) -> int:
        return int(self.neutral.shape[0])

    @property
    def marker_region(self) -> int:
        return self.first.marker_region

    def entry(self, name: str) -> IndexEntry:
        for e in self.entries:
            if e.name == name:
                return e
        raise ValueError(f"the index set has no entry {name!r}; entries: {list(self.names)}")

    def layout(self):
        """The bundle layout every entry was built for."""
        first = self.first
        return BundleLayout(tuple(str(n) for n in first.bundle_names), first.bundle_triangles,
                            first.bundle_barycentric)

    def rest_stitching(self):
        """Stitching state on the rest neutral (for re-weighting when markers are missing)."""
        if "stitching" not in self._derived:
            first = self.first
            self._derived["stitching"] = mesh_stitching(
                self.neutral, first.faces, first.uv, first.face_uv, first.marker_region, first.bundle_names,
                first.bundle_triangles, first.bundle_barycentric, self.rest_geodesic_distances)
        return self._derived["stitching"]

    def blender(self) -> "Blender":
        """Blends local geometry given in basis shape ids (and skins it when the set has a rig)."""
        if "blender" not in self._derived:
            first = self.first
            self._derived["blender"] = Blender(
                self.neutral, self.basis, self.rest_stitching(), self.rest_stitch, self.layout(),
                weight_method=first.params.get("weight_method", "exact"),
                weight_resolution=first.params.get("weight_resolution", BuildParams.weight_resolution), rig=self.rig)
        return self._derived["blender"]

    def summary(self) -> dict:
        return {"kind": self.kind, "entries": [
            {"name": e.name, "shapes": int(e.shape_map.size - 1), "simplices": e.index.n_simplices,
             **({"core": [float(v) for v in e.core]} if e.core is not None else {}),
             **({"tag": e.tag} if e.tag is not None else {})} for e in self.entries]}


# ---------------------------------------------------------------------------------------------
# Blending local geometry in basis ids


class Blender:
    """Natural-neighbour blend of per-bundle local geometry over a basis of shapes.

    ``x[f, v] = x0[v] + sum_b W[v, b] * (sum_k w[f, b, k] * basis[s[f, b, k], v] + r[f, b])``, the
    solve's stage 6 (:func:`lgi_gpu.core.pipeline.blend_take`, on any backend) with any number K of
    (shape, weight) pairs per bundle, then, with a rig and jaw parameters per frame, skinned:
    ``T(theta_f) x[f]`` (Eq. 2).

    Parameters
    ----------
    neutral : (V, 3) float array
    basis : (S + 1, V, 3) float array, row 0 zero
    stitching : StitchingData
        For re-weighting frames with missing markers.
    full_weights : (offsets, bundles, weights)
        The CSR weights with every bundle present.
    layout : BundleLayout
    weight_method, weight_resolution : as :class:`lgi_gpu.core.pipeline.BuildParams`
    rig : JawRig, optional
    """

    def __init__(self, neutral, basis, stitching, full_weights, layout, *, weight_method: str = "exact",
                 weight_resolution: int = BuildParams.weight_resolution, rig=None) -> None:
        self.neutral = np.asarray(neutral)
        self.basis = np.asarray(basis)
        self.stitching = stitching
        self.full_weights = tuple(full_weights)
        self.layout = layout
        self.weight_method = weight_method
        self.weight_resolution = int(weight_resolution)
        self.rig = rig
        self.mesh = BlendMesh(self.neutral, self.basis)

    @classmethod
    def from_index(cls, index: LgiIndex) -> "Blender":
        """The blend of a plain index: its own shapes, neutral and stitching (no rig)."""
        layout = BundleLayout(tuple(str(n) for n in index.bundle_names), index.bundle_triangles,
                              index.bundle_barycentric)
        return cls(index.neutral, index.shapes, index.stitching(),
                   (index.stitch_offsets, index.stitch_bundles, index.stitch_weights), layout,
                   weight_method=index.params.get("weight_method", "exact"),
                   weight_resolution=index.params.get("weight_resolution", BuildParams.weight_resolution))

    @property
    def n_vertices(self) -> int:
        return int(self.neutral.shape[0])

    def clear_cache(self) -> None:
        """Forget the natural-neighbour weights cached per set of present markers (for this stitching)."""
        clear_weight_cache(self.stitching)

    def stitch_weights(self, mask: np.ndarray):
        """CSR natural-neighbour weights over the present bundles ``mask`` (J,), cached per mask
        (:func:`lgi_gpu.core.pipeline.stitching_weights`)."""
        mask = np.asarray(mask, dtype=bool)
        if mask.all():
            return self.full_weights
        return stitching_weights(self.stitching, mask, self.weight_method, self.weight_resolution)

    def bundle_points(self, shape_ids, weights, residual=None) -> np.ndarray:
        """Each bundle's own surface point on its local geometry, in the basis space (unskinned).

        Parameters
        ----------
        shape_ids, weights : (F, J, K) arrays ; residual : (F, J, 3) array, optional

        Returns
        -------
        (F, J, 3) float64
        """
        tri, bary = self.layout.triangles, self.layout.barycentric
        rest = np.einsum("jcd,jc->jd", self.neutral[tri].astype(np.float64), bary)
        moved = self.basis[shape_ids[..., None], tri[None, :, None, :], :].astype(np.float64)  # (F, J, K, 3, 3)
        disp = np.einsum("fjkcd,jc,fjk->fjd", moved, bary, np.asarray(weights, dtype=np.float64))
        out = rest + disp
        if residual is not None:
            out = out + residual
        return out

    def blend(self, shape_ids, weights, residual, present, jaw=None, *, markers=None,
              exact_bundles: bool = True, backend: str | SolveStages = "numpy") -> np.ndarray:
        """Dense meshes from per-bundle local geometry.

        Parameters
        ----------
        shape_ids : (F, J, K) int ; weights : (F, J, K) float ; residual : (F, J, 3) float
            Local geometry per frame and bundle, in basis ids (pad with weight 0).
        present : (F, J) bool
            Bundles with a marker: the others get stitching weight 0.
        jaw : (F, P) float array, optional
            Jaw parameters per frame; with a rig, each frame is skinned by T(theta).
        markers : (F, J, 3) float array, optional
            With ``exact_bundles`` and a jaw, the skinned surface is nudged at the corners of
            present triangle bundles (minimum-norm, ``dx_c = beta_c r / |beta|^2``) so the bundle
            point lands on its marker; bundles on vertices need no nudge (skinning a vertex is
            exactly what unskinned its marker) beyond float rounding.
        backend : {"numpy", "warp-cpu", "warp-cuda", "auto"} or SolveStages
            Who blends (:func:`lgi_gpu.core.backends.get_backend`); skinning and nudging run on the host.

        Returns
        -------
        (F, V, 3) float64
        """
        stages = as_stages(backend)
        shape_ids = np.asarray(shape_ids)
        weights = np.asarray(weights, dtype=np.float64)
        residual = np.asarray(residual, dtype=np.float64)
        present = np.asarray(present, dtype=bool)
        n_frames = shape_ids.shape[0]
        geometry = stages.upload_geometry(shape_ids, weights, residual)
        out = blend_take(stages, self.mesh, geometry, present, self.stitch_weights).astype(np.float64, copy=False)
        if jaw is not None and self.rig is not None:
            jaw = np.asarray(jaw, dtype=np.float64)
            for chunk in np.array_split(np.arange(n_frames), -(-n_frames // 32)):
                out[chunk] = self.rig.repose(out[chunk], target=jaw[chunk])
            if markers is not None and exact_bundles:
                out = nudge_to_markers(out, self.layout, markers)
        return out


def nudge_to_markers(vertices: np.ndarray, layout, markers: np.ndarray) -> np.ndarray:
    """Move the corners of each present bundle's triangle so its surface point is its marker.

    Minimum-norm: ``dx_c = beta_c r / sum(beta^2)`` with ``r`` the marker minus the bundle point.
    Vertices of distinct bundles are distinct (the layout's rule), so the nudges never interfere.
    """
    markers = np.asarray(markers, dtype=np.float64)
    present = ~missing_markers(markers)
    r = np.where(present[..., None], markers - layout.positions(vertices), 0.0)  # (F, J, 3)
    bary = layout.barycentric
    scale = bary / np.sum(bary ** 2, axis=1, keepdims=True)  # (J, 3)
    out = vertices.copy()
    for c in range(3):
        used = bary[:, c] > 0
        out[:, layout.triangles[used, c]] += scale[used, c][None, :, None] * r[:, used]
    return out


# ---------------------------------------------------------------------------------------------
# The file


def entry_neutral_and_shapes(neutral32: np.ndarray, basis32: np.ndarray, shape_map: np.ndarray, rig,
                              reference) -> tuple[np.ndarray, np.ndarray]:
    """An entry's neutral and shapes (float32) from the basis: the same operations at build and load.

    Without a reference (tag clouds): the rest neutral and ``basis[shape_map[1:]]``. With one (jaw
    bins): the neutral and the unskinned shapes re-posed to the reference jaw, ``T(ref)(x0 + b*) -
    T(ref) x0``.
    """
    members = np.asarray(shape_map[1:], dtype=np.int64)
    if reference is None:
        return neutral32, basis32[members]
    x0 = neutral32.astype(np.float64)
    posed_neutral = rig.repose(x0, target=reference)
    shapes = np.empty((members.size,) + basis32.shape[1:], dtype=np.float32)
    for start in range(0, members.size, 32):
        sl = members[start:start + 32]
        shapes[start:start + sl.size] = (rig.repose(x0[None] + basis32[sl].astype(np.float64), target=reference)
                                         - posed_neutral).astype(np.float32)
    return posed_neutral.astype(np.float32), shapes


def _digest(array: np.ndarray) -> str:
    array = np.ascontiguousarray(array)
    digest = hashlib.sha256(f"{array.dtype.str}{array.shape}".encode())
    digest.update(array.tobytes())
    return digest.hexdigest()


def _to_disk(value) -> np.ndarray:
    value = np.asarray(value)
    # Like lgi_gpu.core.index.save_index: ids are int64 in memory, int32 on disk.
    if value.dtype == np.int64 and value.size and np.abs(value).max() < 2**31:
        value = value.astype(np.int32)
    return value


def _opt_list(value):
    return None if value is None else [float(v) for v in np.asarray(value, dtype=np.float64).ravel()]


def save_index_set(index_set: IndexSet, path: str | os.PathLike) -> Path:
    """Write ``index_set`` to ONE NPZ file atomically (temporary file beside it, then rename)."""
    path = Path(path)
    blobs: dict[str, np.ndarray] = {}
    by_digest: dict[str, str] = {}
    keys: dict[str, str] = {}

    def put(logical: str, value) -> None:
        value = _to_disk(value)
        digest = _digest(value)
        if digest not in by_digest:
            by_digest[digest] = f"b{len(blobs):05d}"
            blobs[by_digest[digest]] = value
        keys[logical] = by_digest[digest]

    set_values = {"neutral": index_set.neutral, "basis": index_set.basis,
                  "basis_jaw": index_set.basis_jaw, "rest_geodesic_distances": index_set.rest_geodesic_distances,
                  "rest_stitch_offsets": index_set.rest_stitch[0], "rest_stitch_bundles": index_set.rest_stitch[1],
                  "rest_stitch_weights": index_set.rest_stitch[2]}
    for name in _SET_ARRAYS:
        if set_values[name] is not None:
            put(f"set/{name}", set_values[name])
    rig = index_set.rig
    if rig is not None:
        put("rig/origin", rig.origin)
        put("rig/axis", rig.axis)
        put("rig/skin_weights", rig.skin_weights)
    entries = []
    for k, e in enumerate(index_set.entries):
        put(f"entry{k}/shape_map", e.shape_map)
        for name in _LGI_FIELDS:
            if name == "shapes":
                continue  # re-derived from the basis on load
            value = getattr(e.index, name)
            if name == "params":
                value = json.dumps(value, sort_keys=True)
            put(f"entry{k}/{name}", value)
        entries.append({"name": e.name, "tag": e.tag, "reference": _opt_list(e.reference),
                        "core": _opt_list(e.core), "members": _opt_list(e.members),
                        "n_shapes": int(e.index.n_shapes)})
    manifest = {
        "magic": SET_FORMAT_MAGIC, "version": SET_FORMAT_VERSION, "index_format_version": INDEX_FORMAT_VERSION,
        "kind": index_set.kind, "entries": entries, "basis_names": list(index_set.basis_names),
        "rig": None if rig is None else {"translation": bool(rig.translation)},
        "params": index_set.params, "dataset_fingerprint": index_set.dataset_fingerprint,
        "layout_fingerprint": index_set.layout_fingerprint, "keys": keys,
        "blobs": {name: [blob.dtype.str, list(blob.shape)] for name, blob in blobs.items()},
    }
    with atomic_open(path) as stream:
        write_npz_stream(stream, {"manifest": np.array(json.dumps(manifest, sort_keys=True)), **blobs})
    return path


def load_index_set(path: str | os.PathLike, *, dataset_fingerprint: str | None = None,
                   layout_fingerprint: str | None = None) -> IndexSet:
    """Read an index-set file, refusing anything that is not a complete set of this version.

    Raises
    ------
    IndexFileError
        Not an index set, truncated or corrupt, another format version, or stale.
    """
    path = Path(path)
    if not path.is_file():
        raise IndexFileError(f"index set file {str(path)!r} does not exist")
    require_npz_archive(path, "an lgi_gpu index set file", "build one with `lgi build-set`", IndexFileError)
    try:
        with open(path, "rb") as stream, np.load(stream, allow_pickle=False) as data:
            if "manifest" not in data.files:
                raise IndexFileError(f"{str(path)!r} is not an lgi_gpu index set file (no manifest)")
            try:
                manifest = json.loads(str(data["manifest"]))
            except json.JSONDecodeError:
                raise IndexFileError(f"{str(path)!r}: its manifest is not JSON") from None
            if manifest.get("magic") != SET_FORMAT_MAGIC:
                raise IndexFileError(f"{str(path)!r} is not an lgi_gpu index set file")
            if manifest.get("version") != SET_FORMAT_VERSION or \
                    manifest.get("index_format_version") != INDEX_FORMAT_VERSION:
                raise IndexFileError(
                    f"index set file {str(path)!r} has format version {manifest.get('version')} (indexes "
                    f"{manifest.get('index_format_version')}); this lgi_gpu reads {SET_FORMAT_VERSION} "
                    f"({INDEX_FORMAT_VERSION}): rebuild it")
            keys = manifest["keys"]
            missing = sorted(set(manifest["blobs"]) - set(data.files))
            if missing:
                raise IndexFileError(f"index set file {str(path)!r} lacks {len(missing)} arrays "
                                     f"(first {missing[0]!r}): truncated or corrupt; rebuild it")
            cache: dict[str, np.ndarray] = {}

            def get(logical: str, required: bool = True):
                if logical not in keys:
                    if required:
                        raise IndexFileError(f"index set file {str(path)!r} lacks {logical!r}: rebuild it")
                    return None
                blob = keys[logical]
                if blob not in cache:
                    value = data[blob]
                    dtype, shape = manifest["blobs"][blob]
                    if value.dtype.str != dtype or list(value.shape) != shape:
                        raise IndexFileError(f"index set file {str(path)!r}: array {logical!r} has "
                                             f"{value.dtype.str}{value.shape}, the manifest says {dtype}{shape}")
                    cache[blob] = value
                value = cache[blob]
                return value.astype(np.int64) if value.dtype == np.int32 else value

            neutral = get("set/neutral")
            basis = get("set/basis")
            rig = None
            if manifest["rig"] is not None:
                rig = JawRig(get("rig/origin"), get("rig/axis"), get("rig/skin_weights"),
                             translation=manifest["rig"]["translation"])
            entries = []
            for k, meta in enumerate(manifest["entries"]):
                shape_map = get(f"entry{k}/shape_map")
                values = {}
                for name in _LGI_FIELDS:
                    if name == "shapes":
                        continue
                    value = get(f"entry{k}/{name}")
                    if name == "params":
                        value = json.loads(str(value))
                    elif name in _LGI_STRING_FIELDS:
                        value = str(value)
                    elif name == "marker_region":
                        value = int(value)
                    values[name] = value
                reference = None if meta["reference"] is None else np.array(meta["reference"])
                _, shapes = entry_neutral_and_shapes(neutral, basis, shape_map, rig, reference)
                values["shapes"] = np.concatenate([np.zeros((1,) + shapes.shape[1:], np.float32), shapes])
                if values["shapes"].shape[0] != meta["n_shapes"]:
                    raise IndexFileError(f"index set file {str(path)!r}: entry {meta['name']!r} has "
                                         f"{values['shapes'].shape[0]} shapes, the manifest says {meta['n_shapes']}")
                entries.append(IndexEntry(
                    name=meta["name"], index=LgiIndex(**values), shape_map=shape_map, reference=reference,
                    core=None if meta["core"] is None else np.array(meta["core"]),
                    members=None if meta["members"] is None else np.array(meta["members"]), tag=meta["tag"]))
            result = IndexSet(
                kind=manifest["kind"], entries=entries, neutral=neutral, basis=basis,
                basis_names=tuple(manifest["basis_names"]), basis_jaw=get("set/basis_jaw", required=False),
                rest_geodesic_distances=get("set/rest_geodesic_distances"),
                rest_stitch=(get("set/rest_stitch_offsets"), get("set/rest_stitch_bundles"),
                             get("set/rest_stitch_weights")),
                rig=rig, params=manifest["params"], dataset_fingerprint=manifest["dataset_fingerprint"],
                layout_fingerprint=manifest["layout_fingerprint"])
    except IndexFileError:
        raise
    except (*NPZ_READ_ERRORS, ValueError) as exc:
        raise IndexFileError(f"index set file {str(path)!r} is truncated or corrupt "
                             f"({read_error_text(exc)})") from None
    if dataset_fingerprint is not None and dataset_fingerprint != result.dataset_fingerprint:
        raise IndexFileError(f"index set file {str(path)!r} is stale: it was built from another dataset")
    if layout_fingerprint is not None and layout_fingerprint != result.layout_fingerprint:
        raise IndexFileError(f"index set file {str(path)!r} is stale: it was built for another marker layout")
    return result


def rest_stitching_arrays(dataset, layout, weight_method: str = "exact", weight_resolution: int = BuildParams.weight_resolution):
    """Geodesic distances (float32) and full-presence stitching weights on ``dataset``'s neutral.

    The same stages as :func:`lgi_gpu.core.pipeline.build_index`'s stage 1, so the rest blend of a set
    built from a dataset equals the blend of that dataset's plain index.
    """

    distances = StitchingData.build(dataset, layout).distances.astype(np.float32)
    stitching = mesh_stitching(dataset.neutral.astype(np.float32), dataset.faces, dataset.uv.astype(np.float32),
                               dataset.face_uv, dataset.marker_region, layout.names, layout.triangles,
                               layout.barycentric, distances)
    full = tuple(stitching_weights(stitching, np.ones(layout.n_bundles, dtype=bool), weight_method,
                                   weight_resolution))
    return distances, full, stitching
