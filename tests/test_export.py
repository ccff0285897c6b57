"""USD and OBJ-sequence export: read back frame for frame, and atomic writes."""

from __future__ import annotations

import numpy as np
import pytest

from lgi_gpu.datasets.ict import load_ict_face
from lgi_gpu.datasets.obj_folder import read_obj
from lgi_gpu.io import export

pxr = pytest.importorskip("pxr")


@pytest.fixture(scope="module")
def animation():
    face = load_ict_face()
    rng = np.random.default_rng(0)
    frames = face.neutral[None].astype(np.float64) + 0.1 * rng.standard_normal((7, face.n_vertices, 3))
    return face, frames


@pytest.mark.parametrize("suffix", [".usd", ".usda"])
def test_usd_reads_back_frame_for_frame(tmp_path, animation, suffix):
    from pxr import Usd, UsdGeom

    face, frames = animation
    path = export.write_usd(tmp_path / f"take{suffix}", frames, face.faces, face.uv, face.face_uv, fps=48.0,
                            start_frame=10)
    stage = Usd.Stage.Open(str(path))
    assert stage.GetTimeCodesPerSecond() == 48.0 and stage.GetFramesPerSecond() == 48.0
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (10.0, 16.0)
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    assert UsdGeom.GetStageMetersPerUnit(stage) == pytest.approx(0.01)
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Face/mesh"))
    points = mesh.GetPointsAttr()
    assert points.GetTimeSamples() == [float(t) for t in range(10, 17)]
    for f, t in enumerate(points.GetTimeSamples()):
        np.testing.assert_array_equal(np.asarray(points.Get(t)), frames[f].astype(np.float32))
    np.testing.assert_array_equal(np.asarray(mesh.GetFaceVertexCountsAttr().Get()), np.full(len(face.faces), 4))
    np.testing.assert_array_equal(np.asarray(mesh.GetFaceVertexIndicesAttr().Get()), face.faces.ravel())
    st = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st")
    assert st.GetInterpolation() == UsdGeom.Tokens.faceVarying
    np.testing.assert_array_equal(np.asarray(st.ComputeFlattened()), face.uv[face.face_uv.ravel()])
    extent = np.asarray(mesh.GetExtentAttr().Get(12.0))
    np.testing.assert_allclose(extent, [frames[2].min(0), frames[2].max(0)], rtol=1e-6)
    back = export.read_usd_points(path)
    np.testing.assert_array_equal(back["points"], frames.astype(np.float32))


def test_usd_head_transforms(tmp_path, animation):
    from pxr import Gf, Usd, UsdGeom

    face, frames = animation
    transforms = np.tile(np.eye(4), (len(frames), 1, 1))
    transforms[:, 3, :3] = np.arange(len(frames))[:, None] * [1.0, 2.0, 3.0]
    path = export.write_usd(tmp_path / "h.usd", frames, face.faces, fps=24, head_transforms=transforms)
    stage = Usd.Stage.Open(str(path))
    xform = UsdGeom.Xformable(stage.GetPrimAtPath("/Face"))
    matrix = np.array(xform.ComputeLocalToWorldTransform(Usd.TimeCode(3)))
    np.testing.assert_allclose(matrix[3, :3], [3.0, 6.0, 9.0])
    assert isinstance(Gf.Matrix4d(matrix.tolist()), Gf.Matrix4d)


def test_usd_write_is_atomic(tmp_path, animation, monkeypatch):
    face, frames = animation
    path = tmp_path / "take.usd"
    export.write_usd(path, frames[:2], face.faces, fps=30)
    before = path.read_bytes()

    def broken(layer, temp):  # half a file, then the interrupt
        with open(temp, "wb") as handle:
            handle.write(b"PXR-USDC" + b"\0" * 100)
        raise KeyboardInterrupt

    monkeypatch.setattr(export, "_export_layer", broken)
    with pytest.raises(KeyboardInterrupt):
        export.write_usd(path, frames, face.faces, fps=30)
    assert path.read_bytes() == before  # the old file, whole
    assert sorted(p.name for p in tmp_path.iterdir()) == ["take.usd"]  # no temporary file left
    with pytest.raises(KeyboardInterrupt):
        export.write_usd(tmp_path / "new.usd", frames, face.faces, fps=30)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["take.usd"]  # no half-written new file


def test_usd_rejects_bad_input(tmp_path, animation):
    face, frames = animation
    with pytest.raises(ValueError, match="usd"):
        export.write_usd(tmp_path / "x.abc", frames, face.faces)
    bad = frames.copy()
    bad[1, 5, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        export.write_usd(tmp_path / "x.usd", bad, face.faces)
    with pytest.raises(ValueError, match="fps"):
        export.write_usd(tmp_path / "x.usd", frames, face.faces, fps=0)
    with pytest.raises(ValueError, match="face indices"):
        export.write_usd(tmp_path / "x.usd", frames[:, :100], face.faces)
    assert not list(tmp_path.iterdir())


def test_obj_sequence(tmp_path, animation, monkeypatch):
    face, frames = animation
    paths = export.write_obj_sequence(tmp_path / "seq", frames[:3], face.faces, face.uv, face.face_uv,
                                      prefix="lgi", start_frame=100)
    assert [p.name for p in paths] == ["lgi_00100.obj", "lgi_00101.obj", "lgi_00102.obj"]
    vertices, faces, uv, face_uv = read_obj(paths[1])
    np.testing.assert_array_equal(vertices, frames[1])
    np.testing.assert_array_equal(faces, face.faces)
    np.testing.assert_array_equal(uv[face_uv], face.uv[face.face_uv])

    # An interrupt in the middle of the third file leaves two whole files and nothing else.
    original = export.write_obj  # write_obj_sequence writes each frame through it
    calls = []

    def interrupted(path, *args, **kwargs):
        calls.append(path)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return original(path, *args, **kwargs)

    monkeypatch.setattr(export, "write_obj", interrupted)
    with pytest.raises(KeyboardInterrupt):
        export.write_obj_sequence(tmp_path / "cut", frames, face.faces)
    assert sorted(p.name for p in (tmp_path / "cut").iterdir()) == ["frame_00000.obj", "frame_00001.obj"]
    np.testing.assert_array_equal(read_obj(tmp_path / "cut" / "frame_00001.obj")[0], frames[1])
