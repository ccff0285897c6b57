"""Exact 2-D natural-neighbour (Sibson) coordinates, with the Voronoi cells clipped to a box or a UV chart.

Float64 NumPy oracle of what the rasterisers (``kernels/nn_raster_*.py``) count pixel by pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from scipy.spatial import Delaunay, QhullError

from lgi_gpu.fallback.geodesics import pairs_to_csr, segments

__all__ = ["ON_SITE", "ChartPairs", "chart_pairs", "clipped_area", "polygon_sizes", "delaunay_neighbours", "half_plane_areas", "sibson_weights",
           "uv_chart", "voronoi_cells"]

# A query this close to a site (in the sites' units) takes that site's weight alone: the cell it
# would steal is then the site's whole cell, which the clip reaches only in the limit.
ON_SITE = 1e-12


def delaunay_neighbours(sites: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """CSR of each site's UV Delaunay neighbours (every other site when Delaunay fails)."""
    n = sites.shape[0]
    try:
        offsets, neighbours = Delaunay(sites).vertex_neighbor_vertices
        return offsets.astype(np.int64), neighbours.astype(np.int64)
    except (QhullError, ValueError):
        everyone = [np.delete(np.arange(n), i) for i in range(n)]
        return (np.concatenate([[0], np.cumsum([len(e) for e in everyone])]).astype(np.int64),
                np.concatenate(everyone).astype(np.int64) if n > 1 else np.zeros(0, np.int64))


def _clip(polygons: np.ndarray, normal: np.ndarray, point: np.ndarray) -> np.ndarray:
    """Clip convex polygons by half-planes ``(x - point) . normal <= 0`` (Sutherland-Hodgman).

    Parameters
    ----------
    polygons : (N, M, 2) float array
        Counter-clockwise convex polygons, each padded by repeating its last vertex (the padding
        makes zero-length edges, which change neither the clip nor the area).
    normal, point : (N, 2) float arrays
        One half-plane per polygon; a zero normal keeps everything.

    Returns
    -------
    (N, M', 2) float64 array
        The clipped polygons, padded the same way; an empty result is all zeros.
    """
    n, m, _ = polygons.shape
    d = np.einsum("nmk,nk->nm", polygons - point[:, None, :], normal)
    inside = d <= 0.0
    nxt, d_nxt = np.roll(polygons, -1, axis=1), np.roll(d, -1, axis=1)
    crossing = inside != np.roll(inside, -1, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(crossing, d / np.where(crossing, d - d_nxt, 1.0), 0.0)
    hit = polygons + t[..., None] * (nxt - polygons)
    # Walking each edge a -> b emits a (if kept) then the crossing point (if any): the clipped
    # polygon in order, with holes where nothing is emitted.
    points = np.stack([polygons, hit], axis=2).reshape(n, 2 * m, 2)
    valid = np.stack([inside, crossing], axis=2).reshape(n, 2 * m)
    order = np.argsort(~valid, axis=1, kind="stable")  # kept points first, order preserved
    points = np.take_along_axis(points, order[..., None], axis=1)
    count = valid.sum(axis=1)
    width = max(int(count.max()), 1)
    points = points[:, :width]
    last = np.take_along_axis(points, np.maximum(count - 1, 0)[:, None, None], axis=1)
    pad = np.arange(width)[None, :] >= count[:, None]
    points = np.where(pad[..., None], last, points)
    points[count == 0] = 0.0
    return points


def clipped_area(polygons: np.ndarray, normal: np.ndarray, point: np.ndarray) -> np.ndarray:
    """(N,) areas of padded convex polygons (N, M, 2) clipped to ``(x - point) . normal <= 0``.

    The shoelace sum of the clipped polygon, edge by edge and without building it: a kept edge
    a -> b adds a x b, an exiting edge a x I, an entering edge I x b, and the cut along the line
    adds I_exit x I_entry (a convex polygon exits and enters at most once). Coordinates are taken
    about ``point`` for accuracy.
    """
    p = polygons - point[:, None, :]
    d = np.einsum("nmk,nk->nm", p, normal)
    inside = d <= 0.0
    nxt, d_nxt, in_nxt = np.roll(p, -1, axis=1), np.roll(d, -1, axis=1), np.roll(inside, -1, axis=1)
    exiting, entering = inside & ~in_nxt, ~inside & in_nxt
    crossing = exiting | entering
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(crossing, d / np.where(crossing, d - d_nxt, 1.0), 0.0)
    hit = p + t[..., None] * (nxt - p)

    def cross(a, b):
        return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]

    total = np.where(inside & in_nxt, cross(p, nxt), 0.0)
    total += np.where(exiting, cross(p, hit), 0.0)
    total += np.where(entering, cross(hit, nxt), 0.0)
    exit_point = np.einsum("nm,nmk->nk", exiting.astype(np.float64), hit)
    entry_point = np.einsum("nm,nmk->nk", entering.astype(np.float64), hit)
    return 0.5 * (total.sum(axis=1) + cross(exit_point, entry_point))


def polygon_sizes(polygons: np.ndarray) -> np.ndarray:
    """(N,) vertices of padded polygons (N, M, 2) before their padding (the last vertex repeated)."""
    padding = np.all(polygons == polygons[:, -1:], axis=2)[:, ::-1]  # trailing run, reversed
    run = np.where(padding.all(axis=1), polygons.shape[1], np.argmin(padding, axis=1))
    return np.maximum(polygons.shape[1] - run + 1, 1)


def voronoi_cells(sites: np.ndarray, domain: tuple[float, float, float, float], which=None) -> np.ndarray:
    """(K, M, 2): the Voronoi cells of ``sites[which]`` (default all J) clipped to the ``domain`` box,
    as padded convex polygons.

    Cell i is the box cut by the bisector half-planes ``|x - s_i| <= |x - s_j|`` of its Delaunay
    neighbours j (the only bisectors that bound it). Where Delaunay fails (fewer than 3 sites,
    all collinear) every other site is used: a superset of half-planes gives the same cell.
    """
    n = sites.shape[0]
    which = np.arange(n) if which is None else np.asarray(which, dtype=np.int64)
    x0, y0, x1, y1 = map(float, domain)
    box = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    cells = np.repeat(box[None], which.size, axis=0)
    if n < 2 or which.size == 0:
        return cells
    try:
        if n < 3:
            raise QhullError("too few sites")
        indptr, indices = Delaunay(sites).vertex_neighbor_vertices
        pairs = np.stack([np.repeat(np.arange(n), np.diff(indptr)), indices], axis=1)
    except QhullError:
        i, j = np.nonzero(~np.eye(n, dtype=bool))
        pairs = np.stack([i, j], axis=1)
    offsets, neighbours = pairs_to_csr(pairs, n)
    start, degree, own = offsets[:-1][which], np.diff(offsets)[which], sites[which]
    for k in range(int(degree.max())):
        # Round k clips every cell by its site's k-th neighbour's bisector (a zero normal where it has none).
        has = degree > k
        j = np.where(has, neighbours[np.minimum(start + k, len(neighbours) - 1)], which)
        normal = np.where(has[:, None], sites[j] - own, 0.0)
        cells = _clip(cells, normal, 0.5 * (own + sites[j]))
    return cells


def uv_chart(uv_triangles: np.ndarray) -> shapely.Geometry:
    """The UV chart as one (multi)polygon: the union of its triangles, holes (eyes, mouth) left out.

    Parameters
    ----------
    uv_triangles : (T, 3, 2) float array
        The chart's triangles, either orientation; zero-area ones are ignored.

    Returns
    -------
    shapely Polygon or MultiPolygon
        Formed by Shapely (GEOS); the pixels the rasterisers count are those whose centre it holds.
    """
    tris = np.asarray(uv_triangles, dtype=np.float64).reshape(-1, 3, 2)
    doubled = ((tris[:, 1, 0] - tris[:, 0, 0]) * (tris[:, 2, 1] - tris[:, 0, 1])
               - (tris[:, 2, 0] - tris[:, 0, 0]) * (tris[:, 1, 1] - tris[:, 0, 1]))
    return shapely.union_all(shapely.polygons(tris[doubled != 0.0]))


def _cells_in_chart(cells: np.ndarray, chart: shapely.Geometry) -> tuple[np.ndarray, np.ndarray]:
    """Each padded convex cell (J, M, 2) intersected with ``chart``, as oriented boundary edges.

    Returns
    -------
    offsets : (J + 1,) int64 array
        Cell j's edges are rows ``offsets[j]:offsets[j + 1]``.
    edges : (E, 2, 2) float64 array
        ``(start, end)`` of every boundary edge, outer rings counter-clockwise and holes clockwise,
        so the shoelace sum over a cell's edges is its area inside the chart.
    """
    pieces = shapely.orient_polygons(shapely.intersection(shapely.polygons(cells), chart), exterior_cw=False)
    parts, part_of = shapely.get_parts(pieces, return_index=True)
    rings, ring_of = shapely.get_rings(parts, return_index=True)
    coords, ring = shapely.get_coordinates(rings, return_index=True)
    # Consecutive points of one ring make an edge (a ring is closed: its last point is its first).
    same = ring[1:] == ring[:-1]
    cell_of_edge = part_of[ring_of[ring[:-1][same]]]
    edges = np.stack([coords[:-1][same], coords[1:][same]], axis=1)
    offsets = np.zeros(len(cells) + 1, dtype=np.int64)
    np.cumsum(np.bincount(cell_of_edge, minlength=len(cells)), out=offsets[1:])
    return offsets, edges[np.argsort(cell_of_edge, kind="stable")]


def half_plane_areas(edge_off: np.ndarray, edges: np.ndarray, cell_of: np.ndarray, normal: np.ndarray,
                     point: np.ndarray) -> np.ndarray:
    """Area of each pair's region on its side of its line: the area pass of the chart-clipped weights.

    Parameters
    ----------
    edge_off : (K + 1,) int64 array
        Region k's oriented edges are ``edges[edge_off[k]:edge_off[k + 1]]``.
    edges : (E, 2, 2) float64 array
        ``(start, end)`` of each edge; outer rings counter-clockwise, holes clockwise.
    cell_of : (C,) int64 array
        The region of each pair.
    normal, point : (C, 2) float64 arrays
        Each pair keeps the side ``(x - point) . normal <= 0``.

    Returns
    -------
    (C,) float64 array

    Notes
    -----
    Green's theorem about the pair's point on the line: the clipped boundary's parts along the
    line add nothing there, so the area is half the sum over the region's edges a -> b of
    ``(a - p) x (b - p)`` times the fraction of the edge on the kept side (1 inside, ``t`` or
    ``1 - t`` for an edge that crosses at ``t``, 0 outside). Holds for any region (non-convex, with
    holes); ``(a - p) x (b - p) = a x b + (b - a) x p``. The Warp kernel
    (:func:`lgi_gpu.kernels.reweight.half_plane_areas`) sums the same terms in the same order.
    """
    count = np.diff(edge_off)[cell_of]
    edge = segments(edge_off[cell_of], count)
    # Flat float64 columns: gathers of 1-D arrays are several times faster than of (E, 2, 2) rows.
    ax, ay, bx, by = (np.ascontiguousarray(edges[:, i, k])[edge] for i in (0, 1) for k in (0, 1))
    nx, ny = (np.repeat(normal[:, k], count) for k in (0, 1))
    px, py = (np.repeat(point[:, k], count) for k in (0, 1))
    offset = px * nx + py * ny
    da = ax * nx + ay * ny - offset
    db = bx * nx + by * ny - offset
    in_a, in_b = da <= 0.0, db <= 0.0
    crossing = in_a != in_b
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(crossing, da / np.where(crossing, da - db, 1.0), 0.0)
    kept = np.where(in_a, np.where(in_b, 1.0, t), np.where(in_b, 1.0 - t, 0.0))
    cross = ax * by - ay * bx + (bx - ax) * py - (by - ay) * px
    pair = np.repeat(np.arange(cell_of.size), count)
    return 0.5 * np.bincount(pair, weights=cross * kept, minlength=cell_of.size)


@dataclass(frozen=True, eq=False)
class ChartPairs:
    """The (query, candidate) pairs of one chart-clipped Sibson evaluation, before the area pass.

    Attributes
    ----------
    offsets : (Q + 1,) int64 array
    ids : (C,) int64 array
        The candidates (site ids), row by row.
    edge_off, edges, cell_of, normal, point
        The arguments of :func:`half_plane_areas`: the candidates' cells clipped to the chart and
        each pair's bisector side.
    on_site : (C,) bool array
        Pairs whose query is within :data:`ON_SITE` of the candidate's site.
    """

    offsets: np.ndarray
    ids: np.ndarray
    edge_off: np.ndarray
    edges: np.ndarray
    cell_of: np.ndarray
    normal: np.ndarray
    point: np.ndarray
    on_site: np.ndarray

    def weights(self, area: np.ndarray) -> np.ndarray:
        """(C,) Sibson weights from the pairs' ``area`` (:func:`half_plane_areas`)."""
        return _normalised(self.offsets, area, self.on_site)


def chart_pairs(sites, queries, candidates, *, domain, chart) -> ChartPairs:
    """The :class:`ChartPairs` of :func:`sibson_weights` with a ``chart`` (same arguments)."""
    sites, queries, offsets, ids = _checked(sites, queries, candidates)
    row = np.repeat(np.arange(queries.shape[0]), np.diff(offsets))
    q, s = queries[row], sites[ids]
    # Only the candidates' cells: a re-weighting of a few rows reads a few cells.
    used, cell_of = np.unique(ids, return_inverse=True)
    edge_off, edges = _cells_in_chart(voronoi_cells(sites, domain, used), chart)
    return ChartPairs(offsets=offsets, ids=ids, edge_off=edge_off, edges=edges, cell_of=cell_of.astype(np.int64),
                      normal=s - q, point=0.5 * (q + s), on_site=np.sum((q - s) ** 2, axis=1) < ON_SITE**2)


def _checked(sites, queries, candidates):
    """``(sites, queries, offsets, ids)`` of :func:`sibson_weights`' arguments, checked."""
    sites = np.asarray(sites, dtype=np.float64).reshape(-1, 2)
    queries = np.asarray(queries, dtype=np.float64).reshape(-1, 2)
    n_sites, n_queries = sites.shape[0], queries.shape[0]
    if candidates is None:
        offsets = np.arange(n_queries + 1, dtype=np.int64) * n_sites
        ids = np.tile(np.arange(n_sites, dtype=np.int64), n_queries)
    else:
        offsets = np.asarray(candidates[0], dtype=np.int64)
        ids = np.asarray(candidates[1], dtype=np.int64)
    if offsets.shape != (n_queries + 1,) or offsets[0] != 0 or offsets[-1] != ids.size:
        raise ValueError(f"candidates offsets must be a ({n_queries + 1},) CSR offset array ending at {ids.size}")
    if np.any(np.diff(offsets) <= 0):
        raise ValueError("every query needs at least one candidate site")
    if ids.size and (ids.min() < 0 or ids.max() >= n_sites):
        raise ValueError(f"candidate site ids must be in [0, {n_sites})")
    return sites, queries, offsets, ids


def _normalised(offsets: np.ndarray, area: np.ndarray, on_site: np.ndarray) -> np.ndarray:
    """Stolen areas to Sibson weights, row by row, with the degenerate and on-site rules."""
    n_rows = offsets.size - 1
    row = np.repeat(np.arange(n_rows), np.diff(offsets))
    area = np.maximum(area, 0.0)  # round-off below zero
    total = np.bincount(row, weights=area, minlength=n_rows)
    first = np.zeros(area.size, dtype=bool)
    first[offsets[:-1]] = True
    # Degenerate rows (no area stolen) take their first candidate, so no row divides by zero.
    degenerate = total <= 0.0
    weights = np.where(degenerate[row], first.astype(np.float64), area / np.where(total > 0.0, total, 1.0)[row])
    # A query on a candidate site takes that site alone (the cell it would steal is exactly the
    # site's own, which the clip only reaches in the limit).
    hit_rows = np.unique(row[on_site])
    if hit_rows.size:
        in_hit = np.isin(row, hit_rows)
        weights[in_hit] = 0.0
        first_hit = np.flatnonzero(on_site)
        first_hit = first_hit[np.unique(row[first_hit], return_index=True)[1]]  # one site per row
        weights[first_hit] = 1.0
    return weights


def sibson_weights(sites: np.ndarray, queries: np.ndarray, candidates=None, *,
                   domain: tuple[float, float, float, float] = (0.0, 0.0, 1.0, 1.0),
                   chart: shapely.Geometry | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact natural-neighbour (Sibson) coordinates of 2-D queries among 2-D sites.

    Each query is inserted into the Voronoi diagram of the sites (cells clipped to ``domain``);
    site i's weight is the area the query's new cell steals from site i's old cell, normalised.
    With a ``chart`` only the stolen area inside it counts (the cells are clipped to the chart:
    area in a hole or past the chart's border never counts), which is what the rasterised
    weights count pixel by pixel.
    Inside old cell i the nearest site is s_i, so the stolen part is
    ``cell_i ∩ {x : |x - q| <= |x - s_i|}``: one half-plane clip of a convex polygon per
    (query, candidate) pair, done for all pairs at once.

    Parameters
    ----------
    sites : (J, 2) float array
        Site positions (distinct).
    queries : (Q, 2) float array
        Query positions.
    candidates : tuple of (Q + 1,) int array and (C,) int array, optional
        CSR ``(offsets, site ids)``: the sites each query may take weight from; the weights are
        normalised over these. Each row must be non-empty. Default: every site for every query.
    domain : (x0, y0, x1, y1) floats
        The box the Voronoi cells are clipped to. Sibson's linear precision
        (``sum_i w_i s_i == q``) holds where the query's new cell stays inside it (and inside the
        chart, when one is given).
    chart : shapely Polygon or MultiPolygon, optional
        The region whose area counts (:func:`uv_chart`), inside ``domain``; default the whole box.

    Returns
    -------
    offsets : (Q + 1,) int64 array
    site_ids : (C,) int64 array
        The candidates, row by row in the given order (zero weights kept).
    weights : (C,) float64 array
        Non-negative, each row summing to 1. A query within 1e-12 of a candidate site gets weight
        1 there. A row whose candidates lose no area (the query is far from all of them, or
        outside the domain) falls back to weight 1 on its first candidate; for the mesh that is
        the vertex's geodesic owner.
    """
    if chart is not None:
        pairs = chart_pairs(sites, queries, candidates, domain=domain, chart=chart)
        area = half_plane_areas(pairs.edge_off, pairs.edges, pairs.cell_of, pairs.normal, pairs.point)
        return pairs.offsets, pairs.ids, pairs.weights(area)
    sites, queries, offsets, ids = _checked(sites, queries, candidates)
    row = np.repeat(np.arange(queries.shape[0]), np.diff(offsets))
    q, s = queries[row], sites[ids]
    # Only the candidates' cells: a re-weighting of a few rows reads a few cells.
    used, cell_of = np.unique(ids, return_inverse=True)
    cells = voronoi_cells(sites, domain, used)
    sizes = polygon_sizes(cells)[cell_of]
    # Stolen area: the part of cell s closer to q than to s. Pairs are clipped in groups of one cell
    # size: padded to the largest cell, most would do twice the work.
    normal, point = s - q, 0.5 * (q + s)
    area = np.empty(ids.size)
    for size in np.unique(sizes):
        pick = np.flatnonzero(sizes == size)
        area[pick] = clipped_area(cells[cell_of[pick], :size], normal[pick], point[pick])
    return offsets, ids, _normalised(offsets, area, np.sum((q - s) ** 2, axis=1) < ON_SITE**2)
