"""A take as a real capture exports it: ``lgi layout-from-take`` and ``lgi fit-actor`` on markers in the
capture's coordinates (the face about 75 cm from the origin, turned, in centimetres, the head moving),
with forehead markers 5-9 mm off the face area, as C3D and TRC.

The synthetic capture: a 41-marker set (36 at random points of the face area's triangles near the
default layout's spots, 5 on the forehead just above the area), on the ICT neutral or on another
identity's, moved by a rigid pose (an arbitrary rotation, 75 cm offset) plus a small head motion
(0.6-1.7 cm, about 1.5 degrees) and 0.1 mm noise.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lgi_gpu.capture.alignment import closest_points
from lgi_gpu.capture.takes import write_trc
from lgi_gpu.core.model import BundleLayout
from lgi_gpu.datasets.ict import identity_actor, load_ict_face
from lgi_gpu.datasets.layouts import default_layout

ezc3d = pytest.importorskip("ezc3d")
pytest.importorskip("igl")

FPS = 60.0
N_FRAMES = 30
N_FACE_MARKERS = 36
CAPTURE_ROTATION = Rotation.from_rotvec([0.5, 2.4, -0.8]).as_matrix()
CAPTURE_OFFSET = np.array([38.0, 58.0, -30.0])  # cm: the face ends up about 75 cm from the origin
NOISE_CM = 0.01  # 0.1 mm per axis


@pytest.fixture(scope="module")
def face():
    return load_ict_face()


def _area_triangles(face):
    triangles = np.concatenate([face.faces[:, [0, 1, 2]], face.faces[:, [0, 2, 3]]])
    return triangles[np.all(triangles < face.narrow_face_vertex_count, axis=1)]


@pytest.fixture(scope="module")
def marker_set(face):
    """(face-area layout of 36 markers, 5 forehead vertex ids, 41 labels)."""
    base = default_layout(count=N_FACE_MARKERS)
    triangles = _area_triangles(face)
    rng = np.random.default_rng(11)
    chosen, bary = [], []
    for vertex in base.triangles[:, 0]:
        candidates = np.flatnonzero((triangles == vertex).any(axis=1))
        chosen.append(triangles[rng.choice(candidates)])
        bary.append(rng.dirichlet([2.0, 2.0, 2.0]))
    names = tuple(f"F{k:02d}" for k in range(N_FACE_MARKERS))
    on_area = BundleLayout(names, np.array(chosen), np.array(bary))
    # Forehead markers: vertices outside the face area, in front, above it, 5-9 mm from it, spread
    # across the brow.
    neutral = face.neutral.astype(np.float64)
    outside = np.arange(face.narrow_face_vertex_count, face.n_vertices)
    distance = closest_points(neutral[outside], neutral, triangles)[0]
    candidates = outside[(distance > 0.55) & (distance < 0.85) & (neutral[outside, 1] > 6.0)
                         & (neutral[outside, 2] > 6.0)]
    spots = np.linspace(neutral[candidates, 0].min() + 1.0, neutral[candidates, 0].max() - 1.0, 5)
    forehead = np.array([candidates[np.argmin(np.abs(neutral[candidates, 0] - x))] for x in spots])
    return on_area, forehead, names + tuple(f"FH{k}" for k in range(5))


def capture_pose(n_frames: int, wobble_scale: float = 1.0):
    """(F, 3, 3) rotations and (F, 3) translations (cm) of the capture: CAPTURE_ROTATION and
    CAPTURE_OFFSET, plus a head motion of about 1.5 degrees (times ``wobble_scale``) and up to 1.7 cm."""
    t = np.linspace(0.0, 1.0, n_frames)
    wobble = Rotation.from_rotvec(wobble_scale * np.stack([0.02 * np.sin(2 * np.pi * t), 0.015 * t, -0.01 * t],
                                                          axis=1)).as_matrix()
    drift = np.stack([1.2 * np.sin(np.pi * t), 0.6 * t, -0.8 * t], axis=1)  # up to about 1.7 cm
    return np.einsum("ij,fjk->fik", CAPTURE_ROTATION, wobble), CAPTURE_OFFSET + drift


def capture_markers(neutral, marker_set, seed=0):
    """(F, 41, 3) markers in capture coordinates (cm) and the per-frame capture pose, frame 0 neutral."""
    on_area, forehead, _ = marker_set
    points = np.concatenate([on_area.positions(neutral), np.asarray(neutral, np.float64)[forehead]])
    rotations, translations = capture_pose(N_FRAMES)
    moved = np.einsum("fij,nj->fni", rotations, points) + translations[:, None]
    noisy = moved + np.random.default_rng(seed).normal(scale=NOISE_CM, size=moved.shape)
    return noisy, points, rotations, translations


def write_capture_c3d(path, markers_cm, labels):
    c3d = ezc3d.c3d()
    c3d["parameters"]["POINT"]["RATE"]["value"] = [FPS]
    c3d["parameters"]["POINT"]["LABELS"]["value"] = tuple(labels)
    c3d["parameters"]["POINT"]["UNITS"]["value"] = ["cm"]
    homogeneous = np.ones((4, markers_cm.shape[1], markers_cm.shape[0]))
    homogeneous[:3] = markers_cm.transpose(2, 1, 0)
    c3d["data"]["points"] = homogeneous
    c3d.write(str(path))
    return path


@pytest.fixture(scope="module")
def ict_capture(face, marker_set, tmp_path_factory):
    """The marker set on the ICT neutral, as C3D and TRC in capture coordinates."""
    folder = tmp_path_factory.mktemp("ict_capture")
    markers, truth, rotations, translations = capture_markers(face.neutral, marker_set)
    labels = [f"Actor:{n}" for n in marker_set[2]]
    write_capture_c3d(folder / "take.c3d", markers, labels)
    write_trc(folder / "take.trc", markers, labels, fps=FPS, units="cm")
    return {"folder": folder, "markers": markers, "truth": truth, "rotations": rotations, "translations": translations}


def test_capture_is_what_the_issue_describes(ict_capture):
    """The fixture itself: 41 markers, the face 50-100 cm from the origin, 0.6-1.7 cm of head motion."""
    markers = ict_capture["markers"]
    assert markers.shape == (N_FRAMES, 41, 3)
    assert 50.0 < np.linalg.norm(markers[0].mean(axis=0)) < 100.0
    drift = np.linalg.norm(ict_capture["translations"] - ict_capture["translations"][0], axis=1).max()
    assert 0.6 <= drift <= 1.7, drift


@pytest.mark.parametrize("suffix", ["c3d", "trc"])
def test_layout_from_take_in_capture_coordinates(face, marker_set, ict_capture, suffix, tmp_path, run_lgi):
    from lgi_gpu.datasets.layouts import load_layout

    on_area, _, names = marker_set
    code, out, err = run_lgi(["layout-from-take", "--take", ict_capture["folder"] / f"take.{suffix}",
                              "--out", tmp_path / "layout.json"])
    assert code == 0, err
    found = load_layout(tmp_path / "layout.json")
    assert found.names == names  # the labels, "Actor:" dropped
    # Layout error on the face-area markers: within the 0.1 mm noise (stated: 0.5 mm at most, the
    # alignment's error being a small share of it).
    error_mm = 10.0 * np.linalg.norm(found.positions(face.neutral)[:N_FACE_MARKERS] - on_area.positions(face.neutral),
                                     axis=1)
    assert error_mm.max() < 0.5, error_mm.max()
    # The forehead markers are accepted and named as off the face area, with their distances; each
    # keeps its offset from its bundle's point (the others sit on the area: no offset).
    offset_mm = 10.0 * np.linalg.norm(found.offsets, axis=1)
    assert np.all(offset_mm[:N_FACE_MARKERS] == 0.0) and np.all((offset_mm[N_FACE_MARKERS:] > 4.5)
                                                                  & (offset_mm[N_FACE_MARKERS:] < 9.5)), offset_mm
    np.testing.assert_allclose((found.positions(face.neutral) + found.offsets)[N_FACE_MARKERS:],
                               face.neutral[marker_set[1]], atol=0.05)   # the forehead vertices, within 0.5 mm
    assert "5 markers lie off the face area" in out
    for k in range(5):
        assert f"FH{k} " in out
    assert "starting poses" in out


def test_alignment_recovers_the_capture_pose(face, marker_set, ict_capture):
    from lgi_gpu.capture.alignment import align_markers

    markers = ict_capture["markers"][0]
    alignment = align_markers(markers, face.neutral, _area_triangles(face), names=marker_set[2])
    # Stated: 0.1 degrees and 0.5 mm at the markers, with 0.1 mm noise and 5 markers 7-8 mm off the area.
    truth_rotation = ict_capture["rotations"][0]
    angle = np.degrees(np.linalg.norm(Rotation.from_matrix(alignment.rotation @ truth_rotation).as_rotvec()))
    assert angle < 0.1, angle
    error_mm = 10.0 * np.linalg.norm(alignment.apply(markers) - ict_capture["truth"], axis=1)
    assert error_mm.max() < 0.5, error_mm.max()
    assert 10.0 * np.nanmax(alignment.distances[:N_FACE_MARKERS]) < 0.5
    assert 10.0 * np.min(alignment.distances[N_FACE_MARKERS:]) > 5.0
    # A start that searches no rotation (the identity pose given) does not get there: the search does the work.
    from lgi_gpu.capture.alignment import refine_alignment

    rotation, _ = refine_alignment(markers, face.neutral.astype(np.float64), _area_triangles(face), np.eye(3),
                                   face.neutral[:face.narrow_face_vertex_count].mean(axis=0) - markers.mean(axis=0))
    assert np.degrees(np.linalg.norm(Rotation.from_matrix(rotation @ truth_rotation).as_rotvec())) > 10.0


def test_landmarks_give_a_start(face, marker_set, ict_capture):
    from lgi_gpu.capture.layout_from_take import layout_from_points

    on_area, _, names = marker_set
    markers = ict_capture["markers"][0]
    landmarks = {names[j]: int(on_area.triangles[j, np.argmax(on_area.barycentric[j])]) for j in (0, 10, 20, 30)}
    fit = layout_from_points(markers, names, face.neutral, face.faces, marker_region=face.narrow_face_vertex_count,
                             landmarks=landmarks)
    assert fit.alignment.n_starts == 85  # 24 principal-axis assignments, 60 searched rotations, the landmarks
    error_mm = 10.0 * np.linalg.norm(fit.layout.positions(face.neutral)[:N_FACE_MARKERS]
                                     - on_area.positions(face.neutral), axis=1)
    assert error_mm.max() < 0.5
    with pytest.raises(ValueError, match=r"landmark markers \['nope'\] are not in the take"):
        layout_from_points(markers, names, face.neutral, face.faces, landmarks={"nope": 3, "F00": 1, "F01": 2})


@pytest.mark.slow(reason="fits an actor's identity on the ICT face (about 10 s on 2 cores)")
@pytest.mark.parametrize("identity_seed", [5, 7])  # face areas 2.9 and 2.0 mm (mean) from the ICT neutral's
def test_fit_actor_in_capture_coordinates(face, marker_set, identity_seed, tmp_path, run_lgi):
    """Another identity (not the ICT face) captured the same way; fit-actor with its defaults."""
    from lgi_gpu.datasets.obj_folder import read_obj

    actor = identity_actor(identity_seed, face=face)
    markers, _, _, _ = capture_markers(actor.neutral, marker_set, seed=1)
    take = write_capture_c3d(tmp_path / "actor.c3d", markers, [f"Actor:{n}" for n in marker_set[2]])
    code, out, err = run_lgi(["fit-actor", "--take", take, "--out", tmp_path / "actor"])
    assert code == 0, err
    region = face.narrow_face_vertex_count
    fitted = read_obj(tmp_path / "actor" / "neutral.obj")[0]
    # The fitted neutral is compared after a rigid fit to the truth (the identity modes carry some
    # rigid motion, so the pose is only known up to it). Stated bound: the mean face-area error under
    # 0.6 of the generic ICT face's (41 markers on a face area of 6706 vertices; measured about 0.5).
    from lgi_gpu.capture.stabilise import rigid_fit

    def aligned_error(mesh):
        r, t = rigid_fit(mesh[:region], actor.neutral[:region], np.ones(region))
        return 10.0 * np.linalg.norm(mesh[:region] @ r.T + t - actor.neutral[:region], axis=1).mean()

    fitted_mm, generic_mm = aligned_error(fitted), aligned_error(face.neutral.astype(np.float64))
    assert fitted_mm < 0.6 * generic_mm, (fitted_mm, generic_mm)
    # Layout error of the face-area markers on the actor's true neutral. Where along the skin a marker
    # sits is only weakly known (the fit trusts the distance across the skin), so the stated bound is a
    # median of 2.5 mm, a quarter of the 1 cm marker spacing (measured 1.2 and 2.1 mm).
    from lgi_gpu.datasets.layouts import load_layout

    layout = load_layout(tmp_path / "actor" / "layout.json")
    placed_mm = 10.0 * np.linalg.norm(layout.positions(actor.neutral)[:N_FACE_MARKERS]
                                      - marker_set[0].positions(actor.neutral), axis=1)
    assert np.median(placed_mm) < 2.5, np.median(placed_mm)
    assert "5 markers lie off the face area" in out
    assert all(f"FH{k} " in out for k in range(5))
    assert "identity coefficients to 36 of 41 markers" in out  # the forehead row, on the skin above the area
    assert "lgi build --dataset" in out and "lgi solve" in out  # the workflow, in order


# ------------------------------------------------------------------------------------- bad inputs

def _one_line_error(code, err):
    assert code == 2
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and re.match(r"lgi [a-z-]+: error:", lines[0]), err
    return lines[0]


def test_markers_that_are_no_face_are_refused(marker_set, tmp_path, run_lgi):
    scattered = np.random.default_rng(4).uniform(-40.0, 40.0, size=(2, 41, 3)) + CAPTURE_OFFSET
    take = write_capture_c3d(tmp_path / "scattered.c3d", scattered, marker_set[2])
    code, _, err = run_lgi(["layout-from-take", "--take", take, "--out", tmp_path / "l.json"])
    line = _one_line_error(code, err)
    assert "starting poses" in line and "--units" in line and "--landmarks" in line
    assert not (tmp_path / "l.json").exists()


def test_far_markers_beyond_the_limit_are_refused_by_name(ict_capture, tmp_path, run_lgi):
    code, _, err = run_lgi(["layout-from-take", "--take", ict_capture["folder"] / "take.c3d", "--max-distance-mm", "4",
                            "--out", tmp_path / "l.json"])
    line = _one_line_error(code, err)
    assert "5 of 41 markers are farther than 4.0 mm" in line and "FH" in line and "--max-distance-mm" in line


@pytest.mark.parametrize("content, message", [
    ("{oops", "not valid JSON"),
    ('{"F00": "nose"}', "marker name -> vertex number"),
    ('{"F00": 1, "F01": 2}', "a pose needs at least 3"),
    ('{"F00": 1, "F01": 2, "F02": 99999999}', "outside the mesh's"),
])
def test_bad_landmarks_are_refused(ict_capture, tmp_path, run_lgi, content, message):
    (tmp_path / "landmarks.json").write_text(content)
    code, _, err = run_lgi(["layout-from-take", "--take", ict_capture["folder"] / "take.c3d", "--landmarks",
                            tmp_path / "landmarks.json", "--out", tmp_path / "l.json"])
    assert message in _one_line_error(code, err)


def test_too_few_markers_and_bad_frame(marker_set, tmp_path, run_lgi):
    markers = np.full((1, 41, 3), np.nan)
    markers[0, :2] = [[1.0, 2.0, 3.0], [2.0, 2.0, 3.0]]
    take = write_capture_c3d(tmp_path / "sparse.c3d", markers, marker_set[2])
    code, _, err = run_lgi(["layout-from-take", "--take", take, "--out", tmp_path / "l.json"])
    assert "missing in the neutral frame" in _one_line_error(code, err)
    code, _, err = run_lgi(["fit-actor", "--take", take, "--frame", "3", "--out", tmp_path / "a"])
    assert "outside the take's 1 frames" in _one_line_error(code, err)
    code, _, err = run_lgi(["layout-from-take", "--take", take, "--max-distance-mm", "0"])  # argparse refuses it
    assert code == 2 and "must be > 0" in err


@pytest.mark.slow(reason="fits an actor, writes and reads its OBJ dataset, builds and solves (about a minute on 2 cores)")
def test_capture_through_fit_actor_build_and_solve(face, marker_set, tmp_path, run_lgi):
    """The workflow fit-actor prints, on a take in capture coordinates with default settings: the
    actor's dataset keeps its face area through the build, and the stabilised solve lands on the actor."""
    from lgi_gpu.core.index import load_index

    actor = identity_actor(7, face=face)
    markers, _, _, _ = capture_markers(actor.neutral, marker_set, seed=2)
    take = write_capture_c3d(tmp_path / "take.c3d", markers, [f"Actor:{n}" for n in marker_set[2]])
    code, out, err = run_lgi(["fit-actor", "--take", take, "--out", tmp_path / "actor", "--dataset-out",
                              tmp_path / "dataset", "--poses", "5", "--quiet"])
    assert code == 0, err
    assert (tmp_path / "dataset" / "face_area.json").is_file()
    assert f"lgi build --dataset {tmp_path / 'dataset'}" in out
    code, out, err = run_lgi(["build", "--dataset", tmp_path / "dataset", "--layout",
                              tmp_path / "actor" / "layout.json", "--out", tmp_path / "index.npz", "--workers", "1",
                              "--quiet"])
    assert code == 0, err
    index = load_index(tmp_path / "index.npz")
    assert index.marker_region == face.narrow_face_vertex_count  # the face area, not the whole head
    code, out, err = run_lgi(["solve", "--index", tmp_path / "index.npz", "--markers", take, "--stabilise",
                              "--out", tmp_path / "result.npz", "--quiet"])
    assert code == 0, err
    # The head's own motion is reported (under 2 cm), not the 75 cm to the capture's origin.
    moved_mm = float(out.split("moves up to ")[1].split(" mm")[0])
    assert moved_mm < 20.0, out
    with np.load(tmp_path / "result.npz") as result:
        vertices, stabilised = result["vertices"], result["stabilised_markers"]
    region = face.narrow_face_vertex_count
    # The take holds the neutral pose throughout. Face-area error after a rigid fit (the pose being
    # free): the fitted neutral is about 1.1 mm from the truth, the solved frames about 2.3 mm (the solve
    # explains the layout's placement error, median 1.2 mm, with expression shapes). Stated bound: 3 mm,
    # and no frame more than 3x the fitted neutral's error; an alignment left in the capture frame is
    # centimetres off.
    from lgi_gpu.capture.stabilise import rigid_fit
    from lgi_gpu.datasets.obj_folder import read_obj

    fitted = read_obj(tmp_path / "actor" / "neutral.obj")[0]

    def error_mm(mesh):
        r, t = rigid_fit(mesh[:region], actor.neutral[:region], np.ones(region))
        return 10.0 * np.linalg.norm(mesh[:region] @ r.T + t - actor.neutral[:region], axis=1).mean()

    neutral_error = error_mm(fitted)
    frame_errors = [error_mm(np.asarray(v, np.float64)) for v in vertices[::10]]
    assert max(frame_errors) < min(3.0, 3.0 * neutral_error), (frame_errors, neutral_error)
    assert stabilised.shape == (N_FRAMES, 41, 3)


# ------------------------------------------------------------------------------------- end to end

E2E_SEED = 7            # the performing actor: the identity the workflow test above fits
E2E_HOLD = 12           # frames of neutral pose the take starts with (fit-actor and layout-from-take read frame 0)
E2E_RAMP = 12           # frames from the neutral into the performance
E2E_SOURCE_FRAMES = 40  # frames of S07-001 (30 fps), played at 60 Hz through linear interpolation
E2E_POSES = 60          # fit-actor --dataset-out's range of motion (default 300: a CI-sized dataset here)


def performance_weights():
    """(F, 53) ARKit weights: a neutral hold, a ramp, then the fastest 40-frame stretch of S07-001 at 60 Hz."""
    from lgi_gpu.datasets.ict import load_embedded_take

    weights = load_embedded_take("S07-001").weights
    motion = np.abs(np.diff(weights, axis=0)).sum(axis=1)
    start = int(np.argmax(np.convolve(motion, np.ones(E2E_SOURCE_FRAMES - 1), mode="valid")))
    source = weights[start:start + E2E_SOURCE_FRAMES]
    t = np.arange(0.0, E2E_SOURCE_FRAMES - 1 + 1e-9, 0.5)
    performance = np.stack([np.interp(t, np.arange(E2E_SOURCE_FRAMES), source[:, k]) for k in range(source.shape[1])],
                           axis=1)
    ramp = np.linspace(0.0, 1.0, E2E_RAMP + 1)[:-1, None] * performance[0]
    return np.concatenate([np.zeros((E2E_HOLD, weights.shape[1])), ramp, performance])


@pytest.fixture(scope="module")
def end_to_end(face, marker_set, tmp_path_factory):
    """A performance of another identity captured as the issue describes (41 markers, 5 of them 5-9 mm off
    the face area, 75 cm from the origin, head motion, 0.1 mm noise, C3D at 60 Hz), then the README's
    workflow from the CLI with default settings: layout-from-take, fit-actor, build, solve --stabilise
    and report (render is its own test: it needs EGL)."""
    import contextlib
    import io

    from lgi_gpu.cli.main import main

    folder = tmp_path_factory.mktemp("end_to_end")
    actor = identity_actor(E2E_SEED, face=face)
    weights = performance_weights()
    truth = actor.neutral[None] + actor.displacements(weights)                  # (F, V, 3) cm
    on_area, forehead, names = marker_set
    points = np.concatenate([on_area.positions(truth), truth[:, forehead]], axis=1)
    n_frames = truth.shape[0]
    rotations, translations = capture_pose(n_frames, wobble_scale=1.5)
    moved = np.einsum("fij,fnj->fni", rotations, points) + translations[:, None]
    markers = moved + np.random.default_rng(E2E_SEED).normal(scale=NOISE_CM, size=moved.shape)
    take = write_capture_c3d(folder / "take.c3d", markers, [f"Actor:{n}" for n in names])

    outputs = {}

    def lgi(*argv):
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = main([str(a) for a in argv])
        assert code == 0, f"lgi {argv[0]}: {err.getvalue()}"
        outputs[argv[0]] = out.getvalue()

    lgi("fit-actor", "--take", take, "--out", folder / "actor", "--dataset-out", folder / "dataset",
        "--poses", E2E_POSES, "--quiet")
    lgi("layout-from-take", "--take", take, "--neutral", folder / "actor" / "neutral.obj",
        "--out", folder / "layout_from_take.json")
    lgi("build", "--dataset", folder / "dataset", "--layout", folder / "actor" / "layout.json",
        "--out", folder / "index.npz", "--quiet")
    lgi("solve", "--index", folder / "index.npz", "--markers", take, "--stabilise", "--out", folder / "result.npz",
        "--quiet")
    lgi("report", "--index", folder / "index.npz", "--take", take, "--stabilise", "--frames", n_frames,
        "--backend", "numpy", "--out", folder / "report", "--quiet")
    return {"folder": folder, "actor": actor, "truth": truth, "take": take, "outputs": outputs,
            "on_area": on_area}


def _aligned_error_mm(mesh, truth, region):
    """Mean face-area distance (mm) of a mesh to the truth after the rigid fit of one to the other (the
    capture's pose is only known up to the rigid motion the identity modes carry)."""
    from lgi_gpu.capture.stabilise import rigid_fit

    r, t = rigid_fit(mesh[:region], truth[:region], np.ones(region))
    return 10.0 * np.linalg.norm(mesh[:region] @ r.T + t - truth[:region], axis=1).mean()


def test_end_to_end_layout_and_actor(end_to_end, face):
    """Layout error: fit-actor's layout, and layout-from-take's on the fitted neutral, placed on the
    actor's true neutral against the true marker spots. Stated bound: a median of 2.5 mm, a quarter
    of the 1 cm marker spacing (along the skin a marker's spot is weakly known; measured 1.2-2.1 mm
    above). Actor error: the fitted neutral under 0.6 of the generic ICT face's error."""
    from lgi_gpu.datasets.layouts import load_layout
    from lgi_gpu.datasets.obj_folder import read_obj

    actor, folder, region = end_to_end["actor"], end_to_end["folder"], face.narrow_face_vertex_count
    spots = end_to_end["on_area"].positions(actor.neutral)
    for name in ("actor/layout.json", "layout_from_take.json"):
        found = load_layout(folder / name)
        placed_mm = 10.0 * np.linalg.norm(found.positions(actor.neutral)[:N_FACE_MARKERS] - spots, axis=1)
        assert np.median(placed_mm) < 2.5, (name, np.median(placed_mm))
    fitted = read_obj(folder / "actor" / "neutral.obj")[0]
    fitted_mm = _aligned_error_mm(fitted, actor.neutral, region)
    assert fitted_mm < 0.6 * _aligned_error_mm(face.neutral.astype(np.float64), actor.neutral, region)
    assert "5 markers lie off the face area" in end_to_end["outputs"]["fit-actor"]


def test_end_to_end_surface(end_to_end, face):
    """The solved performance against the truth: no folds the dataset does not have, the surface's
    acceleration at most 1.5x the stabilised markers' own (the target on a 60 Hz take) and the truth's,
    no single-frame jump far beyond the true surface's, and the vertex error bounded."""
    from lgi_gpu.core.index import load_index
    from lgi_gpu.evaluation.metrics import fold_counts, motion_statistics, never_flipped_triangles

    folder, truth, region = end_to_end["folder"], end_to_end["truth"], face.narrow_face_vertex_count
    index = load_index(folder / "index.npz")
    with np.load(folder / "result.npz") as result:
        vertices, stabilised = result["vertices"].astype(np.float64), result["stabilised_markers"]
    assert vertices.shape == truth.shape and index.marker_region == region
    counted = never_flipped_triangles(index.neutral, index.shapes[1:], index.triangles)
    folds = fold_counts(vertices, index.neutral, index.triangles, counted)
    assert folds.max() == 0, f"frames with folds: {np.flatnonzero(folds)}"
    # Acceleration: against the markers' own (the issue's target; their 0.1 mm noise makes theirs
    # large) and against the truth's, which a surface that makes up no motion keeps near 1 (measured
    # 0.10 and 1.40). Pops: no vertex jumps in one frame more than 0.5 mm beyond the true vertex's
    # (measured 0.34 mm). The largest jump itself (2.55 mm, where the markers' largest is 2.50 and the
    # truth's 2.45) is the truth's fastest moment, at the same vertex and frames (the surface's steps there
    # 1.76-2.55 mm against the truth's 2.09-2.45): it is bounded by 1.05x the larger of the two.
    surface = motion_statistics(vertices[:, :region])
    given, true_motion = motion_statistics(stabilised), motion_statistics(truth[:, :region])
    assert surface["mean_acceleration"] <= 1.5 * given["mean_acceleration"], (surface, given)
    assert surface["mean_acceleration"] <= 1.5 * true_motion["mean_acceleration"], (surface, true_motion)
    steps = np.linalg.norm(np.diff(vertices[:, :region], axis=0), axis=2)
    true_steps = np.linalg.norm(np.diff(truth[:, :region], axis=0), axis=2)
    beyond_truth_mm = 10.0 * float((steps - true_steps).max())          # the face is in cm
    assert beyond_truth_mm < 0.5, beyond_truth_mm
    assert surface["max_step"] <= 1.05 * max(given["max_step"], true_motion["max_step"]), (surface, given, true_motion)
    # Vertex error, each frame rigidly fitted to the truth (the solve's frame is the stabilised head's).
    # The fitted neutral is itself about 1.1 mm off the actor's (identity modes fitted to 36 markers);
    # stated bound: no frame more than 0.5 mm above that (measured: frames 1.17-1.36 mm).
    from lgi_gpu.datasets.obj_folder import read_obj

    neutral_mm = _aligned_error_mm(read_obj(folder / "actor" / "neutral.obj")[0], end_to_end["actor"].neutral, region)
    errors = np.array([_aligned_error_mm(v, t, region) for v, t in zip(vertices, truth)])
    assert errors.max() < neutral_mm + 0.5, (errors.max(), neutral_mm)


def test_end_to_end_report(end_to_end):
    """lgi report on the take file: every method's residual, jitter and folds per frame, no made-up error."""
    import json

    metrics = json.loads((end_to_end["folder"] / "report" / "metrics.json").read_text())
    lgi = next(row for row in metrics["rows"] if row["key"] == "lgi")
    n_frames = end_to_end["truth"].shape[0]
    assert metrics["frames"] == n_frames and "mean" not in lgi
    assert len(lgi["residual_per_frame"]) == n_frames and len(lgi["folds_per_frame"]) == n_frames
    assert lgi["folded_frames"] == 0 and 0.0 <= lgi["residual_max"] < 5.0
    assert "head motion removed" in end_to_end["outputs"]["report"]


def test_end_to_end_render(end_to_end, egl):
    """lgi render of the result with the take's markers drawn after the head removal: PNG frames."""
    import contextlib
    import io

    import cv2

    from lgi_gpu.cli.main import main

    folder = end_to_end["folder"]
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        code = main(["render", "--index", str(folder / "index.npz"), "--result", str(folder / "result.npz"),
                     "--markers", str(end_to_end["take"]), "--frames", "0:60:20", "--no-video",
                     "--out", str(folder / "render")])
    assert code == 0, err.getvalue()
    frames = sorted((folder / "render").glob("frame_*.png"))
    assert len(frames) == 3
    image = cv2.imread(str(frames[-1]))
    assert image is not None and image.std() > 5.0   # a face, not a blank canvas
