"""Parity of every Warp solve stage with the NumPy float64 oracle (lgi_gpu.fallback.solve).

The oracle's stage inputs and outputs come from the production driver (``pipeline.paper_stages``
on :class:`lgi_gpu.core.backends.NumpyStages`). Each kernel stage gets the oracle's own inputs
(:class:`lgi_gpu.kernels.stages.WarpBackend`, the kernels behind the oracle's signatures), and the
driver on :class:`lgi_gpu.kernels.stages.WarpStages` is compared with it stage by stage and end to
end, on every available device (warp-cpu always, warp-cuda
where ``warp.is_cuda_available()``), on seeded random datasets (a flat grid whose clouds have rank
1, 2 and 3; a one-bundle index) and on the ICT face (a subset of the default layout), with the
edge cases: markers exactly on simplex vertices and faces, far outside every simplex, missing
(NaN), one frame, one bundle. Tolerances are per quantity and explained where they are set.

The stages as the solve calls them hand the kernels the points in float64 too: containment (and
the hull point) is then decided and weighed by the oracle's float64 arithmetic, float32 only
preselecting, so candidate lists, inside flags and choices are the oracle's and weights equal to
float32 rounding. Where float32 alone decides (the candidates kernel without float64 points),
kernel and oracle may differ, and only there:

* containment: a simplex may be in one candidate list only if the point is on its boundary to
  within the kernel's float32 rounding bound (``DeviceIndex.rounding``, per simplex);
* the choice: given the same candidates and costs, none (costs within the tie band,
  ``TIE_TOLERANCE + TIE_RELATIVE * lowest``, are ties on both sides, broken by the lowest simplex
  id); given each side's own costs, only where the two choices' float64 costs are within the
  band plus the float32 error of the costs.
"""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from lgi_gpu.core import pipeline
from lgi_gpu.core.backends import NumpyStages
from lgi_gpu.core.model import BundleLayout, Dataset
from lgi_gpu.fallback import solve as oracle
from lgi_gpu.kernels import stages
from lgi_gpu.kernels.device_index import device_index

PAPER = pipeline.SolveParams(method="paper")  # the paper's solve, whose internals these tests check

stages.quiet_warp()
wp.init()


# Float32 positions in the bundles' local frames (a few cm on the ICT face, < 1 on the grid)
# round to u = 6e-8 of their magnitude; a stage does a handful of operations on them, so 2e-6
# times the largest local coordinate bounds every position it returns with a tenfold margin.
POSITION_RTOL = 2e-6


# ------------------------------------------------------------------------------------------
# Cases
# ------------------------------------------------------------------------------------------

def grid_dataset(seed: int, n: int = 17, n_shapes: int = 10) -> Dataset:
    """Unit grid (UV = xy) with smooth random shapes; x-motion only for x > 0.35 and y-motion
    only for x > 0.6, so clouds on the left are rank 1, in the middle rank 2, on the right rank 3."""
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    vertices = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    triangles = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    shapes = np.zeros((n_shapes, n * n, 3))
    for s in range(n_shapes):
        for k in range(3):
            freq, phase = rng.normal(size=2) * 3, rng.random() * 6
            shapes[s, :, k] = 0.1 * rng.normal() * np.sin(freq[0] * vertices[:, 0] + freq[1] * vertices[:, 1] + phase)
    shapes[:, :, 0] *= np.clip((vertices[:, 0] - 0.35) / 0.1, 0, 1)[None]
    shapes[:, :, 1] *= np.clip((vertices[:, 0] - 0.6) / 0.1, 0, 1)[None]
    return Dataset(vertices, triangles, vertices[:, :2], triangles, shapes, tuple(f"s{i}" for i in range(n_shapes)))


def edge_case_markers(index, rng, n_random: int, scale: float) -> np.ndarray:
    """(F, J, 3): random blends of the clouds (some pushed outside), then the edge cases."""
    points = index.bundle_points  # (S + 1, J, 3)
    n_shapes, n_bundles = points.shape[:2]
    frames = []
    for _ in range(n_random):  # convex blends of 3 shapes, pushed out by up to 30 %, plus noise
        ids = rng.integers(0, n_shapes, 3)
        w = rng.dirichlet(np.ones(3)) * rng.uniform(0.8, 1.3)
        frames.append(points[0] + np.tensordot(w, points[ids] - points[0], 1) + rng.normal(0, 0.01 * scale, (n_bundles, 3)))
    frames.append(points[rng.integers(1, n_shapes)])  # exactly on simplex vertices
    # Exactly on a face: the centroid of 3 corners of one of each bundle's simplices.
    simplex = index.simplex_offsets[:-1] + rng.integers(0, np.diff(index.simplex_offsets))
    frames.append(index.simplex_corners[simplex, :3].mean(axis=1))
    frames.append(points[0] + 5.0 * scale * rng.normal(size=(n_bundles, 3)))  # far outside every simplex
    frames.append(frames[0])  # then a frame with one bundle
    markers = np.stack(frames)
    missing = rng.random(markers.shape[:2]) < 0.1  # missing markers
    missing[-2] = False
    missing[-1, :] = True
    missing[-1, 0] = False
    markers[missing] = np.nan
    return markers


class Case:
    def __init__(self, name, index, markers):
        self.name, self.index, self.markers = name, index, markers
        self.scale = float(np.nanmax(np.abs(index.bundle_points - index.bundle_points[:1]))) + 1e-3
        self.staged = _oracle_stages(index, markers)


def _oracle_stages(index, markers) -> dict:
    """Every oracle stage's inputs and outputs, from the production driver (pipeline.paper_stages)."""
    present = ~np.isnan(markers).any(axis=2)
    trace = pipeline.paper_stages(NumpyStages(), index, NumpyStages().upload_take(markers, present),
                                  PAPER.temporal_weight)
    take, inside, hull, merged = trace.take, trace.inside, trace.hull, trace.candidates
    assert hull.candidates is not None, "every case has pairs outside every simplex"
    return dict(present=present, pair_frame=take.pair_frame, pair_bundle=take.pair_bundle,
                pair_markers=take.pair_markers, spanned=trace.spanned.points, pair=inside.pair,
                simplex=inside.simplex, weights=inside.weights, outside=hull.outside, closest=hull.closest,
                o_pair=np.searchsorted(hull.outside, hull.candidates.pair), o_simplex=hull.candidates.simplex,
                o_weights=hull.candidates.weights, all_pair=merged.pair, all_simplex=merged.simplex,
                all_weights=merged.weights, reproduced=trace.costs.reproduced, cost=trace.costs.total,
                chosen=trace.chosen)


def make_grid_case():
    dataset = grid_dataset(0)
    n = 17
    vertices = [i * n + j for i in range(2, n, 4) for j in range(2, n, 4)]
    layout = BundleLayout.from_vertices([f"b{i}" for i in range(len(vertices))], np.array(vertices))
    index = pipeline.build_index(dataset, layout, log=None)
    assert set(index.bundle_rank.tolist()) == {1, 2, 3}
    return Case("grid", index, edge_case_markers(index, np.random.default_rng(1), 12, 0.1))


def make_one_bundle_case():
    dataset = grid_dataset(2, n_shapes=8)
    index = pipeline.build_index(dataset, BundleLayout.from_vertices(["only"], np.array([150])), log=None)
    return Case("one-bundle", index, edge_case_markers(index, np.random.default_rng(3), 6, 0.1))


def make_ict_case():
    from lgi_gpu.datasets import ict, layouts

    take = ict.load_embedded_take("alex_rom_3")
    actor = ict.ActorFace()
    dataset = ict.make_rom_dataset(take.weights, n_poses=12, actor=actor)
    full = layouts.default_layout(dataset)
    keep = np.arange(0, full.n_bundles, 5)  # 30 of the 150 bundles, spread over the face
    layout = BundleLayout(tuple(full.names[k] for k in keep), full.triangles[keep], full.barycentric[keep])
    index = pipeline.build_index(dataset, layout, log=None)
    rng = np.random.default_rng(4)
    # Held-out actor poses (another take) and the synthetic edge cases.
    other = ict.load_embedded_take("alex_rom_4").weights
    poses = layout.positions(actor.neutral[None] + actor.displacements(other[rng.integers(0, len(other), 10)]))
    markers = np.concatenate([poses, edge_case_markers(index, rng, 4, 1.0)])
    return Case("ict", index, markers)


@pytest.fixture(scope="module")
def grid_case():
    return make_grid_case()


@pytest.fixture(scope="module")
def one_bundle_case():
    return make_one_bundle_case()


@pytest.fixture(scope="module")
def ict_case():
    return make_ict_case()


CASES = ["grid_case", "one_bundle_case", "ict_case"]


@pytest.fixture(params=CASES)
def case(request):
    return request.getfixturevalue(request.param)


# ------------------------------------------------------------------------------------------
# Comparison helpers
# ------------------------------------------------------------------------------------------

def assert_close(what: str, got, want, atol) -> None:
    """Elementwise |got - want| <= atol (scalar or per row); the message names the worst row."""
    got, want = np.asarray(got, dtype=np.float64), np.asarray(want, dtype=np.float64)
    assert got.shape == want.shape, f"{what}: shape {got.shape}, expected {want.shape}"
    if got.size == 0:
        return
    err = np.abs(got - want).reshape(got.shape[0], -1).max(axis=1)
    limit = np.asarray(atol, dtype=np.float64)
    limit = np.broadcast_to(limit.reshape(-1) if limit.size == err.size else limit.max(), err.shape)
    worst = int(np.argmax(err - limit))
    assert np.all(err <= limit), (f"{what}: max error {err.max():.3g} (row {int(np.argmax(err))}); worst row {worst} "
                                  f"err {err[worst]:.3g} > tolerance {limit[worst]:.3g}: got {got[worst]}, "
                                  f"expected {want[worst]}")


# Weights the kernels compute in float64 (every Warp containment and hull stage: the oracle's
# arithmetic on the oracle's float64 inputs) and round to float32: 6e-8 for a weight <= 1, plus
# the float64 differences of summation order (eps times the matrix norm, < 3e-8 on the ICT index).
EXACT_WEIGHT_ATOL = 1e-6


def compare_candidates(what, index, dindex, points, o_pair, o_simplex, o_weights, k_pair, k_simplex, k_weights,
                       tolerance, exact_weights: bool = True):
    """Candidate lists equal, except simplices whose boundary the point is on within float32 rounding."""
    key_o = o_pair * index.n_simplices + o_simplex
    key_k = k_pair * index.n_simplices + k_simplex
    assert np.all(np.diff(key_k) > 0), f"{what}: kernel candidates not sorted by (pair, simplex)"
    only = np.setxor1d(key_o, key_k)
    if only.size:
        pair, simplex = only // index.n_simplices, only % index.n_simplices
        w = oracle.barycentric_weights(points[pair], simplex, index.simplex_corners, index.simplex_matrices)
        # |min coordinate| within the band where float64 and float32 decisions may legitimately differ
        band = tolerance + 2 * dindex.rounding[simplex]
        bad = np.abs(w.min(axis=1)) > band
        assert not bad.any(), (
            f"{what}: {int(bad.sum())} candidates differ outside the rounding band, first pair {pair[bad][0]} "
            f"simplex {simplex[bad][0]} min barycentric {w.min(axis=1)[bad][0]:.3g} (band {band[bad][0]:.3g}); "
            f"in oracle: {np.isin(only[bad][0], key_o)}")
    common_o = np.isin(key_o, key_k)
    common_k = np.isin(key_k, key_o)
    # Weights: float32 barycentric rounding is bounded by the simplex's rounding bound; clipping and
    # renormalising at most double it (+1e-6 for the renormalisation of weights near 1). Float64
    # weights (exact_weights) are the oracle's to float32 rounding.
    atol = EXACT_WEIGHT_ATOL if exact_weights else 2 * dindex.rounding[o_simplex[common_o]][:, None] + 1e-6
    assert_close(f"{what} weights", k_weights[common_k], o_weights[common_o], atol)
    return only.size


# ------------------------------------------------------------------------------------------
# Stage parity
# ------------------------------------------------------------------------------------------

def test_project_to_span(warp_device, case):
    s, index = case.staged, case.index
    got = stages.make_backend(warp_device).project_to_span(s["pair_markers"], s["pair_bundle"], index.span_origin,
                                                      index.span_projector)
    offset = np.abs(s["pair_markers"] - index.span_origin[s["pair_bundle"]]).max(axis=1)
    assert_close(f"{case.name} span projection", got, s["spanned"], POSITION_RTOL * (offset[:, None] + case.scale))


def test_containing_simplices(warp_device, case):
    s, index = case.staged, case.index
    backend = stages.make_backend(warp_device)
    k_pair, k_simplex, k_weights = backend.containing_simplices(s["spanned"], s["pair_bundle"], index)
    differ = compare_candidates(f"{case.name} containment", index, backend.device_index(index), s["spanned"],
                                s["pair"], s["simplex"], s["weights"], k_pair, k_simplex, k_weights,
                                oracle.CONTAINMENT_TOLERANCE)
    # Given the float64 points, the oracle's float64 test decides: the same candidates.
    assert differ == 0, f"{case.name}: {differ} candidates differ"
    # The case covers what it claims: the far frame (second to last) is outside for most bundles
    # (a rank-1 cloud's span projection may still land inside), and the kernel agrees pair by pair.
    far = np.flatnonzero(s["pair_frame"] == case.markers.shape[0] - 2)
    assert np.isin(far, s["outside"]).mean() >= 0.5
    np.testing.assert_array_equal(np.isin(far, k_pair), np.isin(far, s["pair"]))


def test_containment_with_an_owner(warp_device, case):
    """The candidates kernel given an owner per pair (as project_outside gives it the nearest facet's):
    the owner is merged in id order whether the test admits it or not, at the end of a pair's list
    too, as the oracle's merge_candidates does."""
    from lgi_gpu.kernels import containment

    s, index = case.staged, case.index
    backend = stages.make_backend(warp_device)
    dindex = backend.device_index(index)
    points, bundle = s["spanned"], s["pair_bundle"]
    rng = np.random.default_rng(3)
    first, last = index.simplex_offsets[bundle], index.simplex_offsets[bundle + 1] - 1
    owner = np.where(rng.random(bundle.size) < 0.5, last, rng.integers(first, last + 1))  # last: the highest id
    owner[rng.random(bundle.size) < 0.2] = -1  # none
    has = np.flatnonzero(owner >= 0)
    owner_weights = oracle._clip_convex(oracle.barycentric_weights(points[has], owner[has], index.simplex_corners,
                                                                   index.simplex_matrices))
    o_pair, o_simplex, o_weights = oracle.merge_candidates(s["pair"], s["simplex"], s["weights"], has, owner[has],
                                                           owner_weights)
    up = lambda a, t: wp.array(a, dtype=t, device=dindex.device)  # noqa: E731
    offsets, k_simplex, k_weights = containment.containing_simplices(
        up(dindex.to_local(points, bundle), wp.vec3f), up(bundle.astype(np.int32), wp.int32), dindex,
        containment.CONTAINMENT_TOLERANCE_F32, owner=up(owner.astype(np.int32), wp.int32))
    k_pair = np.repeat(np.arange(bundle.size), np.diff(offsets.numpy()))
    k_simplex, k_weights = k_simplex.numpy().astype(np.int64), k_weights.numpy().astype(np.float64)
    assert np.all(np.isin(has * index.n_simplices + owner[has], k_pair * index.n_simplices + k_simplex)), \
        "an owner is missing from its pair's candidates"
    compare_candidates(f"{case.name} containment with owners", index, dindex, points, o_pair, o_simplex, o_weights,
                       k_pair, k_simplex, k_weights, oracle.CONTAINMENT_TOLERANCE, exact_weights=False)
    # The case covers what it claims: owners the test does not admit, after every admitted simplex.
    contained = np.isin(has * index.n_simplices + owner[has], s["pair"] * index.n_simplices + s["simplex"])
    last_admitted = np.full(bundle.size, -1)
    np.maximum.at(last_admitted, s["pair"], s["simplex"])
    assert np.count_nonzero(~contained & (owner[has] > last_admitted[has])) > 0


def test_project_outside(warp_device, case):
    s, index = case.staged, case.index
    backend = stages.make_backend(warp_device)
    points, bundle = s["spanned"][s["outside"]], s["pair_bundle"][s["outside"]]
    assert points.shape[0] > 0, "the case has no outside pair"
    closest, k_pair, k_simplex, k_weights = backend.project_outside(points, bundle, index)
    # Found in float64 from the float64 points, as the oracle finds it: equal to float64 rounding
    # (the FMA contraction a compiler may apply), far below float32's POSITION_RTOL.
    assert_close(f"{case.name} closest hull point", closest, s["closest"],
                 1e-12 * (np.abs(points - index.bundle_points[0, bundle]).max(axis=1)[:, None] + case.scale))
    assert np.array_equal(np.unique(k_pair), np.arange(points.shape[0])), "a pair outside got no candidate"
    differ = compare_candidates(f"{case.name} hull candidates", index, backend.device_index(index), s["closest"],
                                s["o_pair"], s["o_simplex"], s["o_weights"], k_pair, k_simplex, k_weights, 1e-7)
    assert differ == 0, f"{case.name}: {differ} hull candidates differ"


def test_reproduced_points(warp_device, case):
    s, index = case.staged, case.index
    backend = stages.make_backend(warp_device)
    bundles = s["pair_bundle"][s["all_pair"]]
    got = backend.reproduced_points(s["all_simplex"], s["all_weights"], index, bundles)
    assert_close(f"{case.name} reproduced points", got, s["reproduced"], POSITION_RTOL * case.scale)
    many = np.stack([bundles, (bundles + 1) % index.n_bundles], axis=1)  # (C, K) form
    got = backend.reproduced_points(s["all_simplex"], s["all_weights"], index, many)
    want = oracle.reproduced_points(s["all_simplex"], s["all_weights"], index, many)
    assert_close(f"{case.name} reproduced points (C, K)", got, want, POSITION_RTOL * case.scale)


def test_neighbour_fit_costs(warp_device, case):
    s, index = case.staged, case.index
    got = stages.make_backend(warp_device).neighbour_fit_costs(s["all_pair"], s["all_simplex"], s["all_weights"],
                                                          s["pair_frame"], s["pair_bundle"], case.markers,
                                                          s["present"], index)
    want = oracle.neighbour_fit_costs(s["all_pair"], s["all_simplex"], s["all_weights"], s["pair_frame"],
                                      s["pair_bundle"], case.markers, s["present"], index)
    # An RMS of position differences: its float32 error is that of the positions (far outside
    # markers included: their local coordinates are up to 5x the scale, hence the factor).
    scale = float(np.nanmax(np.abs(case.markers - index.bundle_points[0][None]))) + case.scale
    assert_close(f"{case.name} neighbour fit costs", got, want, POSITION_RTOL * scale)


@pytest.mark.parametrize("temporal_weight", [0.0, 0.01])
def test_choose_over_time(warp_device, case, temporal_weight):
    s, index = case.staged, case.index
    args = (s["all_pair"], s["all_simplex"], s["cost"], s["pair_frame"], s["pair_bundle"], case.markers.shape[0],
            index.n_bundles, index, temporal_weight)
    want = oracle.choose_over_time(*args)
    got = stages.make_backend(warp_device).choose_over_time(*args)
    differ = np.flatnonzero(got != want)
    assert differ.size == 0, (
        f"{case.name}: {differ.size} of {want.size} choices differ; first pair {differ[0]}: kernel row {got[differ[0]]} "
        f"(cost {s['cost'][got[differ[0]]]:.9g}), oracle row {want[differ[0]]} (cost {s['cost'][want[differ[0]]]:.9g})")


def test_choice_tie_tolerance(warp_device, grid_case):
    """Costs within the tie band (float resolution: TIE_TOLERANCE + TIE_RELATIVE * lowest) go to the
    lowest simplex id on both sides; beyond it the lowest cost wins, even by a margin far below the
    old band of 1e-5 (a lower id must not win by its id); with the temporal bias the first choice
    is kept."""
    index = grid_case.index
    j = int(np.flatnonzero(index.bundle_rank == 3)[0])
    first = int(index.simplex_offsets[j])
    s0, s1 = first, first + 1

    def band(c):
        return oracle.TIE_TOLERANCE + oracle.TIE_RELATIVE * c

    # 4 frames of one bundle, two candidates each: a tie (the higher id cheaper by band / 2), a
    # win of the higher id (by 10 bands, 1e-6 here: a tie under the old rule), a win by 10 bands at
    # a cost of 2 (the relative part), and a tie again.
    pair = np.repeat(np.arange(4), 2)
    simplex = np.tile([s0, s1], 4)
    cost = np.array([0.005, 0.005 - band(0.005) / 2, 0.003 + 10 * band(0.003), 0.003,
                     2.0 + 10 * band(2.0), 2.0, 0.002 - band(0.002) / 4, 0.002])
    pair_frame, pair_bundle = np.arange(4), np.full(4, j)
    for backend in (oracle, stages.make_backend(warp_device)):
        chosen = backend.choose_over_time(pair, simplex, cost, pair_frame, pair_bundle, 4, index.n_bundles, index, 0.0)
        np.testing.assert_array_equal(simplex[chosen], [s0, s1, s1, s0], err_msg=f"{backend}: no temporal bias")
        # The old band of 1e-5 let the lower id win frame 1.
        old = backend.choose_over_time(pair, simplex, cost, pair_frame, pair_bundle, 4, index.n_bundles, index, 0.0,
                                       tie_tolerance=1e-5, tie_relative=0.0)
        assert simplex[old[1]] == s0
        # With the bias, leaving s0 costs 0.01 * (1 - shared fraction) >= 0.0025 >> 10 bands: s0 throughout.
        chosen = backend.choose_over_time(pair, simplex, cost, pair_frame, pair_bundle, 4, index.n_bundles, index, 0.01)
        np.testing.assert_array_equal(simplex[chosen], [s0, s0, s0, s0], err_msg=f"{backend}: temporal bias")


def test_blend_vertices(warp_device, case):
    index = case.index
    result = pipeline.solve(index, case.markers, vertices=False, params=PAPER)
    present = result.present[0]
    offsets, bundles, weights = index.stitching().weights(present)
    frames = np.flatnonzero(np.all(result.present == present, axis=1))
    args = (index, result.shape_ids[frames], result.weights[frames], result.residual[frames], offsets, bundles, weights)
    want = oracle.blend_vertices(*args)
    got = stages.make_backend(warp_device).blend_vertices(*args)
    # Float32 sums of float32 shapes: the neutral (up to ~15 cm on the ICT face) rounds to 1e-6;
    # each weighted displacement adds u of its size. 4u of the largest coordinate plus 1e-6 of
    # the scale bounds it.
    assert_close(f"{case.name} blend", got.reshape(got.shape[0], -1), want.reshape(want.shape[0], -1),
                 4 * 2.0**-24 * float(np.abs(want).max()) + 1e-6 * case.scale)


# ------------------------------------------------------------------------------------------
# End to end
# ------------------------------------------------------------------------------------------

def test_driver_stages_on_warp_match_the_oracle(warp_device, case):
    """pipeline.paper_stages on WarpStages, stage by stage, against the same driver on NumPy: the
    production wiring, each stage fed its own backend's previous outputs.

    Span points to float32 rounding (POSITION_RTOL); the candidates, the outside pairs and the
    choices are the oracle's (the float64 test decides and weighs, see the module docstring);
    weights to EXACT_WEIGHT_ATOL; costs to the float32 rounding of positions, as the
    neighbour-fit stage test."""
    s, index = case.staged, case.index
    warp_stages = stages.WarpStages(warp_device)
    trace = pipeline.paper_stages(warp_stages, index, warp_stages.upload_take(case.markers, s["present"]),
                                  PAPER.temporal_weight)
    host = warp_stages.to_host
    np.testing.assert_array_equal(host(trace.take.pair_frame), s["pair_frame"])
    np.testing.assert_array_equal(host(trace.take.pair_bundle), s["pair_bundle"])
    offset = np.abs(s["pair_markers"] - index.span_origin[s["pair_bundle"]]).max(axis=1)
    assert_close(f"{case.name} driver span", host(trace.spanned.points), s["spanned"],
                 POSITION_RTOL * (offset[:, None] + case.scale))
    np.testing.assert_array_equal(host(trace.hull.outside), s["outside"])
    merged = trace.candidates
    np.testing.assert_array_equal(host(merged.pair), s["all_pair"])
    np.testing.assert_array_equal(host(merged.simplex), s["all_simplex"])
    assert_close(f"{case.name} driver weights", host(merged.weights), s["all_weights"], EXACT_WEIGHT_ATOL)
    scale = float(np.nanmax(np.abs(case.markers - index.bundle_points[0][None]))) + case.scale
    assert_close(f"{case.name} driver costs", host(trace.costs.total), s["cost"], POSITION_RTOL * scale)
    np.testing.assert_array_equal(host(trace.chosen), s["chosen"])


def test_solve_end_to_end(warp_device, case):
    """pipeline.solve on Warp vs NumPy: the same choices, vertices within float32 tolerance.

    The kernels' candidates are the oracle's (float64 test and weights), so every choice and
    inside flag is the same. Should one differ, it is named, and said whether a chosen simplex is
    in the float32 rounding band of containment (what a float32 test could not decide); from
    there on, that bundle's temporal reference differs, so its later frames are not compared, nor
    the vertices of frames with any difference.
    """
    index = case.index
    want = pipeline.solve(index, case.markers, backend="numpy", params=PAPER)
    got = pipeline.solve(index, case.markers, backend=f"warp-{warp_device}", params=PAPER)
    np.testing.assert_array_equal(got.present, want.present)
    dindex = device_index(index, warp_device)
    # An inside flag flips only with a simplex in the rounding band: checked like a choice.
    differ = (got.simplex != want.simplex) | (got.inside != want.inside)
    after_first = np.cumsum(differ, axis=0) > differ  # frames after a bundle's first difference
    first = differ & ~after_first
    for f, j in np.argwhere(first):
        for s in (got.simplex[f, j], want.simplex[f, j]):
            x = pipeline.validate_markers(case.markers, index.n_bundles)[f, j]
            x = oracle.project_to_span(x[None], np.array([j]), index.span_origin, index.span_projector)
            w = oracle.barycentric_weights(x, np.array([s]), index.simplex_corners, index.simplex_matrices)[0]
            on_boundary = abs(w.min()) <= oracle.CONTAINMENT_TOLERANCE + 2 * dindex.rounding[s]
            if on_boundary:
                break
        else:
            raise AssertionError(f"{case.name}: frame {f} bundle {j}: kernel chose simplex {got.simplex[f, j]}, "
                                 f"oracle {want.simplex[f, j]}, and neither is in the rounding band there")
    assert differ.mean() <= 0.05, f"{case.name}: {differ.mean():.1%} of the choices differ"
    assert not differ.any(), f"{case.name}: {int(differ.sum())} choices differ"  # the oracle's candidates
    same = ~differ.any(axis=1)
    assert same.mean() >= 0.5, f"{case.name}: only {same.sum()} of {same.size} frames have identical choices"
    assert_close(f"{case.name} weights", got.weights[~differ], want.weights[~differ],
                 2 * dindex.rounding[np.maximum(want.simplex[~differ], 0)][:, None] + 1e-6)
    assert_close(f"{case.name} vertices", got.vertices[same].reshape(same.sum(), -1),
                 want.vertices[same].reshape(same.sum(), -1),
                 4 * 2.0**-24 * float(np.abs(want.vertices).max()) + 2e-6 * case.scale)


def test_tie_band_defaults_are_the_oracles():
    """The per-stage kernels, the driver's Warp stage and the oracle break ties within the same band."""
    import inspect

    for fn in (stages.WarpStages.choose_over_time, stages.WarpBackend.choose_over_time, oracle.choose_over_time):
        params = inspect.signature(fn).parameters
        assert params["tie_tolerance"].default == oracle.TIE_TOLERANCE, fn
        assert params["tie_relative"].default == oracle.TIE_RELATIVE, fn
    # Below the build's prune tolerance: the band never merges positions the index keeps apart.
    assert oracle.TIE_TOLERANCE < 1e-6


def test_make_backend_rejects_unknown_device():
    with pytest.raises(ValueError, match="device must be"):
        stages.make_backend("tpu")
