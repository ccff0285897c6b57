"""Several point clouds per bundle keyed by criteria: one index per dataset tag (sections 4.1, 6).

"The shapes one uses for an open jaw could differ significantly when comparing a yawn and an angry
yell; different point clouds for sleepy, angry, happy, etc. would help to differentiate." Each tag
of :attr:`lgi_gpu.core.model.Dataset.tags` gets its own :class:`lgi_gpu.core.index.LgiIndex`, kept in an
:class:`lgi_gpu.variants.index_set.IndexSet` (``kind == "tags"``) like the jaw bins.

Which shapes a tag's cloud holds: the shapes with that tag **plus the untagged ones**
(``include_untagged=True``, the default). Untagged shapes are the ones no criterion claims (the
single expressions, in-betweens, visemes): every cloud needs them to express what is not specific
to its tag, and keeping them in every cloud means a tag only *adds* shapes, never takes the basic
vocabulary away. A shape with several tags is in several clouds. ``include_untagged=False`` makes
clouds of tagged shapes only; ``with_all=True`` adds one more entry, ``"all"``, of every shape.

Which cloud a frame uses:

* given: a tag name per frame (or one for the whole take);
* chosen by fit: every candidate cloud is solved (without the dense blend), and each frame scores
  ``cost = mean over its present bundles of (neighbour fit + projection distance)``, the same two
  terms the solve minimises per bundle (the RMS distance from each neighbouring marker to the
  chosen local geometry, from ``index.bundle_points``, and the bundle's own distance to the cloud,
  ``|residual|``). Per frame the cloud of least cost wins; ``switch_cost`` (dataset units) makes a
  change of cloud between consecutive frames cost that much, and the choice is then the least-cost
  path over the take (Viterbi), so a take does not flicker between clouds.

The chosen frames are then blended once, in the basis ids (every tag cloud shares the neutral, so
the set's rest stitching is the clouds' own).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from lgi_gpu.core.backends import as_stages
from lgi_gpu.core.model import BundleLayout, Dataset, SolveResult, missing_markers
from lgi_gpu.core.pipeline import BuildParams, SolveParams, build_index, solve, validate_markers
from lgi_gpu.variants.index_set import IndexEntry, IndexSet, entry_neutral_and_shapes

__all__ = ["TagSolve", "build_tag_index", "frame_costs", "choose_clouds", "solve_tags"]


def build_tag_index(dataset: Dataset, layout: BundleLayout, *, tags=None, include_untagged: bool = True,
                    with_all: bool = False, params=None, min_shapes: int = 4, progress: bool = False,
                    workers: int = 1, log=print) -> IndexSet:
    """One index per tag (see the module docstring for which shapes each holds).

    Parameters
    ----------
    dataset : Dataset
        With ``tags``.
    layout : BundleLayout
    tags : sequence of str, optional
        Which tags get a cloud (default all, in sorted order).
    include_untagged : bool
    with_all : bool
    params : lgi_gpu.core.pipeline.BuildParams, optional
    min_shapes : int
        A cloud with fewer shapes is refused.
    progress : bool
    workers : int
        Processes per index build (:func:`lgi_gpu.core.pipeline.build_index`).
    log : callable or None

    Returns
    -------
    IndexSet
    """

    params = params or BuildParams()
    layout.check_against(dataset)
    if not dataset.tags:
        raise ValueError("the dataset has no tags: nothing to key point clouds by")
    names = sorted(dataset.tags) if tags is None else [str(t) for t in tags]
    unknown = [t for t in names if t not in dataset.tags]
    if unknown:
        raise ValueError(f"unknown tags {unknown}; the dataset has {sorted(dataset.tags)}")
    start = time.perf_counter()
    neutral32 = dataset.neutral.astype(np.float32)
    basis = np.concatenate([np.zeros((1,) + dataset.shapes.shape[1:], np.float32),
                            dataset.shapes.astype(np.float32)])
    basis_names = ("neutral",) + tuple(dataset.names)
    tagged = np.zeros(dataset.n_shapes, dtype=bool)
    for mask in dataset.tags.values():
        tagged |= mask
    groups = [(t, dataset.tags[t] | (~tagged if include_untagged else False)) for t in names]
    if with_all:
        groups.append(("all", np.ones(dataset.n_shapes, dtype=bool)))
    entries = []
    for name, mask in groups:
        members = np.flatnonzero(mask) + 1
        if members.size < min_shapes:
            raise ValueError(f"the cloud of tag {name!r} holds {members.size} shapes, fewer than {min_shapes}")
        shape_map = np.concatenate([[0], members]).astype(np.int64)
        _, shapes = entry_neutral_and_shapes(neutral32, basis, shape_map, None, None)
        sub = Dataset(neutral=neutral32, faces=dataset.faces, uv=dataset.uv, face_uv=dataset.face_uv, shapes=shapes,
                      names=tuple(basis_names[i] for i in members), marker_region=dataset.marker_region)
        if log is not None:
            log(f"tag cloud {name!r}: {members.size} shapes")
        index = build_index(sub, layout, params=params, progress=progress, workers=workers, log=log)
        entries.append(IndexEntry(name=name, index=index, shape_map=shape_map, tag=name))
    first = entries[0].index
    # Every cloud has the same neutral, so its stitching is the rest stitching (stored once).
    distances = first.geodesic_distances
    full = (first.stitch_offsets, first.stitch_bundles, first.stitch_weights)
    result = IndexSet(kind="tags", entries=entries, neutral=neutral32, basis=basis, basis_names=basis_names,
                      basis_jaw=None, rest_geodesic_distances=distances, rest_stitch=full, rig=None,
                      params={"include_untagged": bool(include_untagged), "with_all": bool(with_all),
                              "tags": names},
                      dataset_fingerprint=dataset.fingerprint(), layout_fingerprint=layout.fingerprint())
    result._derived["stitching"] = first.stitching()
    if log is not None:
        log(f"tag index: {len(entries)} clouds, {time.perf_counter() - start:.1f} s")
    return result


def frame_costs(index, result: SolveResult, markers) -> np.ndarray:
    """(F,) per frame: mean over present bundles of (neighbour-fit RMS + projection distance).

    The neighbour fit of bundle j is the RMS distance from each present neighbouring marker to its
    point on j's chosen local geometry (``index.bundle_points``); the projection distance is
    ``|residual|`` (0 inside a simplex). A frame with no marker costs 0.
    """
    markers = np.asarray(markers, dtype=np.float64)
    present = result.present
    n_frames, n_bundles = present.shape
    counts = np.diff(index.neighbour_offsets)
    frame, bundle = np.nonzero(present)
    n = counts[bundle]
    pair = np.repeat(np.arange(frame.size), n)
    nbr = index.neighbours[np.repeat(index.neighbour_offsets[bundle], n) +
                           (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n))]
    live = present[frame[pair], nbr]
    pair, nbr = pair[live], nbr[live]
    ids = result.shape_ids[frame[pair], bundle[pair]]  # (E, 4)
    w = result.weights[frame[pair], bundle[pair]]
    surface = np.einsum("ek,ekd->ed", w, index.bundle_points[ids, nbr[:, None], :])
    squared = np.sum((surface - markers[frame[pair], nbr]) ** 2, axis=1)
    total = np.bincount(pair, weights=squared, minlength=frame.size)
    used = np.bincount(pair, minlength=frame.size)
    fit = np.sqrt(np.where(used > 0, total / np.maximum(used, 1), 0.0))
    own = np.linalg.norm(result.residual[frame, bundle], axis=1)
    cost = np.bincount(frame, weights=fit + own, minlength=n_frames)
    return cost / np.maximum(present.sum(axis=1), 1)


def choose_clouds(costs: np.ndarray, switch_cost: float = 0.0) -> np.ndarray:
    """(F,) the cloud per frame: least cost, or with ``switch_cost`` > 0 the least-cost path (Viterbi).

    Parameters
    ----------
    costs : (F, C) float array
    switch_cost : float
        Added for every change of cloud between consecutive frames. Ties go to the lower cloud.
    """
    costs = np.asarray(costs, dtype=np.float64)
    if switch_cost <= 0:
        return np.argmin(costs, axis=1)
    n_frames, n_clouds = costs.shape
    total = costs[0].copy()
    back = np.zeros((n_frames, n_clouds), dtype=np.int64)
    switch = switch_cost * (1.0 - np.eye(n_clouds))
    for f in range(1, n_frames):
        step = total[:, None] + switch  # from (rows) to (columns)
        back[f] = np.argmin(step, axis=0)
        total = step[back[f], np.arange(n_clouds)] + costs[f]
    path = np.empty(n_frames, dtype=np.int64)
    path[-1] = int(np.argmin(total))
    for f in range(n_frames - 1, 0, -1):
        path[f - 1] = back[f, path[f]]
    return path


@dataclass(frozen=True, eq=False)
class TagSolve:
    """A solve through tag clouds.

    Attributes
    ----------
    result : SolveResult
        Shape ids in basis ids (0 = neutral, k = dataset shape k-1); ``simplex`` in the chosen
        cloud's index.
    cloud : (F,) int64
        Entry used per frame; ``tags`` names them.
    tags : tuple of str
        The tag (entry name) per frame.
    costs : (F, C) float64 or None
        Every candidate's cost per frame when chosen by fit.
    """

    result: SolveResult
    cloud: np.ndarray
    tags: tuple
    costs: np.ndarray | None


def solve_tags(index_set: IndexSet, markers, tag=None, *, switch_cost: float = 0.0, candidates=None,
               backend: str = "numpy", params=None, vertices: bool = True) -> TagSolve:
    """Reconstruct a take through tag clouds.

    Parameters
    ----------
    index_set : IndexSet
        From :func:`build_tag_index`.
    markers : (F, J, 3) float array, NaN where missing
    tag : str or sequence of F str, optional
        The cloud per frame (an entry name); chosen by fit when None.
    switch_cost : float
        See :func:`choose_clouds` (dataset units, like the costs).
    candidates : sequence of str, optional
        Entries competing in the fit (default all).
    backend, params : as :func:`lgi_gpu.core.pipeline.solve` (the blend runs on ``backend`` too); the clouds
        are chosen by the paper's solve's fit costs, so ``params.method`` is always "paper" here.
    vertices : bool

    Returns
    -------
    TagSolve
    """


    params = replace(params or SolveParams(), method="paper")
    stages = as_stages(backend)

    if index_set.kind != "tags":
        raise ValueError(f"solve_tags needs a tag index set, got kind {index_set.kind!r}")
    markers = validate_markers(markers, index_set.n_bundles)
    n_frames = markers.shape[0]
    names = index_set.names
    costs = None
    subs: dict[int, SolveResult] = {}
    if tag is None:
        cands = list(range(len(names))) if candidates is None else [names.index(index_set.entry(c).name)
                                                                    for c in candidates]
        costs = np.full((n_frames, len(names)), np.inf)
        for c in cands:
            subs[c] = solve(index_set.entries[c].index, markers, backend=stages, params=params, vertices=False)
            costs[:, c] = frame_costs(index_set.entries[c].index, subs[c], markers)
        cloud = choose_clouds(costs, switch_cost)
    else:
        frame_tags = [tag] * n_frames if isinstance(tag, str) else [str(t) for t in tag]
        if len(frame_tags) != n_frames:
            raise ValueError(f"tag must be one name or one per frame ({n_frames}), got {len(frame_tags)}")
        unknown = sorted(set(frame_tags) - set(names))
        if unknown:
            raise ValueError(f"unknown tags {unknown}; the index set has clouds {list(names)}")
        cloud = np.array([names.index(t) for t in frame_tags], dtype=np.int64)
    n_bundles = index_set.n_bundles
    present = ~missing_markers(markers)
    simplex = np.full((n_frames, n_bundles), -1, dtype=np.int64)
    shape_ids = np.zeros((n_frames, n_bundles, 4), dtype=np.int64)
    weights = np.zeros((n_frames, n_bundles, 4))
    residual = np.zeros((n_frames, n_bundles, 3))
    inside = np.zeros((n_frames, n_bundles), dtype=bool)
    for c in np.unique(cloud):
        frames = np.flatnonzero(cloud == c)
        entry = index_set.entries[c]
        if c in subs:
            sub = subs[c]
            take = frames
        else:
            sub = solve(entry.index, markers[frames], backend=stages, params=params, vertices=False)
            take = slice(None)
        simplex[frames] = sub.simplex[take]
        shape_ids[frames] = entry.shape_map[sub.shape_ids[take]]
        weights[frames] = sub.weights[take]
        residual[frames] = sub.residual[take]
        inside[frames] = sub.inside[take]
    dense = (index_set.blender().blend(shape_ids, weights, residual, present, backend=stages) if vertices
             else np.zeros((0, index_set.n_vertices, 3)))
    result = SolveResult(simplex=simplex, shape_ids=shape_ids, weights=weights, inside=inside, residual=residual,
                         present=present, vertices=dense)
    return TagSolve(result=result, cloud=cloud, tags=tuple(names[c] for c in cloud), costs=costs)
