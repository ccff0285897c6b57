"""Re-weighting the stitching when markers drop out: what a set of missing bundles changes.

Removing bundles changes (a) the geodesic owner of the vertices they owned and (b) the geodesic
adjacency rows around them, so the candidate rows of the queries whose owner has such a row, and
(c) the UV Voronoi cells of their UV Delaunay neighbours. :class:`Reweighting` finds (a) and (b)
for a present set from tables built once; the exact oracle (through
:mod:`lgi_gpu.fallback.locality`, which adds (c) as the queries whose natural neighbours are
missing) and the rasterised sessions (:mod:`lgi_gpu.stitching.nn_weights`, which find (c) as the pixel counts
that moved) both recompute only the rows it names.

Float64 NumPy, no warp and no lgi_gpu.kernels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lgi_gpu.fallback.geodesics import segments
from lgi_gpu.fallback.sibson import delaunay_neighbours

__all__ = ["INCREMENTAL_MIN_PRESENT", "DiagramChange", "Reweighting", "NEAREST_KEPT"]

# Below this fraction of bundles present nearly every row changes, and rebuilding them all costs
# less than finding and splicing the unchanged ones (measured on the ICT face: the rasterised
# incremental path breaks even at about 70 of 150 missing, the exact one at about 75).
INCREMENTAL_MIN_PRESENT = 0.5
# Nearest bundles kept per vertex for re-owning it when its bundle drops out; past them the
# vertex's whole distance row is searched.
NEAREST_KEPT = 8


@dataclass(frozen=True, eq=False)
class DiagramChange:
    """What one set of present bundles changes in the all-present geodesic Voronoi diagram.

    Attributes
    ----------
    missing : (M,) int64 array
        The missing bundles, ascending.
    moved : (N,) int64 array
        Vertices re-owned: those of the missing bundles' cells and those no bundle reaches.
    owner : (V,) int64 array
        Nearest present bundle of each vertex (global id); -1 where none reaches it geodesically.
    owner_fallback : (V,) int64 array
        ``owner``, with each lost vertex at its Euclidean-nearest present bundle.
    lost : (L,) int64 array
        Vertices no present bundle reaches, ascending.
    adjacent : (J, J) bool array
        Geodesic adjacency of the present bundles (missing rows and columns all False).
    changed_rows : (J + 1,) bool array
        Bundles whose candidate row (itself and its neighbours) differs from the all-present one,
        missing ones included; entry J stands for the vertices no bundle reaches.
    redo_queries : (Q,) bool array
        Queries whose candidates may differ: those whose all-present owner's row changed.
    """

    missing: np.ndarray
    moved: np.ndarray
    owner: np.ndarray
    owner_fallback: np.ndarray
    lost: np.ndarray
    adjacent: np.ndarray
    changed_rows: np.ndarray
    redo_queries: np.ndarray


class Reweighting:
    """The tables that turn a present set into its :class:`DiagramChange` without a full rebuild.

    Parameters
    ----------
    stitching : StitchingData
        Its all-present diagram (``owner``, ``adjacency``), distances, mesh edges and UV sites.
    """

    def __init__(self, stitching):
        sd = stitching
        J, V = sd.n_bundles, sd.n_vertices
        self.stitching = sd
        # Vertices of each bundle's cell in the full diagram; row J: those no bundle reaches.
        owner_key = np.where(sd.owner >= 0, sd.owner, J)
        self.query_owner_key = owner_key[sd.query_vertex]
        self.owned = np.split(np.argsort(owner_key, kind="stable"),
                              np.cumsum(np.bincount(owner_key, minlength=J + 1))[:-1])
        # Per cell, what a frame missing its bundle reads: its vertices' nearest bundles (the first
        # NEAREST_KEPT, ties by id: the first present one is the full argmin unless none is present
        # or the row holds a NaN) and the (vertex, mesh neighbour) pairs at them.
        self.dist_t = np.ascontiguousarray(sd.distances.T)
        nearest = np.argsort(self.dist_t, axis=1, kind="stable")[:, :NEAREST_KEPT]
        self.nan_row = np.isnan(self.dist_t).any(axis=1)
        ends = np.concatenate([sd.edges, sd.edges[:, ::-1]])
        ends = ends[np.argsort(ends[:, 0], kind="stable")]
        n_nbr = np.bincount(ends[:, 0], minlength=V)
        nbr_start = np.cumsum(n_nbr) - n_nbr
        self.cell_nearest = [nearest[v] for v in self.owned]
        self.cell_pairs = [(np.repeat(v, n_nbr[v]), ends[segments(nbr_start[v], n_nbr[v]), 1]) for v in self.owned]
        adj_off, adj = sd.adjacency
        self.adjacent = np.zeros((J, J), dtype=bool)
        self.adjacent[np.repeat(np.arange(J), np.diff(adj_off)), adj] = True
        self.uv_neighbours = delaunay_neighbours(sd.bundle_uv)  # CSR of the UV Delaunay neighbours

    def change(self, present: np.ndarray) -> DiagramChange:
        """The :class:`DiagramChange` of ``present`` ((J,) bool, at least one True)."""
        sd = self.stitching
        J = sd.n_bundles
        missing = np.flatnonzero(~present)
        cells = [*missing, J]
        moved, owner, owner_fallback, lost = self._reowned(present, missing, cells)

        # Adjacency: the full pairs between present bundles plus the pairs across the moved vertices' edges.
        a = owner[np.concatenate([self.cell_pairs[c][0] for c in cells])]
        b = owner[np.concatenate([self.cell_pairs[c][1] for c in cells])]
        cut = (a != b) & (a >= 0) & (b >= 0)
        adjacent = self.adjacent.copy()
        adjacent[missing] = False
        adjacent[:, missing] = False
        adjacent[a[cut], b[cut]] = True
        adjacent[b[cut], a[cut]] = True
        changed_rows = np.ones(J + 1, dtype=bool)
        changed_rows[:J] = np.any(adjacent != self.adjacent, axis=1) | ~present
        return DiagramChange(missing=missing, moved=moved, owner=owner, owner_fallback=owner_fallback, lost=lost,
                             adjacent=adjacent, changed_rows=changed_rows,
                             redo_queries=changed_rows[self.query_owner_key])

    def _reowned(self, present, missing, cells):
        """Owners with ``missing`` gone: only the vertices of their cells (and unreached ones) move,
        to their nearest present bundle (argmin with the missing columns at inf keeps the full
        diagram's lowest-id tie rule); unreached ones fall back to the Euclidean-nearest."""
        sd = self.stitching
        moved = np.concatenate([self.owned[c] for c in cells])
        ranked = np.concatenate([self.cell_nearest[c] for c in cells])
        first = np.argmax(present[ranked], axis=1)
        nearest = ranked[np.arange(moved.size), first]
        exact = np.flatnonzero(~present[nearest] | self.nan_row[moved])
        if exact.size:  # no near bundle present, or NaN distances: the argmin over the whole row
            d = self.dist_t[moved[exact]]
            d[:, missing] = np.inf
            nearest[exact] = np.argmin(d, axis=1)
        reached = np.isfinite(self.dist_t[moved, nearest])
        owner = sd.owner.copy()
        owner[moved] = np.where(reached, nearest, -1)
        owner_fallback = owner
        lost = np.sort(moved[~reached])
        if lost.size:
            live = np.flatnonzero(present)
            gap = sd.neutral[lost][:, None, :] - sd.bundle_xyz[live][None]
            owner_fallback = owner.copy()
            owner_fallback[lost] = live[np.argmin(np.einsum("vjk,vjk->vj", gap, gap), axis=1)]
        return moved, owner, owner_fallback, lost
