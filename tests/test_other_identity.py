"""The paper's solve on datasets of other actor identities (lgi_gpu.datasets.ict.other_identity_dataset).

Small datasets (20 range-of-motion poses, the 53 singles and the 53 halves) built like the default
on a neutral made from the ICT identity modes, with the default layout. With the old tie band
(costs within 1e-5 tied, lowest simplex id first) both reproduce a verification failure:

* identity seed 1: mouthUpperUp_L_050 at 0.027 mm (brow, eye and forehead bundles, which the shape
  barely moves, took lower-id shapes fitting their neighbours 4e-7 to 7e-6 cm worse than the exact
  shape, whose cost is 0);
* identity seed 2: eyeLookDown_R at 0.014 mm for the same reason. Three eye shapes there also err
  by 0.011 mm where two bundles' clouds lack them: at those bundles and all their neighbours the
  markers of eyeLookIn_R and eyeLookDown_R are identical (the build keeps the earlier one), so no
  choice can give the later one; verification reports them as unseen by the markers.

Parity (warp-cpu here, warp-cuda where there is a GPU). Given the same candidates, the kernels'
float32 costs differ from the oracle's float64 ones by up to ~4e-7 cm on these indexes, and choices
may differ only where the two chosen candidates' float64 costs are within the tie band plus that
error. The solve itself gives the kernels the float64 points: containment, hull points and weights
are then the oracle's, and only that cost band is left. On the 300-pose seed-1 index and 300
frames of alex_rom_4 through that actor, warp-cpu and numpy chose differently for 0.116 % of the
pairs (0.098 % without the temporal bias) with the old band and float32 containment, for none now.
"""

from __future__ import annotations

import numpy as np
import pytest

from lgi_gpu.core import pipeline
from lgi_gpu.core.model import BundleLayout
from lgi_gpu.datasets import ict
from lgi_gpu.datasets.layouts import default_layout
from lgi_gpu.evaluation.verify import verify_index
from lgi_gpu.fallback import solve as oracle
from lgi_gpu.io.markers import corrupt_markers

PAPER = pipeline.SolveParams(method="paper")  # the paper's solve, whose internals these tests check

MM = 0.1  # dataset units (cm) per mm
FLOOR = 0.01 * MM
# Float32 error of a kernel cost (fit + own distance), dataset units: measured up to 3.8e-7 on the
# 300-pose seed-1 index (5.8 M candidates), 1.1e-6 for markers 13 cm outside every simplex; the
# relative part covers the latter.
COST_F32_ERROR = 1e-6


def old_band(monkeypatch):
    """The tie rule as it was: costs within 1e-5 of the lowest tied, lowest id first."""
    monkeypatch.setitem(oracle.choose_over_time.__kwdefaults__, "tie_tolerance", 1e-5)
    monkeypatch.setitem(oracle.choose_over_time.__kwdefaults__, "tie_relative", 0.0)


@pytest.fixture(scope="module")
def seed1_index():
    dataset = ict.other_identity_dataset(1, n_poses=20)
    return pipeline.build_index(dataset, default_layout(dataset), log=None)


@pytest.fixture(scope="module")
def seed2_index():
    dataset = ict.other_identity_dataset(2, n_poses=20)
    return pipeline.build_index(dataset, default_layout(dataset), log=None)


def shape_ids(index, names):
    """0-based dataset shape indices (verify_index's ``shapes``) of the named shapes."""
    return np.array([list(index.shape_names).index(n) - 1 for n in names])


@pytest.fixture(scope="module")
def seed1_report(seed1_index):
    return verify_index(seed1_index, threshold=FLOOR)


def test_other_identity_dataset_is_another_actor():
    face = ict.load_ict_face()
    a, b = ict.other_identity_dataset(1, n_poses=3, face=face), ict.other_identity_dataset(2, n_poses=3, face=face)
    default = ict.make_rom_dataset(ict.load_embedded_take("alex_rom_3").weights, n_poses=3)
    assert a.names == default.names and a.n_shapes == 3 + 53 + 53 + 2
    # Neutrals millimetres to centimetres apart; the same actor for the same seed.
    assert np.abs(a.neutral - default.neutral).max() > 0.1 and np.abs(a.neutral - b.neutral).max() > 0.1
    np.testing.assert_array_equal(ict.identity_actor(1, face=face).neutral.astype(np.float32), a.neutral)


def test_verification_holds_on_another_identity(seed1_report):
    report = seed1_report
    assert len(report.failures) == 0, "\n".join(report.lines(MM))
    assert report.judged_error.max() <= FLOOR
    # Nothing above the floor is excused locally here (what is: below the floor, e.g. 1e-5 cm).
    assert len(report.locally_indistinguishable) == 0 and np.all(report.seen_max_error <= report.max_error + 1e-12)
    assert report.max_bundle_residual < 1e-9


def test_the_old_tie_band_fails_there(seed1_index, monkeypatch):
    """The failure the tie rule caused, reproduced on this dataset."""
    old_band(monkeypatch)
    report = verify_index(seed1_index, threshold=FLOOR, shapes=shape_ids(seed1_index, ["mouthUpperUp_L_050"]))
    assert list(report.failures) == [0] and report.max_error[0] > 2 * FLOOR, report.lines(MM)


def test_shapes_the_markers_cannot_see_are_reported_not_failed(seed2_index, monkeypatch):
    index = seed2_index
    names = ["eyeLookDown_R", "eyeLookIn_R", "eyeLookOut_R", "eyeWide_R"]
    report = verify_index(index, threshold=FLOOR, shapes=shape_ids(index, names))
    assert len(report.failures) == 0, "\n".join(report.lines(MM))
    # eyeLookIn_R / Out_R / Wide_R err where bundles' clouds lack them (another shape has the same
    # markers there), and only there.
    unseen = [report.names[s] for s in report.locally_indistinguishable]
    assert unseen == names[1:], report.lines(MM)
    assert np.all(report.max_error[1:] > FLOOR) and np.all(report.seen_max_error[1:] < 0.1 * FLOOR)
    assert any("unseen by the markers" in line for line in report.lines(MM))
    # With the old band, eyeLookDown_R fails even where the markers see it.
    old_band(monkeypatch)
    report = verify_index(index, threshold=FLOOR, shapes=shape_ids(index, names[:1]))
    assert list(report.failures) == [0] and report.seen_max_error[0] > FLOOR, report.lines(MM)


# ------------------------------------------------------------------------------------------
# Kernel parity on the other identity
# ------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def seed1_markers(seed1_index):
    """20 frames of another take (S07-001) on the seed-1 actor, then every third dataset shape."""
    index = seed1_index
    layout = BundleLayout(tuple(map(str, index.bundle_names)), index.bundle_triangles, index.bundle_barycentric)
    weights = ict.load_embedded_take("S07-001").weights
    frames = np.linspace(0, len(weights) - 1, 20).astype(int)
    actor = ict.identity_actor(1)
    take = layout.positions(actor.neutral[None] + actor.displacements(weights[frames]))
    return np.concatenate([take, index.bundle_points[1::3]])


def band(cost):
    return oracle.TIE_TOLERANCE + oracle.TIE_RELATIVE * cost


def test_choice_parity_on_another_identity(warp_device, seed1_index, seed1_markers):
    """Same candidates, each side its own costs: the same choice wherever float32 can order the costs."""
    from lgi_gpu.kernels import stages

    index, markers = seed1_index, seed1_markers
    present = np.ones(markers.shape[:2], dtype=bool)
    pair_frame, pair_bundle = np.nonzero(present)
    pair_markers = markers[pair_frame, pair_bundle]
    pair, simplex, weights, _ = pipeline.candidate_simplices(pipeline.get_backend("numpy"), index, pair_markers,
                                                             pair_bundle)
    backend = stages.make_backend(warp_device)
    costs = {}
    for name, b in (("oracle", oracle), ("kernel", backend)):
        own = np.linalg.norm(pair_markers[pair] - b.reproduced_points(simplex, weights, index, pair_bundle[pair]), axis=1)
        costs[name] = own + b.neighbour_fit_costs(pair, simplex, weights, pair_frame, pair_bundle, markers, present,
                                                  index)
    c64 = costs["oracle"]
    assert np.abs(costs["kernel"] - c64).max() <= COST_F32_ERROR + oracle.TIE_RELATIVE * c64.max()
    for temporal_weight in (0.0, 0.01):
        args = (pair_frame, pair_bundle, markers.shape[0], index.n_bundles, index, temporal_weight)
        want = oracle.choose_over_time(pair, simplex, c64, *args)
        got = backend.choose_over_time(pair, simplex, costs["kernel"], *args)
        differ = np.flatnonzero(got != want)
        if temporal_weight > 0:  # after a bundle's first difference its temporal reference differs
            first_frame = {}
            for p in differ:
                first_frame.setdefault(pair_bundle[p], p)
            differ = np.array(sorted(first_frame.values()), dtype=np.int64)
        if temporal_weight == 0:  # (with the bias, the costs compared also hold the temporal term)
            gap = np.abs(c64[got[differ]] - c64[want[differ]])
            assert np.all(gap <= band(c64[want[differ]]) + 2 * COST_F32_ERROR), (
                f"{differ.size} choices differ, one by {gap.max():.3g} in float64 cost")
        assert differ.size <= 0.001 * want.size
    # The case covers what it claims: ties (candidates with the same local geometry) at nearly every
    # verification pair, which only the band resolves alike on both sides.
    verification = np.flatnonzero(pair_frame[pair] >= 20)
    lowest = np.full(pair_frame.size, np.inf)
    np.minimum.at(lowest, pair[verification], c64[verification])
    tied = np.bincount(pair[verification], weights=(c64[verification] <= lowest[pair[verification]] + band(lowest[pair[verification]])),
                       minlength=pair_frame.size)
    assert np.mean(tied[pair_frame >= 20] >= 2) > 0.5


def oracle_costs(index, frame_markers, point, j, simplices, previous, temporal_weight=0.01):
    """Float64 total costs (fit + own + temporal term) of some simplices for bundle j in one frame
    with every marker present, their weights clipped convex at ``point`` (the span-projected marker,
    or its closest hull point)."""
    simplices = np.asarray(simplices, dtype=np.int64)
    x = np.asarray(point, dtype=np.float64)[None]
    weights = oracle._clip_convex(oracle.barycentric_weights(np.repeat(x, simplices.size, 0), simplices,
                                                             index.simplex_corners, index.simplex_matrices))
    pair = np.zeros(simplices.size, dtype=np.int64)
    present = np.ones((1, index.n_bundles), dtype=bool)
    fit = oracle.neighbour_fit_costs(pair, simplices, weights, np.array([0]), np.array([j]), frame_markers[None],
                                     present, index)
    own = np.linalg.norm(frame_markers[j] - oracle.reproduced_points(simplices, weights, index, np.full(simplices.size, j)),
                         axis=1)
    cost = fit + own
    if previous >= 0:
        prev = np.repeat(index.simplex_shapes[previous][None], simplices.size, 0)
        cost += temporal_weight * (1 - oracle.shared_shape_fraction(index.simplex_shapes[simplices], prev))
    return cost


def test_solve_parity_on_another_identity(warp_device, seed1_index, seed1_markers):
    """pipeline.solve (the whole take on the device) against the oracle, with the temporal bias."""
    from lgi_gpu.kernels.device_index import device_index

    index, markers = seed1_index, seed1_markers[:20]
    want = pipeline.solve(index, markers, backend="numpy", params=PAPER)
    got = pipeline.solve(index, markers, backend=f"warp-{warp_device}", params=PAPER)
    dindex = device_index(index, warp_device)
    differ = got.simplex != want.simplex
    first = differ & ~(np.cumsum(differ, axis=0) > differ)
    for f, j in np.argwhere(first):
        x = oracle.project_to_span(markers[f, j][None], np.array([j]), index.span_origin, index.span_projector)
        if not want.inside[f, j]:  # the candidates hold the closest hull point
            x = oracle.project_outside(x, np.array([j]), index)[0]
        in_band = False
        for s in (got.simplex[f, j], want.simplex[f, j]):
            w = oracle.barycentric_weights(x, np.array([s]), index.simplex_corners, index.simplex_matrices)[0]
            in_band |= abs(w.min()) <= oracle.CONTAINMENT_TOLERANCE + 2 * dindex.rounding[s]
        previous = want.simplex[f - 1, j] if f else -1  # the same on both sides up to here
        cost = oracle_costs(index, markers[f], x[0], j, [got.simplex[f, j], want.simplex[f, j]], previous)
        in_band |= abs(cost[0] - cost[1]) <= band(cost.min()) + 2 * COST_F32_ERROR
        assert in_band, (f"frame {f} bundle {j}: kernel {got.simplex[f, j]}, oracle {want.simplex[f, j]}, "
                         f"float64 costs {cost}")
    # The oracle's candidates on both sides (float64 containment, hull points, weights): what is
    # left is the float32 fit cost, which cannot order candidates whose float64 costs differ by
    # less than its error (here one pair of 3000, by 1.75e-7 cm, and that bundle's next frames).
    assert differ.mean() <= 0.005, f"{int(differ.sum())} of {differ.size} choices differ"
    np.testing.assert_array_equal(got.inside, want.inside)
    same = ~differ.any(axis=1)
    assert same.mean() >= 0.5
    # Float32 vertices: the neutral (~15 cm) rounds to 1e-6 cm.
    np.testing.assert_allclose(got.vertices[same], want.vertices[same], atol=1e-5)


def test_kernels_verify_another_identity(warp_device, seed1_index, seed1_report):
    """The Warp solve reproduces every shape too, within the floor, and the same ones as the oracle."""
    report = verify_index(seed1_index, backend=f"warp-{warp_device}", threshold=FLOOR)
    assert len(report.failures) == 0, "\n".join(report.lines(MM))
    # Float32 vertices (~1e-6 cm) and the rare float32-band choice apart, the errors are the oracle's.
    assert np.abs(report.max_error - seed1_report.max_error).max() < 0.1 * FLOOR


def test_filter_stage_on_warp_on_another_identity(warp_device, seed1_index, check_filter_stage):
    """The filter stage's kernels on another identity's index: its shapes' modes, a take of its own
    shapes blended over time with noise and gaps, against the oracle."""
    rng = np.random.default_rng(7)
    points = seed1_index.bundle_points                                       # (S, J, 3)
    weights = np.cumsum(rng.normal(scale=0.05, size=(60, points.shape[0])), axis=0)
    markers = points[0][None] + np.einsum("fs,sjc->fjc", np.clip(weights, 0, 1) / points.shape[0],
                                          points - points[0][None])
    markers = corrupt_markers(markers, seed=3)
    variance = np.tile((np.array([0.3, 0.3, 0.6]) * MM) ** 2, (seed1_index.n_bundles, 1))
    check_filter_stage(markers, variance, warp_device, pipeline.fit_model(seed1_index, 2).gram, mode_weight=0.7)


def test_tiled_blend_on_another_identity(warp_device, seed1_index, check_tiled_blend):
    """The default fit's blend kernels on another identity's index."""
    check_tiled_blend(seed1_index, warp_device)


def test_local_inverse_kernel_on_another_identity(warp_device, seed1_index, check_local_inverses):
    """The default fit's local blocks of another identity's index, inverted by the kernel, at the
    noise floor alone (exact markers: the worst-conditioned blocks the solve inverts)."""
    variance = np.full((seed1_index.n_bundles, 3), (pipeline.NOISE_FLOOR_MM * MM) ** 2)
    check_local_inverses(pipeline.fit_model(seed1_index, 2), variance, warp_device, local_prior=0.01)
