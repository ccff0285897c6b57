"""Stitching weights: how the per-bundle local surfaces are blended into one face (paper section 5).

The neutral mesh is split into a geodesic Voronoi diagram of the bundles
(:mod:`lgi_gpu.fallback.geodesics`); each vertex then takes exact natural-neighbour (Sibson)
coordinates in UV space (:mod:`lgi_gpu.fallback.sibson`), the cells clipped to the UV chart,
restricted to its geodesic cell's owner and that owner's geodesic Voronoi neighbours, so the blend
never reaches across a hole (the mouth or an eyelid) that is thin in UV but long on the surface.
The vertices of each bundle's own triangle are pinned to that bundle (weight exactly 1), so the
blended surface passes through every bundle. When markers drop out only the rows they change are
recomputed (:mod:`lgi_gpu.fallback.reweighting`).

This is the float64 oracle: clear code, vectorised NumPy, no warp and no lgi_gpu.kernels.

CSR convention: a CSR "matrix" is a tuple ``(offsets, ids[, weights])`` where row ``r`` is
``ids[offsets[r]:offsets[r + 1]]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import shapely

from lgi_gpu.core.model import BundleLayout, Dataset
from lgi_gpu.fallback import reweighting
from lgi_gpu.fallback.geodesics import (
    cell_adjacency,
    geodesic_distances,
    geodesic_voronoi,
    local_ids,
    mesh_edges,
    nearest_sites,
    voronoi_on_edges,
)
from lgi_gpu.fallback.locality import QueryRows, RemovalTables
from lgi_gpu.fallback.sibson import ON_SITE, sibson_weights, uv_chart

__all__ = [
    "ON_SITE",
    "StitchingData",
    "bundle_neighbours",
    "bundle_uvs",
    "dominant_vertices",
    "geodesic_distances",
    "geodesic_voronoi",
    "natural_neighbour_weights",
    "sibson_weights",
    "uv_chart",
]


def dominant_vertices(layout: BundleLayout) -> np.ndarray:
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
    dominant = dominant_vertices(layout)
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
            distances = geodesic_distances(neutral, triangles, dominant_vertices(layout))
        distances = np.asarray(distances, dtype=np.float64)
        if distances.shape != (layout.n_bundles, dataset.n_vertices):
            raise ValueError(f"distances must have shape {(layout.n_bundles, dataset.n_vertices)}, "
                             f"got {distances.shape}")
        edges = mesh_edges(triangles)
        owner, adjacency = voronoi_on_edges(distances, edges)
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
        present, live = self.checked_present(present)
        return self._vertex_rows(live, self.query_rows(present))

    def weights_many(self, presents, *, areas=None) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """:meth:`weights` of several present sets, re-weighted in one batched pass.

        Parameters
        ----------
        presents : (S, J) bool array
            One present set per row (each with at least one bundle).
        areas : callable, optional
            The area pass of the sets the locality tables cannot compose
            (:meth:`lgi_gpu.fallback.locality.RemovalTables.evaluate`); default the NumPy oracle
            :func:`lgi_gpu.fallback.sibson.half_plane_areas`, or the Warp kernel
            :func:`lgi_gpu.kernels.reweight.half_plane_areas` bound to a device.

        Returns
        -------
        list of S ``(offsets, bundle_ids, weights)``
            Each equal to ``weights(presents[s])``.
        """
        presents = np.asarray(presents, dtype=bool)
        if presents.ndim != 2 or presents.shape[1] != self.n_bundles:
            raise ValueError(f"presents must be an (S, {self.n_bundles}) bool array, got shape {presents.shape}")
        lives = [self.checked_present(p)[1] for p in presents]
        n = self.n_bundles
        local = [k for k, live in enumerate(lives) if n > live.size >= reweighting.INCREMENTAL_MIN_PRESENT * n]
        out = [None] * len(presents)
        if local:
            extra = {} if areas is None else {"areas": areas}
            for k, rows in zip(local, self.removal_tables.query_rows_many(presents[local], **extra)):
                out[k] = self._vertex_rows(lives[k], rows)
        for k in range(len(presents)):
            if out[k] is None:
                out[k] = self._vertex_rows(lives[k], self.query_rows(presents[k]))
        return out

    def query_rows(self, present: np.ndarray) -> QueryRows:
        """The weights of every (vertex, uv) query over ``present`` ((J,) bool), before seams, lost
        vertices and pins: directly when all or few are present, else through the locality tables."""
        n_bundles = self.n_bundles
        live = np.flatnonzero(present)
        if n_bundles > live.size >= reweighting.INCREMENTAL_MIN_PRESENT * n_bundles:
            return self.removal_tables.query_rows(present)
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
        _, site_ids, w = sibson_weights(self.bundle_uv[live], self.query_uv[kept], (cand_off, cand),
                                        domain=self.domain, chart=self.chart)
        lengths = np.zeros(self.query_vertex.size, dtype=np.int64)
        lengths[kept] = np.diff(cand_off)
        lost_vertices = np.flatnonzero(lost)
        return QueryRows(lengths=lengths, ids=live[site_ids], weights=w, lost=lost_vertices,
                         lost_owner=live[owner[lost_vertices]])

    def _vertex_rows(self, live: np.ndarray, query: QueryRows) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The vertex CSR of :meth:`weights` from the query rows over the present bundles ``live``."""
        n_bundles, n_vertices = self.n_bundles, self.n_vertices
        query_vertex = self.query_vertex[query.lengths > 0]
        # Average the queries of each vertex (seam vertices have several uvs).
        per_vertex = np.bincount(query_vertex, minlength=n_vertices).astype(np.float64)
        rows = np.repeat(self.query_vertex, query.lengths)
        vals = query.weights / per_vertex[rows]
        rows = np.concatenate([rows, query.lost])
        cols = np.concatenate([query.ids, query.lost_owner])
        vals = np.concatenate([vals, np.ones(query.lost.size)])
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
            owner = local_ids(live, self.n_bundles)[self.owner]
            moved = np.flatnonzero((self.owner >= 0) & (owner < 0))
            if moved.size:
                owner[moved] = nearest_sites(self.distances[np.ix_(live, moved)])
            adjacency = cell_adjacency(owner, self.edges, live.size)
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

    @property
    def reweighting(self) -> reweighting.Reweighting:
        """The tables of the incremental re-weighting (built on first use, kept)."""
        if "reweighting" not in self._cache:
            self._cache["reweighting"] = reweighting.Reweighting(self)
        return self._cache["reweighting"]

    @property
    def removal_tables(self) -> RemovalTables:
        """Each bundle's removal as a small table, and their grouping (:mod:`lgi_gpu.fallback.locality`)."""
        if "removal_tables" not in self._cache:
            self._cache["removal_tables"] = RemovalTables(self)
        return self._cache["removal_tables"]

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
        distances = geodesic_distances(dataset.neutral, triangles, dominant_vertices(layout))
    return geodesic_voronoi(distances, triangles)[1]

