"""Locality of the re-weighting: a missing marker changes the weights only near its site.

A query's Sibson weights read the UV cells of its candidates only inside the query's own inserted
cell, which meets exactly the cells of its natural neighbours (the sites whose circumcircles hold
it). So removing bundle ``a`` changes a query row only when ``a`` is one of the query's natural
neighbours (the region ``a``'s site shares with its natural neighbours) or when the row's
candidates change (its owner was ``a``, or its owner's geodesic adjacency row changed). With
several bundles missing the new natural neighbours of a query are among the removed sites' UV
Delaunay neighbours, so everything a group of missing bundles does stays inside a region that the
group's tables below bound.

:class:`RemovalTables` keeps, per bundle, the query rows its removal alone changes and their new
weights (J small tables, built once per stitching state). A present set is applied by grouping
its missing bundles: two groups whose regions do not touch (no shared row, and neither changes a
bundle the other's rows read) compose by splicing each group's rows into the all-present rows;
groups that touch are merged and the merged group is re-weighted exactly, only over its rows. The
result equals the exact re-weighting of the whole present set (tested, within 1e-12: the same
float64 Sibson evaluation on the same rows).

Float64 NumPy, no warp and no lgi_gpu.kernels.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from lgi_gpu.fallback.geodesics import local_ids, segments
from lgi_gpu.fallback.sibson import (
    ChartPairs,
    chart_pairs,
    clipped_area,
    half_plane_areas,
    polygon_sizes,
    sibson_weights,
    voronoi_cells,
)

__all__ = ["GroupRows", "QueryRows", "RemovalTables", "natural_neighbours"]


@dataclass(frozen=True, eq=False)
class QueryRows:
    """Per-query weights over the present bundles, before seams, lost vertices and pins.

    Attributes
    ----------
    lengths : (Q,) int64 array
        Candidates of each query; 0 for a query of a lost vertex (or one no bundle reaches).
    ids : (C,) int64 array
        Global bundle ids, row by row: the owner, then its geodesic neighbours ascending.
    weights : (C,) float64 array
    lost : (L,) int64 array
        Vertices no present bundle reaches, ascending.
    lost_owner : (L,) int64 array
        Their Euclidean-nearest present bundle.
    """

    lengths: np.ndarray
    ids: np.ndarray
    weights: np.ndarray
    lost: np.ndarray
    lost_owner: np.ndarray


@dataclass(frozen=True, eq=False)
class GroupRows:
    """What removing one group of bundles (and only it) does to the query rows.

    Attributes
    ----------
    group : (G,) int64 array
        The missing bundles, ascending.
    rows : (R,) int64 array
        Queries whose row may differ from the all-present one, ascending.
    lengths, ids, weights : (R,), (C,), (C,) arrays
        Those rows' new candidates (global ids) and weights; length 0 for a lost vertex's query.
        ``weights`` is None while the group waits for its area pass (``pending``).
    lost, lost_owner : (L,) int64 arrays
        Vertices the group leaves unreached and their Euclidean-nearest present bundle.
    owners : (J,) bool array
        The group and the owners of the new rows: a removal that changes one of their adjacency
        rows changes these rows' candidates.
    reach : (J,) bool array
        The group, the rows' natural neighbours and the group's UV Delaunay neighbours (the only
        sites whose cells grow into the group's): removing one of them changes these rows' cells.
    changes : (J,) bool array
        The group and the bundles whose geodesic adjacency row its removal changes.

    pending : ChartPairs or None
        The Sibson pairs whose areas give ``weights`` (None once they are known).

    Two removals whose rows are disjoint, neither of which changes an adjacency row the other's
    rows read nor removes a site in the other's reach, leave each other's rows as they are, and
    every other row as it is (its owner, candidates and natural neighbours untouched by both).
    """

    group: np.ndarray
    rows: np.ndarray
    lengths: np.ndarray
    ids: np.ndarray
    weights: np.ndarray
    lost: np.ndarray
    lost_owner: np.ndarray
    owners: np.ndarray
    reach: np.ndarray
    changes: np.ndarray
    pending: ChartPairs | None = None

    def touches(self, other: "GroupRows") -> bool:
        """Whether the two removals interact, so that splicing both results would not be exact."""
        return bool(np.any(self.owners & other.changes) or np.any(other.owners & self.changes)
                    or np.any(self.reach[other.group]) or np.any(other.reach[self.group])
                    or np.intersect1d(self.rows, other.rows, assume_unique=True).size)


def natural_neighbours(sites: np.ndarray, queries: np.ndarray, domain) -> tuple[np.ndarray, np.ndarray]:
    """Each query's natural neighbours among all sites: those its inserted cell steals area from.

    Parameters
    ----------
    sites : (J, 2) float array
    queries : (Q, 2) float array
    domain : (x0, y0, x1, y1) floats
        The box the Voronoi cells are clipped to (as in :func:`sibson_weights`).

    Returns
    -------
    offsets : (Q + 1,) int64 array
    ids : (N,) int64 array
        Site ids, ascending within each row: ``area(cell_j ∩ {|x - q| <= |x - s_j|}) > 0``.
    """
    cells = voronoi_cells(sites, domain)
    sizes = polygon_sizes(cells)
    # The part of cell j nearer q than s_j is empty unless q is within twice the cell's radius of s_j.
    radius = np.sqrt(np.max(np.sum((cells - sites[:, None, :]) ** 2, axis=2), axis=1))
    gap = np.linalg.norm(queries[:, None, :] - sites[None], axis=2)
    query, site = np.nonzero(gap <= 2.0 * radius[None] * (1.0 + 1e-9))
    area = np.zeros(query.size)
    for size in np.unique(sizes[site]):
        pick = np.flatnonzero(sizes[site] == size)
        q, s = queries[query[pick]], sites[site[pick]]
        area[pick] = clipped_area(cells[site[pick], :size], s - q, 0.5 * (q + s))
    keep = area > 0.0
    offsets = np.zeros(len(queries) + 1, dtype=np.int64)
    np.cumsum(np.bincount(query[keep], minlength=len(queries)), out=offsets[1:])
    return offsets, site[keep].astype(np.int64)


class RemovalTables:
    """Per-bundle re-weighting tables of one stitching state, and the grouping that applies them.

    Parameters
    ----------
    stitching : StitchingData
        With its all-present query rows (:meth:`StitchingData.query_rows`) and incremental
        re-weighting (:attr:`StitchingData.reweighting`).
    """

    def __init__(self, stitching):
        sd = self.stitching = stitching
        J, Q = sd.n_bundles, sd.query_vertex.size
        self.full = sd.query_rows(np.ones(J, dtype=bool))
        self.full_offsets = np.zeros(Q + 1, dtype=np.int64)
        np.cumsum(self.full.lengths, out=self.full_offsets[1:])
        nn_off, nn_ids = natural_neighbours(sd.bundle_uv, sd.query_uv, sd.domain)
        self.nn_off, self.nn_ids = nn_off, nn_ids
        # Queries of which each bundle is a natural neighbour: the region its removal reaches.
        order = np.argsort(nn_ids, kind="stable")
        self.nn_query = np.repeat(np.arange(Q), np.diff(nn_off))[order]
        self.nn_query_off = np.zeros(J + 1, dtype=np.int64)
        np.cumsum(np.bincount(nn_ids, minlength=J), out=self.nn_query_off[1:])
        uv_off, uv_nbr = sd.reweighting.uv_neighbours
        self.uv_off, self.uv_nbr = uv_off, uv_nbr
        # Row o: bundle o, then every other bundle ascending (the order of a candidate row).
        self.owner_first = np.argsort(np.where(np.eye(J, dtype=bool), -1, np.arange(J)[None]), axis=1)
        self._single: dict[int, GroupRows] = {}

    def single(self, bundle: int) -> GroupRows:
        """The table of ``bundle``: its removal alone (built on first use, kept)."""
        if bundle not in self._single:
            self._single[bundle] = self.exact_group(np.array([bundle]))
        return self._single[bundle]

    def precompute(self, areas=half_plane_areas) -> None:
        """Build every bundle's table now, in one area pass (occlusions then only look them up)."""
        missing = [j for j in range(self.stitching.n_bundles) if j not in self._single]
        for g in self.evaluate([self.plan_group(np.array([j])) for j in missing], areas):
            self._single[int(g.group[0])] = g

    # ----------------------------------------------------------------------------------------
    def exact_group(self, group: np.ndarray) -> GroupRows:
        """The exact re-weighting of the rows that removing ``group`` (ascending ids) may change."""
        return self.evaluate([self.plan_group(group)])[0]

    def plan_group(self, group: np.ndarray) -> GroupRows:
        """:meth:`exact_group` up to its area pass (``pending``; with no chart, evaluated at once)."""
        sd = self.stitching
        J = sd.n_bundles
        present = np.ones(J, dtype=bool)
        present[group] = False
        live = np.flatnonzero(present)
        change = sd.reweighting.change(present)
        # Rows whose candidates changed, and rows with a missing natural neighbour.
        affected = change.redo_queries.copy()
        affected[self.nn_query[segments(self.nn_query_off[group], np.diff(self.nn_query_off)[group])]] = True
        affected &= self.full.lengths > 0  # a query no bundle reaches stays empty
        rows = np.flatnonzero(affected)
        lost = np.zeros(sd.n_vertices, dtype=bool)
        lost[change.lost] = True
        row_owner = change.owner_fallback[sd.query_vertex[rows]]
        kept = ~lost[sd.query_vertex[rows]]
        # Candidates: the owner, then its geodesic neighbours ascending (the oracle's order), from
        # one template row per bundle.
        template = np.take_along_axis(change.adjacent | np.eye(J, dtype=bool), self.owner_first, axis=1)
        t_len = template.sum(axis=1)
        t_ids = self.owner_first[template]  # row by row
        t_start = np.cumsum(t_len) - t_len
        lengths = np.where(kept, t_len[row_owner], 0)
        ids = t_ids[segments(t_start[row_owner], lengths)].astype(np.int64)
        offsets = np.zeros(int(kept.sum()) + 1, dtype=np.int64)
        np.cumsum(lengths[kept], out=offsets[1:])
        pending, weights = None, np.zeros(0)
        if ids.size and sd.chart is not None:
            pending = chart_pairs(sd.bundle_uv[live], sd.query_uv[rows[kept]], (offsets, local_ids(live, J)[ids]),
                                  domain=sd.domain, chart=sd.chart)
            weights = None
        elif ids.size:
            weights = sibson_weights(sd.bundle_uv[live], sd.query_uv[rows[kept]], (offsets, local_ids(live, J)[ids]),
                                     domain=sd.domain)[2]
        owners = np.zeros(J, dtype=bool)
        owners[group] = True
        owners[row_owner] = True
        reach = np.zeros(J, dtype=bool)
        reach[group] = True
        reach[self.uv_nbr[segments(self.uv_off[group], np.diff(self.uv_off)[group])]] = True
        reach[self.nn_ids[segments(self.nn_off[rows], np.diff(self.nn_off)[rows])]] = True
        changes = change.changed_rows[:J].copy()  # the missing ones included
        lost_owner = change.owner_fallback[change.lost]
        return GroupRows(group=np.asarray(group, np.int64), rows=rows, lengths=lengths, ids=ids, weights=weights,
                         lost=change.lost, lost_owner=lost_owner, owners=owners, reach=reach, changes=changes,
                         pending=pending)

    @staticmethod
    def evaluate(groups: list[GroupRows], areas=half_plane_areas) -> list[GroupRows]:
        """The groups with their weights: every pending group's areas in one ``areas`` pass.

        ``areas`` takes and returns what :func:`lgi_gpu.fallback.sibson.half_plane_areas` does
        (the NumPy oracle, or the Warp kernel :func:`lgi_gpu.kernels.reweight.half_plane_areas`).
        """
        pending = [g for g in groups if g.pending is not None]
        if not pending:
            return list(groups)
        edge_off, edges, cell_of, normal, point = [np.zeros(1, np.int64)], [], [], [], []
        edge_base = region_base = 0
        for g in pending:
            pairs = g.pending
            edge_off.append(pairs.edge_off[1:] + edge_base)
            edges.append(pairs.edges)
            cell_of.append(pairs.cell_of + region_base)
            normal.append(pairs.normal)
            point.append(pairs.point)
            edge_base += pairs.edges.shape[0]
            region_base += pairs.edge_off.size - 1
        area = areas(np.concatenate(edge_off), np.concatenate(edges), np.concatenate(cell_of),
                     np.concatenate(normal), np.concatenate(point))
        done, at = {}, 0
        for g in pending:
            n = g.pending.ids.size
            done[id(g)] = dataclasses.replace(g, weights=g.pending.weights(area[at:at + n]), pending=None)
            at += n
        return [done.get(id(g), g) for g in groups]

    def groups(self, missing: np.ndarray) -> list[GroupRows]:
        """The missing bundles in groups that do not touch, each re-weighted (a lone bundle: its table)."""
        return self.evaluate(self.grouping(missing))

    def grouping(self, missing: np.ndarray) -> list[GroupRows]:
        """:meth:`groups` before the area pass: lone bundles' tables (or their plans, when not yet
        built) and the merged groups' plans."""
        groups = [self._single.get(int(j)) or self.plan_group(np.array([j])) for j in missing]
        while True:
            merged = self._merge_touching(groups)
            if len(merged) == len(groups):
                return groups
            groups = [g if len(members) == 1 else self.plan_group(np.sort(np.concatenate([m.group for m in members])))
                      for g, members in merged]

    @staticmethod
    def _merge_touching(groups: list[GroupRows]) -> list[tuple[GroupRows, list[GroupRows]]]:
        """Connected components of the groups under :meth:`GroupRows.touches` (each with its first group)."""
        parent = list(range(len(groups)))

        def root(i):
            while parent[i] != i:
                parent[i] = parent[parent[i]]
                i = parent[i]
            return i

        for i in range(len(groups)):
            for k in range(i + 1, len(groups)):
                if root(i) != root(k) and groups[i].touches(groups[k]):
                    parent[root(k)] = root(i)
        components: dict[int, list[GroupRows]] = {}
        for i, g in enumerate(groups):
            components.setdefault(root(i), []).append(g)
        return [(members[0], members) for members in components.values()]

    def query_rows(self, present: np.ndarray) -> QueryRows:
        """The query rows over ``present``: the all-present rows with each group's rows spliced in."""
        return self.query_rows_many([present])[0]

    def query_rows_many(self, presents, areas=half_plane_areas) -> list[QueryRows]:
        """:meth:`query_rows` of several present sets, every group they need evaluated in one pass.

        Parameters
        ----------
        presents : sequence of (J,) bool arrays
        areas : callable
            The area pass (:meth:`evaluate`).
        """
        groupings = [self.grouping(np.flatnonzero(~np.asarray(p, dtype=bool))) for p in presents]
        # A group shared by several sets (a lone marker's table, a recurring cluster) is evaluated once.
        unique = {}
        for grouping in groupings:
            for g in grouping:
                unique.setdefault(tuple(g.group.tolist()), g)
        keys = list(unique)
        evaluated = dict(zip(keys, self.evaluate([unique[k] for k in keys], areas)))
        for key, g in evaluated.items():
            if len(key) == 1:
                self._single[key[0]] = g  # the lone bundle's table, kept
        return [self._spliced(np.asarray(p, dtype=bool), [evaluated[tuple(g.group.tolist())] for g in grouping])
                for p, grouping in zip(presents, groupings)]

    def _spliced(self, present: np.ndarray, groups: list[GroupRows]) -> QueryRows:
        """The all-present rows with each (evaluated, non-touching) group's rows spliced in."""
        full = self.full
        lengths = full.lengths.copy()
        # Each output row reads a run of the pool: the full rows, then the groups' rows one after another.
        start = self.full_offsets[:-1].copy()
        pool_ids, pool_w, at = [full.ids], [full.weights], full.ids.size
        for g in groups:
            g_off = np.zeros(g.rows.size + 1, dtype=np.int64)
            np.cumsum(g.lengths, out=g_off[1:])
            lengths[g.rows] = g.lengths
            start[g.rows] = at + g_off[:-1]
            pool_ids.append(g.ids)
            pool_w.append(g.weights)
            at += g.ids.size
        take = segments(start, lengths)
        # Lost vertices take their Euclidean-nearest present bundle, whichever group removed theirs.
        sd = self.stitching
        lost = np.unique(np.concatenate([full.lost] + [g.lost for g in groups]))
        live = np.flatnonzero(present)
        gap = sd.neutral[lost][:, None, :] - sd.bundle_xyz[live][None]
        lost_owner = live[np.argmin(np.einsum("vjk,vjk->vj", gap, gap), axis=1)] if lost.size else lost
        return QueryRows(lengths=lengths, ids=np.concatenate(pool_ids)[take], weights=np.concatenate(pool_w)[take],
                         lost=lost, lost_owner=lost_owner)
