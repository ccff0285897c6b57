"""Several solves at once on one machine without Ray: P processes, or T threads of one process, each
solving takes of its own, and the frames/s they make together.

Usage::

    python perf/bench_processes.py --backend warp-cuda p1 p2 p4 p8 t2 t4
    python perf/bench_processes.py p1 p2                   # numpy

``pN``: N processes, each one thread of BLAS (``OMP_NUM_THREADS=1``, as Ray gives a task); ``tN``: N
threads of one process (one CUDA context: its kernels share one stream). Takes and index are
``perf/bench_batch.py``'s (``--takes-each`` takes of ``--frames`` frames each, 3% of samples missing
in runs), written to a temporary folder; nothing is written back. Each process first solves one
warm-up take (Warp's compile, the index's stitching and locality tables), then all start together
and solve the rest; the rate is every timed take's frames over the slowest process's time. Beside
it each process's time a take: what contention between the solves costs each of them (a process
alone is ``p1``). Wall-clock rates: run on a quiet machine.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from bench_batch import cached_index, make_takes  # noqa: E402


def solve_takes(paths: list[str], backend: str, start_at: float, threads: int, cache_dir: str) -> dict:
    """Solve the first take (warm-up), wait for ``start_at`` (time.time()), then solve the others,
    in ``threads`` threads; seconds and takes timed."""
    from concurrent.futures import ThreadPoolExecutor

    from lgi_gpu.batch import runner as batch
    from lgi_gpu.core import pipeline

    index = cached_index(300, Path(cache_dir), lambda line: None)
    params = batch.BatchSettings(backend=backend, method="fit").solve_params()
    takes = [batch.read_batch_take(index, Path(p)) for p in paths]
    pipeline.solve(index, takes[0].markers, backend=backend, params=params, fps=takes[0].fps)
    # The locality tables, built on a process's first re-weighting (the warm-up take may need none).
    one_missing = np.ones((1, index.n_bundles), dtype=bool)
    one_missing[0, 0] = False
    pipeline.prepare_present_weights(index, one_missing, pipeline.as_stages(backend))
    while time.time() < start_at:
        time.sleep(0.005)
    start = time.perf_counter()
    timed = takes[1:]
    with ThreadPoolExecutor(max_workers=threads) as pool:
        list(pool.map(lambda t: pipeline.solve(index, t.markers, backend=backend, params=params, fps=t.fps), timed))
    return {"seconds": time.perf_counter() - start, "takes": len(timed)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("modes", nargs="*", help="pN (N processes) or tN (N threads of one process)")
    parser.add_argument("--backend", default="numpy", choices=("numpy", "warp-cpu", "warp-cuda"))
    parser.add_argument("--takes-each", type=int, default=3, help="timed takes per process or thread")
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--start-delay", type=float, default=30.0,
                        help="seconds the processes get to start and warm up before they all begin")
    parser.add_argument("--cache-dir", default=os.environ.get("LGI_BENCH_CACHE", "/tmp/lgi_bench"))
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        job = json.loads(args.child)
        print(json.dumps(solve_takes(job["paths"], args.backend, job["start_at"], job["threads"], args.cache_dir)))
        return 0
    if not args.modes:
        parser.error("give at least one mode: pN (N processes) or tN (N threads of one process)")
    modes = []
    for mode in args.modes:
        if mode[:1] not in ("p", "t") or not mode[1:].isdigit() or int(mode[1:]) < 1:
            parser.error(f"mode {mode!r}: expected pN or tN with N >= 1")
        n = int(mode[1:])
        modes.append((mode, n if mode[0] == "p" else 1, n if mode[0] == "t" else 1))
    if args.takes_each < 1 or args.frames < 1:
        parser.error("--takes-each and --frames must be at least 1")
    index = cached_index(300, Path(args.cache_dir), lambda line: print(line, file=sys.stderr))
    folder = tempfile.TemporaryDirectory(prefix="bench_processes_")
    # A process's takes: its threads' timed ones and one warm-up take.
    pool = make_takes(index, max(procs * (args.takes_each * threads + 1) for _, procs, threads in modes),
                      args.frames, Path(folder.name))
    print(f"{args.backend}, {index.n_shapes - 1} shapes, takes of {args.frames} frames with 3% missing, "
          f"{os.cpu_count()} CPU cores here, load average {os.getloadavg()[0]:.1f}")
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    for mode, procs, threads in modes:
        size = args.takes_each * threads + 1
        start_at = time.time() + args.start_delay
        children = [subprocess.Popen(
            [sys.executable, __file__, "--backend", args.backend, "--cache-dir", args.cache_dir, "--child",
             json.dumps({"paths": [str(p) for p in pool[i * size:(i + 1) * size]], "start_at": start_at,
                         "threads": threads})], stdout=subprocess.PIPE, text=True, env=env) for i in range(procs)]
        results = []
        for child in children:
            out, _ = child.communicate()
            if child.returncode != 0:
                print(f"{mode}: a process failed (exit {child.returncode})")
                return 1
            results.append(json.loads(out.strip().splitlines()[-1]))
        wall = max(r["seconds"] for r in results)
        takes = sum(r["takes"] for r in results)
        each = ", ".join("%.0f" % (1e3 * r["seconds"] / r["takes"]) for r in results)
        print(f"{mode}: {takes} takes in {wall:.2f} s, {takes * args.frames / wall:.0f} frames/s together; "
              f"ms a take per process: {each}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
