"""The neighbourhood fit: the default solve's stages in NumPy, float64 (the oracle of
:mod:`lgi_gpu.kernels.local_fit`).

The paper gives each bundle four dataset shapes that reproduce its own marker. Between markers
that predicts the surface worse than a fit constrained by all markers, so here each bundle's local
geometry is a combination of *all* dataset shapes fitted to its own marker and its neighbours'
markers, pulled toward a global fit and weighted by the markers' noise. With ``b`` the marker
displacements from the neutral bundle positions (3J,), ``A`` (3J, K) the bundles' displacements on
the K dataset shapes and ``R`` the noise covariance (per bundle and axis; diagonal, unless the
temporal filter says how the smoothed markers' errors co-vary)::

    global     w_g = tg^2 A^T beta,                 beta    = (tg^2 A A^T + R)^-1 b
    local      w_j = w_g + tl^2 A_Nj^T alpha_j,     alpha_j = (tl^2 A_Nj A_Nj^T + R_Nj)^-1 (b_Nj - A_Nj w_g)
    dense      x_v = n_v + S_v sum_j nn(v, j) w_j

``N_j`` is bundle j with its stitching neighbours out to ``rings`` rings, ``nn(v, j)`` the
natural-neighbour stitching weights, ``S_v`` (3, K) vertex v's rows of the shapes. Each w is the
most probable weight vector under a Gaussian prior (global weights of standard deviation ``tg``,
a bundle's deviation from them of ``tl``) given markers with noise R: the prior is what bounds
the combination, as the tet's convex weights do in the paper. The paper's tet is the special case
of one marker and four shapes.

Only the markers' Gram matrix ``A A^T`` and the cross matrix ``S A^T`` (3V, 3J) are needed per
frame, so the per-frame cost does not grow with the number of shapes. The inverses depend only
on which markers are in the fit and their variance: :func:`fit_operators` computes them once with
every marker present, and :func:`downdates` what each set changes (missing markers, filled ones
of more variance), as corrections of the size of what changed.

Stages, in order (``lgi_gpu.core.pipeline.solve`` calls them, or their kernel twins):

1. :func:`fit_operators`       the all-present global and local inverses (once per noise level; on a
                               GPU the local blocks are inverted there, :mod:`lgi_gpu.kernels.local_fit`)
   :func:`downdates`           per set of present markers, their corrections (host, small; their
                               small inverses where the all-present ones are)
2. :func:`global_coefficients` beta per frame
3. :func:`local_coefficients`  alpha per frame and bundle, from the misfit of the global fit
4. :func:`blend_fit`           the stitched dense meshes

Precision: every array float64. ``beta`` and ``alpha`` are dual coefficients that cancel in the
blend (with clean markers they scale like 1 / noise), which is why the kernels are float64 too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from threadpoolctl import threadpool_limits

from lgi_gpu.core.model import missing_markers

__all__ = [
    "FitModel",
    "fit_model",
    "neighbourhoods",
    "noise_matrix",
    "global_operator",
    "fit_operators",
    "BlockCorrections",
    "changed_block_inverses",
    "block_corrections",
    "corrected_products",
    "Downdates",
    "downdates",
    "global_coefficients",
    "local_coefficients",
    "blend_fit",
    "bundle_residual",
    "bundle_rows",
]


def neighbourhoods(neighbour_offsets: np.ndarray, neighbours: np.ndarray, n_bundles: int, rings: int) -> list:
    """Each bundle with its stitching neighbours out to ``rings`` rings.

    Parameters
    ----------
    neighbour_offsets : (J + 1,) int array ; neighbours : (E,) int array
        The index's patch-overlap neighbours (CSR).
    rings : int
        0 is the bundle alone, 1 adds its neighbours, 2 their neighbours too.

    Returns
    -------
    list of J sorted (n_j,) int64 arrays, each holding its own bundle
    """
    ring1 = [np.concatenate([[j], neighbours[neighbour_offsets[j]:neighbour_offsets[j + 1]]]) for j in range(n_bundles)]
    out = []
    for j in range(n_bundles):
        members = np.array([j])
        for _ in range(rings):
            members = np.unique(np.concatenate([ring1[i] for i in members]))
        out.append(np.unique(members).astype(np.int64))
    return out


def bundle_rows(bundles: np.ndarray) -> np.ndarray:
    """(3n,) int64: the rows (x, y, z of each) of ``bundles`` in a (3J,) marker vector."""
    bundles = np.asarray(bundles, dtype=np.int64)
    return (3 * bundles[:, None] + np.arange(3)[None]).ravel()


@dataclass(frozen=True, eq=False)
class FitModel:
    """What the fit needs of an index, derived once.

    Attributes
    ----------
    rest : (J, 3) float64
        Bundle positions on the neutral.
    gram : (3J, 3J) float64
        ``A A^T``: how the bundles' displacements co-vary over the dataset shapes.
    cross : (V, 3, 3J) float64
        ``S A^T``: how each vertex's displacement co-varies with each bundle's.
    rows : (J, M) int64
        Rows of each bundle's neighbourhood in the (3J,) marker vector, padded with -1.
    """

    rest: np.ndarray
    gram: np.ndarray
    cross: np.ndarray
    rows: np.ndarray

    @property
    def n_bundles(self) -> int:
        return int(self.rest.shape[0])


def fit_model(bundle_points: np.ndarray, shapes: np.ndarray, neighbour_offsets: np.ndarray,
              neighbours: np.ndarray, rings: int) -> FitModel:
    """Derive the fit's matrices from an index's arrays.

    Parameters
    ----------
    bundle_points : (S + 1, J, 3) float array
        Every bundle on every shape, row 0 the neutral (``LgiIndex.bundle_points``).
    shapes : (S + 1, V, 3) float array
        Displacements, row 0 zero (``LgiIndex.shapes``).
    neighbour_offsets, neighbours : the index's neighbour CSR
    rings : int
        Neighbourhood size (:func:`neighbourhoods`).
    """
    points = np.asarray(bundle_points, dtype=np.float64)
    rest = points[0]
    n_bundles = rest.shape[0]
    design = (points[1:] - rest[None]).reshape(points.shape[0] - 1, 3 * n_bundles).T  # A: (3J, K)
    displacements = np.asarray(shapes, dtype=np.float64)[1:]                          # (K, V, 3)
    n_vertices = displacements.shape[1]
    cross = (displacements.reshape(displacements.shape[0], 3 * n_vertices).T @ design.T).reshape(n_vertices, 3, -1)
    members = neighbourhoods(neighbour_offsets, neighbours, n_bundles, rings)
    width = 3 * max(m.size for m in members)
    rows = np.full((n_bundles, width), -1, dtype=np.int64)
    for j, m in enumerate(members):
        r = bundle_rows(m)
        rows[j, :r.size] = r
    return FitModel(rest=rest, gram=design @ design.T, cross=cross, rows=rows)


def noise_matrix(variance: np.ndarray, covariance: np.ndarray | None = None) -> np.ndarray:
    """(3J, 3J) float64 R: ``variance`` (J, 3) on the diagonal, ``covariance``'s terms off it (zero
    without one); see :func:`fit_operators`."""
    noise = np.asarray(variance, dtype=np.float64).ravel()
    if covariance is None:
        return np.diag(noise)
    matrix = np.array(covariance, dtype=np.float64).reshape(noise.size, noise.size)
    matrix[np.diag_indices(noise.size)] = noise
    return matrix


def global_operator(model: FitModel, row_present: np.ndarray, noise_covariance: np.ndarray,
                    global_prior: float) -> np.ndarray:
    """(3J, 3J) float64 ``(tg^2 A_p A_p^T + R_p)^-1`` over the present rows (``row_present`` (3J,)
    bool), zero in the others: :func:`fit_operators`' global inverse."""
    n_rows = row_present.size
    p = np.flatnonzero(row_present)
    global_inverse = np.zeros((n_rows, n_rows))
    if p.size:
        block = global_prior ** 2 * model.gram[np.ix_(p, p)] + noise_covariance[np.ix_(p, p)]
        global_inverse[np.ix_(p, p)] = np.linalg.inv(block)
    return global_inverse


def fit_operators(model: FitModel, present: np.ndarray, variance: np.ndarray, global_prior: float,
                  local_prior: float, covariance: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The global and local inverses for one set of present markers.

    Parameters
    ----------
    model : FitModel
    present : (J,) bool
    variance : (J, 3) float array
        Noise variance of each bundle's coordinates (dataset units squared), > 0: R's diagonal.
    global_prior, local_prior : float
        ``tg`` and ``tl`` of the module docstring (shape-weight standard deviations).
    covariance : (3J, 3J) float array, optional
        How the noise co-varies between coordinates (``FilteredMarkers.covariance``, rows x, y, z of
        each bundle): R's terms off the diagonal. Its diagonal is not read. None: R is diagonal.

    Returns
    -------
    global_inverse : (3J, 3J) float64
        ``(tg^2 A_p A_p^T + R_p)^-1`` over the present rows, zero in missing rows and columns.
    local_inverse : (J, M, M) float64
        Per bundle, ``(tl^2 A_Nj A_Nj^T + R_Nj)^-1`` over the present rows of its neighbourhood
        (ordered as ``model.rows[j]``), zero in missing and padded rows and columns.
    """
    noise_covariance = noise_matrix(variance, covariance)
    row_present = np.repeat(np.asarray(present, dtype=bool), 3)
    global_inverse = global_operator(model, row_present, noise_covariance, global_prior)

    # Local blocks, bundle by bundle over the positions of its neighbourhood that are present: the
    # neighbourhoods differ in size (90-198 rows on the ICT face), and inverting each at its own
    # size costs a third of inverting all at the widest.
    rows = model.rows
    local_inverse = np.zeros((model.n_bundles, rows.shape[1], rows.shape[1]))
    for j in range(model.n_bundles):
        positions = np.flatnonzero((rows[j] >= 0) & row_present[np.maximum(rows[j], 0)])
        r = rows[j, positions]
        if r.size:
            block = local_prior ** 2 * model.gram[np.ix_(r, r)] + noise_covariance[np.ix_(r, r)]
            local_inverse[j][np.ix_(positions, positions)] = np.linalg.inv(block)
    return global_inverse, local_inverse


@dataclass(frozen=True, eq=False)
class BlockCorrections:
    """What S sets of present markers change in B all-present inverse blocks, as low-rank corrections.

    Block b covers the marker rows ``rows[b]``. A set changes some of its positions c: a missing
    marker's rows are lost (their variance becomes infinite), a marker filled in by the temporal
    filter keeps its rows with more variance ``d`` (the filter's estimate inside an occlusion gap).
    With H the block's all-present inverse, Woodbury gives the set's inverse as
    ``H - H_:c S H_c:`` with ``S = inv(diag(1 / d) + H_cc)`` (``1 / d = 0`` for a lost row, which
    is the Schur complement over the kept rows). Applied to a vector x that is ``y - H_:c S y_c``
    with ``y = H x`` (H is symmetric; its rows are read, being contiguous), so only S, of the size
    of what changed, is kept: no new inverse of the whole and no copy of it (a set's J local blocks
    would be J M^2 floats, ~47 MB on the ICT face). The result in a lost row is zero up to rounding
    and is set to zero by the caller.

    Flat arrays with offsets (CSR-like), as the kernels read them: for set s and block b (entry
    ``e = s * B + b``) the changed positions are ``positions[offsets[e]:offsets[e + 1]]`` (k of them,
    ascending) and their S the k x k row-major ``schur[schur_offsets[e]:schur_offsets[e + 1]]``; a
    block the set leaves as it is has none.

    Attributes
    ----------
    n_blocks : int
    offsets, schur_offsets : (S B + 1,) int64
    positions : (L,) int64
    schur : (sum of k^2,) float64, or a backend's vector left on its device with the inverses it came
        from (:func:`changed_block_inverses`; ``np.asarray`` and indexing bring it to the host)
    """

    n_blocks: int
    offsets: np.ndarray
    positions: np.ndarray
    schur_offsets: np.ndarray
    schur: np.ndarray

    def part(self, s: int, b: int) -> tuple[np.ndarray, np.ndarray]:
        """Block b's changed positions (k,) under set s and their S (k, k)."""
        e = s * self.n_blocks + b
        positions = self.positions[self.offsets[e]:self.offsets[e + 1]]
        schur = self.schur[self.schur_offsets[e]:self.schur_offsets[e + 1]]
        return positions, schur.reshape(positions.size, positions.size)

    @property
    def max_changed(self) -> int:
        """The most positions any block of any set changes (0 when none)."""
        return int(np.diff(self.offsets).max(initial=0))


def block_corrections(inverses: np.ndarray, rows: np.ndarray, row_present: np.ndarray,
                      row_added_variance: np.ndarray | None = None) -> BlockCorrections:
    """The :class:`BlockCorrections` of all-present inverse blocks for sets of present rows.

    Parameters
    ----------
    inverses : (B, M, M) float array, or device-resident blocks (:func:`changed_block_inverses`)
        The all-present inverse of each block; only the entries of changed positions are read.
    rows : (B, M) int array
        The marker rows of each block's positions, -1 for padding.
    row_present : (S, R) bool
        Each set's rows in the fit.
    row_added_variance : (S, R) float array, optional
        Variance each set adds to its present rows (>= 0; 0 leaves a row as it is). Default none.
    """
    row_present = np.asarray(row_present, dtype=bool)
    n_sets, n_rows = row_present.shape
    n_blocks = rows.shape[0]
    added = np.zeros(row_present.shape) if row_added_variance is None else np.asarray(row_added_variance, np.float64)
    # Per set, the rows it changes, and 1 / d for each (0 for a lost row).
    set_of, changed_row = np.nonzero(~row_present | (added > 0))
    release = np.where(row_present[set_of, changed_row], 1.0 / np.where(added > 0, added, 1.0)[set_of, changed_row],
                       0.0)
    # Every (block, position) a row sits at, grouped by row, so each changed row expands to its blocks.
    block_of, position_of = np.nonzero(rows >= 0)
    by_row = np.argsort(rows[block_of, position_of], kind="stable")
    block_of, position_of = block_of[by_row], position_of[by_row]
    row_start = np.searchsorted(rows[block_of, position_of], np.arange(n_rows + 1))
    repeats = np.diff(row_start)[changed_row]
    first = np.repeat(np.cumsum(repeats) - repeats, repeats)
    sites = np.repeat(row_start[changed_row], repeats) + np.arange(repeats.sum()) - first
    entry = np.repeat(set_of, repeats) * n_blocks + block_of[sites]
    position = position_of[sites]
    release = np.repeat(release, repeats)
    # By entry, then position (each pair once). A set's entries come as one ascending run per changed
    # row: the stable sort (a merge of runs) takes ~a third of the default's time here.
    order = np.argsort(entry * rows.shape[1] + position, kind="stable")
    entry, positions, release = entry[order], position[order].astype(np.int64), release[order]

    counts = np.bincount(entry, minlength=n_sets * n_blocks)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    schur_offsets = np.concatenate([[0], np.cumsum(counts ** 2)]).astype(np.int64)
    # Every changed block in one call: their positions are the whole of ``positions`` (a block that
    # changed nothing has none), so their S in entry order are the whole of ``schur``.
    changed = np.flatnonzero(counts)
    schur = (changed_block_inverses(inverses, changed % n_blocks, positions, release,
                                    np.append(offsets[changed], offsets[-1])) if changed.size
             else np.zeros(0))   # nothing changed: no call (a device's would wait for its queue)
    return BlockCorrections(n_blocks, offsets, positions, schur_offsets, schur)


def changed_block_inverses(inverses, blocks: np.ndarray, positions: np.ndarray, release: np.ndarray,
                           offsets: np.ndarray) -> np.ndarray:
    """The S of :class:`BlockCorrections`, ``inv(H[c, c] + diag(release[s]))`` with H
    ``inverses[blocks[i]]`` and c ``positions[s]``, s the slice ``offsets[i]:offsets[i + 1]`` (k of
    them, k >= 1), each k x k row-major, one after the other: (sum of k^2,) float64.

    Parameters
    ----------
    inverses : (B, M, M) float array, or a backend's device-resident blocks with a
        ``changed_block_inverses`` method doing the same where they are (S then stays there, as
        a vector ``np.asarray`` brings down)
    blocks : (n,) int
    positions : (L,) int ; release : (L,) float
        Each block's changed positions, ascending, and their ``1 / d`` (0: a lost row), one block
        after the other
    offsets : (n + 1,) int, ascending
    """
    if hasattr(inverses, "changed_block_inverses"):
        return inverses.changed_block_inverses(blocks, positions, release, offsets)
    inverses, offsets = np.asarray(inverses), np.asarray(offsets, dtype=np.int64)
    sizes = np.diff(offsets)
    starts = np.concatenate([[0], np.cumsum(sizes ** 2)]).astype(np.int64)
    out = np.empty(starts[-1])
    for k in np.unique(sizes):   # blocks that changed as many positions are inverted as one stack
        same = np.flatnonzero(sizes == k)
        at = offsets[same][:, None] + np.arange(k)                                             # (n_k, k)
        c = np.asarray(positions)[at]
        block = inverses[np.asarray(blocks)[same, None, None], c[:, :, None], c[:, None, :]]
        block[:, np.arange(k), np.arange(k)] += np.asarray(release)[at]
        out[starts[same][:, None] + np.arange(k * k)] = np.linalg.inv(block).reshape(-1, k * k)
    return out


@dataclass(frozen=True, eq=False)
class Downdates:
    """What S sets of present markers change in the fit's all-present inverses.

    Attributes
    ----------
    row_present : (S, 3J) bool
        Each set's rows in the fit (measured or filled markers).
    global_ : BlockCorrections
        Of the global inverse, one block over all 3J rows.
    local : BlockCorrections
        Of the J local inverses, each over its neighbourhood's rows (``model.rows``).
    """

    row_present: np.ndarray
    global_: BlockCorrections
    local: BlockCorrections


def downdates(model: FitModel, masks: np.ndarray, full_global: np.ndarray, full_local: np.ndarray,
              added_variance: np.ndarray | None = None) -> Downdates:
    """The low-rank corrections (:class:`Downdates`) of sets of present markers.

    Parameters
    ----------
    model : FitModel
    masks : (S, J) bool
        Sets of markers in the fit.
    full_global : (3J, 3J) float array ; full_local : (J, M, M) float array
        :func:`fit_operators` with every marker present (the same variance and priors as the solve),
        or a backend's device-resident blocks (:func:`changed_block_inverses`; the global one as
        (1, 3J, 3J)).
    added_variance : (S, J, 3) float array, optional
        Variance each set adds to its markers' coordinates (>= 0, dataset units squared): a filled
        marker's is its estimate's variance beyond a measured one's. Default none.

    Returns
    -------
    Downdates
        Its coefficients equal those of :func:`fit_operators` for each set, with the variance
        ``variance + added_variance``, up to rounding (tested).
    """
    row_present = np.repeat(np.atleast_2d(np.asarray(masks, dtype=bool)), 3, axis=1)
    added = None if added_variance is None else np.asarray(added_variance, np.float64).reshape(row_present.shape)
    all_rows = np.arange(row_present.shape[1])[None]
    # The global inverse as a stack of one block over every row (a backend's device-resident one is kept so).
    global_block = full_global if hasattr(full_global, "changed_block_inverses") else np.asarray(full_global)[None]
    return Downdates(row_present, block_corrections(global_block, all_rows, row_present, added),
                     block_corrections(full_local, model.rows, row_present, added))


CORRECTION_CHUNK = 4096  # (frame, block) pairs corrected per batched product: bounds the gathered rows


def corrected_products(inverses: np.ndarray, corrections: BlockCorrections, operator: np.ndarray,
                       y: np.ndarray) -> np.ndarray:
    """``y`` (F, B, M), each frame's all-present products ``H_b x_b``, corrected in place to the
    products with its set's inverses (:class:`BlockCorrections`); ``inverses`` (B, M, M) are the
    all-present H_b. Lost rows come out zero only up to rounding (the callers zero them)."""
    n_blocks = corrections.n_blocks
    entries = np.asarray(operator)[:, None] * n_blocks + np.arange(n_blocks)                  # (F, B)
    counts = corrections.offsets[entries + 1] - corrections.offsets[entries]
    for k in np.unique(counts[counts > 0]):
        frames, blocks = np.nonzero(counts == k)
        for part in range(0, frames.size, CORRECTION_CHUNK):
            f, b = frames[part:part + CORRECTION_CHUNK], blocks[part:part + CORRECTION_CHUNK]
            e = entries[f, b]
            changed = corrections.positions[corrections.offsets[e][:, None] + np.arange(k)]          # (n, k)
            schur = corrections.schur[corrections.schur_offsets[e][:, None] + np.arange(k * k)].reshape(-1, k, k)
            z = np.einsum("nab,nb->na", schur, y[f[:, None], b[:, None], changed])
            y[f, b] -= np.einsum("nam,na->nm", inverses[b[:, None], changed], z)   # H_b[c, :] = H_b[:, c]^T
    return y


def global_coefficients(full_global: np.ndarray, corrections: Downdates, operator: np.ndarray,
                        displacement: np.ndarray) -> np.ndarray:
    """Stage 2: ``beta`` of every frame: its set's inverse over the present rows applied to its
    displacement, the all-present inverse corrected for what is missing or filled (:class:`Downdates`).

    Parameters
    ----------
    full_global : (3J, 3J) float array
        The all-present global inverse H (:func:`fit_operators`).
    corrections : Downdates
        Of the S sets of present markers.
    operator : (F,) int array
        Which set each frame has.
    displacement : (F, 3J) float array
        Markers minus the neutral bundle positions (missing rows are not read).

    Returns
    -------
    (F, 3J) float64, zero in missing rows
    """
    present = corrections.row_present[operator]
    y = np.where(present, displacement, 0.0) @ full_global.T
    beta = corrected_products(full_global[None], corrections.global_, operator, y[:, None, :])[:, 0]
    return np.where(present, beta, 0.0)


def local_coefficients(model: FitModel, full_local: np.ndarray, corrections: Downdates, operator: np.ndarray,
                       displacement: np.ndarray, beta: np.ndarray, global_prior: float) -> np.ndarray:
    """Stage 3: ``alpha`` of every frame and bundle, from what the global fit leaves unexplained.

    Parameters
    ----------
    model : FitModel
    full_local : (J, M, M) float array
        The all-present local inverses (:func:`fit_operators`).
    corrections : Downdates
        Of the S sets of present markers.
    operator : (F,) int array ; displacement : (F, 3J) float array ; beta : (F, 3J) float array

    Returns
    -------
    (F, J, M) float64, zero in missing and padded rows
    """
    present = corrections.row_present[operator]
    misfit = np.where(present, displacement - global_prior ** 2 * beta @ model.gram, 0.0)  # b - A w_g, (F, 3J)
    padded = np.concatenate([misfit, np.zeros((misfit.shape[0], 1))], axis=1)
    local_rows = np.where(model.rows >= 0, model.rows, -1)
    alpha = corrected_products(full_local, corrections.local, operator,
                               _block_products(full_local, padded[:, local_rows]))
    in_fit = np.concatenate([present, np.zeros((present.shape[0], 1), dtype=bool)], axis=1)[:, local_rows]
    return np.where(in_fit, alpha, 0.0)


def _block_products(blocks: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """(F, J, M): ``blocks[j] @ vectors[f, j]`` for blocks (J, M, M) and vectors (F, J, M), as one
    batched matrix product with the frames as columns (a few times faster than the einsum)."""
    return np.matmul(blocks, vectors.transpose(1, 2, 0)).transpose(2, 0, 1)


# From this many frames on, blend_fit goes bundle by bundle (each bundle's cross rows gathered once
# for all frames, ~0.1 s on the ICT face) instead of frame by frame (~35 ms a frame).
BUNDLE_BLEND_MIN_FRAMES = 8


def blend_fit(model: FitModel, beta: np.ndarray, alpha: np.ndarray, global_prior: float, local_prior: float,
              neutral: np.ndarray, stitch_offsets: np.ndarray, stitch_bundles: np.ndarray,
              stitch_weights: np.ndarray) -> np.ndarray:
    """Stage 4: ``x_v = n_v + cross_v (tg^2 beta + tl^2 sum_j nn(v, j) alpha_j)``, every frame.

    Parameters
    ----------
    model : FitModel
    beta : (F, 3J) float array ; alpha : (F, J, M) float array
    neutral : (V, 3) float array
    stitch_offsets : (V + 1,) int array ; stitch_bundles : (W,) int array ; stitch_weights : (W,) float array
        Natural-neighbour weights over the frames' present markers (CSR over vertices).

    Returns
    -------
    (F, V, 3) float64
    """
    stitch_weights = np.asarray(stitch_weights, dtype=np.float64)
    if beta.shape[0] < BUNDLE_BLEND_MIN_FRAMES:
        return _blend_frame_by_frame(model, beta, alpha, global_prior, local_prior, neutral, stitch_offsets,
                                     stitch_bundles, stitch_weights)
    # One BLAS thread: the rounding of these large products would otherwise depend on how many
    # threads BLAS splits them over, and a take would not give the same bits in a batch worker as in
    # the shell.
    with threadpool_limits(limits=1, user_api="blas"):
        return _blend_bundle_by_bundle(model, beta, alpha, global_prior, local_prior, neutral, stitch_offsets,
                                       stitch_bundles, stitch_weights)


def _blend_bundle_by_bundle(model, beta, alpha, global_prior, local_prior, neutral, stitch_offsets, stitch_bundles,
                            stitch_weights) -> np.ndarray:
    """:func:`blend_fit` for many frames: the global part of every vertex and frame in one product,
    then each bundle's local fit on the vertices stitched to it, from its neighbourhood's cross rows
    (one product over all frames)."""
    n_frames, n_rows = beta.shape
    n_vertices = model.cross.shape[0]
    # Accumulated vertex-major, (V, 3, F): each bundle adds to whole rows of its vertices.
    dense = (model.cross.reshape(3 * n_vertices, n_rows) @ (global_prior ** 2 * beta.T)).reshape(n_vertices, 3, -1)
    stitch_bundles = np.asarray(stitch_bundles)
    vertex_of = np.repeat(np.arange(n_vertices), np.diff(stitch_offsets))
    by_bundle = np.argsort(stitch_bundles, kind="stable")
    bounds = np.searchsorted(stitch_bundles[by_bundle], np.arange(model.n_bundles + 1))
    for j in range(model.n_bundles):
        pairs = by_bundle[bounds[j]:bounds[j + 1]]
        if not pairs.size:
            continue
        vertices = vertex_of[pairs]                                  # each once: the CSR has a pair per vertex
        valid = np.flatnonzero(model.rows[j] >= 0)
        block = model.cross[np.ix_(vertices, np.arange(3), model.rows[j, valid])]        # (n, 3, m)
        local = (block.reshape(-1, valid.size) @ alpha[:, j, valid].T).reshape(vertices.size, 3, n_frames)
        dense[vertices] += (local_prior ** 2 * stitch_weights[pairs])[:, None, None] * local
    return dense.transpose(2, 0, 1) + neutral[None]


def _blend_frame_by_frame(model, beta, alpha, global_prior, local_prior, neutral, stitch_offsets, stitch_bundles,
                          stitch_weights) -> np.ndarray:
    """:func:`blend_fit` for a few frames: per vertex one coefficient vector over the 3J marker rows
    (the global beta plus its bundles' alphas, each scattered to its neighbourhood's rows and
    weighted by the stitching), then one dot product with its row of the cross matrix."""
    n_frames, n_rows = beta.shape
    n_vertices = model.cross.shape[0]
    stitch = sp.csr_matrix((stitch_weights, stitch_bundles, stitch_offsets), shape=(n_vertices, model.n_bundles))
    valid = model.rows >= 0
    bundle_of_row = np.repeat(np.arange(model.n_bundles), valid.sum(axis=1))
    dense = np.empty((n_frames, n_vertices, 3))
    for f in range(n_frames):
        scattered = np.zeros((model.n_bundles, n_rows))                      # alpha_j on rows N_j
        scattered[bundle_of_row, model.rows[valid]] = alpha[f][valid]
        coefficients = global_prior ** 2 * beta[f][None] + local_prior ** 2 * (stitch @ scattered)  # (V, 3J)
        dense[f] = neutral + np.einsum("vcr,vr->vc", model.cross, coefficients)
    return dense


def bundle_residual(vertices: np.ndarray, triangles: np.ndarray, barycentric: np.ndarray,
                    markers: np.ndarray) -> np.ndarray:
    """Each present marker minus its bundle's point on the meshes: the solve's bundle residual.

    Parameters
    ----------
    vertices : (F, V, 3) float array
    triangles : (J, 3) int array ; barycentric : (J, 3) float array
        Each bundle's triangle on the mesh and its barycentric point there.
    markers : (F, J, 3) float array
        NaN marks a missing marker.

    Returns
    -------
    (F, J, 3) float64, zero where the marker is missing
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    points = np.einsum("fjkc,jk->fjc", vertices[:, triangles], np.asarray(barycentric, dtype=np.float64))
    return np.where(~missing_markers(markers)[..., None], markers - points, 0.0)
