"""The neighbourhood fit's per-frame stages as Warp kernels (twins of :mod:`lgi_gpu.fallback.local_fit`).

Every (frame, row), (frame, bundle, row) and (frame, vertex) output is written by one thread, so
results do not depend on scheduling. From FRAME_TILE frames on, the block products give a thread
FRAME_TILE frames of one row, so each matrix entry it reads serves them all, and the blend a few
vertices by a few frames (BLEND_SHAPE); for fewer (a preview's frame) a thread takes one frame, as a
tile would compute FRAME_TILE.

Float64 throughout: the dual coefficients ``beta`` and ``alpha`` scale like 1 / noise and cancel in
the blend, so float32 would lose the clean-marker accuracy (see the oracle's docstring); only the
finished meshes are rounded to float32 (:func:`to_float32`). The all-present inverses, one block
per bundle and one over every row, are inverted here once per noise level (:func:`block_inverses`),
and so are the small inverses of each set's corrections (:func:`changed_block_inverses`), by the
same in-place sweep. The corrections' bookkeeping is host float64
(:func:`lgi_gpu.fallback.local_fit.downdates`); one kernel chain, :func:`corrected_products`,
applies them, for the global fit (one block) and the local fits (a block a bundle).
"""

from __future__ import annotations

import threading
from collections import OrderedDict

import numpy as np
import warp as wp

from lgi_gpu.kernels import transfers

__all__ = ["block_inverses", "changed_block_inverses", "corrected_products", "global_coefficients",
           "local_coefficients", "blend_fit", "bundle_residual", "to_float32"]


@wp.kernel
def gather_blocks_kernel(gram: wp.array2d(dtype=wp.float64), noise_covariance: wp.array2d(dtype=wp.float64),
                        rows: wp.array2d(dtype=wp.int32), prior_sq: wp.float64,
                        blocks: wp.array3d(dtype=wp.float64)):
    b, m, n = wp.tid()
    rm = rows[b, m]
    rn = rows[b, n]
    value = wp.float64(0.0)
    if rm >= 0 and rn >= 0:
        value = prior_sq * gram[rm, rn] + noise_covariance[rm, rn]
    blocks[b, m, n] = value


@wp.kernel
def first_column_kernel(blocks: wp.array3d(dtype=wp.float64), column: wp.array2d(dtype=wp.float64)):
    b, m = wp.tid()
    column[b, m] = blocks[b, m, 0]


@wp.func
def _triangle_entry(t: int):
    # Entry t of a triangle listed row by row of the lower one ((0, 0), (1, 0), (1, 1), (2, 0), ...),
    # as (i, j) with i <= j: column i of row j, so consecutive entries are neighbours in memory (the
    # blocks are row-major) and an n x n block's triangle is its first n (n + 1) / 2 entries; j is the
    # largest with j (j + 1) / 2 <= t (sqrt is correctly rounded in float64, exact on the perfect squares).
    j = int(wp.floor((wp.sqrt(wp.float64(8 * t + 1)) - wp.float64(1.0)) * wp.float64(0.5)))
    return wp.vec2i(t - j * (j + 1) // 2, j)


@wp.kernel
def packed_sweep_kernel(blocks: wp.array3d(dtype=wp.float64), entry_block: wp.array(dtype=wp.int32),
                        block_start: wp.array(dtype=wp.int32), k: int,
                        pivot_column: wp.array2d(dtype=wp.float64), next_column: wp.array2d(dtype=wp.float64)):
    # Pivot k of the sweep operator, in place, on the listed entries of one triangle: thread e owns
    # entry e of the blocks still pivoting (those larger than k come first, so they are a prefix of the
    # list), so no thread runs for a padded entry or a finished block. Entry (i, j), i <= j, lives at
    # [j, i], in the lower triangle, where neighbouring threads touch neighbouring memory. The update
    # c_i c_j / p is symmetric in i and j, so the other triangle would be this one's mirror bit for bit:
    # it is written once, at the end (packed_negate_mirror_kernel). The thread reads column k from its
    # copy, so no thread reads what another writes; the owners of column k + 1 below the diagonal and of
    # row k + 1 left of it (the column above, by symmetry) leave it in ``next_column`` for the next launch.
    e = wp.tid()
    b = entry_block[e]
    ij = _triangle_entry(e - block_start[b])
    i = ij[0]
    j = ij[1]
    pivot = pivot_column[b, k]
    value = wp.float64(0.0)
    if i == k and j == k:
        value = wp.float64(-1.0) / pivot
    elif i == k:
        value = pivot_column[b, j] / pivot
    elif j == k:
        value = pivot_column[b, i] / pivot
    else:
        value = blocks[b, j, i] - pivot_column[b, i] * pivot_column[b, j] / pivot
    blocks[b, j, i] = value
    if j == k + 1:
        next_column[b, i] = value
    if i == k + 1:
        next_column[b, j] = value


@wp.kernel
def packed_negate_mirror_kernel(blocks: wp.array3d(dtype=wp.float64), entry_block: wp.array(dtype=wp.int32),
                                block_start: wp.array(dtype=wp.int32)):
    # The sweep leaves -inverse in the lower triangle: negated there and mirrored above, each pair of
    # entries by one thread.
    e = wp.tid()
    b = entry_block[e]
    ij = _triangle_entry(e - block_start[b])
    value = -blocks[b, ij[1], ij[0]]
    blocks[b, ij[0], ij[1]] = value
    blocks[b, ij[1], ij[0]] = value


def block_inverses(gram: wp.array, noise_covariance: wp.array, rows: wp.array, sizes, prior: float) -> wp.array:
    """The inverses ``(t^2 A_r A_r^T + R_r)^-1`` of the blocks over the marker rows ``rows[b]``, all
    at once: with a bundle's neighbourhood per block and ``tl`` the all-present local inverses, with
    one block over every row and ``tg`` the global inverse (:func:`lgi_gpu.fallback.local_fit.fit_operators`,
    every marker present).

    The blocks are symmetric positive definite, so the sweep operator (Gauss-Jordan elimination on
    the diagonal, no pivot search) inverts them in place: one launch per pivot over every block, a
    thread an entry of one triangle (the sweep keeps the blocks exactly symmetric), each block over
    its own rows only. The launches are one captured graph per block shape, sizes and device
    (:class:`_SweepGraph`), so M pivots cost one launch of the host's; it returns at once, and the
    host goes on meanwhile. A pivot's launch lists the entries it updates (:func:`triangle_entries`):
    the neighbourhoods differ in size (90-198 rows on the ICT face), and a launch over every
    (block, row, column) would run ~3x as many threads, most of them idle.

    Parameters
    ----------
    gram : (3J, 3J) float64 ; noise_covariance : (3J, 3J) float64 (R, as ``fallback.local_fit.noise_matrix``)
    rows : (B, M) int32, -1 padded at the end
    sizes : (B,) int, host
        Each block's rows (not -1).
    prior : float
        ``t``, the shape weights' standard deviation.

    Returns
    -------
    (B, M, M) float64 on the inputs' device, zero in padded rows and columns
    """
    device = gram.device
    shape = (rows.shape[0], rows.shape[1], rows.shape[1])
    with _SweepGraph.lock:
        sweep = _SweepGraph.of(device, shape, np.asarray(sizes, dtype=np.int64))
        wp.launch(gather_blocks_kernel, dim=shape,
                  inputs=[gram, noise_covariance, rows, wp.float64(prior ** 2)], outputs=[sweep.blocks],
                  device=device)
        wp.capture_launch(sweep.graph)
        return wp.clone(sweep.blocks)   # the workspace is the next call's: the result is a copy of its own


def triangle_entries(sizes: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The triangle entries (i <= j) of blocks of ``sizes`` rows, listed for :func:`packed_sweep_kernel`.

    Parameters
    ----------
    sizes : (B,) int, each <= width
    width : int

    Returns
    -------
    entry_block : (E,) int32
        The block of each entry, E = sum n (n + 1) / 2: the largest block's entries first, so the
        entries of the blocks larger than k are the first ``active[k]``.
    block_start : (B,) int32
        Where each block's entries start (its entry t is :func:`_triangle_entry` of t).
    active : (width,) int64
        Entries pivot k updates.
    """
    sizes = np.asarray(sizes, dtype=np.int64)
    if sizes.size and (sizes.min() < 0 or sizes.max() > width):
        raise ValueError(f"block sizes must be within 0..{width}, got {sizes.min()}..{sizes.max()}")
    order = np.argsort(-sizes, kind="stable")
    counts = sizes[order] * (sizes[order] + 1) // 2
    starts = np.concatenate([[0], np.cumsum(counts)])
    if starts[-1] >= np.iinfo(np.int32).max:
        raise ValueError(f"{starts[-1]} triangle entries do not fit int32 indices")
    entry_block = np.repeat(order, counts).astype(np.int32)
    block_start = np.empty(sizes.size, dtype=np.int32)
    block_start[order] = starts[:-1]
    larger = (sizes[order][None, :] > np.arange(width)[:, None]).sum(axis=1)   # blocks still pivoting at k
    return entry_block, block_start, starts[larger]


class _SweepGraph:
    """The sweep of (B, M, M) blocks of given sizes on one device as a captured graph over a workspace
    of its own: its blocks are filled, the graph replayed (M + 2 launches in one), and the blocks
    copied out. Kept per (device, shape, sizes), the last few; one caller at a time (``lock``)."""

    lock = threading.Lock()
    _graphs: OrderedDict = OrderedDict()
    CACHE_SIZE = 4

    def __init__(self, device, shape, sizes: np.ndarray) -> None:
        entry_block, block_start, active = triangle_entries(sizes, shape[1])
        # Every buffer the graph touches lives as long as it: nothing is allocated while capturing.
        self.blocks = wp.zeros(shape, dtype=wp.float64, device=device)
        self.entry_block = wp.array(entry_block, dtype=wp.int32, device=device)
        self.block_start = wp.array(block_start, dtype=wp.int32, device=device)
        self.columns = [wp.zeros(shape[:2], dtype=wp.float64, device=device) for _ in range(2)]
        with wp.ScopedCapture(device=device, force_module_load=True) as capture:
            _packed_sweep(self.blocks, self.entry_block, self.block_start, active, self.columns)
        self.graph = capture.graph

    @classmethod
    def of(cls, device, shape, sizes: np.ndarray) -> "_SweepGraph":
        key = (str(device), tuple(shape), sizes.tobytes())
        if key not in cls._graphs:
            cls._graphs[key] = cls(device, shape, sizes)
            while len(cls._graphs) > cls.CACHE_SIZE:
                cls._graphs.popitem(last=False)
        cls._graphs.move_to_end(key)
        return cls._graphs[key]


# Frames a thread of the block products carries (each matrix entry it reads serves all), and from
# how many frames on the blend is tiled (BLEND_SHAPE).
FRAME_TILE = 8
_frame_values = wp.types.vector(length=FRAME_TILE, dtype=wp.float64)


@wp.kernel
def block_product_kernel(inverses: wp.array3d(dtype=wp.float64), rows: wp.array2d(dtype=wp.int32),
                         x: wp.array2d(dtype=wp.float64), y: wp.array3d(dtype=wp.float64)):
    # Thread (t, b, m): row m of block b times frames t * TILE .. (t + 1) * TILE of x. (Neighbouring
    # threads take neighbouring rows m of one block, whose reads of x are the same: one load serves
    # the warp. Tiles in neighbouring threads, as the blend has them, ran 2x slower on the H100.)
    t, b, m = wp.tid()
    first = t * FRAME_TILE
    last = x.shape[0] - 1
    acc = _frame_values()
    for n in range(rows.shape[1]):
        r = rows[b, n]
        if r >= 0:
            h = inverses[b, m, n]
            values = _frame_values()
            for u in range(FRAME_TILE):
                values[u] = x[wp.min(first + u, last), r]   # past the last frame: repeat it (not written)
            acc += values * h
    for u in range(FRAME_TILE):
        if first + u <= last:
            y[first + u, b, m] = acc[u]


@wp.kernel
def changed_blocks_kernel(inverses: wp.array3d(dtype=wp.float64), blocks: wp.array(dtype=wp.int32),
                          positions: wp.array(dtype=wp.int32), release: wp.array(dtype=wp.float64),
                          offsets: wp.array(dtype=wp.int64), out: wp.array3d(dtype=wp.float64),
                          sizes: wp.array(dtype=wp.int32)):
    i, a, c = wp.tid()
    start = offsets[i]
    k = int(offsets[i + 1] - start)
    if a == 0 and c == 0:
        sizes[i] = k   # for the sweep and the packing, which follow in the stream
    value = wp.float64(0.0)
    if a < k and c < k:
        value = inverses[blocks[i], positions[start + wp.int64(a)], positions[start + wp.int64(c)]]
        if a == c:
            value += release[start + wp.int64(a)]
    out[i, a, c] = value


@wp.kernel
def pack_blocks_kernel(blocks: wp.array3d(dtype=wp.float64), sizes: wp.array(dtype=wp.int32),
                       starts: wp.array(dtype=wp.int64), packed: wp.array(dtype=wp.float64)):
    i, a, c = wp.tid()
    k = sizes[i]
    if a < k and c < k:
        packed[starts[i] + wp.int64(a * k + c)] = blocks[i, a, c]


def changed_block_inverses(inverses: wp.array, blocks: wp.array, positions: wp.array, release: wp.array,
                           offsets: wp.array, starts: wp.array, sizes: np.ndarray, total: int) -> wp.array:
    """(total,) float64 on the device: the S of every changed block one after the other, as
    :func:`lgi_gpu.fallback.local_fit.changed_block_inverses` has them (``inv(inverses[blocks[i]][c, c]
    + diag(release[s]))``, c ``positions[s]``, s ``offsets[i]:offsets[i + 1]``, row-major from
    ``starts[i]``). All blocks are gathered, padded to the widest, swept in one pass (a launch per
    position of the widest, each over the entries of the blocks still pivoting) and packed where the
    inverses are.

    blocks : (n,) int32 ; positions : (L,) int32 ; release : (L,) float64 ; offsets : (n + 1,) int64 ;
    starts : (n,) int64 ; sizes : (n,) int, host (``offsets``' differences)
    """
    device = inverses.device
    packed = wp.empty(total, dtype=wp.float64, device=device)
    n = blocks.shape[0]
    width = int(np.max(sizes, initial=0))
    if n == 0 or width == 0:
        return packed
    padded = wp.empty((n, width, width), dtype=wp.float64, device=device)
    device_sizes = wp.empty(n, dtype=wp.int32, device=device)
    wp.launch(changed_blocks_kernel, dim=padded.shape, inputs=[inverses, blocks, positions, release, offsets],
              outputs=[padded, device_sizes], device=device)
    entry_block, block_start, active = triangle_entries(sizes, width)
    columns = [wp.empty((n, width), dtype=wp.float64, device=device) for _ in range(2)]
    _packed_sweep(padded, transfers.upload(entry_block, wp.int32, device),
                  transfers.upload(block_start, wp.int32, device), active, columns)
    wp.launch(pack_blocks_kernel, dim=padded.shape, inputs=[padded, device_sizes, starts], outputs=[packed],
              device=device)
    return packed


def _packed_sweep(blocks: wp.array, entry_block: wp.array, block_start: wp.array, active: np.ndarray,
                  columns: list) -> None:
    """Invert SPD ``blocks`` (B, M, M) in place over the entries :func:`triangle_entries` listed
    (``active`` of them at pivot k); ``columns``: two (B, M) float64 buffers of the pivot columns."""
    device = blocks.device
    wp.launch(first_column_kernel, dim=blocks.shape[:2], inputs=[blocks], outputs=[columns[0]], device=device)
    for k in range(blocks.shape[1]):
        if not active[k]:
            break
        wp.launch(packed_sweep_kernel, dim=int(active[k]), inputs=[blocks, entry_block, block_start, k, columns[k % 2]],
                  outputs=[columns[(k + 1) % 2]], device=device)
    if entry_block.shape[0]:
        wp.launch(packed_negate_mirror_kernel, dim=entry_block.shape[0], inputs=[blocks, entry_block, block_start],
                  device=device)


@wp.kernel
def block_product_frame_kernel(inverses: wp.array3d(dtype=wp.float64), rows: wp.array2d(dtype=wp.int32),
                         x: wp.array2d(dtype=wp.float64), y: wp.array3d(dtype=wp.float64)):
    f, b, m = wp.tid()
    acc = wp.float64(0.0)
    for n in range(rows.shape[1]):
        r = rows[b, n]
        if r >= 0:
            acc += inverses[b, m, n] * x[f, r]
    y[f, b, m] = acc


@wp.kernel
def schur_kernel(y: wp.array3d(dtype=wp.float64), frame_operator: wp.array(dtype=wp.int32),
                 offsets: wp.array(dtype=wp.int64), positions: wp.array(dtype=wp.int64),
                 schur_offsets: wp.array(dtype=wp.int64), schur: wp.array(dtype=wp.float64),
                 z: wp.array3d(dtype=wp.float64)):
    f, b, a = wp.tid()
    e = frame_operator[f] * y.shape[1] + b
    start = offsets[e]
    k = int(offsets[e + 1] - start)
    acc = wp.float64(0.0)
    if a < k:
        base = schur_offsets[e] + wp.int64(a * k)
        for c in range(k):
            acc += schur[base + wp.int64(c)] * y[f, b, int(positions[start + wp.int64(c)])]
    z[f, b, a] = acc


@wp.kernel
def correction_kernel(inverses: wp.array3d(dtype=wp.float64), y: wp.array3d(dtype=wp.float64),
                      z: wp.array3d(dtype=wp.float64), frame_operator: wp.array(dtype=wp.int32),
                      row_present: wp.array2d(dtype=wp.int32), rows: wp.array2d(dtype=wp.int32),
                      offsets: wp.array(dtype=wp.int64), positions: wp.array(dtype=wp.int64),
                      out: wp.array3d(dtype=wp.float64)):
    f, b, m = wp.tid()
    o = frame_operator[f]
    r = rows[b, m]
    value = wp.float64(0.0)
    if r >= 0:
        if row_present[o, r] != 0:
            value = y[f, b, m]
            e = o * y.shape[1] + b
            start = offsets[e]
            k = int(offsets[e + 1] - start)
            for a in range(k):
                value -= inverses[b, int(positions[start + wp.int64(a)]), m] * z[f, b, a]
    out[f, b, m] = value


def corrected_products(inverses: wp.array, rows: wp.array, frame_operator: wp.array, row_present: wp.array,
                       corrections: tuple, x: wp.array) -> wp.array:
    """``out[f, b] = y - H_:c S y_c`` with ``y = H_b x[f, rows[b]]``, over the positions c its frame's set
    changes (lost or given more variance) and zero in its rows not in the fit
    (:func:`lgi_gpu.fallback.local_fit.corrected_products`, :class:`~lgi_gpu.fallback.local_fit.BlockCorrections`).

    Parameters
    ----------
    inverses : (B, M, M) float64 ; rows : (B, M) int32, -1 padded
    frame_operator : (F,) int32 ; row_present : (S, R) int32
    corrections : (offsets (S B + 1,) int64, positions int64, schur_offsets (S B + 1,) int64, schur float64, max_changed)
        A :class:`lgi_gpu.fallback.local_fit.BlockCorrections` on the device (empty arrays padded to one
        entry) and the most positions any block changes.
    x : (F, R) float64, zero in each frame's missing rows

    Returns
    -------
    (F, B, M) float64 on the inputs' device, zero in missing and padded positions
    """
    offsets, positions, schur_offsets, schur, max_changed = corrections
    device = x.device
    shape = (x.shape[0], rows.shape[0], rows.shape[1])
    y = wp.empty(shape, dtype=wp.float64, device=device)
    if shape[0] >= FRAME_TILE:
        wp.launch(block_product_kernel, dim=(-(-shape[0] // FRAME_TILE), shape[1], shape[2]),
                  inputs=[inverses, rows, x], outputs=[y], device=device)
    else:   # a preview's frame or a few: a tile would compute FRAME_TILE
        wp.launch(block_product_frame_kernel, dim=shape, inputs=[inverses, rows, x], outputs=[y], device=device)
    z = wp.zeros((shape[0], shape[1], max(1, max_changed)), dtype=wp.float64, device=device)
    if max_changed:
        wp.launch(schur_kernel, dim=z.shape, inputs=[y, frame_operator, offsets, positions, schur_offsets, schur],
                  outputs=[z], device=device)
    out = wp.empty(shape, dtype=wp.float64, device=device)
    wp.launch(correction_kernel, dim=shape, inputs=[inverses, y, z, frame_operator, row_present, rows, offsets,
                                                    positions], outputs=[out], device=device)
    return out


@wp.kernel
def present_rows_kernel(displacement: wp.array2d(dtype=wp.float64), frame_operator: wp.array(dtype=wp.int32),
                        row_present: wp.array2d(dtype=wp.int32), x: wp.array2d(dtype=wp.float64)):
    f, i = wp.tid()
    value = wp.float64(0.0)
    if row_present[frame_operator[f], i] != 0:
        value = displacement[f, i]
    x[f, i] = value


def global_coefficients(full_global: wp.array, all_rows: wp.array, frame_operator: wp.array, row_present: wp.array,
                        corrections: tuple, displacement: wp.array) -> wp.array:
    """``beta[f]``: the global inverse of the frame's set applied to its present displacement, as the
    all-present inverse corrected (:func:`corrected_products` with one block over all rows).

    Parameters
    ----------
    full_global : (1, 3J, 3J) float64 ; all_rows : (1, 3J) int32, 0 .. 3J - 1
    frame_operator : (F,) int32 ; row_present : (S, 3J) int32
    corrections : the global :class:`lgi_gpu.fallback.local_fit.BlockCorrections`, as :func:`corrected_products`
    displacement : (F, 3J) float64

    Returns
    -------
    (F, 3J) float64 on the inputs' device, zero in missing rows
    """
    x = wp.empty(displacement.shape, dtype=wp.float64, device=displacement.device)
    wp.launch(present_rows_kernel, dim=displacement.shape, inputs=[displacement, frame_operator, row_present],
              outputs=[x], device=displacement.device)
    return corrected_products(full_global, all_rows, frame_operator, row_present, corrections, x).reshape(
        displacement.shape)


@wp.kernel
def misfit_kernel(gram: wp.array2d(dtype=wp.float64), displacement: wp.array2d(dtype=wp.float64),
                  beta: wp.array2d(dtype=wp.float64), global_prior_sq: wp.float64,
                  frame_operator: wp.array(dtype=wp.int32), row_present: wp.array2d(dtype=wp.int32),
                  misfit: wp.array2d(dtype=wp.float64)):
    f, i = wp.tid()
    value = wp.float64(0.0)
    if row_present[frame_operator[f], i] != 0:
        acc = wp.float64(0.0)
        for k in range(beta.shape[1]):
            acc += gram[i, k] * beta[f, k]
        value = displacement[f, i] - global_prior_sq * acc
    misfit[f, i] = value


def local_coefficients(gram: wp.array, full_local: wp.array, rows: wp.array, frame_operator: wp.array,
                       row_present: wp.array, corrections: tuple, displacement: wp.array, beta: wp.array,
                       global_prior: float) -> wp.array:
    """``alpha[f, j]``: bundle j's local inverse under the frame's set applied to the misfit of the
    global fit ``b - tg^2 gram beta`` on its neighbourhood (:func:`corrected_products`, one block a bundle).

    Parameters
    ----------
    gram : (3J, 3J) float64 ; full_local : (J, M, M) float64 ; rows : (J, M) int32, -1 padded
    frame_operator : (F,) int32 ; row_present : (S, 3J) int32
    corrections : the local :class:`lgi_gpu.fallback.local_fit.BlockCorrections`, as :func:`corrected_products`
    displacement, beta : (F, 3J) float64

    Returns
    -------
    (F, J, M) float64 on the inputs' device, zero in missing and padded rows
    """
    misfit = wp.empty(displacement.shape, dtype=wp.float64, device=displacement.device)
    wp.launch(misfit_kernel, dim=displacement.shape,
              inputs=[gram, displacement, beta, wp.float64(global_prior ** 2), frame_operator, row_present],
              outputs=[misfit], device=displacement.device)
    return corrected_products(full_local, rows, frame_operator, row_present, corrections, misfit)


@wp.kernel
def gather_rows_t_kernel(beta: wp.array2d(dtype=wp.float64), frames: wp.array(dtype=wp.int32),
                         out: wp.array2d(dtype=wp.float64)):
    # out[r, i] = beta[frames[i], r], the last frame repeated past the end (a tile's padding).
    r, i = wp.tid()
    out[r, i] = beta[frames[wp.min(i, frames.shape[0] - 1)], r]


@wp.kernel
def gather_blocks_t_kernel(alpha: wp.array3d(dtype=wp.float64), frames: wp.array(dtype=wp.int32),
                           out: wp.array3d(dtype=wp.float64)):
    # out[b, m, i] = alpha[frames[i], b, m], padded as gather_rows_t_kernel.
    b, m, i = wp.tid()
    out[b, m, i] = alpha[frames[wp.min(i, frames.shape[0] - 1)], b, m]


# A blend thread's share: BLEND_SHAPE[0] vertices (the global part) or stitching entries of one
# bundle (the local part) in BLEND_SHAPE[1] frames, so each coefficient it reads serves the first
# number and each cross entry the second (a thread of one vertex and 8 frames read 2.4 KB of
# coefficients per vertex and row, most of the blend's time).
BLEND_SHAPE = (4, 4)
# The per-entry patches the blend's two kernels pass on, at most (~4 entries a vertex): 256 frames of
# the ICT face are 230 MB, of a face of 148k vertices 3.6 GB, so such a face goes a few tiles at a time.
PATCH_BYTES = 1 << 30
_BLEND_KERNELS: dict = {}


def _blend_kernels(group: int, tile: int):
    """The tiled blend's two kernels for threads of ``group`` vertices or entries by ``tile`` frames."""
    key = (group, tile)
    if key in _BLEND_KERNELS:
        return _BLEND_KERNELS[key]
    values = wp.types.matrix(shape=(group, tile), dtype=wp.float64)
    members = wp.types.vector(length=group, dtype=wp.int32)
    coefficients = wp.types.vector(length=tile, dtype=wp.float64)

    @wp.kernel(module="unique")
    def local_patches_kernel(cross: wp.array2d(dtype=wp.vec3d), rows: wp.array2d(dtype=wp.int32),
                             alpha_t: wp.array3d(dtype=wp.float64), group_bundle: wp.array(dtype=wp.int32),
                             group_entries: wp.array2d(dtype=wp.int32), entry_vertex: wp.array(dtype=wp.int32),
                             stitch_weights: wp.array(dtype=wp.float64), first_tile: int,
                             patches: wp.array2d(dtype=wp.vec3d)):
        # Thread (q, t): the stitching entries of group q (one bundle's) in frames (first_tile + t) * tile ..:
        # each its weight times the bundle's local fit at the entry's vertex, into patches[entry, frame
        # - first_tile * tile].
        # Neighbouring threads take neighbouring tiles of one group: they read the same cross entries
        # (one load serves the warp) and neighbouring coefficients (alpha_t frame-last).
        q, t = wp.tid()
        b = group_bundle[q]
        first = (first_tile + t) * tile
        vertex = members()
        for g in range(group):
            vertex[g] = entry_vertex[wp.max(group_entries[q, g], wp.int32(0))]   # a padded entry computes, is not kept
        px = values()
        py = values()
        pz = values()
        for m in range(rows.shape[1]):
            r = rows[b, m]
            if r >= 0:
                a = coefficients()
                for u in range(tile):
                    a[u] = alpha_t[b, m, first + u]
                for g in range(group):
                    c = cross[r, vertex[g]]
                    for u in range(tile):
                        px[g, u] += a[u] * c[0]
                        py[g, u] += a[u] * c[1]
                        pz[g, u] += a[u] * c[2]
        for g in range(group):
            e = group_entries[q, g]
            if e >= 0:
                w = stitch_weights[e]
                for u in range(tile):
                    patches[e, t * tile + u] = w * wp.vec3d(px[g, u], py[g, u], pz[g, u])

    @wp.kernel(module="unique")
    def blend_fit_kernel(cross: wp.array2d(dtype=wp.vec3d), beta_t: wp.array2d(dtype=wp.float64), n_frames: int,
                         global_prior_sq: wp.float64, local_prior_sq: wp.float64,
                         neutral: wp.array(dtype=wp.vec3d), stitch_offsets: wp.array(dtype=wp.int32),
                         first_tile: int, patches: wp.array2d(dtype=wp.vec3d), out: wp.array2d(dtype=wp.vec3d)):
        # Thread (q, t): vertices q * group .. in frames (first_tile + t) * tile ..: the global fit,
        # plus the vertex's patches in stitching order, on the neutral. Neighbouring threads: as
        # local_patches_kernel.
        q, t = wp.tid()
        first = (first_tile + t) * tile
        n_vertices = neutral.shape[0]
        gx = values()
        gy = values()
        gz = values()
        for r in range(beta_t.shape[0]):
            a = coefficients()
            for u in range(tile):
                a[u] = beta_t[r, first + u]
            for g in range(group):
                c = cross[r, wp.min(q * group + g, n_vertices - 1)]   # past the end: computed, not kept
                for u in range(tile):
                    gx[g, u] += a[u] * c[0]
                    gy[g, u] += a[u] * c[1]
                    gz[g, u] += a[u] * c[2]
        for g in range(group):
            v = q * group + g
            if v < n_vertices:
                for u in range(tile):
                    i = first + u
                    if i < n_frames:
                        local = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
                        for e in range(stitch_offsets[v], stitch_offsets[v + 1]):
                            local += patches[e, t * tile + u]
                        out[i, v] = neutral[v] + global_prior_sq * wp.vec3d(gx[g, u], gy[g, u], gz[g, u]) \
                            + local_prior_sq * local

    _BLEND_KERNELS[key] = (local_patches_kernel, blend_fit_kernel)
    return _BLEND_KERNELS[key]


def stitch_groups(stitch_offsets: np.ndarray, stitch_bundles: np.ndarray, n_bundles: int,
                  group: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A stitching's entries (CSR over vertices) in groups of up to ``group`` of one bundle, for the
    tiled blend's local part.

    Parameters
    ----------
    stitch_offsets : (V + 1,) int ; stitch_bundles : (W,) int
    n_bundles, group : int

    Returns
    -------
    group_bundle : (Q,) int32
    group_entries : (Q, group) int32
        Each group's entries (indices into the CSR), -1 past a bundle's last.
    entry_vertex : (W,) int32
    """
    stitch_bundles = np.asarray(stitch_bundles, dtype=np.int64)
    order = np.argsort(stitch_bundles, kind="stable")
    counts = np.bincount(stitch_bundles, minlength=n_bundles)
    rank = np.arange(order.size) - np.concatenate([[0], np.cumsum(counts)])[stitch_bundles[order]]
    groups = -(-counts // group)
    first_group = np.concatenate([[0], np.cumsum(groups)])
    group_entries = np.full((first_group[-1], group), -1, dtype=np.int32)
    group_entries[first_group[stitch_bundles[order]] + rank // group, rank % group] = order
    group_bundle = np.repeat(np.arange(n_bundles), groups).astype(np.int32)
    entry_vertex = np.repeat(np.arange(len(stitch_offsets) - 1), np.diff(stitch_offsets)).astype(np.int32)
    return group_bundle, group_entries, entry_vertex


@wp.kernel
def blend_fit_frame_kernel(cross: wp.array2d(dtype=wp.vec3d), rows: wp.array2d(dtype=wp.int32),
                     beta: wp.array2d(dtype=wp.float64), alpha: wp.array3d(dtype=wp.float64),
                     frames: wp.array(dtype=wp.int32), global_prior_sq: wp.float64, local_prior_sq: wp.float64,
                     neutral: wp.array(dtype=wp.vec3d), stitch_offsets: wp.array(dtype=wp.int32),
                     stitch_bundles: wp.array(dtype=wp.int32), stitch_weights: wp.array(dtype=wp.float64),
                     out: wp.array2d(dtype=wp.vec3d)):
    i, v = wp.tid()
    f = frames[i]
    glob = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
    for r in range(beta.shape[1]):
        glob += beta[f, r] * cross[r, v]
    local = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
    for e in range(stitch_offsets[v], stitch_offsets[v + 1]):
        b = stitch_bundles[e]
        patch = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
        for m in range(rows.shape[1]):
            r = rows[b, m]
            if r >= 0:
                patch += alpha[f, b, m] * cross[r, v]
        local += stitch_weights[e] * patch
    out[i, v] = neutral[v] + global_prior_sq * glob + local_prior_sq * local


def blend_fit(cross: wp.array, rows: wp.array, beta: wp.array, alpha: wp.array, frames: wp.array,
              global_prior: float, local_prior: float, neutral: wp.array, stitch_offsets: wp.array,
              stitch_bundles: wp.array, stitch_weights: wp.array, groups: tuple | None = None) -> wp.array:
    """The stitched dense meshes of the listed frames (those of one stitching).

    Parameters
    ----------
    cross : (3J, V) vec3d
        The oracle's ``cross`` transposed, so neighbouring threads (vertices) read neighbouring memory.
    rows : (J, M) int32 ; beta : (F, 3J) float64 ; alpha : (F, J, M) float64
    frames : (n,) int32
        Rows of beta and alpha to blend (the coefficients stay where the fit stages left them).
    neutral : (V,) vec3d
    stitch_offsets : (V + 1,) int32 ; stitch_bundles : (W,) int32 ; stitch_weights : (W,) float64
    groups : (group_bundle, group_entries, entry_vertex) on the device
        :func:`stitch_groups` of this stitching for ``BLEND_SHAPE[0]``; needed from FRAME_TILE frames on.

    Returns
    -------
    (n, V) vec3d on the inputs' device
    """
    device = beta.device
    out = wp.empty((frames.shape[0], neutral.shape[0]), dtype=wp.vec3d, device=device)
    if frames.shape[0] == 0:
        return out
    n_frames = frames.shape[0]
    priors = [wp.float64(global_prior ** 2), wp.float64(local_prior ** 2)]
    if n_frames < FRAME_TILE:   # a preview's frame or a few: a tile would compute frames not asked for
        wp.launch(blend_fit_frame_kernel, dim=(n_frames, neutral.shape[0]),
                  inputs=[cross, rows, beta, alpha, frames, *priors, neutral, stitch_offsets, stitch_bundles,
                          stitch_weights], outputs=[out], device=device)
        return out
    if groups is None:
        raise ValueError(f"blend_fit of {n_frames} frames needs the stitching's groups (stitch_groups)")
    group, tile = BLEND_SHAPE
    local_patches, blend_kernel = _blend_kernels(group, tile)
    group_bundle, group_entries, entry_vertex = groups
    n_tiles = -(-n_frames // tile)
    beta_t = wp.empty((beta.shape[1], n_tiles * tile), dtype=wp.float64, device=device)
    alpha_t = wp.empty((alpha.shape[1], alpha.shape[2], n_tiles * tile), dtype=wp.float64, device=device)
    wp.launch(gather_rows_t_kernel, dim=beta_t.shape, inputs=[beta, frames], outputs=[beta_t], device=device)
    wp.launch(gather_blocks_t_kernel, dim=alpha_t.shape, inputs=[alpha, frames], outputs=[alpha_t], device=device)
    # The patches of as many tiles at a time as PATCH_BYTES hold (every tile at once on the ICT face).
    step = max(1, min(n_tiles, PATCH_BYTES // max(1, 24 * tile * stitch_bundles.shape[0])))
    patches = wp.empty((stitch_bundles.shape[0], step * tile), dtype=wp.vec3d, device=device)
    for first_tile in range(0, n_tiles, step):
        tiles = min(step, n_tiles - first_tile)
        if group_bundle.shape[0]:
            wp.launch(local_patches, dim=(group_bundle.shape[0], tiles),
                      inputs=[cross, rows, alpha_t, group_bundle, group_entries, entry_vertex, stitch_weights,
                              first_tile], outputs=[patches], device=device)
        wp.launch(blend_kernel, dim=(-(-neutral.shape[0] // group), tiles),
                  inputs=[cross, beta_t, n_frames, *priors, neutral, stitch_offsets, first_tile, patches],
                  outputs=[out], device=device)
    return out


@wp.kernel
def bundle_residual_kernel(meshes: wp.array2d(dtype=wp.vec3d), triangles: wp.array2d(dtype=wp.int32),
                           barycentric: wp.array2d(dtype=wp.float64), markers: wp.array2d(dtype=wp.vec3d),
                           as_float32: int, out: wp.array2d(dtype=wp.vec3d)):
    i, j = wp.tid()
    marker = markers[i, j]
    if wp.isnan(marker[0]) or wp.isnan(marker[1]) or wp.isnan(marker[2]):
        out[i, j] = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
        return
    point = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
    for k in range(3):
        vertex = meshes[i, triangles[j, k]]
        if as_float32 != 0:   # the vertex as the result holds it (to_float32_kernel's rounding)
            vertex = wp.vec3d(wp.vec3f(vertex))
        point += barycentric[j, k] * vertex
    out[i, j] = marker - point


def bundle_residual(meshes: wp.array, triangles: wp.array, barycentric: wp.array, markers: wp.array,
                    as_float32: bool) -> wp.array:
    """:func:`lgi_gpu.fallback.local_fit.bundle_residual` on the device, before the meshes come down.

    Parameters
    ----------
    meshes : (n, V) vec3d
    triangles : (J, 3) int32 ; barycentric : (J, 3) float64
    markers : (n, J) vec3d, NaN where missing
    as_float32 : bool
        Measure on the vertices rounded to float32, as :func:`to_float32` brings them down.

    Returns
    -------
    (n, J) vec3d, zero where the marker is missing
    """
    out = wp.empty(markers.shape, dtype=wp.vec3d, device=meshes.device)
    if markers.size:
        wp.launch(bundle_residual_kernel, dim=markers.shape,
                  inputs=[meshes, triangles, barycentric, markers, int(bool(as_float32))], outputs=[out],
                  device=meshes.device)
    return out


@wp.kernel
def to_float32_kernel(meshes: wp.array2d(dtype=wp.vec3d), out: wp.array2d(dtype=wp.vec3f)):
    i, v = wp.tid()
    out[i, v] = wp.vec3f(meshes[i, v])


def to_float32(meshes: wp.array) -> wp.array:
    """(n, V) vec3d meshes rounded to vec3f on their device (the solve's result dtype on Warp: half
    the bytes to bring down)."""
    out = wp.empty(meshes.shape, dtype=wp.vec3f, device=meshes.device)
    if meshes.size:
        wp.launch(to_float32_kernel, dim=meshes.shape, inputs=[meshes], outputs=[out], device=meshes.device)
    return out
