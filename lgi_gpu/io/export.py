"""Animated mesh output: a USD file with time-sampled points, or a sequence of OBJ files.

Every file is written atomically: to a temporary file in the target's folder, then renamed over the
target with ``os.replace``, so an interrupted write leaves the previous file (or none), never a
half-written one, and no temporary file behind.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lgi_gpu.datasets.obj_folder import write_obj
from lgi_gpu.io.atomic import atomic_open, atomic_path, write_bytes  # write_bytes: re-exported
from lgi_gpu.io.npz import write_npz_stream

__all__ = ["write_usd", "write_obj_sequence", "read_usd_points", "write_npz", "write_bytes"]


def _check_mesh(vertices, faces, uv, face_uv, source: str):
    vertices = np.asarray(vertices)
    if vertices.ndim == 2:
        vertices = vertices[None]
    if vertices.ndim != 3 or vertices.shape[2] != 3 or vertices.shape[0] == 0:
        raise ValueError(f"{source}: vertices must be (frames, V, 3) with at least one frame, got {vertices.shape}")
    if not np.all(np.isfinite(vertices)):
        raise ValueError(f"{source}: vertices hold NaN or infinite values")
    faces = np.asarray(faces, dtype=np.int64)
    if faces.ndim != 2 or faces.shape[1] < 3 or faces.shape[0] == 0:
        raise ValueError(f"{source}: faces must be (F, 3) or (F, 4), got {faces.shape}")
    if faces.min() < 0 or faces.max() >= vertices.shape[1]:
        raise ValueError(f"{source}: face indices outside [0, {vertices.shape[1]})")
    if (uv is None) != (face_uv is None):
        raise ValueError(f"{source}: uv and face_uv go together")
    if uv is not None:
        uv = np.asarray(uv, dtype=np.float64)
        face_uv = np.asarray(face_uv, dtype=np.int64)
        if uv.ndim != 2 or uv.shape[1] != 2:
            raise ValueError(f"{source}: uv must be (U, 2), got {uv.shape}")
        if face_uv.shape != faces.shape:
            raise ValueError(f"{source}: face_uv must have the shape of faces {faces.shape}, got {face_uv.shape}")
        if face_uv.min() < 0 or face_uv.max() >= len(uv):
            raise ValueError(f"{source}: face_uv indices outside [0, {len(uv)})")
    return vertices, faces, uv, face_uv


def _export_layer(layer, temp: str) -> None:
    if not layer.Export(temp):
        raise OSError(f"USD could not write {temp}")


def write_usd(path, vertices, faces, uv=None, face_uv=None, fps: float = 30.0, *, start_frame: int = 0,
              prim_path: str = "/Face/mesh", up_axis: str = "Y", meters_per_unit: float = 0.01,
              head_transforms=None) -> Path:
    """Write an animated mesh as one ``UsdGeom.Mesh`` with time-sampled points.

    Parameters
    ----------
    path : str or path-like
        ``.usd`` / ``.usdc`` (binary crate) or ``.usda`` (text).
    vertices : (F, V, 3) float array
        One mesh per frame (stored as float32, USD's point type).
    faces : (Fc, 3) or (Fc, 4) int array
    uv : (U, 2) float array, optional
        Texture coordinates, written as the face-varying primvar ``primvars:st`` (indexed by
        ``face_uv``), so UV seams are kept.
    face_uv : (Fc, 3) or (Fc, 4) int array, optional
    fps : float
        ``timeCodesPerSecond`` and ``framesPerSecond``; frame f is time code ``start_frame + f``.
    start_frame : int
    prim_path : str
        Path of the mesh prim; its parents are ``Xform`` prims (the first is the default prim).
    up_axis : {"Y", "Z"}
    meters_per_unit : float
        0.01 for centimetres (the ICT face).
    head_transforms : (F, 4, 4) float array, optional
        Time-sampled transform of the mesh's parent Xform (row-vector convention of USD: a point
        ``p`` goes to ``[p, 1] @ T``), e.g. the head motion a stabilisation removed.

    Returns
    -------
    Path
    """
    from pxr import Gf, Sdf, Usd, UsdGeom, Vt  # heavy, imported on use: loads USD

    path = Path(path)
    if path.suffix.lower() not in (".usd", ".usda", ".usdc"):
        raise ValueError(f"{path}: a USD file must end in .usd, .usda or .usdc")
    vertices, faces, uv, face_uv = _check_mesh(vertices, faces, uv, face_uv, str(path))
    if not fps > 0:
        raise ValueError(f"{path}: fps must be positive, got {fps}")
    if head_transforms is not None:
        head_transforms = np.asarray(head_transforms, dtype=np.float64)
        if head_transforms.shape != (vertices.shape[0], 4, 4):
            raise ValueError(f"{path}: head_transforms must be ({vertices.shape[0]}, 4, 4), got {head_transforms.shape}")
    n_frames = vertices.shape[0]
    stage = Usd.Stage.CreateInMemory()
    stage.SetTimeCodesPerSecond(float(fps))
    stage.SetFramesPerSecond(float(fps))
    stage.SetStartTimeCode(float(start_frame))
    stage.SetEndTimeCode(float(start_frame + n_frames - 1))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y if up_axis.upper() == "Y" else UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, float(meters_per_unit))
    prim_path = Sdf.Path(prim_path)
    parents = [p for p in prim_path.GetPrefixes()[:-1]]
    for parent in parents:
        UsdGeom.Xform.Define(stage, parent)
    if parents:
        stage.SetDefaultPrim(stage.GetPrimAtPath(parents[0]))
    mesh = UsdGeom.Mesh.Define(stage, prim_path)
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)  # scanned geometry: not a subdivision cage
    mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), faces.shape[1], dtype=np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(faces.ravel().astype(np.int32)))
    if uv is not None:
        st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                     UsdGeom.Tokens.faceVarying)
        st.Set(Vt.Vec2fArray.FromNumpy(uv.astype(np.float32)))
        st.SetIndices(Vt.IntArray.FromNumpy(face_uv.ravel().astype(np.int32)))
    points = mesh.CreatePointsAttr()
    extent = mesh.CreateExtentAttr()
    frames32 = vertices.astype(np.float32)
    for f in range(n_frames):
        time = Usd.TimeCode(start_frame + f)
        points.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(frames32[f])), time)
        extent.Set(Vt.Vec3fArray.FromNumpy(np.stack([frames32[f].min(axis=0), frames32[f].max(axis=0)])), time)
    if head_transforms is not None and parents:
        op = UsdGeom.Xformable(stage.GetPrimAtPath(parents[-1])).AddTransformOp()
        for f in range(n_frames):
            op.Set(Gf.Matrix4d(head_transforms[f].tolist()), Usd.TimeCode(start_frame + f))
    with atomic_path(path, path.suffix) as temp:
        _export_layer(stage.GetRootLayer(), temp)
    return path


def read_usd_points(path, prim_path: str | None = None) -> dict:
    """Read an animated mesh written by :func:`write_usd` (or any with time-sampled points).

    Returns
    -------
    dict with ``points`` (F, V, 3) float32, ``times`` (F,), ``fps``, ``faces`` (Fc, k),
    ``uv`` (Fc * k, 2) flattened face-varying st (or None), ``start``, ``end``.
    """
    from pxr import Usd, UsdGeom  # heavy, imported on use: loads USD

    stage = Usd.Stage.Open(str(path))
    if stage is None:
        raise ValueError(f"{path}: not a readable USD file")
    if prim_path is None:
        meshes = [p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)]
        if not meshes:
            raise ValueError(f"{path}: holds no mesh")
        prim = meshes[0]
    else:
        prim = stage.GetPrimAtPath(prim_path)
    mesh = UsdGeom.Mesh(prim)
    attr = mesh.GetPointsAttr()
    times = attr.GetTimeSamples() or [Usd.TimeCode.Default()]
    points = np.stack([np.asarray(attr.Get(t), dtype=np.float32) for t in times])
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get())
    indices = np.asarray(mesh.GetFaceVertexIndicesAttr().Get())
    faces = indices.reshape(len(counts), -1) if np.all(counts == counts[0]) else indices
    st = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st")
    uv = np.asarray(st.ComputeFlattened(), dtype=np.float32) if st and st.HasValue() else None
    return {"points": points, "times": np.array([t if isinstance(t, float) else 0.0 for t in times]),
            "fps": stage.GetTimeCodesPerSecond(), "frames_per_second": stage.GetFramesPerSecond(),
            "faces": faces, "uv": uv, "start": stage.GetStartTimeCode(), "end": stage.GetEndTimeCode(),
            "interpolation": st.GetInterpolation() if st else None}


def write_obj_sequence(folder, vertices, faces, uv=None, face_uv=None, *, prefix: str = "frame",
                       start_frame: int = 0, frames=None) -> list[Path]:
    """One OBJ per frame, ``<prefix>_<frame:05d>.obj``, each written atomically.

    An interrupt leaves every file either complete (the new or the previous one) or absent, never
    half written.

    Parameters
    ----------
    folder : str or path-like
        Created if needed.
    vertices : (F, V, 3) float array
    faces, uv, face_uv : as :func:`lgi_gpu.datasets.obj_folder.write_obj`
    prefix : str
    start_frame : int
        Number of the first frame in the file names.
    frames : iterable of int, optional
        Which frames to write (default all).

    Returns
    -------
    list of Path
    """

    folder = Path(folder)
    vertices, faces, uv, face_uv = _check_mesh(vertices, faces, uv, face_uv, str(folder))
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for f in (range(vertices.shape[0]) if frames is None else frames):
        target = folder / f"{prefix}_{start_frame + int(f):05d}.obj"
        write_obj(target, vertices[int(f)], faces, uv=uv, face_uv=face_uv)
        paths.append(target)
    return paths


def write_npz(path, **arrays) -> Path:
    """Plain arrays (no objects: readable without pickle) as ``path``, atomically; see ``lgi_gpu.io.npz``."""
    path = Path(path)
    try:
        with atomic_open(path) as stream:  # an object array fails before anything is published
            write_npz_stream(stream, arrays)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    return path


