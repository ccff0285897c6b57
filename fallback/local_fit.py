"""The neighbourhood fit: the default solve's stages in NumPy, float64 (the oracle of
:mod:`lgi_gpu.kernels.local_fit`).

The paper gives each bundle four dataset shapes that reproduce its own marker. Between markers
that predicts the surface worse than a fit constrained by all markers, so here each bundle's local
geometry is a combination of *all* dataset shapes fitted to its own marker and its neighbours'
markers, pulled toward a global fit and weighted by the markers' noise. With ``b`` the marker
displacements from the neutral bundle positions (3J,), ``A`` (3J, K) the bundles' displacements on
the K dataset shapes and ``R`` the noise variances (diagonal, per bundle and axis)::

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
on which markers are present: :func:`fit_operators` computes them once with every marker present,
and :func:`downdates` what each set of missing markers changes, as corrections of the size of what
is missing.

Stages, in order (``lgi_gpu.core.pipeline.solve`` calls them, or their kernel twins):

1. :func:`fit_operators`       the all-present global and local inverses (host, once per noise level)
   :func:`downdates`           per set of present markers, their corrections (host, small)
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

__all__ = [
    "FitModel",
    "fit_model",
    "neighbourhoods",
    "fit_operators",
    "BlockCorrections",
    "block_corrections",
    "corrected_products",
    "Downdates",
    "downdates",
    "global_coefficients",
    "local_coefficients",
    "blend_fit",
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


def fit_operators(model: FitModel, present: np.ndarray, variance: np.ndarray, global_prior: float,
                  local_prior: float) -> tuple[np.ndarray, np.ndarray]:
    """The global and local inverses for one set of present markers.

    Parameters
    ----------
    model : FitModel
    present : (J,) bool
    variance : (J, 3) float array
        Noise variance of each bundle's coordinates (dataset units squared), > 0.
    global_prior, local_prior : float
        ``tg`` and ``tl`` of the module docstring (shape-weight standard deviations).

    Returns
    -------
    global_inverse : (3J, 3J) float64
        ``(tg^2 A_p A_p^T + R_p)^-1`` over the present rows, zero in missing rows and columns.
    local_inverse : (J, M, M) float64
        Per bundle, ``(tl^2 A_Nj A_Nj^T + R_Nj)^-1`` over the present rows of its neighbourhood
        (ordered as ``model.rows[j]``), zero in missing and padded rows and columns.
    """
    n_rows = 3 * model.n_bundles
    noise = np.asarray(variance, dtype=np.float64).reshape(n_rows)
    row_present = np.repeat(np.asarray(present, dtype=bool), 3)
    p = np.flatnonzero(row_present)
    global_inverse = np.zeros((n_rows, n_rows))
    if p.size:
        block = global_prior ** 2 * model.gram[np.ix_(p, p)] + np.diag(noise[p])
        global_inverse[np.ix_(p, p)] = np.linalg.inv(block)

    # Local blocks, all bundles at once: absent rows (missing or padding) become identity rows so
    # the stack stays invertible, and are zeroed afterwards.
    rows = model.rows
    valid = rows >= 0
    safe = np.where(valid, rows, 0)
    use = valid & row_present[safe]
    blocks = local_prior ** 2 * model.gram[safe[:, :, None], safe[:, None, :]]
    blocks[..., np.arange(rows.shape[1]), np.arange(rows.shape[1])] += noise[safe]
    keep = use[:, :, None] & use[:, None, :]
    blocks = np.where(keep, blocks, 0.0)
    blocks[..., np.arange(rows.shape[1]), np.arange(rows.shape[1])] += ~use
    local_inverse = np.where(keep, np.linalg.inv(blocks), 0.0)
    return global_inverse, local_inverse


@dataclass(frozen=True, eq=False)
class BlockCorrections:
    """What S sets of missing markers change in B all-present inverse blocks, as low-rank corrections.

    Block b covers the marker rows ``rows[b]``; a set of present markers takes some of them away:
    its lost positions l in the block. The inverse over the kept positions p is a Schur complement of
    the block's all-present inverse H: ``inv(C_pp) = H_pp - H_pl inv(H_ll) H_lp``. Applied to a
    vector x with ``x_l = 0`` that is ``y_p - H_lp^T inv(H_ll) y_l`` with ``y = H x`` (H is
    symmetric; its rows are read, being contiguous), so only ``inv(H_ll)``, of the size of what is
    lost, is kept: no new inverse of the whole and no copy of it (a set's J local blocks would be
    J M^2 floats, ~47 MB on the ICT face).

    Flat arrays with offsets (CSR-like), as the kernels read them: for set s and block b (entry
    ``e = s * B + b``) the lost positions are ``positions[offsets[e]:offsets[e + 1]]`` (k of them) and
    their ``inv(H_ll)`` the k x k row-major ``schur[schur_offsets[e]:schur_offsets[e + 1]]``; a block
    that lost nothing has none.

    Attributes
    ----------
    n_blocks : int
    offsets, schur_offsets : (S B + 1,) int64
    positions : (L,) int64 ; schur : (sum of k^2,) float64
    """

    n_blocks: int
    offsets: np.ndarray
    positions: np.ndarray
    schur_offsets: np.ndarray
    schur: np.ndarray

    def part(self, s: int, b: int) -> tuple[np.ndarray, np.ndarray]:
        """Block b's lost positions (k,) under set s and their inverse (k, k)."""
        e = s * self.n_blocks + b
        positions = self.positions[self.offsets[e]:self.offsets[e + 1]]
        schur = self.schur[self.schur_offsets[e]:self.schur_offsets[e + 1]]
        return positions, schur.reshape(positions.size, positions.size)

    def groups(self, s: int):
        """Set s's blocks that lost positions, grouped by how many: per group ``(blocks (n,),
        positions (n, k), schur (n, k, k))``, so a group is corrected in one batched product."""
        entries = s * self.n_blocks + np.arange(self.n_blocks)
        counts = self.offsets[entries + 1] - self.offsets[entries]
        for k in np.unique(counts[counts > 0]):
            blocks = np.flatnonzero(counts == k)
            positions = self.positions[self.offsets[entries[blocks]][:, None] + np.arange(k)]
            schur = self.schur[self.schur_offsets[entries[blocks]][:, None] + np.arange(k * k)]
            yield blocks, positions, schur.reshape(blocks.size, k, k)


def block_corrections(inverses: np.ndarray, rows: np.ndarray, row_present: np.ndarray) -> BlockCorrections:
    """The :class:`BlockCorrections` of all-present inverse blocks for sets of present rows.

    Parameters
    ----------
    inverses : (B, M, M) float array
        The all-present inverse of each block.
    rows : (B, M) int array
        The marker rows of each block's positions, -1 for padding.
    row_present : (S, R) bool
        Each set's present marker rows.
    """
    n_sets, n_blocks = row_present.shape[0], rows.shape[0]
    valid = rows >= 0
    lost = valid[None] & ~row_present[:, np.where(valid, rows, 0)]              # (S, B, M)
    counts = lost.sum(axis=2).ravel()                                            # (S B,)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    positions = np.nonzero(lost.reshape(n_sets * n_blocks, -1))[1].astype(np.int64)
    schur_offsets = np.concatenate([[0], np.cumsum(counts ** 2)]).astype(np.int64)
    schur = np.zeros(schur_offsets[-1])
    # Blocks that lost as many positions are inverted as one stack.
    for k in np.unique(counts[counts > 0]):
        entries = np.flatnonzero(counts == k)
        lost_k = positions[offsets[entries][:, None] + np.arange(k)]                               # (n, k)
        kept = inverses[(entries % n_blocks)[:, None, None], lost_k[:, :, None], lost_k[:, None, :]]
        schur[schur_offsets[entries][:, None] + np.arange(k * k)] = np.linalg.inv(kept).reshape(-1, k * k)
    return BlockCorrections(n_blocks, offsets, positions, schur_offsets, schur)


@dataclass(frozen=True, eq=False)
class Downdates:
    """What S sets of missing markers change in the fit's all-present inverses.

    Attributes
    ----------
    row_present : (S, 3J) bool
    global_ : BlockCorrections
        Of the global inverse, one block over all 3J rows.
    local : BlockCorrections
        Of the J local inverses, each over its neighbourhood's rows (``model.rows``).
    """

    row_present: np.ndarray
    global_: BlockCorrections
    local: BlockCorrections


def downdates(model: FitModel, masks: np.ndarray, full_global: np.ndarray, full_local: np.ndarray) -> Downdates:
    """The low-rank corrections (:class:`Downdates`) of sets of present markers.

    Parameters
    ----------
    model : FitModel
    masks : (S, J) bool
        Sets of present markers.
    full_global : (3J, 3J) float array ; full_local : (J, M, M) float array
        :func:`fit_operators` with every marker present (the same variance and priors as the solve).

    Returns
    -------
    Downdates
        Its coefficients equal :func:`fit_operators` of each set up to rounding (tested).
    """
    row_present = np.repeat(np.atleast_2d(np.asarray(masks, dtype=bool)), 3, axis=1)
    all_rows = np.arange(row_present.shape[1])[None]
    return Downdates(row_present, block_corrections(full_global[None], all_rows, row_present),
                     block_corrections(full_local, model.rows, row_present))


def corrected_products(inverses: np.ndarray, corrections: BlockCorrections, operator: np.ndarray,
                       y: np.ndarray) -> np.ndarray:
    """``y`` (F, B, M), each frame's all-present products ``H_b x_b`` with ``x`` zero where its set
    lost a row, corrected in place to the products with that set's inverses (:class:`BlockCorrections`)
    and zero in its lost positions; ``inverses`` (B, M, M) are the all-present H_b."""
    for o in np.unique(operator):
        frames = np.flatnonzero(operator == o)
        for blocks, lost, schur in corrections.groups(o):
            part = y[np.ix_(frames, blocks)]                                          # (f, n, M)
            part_lost = np.take_along_axis(part, lost[None], axis=2)                 # (f, n, k)
            z = np.einsum("nab,fnb->fna", schur, part_lost)
            part = part - np.einsum("nam,fna->fnm", inverses[blocks[:, None], lost], z)  # H_b[l, :]
            np.put_along_axis(part, np.broadcast_to(lost[None], part_lost.shape), 0.0, axis=2)
            y[np.ix_(frames, blocks)] = part
    return y


def global_coefficients(full_global: np.ndarray, corrections: Downdates, operator: np.ndarray,
                        displacement: np.ndarray) -> np.ndarray:
    """Stage 2: ``beta`` of every frame: its set's inverse over the present rows applied to its
    displacement, the all-present inverse corrected for what is missing (:class:`Downdates`).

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
    y = np.where(corrections.row_present[operator], displacement, 0.0) @ full_global.T
    return corrected_products(full_global[None], corrections.global_, operator, y[:, None, :])[:, 0]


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
    local_misfit = padded[:, np.where(model.rows >= 0, model.rows, -1)]   # (F, J, M)
    return corrected_products(full_local, corrections.local, operator, _block_products(full_local, local_misfit))


def _block_products(blocks: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """(F, J, M): ``blocks[j] @ vectors[f, j]`` for blocks (J, M, M) and vectors (F, J, M), as one
    batched matrix product with the frames as columns (a few times faster than the einsum)."""
    return np.matmul(blocks, vectors.transpose(1, 2, 0)).transpose(2, 0, 1)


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
    # Per vertex, one coefficient vector over the 3J marker rows: the global beta plus its bundles'
    # alphas, each scattered to its neighbourhood's rows and weighted by the stitching; the vertex is
    # then one dot product with its row of the cross matrix.
    n_frames, n_rows = beta.shape
    n_vertices = model.cross.shape[0]
    stitch = sp.csr_matrix((np.asarray(stitch_weights, dtype=np.float64), stitch_bundles, stitch_offsets),
                           shape=(n_vertices, model.n_bundles))
    valid = model.rows >= 0
    bundle_of_row = np.repeat(np.arange(model.n_bundles), valid.sum(axis=1))
    dense = np.empty((n_frames, n_vertices, 3))
    for f in range(n_frames):
        scattered = np.zeros((model.n_bundles, n_rows))                      # alpha_j on rows N_j
        scattered[bundle_of_row, model.rows[valid]] = alpha[f][valid]
        coefficients = global_prior ** 2 * beta[f][None] + local_prior ** 2 * (stitch @ scattered)  # (V, 3J)
        dense[f] = neutral + np.einsum("vcr,vr->vc", model.cross, coefficients)
    return dense
