"""Temporal smoothing of shape weights, the RBF variant, and tag clouds."""

from __future__ import annotations

import numpy as np
import pytest

from lgi_gpu.core.model import Dataset
from lgi_gpu.core.pipeline import SolveParams  # noqa: E402
from lgi_gpu.evaluation.metrics import bundle_residual, jitter
from lgi_gpu.variants.index_set import Blender, load_index_set, save_index_set
from lgi_gpu.variants.rbf import RbfWeightBlend
from lgi_gpu.variants.smoothing import (
    SmoothingWindow,
    average_local_geometry_blend,
    merge_pairs,
    moving_average_weights,
    smooth_solve,
    window_frames,
)
from lgi_gpu.variants.tag_clouds import build_tag_index, choose_clouds, solve_tags

PAPER = SolveParams(method="paper")  # the paper's solve, whose internals these tests check


def noisy_take(dataset, layout, n_frames: int = 40, noise: float = 0.02, seed: int = 0):
    """A smooth take over the first four shapes, and its markers with noise and one gap."""
    t = np.linspace(0.0, 1.0, n_frames)
    w = 0.4 * (1.0 + np.sin(2 * np.pi * t[:, None] * np.arange(1, 5) + np.arange(4)))
    truth = dataset.neutral[None] + np.einsum("fk,kvd->fvd", w / 2, dataset.shapes[:4])
    rng = np.random.default_rng(seed)
    markers = layout.positions(truth) + rng.normal(scale=noise, size=(n_frames, layout.n_bundles, 3))
    markers[5:11, 2] = np.nan
    return truth, markers


# ----------------------------------------------------------------------------------- moving average

def test_merge_pairs_sums_repeats_and_drops_zeros():
    ids = np.array([[3, 1, 3, 0, 1, 5]])
    w = np.array([[0.2, 0.1, 0.3, 0.0, 0.4, 0.0]])
    out_ids, out_w = merge_pairs(ids, w)
    assert out_ids.shape == (1, 2)
    np.testing.assert_array_equal(out_ids[0], [1, 3])
    np.testing.assert_allclose(out_w[0], [0.5, 0.5])


def test_moving_average_rows_stay_convex_and_skip_missing():
    rng = np.random.default_rng(0)
    ids = rng.integers(0, 6, size=(7, 3, 4))
    w = rng.random((7, 3, 4))
    w /= w.sum(axis=2, keepdims=True)
    present = np.ones((7, 3), dtype=bool)
    present[2, 1] = False
    out_ids, out_w, _ = moving_average_weights(ids, w, present, 1)
    for f in range(7):  # window 1 keeps each row's shape weights
        for j in range(3):
            a = np.bincount(ids[f, j], w[f, j], minlength=6)
            b = np.bincount(out_ids[f, j], out_w[f, j], minlength=6)
            np.testing.assert_allclose(a, b, atol=1e-12)
    out_ids, out_w, _ = moving_average_weights(ids, w, present, 3)
    np.testing.assert_allclose(out_w[present].sum(axis=1), 1.0)
    # Frame 1 of bundle 1 averages frames 0 and 1 only (frame 2 is missing there).
    expect = (np.bincount(ids[0, 1], w[0, 1], minlength=6) + np.bincount(ids[1, 1], w[1, 1], minlength=6)) / 2
    np.testing.assert_allclose(np.bincount(out_ids[1, 1], out_w[1, 1], minlength=6), expect, atol=1e-12)
    with pytest.raises(ValueError, match="odd"):
        moving_average_weights(ids, w, present, 4)


# ----------------------------------------------------------------------------------- smoothing

def test_window_one_reproduces_the_solve(small_dataset, small_layout, small_index):
    from lgi_gpu.core.pipeline import solve

    _, markers = noisy_take(small_dataset, small_layout)
    result = solve(small_index, markers, params=PAPER)
    again = smooth_solve(Blender.from_index(small_index), result, markers, window=1)
    err = np.abs(again.vertices - result.vertices).max()
    assert err < 1e-12, f"window 1 differs from the solve by {err:.3g}"


def test_smoothing_reduces_jitter_on_a_noisy_take(small_dataset, small_layout, small_index):
    from lgi_gpu.core.pipeline import solve

    truth, markers = noisy_take(small_dataset, small_layout)
    result = solve(small_index, markers, params=PAPER)
    blender = Blender.from_index(small_index)
    raw = jitter(result.vertices, units_per_mm=1.0)
    target = jitter(truth, units_per_mm=1.0)
    assert raw > 1.5 * target  # the noise is what makes it jitter
    smooth = smooth_solve(blender, result, markers, window=5)
    recarried = smooth_solve(blender, result, markers, window=5, recarry=True)
    j_smooth = jitter(smooth.vertices, units_per_mm=1.0)
    j_recarried = jitter(recarried.vertices, units_per_mm=1.0)
    assert abs(j_smooth - target) < 0.5 * abs(raw - target), \
        f"jitter {j_smooth:.4f} (raw {raw:.4f}, truth {target:.4f})"
    assert j_recarried <= raw, f"re-carried jitter {j_recarried:.4f} above raw {raw:.4f}"
    res_smooth = bundle_residual(small_layout, smooth.vertices, markers, units_per_mm=1.0)["max"]
    res_recarried = bundle_residual(small_layout, recarried.vertices, markers, units_per_mm=1.0)["max"]
    assert res_recarried < 1e-9, f"re-carried residual {res_recarried:.3g}"
    assert res_smooth < 10 * 0.02 * np.sqrt(3), f"smoothed residual {res_smooth:.3g} (noise 0.02 per axis)"


def jaw_dataset(factories, seed: int):
    """A grid face whose 16 shapes are smooth soft-tissue shapes skinned by a jaw at random angles.

    Returns (rig, dataset, soft (16, V, 3) unskinned shapes, the generator after drawing the angles)."""
    from lgi_gpu.variants.jaw import JawRig

    neutral, faces, uv, face_uv = factories.grid_mesh()
    rig = JawRig([0.0, 0.0, -1.5], [1.0, 0.0, 0.0], np.clip((neutral[:, 1] - 1.0) / 2.0, 0.0, 1.0))
    rng = np.random.default_rng(seed)
    soft = factories.smooth_shapes(neutral, 16, 2, amplitude=0.2)
    angles = rng.uniform(0.0, 0.35, 16)
    shapes = rig.skin(neutral[None] + soft, angles[:, None]) - neutral
    dataset = Dataset(neutral=neutral, faces=faces, uv=uv, face_uv=face_uv, shapes=shapes,
                      names=tuple(f"s{i}" for i in range(16)), jaw=angles[:, None])
    return rig, dataset, soft, rng


def test_jaw_path_smoothing_leaves_the_jaw_alone(factories):
    """Only the jaw moves, and jitters: smoothing the unskinned weights must not smooth it away."""
    from lgi_gpu.core.pipeline import build_index, solve
    from lgi_gpu.variants.jaw import build_jaw_index, solve_jaw_detailed

    rig, dataset, soft, rng = jaw_dataset(factories, seed=2)
    neutral, layout = dataset.neutral, factories.grid_layout()
    jaw_index = build_jaw_index(dataset, layout, rig, bins=1, log=None)
    theta = 0.15 + 0.1 * np.sin(np.linspace(0.0, 3.0, 30)) + rng.normal(scale=0.02, size=30)
    truth = rig.skin(np.repeat(neutral[None], 30, axis=0), theta[:, None])
    markers = layout.positions(truth)
    solved = solve_jaw_detailed(jaw_index, markers, jaw=theta)
    smooth = smooth_solve(jaw_index.blender(), solved.result, markers, window=7, jaw=solved.jaw)
    err = np.abs(smooth.vertices - truth).max()
    assert err < 1e-5, f"jaw-path smoothing moved a jaw-only take by {err:.3g}"
    # Smoothing the same take's weights in the skinned space averages the jaw away.
    plain = build_index(dataset, layout, log=None)
    skinned = smooth_solve(Blender.from_index(plain), solve(plain, markers), markers, window=7)
    assert np.abs(skinned.vertices - truth).max() > 100 * max(err, 1e-7)


# ----------------------------------------------------------------------------------- the re-blend

# The NumPy re-blend averages each frame's local geometry; the definition blends the averaged weights
# (Blender.blend of moving_average_weights' pairs). Both are float64 sums of the same terms in another
# order: they differ by rounding, about 1e-16 of the coordinates (dataset units of order 1-10) times the
# terms summed (window x shapes x stitched bundles, a few thousand), so 1e-10 leaves a wide margin while
# any missed or double-counted frame (a weight of 1/window, >= 1e-2 of a shape's displacement) fails.
REBLEND_ATOL = 1e-10


def reblend_by_weights(blender, result, markers, window, recarry, jaw=None):
    """The definition: Blender.blend of the averaged (merged) pairs, as smooth_solve did before."""
    ids, w, res = moving_average_weights(result.shape_ids, result.weights, result.present, window,
                                         residual=None if recarry else result.residual)
    if recarry:
        target = markers
        if jaw is not None:
            target = blender.rig.unskin(markers, jaw, skin=blender.rig.bundle_skin(blender.layout))
        res = np.where(result.present[..., None], target - blender.bundle_points(ids, w), 0.0)
    return blender.blend(ids, w, res, result.present, jaw, markers=markers if recarry else None,
                         exact_bundles=recarry, backend="numpy")


@pytest.mark.parametrize("window", [1, 5, 9])
@pytest.mark.parametrize("recarry", [False, True], ids=["averaged-residual", "recarry"])
def test_reblend_equals_blending_the_averaged_weights(small_dataset, small_layout, small_index, window, recarry):
    from lgi_gpu.core.pipeline import solve

    _, markers = noisy_take(small_dataset, small_layout, n_frames=70)  # > 2 chunks of the re-blend
    markers[20:24, 7] = np.nan  # a second gap: several sets of present markers in one window
    markers[40] = np.nan  # a frame with no marker: the neutral
    result = solve(small_index, markers, params=PAPER)
    blender = Blender.from_index(small_index)
    got = smooth_solve(blender, result, markers, window=window, recarry=recarry).vertices
    want = reblend_by_weights(blender, result, markers, window, recarry)
    err = np.abs(got - want).max()
    assert err < REBLEND_ATOL, f"re-blend differs from blending the averaged weights by {err:.3g}"
    np.testing.assert_array_equal(got[40], small_index.neutral)  # as stored in the index (float32)


def test_reblend_of_random_local_geometry_equals_the_weighted_blend(small_index):
    """Seeded random ids, convex weights, residuals and presence, a window longer than the take's chunk."""
    rng = np.random.default_rng(11)
    blender = Blender.from_index(small_index)
    n_frames, n_bundles = 45, small_index.n_bundles
    ids = rng.integers(0, small_index.shapes.shape[0], size=(n_frames, n_bundles, 4))
    w = rng.random((n_frames, n_bundles, 4))
    w /= w.sum(axis=2, keepdims=True)
    residual = rng.normal(scale=0.05, size=(n_frames, n_bundles, 3))
    present = rng.random((n_frames, n_bundles)) > 0.15
    present[3] = False
    for window in (3, 41):
        got = average_local_geometry_blend(blender, ids, w, residual, present, window)
        avg_ids, avg_w, _ = moving_average_weights(ids, w, present, window)
        want = blender.blend(avg_ids, avg_w, residual, present, backend="numpy")
        err = np.abs(got - want).max()
        assert err < REBLEND_ATOL, f"window {window}: {err:.3g}"


def test_reblend_on_the_jaw_path_equals_blending_the_averaged_weights(factories):
    from lgi_gpu.variants.jaw import build_jaw_index, solve_jaw_detailed

    rig, dataset, soft, rng = jaw_dataset(factories, seed=4)
    neutral, layout = dataset.neutral, factories.grid_layout()
    jaw_index = build_jaw_index(dataset, layout, rig, bins=2, log=None)
    theta = 0.15 + 0.1 * np.sin(np.linspace(0.0, 3.0, 40))
    mix = rng.random((40, 16)) * 0.3
    truth = rig.skin(neutral[None] + np.einsum("fk,kvd->fvd", mix, soft), theta[:, None])
    markers = layout.positions(truth) + rng.normal(scale=0.01, size=(40, layout.n_bundles, 3))
    markers[10:15, 3] = np.nan
    solved = solve_jaw_detailed(jaw_index, markers, jaw=theta)
    blender = jaw_index.blender()
    for recarry in (False, True):
        got = smooth_solve(blender, solved.result, markers, window=7, jaw=solved.jaw, recarry=recarry).vertices
        want = reblend_by_weights(blender, solved.result, markers, 7, recarry, jaw=solved.jaw)
        err = np.abs(got - want).max()
        assert err < REBLEND_ATOL, f"recarry {recarry}: jaw-path re-blend differs by {err:.3g}"


@pytest.mark.slow(reason="builds the stitching of another identity's ICT face")
def test_reblend_on_another_identitys_face():
    from lgi_gpu.core.pipeline import build_index, solve
    from lgi_gpu.datasets.ict import other_identity_dataset
    from lgi_gpu.datasets.layouts import default_layout

    dataset = other_identity_dataset(3, n_poses=8)
    layout = default_layout(dataset)
    index = build_index(dataset, layout, log=None)
    rng = np.random.default_rng(5)
    mix = np.clip(0.5 + 0.3 * np.sin(np.linspace(0, 4, 24)[:, None] + rng.random(8)), 0, 1) / 4
    truth = dataset.neutral[None] + np.einsum("fk,kvd->fvd", mix, dataset.shapes[:8])
    markers = layout.positions(truth) + rng.normal(scale=0.03, size=(24, layout.n_bundles, 3))
    markers[6:12, [5, 40]] = np.nan
    result = solve(index, markers, params=PAPER)
    blender = Blender.from_index(index)
    got = smooth_solve(blender, result, markers, window=9, recarry=True).vertices
    want = reblend_by_weights(blender, result, markers, 9, True)
    err = np.abs(got - want).max()
    assert err < REBLEND_ATOL, f"re-blend on another identity differs by {err:.3g}"


# ----------------------------------------------------------------------------------- window in seconds

@pytest.mark.parametrize("seconds, fps, frames", [
    (0.1, 30, 3),     # 3 frames exactly
    (0.1, 60, 7),     # 6 frames: 5 and 7 are equally near, the larger is taken
    (0.5, 60, 31),    # 30 frames
    (0.5, 30, 15),
    (0.09, 60, 5),    # 5.4 frames
    (0.001, 120, 1),  # under a frame: no smoothing
])
def test_window_frames_is_the_nearest_odd_number_of_frames(seconds, fps, frames):
    assert window_frames(seconds, fps) == frames


@pytest.mark.parametrize("seconds", [0.05, 0.1, 0.2, 0.35, 0.5, 1.0])
def test_seconds_give_the_same_duration_at_30_and_60_hz(seconds):
    at30, at60 = window_frames(seconds, 30), window_frames(seconds, 60)
    slack = 1e-12  # 31 / 60 - 0.5 is one frame, 1/60, up to rounding
    assert abs(at30 / 30 - seconds) <= 1 / 30 + slack and abs(at60 / 60 - seconds) <= 1 / 60 + slack
    assert abs(at30 / 30 - at60 / 60) <= 1 / 30 + slack  # within a frame of the coarser rate
    assert at60 > at30 or at30 == 1  # the faster take needs more frames for the same time


@pytest.mark.parametrize("text, seconds, frames", [("0.1", 0.1, None), ("2", 2.0, None), ("5f", None, 5),
                                                   ("1F", None, 1)])
def test_smoothing_window_parses_seconds_and_frames(text, seconds, frames):
    window = SmoothingWindow.parse(text)
    assert (window.seconds, window.frames) == (seconds, frames)


@pytest.mark.parametrize("text, needle", [("-1", "seconds > 0"), ("0", "seconds > 0"), ("nan", "finite"),
                                          ("abc", "neither seconds"), ("4f", "odd"), ("0f", "odd"),
                                          ("xf", "not a number of frames")])
def test_smoothing_window_refuses_bad_text(text, needle):
    with pytest.raises(ValueError, match=needle):
        SmoothingWindow.parse(text)


def smooth_cli(index_path, take, out, fps, smooth, capsys):
    from lgi_gpu.cli.main import main

    code = main(["solve", "--method", "paper", "--index", str(index_path), "--markers", str(take), "--out", str(out),
                 "--fps", str(fps), "--smooth", smooth, "--quiet"])
    printed = capsys.readouterr()
    assert code == 0, printed.err
    with np.load(out, allow_pickle=False) as data:
        return data["vertices"].astype(np.float64), printed.out


def test_smooth_in_seconds_smooths_a_30_and_a_60_hz_take_alike(small_dataset, small_layout, small_index, tmp_path,
                                                              capsys):
    """The same motion at 30 and 60 Hz: a window in seconds gives nearly the same surface at the shared
    instants, a window in frames (twice the time at 30 Hz) does not."""
    from lgi_gpu.core.index import save_index
    from lgi_gpu.io.markers import write_markers

    index_path = save_index(small_index, tmp_path / "index.npz")
    takes = {}
    for fps in (30, 60):
        t = np.arange(int(2 * fps)) / fps  # 2 s
        w = 0.4 * (1.0 + np.sin(2 * np.pi * 1.5 * t[:, None] * np.arange(1, 5) / 2 + np.arange(4)))
        truth = small_dataset.neutral[None] + np.einsum("fk,kvd->fvd", w / 2, small_dataset.shapes[:4])
        takes[fps] = tmp_path / f"take{fps}.npz"
        write_markers(takes[fps], small_layout.positions(truth), small_layout.names)
    got = {}
    for smooth in ("0.2", "7f"):
        for fps in (30, 60):
            got[smooth, fps], printed = smooth_cli(index_path, takes[fps], tmp_path / "r.npz", fps, smooth, capsys)
            frames = window_frames(0.2, fps) if smooth == "0.2" else 7
            assert f"smoothed over {frames} frames" in printed and f"at {fps} fps" in printed, printed
    raw = smooth_cli(index_path, takes[60], tmp_path / "r.npz", 60, "1f", capsys)[0][::2]
    # 60 Hz frames 0, 2, 4, ... are the 30 Hz frames' instants; the ends, where windows are cut short, left out.
    inner = slice(8, -8)
    seconds_gap = np.abs(got["0.2", 30] - got["0.2", 60][::2])[inner].max()
    frames_gap = np.abs(got["7f", 30] - got["7f", 60][::2])[inner].max()
    smoothing_effect = np.abs(got["0.2", 60][::2] - raw)[inner].max()
    assert smoothing_effect > 1e-2, "the window does not smooth this motion: the test shows nothing"
    assert seconds_gap < 0.25 * frames_gap, f"30 vs 60 Hz: seconds {seconds_gap:.3g}, frames {frames_gap:.3g}"


@pytest.mark.parametrize("value, needle", [("-1", "seconds > 0"), ("abc", "neither seconds"), ("4f", "odd")])
def test_a_bad_smooth_value_is_one_line_and_exit_2(small_index, tmp_path, capsys, value, needle):
    from lgi_gpu.cli.main import main
    from lgi_gpu.core.index import save_index
    from lgi_gpu.io.markers import write_markers

    index_path = save_index(small_index, tmp_path / "index.npz")
    take = tmp_path / "take.npz"
    write_markers(take, np.repeat(small_index.bundle_points[:1], 3, axis=0), list(small_index.bundle_names))
    with pytest.raises(SystemExit) as exit_info:
        main(["solve", "--method", "paper", "--index", str(index_path), "--markers", str(take),
              "--out", str(tmp_path / "r.npz"), "--smooth", value])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2
    assert len(err.strip().splitlines()) == 1 and "--smooth" in err and needle in err, err
    assert "Traceback" not in err and not (tmp_path / "r.npz").exists()


# ----------------------------------------------------------------------------------- RBF variant

def test_rbf_variant_passes_through_bundles_after_the_residual_step(small_dataset, small_layout, small_index):
    from lgi_gpu.core.pipeline import solve

    truth, markers = noisy_take(small_dataset, small_layout, n_frames=12)
    # Exaggerated motion: some bundles fall outside their clouds and are projected (a residual).
    rest = small_layout.positions(small_dataset.neutral)
    markers = rest + 1.4 * (markers - rest)
    result = solve(small_index, markers, params=PAPER)
    assert not result.inside[result.present].all()
    rbf = RbfWeightBlend(Blender.from_index(small_index))
    with_step = rbf.solve(result, markers)
    without = rbf.solve(result, markers, residual_step=False)
    res_with = bundle_residual(small_layout, with_step, markers, units_per_mm=1.0)["max"]
    res_without = bundle_residual(small_layout, without, markers, units_per_mm=1.0)["max"]
    assert res_with < 1e-9, f"after the residual step the surface misses a bundle by {res_with:.3g}"
    # R is cardinal at the bundles: without the step a bundle on a vertex gets exactly its own local
    # geometry, so it misses its marker by its projection residual (0 inside its cloud).
    projection = np.linalg.norm(result.residual, axis=2)[result.present].max()
    assert res_without > 1e-3
    np.testing.assert_allclose(res_without, projection, rtol=1e-6)
    err = np.abs(with_step - 1.4 * (truth - small_dataset.neutral) - small_dataset.neutral).mean()
    nn_err = np.abs(solve(small_index, markers, params=PAPER).vertices - 1.4 * (truth - small_dataset.neutral)
                    - small_dataset.neutral).mean()
    assert err < 3 * nn_err, f"RBF variant error {err:.3g} vs natural neighbours {nn_err:.3g}"


def test_rbf_interpolation_matrix_is_cardinal(small_index, small_layout):
    rbf = RbfWeightBlend(Blender.from_index(small_index), metric="euclidean", width_scale=0.8)
    mask = np.ones(small_layout.n_bundles, dtype=bool)
    mask[4] = False
    R = rbf.interpolation_matrix(mask)
    at_bundles = R[small_layout.triangles[mask, 0]]
    err = np.abs(at_bundles - np.eye(mask.sum())).max()
    assert err < 1e-6, f"R is not the identity at the present bundles (error {err:.3g})"


# ----------------------------------------------------------------------------------- tag clouds

@pytest.fixture(scope="module")
def tagged(factories):
    base = factories.grid_dataset(n_shapes=24, seed=5)
    happy = np.zeros(24, dtype=bool)
    happy[:8] = True
    angry = np.zeros(24, dtype=bool)
    angry[8:16] = True
    dataset = Dataset(neutral=base.neutral, faces=base.faces, uv=base.uv, face_uv=base.face_uv, shapes=base.shapes,
                      names=base.names, tags={"happy": happy, "angry": angry})
    layout = factories.grid_layout()
    return dataset, layout, build_tag_index(dataset, layout, log=None)


def test_tag_clouds_hold_tagged_plus_untagged_shapes(tagged):
    dataset, layout, index_set = tagged
    assert index_set.names == ("angry", "happy")
    happy = index_set.entry("happy").shape_map[1:] - 1
    np.testing.assert_array_equal(happy, np.r_[0:8, 16:24])
    angry = index_set.entry("angry").shape_map[1:] - 1
    np.testing.assert_array_equal(angry, np.r_[8:24])


def test_tag_selection_by_fit_picks_the_right_tag(tagged):
    dataset, layout, index_set = tagged
    rng = np.random.default_rng(1)
    frames, labels = [], []
    for tag, group in (("happy", np.arange(8)), ("angry", np.arange(8, 16))):
        for _ in range(10):
            a, b = rng.choice(group, 2, replace=False)
            wa, wb = rng.uniform(0.3, 0.6, 2)
            frames.append(dataset.neutral + wa * dataset.shapes[a] + wb * dataset.shapes[b])
            labels.append(tag)
    truth = np.stack(frames)
    markers = layout.positions(truth)
    solved = solve_tags(index_set, markers)
    right = np.mean(np.array(solved.tags) == np.array(labels))
    assert right >= 0.9, f"picked the right tag in {right:.0%} of frames; costs {solved.costs}"
    # Given tags: the frames come out of their clouds and still pass through the markers.
    given = solve_tags(index_set, markers, tag=labels)
    assert given.tags == tuple(labels)
    res = np.linalg.norm(layout.positions(given.result.vertices) - markers, axis=2).max()
    assert res < 1e-9, f"tag-cloud surface misses a marker by {res:.3g}"
    with pytest.raises(ValueError, match="unknown tags"):
        solve_tags(index_set, markers, tag="sleepy")


def test_switch_cost_path():
    costs = np.array([[0.0, 1.0], [0.6, 0.5], [0.0, 1.0], [1.0, 0.0], [1.0, 0.0]])
    np.testing.assert_array_equal(choose_clouds(costs), [0, 1, 0, 1, 1])
    # Switching costs 0.5: the lone dip in frame 1 is not worth two switches.
    np.testing.assert_array_equal(choose_clouds(costs, 0.5), [0, 0, 0, 1, 1])


def test_tag_index_set_round_trip(tagged, tmp_path):
    dataset, layout, index_set = tagged
    path = save_index_set(index_set, tmp_path / "tags.npz")
    loaded = load_index_set(path)
    markers = layout.positions(dataset.neutral[None] + dataset.shapes[[0, 9, 17]])
    a = solve_tags(index_set, markers)
    b = solve_tags(loaded, markers)
    assert a.tags == b.tags
    np.testing.assert_array_equal(a.result.vertices, b.result.vertices)


# ----------------------------------------------------------------------------------- commands

def test_solve_set_command_smooths_a_plain_index_and_solves_a_tag_set(small_dataset, small_layout, small_index,
                                                                     tagged, tmp_path):
    from lgi_gpu.cli.main import main
    from lgi_gpu.core.index import save_index
    from lgi_gpu.io.markers import write_markers

    truth, markers = noisy_take(small_dataset, small_layout, n_frames=12)
    take = tmp_path / "take.npz"
    write_markers(take, markers, small_layout.names)
    index_path = save_index(small_index, tmp_path / "index.npz")
    out = tmp_path / "smooth.npz"
    assert main(["solve-set", "--index", str(index_path), "--markers", str(take), "--out", str(out),
                 "--smooth", "3f", "--recarry", "--quiet"]) == 0
    with np.load(out, allow_pickle=False) as data:
        vertices, present = data["vertices"], data["present"]
    res = np.linalg.norm(small_layout.positions(vertices.astype(np.float64)) - markers, axis=2)[present].max()
    assert res < 1e-5, f"smoothed, re-carried surface misses a marker by {res:.3g} (float32 output)"
    assert main(["solve-set", "--index", str(index_path), "--markers", str(take), "--out", str(out),
                 "--tag", "happy"]) == 2  # a plain index has no tag clouds: one-line error, status 2
    dataset, layout, index_set = tagged
    set_path = save_index_set(index_set, tmp_path / "tags.npz")
    tag_take = tmp_path / "tag_take.npz"
    write_markers(tag_take, layout.positions(dataset.neutral[None] + 0.5 * dataset.shapes[[1, 2, 9]]), layout.names)
    assert main(["solve-set", "--index", str(set_path), "--markers", str(tag_take), "--out", str(out), "--quiet"]) == 0
    with np.load(out, allow_pickle=False) as data:
        assert [str(data["cloud_names"][c]) for c in data["cloud"]] == ["happy", "happy", "angry"]
