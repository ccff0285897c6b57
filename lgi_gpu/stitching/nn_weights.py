"""Natural-neighbour stitching weights: the exact oracle or a rasterised twin (moderngl or OpenCL).

``method="exact"`` is :meth:`lgi_gpu.fallback.stitching.StitchingData.weights`. The rasterised
methods replace only its Sibson step: the UV chart is rasterised at ``resolution`` pixels a side,
each pixel takes its nearest present bundle (a discrete Voronoi diagram), and a query's weight on
a candidate bundle is the number of that bundle's pixels it is closer to than the bundle is,
normalised (:mod:`lgi_gpu.kernels.nn_raster_common`). Everything around it follows the oracle
line by line: the candidates (the vertex's geodesic owner and the owner's geodesic Voronoi
neighbours, rebuilt over the present bundles), seam vertices averaging their uvs, unreachable
vertices taking the nearest bundle, pinned vertices weight exactly 1.

The pixels that count are those of the oracle's own clip: the UV chart (pixels in the eye and
mouth holes and past the chart's border never count) when the oracle clips its Sibson cells to
the chart (``StitchingData.chart``, the default), else its whole box. Either way the rasterised
weights converge to the oracle's as the resolution grows.

For per-frame use hold a :class:`NaturalNeighbourSession` (contexts and uploaded buffers are
kept); :func:`natural_neighbour_weights` keeps a few sessions cached for you. The session keeps
the all-present solution and, when markers drop out, recomputes only the rows the missing bundles
change (their vertices' owners, the adjacency rows around them, rows whose counts moved), uploading
only those rows' candidates and splicing the rebuilt rows into the kept CSR: equal to the full
rebuild (``weights(present, incremental=False)``), tested.
"""

from __future__ import annotations

import shutil
import time
import weakref

import numpy as np

from lgi_gpu.fallback import reweighting
from lgi_gpu.fallback.geodesics import segments as _segments
from lgi_gpu.fallback.sibson import ON_SITE
from lgi_gpu.fallback.stitching import StitchingData
from lgi_gpu.kernels import nn_raster_cl, nn_raster_gl
from lgi_gpu.kernels.nn_raster_cl import CLRaster
from lgi_gpu.kernels.nn_raster_common import PlatformUnavailable, RasterGrid
from lgi_gpu.kernels.nn_raster_gl import GLRaster

__all__ = ["METHODS", "NaturalNeighbourSession", "StitchingWeights", "natural_neighbour_weights",
           "platform_available"]

METHODS = ("exact", "moderngl", "opencl", "auto")
AUTO_ORDER = ("opencl", "moderngl")  # the rasterisers "auto" tries on a GPU, fastest measured first


class StitchingWeights(tuple):
    """``(offsets, bundle_ids, weights)``, unpacking like :meth:`StitchingData.weights`, plus ``.method``."""

    method: str

    def __new__(cls, offsets, bundle_ids, weights, method: str):
        self = super().__new__(cls, (offsets, bundle_ids, weights))
        self.method = method
        return self


def _check_opencl_linker(device) -> None:
    """PoCL links every kernel with the system linker ``ld`` (binutils) at its first launch, and aborts
    the whole process when there is none: refuse such a device up front, as an unavailable platform."""

    platform = str(getattr(getattr(device, "platform", None), "name", "")).lower()
    if ("portable computing language" in platform or "pocl" in platform) and shutil.which("ld") is None:
        raise PlatformUnavailable(f"PoCL ({device.name}) links its OpenCL kernels with the system linker 'ld', "
                                  "which is not on PATH; install binutils (Debian: apt-get install -y binutils)")


def _make_raster(method: str, stitching: StitchingData, resolution: int, chart):
    """A GLRaster or CLRaster owning its context; PlatformUnavailable when the platform is absent."""
    if method == "moderngl":
        raster = GLRaster
    else:
        raster = CLRaster
        RasterGrid.make(stitching.domain, resolution, len(stitching.query_uv))  # bad arguments first
        _check_opencl_linker(nn_raster_cl.create_context()[1].device)
    return raster(stitching.domain, stitching.query_uv, resolution, chart=chart)


def platform_available(method: str) -> tuple[bool, str]:
    """Whether ``"moderngl"`` or ``"opencl"`` can run here, and why not (or the device it found)."""
    try:
        if method == "moderngl":
            ctx = nn_raster_gl.create_context()
            renderer = ctx.info.get("GL_RENDERER", "")
            ctx.release()
            return True, renderer
        if method == "opencl":

            _, queue = nn_raster_cl.create_context()
            _check_opencl_linker(queue.device)
            return True, queue.device.name
    except PlatformUnavailable as exc:
        return False, str(exc)
    raise ValueError(f"method must be 'moderngl' or 'opencl', got {method!r}")


class NaturalNeighbourSession:
    """Per-frame natural-neighbour weights of one :class:`StitchingData`, with cached device state.

    Parameters
    ----------
    stitching : StitchingData
    method : {"exact", "moderngl", "opencl", "auto"}
        ``"auto"`` takes OpenCL on a GPU device, else moderngl on a hardware GPU, else the
        exact oracle (on a CPU, llvmpipe or PoCL, the oracle is exact and faster); :attr:`method`
        says which it took and :attr:`fallbacks` why it skipped the others. OpenCL comes first
        because on an H100 it measured 40-120x faster than moderngl on the NVIDIA GL driver for
        the same passes (perf/bench_nn_raster.py).
    resolution : int
        Raster pixels per side (rasterised methods).
    chart : Dataset or (T, 3, 2) float array, optional
        The UV triangles whose pixels count (holes excluded); default the oracle's own clip:
        ``stitching.uv_triangles`` when ``stitching.chart`` is set, else the oracle's whole box.

    Raises
    ------
    ValueError
        For an unknown method, or when ``"moderngl"``/``"opencl"`` was asked for and that
        platform cannot be created here (the message names what is missing).
    """

    def __init__(self, stitching: StitchingData, *, method: str = "auto", resolution: int = 1024, chart=None):
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        self.stitching = stitching
        self.resolution = int(resolution)
        if chart is None and getattr(stitching, "chart", None) is not None:
            chart = stitching.uv_triangles
        self.chart = chart
        self.fallbacks: dict[str, str] = {}
        self.raster = None
        self.device = "numpy (float64 oracle)"
        self.timings: dict[str, float] = {}
        self.rebuilt: dict[str, int] = {}  # rows the last rasterised call recomputed (queries, stale, vertices)
        self._base = None  # the all-present solution and the index arrays of the incremental path
        if method == "auto":
            for candidate in AUTO_ORDER:
                try:
                    raster = _make_raster(candidate, stitching, self.resolution, self.chart)
                except PlatformUnavailable as exc:
                    self.fallbacks[candidate] = str(exc)
                    continue
                if not raster.is_gpu:
                    # On a CPU (llvmpipe, PoCL) the exact oracle is both exact and faster.
                    self.fallbacks[candidate] = f"not a GPU: {raster.renderer}"
                    raster.release()
                    continue
                self.raster, method = raster, candidate
                break
            else:
                method = "exact"
        elif method != "exact":
            try:
                self.raster = _make_raster(method, stitching, self.resolution, self.chart)
            except PlatformUnavailable as exc:
                raise ValueError(f"method={method!r} is not available here: {exc}") from exc
        if self.raster is not None:
            self.device = self.raster.renderer
        self.method = method
        # (query, bundle) pairs within the oracle's on-site distance, as sorted keys query * J + bundle
        # (only such a query can take a site alone), and the queries that have one.
        keys = []
        for j in range(stitching.n_bundles):
            gap = stitching.query_uv - stitching.bundle_uv[j]
            keys.append(np.flatnonzero(np.einsum("pk,pk->p", gap, gap) < ON_SITE**2) * stitching.n_bundles + j)
        self._on_site = np.sort(np.concatenate(keys))
        self._near_site = np.zeros(stitching.query_uv.shape[0], dtype=bool)
        self._near_site[self._on_site // stitching.n_bundles] = True

    # ----------------------------------------------------------------------------------------
    def weights(self, present: np.ndarray | None = None, *, incremental: bool = True) -> StitchingWeights:
        """Weights over the present bundles, in the CSR format of :meth:`StitchingData.weights`.

        Parameters
        ----------
        present : (J,) bool array, optional
            Bundles whose marker is given this frame; default all.
        incremental : bool
            Rasterised methods: rebuild only the rows the missing bundles change, from the
            all-present solution kept by the session (computed on the first call; equal to the full
            rebuild, tested). False rebuilds everything (the reference, and what the resolution
            benchmark times).

        Notes
        -----
        :attr:`timings` holds this call's split in seconds: ``prepare`` (Voronoi over the present
        bundles, candidates), ``raster`` (device), ``assemble`` (counts to CSR weights), ``total``,
        and ``setup`` on the call that built the all-present solution. :attr:`rebuilt` says how many
        query rows (``stale``: of them, rows whose candidates stayed but counts moved) and vertex
        rows were recomputed.
        """
        if self.raster is None:
            start = time.perf_counter()
            out = self.stitching.weights(present)
            self.timings = {"total": time.perf_counter() - start}
            return StitchingWeights(*out, method="exact")
        return StitchingWeights(*self._raster_weights(present, incremental), method=self.method)

    def _raster_weights(self, present, incremental):
        sd = self.stitching
        t0 = time.perf_counter()
        n_bundles = sd.n_bundles
        present, live = sd.checked_present(present)
        setup = {}
        # With most bundles gone nearly every row changes: the full rebuild is then the cheaper one.
        incremental = incremental and live.size >= reweighting.INCREMENTAL_MIN_PRESENT * n_bundles
        if incremental and self._base is None:
            self._base = _Base(self)
            setup = {"setup": time.perf_counter() - t0}
            t0 = time.perf_counter()
        if not incremental:
            out, (t1, t2) = self._full(live)
            self.rebuilt = {"queries": sd.query_vertex.size, "stale": 0, "vertices": sd.n_vertices}
        elif live.size == n_bundles:
            # All present: the kept solution is the answer (the counts are deterministic).
            out = tuple(a.copy() for a in self._base.out)
            t1 = t2 = time.perf_counter()
            self.rebuilt = {"queries": 0, "stale": 0, "vertices": 0}
        else:
            out, (t1, t2), _ = self._base.frame(present, live)
        t3 = time.perf_counter()
        self.timings = {"prepare": t1 - t0, "raster": t2 - t1, "assemble": t3 - t2, "total": t3 - t0, **setup}
        return out

    def _full(self, live):
        """Every row from scratch: ``(offsets, ids, weights)`` and the (prepare, raster) end times."""
        sd = self.stitching
        n_bundles, n_vertices = sd.n_bundles, sd.n_vertices
        # The geodesic Voronoi over the present bundles, from the cached distances (the oracle's helper).
        owner, (adj_off, adj), lost = sd.present_diagram(live)
        # Candidates of every query: owner first, then the owner's geodesic neighbours; queries of
        # lost vertices get an empty row (the kernels skip them).
        n_queries = sd.query_vertex.size
        kept = ~lost[sd.query_vertex]
        cand_off, cand, row, rank = _candidate_rows(owner[sd.query_vertex], kept, adj_off, adj)
        t1 = time.perf_counter()

        counts = self.raster.counts(sd.bundle_uv[live], cand_off, cand)
        t2 = time.perf_counter()

        cand = live[cand]  # global ids from here on
        w = self._slot_weights(cand_off, row, rank == 0, counts, cand, np.arange(n_queries))
        # Seam vertices average their queries; lost vertices take their nearest bundle; pinned
        # vertices take their bundle alone (as in StitchingData.weights).
        per_vertex = np.bincount(sd.query_vertex[kept], minlength=n_vertices).astype(np.float64)
        rows = sd.query_vertex[row]
        lost_rows = np.flatnonzero(lost)
        pin_vertex, pin_bundle, pinned = self._pins(live)
        lengths, ids, vals = _assemble(n_bundles, n_vertices, rows, cand, w / per_vertex[rows], lost_rows,
                                       live[owner[lost_rows]], pin_vertex, pin_bundle, pinned)
        offsets = np.zeros(n_vertices + 1, dtype=np.int64)
        np.cumsum(lengths, out=offsets[1:])
        return (offsets, ids, vals), (t1, t2)

    def _pins(self, live):
        """Pinned ``(vertex, bundle)`` pairs of the present bundles (in bundle order) and the (V,) pinned mask."""
        sd = self.stitching
        pin_vertex = sd.pinned[live].ravel()
        pin_bundle = np.repeat(live, sd.pinned.shape[1])
        keep = pin_vertex >= 0
        pin_vertex, pin_bundle = pin_vertex[keep], pin_bundle[keep]
        pinned = np.zeros(sd.n_vertices, dtype=bool)
        pinned[pin_vertex] = True
        return pin_vertex, pin_bundle, pinned

    def _slot_weights(self, offsets, row, first, counts, cand, queries):
        """Discrete Sibson coordinates per candidate slot, with the oracle's two special rows.

        Parameters
        ----------
        offsets : (N + 1,) int array
            Row offsets of the slots.
        row : (C,) int array
            Row (into ``queries``) of each slot, non-decreasing.
        first : (C,) bool array
            The row's owner slot.
        counts : (C,) int array
            Stolen pixels per slot.
        cand : (C,) int array
            Global bundle id of each slot.
        queries : (N,) int array
            Query id of each row.

        Returns
        -------
        (C,) float64 array
            ``counts / row total``; a row that steals nothing takes its owner alone, a query on a
            candidate site takes that site alone.
        """
        sd = self.stitching
        n_rows = queries.size
        total = np.bincount(row, weights=counts, minlength=n_rows)
        w = counts / np.where(total > 0.0, total, 1.0)[row]
        length = np.diff(offsets)
        degenerate = np.flatnonzero(total <= 0.0)
        if degenerate.size:
            slots = _segments(offsets[degenerate], length[degenerate])
            w[slots] = first[slots]
        near_rows = np.flatnonzero(self._near_site[queries])
        near = _segments(offsets[near_rows], length[near_rows])
        if near.size:
            key = queries[row[near]] * sd.n_bundles + cand[near]
            at = np.minimum(np.searchsorted(self._on_site, key), self._on_site.size - 1)
            hit = near[self._on_site[at] == key]
            if hit.size:
                hit_rows = np.unique(row[hit])
                w[_segments(offsets[hit_rows], length[hit_rows])] = 0.0
                # The oracle's choice, its first on-site candidate: the owner if on site, else the
                # row's first (rows are the owner then ascending neighbours, or all ascending).
                owner_hit = np.zeros(n_rows, dtype=bool)
                owner_hit[row[hit[first[hit]]]] = True
                hit = hit[first[hit] | ~owner_hit[row[hit]]]
                r = row[hit]
                w[hit[np.concatenate([[True], r[1:] != r[:-1]])]] = 1.0
        return w

    def close(self) -> None:
        """Release the GL/CL state."""
        if self.raster is not None:
            self.raster.release()
            self.raster = None

    def __repr__(self) -> str:
        return f"NaturalNeighbourSession(method={self.method!r}, resolution={self.resolution}, device={self.device!r})"


def _candidate_rows(query_owner, kept, adj_off, adj):
    """CSR of each query's candidates: its owner, then the owner's adjacency row; empty where not ``kept``.

    Parameters
    ----------
    query_owner : (N,) int array
        Owner of each query (an id into the adjacency's rows).
    kept : (N,) bool array
        False for queries of lost vertices.
    adj_off, adj : (B + 1,) and (A,) int arrays
        The adjacency CSR.

    Returns
    -------
    cand_off : (N + 1,) int64 array
    cand : (C,) int array
        Candidate ids, in the adjacency's id space.
    row : (C,) int64 array
        Query (into the N) of each slot.
    rank : (C,) int64 array
        Position of each slot in its row (0: the owner).
    """
    n = query_owner.size
    degree = np.where(kept, 1 + np.diff(adj_off)[query_owner], 0)
    cand_off = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(degree, out=cand_off[1:])
    row = np.repeat(np.arange(n), degree)
    rank = np.arange(cand_off[-1]) - cand_off[row]
    row_owner = query_owner[row]
    neighbour = adj[np.minimum(adj_off[row_owner] + rank - 1, max(adj.size - 1, 0))] if adj.size else row_owner
    return cand_off, np.where(rank == 0, row_owner, neighbour), row, rank


def _assemble(n_bundles, n_rows, ent_vertex, ent_bundle, ent_val, lost_vertex, lost_bundle,
              pin_vertex, pin_bundle, pinned):
    """Vertex rows from per-query entries, as :meth:`StitchingData.weights` builds them (the full rebuild).

    Entries of one (vertex, bundle) are summed in the order given (query order, then lost, then
    pins); :func:`_merge_rows` does the same for the incremental path.

    Parameters
    ----------
    n_bundles : int
    n_rows : int
        Output rows.
    ent_vertex, ent_bundle, ent_val : (N,) arrays
        Query entries (vertex, global bundle, weight / queries of the vertex).
    lost_vertex, lost_bundle : (L,) int arrays
        Lost vertices and their nearest present bundle.
    pin_vertex, pin_bundle : (K,) int arrays
        Pinned (vertex, bundle) pairs.
    pinned : (V,) bool array
        Vertices some present bundle pins (their query and lost entries are dropped).

    Returns
    -------
    lengths : (n_rows,) int64 array
    ids : (W,) int64 array
        Bundle ids, sorted within each row, zero weights dropped.
    vals : (W,) float64 array
        Weights, each row normalised to sum 1.
    """
    free = ~pinned[ent_vertex]
    lost_free = lost_vertex[~pinned[lost_vertex]]
    rows = np.concatenate([ent_vertex[free], lost_free, pin_vertex])
    cols = np.concatenate([ent_bundle[free], lost_bundle[~pinned[lost_vertex]], pin_bundle])
    vals = np.concatenate([ent_val[free], np.ones(lost_free.size + pin_vertex.size)])
    # Merge duplicate (vertex, bundle) entries (seam vertices), sorted by row then bundle.
    key = rows * n_bundles + cols
    order = np.argsort(key, kind="stable")
    key, vals = key[order], vals[order]
    start = np.flatnonzero(np.concatenate([[True], key[1:] != key[:-1]])) if key.size else np.zeros(0, np.int64)
    vals = np.add.reduceat(vals, start) if key.size else vals
    key = key[start]
    nonzero = vals != 0.0
    key, vals = key[nonzero], vals[nonzero]
    out_rows = key // n_bundles
    lengths = np.bincount(out_rows, minlength=n_rows)
    sums = np.bincount(out_rows, weights=vals, minlength=n_rows)
    return lengths, (key % n_bundles).astype(np.int64), (vals / sums[out_rows]).astype(np.float64)


def _merge_rows(n_bundles, ent_vertex, ent_bundle, ent_val):
    """Vertex rows from (vertex, bundle, value) entries, as :func:`_assemble` merges them.

    Entries of one (vertex, bundle) are summed in the order given, zeros dropped, rows sorted by
    bundle and normalised to sum 1.

    Returns
    -------
    vertices : (R,) int64 array
        The vertices with entries, ascending.
    lengths : (R,) int64 array
    ids : (W,) int64 array
    vals : (W,) float64 array
    """
    key = ent_vertex * n_bundles + ent_bundle
    order = np.argsort(key, kind="stable")
    key, vals = key[order], ent_val[order]
    if not key.size:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    start = np.flatnonzero(np.concatenate([[True], key[1:] != key[:-1]]))
    vals = np.add.reduceat(vals, start)
    key = key[start]
    nonzero = vals != 0.0
    key, vals = key[nonzero], vals[nonzero]
    rows = key // n_bundles
    new_row = np.concatenate([[True], rows[1:] != rows[:-1]])
    local = np.cumsum(new_row) - 1
    lengths = np.bincount(local)
    sums = np.bincount(local, weights=vals)
    return rows[new_row], lengths, key - rows * n_bundles, vals / sums[local]


class _Pool:
    """A growable 1-D array whose first ``base.size`` items stay ``base``; :meth:`fill` writes the tail."""

    def __init__(self, base: np.ndarray):
        self.n_base = base.size
        self.data = np.empty(max(2 * base.size, 1024), dtype=base.dtype)
        self.data[:base.size] = base

    def fill(self, *parts: np.ndarray) -> np.ndarray:
        """Write ``parts`` one after the other after the base; the whole pool (garbage past them)."""
        need = self.n_base + sum(part.size for part in parts)
        if need > self.data.size:
            grown = np.empty(2 * need, dtype=self.data.dtype)
            grown[:self.n_base] = self.data[:self.n_base]
            self.data = grown
        at = self.n_base
        for part in parts:
            self.data[at:at + part.size] = part
            at += part.size
        return self.data


class _Base:
    """The all-present solution of a session and the index arrays that let a frame rebuild only what changed.

    Candidate rows are kept in ascending bundle order here (the owner flagged), so a vertex with a
    single query needs no sort. With bundles missing, only these change (equal to the full
    rebuild; tested):

    * the owners and the candidate rows that :class:`lgi_gpu.fallback.reweighting.Reweighting`
      finds, as for the exact oracle; those rows get new device slots, the other queries keep the
      base slots already on the device;
    * the counts of a row with unchanged candidates move only where a candidate's cell took
      pixels of a missing bundle (the device recounts only those slots and the new rows): such
      rows are found by comparing with the base counts.

    Vertices with a rebuilt query or a new owner (unless a present bundle pins them) and those a
    missing bundle pinned are reassembled and spliced into the base CSR; every other row is the
    base row, bit for bit.
    """

    def __init__(self, session: NaturalNeighbourSession):
        self.session = session
        sd = session.stitching
        J, V, Q = sd.n_bundles, sd.n_vertices, sd.query_vertex.size
        qv = sd.query_vertex
        # The owners, adjacency and rows a missing set changes: the oracle's own incremental logic.
        self.diagram = sd.reweighting
        # Queries of each vertex (ascending).
        n_queries_of = np.bincount(qv, minlength=V)
        self.v_qoff = np.concatenate([[0], np.cumsum(n_queries_of)])
        self.v_queries = np.argsort(qv, kind="stable")
        self.n_queries_of = n_queries_of.astype(np.float64)
        self.single = n_queries_of == 1
        self.eye = np.eye(J, dtype=bool)

        # An empty base, then a first frame that rebuilds every row fills it.
        self.n_base = 0
        self.cand, self.first = np.zeros(0, np.int64), np.zeros(0, bool)
        self.cand_off, self.counts = np.zeros(Q + 1, np.int64), np.zeros(0, np.uint32)
        self.spans = np.zeros((Q, 2), np.int32)
        self.out, self.out_len = (np.zeros(V + 1, np.int64), np.zeros(0, np.int64), np.zeros(0)), np.zeros(V, np.int64)
        self.cand_pool, self.w_pool = _Pool(self.cand), _Pool(np.zeros(0))
        self.ids_pool, self.vals_pool = _Pool(self.out[1]), _Pool(self.out[2])
        self.out, _, (cand_off, self.cand, self.first, self.counts, w) = self.frame(np.ones(J, bool), np.arange(J),
                                                                                    rebuild_all=True)
        self.cand_off = cand_off
        self.q_len = np.diff(cand_off)
        self.n_base = self.cand.size
        self.spans = np.stack([cand_off[:-1], cand_off[1:]], axis=1).astype(np.int32)
        self.slot_query = np.repeat(np.arange(Q), self.q_len)
        session.raster.set_base(sd.bundle_uv, np.arange(J), self.cand, self.counts)
        self.out_len = np.diff(self.out[0])
        self.cand_pool, self.w_pool = _Pool(self.cand), _Pool(w)
        self.ids_pool, self.vals_pool = _Pool(self.out[1]), _Pool(self.out[2])

    def frame(self, present, live, rebuild_all=False):
        """One frame's weights, rebuilding only what ``present`` changes against the base.

        Parameters
        ----------
        present : (J,) bool array
        live : (L,) int array
            ``flatnonzero(present)``.
        rebuild_all : bool
            Treat every row as changed (how the base itself is built, with all present).

        Returns
        -------
        out : ``(offsets (V + 1,), ids (W,), weights (W,))``
        times : (prepare end, raster end) from ``time.perf_counter``
        slots : ``(cand_off (P + 1,), cand (C,), owner flag (C,), counts (C',), weights (C,))`` of
            the rebuilt rows (the base, when ``rebuild_all``).
        """
        raster, sd = self.session.raster, self.session.stitching
        # The label pass needs only the sites: a GPU runs it while the candidates are built (a CPU
        # device, PoCL or llvmpipe, would only take the cores the building needs).
        early = raster.is_gpu
        if early:
            raster.frame_labels(sd.bundle_uv[live], live)
        change = self.diagram.change(present)
        redone = np.ones(sd.query_vertex.size, dtype=bool) if rebuild_all else change.redo_queries
        redo_q, p_len, p_cand, p_first, spans = self._new_slots(change, redone)
        t1 = time.perf_counter()

        if not early:
            raster.frame_labels(sd.bundle_uv[live], live)
        counts = raster.frame_counts(spans, p_cand)
        t2 = time.perf_counter()

        rows_q, sub_off, sub_len, sub_cand, sub_row, sub_w = self._rebuilt_rows(
            counts, redone, redo_q, p_len, p_cand, p_first, rebuild_all)
        out, n_vertices = self._spliced(change, live, rows_q, sub_off, sub_len, sub_cand, sub_row, sub_w, rebuild_all)
        self.session.rebuilt = {"queries": int(rows_q.size), "stale": int(rows_q.size - redo_q.size),
                                "vertices": n_vertices}
        return out, (t1, t2), (np.concatenate([[0], np.cumsum(p_len)]), p_cand, p_first, counts, sub_w)

    def _new_slots(self, change, redone):
        """Device slots of the rebuilt queries' candidates, after the base's.

        Returns
        -------
        redo_q : (P,) int64 array
            The rebuilt queries.
        p_len, p_cand, p_first : (P,), (C,), (C,) arrays
            Their candidate counts, candidates (each bundle and its neighbours, ascending: the
            query takes its owner's) and owner flags.
        spans : (Q, 2) int32 array
            Every query's slot range: the base's, or the new one.
        """
        sd = self.session.stitching
        J = sd.n_bundles
        redo_q = np.flatnonzero(redone)
        keys = np.flatnonzero(change.adjacent | self.eye)
        t_row = keys // J
        t_cand = keys - t_row * J
        t_len = np.bincount(t_row, minlength=J)
        t_start = np.cumsum(t_len) - t_len
        t_self = t_row == t_cand
        redo_vertex = sd.query_vertex[redo_q]
        p_owner = change.owner_fallback[redo_vertex]
        p_len = np.where(change.owner[redo_vertex] >= 0, t_len[p_owner], 0)
        p_idx = _segments(t_start[p_owner], p_len)
        p_end = np.cumsum(p_len)
        spans = self.spans.copy()
        spans[redo_q, 0] = self.n_base + p_end - p_len
        spans[redo_q, 1] = self.n_base + p_end
        return redo_q, p_len, t_cand[p_idx], t_self[p_idx], spans

    def _rebuilt_rows(self, counts, redone, redo_q, p_len, p_cand, p_first, rebuild_all):
        """The weights of the rebuilt queries and of the base rows whose counts moved (a candidate's
        cell took missing pixels): ``(rows_q, sub_off, sub_len, sub_cand, sub_row, sub_w)``."""
        qv = self.session.stitching.query_vertex
        if rebuild_all:
            stale = np.zeros(0, np.int64)
        else:
            moved_counts = np.zeros(qv.size, dtype=bool)
            moved_counts[self.slot_query[np.flatnonzero(counts[:self.n_base] != self.counts)]] = True
            stale = np.flatnonzero(moved_counts & ~redone)
        s_len = self.q_len[stale] if stale.size else np.zeros(0, np.int64)
        s_idx = _segments(self.cand_off[stale], s_len)
        rows_q = np.concatenate([redo_q, stale])
        sub_len = np.concatenate([p_len, s_len])
        sub_cand = np.concatenate([p_cand, self.cand[s_idx]])
        sub_off = np.zeros(rows_q.size + 1, dtype=np.int64)
        np.cumsum(sub_len, out=sub_off[1:])
        sub_row = np.repeat(np.arange(rows_q.size), sub_len)
        sub_w = self.session._slot_weights(sub_off, sub_row, np.concatenate([p_first, self.first[s_idx]]),
                                           np.concatenate([counts[self.n_base:], counts[s_idx]]), sub_cand, rows_q)
        return rows_q, sub_off, sub_len, sub_cand, sub_row, sub_w

    def _spliced(self, change, live, rows_q, sub_off, sub_len, sub_cand, sub_row, sub_w, rebuild_all):
        """The vertex CSR: the rebuilt rows' vertices reassembled, spliced into the base rows.

        Returns ``(offsets, ids, weights)`` and the number of vertex rows rebuilt.
        """
        session, sd = self.session, self.session.stitching
        J, V = sd.n_bundles, sd.n_vertices
        qv = sd.query_vertex
        owner, owner_fb, lost = change.owner, change.owner_fallback, change.lost
        pin_vertex, pin_bundle, pinned = session._pins(live)
        row_vertex = qv[rows_q]
        if rebuild_all:
            redo_v = np.ones(V, dtype=bool)
        else:
            redo_v = np.zeros(V, dtype=bool)
            redo_v[row_vertex] = True
            redo_v[change.moved] = True
            redo_v &= ~pinned  # a present bundle's pin: the base row
            pin_missing = sd.pinned[change.missing].ravel()
            redo_v[pin_missing[pin_missing >= 0]] = True
        # A vertex with one query, not pinned and not lost: its row is its query's (already sorted).
        fast_row = self.single[row_vertex] & ~pinned[row_vertex] & (owner[row_vertex] >= 0)
        take = np.flatnonzero(fast_row[sub_row] & (sub_w != 0.0))
        f_row = sub_row[take]
        f_vals = sub_w[take]
        f_vals = f_vals / np.bincount(f_row, weights=f_vals, minlength=rows_q.size)[f_row]
        f_len = np.bincount(f_row, minlength=rows_q.size)[fast_row]
        f_vertex = row_vertex[fast_row]
        # The others (seam vertices, lost, pinned) through the general merge.
        general = redo_v.copy()
        general[f_vertex] = False
        g = np.flatnonzero(general)
        g_query = g[~pinned[g]]
        queries = self.v_queries[_segments(self.v_qoff[g_query], self.v_qoff[g_query + 1] - self.v_qoff[g_query])]
        q_start = self.cand_off[:-1].copy()
        q_len = self.q_len.copy() if self.n_base else np.zeros(qv.size, np.int64)
        q_start[rows_q] = self.n_base + sub_off[:-1]
        q_len[rows_q] = sub_len
        idx = _segments(q_start[queries], q_len[queries])
        e_vertex = np.repeat(qv[queries], q_len[queries])
        lost_free = lost[~pinned[lost]]
        here = redo_v[pin_vertex]
        g_vertex, g_len, g_ids, g_vals = _merge_rows(
            J, np.concatenate([e_vertex, lost_free, pin_vertex[here]]),
            np.concatenate([self.cand_pool.fill(sub_cand)[idx], owner_fb[lost_free], pin_bundle[here]]),
            np.concatenate([self.w_pool.fill(sub_w)[idx] / self.n_queries_of[e_vertex],
                            np.ones(lost_free.size + np.count_nonzero(here))]))

        # Splice the rebuilt rows into the base CSR.
        vertices = np.concatenate([f_vertex, g_vertex])
        lengths = np.concatenate([f_len, g_len])
        new_len = self.out_len.copy()
        new_len[vertices] = lengths
        offsets = np.zeros(V + 1, dtype=np.int64)
        np.cumsum(new_len, out=offsets[1:])
        # Output item k reads pool item k + shift; the shift is constant over each run of base rows,
        # so it is spread over runs rather than rows.
        shift = self.out[0][:-1] - offsets[:-1]
        shift[vertices] = self.ids_pool.n_base + np.cumsum(lengths) - lengths - offsets[vertices]
        runs = np.flatnonzero(np.concatenate([[True], shift[1:] != shift[:-1]]))
        out_idx = np.repeat(shift[runs], np.diff(np.append(offsets[runs], offsets[-1]))) + np.arange(offsets[-1])
        out = (offsets, np.take(self.ids_pool.fill(sub_cand[take], g_ids), out_idx),
               np.take(self.vals_pool.fill(f_vals, g_vals), out_idx))
        return out, int(vertices.size)


_SESSIONS: list = []  # (weakref to stitching, method asked, resolution, chart, session), most recent last
_MAX_SESSIONS = 4


def natural_neighbour_weights(stitching: StitchingData, present: np.ndarray | None = None, *,
                              method: str = "exact", resolution: int = 1024, chart=None) -> StitchingWeights:
    """Per-vertex natural-neighbour stitching weights over the present bundles.

    Parameters
    ----------
    stitching : StitchingData
    present : (J,) bool array, optional
        Bundles whose marker is given this frame; default all. The Voronoi diagram and the
        candidates are rebuilt over the present ones.
    method : {"exact", "moderngl", "opencl", "auto"}
        See :class:`NaturalNeighbourSession`; ``result.method`` says which one ran.
    resolution : int
        Raster pixels per side.
    chart : Dataset or (T, 3, 2) float array, optional
        UV triangles whose pixels count; default the box (see :class:`NaturalNeighbourSession`).

    Returns
    -------
    StitchingWeights
        ``(offsets (V + 1,), bundle_ids (W,), weights (W,))`` as from :meth:`StitchingData.weights`:
        rows sorted, non-negative, summing to 1, pinned vertices exactly 1; ``.method`` attribute.

    Notes
    -----
    The session (GL/CL context, mask, uploaded queries) is cached for the last few
    ``(stitching, method, resolution, chart)`` combinations, so repeated per-frame calls only
    upload this frame's sites and candidates.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if method == "exact":
        return StitchingWeights(*stitching.weights(present), method="exact")
    # Entries are found and dropped by position, never by ==: comparing two live weakrefs compares
    # their StitchingData, whose array fields have no truth value.
    for k, (ref, asked, res, ch, session) in enumerate(_SESSIONS):
        if ref() is stitching and asked == method and res == int(resolution) and ch is chart:
            _SESSIONS.append(_SESSIONS.pop(k))
            return session.weights(present)
    session = NaturalNeighbourSession(stitching, method=method, resolution=resolution, chart=chart)
    _SESSIONS.append((weakref.ref(stitching), method, int(resolution), chart, session))
    while len(_SESSIONS) > _MAX_SESSIONS or any(e[0]() is None for e in _SESSIONS):
        k = next((k for k, e in enumerate(_SESSIONS) if e[0]() is None), 0)
        _SESSIONS.pop(k)[4].close()
    return session.weights(present)
