"""The default solve (the neighbourhood fit) and its temporal filter: the oracle's guarantees, and
the Warp kernels against the oracle on every Warp device.

Tolerances: the kernels and the oracle both compute in float64 and differ only in summation order;
the dual coefficients reach ~1 / noise floor (1e3-1e4 for the grid datasets), so the meshes agree
to ~1e-9 dataset units and coefficients to 1e-9 relative. A looser bound would hide a wrong index.
Warp's solve returns its meshes in float32 (rounded once, on the device): one float32 step more.
"""

from __future__ import annotations

import numpy as np
import pytest

from lgi_gpu.core import pipeline
from lgi_gpu.core.backends import get_backend
from lgi_gpu.fallback import local_fit, temporal
from lgi_gpu.fallback.stitching import StitchingData

EXACT = pipeline.SolveParams(noise_mm=(0.0, 0.0))


def assert_backend_vertices(got, want):
    """A backend's meshes against the oracle's: its float64 sums agree to ~1e-9 (above), and Warp
    rounds them to float32 once, so each coordinate is the oracle's to within one float32 step."""
    got = np.asarray(got)
    step = np.spacing(np.abs(want).astype(got.dtype)).astype(np.float64) if got.dtype == np.float32 else 0.0
    assert np.all(np.abs(got.astype(np.float64) - want) <= step + 1e-9), np.abs(got - want).max()


def _on_surface(index, vertices):
    return np.einsum("fjkc,jk->fjc", vertices[:, index.bundle_triangles], index.bundle_barycentric)


def _random_markers(index, n_frames, seed, scale=0.3, missing=0.0):
    """Markers on random combinations of the dataset's bundle clouds, some missing."""
    rng = np.random.default_rng(seed)
    points = index.bundle_points
    weights = rng.dirichlet(np.full(points.shape[0], 0.3), size=n_frames)  # (F, S + 1)
    markers = np.einsum("fs,sjc->fjc", weights, points) + rng.normal(scale=0.01 * scale, size=(n_frames,) + points.shape[1:])
    if missing:
        drop = rng.random(markers.shape[:2]) < missing
        markers[drop] = np.nan
    return markers


# ---------------------------------------------------------------------------------------------
# The oracle
# ---------------------------------------------------------------------------------------------

def test_neighbourhoods_grow_by_rings(small_index):
    index = small_index
    n = index.n_bundles
    zero = local_fit.neighbourhoods(index.neighbour_offsets, index.neighbours, n, 0)
    one = local_fit.neighbourhoods(index.neighbour_offsets, index.neighbours, n, 1)
    two = local_fit.neighbourhoods(index.neighbour_offsets, index.neighbours, n, 2)
    for j in range(n):
        assert zero[j].tolist() == [j]
        direct = set(index.neighbours[index.neighbour_offsets[j]:index.neighbour_offsets[j + 1]].tolist()) | {j}
        assert set(one[j].tolist()) == direct
        assert set(one[j].tolist()) <= set(two[j].tolist())
    assert any(len(two[j]) > len(one[j]) for j in range(n))


def test_exact_markers_pass_through_every_present_marker(small_index):
    index = small_index
    markers = _random_markers(index, 6, seed=1, missing=0.15)
    result = pipeline.solve(index, markers, params=EXACT)
    present = result.present
    gap = np.abs(_on_surface(index, result.vertices) - markers)[present]
    assert gap.max() < 1e-5  # dataset units; the grid is ~4 units across, so < 1e-4 mm at ICT scale
    assert np.isfinite(result.vertices).all()
    assert result.method == "fit" and result.noise_mm == (0.0, 0.0)


def test_a_dataset_shape_is_reproduced_from_its_own_markers_when_the_data_decide(small_index):
    """27 marker coordinates tell the grid's 24 shapes apart: with weak priors the fit is that
    unique combination, everywhere on the mesh, not only at the markers."""
    index = small_index
    weak = pipeline.SolveParams(noise_mm=(0.0, 0.0), global_prior=100.0, local_prior=100.0)
    for shape in (1, 5, 17):
        truth = index.neutral[None] + index.shapes[shape][None]
        result = pipeline.solve(index, index.bundle_points[shape][None], params=weak)
        assert np.abs(result.vertices - truth).max() < 1e-4, shape


def test_noisy_markers_are_missed_by_about_the_noise_and_beat_the_raw_markers(small_index):
    index = small_index
    rng = np.random.default_rng(4)
    n_frames = 60
    t = np.linspace(0.0, 2.0, n_frames)[:, None]
    points = index.bundle_points
    weights = 0.5 + 0.4 * np.sin(2 * np.pi * t * np.array([0.5, 0.8, 0.3])[None])    # (F, 3) smooth motion
    clean = points[0][None] + np.einsum("fs,sjc->fjc", weights, points[[3, 7, 11]] - points[0][None])
    sigma = 0.01  # dataset units
    noisy = clean + rng.normal(scale=sigma, size=clean.shape)
    params = pipeline.SolveParams(noise_mm=(sigma / 0.1, sigma / 0.1), units_per_mm=0.1)
    result = pipeline.solve(index, noisy, params=params, fps=30.0)
    surface = _on_surface(index, result.vertices)
    missed = np.linalg.norm(surface - noisy, axis=2)
    assert np.median(missed) < 4 * sigma
    # The fit, knowing the noise and using time, is closer to the clean markers than the markers are.
    assert np.sqrt(np.mean((surface - clean) ** 2)) < 0.7 * np.sqrt(np.mean((noisy - clean) ** 2))


def _check_downdates(index, masks, added=None, covariance=None):
    """The corrections of sets of markers (missing ones, and with ``added`` filled ones of more
    variance) give the coefficients that the inverses of each set computed afresh give, with the
    noise ``covariance``'s terms off the diagonal if given."""
    model = pipeline.fit_model(index, 2)
    n = index.n_bundles
    rng = np.random.default_rng(2)
    variance = rng.uniform(1e-6, 1e-4, size=(n, 3))
    full = local_fit.fit_operators(model, np.ones(n, dtype=bool), variance, 0.3, 0.1, covariance)
    corrections = local_fit.downdates(model, masks, *full, added)
    operator = np.repeat(np.arange(len(masks)), 2)                        # two frames per set
    displacement = rng.normal(scale=0.05, size=(operator.size, 3 * n))
    beta = local_fit.global_coefficients(full[0], corrections, operator, displacement)
    alpha = local_fit.local_coefficients(model, full[1], corrections, operator, displacement, beta, 0.3)
    rows = model.rows
    for o, mask in enumerate(masks):
        frames = np.flatnonzero(operator == o)
        set_variance = variance if added is None else variance + added[o]
        new_global, new_local = local_fit.fit_operators(model, mask, set_variance, 0.3, 0.1, covariance)
        row_present = np.repeat(mask, 3)
        want_beta = np.where(row_present, displacement[frames], 0.0) @ new_global.T
        np.testing.assert_allclose(beta[frames], want_beta, atol=1e-9 * np.abs(want_beta).max())
        misfit = np.where(row_present, displacement[frames] - 0.3 ** 2 * beta[frames] @ model.gram, 0.0)
        padded = np.concatenate([misfit, np.zeros((frames.size, 1))], axis=1)[:, np.where(rows >= 0, rows, -1)]
        want_alpha = np.einsum("jmn,fjn->fjm", new_local, padded)
        np.testing.assert_allclose(alpha[frames], want_alpha, atol=1e-9 * np.abs(want_alpha).max())
        # Only what the set changes is kept: its lost rows and the filled ones.
        changed_rows = ~row_present if added is None else ~row_present | (added[o].ravel() > 0)
        kept = [corrections.local.part(o, j)[0] for j in range(n)]
        touched = [np.flatnonzero((rows[j] >= 0) & changed_rows[np.where(rows[j] >= 0, rows[j], 0)]) for j in range(n)]
        assert all(np.array_equal(a, b) for a, b in zip(kept, touched))
    return corrections


def _set_cases(index, rng):
    n = index.n_bundles
    neighbours = index.neighbours[index.neighbour_offsets[0]:index.neighbour_offsets[1]]
    cases = [rng.random(n) < 0.2 for _ in range(3)]                      # random sets
    cases.append(np.isin(np.arange(n), [0, neighbours[0]]))               # an adjacent pair
    cases.append(np.isin(np.arange(n), np.concatenate([[0], neighbours])))  # a whole neighbourhood
    cases.append(np.zeros(n, dtype=bool))                                 # none
    return np.array(cases)


def test_downdates_give_the_coefficients_of_a_new_inverse(small_index):
    """Missing markers: every kind of set, against its inverses computed afresh."""
    masks = ~_set_cases(small_index, np.random.default_rng(3))
    corrections = _check_downdates(small_index, masks)
    assert corrections.global_.part(len(masks) - 1, 0)[0].size == 0     # a full set changes nothing


def test_downdates_of_filled_markers_give_the_coefficients_of_their_variance(small_index):
    """Filled markers (in the fit with more variance) beside missing ones, every kind of set: the
    corrections equal the inverses computed afresh with each set's variance."""
    rng = np.random.default_rng(4)
    n = small_index.n_bundles
    filled = _set_cases(small_index, rng)
    missing = np.array([rng.random(n) < 0.1 for _ in filled]) & ~filled
    added = np.where(filled[..., None], rng.uniform(1e-6, 1e-2, size=filled.shape + (3,)), 0.0)
    added[0, :, 1] = 0.0                                                  # a marker filled on some axes only
    corrections = _check_downdates(small_index, ~missing, added)
    # Set 0's global block changes every row of its missing markers and two of each filled one's three.
    assert corrections.global_.part(0, 0)[0].size == 3 * missing[0].sum() + 2 * filled[0].sum()


def _correlated_noise(n_bundles, rng):
    """(3J, 3J) covariance of noise that co-varies along a few directions, and its diagonal (J, 3)."""
    directions = rng.normal(size=(3 * n_bundles, 4))
    covariance = 1e-5 * directions @ directions.T / 4 + np.diag(rng.uniform(1e-6, 1e-5, 3 * n_bundles))
    return covariance, np.diag(covariance).reshape(n_bundles, 3)


def test_fit_operators_use_the_noise_covariance_off_the_diagonal(small_index):
    """With a noise covariance the global inverse is (tg^2 A A^T + R)^-1 with R's diagonal the given
    variance and R's other terms the covariance's, and each local block is the same over its rows;
    with the covariance's diagonal alone it is the diagonal fit, bit for bit."""
    model = pipeline.fit_model(small_index, 2)
    n = small_index.n_bundles
    rng = np.random.default_rng(12)
    covariance, diagonal = _correlated_noise(n, rng)
    variance = diagonal + 1e-6                                             # e.g. the solve's noise floor
    present = np.ones(n, dtype=bool)
    global_inverse, local_inverse = local_fit.fit_operators(model, present, variance, 0.3, 0.1, covariance)
    noise = covariance + np.diag(np.full(3 * n, 1e-6))
    np.testing.assert_allclose(global_inverse @ (0.3 ** 2 * model.gram + noise), np.eye(3 * n), rtol=0, atol=1e-8)
    j = 0
    rows = model.rows[j][model.rows[j] >= 0]
    block = 0.1 ** 2 * model.gram[np.ix_(rows, rows)] + noise[np.ix_(rows, rows)]
    np.testing.assert_allclose(local_inverse[j][:rows.size, :rows.size] @ block, np.eye(rows.size), rtol=0, atol=1e-8)
    plain = local_fit.fit_operators(model, present, variance, 0.3, 0.1)
    diagonal_only = local_fit.fit_operators(model, present, variance, 0.3, 0.1, np.diag(np.diag(covariance)))
    for a, b in zip(plain, diagonal_only):
        np.testing.assert_array_equal(a, b)
    assert not np.allclose(global_inverse, plain[0])


def test_each_local_block_inverts_its_present_rows_and_is_zero_elsewhere(small_index):
    """Every bundle's local inverse, with markers missing inside and outside its neighbourhood: its
    present rows' block times the inverse is the identity there; missing and padded rows are zero.
    One ring: the neighbourhoods differ in size, so some are padded."""
    model = pipeline.fit_model(small_index, 1)
    n = small_index.n_bundles
    rng = np.random.default_rng(21)
    covariance, diagonal = _correlated_noise(n, rng)
    present = rng.random(n) > 0.3
    present[0] = False
    _, local_inverse = local_fit.fit_operators(model, present, diagonal, 0.3, 0.1, covariance)
    row_present = np.repeat(present, 3)
    for j in range(n):
        rows = model.rows[j]
        kept = (rows >= 0) & row_present[np.maximum(rows, 0)]
        r = rows[kept]
        block = 0.1 ** 2 * model.gram[np.ix_(r, r)] + covariance[np.ix_(r, r)]
        np.testing.assert_allclose(local_inverse[j][np.ix_(kept, kept)] @ block, np.eye(r.size), rtol=0, atol=1e-8)
        assert not local_inverse[j][~kept].any() and not local_inverse[j][:, ~kept].any()
    assert (model.rows >= 0).sum(axis=1).min() < model.rows.shape[1], "some neighbourhood is padded"


def test_downdates_hold_with_correlated_noise(small_index):
    """Missing and filled markers under noise that co-varies between markers: the corrections of
    the all-present inverses still equal each set's inverses computed afresh."""
    rng = np.random.default_rng(13)
    n = small_index.n_bundles
    filled = _set_cases(small_index, rng)
    missing = np.array([rng.random(n) < 0.1 for _ in filled]) & ~filled
    added = np.where(filled[..., None], rng.uniform(1e-6, 1e-2, size=filled.shape + (3,)), 0.0)
    _check_downdates(small_index, ~missing, added, covariance=_correlated_noise(n, rng)[0])


def test_blend_bundle_by_bundle_equals_frame_by_frame(small_index, monkeypatch):
    """The blend's two orders of the same sum (many frames: bundle by bundle; few: frame by frame)
    agree to rounding, with every marker stitched and with some left out (bundles with no vertex)."""
    model = pipeline.fit_model(small_index, 2)
    rng = np.random.default_rng(5)
    n_frames = local_fit.BUNDLE_BLEND_MIN_FRAMES + 3
    beta = rng.normal(size=(n_frames, 3 * small_index.n_bundles))
    alpha = np.where(model.rows[None] >= 0, rng.normal(size=(n_frames,) + model.rows.shape), 0.0)
    for mask in (np.ones(small_index.n_bundles, dtype=bool), rng.random(small_index.n_bundles) < 0.7):
        csr = pipeline.present_weights(small_index, mask)
        by_bundle = local_fit.blend_fit(model, beta, alpha, 0.3, 0.1, small_index.neutral, *csr)
        monkeypatch.setattr(local_fit, "BUNDLE_BLEND_MIN_FRAMES", n_frames + 1)
        by_frame = local_fit.blend_fit(model, beta, alpha, 0.3, 0.1, small_index.neutral, *csr)
        monkeypatch.undo()
        assert np.abs(by_bundle - small_index.neutral).max() > 1e-3        # the blend moved the face
        np.testing.assert_allclose(by_bundle, by_frame, rtol=0, atol=1e-12 * np.abs(by_frame).max())


@pytest.mark.parametrize("params", [pipeline.SolveParams(), EXACT, pipeline.SolveParams(method="paper")],
                         ids=["fit", "fit-exact", "paper"])
def test_prepared_frame_solves_compute_nothing_new_and_equal_unprepared_ones(small_index, monkeypatch, params):
    """A session prepares its take's sets of missing markers once; each one-frame solve after it
    computes no inverse and no re-weighting, and gives the face an unprepared solve gives."""
    markers = _random_markers(small_index, 12, seed=21, missing=0.15)
    pipeline.clear_weight_cache(small_index.stitching())
    pipeline.clear_fit_cache()
    unprepared = [pipeline.solve(small_index, markers[f:f + 1], params=params).vertices for f in range(12)]
    pipeline.clear_weight_cache(small_index.stitching())
    pipeline.clear_fit_cache()
    pipeline.prepare_frame_solves(small_index, ~np.isnan(markers).any(axis=2), params=params)

    def refuse(*args, **kwargs):
        raise AssertionError("a prepared set was computed again")

    monkeypatch.setattr(local_fit, "fit_operators", refuse)
    monkeypatch.setattr(StitchingData, "weights_many", refuse)
    monkeypatch.setattr(pipeline, "natural_neighbour_weights", refuse)
    for f in range(12):
        np.testing.assert_array_equal(pipeline.solve(small_index, markers[f:f + 1], params=params).vertices,
                                      unprepared[f])


def test_the_paper_solve_stays_an_option(small_index):
    markers = _random_markers(small_index, 3, seed=3)
    paper = pipeline.solve(small_index, markers, params=pipeline.SolveParams(method="paper"))
    assert paper.method == "paper" and (paper.simplex >= 0).all()
    np.testing.assert_allclose(_on_surface(small_index, paper.vertices), markers, atol=1e-9)


def test_solve_params_refuse_what_is_not_a_setting():
    for bad in (dict(method="blend"), dict(noise_mm=(-1.0, 0.5)), dict(noise_mm=(np.nan, 1.0)), dict(noise_mm=(1.0,)),
                dict(global_prior=0.0), dict(local_prior=np.inf), dict(depth_axis=3), dict(rings=-1)):
        with pytest.raises(ValueError):
            pipeline.SolveParams(**bad)


# ---------------------------------------------------------------------------------------------
# The temporal filter
# ---------------------------------------------------------------------------------------------

def _trajectories(fps, seconds=4.0, n_markers=12, seed=0):
    t = np.arange(int(seconds * fps)) / fps
    rng = np.random.default_rng(seed)
    freq = rng.uniform(0.3, 2.0, size=(1, n_markers, 3))
    return 0.5 * np.sin(2 * np.pi * freq * t[:, None, None] + rng.uniform(0, 6, size=(1, n_markers, 3)))


def test_filter_reduces_noise_and_keeps_gaps():
    truth = _trajectories(30.0)
    rng = np.random.default_rng(1)
    noisy = truth + rng.normal(scale=0.05, size=truth.shape)
    noisy[40:55, 2] = np.nan
    out = temporal.filter_markers(noisy, np.full(3, 0.05 ** 2), 30.0)
    assert np.isnan(out.markers[40:55, 2]).all() and not np.isnan(np.delete(out.markers, 2, axis=1)).any()
    error = np.sqrt(np.nanmean((out.markers - truth) ** 2))
    assert error < 0.6 * 0.05
    assert np.all(out.variance < 0.05 ** 2)


def test_motion_scale_smooths_each_marker_with_that_multiple_of_its_likeliest_density():
    """Scale 1 is the likeliest density; a larger scale smooths with that multiple of it, so the
    result follows the raw markers more closely (less smoothing) and its variance grows."""
    truth = _trajectories(30.0, seed=4)
    noisy = truth + np.random.default_rng(4).normal(scale=0.05, size=truth.shape)
    variance = np.full(3, 0.05 ** 2)
    base = temporal.filter_markers(noisy, variance, 30.0)
    np.testing.assert_array_equal(temporal.filter_markers(noisy, variance, 30.0, motion_scale=1.0).markers,
                                  base.markers)
    loose = temporal.filter_markers(noisy, variance, 30.0, motion_scale=8.0)
    np.testing.assert_allclose(loose.motion, 8.0 * base.motion, rtol=1e-12)
    assert np.abs(loose.markers - noisy).mean() < 0.9 * np.abs(base.markers - noisy).mean()
    assert np.all(loose.variance > base.variance)
    for bad in (0.0, -1.0, np.nan, np.inf):
        with pytest.raises(ValueError, match="motion_scale"):
            temporal.filter_markers(noisy, variance, 30.0, motion_scale=bad)
        with pytest.raises(ValueError, match="motion_scale"):
            pipeline.SolveParams(motion_scale=bad)


@pytest.mark.parametrize("setting, values, seed, gap", [("motion_scale", (1.0, 6.0), 9, False),
                                                        ("mode_weight", (0.0, 1.0), 12, True)])
def test_filter_settings_reach_the_solve_on_every_backend(small_index, warp_device, setting, values, seed, gap):
    """SolveParams.motion_scale and mode_weight change the default solve's surface, the same on numpy
    and Warp (the fit's kernels and the chains are float64 on both: only the order of sums differs, 1e-9)."""
    rng = np.random.default_rng(seed)
    markers = np.repeat(small_index.bundle_points[0][None], 24, axis=0)
    markers = markers + 0.3 * np.sin(np.linspace(0, 6, 24))[:, None, None] * rng.normal(size=markers.shape[1:])
    markers = markers + rng.normal(scale=0.01, size=markers.shape)
    if gap:
        markers[5:9, 2] = np.nan
    results = {}
    for value in values:
        params = pipeline.SolveParams(noise_mm=(0.1, 0.1), **{setting: value})
        results[value] = [pipeline.solve(small_index, markers, backend=b, params=params).vertices
                          for b in ("numpy", f"warp-{warp_device}")]
    assert np.abs(results[values[1]][0] - results[values[0]][0]).max() > 1e-4
    for value, (oracle_vertices, backend_vertices) in results.items():
        assert_backend_vertices(backend_vertices, oracle_vertices)


def _coherent_take(fps=30.0, seconds=3.0, n_markers=30, seed=6):
    """Markers that move together along two shape modes (a fast, large one and a slow, small one),
    with the modes' covariance (3J, 3J) beside them."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * fps)) / fps
    axes = np.linalg.qr(rng.normal(size=(3 * n_markers, 2)))[0]                       # (3J, 2) orthonormal
    amplitude = np.array([4.0, 0.5])
    motion = np.stack([np.sin(2 * np.pi * 2.5 * t) ** 3, np.sin(2 * np.pi * 0.4 * t)], axis=1) * amplitude
    truth = (motion @ axes.T).reshape(t.size, n_markers, 3) + rng.normal(size=(1, n_markers, 3))
    modes = (axes * amplitude ** 2) @ axes.T
    return truth, modes


def test_shape_modes_follow_coherent_fast_motion_with_less_lag_than_each_marker_alone():
    """Thirty markers moving together: in the modes the fast mode's motion is every marker's against
    one marker's noise, so it is smoothed with little lag, and the modes nobody moves are smoothed
    flat. The per-marker filter must trade lag for noise marker by marker."""
    truth, modes = _coherent_take()
    noise = 0.1
    noisy = truth + np.random.default_rng(7).normal(scale=noise, size=truth.shape)
    variance = np.full(3, noise ** 2)
    alone = temporal.filter_markers(noisy, variance, 30.0)
    together = temporal.filter_markers(noisy, variance, 30.0, modes=modes, mode_weight=1.0)
    error = {name: np.sqrt(np.mean((out.markers - truth) ** 2)) for name, out in (("alone", alone), ("modes", together))}
    assert error["modes"] < 0.5 * error["alone"], error
    assert error["alone"] < noise                           # both still filter
    half = temporal.filter_markers(noisy, variance, 30.0, modes=modes, mode_weight=0.5)
    np.testing.assert_allclose(half.markers, 0.5 * (alone.markers + together.markers), rtol=0, atol=1e-12)
    assert np.all(together.variance < alone.variance)


def test_a_mode_weight_of_zero_is_each_marker_alone_and_gaps_stay_gaps():
    truth, modes = _coherent_take(seed=8)
    noisy = truth + np.random.default_rng(8).normal(scale=0.1, size=truth.shape)
    noisy[20:40, 3] = np.nan
    noisy[:, 5] = np.nan                                    # never seen
    variance = np.full(3, 0.1 ** 2)
    alone = temporal.filter_markers(noisy, variance, 30.0)
    zero = temporal.filter_markers(noisy, variance, 30.0, modes=modes, mode_weight=0.0)
    for field in ("markers", "variance", "estimated", "frame_variance"):
        np.testing.assert_array_equal(getattr(zero, field), getattr(alone, field), err_msg=field)
    together = temporal.filter_markers(noisy, variance, 30.0, modes=modes, mode_weight=1.0)
    missing = np.isnan(noisy).any(axis=2)
    assert np.isnan(together.markers[missing]).all() and np.isfinite(together.markers[~missing]).all()
    # The occlusion fill is the same blend as the filtered markers (no switch at a gap's edge), and its
    # variance the marker's own profile in time (growing into the gap) at the blend's level.
    np.testing.assert_array_equal(together.estimated[~missing], together.markers[~missing])
    assert np.isfinite(together.estimated[20:40, 3]).all() and np.isnan(together.estimated[:, 5]).all()
    ratio = together.frame_variance[:, 3] / alone.frame_variance[:, 3]
    np.testing.assert_allclose(ratio, np.broadcast_to(ratio[0], ratio.shape), rtol=1e-12)
    np.testing.assert_allclose(temporal.nan_median(together.frame_variance[~missing[:, 3], 3]), together.variance[3],
                               rtol=1e-12)
    for bad in (-0.1, 1.5, np.nan):
        with pytest.raises(ValueError, match="mode_weight"):
            temporal.filter_markers(noisy, variance, 30.0, modes=modes, mode_weight=bad)
        with pytest.raises(ValueError, match="mode_weight"):
            pipeline.SolveParams(mode_weight=bad)


def test_smoothing_in_modes_turns_with_the_coordinates():
    """Rotating the coordinates and the modes alike rotates the result: the smoother works in the
    modes' own axes, whatever the coordinates they are written in. (The modes' eigenvalues are made
    distinct: within a repeated eigenvalue the axes, and so each axis's density, are a free choice.)"""
    truth, modes = _coherent_take(n_markers=8, seed=9)
    basis = np.linalg.qr(np.random.default_rng(11).normal(size=modes.shape))[0]
    modes = modes + (basis * np.geomspace(1e-3, 1e-1, modes.shape[0])) @ basis.T
    z = (truth + np.random.default_rng(9).normal(scale=0.1, size=truth.shape)).reshape(truth.shape[0], -1)
    turn = np.linalg.qr(np.random.default_rng(10).normal(size=(z.shape[1], z.shape[1])))[0]
    unit = np.full(z.shape[1], 0.01)
    plain, plain_var, plain_cov = temporal.smooth_in_modes(z, unit, modes, 1 / 30)
    turned, _, turned_cov = temporal.smooth_in_modes(z @ turn, unit, turn.T @ modes @ turn, 1 / 30)
    np.testing.assert_allclose(turned, plain @ turn, rtol=0, atol=1e-9)
    assert np.all(plain_var > 0) and np.all(plain_var < 0.01)
    # The covariance turns with them too, and is a covariance (symmetric, no negative variance).
    np.testing.assert_allclose(turned_cov, turn.T @ plain_cov @ turn, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(plain_cov, plain_cov.T)
    assert np.linalg.eigvalsh(plain_cov).min() > -1e-12


def test_smoothing_in_modes_is_the_same_in_any_basis_of_the_null_space(monkeypatch):
    """The shapes' null space at the markers (here modes of rank 2: 3J - 2 zero eigenvalues) has no
    basis of its own, and LAPACK's pick changes with its thread count. Its modes share one density,
    so another orthonormal basis of it gives the same result; with each mode's own likeliest density
    (what the data below make differ between the two bases) it would not."""
    truth, modes = _coherent_take(n_markers=8, seed=21)
    rng = np.random.default_rng(21)
    n_frames, n_columns = truth.shape[0], modes.shape[0]
    # Slow motion outside the modes too (a face the dataset does not hold exactly).
    values, vectors = np.linalg.eigh(modes)
    unmoved = vectors[:, values < temporal.NULL_MODE_RTOL * values.max()]
    outside = unmoved @ rng.normal(size=unmoved.shape[1])
    drift = np.outer(np.sin(2 * np.pi * 0.3 * np.arange(n_frames) / 30), outside)
    z = truth.reshape(n_frames, -1) + 0.2 * drift + rng.normal(scale=0.1, size=(n_frames, n_columns))
    unit = np.full(n_columns, 0.01)
    axes, null = temporal.whitened_axes(modes, temporal.mode_scale(unit))
    assert null.sum() == n_columns - 2
    turned_axes = axes.copy()
    turned_axes[:, null] = axes[:, null] @ np.linalg.qr(rng.normal(size=(null.sum(), null.sum())))[0]

    def own_densities(basis):
        coordinates = (z / np.sqrt(unit)[None]) @ basis
        grid = temporal.MODE_MOTION_GRID
        log_likelihood = temporal.chain_log_likelihood(coordinates, np.ones(n_columns), np.repeat(grid, n_columns),
                                                       1 / 30)
        return grid[log_likelihood.reshape(grid.size, n_columns).argmax(axis=0)][null]
    assert not np.array_equal(np.sort(own_densities(axes)), np.sort(own_densities(turned_axes)))

    plain = temporal.smooth_in_modes(z, unit, modes, 1 / 30)
    monkeypatch.setattr(temporal, "whitened_axes", lambda *_: (turned_axes, null))
    turned = temporal.smooth_in_modes(z, unit, modes, 1 / 30)
    for a, b in zip(plain, turned):
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-9 * np.abs(a).max())


def test_the_modes_axes_are_kept_per_noise_and_die_with_their_modes(monkeypatch):
    """A second take with the same modes and noise reuses the eigendecomposition (bit-identical
    result); another noise, or modes equal in value but another array, decompose anew."""
    truth, modes = _coherent_take(n_markers=8, seed=15)
    z = (truth + np.random.default_rng(15).normal(scale=0.1, size=truth.shape)).reshape(truth.shape[0], -1)
    unit = np.full(z.shape[1], 0.01)
    calls = []
    eigh = np.linalg.eigh
    monkeypatch.setattr(temporal.np.linalg, "eigh", lambda a: calls.append(1) or eigh(a))
    first = temporal.smooth_in_modes(z, unit, modes, 1 / 30)
    again = temporal.smooth_in_modes(z, unit, modes, 1 / 30)
    assert len(calls) == 1
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a, b)
    temporal.smooth_in_modes(z, 2 * unit, modes, 1 / 30)
    assert len(calls) == 2
    other = modes.copy()
    temporal.smooth_in_modes(z, unit, other, 1 / 30)
    assert len(calls) == 3
    key = (id(other), other.shape, np.sqrt(unit).tobytes())
    assert key in temporal._AXES_CACHE
    del other
    assert key not in temporal._AXES_CACHE


def test_filtered_markers_say_how_their_errors_co_vary_along_the_modes():
    """The filter's covariance: its diagonal is the variance the fit uses, off it the mode weight
    times the modes' own covariance; the modes smooth the slow, small mode far harder than the
    fast one, so the error left along the slow mode is the smaller. Without modes there is none."""
    truth, modes = _coherent_take(seed=14)
    noisy = truth + np.random.default_rng(14).normal(scale=0.1, size=truth.shape)
    noisy[30:45, 2] = np.nan
    variance = np.full(3, 0.1 ** 2)
    assert temporal.filter_markers(noisy, variance, 30.0).covariance is None
    assert temporal.filter_markers(noisy, variance, 30.0, modes=modes, mode_weight=0.0).covariance is None
    half = temporal.filter_markers(noisy, variance, 30.0, modes=modes, mode_weight=0.5)
    together = temporal.filter_markers(noisy, variance, 30.0, modes=modes, mode_weight=1.0)
    np.testing.assert_array_equal(np.diag(half.covariance), half.variance.ravel())
    off = ~np.eye(modes.shape[0], dtype=bool)
    np.testing.assert_allclose(half.covariance[off], 0.5 * together.covariance[off], rtol=1e-12, atol=0)
    axes = np.linalg.eigh(modes)[1][:, -2:]                               # the slow mode, then the fast one
    along = np.diag(axes.T @ together.covariance @ axes)
    assert along[0] < 0.5 * along[1], along


def test_filter_settings_hold_at_any_frame_rate():
    """The same motion sampled at 30 and 120 Hz picks the same motion density (a setting in seconds)."""
    picked = []
    for fps in (30.0, 120.0):
        truth = _trajectories(fps, seed=5)
        noisy = truth + np.random.default_rng(2).normal(scale=0.02, size=truth.shape)
        picked.append(temporal.filter_markers(noisy, np.full(3, 0.02 ** 2), fps).motion)
    assert np.all(np.abs(np.log10(picked[0]) - np.log10(picked[1])) <= 0.5 + 1e-9)


def test_noise_is_estimated_from_the_take():
    truth = _trajectories(30.0, seconds=6.0, n_markers=20, seed=3)
    rng = np.random.default_rng(3)
    noisy = truth.copy()
    noisy[..., :2] += rng.normal(scale=0.03, size=noisy[..., :2].shape)   # 0.3 mm across (cm data)
    noisy[..., 2] += rng.normal(scale=0.07, size=noisy[..., 2].shape)     # 0.7 mm along depth
    across, depth = temporal.estimate_noise(noisy, 30.0, units_per_mm=0.1, depth_axis=2)
    assert 0.2 <= across <= 0.4 and 0.5 <= depth <= 1.0


def test_smoother_equals_the_kalman_recursion_it_writes_out():
    """The per-component 2x2 algebra against the matrix form of the same filter and smoother."""
    rng = np.random.default_rng(6)
    z = np.cumsum(rng.normal(size=(25, 4)), axis=0)
    z[5:8, 1] = np.nan
    r, q, dt = np.array([0.5, 1.0, 2.0, 0.1]), np.array([1.0, 10.0, 0.1, 3.0]), 0.1
    got, got_var, got_ll = temporal.smooth_chains(z, r, q, dt)
    A = np.array([[1.0, dt], [0.0, 1.0]])
    for c in range(z.shape[1]):
        Q = q[c] * np.array([[dt ** 3 / 3, dt ** 2 / 2], [dt ** 2 / 2, dt]])
        first = np.flatnonzero(~np.isnan(z[:, c]))[0]
        x, P = np.array([z[first, c], 0.0]), np.diag([1e4 * r.max() + 1.0, 1e6])
        xs, Ps, xp, Pp, ll, seen = [], [], [], [], 0.0, False
        for f in range(z.shape[0]):
            if f:
                x, P = A @ x, A @ P @ A.T + Q
            xp.append(x), Pp.append(P)
            if not np.isnan(z[f, c]):
                s = P[0, 0] + r[c]
                k = P[:, 0] / s
                innov = z[f, c] - x[0]
                if seen:
                    ll -= 0.5 * (np.log(2 * np.pi * s) + innov ** 2 / s)
                x, P, seen = x + k * innov, P - np.outer(k, P[0]), True
            xs.append(x), Ps.append(P)
        sx, sP = [xs[-1]], [Ps[-1]]
        for f in range(z.shape[0] - 2, -1, -1):
            G = Ps[f] @ A.T @ np.linalg.inv(Pp[f + 1])
            sx.insert(0, xs[f] + G @ (sx[0] - xp[f + 1]))
            sP.insert(0, Ps[f] + G @ (sP[0] - Pp[f + 1]) @ G.T)
        np.testing.assert_allclose(got[:, c], [v[0] for v in sx], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(got_var[:, c], [p[0, 0] for p in sP], rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(got_ll[c], ll, rtol=1e-9)


# ---------------------------------------------------------------------------------------------
# Kernels against the oracle
# ---------------------------------------------------------------------------------------------

def _stage_inputs(index, markers, variance, priors=(0.3, 0.1), filled=0.1, seed=0):
    """The fit stages' inputs as the solve builds them: the all-present inverses and each set's
    corrections, a ``filled`` fraction of the present markers given more variance (as occlusions
    the temporal filter fills are)."""
    model = pipeline.fit_model(index, 2)
    present = ~np.isnan(markers).any(axis=2)
    rng = np.random.default_rng(seed)
    added = np.where((present & (rng.random(present.shape) < filled))[..., None],
                     rng.uniform(0.1, 10.0, size=markers.shape) * variance.mean(), 0.0)
    keys = np.concatenate([present, added.reshape(present.shape[0], -1)], axis=1)
    sets, operator = np.unique(keys, axis=0, return_inverse=True)
    masks = sets[:, :index.n_bundles] > 0
    full_global, full_local = local_fit.fit_operators(model, np.ones(index.n_bundles, dtype=bool), variance, *priors)
    corrections = local_fit.downdates(model, masks, full_global, full_local,
                                      sets[:, index.n_bundles:].reshape(-1, index.n_bundles, 3))
    displacement = np.where(present[..., None], markers - model.rest[None], 0.0).reshape(markers.shape[0], -1)
    return model, masks, operator.ravel(), full_global, full_local, corrections, displacement


def _check_stage_parity(index, markers, variance, warp_device):
    oracle = get_backend("numpy")
    warp = get_backend(f"warp-{warp_device}")
    model, masks, operator, full_global, full_local, corrections, disp = _stage_inputs(index, markers, variance)
    assert corrections.local.positions.size and corrections.global_.positions.size  # the corrections are read
    assert corrections.global_.positions.size > (~corrections.row_present).sum()     # filled rows among them
    # Each backend's stages chained on its own arrays, as solve_fit chains them (Warp's stay on the device).
    rows = warp.upload_fit_rows(disp)
    beta = oracle.global_coefficients(full_global, corrections, operator, oracle.upload_fit_rows(disp))
    beta_w = warp.global_coefficients(full_global, corrections, operator, rows)
    np.testing.assert_allclose(warp.to_host(beta_w), beta, rtol=1e-9, atol=1e-9 * np.abs(beta).max())
    alpha = oracle.local_coefficients(model, full_local, corrections, operator, disp, beta, 0.3)
    alpha_w = warp.local_coefficients(model, full_local, corrections, operator, rows, beta_w, 0.3)
    np.testing.assert_allclose(warp.to_host(alpha_w), alpha, rtol=1e-9, atol=1e-9 * np.abs(alpha).max())
    for m, mask in enumerate(masks):
        frames = np.flatnonzero(operator == m)
        csr = pipeline.present_weights(index, mask)
        want = oracle.blend_fit(model, beta, alpha, frames, 0.3, 0.1, index.neutral, *csr)
        meshes = warp.blend_fit(model, beta_w, alpha_w, frames, 0.3, 0.1, index.neutral, *csr)
        got = warp.to_host(meshes)
        assert got.shape == want.shape == (frames.size, index.n_vertices, 3)
        err = np.abs(got - want).max()
        assert err < 1e-9, f"blend differs by {err:.3g} (frames {frames.tolist()})"
        # The bundle residual, on the device from the meshes before they come down, is the oracle's
        # on the meshes as they come down (float32 on Warp): the same float64 sums of the same values.
        residual = warp.to_host(warp.bundle_residual(meshes, index.bundle_triangles, index.bundle_barycentric,
                                                     markers[frames]))
        on_host = local_fit.bundle_residual(warp.to_host(meshes, np.empty(want.shape, dtype=warp.vertex_dtype)),
                                            index.bundle_triangles, index.bundle_barycentric, markers[frames])
        np.testing.assert_allclose(residual, on_host, rtol=0, atol=1e-12)
        missing = np.isnan(markers[frames]).any(axis=2)
        assert np.all(residual[missing] == 0.0) and np.abs(residual[~missing]).max() > 0


def test_local_inverse_kernel_matches_the_oracle_on_seeded_blocks(warp_device, check_local_inverses):
    """Seeded random neighbourhoods of different sizes (so most blocks are padded), shapes and a
    noise that co-varies between markers."""
    rng = np.random.default_rng(31)
    n, n_shapes = 12, 20
    design = rng.normal(size=(3 * n, n_shapes))
    members = [np.unique(np.concatenate([[j], rng.choice(n, rng.integers(0, 6), replace=False)])) for j in range(n)]
    width = 3 * max(m.size for m in members)
    rows = np.full((n, width), -1, dtype=np.int64)
    for j, m in enumerate(members):
        rows[j, :3 * m.size] = local_fit.bundle_rows(m)
    model = local_fit.FitModel(rest=np.zeros((n, 3)), gram=design @ design.T, cross=np.zeros((4, 3, 3 * n)), rows=rows)
    assert (rows < 0).any(axis=1).mean() > 0.5, "most blocks padded"
    covariance, diagonal = _correlated_noise(n, rng)
    check_local_inverses(model, diagonal + 1e-4, warp_device, covariance)
    check_local_inverses(model, rng.uniform(1e-4, 1e-2, size=(n, 3)), warp_device)


def test_the_packed_sweep_lists_each_upper_triangle_entry_once(warp_device):
    """The packed sweep's entry list: every block's upper triangle (i <= j < its size) exactly once,
    decoded by the kernel's own function, the larger blocks first so that the blocks still pivoting
    at k are the first ``active[k]`` entries."""
    import warp as wp

    from lgi_gpu.kernels import local_fit as kernels

    @wp.kernel
    def decode(entry_block: wp.array(dtype=wp.int32), block_start: wp.array(dtype=wp.int32),
               out: wp.array2d(dtype=wp.int32)):
        e = wp.tid()
        b = entry_block[e]
        ij = kernels._triangle_entry(e - block_start[b])
        out[e, 0] = b
        out[e, 1] = ij[0]
        out[e, 2] = ij[1]

    sizes = np.array([3, 0, 450, 7, 1, 7, 198])
    width = 450
    entry_block, block_start, active = kernels.triangle_entries(sizes, width)
    device = wp.get_device(warp_device)
    out = wp.zeros((entry_block.size, 3), dtype=wp.int32, device=device)
    wp.launch(decode, dim=entry_block.size, inputs=[wp.array(entry_block, dtype=wp.int32, device=device),
                                                    wp.array(block_start, dtype=wp.int32, device=device)],
              outputs=[out], device=device)
    got = {tuple(row) for row in out.numpy()}
    want = {(b, i, j) for b, n in enumerate(sizes) for j in range(n) for i in range(j + 1)}
    assert len(got) == entry_block.size == len(want) and got == want
    decoded = out.numpy()
    for k in (0, 2, 3, 6, 7, 197, 198, 449):
        pivoting = sizes[decoded[:, 0]] > k
        assert active[k] == pivoting.sum() and pivoting[:active[k]].all(), k
    with pytest.raises(ValueError, match="within 0..4"):
        kernels.triangle_entries(np.array([5]), 4)


def test_local_inverses_of_one_shape_share_a_graph_not_a_result(small_index, warp_device):
    """The sweep of one block shape is one captured graph over a workspace of its own, replayed per
    call: each call's result is its own (a later call does not overwrite an earlier one), and the
    blocks come out exactly symmetric (the update c_i c_j / p is)."""
    import warp as wp

    from lgi_gpu.kernels import local_fit as kernels
    from lgi_gpu.kernels.stages import WarpStages

    model = pipeline.fit_model(small_index, 1)
    arrays = WarpStages(warp_device)._fit_arrays(model)
    rng = np.random.default_rng(33)
    results, wants = [], []
    for _ in range(3):
        variance = rng.uniform(1e-4, 1e-2, size=(small_index.n_bundles, 3))
        noise = wp.array(local_fit.noise_matrix(variance), dtype=wp.float64, device=wp.get_device(warp_device))
        results.append(kernels.block_inverses(arrays["gram"], noise, arrays["rows"], (model.rows >= 0).sum(axis=1),
                                               0.1))
        wants.append(local_fit.fit_operators(model, np.ones(model.n_bundles, dtype=bool), variance, 0.3, 0.1)[1])
    for got, want in zip(results, wants):
        got = got.numpy()
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-10 * np.abs(want).max())
        np.testing.assert_array_equal(got, np.transpose(got, (0, 2, 1)))
    assert len({r.ptr for r in results}) == 3


def test_local_inverse_kernel_matches_the_oracle_on_the_test_face(small_index, warp_device, check_local_inverses):
    covariance, diagonal = _correlated_noise(small_index.n_bundles, np.random.default_rng(32))
    one_ring = pipeline.fit_model(small_index, 1)
    assert (one_ring.rows < 0).any(), "some neighbourhood is padded"
    check_local_inverses(one_ring, diagonal, warp_device, covariance)
    check_local_inverses(pipeline.fit_model(small_index, 2), diagonal, warp_device)


def test_the_fit_operators_stage_is_the_oracles_on_every_backend(small_index, warp_device, inverse_tolerance):
    """The stage as the solve calls it: both inverses the oracle's to rounding (conftest's
    check_local_inverses; on warp-cpu the host's LAPACK computes them, so they are equal), brought
    to the host by ``np.asarray`` wherever the backend keeps them."""
    model = pipeline.fit_model(small_index, 2)
    covariance, diagonal = _correlated_noise(small_index.n_bundles, np.random.default_rng(33))
    want = local_fit.fit_operators(model, np.ones(small_index.n_bundles, dtype=bool), diagonal, 0.3, 0.1, covariance)
    got = get_backend(f"warp-{warp_device}").fit_operators(model, diagonal, 0.3, 0.1, covariance)
    global_inverse, local = np.asarray(got[0]), np.asarray(got[1])
    assert global_inverse.shape == want[0].shape and local.shape == want[1].shape
    if warp_device == "cpu":
        np.testing.assert_array_equal(global_inverse, want[0])
    tolerance = inverse_tolerance(0.3 ** 2 * model.gram + local_fit.noise_matrix(diagonal, covariance))
    np.testing.assert_allclose(global_inverse, want[0], rtol=0, atol=tolerance * np.abs(want[0]).max())
    np.testing.assert_allclose(local, want[1], rtol=0, atol=1e-10 * np.abs(want[1]).max())  # as check_local_inverses


def test_fit_kernels_match_the_oracle_on_seeded_inputs(small_index, warp_device):
    rng = np.random.default_rng(8)
    markers = _random_markers(small_index, 7, seed=8, missing=0.2)
    variance = rng.uniform(1e-6, 1e-3, size=(small_index.n_bundles, 3))
    _check_stage_parity(small_index, markers, variance, warp_device)


@pytest.mark.parametrize("blend_shape, patch_tiles", [((4, 4), None), ((3, 5), None), ((4, 4), 2)])
def test_tiled_blend_matches_the_oracle(small_index, warp_device, blend_shape, patch_tiles, check_tiled_blend):
    """The blend from FRAME_TILE frames on, seeded coefficients on the test face, three thread shapes
    and the patches all at once or two tiles at a time (a large face's); see ``check_tiled_blend``."""
    assert small_index.n_vertices % blend_shape[0]   # the last vertex group is partial
    check_tiled_blend(small_index, warp_device, blend_shape, patch_tiles)


def test_fit_kernels_match_the_oracle_on_another_dataset(factories, warp_device):
    dataset = factories.grid_dataset(n=11, n_shapes=30, seed=5)
    layout = factories.grid_layout(n=11, step=3)
    index = pipeline.build_index(dataset, layout, log=None)
    markers = _random_markers(index, 5, seed=9, missing=0.1)
    _check_stage_parity(index, markers, np.full((index.n_bundles, 3), 1e-6), warp_device)


def test_whole_fit_solve_matches_the_oracle(small_index, warp_device):
    markers = _random_markers(small_index, 12, seed=10, missing=0.1)
    params = pipeline.SolveParams(noise_mm=(0.2, 0.4))
    want = pipeline.solve(small_index, markers, params=params)
    assert np.isfinite(want.fitted_markers[~want.present]).any()          # occlusions filled: those sets too
    got = pipeline.solve(small_index, markers, params=params, backend=f"warp-{warp_device}")
    assert_backend_vertices(got.vertices, want.vertices)
    # The residual, measured as each chunk of meshes lands, is each present marker's miss on the result.
    for result in (want, got):
        surface = np.einsum("fjkc,jk->fjc", result.vertices[:, small_index.bundle_triangles].astype(np.float64),
                            small_index.bundle_barycentric)
        np.testing.assert_allclose(result.residual, np.where(result.present[..., None], markers - surface, 0.0),
                                   rtol=0, atol=1e-12)


@pytest.mark.parametrize("where", ["device", "host"])
def test_device_resident_inverses_give_the_hosts_corrections(warp_device, where, monkeypatch):
    """The corrections of sets invert a few entries of the all-present inverses: done where a
    backend keeps them (large blocks), they are the host's to rounding (the sweep against LAPACK's
    LU: 1e-10 of the largest, as the local inverses), and the positions and offsets are the same.
    Small blocks whose sets change many positions (the global inverse) come down once and are
    corrected on the host, equal to it."""
    import warp as wp

    from lgi_gpu.kernels.stages import DeviceInverses, DevicePacked

    monkeypatch.setattr(DeviceInverses, "HOST_CORRECTIONS_BYTES", -1 if where == "device" else 1 << 30)
    monkeypatch.setattr(DeviceInverses, "HOST_SWEEP_WIDTH", 64 if where == "device" else 0)

    rng = np.random.default_rng(34)
    n_blocks, width, n_rows = 6, 9, 15
    factors = rng.normal(size=(n_blocks, width, width))
    inverses = factors @ factors.transpose(0, 2, 1) + np.eye(width)          # SPD, as the fit's are
    rows = np.stack([rng.choice(n_rows, width, replace=False) for _ in range(n_blocks)])
    rows[:, -2:] = -1                                                        # padded at the end
    device_inverses = DeviceInverses(wp.array(inverses, dtype=wp.float64, device=wp.get_device(warp_device)))
    blocks = rng.integers(0, n_blocks, 9)
    sizes = rng.integers(1, 6, blocks.size)       # blocks of several sizes in one call (padded on the device)
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    positions = np.concatenate([np.sort(rng.choice(width - 2, k, replace=False)) for k in sizes])
    release = np.where(rng.random(positions.shape) < 0.5, 0.0, rng.uniform(0.5, 5.0, positions.shape))
    want = local_fit.changed_block_inverses(inverses, blocks, positions, release, offsets)
    got = local_fit.changed_block_inverses(device_inverses, blocks, positions, release, offsets)
    assert np.shape(got) == want.shape == ((sizes ** 2).sum(),)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-10 * np.abs(want).max())
    first = inverses[blocks[0]][np.ix_(positions[:sizes[0]], positions[:sizes[0]])]
    np.testing.assert_allclose(want[:sizes[0] ** 2].reshape(sizes[0], sizes[0]),
                               np.linalg.inv(first + np.diag(release[:sizes[0]])), rtol=1e-12)
    row_present = rng.random((4, n_rows)) > 0.3
    added = np.where(row_present & (rng.random((4, n_rows)) < 0.3), rng.uniform(0.1, 1.0, (4, n_rows)), 0.0)
    got = local_fit.block_corrections(device_inverses, rows, row_present, added)
    want = local_fit.block_corrections(inverses, rows, row_present, added)
    assert want.positions.size and np.unique(np.diff(want.offsets)).size > 2, "blocks change 0, 1, 2, ... positions"
    for field in ("offsets", "positions", "schur_offsets"):
        np.testing.assert_array_equal(getattr(got, field), getattr(want, field), err_msg=field)
    np.testing.assert_allclose(got.schur, want.schur, rtol=0, atol=1e-10 * np.abs(want.schur).max())
    if where == "device":
        assert device_inverses._host is None, "only the corrections came to the host"
        assert isinstance(got.schur, DevicePacked), "S stays on the device, for its stages"
    else:
        np.testing.assert_array_equal(got.schur, want.schur)


@pytest.mark.parametrize("n_frames", [21, 1], ids=["tiles of frames", "one frame"])
def test_fit_kernels_on_a_run_of_frames_and_on_one_match_the_oracle(small_index, warp_device, n_frames):
    """Every marker present, no filter: one set whose frames the block products and the blend take
    FRAME_TILE at a time (21: two whole tiles and a partial one), or a thread a frame (one frame)."""
    from lgi_gpu.kernels.local_fit import FRAME_TILE

    assert n_frames == 1 or (n_frames > 2 * FRAME_TILE and n_frames % FRAME_TILE)
    markers = _random_markers(small_index, n_frames, seed=13)
    params = pipeline.SolveParams(noise_mm=(0.2, 0.4), temporal_filter=False)
    want = pipeline.solve(small_index, markers, params=params)
    got = pipeline.solve(small_index, markers, params=params, backend=f"warp-{warp_device}")
    assert got.vertices.dtype == np.float32 and want.vertices.dtype == np.float64
    assert_backend_vertices(got.vertices, want.vertices)


def test_filter_kernels_match_the_oracle(warp_device, monkeypatch):
    rng = np.random.default_rng(11)
    z = np.cumsum(rng.normal(scale=0.1, size=(40, 30)), axis=0)
    z[rng.random(z.shape) < 0.1] = np.nan
    z[:3, 4] = np.nan                                         # a chain that starts late
    r = rng.uniform(1e-4, 1e-2, size=30)
    q = 10.0 ** rng.uniform(-1, 4, size=30)
    oracle, warp = get_backend("numpy"), get_backend(f"warp-{warp_device}")
    want = oracle.smooth_chains(z, r, q, 1 / 30)
    got = warp.smooth_chains(z, r, q, 1 / 30)
    for a, b, what in zip(got, want, ("smoothed", "variance", "log-likelihood")):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12, err_msg=what)
    np.testing.assert_allclose(warp.chain_log_likelihood(z, r, q, 1 / 30), want[2], rtol=1e-9)
    # Three candidate densities of every column at once (chain i observes column i mod 30): each
    # candidate's log-likelihoods are those of its own chains, on both sides.
    grid = np.concatenate([q, 10 * q, 0.1 * q])
    each = [oracle.smooth_chains(z, r, candidate, 1 / 30)[2] for candidate in (q, 10 * q, 0.1 * q)]
    np.testing.assert_allclose(oracle.chain_log_likelihood(z, r, grid, 1 / 30), np.concatenate(each), rtol=1e-12)
    np.testing.assert_allclose(warp.chain_log_likelihood(z, r, grid, 1 / 30), np.concatenate(each), rtol=1e-9)
    # A variance per chain (candidate noises as well as densities), all from the largest's vague start.
    per_chain = np.concatenate([r, 4 * r, 0.25 * r])
    vague = temporal.start_variance(per_chain)
    each = [temporal._forward(z, variance, candidate, 1 / 30, store=False, vague=vague)[0]
            for variance, candidate in ((r, q), (4 * r, 10 * q), (0.25 * r, 0.1 * q))]
    np.testing.assert_allclose(oracle.chain_log_likelihood(z, per_chain, grid, 1 / 30), np.concatenate(each),
                               rtol=1e-12)
    np.testing.assert_allclose(warp.chain_log_likelihood(z, per_chain, grid, 1 / 30), np.concatenate(each), rtol=1e-9)
    # The oracle tiles the observations for a group of candidates at a time: any grouping, the same values.
    whole = oracle.chain_log_likelihood(z, per_chain, grid, 1 / 30)
    monkeypatch.setattr(temporal, "CHAIN_GROUP_VALUES", z.size + 1)
    np.testing.assert_array_equal(oracle.chain_log_likelihood(z, per_chain, grid, 1 / 30), whole)


def test_smoothing_in_modes_on_warp_matches_the_oracle(warp_device):
    """The modes' stage on the device (the turn into the modes, their chains, median and the turn
    back there): the oracle's results within the chains' tolerance (test_filter_kernels_match_the_oracle),
    the covariance too; each mode chooses the same density (the likelihoods agree to 1e-9)."""
    truth, modes = _coherent_take(n_markers=8, seed=21)
    z = (truth + np.random.default_rng(21).normal(scale=0.1, size=truth.shape)).reshape(truth.shape[0], -1)
    variance = np.random.default_rng(22).uniform(0.005, 0.02, size=z.shape[1])
    warp = get_backend(f"warp-{warp_device}")
    for motion_scale in (1.0, 3.0):
        want = temporal.smooth_in_modes(z, variance, modes, 1 / 30, motion_scale)
        got = warp.smooth_in_modes(z, variance, modes, 1 / 30, motion_scale)
        for a, b, what in zip(got, want, ("smoothed", "variance", "covariance")):
            assert a.shape == b.shape, what
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12 * np.abs(b).max(), err_msg=what)
    # The oracle's filter with the device running its chains (the modes' turns and medians on the host).
    markers = z.reshape(truth.shape)
    want = temporal.filter_markers(markers, variance.reshape(-1, 3), 30.0, modes=modes, mode_weight=0.7)
    got = temporal.filter_markers(markers, variance.reshape(-1, 3), 30.0, modes=modes, mode_weight=0.7, chains=warp)
    for field in ("markers", "variance", "estimated", "frame_variance", "typical_variance", "covariance"):
        np.testing.assert_allclose(getattr(got, field), getattr(want, field), rtol=1e-9,
                                   atol=1e-12 * np.abs(getattr(want, field)).max(), err_msg=field)


@pytest.mark.parametrize("case", ["gaps", "no gaps", "no modes", "long take"])
def test_filter_stage_on_warp_matches_the_oracle(warp_device, case, monkeypatch, check_filter_stage):
    """The filter as a backend stage, the take on the device from the chains to the medians over
    present frames: every field of the oracle's result within the chains' tolerance, on a take with
    occlusions and a marker never seen, without gaps, without modes, and one longer than the
    device's medians count (its columns come down to the host's sort, here forced)."""
    from lgi_gpu.kernels import stages as kernel_stages

    truth, modes = _coherent_take(n_markers=8, seed=23)
    rng = np.random.default_rng(23)
    markers = truth + rng.normal(scale=0.05, size=truth.shape)
    if case in ("gaps", "no modes", "long take"):
        markers[rng.random(markers.shape[:2]) < 0.05] = np.nan
        markers[10:25, 2] = np.nan                  # an occlusion
        markers[:, 5] = np.nan                      # a marker never seen
        markers[3, 1, 0] = np.nan                   # one coordinate of a sample
    if case == "long take":
        monkeypatch.setattr(kernel_stages, "MEDIAN_ON_DEVICE_FRAMES", 10)
        monkeypatch.setattr(kernel_stages, "MEDIAN_ON_CPU_FRAMES", 10)
    noise = np.tile(np.array([0.05, 0.05, 0.1]) ** 2, (markers.shape[1], 1))
    use_modes = None if case == "no modes" else modes
    check_filter_stage(markers, noise, warp_device, use_modes, motion_scale=1.5, mode_weight=0.7)


@pytest.mark.parametrize("n_frames", [1, 2, 7, 40])
def test_column_median_kernel_is_the_oracles(warp_device, n_frames):
    """Each column's two middle order statistics by counting (ties included: repeated values, a
    constant column), their mean the oracle's median exactly."""
    import warp as wp

    from lgi_gpu.kernels import temporal as kernels

    rng = np.random.default_rng(n_frames)
    values = rng.normal(size=(n_frames, 9))
    values[:, 3] = np.round(values[:, 3])          # ties
    values[:, 4] = 2.5                             # a constant column
    low, high = kernels.column_median(wp.array(values, dtype=wp.float64, device=wp.get_device(warp_device)))
    np.testing.assert_array_equal((low.numpy() + high.numpy()) / 2, temporal.nan_median(values))
    np.testing.assert_array_equal((low.numpy() + high.numpy()) / 2, np.median(values, axis=0))


# ---------------------------------------------------------------------------------------------
# Through the command line
# ---------------------------------------------------------------------------------------------

def test_lgi_solve_runs_the_default_and_the_paper_solve(small_index, tmp_path, run_lgi):
    from lgi_gpu.core.index import save_index
    from lgi_gpu.io.markers import write_markers

    index_path = save_index(small_index, tmp_path / "index.npz")
    markers = _random_markers(small_index, 40, seed=12, missing=0.05)
    take = tmp_path / "take.npz"
    write_markers(take, markers, [str(n) for n in small_index.bundle_names])

    code, out, err = run_lgi(["solve", "--index", index_path, "--markers", take, "--out", tmp_path / "fit.npz",
                              "--noise-mm", "0,0", "--quiet"])
    assert code == 0, err
    assert "fit solve" in out and "bundle residual p95 0.00 mm" in out
    with np.load(tmp_path / "fit.npz", allow_pickle=False) as data:
        assert str(data["method"]) == "fit" and data["noise_mm"].tolist() == [0.0, 0.0]
        assert data["fitted_markers"].shape == markers.shape
        vertices = data["vertices"].astype(np.float64)
    present = ~np.isnan(markers).any(axis=2)
    assert np.abs(_on_surface(small_index, vertices) - markers)[present].max() < 1e-5

    code, out, err = run_lgi(["solve", "--index", index_path, "--markers", take, "--out", tmp_path / "paper.npz",
                              "--method", "paper", "--quiet"])
    assert code == 0, err
    assert "paper solve" in out and "inside a tet" in out
    with np.load(tmp_path / "paper.npz", allow_pickle=False) as data:
        assert str(data["method"]) == "paper" and (data["simplex"][present] >= 0).all()


def test_lgi_solve_fills_occlusions_unless_told_not_to(small_index, tmp_path, run_lgi):
    from lgi_gpu.core.index import save_index
    from lgi_gpu.io.markers import write_markers

    index_path = save_index(small_index, tmp_path / "index.npz")
    markers = _smooth_take(small_index, 40, 30.0, seed=3)
    markers[10:20, 1] = np.nan
    take = tmp_path / "take.npz"
    write_markers(take, markers, [str(n) for n in small_index.bundle_names])
    fitted = {}
    for flags in ([], ["--no-gap-estimates"]):
        out = tmp_path / f"fit{len(flags)}.npz"
        code, _, err = run_lgi(["solve", "--index", index_path, "--markers", take, "--out", out,
                                "--noise-mm", "0.2,0.2", "--quiet", *flags])
        assert code == 0, err
        with np.load(out, allow_pickle=False) as data:
            assert not data["present"][10:20, 1].any()
            fitted[len(flags)] = data["fitted_markers"][10:20, 1]
    assert np.isfinite(fitted[0]).all() and np.isnan(fitted[1]).all()


@pytest.mark.parametrize("option", [("--mode-weight", "1.5"), ("--mode-weight", "-0.2"), ("--motion-scale", "0")])
def test_lgi_solve_refuses_a_filter_setting_out_of_range(small_index, tmp_path, run_lgi, option):
    from lgi_gpu.core.index import save_index

    index_path = save_index(small_index, tmp_path / "index.npz")
    code, _, err = run_lgi(["solve", "--index", index_path, "--markers", tmp_path / "none.npz", *option])
    assert code == 2 and option[0] in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("value", ["nan,1", "-1,0.5", "1,2,3", "loud"])
def test_lgi_solve_refuses_a_noise_that_is_not_one(small_index, tmp_path, run_lgi, value):
    from lgi_gpu.core.index import save_index

    index_path = save_index(small_index, tmp_path / "index.npz")
    code, _, err = run_lgi(["solve", "--index", index_path, "--markers", tmp_path / "none.npz",
                            "--noise-mm", value])
    assert code == 2 and "--noise-mm" in err and "Traceback" not in err


def test_a_marker_missing_in_every_frame_is_solved_without(small_index):
    markers = _random_markers(small_index, 20, seed=13)
    markers[:, 2] = np.nan
    result = pipeline.solve(small_index, markers, params=pipeline.SolveParams(noise_mm=(0.1, 0.2)))
    assert np.isfinite(result.vertices).all() and not result.present[:, 2].any()


# ---------------------------------------------------------------------------------------------
# Occlusions filled by the temporal filter
# ---------------------------------------------------------------------------------------------

def _smooth_take(index, n_frames, fps, seed):
    """A face moving smoothly through the dataset's bundle clouds (positive weights, slow sines)."""
    rng = np.random.default_rng(seed)
    points = index.bundle_points
    t = np.arange(n_frames) / fps
    phase, freq = rng.uniform(0, 6, points.shape[0]), rng.uniform(0.3, 1.0, points.shape[0])
    weights = np.exp(2 * np.sin(2 * np.pi * freq[None] * t[:, None] + phase[None]))
    return np.einsum("fs,sjc->fjc", weights / weights.sum(axis=1, keepdims=True), points)


def _largest_acceleration_beyond(vertices, reference):
    """(F - 2,) per frame, the largest vertex second difference of ``vertices`` beyond ``reference``'s."""
    return np.linalg.norm(np.diff(vertices, 2, axis=0) - np.diff(reference, 2, axis=0), axis=2).max(axis=1)


def test_a_marker_dropping_out_and_coming_back_does_not_pop(small_index):
    """With the gap filled by the filter's estimate, the surface's acceleration where a marker drops
    out and comes back, beyond that of the same take solved with the marker seen throughout, is at
    most half what it is with the marker left out (measured: 0.27-0.46x at 0.02-0.5 mm noise)."""
    fps, j = 30.0, small_index.n_bundles // 2
    truth = _smooth_take(small_index, 60, fps, seed=0)
    markers = truth + np.random.default_rng(7).normal(scale=0.02, size=truth.shape)   # 0.2 mm (cm data)
    gapped = markers.copy()
    gapped[20:30, j] = np.nan
    edges = [18, 19, 27, 28]          # second differences centred on frames 19, 20, 28 and 29
    pops = {}
    for fill in (True, False):
        params = pipeline.SolveParams(noise_mm=(0.2, 0.2), gap_estimates=fill)
        seen = pipeline.solve(small_index, markers, params=params, fps=fps)
        result = pipeline.solve(small_index, gapped, params=params, fps=fps)
        pops[fill] = _largest_acceleration_beyond(result.vertices, seen.vertices)[edges].max()
        assert not result.present[20:30, j].any() and np.all(result.residual[20:30, j] == 0)
        assert np.isfinite(result.fitted_markers[20:30, j]).all() == fill     # what the fit used
    assert pops[True] < 0.5 * pops[False], pops


def test_the_fits_trust_in_a_marker_fades_across_a_gaps_edge(small_index):
    """The variance the fit adds to a marker (``fill_occlusions``) rises over the frames around a gap,
    present ones included, instead of all at the gap's first frame: its largest step from one frame to
    the next is at most 0.6x the step there if present samples added nothing (measured 0.49x), and
    samples away from gaps and the take's ends add nothing (they share their inverses)."""
    fps, j = 30.0, small_index.n_bundles // 2
    markers = _smooth_take(small_index, 60, fps, seed=0) + np.random.default_rng(7).normal(scale=0.02,
                                                                                          size=(60, small_index.n_bundles, 3))
    markers[20:30, j] = np.nan
    params = pipeline.SolveParams(noise_mm=(0.2, 0.2))
    filtered = temporal.filter_markers(markers, pipeline.fit_variance((0.2, 0.2), small_index.n_bundles, params), fps)
    present = ~np.isnan(markers).any(axis=2)
    _, in_fit, added = pipeline.fill_occlusions(present, filtered, params)
    assert in_fit[20:30, j].all() and np.all(added[20:30, j] > 0)
    edge_step = filtered.frame_variance[20, j] - filtered.variance[j]       # present samples adding nothing
    assert np.all(np.abs(np.diff(added[:, j], axis=0)) <= 0.6 * edge_step)
    np.testing.assert_array_equal(added[8:15, j], 0.0)
    assert np.count_nonzero(added.max(axis=2)[present] > 0) < 0.1 * present.sum()


def test_a_take_without_gaps_adds_no_variance_at_its_ends(small_index):
    """Every marker's smoothed variance rises toward the take's ends alike; that is no gap, so the fit
    trusts the first and last frames as it does the middle (typical_variance is the variance itself)."""
    fps = 30.0
    markers = _smooth_take(small_index, 40, fps, seed=3) + np.random.default_rng(4).normal(scale=0.02,
                                                                                          size=(40, small_index.n_bundles, 3))
    params = pipeline.SolveParams(noise_mm=(0.2, 0.2))
    filtered = temporal.filter_markers(markers, pipeline.fit_variance((0.2, 0.2), small_index.n_bundles, params), fps)
    assert np.all(filtered.frame_variance[0] > 1.5 * filtered.variance)           # the ends are less sure
    np.testing.assert_allclose(filtered.typical_variance, filtered.frame_variance, rtol=1e-9)
    _, in_fit, added = pipeline.fill_occlusions(np.ones(markers.shape[:2], bool), filtered, params)
    assert in_fit.all() and not added.any()


def test_a_gap_at_the_take_end_is_filled_while_the_estimate_is_sure(small_index):
    """The estimate past a marker's last sample grows less sure frame by frame; the fit uses it up to
    FILL_MAX_MM of standard deviation and leaves the marker out after."""
    fps, j = 30.0, 1
    markers = _smooth_take(small_index, 90, fps, seed=1)
    markers += np.random.default_rng(2).normal(scale=0.02, size=markers.shape)
    markers[30:, j] = np.nan
    result = pipeline.solve(small_index, markers, params=pipeline.SolveParams(noise_mm=(0.2, 0.2)), fps=fps)
    filled = np.isfinite(result.fitted_markers[30:, j]).all(axis=1)
    assert filled[0] and not filled[-1]
    assert np.all(np.diff(filled.astype(int)) <= 0)                     # one run from the gap's start
    assert np.isfinite(result.vertices).all()


def test_a_frame_with_every_marker_occluded_follows_its_neighbours(small_index):
    """A frame where every marker drops out (a tracking dropout) is solved from the filter's
    estimates, between its neighbouring frames, not snapped to the neutral (as it is unfilled)."""
    fps = 30.0
    markers = _smooth_take(small_index, 60, fps, seed=4)
    markers += np.random.default_rng(5).normal(scale=0.02, size=markers.shape)
    markers[20] = np.nan
    params = pipeline.SolveParams(noise_mm=(0.2, 0.2))
    filled = pipeline.solve(small_index, markers, params=params, fps=fps).vertices
    left_out = pipeline.solve(small_index, markers, params=pipeline.SolveParams(noise_mm=(0.2, 0.2), gap_estimates=False),
                              fps=fps).vertices
    np.testing.assert_array_equal(left_out[20], small_index.neutral)
    between = 0.5 * (filled[19] + filled[21])
    step = np.abs(filled[21] - filled[19]).max()
    assert np.abs(filled[20] - between).max() < 0.5 * step + 1e-3, (np.abs(filled[20] - between).max(), step)
    assert np.abs(filled[20] - small_index.neutral).max() > 10 * np.abs(filled[20] - between).max()


@pytest.mark.parametrize("noise_mm", [(0.2, 0.2), (0.0, 0.0)], ids=["filtered", "exact"])
def test_the_fit_in_chunks_of_frames_equals_the_whole_take(small_index, monkeypatch, noise_mm):
    """Long takes run the coefficient stages in chunks (FIT_CHUNK_FRAMES): chunk edges change nothing,
    with filled occlusions and with exact markers (whose residual is carried per chunk)."""
    markers = _smooth_take(small_index, 40, 30.0, seed=6)
    markers += np.random.default_rng(7).normal(scale=0.02, size=markers.shape)
    markers[5:17, 2] = np.nan
    markers[30:, 4] = np.nan
    params = pipeline.SolveParams(noise_mm=noise_mm)
    whole = pipeline.solve(small_index, markers, params=params)
    monkeypatch.setattr(pipeline, "FIT_CHUNK_FRAMES", 7)
    chunked = pipeline.solve(small_index, markers, params=params)
    np.testing.assert_allclose(chunked.vertices, whole.vertices, rtol=0, atol=1e-12)
    np.testing.assert_allclose(chunked.residual, whole.residual, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(np.isnan(chunked.fitted_markers), np.isnan(whole.fitted_markers))
