"""Rasterised natural-neighbour (discrete Sibson) counts in UV space with pyopencl.

The same lattice, passes and counts as :mod:`lgi_gpu.kernels.nn_raster_gl` (see
:mod:`lgi_gpu.kernels.nn_raster_common`): the chart mask by an exact integer edge test per UV
triangle (``mask_chart_kernel``, twin of :func:`chart_mask_reference`), then per frame the
nearest-site map and the steal with integer atomics. Prefers a GPU device, else any (PoCL's CPU
device on machines without one).

Labels carry caller-given site ids and each query's candidates are a ``[start, end)`` span into
one candidate array, so a per-frame caller can keep a fixed base candidate array on the device
and upload only the rows that changed (:meth:`CLRaster.span_counts`); the label pass then flags
the cells that grew against the base label map and the steal skips the base rows' slots of the
others (their counts are the base's).
"""

from __future__ import annotations

import numpy as np

from lgi_gpu.kernels.nn_raster_common import PlatformUnavailable, RasterGrid, SpanCounts, chart_triangles

__all__ = ["CLRaster", "create_context"]

_SOURCE = r"""
__kernel void mask_chart_kernel(__global const int2 *corners, const int n_triangles, const int R, const int S,
                                __global uchar *mask)
{
    int t = get_global_id(0);
    if (t >= n_triangles) return;
    int2 a = corners[3 * t], b = corners[3 * t + 1], c = corners[3 * t + 2];
    long area = (long)(b.x - a.x) * (c.y - a.y) - (long)(b.y - a.y) * (c.x - a.x);
    if (area == 0) return;
    long sign = area > 0 ? 1 : -1;
    int2 lo = min(min(a, b), c), hi = max(max(a, b), c);
    int h = S / 2;
    /* first pixel centre >= lo, last <= hi (centres at i * S + S / 2) */
    if (hi.x - h < 0 || hi.y - h < 0) return;
    int i0 = lo.x - h > 0 ? (lo.x - h + S - 1) / S : 0, j0 = lo.y - h > 0 ? (lo.y - h + S - 1) / S : 0;
    int i1 = min((hi.x - h) / S, R - 1), j1 = min((hi.y - h) / S, R - 1);
    for (int j = j0; j <= j1; ++j) {
        long cy = (long)j * S + h;
        for (int i = i0; i <= i1; ++i) {
            long cx = (long)i * S + h;
            long e0 = ((long)(b.x - a.x) * (cy - a.y) - (long)(b.y - a.y) * (cx - a.x)) * sign;
            long e1 = ((long)(c.x - b.x) * (cy - b.y) - (long)(c.y - b.y) * (cx - b.x)) * sign;
            long e2 = ((long)(a.x - c.x) * (cy - c.y) - (long)(a.y - c.y) * (cx - c.x)) * sign;
            if (e0 >= 0 && e1 >= 0 && e2 >= 0) mask[j * R + i] = 1;
        }
    }
}

__kernel void mask_and_kernel(__global uchar *mask, __global const uchar *box, const int n)
{
    int k = get_global_id(0);
    if (k < n) mask[k] = mask[k] & box[k];
}

__kernel void label_kernel(__global const uchar *mask, __global const int2 *sites, __global const int *site_ids,
                           const int n_sites, const int R, const int S, __global int *labels, __global uint *dist,
                           const int track, __global const int *base_labels, __global int *changed)
{
    int i = get_global_id(0), j = get_global_id(1);
    if (i >= R || j >= R) return;
    int at = j * R + i;
    if (!mask[at]) { labels[at] = -1; dist[at] = 0u; return; }
    int2 c = (int2)(i * S + S / 2, j * S + S / 2);
    uint best = 0xFFFFFFFFu;
    int arg = -1;
    for (int k = 0; k < n_sites; ++k) {
        int2 e = c - sites[k];
        uint d = (uint)(e.x * e.x) + (uint)(e.y * e.y);
        if (d < best) { best = d; arg = k; }
    }
    int g = arg < 0 ? -1 : site_ids[arg];
    labels[at] = g;
    dist[at] = best;
    /* A cell only grows when sites drop out: it changed iff it took a pixel of another site. */
    if (track && g >= 0 && g != base_labels[at]) changed[g] = 1;
}

/* Base slots start at the base count where their site's cell is unchanged (the steal then skips
   them), every other slot at 0. */
__kernel void init_counts_kernel(__global const int *cand, __global const uint *base_counts,
                                 __global const int *changed, const int n_base, const int n_slots,
                                 __global uint *counts)
{
    int k = get_global_id(0);
    if (k >= n_slots) return;
    counts[k] = (k < n_base && !changed[cand[k]]) ? base_counts[k] : 0u;
}

__kernel void steal_kernel(__global const int *labels, __global const uint *dist, __global const int2 *qpos,
                           __global const int *qid, __global const int *bin_start, __global const int2 *cand_span,
                           __global const int *cand, const int R, const int S, const int G, const int n_base,
                           __global const int *changed, __global const uchar *hot_bin,
                           volatile __global uint *counts)
{
    int i = get_global_id(0), j = get_global_id(1);
    if (i >= R || j >= R) return;
    int at = j * R + i;
    int n = labels[at];
    uint d = dist[at];
    if (n < 0 || d == 0u) return;
    /* An unchanged cell counts only for rows outside the base (their slots start at 0). */
    int skip_base = n_base > 0 && !changed[n];
    int E = R * S;
    int2 c = (int2)(i * S + S / 2, j * S + S / 2);
    int r = (int)ceil(sqrt((float)d)) + 1;
    int2 lo = min(max(c - r, (int2)(0)) * G / E, (int2)(G - 1));
    int2 hi = min(min(c + r, (int2)(E)) * G / E, (int2)(G - 1));
    for (int by = lo.y; by <= hi.y; ++by) {
        for (int bx = lo.x; bx <= hi.x; ++bx) {
            int b = by * G + bx;
            if (skip_base && !hot_bin[b]) continue;  /* no row outside the base here */
            for (int t = bin_start[b]; t < bin_start[b + 1]; ++t) {
                int2 e = c - qpos[t];
                uint dq = (uint)(e.x * e.x) + (uint)(e.y * e.y);
                if (dq >= d) continue;
                int2 span = cand_span[qid[t]];
                if (skip_base && span.x < n_base) continue;
                for (int k = span.x; k < span.y; ++k) {
                    if (cand[k] == n) { atomic_inc(&counts[k]); break; }
                }
            }
        }
    }
}
"""


_PROBE_SOURCE = "__kernel void probe(__global float *x) { x[get_global_id(0)] = sqrt(x[get_global_id(0)]); }"
_probed: dict = {}  # (platform, version, device) -> None if its compiler builds, else why not


def _compiler_failure(cl, ctx, device) -> str | None:
    """None if ``device``'s OpenCL compiler builds a small program in ``ctx`` (a context on it), else the
    reason in one line.

    A driver can list a device whose compiler cannot build for it: the PoCL inside pyopencl's wheel
    (LLVM 14) asks LLVM for the host CPU and passes the answer on, and on a CPU newer than its LLVM
    (AMD Zen 5, say) that is "generic", which its clang refuses ("unknown target CPU 'generic'").
    Built, not launched: PoCL links at the first launch, which :func:`lgi_gpu.stitching.nn_weights`
    checks apart.
    """
    key = (device.platform.name, device.platform.version, device.name)
    if key not in _probed:
        try:
            cl.Program(ctx, _PROBE_SOURCE).build()
            _probed[key] = None
        except Exception as exc:  # pyopencl raises RuntimeError/LogicError with the build log
            lines = [line.strip() for line in str(exc).splitlines() if "error" in line.lower()]
            _probed[key] = (lines[-1] if lines else (str(exc).strip() or type(exc).__name__).splitlines()[0])[:200]
    return _probed[key]


def create_context():
    """``(context, queue)`` on an OpenCL GPU device, else any device, whose compiler builds a small
    program; :class:`PlatformUnavailable` if none."""
    try:
        import pyopencl as cl  # heavy, imported on use: loads PyOpenCL
    except ImportError as exc:
        raise PlatformUnavailable(f"pyopencl is not installed ({exc}); pip install pyopencl "
                                  "(and pocl-binary-distribution for a CPU device)") from exc
    try:
        platforms = cl.get_platforms()
    except Exception as exc:  # pyopencl raises LogicError when no ICD is installed
        raise PlatformUnavailable(f"no OpenCL platform found ({exc}); install an OpenCL driver (ICD), e.g. "
                                  "pip install pocl-binary-distribution for PoCL's CPU device") from exc
    devices = []
    for platform in platforms:
        try:
            devices += platform.get_devices()
        except Exception:  # a platform without devices raises DEVICE_NOT_FOUND
            continue
    if not devices:
        raise PlatformUnavailable("OpenCL platforms exist but none has a device; install an OpenCL driver, e.g. "
                                  "pip install pocl-binary-distribution")
    gpus = [d for d in devices if d.type & cl.device_type.GPU]
    failures = []
    for device in gpus + [d for d in devices if not d.type & cl.device_type.GPU]:
        try:
            ctx = cl.Context([device])
        except Exception as exc:
            failures.append(f"{device.name!r}: could not create a context ({exc})")
            continue
        why = _compiler_failure(cl, ctx, device)
        if why is None:
            return ctx, cl.CommandQueue(ctx)
        failures.append(f"{device.name!r}: {why}")
    raise PlatformUnavailable(f"no OpenCL device here can build kernels ({'; '.join(failures)}); install a driver "
                              "whose compiler knows this processor, e.g. the system's PoCL "
                              "(Debian: apt-get install -y pocl-opencl-icd)")


class CLRaster(SpanCounts):
    """Cached OpenCL state for one query set, domain, chart and resolution; :meth:`counts` per frame.

    Parameters are those of :class:`lgi_gpu.kernels.nn_raster_gl.GLRaster`, with ``ctx`` a
    ``(context, queue)`` pair.
    """

    def __init__(self, domain, query_uv, resolution: int, *, chart=None, mask=None, ctx=None):
        query_uv = np.asarray(query_uv, dtype=np.float64).reshape(-1, 2)
        self.grid = grid = RasterGrid.make(domain, resolution, len(query_uv))
        self.n_queries = len(query_uv)
        self.ctx, self.queue = ctx if ctx is not None else create_context()
        import pyopencl as cl  # heavy, imported on use: loads PyOpenCL
        self.renderer = self.queue.device.name
        self.is_gpu = bool(self.queue.device.type & cl.device_type.GPU)
        self._program = cl.Program(self.ctx, _SOURCE).build()
        self._k_label = self._program.label_kernel
        self._k_steal = self._program.steal_kernel
        self._k_init = self._program.init_counts_kernel
        R = grid.resolution
        mf = cl.mem_flags

        box = grid.box_mask().astype(np.uint8)
        triangles = chart_triangles(chart)
        if mask is not None:
            mask = np.asarray(mask, dtype=bool)
            if mask.shape != (R, R):
                raise ValueError(f"mask must have shape {(R, R)}, got {mask.shape}")
            self._mask = cl.Buffer(self.ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=mask.astype(np.uint8))
        elif triangles is None:
            self._mask = cl.Buffer(self.ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=box)
        else:
            self._mask = cl.Buffer(self.ctx, mf.READ_WRITE, size=R * R)
            cl.enqueue_fill_buffer(self.queue, self._mask, np.uint8(0), 0, R * R)
            corners = grid.snap(triangles.reshape(-1, 2)).astype(np.int32)
            corner_buf = cl.Buffer(self.ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=corners)
            box_buf = cl.Buffer(self.ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=box)
            n_tri = len(triangles)
            self._program.mask_chart_kernel(self.queue, (max(n_tri, 1),), None, corner_buf, np.int32(n_tri),
                                            np.int32(R), np.int32(grid.subpixel), self._mask)
            self._program.mask_and_kernel(self.queue, (R * R,), None, self._mask, box_buf, np.int32(R * R))
            self.queue.finish()

        q = grid.snap(query_uv)
        bin_start, order = grid.query_bins(q)
        b = grid.bin_of(q)
        self._query_bin = b[:, 1] * grid.bins + b[:, 0]
        self._qpos = self._const(np.ascontiguousarray(q[order]).astype(np.int32))
        self._qid = self._const(order.astype(np.int32))
        self._bins = self._const(bin_start.astype(np.int32))
        self._labels = cl.Buffer(self.ctx, mf.READ_WRITE, size=4 * R * R)
        self._dist = cl.Buffer(self.ctx, mf.READ_WRITE, size=4 * R * R)
        self._bufs, self._cap = {}, {}
        self._pending = []  # events of copies in flight (each holds its host array)
        self._base = np.zeros(0, np.int32)
        self._base_labels = None

    def _const(self, array: np.ndarray):
        import pyopencl as cl  # heavy, imported on use: loads PyOpenCL

        if array.size == 0:
            array = np.zeros(1, dtype=array.dtype)
        return cl.Buffer(self.ctx, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR, hostbuf=array)

    def _upload(self, name: str, data: np.ndarray, nbytes: int = 0):
        """Copy ``data`` into the named cached buffer (at least ``nbytes``), growing it when too small."""
        import pyopencl as cl  # heavy, imported on use: loads PyOpenCL

        data = np.ascontiguousarray(data)
        size = max(data.nbytes, nbytes, 4)
        if self._cap.get(name, 0) < size:
            cap = 1 << (max(size, 1024) - 1).bit_length()
            self._bufs[name] = cl.Buffer(self.ctx, cl.mem_flags.READ_WRITE, size=cap)
            self._cap[name] = cap
        if data.nbytes:
            # Keep the event (it holds ``data``) instead of dropping it, which would wait for the copy.
            self._pending.append(cl.enqueue_copy(self.queue, self._bufs[name], data, is_blocking=False))
        return self._bufs[name]

    def mask(self) -> np.ndarray:
        """(R, R) bool chart mask, ``[row, column]``."""
        import pyopencl as cl  # heavy, imported on use: loads PyOpenCL

        R = self.grid.resolution
        out = np.empty(R * R, dtype=np.uint8)
        cl.enqueue_copy(self.queue, out, self._mask)
        return out.reshape(R, R) > 0

    def _run_labels(self, site_uv, site_ids=None, changed=None) -> None:
        """Label map of ``site_uv`` (labels = ``site_ids``); with ``changed`` ((N,) int32 flags, uploaded
        first) also flag the cells that took a pixel of another site than in the base label map."""
        sites = self.grid.snap(site_uv).astype(np.int32)
        ids = np.arange(len(sites), dtype=np.int32) if site_ids is None else np.asarray(site_ids, dtype=np.int32)
        if ids.shape != (len(sites),):
            raise ValueError(f"site_ids must have shape {(len(sites),)}, got {ids.shape}")
        R = self.grid.resolution
        buf = self._upload("sites", sites)
        id_buf = self._upload("site_ids", ids)
        changed_buf = self._upload("changed", np.zeros(1, np.int32) if changed is None else changed)
        base_labels = self._base_labels if changed is not None else self._labels
        self._k_label(self.queue, (R, R), None, self._mask, buf, id_buf, np.int32(len(sites)), np.int32(R),
                      np.int32(self.grid.subpixel), self._labels, self._dist, np.int32(changed is not None),
                      base_labels, changed_buf)

    def label_map(self, site_uv) -> tuple[np.ndarray, np.ndarray]:
        """(R, R) int32 nearest site (-1 outside the mask) and (R, R) uint32 squared lattice distance."""
        import pyopencl as cl  # heavy, imported on use: loads PyOpenCL

        self._run_labels(site_uv)
        R = self.grid.resolution
        labels, dist = np.empty(R * R, np.int32), np.empty(R * R, np.uint32)
        cl.enqueue_copy(self.queue, labels, self._labels)
        cl.enqueue_copy(self.queue, dist, self._dist)
        self._pending.clear()
        return labels.reshape(R, R), dist.reshape(R, R)

    def counts(self, site_uv, cand_offsets, cand) -> np.ndarray:
        """Stolen pixels per candidate slot (see :meth:`lgi_gpu.kernels.nn_raster_gl.GLRaster.counts`)."""
        cand_offsets = np.asarray(cand_offsets, dtype=np.int32)
        cand = np.asarray(cand, dtype=np.int32)
        if cand_offsets.shape != (self.n_queries + 1,):
            raise ValueError(f"cand_offsets must have shape {(self.n_queries + 1,)}, got {cand_offsets.shape}")
        spans = np.stack([cand_offsets[:-1], cand_offsets[1:]], axis=1)
        self._run_labels(site_uv)
        cand_buf = self._upload("cand", cand)
        return self._run_steal(spans, cand_buf, cand.size).astype(np.int64)

    def _upload_base(self, counts: np.ndarray) -> None:
        self._upload("span_cand", self._base)
        self._upload("base_counts", counts)

    def _keep_base_labels(self) -> None:
        import pyopencl as cl  # heavy, imported on use: loads PyOpenCL

        R = self.grid.resolution
        if self._base_labels is None:
            self._base_labels = cl.Buffer(self.ctx, cl.mem_flags.READ_WRITE, size=4 * R * R)
        cl.enqueue_copy(self.queue, self._base_labels, self._labels)
        self.queue.finish()
        self._pending.clear()

    def _span_candidates(self, extra: np.ndarray):
        """The device buffer of ``base ++ extra`` (:class:`SpanCounts`): only ``extra`` is uploaded,
        the base again only when the buffer had to grow."""
        import pyopencl as cl  # heavy, imported on use: loads PyOpenCL

        n_base = self._base.size
        grown = self._cap.get("span_cand", 0) < 4 * (n_base + extra.size)
        cand_buf = self._upload("span_cand", np.zeros(0, np.int32), 4 * (n_base + extra.size))
        if grown and n_base:  # a new, larger buffer: the base goes in again
            self._pending.append(cl.enqueue_copy(self.queue, cand_buf, self._base, is_blocking=False))
        if extra.size:
            self._pending.append(cl.enqueue_copy(self.queue, cand_buf, extra, dst_offset=4 * n_base,
                                                 is_blocking=False))
        return cand_buf

    def _run_steal(self, spans: np.ndarray, cand_buf, n_slots: int, n_base: int = 0) -> np.ndarray:
        """Run the steal over ``spans`` into ``cand_buf`` (labels already computed); (n_slots,) uint32."""
        import pyopencl as cl  # heavy, imported on use: loads PyOpenCL

        R, grid = self.grid.resolution, self.grid
        span_buf = self._upload("spans", spans)
        counts_buf = self._upload("counts", np.zeros(0, np.uint32), 4 * n_slots)
        if n_base:
            self._k_init(self.queue, (n_slots,), None, cand_buf, self._bufs["base_counts"], self._bufs["changed"],
                         np.int32(n_base), np.int32(n_slots), counts_buf)
        elif n_slots:
            cl.enqueue_fill_buffer(self.queue, counts_buf, np.uint32(0), 0, 4 * n_slots)
        # Bins holding a query whose row is outside the base: only they matter on unchanged cells.
        hot = np.zeros(grid.bins * grid.bins, dtype=np.uint8)
        if n_base:
            hot[self._query_bin[spans[:, 0] >= n_base]] = 1
        hot_buf = self._upload("hot_bin", hot)
        self._k_steal(self.queue, (R, R), None, self._labels, self._dist, self._qpos, self._qid, self._bins,
                      span_buf, cand_buf, np.int32(R), np.int32(grid.subpixel), np.int32(grid.bins), np.int32(n_base),
                      self._bufs["changed"], hot_buf, counts_buf)
        out = np.empty(n_slots, dtype=np.uint32)
        if n_slots:
            cl.enqueue_copy(self.queue, out, counts_buf)
        else:
            self.queue.finish()
        self._pending.clear()  # the in-order queue has run everything before the blocking read
        return out

    def release(self) -> None:
        """Drop the buffers (pyopencl frees them with their last reference)."""
        self.queue.finish()
        self._pending.clear()
        self._bufs.clear()
        self._mask = self._labels = self._dist = self._qpos = self._qid = self._bins = self._base_labels = None
