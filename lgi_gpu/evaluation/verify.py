"""The paper's verification (section 7, Fig. 2): each dataset shape from its own bundles.

Markers evaluated on a dataset shape must reconstruct that shape. Shapes that another dataset
shape (or the neutral) matches at every bundle cannot be told apart by the markers: they are listed
with their error instead of counted as failures.

The same holds locally. A bundle's local geometry is chosen by its own marker and its neighbours'
(the fit cost), and the build prunes from a bundle's cloud every shape that matches a kept one
there to within the prune tolerance. Where such a bundle blends in, the index cannot give it the
shape, whatever the choice: that error is the layout's, not the solve's. A shape is judged on its
error with those bundles' local geometry replaced by the true one (``seen_max_error``); the error
as reconstructed stays in ``max_error``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from tqdm.auto import tqdm

from lgi_gpu.core.index import LgiIndex
from lgi_gpu.fallback.solve import local_geometry

VERIFY_CHUNK_SHAPES = 24  # shapes per solve call: paces the progress bar

__all__ = ["VerificationReport", "verify_index"]


@dataclass(frozen=True, eq=False)
class VerificationReport:
    """Per-shape reconstruction error of the verification, in dataset units.

    Attributes
    ----------
    names : (S,) str
    max_error, mean_error : (S,) float64
        Over the marker region (the narrow face area).
    max_bundle_residual : float
        Largest distance between a bundle's surface point on the reconstruction and its marker.
    twin : (S,) int64
        For each shape, the shape id (0 = neutral) nearest to it at the bundles, -1 when the
        nearest differs somewhere by more than ``twin_tolerance``.
    twin_tolerance : float
    threshold : float
        Error above which a distinguishable shape fails.
    seen_max_error : (S,) float64, optional
        Max error with the local geometry of every bundle whose cloud lacks the shape (pruned as a
        duplicate of another at that bundle and all its neighbours) replaced by the shape's own:
        what the markers can see. Equal to ``max_error`` where no such bundle blends in; the error
        judged against ``threshold`` (``max_error`` when absent).
    """

    names: tuple[str, ...]
    max_error: np.ndarray
    mean_error: np.ndarray
    max_bundle_residual: float
    twin: np.ndarray
    twin_tolerance: float
    threshold: float
    seen_max_error: np.ndarray | None = None

    @property
    def judged_error(self) -> np.ndarray:
        """The error compared with the threshold: ``seen_max_error``, else ``max_error``."""
        return self.max_error if self.seen_max_error is None else self.seen_max_error

    @property
    def locally_indistinguishable(self) -> np.ndarray:
        """Indices of distinguishable shapes above the threshold only where some bundle's markers
        cannot tell them from another shape (see ``seen_max_error``)."""
        return np.flatnonzero((self.max_error > self.threshold) & (self.judged_error <= self.threshold)
                              & (self.twin < 0))

    @property
    def indistinguishable(self) -> np.ndarray:
        """Indices of shapes another shape matches at every bundle."""
        return np.flatnonzero(self.twin >= 0)

    @property
    def not_finite(self) -> np.ndarray:
        """Indices of shapes whose reconstruction holds NaN or infinite values (always failures)."""
        return np.flatnonzero(~np.isfinite(self.max_error) | ~np.isfinite(self.mean_error))

    @property
    def failures(self) -> np.ndarray:
        """Indices of shapes that fail: a distinguishable shape whose judged error exceeds the threshold
        (what the markers can see, ``judged_error``), or any shape whose error is not a finite number."""
        above = ~(self.judged_error <= self.threshold) & (self.twin < 0)  # NaN compares false: it fails here
        return np.flatnonzero(above | ~np.isfinite(self.max_error) | ~np.isfinite(self.mean_error))

    @property
    def passed(self) -> bool:
        """No failing shape, and a finite bundle residual."""
        return len(self.failures) == 0 and bool(np.isfinite(self.max_bundle_residual))

    def lines(self, units_per_mm: float = 0.1) -> list[str]:
        """Human-readable summary, errors in mm."""
        mm = 1.0 / units_per_mm
        if len(self.not_finite) or not np.isfinite(self.max_bundle_residual):
            names = [self.names[s] for s in self.not_finite[:5]]
            which = f": {', '.join(names)}{', ...' if len(self.not_finite) > 5 else ''}" if names else ""
            return [f"verification FAILED: the reconstruction holds NaN or infinite values ({len(self.not_finite)} of "
                    f"{len(self.names)} shapes{which}; bundle residual {self.max_bundle_residual * mm:.3g} mm); "
                    f"the index is unusable: rebuild it with `lgi build`"]
        worst = int(np.argmax(self.max_error))
        out = [f"verification: {len(self.names)} shapes; max vertex error {self.max_error.max() * mm:.6f} mm "
               f"({self.names[worst]}), mean {self.mean_error.mean() * mm:.2e} mm; "
               f"max bundle residual {self.max_bundle_residual * mm:.2e} mm",
               f"shapes above {self.threshold * mm:g} mm: {len(self.failures)} distinguishable, "
               f"{int(np.sum(self.max_error[self.indistinguishable] > self.threshold))} indistinguishable"]
        for s in self.indistinguishable:
            partner = "neutral" if self.twin[s] == 0 else self.names[self.twin[s] - 1]
            out.append(f"  indistinguishable at every bundle: {self.names[s]} ~ {partner}: "
                       f"max error {self.max_error[s] * mm:.4f} mm")
        for s in self.locally_indistinguishable:
            out.append(f"  unseen by the markers of some bundle: {self.names[s]}: max error "
                       f"{self.max_error[s] * mm:.4f} mm, {self.judged_error[s] * mm:.4f} mm where seen")
        for s in self.failures:
            out.append(f"  FAIL {self.names[s]}: max error {self.max_error[s] * mm:.4f} mm"
                       + (f" ({self.judged_error[s] * mm:.4f} mm where seen)"
                          if self.judged_error[s] != self.max_error[s] else ""))
        return out


def verify_index(index: LgiIndex, *, backend: str = "numpy", threshold: float = 0.001,
                 twin_tolerance: float | None = None, shapes: np.ndarray | None = None,
                 progress: bool = False) -> VerificationReport:
    """Reconstruct every dataset shape from its own bundles.

    Parameters
    ----------
    index : LgiIndex
    backend : str
    threshold : float
        Max vertex error allowed (dataset units; 0.001 cm = 0.01 mm).
    twin_tolerance : float, optional
        Two shapes closer than this at every bundle are indistinguishable (default: the index's
        prune tolerance).
    shapes : (K,) int array, optional
        Dataset shape indices to verify (0-based, neutral excluded); default all.
    progress : bool
        A progress bar over the shapes, shown from the start (the shapes are solved in chunks; with
        no temporal criterion each is solved alone, so chunking changes nothing).

    Returns
    -------
    VerificationReport
    """
    from lgi_gpu.core.pipeline import SolveParams, solve  # heavy, imported on use: loads potpourri3d

    if twin_tolerance is None:
        twin_tolerance = float(index.params["tets"]["prune_tolerance"]) * 10
    chosen = np.arange(index.n_shapes - 1) if shapes is None else np.asarray(shapes, dtype=np.int64)
    markers = index.bundle_points[chosen + 1]
    region = index.marker_region
    tri, bary = index.bundle_triangles, index.bundle_barycentric
    max_error = np.zeros(chosen.size)
    mean_error = np.zeros(chosen.size)
    seen_max_error = np.zeros(chosen.size)
    residual = 0.0
    bar = tqdm(total=chosen.size, disable=not progress, desc="verifying", unit="shape", leave=False, mininterval=0.5)
    bar.refresh()  # drawn now, before the first chunk's solve
    for rows in np.array_split(np.arange(chosen.size), max(1, -(-chosen.size // VERIFY_CHUNK_SHAPES))):
        if rows.size == 0:
            continue
        # Shapes are not a sequence: no temporal criterion.
        result = solve(index, markers[rows], backend=backend, params=SolveParams(method="paper", temporal_weight=0.0))
        truth = index.neutral[None, :region].astype(np.float64) + index.shapes[chosen[rows] + 1, :region]
        error = np.linalg.norm(result.vertices[:, :region] - truth, axis=2)
        max_error[rows], mean_error[rows] = error.max(axis=1), error.mean(axis=1)
        seen = np.linalg.norm(result.vertices[:, :region]
                              + _unseen_correction(index, chosen[rows] + 1, result)[:, :region] - truth, axis=2)
        seen_max_error[rows] = seen.max(axis=1)
        on_surface = np.einsum("fjcd,jc->fjd", result.vertices[:, tri], bary)
        gap = np.linalg.norm(on_surface - markers[rows], axis=2)
        residual = float(np.max([residual, gap.max()]))  # NaN propagates: a NaN residual fails
        bar.update(rows.size)
    bar.close()

    # Nearest other shape at the bundles (max over bundles of the distance), neutral included.
    flat = index.bundle_points.reshape(index.n_shapes, -1)
    twin = np.full(chosen.size, -1, dtype=np.int64)
    for row, s in enumerate(chosen):
        gap = np.abs(flat - flat[s + 1]).reshape(index.n_shapes, -1, 3)
        distance = np.linalg.norm(gap, axis=2).max(axis=1)
        distance[s + 1] = np.inf
        nearest = int(np.argmin(distance))
        if distance[nearest] <= twin_tolerance:
            twin[row] = nearest
    names = tuple(str(index.shape_names[s + 1]) for s in chosen)
    return VerificationReport(names=names, max_error=max_error, mean_error=mean_error,
                              max_bundle_residual=residual, twin=twin, twin_tolerance=twin_tolerance,
                              threshold=threshold, seen_max_error=seen_max_error)


def _unseen_correction(index: LgiIndex, shape_ids: np.ndarray, result) -> np.ndarray:
    """(K, V, 3): what giving every bundle whose cloud lacks its shape that shape's own local
    geometry would add to each reconstruction (0 where every blended bundle holds the shape)."""

    correction = np.zeros((shape_ids.size, index.n_vertices, 3))
    offsets, bundles, weights = index.stitch_offsets, index.stitch_bundles, index.stitch_weights
    vertex = np.repeat(np.arange(index.n_vertices), np.diff(offsets))
    for row, k in enumerate(shape_ids):
        cloud = np.zeros(index.n_bundles, dtype=bool)
        members = index.cloud_shapes == k
        cloud[np.searchsorted(index.cloud_offsets, np.flatnonzero(members), side="right") - 1] = True
        blind = np.flatnonzero(~cloud[bundles])  # stitching entries of bundles without the shape
        if blind.size == 0:
            continue
        b, v = bundles[blind], vertex[blind]
        chosen = local_geometry(index, result.shape_ids[row, b], result.weights[row, b], result.residual[row, b], v)
        own = index.shapes[k, v].astype(np.float64)
        np.add.at(correction[row], v, weights[blind, None] * (own - chosen))
    return correction
