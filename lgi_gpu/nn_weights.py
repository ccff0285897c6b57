"""Natural-neighbour stitching weights: the exact oracle or a rasterised twin (moderngl or OpenCL).

``method="exact"`` is :meth:`lgi_gpu.fallback.stitching.StitchingData.weights`. The rasterised
methods replace only its Sibson step: the UV chart is rasterised at ``resolution`` pixels a side,
each pixel takes its nearest present bundle (a discrete Voronoi diagram), and a query's weight on
a candidate bundle is the number of that bundle's pixels it is closer to than the bundle is,
normalised (:mod:`lgi_gpu.kernels.nn_raster_common`). Everything around it follows the oracle
line by line: the candidates (the vertex's geodesic owner and the owner's geodesic Voronoi
neighbours, rebuilt over the present bundles), seam vertices averaging their uvs, unreachable
vertices taking the nearest bundle, pinned vertices weight exactly 1.

With no chart the pixels are those of the oracle's box and the weights converge to the oracle's
as the resolution grows. With a chart (the UV triangles) pixels in the eye and mouth holes and
outside the face never count: queries whose new Voronoi cell reaches into a hole or past the
chart's border then differ from the (box) oracle by the area that falls there.

For per-frame use hold a :class:`NaturalNeighbourSession` (contexts and uploaded buffers are
kept); :func:`natural_neighbour_weights` keeps a few sessions cached for you.
"""

from __future__ import annotations

import time
import weakref

import numpy as np

from lgi_gpu.fallback.stitching import _ON_SITE, StitchingData
from lgi_gpu.kernels.nn_raster_common import PlatformUnavailable

__all__ = ["METHODS", "NaturalNeighbourSession", "StitchingWeights", "natural_neighbour_weights",
           "platform_available"]

METHODS = ("exact", "moderngl", "opencl", "auto")


class StitchingWeights(tuple):
    """``(offsets, bundle_ids, weights)``, unpacking like :meth:`StitchingData.weights`, plus ``.method``."""

    method: str

    def __new__(cls, offsets, bundle_ids, weights, method: str):
        self = super().__new__(cls, (offsets, bundle_ids, weights))
        self.method = method
        return self


def _make_raster(method: str, stitching: StitchingData, resolution: int, chart):
    """A GLRaster or CLRaster owning its context; PlatformUnavailable when the platform is absent."""
    if method == "moderngl":
        from lgi_gpu.kernels.nn_raster_gl import GLRaster as Raster
    else:
        from lgi_gpu.kernels.nn_raster_cl import CLRaster as Raster
    return Raster(stitching.domain, stitching.query_uv, resolution, chart=chart)


def platform_available(method: str) -> tuple[bool, str]:
    """Whether ``"moderngl"`` or ``"opencl"`` can run here, and why not (or the device it found)."""
    try:
        if method == "moderngl":
            from lgi_gpu.kernels import nn_raster_gl

            ctx = nn_raster_gl.create_context()
            renderer = ctx.info.get("GL_RENDERER", "")
            ctx.release()
            return True, renderer
        if method == "opencl":
            from lgi_gpu.kernels import nn_raster_cl

            _, queue = nn_raster_cl.create_context()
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
        ``"auto"`` takes moderngl on a hardware GPU, else OpenCL on a GPU device, else the
        exact oracle (on a CPU, llvmpipe or PoCL, the oracle is exact and faster); :attr:`method` says which it took and :attr:`fallbacks` why it skipped the others.
    resolution : int
        Raster pixels per side (rasterised methods).
    chart : Dataset or (T, 3, 2) float array, optional
        The UV triangles whose pixels count (holes excluded); default
        ``stitching.uv_triangles`` when that attribute exists, else the oracle's whole box.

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
        self.chart = getattr(stitching, "uv_triangles", None) if chart is None else chart
        self.fallbacks: dict[str, str] = {}
        self.raster = None
        self.device = "numpy (float64 oracle)"
        self.timings: dict[str, float] = {}
        if method == "auto":
            for candidate in ("moderngl", "opencl"):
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
        # Queries within the oracle's on-site distance of some bundle (only they can take a site alone).
        near = np.zeros(stitching.query_uv.shape[0], dtype=bool)
        for j in range(stitching.n_bundles):
            gap = stitching.query_uv - stitching.bundle_uv[j]
            near |= np.einsum("pk,pk->p", gap, gap) < _ON_SITE**2
        self._near_site = near

    # ----------------------------------------------------------------------------------------
    def weights(self, present: np.ndarray | None = None) -> StitchingWeights:
        """Weights over the present bundles, in the CSR format of :meth:`StitchingData.weights`."""
        if self.raster is None:
            start = time.perf_counter()
            out = self.stitching.weights(present)
            self.timings = {"total": time.perf_counter() - start}
            return StitchingWeights(*out, method="exact")
        return StitchingWeights(*self._raster_weights(present), method=self.method)

    def _raster_weights(self, present):
        sd = self.stitching
        t0 = time.perf_counter()
        n_bundles, n_vertices = sd.n_bundles, sd.n_vertices
        present = np.ones(n_bundles, dtype=bool) if present is None else np.asarray(present, dtype=bool)
        if present.shape != (n_bundles,):
            raise ValueError(f"present must be a ({n_bundles},) bool array, got shape {present.shape}")
        live = np.flatnonzero(present)
        if live.size == 0:
            raise ValueError("no bundle is present: the stitching weights need at least one")
        # The geodesic Voronoi over the present bundles, from the cached distances (the oracle's helper).
        owner, (adj_off, adj), lost = sd.present_diagram(live)

        # Candidates of every query: owner first, then the owner's geodesic neighbours; queries of
        # lost vertices get an empty row (the kernels skip them).
        n_queries = sd.query_vertex.size
        query_owner = owner[sd.query_vertex]
        kept = ~lost[sd.query_vertex]
        degree = np.where(kept, 1 + np.diff(adj_off)[query_owner], 0)
        cand_off = np.zeros(n_queries + 1, dtype=np.int64)
        np.cumsum(degree, out=cand_off[1:])
        row = np.repeat(np.arange(n_queries), degree)
        rank = np.arange(cand_off[-1]) - cand_off[row]
        row_owner = query_owner[row]
        neighbour = adj[np.minimum(adj_off[row_owner] + rank - 1, max(adj.size - 1, 0))] if adj.size else row_owner
        cand = np.where(rank == 0, row_owner, neighbour)
        t1 = time.perf_counter()

        counts = self.raster.counts(sd.bundle_uv[live], cand_off, cand)
        t2 = time.perf_counter()

        # Discrete Sibson coordinates, with the oracle's two special rows.
        total = np.bincount(row, weights=counts, minlength=n_queries)
        first = rank == 0
        degenerate = total <= 0.0
        w = np.where(degenerate[row], first.astype(np.float64), counts / np.where(total > 0.0, total, 1.0)[row])
        on_site = np.zeros(row.size, dtype=bool)
        near = np.flatnonzero(self._near_site[row])
        if near.size:
            gap = sd.query_uv[row[near]] - sd.bundle_uv[live][cand[near]]
            on_site[near] = np.einsum("ck,ck->c", gap, gap) < _ON_SITE**2
        if np.any(on_site):
            hit_rows = np.unique(row[on_site])
            w[np.isin(row, hit_rows)] = 0.0
            first_hit = np.flatnonzero(on_site)
            first_hit = first_hit[np.unique(row[first_hit], return_index=True)[1]]
            w[first_hit] = 1.0

        # Seam vertices average their queries; lost vertices take their nearest bundle; pinned
        # vertices take their bundle alone (as in StitchingData.weights).
        per_vertex = np.bincount(sd.query_vertex[kept], minlength=n_vertices).astype(np.float64)
        rows = sd.query_vertex[row]
        cols = live[cand]
        vals = w / per_vertex[rows]
        lost_rows = np.flatnonzero(lost)
        pin_vertex = sd.pinned[live].ravel()
        pin_bundle = np.repeat(live, 3)
        keep = pin_vertex >= 0
        pin_vertex, pin_bundle = pin_vertex[keep], pin_bundle[keep]
        pinned = np.zeros(n_vertices, dtype=bool)
        pinned[pin_vertex] = True
        free = ~pinned[rows]
        lost_free = lost_rows[~pinned[lost_rows]]
        rows = np.concatenate([rows[free], lost_free, pin_vertex])
        cols = np.concatenate([cols[free], live[owner[lost_free]], pin_bundle])
        vals = np.concatenate([vals[free], np.ones(lost_free.size + pin_vertex.size)])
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
        offsets = np.zeros(n_vertices + 1, dtype=np.int64)
        np.cumsum(np.bincount(out_rows, minlength=n_vertices), out=offsets[1:])
        sums = np.bincount(out_rows, weights=vals, minlength=n_vertices)
        vals = vals / sums[out_rows]
        t3 = time.perf_counter()
        self.timings = {"prepare": t1 - t0, "raster": t2 - t1, "assemble": t3 - t2, "total": t3 - t0}
        return offsets, (key % n_bundles).astype(np.int64), vals.astype(np.float64)

    def close(self) -> None:
        """Release the GL/CL state."""
        if self.raster is not None:
            self.raster.release()
            self.raster = None

    def __repr__(self) -> str:
        return f"NaturalNeighbourSession(method={self.method!r}, resolution={self.resolution}, device={self.device!r})"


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
    for entry in _SESSIONS:
        ref, asked, res, ch, session = entry
        if ref() is stitching and asked == method and res == int(resolution) and ch is chart:
            _SESSIONS.remove(entry)
            _SESSIONS.append(entry)
            return session.weights(present)
    session = NaturalNeighbourSession(stitching, method=method, resolution=resolution, chart=chart)
    _SESSIONS.append((weakref.ref(stitching), method, int(resolution), chart, session))
    while len(_SESSIONS) > _MAX_SESSIONS or any(e[0]() is None for e in _SESSIONS):
        dead = next((e for e in _SESSIONS if e[0]() is None), _SESSIONS[0])
        _SESSIONS.remove(dead)
        dead[4].close()
    return session.weights(present)
