"""Rasterised natural-neighbour weights (moderngl and OpenCL) against the NumPy twin and the exact oracle.

Tolerances: the kernels and ``nn_raster_common``'s reference work on the same integer lattice, so
their counts must be equal, bit for bit. Against the exact (area) oracle the discrete weights
carry a discretisation error of about a pixel's share of a stolen area: we check that its max and
95th percentile fall as the resolution doubles, and loose absolute bounds at the resolutions used.

The platforms are created here on Mesa llvmpipe (EGL) and PoCL; a test skips only when its
platform cannot be created, and fails instead when ``CI`` or ``LGI_REQUIRE_RASTER`` is set.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np
import pytest
import scipy.sparse as sp
from scipy import ndimage

from lgi_gpu.core.model import BundleLayout, Dataset
from lgi_gpu.core.pipeline import SolveParams  # noqa: E402
from lgi_gpu.fallback import stitching as st
from lgi_gpu.kernels import nn_raster_common as common
from lgi_gpu.stitching import nn_weights
from lgi_gpu.stitching.nn_weights import NaturalNeighbourSession, natural_neighbour_weights

PAPER = SolveParams(method="paper")  # the paper's solve, whose internals these tests check

METHODS = ("moderngl", "opencl")
REQUIRE = bool(os.environ.get("CI") or os.environ.get("LGI_REQUIRE_RASTER"))


@pytest.fixture(scope="module", params=METHODS)
def method(request):
    ok, why = nn_weights.platform_available(request.param)
    if not ok:
        if REQUIRE:
            pytest.fail(f"{request.param} must run here (CI/LGI_REQUIRE_RASTER set) but: {why}")
        pytest.skip(f"{request.param} unavailable: {why}")
    return request.param


def raster_class(method):
    if method == "moderngl":
        from lgi_gpu.kernels.nn_raster_gl import GLRaster

        return GLRaster
    from lgi_gpu.kernels.nn_raster_cl import CLRaster

    return CLRaster


def dense(offsets, ids, weights, n_cols):
    """CSR weights (repeated ids summed) as a dense (rows, n_cols) array."""
    return sp.csr_matrix((weights, ids, offsets), shape=(len(offsets) - 1, n_cols)).toarray()


def errors(a, b):
    """Per-row max abs difference of two dense weight arrays -> (max, p95)."""
    e = np.abs(a - b).max(axis=1)
    return float(e.max()), float(np.percentile(e, 95))


def holed_square(n=21, hole=(0.2, 0.8, 0.45, 0.6)):
    """(T, 3, 2) triangles of the unit square on an n x n grid, without those whose centroid is in ``hole``."""
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    p = np.stack([x.ravel(), y.ravel()], 1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    tri = p[np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])]
    centre = tri.mean(axis=1)
    x0, x1, y0, y1 = hole
    inside = (centre[:, 0] > x0) & (centre[:, 0] < x1) & (centre[:, 1] > y0) & (centre[:, 1] < y1)
    return tri[~inside]


def all_candidates(n_queries, n_sites):
    return np.arange(n_queries + 1) * n_sites, np.tile(np.arange(n_sites), n_queries)


# ------------------------------------------------------------------------------------------
# Kernels against their NumPy twin: bit-exact counts
# ------------------------------------------------------------------------------------------

def test_counts_equal_numpy_twin(method):
    rng = np.random.default_rng(3)
    sites, queries = rng.random((25, 2)), rng.random((200, 2))
    domain = (-0.05, -0.05, 1.05, 1.1)
    grid = common.RasterGrid.make(domain, 96, len(queries))
    mask = common.chart_mask_reference(grid, holed_square())
    # Random candidate rows (some empty), as the stitching's owner + neighbours would be.
    degree = rng.integers(0, 7, size=len(queries))
    offsets = np.concatenate([[0], np.cumsum(degree)])
    cand = np.concatenate([rng.choice(len(sites), k, replace=False) for k in degree])
    raster = raster_class(method)(domain, queries, 96, mask=mask)
    try:
        np.testing.assert_array_equal(raster.mask(), mask)
        labels, dist = raster.label_map(sites)
        ref_labels, ref_dist = common.label_map_reference(grid, mask, grid.snap(sites))
        np.testing.assert_array_equal(labels, ref_labels)
        np.testing.assert_array_equal(dist, ref_dist)
        got = raster.counts(sites, offsets, cand)
        want = common.steal_counts_reference(grid, mask, grid.snap(sites), grid.snap(queries), offsets, cand)
        bad = np.flatnonzero(got != want)
        assert bad.size == 0, f"{bad.size} slots differ, first {bad[:5]}: {got[bad[:5]]} vs {want[bad[:5]]}"
        assert want.sum() > 0
        # A second frame with other sites reuses the cached buffers.
        sites2 = rng.random((40, 2))
        offsets2, cand2 = all_candidates(len(queries), len(sites2))
        want2 = common.steal_counts_reference(grid, mask, grid.snap(sites2), grid.snap(queries), offsets2, cand2)
        np.testing.assert_array_equal(raster.counts(sites2, offsets2, cand2), want2)
    finally:
        raster.release()


def test_span_counts_equal_numpy_twin(method):
    # The per-frame form: labels carry global site ids, rows are spans into a device-resident base
    # (its counts kept from the base frame, recounted only in cells that grew) followed by this
    # frame's extra slots, in another order than the reference's CSR.
    rng = np.random.default_rng(5)
    n_global = 40
    sites_all, queries = rng.random((n_global, 2)), rng.random((150, 2))
    domain = (-0.05, -0.05, 1.05, 1.05)
    grid = common.RasterGrid.make(domain, 80, len(queries))
    mask = common.chart_mask_reference(grid, holed_square())
    snap_q = grid.snap(queries)

    def reference(ids, rows):
        """Counts of the CSR ``rows`` (global ids) with only the sites ``ids`` present."""
        local = np.full(n_global, -1)
        local[ids] = np.arange(ids.size)
        offsets = np.concatenate([[0], np.cumsum([len(r) for r in rows])])
        cand = local[np.concatenate(rows)] if offsets[-1] else np.zeros(0, np.int64)
        # A candidate absent from the frame steals nothing: count it against a dummy site.
        keep = cand >= 0
        counts = np.zeros(cand.size, np.int64)
        sub_off = np.concatenate([[0], np.cumsum([np.count_nonzero(local[r] >= 0) for r in rows])])
        counts[keep] = common.steal_counts_reference(grid, mask, grid.snap(sites_all[ids]), snap_q, sub_off,
                                                     cand[keep])
        return offsets, counts

    # Base: every site present, each row reversed and the rows laid out back to front.
    base_rows = [rng.choice(n_global, rng.integers(0, 7), replace=False) for _ in queries]
    order = np.arange(len(queries))[::-1]
    base = np.concatenate([base_rows[q][::-1] for q in order])
    base_start = np.concatenate([[0], np.cumsum([len(base_rows[q]) for q in order])])[:-1][np.argsort(order)]
    base_len = np.array([len(r) for r in base_rows])
    _, q_counts = reference(np.arange(n_global), [r[::-1] for r in base_rows])
    base_counts = np.zeros(base.size, np.int64)
    base_counts[np.concatenate([np.arange(a, a + n) for a, n in zip(base_start, base_len)])] = q_counts
    assert base_counts.sum() > 0
    raster = raster_class(method)(domain, queries, 80, mask=mask)
    try:
        raster.set_base(sites_all, np.arange(n_global), base, base_counts)
        for n_missing, n_extra in ((3, 10), (8, 120)):  # 120: the extra outgrows the buffer, the base goes in again
            live = np.sort(rng.choice(n_global, n_global - n_missing, replace=False))
            moved = rng.choice(len(queries), n_extra, replace=False)
            rows = [rng.choice(live, rng.integers(0, 7), replace=False) for _ in moved]
            extra = np.concatenate(rows)
            extra_start = base.size + np.concatenate([[0], np.cumsum([len(r) for r in rows])])[:-1]
            spans = np.stack([base_start, base_start + base_len], axis=1)
            spans[moved, 0] = extra_start
            spans[moved, 1] = extra_start + [len(r) for r in rows]
            got = raster.span_counts(sites_all[live], live, spans, extra)
            assert got.shape == (base.size + extra.size,)
            pool = np.concatenate([base, extra])
            frame_rows = [pool[a:b] for a, b in spans]
            _, want = reference(live, frame_rows)
            covered = np.concatenate([np.arange(a, b) for a, b in spans])
            bad = np.flatnonzero(got[covered] != want)
            assert bad.size == 0, f"{bad.size} slots differ, first {bad[:5]}"
            # Both kinds of base slot occur: on cells that grew (recounted) and on cells that did not
            # (kept), each with pixels stolen.
            old_labels, _ = common.label_map_reference(grid, mask, grid.snap(sites_all))
            new_labels, _ = common.label_map_reference(grid, mask, grid.snap(sites_all[live]))
            grew = np.zeros(n_global, dtype=bool)
            new_ids = np.where(new_labels >= 0, live[np.maximum(new_labels, 0)], -1)
            grew[new_ids[(new_ids >= 0) & (new_ids != old_labels)]] = True
            in_base = covered < base.size
            stolen = got[covered] > 0
            assert np.any(in_base & stolen & grew[pool[covered]]) and np.any(in_base & stolen & ~grew[pool[covered]])
        # The CSR form still works beside it (its own buffers), and a base with wrong counts shows
        # in the rows it keeps.
        present_rows = [r[np.isin(r, live)] for r in frame_rows]
        present_off, present_want = reference(live, present_rows)
        local_rows = np.concatenate([np.searchsorted(live, r) for r in present_rows])
        np.testing.assert_array_equal(raster.counts(sites_all[live], present_off, local_rows), present_want)
        raster.set_base(sites_all, np.arange(n_global), base, base_counts + 1)
        wrong = raster.span_counts(sites_all[live], live, spans, extra)
        assert np.any(wrong[covered] != want)
    finally:
        raster.release()


def test_chart_mask(method):
    domain = (-0.05, -0.05, 1.05, 1.05)
    tri = holed_square()
    raster = raster_class(method)(domain, np.zeros((1, 2)), 128, chart=tri)
    try:
        got = raster.mask()
    finally:
        raster.release()
    want = common.chart_mask_reference(common.RasterGrid.make(domain, 128, 1), tri)
    if method == "opencl":
        np.testing.assert_array_equal(got, want)  # the same integer edge test
    else:
        # The GL rasteriser's tie rule differs only on pixel centres on a chart edge.
        differ = got != want
        edge = want & ~ndimage.binary_erosion(want) | ~want & ndimage.binary_dilation(want)
        assert differ.sum() <= 0.01 * want.sum() and not np.any(differ & ~edge), f"{differ.sum()} pixels differ"
    centres = common.RasterGrid.make(domain, 128, 1).pixel_centres()
    in_hole = (centres[..., 0] > 0.21) & (centres[..., 0] < 0.79) & (centres[..., 1] > 0.46) & (centres[..., 1] < 0.59)
    solid = (np.abs(centres[..., 0] - 0.5) < 0.45) & (centres[..., 1] > 0.65) & (centres[..., 1] < 0.95)
    assert not np.any(got & in_hole) and np.all(got[solid])


# ------------------------------------------------------------------------------------------
# Random sites: convergence to the exact Sibson coordinates
# ------------------------------------------------------------------------------------------

def test_random_sites_converge_to_oracle(method):
    rng = np.random.default_rng(7)
    sites, queries = rng.random((30, 2)), rng.random((300, 2))
    domain = (-0.05, -0.05, 1.05, 1.05)
    offsets, cand = all_candidates(len(queries), len(sites))
    exact = dense(*st.sibson_weights(sites, queries, (offsets, cand), domain=domain), len(sites))
    results = []
    for resolution in (64, 128, 256):
        raster = raster_class(method)(domain, queries, resolution)
        try:
            counts = raster.counts(sites, offsets, cand).reshape(len(queries), len(sites))
        finally:
            raster.release()
        weights = counts / counts.sum(axis=1, keepdims=True)
        results.append(errors(weights, exact))
    (max64, p64), (max128, p128), (max256, p256) = results
    assert p256 < p128 < p64, results
    assert max256 < max64, results
    assert p256 < 0.01 and max256 < 0.05, results


# ------------------------------------------------------------------------------------------
# The ICT face through the session
# ------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def ict_case():
    from lgi_gpu.datasets import ict, layouts

    face = ict.load_ict_face()
    dataset = Dataset(neutral=face.neutral, faces=face.faces, uv=face.uv, face_uv=face.face_uv,
                      shapes=np.zeros((1, face.n_vertices, 3), np.float32), names=("neutral",))
    layout = layouts.default_layout(face)
    stitching = st.StitchingData.build(dataset, layout)
    rng = np.random.default_rng(11)
    present = np.ones(layout.n_bundles, dtype=bool)
    present[rng.choice(layout.n_bundles, 10, replace=False)] = False
    exact = dense(*stitching.weights(), layout.n_bundles)
    exact_missing = dense(*stitching.weights(present), layout.n_bundles)
    return dataset, layout, stitching, present, exact, exact_missing


def check_rows(offsets, ids, weights, stitching, present):
    assert offsets.shape == (stitching.n_vertices + 1,) and offsets[0] == 0 and offsets[-1] == ids.size
    assert np.all(np.isfinite(weights)) and np.all(weights > 0)
    sums = np.add.reduceat(weights, offsets[:-1])
    np.testing.assert_allclose(sums, 1.0, rtol=0, atol=1e-12)
    rows = np.repeat(np.arange(stitching.n_vertices), np.diff(offsets))
    assert np.all(np.diff(ids)[np.diff(rows) == 0] > 0), "ids must be sorted and unique within a row"
    assert np.all(present[ids]), "weight on a missing bundle"
    # Pinned vertices: their bundle alone, weight exactly 1 (shared by the bundles pinning it, if several).
    pins = {}
    for j in np.flatnonzero(present):
        for v in stitching.pinned[j][stitching.pinned[j] >= 0]:
            pins.setdefault(int(v), set()).add(int(j))
    for v, bundles in pins.items():
        lo, hi = offsets[v], offsets[v + 1]
        assert list(ids[lo:hi]) == sorted(bundles), f"pinned vertex {v} of bundles {bundles}"
        assert np.all(weights[lo:hi] == 1.0 / len(bundles)), f"pinned vertex {v} of bundles {bundles}"


def test_ict_box_converges_to_oracle(method, ict_case):
    dataset, layout, stitching, present, exact, exact_missing = ict_case
    # The oracle's box, no chart mask, on both sides.
    stitching = dataclasses.replace(stitching, uv_triangles=None, chart=None)
    exact = dense(*stitching.weights(), layout.n_bundles)
    exact_missing = dense(*stitching.weights(present), layout.n_bundles)
    all_present = np.ones(layout.n_bundles, dtype=bool)
    results = []
    for resolution in (128, 256):
        session = NaturalNeighbourSession(stitching, method=method, resolution=resolution)
        try:
            assert session.method == method
            out = session.weights()
            assert out.method == method
            check_rows(*out, stitching, all_present)
            results.append(errors(dense(*out, layout.n_bundles), exact))
            missing = session.weights(present)
            check_rows(*missing, stitching, present)
            results.append(errors(dense(*missing, layout.n_bundles), exact_missing))
        finally:
            session.close()
    (max128, p128), (max128m, p128m), (max256, p256), (max256m, p256m) = results
    assert p256 < p128 and max256 < max128, results
    assert p256m < p128m and max256m < max128m, results
    assert p256 < 0.04 and p256m < 0.04 and max256 < 0.15, results


def test_ict_chart_converges_to_oracle(method, ict_case):
    # The oracle clips its Sibson cells to the chart as the rasteriser masks its pixels: one
    # definition, so the rasterised weights close in on the oracle's everywhere, the holes' and
    # the border's neighbourhoods included.
    dataset, layout, stitching, present, exact, exact_missing = ict_case
    assert stitching.chart is not None
    results = []
    for resolution in (128, 256, 512):
        session = NaturalNeighbourSession(stitching, method=method, resolution=resolution)
        try:
            results.append(errors(dense(*session.weights(), layout.n_bundles), exact))
            results.append(errors(dense(*session.weights(present), layout.n_bundles), exact_missing))
        finally:
            session.close()
    (max128, p128), (max128m, p128m), (max256, p256), (max256m, p256m), (max512, p512), (max512m, p512m) = results
    assert p512 < p256 < p128 and max512 < max128, results
    assert p512m < p256m < p128m and max512m < max128m, results
    # About halving per doubling (measured p95 0.077 / 0.027 / 0.012, max 0.23 / 0.11 / 0.03); with
    # the chart on the rasteriser's side only the p95 stayed at 0.035-0.066 up to 2048 pixels.
    assert p512 < 0.02 and p512m < 0.02 and max512 < 0.05, results


def test_ict_chart_holes_never_count(method, ict_case):
    dataset, layout, stitching, present, exact, _ = ict_case
    session = NaturalNeighbourSession(stitching, method=method, resolution=256, chart=dataset)
    try:
        out = session.weights()
        mask, grid = session.raster.mask(), session.raster.grid
        check_rows(*out, stitching, np.ones(layout.n_bundles, dtype=bool))
        missing = session.weights(present)
        check_rows(*missing, stitching, present)
    finally:
        session.close()
    # The mouth: the largest hole of the chart mask not touching the raster's border.
    labels, count = ndimage.label(~mask)
    border = set(np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]])))
    inner = [k for k in range(1, count + 1) if k not in border]
    assert inner, "the chart mask has no hole"
    mouth = max(inner, key=lambda k: np.count_nonzero(labels == k))
    centres = grid.pixel_centres()[labels == mouth]
    (x0, y0), (x1, y1) = centres.min(axis=0), centres.max(axis=0)
    assert 0.3 < x0 < x1 < 0.7 and y1 - y0 < 0.1
    weights = dense(*out, layout.n_bundles)
    uv, vertex = stitching.query_uv, stitching.query_vertex
    # Vertices near the mouth (the inner lips' uvs fold around the hole, so which lip a vertex is
    # on is its geodesic owner, not its side of the hole in uv): they take weight only from their
    # owner and its geodesic neighbours, never from a bundle that is near in uv but across the mouth.
    near = np.unique(vertex[(uv[:, 0] > x0 - 0.03) & (uv[:, 0] < x1 + 0.03)
                            & (uv[:, 1] > y0 - 0.03) & (uv[:, 1] < y1 + 0.03)])
    adj_off, adj = stitching.adjacency
    crossing = 0
    for v in near:
        owner = stitching.owner[v]
        allowed = np.zeros(layout.n_bundles, dtype=bool)
        allowed[owner] = True
        allowed[adj[adj_off[owner]:adj_off[owner + 1]]] = True
        assert np.all(weights[v, ~allowed] == 0), f"vertex {v} near the mouth takes weight across it"
        # Bundles closer in uv than the owner's farthest neighbour but not geodesic neighbours exist
        # here: the restriction does work.
        crossing += np.count_nonzero(~allowed & (np.linalg.norm(stitching.bundle_uv - uv[vertex == v][0], axis=1)
                                                 < 0.08))
    assert near.size > 50 and crossing > 0
    # Away from the chart's border and holes the chart mask changes nothing but discretisation.
    diff = np.abs(weights - exact).max(axis=1)
    inside = np.unique(vertex[(np.abs(uv - 0.5).max(axis=1) < 0.3)
                              & ((uv[:, 0] < x0 - 0.1) | (uv[:, 0] > x1 + 0.1) | (np.abs(uv[:, 1] - y0) > 0.1))])
    assert np.percentile(diff[inside], 95) < 0.04


def test_hole_pixels_take_no_area(method):
    # A slot hole swallows the whole region q would steal from B: no weight from B with the chart,
    # some with the oracle's box.
    sites = np.array([[0.5, 0.25], [0.5, 0.75], [0.1, 0.5], [0.9, 0.5]])
    queries = np.array([[0.5, 0.42]])
    domain = (-0.05, -0.05, 1.05, 1.05)
    offsets, cand = all_candidates(1, 4)
    exact = dense(*st.sibson_weights(sites, queries, (offsets, cand), domain=domain), 4)[0]
    assert exact[1] > 0.01
    clipped = dense(*st.sibson_weights(sites, queries, (offsets, cand), domain=domain,
                                       chart=st.uv_chart(holed_square())), 4)[0]
    assert clipped[1] == 0.0  # the oracle clipped to the chart: B's stolen part is all hole
    Raster = raster_class(method)
    for chart, want in ((None, exact), (holed_square(), clipped)):
        raster = Raster(domain, queries, 256, chart=chart)
        try:
            counts = raster.counts(sites, offsets, cand)
        finally:
            raster.release()
        w = counts / counts.sum()
        # A 256-pixel raster: a pixel's share of the stolen areas (about 0.1 of the unit square).
        np.testing.assert_allclose(w, want, rtol=0, atol=0.01, err_msg=f"chart: {chart is not None}")


# ------------------------------------------------------------------------------------------
# Per-frame re-weighting: the incremental path against the full rebuild
# ------------------------------------------------------------------------------------------

def random_face(seed, n=24, n_bundles=40):
    """A synthetic face with random sites: an n x n jittered grid with a slot hole and a UV seam
    down the middle (seam vertices carry two uvs), a detached 4 x 4 patch holding the last bundle
    (its vertices are lost when that bundle is missing), a detached triangle and an unused vertex
    that no bundle reaches; bundles at random points of random triangles (a few on a vertex)."""
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    grid = np.stack([x.ravel(), y.ravel()], 1) + rng.uniform(-0.3, 0.3, (n * n, 2)) / n
    ids = np.arange(n * n).reshape(n, n)
    a, b, c, d = ids[:-1, :-1].ravel(), ids[1:, :-1].ravel(), ids[1:, 1:].ravel(), ids[:-1, 1:].ravel()
    tri = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    centre = grid[tri].mean(axis=1)
    tri = tri[~((np.abs(centre[:, 0] - 0.5) < 0.25) & (np.abs(centre[:, 1] - 0.55) < 0.03))]
    # The right half's uvs are shifted: vertices of the seam column get a second uv.
    right = np.flatnonzero(ids.ravel() // n >= n // 2)
    uv_right = np.full(n * n, -1)
    uv_right[right] = n * n + np.arange(right.size)
    face_uv = tri.copy()
    in_right = np.all(tri // n >= n // 2, axis=1)
    face_uv[in_right] = uv_right[tri[in_right]]
    px, py = np.meshgrid(np.linspace(0, 0.2, 4), np.linspace(0, 0.2, 4), indexing="ij")
    patch = np.stack([px.ravel(), py.ravel()], 1) + [1.2, 0.3]
    pid = n * n + np.arange(16).reshape(4, 4)
    pa, pb, pc, pd = pid[:-1, :-1].ravel(), pid[1:, :-1].ravel(), pid[1:, 1:].ravel(), pid[:-1, 1:].ravel()
    patch_tri = np.concatenate([np.stack([pa, pb, pc], 1), np.stack([pa, pc, pd], 1)])
    lone, lone_tri = np.array([[1.2, 0.7], [1.3, 0.7], [1.25, 0.8]]), n * n + 16 + np.arange(3)[None]
    xy = np.concatenate([grid, patch, lone, [[1.4, 1.0]]])
    n_uv = n * n + right.size
    dataset = Dataset(neutral=np.concatenate([xy, 0.05 * np.sin(3 * xy[:, :1])], axis=1),
                      faces=np.concatenate([tri, patch_tri, lone_tri]),
                      uv=np.concatenate([grid, grid[right] + [0.08, 0.0], patch, lone, [[1.4, 1.0]]]),
                      face_uv=np.concatenate([face_uv, patch_tri - n * n + n_uv, lone_tri - n * n + n_uv]),
                      shapes=np.zeros((1, len(xy), 3)), names=("neutral",))
    bary = rng.dirichlet(np.ones(3), n_bundles - 1)
    bary[:5] = np.eye(3)[rng.integers(0, 3, 5)]
    layout = BundleLayout(tuple(f"b{k}" for k in range(n_bundles)),
                          np.concatenate([tri[rng.choice(len(tri), n_bundles - 1, replace=False)], patch_tri[[4]]]),
                          np.concatenate([bary, [[0.2, 0.3, 0.5]]]))
    return st.StitchingData.build(dataset, layout)


def assert_incremental_equals_full(session, sets):
    """Each set through the incremental path (all present between them) equals the full rebuild.

    Tolerance: offsets and ids exactly equal; weights within 1e-12 (both paths sum the same
    floats in the same order, so they agree to the last bit here; the bound allows a reordered
    summation). Returns the :attr:`NaturalNeighbourSession.rebuilt` of each set.
    """
    stitching = session.stitching
    rebuilt = []
    for present in sets:
        full = session.weights(present, incremental=False)
        fast = session.weights(present)
        rebuilt.append(dict(session.rebuilt))
        check_rows(*fast, stitching, present)
        np.testing.assert_array_equal(fast[0], full[0])
        np.testing.assert_array_equal(fast[1], full[1])
        np.testing.assert_allclose(fast[2], full[2], rtol=0, atol=1e-12)
        # The returned arrays are the caller's: scribbling on them changes no later frame.
        fast[1][:] = 0
        fast[2][:] = -1.0
        again = session.weights(present)
        np.testing.assert_array_equal(again[1], full[1])
        np.testing.assert_allclose(again[2], full[2], rtol=0, atol=1e-12)
        everyone = session.weights()
        np.testing.assert_allclose(everyone[2], session.weights(incremental=False)[2], rtol=0, atol=1e-12)
    return rebuilt


def test_incremental_equals_full_ict(method, ict_case):
    dataset, layout, stitching, _, _, _ = ict_case
    rng = np.random.default_rng(23)
    sets = []
    for missing in (1, 1, 5, 5, 10, 10):
        present = np.ones(layout.n_bundles, dtype=bool)
        present[rng.choice(layout.n_bundles, missing, replace=False)] = False
        sets.append(present)
    # A whole region: the 15 bundles nearest one bundle in uv.
    region = np.ones(layout.n_bundles, dtype=bool)
    region[np.argsort(np.linalg.norm(stitching.bundle_uv - stitching.bundle_uv[40], axis=1))[:15]] = False
    sets.append(region)
    session = NaturalNeighbourSession(stitching, method=method, resolution=256, chart=dataset)
    try:
        rebuilt = assert_incremental_equals_full(session, sets)
    finally:
        session.close()
    # The fast path did rebuild only part of the face, and did meet rows whose counts alone moved.
    assert all(r["vertices"] < stitching.n_vertices // 2 for r in rebuilt[:4]), rebuilt
    assert all(r["queries"] > 0 for r in rebuilt), rebuilt
    assert sum(r["stale"] for r in rebuilt) > 0, rebuilt


@pytest.mark.parametrize("seed", [0, 1])
def test_incremental_equals_full_random_sites(method, seed):
    stitching = random_face(seed)
    J = stitching.n_bundles
    assert np.count_nonzero(stitching.owner < 0) == 4  # the lone triangle and the unused vertex
    assert np.any(np.bincount(stitching.query_vertex) > 1)  # seam vertices
    rng = np.random.default_rng(seed)
    sets = []
    for missing in (1, 2, 3, 6, 10, 15, 25):  # 25 of 40: below the incremental threshold
        present = np.ones(J, dtype=bool)
        present[rng.choice(J, missing, replace=False)] = False
        sets.append(present)
    patch = np.ones(J, dtype=bool)
    patch[[J - 1, 0]] = False  # the patch's vertices are lost: they take their nearest bundle
    sets.append(patch)
    shared = np.flatnonzero(np.bincount(stitching.pinned[stitching.pinned >= 0], minlength=stitching.n_vertices) > 1)
    if shared.size:  # a vertex two bundles pin: drop one of them
        present = np.ones(J, dtype=bool)
        present[np.flatnonzero(np.any(stitching.pinned == shared[0], axis=1))[0]] = False
        sets.append(present)
    session = NaturalNeighbourSession(stitching, method=method, resolution=128)
    try:
        rebuilt = assert_incremental_equals_full(session, sets + sets[::-1])
        lost = stitching.n_vertices - 16 - 4
        out = session.weights(patch)
        rows = np.repeat(np.arange(stitching.n_vertices), np.diff(out[0]))
        patch_rows = (rows >= lost) & (rows < lost + 16)
        assert np.all(out[2][patch_rows] == 1.0) and np.all(np.diff(out[0])[lost:lost + 16] == 1)
    finally:
        session.close()
    assert rebuilt[0]["vertices"] < stitching.n_vertices // 2, rebuilt


def test_slot_weights_independent_of_row_order():
    # The full rebuild lists each row owner first, the incremental path in ascending bundle order:
    # the special rows must come out the same. Row 0: on two sites, the owner (2) among them;
    # row 1: on two sites, not the owner's; row 2: steals nothing (takes its owner); row 3: plain.
    session = NaturalNeighbourSession(small_stitching(), method="exact")
    J = session.stitching.n_bundles
    session._on_site = np.sort(np.array([0 * J + 2, 0 * J + 0, 1 * J + 0, 1 * J + 1]))
    session._near_site = np.zeros(session.stitching.query_vertex.size, dtype=bool)
    session._near_site[[0, 1]] = True
    owners = np.array([2, 2, 1, 1])
    counts = {0: [5, 1, 4], 1: [2, 3, 6], 2: [0, 0, 0], 3: [1, 2, 7]}
    results = []
    for rows in ([[o] + [b for b in range(3) if b != o] for o in owners], [list(range(3))] * 4):
        cand = np.concatenate(rows)
        offsets = np.arange(5) * 3
        row = np.repeat(np.arange(4), 3)
        first = cand == owners[row]
        got = session._slot_weights(offsets, row, first, np.array([counts[r][b] for r, b in zip(row, cand)]), cand,
                                    np.arange(4))
        dense_w = np.zeros((4, 3))
        dense_w[row, cand] = got
        results.append(dense_w)
    np.testing.assert_array_equal(results[0], results[1])
    np.testing.assert_array_equal(results[0][:3], [[0, 0, 1], [1, 0, 0], [0, 1, 0]])
    np.testing.assert_allclose(results[0][3], np.array([1, 2, 7]) / 10, rtol=0, atol=1e-15)


# ------------------------------------------------------------------------------------------
# The public function: methods, caching, absent platforms
# ------------------------------------------------------------------------------------------

def test_exact_and_cached_sessions(ict_case):
    dataset, layout, stitching, present, exact, exact_missing = ict_case
    out = natural_neighbour_weights(stitching, present, method="exact")
    assert out.method == "exact"
    for a, b in zip(out, stitching.weights(present)):
        np.testing.assert_array_equal(a, b)
    auto = natural_neighbour_weights(stitching, present, method="auto", resolution=128)
    assert auto.method in ("moderngl", "opencl", "exact")
    check_rows(*auto, stitching, present)
    again = natural_neighbour_weights(stitching, present, method="auto", resolution=128)
    assert again.method == auto.method
    cached = [e for e in nn_weights._SESSIONS if e[0]() is stitching and e[1] == "auto"]
    assert len(cached) == 1
    with pytest.raises(ValueError, match="method must be one of"):
        natural_neighbour_weights(stitching, method="vulkan")
    with pytest.raises(ValueError, match="present must be"):
        natural_neighbour_weights(stitching, np.ones(3, bool), method="auto", resolution=128)
    with pytest.raises(ValueError, match="resolution must be"):
        NaturalNeighbourSession(stitching, method="opencl", resolution=4)


def small_stitching():
    x, y = np.meshgrid(np.linspace(0, 1, 9), np.linspace(0, 1, 9))
    vertices = np.stack([x.ravel(), y.ravel(), np.zeros(81)], 1)
    idx = np.arange(81).reshape(9, 9)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    triangles = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    dataset = Dataset(vertices, triangles, vertices[:, :2], triangles, np.zeros((1, 81, 3)), ("dummy",))
    from lgi_gpu.core.model import BundleLayout

    layout = BundleLayout.from_vertices(["a", "b", "c"], [10, 40, 70])
    return st.StitchingData.build(dataset, layout)


def test_absent_platforms_raise_or_fall_back(monkeypatch):
    moderngl = pytest.importorskip("moderngl")
    cl = pytest.importorskip("pyopencl")
    stitching = small_stitching()

    def no_egl(*args, **kwargs):
        raise Exception("eglGetDisplay failed (simulated)")

    def no_icd():
        raise RuntimeError("clGetPlatformIDs failed: PLATFORM_NOT_FOUND_KHR (simulated)")

    monkeypatch.setattr(moderngl, "create_standalone_context", no_egl)
    monkeypatch.setattr(cl, "get_platforms", no_icd)
    with pytest.raises(ValueError, match=r"moderngl.*EGL OpenGL 4\.3 context.*eglGetDisplay failed"):
        NaturalNeighbourSession(stitching, method="moderngl", resolution=64)
    with pytest.raises(ValueError, match=r"opencl.*no OpenCL platform found.*PLATFORM_NOT_FOUND"):
        natural_neighbour_weights(stitching, method="opencl", resolution=64)
    session = NaturalNeighbourSession(stitching, method="auto", resolution=64)
    assert session.method == "exact" and set(session.fallbacks) == {"moderngl", "opencl"}
    out = session.weights()
    assert out.method == "exact"
    for a, b in zip(out, stitching.weights()):
        np.testing.assert_array_equal(a, b)
    assert nn_weights.platform_available("moderngl")[0] is False


def test_opencl_skips_a_device_whose_compiler_fails(monkeypatch):
    # A listed device whose compiler refuses every program (PoCL's wheel on a CPU newer than its LLVM:
    # "unknown target CPU 'generic'") is passed over for one that builds; with none, one line says why.
    cl = pytest.importorskip("pyopencl")
    from lgi_gpu.kernels import nn_raster_cl

    class FakePlatform:
        def __init__(self, name, devices):
            self.name, self.version, self._devices = name, "OpenCL 3.0 fake", devices

        def get_devices(self):
            return self._devices

    class FakeDevice:
        type = cl.device_type.CPU

        def __init__(self, name, builds):
            self.name, self.builds, self.platform = name, builds, None

    built = []

    class FakeProgram:
        def __init__(self, ctx, source):
            self.device = ctx

        def build(self):
            built.append(self.device.name)
            if not self.device.builds:
                raise RuntimeError("clBuildProgram failed: BUILD_PROGRAM_FAILURE\n\nerror: unknown target CPU "
                                   "'generic'\nDevice failed to build the program")
            return self

    def platforms_of(*devices):
        platforms = []
        for i, device in enumerate(devices):
            platform = FakePlatform(f"fake {i}", [device])
            device.platform = platform
            platforms.append(platform)
        return platforms

    broken, working = FakeDevice("broken CPU", False), FakeDevice("working CPU", True)
    monkeypatch.setattr(nn_raster_cl, "_probed", {})
    monkeypatch.setattr(cl, "Program", FakeProgram)
    monkeypatch.setattr(cl, "Context", lambda devices: devices[0])
    monkeypatch.setattr(cl, "CommandQueue", lambda ctx: ("queue on", ctx.name))
    monkeypatch.setattr(cl, "get_platforms", lambda: platforms_of(broken, working))
    ctx, queue = nn_raster_cl.create_context()
    assert ctx is working and queue == ("queue on", "working CPU")
    assert built == ["broken CPU", "working CPU"]
    nn_raster_cl.create_context()
    assert built == ["broken CPU", "working CPU"], "each device's compiler is probed once a process"

    monkeypatch.setattr(nn_raster_cl, "_probed", {})
    monkeypatch.setattr(cl, "get_platforms", lambda: platforms_of(FakeDevice("broken CPU", False)))
    with pytest.raises(common.PlatformUnavailable, match=r"no OpenCL device here can build kernels \('broken CPU': "
                                                  r"error: unknown target CPU 'generic'\).*pocl-opencl-icd") as err:
        nn_raster_cl.create_context()
    assert "\n" not in str(err.value)
    ok, why = nn_weights.platform_available("opencl")
    assert not ok and "unknown target CPU" in why
    session = NaturalNeighbourSession(small_stitching(), method="auto", resolution=64)
    assert "opencl" in session.fallbacks and session.method in ("exact", "moderngl")


def test_auto_prefers_opencl_on_a_gpu(monkeypatch):
    # Both platforms claiming a GPU: "auto" takes OpenCL, measured far faster than moderngl on the
    # NVIDIA GL driver; moderngl is only tried when OpenCL is absent or not a GPU.
    tried = []

    class FakeRaster:
        def __init__(self, name, is_gpu):
            self.name, self.is_gpu, self.renderer = name, is_gpu, f"fake {name}"

        def release(self):
            pass

    def fake_make(gpus):
        def make(method, stitching, resolution, chart):
            tried.append(method)
            return FakeRaster(method, method in gpus)
        return make

    stitching = small_stitching()
    monkeypatch.setattr(nn_weights, "_make_raster", fake_make({"moderngl", "opencl"}))
    assert NaturalNeighbourSession(stitching, method="auto", resolution=64).method == "opencl"
    assert tried == ["opencl"]
    tried.clear()
    monkeypatch.setattr(nn_weights, "_make_raster", fake_make({"moderngl"}))
    session = NaturalNeighbourSession(stitching, method="auto", resolution=64)
    assert session.method == "moderngl" and tried == ["opencl", "moderngl"]
    assert session.fallbacks["opencl"] == "not a GPU: fake opencl"


# ------------------------------------------------------------------------------------------
# End to end: an index built with rasterised weights, solved with markers dropping out
# ------------------------------------------------------------------------------------------

# numpy solves in float64: a present bundle is reproduced to rounding (1e-9 on this 4-unit grid).
# warp-cpu blends float32 shapes: positions of magnitude <= 4 round to ~5e-7, a handful of
# operations stay well inside 1e-5.
PASS_THROUGH_ATOL = {"numpy": 1e-9, "warp-cpu": 1e-5}


@pytest.mark.parametrize("backend", sorted(PASS_THROUGH_ATOL))
def test_solve_with_dropped_markers_passes_through_every_present_one(method, backend, small_dataset, small_layout):
    from lgi_gpu.core import pipeline

    index = pipeline.build_index(small_dataset, small_layout, log=None,
                                 params=pipeline.BuildParams(weight_method=method, weight_resolution=128))
    assert index.params["weight_method"] == method
    rng = np.random.default_rng(21)
    markers = index.bundle_points[rng.integers(1, index.n_shapes, size=8)].copy()
    markers += rng.normal(scale=0.02, size=markers.shape)  # off the dataset: blends and outside tets too
    markers[1, 4] = np.nan
    markers[2, [0, 3, 5]] = np.nan
    markers[5, ::2] = np.nan  # half the bundles gone in one frame
    result = pipeline.solve(index, markers, backend=backend, params=PAPER)
    present = ~np.isnan(markers).any(axis=2)
    assert np.isfinite(result.vertices).all()
    on_surface = np.einsum("fjcd,jc->fjd", result.vertices[:, index.bundle_triangles], index.bundle_barycentric)
    np.testing.assert_allclose(on_surface[present], markers[present], atol=PASS_THROUGH_ATOL[backend])


def test_cached_sessions_of_several_stitchings(method):
    """Two live stitchings, used in turn: each call finds its own session (a lookup that compared
    entries with == compared the StitchingData arrays and raised)."""
    first, second = small_stitching(), small_stitching()
    present = np.array([True, False, True])
    for stitching in (first, second, first, second):
        out = natural_neighbour_weights(stitching, present, method=method, resolution=64)
        check_rows(*out, stitching, present)
    for stitching in (first, second):
        assert sum(e[0]() is stitching and e[1] == method for e in nn_weights._SESSIONS) == 1
