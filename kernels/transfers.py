"""Host <-> device transfers of the Warp backend, through page-locked memory.

Downloads (:func:`download`) go through two page-locked buffers per device (:class:`Staging`), a
block of rows at a time, and may be left pending while the GPU computes the next chunk; the copy out
of a buffer into the result is split over threads (:func:`copy_rows`). Uploads that follow queued
kernels go through a page-locked ring (:func:`upload`, :class:`UploadRing`), so they queue behind
those kernels instead of waiting for them. On warp-cpu the same code runs on plain host memory.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import warp as wp

__all__ = ["SMALL_STAGING_BYTES", "STAGING_BYTES", "UPLOAD_RING_BYTES", "Staging", "UploadRing", "copy_rows",
           "download", "same_layout", "scalar_dtype", "upload"]


# Device-to-host copies of results go through two page-locked host buffers of about this many
# bytes each, kept per device: page-locked memory comes down at the link's rate
# (~2 ms for a 1000-frame take's 113 MB of float32 meshes on the H100), where a copy into pageable
# memory goes through the driver's own staging (~30 ms for the same). A buffer holds a fit blend
# chunk whole (256 ICT frames, 29 MB), so one chunk can come down while the next one's kernels run.
STAGING_BYTES = 32 << 20
# Downloads of up to this many bytes (a chunk's bundle residual, a take's small results) go through
# a pair of buffers of their own, so they never hold a mesh buffer the next chunk's meshes wait for.
SMALL_STAGING_BYTES = 4 << 20
# From the buffer into the result, in this many threads at most: the result is new memory, whose
# first touch (a page fault per page) costs more than the copy itself (113 MB: 26 ms in one thread,
# 4.6 ms in eight, on the H100 machine's host).
COPY_THREADS = 8
COPY_THREAD_BYTES = 4 << 20   # the least a thread is given: below, threads cost more than they save
_STAGING: dict = {}   # (device, buffer bytes) -> Staging
_COPY_POOL: list = []


def copy_rows(out: np.ndarray, source: np.ndarray) -> None:
    """``out[...] = source`` (same shape), split by rows over threads when large (NumPy lets go of
    the GIL while it copies)."""
    n_threads = int(min(COPY_THREADS, os.cpu_count() or 1, out.nbytes // COPY_THREAD_BYTES, out.shape[0]))
    if n_threads <= 1:
        out[...] = source
        return
    if not _COPY_POOL:
        _COPY_POOL.append(ThreadPoolExecutor(max_workers=COPY_THREADS, thread_name_prefix="lgi-copy"))
    bounds = np.linspace(0, out.shape[0], n_threads + 1).astype(int)
    list(_COPY_POOL[0].map(lambda i: np.copyto(out[bounds[i]:bounds[i + 1]], source[bounds[i]:bounds[i + 1]]),
                           range(n_threads)))


def scalar_dtype(dtype) -> np.dtype:
    """The NumPy scalar type of a Warp dtype (of its components for a vector type)."""
    return np.dtype(wp.dtype_to_numpy(getattr(dtype, "_wp_scalar_type_", dtype)))


def same_layout(array: wp.array, out: np.ndarray) -> bool:
    """Whether contiguous ``array`` and C-contiguous ``out`` hold the same rows of the same scalars,
    a row fitting a staging buffer."""
    scalar = scalar_dtype(array.dtype)
    return (array.is_contiguous and out.flags.c_contiguous and out.dtype == scalar and out.ndim >= array.ndim
            and out.shape[:array.ndim] == tuple(array.shape)
            and out.size * out.itemsize == array.size * wp.types.type_size_in_bytes(array.dtype)
            and (out.size == 0 or out[0].nbytes <= STAGING_BYTES))


class Staging:
    """Two page-locked byte buffers of one device (plain host memory on warp-cpu), used in turn,
    viewed as whole rows of whatever comes down. A download may be left pending (:meth:`start`): its
    buffer is emptied into the result when its finisher is called, or before the buffer is filled
    again, whichever comes first."""

    def __init__(self, device, n_bytes: int) -> None:
        self.slots = [wp.empty(n_bytes, dtype=wp.uint8, device="cpu", pinned=device.is_cuda) for _ in range(2)]
        self.n_bytes = n_bytes
        self.pending = [None, None]   # per buffer: the finisher of a download not yet emptied
        self.turn = 0
        self.lock = threading.RLock()

    @classmethod
    def of(cls, device, n_bytes: int) -> "Staging":
        staging = _STAGING.get((str(device), n_bytes))
        if staging is None:
            staging = _STAGING[(str(device), n_bytes)] = cls(device, n_bytes)
        return staging

    def _fill(self, array: wp.array, out: np.ndarray, start: int, stop: int):
        """Rows start:stop of ``array`` into the next buffer (its pending download emptied first);
        the finisher that empties them into ``out``."""
        i = self.turn
        self.turn ^= 1
        if self.pending[i] is not None:
            self.pending[i]()
        view = wp.array(ptr=self.slots[i].ptr, dtype=array.dtype, shape=(stop - start,) + tuple(array.shape[1:]),
                        device="cpu")
        wp.copy(view, array[start:stop])
        event = array.device.stream.record_event() if array.device.is_cuda else None

        def finish() -> np.ndarray:
            with self.lock:
                if self.pending[i] is finish:
                    if event is not None:
                        wp.synchronize_event(event)
                    copy_rows(out[start:stop], view.numpy().reshape(out[start:stop].shape))
                    self.pending[i] = None
            return out

        self.pending[i] = finish
        return finish

    def start(self, array: wp.array, out: np.ndarray):
        """Begin bringing ``array`` into ``out`` (a row at most ``n_bytes``); returns a function that
        waits for it and returns ``out``. Whole when it fits a buffer (left pending); else block by
        block, each emptied while the next comes down (done when this returns)."""
        with self.lock:
            n_rows = array.shape[0]
            rows = max(1, self.n_bytes // max(out[0].nbytes, 1))
            if n_rows <= rows:
                return self._fill(array, out, 0, n_rows)
            previous = None
            for start in range(0, n_rows, rows):
                finish = self._fill(array, out, start, min(start + rows, n_rows))
                if previous is not None:
                    previous()
                previous = finish
            previous()
            return lambda: out

    def finish_all(self) -> None:
        with self.lock:
            for finish in list(self.pending):
                if finish is not None:
                    finish()


# Uploads go through a ring of page-locked memory of this many bytes per device: a copy from
# pageable memory waits for every kernel queued before it (CUDA synchronises the stream first), so
# the fit's per-chunk uploads would hold the host until the GPU caught up; from page-locked memory
# the copy is queued like a kernel. An upload of over a quarter of the ring goes the plain way.
UPLOAD_RING_BYTES = 64 << 20
_UPLOAD_ALIGN = 256
_UPLOADS: dict = {}   # device -> UploadRing


class UploadRing:
    """Page-locked host memory handed out in turn to uploads: each is copied in, queued to the
    device, and its part reused only after its copy's event (waited for when the ring comes round)."""

    def __init__(self, device, n_bytes: int) -> None:
        self.buffer = wp.empty(n_bytes, dtype=wp.uint8, device="cpu", pinned=device.is_cuda)
        self.n_bytes = n_bytes
        self.head = 0
        self.in_flight: list = []   # (start, stop, event), oldest first
        self.lock = threading.Lock()

    @classmethod
    def of(cls, device) -> "UploadRing":
        ring = _UPLOADS.get(str(device))
        if ring is None:
            ring = _UPLOADS[str(device)] = cls(device, UPLOAD_RING_BYTES)
        return ring

    def upload(self, array: np.ndarray, dtype, device) -> wp.array:
        array = np.ascontiguousarray(array)
        n_bytes = -(-max(array.nbytes, 1) // _UPLOAD_ALIGN) * _UPLOAD_ALIGN
        with self.lock:
            if self.head + n_bytes > self.n_bytes:
                self.head = 0
            start, stop = self.head, self.head + n_bytes
            # Wait for the newest upload this one overwrites; the stream copies in order, so every
            # upload before it is done too and its part free.
            overwritten = [k for k, (first, last, _) in enumerate(self.in_flight) if first < stop and start < last]
            if overwritten:
                event = self.in_flight[overwritten[-1]][2]
                if event is not None:
                    wp.synchronize_event(event)
                del self.in_flight[:overwritten[-1] + 1]
            self.head = stop
            staged = wp.array(ptr=self.buffer.ptr + start, dtype=wp.uint8, shape=array.nbytes, device="cpu")
            staged.numpy()[...] = array.reshape(-1).view(np.uint8)
            dest = wp.empty(array.shape[:array.ndim - len(getattr(dtype, "_shape_", ()))], dtype=dtype, device=device)
            wp.copy(wp.array(ptr=dest.ptr, dtype=wp.uint8, shape=array.nbytes, device=device), staged)
            self.in_flight.append((start, stop, device.stream.record_event() if device.is_cuda else None))
            return dest


def upload(array, dtype, device) -> wp.array:
    """``wp.array(array, dtype=dtype, device=device)``, through the page-locked ring on a GPU."""
    array = np.asarray(array)
    if not device.is_cuda or array.nbytes == 0 or array.nbytes > UPLOAD_RING_BYTES // 4:
        return wp.array(array, dtype=dtype, device=device)
    scalar = scalar_dtype(dtype)
    if array.dtype != scalar:
        array = array.astype(scalar)
    return UploadRing.of(device).upload(array, dtype, device)


def download(array: wp.array, out: np.ndarray, staging_bytes: int = STAGING_BYTES, wait: bool = True):
    """Bring the contiguous ``array`` into ``out`` (a C-contiguous host array of its shape and scalar
    type, :func:`same_layout`) through the page-locked buffers: ``out`` when ``wait``, else the
    function that waits for it and returns ``out``."""
    if array.shape[0] == 0:
        return out if wait else (lambda: out)
    if out.nbytes <= SMALL_STAGING_BYTES < staging_bytes:
        staging_bytes = SMALL_STAGING_BYTES
    finish = Staging.of(array.device, staging_bytes).start(array, out)
    return finish() if wait else finish
