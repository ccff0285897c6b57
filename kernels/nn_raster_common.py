"""Shared geometry of the rasterised natural-neighbour (discrete Sibson) weights, and its NumPy reference.

Both rasterisers (:mod:`lgi_gpu.kernels.nn_raster_gl`, :mod:`lgi_gpu.kernels.nn_raster_cl`) work
on the same integer lattice, so they give bit-identical counts to each other and to the reference
here, whatever the float behaviour of the device:

* The raster is a square of ``R x R`` pixels over the UV ``domain`` box (the box is widened to a
  square about its centre, so pixels are square and distances Euclidean in uv). Pixels outside
  the mask (the chart, or by default the box) never count.
* Every point (a site, a query, a chart triangle corner) is snapped to a subpixel lattice of
  ``S`` steps per pixel, ``R * S <= 32768``; a pixel centre is ``i * S + S / 2``. Squared distances
  are then exact integers below 2**31, compared exactly in uint32 on every device.
* Pass 1, the nearest-site map: each masked-in pixel takes its nearest site (lowest index on
  ties) and its squared distance ``d``.
* Pass 2, the steal: a pixel ``p`` of site ``n`` is stolen by every query ``q`` with
  ``|p - q|^2 < d`` (strict) for which ``n`` is a candidate of ``q``: ``counts[k] += 1`` for that
  candidate slot ``k``. The queries within ``sqrt(d)`` are found through a uniform bin grid, so
  the work is the stolen area itself (scatter, integer atomics: deterministic).

``counts[k] / sum(row)`` is the discrete Sibson coordinate; as ``R`` grows it tends to the
exact area ratio of :func:`lgi_gpu.fallback.stitching.sibson_weights` when the mask is the box.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["PlatformUnavailable", "RasterGrid", "chart_mask_reference", "label_map_reference",
           "steal_counts_reference", "steal_counts_from_labels"]

# R * S stays at or below this: squared lattice distances then fit in uint32 (and int32 products
# of the chart edge tests in int64).
SUB_RANGE = 32768
MAX_RESOLUTION = SUB_RANGE // 2


class PlatformUnavailable(RuntimeError):
    """The GL or OpenCL platform a rasteriser needs cannot be created here; the message says what is missing."""


@dataclass(frozen=True, eq=False)
class RasterGrid:
    """The pixel and subpixel lattice of one raster.

    Attributes
    ----------
    resolution : int
        ``R``: pixels per side.
    subpixel : int
        ``S``: lattice steps per pixel (even).
    origin : (2,) float64 array
        UV of the raster's lower-left corner.
    side : float
        UV side of the square raster.
    domain : (x0, y0, x1, y1) floats
        The box whose inside pixels may count (the oracle's domain).
    bins : int
        Query bins per side.
    """

    resolution: int
    subpixel: int
    origin: np.ndarray
    side: float
    domain: tuple[float, float, float, float]
    bins: int

    @classmethod
    def make(cls, domain, resolution: int, n_queries: int) -> "RasterGrid":
        resolution = int(resolution)
        if not 8 <= resolution <= MAX_RESOLUTION:
            raise ValueError(f"resolution must be in [8, {MAX_RESOLUTION}], got {resolution}")
        x0, y0, x1, y1 = (float(v) for v in domain)
        if not (x1 > x0 and y1 > y0):
            raise ValueError(f"domain must be (x0, y0, x1, y1) with x1 > x0 and y1 > y0, got {domain}")
        side = max(x1 - x0, y1 - y0)
        centre = np.array([0.5 * (x0 + x1), 0.5 * (y0 + y1)])
        subpixel = 2 * (MAX_RESOLUTION // resolution)
        # About two queries per bin: the disc of a pixel then covers few empty bins.
        bins = int(np.clip(np.sqrt(max(n_queries, 1) / 2.0), 1, min(resolution, 1024)))
        return cls(resolution, subpixel, centre - 0.5 * side, side, (x0, y0, x1, y1), bins)

    @property
    def extent(self) -> int:
        """``R * S``: the lattice coordinate of the raster's far edge."""
        return self.resolution * self.subpixel

    def snap(self, points) -> np.ndarray:
        """(N, 2) int32 lattice coordinates of uv ``points`` (clamped to the raster)."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        lattice = np.rint((points - self.origin) / self.side * self.extent)
        return np.clip(lattice, 0, self.extent).astype(np.int32)

    def pixel_centres(self) -> np.ndarray:
        """(R, R, 2) float64 uv of the pixel centres, indexed ``[row j (v), column i (u)]``."""
        t = (np.arange(self.resolution) + 0.5) / self.resolution * self.side
        u, v = np.meshgrid(self.origin[0] + t, self.origin[1] + t)
        return np.stack([u, v], axis=-1)

    def pixel_area(self) -> float:
        return (self.side / self.resolution) ** 2

    def box_mask(self) -> np.ndarray:
        """(R, R) bool: pixels whose centre lies inside the domain box."""
        centres = self.pixel_centres()
        x0, y0, x1, y1 = self.domain
        return ((centres[..., 0] >= x0) & (centres[..., 0] <= x1)
                & (centres[..., 1] >= y0) & (centres[..., 1] <= y1))

    def query_bins(self, query_lattice: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Queries sorted into the bin grid.

        Returns
        -------
        bin_start : (bins * bins + 1,) int32 array
            Queries of bin ``b = by * bins + bx`` are ``order[bin_start[b]:bin_start[b + 1]]``.
        order : (P,) int32 array
            Query ids, bin by bin.
        """
        b = self.bin_of(query_lattice)
        key = b[:, 1] * self.bins + b[:, 0]
        order = np.argsort(key, kind="stable").astype(np.int32)
        bin_start = np.zeros(self.bins * self.bins + 1, dtype=np.int64)
        np.cumsum(np.bincount(key, minlength=self.bins * self.bins), out=bin_start[1:])
        return bin_start.astype(np.int32), order

    def bin_of(self, lattice: np.ndarray) -> np.ndarray:
        """(N, 2) int64 bin coordinates of lattice points (the kernels use the same formula)."""
        return np.minimum(np.asarray(lattice, dtype=np.int64) * self.bins // self.extent, self.bins - 1)


class SpanCounts:
    """The per-frame interface both rasterisers share (:class:`~lgi_gpu.kernels.nn_raster_gl.GLRaster`,
    :class:`~lgi_gpu.kernels.nn_raster_cl.CLRaster`): :meth:`span_counts` is :meth:`frame_labels`
    then :meth:`frame_counts`.

    A subclass starts with an empty ``_base`` and provides ``_upload_base(counts)`` (the base
    candidates ``_base`` and their counts to the device), ``_keep_base_labels()`` (a device copy
    of the label map just drawn), ``_run_labels(site_uv, site_ids, changed)``,
    ``_span_candidates(extra)`` (the device buffer of ``base ++ extra``) and
    ``_run_steal(spans, cand_buf, n_slots, n_base)``.
    """

    n_queries: int
    _base: np.ndarray
    _n_ids: int

    def set_base(self, site_uv, site_ids, cand, counts) -> None:
        """Keep a base frame on the device for :meth:`span_counts`: its label map, candidates and counts.

        Parameters
        ----------
        site_uv : (J, 2) float array
            The base frame's sites (every site a later frame may have).
        site_ids : (J,) int array
            Their ids (non-negative).
        cand : (C0,) int array
            Base candidate ids, uploaded once.
        counts : (C0,) int array
            Their counts under the base sites (as :meth:`span_counts` returned them).
        """
        self._base = np.ascontiguousarray(cand, dtype=np.int32)
        counts = np.ascontiguousarray(counts, dtype=np.uint32)
        if counts.shape != self._base.shape:
            raise ValueError(f"counts must have shape {self._base.shape}, got {counts.shape}")
        self._n_ids = int(max(np.max(site_ids, initial=-1), np.max(self._base, initial=-1))) + 1
        self._upload_base(counts)
        self._run_labels(site_uv, site_ids)
        self._keep_base_labels()

    def span_counts(self, site_uv, site_ids, spans, extra) -> np.ndarray:
        """Stolen pixels per slot of the base candidates followed by ``extra``, rows given as spans.

        Parameters
        ----------
        site_uv : (J', 2) float array
            This frame's sites.
        site_ids : (J',) int array
            The id each site has in the candidate arrays (labels carry these ids).
        spans : (P, 2) int array
            ``[start, end)`` of each query's candidates in ``base ++ extra`` (``set_base``);
            ``start == end`` skips the query.
        extra : (E,) int array
            Candidate ids appended after the base this frame (only these are uploaded).

        Returns
        -------
        (C0 + E,) uint32 array
            Counts of every slot a span covers (exact, as from ``counts``); the other slots
            hold garbage.

        Notes
        -----
        With a base set, a slot of the base whose site's cell is the base's (no pixel changed site)
        keeps its base count and the steal skips it: only the grown cells and the extra rows are
        counted. Without a base every covered slot is counted.
        """
        self.frame_labels(site_uv, site_ids)
        return self.frame_counts(spans, extra)

    def frame_labels(self, site_uv, site_ids) -> None:
        """Queue this frame's label pass (the first half of :meth:`span_counts`).

        The device runs it while the caller builds the candidates for :meth:`frame_counts`.
        """
        site_ids = np.asarray(site_ids, dtype=np.int32)
        changed = None
        if self._base.size:
            # Sites absent this frame count as changed: their base slots start at 0 (and stay there).
            changed = np.ones(self._n_ids, dtype=np.int32)
            changed[site_ids] = 0
        self._run_labels(site_uv, site_ids, changed)

    def frame_counts(self, spans, extra) -> np.ndarray:
        """The steal of :meth:`span_counts` after :meth:`frame_labels`; same spans, extra and result."""
        spans = np.asarray(spans, dtype=np.int32)
        if spans.shape != (self.n_queries, 2):
            raise ValueError(f"spans must have shape {(self.n_queries, 2)}, got {spans.shape}")
        extra = np.ascontiguousarray(extra, dtype=np.int32)
        n_base = self._base.size
        return self._run_steal(spans, self._span_candidates(extra), n_base + extra.size, n_base)


def chart_triangles(chart) -> np.ndarray | None:
    """(T, 3, 2) float64 UV triangles of ``chart``: a Dataset, an array of them, or None."""
    if chart is None:
        return None
    if hasattr(chart, "triangle_uvs") and hasattr(chart, "uv"):
        return np.asarray(chart.uv, dtype=np.float64)[chart.triangle_uvs()]
    tri = np.asarray(chart, dtype=np.float64)
    if tri.ndim != 3 or tri.shape[1:] != (3, 2):
        raise ValueError(f"chart must be a Dataset or a (T, 3, 2) array of UV triangles, got shape {tri.shape}")
    if not np.all(np.isfinite(tri)):
        raise ValueError("chart triangles hold NaN or infinite uvs")
    return tri


def _floor_div(a, b):
    return np.floor_divide(a, b)


def _ceil_div(a, b):
    return -np.floor_divide(-a, b)


def chart_mask_reference(grid: RasterGrid, triangles: np.ndarray) -> np.ndarray:
    """(R, R) bool: pixels whose centre lies in (or on the edge of) some UV triangle, inside the box.

    The exact integer edge test of the OpenCL mask kernel (``mask_chart_kernel``), vectorised.
    """
    R, S = grid.resolution, grid.subpixel
    corners = grid.snap(np.asarray(triangles, dtype=np.float64).reshape(-1, 2)).reshape(-1, 3, 2).astype(np.int64)
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    keep = area != 0
    corners, area = corners[keep], area[keep]
    low, high = corners.min(axis=1), corners.max(axis=1)
    i0 = np.maximum(_ceil_div(low - S // 2, S), 0)
    i1 = np.minimum(_floor_div(high - S // 2, S), R - 1)
    width = np.maximum(i1 - i0 + 1, 0)
    n = width[:, 0] * width[:, 1]
    tri = np.repeat(np.arange(len(corners)), n)
    local = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
    px = i0[tri, 0] + local % np.maximum(width[tri, 0], 1)
    py = i0[tri, 1] + local // np.maximum(width[tri, 0], 1)
    cx, cy = px * S + S // 2, py * S + S // 2
    sign = np.sign(area)[tri]
    inside = np.ones(tri.size, dtype=bool)
    for e in range(3):
        p, q = corners[tri, e], corners[tri, (e + 1) % 3]
        edge = (q[:, 0] - p[:, 0]) * (cy - p[:, 1]) - (q[:, 1] - p[:, 1]) * (cx - p[:, 0])
        inside &= edge * sign >= 0
    mask = np.zeros((R, R), dtype=bool)
    mask[py[inside], px[inside]] = True
    return mask & grid.box_mask()


def label_map_reference(grid: RasterGrid, mask: np.ndarray, site_lattice: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pass 1 in NumPy: (R, R) int32 nearest site (-1 outside the mask) and (R, R) int64 squared distance."""
    R, S = grid.resolution, grid.subpixel
    centre = np.arange(R, dtype=np.int64) * S + S // 2
    labels = np.full((R, R), -1, dtype=np.int32)
    dist = np.zeros((R, R), dtype=np.int64)
    rows, cols = np.nonzero(mask)
    if site_lattice.shape[0] == 0 or rows.size == 0:
        return labels, dist
    best = np.full(rows.size, np.iinfo(np.int64).max)
    arg = np.zeros(rows.size, dtype=np.int32)
    for k, (sx, sy) in enumerate(np.asarray(site_lattice, dtype=np.int64)):
        d = (centre[cols] - sx) ** 2 + (centre[rows] - sy) ** 2
        better = d < best
        best[better], arg[better] = d[better], k
    labels[rows, cols], dist[rows, cols] = arg, best
    return labels, dist


def steal_counts_from_labels(grid: RasterGrid, labels: np.ndarray, dist: np.ndarray, query_lattice: np.ndarray,
                             cand_offsets: np.ndarray, cand: np.ndarray, queries=None) -> np.ndarray:
    """Pass 2 in NumPy, query by query over the bounding box of its candidates' cells.

    Returns (C,) int64 counts, one per candidate slot; only the rows in ``queries`` (default all)
    are filled.
    """
    R, S = grid.resolution, grid.subpixel
    centre = np.arange(R, dtype=np.int64) * S + S // 2
    n_sites = int(max(labels.max() + 1, cand.max() + 1 if cand.size else 0, 1))
    # Pixel bounding box of every site's cell.
    rows, cols = np.nonzero(labels >= 0)
    lab = labels[rows, cols]
    box = np.zeros((n_sites, 4), dtype=np.int64)
    box[:, 0] = box[:, 1] = R
    box[:, 2] = box[:, 3] = -1
    np.minimum.at(box[:, 0], lab, cols)
    np.minimum.at(box[:, 1], lab, rows)
    np.maximum.at(box[:, 2], lab, cols)
    np.maximum.at(box[:, 3], lab, rows)
    counts = np.zeros(cand.size, dtype=np.int64)
    q_all = np.asarray(query_lattice, dtype=np.int64)
    for qi in range(len(cand_offsets) - 1) if queries is None else queries:
        lo, hi = cand_offsets[qi], cand_offsets[qi + 1]
        if hi == lo:
            continue
        ids = cand[lo:hi]
        b = box[ids]
        c0, r0, c1, r1 = b[:, 0].min(), b[:, 1].min(), b[:, 2].max(), b[:, 3].max()
        if c1 < c0:
            continue
        sub_l, sub_d = labels[r0:r1 + 1, c0:c1 + 1], dist[r0:r1 + 1, c0:c1 + 1]
        dq = (centre[c0:c1 + 1][None, :] - q_all[qi, 0]) ** 2 + (centre[r0:r1 + 1][:, None] - q_all[qi, 1]) ** 2
        stolen = (dq < sub_d) & (sub_l >= 0)
        counts[lo:hi] = np.bincount(sub_l[stolen], minlength=n_sites)[ids]
    return counts


def steal_counts_reference(grid: RasterGrid, mask: np.ndarray, site_lattice: np.ndarray, query_lattice: np.ndarray,
                           cand_offsets: np.ndarray, cand: np.ndarray, queries=None) -> np.ndarray:
    """Both passes in NumPy: the brute-force twin of the kernels' ``counts`` (bit-identical)."""
    labels, dist = label_map_reference(grid, mask, site_lattice)
    return steal_counts_from_labels(grid, labels, dist, query_lattice, cand_offsets, cand, queries)
