"""``lgi report``: the HTML comparison report."""

from __future__ import annotations

import json
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from lgi_gpu.cli.arguments import whole
from lgi_gpu.cli.capture_support import read_take_for_solve
from lgi_gpu.cli.common import DEFAULT_POSES
from lgi_gpu.core.index import load_index
from lgi_gpu.core.pipeline import build_index
from lgi_gpu.datasets.ict import HELD_OUT_TAKE, default_dataset, load_embedded_take
from lgi_gpu.datasets.layouts import default_layout
from lgi_gpu.evaluation.metrics import format_table
from lgi_gpu.io.atomic import atomic_open
from lgi_gpu.viz import methods as m
from lgi_gpu.viz.report import compute_report, metrics_json, write_html


def cmd_report(args) -> int:
    start = time.perf_counter()
    build_seconds = None
    if args.index:
        index = load_index(args.index)
        print(f"index {args.index}: {index.n_bundles} bundles, {index.n_shapes - 1} shapes")
    else:
        print(f"building the default index ({args.poses} range-of-motion poses, default layout) ...")
        dataset = default_dataset(n_poses=args.poses)
        t0 = time.perf_counter()
        index = build_index(dataset, default_layout(dataset), progress=not args.quiet)
        build_seconds = time.perf_counter() - t0
    take = _file_take(index, args) if _is_take_file(args.take) else \
        m.embedded_take(index, args.take, frames=args.frames, start=args.start, seed=args.seed)
    params, tuning = None, None
    if args.tune:
        tune_take = m.embedded_take(index, args.tune_take, frames=args.tune_frames,
                                    step=max(1, _take_length(args.tune_take) // max(1, args.tune_frames)),
                                    seed=args.seed + 1)
        if args.tune_take == args.take:
            raise ValueError("--tune-take must differ from --take: a baseline tuned on the reported take is favoured")
        print(f"tuning the baselines on {args.tune_take} ({args.tune_frames} frames); this takes minutes ...")
        params, scores = m.tune_baselines(index, tune_take.markers, tune_take.truth)
        tuning = (f"tuned in this run on take {args.tune_take} ({args.tune_frames} frames spread over the take), "
                  "minimising mean vertex error; scores (mm): "
                  + "; ".join(f"{m.LABELS[k]}: " + ", ".join(f"{v:g} -> {s:.3f}" for v, s in sc.items())
                              for k, sc in scores.items()))
    report = compute_report(index, take, params=params, backend=args.backend, build_seconds=build_seconds,
                            tuning=tuning)
    out = Path(args.out)
    path = write_html(report, out / "report.html", n_worst=args.worst)
    with atomic_open(out / "metrics.json", "w", encoding="utf-8") as stream:
        json.dump(metrics_json(report), stream, indent=1, default=float)

    print(format_table(report["rows"], [("label", "method"), ("mean", "mean mm"), ("p95", "p95 mm"),
                                        ("max", "max mm"), ("residual_max", "residual max mm"),
                                        ("jitter", "jitter"), ("folded_frames", "frames with folds"),
                                        ("fps", "frames/s")]), end="")
    print(f"ground-truth jitter {report['truth_jitter']:.4f} mm/frame^2")
    print(f"wrote {path} and metrics.json ({time.perf_counter() - start:.0f} s)")
    return 0


TAKE_SUFFIXES = (".c3d", ".trc", ".csv", ".npz")


def _is_take_file(spec: str) -> bool:
    """Whether ``--take`` names a marker file (a path with a take suffix) rather than an embedded take."""
    return Path(spec).suffix.lower() in TAKE_SUFFIXES or Path(spec).is_file()


def _file_take(index, args) -> m.Take:
    """``--take FILE``: read as ``lgi solve`` reads it (``--mapping``, ``--units``, ``--stabilise``), the
    ``--frames`` frames from ``--start``; no ground truth, so the page reports the bundle residual and
    jitter, not a vertex error."""


    read = read_take_for_solve(index, SimpleNamespace(markers=args.take, mapping=args.mapping, units=args.units,
                                                       fps=None, stabilise=args.stabilise, skip_frame_check=False))
    if not 0 <= args.start < read.n_frames:
        raise ValueError(f"{args.take}: --start {args.start} is outside the take's {read.n_frames} frames")
    numbers = np.arange(args.start, min(read.n_frames, args.start + max(1, args.frames)))
    return m.Take(name=Path(args.take).name, markers=read.markers[numbers], fps=read.fps, frames=numbers)


def _take_length(name: str) -> int:
    return load_embedded_take(name).n_frames


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("report", help="LGI and the baselines on one take: a self-contained HTML report",
                              description="Run a take through LGI and the baselines (blendshape fits on the dataset "
                                          "shapes and on the 53 ICT expressions, RBF interpolation) and write "
                                          "report.html: error table, error over time, heatmaps at the worst "
                                          "frames, index statistics. No arguments: the embedded default.")
    p.add_argument("--index", help="an index file built from the default dataset (default: build one)")
    p.add_argument("--poses", type=whole(1), default=DEFAULT_POSES,
                   help="range-of-motion poses when building (default %(default)s)")
    p.add_argument("--take", default=HELD_OUT_TAKE,
                   help="embedded take to reconstruct (default %(default)s, held out), or a take file lgi solve reads "
                        "(C3D, TRC, CSV, NPZ: no ground truth, so bundle residual and jitter are reported)")
    p.add_argument("--mapping", help="with a take file: the mapping of its labels to the index's bundles")
    p.add_argument("--units", choices=("mm", "cm", "m"), help="with a take file: its units (default: what it says)")
    p.add_argument("--stabilise", action="store_true", help="with a take file: remove the head motion, as lgi solve "
                                                            "--stabilise does")
    p.add_argument("--frames", type=int, default=60, help="frames of the take (default 60, about 3 minutes in all)")
    p.add_argument("--start", type=int, default=0, help="first frame of the take")
    p.add_argument("--seed", type=int, default=0, help="seed of the marker noise and occlusions")
    p.add_argument("--tune", action="store_true", help="re-tune the baselines on --tune-take (slow) instead of "
                                                       "the recorded tuning")
    p.add_argument("--tune-take", default="alex_rom_4")
    p.add_argument("--tune-frames", type=int, default=30)
    p.add_argument("--worst", type=int, default=3, help="worst frames to render as heatmaps")
    p.add_argument("--backend", default="auto", help="LGI backend (default auto: the best available)")
    p.add_argument("--out", default="lgi_report", help="folder for report.html and metrics.json")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_report)
