"""OBJ folders as datasets, and OBJ output: exact vertex order, UV seams, clear errors."""

import numpy as np
import pytest

from lgi_gpu.datasets.obj_folder import load_obj_folder, read_obj, write_obj

# A unit square of two quads whose middle column (vertices 1 and 4) sits on a UV seam: the left quad
# maps it to u = 0.5, the right one to u = 0.6, so those two vertices own two uvs each.
VERTICES = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0], [1, 1, 0], [2, 1, 0]], dtype=np.float64)
QUADS = np.array([[0, 1, 4, 3], [1, 2, 5, 4]])
UV = np.array([[0, 0], [0.5, 0], [0.5, 1], [0, 1], [0.6, 0], [1, 0], [1, 1], [0.6, 1]], dtype=np.float64)
FACE_UV = np.array([[0, 1, 2, 3], [4, 5, 6, 7]])


def _folder(tmp_path, shapes):
    write_obj(tmp_path / "neutral.obj", VERTICES, QUADS, UV, FACE_UV)
    for name, offset in shapes.items():
        write_obj(tmp_path / f"{name}.obj", VERTICES + offset, QUADS, UV, FACE_UV)
    return tmp_path


def test_hand_written_obj(tmp_path):
    path = tmp_path / "hand.obj"
    path.write_text("# a triangle and its seam\nv 0 0 0\nv 1 0 0\nv 0 1 0 1.0\nvt 0 0\nvt 1 0\nvt 0 1 0\n"
                    "vn 0 0 1\ng tri\nf 1/1/1 2/2/1 -1/-1/1\n")
    vertices, faces, uv, face_uv = read_obj(path)
    np.testing.assert_array_equal(vertices, [[0, 0, 0], [1, 0, 0], [0, 1, 0]])
    np.testing.assert_array_equal(faces, [[0, 1, 2]])
    np.testing.assert_array_equal(face_uv, [[0, 1, 2]])
    assert uv.shape == (3, 2)


def test_round_trip_keeps_order_and_seams(tmp_path):
    offsets = {"smile": np.array([0.0, 0.0, 0.25]), "b_up": np.array([0.0, 0.5, 0.0])}
    ds = load_obj_folder(_folder(tmp_path, offsets), marker_region=4)
    assert ds.names == ("b_up", "smile")  # sorted file stems
    np.testing.assert_array_equal(ds.neutral, VERTICES)
    np.testing.assert_array_equal(ds.faces, QUADS)
    np.testing.assert_array_equal(ds.uv, UV)
    np.testing.assert_array_equal(ds.face_uv, FACE_UV)  # seam vertices keep both uvs
    np.testing.assert_allclose(ds.shapes[1], np.tile([0, 0, 0.25], (6, 1)))
    assert ds.marker_region == 4 and ds.n_vertices == 6


def test_round_trip_ict_face_exact(tmp_path):
    from lgi_gpu.datasets.ict import load_ict_face

    face = load_ict_face()
    write_obj(tmp_path / "neutral.obj", face.neutral, face.faces, face.uv, face.face_uv)
    write_obj(tmp_path / "jawOpen.obj", face.neutral + face.expression("jawOpen"), face.faces, face.uv,
              face.face_uv)
    ds = load_obj_folder(tmp_path, marker_region=face.narrow_face_vertex_count)
    np.testing.assert_array_equal(ds.neutral, face.neutral)  # bit-exact, float32 values kept
    np.testing.assert_array_equal(ds.faces, face.faces)
    np.testing.assert_array_equal(ds.face_uv, face.face_uv)
    np.testing.assert_array_equal(ds.uv, face.uv)
    expected = (face.neutral + face.expression("jawOpen")).astype(np.float64) - face.neutral
    np.testing.assert_array_equal(ds.shapes[0], expected)


def test_triangles_and_mixed_faces(tmp_path):
    tris = np.array([[0, 1, 4], [0, 4, 3]])
    write_obj(tmp_path / "t.obj", VERTICES, tris)
    vertices, faces, uv, face_uv = read_obj(tmp_path / "t.obj")
    np.testing.assert_array_equal(faces, tris)
    assert uv is None and face_uv is None
    mixed = tmp_path / "mixed.obj"
    mixed.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 2 0 0\nf 1 2 3 4\nf 2 5 3\n")
    _, faces, _, _ = read_obj(mixed)
    np.testing.assert_array_equal(faces, [[0, 1, 2], [0, 2, 3], [1, 4, 2]])


def test_folder_without_uvs(tmp_path):
    write_obj(tmp_path / "neutral.obj", VERTICES, QUADS)
    write_obj(tmp_path / "up.obj", VERTICES + 1.0, QUADS)
    ds = load_obj_folder(tmp_path)
    assert ds.uv.shape == (1, 2) and np.all(ds.face_uv == 0)


def test_errors_name_the_file(tmp_path):
    with pytest.raises(ValueError, match="empty folder"):
        load_obj_folder(tmp_path)
    write_obj(tmp_path / "shape.obj", VERTICES, QUADS, UV, FACE_UV)
    with pytest.raises(ValueError, match="missing neutral.obj"):
        load_obj_folder(tmp_path)
    write_obj(tmp_path / "neutral.obj", VERTICES, QUADS, UV, FACE_UV)
    write_obj(tmp_path / "short.obj", VERTICES[:5], QUADS[:1], UV, FACE_UV[:1])
    with pytest.raises(ValueError, match=r"short\.obj.*5 vertices"):
        load_obj_folder(tmp_path)
    (tmp_path / "short.obj").unlink()
    (tmp_path / "range.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    with pytest.raises(ValueError, match=r"range\.obj.*out of range"):
        load_obj_folder(tmp_path)
    (tmp_path / "range.obj").unlink()
    other = QUADS[:, ::-1]
    write_obj(tmp_path / "other.obj", VERTICES, other, UV, FACE_UV)
    with pytest.raises(ValueError, match=r"other\.obj.*faces differ"):
        load_obj_folder(tmp_path)
    with pytest.raises(ValueError, match="not a folder"):
        load_obj_folder(tmp_path / "neutral.obj")


def test_malformed_records(tmp_path):
    bad = tmp_path / "bad.obj"
    bad.write_text("v 0 0 zero\n")
    with pytest.raises(ValueError, match=r"bad\.obj, line 1"):
        read_obj(bad)
    uvbad = tmp_path / "uvbad.obj"
    uvbad.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/2 3/1\n")
    with pytest.raises(ValueError, match=r"uvbad\.obj.*uv index 2 out of range"):
        read_obj(uvbad)
    only = tmp_path / "only"
    only.mkdir()
    write_obj(only / "neutral.obj", VERTICES, QUADS)
    with pytest.raises(ValueError, match="no shape OBJ"):
        load_obj_folder(only)


def test_write_obj_is_atomic_and_validates(tmp_path):
    target = tmp_path / "frame_0001.obj"
    target.write_text("old")
    write_obj(target, VERTICES.astype(np.float32), QUADS)
    assert target.read_text().startswith("v 0.0 0.0 0.0")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frame_0001.obj"]
    with pytest.raises(ValueError, match="face indices"):
        write_obj(tmp_path / "x.obj", VERTICES, QUADS + 10)
    with pytest.raises(ValueError, match="uv and face_uv"):
        write_obj(tmp_path / "x.obj", VERTICES, QUADS, uv=UV)
    assert not (tmp_path / "x.obj").exists()


def test_face_area_travels_with_the_folder(tmp_path, capsys):
    from lgi_gpu.datasets.obj_folder import FACE_AREA_FILE, write_face_area

    folder = _folder(tmp_path, {"smile": np.array([0.0, 0.0, 0.25])})
    assert load_obj_folder(folder).marker_region == len(VERTICES)  # no file: every vertex
    write_face_area(folder, 4, len(VERTICES))
    assert load_obj_folder(folder).marker_region == 4
    assert load_obj_folder(folder, marker_region=5).marker_region == 5  # an explicit area wins
    load_obj_folder(folder, progress=True)
    assert "reading" in capsys.readouterr().err  # tqdm's bar, on stderr
    write_face_area(folder, 4, 99)
    with pytest.raises(ValueError, match=r"face_area\.json: written for 99 vertices, but neutral\.obj has 6"):
        load_obj_folder(folder)
    (folder / FACE_AREA_FILE).write_text('{"vertex_count": 6, "face_area_vertices": 0}')
    with pytest.raises(ValueError, match=r"face_area_vertices 0 is outside \(0, 6\]"):
        load_obj_folder(folder)
    (folder / FACE_AREA_FILE).write_text("{oops")
    with pytest.raises(ValueError, match=r"face_area\.json: not a readable face area"):
        load_obj_folder(folder)
    (folder / FACE_AREA_FILE).write_text('{"vertex_count": 6}')
    with pytest.raises(ValueError, match="whole numbers"):
        load_obj_folder(folder)


@pytest.mark.slow(reason="builds a small index of the full ICT face (about 5 s on 2 cores)")
def test_lgi_build_reads_the_face_area(tmp_path, capsys):
    """``lgi build`` on an OBJ folder: the index covers the folder's face area, and reading shows progress."""
    from lgi_gpu.cli.main import main
    from lgi_gpu.core.index import load_index
    from lgi_gpu.datasets.ict import load_ict_face
    from lgi_gpu.datasets.layouts import default_layout, save_layout
    from lgi_gpu.datasets.obj_folder import write_face_area

    face = load_ict_face()
    write_obj(tmp_path / "neutral.obj", face.neutral, face.faces, face.uv, face.face_uv)
    for name in ("jawOpen", "mouthSmile_L", "browInnerUp_L", "eyeBlink_R", "mouthFunnel"):
        write_obj(tmp_path / f"{name}.obj", face.neutral + face.expression(name), face.faces)
    write_face_area(tmp_path, face.narrow_face_vertex_count, face.n_vertices)
    save_layout(default_layout(count=20), tmp_path / "layout.json")
    code = main(["build", "--dataset", str(tmp_path), "--layout", str(tmp_path / "layout.json"), "--out",
                 str(tmp_path / "index.npz"), "--workers", "1"])
    printed = capsys.readouterr()
    assert code == 0, printed.err
    assert f"reading {tmp_path.name}" in printed.err
    assert load_index(tmp_path / "index.npz").marker_region == face.narrow_face_vertex_count
