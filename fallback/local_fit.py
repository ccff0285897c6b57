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
class Downdates:
    """What S sets of missing markers change in the all-present inverses, as low-rank corrections.

    For a set whose missing rows are m, the inverse over the kept rows p is a Schur complement of the
    all-present inverse H: ``inv(C_pp) = H_pp - H_pm inv(H_mm) H_mp``. Applied to a vector b with
    ``b_m = 0`` that is ``y_p - H_mp^T inv(H_mm) y_m`` with ``y = H b`` (H is symmetric; its rows
    are read, being contiguous), so only ``inv(H_mm)``, of the size of what is missing, is kept per
    set: no new inverse of the whole and no copy of it (a set's J local blocks would be J M^2
    floats, ~47 MB on the ICT face). The same holds for each bundle's neighbourhood block, with the
    neighbourhood rows the set lost.

    Flat arrays with offsets (CSR-like), as the kernels read them. Set s's missing rows are
    ``global_rows[global_offsets[s]:global_offsets[s + 1]]`` (k of them), their ``inv(H_mm)`` the
    k x k row-major ``global_schur[global_schur_offsets[s]:...]``. For set s and bundle j (entry
    ``s * J + j``) the lost positions in ``model.rows[j]`` are
    ``local_positions[local_offsets[s * J + j]:...]`` and their inverse block
    ``local_schur[local_schur_offsets[s * J + j]:...]``; a bundle that lost nothing has none.

    Attributes
    ----------
    row_present : (S, 3J) bool
    global_offsets, global_schur_offsets : (S + 1,) int64
    global_rows : (G,) int64 ; global_schur : (sum of k^2,) float64
    local_offsets, local_schur_offsets : (S * J + 1,) int64
    local_positions : (L,) int64 ; local_schur : (sum of k^2,) float64
    """

    row_present: np.ndarray
    global_offsets: np.ndarray
    global_rows: np.ndarray
    global_schur_offsets: np.ndarray
    global_schur: np.ndarray
    local_offsets: np.ndarray
    local_positions: np.ndarray
    local_schur_offsets: np.ndarray
    local_schur: np.ndarray

    def global_part(self, s: int) -> tuple[np.ndarray, np.ndarray]:
        """Set s's missing rows (k,) and their ``inv(H_mm)`` (k, k)."""
        rows = self.global_rows[self.global_offsets[s]:self.global_offsets[s + 1]]
        schur = self.global_schur[self.global_schur_offsets[s]:self.global_schur_offsets[s + 1]]
        return rows, schur.reshape(rows.size, rows.size)

    def local_part(self, s: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        """Bundle j's lost neighbourhood positions (k,) under set s and their inverse block (k, k)."""
        e = s * (self.row_present.shape[1] // 3) + j
        positions = self.local_positions[self.local_offsets[e]:self.local_offsets[e + 1]]
        schur = self.local_schur[self.local_schur_offsets[e]:self.local_schur_offsets[e + 1]]
        return positions, schur.reshape(positions.size, positions.size)

    def local_groups(self, s: int):
        """Set s's bundles that lost rows, grouped by how many: per group ``(bundles (n,),
        positions (n, k), schur (n, k, k))``, so a group is corrected in one batched product."""
        n_bundles = self.row_present.shape[1] // 3
        entries = s * n_bundles + np.arange(n_bundles)
        counts = self.local_offsets[entries + 1] - self.local_offsets[entries]
        for k in np.unique(counts[counts > 0]):
            bundles = np.flatnonzero(counts == k)
            positions = self.local_positions[self.local_offsets[entries[bundles]][:, None] + np.arange(k)]
            schur = self.local_schur[self.local_schur_offsets[entries[bundles]][:, None] + np.arange(k * k)]
            yield bundles, positions, schur.reshape(bundles.size, k, k)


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
    masks = np.atleast_2d(np.asarray(masks, dtype=bool))
    n_sets, n_bundles = masks.shape
    row_present = np.repeat(masks, 3, axis=1)
    valid = model.rows >= 0
    safe = np.where(valid, model.rows, 0)
    # Global part: one inverse of the missing rows' block per set.
    global_rows, global_schur = [], []
    for s in range(n_sets):
        missing = np.flatnonzero(~row_present[s])
        global_rows.append(missing)
        global_schur.append(np.linalg.inv(full_global[np.ix_(missing, missing)]).ravel())
    # Local part: per set and bundle the neighbourhood positions it lost, in bundle order, and the
    # inverse of their block; bundles that lost as many rows are inverted as one stack.
    lost = valid[None] & ~row_present[:, safe]                                   # (S, J, M)
    counts = lost.sum(axis=2).ravel()                                            # (S J,)
    local_offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    local_positions = np.nonzero(lost.reshape(n_sets * n_bundles, -1))[1].astype(np.int64)
    local_schur_offsets = np.concatenate([[0], np.cumsum(counts ** 2)]).astype(np.int64)
    local_schur = np.zeros(local_schur_offsets[-1])
    for k in np.unique(counts[counts > 0]):
        entries = np.flatnonzero(counts == k)
        positions = local_positions[local_offsets[entries][:, None] + np.arange(k)]          # (n, k)
        blocks = full_local[(entries % n_bundles)[:, None, None], positions[:, :, None], positions[:, None, :]]
        local_schur[local_schur_offsets[entries][:, None] + np.arange(k * k)] = np.linalg.inv(blocks).reshape(-1, k * k)

    def flat(parts, dtype):
        return (np.concatenate([[0], np.cumsum([p.size for p in parts])]).astype(np.int64),
                np.concatenate(parts).astype(dtype))

    global_offsets, global_rows = flat(global_rows, np.int64)
    global_schur_offsets, global_schur = flat(global_schur, np.float64)
    return Downdates(row_present, global_offsets, global_rows, global_schur_offsets, global_schur, local_offsets,
                     local_positions, local_schur_offsets, local_schur)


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
    present = corrections.row_present[operator]
    y = np.where(present, displacement, 0.0) @ full_global.T
    beta = y.copy()
    for o in np.unique(operator):
        missing, schur = corrections.global_part(o)
        if missing.size:
            frames = np.flatnonzero(operator == o)
            beta[frames] -= (y[np.ix_(frames, missing)] @ schur.T) @ full_global[missing, :]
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
    local_misfit = padded[:, np.where(model.rows >= 0, model.rows, -1)]   # (F, J, M)
    alpha = _block_products(full_local, local_misfit)
    for o in np.unique(operator):
        frames = np.flatnonzero(operator == o)
        for bundles, lost, schur in corrections.local_groups(o):
            y = alpha[np.ix_(frames, bundles)]                                       # (f, n, M)
            y_lost = np.take_along_axis(y, lost[None], axis=2)                       # (f, n, k)
            h_lost = full_local[bundles[:, None], lost]                            # (n, k, M): H_j[l, :]
            z = np.einsum("nab,fnb->fna", schur, y_lost)
            y = y - np.einsum("nam,fna->fnm", h_lost, z)
            np.put_along_axis(y, np.broadcast_to(lost[None], y_lost.shape), 0.0, axis=2)
            alpha[np.ix_(frames, bundles)] = y
    return alpha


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
