"""Capture tools on the ICT face: a layout and an actor's neutral from a take, the actor's dataset
and index, actor-specific rigs, and ARAP augmentation."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lgi_gpu.capture import actor_fit, augment, rig
from lgi_gpu.capture.layout_from_take import layout_from_points, layout_from_take
from lgi_gpu.capture.takes import write_trc
from lgi_gpu.core.model import BundleLayout
from lgi_gpu.datasets.ict import ActorFace, load_embedded_take, load_ict_face, make_rom_dataset
from lgi_gpu.datasets.layouts import default_layout

pytest.importorskip("igl")

MOTION = (Rotation.from_rotvec([0.1, -0.25, 0.05]).as_matrix(), np.array([3.0, -2.0, 5.0]))


@pytest.fixture(scope="module")
def face():
    return load_ict_face()


@pytest.fixture(scope="module")
def other_marker_set(face):
    """Another team's markers: near the default layout's, at random points of a neighbouring triangle."""
    base = default_layout(count=120)
    rng = np.random.default_rng(7)
    triangles = np.concatenate([face.faces[:, [0, 1, 2]], face.faces[:, [0, 2, 3]]])
    triangles = triangles[np.all(triangles < face.narrow_face_vertex_count, axis=1)]  # markers go on the face
    chosen, bary = [], []
    for vertex in base.triangles[:, 0]:
        candidates = np.flatnonzero((triangles == vertex).any(axis=1))
        chosen.append(triangles[rng.choice(candidates)])
        bary.append(rng.dirichlet([2.0, 2.0, 2.0]))
    return BundleLayout(tuple(f"M{k:03d}" for k in range(len(chosen))), np.array(chosen), np.array(bary))


@pytest.fixture(scope="module")
def identity():
    return np.random.default_rng(5).standard_normal(100)


def moved(points):
    rotation, translation = MOTION
    return points @ rotation.T + translation


# ---------------------------------------------------------------------------------- layout_from_take

def test_layout_from_take_recovers_surface_points(face, other_marker_set, tmp_path):
    truth = other_marker_set.positions(face.neutral)
    markers = moved(truth)[None].repeat(3, axis=0)
    markers[1] += 1.0  # another (not neutral) frame
    write_trc(tmp_path / "neutral.trc", 10.0 * markers, [f"Sub:{n}" for n in other_marker_set.names], fps=30)
    fit = layout_from_take(tmp_path / "neutral.trc", 0, face.neutral, face.faces,
                           marker_region=face.narrow_face_vertex_count)
    assert fit.layout.names == other_marker_set.names  # the take's labels, "Sub:" dropped
    error_mm = 10.0 * np.linalg.norm(fit.layout.positions(face.neutral) - truth, axis=1)
    assert error_mm.max() < 0.01, error_mm.max()
    assert 10.0 * fit.distances.max() < 0.01
    np.testing.assert_allclose(fit.rotation, MOTION[0].T, atol=1e-5)
    # Snapped to vertices, the layout is a valid index layout on the ICT dataset.
    snapped = layout_from_points(moved(truth), other_marker_set.names, face.neutral, face.faces, snap_to_vertex=True)
    assert np.all(snapped.layout.barycentric.max(axis=1) == 1.0)


def test_layout_from_take_refuses_far_markers(face, other_marker_set):
    truth = other_marker_set.positions(face.neutral)
    normals = np.cross(*(face.neutral[other_marker_set.triangles[:, k]] - face.neutral[other_marker_set.triangles[:, 0]]
                         for k in (1, 2)))
    off = truth.copy()
    off[17] += 0.8 * normals[17] / np.linalg.norm(normals[17])  # 8 mm off the skin
    # Under the 1 cm default: accepted, named with its distance; the others still land where they are.
    accepted = layout_from_points(moved(off), other_marker_set.names, face.neutral, face.faces)
    assert [name for name, _ in accepted.far] == ["M017"] and 7.0 < accepted.far[0][1] < 8.5
    assert "M017 7." in accepted.far_summary() or "M017 8." in accepted.far_summary()
    others = np.arange(len(truth)) != 17
    assert 10.0 * np.abs(accepted.layout.positions(face.neutral) - truth)[others].max() < 0.01
    with pytest.raises(ValueError, match=r"1 of 120 markers are farther than 3\.0 mm.*M017 [78]\.\d mm"):
        layout_from_points(moved(off), other_marker_set.names, face.neutral, face.faces, max_distance=0.3)
    off[17] += 0.8 * normals[17] / np.linalg.norm(normals[17])  # 16 mm: refused by default
    with pytest.raises(ValueError, match=r"farther than 10\.0 mm.*M017 1[56]\.\d mm"):
        layout_from_points(moved(off), other_marker_set.names, face.neutral, face.faces)
    close = truth.copy()
    close[5] = close[6] + 0.01
    with pytest.raises(ValueError, match="same mesh vertex|land on"):
        layout_from_points(close, other_marker_set.names, face.neutral, face.faces, align=False)
    missing = truth.copy()
    missing[3] = np.nan
    with pytest.raises(ValueError, match=r"\['M003'\] are missing in the neutral frame"):
        layout_from_points(missing, other_marker_set.names, face.neutral, face.faces)


# ---------------------------------------------------------------------------------------- actor fit

def test_actor_fit_recovers_identity(face, identity):
    layout = default_layout()
    actor_neutral = face.neutral + np.tensordot(identity, face.identities, 1)
    rng = np.random.default_rng(1)
    markers = moved(layout.positions(actor_neutral) + rng.normal(scale=0.03, size=(layout.n_bundles, 3)))
    fit = actor_fit.fit_actor_neutral(markers, layout, noise=0.03)
    region = face.narrow_face_vertex_count
    error_mm = 10.0 * np.linalg.norm(fit.neutral - actor_neutral, axis=1)[:region]
    generic_mm = 10.0 * np.linalg.norm(face.neutral - actor_neutral, axis=1)[:region]
    # Stated: 0.3 mm marker noise, 150 markers -> narrow-face vertex error under 0.5 mm mean (the
    # generic face is 3 mm off), the 10 leading coefficients within 0.3 of the truth.
    assert error_mm.mean() < 0.5 and generic_mm.mean() > 2.5, (error_mm.mean(), generic_mm.mean())
    assert np.abs(fit.coefficients[:10] - identity[:10]).max() < 0.3
    # The pose is only determined up to what the identity modes can also explain (they include
    # some rigid motion): within a fraction of a degree.
    angle = np.degrees(np.linalg.norm(Rotation.from_matrix(fit.rotation @ MOTION[0]).as_rotvec()))
    assert angle < 0.5, angle
    assert 0.2 < 10.0 * fit.rms() < 0.5  # the residual is the noise
    # Noise-free, the fit is exact up to the prior's pull.
    exact = actor_fit.fit_actor_neutral(moved(layout.positions(actor_neutral)), layout, noise=1e-3)
    assert 10.0 * np.linalg.norm(exact.neutral - actor_neutral, axis=1)[:region].max() < 0.05


@pytest.fixture(scope="module")
def actor_from_other_markers(face, other_marker_set, identity):
    """Another person with another marker set: neutral and layout fitted together from one frame."""
    actor_neutral = face.neutral + np.tensordot(identity, face.identities, 1)
    rng = np.random.default_rng(2)
    markers = moved(other_marker_set.positions(actor_neutral) + rng.normal(scale=0.03, size=(len(other_marker_set.names), 3)))
    fit = actor_fit.fit_actor_to_take(markers, other_marker_set.names, rounds=3, snap_to_vertex=True)
    return actor_neutral, fit


def test_fit_actor_and_layout_together(face, other_marker_set, actor_from_other_markers):
    actor_neutral, fit = actor_from_other_markers
    region = face.narrow_face_vertex_count
    error_mm = 10.0 * np.linalg.norm(fit.neutral - actor_neutral, axis=1)[:region]
    generic_mm = 10.0 * np.linalg.norm(face.neutral - actor_neutral, axis=1)[:region]
    # Where on the skin each marker sits is unknown too, so this is less exact than with a known
    # layout: stated, at most half the generic face's error.
    assert error_mm.mean() < 0.5 * generic_mm.mean(), (error_mm.mean(), generic_mm.mean())
    placed_mm = 10.0 * np.linalg.norm(fit.layout.positions(actor_neutral) - other_marker_set.positions(actor_neutral), axis=1)
    assert np.median(placed_mm) < 2.5


@pytest.fixture(scope="module")
def actor_index(face, identity, actor_from_other_markers):
    """The generic range of motion retargeted onto the fitted neutral, indexed for the found layout."""
    from lgi_gpu.core.pipeline import build_index

    _, fit = actor_from_other_markers
    generic = make_rom_dataset(load_embedded_take("alex_rom_3").weights, n_poses=40)
    dataset = actor_fit.retarget_dataset(generic, fit.neutral)
    np.testing.assert_array_equal(dataset.shapes, generic.shapes)
    np.testing.assert_allclose(dataset.neutral, fit.neutral, atol=1e-5)
    return build_index(dataset, fit.layout, log=None), dataset


def test_other_person_take_solves(actor_from_other_markers, actor_index, identity, other_marker_set):
    from lgi_gpu.core.pipeline import solve

    actor_neutral, fit = actor_from_other_markers
    index, dataset = actor_index
    person = ActorFace(identity=identity)
    weights = load_embedded_take("S07-001").weights[:120:20]
    truth = person.neutral[None] + person.displacements(weights)
    # The take: the person's real markers, stabilised (here: put in the fitted frame directly).
    markers = moved(other_marker_set.positions(truth)) @ fit.rotation.T + fit.translation
    result = solve(index, markers)
    region = index.marker_region
    error_mm = 10.0 * np.linalg.norm(result.vertices[:, :region] - truth[:, :region], axis=2)
    # The neutral's identity error (about 1 mm) and the marker placement error carry over.
    assert error_mm.mean() < 2.0, error_mm.mean()


# -------------------------------------------------------------------------------------------- rigs

def test_actor_rig_export(actor_index, tmp_path):
    from lgi_gpu.datasets.obj_folder import read_obj

    index, _ = actor_index
    combos = (("noseSneer_L", "mouthUpperUp_L"), ("noseSneer_L", "mouthUpperUp_L", "cheekSquint_L"))
    built = rig.build_actor_rig(index, combinations=combos, singles=["jawOpen"])
    assert built.names == ("cheekSquint_L", "jawOpen", "mouthUpperUp_L", "noseSneer_L")
    assert 10.0 * built.template_residual.max() < 1e-6  # the reconstructions pass through the bundles
    single = [built.names.index(m) for m in combos[1]]
    np.testing.assert_allclose(built.correctives[1], built.combination_shapes[1] - built.blendshapes[single].sum(0))
    weights = np.zeros(len(built.names))
    weights[single] = 1.0
    # The rig at a combination's full weights: its reconstruction (this triple's members also hold
    # the pair, whose corrective is part of the rig too).
    np.testing.assert_allclose(built.evaluate(weights) - built.correctives[0],
                               built.neutral + built.combination_shapes[1], atol=1e-9)
    paths = rig.write_rig(built, tmp_path / "rig", index.faces, index.uv, index.face_uv)
    assert sorted(p.name for p in paths["blendshapes"]) == sorted(f"{n}.obj" for n in built.names)
    assert [p.name for p in paths["correctives"]] == ["noseSneer_L+mouthUpperUp_L.obj",
                                                       "noseSneer_L+mouthUpperUp_L+cheekSquint_L.obj"]
    vertices, faces, uv, face_uv = read_obj(tmp_path / "rig" / "blendshapes" / "jawOpen.obj")
    np.testing.assert_allclose(vertices, built.neutral + built.blendshapes[1], atol=1e-12)
    np.testing.assert_array_equal(faces, index.faces)
    with np.load(paths["npz"], allow_pickle=False) as data:
        assert list(data["names"]) == list(built.names)
        np.testing.assert_array_equal(data["combination_members"], [[3, 2, -1], [3, 2, 0]])
        np.testing.assert_allclose(data["correctives"], built.correctives)
    with pytest.raises(ValueError, match=r"\['mouthNope'\] are not in the template"):
        rig.build_actor_rig(index, combinations=[("jawOpen", "mouthNope")], singles=[])
    with pytest.raises(ValueError, match="unknown"):
        rig.build_actor_rig(index, combinations=[("jawOpen", "mouthNope")])
    assert rig.parse_combinations("a+b, c+d+e,") == (("a", "b"), ("c", "d", "e"))


def test_lgi_rig_command(actor_index, tmp_path, capsys):
    from lgi_gpu.cli.main import main
    from lgi_gpu.core.index import save_index

    index, _ = actor_index
    path = save_index(index, tmp_path / "actor.npz")
    code = main(["rig", "--index", str(path), "--out", str(tmp_path / "rig"), "--singles", "jawOpen",
                 "--combinations", "jawOpen+mouthFunnel", "--quiet"])
    assert code == 0, capsys.readouterr().err
    assert (tmp_path / "rig" / "correctives" / "jawOpen+mouthFunnel.obj").is_file()
    assert sorted(p.name for p in (tmp_path / "rig" / "blendshapes").iterdir()) == ["jawOpen.obj", "mouthFunnel.obj"]
    assert main(["rig", "--index", str(path), "--combinations", "jawOpen+nope", "--quiet"]) == 2


# ------------------------------------------------------------------------------------ augmentation

def test_arap_interpolation_of_a_rigid_motion_is_rigid(face):
    a = face.neutral.astype(np.float64)
    b = a @ Rotation.from_rotvec([0.0, 1.0, 0.0]).as_matrix().T
    ts = [0.0, 0.5, 1.0]
    arap = augment.arap_interpolate(a, b, face.faces, ts)
    np.testing.assert_allclose(arap[0], a, atol=1e-6)
    np.testing.assert_allclose(arap[2], b, atol=1e-6)
    half = a @ Rotation.from_rotvec([0.0, 0.5, 0.0]).as_matrix().T
    np.testing.assert_allclose(arap[1] - arap[1].mean(0), half - half.mean(0), atol=1e-3)
    assert augment.edge_length_error(arap[1], a, b, face.faces, 0.5) < 1e-4
    assert augment.edge_length_error(0.5 * (a + b), a, b, face.faces, 0.5) > 0.05  # the chord: 12% shorter


def test_augment_dataset_with_arap_inbetweens():
    dataset = make_rom_dataset(load_embedded_take("alex_rom_3").weights, n_poses=10)
    neutral = dataset.neutral.astype(np.float64)
    # Pairs whose motion rotates the skin: the jaw closing the lips over an open mouth, the mouth
    # swinging side to side.
    pairs = [("jawOpen", "mouthClose"), ("mouthLeft", "mouthRight")]
    augmented = augment.augment_dataset(dataset, pairs, steps=3)
    assert augmented.n_shapes == dataset.n_shapes + 6
    assert augmented.names[dataset.n_shapes:dataset.n_shapes + 3] == (
        "jawOpen~mouthClose@0.250", "jawOpen~mouthClose@0.500", "jawOpen~mouthClose@0.750")
    np.testing.assert_array_equal(augmented.shapes[:dataset.n_shapes], dataset.shapes)
    jaw = dataset.jaw[dataset.names.index("jawOpen")]
    np.testing.assert_allclose(augmented.jaw[dataset.n_shapes + 1], 0.5 * (jaw + dataset.jaw[dataset.names.index("mouthClose")]))
    linear = augment.augment_dataset(dataset, pairs, steps=3, method="linear")
    for p, (a_name, b_name) in enumerate(pairs):
        a = neutral + dataset.shapes[dataset.names.index(a_name)]
        b = neutral + dataset.shapes[dataset.names.index(b_name)]
        k = dataset.n_shapes + 3 * p + 1  # t = 0.5
        arap_error = augment.edge_length_error(neutral + augmented.shapes[k], a, b, dataset.faces, 0.5)
        linear_error = augment.edge_length_error(neutral + linear.shapes[k], a, b, dataset.faces, 0.5)
        assert arap_error < 0.8 * linear_error, (a_name, b_name, arap_error, linear_error)
    with pytest.raises(ValueError, match="no shape named 'nope'"):
        augment.augment_dataset(dataset, [("nope", "jawOpen")])
    with_neutral = augment.augment_dataset(dataset, [("neutral", "jawOpen")], steps=1)
    assert with_neutral.names[-1] == "neutral~jawOpen@0.500"


def test_fit_actor_and_layout_commands(face, identity, tmp_path, capsys):
    from lgi_gpu.cli.main import main
    from lgi_gpu.datasets.layouts import load_layout, save_layout
    from lgi_gpu.datasets.obj_folder import read_obj

    layout = default_layout()
    save_layout(layout, tmp_path / "ict_layout.json")
    actor_neutral = face.neutral + np.tensordot(identity, face.identities, 1)
    markers = moved(layout.positions(actor_neutral))[None]
    write_trc(tmp_path / "neutral.trc", 10.0 * markers, layout.names, fps=60)
    code = main(["fit-actor", "--take", str(tmp_path / "neutral.trc"), "--layout", str(tmp_path / "ict_layout.json"),
                 "--noise-mm", "0.1", "--out", str(tmp_path / "actor")])
    assert code == 0, capsys.readouterr().err
    fitted = read_obj(tmp_path / "actor" / "neutral.obj")[0]
    region = face.narrow_face_vertex_count
    assert 10.0 * np.linalg.norm(fitted - actor_neutral, axis=1)[:region].mean() < 0.2
    with np.load(tmp_path / "actor" / "actor.npz") as data:
        assert data["coefficients"].shape == (100,)
    # The layout of the same markers found on the fitted neutral.
    code = main(["layout-from-take", "--take", str(tmp_path / "neutral.trc"), "--neutral",
                 str(tmp_path / "actor" / "neutral.obj"), "--out", str(tmp_path / "found.json")])
    assert code == 0, capsys.readouterr().err
    found = load_layout(tmp_path / "found.json")
    assert found.names == layout.names
    assert 10.0 * np.linalg.norm(found.positions(actor_neutral) - layout.positions(actor_neutral), axis=1).max() < 0.5
    assert main(["layout-from-take", "--take", str(tmp_path / "neutral.trc"), "--frame", "5"]) == 2
    assert "outside the take's 1 frames" in capsys.readouterr().err
