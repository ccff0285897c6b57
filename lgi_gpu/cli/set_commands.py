"""``lgi build-set`` and ``lgi solve-set``: jaw bins, tag clouds, temporal smoothing, the RBF variant.

``lgi build-set --kind jaw --out jaw.npz`` builds one index per jaw bin (:mod:`lgi_gpu.variants.jaw`);
``lgi build-set --kind tags --tags-file tags.json --out tags.npz`` one per tag (:mod:`lgi_gpu.variants.tag_clouds`).
``lgi solve-set --index FILE --markers TAKE`` solves through such a set, or a plain index, with the
options ``--jaw`` (angles per frame; default: estimated), ``--tag``/``--switch-cost`` (tag clouds),
``--smooth SECONDS [--recarry]`` (:mod:`lgi_gpu.variants.smoothing`) and ``--rbf SCALE`` (:mod:`lgi_gpu.variants.rbf`).

The same options can join ``lgi build`` / ``lgi solve``: :func:`add_set_build_options` and
:func:`add_set_solve_options` add them to a parser, :func:`wants_set_build` / :func:`wants_set_solve`
say whether the parsed arguments need this module, and :func:`build_set` / :func:`cmd_solve_set` run them.
"""

from __future__ import annotations

import argparse
import inspect
import json
import time
import zipfile
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from lgi_gpu.cli.arguments import number, whole
from lgi_gpu.core.index import IndexFileError, load_index, validate_index
from lgi_gpu.core.model import JawRig
from lgi_gpu.datasets.ict import ActorFace
from lgi_gpu.io.export import write_npz
from lgi_gpu.io.npz import NPZ_READ_ERRORS, read_error_text
from lgi_gpu.variants.rbf import RbfWeightBlend
from lgi_gpu.variants.smoothing import SmoothingWindow, smooth_solve

__all__ = ["add_parser", "add_set_build_options", "add_set_solve_options", "build_set", "cmd_solve_set",
           "wants_set_build", "wants_set_solve", "is_index_set_file"]


def _rig(spec: str, dataset):
    if spec == "actor":
        actor = ActorFace()
        if actor.n_vertices != dataset.n_vertices:
            raise ValueError(f"--rig actor is the ICT face's hinge ({actor.n_vertices} vertices); the dataset has "
                             f"{dataset.n_vertices}: give --rig a rig NPZ (origin, axis, skin_weights)")
        return JawRig.from_actor(actor)
    path = Path(spec)
    if not path.is_file():
        raise ValueError(f"--rig {spec!r} is neither 'actor' nor a rig NPZ file")
    return JawRig.read_npz(path)   # build_jaw_index checks its vertex count against the dataset's


def _with_tags(dataset, path: str):
    try:
        spec = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"--tags-file {path!r}: {exc}") from None
    if not isinstance(spec, dict):
        raise ValueError(f"--tags-file {path!r}: expected a JSON object {{tag: [shape names]}}")
    tags = {}
    for tag, names in spec.items():
        unknown = sorted(set(map(str, names)) - set(dataset.names))
        if unknown:
            raise ValueError(f"--tags-file {path!r}: tag {tag!r} names unknown shapes {unknown[:5]}")
        tags[str(tag)] = np.isin(np.array(dataset.names), [str(n) for n in names])
    return replace(dataset, tags=tags)


def wants_set_build(args) -> bool:
    """Whether ``lgi build`` options ask for an index set (``--jaw-bins`` > 0 or ``--tag-clouds``)."""
    return getattr(args, "jaw_bins", 0) > 0 or getattr(args, "tag_clouds", False)


def build_set(args, dataset, layout, params, kind: str):
    """Build and save the index set ``kind`` ("jaw" or "tags") the options describe; print a line."""
    from lgi_gpu.variants.index_set import save_index_set  # heavy, imported on use: loads potpourri3d

    start = time.perf_counter()
    if kind == "jaw":
        from lgi_gpu.variants.jaw import build_jaw_index  # heavy, imported on use: loads potpourri3d

        index_set = build_jaw_index(dataset, layout, _rig(args.rig, dataset), bins=max(1, args.jaw_bins),
                                    overlap=args.jaw_overlap, spacing=args.jaw_spacing, params=params,
                                    progress=not args.quiet, workers=getattr(args, "workers", 1))
    else:
        from lgi_gpu.variants.tag_clouds import build_tag_index  # heavy, imported on use: loads potpourri3d

        if args.tags_file:
            dataset = _with_tags(dataset, args.tags_file)
        index_set = build_tag_index(dataset, layout, include_untagged=not args.no_untagged, with_all=args.with_all,
                                    params=params, progress=not args.quiet, workers=getattr(args, "workers", 1))
    path = save_index_set(index_set, args.out)
    print(f"built {index_set.n_entries} {kind} indexes in {time.perf_counter() - start:.1f} s; wrote {path} "
          f"({path.stat().st_size / 1e6:.1f} MB)")
    return 0


def cmd_build_set(args) -> int:
    from lgi_gpu.cli.common import (  # heavy, imported on use: loads potpourri3d
        check_build_paths,
        load_dataset,
        load_layout,
        warn_static_bundles,
    )
    from lgi_gpu.core.pipeline import BuildParams  # heavy, imported on use: loads potpourri3d

    check_build_paths(args)
    dataset = load_dataset(args.dataset, args.poses)
    layout = load_layout(args.layout, dataset)
    layout.check_against(dataset)
    warn_static_bundles(dataset, layout)
    params = BuildParams(weight_method=args.weights, weight_resolution=args.weight_resolution)
    return build_set(args, dataset, layout, params, args.kind)


def _load_any(path):
    """(index set or None, plain index or None) from an index or index-set file."""
    from lgi_gpu.variants.index_set import load_index_set  # heavy, imported on use: loads potpourri3d

    try:
        index_set = load_index_set(path)
    except IndexFileError as exc:
        if "not an lgi_gpu index set" not in str(exc):
            raise ValueError(str(exc)) from None
    else:
        for entry in index_set.entries:  # ids in range, no NaN: as load_index checks a plain index
            try:
                validate_index(entry.index, f"index set file {str(path)!r}, entry {entry.name!r},")
            except IndexFileError as exc:
                raise ValueError(str(exc)) from None
        return index_set, None
    try:
        return None, load_index(path)
    except IndexFileError as exc:
        raise ValueError(str(exc)) from None


def _per_frame(path: str, n_frames: int, what: str) -> list[str]:
    text = Path(path).read_text().split()
    if len(text) != n_frames:
        raise ValueError(f"{what} {path!r} has {len(text)} entries for {n_frames} frames")
    return text


def read_jaw_parameters(path: str) -> np.ndarray:
    """``--jaw``: the jaw's parameters per frame from a text file (a line a frame) or a ``.npy`` array."""
    source = Path(path)
    if not source.is_file():
        raise ValueError(f"--jaw {path!r}: no such file")
    how = "write a line per frame (the angle, then the slide if the rig has one), or a .npy array"
    try:
        if source.suffix.lower() == ".npy":
            jaw = np.load(source, allow_pickle=False)
            if not isinstance(jaw, np.ndarray):   # np.load opens a zip, whatever its name, as an NpzFile
                jaw.close()
                raise ValueError("an NPZ archive, not a .npy array")
        else:
            jaw = np.loadtxt(source, ndmin=1)
    except (*NPZ_READ_ERRORS, ValueError) as exc:   # a damaged .npy fails as an archive member would
        raise ValueError(f"--jaw {path!r}: not jaw parameters ({read_error_text(exc)}); {how}") from None
    if jaw.dtype.kind not in "fiu" or jaw.ndim > 2 or not np.isfinite(jaw).all():
        raise ValueError(f"--jaw {path!r}: jaw parameters must be finite numbers, got {jaw.dtype} {jaw.shape}; {how}")
    return jaw.astype(np.float64)


def _set_proxy(index_set):
    """What the take reader and stabiliser read of an index: rest bundle points of every shape, and
    where the markers sit relative to them."""
    layout = index_set.layout()
    blender = index_set.blender()
    n = index_set.basis.shape[0]
    ids = np.arange(n)[:, None, None].repeat(layout.n_bundles, axis=1)
    points = blender.bundle_points(ids, np.ones(ids.shape))
    if index_set.rig is not None and index_set.basis_jaw is not None:
        points = index_set.rig.skin(points, index_set.basis_jaw, skin=index_set.rig.bundle_skin(layout))
    first = index_set.first
    return SimpleNamespace(bundle_names=first.bundle_names, bundle_points=points, bundle_offsets=first.bundle_offsets,
                           faces=first.faces, uv=first.uv, face_uv=first.face_uv)


def is_index_set_file(path) -> bool:
    """Whether ``path`` is an index-set file (an NPZ with a manifest), without loading it."""

    try:
        with zipfile.ZipFile(path) as archive:
            return "manifest.npy" in archive.namelist()
    except NPZ_READ_ERRORS:
        return False


def wants_set_solve(args) -> bool:
    """Whether ``lgi solve`` should go through :func:`cmd_solve_set`: an index set or a set option."""
    return bool(getattr(args, "smooth", None) is not None or getattr(args, "rbf", 0.0) or getattr(args, "jaw", None)
                or getattr(args, "tag", None) or is_index_set_file(args.index))


def cmd_solve_set(args) -> int:
    from lgi_gpu.cli.capture_support import (  # heavy, imported on use: loads potpourri3d
        check_solve_paths,
        read_take_for_solve,
        warn_empty_frames,
        write_take_outputs,
    )
    from lgi_gpu.cli.common import (  # heavy, imported on use: loads potpourri3d
        check_finite_vertices,
        warn,
        write_frame_objs,
    )
    from lgi_gpu.core.pipeline import SolveParams, solve  # heavy, imported on use: loads potpourri3d
    from lgi_gpu.variants.index_set import Blender  # heavy, imported on use: loads potpourri3d

    check_solve_paths(args)  # before any work: no output overwrites an input, every output can be written
    index_set, index = _load_any(args.index)
    reader = _set_proxy(index_set) if index_set is not None else index
    if args.tag and (index_set is None or index_set.kind != "tags"):
        raise ValueError("--tag needs a tag index set (lgi build-set --kind tags)")
    if args.jaw and (index_set is None or index_set.kind != "jaw"):
        raise ValueError("--jaw needs a jaw index set (lgi build-set --kind jaw)")
    if args.recarry and args.smooth is None:
        raise ValueError("--recarry needs --smooth")
    take = read_take_for_solve(reader, args)
    markers = take.markers
    empty = warn_empty_frames(take, args.out, warn)
    # The variants (--smooth, --rbf, --jaw, --tag) work on the paper's simplices and weights.
    params = SolveParams(method="paper", temporal_weight=args.temporal_weight)
    # --smooth and --rbf blend again from the solve's weights: the solve's own blend would be thrown away.
    blend = not args.rbf and args.smooth is None
    extra = {}
    start = time.perf_counter()
    jaw = None
    if index is not None:
        result = solve(index, markers, backend=args.backend, params=params, vertices=blend)
        blender = Blender.from_index(index)
    elif index_set.kind == "jaw":
        from lgi_gpu.variants.jaw import solve_jaw_detailed  # heavy, imported on use: loads potpourri3d

        given = None
        if args.jaw:
            given = read_jaw_parameters(args.jaw)
        solved = solve_jaw_detailed(index_set, markers, jaw=given, backend=args.backend, params=params,
                                    vertices=blend)
        result, jaw, blender = solved.result, solved.jaw, index_set.blender()
        extra = {"jaw": jaw, "jaw_bin": solved.bins}
    else:
        from lgi_gpu.variants.tag_clouds import solve_tags  # heavy, imported on use: loads potpourri3d

        tag = None
        if args.tag:
            tag = _per_frame(args.tag[1:], markers.shape[0], "--tag") if args.tag.startswith("@") else args.tag
        solved = solve_tags(index_set, markers, tag=tag, switch_cost=args.switch_cost, backend=args.backend,
                            params=params, vertices=blend)
        result, blender = solved.result, index_set.blender()
        extra = {"cloud": solved.cloud, "cloud_names": np.array(index_set.names)}
    smoothed = ""
    if args.smooth is not None:  # the window in seconds becomes frames at the take's own rate
        result = smooth_solve(blender, result, markers, window=args.smooth.frames_at(take.fps), recarry=args.recarry,
                              jaw=jaw, backend=args.backend, progress=not args.quiet)
        smoothed = f"; smoothed over {args.smooth.describe(take.fps)}"
    vertices = result.vertices
    if args.rbf:

        vertices = RbfWeightBlend(blender, width_scale=args.rbf).solve(result, markers, jaw=jaw)
        result = replace(result, vertices=vertices)
    seconds = time.perf_counter() - start
    names = index_set.basis_names if index_set is not None else index.shape_names
    check_finite_vertices(vertices, args.out)
    write_npz(Path(args.out), vertices=vertices.astype(np.float32), simplex=result.simplex,
              shape_ids=result.shape_ids, weights=result.weights, inside=result.inside, residual=result.residual,
              present=result.present, bundle_names=reader.bundle_names, shape_names=np.array(names), empty_frames=empty,
              **extra)
    print(f"solved {result.n_frames} frames in {seconds:.1f} s ({result.n_frames / max(seconds, 1e-9):.1f} frames/s); "
          f"{100 * result.inside[result.present].mean():.1f}% of present markers inside a tet (inside one of their "
          f"bundle's dataset tetrahedra; the rest were projected onto the nearest one){smoothed}; wrote {args.out}")
    if args.obj_dir:
        paths = write_frame_objs(args.obj_dir, vertices, reader, range(0, result.n_frames, max(1, args.obj_every)))
        print(f"wrote {len(paths)} OBJ files to {args.obj_dir}")
    write_take_outputs(args, result, reader, take)
    return 0


def add_set_build_options(p) -> None:
    """Index-set options of a build parser (``lgi build-set``, or ``lgi build`` once wired)."""
    from lgi_gpu.variants.jaw import build_jaw_index  # heavy, imported on use: loads potpourri3d

    jaw_defaults = inspect.signature(build_jaw_index).parameters
    p.add_argument("--rig", default="actor", help="jaw: 'actor' (the ICT actor's hinge) or an NPZ with origin, axis, "
                                                  "skin_weights (and optional translation)")
    p.add_argument("--jaw-bins", type=whole(0), default=0, help="jaw: number of jaw-angle bins (build-set --kind jaw: "
                                                           "default 1; lgi build: 0 = a plain index)")
    p.add_argument("--jaw-overlap", type=number(0.0), default=jaw_defaults["overlap"].default,
                   help="jaw: bin overlap, a fraction of a bin's width (default %(default)s)")
    p.add_argument("--jaw-spacing", choices=("uniform", "quantile"), default=jaw_defaults["spacing"].default,
                   help="jaw: bin edges (default %(default)s)")
    p.add_argument("--tag-clouds", action="store_true", help="one index per dataset tag (lgi build)")
    p.add_argument("--tags-file", help="tags: JSON {tag: [shape names]} (default: the dataset's own tags)")
    p.add_argument("--no-untagged", action="store_true", help="tags: clouds of tagged shapes only")
    p.add_argument("--with-all", action="store_true", help="tags: also a cloud 'all' of every shape")


def _smooth_window(text: str) -> SmoothingWindow:
    """``--smooth``'s argparse type: seconds or ``Nf`` frames, refused in one line otherwise."""
    try:
        return SmoothingWindow.parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_set_solve_options(p) -> None:
    """Index-set, smoothing and RBF options of a solve parser (``lgi solve-set``, or ``lgi solve``)."""
    from lgi_gpu.variants.tag_clouds import solve_tags  # heavy, imported on use: loads potpourri3d

    p.add_argument("--jaw", help="jaw set: a text or .npy file of jaw angles per frame (default: estimated)")
    p.add_argument("--tag", help="tag set: the cloud for every frame, or @FILE with one tag per frame "
                                 "(default: chosen per frame by fit)")
    p.add_argument("--switch-cost", type=number(0.0),
                   default=inspect.signature(solve_tags).parameters["switch_cost"].default,
                   help="tag set, chosen by fit: cost (dataset units) of changing clouds between frames "
                        "(default %(default)s)")
    p.add_argument("--smooth", type=_smooth_window, default=None, metavar="SECONDS",
                   help="paper's solve: moving average of each marker's shape weights over SECONDS (e.g. 0.1), "
                        "the odd number of frames nearest at the take's frame rate; or an odd number of "
                        "frames as 5f (default: no smoothing)")
    p.add_argument("--recarry", action="store_true", help="with --smooth: pass through the markers again")
    p.add_argument("--rbf", type=number(0.0), default=0.0, metavar="SCALE",
                   help="RBF variant: Gaussian width SCALE x the mean bundle spacing (0: natural neighbours)")


def add_parser(subparsers) -> None:
    from lgi_gpu.cli.capture_support import add_take_options  # heavy, imported on use: loads potpourri3d
    from lgi_gpu.cli.common import (  # heavy, imported on use: loads potpourri3d
        add_backend_option,
        add_dataset_options,
        add_solve_io_options,
        add_temporal_weight_option,
        add_weight_options,
        add_workers_option,
    )

    p = subparsers.add_parser("build-set", help="build several indexes in one file: jaw bins or tag clouds")
    p.add_argument("--kind", choices=("jaw", "tags"), required=True)
    add_dataset_options(p)
    p.add_argument("--out", default="index_set.npz")
    add_weight_options(p)
    add_set_build_options(p)
    add_workers_option(p, "processes per index build (0: every core)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_build_set)

    p = subparsers.add_parser("solve-set", help="solve a take through an index set (or an index) with jaw, tag, "
                                                "smoothing or RBF options")
    add_solve_io_options(p, "an index-set file (lgi build-set) or an index file (lgi build)")
    add_temporal_weight_option(p)
    add_set_solve_options(p)
    add_take_options(p)
    add_backend_option(p)
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_solve_set)
