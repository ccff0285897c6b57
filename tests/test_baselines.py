"""Hand-checkable cases for the baselines: exact recovery, interpolation, tuning, bad input."""

import numpy as np
import pytest
from scipy.optimize import minimize

from lgi_gpu.core.model import BundleLayout
from lgi_gpu.evaluation.baselines import BlendshapeFit, RbfInterpolation, tune_ridge


def _grid_mesh(n=12):
    # A bumpy sheet: vertices on a grid, z a smooth function so the 3-D positions are distinct.
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    z = 0.1 * np.sin(3 * x) * np.cos(2 * y)
    return np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)


def _setup(n_targets=4, n_markers=30, seed=0):
    rng = np.random.default_rng(seed)
    neutral = _grid_mesh()
    V = neutral.shape[0]
    rig = rng.normal(0.0, 0.1, (n_targets, V, 3))
    layout = BundleLayout.from_vertices([f"m{i}" for i in range(n_markers)],
                                        rng.choice(V, n_markers, replace=False))
    return neutral, rig, layout, rng


def _objective(fit, marker_frame, w):
    present = ~np.isnan(marker_frame[:, 0])
    A = fit._A[present].reshape(-1, fit.n_targets)
    b = (marker_frame - fit._b0)[present].reshape(-1)
    box = np.minimum(w, 0) ** 2 + np.maximum(w - 1, 0) ** 2
    return np.sum((A @ w - b) ** 2) + fit.ridge * np.sum(w ** 2) + fit.box_weight * np.sum(box)


def test_fit_recovers_true_weights_with_tiny_ridge():
    neutral, rig, layout, rng = _setup()
    weights = rng.uniform(0.1, 0.9, (5, 4))
    meshes = neutral + np.einsum("fk,kvd->fvd", weights, rig)
    markers = layout.positions(meshes)
    fit = BlendshapeFit(neutral, rig, layout, ridge=1e-10)
    np.testing.assert_allclose(fit.solve_weights(markers), weights, atol=1e-7)
    np.testing.assert_allclose(fit.solve(markers), meshes, atol=1e-7)


def test_fit_with_missing_markers_still_recovers():
    neutral, rig, layout, rng = _setup()
    weights = rng.uniform(0.1, 0.9, (6, 4))
    markers = layout.positions(neutral + np.einsum("fk,kvd->fvd", weights, rig))
    markers[0, :5] = np.nan
    markers[3, 10:20] = np.nan
    fit = BlendshapeFit(neutral, rig, layout, ridge=1e-10)
    np.testing.assert_allclose(fit.solve_weights(markers), weights, atol=1e-7)


def test_fit_matches_a_generic_minimiser_outside_the_box():
    # Weights far outside [0, 1], noise and a real ridge: the active-set solution must be the
    # minimiser of the stated objective (checked against L-BFGS-B with tight tolerances).
    neutral, rig, layout, rng = _setup(n_targets=12, n_markers=25, seed=3)
    weights = rng.uniform(-0.8, 1.8, (8, 12))
    markers = layout.positions(neutral + np.einsum("fk,kvd->fvd", weights, rig))
    markers += rng.normal(0, 0.01, markers.shape)
    markers[2, 4] = np.nan
    fit = BlendshapeFit(neutral, rig, layout, ridge=0.05, box_weight=3.0)
    solved = fit.solve_weights(markers)
    assert np.any(solved < 0) and np.any(solved > 1)  # the soft penalty lets weights out a little
    for f in range(markers.shape[0]):
        ref = minimize(lambda w: _objective(fit, markers[f], w), np.zeros(12), method="L-BFGS-B",
                       options={"maxiter": 20000, "ftol": 1e-15, "gtol": 1e-12})
        assert _objective(fit, markers[f], solved[f]) <= ref.fun + 1e-9


def test_box_penalty_pulls_weights_towards_the_box():
    neutral, rig, layout, rng = _setup()
    weights = np.array([[2.0, -1.0, 0.5, 0.5]])
    markers = layout.positions(neutral + np.einsum("fk,kvd->fvd", weights, rig))
    loose = BlendshapeFit(neutral, rig, layout, ridge=1e-10, box_weight=0.0).solve_weights(markers)
    tight = BlendshapeFit(neutral, rig, layout, ridge=1e-10, box_weight=1e6).solve_weights(markers)
    np.testing.assert_allclose(loose, weights, atol=1e-7)
    assert tight.min() > -1e-3 and tight.max() < 1 + 1e-3


def test_ridge_shrinks_weights():
    neutral, rig, layout, rng = _setup()
    markers = layout.positions(neutral + 0.5 * rig.sum(axis=0))[None]
    small = BlendshapeFit(neutral, rig, layout, ridge=1e-6).solve_weights(markers)
    large = BlendshapeFit(neutral, rig, layout, ridge=1e3).solve_weights(markers)
    assert np.abs(large).sum() < 0.1 * np.abs(small).sum()


def test_frame_with_no_markers_gives_the_neutral():
    neutral, rig, layout, _ = _setup()
    markers = np.full((2, layout.n_bundles, 3), np.nan)
    markers[1] = layout.positions(neutral + 0.3 * rig[0])
    out = BlendshapeFit(neutral, rig, layout, ridge=1e-10).solve(markers)
    np.testing.assert_allclose(out[0], neutral)
    np.testing.assert_allclose(out[1], neutral + 0.3 * rig[0], atol=1e-7)


def test_fit_rejects_bad_input():
    neutral, rig, layout, _ = _setup()
    with pytest.raises(ValueError, match="rig"):
        BlendshapeFit(neutral, rig[:, :5], layout, ridge=1.0)
    with pytest.raises(ValueError, match="ridge"):
        BlendshapeFit(neutral, rig, layout, ridge=-1.0)
    fit = BlendshapeFit(neutral, rig, layout, ridge=1.0)
    with pytest.raises(ValueError, match="markers"):
        fit.solve(np.zeros((3, layout.n_bundles + 1, 3)))


def test_rbf_passes_through_the_markers():
    neutral, rig, layout, rng = _setup()
    meshes = neutral + np.stack([0.4 * rig[0], rig[1] - 0.2 * rig[2]])
    markers = layout.positions(meshes)
    markers[1, 3] = np.nan
    out = RbfInterpolation(neutral, layout).solve(markers)
    present = ~np.isnan(markers[..., 0])
    np.testing.assert_allclose(layout.positions(out)[present], markers[present], atol=1e-8)


def test_rbf_reproduces_affine_motion_exactly():
    # The thin-plate spline carries a degree-1 polynomial: a rigid or affine motion of the
    # markers moves every vertex the same way.
    neutral, _, layout, _ = _setup()
    matrix = np.array([[1.0, 0.1, 0.0], [0.0, 0.9, 0.2], [0.05, 0.0, 1.1]])
    moved = neutral @ matrix.T + np.array([0.3, -0.1, 0.2])
    out = RbfInterpolation(neutral, layout).solve(layout.positions(moved)[None])
    np.testing.assert_allclose(out[0], moved, atol=1e-8)


def test_rbf_smoothing_stops_interpolating():
    neutral, rig, layout, rng = _setup()
    markers = layout.positions(neutral + rig[0])[None] + rng.normal(0, 0.05, (1, layout.n_bundles, 3))
    out = RbfInterpolation(neutral, layout, smoothing=10.0).solve(markers)
    assert np.abs(layout.positions(out) - markers).max() > 1e-3


def test_tune_ridge_prefers_a_strong_ridge_for_noisy_redundant_rigs():
    # A rig with many near-duplicate targets overfits noise: a larger ridge must score better
    # than a vanishing one, and the chosen value is one of the grid's.
    neutral, rig, layout, rng = _setup(n_targets=3, n_markers=12, seed=1)
    big_rig = np.concatenate([rig, rig[rng.integers(0, 3, 20)] + rng.normal(0, 0.02, (20,) + rig.shape[1:])])
    weights = rng.uniform(0.2, 0.6, (10, 3))
    truth = neutral + np.einsum("fk,kvd->fvd", weights, rig)
    markers = layout.positions(truth) + rng.normal(0, 0.02, (10, layout.n_bundles, 3))
    grid = [1e-8, 1e-2, 1e-1, 1.0]
    best, scores = tune_ridge(lambda r: BlendshapeFit(neutral, big_rig, layout, ridge=r), markers, truth, grid,
                              units_per_mm=1.0, return_scores=True)
    assert best in grid and best > 1e-8
    assert scores[best] < scores[1e-8]


@pytest.mark.parametrize("kernel, kwargs", [("thin_plate_spline", {}), ("thin_plate_spline", {"smoothing": 0.3}),
                                            ("cubic", {}), ("linear", {}), ("gaussian", {"epsilon": 2.0}),
                                            ("quintic", {})])
def test_rbf_matches_scipy(kernel, kwargs):
    from scipy.interpolate import RBFInterpolator

    neutral, rig, layout, rng = _setup()
    markers = layout.positions(neutral + rig[:3])
    markers[0, 2] = np.nan
    markers[2, :4] = np.nan
    out = RbfInterpolation(neutral, layout, kernel=kernel, **kwargs).solve(markers)
    centres = layout.positions(neutral)
    for f in range(3):
        p = ~np.isnan(markers[f, :, 0])
        ref = RBFInterpolator(centres[p], (markers[f] - centres)[p], kernel=kernel, **kwargs)(neutral)
        np.testing.assert_allclose(out[f], neutral + ref, atol=1e-8)
