"""The capture workflow: a C3D take from another marker set through ``lgi solve`` to USD, and the
capture tools (takes, stabilisation, gaps, layout and actor fitting, rigs, augmentation)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lgi_gpu.capture import stabilise, takes
from lgi_gpu.datasets.ict import ActorFace, load_embedded_take, load_ict_face, make_rom_dataset
from lgi_gpu.datasets.layouts import default_layout

ezc3d = pytest.importorskip("ezc3d")

FPS = 60.0
N_FRAMES = 24


@pytest.fixture(scope="module")
def actor():
    return ActorFace()


@pytest.fixture(scope="module")
def dataset(actor):
    return make_rom_dataset(load_embedded_take("alex_rom_3").weights, n_poses=40, actor=actor)


@pytest.fixture(scope="module")
def layout(dataset):
    return default_layout(dataset)


@pytest.fixture(scope="module")
def index_file(dataset, layout, tmp_path_factory):
    from lgi_gpu.core.index import save_index
    from lgi_gpu.core.pipeline import build_index

    index = build_index(dataset, layout, log=None)
    path = save_index(index, tmp_path_factory.mktemp("index") / "index.npz")
    return index, path


def head_motion(n_frames: int):
    """A smooth rigid head motion: up to ~8 degrees and ~25 mm (cm, like the face)."""
    t = np.linspace(0.0, 1.0, n_frames)
    rotvec = np.stack([0.12 * np.sin(2 * np.pi * t), 0.08 * np.sin(3 * np.pi * t), 0.04 * np.cos(2 * np.pi * t)], 1)
    translation = np.stack([2.0 * np.sin(2 * np.pi * t), 1.0 * t, -1.5 * t], 1)
    return Rotation.from_rotvec(rotvec).as_matrix(), translation


@pytest.fixture(scope="module")
def capture(actor, dataset, layout):
    """Ground truth of a synthetic take: S07-001 through the actor, markers moved by a head motion."""
    weights = load_embedded_take("S07-001").weights[:10 * N_FRAMES:10]
    truth = dataset.neutral[None].astype(np.float64) + actor.displacements(weights)
    clean = layout.positions(truth)
    rotations, translations = head_motion(N_FRAMES)
    moved = np.einsum("fij,fnj->fni", rotations, clean) + translations[:, None]
    noisy = moved + np.random.default_rng(3).normal(scale=0.01, size=moved.shape)  # 0.1 mm
    return {"truth": truth, "clean": clean, "moved": moved, "noisy": noisy, "rotations": rotations,
            "translations": translations}


def write_c3d_take(path, capture, layout, rng_seed=0):
    """The capture as a real C3D file (ezc3d), in mm, with another marker set's labels.

    Labels ``Actor:M000`` ... in a shuffled order, plus two helmet markers and an unlabelled
    trajectory; occlusions as a negative residual, as all-zero points and as NaN.
    Returns the mapping (label -> bundle) and the occluded (frame, bundle) samples.
    """
    rng = np.random.default_rng(rng_seed)
    n_bundles = layout.n_bundles
    order = rng.permutation(n_bundles)
    labels = [f"Actor:M{k:03d}" for k in range(n_bundles)]
    mapping = {f"M{k:03d}": layout.names[order[k]] for k in range(n_bundles)}
    mapping.update({"HelmetL": None, "HelmetR": None})
    markers_mm = 10.0 * capture["noisy"][:, order]  # (F, N, 3)
    helmet = 10.0 * (capture["translations"][:, None] + np.array([[[9.0, 12.0, -4.0], [-9.0, 12.0, -4.0]]]))
    unlabelled = np.full((N_FRAMES, 1, 3), 50.0)
    points = np.concatenate([markers_mm, helmet, unlabelled], axis=1)
    labels += ["HelmetL", "HelmetR", "*7"]
    residuals = np.zeros((1, points.shape[1], N_FRAMES))
    occluded = np.zeros((N_FRAMES, n_bundles), dtype=bool)
    for kind, count in (("residual", 12), ("zero", 8), ("nan", 8)):
        for _ in range(count):
            f, k = int(rng.integers(N_FRAMES)), int(rng.integers(n_bundles))
            occluded[f, order[k]] = True
            if kind == "residual":
                residuals[0, k, f] = -1.0
                points[f, k] = 123.0  # garbage under a negative residual
            elif kind == "zero":
                points[f, k] = 0.0
            else:
                points[f, k] = np.nan
    c3d = ezc3d.c3d()
    c3d["parameters"]["POINT"]["RATE"]["value"] = [FPS]
    c3d["parameters"]["POINT"]["LABELS"]["value"] = tuple(labels)
    c3d["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    homogeneous = np.ones((4, points.shape[1], N_FRAMES))
    homogeneous[:3] = points.transpose(2, 1, 0)
    c3d["data"]["points"] = homogeneous
    c3d["data"]["meta_points"] = {"residuals": residuals}
    c3d.write(str(path))
    return mapping, occluded


@pytest.fixture(scope="module")
def c3d_take(capture, layout, tmp_path_factory):
    folder = tmp_path_factory.mktemp("take")
    mapping, occluded = write_c3d_take(folder / "take.c3d", capture, layout)
    (folder / "mapping.json").write_text(json.dumps(mapping))
    return folder / "take.c3d", folder / "mapping.json", mapping, occluded


# ------------------------------------------------------------------------------------------ takes

def test_read_c3d_take(c3d_take, capture, layout):
    path, mapping_path, _, occluded = c3d_take
    take = takes.read_take(path, bundle_names=layout.names, mapping=mapping_path)
    assert take.markers.shape == (N_FRAMES, layout.n_bundles, 3)
    assert take.fps == FPS and take.units == "mm"
    np.testing.assert_array_equal(~take.present, occluded)
    # mm -> cm, float32 in the file
    np.testing.assert_allclose(take.markers[~occluded], capture["noisy"][~occluded], atol=1e-5)
    j = layout.names.index(take.bundle_names[5])
    assert take.source_labels[5].startswith("Actor:M") and j == 5


def test_read_take_formats_agree(c3d_take, capture, layout, tmp_path):
    from lgi_gpu.io.markers import write_markers

    path, mapping_path, mapping, occluded = c3d_take
    reference = takes.read_take(path, bundle_names=layout.names, mapping=mapping_path)
    markers_m = reference.markers / 100.0
    labels = [f"T{j}" for j in range(layout.n_bundles)]
    takes.write_trc(tmp_path / "take.trc", markers_m, labels, fps=FPS, units="m")
    csv_mapping = tmp_path / "map.csv"
    csv_mapping.write_text("label,bundle\n" + "".join(f"T{j},{n}\n" for j, n in enumerate(layout.names)))
    trc = takes.read_take(tmp_path / "take.trc", bundle_names=layout.names, mapping=csv_mapping)
    assert trc.units == "m" and trc.fps == FPS
    np.testing.assert_allclose(trc.markers, reference.markers, atol=1e-9)
    # The project's CSV (dataset units) and NPZ; bundle names need no mapping.
    write_markers(tmp_path / "take.csv", reference.markers, layout.names)
    write_markers(tmp_path / "take.npz", reference.markers, layout.names)
    for name in ("take.csv", "take.npz"):
        other = takes.read_take(tmp_path / name, bundle_names=layout.names[::-1])
        np.testing.assert_array_equal(other.markers, reference.markers[:, ::-1])
    # A generic CSV: upper-case axes, a time column, a units comment, columns in another order.
    rows = ["# units: mm", "Frame,Time," + ",".join(f"{n}.{a}" for n in labels[::-1] for a in "ZYX")]
    for f in range(N_FRAMES):
        values = (reference.markers[f, ::-1, ::-1] * 10.0).ravel()
        rows.append(f"{f},{f / FPS}," + ",".join("" if np.isnan(v) else repr(float(v)) for v in values))
    (tmp_path / "generic.csv").write_text("\n".join(rows) + "\n")
    generic = takes.read_take(tmp_path / "generic.csv", bundle_names=layout.names,
                              mapping={f"T{j}": n for j, n in enumerate(layout.names)})
    assert generic.units == "mm" and generic.fps == pytest.approx(FPS)
    np.testing.assert_allclose(generic.markers, reference.markers, atol=1e-9)
    # Units given override the file: the same mm file read as cm is 10x larger, and refused
    # when a reference says how large the face is.
    with pytest.raises(ValueError, match="units"):
        takes.read_take(tmp_path / "generic.csv", bundle_names=layout.names, units="cm",
                        mapping={f"T{j}": n for j, n in enumerate(layout.names)},
                        reference=layout.positions(load_ict_face().neutral))


def test_read_take_errors(c3d_take, layout, tmp_path):
    path, mapping_path, mapping, _ = c3d_take
    with pytest.raises(ValueError, match=r"take\.c3d.*neither bundles .*Actor:M0"):
        takes.read_take(path, bundle_names=layout.names)
    partial = {k: v for k, v in mapping.items() if k not in ("M003", "M004")}
    with pytest.raises(ValueError, match=r"take\.c3d.*M00[34]"):
        takes.read_take(path, bundle_names=layout.names, mapping=partial)
    partial.update({"M003": None, "M004": None})
    with pytest.raises(ValueError, match=r"take\.c3d: 2 of the index's 150 bundles have no marker"):
        takes.read_take(path, bundle_names=layout.names, mapping=partial)
    loose = takes.read_take(path, bundle_names=layout.names, mapping=partial, allow_missing_bundles=True)
    assert np.isnan(loose.markers[:, [layout.names.index(mapping["M003"])]]).all()
    twice = dict(mapping, M001=mapping["M000"])
    with pytest.raises(ValueError, match="both map to bundle"):
        takes.read_take(path, bundle_names=layout.names, mapping=twice)
    with pytest.raises(ValueError, match="does not have"):
        takes.read_take(path, bundle_names=layout.names, mapping=dict(mapping, M000="nose_99"))
    bad = tmp_path / "bad.c3d"
    bad.write_bytes(b"not a c3d file at all" * 10)
    with pytest.raises(ValueError, match=r"bad\.c3d: not a readable C3D"):
        takes.read_take(bad, bundle_names=layout.names)
    (tmp_path / "x.fbx").write_text("")
    with pytest.raises(ValueError, match=r"x\.fbx: unknown marker file format"):
        takes.read_take(tmp_path / "x.fbx", bundle_names=layout.names)
    (tmp_path / "bad.csv").write_text("frame,a_x,a_y\n0,1,2\n")
    with pytest.raises(ValueError, match=r"bad\.csv: labels \['a'\] lack"):
        takes.read_take(tmp_path / "bad.csv", bundle_names=["a"])
    (tmp_path / "bad.trc").write_text("hello\n")
    with pytest.raises(ValueError, match=r"bad\.trc: not a TRC"):
        takes.read_take(tmp_path / "bad.trc", bundle_names=["a"])
    (tmp_path / "noise.trc").write_bytes(bytes(range(256)) * 4)   # not text: the TRC check says so
    with pytest.raises(ValueError, match=r"noise\.trc: not a TRC"):
        takes.read_take(tmp_path / "noise.trc", bundle_names=["a"])
    (tmp_path / "map.json").write_text("{oops")
    with pytest.raises(ValueError, match=r"map\.json: not valid JSON"):
        takes.read_take(path, bundle_names=layout.names, mapping=tmp_path / "map.json")


# ---------------------------------------------------------------------------------- stabilisation

def test_stabilise_recovers_head_motion(c3d_take, capture, layout, index_file):
    index, _ = index_file
    path, mapping_path, _, _ = c3d_take
    take = stabilise.stabilise_take(takes.read_take(path, bundle_names=layout.names, mapping=mapping_path), index)
    motion = take.head_motion
    residual = np.einsum("fji,fjk->fik", motion.rotations, capture["rotations"])
    angle_error = np.degrees(np.arccos(np.clip((np.trace(residual, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    translation_error_mm = 10.0 * np.linalg.norm(motion.translations - capture["translations"], axis=1)
    true_angles = np.degrees(np.linalg.norm(Rotation.from_matrix(capture["rotations"]).as_rotvec(), axis=1))
    assert true_angles.max() > 6.0
    # Stated tolerance: 0.3 degrees and 1 mm per frame, with the expressions of S07-001 moving the
    # "stable" markers too and 0.1 mm noise.
    assert angle_error.max() < 0.3, angle_error.max()
    assert translation_error_mm.max() < 1.0, translation_error_mm.max()
    np.testing.assert_allclose(motion.rotation_degrees, true_angles, atol=0.3)
    present = take.present
    error_mm = 10.0 * np.linalg.norm(take.markers - capture["clean"], axis=2)[present]
    assert np.median(error_mm) < 0.5
    # The markers chosen are the ones the dataset's expressions move least: no lips, no chin.
    used = [n for n, w in zip(layout.names, motion.weights) if w > 0]
    assert not any(n.startswith(("lip", "chin")) for n in used)
    assert any(n.startswith("forehead") for n in used) and any(n.startswith("nose") for n in used)


def test_stabilise_handles_sparse_frames(capture, layout, dataset):
    spread = stabilise.spread_from_dataset(dataset, layout)
    markers = capture["moved"].copy()
    weights = stabilise.stable_weights(spread)
    markers[3][weights > 0] = np.nan  # no stable marker in frame 3
    out, motion = stabilise.stabilise_markers(markers, layout.positions(dataset.neutral), spread)
    assert not motion.valid[3] and motion.valid.sum() == N_FRAMES - 1
    np.testing.assert_array_equal(motion.rotations[3], motion.rotations[2])  # the nearest frame's pose
    np.testing.assert_allclose(motion.apply(out), markers, atol=1e-9, equal_nan=True)
    assert "frames without 3 stable markers" in motion.summary()
    with pytest.raises(ValueError, match="cannot stabilise"):
        stabilise.stabilise_markers(np.full_like(markers, np.nan), layout.positions(dataset.neutral), spread)


# ------------------------------------------------------------------------------------- lgi solve

def test_c3d_take_through_lgi_solve_to_usd(c3d_take, capture, layout, index_file, tmp_path, capsys):
    """The issue's done-criterion: a C3D take from another marker set goes through ``lgi solve``
    to a USD file that usd-core reads back frame for frame."""
    from pxr import Usd, UsdGeom

    from lgi_gpu.cli.main import main

    index, index_path = index_file
    path, mapping_path, _, occluded = c3d_take
    out, usd, motion_csv = tmp_path / "result.npz", tmp_path / "take.usd", tmp_path / "head.csv"
    code = main(["solve", "--index", str(index_path), "--markers", str(path), "--mapping", str(mapping_path),
                 "--stabilise", "--usd", str(usd), "--usd-head", "--head-motion", str(motion_csv), "--out", str(out),
                 "--quiet"])
    printed = capsys.readouterr()
    assert code == 0, printed.err
    assert "head motion removed" in printed.out and "(mm)" in printed.out
    with np.load(out) as result:
        vertices, present = result["vertices"], result["present"]
    np.testing.assert_array_equal(present, ~occluded)
    stage = Usd.Stage.Open(str(usd))
    assert stage.GetTimeCodesPerSecond() == FPS and stage.GetFramesPerSecond() == FPS
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0.0, N_FRAMES - 1.0)
    meshes = [UsdGeom.Mesh(p) for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)]
    assert len(meshes) == 1
    points = meshes[0].GetPointsAttr()
    assert len(points.GetTimeSamples()) == N_FRAMES
    for f, t in enumerate(points.GetTimeSamples()):
        np.testing.assert_array_equal(np.asarray(points.Get(t)), vertices[f].astype(np.float32))
    st = UsdGeom.PrimvarsAPI(meshes[0]).GetPrimvar("st")
    assert st.GetInterpolation() == UsdGeom.Tokens.faceVarying
    np.testing.assert_array_equal(np.asarray(st.ComputeFlattened()), index.uv[index.face_uv.ravel()])
    # The reconstruction is the stabilised face: close to the ground truth on the narrow face.
    region = index.marker_region
    error_mm = 10.0 * np.linalg.norm(vertices[:, :region] - capture["truth"][:, :region], axis=2)
    assert np.mean(error_mm) < 1.0, np.mean(error_mm)
    # With --usd-head the mesh's parent carries the head motion: in world space the face is back
    # where the capture saw it.
    world = np.array([np.asarray(meshes[0].ComputeLocalToWorldTransform(Usd.TimeCode(t))) for t in range(N_FRAMES)])
    bundles_world = np.einsum("fnd,fde->fne", layout.positions(vertices), world[:, :3, :3]) + world[:, None, 3, :3]
    error_mm = 10.0 * np.linalg.norm(bundles_world - capture["moved"], axis=2)[present]
    assert np.median(error_mm) < 0.5, np.median(error_mm)
    rows = motion_csv.read_text().splitlines()
    assert rows[0].startswith("frame,rotation_deg") and len(rows) == N_FRAMES + 1
    # The result keeps what the surface was solved from: the stabilised markers and the head motion.
    with np.load(out) as result:
        stabilised, rotations = result["stabilised_markers"], result["head_rotations"]
        translations = result["head_translations"]
    assert stabilised.shape == (N_FRAMES, layout.n_bundles, 3)
    error_mm = 10.0 * np.linalg.norm(stabilised - capture["clean"], axis=2)[present]
    assert np.median(error_mm) < 0.5, np.median(error_mm)
    recaptured = np.einsum("fij,fnj->fni", rotations, stabilised) + translations[:, None]
    error_mm = 10.0 * np.linalg.norm(recaptured - capture["noisy"], axis=2)[present]
    assert error_mm.max() < 1e-3, error_mm.max()  # float32 storage of the markers


def test_head_motion_summary_is_the_heads_own_motion(capture, layout, dataset):
    """A capture frame 75 cm and 120 degrees off the dataset's is not head motion: the summary reports
    the head's motion from its median pose, and the capture offset on its own."""
    offset_rotation = Rotation.from_rotvec([0.0, np.radians(120.0), 0.0]).as_matrix()
    offset = np.array([40.0, 55.0, -30.0])  # cm
    far = capture["moved"] @ offset_rotation.T + offset
    spread = stabilise.spread_from_dataset(dataset, layout)
    _, motion = stabilise.stabilise_markers(far, layout.positions(dataset.neutral), spread)
    degrees, moved = motion.relative_motion()
    # The truth: the head motion of the capture fixture (up to about 2.5 cm and 8 degrees), measured
    # at the face's centre from the middle of its range; the far offset adds nothing to it.
    centre = layout.positions(dataset.neutral).mean(axis=0)
    path = np.einsum("fij,j->fi", capture["rotations"], centre) + capture["translations"]
    true_span_mm = 10.0 * np.linalg.norm(path - path.mean(axis=0), axis=1).max()
    assert 10.0 * moved.max() < 2.0 * true_span_mm and 10.0 * moved.max() > 0.5 * true_span_mm
    assert degrees.max() < 10.0
    summary = motion.summary()
    assert "from its median pose" in summary
    reported_offset = float(summary.split("puts the face ")[1].split(" mm")[0])
    # Where the capture puts the face's centre, at the head's middle pose (within the head motion).
    true_offset_mm = 10.0 * np.linalg.norm(offset_rotation @ path.mean(axis=0) + offset - centre)
    assert abs(reported_offset - true_offset_mm) < true_span_mm, (reported_offset, true_offset_mm)
    moved_mm = float(summary.split("moves up to ")[1].split(" mm")[0])
    assert moved_mm < 50.0  # not the 752 mm to the capture's origin


@pytest.mark.slow(reason="solves the take and renders two frames (about 20 s on 2 cores)")
def test_render_reads_any_take_after_head_removal(c3d_take, capture, layout, index_file, tmp_path, capsys):
    """``lgi render --markers`` reads the C3D as the solve did (mapping, units) and removes the solve's
    head motion, so the markers are drawn where the stabilised surface is."""
    from lgi_gpu.cli.capture_support import read_take_for_view
    from lgi_gpu.cli.main import main
    from lgi_gpu.viz.render import read_result

    index, index_path = index_file
    path, mapping_path, _, occluded = c3d_take
    out = tmp_path / "result.npz"
    assert main(["solve", "--index", str(index_path), "--markers", str(path), "--mapping", str(mapping_path),
                 "--stabilise", "--out", str(out), "--quiet"]) == 0
    result = read_result(out)
    markers = read_take_for_view(index, path, result, mapping=str(mapping_path), log=lambda line: None)
    present = ~occluded
    error_mm = 10.0 * np.linalg.norm(markers - capture["clean"], axis=2)[present]
    assert np.median(error_mm) < 0.5, np.median(error_mm)
    np.testing.assert_allclose(markers[present], result["stabilised_markers"][present], atol=1e-4)
    with pytest.raises(ValueError, match="neither bundles"):  # no mapping: the labels are not the bundles
        read_take_for_view(index, path, result)
    short = dict(result, head_rotations=result["head_rotations"][:3], head_translations=result["head_translations"][:3])
    with pytest.raises(ValueError, match="the result's head motion has 3"):
        read_take_for_view(index, path, short, mapping=str(mapping_path), log=lambda line: None)
    from lgi_gpu.viz.render import MeshRenderer, RenderError

    try:
        with MeshRenderer(np.array([[0, 1, 2]]), width=16, height=16, supersample=1):
            pass
    except RenderError as exc:
        pytest.skip(f"headless OpenGL (EGL) unavailable: {exc}")
    capsys.readouterr()
    code = main(["render", "--index", str(index_path), "--result", str(out), "--markers", str(path), "--mapping",
                 str(mapping_path), "--frames", "0:2", "--no-video", "--width", "96", "--height", "112",
                 "--out", str(tmp_path / "render")])
    printed = capsys.readouterr()
    assert code == 0, printed.err
    assert "removed the head motion stored in the result" in printed.out
    assert sorted(p.name for p in (tmp_path / "render").iterdir()) == ["frame_00000.png", "frame_00001.png"]


def test_lgi_solve_take_errors(c3d_take, index_file, tmp_path, capsys):
    from lgi_gpu.cli.main import main

    _, index_path = index_file
    path, _, _, _ = c3d_take
    code = main(["solve", "--index", str(index_path), "--markers", str(path), "--out", str(tmp_path / "r.npz"),
                 "--quiet"])
    assert code == 2
    assert "lgi solve: error:" in capsys.readouterr().err and not (tmp_path / "r.npz").exists()


# ------------------------------------------------------------------------------------------- gaps

def test_fill_gaps(capture):
    from lgi_gpu.capture.gaps import RIGID, SHORT, fill_gaps, find_gaps

    truth = capture["moved"]  # markers riding on the moving head: rigid fill has work to do
    markers = truth.copy()
    markers[6:9, 10] = np.nan      # short interior gap (3 frames)
    markers[3:21, 20] = np.nan     # long interior gap (18 frames)
    markers[:5, 30] = np.nan       # gap at the start
    markers[:, 40] = np.nan        # never seen: stays missing
    assert find_gaps(~np.isnan(markers[:, 20, 0])) == [(3, 21)]
    filled, report = fill_gaps(markers, max_short=4, method="cubic")
    assert (report.filled[6:9, 10] == SHORT).all()
    assert (report.filled[3:21, 20] == RIGID).all() and (report.filled[:5, 30] == RIGID).all()
    assert report.still_missing[:, 40].all() and report.still_missing.sum() == N_FRAMES
    np.testing.assert_array_equal(filled[~np.isnan(markers)], truth[~np.isnan(markers)])  # seen samples kept
    error_mm = lambda f, j, frames: 10.0 * np.linalg.norm(f[frames, j] - truth[frames, j], axis=1).max()  # noqa: E731
    # The long gap: the rigid fill follows the head; interpolating across 18 frames does not.
    linear, _ = fill_gaps(markers, max_short=30, method="linear", rigid=False)
    rigid_error, linear_error = error_mm(filled, 20, slice(3, 21)), error_mm(linear, 20, slice(3, 21))
    assert rigid_error < 0.5 * linear_error, (rigid_error, linear_error)
    assert error_mm(filled, 30, slice(0, 5)) < 4.0  # one-sided rigid fill: the marker's own motion is lost
    assert error_mm(filled, 10, slice(6, 9)) < 4.0
    # Without filling, nothing changes; an unknown method is refused.
    untouched, none = fill_gaps(markers, max_short=0, rigid=False)
    np.testing.assert_array_equal(np.isnan(untouched), np.isnan(markers))
    assert none.n_short == none.n_rigid == 0
    with pytest.raises(ValueError, match="linear' or 'cubic"):
        fill_gaps(markers, method="spline")


def test_solve_options_fill_and_stabilise(c3d_take, index_file):
    """``lgi solve``'s take reading with --stabilise and --fill-gaps (without the solve)."""
    from types import SimpleNamespace

    from lgi_gpu.cli.capture_support import read_take_for_solve

    index, _ = index_file
    path, mapping_path, _, occluded = c3d_take
    lines = []
    args = SimpleNamespace(markers=str(path), mapping=str(mapping_path), units=None, fps=None, stabilise=True,
                           fill_gaps=3, fill_method="linear")
    take = read_take_for_solve(index, args, log=lines.append)
    assert take.head_motion is not None and take.present.all()
    assert any("gap fill" in line for line in lines) and any("head motion" in line for line in lines)
    with pytest.raises(ValueError, match="fill-gaps"):
        read_take_for_solve(index, SimpleNamespace(**{**vars(args), "fill_gaps": -1}), log=lines.append)


@pytest.mark.slow(reason="solves a take with LGI and every baseline for the report (about 20 s on 2 cores)")
def test_report_takes_a_take_file(c3d_take, index_file, tmp_path, capsys):
    """``lgi report --take FILE``: any take the solve reads, stabilised as the solve does; without ground
    truth the page and metrics carry the bundle residual and jitter."""
    from lgi_gpu.cli.main import main

    _, index_path = index_file
    path, mapping_path, _, _ = c3d_take
    code = main(["report", "--index", str(index_path), "--take", str(path), "--mapping", str(mapping_path),
                 "--stabilise", "--frames", "12", "--start", "4", "--backend", "numpy", "--quiet",
                 "--out", str(tmp_path / "report")])
    printed = capsys.readouterr()
    assert code == 0, printed.err
    assert "head motion removed" in printed.out
    metrics = json.loads((tmp_path / "report" / "metrics.json").read_text())
    assert metrics["take"] == "take.c3d" and metrics["frames"] == 12
    lgi = next(row for row in metrics["rows"] if row["key"] == "lgi")
    assert "mean" not in lgi  # no ground truth, no vertex error made up
    assert 0.0 <= lgi["residual_max"] < 5.0 and lgi["jitter"] > 0.0
    # Per frame: the largest residual (its maximum is the row's) and the folded triangles.
    assert len(lgi["residual_per_frame"]) == 12 and max(lgi["residual_per_frame"]) == pytest.approx(lgi["residual_max"])
    assert len(lgi["folds_per_frame"]) == 12 and lgi["folded_max"] == max(lgi["folds_per_frame"])
    assert lgi["folded_frames"] == sum(n > 0 for n in lgi["folds_per_frame"])
    html = (tmp_path / "report" / "report.html").read_text()
    assert "id='per-frame-plot'" in html and "triangles that no dataset shape folds" in html
    assert "take take.c3d" in html
    code = main(["report", "--index", str(index_path), "--take", str(path), "--mapping", str(mapping_path),
                 "--stabilise", "--start", "99", "--out", str(tmp_path / "r2")])
    assert code == 2 and "--start 99 is outside the take's 24 frames" in capsys.readouterr().err
    # Unstabilised, the capture-frame take is refused as another coordinate frame, naming --stabilise.
    code = main(["report", "--index", str(index_path), "--take", str(path), "--mapping", str(mapping_path),
                 "--out", str(tmp_path / "r3")])
    assert code == 2 and "--stabilise" in capsys.readouterr().err


def test_a_windows_code_page_export_is_read(tmp_path):
    """A TRC or CSV whose labels are in Latin-1 (a Windows exporter's code page), with CRLF line ends or not,
    reads as UTF-8 would."""
    trc = ("PathFileType\t4\t(X/Y/Z)\ttake.trc\n"
           "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\n30\t30\t2\t1\tmm\n"
           "Frame#\tTime\tl\u00e8vre\t\t\n\t\tX1\tY1\tZ1\n1\t0\t1\t2\t3\n2\t0.033\t4\t5\t6\n")
    (tmp_path / "take.trc").write_bytes(trc.encode("latin-1"))
    (tmp_path / "take.csv").write_bytes("frame,l\u00e8vre_x,l\u00e8vre_y,l\u00e8vre_z\n0,1,2,3\n1,4,5,6\n"
                                        .encode("latin-1"))
    (tmp_path / "crlf.csv").write_bytes((tmp_path / "take.csv").read_bytes().replace(b"\n", b"\r\n"))
    for name in ("take.trc", "take.csv", "crlf.csv"):
        take = takes.read_take(tmp_path / name, bundle_names=["l\u00e8vre"], units="mm", dataset_units="mm")
        np.testing.assert_array_equal(take.markers[:, 0], [[1, 2, 3], [4, 5, 6]])
