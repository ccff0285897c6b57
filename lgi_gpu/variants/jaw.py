"""Jaw articulation (the paper's section 6): linear blend skinning around local geometric indexing.

Linear blendshapes chord the arc a rotating jaw sweeps, and a point cloud that mixes open and closed
jaws interpolates between shapes whose other motion sits at different jaw angles. So:

1. every dataset shape ``b_n`` with jaw parameters ``theta_n`` is *unskinned* (Eq. 2),
   ``b*_n = T(theta_n)^-1 (x0 + b_n) - x0``;
2. the shapes are *binned* by jaw angle (overlapping ranges), and each bin's shapes are re-posed to
   a reference angle ``theta_r`` in the middle of the bin, ``T(theta_r)(x0 + b*_n)``; the neutral,
   re-posed, is every bin's shape 0. One :class:`lgi_gpu.core.index.LgiIndex` per bin
   (:func:`lgi_gpu.core.pipeline.build_index` on that bin's re-posed dataset), kept in an
   :class:`lgi_gpu.variants.index_set.IndexSet`;
3. per frame the jaw parameters are given or estimated from the chin and lower-lip markers
   (:func:`estimate_jaw`); the frame's markers are re-posed to its bin's reference,
   ``T_b(theta_r) T_b(theta)^-1 m``, and indexed in that bin (:func:`lgi_gpu.core.pipeline.solve`);
4. the chosen local geometry, stated in the unskinned basis (the bins' shape ids map to basis ids),
   is blended by natural neighbours on the rest neutral and skinned back: ``x = T(theta)(x0 +
   sum_b W_vb (sum_k w_bk b*_k + r*_b))``. Re-posing is per-vertex affine, so this equals skinning
   the bin's re-posed blend back with ``T(theta) T(theta_r)^-1``.

``T(theta)`` is linear blend skinning with one hinge: ``T_v(theta) p = o + ((1 - s_v) I + s_v R(theta))
(p - o) + s_v t``, rotation ``R(theta)`` about the hinge axis through ``o``, skin weight ``s_v`` in
[0, 1], and an optional translation ``t`` (prismatic jaw motion; parameters ``(theta, tx, ty, tz)``).
In the plane normal to the axis the linear part multiplies by the complex number ``z = 1 - s + s
e^{i theta}`` and along the axis it is the identity, so it inverts and composes in closed form.

Surface through the markers: a bundle on a vertex is unskinned and skinned with that vertex's own
transform, so its vertex lands on the marker exactly (float rounding). A bundle inside a triangle is
unskinned with the barycentric blend of its corners' skin weights while each corner is skinned with
its own, which misses the marker by (skin-weight variation over the triangle) x (jaw motion), a few
microns on the ICT face; :meth:`lgi_gpu.variants.index_set.Blender.blend` then nudges the triangle's corners
(minimum-norm) so the bundle point is exact again (``exact_bundles=True``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from lgi_gpu.core.backends import as_stages
from lgi_gpu.core.model import BundleLayout, Dataset, JawRig, SolveResult, missing_markers
from lgi_gpu.core.pipeline import BuildParams, SolveParams, build_index, solve, validate_markers
from lgi_gpu.variants.index_set import IndexEntry, IndexSet, entry_neutral_and_shapes, rest_stitching_arrays

__all__ = ["JawRig", "JawSolve", "estimate_jaw", "jaw_bins", "build_jaw_index", "solve_jaw",
           "solve_jaw_detailed", "unskin_shapes"]


def unskin_shapes(rig: JawRig, neutral, shapes, jaw) -> np.ndarray:
    """Unskinned shapes (Eq. 2): ``b*_n = T(theta_n)^-1 (x0 + b_n) - x0``.

    Parameters
    ----------
    rig : JawRig
    neutral : (V, 3) float array
    shapes : (S, V, 3) float array
        Displacements from ``neutral``.
    jaw : (S, P) float array

    Returns
    -------
    (S, V, 3) float64
    """
    x0 = np.asarray(neutral, dtype=np.float64)
    shapes = np.asarray(shapes)
    jaw = rig.params(jaw, shapes.shape[0])
    out = np.empty(shapes.shape, dtype=np.float64)
    for start in range(0, shapes.shape[0], 32):
        sl = slice(start, start + 32)
        out[sl] = rig.unskin(x0 + shapes[sl].astype(np.float64), jaw[sl]) - x0
    return out


# ---------------------------------------------------------------------------------------------
# Jaw parameters from markers


def _weighted_median(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Per row of (F, B) ``values``, the weighted median (0 for a row without weight)."""
    order = np.argsort(values, axis=1)
    v = np.take_along_axis(values, order, axis=1)
    w = np.take_along_axis(weights, order, axis=1)
    cum = np.cumsum(w, axis=1)
    total = cum[:, -1:]
    pick = np.argmax(cum >= 0.5 * total, axis=1)
    out = v[np.arange(v.shape[0]), pick]
    return np.where(total[:, 0] > 0, out, 0.0)


def jaw_bundles(rig: JawRig, layout: BundleLayout, min_skin: float = 0.6) -> np.ndarray:
    """(J,) bool: the bundles that follow the jaw (chin, lower lip): bundle skin weight >= ``min_skin``."""
    return rig.bundle_skin(layout) >= min_skin


def estimate_jaw(rig: JawRig, neutral, layout: BundleLayout, markers, *, min_skin: float = 0.6,
                 robust: bool = True, iterations: int = 10, tukey: float = 4.685,
                 scale_floor: float | None = None, fill: bool = True) -> np.ndarray:
    """Jaw parameters per frame: the pose whose skinned neutral best fits the jaw bundles' markers.

    For the bundles with skin weight >= ``min_skin`` (chin and lower lip), minimise
    ``sum_j w_j |T_j(theta, t) p0_j - m_j|^2`` over the frame's parameters, where ``p0_j`` is the
    bundle on the neutral. The angle has a closed form: with ``e_j = p0_j + s_j t - m_j``, ``u_j``
    the part of ``p0_j - o`` normal to the axis and ``v_j = a x (p0_j - o)``, the objective is ``K +
    2 (A - C) cos(theta) + 2 B sin(theta)`` with ``A = sum w s e.u``, ``B = sum w s e.v``, ``C = sum
    w s^2 |u|^2``, minimised by ``theta = atan2(-B, C - A)``. With a translation the closed-form
    angle starts a joint Gauss-Newton on ``(theta, t)`` (the residual is linear in t). Robust:
    started from the lever-weighted median of every bundle's own closed-form angle, then iteratively
    reweighted with Tukey's biweight on each bundle's residual (scale 1.4826 x the frame's median
    residual), so lip markers pulled by other expressions (a smile, a funnel) stop pulling the jaw.
    Every frame at once (vectorised over frames and bundles).

    Parameters
    ----------
    rig : JawRig
    neutral : (V, 3) float array
    layout : BundleLayout
    markers : (F, J, 3) float array, NaN where missing
    min_skin : float
        Bundles following the jaw at least this much are used.
    robust : bool
        False: one plain least-squares fit over the jaw bundles.
    iterations : int
        Reweighting rounds.
    tukey : float
        Tukey's constant, in robust standard deviations.
    scale_floor : float, optional
        Smallest residual scale (dataset units), so clean markers keep every bundle; default
        1e-4 x the jaw bundles' extent.
    fill : bool
        Frames with fewer than two jaw markers get the angle interpolated from their neighbours
        in time (else NaN).

    Returns
    -------
    (F, P) float64
    """
    markers = np.asarray(markers, dtype=np.float64)
    if markers.ndim == 2:
        markers = markers[None]
    if markers.ndim != 3 or markers.shape[1:] != (layout.n_bundles, 3):
        raise ValueError(f"markers must be (F, {layout.n_bundles}, 3), got shape {markers.shape}")
    used = jaw_bundles(rig, layout, min_skin)
    if used.sum() < 2:
        raise ValueError(f"fewer than two bundles have skin weight >= {min_skin}: no chin markers to track the jaw")
    s = rig.bundle_skin(layout)[used]  # (B,)
    p0 = layout.positions(np.asarray(neutral, dtype=np.float64))[used]  # (B, 3)
    m = markers[:, used]  # (F, B, 3)
    valid = ~missing_markers(m)
    m = np.where(valid[..., None], m, 0.0)
    q = p0 - rig.origin
    u = q - (q @ rig.axis)[:, None] * rig.axis
    v = np.cross(rig.axis, q)
    if scale_floor is None:
        scale_floor = 1e-4 * float(np.ptp(p0, axis=0).max())
    n_frames = m.shape[0]
    uu = np.einsum("bd,bd->b", u, u)

    def angle_step(w, t):
        e = p0 + s[:, None] * t[:, None, :] - m  # (F, B, 3)
        A = np.einsum("fb,b,fbd,bd->f", w, s, e, u)
        B = np.einsum("fb,b,fbd,bd->f", w, s, e, v)
        C = np.einsum("fb,b->f", w, s ** 2 * uu)
        return np.arctan2(-B, C - A)

    def joint_step(w, theta, t):
        # Gauss-Newton on (theta, t): r = p0 + s (c u + sin v) + s t - m is linear in t.
        for _ in range(8):
            c, sn = np.cos(theta) - 1.0, np.sin(theta)
            r = p0 + s[:, None] * (c[:, None, None] * u + sn[:, None, None] * v + t[:, None, :]) - m
            d_theta = s[:, None] * (-np.sin(theta)[:, None, None] * u + np.cos(theta)[:, None, None] * v)
            jac = np.concatenate([d_theta[..., None], np.broadcast_to(
                s[None, :, None, None] * np.eye(3), d_theta.shape + (3,))], axis=3)  # (F, B, 3, 4)
            normal = np.einsum("fb,fbdi,fbdj->fij", w, jac, jac) + 1e-12 * np.eye(4)
            grad = np.einsum("fb,fbdi,fbd->fi", w, jac, r)
            step = np.linalg.solve(normal, -grad[..., None])[..., 0]
            theta, t = theta + step[:, 0], t + step[:, 1:]
        return theta, t

    def fit(w, theta, t):
        if rig.translation:
            return joint_step(w, angle_step(w, t), t)
        return angle_step(w, t), t

    t = np.zeros((n_frames, 3))
    if robust:
        # Robust start: every bundle's own closed-form angle, and their median weighted by lever
        # (s^2 |u|^2: how much the bundle moves per radian), so a minority of outliers cannot pull it.
        e = p0 - m
        own = np.arctan2(-s * np.einsum("fbd,bd->fb", e, v), s ** 2 * uu - s * np.einsum("fbd,bd->fb", e, u))
        theta = _weighted_median(own, valid * (s ** 2 * uu))
        for _ in range(max(1, int(iterations))):
            c, sn = np.cos(theta) - 1.0, np.sin(theta)
            r = p0 + s[:, None] * (c[:, None, None] * u + sn[:, None, None] * v + t[:, None, :]) - m
            dist = np.where(valid, np.linalg.norm(r, axis=2), np.nan)
            with np.errstate(all="ignore"):
                scale = 1.4826 * np.nanmedian(np.where(valid.any(axis=1, keepdims=True), dist, 0.0), axis=1)
            scale = np.maximum(np.nan_to_num(scale), scale_floor)
            x = np.nan_to_num(dist / (tukey * scale[:, None]), nan=np.inf)
            w = np.where(x < 1.0, (1.0 - x ** 2) ** 2, 0.0) * valid
            theta, t = fit(w, theta, t)
    else:
        theta, t = fit(valid.astype(np.float64), np.zeros(n_frames), t)
    params = np.concatenate([theta[:, None], t], axis=1) if rig.translation else theta[:, None]
    few = valid.sum(axis=1) < 2
    if few.any():
        params[few] = np.nan
        if fill:
            good = np.flatnonzero(~few)
            if good.size == 0:
                params[:] = 0.0
            else:
                for k in range(params.shape[1]):
                    params[few, k] = np.interp(np.flatnonzero(few), good, params[good, k])
    return params


# ---------------------------------------------------------------------------------------------
# Build: one index per jaw bin


def jaw_bins(angles, bins: int = 3, *, overlap: float = 0.25, edges=None, spacing: str = "uniform"):
    """Core ranges and member ranges of the jaw bins.

    Parameters
    ----------
    angles : (S,) float array
        The shapes' jaw angles (the neutral's, 0, is included by the caller or not).
    bins : int
    overlap : float
        Each bin also holds shapes up to ``overlap`` x its width beyond its core on both sides.
    edges : (bins + 1,) float array, optional
        Explicit core edges (ascending); otherwise from ``spacing``.
    spacing : {"uniform", "quantile"}
        Edges uniformly spaced over the angles' range, or at quantiles of the distinct angles.

    Returns
    -------
    edges : (B + 1,) float64 ; members : (B, 2) float64
    """
    angles = np.asarray(angles, dtype=np.float64).ravel()
    if edges is None:
        if bins < 1:
            raise ValueError(f"bins must be >= 1, got {bins}")
        lo, hi = min(0.0, float(angles.min())), float(angles.max())
        if spacing == "uniform":
            edges = np.linspace(lo, hi, bins + 1)
        elif spacing == "quantile":
            # Over distinct angles: many shapes (single expressions) share the rest angle.
            edges = np.quantile(np.unique(np.concatenate([[0.0], angles])), np.linspace(0.0, 1.0, bins + 1))
            edges[0], edges[-1] = lo, hi
        else:
            raise ValueError(f"spacing must be 'quantile' or 'uniform', got {spacing!r}")
    edges = np.asarray(edges, dtype=np.float64)
    if edges.ndim != 1 or edges.size < 2 or np.any(np.diff(edges) <= 0):
        raise ValueError(f"jaw bin edges must be strictly ascending with at least two values, got {edges}")
    width = np.diff(edges)
    members = np.stack([edges[:-1] - overlap * width, edges[1:] + overlap * width], axis=1)
    return edges, members


def build_jaw_index(dataset: Dataset, layout: BundleLayout, rig: JawRig, *, bins: int = 3,
                    overlap: float = 0.25, edges=None, spacing: str = "uniform", jaw=None,
                    params=None, min_shapes: int = 8, progress: bool = False, workers: int = 1,
                    log=print) -> IndexSet:
    """One local geometric index per jaw bin, over unskinned shapes re-posed to the bin's middle.

    Parameters
    ----------
    dataset : Dataset
        Its ``jaw`` (S, P) gives each shape's jaw parameters; without it (and without ``jaw``)
        they are estimated from the shapes' jaw bundles (:func:`estimate_jaw`).
    layout : BundleLayout
    rig : JawRig
    bins, overlap, edges, spacing : see :func:`jaw_bins`
        Shapes are binned by their jaw angle; the neutral (angle 0, re-posed) is in every bin.
    jaw : (S, P) float array, optional
        Overrides ``dataset.jaw``.
    params : lgi_gpu.core.pipeline.BuildParams, optional
    min_shapes : int
        A bin holding fewer shapes is refused (ValueError: use fewer bins or more overlap).
    progress : bool
    workers : int
        Processes per index build (:func:`lgi_gpu.core.pipeline.build_index`).
    log : callable or None

    Returns
    -------
    IndexSet
        ``kind == "jaw"``; entry k has ``core`` (its frames' angle range), ``members`` (its shapes'
        angle range) and ``reference`` (the re-posing pose: the core's middle, no translation).
    """

    params = params or BuildParams()
    layout.check_against(dataset)
    if rig.n_vertices != dataset.n_vertices:
        raise ValueError(f"the rig has {rig.n_vertices} skin weights but the dataset {dataset.n_vertices} vertices")
    start = time.perf_counter()
    neutral32 = dataset.neutral.astype(np.float32)
    x0 = neutral32.astype(np.float64)
    if jaw is None:
        jaw = dataset.jaw
    if jaw is None:
        jaw = estimate_jaw(rig, x0, layout, layout.positions(x0[None] + dataset.shapes.astype(np.float64)))
        source = "estimated from the shapes' jaw bundles"
    else:
        source = "given"
    jaw = rig.params(jaw, dataset.n_shapes)

    # The basis: unskinned shapes (Eq. 2), float32 like the index's shapes; row 0 the neutral.
    basis = np.zeros((dataset.n_shapes + 1, dataset.n_vertices, 3), dtype=np.float32)
    basis[1:] = unskin_shapes(rig, x0, dataset.shapes, jaw).astype(np.float32)
    basis_jaw = np.concatenate([np.zeros((1, rig.n_params)), jaw])
    basis_names = ("neutral",) + tuple(dataset.names)

    edges, member_ranges = jaw_bins(jaw[:, 0], bins, overlap=overlap, edges=edges, spacing=spacing)
    entries = []
    for k in range(len(edges) - 1):
        lo, hi = member_ranges[k]
        members = np.flatnonzero((jaw[:, 0] >= lo) & (jaw[:, 0] <= hi)) + 1  # basis ids
        if members.size < min_shapes:
            raise ValueError(f"jaw bin {k} (angles {edges[k]:.4g} to {edges[k + 1]:.4g}, shapes from {lo:.4g} to "
                             f"{hi:.4g}) holds {members.size} shapes, fewer than {min_shapes}: use fewer bins "
                             "or more overlap")
        reference = np.zeros(rig.n_params)
        reference[0] = 0.5 * (edges[k] + edges[k + 1])
        shape_map = np.concatenate([[0], members]).astype(np.int64)
        posed_neutral, shapes = entry_neutral_and_shapes(neutral32, basis, shape_map, rig, reference)
        sub = Dataset(neutral=posed_neutral, faces=dataset.faces, uv=dataset.uv, face_uv=dataset.face_uv,
                      shapes=shapes, names=tuple(basis_names[i] for i in members), marker_region=dataset.marker_region)
        if log is not None:
            log(f"jaw bin {k}: angles [{edges[k]:.4f}, {edges[k + 1]:.4f}], reference {reference[0]:.4f}, "
                f"{members.size} shapes (angles {lo:.4f} to {hi:.4f})")
        index = build_index(sub, layout, params=params, progress=progress, workers=workers, log=log)
        entries.append(IndexEntry(name=f"jaw{k}", index=index, shape_map=shape_map, reference=reference,
                                  core=np.array([edges[k], edges[k + 1]]), members=np.array([lo, hi])))
    rest = Dataset(neutral=neutral32, faces=dataset.faces, uv=dataset.uv, face_uv=dataset.face_uv,
                   shapes=np.zeros((1, dataset.n_vertices, 3), np.float32), names=("rest",),
                   marker_region=dataset.marker_region)
    distances, full, stitching = rest_stitching_arrays(rest, layout, params.weight_method, params.weight_resolution)
    result = IndexSet(kind="jaw", entries=entries, neutral=neutral32, basis=basis, basis_names=basis_names,
                      basis_jaw=basis_jaw, rest_geodesic_distances=distances, rest_stitch=full, rig=rig,
                      params={"bins": int(len(edges) - 1), "overlap": float(overlap), "spacing": spacing,
                              "edges": [float(e) for e in edges], "jaw_source": source},
                      dataset_fingerprint=dataset.fingerprint(), layout_fingerprint=layout.fingerprint())
    result._derived["stitching"] = stitching
    if log is not None:
        log(f"jaw index: {len(entries)} bins, {time.perf_counter() - start:.1f} s")
    return result


# ---------------------------------------------------------------------------------------------
# Solve


@dataclass(frozen=True, eq=False)
class JawSolve:
    """A jaw-path solve.

    Attributes
    ----------
    result : SolveResult
        ``shape_ids`` are basis ids (0 = neutral, k = dataset shape k-1), ``weights`` their convex
        weights, ``residual`` the marker minus the local geometry's bundle point in the unskinned
        space (what the blend adds), ``simplex`` the chosen simplex in its bin's index, ``vertices``
        the skinned meshes.
    jaw : (F, P) float64
        The jaw parameters used per frame.
    estimated : bool
        Whether they were estimated from the markers.
    bins : (F,) int64
        The bin each frame was indexed in.
    """

    result: SolveResult
    jaw: np.ndarray
    estimated: bool
    bins: np.ndarray


def frame_bins(index_set: IndexSet, angles) -> np.ndarray:
    """(F,) the bin whose core range holds each angle (angles beyond the ends go to the end bins)."""
    edges = np.concatenate([[e.core[0] for e in index_set.entries], [index_set.entries[-1].core[1]]])
    return np.clip(np.searchsorted(edges, np.asarray(angles, dtype=np.float64), side="right") - 1,
                   0, len(index_set.entries) - 1)


def solve_jaw_detailed(index_set: IndexSet, markers, jaw=None, *, backend: str = "numpy", params=None,
                       estimate: dict | None = None, exact_bundles: bool = True, vertices: bool = True,
                       progress: bool = False) -> JawSolve:
    """Reconstruct a take through the jaw bins (see the module docstring).

    Parameters
    ----------
    index_set : IndexSet
        From :func:`build_jaw_index` (``kind == "jaw"``).
    markers : (F, J, 3) float array, NaN where missing
    jaw : (F, P) or (F,) float array, optional
        Jaw parameters per frame; estimated from the markers when None (:func:`estimate_jaw`).
    backend, params : as :func:`lgi_gpu.core.pipeline.solve`; the blend runs on ``backend`` too.
    estimate : dict, optional
        Keyword arguments of :func:`estimate_jaw`.
    exact_bundles : bool
        Nudge triangle bundles onto their markers after skinning (see the module docstring).
    vertices : bool
        Skip the dense blend when False.
    progress : bool

    Returns
    -------
    JawSolve
    """


    if index_set.kind != "jaw" or index_set.rig is None:
        raise ValueError(f"solve_jaw needs a jaw index set, got kind {index_set.kind!r}")
    rig = index_set.rig
    layout = index_set.layout()
    stages = as_stages(backend)
    markers = validate_markers(markers, index_set.n_bundles)
    n_frames, n_bundles = markers.shape[:2]
    estimated = jaw is None
    if estimated:
        jaw = estimate_jaw(rig, index_set.neutral, layout, markers, **(estimate or {}))
    jaw = rig.params(jaw, n_frames)
    present = ~missing_markers(markers)
    skin_b = rig.bundle_skin(layout)
    bins = frame_bins(index_set, jaw[:, 0])

    simplex = np.full((n_frames, n_bundles), -1, dtype=np.int64)
    shape_ids = np.zeros((n_frames, n_bundles, 4), dtype=np.int64)
    weights = np.zeros((n_frames, n_bundles, 4))
    weights[..., 0] = 1.0
    inside = np.zeros((n_frames, n_bundles), dtype=bool)
    for k, entry in enumerate(index_set.entries):
        frames = np.flatnonzero(bins == k)
        if frames.size == 0:
            continue
        posed = rig.repose(markers[frames], source=jaw[frames], target=entry.reference, skin=skin_b)
        # The paper's solve: the jaw path blends its simplices (method "paper" whatever params say).
        sub = solve(entry.index, posed, backend=stages, params=replace(params or SolveParams(), method="paper"),
                    vertices=False)
        simplex[frames] = sub.simplex
        shape_ids[frames] = entry.shape_map[sub.shape_ids]
        weights[frames] = sub.weights
        inside[frames] = sub.inside

    blender = index_set.blender()
    unskinned = rig.unskin(markers, jaw, skin=skin_b)
    residual = np.where(present[..., None], unskinned - blender.bundle_points(shape_ids, weights), 0.0)
    dense = (blender.blend(shape_ids, weights, residual, present, jaw, markers=markers, exact_bundles=exact_bundles,
                           backend=stages) if vertices else np.zeros((0, index_set.n_vertices, 3)))
    result = SolveResult(simplex=simplex, shape_ids=shape_ids, weights=weights, inside=inside, residual=residual,
                         present=present, vertices=dense)
    return JawSolve(result=result, jaw=jaw, estimated=estimated, bins=bins)


def solve_jaw(index_set: IndexSet, markers, jaw=None, **kwargs) -> SolveResult:
    """:func:`solve_jaw_detailed`'s :class:`SolveResult` (shape ids in the unskinned basis)."""
    return solve_jaw_detailed(index_set, markers, jaw, **kwargs).result
