"""Where a whole default solve spends its time: cProfile of ``pipeline.solve`` on one backend.

Usage::

    python perf/profile_fit.py --backend warp-cuda --shapes 1000 --frames 600

The index, take and noise are ``perf/bench_fit.py``'s (all markers, 0.5 / 1 mm given); the solve
starts fresh as a new take of a batch does (nothing a solve of the take cached is kept), after a
warm-up that compiles the kernels. Prints the functions with the most time of their own and the
most time under them. Warp launches return before their kernels finish, so a kernel's time shows
where the host next waits for it (a copy down, a synchronise).
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import sys
import time
from pathlib import Path

from lgi_gpu.core import pipeline
from lgi_gpu.datasets import ict
from lgi_gpu.io.markers import corrupt_markers

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from bench_backends import cached_index, take_markers  # noqa: E402
from bench_fit import PARAMS, fresh_take  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--backend", default="numpy")
    parser.add_argument("--shapes", type=int, default=408)
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--gaps", action="store_true", help="3%% of the samples missing in runs")
    parser.add_argument("--top", type=int, default=30)
    parser.add_argument("--cache-dir", default="/tmp/lgi_bench")
    args = parser.parse_args(argv)
    cache = Path(args.cache_dir)
    cache.mkdir(parents=True, exist_ok=True)
    actor = ict.ActorFace()
    index, _ = cached_index("base", args.shapes, actor, cache, print)
    clean = take_markers(index, actor, args.frames)
    # As perf/bench_fit.py: corrupt_markers' default gaps, or none.
    markers = corrupt_markers(clean, seed=0) if args.gaps else corrupt_markers(clean, seed=0, missing_fraction=0.0)
    pipeline.solve(index, markers[:8], backend=args.backend, params=PARAMS)  # compile, fit model
    fresh_take()
    profile = cProfile.Profile()
    start = time.perf_counter()
    profile.enable()
    pipeline.solve(index, markers, backend=args.backend, params=PARAMS)
    profile.disable()
    seconds = time.perf_counter() - start
    print(f"{args.backend}, {index.n_shapes} shapes, {args.frames} frames{', 3% missing' if args.gaps else ''}: "
          f"{seconds:.3f} s under the profiler ({args.frames / seconds:.0f} frames/s)")
    for order in ("tottime", "cumulative"):
        text = io.StringIO()
        pstats.Stats(profile, stream=text).strip_dirs().sort_stats(order).print_stats(args.top)
        print(f"--- by {order}")
        print("\n".join(line for line in text.getvalue().splitlines()[6:] if line.strip()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
