"""``lgi batch``: many takes on Ray, one cache per take."""

from __future__ import annotations

import sys
from pathlib import Path

from lgi_gpu.batch.runner import BatchError, BatchSettings, expand_takes, run_batch, settings_from_args
from lgi_gpu.capture.takes import MARKER_SUFFIXES
from lgi_gpu.cli.arguments import number, whole
from lgi_gpu.cli.capture_support import add_reading_options
from lgi_gpu.cli.common import add_temporal_weight_option
from lgi_gpu.core.backends import BACKENDS
from lgi_gpu.core.index import load_index
from lgi_gpu.core.pipeline import SOLVE_METHODS


def cmd_batch(args) -> int:

    specs = list(args.takes)
    if args.takes_from:
        lines = Path(args.takes_from).read_text().splitlines()
        specs += [line.strip() for line in lines if line.strip() and not line.lstrip().startswith("#")]
    if not specs:
        raise ValueError("no takes given: list marker files or glob patterns, or --takes-from FILE")
    takes = expand_takes(specs)
    index = load_index(args.index)
    settings = settings_from_args(args)
    try:
        report = run_batch(index, takes, args.out_dir, settings=settings, address=args.address,
                           num_cpus=args.num_cpus, num_gpus=args.num_gpus, force=args.force,
                           log=None if args.quiet else print, mapping=args.mapping, units=args.units,
                           sync_outputs=not args.no_sync)
    except BatchError as exc:
        print(f"lgi batch: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # Ray is shut down by run_batch; every output on disk is whole
        print("lgi batch: interrupted; the outputs written so far are complete and kept: run the same command "
              "again to solve the rest", file=sys.stderr)
        return 130
    for outcome in report.failed:
        print(f"lgi batch: {outcome.line()}", file=sys.stderr)
    print(report.summary())
    return 1 if report.failed else 0


def add_parser(subparsers) -> None:
    defaults = BatchSettings()
    p = subparsers.add_parser("batch", help="solve many takes on Ray, one output per take",
                              description="Solve many takes on Ray (local by default, or a cluster at --address); "
                                          "writes <out-dir>/<take stem>.npz per take and skips finished ones.")
    p.add_argument("takes", nargs="*", help=f"marker files ({', '.join(MARKER_SUFFIXES)}) or quoted glob patterns "
                                            "('takes/**/*.npz'), read as lgi solve reads them")
    p.add_argument("--takes-from", help="a file listing takes or patterns, one a line")
    p.add_argument("--index", required=True)
    p.add_argument("--out-dir", required=True)
    add_reading_options(p)
    p.add_argument("--method", default=defaults.method, choices=SOLVE_METHODS,
                   help="the solve, as lgi solve's --method (default %(default)s; the fit solves each take whole, "
                        "the paper's can be split with --chunk-frames)")
    p.add_argument("--backend", default=defaults.backend, choices=BACKENDS,
                   help="auto: warp-cuda where the Ray cluster has a GPU per task (tasks then ask for one), else numpy "
                        "(default %(default)s)")
    add_temporal_weight_option(p)
    p.add_argument("--chunk-frames", type=whole(0), default=defaults.chunk_frames,
                   help="frames per task, with --method paper (default: one task per take)")
    p.add_argument("--overlap", type=whole(1), default=defaults.overlap,
                   help="present samples per bundle solved before each chunk (extended automatically when short; "
                        "default %(default)s)")
    p.add_argument("--address", help="an existing Ray cluster: 'auto' (the one on this machine), host:port or "
                                     "ray://host:10001 (default: start a local Ray)")
    p.add_argument("--num-cpus", type=int, help="CPUs of the local Ray (default: all)")
    p.add_argument("--num-gpus", type=int, help="GPUs of the local Ray (default: detected)")
    p.add_argument("--gpus-per-task", type=number(0.0, strict=True), default=defaults.gpus_per_task,
                   help="GPUs a warp-cuda task asks for (default %(default)s)")
    p.add_argument("--max-retries", type=whole(0), default=defaults.max_retries,
                   help="re-runs of a task whose worker died (default %(default)s)")
    p.add_argument("--force", action="store_true", help="solve again even where a finished output exists")
    p.add_argument("--no-sync", action="store_true",
                   help="rename each finished output into place without waiting for the disk to have it: faster "
                        "where the disk's synced writes are slower than the solves; a power loss may then lose the "
                        "latest outputs, which a rerun solves again (default: each output is synced first)")
    p.add_argument("--quiet", action="store_true", help="only the summary and the failures")
    p.set_defaults(func=cmd_batch)
