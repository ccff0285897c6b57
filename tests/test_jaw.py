"""Jaw articulation: skinning, jaw estimation, jaw bins, the jaw-path solve and index-set files."""

from __future__ import annotations

import zipfile
from dataclasses import fields

import numpy as np
import pytest

from lgi_gpu.core.index import IndexFileError, LgiIndex, save_index
from lgi_gpu.core.model import BundleLayout, Dataset
from lgi_gpu.variants.index_set import load_index_set, save_index_set
from lgi_gpu.variants.jaw import (
    JawRig,
    build_jaw_index,
    estimate_jaw,
    jaw_bins,
    solve_jaw,
    solve_jaw_detailed,
    unskin_shapes,
)

# ----------------------------------------------------------------------------------- factories

def grid_rig(neutral: np.ndarray, translation: bool = False) -> JawRig:
    """A hinge along x at the grid's y = 0 edge, below the surface; skin ramps up with y."""
    y = neutral[:, 1]
    skin = np.clip((y - 1.0) / 2.0, 0.0, 1.0)
    return JawRig([0.0, 0.0, -1.5], [1.0, 0.0, 0.0], skin, translation=translation)


def grid_jaw_dataset(factories, n_shapes: int = 30, seed: int = 0):
    """Grid shapes skinned by the grid rig at known angles: (dataset, rig, soft shapes)."""
    neutral, faces, uv, face_uv = factories.grid_mesh()
    rig = grid_rig(neutral)
    soft = factories.smooth_shapes(neutral, n_shapes, seed, amplitude=0.2)
    rng = np.random.default_rng(seed)
    angles = np.where(rng.random(n_shapes) < 0.3, 0.0, rng.uniform(0.0, 0.35, n_shapes))
    shapes = rig.skin(neutral[None] + soft, angles[:, None]) - neutral
    dataset = Dataset(neutral=neutral, faces=faces, uv=uv, face_uv=face_uv, shapes=shapes,
                      names=tuple(f"s{i:02d}" for i in range(n_shapes)), jaw=angles[:, None])
    return dataset, rig, soft


def triangle_layout(n: int = 13, step: int = 4) -> BundleLayout:
    """Bundles inside grid triangles (not on vertices), one per sub-grid cell."""
    rows = np.arange(step // 2, n - 1, step)
    tris, bary = [], []
    for i in rows:
        for j in rows:
            a, b, c = i * n + j, (i + 1) * n + j, (i + 1) * n + j + 1
            tris.append([a, b, c])
            bary.append([0.5, 0.3, 0.2])
    return BundleLayout(tuple(f"t{k:02d}" for k in range(len(tris))), np.array(tris), np.array(bary))


@pytest.fixture(scope="module")
def grid_case(factories):
    dataset, rig, soft = grid_jaw_dataset(factories)
    layout = factories.grid_layout()
    index_set = build_jaw_index(dataset, layout, rig, bins=2, overlap=0.5, min_shapes=6, log=None)
    return dataset, rig, soft, layout, index_set


@pytest.fixture(scope="module")
def actor_case():
    """A small ActorFace range of motion (40 poses), its plain index and its jaw index (one bin)."""
    from lgi_gpu.core.pipeline import build_index
    from lgi_gpu.datasets import ict
    from lgi_gpu.datasets.layouts import default_layout

    actor = ict.ActorFace()
    dataset = ict.make_rom_dataset(ict.load_embedded_take("alex_rom_3").weights, n_poses=40, actor=actor)
    layout = default_layout(dataset)
    rig = JawRig.from_actor(actor)
    plain = build_index(dataset, layout, log=None)
    jaw_index = build_jaw_index(dataset, layout, rig, bins=1, log=None)
    return actor, dataset, layout, rig, plain, jaw_index


# ----------------------------------------------------------------------------------- skinning

@pytest.mark.parametrize("translation", [False, True])
def test_unskin_then_skin_is_identity(factories, translation):
    neutral, *_ = factories.grid_mesh()
    rig = grid_rig(neutral, translation=translation)
    rng = np.random.default_rng(3)
    points = neutral[None] + rng.normal(scale=0.3, size=(5,) + neutral.shape)
    params = rng.uniform(-0.4, 0.4, size=(5, rig.n_params))
    back = rig.skin(rig.unskin(points, params), params)
    err = np.abs(back - points).max()
    assert err < 1e-12, f"round trip error {err:.3g}"
    # Re-posing composes: rest -> a -> b equals rest -> b.
    a, b = params[0], params[1]
    err = np.abs(rig.repose(rig.skin(points, a), source=a, target=b) - rig.skin(points, b)).max()
    assert err < 1e-12, f"composition error {err:.3g}"


def test_skinning_is_the_actor_jaw():
    """Unskinning ActorFace's jaw-only pose leaves what the hinge does not explain (no rotation)."""
    from lgi_gpu.datasets import ict

    actor = ict.ActorFace()
    rig = JawRig.from_actor(actor)
    w = np.zeros((1, 53))
    w[0, actor.expression_names.index("jawOpen")] = 0.5
    d = actor.displacements(w).astype(np.float64)
    # A pure rotation of the rest neutral, skinned, is undone exactly.
    rotated = rig.skin(actor.neutral, actor.jaw_angle(w))
    assert np.abs(rig.unskin(rotated, actor.jaw_angle(w)) - actor.neutral).max() < 1e-12
    b_star = unskin_shapes(rig, actor.neutral, d, actor.jaw_angle(w)[:, None])
    chin = rig.skin_weights > 0.9
    # The chin moves ~cm with the jaw; unskinned it moves only by the (saturated) remainder.
    assert np.linalg.norm(d[0][chin], axis=1).mean() > 3 * np.linalg.norm(b_star[0][chin], axis=1).mean()


def test_rig_rejects_bad_input(factories):
    neutral, *_ = factories.grid_mesh()
    with pytest.raises(ValueError, match="skin_weights"):
        JawRig([0, 0, 0], [1, 0, 0], np.full(len(neutral), 1.5))
    with pytest.raises(ValueError, match="non-zero"):
        JawRig([0, 0, 0], [0, 0, 0], np.zeros(len(neutral)))
    rig = grid_rig(neutral)
    with pytest.raises(ValueError, match="1 values per frame"):
        rig.params(np.zeros((4, 2)), 4)


# ----------------------------------------------------------------------------------- estimation

def test_estimation_recovers_known_angles(factories):
    neutral, *_ = factories.grid_mesh()
    layout = factories.grid_layout()
    rig = grid_rig(neutral)
    angles = np.linspace(-0.1, 0.4, 11)
    markers = layout.positions(rig.skin(neutral[None], angles[:, None]))
    est = estimate_jaw(rig, neutral, layout, markers, min_skin=0.5)
    err = np.abs(est[:, 0] - angles).max()
    assert err < 1e-10, f"clean markers: angle error {err:.3g} rad"
    # Noise, a gap and two markers pulled far off (a lip moved by another expression).
    rng = np.random.default_rng(0)
    noisy = markers + rng.normal(scale=0.005, size=markers.shape)
    used = np.flatnonzero(rig.bundle_skin(layout) >= 0.5)
    noisy[:, used[:2]] += [0.0, -0.4, 0.3]
    noisy[3, used[2]] = np.nan
    est = estimate_jaw(rig, neutral, layout, noisy, min_skin=0.5)
    plain = estimate_jaw(rig, neutral, layout, noisy, min_skin=0.5, robust=False)
    err, err_ls = np.abs(est[:, 0] - angles).max(), np.abs(plain[:, 0] - angles).max()
    assert err < 0.01, f"robust estimate off by {err:.3g} rad"
    assert err < 0.5 * err_ls, f"reweighting did not help: {err:.3g} vs least squares {err_ls:.3g}"


def test_estimation_with_translation(factories):
    neutral, *_ = factories.grid_mesh()
    layout = factories.grid_layout()
    rig = grid_rig(neutral, translation=True)
    params = np.array([[0.2, 0.0, 0.1, -0.05], [0.05, 0.02, -0.1, 0.0]])
    est = estimate_jaw(rig, neutral, layout, layout.positions(rig.skin(neutral[None], params)), min_skin=0.5,
                       iterations=20)
    assert np.abs(est - params).max() < 1e-3, f"estimate {est} vs {params}"


def test_estimation_from_actor_chin_markers(actor_case):
    """On ActorFace (non-rigid lips and chin), the held-out take's angles within half a degree."""
    from lgi_gpu.datasets import ict

    actor, dataset, layout, rig, *_ = actor_case
    w = ict.load_embedded_take("S07-001").weights[::20]
    markers = layout.positions(dataset.neutral[None].astype(np.float64) + actor.displacements(w))
    est = estimate_jaw(rig, dataset.neutral, layout, markers)
    err = np.degrees(np.abs(est[:, 0] - actor.jaw_angle(w)))
    assert err.mean() < 0.5, f"mean angle error {err.mean():.3f} deg"


# ----------------------------------------------------------------------------------- bins and build

def test_bins_and_membership(grid_case):
    dataset, rig, soft, layout, index_set = grid_case
    assert index_set.kind == "jaw" and index_set.n_entries == 2
    angles = dataset.jaw[:, 0]
    for entry in index_set.entries:
        members = entry.shape_map[1:] - 1
        lo, hi = entry.members
        assert np.all((angles[members] >= lo) & (angles[members] <= hi))
        assert entry.core[0] <= entry.reference[0] <= entry.core[1]
        # The bin's shape 0 is the neutral re-posed to the reference angle.
        np.testing.assert_allclose(entry.index.neutral, rig.skin(dataset.neutral, entry.reference), atol=1e-6)
    # The basis is the unskinned dataset (Eq. 2): here exactly the soft shapes.
    np.testing.assert_allclose(index_set.basis[1:], soft, atol=1e-5)
    with pytest.raises(ValueError, match="fewer than"):
        build_jaw_index(dataset, layout, rig, bins=6, overlap=0.0, min_shapes=6, log=None)
    edges, members = jaw_bins(np.array([0.0, 0.1, 0.2]), 2, overlap=0.5)
    np.testing.assert_allclose(edges, [0.0, 0.1, 0.2])
    np.testing.assert_allclose(members, [[-0.05, 0.15], [0.05, 0.25]])


def test_grid_jaw_solve_reproduces_dataset_shapes_and_passes_through_markers(grid_case):
    dataset, rig, soft, layout, index_set = grid_case
    truth = dataset.neutral[None] + dataset.shapes[:8]
    markers = layout.positions(truth)
    solved = solve_jaw_detailed(index_set, markers, jaw=dataset.jaw[:8])
    err = np.abs(solved.result.vertices - truth).max()
    assert err < 1e-4, f"dataset shapes through the jaw path: max error {err:.3g}"
    res = np.linalg.norm(layout.positions(solved.result.vertices) - markers, axis=2).max()
    assert res < 1e-9, f"bundle residual {res:.3g}"


def test_triangle_bundles_pass_through_markers(factories):
    dataset, rig, _ = grid_jaw_dataset(factories, seed=1)
    layout = triangle_layout()
    index_set = build_jaw_index(dataset, layout, rig, bins=1, log=None)
    rng = np.random.default_rng(2)
    truth = dataset.neutral[None] + 0.5 * dataset.shapes[:4] + 0.3 * dataset.shapes[4:8]
    markers = layout.positions(truth) + rng.normal(scale=0.01, size=(4, layout.n_bundles, 3))
    markers[1, 3] = np.nan
    jaw = 0.5 * dataset.jaw[:4] + 0.3 * dataset.jaw[4:8]
    exact = solve_jaw(index_set, markers, jaw=jaw)
    loose = solve_jaw(index_set, markers, jaw=jaw, exact_bundles=False)
    present = ~np.isnan(markers).any(axis=2)
    res_exact = np.linalg.norm(layout.positions(exact.vertices) - markers, axis=2)[present].max()
    res_loose = np.linalg.norm(layout.positions(loose.vertices) - markers, axis=2)[present].max()
    assert res_exact < 1e-9, f"nudged triangle bundles miss by {res_exact:.3g}"
    assert res_loose < 0.05, f"un-nudged triangle bundles miss by {res_loose:.3g} (skinning across a triangle)"


# ----------------------------------------------------------------------------------- ActorFace

def half_open_combinations(actor, jaw_open: float = 0.5, level: float = 0.7) -> np.ndarray:
    names = actor.expression_names
    others = ["mouthSmile", "mouthFunnel", "mouthPucker", "mouthStretch", "mouthFrown", "mouthLowerDown",
              "mouthRollLower", "mouthShrugLower", "mouthLeft", "mouthPress", "browInnerUp", "cheekPuff",
              "mouthClose", "noseSneer", "mouthDimple"]
    rows = []
    for other in others:
        w = np.zeros(len(names))
        w[names.index("jawOpen")] = jaw_open
        for name in (other, other + "_L", other + "_R"):
            if name in names:
                w[names.index(name)] = level
        rows.append(w)
    return np.stack(rows)


def test_jaw_path_beats_no_jaw_at_half_open_combinations(actor_case):
    """Ground truth whose jaw really rotates: jawOpen 0.5 with 15 mouth and face expressions. The jaw
    path is a variant of the paper's solve, so it is held against the paper's solve without it."""
    from lgi_gpu.core.pipeline import SolveParams, solve
    from lgi_gpu.evaluation.metrics import vertex_errors

    actor, dataset, layout, rig, plain, jaw_index = actor_case
    w = half_open_combinations(actor)
    truth = dataset.neutral[None].astype(np.float64) + actor.displacements(w)
    markers = layout.positions(truth)
    region = dataset.marker_region
    no_jaw = vertex_errors(solve(plain, markers, params=SolveParams(method="paper")).vertices, truth, region)["mean"]
    given = vertex_errors(solve_jaw(jaw_index, markers, jaw=actor.jaw_angle(w)).vertices, truth, region)["mean"]
    estimated = vertex_errors(solve_jaw(jaw_index, markers).vertices, truth, region)["mean"]
    assert given < 0.9 * no_jaw, f"jaw path (given angles) {given:.3f} mm vs no jaw {no_jaw:.3f} mm"
    assert estimated < no_jaw, f"jaw path (estimated angles) {estimated:.3f} mm vs no jaw {no_jaw:.3f} mm"


def test_actor_jaw_solve_passes_through_present_markers(actor_case):
    from lgi_gpu.datasets import ict
    from lgi_gpu.io.markers import corrupt_markers

    actor, dataset, layout, rig, plain, jaw_index = actor_case
    take = ict.load_embedded_take("S07-001").weights
    w = take[np.flatnonzero(take[:, actor.expression_names.index("jawOpen")] > 0.3)[:12]]
    truth = dataset.neutral[None].astype(np.float64) + actor.displacements(w)
    markers = corrupt_markers(layout.positions(truth), missing_fraction=0.1, mean_gap_frames=3, seed=4)
    solved = solve_jaw_detailed(jaw_index, markers)
    assert solved.estimated and solved.jaw.shape == (len(w), 1)
    present = ~np.isnan(markers).any(axis=2)
    assert (~present).sum() > 0
    res = np.linalg.norm(layout.positions(solved.result.vertices) - markers, axis=2)[present].max()
    assert res < 1e-9, f"jaw-path surface misses a present marker by {res:.3g} cm"
    with pytest.raises(ValueError, match="jaw parameters must have"):
        solve_jaw(jaw_index, markers, jaw=np.zeros(3))


# ----------------------------------------------------------------------------------- files

def test_index_set_round_trip_is_exact(grid_case, tmp_path):
    dataset, rig, soft, layout, index_set = grid_case
    path = save_index_set(index_set, tmp_path / "jaw.npz")
    loaded = load_index_set(path, dataset_fingerprint=dataset.fingerprint(), layout_fingerprint=layout.fingerprint())
    assert loaded.kind == "jaw" and loaded.names == index_set.names
    for a, b in zip(index_set.entries, loaded.entries):
        for f in fields(LgiIndex):
            if f.name.startswith("_"):
                continue
            x, y = getattr(a.index, f.name), getattr(b.index, f.name)
            if isinstance(x, np.ndarray):
                assert x.dtype == y.dtype and np.array_equal(x, y), f"entry {a.name}: {f.name} differs"
            else:
                assert x == y, f"entry {a.name}: {f.name} differs"
        np.testing.assert_array_equal(a.shape_map, b.shape_map)
        np.testing.assert_array_equal(a.reference, b.reference)
    np.testing.assert_array_equal(loaded.basis, index_set.basis)
    np.testing.assert_array_equal(loaded.rig.skin_weights, rig.skin_weights)
    markers = layout.positions(dataset.neutral[None] + dataset.shapes[10:14])
    np.testing.assert_array_equal(solve_jaw(loaded, markers, jaw=dataset.jaw[10:14]).vertices,
                                  solve_jaw(index_set, markers, jaw=dataset.jaw[10:14]).vertices)
    with np.load(path, allow_pickle=False) as data:  # plain arrays only
        assert "manifest" in data.files
    assert not list(tmp_path.glob("*.tmp"))
    with pytest.raises(IndexFileError, match="stale"):
        load_index_set(path, layout_fingerprint="other")


def test_truncated_or_foreign_index_set_is_refused(grid_case, tmp_path):
    *_, index_set = grid_case
    path = save_index_set(index_set, tmp_path / "jaw.npz")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(IndexFileError, match="truncated or corrupt"):
        load_index_set(path)
    # A zip missing one of its blobs (as if cut between members).
    whole = tmp_path / "whole.npz"
    save_index_set(index_set, whole)
    cut = tmp_path / "cut.npz"
    with zipfile.ZipFile(whole) as src, zipfile.ZipFile(cut, "w") as dst:
        for item in src.infolist()[:-1]:
            dst.writestr(item, src.read(item.filename))
    with pytest.raises(IndexFileError, match="truncated or corrupt|lacks"):
        load_index_set(cut)
    # A plain index file is not a set.
    plain = save_index(index_set.entries[0].index, tmp_path / "plain.npz")
    with pytest.raises(IndexFileError, match="not an lgi_gpu index set"):
        load_index_set(plain)
    with pytest.raises(IndexFileError, match="does not exist"):
        load_index_set(tmp_path / "nope.npz")


def test_a_rig_npz_reads_back_and_what_is_not_one_is_named(factories, tmp_path):
    neutral, *_ = factories.grid_mesh()
    rig = grid_rig(neutral)
    path = tmp_path / "rig.npz"
    np.savez(path, origin=rig.origin, axis=rig.axis, skin_weights=rig.skin_weights, translation=True)
    back = JawRig.read_npz(path)
    np.testing.assert_array_equal(back.skin_weights, rig.skin_weights)
    np.testing.assert_allclose(back.axis, rig.axis)
    assert back.translation and back.n_params == 4
    np.savez(path, origin=rig.origin, axis=rig.axis)
    with pytest.raises(ValueError, match=r"rig\.npz: a rig NPZ needs keys .* lacks \['skin_weights'\]"):
        JawRig.read_npz(path)
    np.savez(path, origin=rig.origin, axis=np.zeros(3), skin_weights=rig.skin_weights)
    with pytest.raises(ValueError, match=r"rig\.npz: axis must be a finite non-zero vector"):
        JawRig.read_npz(path)
    with open(path, "wb") as stream:   # a .npy array, which np.load would hand back as one
        np.save(stream, rig.skin_weights)
    with pytest.raises(ValueError, match=r"rig\.npz: not a rig NPZ \(not an NPZ archive\)"):
        JawRig.read_npz(path)


def test_jaw_parameters_per_frame_are_read_or_refused_naming_the_file(tmp_path):
    from lgi_gpu.cli.set_commands import read_jaw_parameters

    (tmp_path / "jaw.txt").write_text("0.1\n0.25\n")
    np.testing.assert_array_equal(read_jaw_parameters(str(tmp_path / "jaw.txt")), [0.1, 0.25])
    np.save(tmp_path / "jaw.npy", np.array([[0.1, 0.0, 0.2, 0.0]]))
    assert read_jaw_parameters(str(tmp_path / "jaw.npy")).shape == (1, 4)
    (tmp_path / "word.txt").write_text("0.1\nopen\n")
    np.savez(tmp_path / "zip.npz", a=np.zeros(2))
    (tmp_path / "zip.npz").rename(tmp_path / "zip.npy")   # an archive under a .npy name
    (tmp_path / "nan.txt").write_text("0.1\nnan\n")
    for name, reason in [("word.txt", "not jaw parameters"), ("zip.npy", "an NPZ archive, not a .npy array"),
                         ("nan.txt", "must be finite"), ("missing.txt", "no such file")]:
        with pytest.raises(ValueError, match=rf"--jaw '.*{name}': .*{reason}") as info:
            read_jaw_parameters(str(tmp_path / name))
        assert "\n" not in str(info.value)
