"""Rasterised natural-neighbour (discrete Sibson) counts in UV space with moderngl (headless EGL).

The chart mask is drawn by the GL rasteriser (the UV triangles into an R8 framebuffer, pixel
centre rule), then two compute shaders (GL 4.3) run per frame: the nearest-site map and the
steal, whose SSBO integer atomics make the counts deterministic. The lattice, the passes and the
NumPy twin are described in :mod:`lgi_gpu.kernels.nn_raster_common`. As in
:mod:`lgi_gpu.kernels.nn_raster_cl`, labels carry caller-given site ids and candidates are spans
into one array whose fixed base stays on the device, and the steal skips the base slots of
cells that did not grow (:meth:`GLRaster.span_counts`).
"""

from __future__ import annotations

import numpy as np

from lgi_gpu.kernels.nn_raster_common import PlatformUnavailable, RasterGrid, SpanCounts, chart_triangles

__all__ = ["GLRaster", "create_context"]

_LOCAL = 16  # compute work-group side
_SOFTWARE_RENDERERS = ("llvmpipe", "softpipe", "swrast", "software")

_MASK_VS = """
#version 430
in vec2 in_uv;
uniform vec2 origin;
uniform float side;
void main() { gl_Position = vec4((in_uv - origin) / side * 2.0 - 1.0, 0.0, 1.0); }
"""

_MASK_FS = """
#version 430
out float mask;
void main() { mask = 1.0; }
"""

_LABEL_CS = """
#version 430
layout(local_size_x = %(L)d, local_size_y = %(L)d) in;
layout(std430, binding = 0) readonly buffer Sites { ivec2 sites[]; };
layout(std430, binding = 9) readonly buffer SiteIds { int site_ids[]; };
layout(std430, binding = 1) writeonly buffer Labels { int labels[]; };
layout(std430, binding = 2) writeonly buffer Dist { uint dist[]; };
layout(std430, binding = 10) readonly buffer BaseLabels { int base_labels[]; };
layout(std430, binding = 11) buffer Changed { int changed[]; };
uniform sampler2D mask;
uniform int R;
uniform int S;
uniform int n_sites;
uniform int track;
void main() {
    ivec2 pix = ivec2(gl_GlobalInvocationID.xy);
    if (pix.x >= R || pix.y >= R) return;
    int at = pix.y * R + pix.x;
    if (texelFetch(mask, pix, 0).r < 0.5) { labels[at] = -1; dist[at] = 0u; return; }
    ivec2 c = pix * S + S / 2;
    uint best = 0xFFFFFFFFu;
    int arg = -1;
    for (int k = 0; k < n_sites; ++k) {
        ivec2 e = c - sites[k];
        uint d = uint(e.x * e.x) + uint(e.y * e.y);
        if (d < best) { best = d; arg = k; }
    }
    int g = arg < 0 ? -1 : site_ids[arg];
    labels[at] = g;
    dist[at] = best;
    // A cell only grows when sites drop out: it changed iff it took a pixel of another site.
    if (track != 0 && g >= 0 && g != base_labels[at]) changed[g] = 1;
}
"""

# Base slots start at the base count where their site's cell is unchanged (the steal then skips
# them), every other slot at 0.
_INIT_CS = """
#version 430
layout(local_size_x = 256) in;
layout(std430, binding = 7) readonly buffer Cand { int cand[]; };
layout(std430, binding = 12) readonly buffer BaseCounts { uint base_counts[]; };
layout(std430, binding = 11) readonly buffer Changed { int changed[]; };
layout(std430, binding = 8) writeonly buffer Counts { uint counts[]; };
uniform int n_base;
uniform int n_slots;
void main() {
    int k = int(gl_GlobalInvocationID.x);
    if (k >= n_slots) return;
    counts[k] = (k < n_base && changed[cand[k]] == 0) ? base_counts[k] : 0u;
}
"""

_STEAL_CS = """
#version 430
layout(local_size_x = %(L)d, local_size_y = %(L)d) in;
layout(std430, binding = 1) readonly buffer Labels { int labels[]; };
layout(std430, binding = 2) readonly buffer Dist { uint dist[]; };
layout(std430, binding = 3) readonly buffer QueryPos { ivec2 qpos[]; };
layout(std430, binding = 4) readonly buffer QueryId { int qid[]; };
layout(std430, binding = 5) readonly buffer BinStart { int bin_start[]; };
layout(std430, binding = 6) readonly buffer CandSpan { ivec2 cand_span[]; };
layout(std430, binding = 7) readonly buffer Cand { int cand[]; };
layout(std430, binding = 8) buffer Counts { uint counts[]; };
layout(std430, binding = 11) readonly buffer Changed { int changed[]; };
layout(std430, binding = 13) readonly buffer HotBin { int hot_bin[]; };
uniform int R;
uniform int S;
uniform int G;
uniform int n_base;
void main() {
    ivec2 pix = ivec2(gl_GlobalInvocationID.xy);
    if (pix.x >= R || pix.y >= R) return;
    int at = pix.y * R + pix.x;
    int n = labels[at];
    uint d = dist[at];
    if (n < 0 || d == 0u) return;
    // An unchanged cell counts only for rows outside the base (their slots start at 0).
    bool skip_base = n_base > 0 && changed[n] == 0;
    int E = R * S;
    ivec2 c = pix * S + S / 2;
    int r = int(ceil(sqrt(float(d)))) + 1;
    ivec2 lo = min(max(c - r, 0) * G / E, G - 1);
    ivec2 hi = min(min(c + r, E) * G / E, G - 1);
    for (int by = lo.y; by <= hi.y; ++by) {
        for (int bx = lo.x; bx <= hi.x; ++bx) {
            int b = by * G + bx;
            if (skip_base && hot_bin[b] == 0) continue;  // no row outside the base here
            for (int t = bin_start[b]; t < bin_start[b + 1]; ++t) {
                ivec2 e = c - qpos[t];
                uint dq = uint(e.x * e.x) + uint(e.y * e.y);
                if (dq >= d) continue;
                ivec2 span = cand_span[qid[t]];
                if (skip_base && span.x < n_base) continue;
                for (int k = span.x; k < span.y; ++k) {
                    if (cand[k] == n) { atomicAdd(counts[k], 1u); break; }
                }
            }
        }
    }
}
"""

def create_context():
    """A headless moderngl context (EGL, GL 4.3+), or :class:`PlatformUnavailable` saying what is missing."""
    try:
        import moderngl  # heavy, imported on use: loads moderngl
    except ImportError as exc:
        raise PlatformUnavailable(f"moderngl is not installed ({exc}); pip install moderngl glcontext") from exc
    try:
        return moderngl.create_standalone_context(backend="egl", require=430)
    except Exception as exc:  # glcontext raises plain Exceptions with the EGL error
        raise PlatformUnavailable(
            f"moderngl could not create a headless EGL OpenGL 4.3 context: {exc}. On Debian/Ubuntu the "
            "runtime needs libegl1, libgl1, libegl-mesa0 and libgl1-mesa-dri (Mesa llvmpipe) or the NVIDIA "
            "driver's EGL vendor library") from exc


class GLRaster(SpanCounts):
    """Cached GL state for one query set, domain, chart and resolution; :meth:`counts` per frame.

    Parameters
    ----------
    domain : (x0, y0, x1, y1) floats
        The UV box (pixels outside it never count).
    query_uv : (P, 2) float array
        The query points, fixed for the session (uploaded once).
    resolution : int
        Pixels per side of the square raster.
    chart : Dataset or (T, 3, 2) float array, optional
        UV triangles rasterised into the chart mask; default the whole box.
    mask : (R, R) bool array, optional
        An explicit mask instead (``[row, column]``, row 0 at the lowest v); for tests.
    ctx : moderngl.Context, optional
        Shared context; default a new headless one.
    """

    def __init__(self, domain, query_uv, resolution: int, *, chart=None, mask=None, ctx=None):
        query_uv = np.asarray(query_uv, dtype=np.float64).reshape(-1, 2)
        self.grid = grid = RasterGrid.make(domain, resolution, len(query_uv))
        self.n_queries = len(query_uv)
        self._own_ctx = ctx is None
        self.ctx = ctx if ctx is not None else create_context()
        import moderngl  # heavy, imported on use: loads moderngl
        self.renderer = self.ctx.info.get("GL_RENDERER", "")
        self.is_gpu = not any(name in self.renderer.lower() for name in _SOFTWARE_RENDERERS)
        R = grid.resolution
        ctx = self.ctx
        src = {"L": _LOCAL}
        self._label = ctx.compute_shader(_LABEL_CS % src)
        self._steal = ctx.compute_shader(_STEAL_CS % src)
        self._init = ctx.compute_shader(_INIT_CS)
        for prog in (self._label, self._steal):
            prog["R"].value, prog["S"].value = R, grid.subpixel
        self._steal["G"].value = grid.bins
        self._label["mask"].value = 0

        # The chart mask: drawn once by the rasteriser (or uploaded).
        self._mask_tex = ctx.texture((R, R), 1, dtype="f1")
        self._mask_tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
        triangles = chart_triangles(chart)
        if mask is not None:
            mask = np.asarray(mask, dtype=bool)
            if mask.shape != (R, R):
                raise ValueError(f"mask must have shape {(R, R)}, got {mask.shape}")
            self._mask_tex.write((mask.astype(np.uint8) * 255).tobytes())
        elif triangles is None:
            self._mask_tex.write((grid.box_mask().astype(np.uint8) * 255).tobytes())
        else:
            self._draw_chart(triangles)

        # Fixed per session: the queries in bin order.
        q = grid.snap(query_uv)
        bin_start, order = grid.query_bins(q)
        b = grid.bin_of(q)
        self._query_bin = b[:, 1] * grid.bins + b[:, 0]
        self._qpos = ctx.buffer(np.ascontiguousarray(q[order]).astype(np.int32).tobytes())
        self._qid = ctx.buffer(order.astype(np.int32).tobytes() or b"\0" * 4)
        self._bins = ctx.buffer(bin_start.astype(np.int32).tobytes())
        self._labels = ctx.buffer(reserve=4 * R * R)
        self._dist = ctx.buffer(reserve=4 * R * R)
        self._sites = self._site_ids = self._spans = self._cand = self._span_cand = self._counts = None
        self._changed = self._base_counts = self._base_labels = self._hot_bin = None
        self._cap = {}
        self._base = np.zeros(0, np.int32)

    def _draw_chart(self, triangles: np.ndarray) -> None:
        import moderngl  # heavy, imported on use: loads moderngl

        ctx, grid = self.ctx, self.grid
        prog = ctx.program(vertex_shader=_MASK_VS, fragment_shader=_MASK_FS)
        prog["origin"].value = tuple(float(v) for v in grid.origin)
        prog["side"].value = float(grid.side)
        vbo = ctx.buffer(np.ascontiguousarray(triangles, dtype=np.float32).tobytes())
        vao = ctx.vertex_array(prog, [(vbo, "2f", "in_uv")])
        fbo = ctx.framebuffer(color_attachments=[self._mask_tex])
        fbo.use()
        ctx.disable(moderngl.CULL_FACE | moderngl.DEPTH_TEST | moderngl.BLEND)
        fbo.clear(0.0, 0.0, 0.0, 0.0)
        vao.render(moderngl.TRIANGLES)
        ctx.finish()
        # Pixels whose centre is outside the box never count (the chart lies inside it anyway).
        mask = self.mask() & grid.box_mask()
        self._mask_tex.write((mask.astype(np.uint8) * 255).tobytes())
        for obj in (vao, vbo, fbo, prog):
            obj.release()

    def mask(self) -> np.ndarray:
        """(R, R) bool chart mask, ``[row, column]``."""
        R = self.grid.resolution
        return np.frombuffer(self._mask_tex.read(), dtype=np.uint8).reshape(R, R) > 127

    def _upload(self, name: str, data: np.ndarray, nbytes: int = 0):
        """Write ``data`` into the named cached buffer (at least ``nbytes``), growing it when too small.

        Growing drops the old contents; returns ``(buffer, grown)``.
        """
        raw = np.ascontiguousarray(data).tobytes()
        buf = getattr(self, name)
        size = max(len(raw), nbytes, 4)
        grown = buf is None or self._cap[name] < size
        if grown:
            if buf is not None:
                buf.release()
            cap = 1 << (max(size, 1024) - 1).bit_length()
            buf = self.ctx.buffer(reserve=cap)
            setattr(self, name, buf)
            self._cap[name] = cap
        if raw:
            buf.write(raw)
        return buf, grown

    def _run_labels(self, site_uv, site_ids=None, changed=None) -> None:
        """Label map of ``site_uv`` (labels = ``site_ids``); with ``changed`` ((N,) int32 flags, uploaded
        first) also flag the cells that took a pixel of another site than in the base label map."""
        import moderngl  # heavy, imported on use: loads moderngl

        sites = self.grid.snap(site_uv)
        ids = np.arange(len(sites), dtype=np.int32) if site_ids is None else np.asarray(site_ids, dtype=np.int32)
        if ids.shape != (len(sites),):
            raise ValueError(f"site_ids must have shape {(len(sites),)}, got {ids.shape}")
        self._upload("_sites", sites.astype(np.int32))[0].bind_to_storage_buffer(0)
        self._upload("_site_ids", ids)[0].bind_to_storage_buffer(9)
        self._upload("_changed", np.zeros(1, np.int32) if changed is None else changed)[0].bind_to_storage_buffer(11)
        (self._base_labels if changed is not None else self._labels).bind_to_storage_buffer(10)
        self._label["n_sites"].value = len(sites)
        self._label["track"].value = int(changed is not None)
        self._labels.bind_to_storage_buffer(1)
        self._dist.bind_to_storage_buffer(2)
        self._mask_tex.use(location=0)
        groups = -(-self.grid.resolution // _LOCAL)
        self._label.run(groups, groups, 1)
        self.ctx.memory_barrier(moderngl.SHADER_STORAGE_BARRIER_BIT)

    def label_map(self, site_uv) -> tuple[np.ndarray, np.ndarray]:
        """(R, R) int32 nearest site (-1 outside the mask) and (R, R) uint32 squared lattice distance."""
        self._run_labels(site_uv)
        R = self.grid.resolution
        labels = np.frombuffer(self._labels.read(size=4 * R * R), dtype=np.int32).reshape(R, R)
        dist = np.frombuffer(self._dist.read(size=4 * R * R), dtype=np.uint32).reshape(R, R)
        return labels.copy(), dist.copy()

    def counts(self, site_uv, cand_offsets, cand) -> np.ndarray:
        """Stolen pixels per candidate slot.

        Parameters
        ----------
        site_uv : (J, 2) float array
            The sites of this frame.
        cand_offsets : (P + 1,) int array
            CSR offsets of each query's candidate sites (an empty row is skipped).
        cand : (C,) int array
            Candidate site ids, into ``site_uv``.

        Returns
        -------
        (C,) int64 array
            Pixels of cell ``cand[k]`` closer to query ``q`` than to that site, for the slot ``k``
            of row ``q``.
        """
        cand_offsets = np.asarray(cand_offsets, dtype=np.int32)
        cand = np.asarray(cand, dtype=np.int32)
        if cand_offsets.shape != (self.n_queries + 1,):
            raise ValueError(f"cand_offsets must have shape {(self.n_queries + 1,)}, got {cand_offsets.shape}")
        self._run_labels(site_uv)
        cand_buf = self._upload("_cand", cand)[0]
        spans = np.stack([cand_offsets[:-1], cand_offsets[1:]], axis=1)
        return self._run_steal(spans, cand_buf, cand.size).astype(np.int64)

    def _upload_base(self, counts: np.ndarray) -> None:
        self._upload("_span_cand", self._base)
        self._upload("_base_counts", counts)

    def _keep_base_labels(self) -> None:
        R = self.grid.resolution
        if self._base_labels is None:
            self._base_labels = self.ctx.buffer(reserve=4 * R * R)
        self.ctx.copy_buffer(self._base_labels, self._labels)
        self.ctx.finish()

    def _span_candidates(self, extra: np.ndarray):
        """The buffer of ``base ++ extra`` (:class:`SpanCounts`): only ``extra`` is written, the base
        again only when the buffer had to grow."""
        n_base = self._base.size
        cand_buf, grown = self._upload("_span_cand", np.zeros(0, np.int32), 4 * (n_base + extra.size))
        if grown and n_base:  # a new, larger buffer: the base goes in again
            cand_buf.write(self._base.tobytes())
        if extra.size:
            cand_buf.write(extra.tobytes(), offset=4 * n_base)
        return cand_buf

    def _run_steal(self, spans: np.ndarray, cand_buf, n_slots: int, n_base: int = 0) -> np.ndarray:
        """Run the steal over ``spans`` into ``cand_buf`` (labels already computed); (n_slots,) uint32."""
        import moderngl  # heavy, imported on use: loads moderngl

        self._upload("_spans", np.ascontiguousarray(spans, dtype=np.int32))[0].bind_to_storage_buffer(6)
        cand_buf.bind_to_storage_buffer(7)
        counts, _ = self._upload("_counts", np.zeros(0, np.uint32), 4 * n_slots)
        counts.bind_to_storage_buffer(8)
        self._changed.bind_to_storage_buffer(11)
        if n_base:
            self._base_counts.bind_to_storage_buffer(12)
            self._init["n_base"].value, self._init["n_slots"].value = n_base, n_slots
            self._init.run(-(-n_slots // 256), 1, 1)
            self.ctx.memory_barrier(moderngl.SHADER_STORAGE_BARRIER_BIT)
        elif n_slots:
            counts.clear(size=4 * n_slots)
        self._labels.bind_to_storage_buffer(1)
        self._dist.bind_to_storage_buffer(2)
        self._qpos.bind_to_storage_buffer(3)
        self._qid.bind_to_storage_buffer(4)
        self._bins.bind_to_storage_buffer(5)
        # Bins holding a query whose row is outside the base: only they matter on unchanged cells.
        hot = np.zeros(self.grid.bins * self.grid.bins, dtype=np.int32)
        if n_base:
            hot[self._query_bin[spans[:, 0] >= n_base]] = 1
        self._upload("_hot_bin", hot)[0].bind_to_storage_buffer(13)
        self._steal["n_base"].value = n_base
        groups = -(-self.grid.resolution // _LOCAL)
        self._steal.run(groups, groups, 1)
        self.ctx.memory_barrier()
        if not n_slots:
            return np.zeros(0, np.uint32)
        return np.frombuffer(counts.read(size=4 * n_slots), dtype=np.uint32)

    def release(self) -> None:
        """Free the GL objects (the context too, when this object created it)."""
        for name in ("_sites", "_site_ids", "_spans", "_cand", "_span_cand", "_counts", "_changed", "_hot_bin",
                     "_base_counts", "_base_labels", "_qpos", "_qid", "_bins", "_labels", "_dist", "_mask_tex",
                     "_label", "_steal", "_init"):
            obj = getattr(self, name, None)
            if obj is not None:
                obj.release()
                setattr(self, name, None)
        if self._own_ctx and self.ctx is not None:
            self.ctx.release()
            self.ctx = None
