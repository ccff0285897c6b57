"""The RBF variant of LGI (the paper's section 7, "RBF Interpolation").

Instead of natural-neighbour stitching, each bundle's shape weights are interpolated over the mesh
with Gaussian radial basis functions, and only then applied to the shapes:

    R = Phi_vb Phi_bb^-1                              (V, J'), over the present bundles
    x_v = x0_v + sum_b R_vb * (sum_k w_bk * shapes[s_bk, v])

``Phi(d) = exp(-(d / width)^2)`` with ``d`` the straight-line distance between neutral positions
(``metric="geodesic"`` uses the stitching's geodesic distances instead; a Gaussian of geodesic
distance is not positive definite, and wide ones blow up) and ``width`` about the mean distance from
a bundle to its nearest other bundle (tune ``width_scale`` on a take other than the one reported).
``degree=0`` (default) adds a constant to the interpolant, as scipy's ``RBFInterpolator`` does for
the Gaussian: the rows of R then sum to 1, so a weight every bundle shares (a dataset shape seen by
all markers) is reproduced everywhere instead of fading to the neutral between and beyond the
bundles; ``degree=-1`` is the bare ``Phi_vb Phi_bb^-1``. Because ``R`` is applied to weights, the
result keeps the dataset's high-resolution detail, but it does not pass through the bundles in
general: ``R`` is cardinal at the bundle points, so a bundle on a vertex gets exactly its own local
geometry and misses its marker by its projection residual only, but a bundle inside a triangle (its
corners blend the neighbours' weights) and every projected bundle miss; the remaining bundle
residuals are then interpolated smoothly over the neutral with a thin-plate spline
(:class:`lgi_gpu.evaluation.baselines.RbfInterpolation`, as the paper's [6]) and added, so the surface passes
through every present bundle again (exactly for bundles on vertices; a triangle bundle's point
misses by what the spline does inside the triangle).

With a rig (jaw path) the weights are over the unskinned basis: ``x = T(theta) x_unskinned``, then
the residual step in the skinned space.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from lgi_gpu.evaluation.baselines import RbfInterpolation

__all__ = ["RbfWeightBlend", "mean_bundle_spacing"]


def mean_bundle_spacing(bundle_xyz: np.ndarray) -> float:
    """Mean distance from each bundle to its nearest other bundle."""

    distance, _ = cKDTree(bundle_xyz).query(bundle_xyz, k=2)
    return float(distance[:, 1].mean())


class RbfWeightBlend:
    """Gaussian-RBF interpolation of the bundles' shape weights, then a thin-plate residual step.

    Parameters
    ----------
    blender : lgi_gpu.variants.index_set.Blender
        The basis (neutral, shapes), layout, stitching distances and rig of the solve.
    width : float, optional
        Gaussian width in dataset units; default ``width_scale`` x the mean bundle spacing.
    width_scale : float
    metric : {"euclidean", "geodesic"}
    degree : {0, -1}
        0: a constant term (rows of R sum to 1); -1: none.
    ridge : float
        Added to Phi_bb's diagonal (relative to 1 on it) for conditioning.
    residual_kernel : str
        Kernel of the residual interpolation (a :class:`lgi_gpu.evaluation.baselines.RbfInterpolation` kernel).
    """

    def __init__(self, blender, *, width: float | None = None, width_scale: float = 1.0, metric: str = "euclidean",
                 degree: int = 0, ridge: float = 1e-10, residual_kernel: str = "thin_plate_spline") -> None:
        from lgi_gpu.fallback.stitching import dominant_vertices  # heavy, imported on use: loads potpourri3d

        if metric not in ("geodesic", "euclidean"):
            raise ValueError(f"metric must be 'geodesic' or 'euclidean', got {metric!r}")
        if degree not in (-1, 0):
            raise ValueError(f"degree must be -1 (no polynomial) or 0 (a constant), got {degree}")
        self.degree = int(degree)
        self.blender = blender
        self.layout = blender.layout
        neutral = np.asarray(blender.neutral, dtype=np.float64)
        centres = self.layout.positions(neutral)
        self.spacing = mean_bundle_spacing(centres)
        self.width = float(width) if width is not None else float(width_scale) * self.spacing
        if not self.width > 0:
            raise ValueError(f"width must be positive, got {self.width}")
        self.metric = metric
        self.ridge = float(ridge)
        if metric == "geodesic":
            distances = np.asarray(blender.stitching.distances, dtype=np.float64)  # (J, V)
            finite = np.isfinite(distances)
            distances = np.where(finite, distances, np.inf)
            dvb = distances.T  # (V, J)
            dominant = dominant_vertices(self.layout)
            dbb = distances[:, dominant]
            dbb = 0.5 * (dbb + dbb.T)
        else:
            dvb = np.sqrt(((neutral[:, None, :] - centres[None]) ** 2).sum(-1))
            dbb = np.sqrt(((centres[:, None, :] - centres[None]) ** 2).sum(-1))
        self._phi_vb = np.exp(-(dvb / self.width) ** 2)  # (V, J)
        self._phi_bb = np.exp(-(dbb / self.width) ** 2)  # (J, J)
        self._inverse: dict[bytes, np.ndarray] = {}
        self.residual_interpolation = RbfInterpolation(neutral, self.layout, kernel=residual_kernel)

    def _cardinal(self, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(alpha (J', J'), beta (J',)): the cardinal functions' kernel and constant coefficients.

        ``R = Phi_vp alpha + 1 beta'``; without the constant (degree -1) ``alpha = Phi_pp^-1``.
        """
        key = np.packbits(mask).tobytes()
        if key not in self._inverse:
            if len(self._inverse) > 512:
                self._inverse.clear()
            p = np.flatnonzero(mask)
            phi = self._phi_bb[np.ix_(p, p)] + self.ridge * np.eye(p.size)
            if self.degree < 0:
                self._inverse[key] = (np.linalg.solve(phi, np.eye(p.size)), np.zeros(p.size))
            else:
                system = np.zeros((p.size + 1, p.size + 1))
                system[:p.size, :p.size] = phi
                system[:p.size, p.size] = system[p.size, :p.size] = 1.0
                rhs = np.zeros((p.size + 1, p.size))
                rhs[:p.size] = np.eye(p.size)
                sol = np.linalg.solve(system, rhs)
                self._inverse[key] = (sol[:p.size], sol[p.size])
        return self._inverse[key]

    def interpolation_matrix(self, mask) -> np.ndarray:
        """(V, J') R = Phi_vb Phi_bb^-1 (plus the constant term) over the present bundles ``mask``."""
        mask = np.asarray(mask, dtype=bool)
        alpha, beta = self._cardinal(mask)
        return self._phi_vb[:, mask] @ alpha + beta[None, :]

    def weight_blend(self, shape_ids, weights, present, jaw=None) -> np.ndarray:
        """(F, V, 3) float64: the RBF-interpolated weights applied to the basis (skinned with ``jaw``)."""
        shape_ids = np.asarray(shape_ids, dtype=np.int64)
        weights = np.asarray(weights, dtype=np.float64)
        present = np.asarray(present, dtype=bool)
        basis = self.blender.basis
        n_shapes = basis.shape[0]
        neutral = np.asarray(self.blender.neutral, dtype=np.float64)
        out = np.empty((shape_ids.shape[0], neutral.shape[0], 3))
        for f in range(shape_ids.shape[0]):
            mask = present[f]
            if not mask.any():
                out[f] = neutral
                continue
            p = np.flatnonzero(mask)
            k = shape_ids.shape[2]
            w = sp.csr_matrix((weights[f, p].ravel(), (np.repeat(np.arange(p.size), k), shape_ids[f, p].ravel())),
                              shape=(p.size, n_shapes))
            w.sum_duplicates()
            used = np.unique(w.indices[w.data != 0])
            used = used[used != 0]  # shape 0 is the neutral: zero displacement
            if used.size == 0:
                out[f] = neutral
                continue
            alpha, beta = self._cardinal(mask)
            dense = w[:, used].toarray()  # (J', U)
            coefficients = self._phi_vb[:, p] @ (alpha @ dense) + (beta @ dense)[None, :]  # (V, U)
            out[f] = neutral + np.einsum("vu,uvd->vd", coefficients, basis[used], optimize=True)
        rig = self.blender.rig
        if jaw is not None and rig is not None:
            out = rig.repose(out, target=np.asarray(jaw, dtype=np.float64))
        return out

    def solve(self, result, markers, *, jaw=None, residual_step: bool = True) -> np.ndarray:
        """Meshes of the RBF variant from a solve's chosen local geometry.

        Parameters
        ----------
        result : SolveResult
            Its ``shape_ids`` in the blender's basis ids (the index's for a plain solve, the
            unskinned basis for a jaw solve).
        markers : (F, J, 3) float array, NaN where missing
        jaw : (F, P) float array, optional
        residual_step : bool
            Add the thin-plate interpolation of the bundles' remaining residuals.

        Returns
        -------
        (F, V, 3) float64
        """
        vertices = self.weight_blend(result.shape_ids, result.weights, result.present, jaw)
        if not residual_step:
            return vertices
        markers = np.asarray(markers, dtype=np.float64)
        points = self.layout.positions(vertices)
        centres = self.residual_interpolation._centres
        # The spline's input: the rest bundle points moved by the residual; NaN stays missing.
        field = self.residual_interpolation.solve(centres + (markers - points))
        return vertices + (field.astype(np.float64) - np.asarray(self.residual_interpolation.neutral, np.float64))
