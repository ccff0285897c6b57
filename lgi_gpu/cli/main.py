"""The ``lgi`` command and its subcommands (``lgi --help`` lists them).

Every error a user can cause (a bad file, wrong markers, a stale index, a bad option) ends in one line
``lgi COMMAND: error: ...`` and exit status 2, never a traceback; Ctrl-C ends in one line and exit status 130.
Paths are checked before any work: an output that is an input, a folder where a file goes (or the
reverse), a folder that cannot be written.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from lgi_gpu.cli import batch, capture, preview, render, report, set_commands
from lgi_gpu.cli.arguments import LgiArgumentParser, number, whole
from lgi_gpu.cli.capture_support import (
    add_take_options,
    check_solve_paths,
    read_take_for_solve,
    take_result_arrays,
    warn_empty_frames,
    write_take_outputs,
)
from lgi_gpu.cli.common import (
    SOLVE_DEFAULTS,
    UNITS_PER_MM,
    VERIFY_THRESHOLD,
    add_backend_option,
    add_dataset_options,
    add_method_options,
    add_solve_io_options,
    add_temporal_weight_option,
    add_weight_options,
    add_workers_option,
    check_build_paths,
    check_finite_vertices,
    load_dataset,
    load_layout,
    warn,
    warn_static_bundles,
    write_frame_objs,
)
from lgi_gpu.core.index import load_index, save_index
from lgi_gpu.core.pipeline import BuildParams, SolveParams, build_index, solve
from lgi_gpu.datasets.ict import HELD_OUT_TAKE, ActorFace, default_dataset, embedded_take_names, load_embedded_take
from lgi_gpu.datasets.layouts import default_layout, save_layout
from lgi_gpu.evaluation.metrics import bundle_residual, vertex_errors
from lgi_gpu.evaluation.verify import verify_index
from lgi_gpu.io.atomic import check_output_dir
from lgi_gpu.io.export import write_npz
from lgi_gpu.io.markers import corrupt_markers, write_markers

__all__ = ["main", "build_parser", "save_result", "solve_params"]



DESCRIPTION = "lgi: a dense face mesh per frame from sparse facial markers, by local geometric indexing."


def save_result(path, result, index, **extra) -> Path:
    """Write a solve result as NPZ (no pickle), atomically.

    ``empty_frames`` (F,) bool marks the frames without any marker (their mesh is the neutral).
    """
    path = Path(path)
    check_finite_vertices(result.vertices, path)
    arrays = result.file_arrays(index.bundle_names, index.shape_names)
    arrays.update(extra)
    write_npz(path, **arrays)
    return path


def solve_summary(result) -> str:
    """What the solve did at the markers, in one clause: the fit's residual and noise, or the paper's tets."""
    if result.method == "fit":
        gap = np.linalg.norm(result.residual[result.present], axis=1) / UNITS_PER_MM
        p95 = float(np.percentile(gap, 95)) if gap.size else float("nan")
        return (f"noise {result.noise_mm[0]:g} / {result.noise_mm[1]:g} mm (across / along depth), bundle "
                f"residual p95 {p95:.2f} mm")
    return (f"{100 * result.inside[result.present].mean():.1f}% of present markers inside a tet (the marker lies "
            "inside one of its bundle's dataset tetrahedra, so the blend of its four shapes passes through it; the rest "
            "lie outside every tet and were projected onto the nearest one, their offset carried)")


def solve_params(args):
    """SolveParams from ``lgi solve``'s options."""

    return SolveParams(method=args.method, noise_mm=args.noise_mm, depth_axis=args.depth_axis,
                       temporal_filter=args.temporal_filter, gap_estimates=args.gap_estimates,
                       motion_scale=args.motion_scale, mode_weight=args.mode_weight,
                       temporal_weight=args.temporal_weight)


def noise_option(text: str):
    """``--noise-mm``: "auto", or ACROSS,DEPTH in mm (one number: the same on every axis)."""

    if text.strip().lower() == "auto":
        return None
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not 'auto' or ACROSS,DEPTH in mm") from None
    if len(values) == 1:
        values = values * 2
    if len(values) != 2 or not all(np.isfinite(v) and v >= 0 for v in values):
        raise argparse.ArgumentTypeError(f"must be 'auto' or two finite numbers >= 0 (ACROSS,DEPTH mm), got {text!r}")
    return (values[0], values[1])


def cmd_build(args) -> int:
    check_build_paths(args)
    dataset = load_dataset(args.dataset, args.poses, progress=not args.quiet)
    layout = load_layout(args.layout, dataset)
    layout.check_against(dataset)
    warn_static_bundles(dataset, layout)

    params = BuildParams(weight_method=args.weights, weight_resolution=args.weight_resolution)
    if set_commands.wants_set_build(args):  # jaw bins or tag clouds: several indexes in one file
        return set_commands.build_set(args, dataset, layout, params, "jaw" if args.jaw_bins > 0 else "tags")
    index = build_index(dataset, layout, params=params, progress=not args.quiet, workers=args.workers)
    path = save_index(index, args.out)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")
    return 0


def cmd_solve(args) -> int:
    check_solve_paths(args)  # before any work: no output overwrites an input, every output can be written
    if set_commands.wants_set_solve(args):  # an index set, --smooth or --rbf
        return set_commands.cmd_solve_set(args)

    index = load_index(args.index)
    take = read_take_for_solve(index, args)  # C3D/TRC/CSV/NPZ, --mapping/--units/--stabilise/--fill-gaps
    markers = take.markers
    empty = warn_empty_frames(take, args.out, warn)
    start = time.perf_counter()
    result = solve(index, markers, backend=args.backend, progress=not args.quiet, params=solve_params(args),
                   fps=float(take.fps))
    seconds = max(time.perf_counter() - start, 1e-9)
    save_result(args.out, result, index, empty_frames=empty, **take_result_arrays(take))
    print(f"solved {result.n_frames} frames in {seconds:.1f} s ({result.n_frames / seconds:.1f} frames/s, "
          f"{result.method} solve); {solve_summary(result)}; wrote {args.out}")
    if args.obj_dir:
        frames = range(0, result.n_frames, max(1, args.obj_every))
        paths = write_frame_objs(args.obj_dir, result.vertices, index, frames)
        print(f"wrote {len(paths)} OBJ files to {args.obj_dir}")
    write_take_outputs(args, result, index, take)  # --usd, --head-motion
    return 0


def cmd_verify(args) -> int:
    if args.index:
        index = load_index(args.index)
    else:
        dataset = load_dataset(args.dataset, args.poses)
        layout = load_layout(args.layout, dataset)
        layout.check_against(dataset)
        warn_static_bundles(dataset, layout)
        index = build_index(dataset, layout, progress=not args.quiet)
    if not args.quiet:
        print(f"verifying {index.n_shapes - 1} shapes of {index.n_bundles} bundles (backend {args.backend})",
              flush=True)
    threshold = {} if args.threshold_mm is None else {"threshold": args.threshold_mm * UNITS_PER_MM}
    report = verify_index(index, backend=args.backend, progress=not args.quiet, **threshold)
    for line in report.lines(UNITS_PER_MM):
        print(line)
    return 0 if report.passed else 1


def _check_demo_args(args):
    """Before any work: the take exists, the frame count fits it, the output folder can be written."""

    known = [n for n in embedded_take_names()]
    if args.take not in known:
        raise ValueError(f"--take {args.take!r} is not an embedded take; known takes: {', '.join(known)}")
    available = load_embedded_take(args.take).weights.shape[0]
    if args.frames > available:
        raise ValueError(f"--frames {args.frames}: the take {args.take} has {available} frames; give at most that")
    check_output_dir(args.out, "--out")


def cmd_demo(args) -> int:
    _check_demo_args(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print("1/4 dataset: the ICT face driven by the embedded alex_rom_3 range-of-motion take")
    dataset = default_dataset()
    layout = default_layout(dataset)
    save_layout(layout, out / "layout.json")
    print(f"    {dataset.n_shapes} shapes, {dataset.n_vertices} vertices, {layout.n_bundles} markers")
    print("2/4 index build")
    index = build_index(dataset, layout, progress=not args.quiet)
    save_index(index, out / "index.npz")
    print("3/4 verification: every dataset shape from its own bundles", flush=True)
    report = verify_index(index, backend=args.backend, progress=not args.quiet)
    for line in report.lines(UNITS_PER_MM):
        print("    " + line)
    print(f"4/4 held-out take {args.take}: {args.frames} frames, markers with 0.5 mm noise and occlusion gaps")
    take = load_embedded_take(args.take)
    weights = take.weights[: args.frames]
    truth = dataset.neutral[None].astype(np.float64) + ActorFace().displacements(weights)
    clean = layout.positions(truth)
    markers = corrupt_markers(clean, seed=0)
    write_markers(out / "markers.npz", markers, layout.names)
    start = time.perf_counter()
    result = solve(index, markers, backend=args.backend, progress=not args.quiet, fps=float(take.fps))
    seconds = max(time.perf_counter() - start, 1e-9)
    save_result(out / "result.npz", result, index)
    errors = vertex_errors(result.vertices, truth, dataset.marker_region)
    residual = bundle_residual(layout, result.vertices, markers)
    print(f"    solved {result.n_frames} frames in {seconds:.1f} s ({result.n_frames / seconds:.1f} frames/s, "
          f"backend {args.backend}, {result.method} solve); {solve_summary(result)}")
    print(f"    vertex error vs ground truth (narrow face): mean {errors['mean']:.3f} mm, p95 {errors['p95']:.3f} mm, "
          f"max {errors['max']:.3f} mm; bundle residual max {residual['max']:.2e} mm")
    frames = list(range(0, result.n_frames, max(1, args.frames // 10)))
    write_frame_objs(out / "obj", result.vertices, index, frames, prefix="lgi")
    write_frame_objs(out / "obj", truth, index, frames, prefix="truth")
    print(f"wrote {out}/: index.npz, layout.json, markers.npz, result.npz, obj/lgi_*.obj and obj/truth_*.obj "
          f"({len(frames)} frames each)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = LgiArgumentParser(prog="lgi", usage="lgi [-h] COMMAND ...", description=DESCRIPTION,
                               formatter_class=argparse.RawDescriptionHelpFormatter)
    # prog: the subcommands' usage and errors say "lgi solve", not the top-level usage string.
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", help=argparse.SUPPRESS,
                                parser_class=LgiArgumentParser, prog="lgi")

    def common(p, backend=True):
        p.add_argument("--quiet", action="store_true", help="no progress bars")
        if backend:
            add_backend_option(p)

    p = sub.add_parser("build", help="build an index file from a dataset and a marker layout")
    add_dataset_options(p)
    p.add_argument("--out", default="index.npz")
    add_weight_options(p)
    add_workers_option(p, "processes tetrahedralising bundles: 0 (default) every core, 1 in this process; the index "
                          "is identical whatever the number (also for index sets: --jaw-bins, --tag-clouds)")
    set_commands.add_set_build_options(p)
    common(p, backend=False)
    p.set_defaults(func=cmd_build)

    p = sub.add_parser("solve", help="reconstruct a take's frames from its markers")
    add_solve_io_options(p)
    add_method_options(p)
    p.add_argument("--noise-mm", type=noise_option, default=SOLVE_DEFAULTS.noise_mm, metavar="auto|ACROSS,DEPTH",
                   help="marker noise in mm across and along the depth axis (default auto: estimated from the take; "
                        "0,0: exact markers, passed through)")
    add_temporal_weight_option(p, "--method paper: ")
    set_commands.add_set_solve_options(p)
    add_take_options(p)
    common(p)
    p.set_defaults(func=cmd_solve)

    p = sub.add_parser("verify", help="reconstruct every dataset shape from its own bundles")
    p.add_argument("--index", help="an index file; default: build one from --dataset/--layout")
    add_dataset_options(p)
    p.add_argument("--threshold-mm", type=number(0.0, strict=True), default=None,
                   help="a distinguishable shape fails above this max vertex error (mm; default "
                        f"{VERIFY_THRESHOLD / UNITS_PER_MM:g}, lgi_gpu.evaluation.verify.verify_index's)")
    common(p)
    p.set_defaults(func=cmd_verify)

    p = sub.add_parser("demo", help="the whole job on the embedded default dataset")
    p.add_argument("--out", default="lgi_demo")
    p.add_argument("--take", default=HELD_OUT_TAKE,
                   help="embedded take to reconstruct (default %(default)s, held out from the dataset)")
    p.add_argument("--frames", type=whole(1), default=300, help="frames of the take to reconstruct")
    common(p)
    p.set_defaults(func=cmd_demo)

    for module in (batch, capture, render, report, preview, set_commands):  # each adds its subcommands
        module.add_parser(sub)
    width = max(len(name) for name in sub.choices) + 2
    helps = {action.dest: action.help for action in sub._choices_actions}
    parser.epilog = "commands (lgi COMMAND --help for each):\n" + "\n".join(
        f"  {name:<{width}}{' '.join(str(helps.get(name, '')).split())}" for name in sub.choices)
    parser.set_defaults(command_parsers=sub.choices)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args, unknown = parser.parse_known_args(argv)
    if unknown:  # refused by the subcommand's parser, so the line says "lgi solve", as typed
        args.command_parsers[args.command].error(f"unrecognized arguments: {' '.join(unknown)}")
    try:
        return args.func(args)
    except KeyboardInterrupt:  # Ctrl-C: every file written so far is whole (atomic writes), none half-written
        print(f"\nlgi {args.command}: interrupted; nothing half-written is left (every output is written whole "
              "or not at all)", file=sys.stderr)
        return 130
    except (ValueError, OSError) as exc:  # bad input, or a path that cannot be read or written: one line
        print(f"lgi {args.command}: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
