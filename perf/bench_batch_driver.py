"""The ceiling ``lgi batch``'s driver and Ray put on a batch: takes/s when every solve returns at once.

Usage::

    python perf/bench_batch_driver.py                    # 32 takes x 300 frames, 2 workers
    python perf/bench_batch_driver.py --workers 8 --takes 64

Each task's solve is replaced (``run_batch``'s ``solve_fn``) by one that returns a result of the real
size at once: random meshes of the ICT face (300 frames: 34 MB of float32, made once per worker;
zeros could write faster than meshes do), the markers as the fitted ones. What is left is the batch's
own work per take: on a cluster of this machine a task reads its take, hashes it and writes the
output, which the driver syncs and renames (``--driver-writes``: the remote cluster's path, where
the driver reads the take, ships its markers and writes the result that comes back through Ray's
object store). ``--no-sync``: outputs not synced (``lgi batch --no-sync``). Beside the rate, the
driver's CPU time per take (all its threads): on a many-core host the driver is the one serial part
of a batch. Takes and index are ``perf/bench_batch.py``'s.
A cold batch first (workers start, fetch the index); the rate is the fastest of ``--repeat`` warm
batches, each on takes of its own. Wall-clock rates: the load average is printed beside them.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from bench_batch import cached_index, make_takes  # noqa: E402
from ready_results import instant_solve  # noqa: E402

from lgi_gpu.batch import runner as batch  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workers", type=int, default=2, help="local Ray CPUs (one task each)")
    parser.add_argument("--takes", type=int, default=32)
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--repeat", type=int, default=2, help="warm batches (the fastest is kept)")
    parser.add_argument("--poses", type=int, default=300)
    parser.add_argument("--driver-writes", action="store_true",
                        help="the driver writes every output, as for a cluster whose workers do not see its files")
    parser.add_argument("--no-sync", action="store_true", help="outputs renamed into place without a sync to disk")
    parser.add_argument("--cache-dir", default=os.environ.get("LGI_BENCH_CACHE", "/tmp/lgi_bench"))
    args = parser.parse_args(argv)
    if min(args.workers, args.takes, args.frames, args.repeat) < 1:
        parser.error("--workers, --takes, --frames and --repeat must be at least 1")
    import ray

    if args.driver_writes:
        batch._cluster_is_this_machine = lambda ray: False
    cache = Path(args.cache_dir)
    cache.mkdir(parents=True, exist_ok=True)
    index = cached_index(args.poses, cache, lambda line: print(line, file=sys.stderr), "exact")
    work = Path(tempfile.mkdtemp(prefix="bench_batch_driver_"))
    take_sets = [make_takes(index, args.takes, args.frames, work / f"takes{r}", r) for r in range(1 + args.repeat)]
    load_before = os.getloadavg()[0]
    # The workers import the instant solve by name (its ready meshes then persist from task to task,
    # which a function pickled by value would lose): perf/ goes on their path.
    here = str(Path(__file__).resolve().parent)
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (here, os.environ.get("PYTHONPATH")) if p)
    ray.init(address="local", num_cpus=args.workers, include_dashboard=False, logging_level="WARNING")
    try:
        settings = batch.BatchSettings(method="fit", backend="numpy")
        batch.run_batch(index, take_sets[0], work / "cold", settings=settings, log=None, solve_fn=instant_solve,
                        sync_outputs=not args.no_sync)
        seconds, driver_cpu = [], []
        for r, takes in enumerate(take_sets[1:], 1):
            start, cpu = time.perf_counter(), time.process_time()
            report = batch.run_batch(index, takes, work / f"warm{r}", settings=settings, log=None,
                                     solve_fn=instant_solve, sync_outputs=not args.no_sync)
            seconds.append(time.perf_counter() - start)
            driver_cpu.append(time.process_time() - cpu)
            if len(report.solved) != args.takes:
                print(f"batch {r}: {len(report.solved)} of {args.takes} takes solved; first failure: "
                      f"{report.failed[0].line() if report.failed else '-'}")
                return 1
    finally:
        ray.shutdown()
        shutil.rmtree(work, ignore_errors=True)   # also when stopped by SIGTERM (see below)
    best = min(seconds)
    print(f"{args.takes} takes x {args.frames} frames, {index.n_vertices} vertices, {args.workers} workers, "
          f"{os.cpu_count()} CPU cores here, load average {load_before:.1f} before, {os.getloadavg()[0]:.1f} after")
    writer = "the driver" if args.driver_writes else "the workers"
    synced = "not synced" if args.no_sync else "synced"
    print(f"instant solves, outputs written by {writer}, {synced}: {best:.2f} s a batch (of "
          f"{', '.join('%.2f' % s for s in seconds)}): {args.takes / best:.1f} takes/s, "
          f"{args.takes * args.frames / best:.0f} frames/s; the driver's CPU time (all its threads) "
          f"{1e3 * min(driver_cpu) / args.takes:.1f} ms a take")
    return 0


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))   # `timeout`'s signal: main's cleanup runs
    sys.exit(main())
