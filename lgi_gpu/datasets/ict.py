"""The ICT face, ARKit takes, and a non-linear actor built on them.

The shipped ICT FaceKit face (``lgi_gpu/data/ict_face.npz``) is a *linear* rig: 53 expression
displacements that add. Real skin does not add, and a benchmark whose ground truth is a linear sum of
the very shapes a blendshape baseline fits is rigged for that baseline. :class:`ActorFace` therefore
evaluates the ICT shapes non-linearly (a jaw that really rotates about a hinge, and combination
correctives), and :func:`make_rom_dataset` samples an actor's captured range of motion through it.

Units are those of the ICT face: centimetres.
"""

from __future__ import annotations

import csv
import functools
import io
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from lgi_gpu.core.model import Dataset

__all__ = [
    "HELD_OUT_TAKE",
    "IctFace",
    "ArkitTake",
    "ActorFace",
    "load_ict_face",
    "read_arkit_csv",
    "load_embedded_take",
    "embedded_take_names",
    "make_rom_dataset",
    "other_identity_dataset",
    "identity_actor",
    "default_dataset",
]

#: The shipped performance no default dataset contains: the demo's, the preview's and the report's take.
HELD_OUT_TAKE = "S07-001"

_FACE_FILE = "ict_face.npz"
_TAKES_FILE = "arkit_takes.npz"


# --------------------------------------------------------------------------------------------------
# The ICT face


@dataclass(frozen=True, eq=False)
class IctFace:
    """The ICT FaceKit "full face area" (read-only arrays).

    Attributes
    ----------
    neutral : (V, 3) float32
        Generic neutral vertex positions, in cm (V = 9409).
    faces : (F, 4) int64
        Quad faces indexing ``neutral``.
    uv : (U, 2) float32
        Texture coordinates of the single UV chart.
    face_uv : (F, 4) int64
        Per-corner index into ``uv`` (seam vertices own several uvs).
    expression_names : tuple of 53 str
        ARKit-style names with ``_L``/``_R`` suffixes.
    expressions : (53, V, 3) float32
        Displacement of each expression from ``neutral``.
    identity_names : tuple of str
        ``identity000`` ...
    identities : (I, V, 3) float32
        Identity PCA modes as displacements (an actor = neutral + sum c_i mode_i, c_i ~ N(0, 1)).
    landmarks_68 : (68,) int64
        Multi-PIE 68 landmark vertex indices.
    narrow_face_vertex_count : int
        Vertices ``[0, narrow_face_vertex_count)`` are the narrow face area, where markers go.
    """

    neutral: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    face_uv: np.ndarray
    expression_names: tuple[str, ...]
    expressions: np.ndarray
    identity_names: tuple[str, ...]
    identities: np.ndarray
    landmarks_68: np.ndarray
    narrow_face_vertex_count: int

    @property
    def n_vertices(self) -> int:
        return self.neutral.shape[0]

    def __repr__(self) -> str:
        return (f"IctFace({self.n_vertices} vertices, {self.faces.shape[0]} quads, "
                f"{len(self.expression_names)} expressions, {self.identities.shape[0]} identities)")

    def expression(self, name: str) -> np.ndarray:
        """(V, 3) float32: the displacement of the expression ``name``."""
        try:
            return self.expressions[self.expression_names.index(name)]
        except ValueError:
            raise ValueError(f"no ICT expression named {name!r}") from None


def _readonly(array: np.ndarray) -> np.ndarray:
    array = np.ascontiguousarray(array)
    array.setflags(write=False)
    return array


@functools.lru_cache(maxsize=1)
def load_ict_face() -> IctFace:
    """Read the shipped ICT face.

    Returns
    -------
    IctFace
        One shared instance (the arrays are read-only, so sharing it is safe).
    """
    ref = resources.files("lgi_gpu.data").joinpath(_FACE_FILE)
    with ref.open("rb") as handle, np.load(handle, allow_pickle=False) as data:
        return IctFace(
            neutral=_readonly(data["neutral"].astype(np.float32)),
            faces=_readonly(data["faces"].astype(np.int64)),
            uv=_readonly(data["uv"].astype(np.float32)),
            face_uv=_readonly(data["face_uv"].astype(np.int64)),
            expression_names=tuple(str(n) for n in data["expression_names"]),
            expressions=_readonly(data["expressions"].astype(np.float32)),
            identity_names=tuple(str(n) for n in data["identity_names"]),
            identities=_readonly(data["identities"].astype(np.float32)),
            landmarks_68=_readonly(data["landmarks_68"].astype(np.int64)),
            narrow_face_vertex_count=int(data["narrow_face_vertex_count"]),
        )


# --------------------------------------------------------------------------------------------------
# ARKit takes


@dataclass(frozen=True, eq=False)
class ArkitTake:
    """One facial performance as ICT expression weights.

    Attributes
    ----------
    weights : (N, 53) float64
        Per-frame weights in [0, 1], columns in ICT ``expression_names`` order.
    fps : float
        Frames per second.
    name : str
        The take's name (file stem for a CSV).
    """

    weights: np.ndarray
    fps: float
    name: str

    @property
    def n_frames(self) -> int:
        return self.weights.shape[0]


def _arkit_targets(column: str, ict_names: tuple[str, ...]) -> list[int]:
    """ICT expression indices an ARKit column drives ([] for TongueOut and non-blendshape columns)."""
    base = column[:1].lower() + column[1:]
    for side, suffix in (("Left", "_L"), ("Right", "_R")):
        if base.endswith(side) and base[: -len(side)] + suffix in ict_names:
            return [ict_names.index(base[: -len(side)] + suffix)]
    if base in ict_names:  # jawLeft, mouthLeft, jawOpen ...: ICT has no side suffix there
        return [ict_names.index(base)]
    # BrowInnerUp and CheekPuff are one ARKit shape but two ICT halves: drive both.
    if base + "_L" in ict_names and base + "_R" in ict_names:
        return [ict_names.index(base + "_L"), ict_names.index(base + "_R")]
    return []


def _timecode_frames(code: str) -> tuple[float, int] | None:
    """(seconds since midnight, frame field) of a ``HH:MM:SS:FF.fff`` timecode, or None."""
    parts = code.strip().split(":")
    if len(parts) != 4:
        return None
    try:
        hours, minutes, seconds = (int(p) for p in parts[:3])
        frame = float(parts[3])
    except ValueError:
        return None
    return hours * 3600.0 + minutes * 60.0 + seconds, int(frame)


def _infer_fps(timecodes: list[str]) -> float:
    """Capture rate from Live Link timecodes; 30 when they cannot tell.

    Live Link Face stamps frames with a timecode whose frame field runs at the timecode rate
    (often 60) while the take is recorded at a divisor of it (30 fps: every other frame).
    """
    parsed = [_timecode_frames(c) for c in timecodes]
    if len(parsed) < 3 or any(p is None for p in parsed):
        return 30.0
    top = max(p[1] for p in parsed) + 1
    rate = next((r for r in (24, 25, 30, 48, 50, 60, 120, 240) if r >= top), None)
    if rate is None:
        return 30.0
    frames = np.array([p[0] * rate + p[1] for p in parsed])
    steps = np.diff(frames)
    steps = steps[steps > 0]
    if steps.size == 0:
        return 30.0
    return float(rate / np.median(steps))


def read_arkit_csv(path, *, fps: float | None = None) -> ArkitTake:
    """Read a Live Link Face CSV (ARKit blendshape weights per frame).

    Rows where tracking was lost (``BlendShapeCount`` 0, or too few fields) are skipped; weights are
    clamped to [0, 1]; ``BrowInnerUp`` and ``CheekPuff`` drive both ICT halves; ``TongueOut`` is
    dropped (ICT has no tongue).

    Parameters
    ----------
    path : str or path-like
        The CSV file.
    fps : float, optional
        Frame rate; inferred from the timecodes (30 when they cannot tell) if not given.

    Returns
    -------
    ArkitTake
        ``weights`` (N, 53) float64 in ICT expression order.

    Raises
    ------
    ValueError
        On a missing or malformed header, a non-numeric weight, or no tracked frame; the message
        names the file (and the row).
    """
    path = Path(path)
    ict_names = load_ict_face().expression_names
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: cannot read ARKit CSV: {exc}") from None
    rows = csv.reader(io.StringIO(text))
    header = next(rows, None)
    if header is None:
        raise ValueError(f"{path}: empty file, expected a Live Link Face CSV header")
    header = [h.strip() for h in header]
    if len(header) < 3 or header[0] != "Timecode" or header[1] != "BlendShapeCount":
        raise ValueError(
            f"{path}: bad header {header[:3]}...; a Live Link Face CSV starts with "
            "'Timecode,BlendShapeCount,EyeBlinkLeft,...'"
        )
    columns: list[tuple[int, list[int]]] = []
    covered: set[int] = set()
    for index, column in enumerate(header[2:], start=2):
        targets = _arkit_targets(column, ict_names)
        if targets:
            columns.append((index, targets))
            covered.update(targets)
    missing = [ict_names[i] for i in range(len(ict_names)) if i not in covered]
    if missing:
        raise ValueError(f"{path}: header lacks the ARKit columns for ICT expressions {missing[:6]}")
    needed = max(index for index, _ in columns) + 1

    weights, timecodes = [], []
    for row_number, row in enumerate(rows, start=2):
        if len(row) < needed:  # tracking lost (or a blank line): no weights in this row
            continue
        try:
            if float(row[1]) == 0:  # BlendShapeCount 0: tracking lost
                continue
            frame = np.zeros(len(ict_names))
            for index, targets in columns:
                frame[targets] = float(row[index])
        except ValueError as exc:
            raise ValueError(f"{path}, row {row_number}: non-numeric value ({exc})") from None
        if not np.all(np.isfinite(frame)):
            raise ValueError(f"{path}, row {row_number}: NaN or infinite weight")
        weights.append(frame)
        timecodes.append(row[0])
    if not weights:
        raise ValueError(f"{path}: no tracked frame (every row lost tracking or the file has no rows)")
    result = np.clip(np.array(weights, dtype=np.float64), 0.0, 1.0)
    rate = float(fps) if fps is not None else _infer_fps(timecodes)
    return ArkitTake(weights=result, fps=rate, name=path.stem)


def embedded_take_names() -> tuple[str, ...]:
    """Names of the takes shipped in ``arkit_takes.npz``."""
    ref = resources.files("lgi_gpu.data").joinpath(_TAKES_FILE)
    with ref.open("rb") as handle, np.load(handle, allow_pickle=False) as data:
        return tuple(k for k in data.files if k not in ("names", "fps"))


def load_embedded_take(name: str) -> ArkitTake:
    """One of the shipped ARKit takes (``alex_rom_3``, ``alex_rom_4``, ``S07-001``).

    Returns
    -------
    ArkitTake
        ``weights`` (N, 53) float64 in ICT expression order.
    """
    ref = resources.files("lgi_gpu.data").joinpath(_TAKES_FILE)
    with ref.open("rb") as handle, np.load(handle, allow_pickle=False) as data:
        if name not in data.files or name in ("names", "fps"):
            known = [k for k in data.files if k not in ("names", "fps")]
            raise ValueError(f"no embedded take named {name!r}; known takes: {known}")
        names = tuple(str(n) for n in data["names"])
        if names != load_ict_face().expression_names:
            raise ValueError(f"{_TAKES_FILE}: its columns are not the ICT expression order")
        return ArkitTake(weights=data[name].astype(np.float64), fps=float(data["fps"]), name=name)


# --------------------------------------------------------------------------------------------------
# The non-linear actor


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    tris = np.concatenate([faces[:, [0, 1, 2]], faces[:, [0, 2, 3]]]) if faces.shape[1] == 4 else faces
    p = vertices.astype(np.float64)
    face_n = np.cross(p[tris[:, 1]] - p[tris[:, 0]], p[tris[:, 2]] - p[tris[:, 0]])
    normals = np.zeros_like(p)
    for corner in range(3):
        np.add.at(normals, tris[:, corner], face_n)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return normals / np.where(length > 0, length, 1.0)


def _rotate(points: np.ndarray, axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rodrigues rotation of ``points`` (..., V, 3) about unit ``axis`` by ``angle`` (...,)."""
    cos = np.cos(angle)[..., None, None]
    sin = np.sin(angle)[..., None, None]
    along = (points @ axis)[..., None] * axis
    return points * cos + np.cross(axis, points) * sin + along * (1.0 - cos)


def _fit_hinge(points: np.ndarray, displacement: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Rigid motion best explaining ``displacement`` of ``points``, as a hinge (origin, axis, angle).

    Kabsch gives the rotation R and translation t of the best rigid fit; its rotation axis is the
    hinge direction and the point on the axis closest to the jaw centroid solves (I - R) o = t
    restricted to the plane normal to the axis (the along-axis slide is dropped: a hinge does not
    slide, and what it would explain stays in the linear remainder).
    """
    src = points.astype(np.float64)
    dst = src + displacement.astype(np.float64)
    cs, cd = src.mean(0), dst.mean(0)
    u, _, vt = np.linalg.svd((src - cs).T @ (dst - cd))
    sign = np.sign(np.linalg.det(vt.T @ u.T))
    rot = vt.T @ np.diag([1.0, 1.0, sign]) @ u.T
    angle = float(np.arccos(np.clip((np.trace(rot) - 1.0) / 2.0, -1.0, 1.0)))
    axis = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    axis /= np.linalg.norm(axis)
    if axis[0] < 0:  # one orientation convention: the axis points to +x, the angle is signed
        axis, angle = -axis, -angle
    trans = cd - rot @ cs
    # Points o on the axis satisfy (I - R) o = t_perp; pick the one nearest the jaw centroid.
    t_perp = trans - (trans @ axis) * axis
    origin, *_ = np.linalg.lstsq(np.eye(3) - rot, t_perp, rcond=None)
    origin = origin + ((cs - origin) @ axis) * axis
    return origin, axis, angle


class ActorFace:
    """A non-linear actor on the ICT face, used as ground truth.

    Two non-linearities, both smooth in the weights:

    * **Jaw hinge.** The ICT ``jawOpen`` displacement is explained by a rotation about a left-right
      hinge (fitted on the vertices jawOpen moves most) with per-vertex skinning weights. Weight ``w``
      rotates the jaw by ``w * theta_max`` with linear blend skinning, so the chin travels on an arc
      that linear blendshapes only chord; the part of jawOpen a rigid rotation cannot explain stays
      linear. At ``w = 1`` with nothing else active the actor's jawOpen is close to ICT's.
    * **Combination correctives.** (1) Pairwise bulges: for the ``n_pairs`` expression pairs whose
      displacements overlap most (same direction on the same vertices; mirror halves excluded, their
      sum is the unsplit shape), ``w_i w_j`` pushes the skin out along the normal by
      ``strength * sqrt(max(0, d_i . d_j))`` - skin piles up where two shapes pull the same way, a
      shape outside the linear span. (2) Per-vertex soft saturation: the length of the summed
      non-rigid displacement passes through ``x`` below a knee of ``knee * m_v`` and is compressed
      by a tanh above it (``m_v`` = the vertex's largest single-shape displacement), as tissue
      stiffens when stretched. Combinations are thus less than the sum of their shapes, and an
      in-between is not a scaled copy of its full shape (the compression depends on the vertex).

    Attributes ``jaw_hinge_origin`` (3,), ``jaw_hinge_axis`` (3,) unit, ``jaw_skin_weights`` (V,),
    ``jaw_remainder`` (V, 3) and ``theta_max`` describe the hinge, for jaw skinning elsewhere.

    The jaw rotation is applied last, to the corrected surface (skinning carries the deformed lips).

    Parameters
    ----------
    face : IctFace, optional
        Defaults to :func:`load_ict_face`.
    identity : (I,) float array, optional
        Identity coefficients; the actor's neutral is ``neutral + sum c_i identities[i]``.
    theta_max : float, optional
        Jaw angle at full jawOpen, radians; defaults to the fitted angle.
    corrective_strength : float
        Scale of the pairwise bulge correctives.
    n_pairs : int
        Number of expression pairs given a corrective.
    knee : float
        Saturation knee as a fraction of each vertex's largest single-shape displacement.
    """

    def __init__(self, face: IctFace | None = None, *, identity=None, theta_max: float | None = None,
                 corrective_strength: float = 0.35, n_pairs: int = 48, knee: float = 0.4) -> None:
        face = load_ict_face() if face is None else face
        self.face = face
        self.expression_names = face.expression_names
        neutral = face.neutral.astype(np.float64)
        if identity is not None:
            coeffs = np.asarray(identity, dtype=np.float64).reshape(-1)
            if coeffs.size > face.identities.shape[0]:
                raise ValueError(f"identity has {coeffs.size} coefficients; the face has "
                                 f"{face.identities.shape[0]} identity modes")
            neutral = neutral + np.tensordot(coeffs, face.identities[: coeffs.size].astype(np.float64), 1)
        self.neutral = neutral
        self._jaw_index = face.expression_names.index("jawOpen")
        expressions = face.expressions.astype(np.float64)
        jaw = expressions[self._jaw_index]

        # (a) Hinge: fit on the vertices jawOpen moves by more than half its maximum (chin and jaw).
        moved = np.linalg.norm(jaw, axis=1)
        fit = moved > 0.5 * moved.max()
        origin, axis, angle = _fit_hinge(neutral[fit], jaw[fit])
        self.jaw_hinge_origin = origin
        self.jaw_hinge_axis = axis
        self.jaw_fitted_angle = angle
        self.theta_max = angle if theta_max is None else float(theta_max)
        rigid = _rotate(neutral - origin, axis, np.array(angle)) + origin - neutral  # (V, 3)
        # Skin weight: how much of the rigid motion a vertex follows, the projection of its jawOpen
        # displacement on it; the floor in the denominator keeps vertices near the hinge (tiny rigid
        # motion) from getting weights out of noise.
        floor = (0.05 * np.linalg.norm(rigid[fit], axis=1).mean()) ** 2
        skin = np.einsum("vd,vd->v", jaw, rigid) / (np.einsum("vd,vd->v", rigid, rigid) + floor)
        # Weights below 2% are noise of a nearly still vertex (the upper face): ramp them to zero.
        self.jaw_skin_weights = np.clip((skin - 0.02) / 0.98, 0.0, 1.0)
        # What the rotation does not explain (lip and skin stretch) stays a linear shape.
        self.jaw_remainder = jaw - self.jaw_skin_weights[:, None] * rigid  # (V, 3)
        jaw_remainder = self.jaw_remainder

        # The shapes the soft (non-rigid) part sums: ICT's, jawOpen replaced by its remainder.
        soft = expressions.copy()
        soft[self._jaw_index] = jaw_remainder
        self._soft = soft.reshape(len(soft), -1)  # (53, 3V)

        # (b1) Pairwise bulge correctives on the most overlapping pairs.
        names = face.expression_names
        overlap = np.stack([np.clip(np.einsum("vd,jvd->jv", e, expressions), 0.0, None).sum(axis=1)
                            for e in expressions])  # (53, 53), row by row to bound memory
        pairs = []
        for i in range(len(names)):
            for j in range(i + 1, len(names)):
                mirror = names[i].rstrip("LR") == names[j].rstrip("LR") and names[i][-2:] in ("_L", "_R")
                if not mirror and overlap[i, j] > 0:
                    pairs.append((overlap[i, j], i, j))
        pairs.sort(key=lambda item: (-item[0], item[1], item[2]))
        pairs = pairs[: int(n_pairs)]
        self.corrective_pairs = tuple((names[i], names[j]) for _, i, j in pairs)
        self._pair_i = np.array([i for _, i, _ in pairs], dtype=np.int64)
        self._pair_j = np.array([j for _, _, j in pairs], dtype=np.int64)
        normals = vertex_normals(neutral, face.faces)
        dots = np.einsum("kvd,kvd->kv", expressions[self._pair_i], expressions[self._pair_j])
        bulge = float(corrective_strength) * np.sqrt(np.clip(dots, 0.0, None))
        self._pair_shapes = (bulge[:, :, None] * normals[None]).reshape(len(pairs), -1)  # (K, 3V)

        # (b2) Saturation scale: each vertex's largest single (soft) shape displacement.
        peak = np.linalg.norm(soft, axis=2).max(axis=0)  # (V,)
        self._knee = float(knee) * peak
        self._span = peak

    @property
    def n_vertices(self) -> int:
        return self.neutral.shape[0]

    def jaw_angle(self, weights) -> np.ndarray:
        """Jaw rotation angle per frame.

        Parameters
        ----------
        weights : (N, 53) or (53,) float array

        Returns
        -------
        (N,) float64 (or a scalar array for one frame), radians
        """
        weights = np.asarray(weights, dtype=np.float64)
        return weights[..., self._jaw_index] * self.theta_max

    def _saturate(self, disp: np.ndarray, vertices=slice(None)) -> np.ndarray:
        """Soft per-vertex saturation of displacement lengths, disp (n, V', 3) of ``vertices``."""
        length = np.linalg.norm(disp, axis=2)
        knee, span = self._knee[vertices][None], self._span[vertices][None]
        excess = np.clip(length - knee, 0.0, None)
        safe_span = np.where(span > 0, span, 1.0)
        target = np.where(excess > 0, knee + safe_span * np.tanh(excess / safe_span), length)
        scale = np.where(length > 0, target / np.where(length > 0, length, 1.0), 1.0)
        return disp * scale[..., None]

    def displacements(self, weights, *, chunk: int = 256, vertices=None) -> np.ndarray:
        """Displacement from the actor's neutral for each frame of weights.

        Parameters
        ----------
        weights : (N, 53) float array
            ICT expression weights (values outside [0, 1] are allowed but not meaningful).
        chunk : int
            Frames evaluated at once, to bound memory.
        vertices : (V',) int array, optional
            Only these vertices (each vertex's displacement depends on its own shapes alone): what
            markers on a few triangles need, without the whole mesh.

        Returns
        -------
        (N, V, 3) float32, or (N, V', 3) for ``vertices``
        """
        weights = np.asarray(weights, dtype=np.float64)
        if weights.ndim != 2 or weights.shape[1] != len(self.expression_names):
            raise ValueError(f"weights must be (N, {len(self.expression_names)}), got shape {weights.shape}")
        if not np.all(np.isfinite(weights)):
            raise ValueError("weights hold NaN or infinite values")
        picked = slice(None) if vertices is None else np.asarray(vertices, dtype=np.int64)
        n_frames = weights.shape[0]
        n_vertices = self.n_vertices if vertices is None else picked.size
        soft_shapes, pair_shapes = self._soft, self._pair_shapes
        if vertices is not None:   # the picked vertices' three columns each
            soft_shapes = soft_shapes.reshape(len(soft_shapes), -1, 3)[:, picked].reshape(len(soft_shapes), -1)
            pair_shapes = pair_shapes.reshape(len(pair_shapes), -1, 3)[:, picked].reshape(len(pair_shapes), -1)
        neutral = self.neutral[picked]
        out = np.empty((n_frames, n_vertices, 3), dtype=np.float32)
        skin = self.jaw_skin_weights[picked][None, :, None]
        for start in range(0, n_frames, max(1, int(chunk))):
            w = weights[start : start + chunk]
            linear = w @ soft_shapes
            if len(self._pair_i):
                linear += (w[:, self._pair_i] * w[:, self._pair_j]) @ pair_shapes
            soft = self._saturate(linear.reshape(len(w), n_vertices, 3), picked)
            surface = neutral[None] + soft
            rel = surface - self.jaw_hinge_origin
            rotated = _rotate(rel, self.jaw_hinge_axis, self.jaw_angle(w)) + self.jaw_hinge_origin
            out[start : start + chunk] = soft + skin * (rotated - surface)  # LBS: blend rest and rotated
        return out


# --------------------------------------------------------------------------------------------------
# Range-of-motion datasets


def _farthest_points(points: np.ndarray, count: int, first: int) -> np.ndarray:
    """Indices of ``count`` rows of ``points`` by farthest-point sampling, the origin pre-selected.

    The origin (all weights zero: the neutral) counts as already chosen, since the neutral is in
    every point cloud; sampling starts at row ``first``.
    """
    min_dist = np.linalg.norm(points, axis=1)
    chosen = []
    current = first
    for _ in range(count):
        if min_dist[current] <= 0.0:  # only duplicates (or neutral frames) are left
            break
        chosen.append(current)
        min_dist = np.minimum(min_dist, np.linalg.norm(points - points[current], axis=1))
        current = int(np.argmax(min_dist))
    return np.array(chosen, dtype=np.int64)


def make_rom_dataset(take_weights, *, n_poses: int = 300, seed: int = 0,
                     actor: ActorFace | None = None) -> Dataset:
    """An actor's captured range of motion, as a dataset for indexing.

    Shapes, all evaluated through the (non-linear) actor: ``n_poses`` frames of the take chosen by
    farthest-point sampling in weight space (named ``rom_0123`` by frame index), the 53 single
    expressions at full weight (``jawOpen``) and at 0.5 (``jawOpen_050``), plus jawOpen at 0.25 and
    0.75 (the jaw's arc is where linear in-betweens are most wrong). Exact duplicates, and shapes
    identical to the neutral, are dropped (first kept).

    Parameters
    ----------
    take_weights : (N, 53) float array
        A take's ICT weights (e.g. ``load_embedded_take("alex_rom_3").weights``).
    n_poses : int
        Frames to sample.
    seed : int
        Picks the frame farthest-point sampling starts from.
    actor : ActorFace, optional
        Defaults to ``ActorFace()`` (the generic ICT identity).

    Returns
    -------
    Dataset
        ``jaw`` is the per-shape jaw angle (S, 1) in radians; ``marker_region`` the narrow face.
    """
    actor = ActorFace() if actor is None else actor
    take = np.asarray(take_weights, dtype=np.float64)
    n_expr = len(actor.expression_names)
    if take.ndim != 2 or take.shape[1] != n_expr or take.shape[0] == 0:
        raise ValueError(f"take_weights must be a non-empty (N, {n_expr}) array, got shape {take.shape}")
    if n_poses < 0:
        raise ValueError(f"n_poses must be >= 0, got {n_poses}")
    first = int(np.random.default_rng(seed).integers(take.shape[0]))
    frames = _farthest_points(take, int(n_poses), first) if n_poses else np.zeros(0, np.int64)

    names = [f"rom_{f:04d}" for f in frames]
    rows = [take[frames]]
    eye = np.eye(n_expr)
    names += list(actor.expression_names)
    rows.append(eye)
    names += [f"{n}_050" for n in actor.expression_names]
    rows.append(0.5 * eye)
    jaw = actor.expression_names.index("jawOpen")
    for level in (0.25, 0.75):
        names.append(f"jawOpen_{round(level * 100):03d}")
        rows.append(level * eye[jaw : jaw + 1])
    weights = np.concatenate(rows)
    shapes = actor.displacements(weights)

    keep, seen = [], set()
    for index in range(len(shapes)):
        key = shapes[index].tobytes()
        if key in seen or not np.any(shapes[index]):
            continue
        seen.add(key)
        keep.append(index)
    keep = np.array(keep, dtype=np.int64)
    face = actor.face
    return Dataset(
        neutral=actor.neutral.astype(np.float32),
        faces=face.faces,
        uv=face.uv,
        face_uv=face.face_uv,
        shapes=shapes[keep],
        names=tuple(names[i] for i in keep),
        jaw=actor.jaw_angle(weights[keep])[:, None],
        marker_region=face.narrow_face_vertex_count,
    )


def default_dataset(n_poses: int = 300) -> Dataset:
    """The project's embedded default: the generic ICT actor's range of motion from ``alex_rom_3``.

    Deterministic (fixed seed), built in memory each call (nothing is cached on disk).
    """
    return make_rom_dataset(load_embedded_take("alex_rom_3").weights, n_poses=n_poses, seed=0)


def other_identity_dataset(identity_seed: int, n_poses: int = 300, *, face: IctFace | None = None) -> Dataset:
    """A dataset built like :func:`default_dataset` on another actor's neutral.

    The neutral is the ICT face plus every identity mode with a coefficient drawn from N(0, 1)
    (``numpy.random.default_rng(identity_seed)``); the shapes are the farthest-point range of
    motion of ``alex_rom_3``, the 53 singles and the 53 halves, evaluated through that actor.

    Parameters
    ----------
    identity_seed : int
    n_poses : int
        Range-of-motion poses (fewer build a smaller index for tests).
    face : IctFace, optional
        Defaults to :func:`load_ict_face`.

    Returns
    -------
    Dataset
    """
    return make_rom_dataset(load_embedded_take("alex_rom_3").weights, n_poses=n_poses, seed=0,
                            actor=identity_actor(identity_seed, face=face))


def identity_actor(identity_seed: int, *, face: IctFace | None = None) -> ActorFace:
    """The actor of :func:`other_identity_dataset`: every ICT identity mode with a coefficient
    drawn from N(0, 1) by ``numpy.random.default_rng(identity_seed)``."""
    face = load_ict_face() if face is None else face
    coefficients = np.random.default_rng(identity_seed).normal(size=face.identities.shape[0])
    return ActorFace(face, identity=coefficients)
