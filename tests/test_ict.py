"""The shipped ICT face and takes, the ARKit CSV reader, the non-linear actor, the ROM dataset."""

import numpy as np
import pytest

from lgi_gpu.core.model import Dataset
from lgi_gpu.datasets.ict import (
    ActorFace,
    default_dataset,
    embedded_take_names,
    load_embedded_take,
    load_ict_face,
    make_rom_dataset,
    read_arkit_csv,
)

ARKIT_COLUMNS = (
    "EyeBlinkLeft,EyeLookDownLeft,EyeLookInLeft,EyeLookOutLeft,EyeLookUpLeft,EyeSquintLeft,EyeWideLeft,"
    "EyeBlinkRight,EyeLookDownRight,EyeLookInRight,EyeLookOutRight,EyeLookUpRight,EyeSquintRight,"
    "EyeWideRight,JawForward,JawRight,JawLeft,JawOpen,MouthClose,MouthFunnel,MouthPucker,MouthRight,"
    "MouthLeft,MouthSmileLeft,MouthSmileRight,MouthFrownLeft,MouthFrownRight,MouthDimpleLeft,"
    "MouthDimpleRight,MouthStretchLeft,MouthStretchRight,MouthRollLower,MouthRollUpper,MouthShrugLower,"
    "MouthShrugUpper,MouthPressLeft,MouthPressRight,MouthLowerDownLeft,MouthLowerDownRight,"
    "MouthUpperUpLeft,MouthUpperUpRight,BrowDownLeft,BrowDownRight,BrowInnerUp,BrowOuterUpLeft,"
    "BrowOuterUpRight,CheekPuff,CheekSquintLeft,CheekSquintRight,NoseSneerLeft,NoseSneerRight,TongueOut"
).split(",")
HEADER = "Timecode,BlendShapeCount," + ",".join(ARKIT_COLUMNS) + ",HeadYaw,HeadPitch,HeadRoll"


def _row(timecode, values, count=61):
    return f"{timecode},{count}," + ",".join(f"{v:.4f}" for v in values) + ",0.1,0.2,0.3"


@pytest.fixture(scope="module")
def face():
    return load_ict_face()


@pytest.fixture(scope="module")
def actor():
    return ActorFace()


def test_face_shapes(face):
    assert face.neutral.shape == (9409, 3)
    assert face.faces.shape == (9230, 4) and face.face_uv.shape == (9230, 4)
    assert face.expressions.shape == (53, 9409, 3) and len(face.expression_names) == 53
    assert face.identities.shape[1:] == (9409, 3) and face.identities.shape[0] >= 1
    assert face.landmarks_68.shape == (68,)
    assert face.narrow_face_vertex_count == 6706
    assert not face.neutral.flags.writeable


def test_embedded_takes(face):
    assert set(embedded_take_names()) == {"alex_rom_3", "alex_rom_4", "S07-001"}
    take = load_embedded_take("alex_rom_3")
    assert take.weights.shape == (4030, 53) and take.weights.dtype == np.float64
    assert take.fps == 30.0
    assert 0.0 <= take.weights.min() and take.weights.max() <= 1.0
    # BrowInnerUp and CheekPuff drive both halves.
    names = face.expression_names
    for base in ("browInnerUp", "cheekPuff"):
        np.testing.assert_array_equal(take.weights[:, names.index(base + "_L")],
                                      take.weights[:, names.index(base + "_R")])
    with pytest.raises(ValueError, match="nope"):
        load_embedded_take("nope")
    with np.load(__import__("importlib.resources").resources.files("lgi_gpu.data") / "arkit_takes.npz",
                 allow_pickle=False) as data:
        assert data["S07-001"].dtype == np.float32 and data["names"].shape == (53,)


def test_read_arkit_csv_mapping(tmp_path, face):
    values = np.zeros(len(ARKIT_COLUMNS))
    values[ARKIT_COLUMNS.index("EyeBlinkLeft")] = 0.25
    values[ARKIT_COLUMNS.index("JawOpen")] = 1.2  # clamped to 1
    values[ARKIT_COLUMNS.index("MouthLeft")] = 0.5
    values[ARKIT_COLUMNS.index("BrowInnerUp")] = 0.75
    values[ARKIT_COLUMNS.index("TongueOut")] = 0.9  # dropped
    values[ARKIT_COLUMNS.index("MouthSmileRight")] = -0.1  # clamped to 0
    lines = [HEADER, _row("10:00:00:00.000", values), _row("10:00:00:02.000", values, count=0),
             "10:00:00:04.000,61,0.1", _row("10:00:00:06.000", values * 0)]
    path = tmp_path / "mine.csv"
    path.write_text("\n".join(lines) + "\n")
    take = read_arkit_csv(path)
    names = face.expression_names
    assert take.name == "mine" and take.weights.shape == (2, 53)  # two lost-tracking rows skipped
    expected = np.zeros(53)
    expected[names.index("eyeBlink_L")] = 0.25
    expected[names.index("jawOpen")] = 1.0
    expected[names.index("mouthLeft")] = 0.5
    expected[names.index("browInnerUp_L")] = expected[names.index("browInnerUp_R")] = 0.75
    np.testing.assert_allclose(take.weights[0], expected)
    np.testing.assert_array_equal(take.weights[1], 0.0)


def test_read_arkit_csv_bad_inputs(tmp_path):
    bad = tmp_path / "bad_header.csv"
    bad.write_text("Frame,Count,EyeBlinkLeft\n1,2,3\n")
    with pytest.raises(ValueError, match="bad_header.csv"):
        read_arkit_csv(bad)
    short = tmp_path / "short_header.csv"
    short.write_text("Timecode,BlendShapeCount,EyeBlinkLeft\n10:00:00:00.000,1,0.5\n")
    with pytest.raises(ValueError, match="short_header.csv.*lacks"):
        read_arkit_csv(short)
    text = tmp_path / "text.csv"
    text.write_text(HEADER + "\n" + _row("10:00:00:00.000", np.zeros(52)).replace("0.0000", "abc", 1) + "\n")
    with pytest.raises(ValueError, match="text.csv, row 2"):
        read_arkit_csv(text)
    empty = tmp_path / "only_header.csv"
    empty.write_text(HEADER + "\n")
    with pytest.raises(ValueError, match="only_header.csv"):
        read_arkit_csv(empty)


def test_read_arkit_csv_matches_embedded():
    from pathlib import Path

    source = Path("/work/shared/data/arkit_takes/S07-001.csv")
    if not source.exists():
        pytest.skip("shared data not available")
    take = read_arkit_csv(source)
    embedded = load_embedded_take("S07-001")
    assert take.fps == embedded.fps == 30.0
    np.testing.assert_allclose(take.weights, embedded.weights, atol=1e-7)


def _axis_distance(actor, points):
    rel = points - actor.jaw_hinge_origin
    return np.linalg.norm(rel - np.outer(rel @ actor.jaw_hinge_axis, actor.jaw_hinge_axis), axis=1)


def test_jaw_hinge(actor, face):
    assert abs(actor.jaw_hinge_axis[0]) > 0.99  # left-right
    assert 0.05 < actor.theta_max < 0.5  # radians
    jaw = np.linalg.norm(face.expression("jawOpen"), axis=1)
    skin = actor.jaw_skin_weights
    assert skin.shape == (9409,) and skin.min() >= 0 and skin.max() <= 1
    # The forehead does not follow the jaw; the chin does.
    assert skin[face.landmarks_68[8]] == 1.0 and skin[face.landmarks_68[27]] == 0.0
    weights = np.zeros((3, 53))
    weights[:, face.expression_names.index("jawOpen")] = [0.0, 0.5, 1.0]
    np.testing.assert_allclose(actor.jaw_angle(weights), [0.0, 0.5 * actor.theta_max, actor.theta_max])
    # Full jawOpen alone is close to ICT's jawOpen (the fit explains it).
    full = actor.displacements(weights[2:])[0]
    assert np.abs(full - face.expression("jawOpen")).max() < 0.05 * jaw.max()


def test_jaw_rotates_on_an_arc(actor, face):
    # A fully skinned chin vertex whose non-rigid remainder has no radial part: on the actor it keeps
    # its distance from the hinge axis at every opening, while a linear blend chords the arc.
    jaw = np.linalg.norm(face.expression("jawOpen"), axis=1)
    rel = actor.neutral - actor.jaw_hinge_origin
    radial = rel - np.outer(rel @ actor.jaw_hinge_axis, actor.jaw_hinge_axis)
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    radial_rem = np.abs(np.einsum("vd,vd->v", actor.jaw_remainder, radial))
    chin = np.flatnonzero((actor.jaw_skin_weights == 1.0) & (jaw > 0.5 * jaw.max()))
    vertex = chin[np.argmin(radial_rem[chin])]
    levels = np.linspace(0.0, 1.0, 9)
    weights = np.zeros((9, 53))
    weights[:, face.expression_names.index("jawOpen")] = levels
    disp = actor.displacements(weights)[:, vertex]
    on_actor = _axis_distance(actor, actor.neutral[vertex] + disp)
    linear = _axis_distance(actor, actor.neutral[vertex] + levels[:, None] * disp[-1])
    sagitta = np.ptp(linear)
    assert sagitta > 0.03  # cm: the chord is well inside the arc at half opening
    assert np.ptp(on_actor) < 0.02 * sagitta


def test_combinations_are_not_sums(actor, face):
    names = face.expression_names
    a, b = (names.index(n) for n in actor.corrective_pairs[0])
    weights = np.zeros((3, 53))
    weights[0, a] = weights[2, a] = 1.0
    weights[1, b] = weights[2, b] = 1.0
    da, db, dab = actor.displacements(weights).astype(np.float64)
    assert np.abs(dab - (da + db)).max() > 0.05  # cm
    # In-betweens are not scaled copies of the full shape.
    smile = names.index("mouthSmile_L")
    w = np.zeros((2, 53))
    w[0, smile], w[1, smile] = 0.5, 1.0
    half, full = actor.displacements(w).astype(np.float64)
    assert np.abs(half - 0.5 * full).max() > 0.005


def test_displacements_vectorised(actor):
    """Chunked and whole evaluation agree (the time it takes: perf/bench_unit_timings.py)."""
    take = load_embedded_take("S07-001").weights[:1000]
    out = actor.displacements(take, chunk=128)
    assert out.shape == (1000, 9409, 3) and out.dtype == np.float32
    np.testing.assert_allclose(actor.displacements(take[:7], chunk=3), out[:7], atol=1e-5)
    with pytest.raises(ValueError, match="weights"):
        actor.displacements(np.zeros((2, 52)))


def test_displacements_of_some_vertices_are_those_of_the_whole_mesh(actor):
    """A subset of vertices (the triangles markers sit on) moves as it does in the whole mesh: each
    vertex's displacement, jaw and correctives included, is its own. Float32 results, so within a
    float32 rounding of the whole-mesh sums (the subset's products are summed in another blocking)."""
    take = load_embedded_take("S07-001").weights[::37]
    whole = actor.displacements(take)
    picked = np.array([5, 0, 9408, 4000, 4000 + 1, 140, 6705, 8])   # any order, jaw and upper face alike
    assert actor.jaw_skin_weights[picked].max() > 0.5 and actor.jaw_skin_weights[picked].min() == 0
    part = actor.displacements(take, vertices=picked, chunk=4)
    assert part.shape == (take.shape[0], picked.size, 3) and part.dtype == np.float32
    np.testing.assert_allclose(part, whole[:, picked], rtol=1e-6, atol=1e-6)
    assert np.abs(whole[:, picked]).max() > 0.1   # the picked vertices do move


def test_identity_actor(face):
    coeffs = np.zeros(face.identities.shape[0])
    coeffs[0] = 1.0
    other = ActorFace(identity=coeffs)
    np.testing.assert_allclose(other.neutral, face.neutral + face.identities[0], atol=1e-5)


def test_rom_dataset_small(actor, face):
    take = load_embedded_take("alex_rom_4").weights
    ds = make_rom_dataset(take, n_poses=20, actor=actor)
    assert isinstance(ds, Dataset)
    rom = [n for n in ds.names if n.startswith("rom_")]
    assert len(rom) == 20 and all(len(n) == 8 for n in rom)
    assert "jawOpen" in ds.names and "jawOpen_050" in ds.names and "mouthSmile_L_050" in ds.names
    assert ds.jaw.shape == (ds.n_shapes, 1)
    assert ds.jaw[ds.names.index("jawOpen"), 0] == pytest.approx(actor.theta_max)
    assert ds.marker_region == face.narrow_face_vertex_count
    flat = ds.shapes.reshape(ds.n_shapes, -1)
    assert len(np.unique(flat, axis=0)) == ds.n_shapes  # no exact duplicates
    assert np.all(np.abs(flat).max(axis=1) > 0)  # none equals the neutral
    # A ROM shape is its frame through the actor.
    frame = int(rom[0][4:])
    np.testing.assert_array_equal(ds.shapes[ds.names.index(rom[0])], actor.displacements(take[frame:frame + 1])[0])
    with pytest.raises(ValueError, match="take_weights"):
        make_rom_dataset(np.zeros((5, 3)), actor=actor)


def test_default_dataset_deterministic():
    """Two builds of the default dataset are identical (its build time: perf/bench_unit_timings.py)."""
    first = default_dataset()
    assert 300 < first.n_shapes < 1000
    second = default_dataset()
    assert first.fingerprint() == second.fingerprint()
