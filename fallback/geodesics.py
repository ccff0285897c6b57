"""Geodesic distances on the neutral mesh and the geodesic Voronoi diagram of the bundles.

Decides which bundles may stitch a vertex: its cell's bundle and that cell's neighbours, never across
a hole (the mouth, an eyelid) that is thin in UV but long on the surface. Float64 NumPy oracle.

CSR convention: a CSR "matrix" is a tuple ``(offsets, ids[, weights])`` where row ``r`` is
``ids[offsets[r]:offsets[r + 1]]``.
"""

from __future__ import annotations

import numpy as np
import potpourri3d as pp3d
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph

__all__ = ["cell_adjacency", "geodesic_distances", "geodesic_voronoi", "local_ids", "mesh_edges",
           "nearest_sites", "pairs_to_csr", "segments", "voronoi_on_edges"]


def mesh_edges(triangles: np.ndarray) -> np.ndarray:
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
    edges = mesh_edges(triangles)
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
    return voronoi_on_edges(np.asarray(distances, dtype=np.float64),
                            mesh_edges(np.asarray(triangles, dtype=np.int64)))


def voronoi_on_edges(distances: np.ndarray, edges: np.ndarray) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """:func:`geodesic_voronoi` given the mesh's unique edges (E, 2), so per-frame calls skip finding them."""
    n_sites, n_vertices = distances.shape
    if n_sites == 0:
        return np.full(n_vertices, -1, dtype=np.int64), (np.zeros(1, dtype=np.int64), np.zeros(0, dtype=np.int64))
    owner = nearest_sites(distances)
    return owner, cell_adjacency(owner, edges, n_sites)


def local_ids(live: np.ndarray, n_bundles: int) -> np.ndarray:
    """(n_bundles + 1,) int64: the index into ``live`` of each global bundle id, -1 for a missing
    bundle; the extra last entry is -1 too, so an owner of -1 (none) maps to none."""
    local = np.full(n_bundles + 1, -1, dtype=np.int64)
    local[live] = np.arange(live.size)
    return local


def nearest_sites(distances: np.ndarray) -> np.ndarray:
    """(V,) row of the smallest of each column of ``distances`` (J >= 1, V), the first on ties;
    -1 where the column has no finite distance."""
    owner = np.argmin(distances, axis=0).astype(np.int64)
    owner[~np.isfinite(distances[owner, np.arange(distances.shape[1])])] = -1
    return owner


def cell_adjacency(owner: np.ndarray, edges: np.ndarray, n_sites: int) -> tuple[np.ndarray, np.ndarray]:
    """CSR adjacency of the cells ``owner`` (V,) (-1: no cell) across the mesh ``edges`` (E, 2)."""
    a, b = owner[edges[:, 0]], owner[edges[:, 1]]
    cut = (a != b) & (a >= 0) & (b >= 0)
    pairs = np.concatenate([np.stack([a[cut], b[cut]], 1), np.stack([b[cut], a[cut]], 1)])
    return pairs_to_csr(pairs, n_sites)



def pairs_to_csr(pairs: np.ndarray, n_rows: int) -> tuple[np.ndarray, np.ndarray]:
    """CSR of the unique (row, column) ``pairs``, rows sorted."""
    pairs = pairs.reshape(-1, 2).astype(np.int64)
    n_cols = int(pairs[:, 1].max()) + 1 if pairs.size else 1
    key = np.unique(pairs[:, 0] * n_cols + pairs[:, 1])  # rows grouped, columns sorted
    offsets = np.zeros(n_rows + 1, dtype=np.int64)
    np.cumsum(np.bincount(key // n_cols, minlength=n_rows), out=offsets[1:])
    return offsets, key % n_cols


def segments(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Flat indices ``starts[i] + 0 .. starts[i] + lengths[i] - 1`` for all i, in order: (sum(lengths),) int64."""
    lengths = np.asarray(lengths, dtype=np.int64)
    ends = np.cumsum(lengths)
    total = int(ends[-1]) if lengths.size else 0
    return np.repeat(np.asarray(starts, dtype=np.int64) - (ends - lengths), lengths) + np.arange(total)
