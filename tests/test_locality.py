"""The locality tables of the re-weighting (lgi_gpu.fallback.locality) against the exact re-weighting.

The reference is the oracle's full recompute over the present bundles (the incremental threshold
forced above 1). Tolerance 1e-12 on every weight: the tables and the merged groups evaluate the same
float64 Sibson areas on the same rows; rows they copy from the all-present solution were computed
from Voronoi cells clipped in another order (the removed site's bisector among them, which misses
the query's cell), which moves the areas by float64 rounding only (measured up to 6e-14).
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from lgi_gpu.core.model import Dataset
from lgi_gpu.fallback import reweighting
from lgi_gpu.fallback.stitching import StitchingData

TOLERANCE = 1e-12


def _dense(csr, stitching):
    offsets, ids, weights = csr
    return sp.csr_matrix((weights, ids, offsets), shape=(stitching.n_vertices, stitching.n_bundles)).toarray()


def _face_case(neutral=None):
    from lgi_gpu.datasets.ict import load_ict_face
    from lgi_gpu.datasets.layouts import default_layout

    face = load_ict_face()
    neutral = face.neutral if neutral is None else neutral
    dataset = Dataset(neutral=neutral, faces=face.faces, uv=face.uv, face_uv=face.face_uv,
                      shapes=np.zeros((1, face.neutral.shape[0], 3), np.float32), names=("zero",),
                      marker_region=int(face.narrow_face_vertex_count))
    return dataset, default_layout(dataset)


@pytest.fixture(scope="module")
def face():
    dataset, layout = _face_case()
    stitching = StitchingData.build(dataset, layout)
    # The reference: the same state re-weighted from scratch every time.
    reference = StitchingData.build(dataset, layout, distances=stitching.distances)
    return stitching, reference


def exact_reweighting(reference, present, monkeypatch):
    with monkeypatch.context() as patch:
        patch.setattr(reweighting, "INCREMENTAL_MIN_PRESENT", 1.01)
        return reference.weights(present)


def check(stitching, reference, missing, monkeypatch):
    present = np.ones(stitching.n_bundles, dtype=bool)
    present[missing] = False
    assert present.sum() >= reweighting.INCREMENTAL_MIN_PRESENT * present.size  # the locality path runs
    got = _dense(stitching.weights(present), stitching)
    want = _dense(exact_reweighting(reference, present, monkeypatch), stitching)
    difference = np.abs(got - want).max()
    assert difference <= TOLERANCE, f"{np.size(missing)} missing: max difference {difference:.3g}"
    assert not got[:, ~present].any()
    return stitching.removal_tables.groups(np.flatnonzero(~present))


def uv_delaunay_neighbours(stitching, bundle):
    offsets, neighbours = stitching.reweighting.uv_neighbours
    return neighbours[offsets[bundle]:offsets[bundle + 1]]


def test_random_missing_sets(face, monkeypatch):
    stitching, reference = face
    rng = np.random.default_rng(21)
    for n_missing in (1, 2, 4, 9, 20, 40):
        check(stitching, reference, rng.choice(stitching.n_bundles, n_missing, replace=False), monkeypatch)


def test_far_apart_markers_compose_from_their_tables(face, monkeypatch):
    stitching, reference = face
    uv = stitching.bundle_uv
    # The two bundles farthest apart in uv, and one more far from both: three lone tables.
    gap = np.linalg.norm(uv[:, None] - uv[None], axis=2)
    a, b = np.unravel_index(np.argmax(gap), gap.shape)
    c = int(np.argmax(np.minimum(gap[a], gap[b])))
    groups = check(stitching, reference, [a, b, c], monkeypatch)
    assert len(groups) == 3 and all(g.group.size == 1 for g in groups)
    assert all(g is stitching.removal_tables.single(int(g.group[0])) for g in groups)  # the tables themselves


def test_adjacent_missing_pairs(face, monkeypatch):
    stitching, reference = face
    rng = np.random.default_rng(22)
    for a in rng.choice(stitching.n_bundles, 6, replace=False):
        b = int(rng.choice(uv_delaunay_neighbours(stitching, a)))
        groups = check(stitching, reference, [a, b], monkeypatch)
        assert len(groups) == 1 and groups[0].group.size == 2  # touching: re-weighted together


def test_clusters_and_a_lone_marker(face, monkeypatch):
    stitching, reference = face
    rng = np.random.default_rng(23)
    for centre in rng.choice(stitching.n_bundles, 4, replace=False):
        cluster = np.concatenate([[centre], uv_delaunay_neighbours(stitching, centre)])
        far = int(np.argmax(np.linalg.norm(stitching.bundle_uv - stitching.bundle_uv[centre], axis=1)))
        check(stitching, reference, np.unique(np.concatenate([cluster, [far]])), monkeypatch)


def test_whole_regions(face, monkeypatch):
    stitching, reference = face
    uv = stitching.bundle_uv
    # The bundles nearest a point: a cheek, the mouth, the brow (up to the incremental threshold).
    for point, count in (((0.25, 0.5), 25), ((0.5, 0.35), 40), ((0.5, 0.7), 60)):
        region = np.argsort(np.linalg.norm(uv - np.asarray(point), axis=1))[:count]
        check(stitching, reference, region, monkeypatch)


def test_a_removal_changes_only_its_table_rows(face):
    # Locality itself: every query row outside a bundle's table is the all-present row, bit for bit.
    stitching, _ = face
    tables = stitching.removal_tables
    full = tables.full
    for bundle in (0, 37, 111):
        present = np.ones(stitching.n_bundles, dtype=bool)
        present[bundle] = False
        rows = stitching.query_rows(present)
        outside = np.ones(full.lengths.size, dtype=bool)
        outside[tables.single(bundle).rows] = False
        np.testing.assert_array_equal(rows.lengths[outside], full.lengths[outside])
        keep_full = np.repeat(outside, full.lengths)
        keep_now = np.repeat(outside, rows.lengths)
        np.testing.assert_array_equal(rows.ids[keep_now], full.ids[keep_full])
        np.testing.assert_array_equal(rows.weights[keep_now], full.weights[keep_full])
        # The table is local: a small part of the face's rows.
        assert tables.single(bundle).rows.size < 0.1 * full.lengths.size


def test_another_identity(monkeypatch):
    from lgi_gpu.datasets.ict import other_identity_dataset

    other = other_identity_dataset(7, n_poses=2)
    dataset, layout = _face_case(neutral=other.neutral)
    stitching = StitchingData.build(dataset, layout)
    reference = StitchingData.build(dataset, layout, distances=stitching.distances)
    rng = np.random.default_rng(24)
    for n_missing in (3, 12):
        check(stitching, reference, rng.choice(layout.n_bundles, n_missing, replace=False), monkeypatch)
    a = int(rng.integers(layout.n_bundles))
    check(stitching, reference, [a, int(uv_delaunay_neighbours(stitching, a)[0])], monkeypatch)


# ------------------------------------------------------------------------------------------
# The batched re-weighting: every distinct missing set of a take in one pass
# ------------------------------------------------------------------------------------------

def take_like_sets(n_bundles, seed):
    """Present sets as a take's gaps make them: runs of a few markers, overlapping in time."""
    rng = np.random.default_rng(seed)
    sets = []
    for _ in range(12):
        present = np.ones(n_bundles, dtype=bool)
        present[rng.choice(n_bundles, int(rng.integers(1, 12)), replace=False)] = False
        sets.append(present)
    sets.append(np.ones(n_bundles, dtype=bool))  # a frame with every marker
    return np.array(sets)


def test_batched_reweighting_equals_one_set_at_a_time(face, monkeypatch):
    stitching, reference = face
    presents = take_like_sets(stitching.n_bundles, 25)
    batched = stitching.weights_many(presents)
    for present, got in zip(presents, batched):
        want = _dense(exact_reweighting(reference, present, monkeypatch), stitching)
        assert np.abs(_dense(got, stitching) - want).max() <= TOLERANCE


def test_batched_reweighting_refuses_a_wrong_shape(face):
    stitching, _ = face
    with pytest.raises(ValueError, match=r"presents must be an \(S, 150\) bool array"):
        stitching.weights_many(np.ones(stitching.n_bundles, dtype=bool))
    with pytest.raises(ValueError, match="no bundle is present"):
        stitching.weights_many(np.zeros((2, stitching.n_bundles), dtype=bool))


def _warp_devices():
    warp = pytest.importorskip("warp")
    warp.init()
    cuda = pytest.param("cuda:0", marks=pytest.mark.skipif(not warp.is_cuda_available(),
                                                           reason="no CUDA device here (the GPU machine runs it: perf/device_fit.sh)"))
    return ["cpu", cuda]


@pytest.mark.parametrize("device", _warp_devices())
def test_area_kernel_matches_the_oracle(face, device):
    # The kernel sums the oracle's terms in the oracle's order in float64: equal up to the
    # compiler's contraction of a product and a sum (one rounding, 1e-16 of areas below 1).
    from lgi_gpu.fallback.sibson import half_plane_areas as oracle
    from lgi_gpu.kernels.reweight import half_plane_areas

    stitching, _ = face
    tables = stitching.removal_tables
    rng = np.random.default_rng(26)
    plans = [tables.plan_group(np.sort(rng.choice(stitching.n_bundles, k, replace=False))) for k in (1, 3, 8)]
    for plan in plans:
        pairs = plan.pending
        args = (pairs.edge_off, pairs.edges, pairs.cell_of, pairs.normal, pairs.point)
        want = oracle(*args)
        got = half_plane_areas(*args, device=device)
        assert np.any(want > 0)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)


@pytest.mark.parametrize("device", _warp_devices())
def test_batched_reweighting_on_warp(face, device, monkeypatch):
    import functools

    from lgi_gpu.kernels.reweight import half_plane_areas

    stitching, reference = face
    presents = take_like_sets(stitching.n_bundles, 27)
    # A fresh state, so the lone markers' tables are built by the kernel too.
    fresh = StitchingData.build(*_face_case(), distances=stitching.distances)
    batched = fresh.weights_many(presents, areas=functools.partial(half_plane_areas, device=device))
    for present, got in zip(presents, batched):
        want = _dense(exact_reweighting(reference, present, monkeypatch), stitching)
        assert np.abs(_dense(got, stitching) - want).max() <= TOLERANCE


def test_present_weights_of_a_take_in_one_call(small_index, monkeypatch):
    # The pipeline's batched form: one call for a take's distinct sets fills the cache; the
    # per-frame calls then return the very same arrays, and each equals its own re-weighting.
    from lgi_gpu.core import pipeline

    n = small_index.stitching().n_bundles
    rng = np.random.default_rng(28)
    masks = np.ones((6, n), dtype=bool)
    for row in masks[1:]:
        row[rng.choice(n, int(rng.integers(1, max(2, n // 4))), replace=False)] = False
    pipeline.clear_weight_cache(small_index.stitching())
    batched = pipeline.present_weights(small_index, masks)
    assert batched[0][0] is small_index.stitch_offsets  # all present: the index's own
    for mask, csr in zip(masks[1:], batched[1:]):
        again = pipeline.present_weights(small_index, mask)
        assert all(a is b for a, b in zip(again, csr))  # a cache hit
        want = exact_reweighting(small_index.stitching(), mask, monkeypatch)
        for got, expected in zip(csr, want):
            np.testing.assert_allclose(got, expected, rtol=0, atol=TOLERANCE)


def test_a_prepared_take_outlives_the_cache_size(small_index, monkeypatch):
    # More distinct sets than the cache keeps: looking them up frame after frame evicts none.
    from lgi_gpu.core import pipeline
    from lgi_gpu.stitching import nn_weights

    n = small_index.stitching().n_bundles
    monkeypatch.setattr(pipeline, "WEIGHTS_CACHE_SIZE", 3)
    masks = np.ones((6, n), dtype=bool)
    for k, row in enumerate(masks):
        row[k % n] = False
    pipeline.clear_weight_cache(small_index.stitching())
    pipeline.present_weights(small_index, masks)
    calls = []
    monkeypatch.setattr(nn_weights, "natural_neighbour_weights", lambda *a, **k: calls.append(a))
    for mask in [*masks, *masks]:
        pipeline.present_weights(small_index, mask)
    assert calls == []
