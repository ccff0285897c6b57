"""Stitching weights: how the per-bundle local surfaces are blended into one face (paper section 5).

The neutral mesh is split into a geodesic Voronoi diagram of the bundles; each vertex then takes
exact natural-neighbour (Sibson) coordinates in UV space, restricted to its geodesic cell's owner
and that owner's geodesic Voronoi neighbours, so the blend never reaches across a hole (the mouth
or an eyelid) that is thin in UV but long on the surface. The vertices of each bundle's own
triangle are pinned to that bundle (weight exactly 1), so the blended surface passes through every
bundle.

This is the float64 oracle: clear code, vectorised NumPy, no warp and no lgi_gpu.kernels.

CSR convention: a CSR "matrix" is a tuple ``(offsets, ids[, weights])`` where row ``r`` is
``ids[offsets[r]:offsets[r + 1]]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import potpourri3d as pp3d
import scipy.sparse as sp
import shapely
import scipy.sparse.csgraph as csgraph
from scipy.spatial import Delaunay, QhullError

from lgi_gpu.model import BundleLayout, Dataset

__all__ = [
    "StitchingData",
    "bundle_neighbours",
    "bundle_uvs",
    "uv_chart",
    "geodesic_distances",
    "geodesic_voronoi",
    "natural_neighbour_weights",
    "sibson_weights",
]

# A query this close to a site (in the sites' units) takes that site's weight alone.
_ON_SITE = 1e-12


# --------------------------------------------------------------------------------------------
# Geodesic distances and the geodesic Voronoi diagram
# --------------------------------------------------------------------------------------------

def _edges(triangles: np.ndarray) -> np.ndarray:
    """(E, 2) int64: the unique undirected edges of ``triangles``, each with a < b."""
    e = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    e = np.sort(e, axis=1)
    e = e[e[:, 0] != e[:, 1]]  # degenerate triangles contribute no edge
    n = int(e.max()) + 1 if e.size else 1
    key = np.unique(e[:, 0] * n + e[:, 1])
    return np.stack([key // n, key % n], axis=1)


def geodesic_distances(vertices: np.ndarray, triangles: np.ndarray, sources: np.ndarray) -> np.ndarray:
    """Heat-method geodesic distance from each source vertex to every vertex.

    Parameters
    ----------
    vertices : (V, 3) float array
        Mesh vertex positions.
    triangles : (T, 3) int array
        Triangles indexing ``vertices``.
    sources : (J,) int array
        Source vertex ids.

    Returns
    -------
    (J, V) float64 array
        ``distances[j, v]``: geodesic distance from ``sources[j]`` to ``v``; ``inf`` where ``v``
        is unreferenced by any triangle or lies on another connected component than the source.

    Notes
    -----
    One potpourri3d ``MeshHeatMethodDistanceSolver`` (one factorisation) per connected component
    that holds a source, then one solve per source. Each solver gets only that component's
    vertices, so unreferenced vertices (which would make the Laplacian singular) never reach it.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    triangles = np.asarray(triangles, dtype=np.int64)
    sources = np.asarray(sources, dtype=np.int64).reshape(-1)
    n_vertices = vertices.shape[0]
    distances = np.full((sources.size, n_vertices), np.inf)
    if sources.size == 0:
        return distances
    edges = _edges(triangles)
    graph = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n_vertices,) * 2)
    _, label = csgraph.connected_components(graph, directed=False)
    referenced = np.zeros(n_vertices, dtype=bool)
    referenced[triangles.ravel()] = True
    label = np.where(referenced, label, -1)  # unreferenced vertices form no component
    tri_label = label[triangles[:, 0]]
    for component in np.unique(label[sources]):
        rows = np.flatnonzero(label[sources] == component)
        if component < 0:
            # An unreferenced source: it reaches only itself.
            distances[rows, sources[rows]] = 0.0
            continue
        keep = np.flatnonzero(label == component)
        local = np.full(n_vertices, -1, dtype=np.int64)
        local[keep] = np.arange(keep.size)
        solver = pp3d.MeshHeatMethodDistanceSolver(vertices[keep], local[triangles[tri_label == component]])
        for row in rows:
            distances[row, keep] = solver.compute_distance(int(local[sources[row]]))
    return distances


def geodesic_voronoi(distances: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """Geodesic Voronoi cells of the sources and which cells touch.

    Parameters
    ----------
    distances : (J, V) float array
        Distance from each site to each vertex (as from :func:`geodesic_distances`).
    triangles : (T, 3) int array
        The mesh triangles; cells touch only across a mesh edge, so holes (eyes, mouth) separate.

    Returns
    -------
    owner : (V,) int64 array
        Index (into the J rows) of the nearest site of each vertex; -1 where no site has a
        finite distance (unreferenced or unreachable vertices).
    adjacency : tuple of (J + 1,) int64 array and (A,) int64 array
        CSR ``(offsets, neighbours)``: sites whose cells share a mesh edge; symmetric, each row
        sorted, no self loops.
    """
    return _voronoi_on_edges(np.asarray(distances, dtype=np.float64), _edges(np.asarray(triangles, dtype=np.int64)))


def _voronoi_on_edges(distances: np.ndarray, edges: np.ndarray) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """:func:`geodesic_voronoi` given the mesh's unique edges (E, 2), so per-frame calls skip finding them."""
    n_sites, n_vertices = distances.shape
    if n_sites == 0:
        return np.full(n_vertices, -1, dtype=np.int64), (np.zeros(1, dtype=np.int64), np.zeros(0, dtype=np.int64))
    owner = _nearest_sites(distances)
    return owner, _cell_adjacency(owner, edges, n_sites)


def _local_ids(live: np.ndarray, n_bundles: int) -> np.ndarray:
    """(n_bundles + 1,) int64: the index into ``live`` of each global bundle id, -1 for a missing
    bundle; the extra last entry is -1 too, so an owner of -1 (none) maps to none."""
    local = np.full(n_bundles + 1, -1, dtype=np.int64)
    local[live] = np.arange(live.size)
    return local


def _nearest_sites(distances: np.ndarray) -> np.ndarray:
    """(V,) row of the smallest of each column of ``distances`` (J >= 1, V), the first on ties;
    -1 where the column has no finite distance."""
    owner = np.argmin(distances, axis=0).astype(np.int64)
    owner[~np.isfinite(distances[owner, np.arange(distances.shape[1])])] = -1
    return owner


def _cell_adjacency(owner: np.ndarray, edges: np.ndarray, n_sites: int) -> tuple[np.ndarray, np.ndarray]:
    """CSR adjacency of the cells ``owner`` (V,) (-1: no cell) across the mesh ``edges`` (E, 2)."""
    a, b = owner[edges[:, 0]], owner[edges[:, 1]]
    cut = (a != b) & (a >= 0) & (b >= 0)
    pairs = np.concatenate([np.stack([a[cut], b[cut]], 1), np.stack([b[cut], a[cut]], 1)])
    return _pairs_to_csr(pairs, n_sites)


# Below this fraction of bundles present, a full recompute is as cheap as the bookkeeping.
INCREMENTAL_MIN_PRESENT = 0.75


def _delaunay_neighbours(sites: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """CSR of each site's UV Delaunay neighbours (every other site when Delaunay fails)."""
    n = sites.shape[0]
    try:
        offsets, neighbours = Delaunay(sites).vertex_neighbor_vertices
        return offsets.astype(np.int64), neighbours.astype(np.int64)
    except (QhullError, ValueError):
        everyone = [np.delete(np.arange(n), i) for i in range(n)]
        return (np.concatenate([[0], np.cumsum([len(e) for e in everyone])]).astype(np.int64),
                np.concatenate(everyone).astype(np.int64) if n > 1 else np.zeros(0, np.int64))


def _pairs_to_csr(pairs: np.ndarray, n_rows: int) -> tuple[np.ndarray, np.ndarray]:
    """CSR of the unique (row, column) ``pairs``, rows sorted."""
    pairs = pairs.reshape(-1, 2).astype(np.int64)
    n_cols = int(pairs[:, 1].max()) + 1 if pairs.size else 1
    key = np.unique(pairs[:, 0] * n_cols + pairs[:, 1])  # rows grouped, columns sorted
    offsets = np.zeros(n_rows + 1, dtype=np.int64)
    np.cumsum(np.bincount(key // n_cols, minlength=n_rows), out=offsets[1:])
    return offsets, key % n_cols


# --------------------------------------------------------------------------------------------
# Exact 2-D Sibson coordinates
# --------------------------------------------------------------------------------------------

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


def _clipped_area(polygons: np.ndarray, normal: np.ndarray, point: np.ndarray) -> np.ndarray:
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


def _polygon_sizes(polygons: np.ndarray) -> np.ndarray:
    """(N,) vertices of padded polygons (N, M, 2) before their padding (the last vertex repeated)."""
    padding = np.all(polygons == polygons[:, -1:], axis=2)[:, ::-1]  # trailing run, reversed
    run = np.where(padding.all(axis=1), polygons.shape[1], np.argmin(padding, axis=1))
    return np.maximum(polygons.shape[1] - run + 1, 1)


def _voronoi_cells(sites: np.ndarray, domain: tuple[float, float, float, float]) -> np.ndarray:
    """(J, M, 2): each site's Voronoi cell clipped to the ``domain`` box, as padded convex polygons.

    Cell i is the box cut by the bisector half-planes ``|x - s_i| <= |x - s_j|`` of its Delaunay
    neighbours j (the only bisectors that bound it). Where Delaunay fails (fewer than 3 sites,
    all collinear) every other site is used: a superset of half-planes gives the same cell.
    """
    n = sites.shape[0]
    x0, y0, x1, y1 = map(float, domain)
    box = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    cells = np.repeat(box[None], n, axis=0)
    if n < 2:
        return cells
    try:
        if n < 3:
            raise QhullError("too few sites")
        indptr, indices = Delaunay(sites).vertex_neighbor_vertices
        pairs = np.stack([np.repeat(np.arange(n), np.diff(indptr)), indices], axis=1)
    except QhullError:
        i, j = np.nonzero(~np.eye(n, dtype=bool))
        pairs = np.stack([i, j], axis=1)
    offsets, neighbours = _pairs_to_csr(pairs, n)
    degree = np.diff(offsets)
    for k in range(int(degree.max())):
        # Round k clips every site by its k-th neighbour's bisector (a zero normal where it has none).
        has = degree > k
        j = np.where(has, neighbours[np.minimum(offsets[:-1] + k, len(neighbours) - 1)], np.arange(n))
        normal = np.where(has[:, None], sites[j] - sites, 0.0)
        cells = _clip(cells, normal, 0.5 * (sites + sites[j]))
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


def _half_plane_areas(edges: np.ndarray, normal: np.ndarray, point: np.ndarray) -> np.ndarray:
    """(N,) area of each region bounded by oriented ``edges`` (N, K, 2, 2) on the side
    ``(x - point) . normal <= 0`` of its line; zero-length edges (padding) add nothing.

    Green's theorem about a point of the line: the clipped boundary's parts along the line add
    nothing there, so the area is half the sum of ``a x b`` over each edge clipped to the side.
    Holds for any region (non-convex, with holes), not only convex ones.
    """
    a = edges[:, :, 0] - point[:, None, :]
    b = edges[:, :, 1] - point[:, None, :]
    da = np.einsum("nkc,nc->nk", a, normal)
    db = np.einsum("nkc,nc->nk", b, normal)
    in_a, in_b = da <= 0.0, db <= 0.0
    crossing = in_a != in_b
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(crossing, da / np.where(crossing, da - db, 1.0), 0.0)
    hit = a + t[..., None] * (b - a)
    start = np.where(in_a[..., None], a, hit)
    end = np.where(in_b[..., None], b, hit)
    keep = in_a | in_b
    cross = start[..., 0] * end[..., 1] - start[..., 1] * end[..., 0]
    return 0.5 * np.where(keep, cross, 0.0).sum(axis=1)


def _stolen_areas_in_chart(cells, ids, normal, point, chart) -> np.ndarray:
    """(C,) area of ``cells[ids] ∩ chart`` on the query's side ``(x - point) . normal <= 0``."""
    edge_off, edges = _cells_in_chart(cells, chart)
    count = np.diff(edge_off)[ids]
    area = np.zeros(ids.size)
    # Pairs grouped by their cell's edge count (padding to the largest would do several times the work).
    for size in np.unique(count[count > 0]):
        pick = np.flatnonzero(count == size)
        rows = edge_off[ids[pick]][:, None] + np.arange(size)
        area[pick] = _half_plane_areas(edges[rows], normal[pick], point[pick])
    return area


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
    counts = np.diff(offsets)
    if np.any(counts <= 0):
        raise ValueError("every query needs at least one candidate site")
    if ids.size and (ids.min() < 0 or ids.max() >= n_sites):
        raise ValueError(f"candidate site ids must be in [0, {n_sites})")
    row = np.repeat(np.arange(n_queries), counts)
    q, s = queries[row], sites[ids]
    cells = _voronoi_cells(sites, domain)
    sizes = _polygon_sizes(cells)[ids]
    # Stolen area: the part of cell s closer to q than to s; round-off below zero is clipped. Pairs
    # are clipped in groups of one cell size: padded to the largest cell, most would do twice the work.
    normal, point = s - q, 0.5 * (q + s)
    if chart is not None:
        area = _stolen_areas_in_chart(cells, ids, normal, point, chart)
    else:
        area = np.empty(ids.size)
        for size in np.unique(sizes):
            pick = np.flatnonzero(sizes == size)
            area[pick] = _clipped_area(cells[ids[pick], :size], normal[pick], point[pick])
    area = np.maximum(area, 0.0)
    total = np.bincount(row, weights=area, minlength=n_queries)
    first = np.zeros(ids.size, dtype=bool)
    first[offsets[:-1]] = True
    # Degenerate rows (no area stolen) take their first candidate, so no row divides by zero.
    degenerate = total <= 0.0
    weights = np.where(degenerate[row], first.astype(np.float64), area / np.where(total > 0.0, total, 1.0)[row])
    # A query on a candidate site takes that site alone (the cell it would steal is exactly the
    # site's own, which the clip only reaches in the limit).
    on_site = np.sum((q - s) ** 2, axis=1) < _ON_SITE**2
    hit_rows = np.unique(row[on_site])
    if hit_rows.size:
        in_hit = np.isin(row, hit_rows)
        weights[in_hit] = 0.0
        first_hit = np.flatnonzero(on_site)
        first_hit = first_hit[np.unique(row[first_hit], return_index=True)[1]]  # one site per row
        weights[first_hit] = 1.0
    return offsets, ids, weights


# --------------------------------------------------------------------------------------------
# The mesh's stitching weights
# --------------------------------------------------------------------------------------------

def _dominant_vertices(layout: BundleLayout) -> np.ndarray:
    """(J,) int64: each bundle's triangle vertex with the largest barycentric coordinate."""
    return layout.triangles[np.arange(layout.n_bundles), np.argmax(layout.barycentric, axis=1)]


def bundle_uvs(dataset: Dataset, layout: BundleLayout) -> np.ndarray:
    """Texture coordinates of each bundle.

    Parameters
    ----------
    dataset : Dataset
    layout : BundleLayout

    Returns
    -------
    (J, 2) float64 array
        Barycentric interpolation of the uvs of the bundle's triangle corners, taken from a mesh
        triangle that holds all the bundle's vertices with non-zero barycentric (so a bundle
        next to a UV seam uses one chart's uvs); where no mesh triangle holds them, the per-vertex
        mean uv (:meth:`Dataset.vertex_uv`).
    """
    triangles, triangle_uvs = dataset.triangles(), dataset.triangle_uvs()
    uv = dataset.uv.astype(np.float64)
    mean_uv = dataset.vertex_uv()
    result = np.empty((layout.n_bundles, 2))
    dominant = _dominant_vertices(layout)
    # Triangles incident to each bundle's dominant vertex, via a vertex -> triangle incidence.
    incidence = sp.csr_matrix(
        (np.ones(triangles.size), (triangles.ravel(), np.repeat(np.arange(len(triangles)), 3))),
        shape=(dataset.n_vertices, len(triangles)))
    for j in range(layout.n_bundles):
        corners, bary = layout.triangles[j], layout.barycentric[j]
        used = bary > 0
        chosen = None
        for t in incidence.indices[incidence.indptr[dominant[j]]:incidence.indptr[dominant[j] + 1]]:
            if np.all(np.isin(corners[used], triangles[t])):
                chosen = t
                break
        if chosen is None:
            result[j] = bary @ mean_uv[corners]
            continue
        corner_uv = np.empty((3, 2))
        for c in range(3):
            slot = np.flatnonzero(triangles[chosen] == corners[c])
            corner_uv[c] = uv[triangle_uvs[chosen, slot[0]]] if slot.size else mean_uv[corners[c]]
        result[j] = np.nan_to_num(bary[used] @ corner_uv[used])
    return result


@dataclass(frozen=True, eq=False)
class StitchingData:
    """Everything the per-frame stitching weights need, precomputed once per dataset and layout.

    Attributes
    ----------
    distances : (J, V) float64 array
        Geodesic distance from each bundle's dominant vertex; ``inf`` where unreachable.
    owner : (V,) int64 array
        Nearest bundle of each vertex over all bundles (-1 where no finite distance).
    adjacency : tuple of (J + 1,) and (A,) int64 arrays
        CSR geodesic-Voronoi adjacency of all bundles.
    bundle_uv : (J, 2) float64 array
        Each bundle's UV site.
    query_vertex : (P,) int64 array
        The vertex of each (vertex, uv) pair a weight is computed at: a seam vertex has one pair
        per uv, and its weights are the mean of its pairs' weights.
    query_uv : (P, 2) float64 array
        The uv of each pair.
    edges : (E, 2) int64 array
        The mesh's unique edges (for per-frame Voronoi rebuilds).
    pinned : (J, 3) int64 array
        Each bundle's triangle vertices with non-zero barycentric, -1 elsewhere.
    referenced : (V,) bool array
        Vertices some face uses.
    neutral : (V, 3) float64 array
    bundle_xyz : (J, 3) float64 array
        Bundle surface points on the neutral (for unreferenced vertices).
    domain : (x0, y0, x1, y1) floats
        The UV box the Voronoi cells are clipped to.
    uv_triangles : (T, 3, 2) float64 array
        The UV chart's triangles.
    chart : shapely Polygon or MultiPolygon, or None
        The UV chart (:func:`uv_chart`): the Sibson cells are clipped to it, as the rasterised
        weights count only the chart's pixels. None: the cells are clipped to the box alone.
    """

    distances: np.ndarray
    owner: np.ndarray
    adjacency: tuple[np.ndarray, np.ndarray]
    bundle_uv: np.ndarray
    query_vertex: np.ndarray
    query_uv: np.ndarray
    edges: np.ndarray
    pinned: np.ndarray
    referenced: np.ndarray
    neutral: np.ndarray
    bundle_xyz: np.ndarray
    domain: tuple[float, float, float, float]
    uv_triangles: np.ndarray | None = None
    chart: shapely.Geometry | None = None

    @classmethod
    def build(cls, dataset: Dataset, layout: BundleLayout, distances: np.ndarray | None = None, *,
              clip_to_chart: bool = True) -> "StitchingData":
        """Precompute for ``dataset`` and ``layout``; pass cached ``distances`` (J, V) to skip the solves.

        ``clip_to_chart`` clips the Sibson cells to the UV chart (the default, and what the
        rasterised weights count); False clips them to the box around the chart only.
        """
        if layout.triangles.max() >= dataset.n_vertices:
            raise ValueError(f"bundle layout refers to vertex {int(layout.triangles.max())} but the dataset "
                             f"has {dataset.n_vertices} vertices")
        triangles = dataset.triangles()
        neutral = dataset.neutral.astype(np.float64)
        if distances is None:
            distances = geodesic_distances(neutral, triangles, _dominant_vertices(layout))
        distances = np.asarray(distances, dtype=np.float64)
        if distances.shape != (layout.n_bundles, dataset.n_vertices):
            raise ValueError(f"distances must have shape {(layout.n_bundles, dataset.n_vertices)}, "
                             f"got {distances.shape}")
        edges = _edges(triangles)
        owner, adjacency = _voronoi_on_edges(distances, edges)
        # One query per distinct (vertex, uv) corner pair: seam vertices get several.
        pairs = np.unique(np.stack([dataset.faces.ravel(), dataset.face_uv.ravel()], axis=1), axis=0)
        referenced = np.zeros(dataset.n_vertices, dtype=bool)
        referenced[pairs[:, 0]] = True
        query_uv = dataset.uv[pairs[:, 1]].astype(np.float64)
        sites = bundle_uvs(dataset, layout)
        # The box holds every uv and site with a margin, so no query sits on the box edge.
        both = np.concatenate([query_uv, sites])
        low, high = both.min(axis=0), both.max(axis=0)
        margin = 0.05 * max(float(np.max(high - low)), 1e-9)
        domain = (low[0] - margin, low[1] - margin, high[0] + margin, high[1] + margin)
        pinned = np.where(layout.barycentric > 0, layout.triangles, -1)
        uv_triangles = dataset.uv[dataset.triangle_uvs()].astype(np.float64)
        return cls(distances=distances, owner=owner, adjacency=adjacency, bundle_uv=sites,
                   query_vertex=pairs[:, 0].astype(np.int64), query_uv=query_uv, edges=edges,
                   pinned=pinned, referenced=referenced, neutral=neutral,
                   bundle_xyz=layout.positions(neutral), domain=domain, uv_triangles=uv_triangles,
                   chart=uv_chart(uv_triangles) if clip_to_chart else None)

    @property
    def n_bundles(self) -> int:
        return self.distances.shape[0]

    @property
    def n_vertices(self) -> int:
        return self.distances.shape[1]

    def weights(self, present: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-vertex stitching weights over the present bundles.

        Parameters
        ----------
        present : (J,) bool array, optional
            Bundles whose marker is given this frame; default all. Missing ones get no weight
            and the diagram is rebuilt over the rest.

        Returns
        -------
        offsets : (V + 1,) int64 array
        bundle_ids : (W,) int64 array
            Global bundle ids, sorted within each row; only non-zero weights are kept.
        weights : (W,) float64 array
            Non-negative, each row summing to 1.
        """
        n_bundles, n_vertices = self.n_bundles, self.n_vertices
        present, live = self.checked_present(present)
        owner, (adj_off, adj), lost = self.present_diagram(live)

        # Candidates of each (vertex, uv) query: its vertex's owner first, then the owner's
        # geodesic neighbours (so no weight comes from across a hole).
        kept = ~lost[self.query_vertex]
        query_vertex, query_owner = self.query_vertex[kept], owner[self.query_vertex[kept]]
        degree = np.diff(adj_off)[query_owner]
        cand_off = np.zeros(query_vertex.size + 1, dtype=np.int64)
        np.cumsum(1 + degree, out=cand_off[1:])
        cand = np.empty(cand_off[-1], dtype=np.int64)
        cand[cand_off[:-1]] = query_owner
        # The rest of each row is adj[adj_off[o]:adj_off[o + 1]] for the row's owner o.
        is_neighbour = np.ones(cand.size, dtype=bool)
        is_neighbour[cand_off[:-1]] = False
        slot = np.flatnonzero(is_neighbour)
        rank = slot - np.repeat(cand_off[:-1] + 1, degree)
        cand[slot] = adj[np.repeat(adj_off[query_owner], degree) + rank]
        if live.size == n_bundles or live.size < INCREMENTAL_MIN_PRESENT * n_bundles:
            _, site_ids, w = sibson_weights(self.bundle_uv[live], self.query_uv[kept], (cand_off, cand),
                                            domain=self.domain, chart=self.chart)
            if live.size == n_bundles:
                self._cache["full"] = (np.flatnonzero(kept), cand_off, site_ids, w)
        else:
            site_ids, w = self._reweight_incrementally(present, live, owner, kept, cand_off, cand)

        # Average the queries of each vertex (seam vertices have several uvs).
        per_vertex = np.bincount(query_vertex, minlength=n_vertices).astype(np.float64)
        rows = np.repeat(query_vertex, np.diff(cand_off))
        cols = live[site_ids]
        vals = w / per_vertex[rows]
        lost_rows = np.flatnonzero(lost)
        rows = np.concatenate([rows, lost_rows])
        cols = np.concatenate([cols, live[owner[lost_rows]]])
        vals = np.concatenate([vals, np.ones(lost_rows.size)])
        matrix = sp.coo_matrix((vals, (rows, cols)), shape=(n_vertices, n_bundles)).tocsr()

        # Pinning: each present bundle's triangle vertices take that bundle alone, so the blend
        # passes exactly through the bundle.
        pin_vertex = self.pinned[live].ravel()
        pin_bundle = np.repeat(live, 3)
        keep = pin_vertex >= 0
        pin_vertex, pin_bundle = pin_vertex[keep], pin_bundle[keep]
        pinned = np.zeros(n_vertices, dtype=bool)
        pinned[pin_vertex] = True
        matrix = sp.diags((~pinned).astype(np.float64)) @ matrix
        pin = sp.coo_matrix((np.ones(pin_vertex.size), (pin_vertex, pin_bundle)), shape=(n_vertices, n_bundles))
        # A vertex shared by two bundles' triangles (check_against forbids it) would sum to 2;
        # normalising keeps rows convex anyway.
        matrix = (matrix + pin.tocsr()).tocsr()
        matrix.eliminate_zeros()
        sums = np.asarray(matrix.sum(axis=1)).ravel()
        matrix = sp.diags(1.0 / sums) @ matrix
        matrix = matrix.tocsr()
        matrix.sort_indices()
        return matrix.indptr.astype(np.int64), matrix.indices.astype(np.int64), matrix.data.astype(np.float64)

    def checked_present(self, present: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """``present`` as a (J,) bool array (default all) and its ascending ids ``live``; ValueError
        for a wrong shape or when no bundle is present."""
        n_bundles = self.n_bundles
        present = np.ones(n_bundles, dtype=bool) if present is None else np.asarray(present, dtype=bool)
        if present.shape != (n_bundles,):
            raise ValueError(f"present must be a ({n_bundles},) bool array, got shape {present.shape}")
        live = np.flatnonzero(present)
        if live.size == 0:
            raise ValueError("no bundle is present: the stitching weights need at least one")
        return present, live

    def present_diagram(self, live: np.ndarray):
        """The geodesic Voronoi diagram over the present bundles ``live`` (ascending global ids).

        Returns
        -------
        owner : (V,) int64
            Nearest present bundle of each vertex, as an index into ``live``; a vertex no present
            bundle reaches geodesically (``lost``) gets the Euclidean-nearest one.
        adjacency : CSR (offsets, neighbours) over indices into ``live``
        lost : (V,) bool
        """
        if live.size == self.n_bundles:
            owner, adjacency = self.owner, self.adjacency  # all present: reuse the full diagram
        else:
            # A vertex whose nearest bundle is present keeps it (the first minimum over a subset that
            # holds the first minimum over all); only the vertices of missing bundles look again.
            owner = _local_ids(live, self.n_bundles)[self.owner]
            moved = np.flatnonzero((self.owner >= 0) & (owner < 0))
            if moved.size:
                owner[moved] = _nearest_sites(self.distances[np.ix_(live, moved)])
            adjacency = _cell_adjacency(owner, self.edges, live.size)
        lost = owner < 0
        if np.any(lost):
            gap = self.neutral[lost][:, None, :] - self.bundle_xyz[live][None]
            owner = owner.copy()
            owner[lost] = np.argmin(np.einsum("vjk,vjk->vj", gap, gap), axis=1)
        return owner, adjacency, lost

    @property
    def _cache(self) -> dict:
        """Derived state kept across calls (the dataclass is frozen, its arrays are not rebuilt)."""
        if "_derived" not in self.__dict__:
            object.__setattr__(self, "_derived", {})
        return self.__dict__["_derived"]

    def _reweight_incrementally(self, present, live, owner, kept, cand_off, cand):
        """Sibson weights of the kept queries for a present set, recomputing only what changed.

        Removing bundles changes (a) the owner of the vertices they owned, (b) the geodesic
        adjacency of their neighbours and of those vertices' new owners, (c) the UV Voronoi cells
        of their UV Delaunay neighbours. A query whose owner, owner's adjacency row and candidate
        cells are all untouched has exactly the weights of the all-present diagram: those are
        copied; the rest are recomputed. Equal to a full recompute (tested).
        """
        if "full" not in self._cache:
            self.weights(None)
        full_queries, full_off, full_sites, full_w = self._cache["full"]
        if "uv_neighbours" not in self._cache:
            self._cache["uv_neighbours"] = _delaunay_neighbours(self.bundle_uv)
        uv_off, uv_nbr = self._cache["uv_neighbours"]
        adj_off, adj = self.adjacency
        missing = np.flatnonzero(~present)
        owner_global = live[owner]
        reassigned = np.isin(self.owner, missing)
        changed_adjacency = np.zeros(self.n_bundles, dtype=bool)
        changed_adjacency[np.concatenate([adj[adj_off[m]:adj_off[m + 1]] for m in missing])] = True
        changed_adjacency[owner_global[reassigned]] = True
        changed_cell = np.zeros(self.n_bundles, dtype=bool)
        changed_cell[np.concatenate([uv_nbr[uv_off[m]:uv_off[m + 1]] for m in missing])] = True

        query_index = np.flatnonzero(kept)
        vertex = self.query_vertex[query_index]
        touches = changed_cell[live[cand]].astype(np.int64)
        affected = (reassigned[vertex] | changed_adjacency[owner_global[vertex]]
                    | (np.add.reduceat(touches, cand_off[:-1]) > 0))
        full_row = np.full(self.query_vertex.size, -1, dtype=np.int64)
        full_row[full_queries] = np.arange(full_queries.size)
        affected |= full_row[query_index] < 0  # not a query of the full diagram (was unreachable)

        lengths = np.diff(cand_off)
        site_ids = np.empty(cand.size, dtype=np.int64)
        w = np.empty(cand.size)
        # Untouched rows: the all-present rows, same candidates in the same order.
        keep_rows = np.flatnonzero(~affected)
        if keep_rows.size:
            src = full_row[query_index[keep_rows]]
            src_start = np.repeat(full_off[src], lengths[keep_rows])
            dst_start = np.repeat(cand_off[keep_rows], lengths[keep_rows])
            within = np.arange(dst_start.size) - np.repeat(np.cumsum(lengths[keep_rows]) - lengths[keep_rows],
                                                           lengths[keep_rows])
            dst = dst_start + within
            site_ids[dst] = _local_ids(live, self.n_bundles)[full_sites[src_start + within]]
            w[dst] = full_w[src_start + within]
        redo = np.flatnonzero(affected)
        if redo.size:
            sub_off = np.concatenate([[0], np.cumsum(lengths[redo])])
            rows = np.repeat(redo, lengths[redo])
            dst = np.repeat(cand_off[redo], lengths[redo]) + (np.arange(rows.size) - np.repeat(sub_off[:-1], lengths[redo]))
            _, sub_sites, sub_w = sibson_weights(self.bundle_uv[live], self.query_uv[query_index[redo]],
                                                 (sub_off, cand[dst]), domain=self.domain,
                                                 chart=self.chart)
            site_ids[dst], w[dst] = sub_sites, sub_w
        return site_ids, w

    def neighbours(self) -> tuple[np.ndarray, np.ndarray]:
        """CSR ``(offsets (J + 1,), neighbours)``: the geodesic-Voronoi adjacency of all bundles."""
        return self.adjacency


def natural_neighbour_weights(dataset: Dataset, layout: BundleLayout, distances: np.ndarray | None = None,
                              present: np.ndarray | None = None
                              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-vertex stitching weights of the mesh (see the module docstring).

    Parameters
    ----------
    dataset : Dataset
    layout : BundleLayout
    distances : (J, V) float array, optional
        Cached geodesic distances from each bundle's dominant vertex
        (``StitchingData.build(...).distances``); computed when omitted.
    present : (J,) bool array, optional
        Bundles present this frame; default all.

    Returns
    -------
    offsets : (V + 1,) int64 array
    bundle_ids : (W,) int64 array
    weights : (W,) float64 array
        CSR rows per vertex, non-negative, summing to 1. For repeated frames build a
        :class:`StitchingData` once and call its ``weights(present)``.
    """
    return StitchingData.build(dataset, layout, distances).weights(present)


def bundle_neighbours(dataset: Dataset, layout: BundleLayout,
                      distances: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The geodesic-Voronoi adjacency of all bundles.

    Parameters
    ----------
    dataset : Dataset
    layout : BundleLayout
    distances : (J, V) float array, optional
        Cached geodesic distances; computed when omitted.

    Returns
    -------
    offsets : (J + 1,) int64 array
    neighbours : (A,) int64 array
        Bundles whose geodesic Voronoi cells share a mesh edge; symmetric, sorted, no self loops.
    """
    triangles = dataset.triangles()
    if distances is None:
        distances = geodesic_distances(dataset.neutral, triangles, _dominant_vertices(layout))
    return geodesic_voronoi(distances, triangles)[1]
