"""The Warp backend.

:class:`WarpStages` is the backend the solve runs (:class:`lgi_gpu.core.stages.SolveStages`): its paper
stages take and return device arrays, so a take is uploaded once and its results downloaded once
(the glue kernels between the stages are :mod:`lgi_gpu.kernels.batch`); the fit and filter stages
take host arrays.

:class:`WarpBackend` puts each paper stage's kernels behind the oracle's own signature
(:mod:`lgi_gpu.fallback.solve`; tolerances default to their float32 values), NumPy in and NumPy out,
so a parity test can feed one kernel stage the oracle's inputs alone.
The index is uploaded once per (index, device) and cached in ``index._derived``.

Precision: float32 positions in per-bundle local frames, int32 ids
(see :mod:`lgi_gpu.kernels.device_index`). Results come back as float64 / int64. Containment and
hull candidates get the oracle's float64 weights (and hull points), rounded to float32
(:func:`lgi_gpu.kernels.containment.containing_simplices`, ``exact``).
"""

from __future__ import annotations

import functools
import os
import sys
import weakref

import numpy as np
import warp as wp
from tqdm.auto import tqdm

from lgi_gpu.core.model import missing_markers
from lgi_gpu.core.stages import Candidates, Costs, HullCandidates, LocalGeometry, PaperChoice, Spanned, TakePairs
from lgi_gpu.fallback import local_fit as fit_oracle
from lgi_gpu.fallback import temporal as fallback_temporal
from lgi_gpu.fallback.solve import TIE_RELATIVE, TIE_TOLERANCE
from lgi_gpu.fallback.temporal import start_variance
from lgi_gpu.kernels import batch, blend, choice, containment, local_fit, projection, temporal, transfers
from lgi_gpu.kernels.containment import CONTAINMENT_TOLERANCE_F32
from lgi_gpu.kernels.device_index import device_index
from lgi_gpu.kernels.projection import PROJECTION_TOLERANCE_F32

__all__ = ["WarpBackend", "WarpStages", "init_warp", "keep_pool_memory", "make_backend", "quiet_warp"]

# Frames per blend launch are chosen so one launch's output stays below this many bytes.
_BLEND_BYTES_PER_LAUNCH = 1 << 30


def quiet_warp() -> None:
    """Keep Warp's init and module-load lines off stdout (log level in 1.19, ``quiet`` before)."""
    if hasattr(wp, "LOG_WARNING"):
        wp.config.log_level = wp.LOG_WARNING
    else:
        wp.config.quiet = True


@functools.cache  # wp.init() is once per process
def init_warp() -> None:
    """``wp.init()`` without its native "CUDA driver not found" line on a machine without a GPU.

    Warp's C library writes that line to file descriptor 2 whatever its log level, so every CPU run
    would print it; a caller that asked for CUDA is told by :func:`lgi_gpu.core.backends.get_backend` instead.
    """
    quiet_warp()
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 2)
            wp.init()
    finally:
        os.dup2(saved, 2)
        os.close(saved)
    for device in wp.get_cuda_devices() if wp.is_cuda_available() else []:
        keep_pool_memory(device)


# Device memory a CUDA device's allocation pool keeps when freed, at most (and at most this share of
# the device): CUDA's default keeps none, handing every freed block back to the driver at the next
# synchronisation, so a take's working arrays were mapped anew, in the host's time, on every solve.
POOL_KEEP_BYTES, POOL_KEEP_SHARE = 8 << 30, 0.25


def keep_pool_memory(device) -> None:
    """Raise ``device``'s memory-pool release threshold to :data:`POOL_KEEP_BYTES` (or its share of
    the device); a higher threshold set by the caller stays. Devices without a pool are left alone."""
    if not (device.is_cuda and wp.is_mempool_enabled(device)):
        return
    keep = int(min(POOL_KEEP_BYTES, POOL_KEEP_SHARE * device.total_memory))
    if wp.get_mempool_release_threshold(device) < keep:
        wp.set_mempool_release_threshold(device, keep)


def _i32(array) -> np.ndarray:
    return np.ascontiguousarray(array, dtype=np.int32)


def _f64(array) -> np.ndarray:
    return np.ascontiguousarray(array, dtype=np.float64)


def _f32(array) -> np.ndarray:
    return np.ascontiguousarray(array, dtype=np.float32)


def _ragged_pairs(offsets: np.ndarray) -> np.ndarray:
    """(C,) int64 pair of each row of a CSR with (N + 1,) ``offsets``."""
    offsets = np.asarray(offsets, dtype=np.int64)
    return np.repeat(np.arange(offsets.size - 1), np.diff(offsets))


class WarpBackend:
    """The paper's stage kernels behind the oracle's signatures on one Warp device ("cpu" or "cuda")."""

    def __init__(self, device: str) -> None:
        init_warp()
        self.device = wp.get_device(device)
        self.name = "warp-cuda" if self.device.is_cuda else "warp-cpu"

    def __repr__(self) -> str:
        return f"WarpBackend({str(self.device)!r})"

    def _up(self, array, dtype) -> wp.array:
        return wp.array(array, dtype=dtype, device=self.device)

    def device_index(self, index):
        """The index's device arrays (uploaded on first use, then cached)."""
        return device_index(index, self.device)

    # Stage 1 ---------------------------------------------------------------------------------
    def project_to_span(self, markers, bundle, origin, projector) -> np.ndarray:
        """See :func:`lgi_gpu.fallback.solve.project_to_span`: ``x - N @ (x - origin)`` with N the
        complement's projector, from float32 offsets (exact for full-rank clouds, N = 0)."""
        markers = np.asarray(markers, dtype=np.float64)
        bundle = np.asarray(bundle, dtype=np.int64)
        origin = np.asarray(origin, dtype=np.float64)
        if markers.shape[0] == 0:
            return np.zeros((0, 3))
        normal = np.eye(3)[None] - np.asarray(projector, dtype=np.float64)
        offset = self._up(_f32(markers - origin[bundle]), wp.vec3f)
        zero = wp.zeros(origin.shape[0], dtype=wp.vec3f, device=self.device)
        removed = containment.span_correction(offset, self._up(_i32(bundle), wp.int32), zero,
                                              self._up(_f32(normal), wp.mat33f))
        return markers - removed.numpy().astype(np.float64)

    # Stage 2 ---------------------------------------------------------------------------------
    def containing_simplices(self, points, bundle, index, tolerance: float = CONTAINMENT_TOLERANCE_F32):
        """See :func:`lgi_gpu.fallback.solve.containing_simplices` (float32 tolerance by default)."""
        dindex = self.device_index(index)
        bundle = np.asarray(bundle, dtype=np.int64)
        if bundle.size == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 4))
        exact = (self._up(np.ascontiguousarray(points, dtype=np.float64), wp.vec3d),
                 *containment.exact_weights_arguments(index, self.device))
        offsets, simplex, weights = containment.containing_simplices(
            self._up(dindex.to_local(points, bundle), wp.vec3f), self._up(_i32(bundle), wp.int32), dindex,
            float(tolerance), exact=exact, exact_tolerance=float(tolerance) - CONTAINMENT_TOLERANCE_F32)
        return (_ragged_pairs(offsets.numpy()), simplex.numpy().astype(np.int64),
                weights.numpy().astype(np.float64))

    # Stage 3 ---------------------------------------------------------------------------------
    def project_outside(self, points, bundle, index, tolerance: float = PROJECTION_TOLERANCE_F32):
        """See :func:`lgi_gpu.fallback.solve.project_outside` (float32 tolerance by default)."""
        dindex = self.device_index(index)
        bundle = np.asarray(bundle, dtype=np.int64)
        if bundle.size == 0:
            return np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 4))
        exact = (self._up(np.ascontiguousarray(points, dtype=np.float64), wp.vec3d),
                 *projection.exact_projection_arguments(index, dindex))
        _, offsets, simplex, weights, closest = projection.project_outside(
            self._up(dindex.to_local(points, bundle), wp.vec3f), self._up(_i32(bundle), wp.int32), dindex,
            float(tolerance), exact=exact)
        return (closest.numpy().astype(np.float64), _ragged_pairs(offsets.numpy()),
                simplex.numpy().astype(np.int64), weights.numpy().astype(np.float64))

    # Stage 4 ---------------------------------------------------------------------------------
    def reproduced_points(self, simplex, weights, index, bundles) -> np.ndarray:
        """See :func:`lgi_gpu.fallback.solve.reproduced_points`."""
        dindex = self.device_index(index)
        bundles = np.asarray(bundles, dtype=np.int64)
        if bundles.size == 0:
            return np.zeros(bundles.shape + (3,))
        simplex_d = self._up(_i32(simplex), wp.int32)
        weights_d = self._up(_f32(weights), wp.vec4f)
        if bundles.ndim == 1:
            local = choice.reproduced_points(simplex_d, weights_d, self._up(_i32(bundles), wp.int32), dindex)
        else:
            local = choice.reproduced_points_at(simplex_d, weights_d, self._up(_i32(bundles), wp.int32), dindex)
        return dindex.to_global(local.numpy(), bundles)

    def neighbour_fit_costs(self, pair, simplex, weights, pair_frame, pair_bundle, markers, present,
                            index) -> np.ndarray:
        """See :func:`lgi_gpu.fallback.solve.neighbour_fit_costs`."""
        dindex = self.device_index(index)
        if np.asarray(pair).size == 0:
            return np.zeros(0)
        markers = np.asarray(markers, dtype=np.float64)
        local = _f32(markers - dindex.anchor[None])  # missing markers stay NaN and are never read
        costs = choice.neighbour_fit_costs(
            self._up(_i32(pair), wp.int32), self._up(_i32(simplex), wp.int32), self._up(_f32(weights), wp.vec4f),
            self._up(_i32(pair_frame), wp.int32), self._up(_i32(pair_bundle), wp.int32),
            self._up(local, wp.vec3f), self._up(_i32(present), wp.int32), dindex)
        return costs.numpy().astype(np.float64)

    # Stage 5 ---------------------------------------------------------------------------------
    def choose_over_time(self, pair, simplex, fit_cost, pair_frame, pair_bundle, n_frames: int, n_bundles: int,
                         index, temporal_weight: float, *, tie_tolerance: float = TIE_TOLERANCE,
                         tie_relative: float = TIE_RELATIVE) -> np.ndarray:
        """See :func:`lgi_gpu.fallback.solve.choose_over_time` (the same greedy rule, same tolerance)."""
        dindex = self.device_index(index)
        pair = np.asarray(pair, dtype=np.int64)
        n_pairs = np.asarray(pair_frame).shape[0]
        if n_pairs == 0:
            return np.zeros(0, np.int64)
        offsets = np.searchsorted(pair, np.arange(n_pairs + 1))
        pair_of = np.full((n_frames, n_bundles), -1, dtype=np.int32)
        pair_of[np.asarray(pair_frame), np.asarray(pair_bundle)] = np.arange(n_pairs)
        chosen = choice.choose_over_time(
            self._up(_i32(offsets), wp.int32), self._up(_i32(simplex), wp.int32), self._up(_f32(fit_cost), wp.float32),
            self._up(pair_of, wp.int32), dindex, float(temporal_weight), float(tie_tolerance), float(tie_relative))
        return chosen.numpy().astype(np.int64)

    # Stage 6 ---------------------------------------------------------------------------------
    def blend_vertices(self, index, shape_ids, weights, residual, stitch_offsets, stitch_bundles, stitch_weights,
                       progress: bool = False) -> np.ndarray:
        """See :func:`lgi_gpu.fallback.solve.blend_vertices`; launches of at most ~1 GiB of output."""
        dindex = self.device_index(index)
        neutral, shapes = dindex.mesh()
        n_frames = np.asarray(shape_ids).shape[0]
        out = np.empty((n_frames, index.n_vertices, 3))
        if n_frames == 0:
            return out
        csr = (self._up(_i32(stitch_offsets), wp.int32), self._up(_i32(stitch_bundles), wp.int32),
               self._up(_f32(stitch_weights), wp.float32))
        chunk = max(1, _BLEND_BYTES_PER_LAUNCH // (12 * index.n_vertices))
        for start in tqdm(range(0, n_frames, chunk), disable=not progress, leave=False, mininterval=0.5,
                          desc="blending", unit="chunk"):
            sl = slice(start, min(start + chunk, n_frames))
            dense = blend.blend_vertices(neutral, shapes, self._up(_i32(shape_ids[sl]), wp.vec4i),
                                         self._up(_f32(weights[sl]), wp.vec4f),
                                         self._up(_f32(residual[sl]), wp.vec3f), *csr)
            out[sl] = dense.numpy()
        return out


# Device copies of fit models, keyed by (id(model), device), each dropped when its model dies.
_FIT_ARRAYS: dict = {}
_RESIDENT: dict = {}  # (id(host array), device) -> its device copy, dropped with the host array


def make_backend(device: str) -> WarpBackend:
    """The kernels behind the oracle's stage signatures on ``device`` ("cpu" or "cuda")."""
    if device not in ("cpu", "cuda"):
        raise ValueError(f"device must be 'cpu' or 'cuda', got {device!r}")
    return WarpBackend(device)


# Device copies of host constants (stitching CSRs, blend meshes), keyed by (id(array), dtype,
# device), each dropped when its host array dies.
_CONSTANTS: dict = {}


# The filter's medians over frames are counted on a GPU up to this many frames (O(F^2) a column:
# ~1 ms for 1000 frames of the ICT face's 450 columns on the H100), on warp-cpu (one thread) up to
# the second; a longer take's columns come down to the host's sort.
MEDIAN_ON_DEVICE_FRAMES = 4096
MEDIAN_ON_CPU_FRAMES = 128


class _OnDevice:
    """A float64 array left on its Warp device, as a stage returns it: the device's stages read
    :attr:`array` in place; ``np.asarray`` (and indexing) bring it to the host once (the host copy
    is kept), in ``host_shape`` when given."""

    def __init__(self, array: wp.array, host_shape: tuple | None = None) -> None:
        self.array = array
        self.host_shape = host_shape
        self._host = None

    @property
    def device(self):
        return self.array.device

    def _blocks(self) -> np.ndarray:
        """The array on the host, in the device's shape, brought down once."""
        if self._host is None:
            self._host = self.array.numpy()
        return self._host

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        host = self._blocks() if self.host_shape is None else self._blocks().reshape(self.host_shape)
        return host if dtype is None else host.astype(dtype)


class DeviceInverses(_OnDevice):
    """(B, M, M) float64 inverse blocks resident on a Warp device, as a stage returns them. The
    host's corrections of each set invert a few entries of them (:meth:`changed_block_inverses`);
    the global inverse, one (1, 3J, 3J) block on the device, is (3J, 3J) on the host (``host_shape``)."""

    # Blocks up to this many bytes whose sets change more than HOST_SWEEP_WIDTH positions come down
    # once for their corrections, which the host's LAPACK then inverts in stacks: the device's sweep
    # takes a launch per position of the widest (the global inverse, 1.6 MB on the ICT face, has sets
    # that change up to 3J). Narrower ones, and larger blocks (the local ones, 47 MB), stay there.
    HOST_CORRECTIONS_BYTES = 4 << 20
    HOST_SWEEP_WIDTH = 64

    def changed_block_inverses(self, blocks: np.ndarray, positions: np.ndarray, release: np.ndarray,
                               offsets: np.ndarray):
        """As :func:`lgi_gpu.fallback.local_fit.changed_block_inverses`: gathered, inverted and packed
        on the device in one pass, the packed S left there (:class:`DevicePacked`; a take's sets read
        a few of the ICT face's 47 MB); small blocks with wide changes on the host
        (``HOST_CORRECTIONS_BYTES``)."""
        offsets = np.asarray(offsets, dtype=np.int64)
        sizes = np.diff(offsets)
        width = int(sizes.max(initial=0))
        if self.array.capacity <= self.HOST_CORRECTIONS_BYTES and width > self.HOST_SWEEP_WIDTH:
            return fit_oracle.changed_block_inverses(self._blocks(), blocks, positions, release, offsets)
        device = self.array.device
        starts = np.concatenate([[0], np.cumsum(sizes ** 2)])
        # Through the page-locked ring: a pageable upload would wait for the device's queue (the
        # take's inverses, which these read), and nothing here needs the host to wait.
        packed = local_fit.changed_block_inverses(
            self.array, transfers.upload(_i32(blocks), wp.int32, device),
            transfers.upload(_i32(positions), wp.int32, device), transfers.upload(_f64(release), wp.float64, device),
            transfers.upload(offsets, wp.int64, device), transfers.upload(starts[:-1], wp.int64, device), sizes,
            int(starts[-1]))
        return DevicePacked(packed)


class DevicePacked(_OnDevice):
    """A float64 vector left where it was computed (the packed S of a set's corrections, on the device
    with the inverses they come from); indexing reads the host copy."""

    @property
    def size(self) -> int:
        return int(self.array.shape[0])

    @property
    def shape(self) -> tuple:
        return (self.size,)

    def __len__(self) -> int:
        return self.size

    def __getitem__(self, key):
        return self._blocks()[key]


class WarpStages:
    """The solve stages (:class:`lgi_gpu.core.stages.SolveStages`) on one Warp device, on device arrays.

    The paper's stages keep the whole take on the device (see :mod:`lgi_gpu.kernels.batch`): the
    markers go up once (:meth:`upload_take`), results and blended chunks come down through
    :meth:`to_host`. The same kernels as :class:`WarpBackend`'s stages on the same float32 inputs,
    so the choices, shape ids, weights and residuals equal those of the per-stage path.
    """

    vertex_dtype = np.float32

    def __init__(self, device: str) -> None:
        if device not in ("cpu", "cuda"):
            raise ValueError(f"device must be 'cpu' or 'cuda', got {device!r}")
        init_warp()
        self.device = wp.get_device(device)
        self.name = "warp-cuda" if self.device.is_cuda else "warp-cpu"

    def __repr__(self) -> str:
        return f"WarpStages({str(self.device)!r})"

    def _up(self, array, dtype) -> wp.array:
        return wp.array(array, dtype=dtype, device=self.device)

    def _up_queued(self, array, dtype) -> wp.array:
        """:meth:`_up` queued behind the kernels before it (:func:`lgi_gpu.kernels.transfers.upload`): for
        the fit's per-chunk inputs, which follow the inverses' and the last chunk's kernels, so the
        host prepares the next chunk while they run. (Elsewhere, as for each set's stitching, the
        ring's few calls more per upload cost more than the wait they save.)"""
        return transfers.upload(array, dtype, self.device)

    def _frame_ids(self, frames: np.ndarray) -> wp.array:
        """Frame ids (n,) int32 on the device: a run of frames is a view of a kept 0, 1, 2, ...
        (nothing to upload), other ids go up."""
        frames = _i32(frames)
        if frames.size and frames[-1] - frames[0] + 1 == frames.size:
            key = ("frame_ids", str(self.device))
            ids = _RESIDENT.get(key)
            if ids is None or ids.shape[0] < frames[-1] + 1:
                ids = _RESIDENT[key] = self._up(np.arange(max(2 * (int(frames[-1]) + 1), 1024), dtype=np.int32),
                                                wp.int32)
            return ids[int(frames[0]):int(frames[-1]) + 1]
        return self._up(frames, wp.int32)

    def _empty(self, shape, dtype) -> wp.array:
        return wp.empty(shape, dtype=dtype, device=self.device)

    def _constant(self, array: np.ndarray, dtype, cast) -> wp.array:
        """``array`` on the device (``cast`` applied on the host), uploaded once while it lives."""
        key = (id(array), dtype, str(self.device))
        cached = _CONSTANTS.get(key)
        if cached is None:
            cached = _CONSTANTS[key] = self._up(cast(array), dtype)
            weakref.finalize(array, _CONSTANTS.pop, key, None)
        return cached

    def _extras(self, index) -> dict:
        """Float64 anchors and span origins, float32 span normals of ``index`` (cached with it)."""
        key = ("warp_stage_extras", str(self.device))
        if key not in index._derived:
            index._derived[key] = dict(
                anchor=self._up(np.ascontiguousarray(index.bundle_points[0], dtype=np.float64), wp.vec3d),
                span_origin=self._up(np.ascontiguousarray(index.span_origin, dtype=np.float64), wp.vec3d),
                span_normal=self._up(_f32(np.eye(3)[None] - index.span_projector), wp.mat33f))
        return index._derived[key]

    # Transfers ---------------------------------------------------------------------------------
    def upload_take(self, markers, present) -> TakePairs:
        n_frames, n_bundles = present.shape
        n_pairs = int(np.count_nonzero(present))
        markers_d = self._up(np.ascontiguousarray(markers, dtype=np.float64), wp.vec3d)
        # The mask flat, with one trailing 0 so its exclusive scan ends in the total.
        flat = np.zeros(n_frames * n_bundles + 1, dtype=np.int32)
        flat[:-1] = present.ravel()
        flat_d = self._up(flat, wp.int32)
        scan = wp.empty_like(flat_d)
        wp.utils.array_scan(flat_d, scan, inclusive=False)
        pair_of = self._empty((n_frames, n_bundles), wp.int32)
        pair_frame, pair_bundle = self._empty(n_pairs, wp.int32), self._empty(n_pairs, wp.int32)
        pair_markers = self._empty(n_pairs, wp.vec3d)
        wp.launch(batch.pair_index_kernel, dim=n_frames * n_bundles, inputs=[flat_d, scan, n_bundles, markers_d],
                  outputs=[pair_of, pair_frame, pair_bundle, pair_markers], device=self.device)
        return TakePairs(n_frames=int(n_frames), n_bundles=int(n_bundles), n_pairs=n_pairs, markers=markers_d,
                         present=flat_d[:n_frames * n_bundles].reshape((n_frames, n_bundles)), pair_frame=pair_frame,
                         pair_bundle=pair_bundle, pair_markers=pair_markers, pair_of=pair_of)

    def upload_pairs(self, pair_markers, pair_bundle) -> TakePairs:
        return TakePairs(n_frames=0, n_bundles=0, n_pairs=int(np.asarray(pair_bundle).size), markers=None,
                         present=None, pair_frame=None, pair_bundle=self._up(_i32(pair_bundle), wp.int32),
                         pair_markers=self._up(np.ascontiguousarray(pair_markers, dtype=np.float64), wp.vec3d))

    def upload_geometry(self, shape_ids, weights, residual) -> LocalGeometry:
        shape_ids = np.asarray(shape_ids)
        if shape_ids.shape[2] == 4:
            ids_d, weights_d = self._up(_i32(shape_ids), wp.vec4i), self._up(_f32(weights), wp.vec4f)
        else:  # any K: (F, J, K) scalars, blend_frames_any_kernel
            ids_d, weights_d = self._up(_i32(shape_ids), wp.int32), self._up(_f32(weights), wp.float32)
        return LocalGeometry(shape_ids=ids_d, weights=weights_d, residual=self._up(_f32(residual), wp.vec3f),
                             n_frames=int(shape_ids.shape[0]))

    def to_host(self, array, out=None) -> np.ndarray:
        if out is None:
            if not (self.device.is_cuda and array.is_contiguous and array.size):
                return array.numpy()
            out = np.empty(tuple(array.shape) + tuple(getattr(array.dtype, "_shape_", ())),
                           dtype=transfers.scalar_dtype(array.dtype))
        return self._into(array, out, wait=True)

    def start_to_host(self, array, out: np.ndarray):
        """See :meth:`lgi_gpu.core.stages.SolveStages.start_to_host`: on a GPU the copy is queued
        behind the kernels that make ``array`` and its host part left for the returned function."""
        return self._into(array, out, wait=False)

    def _into(self, array, out: np.ndarray, wait: bool):
        """``array`` into ``out``: ``out`` when ``wait``, else the function that finishes and returns it."""
        if out.dtype == np.float32 and array.dtype == wp.vec3d:
            array = local_fit.to_float32(array)   # rounded on the device: half the bytes come down
        if self.device.is_cuda and transfers.same_layout(array, out):
            return transfers.download(array, out, wait=wait)
        host = wp.array(out, dtype=array.dtype, device="cpu", copy=False) if out.flags.c_contiguous else None
        if host is None or host.ptr != out.ctypes.data or host.shape != array.shape:   # not a view of out
            out[...] = array.numpy()
        else:   # straight into the caller's memory: no host array of its own to allocate and copy from
            wp.copy(host, array)
            wp.synchronize_device(self.device)
        return out if wait else (lambda: out)

    # The paper's solve -------------------------------------------------------------------------
    def project_to_span(self, take: TakePairs, index) -> Spanned:
        extras = self._extras(index)
        points, spanned = self._empty(take.n_pairs, wp.vec3f), self._empty(take.n_pairs, wp.vec3d)
        wp.launch(batch.span_local_kernel, dim=take.n_pairs,
                  inputs=[take.pair_markers, take.pair_bundle, extras["span_origin"], extras["span_normal"],
                          extras["anchor"]], outputs=[points, spanned], device=self.device)
        return Spanned(points=spanned, local=points)

    def containing_simplices(self, spanned: Spanned, take: TakePairs, index,
                             tolerance: float = CONTAINMENT_TOLERANCE_F32) -> Candidates:
        """Float32 preselection, the oracle's float64 test and weights (rounded to float32)."""
        offsets, simplex, weights = containment.containing_simplices(
            spanned.local, take.pair_bundle, device_index(index, self.device), float(tolerance),
            exact=(spanned.points, *containment.exact_weights_arguments(index, self.device)),
            exact_tolerance=float(tolerance) - CONTAINMENT_TOLERANCE_F32)
        return Candidates(simplex=simplex, weights=weights, offsets=offsets)

    def project_outside(self, spanned: Spanned, inside: Candidates, take: TakePairs, index,
                        tolerance: float = PROJECTION_TOLERANCE_F32) -> HullCandidates:
        n_pairs = take.n_pairs
        flags = wp.zeros(n_pairs + 1, dtype=wp.int32, device=self.device)
        wp.launch(batch.outside_flag_kernel, dim=n_pairs, inputs=[inside.offsets], outputs=[flags], device=self.device)
        slot, n_outside = containment.exclusive_offsets(flags)
        if not n_outside:
            return HullCandidates(n_outside=0, outside=self._empty(0, wp.int32), candidates=None, flags=flags,
                                  slot=slot)
        o_pair, o_points = self._empty(n_outside, wp.int32), self._empty(n_outside, wp.vec3f)
        o_bundle, o_spanned = self._empty(n_outside, wp.int32), self._empty(n_outside, wp.vec3d)
        wp.launch(batch.compact_outside_kernel, dim=n_pairs, inputs=[flags, slot, spanned.local, take.pair_bundle,
                                                                    spanned.points],
                  outputs=[o_pair, o_points, o_bundle, o_spanned], device=self.device)
        dindex = device_index(index, self.device)
        _, o_offsets, o_simplex, o_weights, closest = projection.project_outside(
            o_points, o_bundle, dindex, float(tolerance),
            exact=(o_spanned, *projection.exact_projection_arguments(index, dindex)))
        return HullCandidates(n_outside=int(n_outside), outside=o_pair,
                              candidates=Candidates(simplex=o_simplex, weights=o_weights, offsets=o_offsets),
                              closest=closest, flags=flags, slot=slot)

    def merge_candidates(self, inside: Candidates, hull: HullCandidates, take: TakePairs) -> Candidates:
        n_pairs = take.n_pairs
        if hull.candidates is None:
            n = int(inside.simplex.shape[0])
            pair, bundle = self._empty(n, wp.int32), self._empty(n, wp.int32)
            wp.launch(batch.candidate_pairs_kernel, dim=n_pairs, inputs=[inside.offsets, take.pair_bundle],
                      outputs=[pair, bundle], device=self.device)
            return Candidates(simplex=inside.simplex, weights=inside.weights, pair=pair, offsets=inside.offsets,
                              bundle=bundle)
        outer = hull.candidates
        counts = wp.zeros(n_pairs + 1, dtype=wp.int32, device=self.device)
        wp.launch(batch.merged_count_kernel, dim=n_pairs, inputs=[inside.offsets, hull.flags, hull.slot, outer.offsets],
                  outputs=[counts], device=self.device)
        offsets = wp.empty_like(counts)
        wp.utils.array_scan(counts, offsets, inclusive=False)
        n = int(inside.simplex.shape[0]) + int(outer.simplex.shape[0])
        simplex, weights = self._empty(n, wp.int32), self._empty(n, wp.vec4f)
        pair, bundle = self._empty(n, wp.int32), self._empty(n, wp.int32)
        wp.launch(batch.merged_fill_kernel, dim=n_pairs,
                  inputs=[inside.offsets, inside.simplex, inside.weights, hull.flags, hull.slot, outer.offsets,
                          outer.simplex, outer.weights, offsets, take.pair_bundle],
                  outputs=[simplex, weights, pair, bundle], device=self.device)
        return Candidates(simplex=simplex, weights=weights, pair=pair, offsets=offsets, bundle=bundle)

    def costs(self, candidates: Candidates, take: TakePairs, index) -> Costs:
        dindex = device_index(index, self.device)
        anchor = self._extras(index)["anchor"]
        reproduced = choice.reproduced_points(candidates.simplex, candidates.weights, candidates.bundle, dindex)
        local_markers = self._empty((take.n_frames, take.n_bundles), wp.vec3f)
        wp.launch(batch.local_markers_kernel, dim=(take.n_frames, take.n_bundles), inputs=[take.markers, anchor],
                  outputs=[local_markers], device=self.device)
        fit = choice.neighbour_fit_costs(candidates.pair, candidates.simplex, candidates.weights, take.pair_frame,
                                         take.pair_bundle, local_markers, take.present, dindex)
        total = self._empty(int(candidates.simplex.shape[0]), wp.float32)
        wp.launch(batch.total_cost_kernel, dim=int(candidates.simplex.shape[0]),
                  inputs=[reproduced, fit, candidates.pair, candidates.bundle, take.pair_markers, anchor],
                  outputs=[total], device=self.device)
        return Costs(total=total, reproduced=reproduced)

    def choose_over_time(self, candidates: Candidates, costs: Costs, take: TakePairs, index, temporal_weight: float,
                         *, tie_tolerance: float = TIE_TOLERANCE, tie_relative: float = TIE_RELATIVE):
        return choice.choose_over_time(candidates.offsets, candidates.simplex, costs.total, take.pair_of,
                                       device_index(index, self.device), float(temporal_weight), float(tie_tolerance),
                                       float(tie_relative))

    def gather(self, take: TakePairs, index, candidates, hull, costs, chosen) -> PaperChoice:
        shape = (take.n_frames, take.n_bundles)
        out = dict(simplex=self._empty(shape, wp.int32), shape_ids=self._empty(shape, wp.vec4i),
                   weights=self._empty(shape, wp.vec4f), residual=self._empty(shape, wp.vec3d),
                   residual32=self._empty(shape, wp.vec3f), inside=self._empty(shape, wp.int32))
        if take.n_pairs:
            inputs = [take.pair_of, chosen, candidates.simplex, candidates.weights, costs.reproduced, take.pair_markers,
                      self._extras(index)["anchor"], hull.flags]
        else:  # no marker at all: every (frame, bundle) gets the "missing" values, nothing is read
            one = wp.zeros(1, dtype=wp.int32, device=self.device)
            inputs = [take.pair_of, one, one, wp.zeros(1, dtype=wp.vec4f, device=self.device),
                      wp.zeros(1, dtype=wp.vec3f, device=self.device), wp.zeros(1, dtype=wp.vec3d, device=self.device),
                      self._extras(index)["anchor"], one]
        wp.launch(batch.gather_kernel, dim=shape, inputs=[*inputs, device_index(index, self.device).simplex_shapes],
                  outputs=list(out.values()), device=self.device)
        return PaperChoice(simplex=out["simplex"], inside=out["inside"], residual=out["residual"],
                           geometry=LocalGeometry(out["shape_ids"], out["weights"], out["residual32"], take.n_frames))

    # The blend ---------------------------------------------------------------------------------
    def blend_chunk_frames(self, n_vertices: int) -> int:
        return max(1, _BLEND_BYTES_PER_LAUNCH // (12 * int(n_vertices)))

    def blend_vertices(self, mesh, geometry: LocalGeometry, frames, stitching) -> wp.array:
        offsets, bundles, weights = stitching
        neutral = self._constant(mesh.neutral, wp.vec3f, _f32)
        shapes = self._constant(mesh.shapes, wp.vec3f, _f32)
        csr = (self._constant(offsets, wp.int32, _i32), self._constant(bundles, wp.int32, _i32),
               self._constant(weights, wp.float32, _f32))
        frames_d = self._up(_i32(frames), wp.int32)
        out = self._empty((int(frames_d.shape[0]), mesh.n_vertices), wp.vec3f)
        kernel = batch.blend_frames_kernel if geometry.shape_ids.ndim == 2 else batch.blend_frames_any_kernel
        wp.launch(kernel, dim=out.shape, inputs=[neutral, shapes, geometry.shape_ids, geometry.weights,
                                                 geometry.residual, *csr, frames_d], outputs=[out], device=self.device)
        return out

    # The neighbourhood fit ----------------------------------------------------------------------
    def _fit_arrays(self, model):
        """The fit model's device arrays (uploaded on first use, then cached with the model)."""
        key = (id(model), str(self.device))
        cached = _FIT_ARRAYS.get(key)
        if cached is None:
            n_vertices = model.cross.shape[0]
            cross = np.ascontiguousarray(np.transpose(model.cross, (2, 0, 1)))  # (3J, V, 3)
            cached = ({
                "gram": wp.array(model.gram, dtype=wp.float64, device=self.device),
                "cross": wp.array(cross.reshape(-1, n_vertices, 3), dtype=wp.vec3d, device=self.device),
                "rows": self._up(_i32(model.rows), wp.int32),
            },)
            _FIT_ARRAYS[key] = cached
            weakref.finalize(model, _FIT_ARRAYS.pop, key, None)  # the device copy dies with its model
        return cached[0]

    def _corrections(self, corrections) -> dict:
        """A :class:`lgi_gpu.fallback.local_fit.Downdates` on the device, uploaded once for both fit
        stages (empty arrays padded to one entry): its integer arrays in one upload (views of it),
        its S read in place where the device computed them."""
        key = (id(corrections), str(self.device))
        if key not in _RESIDENT:
            parts = (corrections.global_, corrections.local)
            integers = [np.ascontiguousarray(a, dtype=np.int64) for part in parts
                        for a in (part.offsets, part.positions, part.schur_offsets)]
            integers = [a if a.size else np.zeros(1, np.int64) for a in integers]
            bounds = np.cumsum([0] + [a.size for a in integers])
            together = self._up_queued(np.concatenate(integers), wp.int64)
            views = [together[bounds[i]:bounds[i + 1]] for i in range(len(integers))]

            def schur(part):
                if isinstance(part.schur, DevicePacked):   # computed here: read in place
                    return part.schur.array
                values = np.ascontiguousarray(part.schur, dtype=np.float64)
                return self._up_queued(values if values.size else np.zeros(1), wp.float64)

            blocks = [(views[3 * p], views[3 * p + 1], views[3 * p + 2], schur(part), part.max_changed)
                      for p, part in enumerate(parts)]
            _RESIDENT[key] = {"row_present": self._up_queued(_i32(corrections.row_present), wp.int32),
                              "global": blocks[0], "local": blocks[1]}
            weakref.finalize(corrections, _RESIDENT.pop, key, None)
        return _RESIDENT[key]

    def fit_operators(self, model, variance, global_prior: float, local_prior: float, covariance=None) -> tuple:
        """See :meth:`lgi_gpu.core.stages.SolveStages.fit_operators`. On a GPU both are swept on the
        device (:func:`lgi_gpu.kernels.local_fit.block_inverses`: the local blocks, and the global
        inverse as one block over every row) and stay there; the host goes on meanwhile. On the CPU
        device the host's LAPACK inverts them (the oracle's call): Warp runs a CPU kernel on one
        thread, ~25x slower there (2.1 s against 0.08 s for the ICT face's local blocks on 2 cores);
        the kernel's CPU parity is tested on its own."""
        if not self.device.is_cuda:
            return fit_oracle.fit_operators(model, np.ones(model.n_bundles, dtype=bool), variance, global_prior,
                                            local_prior, covariance)
        arrays = self._fit_arrays(model)
        noise_covariance = self._up_queued(fit_oracle.noise_matrix(variance, covariance), wp.float64)
        n_rows = noise_covariance.shape[0]
        local = local_fit.block_inverses(arrays["gram"], noise_covariance, arrays["rows"],
                                         (model.rows >= 0).sum(axis=1), float(local_prior))
        whole = local_fit.block_inverses(arrays["gram"], noise_covariance, self._all_rows(n_rows), [n_rows],
                                         float(global_prior))
        return DeviceInverses(whole, host_shape=(n_rows, n_rows)), DeviceInverses(local)

    def upload_fit_rows(self, displacement) -> wp.array:
        """(f, 3J) float64 displacements onto the device, once for the fit's stages."""
        return self._up_queued(_f64(displacement), wp.float64)

    def global_coefficients(self, full_global, corrections, operator, displacement) -> wp.array:
        """See :func:`lgi_gpu.fallback.local_fit.global_coefficients`; beta (f, 3J) float64 stays on the device."""
        if displacement.shape[0] == 0:
            return self._empty(displacement.shape, wp.float64)
        parts = self._corrections(corrections)
        n_rows = displacement.shape[1]
        return local_fit.global_coefficients(self._resident(full_global).reshape((1, n_rows, n_rows)),
                                             self._all_rows(n_rows), self._up_queued(_i32(operator), wp.int32),
                                             parts["row_present"], parts["global"], displacement)

    def local_coefficients(self, model, full_local, corrections, operator, displacement, beta,
                           global_prior: float) -> wp.array:
        """See :func:`lgi_gpu.fallback.local_fit.local_coefficients`; alpha (f, J, M) float64 stays on the device."""
        if displacement.shape[0] == 0:
            return self._empty((0,) + model.rows.shape, wp.float64)
        arrays = self._fit_arrays(model)
        parts = self._corrections(corrections)
        return local_fit.local_coefficients(
            arrays["gram"], self._resident(full_local), arrays["rows"], self._up_queued(_i32(operator), wp.int32),
            parts["row_present"], parts["local"], displacement, beta, float(global_prior))

    def _all_rows(self, n_rows: int) -> wp.array:
        """(1, 3J) int32 0 .. 3J - 1 (the global fit is one block over every row), uploaded once."""
        key = ("all_rows", n_rows, str(self.device))
        if key not in _RESIDENT:
            _RESIDENT[key] = self._up(np.arange(n_rows, dtype=np.int32)[None], wp.int32)
        return _RESIDENT[key]

    def _resident(self, array) -> wp.array:
        """A float64 host array uploaded once and kept on the device while it lives (the fit's
        all-present inverses: J M^2 floats for the local ones, the same for every frame of a noise
        level); a :class:`DeviceInverses` of this device is already there."""
        if isinstance(array, DeviceInverses) and array.device == self.device:
            return array.array
        key = (id(array), str(self.device))
        if key not in _RESIDENT:
            _RESIDENT[key] = self._up(np.ascontiguousarray(array, dtype=np.float64), wp.float64)
            weakref.finalize(array, _RESIDENT.pop, key, None)
        return _RESIDENT[key]

    def blend_fit(self, model, beta, alpha, frames, global_prior: float, local_prior: float, neutral,
                  stitch_offsets, stitch_bundles, stitch_weights) -> wp.array:
        """See :func:`lgi_gpu.fallback.local_fit.blend_fit`: the listed frames of the device-resident
        beta and alpha; (len(frames), V) vec3d on the device."""
        arrays = self._fit_arrays(model)
        frames = _i32(frames)
        if frames.size == 0:
            return self._empty((0, model.cross.shape[0]), wp.vec3d)
        # The neutral and a set's stitching are the same arrays for every chunk: uploaded once each.
        return local_fit.blend_fit(
            arrays["cross"], arrays["rows"], beta, alpha, self._frame_ids(frames), float(global_prior),
            float(local_prior), self._constant(neutral, wp.vec3d, _f64),
            self._constant(stitch_offsets, wp.int32, _i32), self._constant(stitch_bundles, wp.int32, _i32),
            self._constant(stitch_weights, wp.float64, _f64),
            self._stitch_groups(stitch_offsets, stitch_bundles, model.n_bundles)
            if frames.size >= local_fit.FRAME_TILE else None)

    def _stitch_groups(self, stitch_offsets, stitch_bundles, n_bundles: int) -> tuple:
        """:func:`lgi_gpu.kernels.local_fit.stitch_groups` of a stitching on the device, made and
        uploaded once while its arrays live (a set's stitching serves each of its chunks)."""
        group = local_fit.BLEND_SHAPE[0]
        key = ("stitch_groups", id(stitch_bundles), group, str(self.device))
        cached = _CONSTANTS.get(key)
        if cached is None:
            tables = local_fit.stitch_groups(stitch_offsets, stitch_bundles, n_bundles, group)
            cached = _CONSTANTS[key] = tuple(self._up(a, wp.int32) for a in tables)
            weakref.finalize(stitch_bundles, _CONSTANTS.pop, key, None)
        return cached

    def bundle_residual(self, meshes, triangles, barycentric, markers) -> wp.array:
        """See :meth:`lgi_gpu.core.stages.SolveStages.bundle_residual`: on the device, from the meshes
        before they are rounded, each vertex rounded as it comes down."""
        return local_fit.bundle_residual(meshes, self._constant(triangles, wp.int32, _i32),
                                         self._constant(barycentric, wp.float64, _f64),
                                         self._up(np.ascontiguousarray(markers, dtype=np.float64), wp.vec3d),
                                         as_float32=np.dtype(self.vertex_dtype) == np.float32)

    # The temporal filter ----------------------------------------------------------------------
    def _chains(self, z, variance, q):
        return (self._up(np.ascontiguousarray(z, dtype=np.float64), wp.float64),
                self._up(np.ascontiguousarray(variance, dtype=np.float64), wp.float64),
                self._up(np.ascontiguousarray(q, dtype=np.float64), wp.float64))

    def chain_log_likelihood(self, z, variance, q, dt: float) -> np.ndarray:
        """See :func:`lgi_gpu.fallback.temporal.chain_log_likelihood`."""
        if np.asarray(z).size == 0:
            return np.zeros(np.asarray(q).size)
        return temporal.chain_log_likelihood(*self._chains(z, variance, q), float(dt), start_variance(variance)).numpy()

    def smooth_in_modes(self, z, variance, modes, dt: float, motion_scale: float = 1.0, chains=None):
        """See :func:`lgi_gpu.fallback.temporal.smooth_in_modes`: the take goes up once and stays on the
        device through the turn into the modes, their chains and median and the turn back; the
        smoothed coordinates and their variance come down."""
        z = np.asarray(z, dtype=np.float64)
        if z.size == 0:
            return fallback_temporal.smooth_in_modes(z, variance, modes, dt, motion_scale)
        back, back_var, covariance = self._smooth_in_modes(self._up(z, wp.float64), variance, modes, dt, motion_scale)
        return self.to_host(back), self.to_host(back_var), covariance

    def _smooth_in_modes(self, z, variance, modes, dt: float, motion_scale: float):
        """:meth:`smooth_in_modes` of a device take z (F, C): device (F, C) smoothed coordinates and
        variance, host covariance. The eigenvectors (host, cached per modes and noise) go up once
        while they are kept; each mode's density is chosen on the host from the chains'
        likelihoods, as the oracle does."""
        scale = fallback_temporal.mode_scale(variance)
        axes, null = fallback_temporal.whitened_axes(modes, scale)
        axes_d, scale_d = self._constant(axes, wp.float64, _f64), self._up(scale, wp.float64)
        n_modes = z.shape[1]
        coordinates = temporal.to_modes(z, scale_d, axes_d)
        unit = np.ones(n_modes)
        unit_d = self._up(unit, wp.float64)
        grid = fallback_temporal.MODE_MOTION_GRID
        log_likelihood = temporal.chain_log_likelihood(coordinates, unit_d, self._up(np.repeat(grid, n_modes), wp.float64),
                                                       float(dt), start_variance(unit)).numpy()
        motion = fallback_temporal.mode_motion(log_likelihood.reshape(grid.size, n_modes), null, grid)
        smoothed, smoothed_var, _ = temporal.smooth_chains(coordinates, unit_d,
                                                           self._up(motion * float(motion_scale), wp.float64),
                                                           float(dt), start_variance(unit))
        typical = self._column_median(smoothed_var)
        back, back_var = temporal.from_modes(smoothed, smoothed_var, axes_d, scale_d)
        return back, back_var, fallback_temporal.modes_covariance(axes, typical, scale)

    def _column_median(self, values: wp.array, missing: wp.array | None = None) -> np.ndarray:
        """(C,) the median of each column of device ``values`` (F, C) over its present (``missing``
        (F, C // 3) int32 zero), non-NaN samples, NaN where none. The kernels count, O(F^2) a
        column: past MEDIAN_ON_DEVICE_FRAMES frames (MEDIAN_ON_CPU_FRAMES on warp-cpu) the columns
        come down to the host's sort."""
        if values.shape[0] > (MEDIAN_ON_DEVICE_FRAMES if self.device.is_cuda else MEDIAN_ON_CPU_FRAMES):
            host = self.to_host(values)
            if missing is not None:
                host = np.where(np.repeat(missing.numpy(), 3, axis=1) != 0, np.nan, host)
            return fallback_temporal.nan_median(host)
        if missing is None:
            low, high = temporal.column_median(values)
        else:
            low, high = temporal.present_median(values, missing)
        return (low.numpy() + high.numpy()) / 2

    def filter_markers(self, markers, noise_variance, fps: float, motion_scale: float = 1.0, modes=None,
                       mode_weight: float = 1.0) -> "fallback_temporal.FilteredMarkers":
        """See :func:`lgi_gpu.fallback.temporal.filter_markers` (its default motion grid), step for
        step with the take on the device: the chains, the modes, the blend, the medians over
        present frames; the host keeps the choices of density and the (J, 3) and (3J, 3J) results,
        and the four (F, J, 3) results come down once."""
        markers = np.asarray(markers, dtype=np.float64)
        n_frames, n_markers, _ = markers.shape
        fallback_temporal.check_filter_settings(motion_scale, mode_weight)
        if n_frames == 0 or n_markers == 0:
            return fallback_temporal.filter_markers(markers, noise_variance, fps, motion_scale=motion_scale,
                                                    modes=modes, mode_weight=mode_weight)
        noise = np.broadcast_to(np.asarray(noise_variance, dtype=np.float64), (n_markers, 3)).copy()
        shape = (n_frames, 3 * n_markers)
        dt = 1.0 / float(fps)
        z = self._up(markers.reshape(shape), wp.float64)
        noise_d = self._up(noise.ravel(), wp.float64)
        grid = fallback_temporal.MOTION_GRID
        log_likelihood = temporal.chain_log_likelihood(z, noise_d, self._up(np.repeat(grid, shape[1]), wp.float64),
                                                       dt, start_variance(noise.ravel())).numpy()
        scores = log_likelihood.reshape(grid.size, n_markers, 3).sum(axis=2)
        motion = grid[scores.argmax(axis=0)] * float(motion_scale)
        pairs, pair_of_column = fallback_temporal.noise_motion_pairs(noise, motion)
        smoothed, smoothed_var, _ = temporal.smooth_chains(z, noise_d, self._up(np.repeat(motion, 3), wp.float64), dt,
                                                           start_variance(noise.ravel()))
        zeros = wp.zeros((n_frames, pairs.shape[0]), dtype=wp.float64, device=self.device)
        _, measured, _ = temporal.smooth_chains(zeros, self._up(pairs[:, 0], wp.float64),
                                                self._up(pairs[:, 1], wp.float64), dt, start_variance(noise.ravel()))
        missing = missing_markers(markers)
        seen = (~missing).any(axis=0)
        missing_d, seen_d = self._up(_i32(missing), wp.int32), self._up(_i32(seen), wp.int32)
        estimated, frame_variance, completed = (self._empty(shape, wp.float64) for _ in range(3))
        wp.launch(temporal.estimates_kernel, dim=shape, inputs=[z, smoothed, smoothed_var, seen_d],
                  outputs=[estimated, frame_variance, completed], device=self.device)
        with_modes = modes is not None and mode_weight > 0
        filtered = self._empty(shape, wp.float64)
        if with_modes:
            in_modes, in_modes_var, in_modes_cov = self._smooth_in_modes(completed, noise.ravel(), modes, dt,
                                                                         motion_scale)
            blended_var = self._empty(shape, wp.float64)
            wp.launch(temporal.blend_models_kernel, dim=shape,
                      inputs=[in_modes, in_modes_var, smoothed, smoothed_var, float(mode_weight),
                              1.0 - float(mode_weight), seen_d, missing_d],
                      outputs=[filtered, estimated, blended_var], device=self.device)
            smoothed_var = blended_var
        else:
            wp.launch(temporal.mask_missing_kernel, dim=shape, inputs=[smoothed, missing_d], outputs=[filtered],
                      device=self.device)

        def over_present_frames(sample_variance):
            median = noise.copy()
            median[seen] = self._column_median(sample_variance, missing_d).reshape(n_markers, 3)[seen]
            return median

        variance = over_present_frames(smoothed_var)
        covariance = None
        if with_modes:
            own = over_present_frames(frame_variance)
            factor = np.where(own > 0, variance / np.where(own > 0, own, 1.0), 1.0)
            scaled = self._empty(shape, wp.float64)
            wp.launch(temporal.scale_columns_kernel, dim=shape, inputs=[frame_variance, self._up(factor.ravel(), wp.float64)],
                      outputs=[scaled], device=self.device)
            frame_variance = scaled
            covariance = mode_weight * in_modes_cov
            covariance[np.diag_indices_from(covariance)] = variance.ravel()
        median = np.maximum(self._column_median(measured), 1e-300)
        typical = self._empty(shape, wp.float64)
        wp.launch(temporal.typical_variance_kernel, dim=shape,
                  inputs=[measured, self._up(_i32(pair_of_column), wp.int32), self._up(variance.ravel(), wp.float64),
                          self._up(median, wp.float64)], outputs=[typical], device=self.device)
        host = [self.to_host(a).reshape(n_frames, n_markers, 3) for a in (filtered, estimated, frame_variance, typical)]
        return fallback_temporal.FilteredMarkers(markers=host[0], variance=variance, noise_variance=noise, motion=motion,
                                                 estimated=host[1], frame_variance=host[2], typical_variance=host[3],
                                                 covariance=covariance)

    def smooth_chains(self, z, variance, q, dt: float):
        """See :func:`lgi_gpu.fallback.temporal.smooth_chains`."""
        z = np.asarray(z, dtype=np.float64)
        if z.size == 0:
            return z.copy(), z.copy(), np.zeros(z.shape[1])
        smoothed, var, ll = temporal.smooth_chains(*self._chains(z, variance, q), float(dt), start_variance(variance))
        return self.to_host(smoothed), self.to_host(var), ll.numpy()

