"""The data model: a dataset of facial shapes, a bundle layout, solve results, and the jaw rig.

Every array is validated at construction, so a bad input fails here with a message that names it,
never deep inside a stage. Dtype policy: positions and displacements are stored as given (float32 or
float64) and promoted to float64 by the NumPy oracle; integer arrays are int64.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np

from lgi_gpu.io.npz import NPZ_READ_ERRORS, read_error_text, require_npz_archive

__all__ = ["Dataset", "BundleLayout", "SolveResult", "JawRig", "fingerprint_arrays", "missing_markers"]


def _finite(name: str, array: np.ndarray) -> None:
    if not np.all(np.isfinite(array)):
        bad = int(np.count_nonzero(~np.isfinite(array)))
        raise ValueError(f"{name} holds {bad} NaN or infinite values; every entry must be finite")


def _float_array(name: str, value, ndim: int, last: int | None = None) -> np.ndarray:
    try:
        array = np.asarray(value)
    except Exception as exc:  # ragged lists and the like
        raise ValueError(f"{name} is not an array: {exc}") from None
    if array.dtype.kind not in "fiu":
        raise ValueError(f"{name} must be numeric, got dtype {array.dtype}")
    if array.dtype.kind in "iu":
        array = array.astype(np.float64)
    if array.ndim != ndim or (last is not None and array.shape[-1] != last):
        want = f"{ndim}-d" + (f" with last axis {last}" if last is not None else "")
        raise ValueError(f"{name} must be a {want} array, got shape {array.shape}")
    return array


def _index_array(name: str, value, ndim: int, upper: int, last: int | None = None) -> np.ndarray:
    array = np.asarray(value)
    if array.dtype.kind not in "iu":
        if array.dtype.kind == "f" and array.size and np.all(np.isfinite(array)) and np.all(array == np.round(array)):
            array = array.astype(np.int64)
        elif array.size == 0:
            array = array.astype(np.int64)
        else:
            raise ValueError(f"{name} must hold integer indices, got dtype {array.dtype}")
    array = array.astype(np.int64)
    if array.ndim != ndim or (last is not None and array.shape[-1] != last):
        want = f"{ndim}-d" + (f" with last axis {last}" if last is not None else "")
        raise ValueError(f"{name} must be a {want} array, got shape {array.shape}")
    if array.size and (array.min() < 0 or array.max() >= upper):
        raise ValueError(
            f"{name} holds indices in [{array.min()}, {array.max()}], outside the valid range [0, {upper})"
        )
    return array


def missing_markers(markers: np.ndarray) -> np.ndarray:
    """(F, J) bool: the markers (F, J, 3) with a NaN coordinate.

    The same as ``np.isnan(markers).any(axis=2)``, which NumPy reduces over the short axis about ten
    times slower (2.4 against 0.2 ms for a 1000-frame, 150-marker take)."""
    markers = np.asarray(markers)
    return np.isnan(markers[..., 0]) | np.isnan(markers[..., 1]) | np.isnan(markers[..., 2])


def fingerprint_arrays(*arrays: np.ndarray, extra: str = "") -> str:
    """SHA-256 over the bytes, shapes and dtypes of ``arrays`` (and a string)."""
    digest = hashlib.sha256()
    for array in arrays:
        array = np.ascontiguousarray(array)
        digest.update(f"{array.dtype.str}{array.shape}".encode())
        digest.update(array.tobytes() if array.dtype.hasobject else memoryview(array.reshape(-1)).cast("B"))
    digest.update(extra.encode())
    return digest.hexdigest()


# eq=False on every dataclass that holds arrays (here, the index, the stitching state): a generated ==
# would compare the arrays, which have no truth value, and raise; identity is what caches and lookups need.
@dataclass(frozen=True, eq=False)
class Dataset:
    """A neutral mesh and facial shapes on its topology.

    Parameters
    ----------
    neutral : (V, 3) float array
        Neutral vertex positions (the ICT face is in centimetres).
    faces : (F, 3) or (F, 4) int array
        Triangles or quads indexing ``neutral``.
    uv : (U, 2) float array
        Texture coordinates of one UV chart.
    face_uv : (F, 3) or (F, 4) int array
        Per-corner index into ``uv``; a vertex on a UV seam owns several uvs.
    shapes : (S, V, 3) float array
        Per-vertex displacement of each shape from ``neutral``.
    names : sequence of S str
        Shape names, unique.
    tags : dict of str to (S,) bool array, optional
        Criteria per shape (``happy``, ``angry``, ...), for several point clouds per bundle.
    jaw : (S, P) float array, optional
        Jaw parameters of each shape.
    marker_region : int, optional
        Vertices ``[0, marker_region)`` are where markers may go (the narrow face area) and where
        verification measures error; defaults to every vertex.
    """

    neutral: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    face_uv: np.ndarray
    shapes: np.ndarray
    names: tuple[str, ...]
    tags: dict[str, np.ndarray] = field(default_factory=dict)
    jaw: np.ndarray | None = None
    marker_region: int | None = None

    def __post_init__(self) -> None:
        neutral = _float_array("neutral", self.neutral, 2, 3)
        if neutral.shape[0] < 3:
            raise ValueError(f"neutral must have at least 3 vertices, got {neutral.shape[0]}")
        _finite("neutral", neutral)
        n_vertices = neutral.shape[0]
        faces = _index_array("faces", self.faces, 2, n_vertices)
        if faces.shape[0] == 0 or faces.shape[1] not in (3, 4):
            raise ValueError(f"faces must be a non-empty (F, 3) or (F, 4) array, got shape {faces.shape}")
        uv = _float_array("uv", self.uv, 2, 2)
        _finite("uv", uv)
        face_uv = _index_array("face_uv", self.face_uv, 2, uv.shape[0])
        if face_uv.shape != faces.shape:
            raise ValueError(f"face_uv must have the shape of faces {faces.shape}, got {face_uv.shape}")
        shapes = _float_array("shapes", self.shapes, 3, 3)
        if shapes.shape[0] == 0:
            raise ValueError("shapes is empty: a dataset needs at least one shape")
        if shapes.shape[1] != n_vertices:
            raise ValueError(
                f"shapes have {shapes.shape[1]} vertices but neutral has {n_vertices}: "
                "every shape must be on the neutral's topology"
            )
        _finite("shapes", shapes)
        names = tuple(str(n) for n in self.names)
        if len(names) != shapes.shape[0]:
            raise ValueError(f"names has {len(names)} entries for {shapes.shape[0]} shapes")
        if len(set(names)) != len(names):
            raise ValueError("names must be unique")
        tags = {}
        for key, value in dict(self.tags).items():
            mask = np.asarray(value, dtype=bool)
            if mask.shape != (shapes.shape[0],):
                raise ValueError(f"tags[{key!r}] must be a ({shapes.shape[0]},) bool array, got {mask.shape}")
            tags[str(key)] = mask
        jaw = self.jaw
        if jaw is not None:
            jaw = _float_array("jaw", jaw, 2)
            if jaw.shape[0] != shapes.shape[0]:
                raise ValueError(f"jaw must have one row per shape ({shapes.shape[0]}), got {jaw.shape}")
            _finite("jaw", jaw)
        region = n_vertices if self.marker_region is None else int(self.marker_region)
        if not 0 < region <= n_vertices:
            raise ValueError(f"marker_region must be in (0, {n_vertices}], got {region}")
        for key, value in [("neutral", neutral), ("faces", faces), ("uv", uv), ("face_uv", face_uv),
                           ("shapes", shapes), ("names", names), ("tags", tags), ("jaw", jaw),
                           ("marker_region", region)]:
            object.__setattr__(self, key, value)

    @property
    def n_vertices(self) -> int:
        return self.neutral.shape[0]

    @property
    def n_shapes(self) -> int:
        return self.shapes.shape[0]

    def triangles(self) -> np.ndarray:
        """(T, 3) int array: the faces split into triangles (quads along their 0-2 diagonal)."""
        return _triangulate(self.faces)

    def triangle_uvs(self) -> np.ndarray:
        """(T, 3) int array: ``face_uv`` split like :meth:`triangles`."""
        return _triangulate(self.face_uv)

    def vertex_uv(self) -> np.ndarray:
        """(V, 2) float64: one uv per vertex, the mean of a seam vertex's uvs."""
        sums = np.zeros((self.n_vertices, 2))
        counts = np.zeros(self.n_vertices)
        pairs = np.unique(np.stack([self.faces.ravel(), self.face_uv.ravel()], axis=1), axis=0)
        np.add.at(sums, pairs[:, 0], self.uv[pairs[:, 1]].astype(np.float64))
        np.add.at(counts, pairs[:, 0], 1.0)
        unused = counts == 0
        counts[unused] = 1.0
        result = sums / counts[:, None]
        result[unused] = np.nan
        return result

    def fingerprint(self) -> str:
        tag_text = ",".join(f"{k}:{np.flatnonzero(v).tolist()}" for k, v in sorted(self.tags.items()))
        arrays = [self.neutral, self.faces, self.uv, self.face_uv, self.shapes]
        if self.jaw is not None:
            arrays.append(self.jaw)
        return fingerprint_arrays(*arrays, extra="|".join(self.names) + tag_text + f"|{self.marker_region}")


def _triangulate(faces: np.ndarray) -> np.ndarray:
    if faces.shape[1] == 3:
        return faces.copy()
    return np.concatenate([faces[:, [0, 1, 2]], faces[:, [0, 2, 3]]], axis=0)


@dataclass(frozen=True, eq=False)
class BundleLayout:
    """Named surface points on the neutral: where each marker ("bundle") sits.

    Parameters
    ----------
    names : sequence of J str
        Marker names, unique.
    triangles : (J, 3) int array
        Vertex indices of the triangle holding each bundle.
    barycentric : (J, 3) float array
        Barycentric coordinates in that triangle, non-negative, summing to 1. A bundle on a
        vertex has one coordinate equal to 1.
    offsets : (J, 3) float array, optional
        Where each marker sits relative to its surface point on the neutral (dataset units): zero
        for a marker on the skin of the mesh's marker region; a marker on the skin beyond it (a
        forehead row above the face area) keeps its offset, so that the solve puts the surface
        point under the marker, not the surface on the marker. Default zero.
    """

    names: tuple[str, ...]
    triangles: np.ndarray
    barycentric: np.ndarray
    offsets: np.ndarray | None = None

    def __post_init__(self) -> None:
        names = tuple(str(n) for n in self.names)
        if len(names) == 0:
            raise ValueError("the bundle layout is empty: it needs at least one bundle")
        if len(set(names)) != len(names):
            dupes = sorted({n for n in names if names.count(n) > 1})
            raise ValueError(f"bundle names must be unique; repeated: {dupes[:5]}")
        triangles = np.asarray(self.triangles)
        if triangles.dtype.kind not in "iu":
            raise ValueError(f"bundle triangles must hold integer vertex indices, got dtype {triangles.dtype}")
        triangles = triangles.astype(np.int64)
        if triangles.shape != (len(names), 3):
            raise ValueError(f"bundle triangles must have shape ({len(names)}, 3), got {triangles.shape}")
        if triangles.min() < 0:
            raise ValueError("bundle triangles hold negative vertex indices")
        bary = _float_array("bundle barycentric", self.barycentric, 2, 3).astype(np.float64)
        if bary.shape[0] != len(names):
            raise ValueError(f"bundle barycentric must have shape ({len(names)}, 3), got {bary.shape}")
        _finite("bundle barycentric", bary)
        if np.any(bary < -1e-9) or np.any(np.abs(bary.sum(axis=1) - 1.0) > 1e-6):
            raise ValueError("bundle barycentric coordinates must be non-negative and sum to 1")
        bary = np.clip(bary, 0.0, None)
        bary /= bary.sum(axis=1, keepdims=True)
        offsets = np.zeros((len(names), 3)) if self.offsets is None else \
            _float_array("bundle offsets", self.offsets, 2, 3).astype(np.float64)
        if offsets.shape != (len(names), 3):
            raise ValueError(f"bundle offsets must have shape ({len(names)}, 3), got {offsets.shape}")
        _finite("bundle offsets", offsets)
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "triangles", triangles)
        object.__setattr__(self, "barycentric", bary)
        object.__setattr__(self, "offsets", offsets)

    @property
    def n_bundles(self) -> int:
        return len(self.names)

    @classmethod
    def from_vertices(cls, names, vertices) -> "BundleLayout":
        """A layout whose bundles sit exactly on mesh vertices."""
        vertices = np.asarray(vertices)
        if vertices.dtype.kind not in "iu":
            raise ValueError(f"bundle vertices must be integer indices, got dtype {vertices.dtype}")
        vertices = vertices.astype(np.int64).reshape(-1)
        bary = np.zeros((vertices.size, 3))
        bary[:, 0] = 1.0
        return cls(tuple(names), np.repeat(vertices[:, None], 3, axis=1), bary)

    def check_against(self, dataset: Dataset) -> None:
        """Raise ValueError unless every bundle lies on ``dataset``'s mesh, in its marker region."""
        if self.triangles.max() >= dataset.n_vertices:
            raise ValueError(
                f"bundle layout refers to vertex {int(self.triangles.max())} but the dataset has "
                f"{dataset.n_vertices} vertices"
            )
        used = np.where(self.barycentric > 0, self.triangles, -1)
        outside = np.any(used >= dataset.marker_region, axis=1)
        if np.any(outside):
            bad = [self.names[i] for i in np.flatnonzero(outside)[:5]]
            raise ValueError(f"bundles {bad} lie outside the dataset's marker region "
                             f"(vertices [0, {dataset.marker_region}))")
        # Each bundle pins the vertices of its triangle to its own local geometry, so two bundles
        # may not share a vertex: the surface could not pass through both.
        owner: dict[int, int] = {}
        for j in range(self.n_bundles):
            for vertex in set(used[j][used[j] >= 0].tolist()):
                if vertex in owner:
                    raise ValueError(
                        f"bundles {self.names[owner[vertex]]!r} and {self.names[j]!r} share mesh vertex "
                        f"{vertex}; bundles must sit on distinct vertices and triangles"
                    )
                owner[vertex] = j

    def positions(self, vertices: np.ndarray) -> np.ndarray:
        """Bundle surface points on one or many meshes.

        Parameters
        ----------
        vertices : (..., V, 3) float array

        Returns
        -------
        (..., J, 3) float64 array
        """
        vertices = np.asarray(vertices, dtype=np.float64)
        corners = vertices[..., self.triangles, :]  # (..., J, 3, 3)
        return np.einsum("...jcd,jc->...jd", corners, self.barycentric)

    def fingerprint(self) -> str:
        # Offsets join the fingerprint only when there are any: a layout without keeps its fingerprint.
        arrays = (self.triangles, self.barycentric) + ((self.offsets,) if self.offsets.any() else ())
        return fingerprint_arrays(*arrays, extra="|".join(self.names))


@dataclass(frozen=True, eq=False)
class SolveResult:
    """What a solve gives, per frame and bundle, and the dense meshes.

    Attributes
    ----------
    simplex : (N, J) int64
        Global id of the chosen simplex per frame and bundle; -1 for a missing marker.
    shape_ids : (N, J, 4) int64
        The chosen simplex's shape ids (0 = neutral, k = dataset shape k-1).
    weights : (N, J, 4) float64
        Convex barycentric weights of the (projected) bundle in that simplex.
    inside : (N, J) bool
        True where a simplex contained the bundle, False where it was projected (or missing).
    residual : (N, J, 3) float64
        Bundle minus the point its weights reproduce: zero inside, the projection offset outside.
    present : (N, J) bool
        Markers that were given (not NaN).
    vertices : (N, V, 3) float array
        Reconstructed meshes, in the backend's vertex dtype (float64 NumPy, float32 Warp).
    method : {"paper", "fit"}
        The solve that made it (``lgi_gpu.core.pipeline.SolveParams.method``). A "fit" result has no
        simplices: ``simplex`` is -1, ``shape_ids`` 0, ``weights`` (1, 0, 0, 0), ``inside`` False,
        and ``residual`` is each present marker minus its point on the surface.
    noise_mm : (float, float) or None
        "fit": the marker noise assumed (mm, across and along depth), given or estimated.
    fitted_markers : (N, J, 3) float array or None
        "fit": the markers the fit used (after the temporal filter): where ``present`` is False, the
        filter's estimate it filled the occlusion with, or NaN where it filled none.
    """

    simplex: np.ndarray
    shape_ids: np.ndarray
    weights: np.ndarray
    inside: np.ndarray
    residual: np.ndarray
    present: np.ndarray
    vertices: np.ndarray
    method: str = "paper"
    noise_mm: tuple | None = None
    fitted_markers: np.ndarray | None = None

    @property
    def n_frames(self) -> int:
        return self.vertices.shape[0]

    def file_arrays(self, bundle_names, shape_names) -> dict:
        """The arrays of a result file (``lgi solve``'s and ``lgi batch``'s), NumPy only, no objects."""
        arrays = dict(vertices=np.asarray(self.vertices, dtype=np.float32), simplex=self.simplex,
                      shape_ids=self.shape_ids, weights=self.weights, inside=self.inside, residual=self.residual,
                      present=self.present, bundle_names=np.asarray(bundle_names), shape_names=np.asarray(shape_names),
                      method=np.array(self.method), empty_frames=~np.asarray(self.present).any(axis=1))
        if self.method == "fit":
            # The default solve: the noise it assumed and the (filtered) markers it fitted.
            arrays["noise_mm"] = np.asarray(self.noise_mm, dtype=np.float64)
            arrays["fitted_markers"] = np.asarray(self.fitted_markers, dtype=np.float32)
        return arrays


class JawRig:
    """A hinge jaw skinned by linear blend skinning.

    Parameters
    ----------
    origin : (3,) float array
        A point on the hinge axis.
    axis : (3,) float array
        Hinge direction (normalised here); positive angles turn by the right-hand rule.
    skin_weights : (V,) float array in [0, 1]
        How much of the jaw motion each vertex follows.
    translation : bool
        Parameters are ``(theta,)`` or, with translation, ``(theta, tx, ty, tz)`` (a slide of the
        jaw, blended by the same skin weights).
    """

    def __init__(self, origin, axis, skin_weights, *, translation: bool = False) -> None:
        origin = np.asarray(origin, dtype=np.float64).reshape(-1)
        axis = np.asarray(axis, dtype=np.float64).reshape(-1)
        skin = np.asarray(skin_weights, dtype=np.float64).reshape(-1)
        if origin.shape != (3,) or axis.shape != (3,):
            raise ValueError(f"origin and axis must be 3-vectors, got {origin.shape} and {axis.shape}")
        length = np.linalg.norm(axis)
        if not np.isfinite(length) or length == 0:
            raise ValueError("axis must be a finite non-zero vector")
        if not np.all(np.isfinite(skin)) or skin.min(initial=0.0) < 0 or skin.max(initial=0.0) > 1:
            raise ValueError("skin_weights must be finite and in [0, 1]")
        self.origin = origin
        self.axis = axis / length
        self.skin_weights = skin
        self.translation = bool(translation)

    @classmethod
    def from_actor(cls, actor, *, translation: bool = False) -> "JawRig":
        """The hinge of an :class:`lgi_gpu.datasets.ict.ActorFace` (its ground truth jaw, angle = parameter)."""
        return cls(actor.jaw_hinge_origin, actor.jaw_hinge_axis, actor.jaw_skin_weights, translation=translation)

    @classmethod
    def read_npz(cls, path) -> "JawRig":
        """A rig saved as an NPZ of ``origin``, ``axis``, ``skin_weights`` and optionally ``translation``.

        Raises
        ------
        ValueError
            Naming the file: not an NPZ archive, a member missing, or values the rig refuses.
        """
        require_npz_archive(path, "a rig NPZ", "save origin, axis and skin_weights with np.savez")
        try:
            with open(path, "rb") as stream, np.load(stream, allow_pickle=False) as data:
                missing = [k for k in ("origin", "axis", "skin_weights") if k not in data.files]
                if missing:
                    raise ValueError(f"a rig NPZ needs keys origin, axis, skin_weights; lacks {missing}")
                translation = bool(data["translation"]) if "translation" in data.files else False
                return cls(data["origin"], data["axis"], data["skin_weights"], translation=translation)
        except ValueError as exc:   # the rig's own refusal, or numpy's (several lines: its first)
            raise ValueError(f"{path}: {read_error_text(exc).removeprefix('ValueError: ')}") from None
        except NPZ_READ_ERRORS as exc:
            raise ValueError(f"{path}: not a readable rig NPZ ({read_error_text(exc)})") from None

    @property
    def n_params(self) -> int:
        return 4 if self.translation else 1

    @property
    def n_vertices(self) -> int:
        return int(self.skin_weights.size)

    def bundle_skin(self, layout: BundleLayout) -> np.ndarray:
        """(J,) each bundle's skin weight: the barycentric blend of its triangle corners'."""
        return np.einsum("jc,jc->j", self.skin_weights[layout.triangles], layout.barycentric)

    def params(self, jaw, n_frames: int | None = None) -> np.ndarray:
        """Jaw parameters as a float64 ``(..., P)`` array (a bare angle or angles get zero translation)."""
        jaw = np.asarray(jaw, dtype=np.float64)
        if n_frames is not None and jaw.ndim == 1 and jaw.shape[0] == n_frames and not (
                n_frames == self.n_params and self.n_params > 1):
            jaw = jaw[:, None]
        if jaw.ndim == 0:
            jaw = jaw[None]
        if jaw.shape[-1] == 1 and self.n_params == 4:
            jaw = np.concatenate([jaw, np.zeros(jaw.shape[:-1] + (3,))], axis=-1)
        if jaw.shape[-1] != self.n_params:
            raise ValueError(f"jaw parameters must have {self.n_params} values per frame "
                             f"({'theta, tx, ty, tz' if self.translation else 'theta'}), got shape {jaw.shape}")
        if not np.all(np.isfinite(jaw)):
            raise ValueError("jaw parameters hold NaN or infinite values")
        if n_frames is not None and (jaw.ndim != 2 or jaw.shape[0] != n_frames):
            raise ValueError(f"jaw parameters must have one row per frame ({n_frames}), got shape {jaw.shape}")
        return jaw

    def _z(self, params, skin):
        theta = params[..., 0][..., None]
        return 1.0 - skin + skin * np.exp(1j * theta)

    def repose(self, points, source=None, target=None, skin=None) -> np.ndarray:
        """``T(target) T(source)^-1 points``: from one jaw pose to another (None = the rest pose).

        Parameters
        ----------
        points : (..., n, 3) float array
        source, target : (..., P) or (P,) float arrays, optional
            Jaw parameters, with the leading axes of ``points`` (or none, shared by all).
        skin : (n,) float array, optional
            Skin weight of each point; default the rig's per-vertex weights (n = V).

        Returns
        -------
        (..., n, 3) float64
        """
        p = np.asarray(points, dtype=np.float64)
        skin = self.skin_weights if skin is None else np.asarray(skin, dtype=np.float64)
        if p.shape[-2] != skin.shape[0]:
            raise ValueError(f"points have {p.shape[-2]} rows but there are {skin.shape[0]} skin weights")
        zero = np.zeros(self.n_params)
        src = zero if source is None else np.asarray(source, dtype=np.float64)
        tgt = zero if target is None else np.asarray(target, dtype=np.float64)
        z_src, z_tgt = self._z(src, skin), self._z(tgt, skin)
        if np.any(np.abs(z_src) < 1e-9):
            raise ValueError("the source jaw pose is not invertible (a half-skinned vertex turned by pi)")
        z = z_tgt / z_src
        q = p - self.origin
        if self.translation and source is not None:
            q = q - skin[:, None] * src[..., None, 1:4]
        along = (q @ self.axis)[..., None] * self.axis
        out = self.origin + along + z.real[..., None] * (q - along) + z.imag[..., None] * np.cross(self.axis, q)
        if self.translation and target is not None:
            out = out + skin[:, None] * tgt[..., None, 1:4]
        return out

    def skin(self, points, jaw, skin=None) -> np.ndarray:
        """``T(jaw) points``."""
        return self.repose(points, target=jaw, skin=skin)

    def unskin(self, points, jaw, skin=None) -> np.ndarray:
        """``T(jaw)^-1 points``."""
        return self.repose(points, source=jaw, skin=skin)
