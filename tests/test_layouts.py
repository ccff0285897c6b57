"""The default marker layout's rules, and layout files."""

import json

import numpy as np
import pytest

from lgi_gpu.core.model import BundleLayout, Dataset
from lgi_gpu.datasets.ict import load_ict_face
from lgi_gpu.datasets.layouts import default_layout, default_layout_exclusions, load_layout, save_layout


@pytest.fixture(scope="module")
def face():
    return load_ict_face()


@pytest.fixture(scope="module")
def layout():
    return default_layout()


def _tiny_dataset(face):
    return Dataset(neutral=face.neutral, faces=face.faces, uv=face.uv, face_uv=face.face_uv,
                   shapes=face.expressions[:2], names=("a", "b"),
                   marker_region=face.narrow_face_vertex_count)


def test_default_layout_rules(layout, face):
    vertices = layout.triangles[:, 0]
    assert 100 <= layout.n_bundles <= 200
    assert np.all(layout.barycentric[:, 0] == 1.0)
    assert len(set(vertices.tolist())) == layout.n_bundles
    assert vertices.max() < face.narrow_face_vertex_count
    layout.check_against(_tiny_dataset(face))  # distinct vertices, inside the marker region
    # No two markers on one face, and an even spread: nearest neighbours about a centimetre apart.
    assert np.max(np.isin(face.faces, vertices).sum(axis=1)) == 1
    points = face.neutral[vertices].astype(np.float64)
    dist = np.linalg.norm(points[:, None] - points[None], axis=2)
    np.fill_diagonal(dist, np.inf)
    assert dist.min() > 0.8  # cm


def test_no_markers_on_eyelids_or_inside_lips(layout, face):
    vertices = layout.triangles[:, 0]
    excluded = default_layout_exclusions(face)
    assert not excluded["eyelid"][vertices].any()
    assert not excluded["inner_lip"][vertices].any()
    # Independently of the criteria: blinks barely move any marker (< 5% of the lid's motion) ...
    for name in ("eyeBlink_L", "eyeBlink_R"):
        moved = np.linalg.norm(face.expression(name), axis=1)
        assert moved[vertices].max() < 0.05 * moved.max()
    # ... and no marker is on the mouth-hole boundary or within 3 mm of it.
    narrow = face.faces[np.all(face.faces < face.narrow_face_vertex_count, axis=1)]
    edges = np.sort(np.concatenate([narrow[:, [k, (k + 1) % 4]] for k in range(4)]), axis=1)
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    boundary = np.unique(unique[counts == 1])
    mouth_y = face.neutral[face.landmarks_68[[62, 66]], 1].mean()
    mouth = boundary[(np.abs(face.neutral[boundary, 1] - mouth_y) < 1.5)
                     & (np.abs(face.neutral[boundary, 0]) < 3.0)]
    assert mouth.size > 20
    gap = np.linalg.norm(face.neutral[vertices][:, None] - face.neutral[mouth][None], axis=2)
    assert gap.min() > 0.3
    assert excluded["eyelid"].sum() > 300 and excluded["inner_lip"].sum() > 200


def test_default_layout_names_and_determinism(layout, face):
    regions = {name.rsplit("_", 1)[0] for name in layout.names}
    assert {"forehead", "nose", "chin", "lip_upper", "lip_lower", "cheek_L", "cheek_R",
            "jaw_L", "jaw_R"} <= regions
    assert all(name.rsplit("_", 1)[1].isdigit() for name in layout.names)
    # _L is the actor's left: +x on the ICT face.
    for name, vertex in zip(layout.names, layout.triangles[:, 0]):
        if "_L_" in name:
            assert face.neutral[vertex, 0] > 0
        if "_R_" in name:
            assert face.neutral[vertex, 0] < 0
    again = default_layout(face)
    assert again.fingerprint() == layout.fingerprint()
    assert default_layout(_tiny_dataset(face)).fingerprint() == layout.fingerprint()


def test_eyelid_markers_add_one_on_each_upper_lid(layout, face):
    """The option appends two markers, each where its side's blink moves the lid most, on the upper
    lid (above the lid region's median height), and leaves the other markers as they were."""
    with_lids = default_layout(face, eyelid_markers=True)
    assert with_lids.names[:-2] == layout.names and np.array_equal(with_lids.triangles[:-2], layout.triangles)
    assert with_lids.names[-2:] == ("eyelid_L_01", "eyelid_R_01")
    excluded = default_layout_exclusions(face)
    for name, vertex in zip(("eyeBlink_L", "eyeBlink_R"), with_lids.triangles[-2:, 0]):
        moved = np.linalg.norm(face.expression(name), axis=1)
        assert excluded["eyelid"][vertex] and moved[vertex] == moved.max()
        assert moved[vertex] > 0.5  # cm: the lid closes, the marker follows it
        lid = moved > 0.05 * moved.max()
        assert face.neutral[vertex, 1] > np.median(face.neutral[lid, 1])  # the upper lid
    assert face.neutral[with_lids.triangles[-2, 0], 0] > 0 > face.neutral[with_lids.triangles[-1, 0], 0]


def test_default_layout_needs_ict_topology(face):
    small = Dataset(neutral=np.eye(3), faces=[[0, 1, 2]], uv=np.zeros((3, 2)), face_uv=[[0, 1, 2]],
                    shapes=np.ones((1, 3, 3)), names=("s",))
    with pytest.raises(ValueError, match="ICT face topology"):
        default_layout(small)


def test_json_round_trip(tmp_path, layout):
    mixed = BundleLayout(layout.names[:3] + ("between",),
                         np.vstack([layout.triangles[:3], [[10, 11, 12]]]),
                         np.vstack([layout.barycentric[:3], [[0.2, 0.3, 0.5]]]))
    path = tmp_path / "layout.json"
    save_layout(mixed, path)
    entries = json.loads(path.read_text())
    assert entries[0] == {"name": mixed.names[0], "vertex": int(mixed.triangles[0, 0])}
    assert entries[3]["triangle"] == [10, 11, 12]
    back = load_layout(path, n_vertices=9409)
    assert back.names == mixed.names
    np.testing.assert_array_equal(back.triangles, mixed.triangles)
    np.testing.assert_array_equal(back.barycentric, mixed.barycentric)
    assert [p.name for p in tmp_path.iterdir()] == ["layout.json"]  # no temp file left behind
    save_layout(layout, path)
    assert load_layout(path).fingerprint() == layout.fingerprint()


def test_marker_offsets_round_trip_and_move_only_the_markers(tmp_path, layout):
    """A layout's offsets (markers off the marker region) survive JSON, change the fingerprint only
    when there are any, and move the markers, not the surface points."""
    offsets = np.zeros((layout.n_bundles, 3))
    offsets[2] = [0.0, 0.4, 0.6]
    shifted = BundleLayout(layout.names, layout.triangles, layout.barycentric, offsets)
    path = tmp_path / "layout.json"
    save_layout(shifted, path)
    entries = json.loads(path.read_text())
    assert entries[2]["offset"] == [0.0, 0.4, 0.6] and "offset" not in entries[0]
    back = load_layout(path)
    np.testing.assert_array_equal(back.offsets, offsets)
    assert back.fingerprint() == shifted.fingerprint() != layout.fingerprint()
    assert BundleLayout(layout.names, layout.triangles, layout.barycentric,
                        np.zeros((layout.n_bundles, 3))).fingerprint() == layout.fingerprint()
    face = load_ict_face()
    np.testing.assert_array_equal(shifted.positions(face.neutral), layout.positions(face.neutral))
    np.testing.assert_allclose(back.positions(face.neutral) + back.offsets - layout.positions(face.neutral), offsets)


def test_csv_formats(tmp_path):
    simple = tmp_path / "simple.csv"
    simple.write_text("name,vertex\nchin_01,5\nnose_01, 7\n\n")
    got = load_layout(simple)
    assert got.names == ("chin_01", "nose_01")
    np.testing.assert_array_equal(got.triangles[:, 0], [5, 7])
    bary = tmp_path / "bary.csv"
    bary.write_text("name,v0,v1,v2,b0,b1,b2\nm,1,2,3,0.333,0.333,0.334\nn,4,5,6,1,0,0\n")
    got = load_layout(bary)
    np.testing.assert_array_equal(got.triangles, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_allclose(got.barycentric[0], [0.333, 0.333, 0.334])


@pytest.mark.parametrize("name, text, match", [
    ("hdr.csv", "label,index\na,1\n", r"hdr\.csv, line 1"),
    ("neg.csv", "name,vertex\na,1\nb,-4\n", r"neg\.csv, line 3"),
    ("big.csv", "name,vertex\na,99\n", r"big\.csv, line 2.*outside \[0, 10\)"),
    ("float.csv", "name,vertex\na,1.5\n", r"float\.csv, line 2.*integer"),
    ("fields.csv", "name,vertex\na,1,2\n", r"fields\.csv, line 2"),
    ("sum.csv", "name,v0,v1,v2,b0,b1,b2\na,1,2,3,0.5,0.5,0.5\n", r"sum\.csv, line 2.*sum to 1"),
    ("dupe.csv", "name,vertex\na,1\na,2\n", r"dupe\.csv.*unique"),
    ("empty.csv", "name,vertex\n", r"empty\.csv.*no bundle"),
    ("broken.json", "[{\"name\": \"a\", \"vertex\": 1", r"broken\.json.*JSON"),
    ("nokey.json", "[{\"name\": \"a\", \"vertex\": 1}, {\"name\": \"b\"}]", r"nokey\.json, entry 2"),
    ("tri.json", "[{\"name\": \"a\", \"triangle\": [1, 2], \"barycentric\": [1, 0]}]", r"tri\.json, entry 1"),
    ("obj.json", "{\"a\": 1}", r"obj\.json.*list"),
    ("off.json", "[{\"name\": \"a\", \"vertex\": 1, \"offset\": [0, 1]}]", r"off\.json, entry 1.*offset"),
    ("offnan.json", "[{\"name\": \"a\", \"vertex\": 1, \"offset\": [0, NaN, 1]}]", r"offnan\.json.*offset"),
])
def test_bad_layout_files(tmp_path, name, text, match):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(ValueError, match=match):
        load_layout(path, n_vertices=10)


def test_missing_file(tmp_path):
    with pytest.raises(ValueError, match="absent.json"):
        load_layout(tmp_path / "absent.json")
