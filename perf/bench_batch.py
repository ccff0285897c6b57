"""Takes/s and frames/s of ``lgi batch`` (lgi_gpu.batch.runner.run_batch) on a local Ray.

Usage::

    python perf/bench_batch.py                                   # numpy backend: serial, 1 and 2 workers
    python perf/bench_batch.py --workers 1,2,4 --takes 8 --frames 48
    python perf/bench_batch.py --backend warp-cuda --workers 1   # one GPU: tasks ask num_gpus=1
    python perf/bench_batch.py --method paper --chunk-frames 16  # chunked tasks (overlap 16 samples)
    python perf/bench_batch.py --backend warp-cuda --gpus 1,2,4  # multi-GPU scaling, one worker per GPU

Index: the default ICT dataset (``--poses`` range-of-motion poses, 150-marker default layout),
built once per ``--weights`` method and cached in ``--cache-dir``. The weight method matters: every
distinct set of missing markers in a take is one re-weighting (about 40 ms exact on one CPU
core, a few ms rasterised on a GPU), and the default takes have ~120 of them per 300 frames. Takes: ``--takes`` consecutive ``--frames``-frame
pieces of the embedded held-out take S07-001 (looped) through ``ict.ActorFace``, with capture
noise and occlusion gaps (``markers.corrupt_markers``), written as NPZ marker files.

Rows:

* ``serial``: ``pipeline.solve`` (``--method``, as ``lgi batch`` runs it; it re-weights every
  distinct set of missing markers of the take in one batched pass first) take after take in this
  process (no Ray), each output written by the batch's writer on a thread while the next take
  solves (as ``lgi batch``'s driver writes them for a cluster of other machines; on a local Ray the
  tasks write their own): the baseline. It runs after the Ray rows, so this process
  holds no CUDA context while the workers start, as with ``lgi batch``, whose driver never solves.
  Its clean column: the same, on the same frames with the same noise and no marker missing, the
  rate the with-gaps one is compared with (also printed under the table as a ratio).
* ``ray, N GPU`` (``--gpus``, warp-cuda): a local Ray with N GPUs and N CPUs, one worker per GPU
  (each task asks one GPU, Ray pins it through CUDA_VISIBLE_DEVICES); beside it the scaling
  efficiency (rate / (N x the 1-GPU rate)) and whether every output equals the 1-GPU batch's
  (within SAME_OUTPUT_ATOL and two roundings).
  GPU counts above what this machine has are reported as not run.
* ``ray N``: a local Ray with N CPUs (and one GPU for warp-cuda). A first batch (cold: worker
  processes start, fetch the index, build its derived arrays, Warp compiles) is reported apart;
  the row's rates are from the following ``--repeat`` batches (warm workers), the fastest of
  them, each on a take set of its own (other frames, other noise and gaps: nothing of the
  batch before is cached), then as many of the same frames clean (its clean column). Ray's start
  is not counted. Several workers on one GPU: ``--workers N --gpus-per-task 1/N`` (each task asks
  that share of the GPU, so N solve at once). Its driver column: this process's CPU time over the
  warm batch (every thread, Ray's own too) as a share of one core; near 100% the driver, whose
  loop is one Python thread, is what sets the rate. Its last: N x the batch's time over its takes,
  what a take costs a worker with the others beside it (``perf/bench_processes.py`` gives the same
  for bare solves).

Outputs: ``--sync yes`` (``lgi batch``'s default) syncs each to disk before it is published; ``no``
publishes each as soon as it is complete (``lgi batch --no-sync``); ``both`` adds a row of each per Ray
run, on the same warm workers. A 300-frame take's output is 37 MB on the ICT face, so where the disk's
synced writes are slower than the solves they set the synced rows' rate.

Wall-clock rates are only as good as the machine is quiet: the load average is printed with the
table. The serial baseline runs NumPy with its default threads; Ray workers get one thread per
task (OMP_NUM_THREADS=1, set by Ray).

Every Ray row's outputs are compared with the first Ray row's, and those with the serial run's (same
backend): equal for numpy; for Warp they are equal if the kernels are deterministic. A mismatch is
printed, not fatal. Only those two rows' outputs are kept while the bench runs (the others are removed
once compared: 128 takes are ~5 GB a batch), and the work folder is removed at the end, also when the
run is stopped by SIGTERM. Each row is logged as soon as it is measured; a row with failed takes is
marked not valid (a failed take ends early).
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import fields
from pathlib import Path

import numpy as np

from lgi_gpu.batch import runner as batch
from lgi_gpu.capture.takes import read_take_for_index
from lgi_gpu.core import pipeline
from lgi_gpu.core.index import IndexFileError, load_index, save_index
from lgi_gpu.core.model import BundleLayout
from lgi_gpu.datasets import ict, layouts
from lgi_gpu.io.markers import corrupt_markers, write_markers


def cached_index(poses: int, cache_dir: Path, log, weights: str = "exact"):
    path = cache_dir / (f"ict_default_{poses}.npz" if weights == "exact" else f"ict_default_{poses}_{weights}.npz")
    try:
        return load_index(path)
    except IndexFileError:
        pass
    start = time.perf_counter()
    dataset = ict.default_dataset(n_poses=poses)
    index = pipeline.build_index(dataset, layouts.default_layout(dataset), log=None,
                                 params=pipeline.BuildParams(weight_method=weights))
    save_index(index, path)
    log(f"built {path}: {index.n_shapes - 1} shapes, {index.n_simplices} simplices in "
        f"{time.perf_counter() - start:.0f} s")
    return load_index(path)  # the batch ships what a loaded index holds


_CLEAN_POSITIONS: dict = {}   # (bundle names, first frame, frames) -> the actor's marker positions


def make_takes(index, n_takes: int, n_frames: int, folder: Path, set_number: int = 0,
               missing_fraction: float = 0.03) -> list[Path]:
    """``n_takes`` takes of ``n_frames`` frames; each set (``set_number``) has its own frames and
    noise, so a warm batch re-weights its own sets of missing markers, not the cached ones of the last.
    ``missing_fraction`` of the samples are dropped in runs of frames (0: clean takes, noise only)."""
    weights = ict.load_embedded_take("S07-001").weights
    # The actor moves only the vertices of the markers' triangles (each vertex's motion is its own):
    # a 300-frame take's markers in ~20 ms instead of a whole mesh's ~0.5 s.
    used, triangles = np.unique(index.bundle_triangles, return_inverse=True)
    layout = BundleLayout(tuple(index.bundle_names), triangles.reshape(index.bundle_triangles.shape),
                          index.bundle_barycentric)
    actor = ict.ActorFace()
    neutral = actor.neutral[used]
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for k in range(n_takes):
        first = (set_number * n_takes + k) * n_frames
        key = (tuple(index.bundle_names), first, n_frames)
        if key not in _CLEAN_POSITIONS:   # a set's clean twin has the same frames: the actor runs once for both
            rows = (first + np.arange(n_frames)) % weights.shape[0]
            _CLEAN_POSITIONS[key] = layout.positions(neutral[None] + actor.displacements(weights[rows], vertices=used))
        clean = _CLEAN_POSITIONS[key]
        path = folder / f"take_{k:03d}.npz"
        write_markers(path, corrupt_markers(clean, seed=1000 * set_number + k,
                                                 missing_fraction=missing_fraction), [str(n) for n in index.bundle_names])
        paths.append(path)
    return paths


def serial(index, takes, out_dir: Path, settings, sync: bool = True) -> float:
    """Seconds to read, solve and write ``takes`` one after the other in this process, each output
    written on one of two writer threads while the next take solves (as ``lgi batch``'s driver writes
    for a cluster of other machines; ``sync`` as its ``sync_outputs``)."""
    start = time.perf_counter()
    fingerprint = batch.index_fingerprint(index)   # hashed once per index object (the warm-up's)
    with ThreadPoolExecutor(max_workers=2) as writers:
        writes = []
        for take in takes:
            markers = read_take_for_index(index, take).markers
            result = pipeline.solve(index, markers, backend=settings.backend, params=settings.solve_params())
            writes.append(writers.submit(batch.save_batch_result, out_dir / f"{take.stem}.npz", result, index,
                                         batch.solve_fingerprint(fingerprint, markers, settings), str(take), sync))
        for write in writes:
            write.result()
    return time.perf_counter() - start


def _bare_worker() -> dict:
    """A task that imports nothing: does a worker process start and register at all?"""
    return {"pid": os.getpid(), "python": sys.executable, "CUDA_VISIBLE_DEVICES": os.environ.get("CUDA_VISIBLE_DEVICES")}


def _probe_worker(payload) -> dict:
    """What a GPU worker sees: its pinning, how long importing lgi_gpu and starting Warp take, and
    whether an object-store payload the size of the index arrives."""
    start = time.perf_counter()
    import warp as wp

    import lgi_gpu.core.pipeline  # noqa: F401

    wp.init()
    seen = {"pid": os.getpid(), "CUDA_VISIBLE_DEVICES": os.environ.get("CUDA_VISIBLE_DEVICES"),
            "warp devices": [str(d) for d in wp.get_cuda_devices()] if wp.is_cuda_available() else [],
            "import + init s": round(time.perf_counter() - start, 1), "payload MB": round(payload.nbytes / 1e6)}
    try:  # the rasterised weights' device, where an index asks for them
        import pyopencl as cl

        seen["opencl devices"] = [d.name for p in cl.get_platforms() for d in p.get_devices()]
    except Exception as exc:
        seen["opencl devices"] = f"none ({type(exc).__name__})"
    return seen


def probe_workers(ray, n_gpus: int, payload_bytes: int, timeout: float, log) -> bool:
    """Before a row: a bare CPU task, then one task per GPU that imports lgi_gpu, starts Warp and
    receives ``payload_bytes`` through the object store, so that a worker that cannot start, see its
    GPU or get the index is named here (with the cluster's free resources) instead of hanging the batch."""
    stages = [("bare worker", [ray.remote(_bare_worker).options(num_cpus=1).remote()])]
    payload = ray.put(np.zeros(payload_bytes, dtype=np.uint8))
    task = ray.remote(_probe_worker).options(num_cpus=1, num_gpus=1 if n_gpus else 0)
    stages.append(("worker", [task.remote(payload) for _ in range(max(1, n_gpus))]))
    for name, refs in stages:
        start = time.perf_counter()
        try:
            for seen in ray.get(refs, timeout=timeout):
                log(f"  {name} probe ({time.perf_counter() - start:.1f} s): {seen}")
        except ray.exceptions.GetTimeoutError:
            log(f"  {name} probe: no answer in {timeout:.0f} s; free resources {ray.available_resources()}, "
                f"cluster {ray.cluster_resources()}")
            return False
        except Exception as exc:  # the worker raised or died: that is the finding
            log(f"  {name} probe failed: {type(exc).__name__}: {exc}")
            return False
    return True


def payload_nbytes(index) -> int:
    """Bytes of the index's arrays (what run_batch puts in the object store, its stitching aside)."""
    return sum(getattr(index, f.name).nbytes for f in fields(index)
               if not f.name.startswith("_") and isinstance(getattr(index, f.name), np.ndarray))


# Outputs of one take agree when every result array does within this much (dataset units, cm: 1e-6 mm)
# plus two of its float type's roundings: processes with other BLAS thread counts (a Ray worker has one)
# round the host's sums otherwise, and a float32 mesh's last bit can then flip.
SAME_OUTPUT_ATOL = 1e-7


def discard(folder: Path) -> None:
    """Remove a batch's outputs once they are measured (and compared, where they are)."""
    shutil.rmtree(folder, ignore_errors=True)


def timed_runs(sets, run, folder, keep_first: bool) -> list:
    """``run(take_set, out)`` on each timed set (``sets[1:]``: set 0 is the cold batch's and the
    warm-up's), each into its own ``folder(r)``, removed once measured but for the first timed set's
    when ``keep_first`` (the outputs rows are compared on). What each run returned, in order."""
    results = []
    for r, take_set in enumerate(sets[1:], 1):
        results.append(run(take_set, folder(r)))
        if r > 1 or not keep_first:
            discard(folder(r))
    return results


def mismatches(reference: Path, other: Path, takes) -> tuple[int, float]:
    """The takes whose outputs in ``other`` differ from ``reference``'s by more than SAME_OUTPUT_ATOL
    and two roundings (a missing output counts), and the largest difference of any result array."""
    bad, largest = 0, 0.0
    for take in takes:
        if not (reference / f"{take.stem}.npz").is_file() or not (other / f"{take.stem}.npz").is_file():
            bad += 1  # a failed take has no output: it counts as differing
            continue
        with np.load(reference / f"{take.stem}.npz") as a, np.load(other / f"{take.stem}.npz") as b:
            same = True
            for k in batch.RESULT_KEYS:
                x, y = a[k], b[k]
                if x.shape != y.shape or x.dtype != y.dtype:
                    same, largest = False, np.inf
                elif x.dtype.kind == "f":
                    same &= np.allclose(x, y, rtol=2 * np.finfo(x.dtype).eps, atol=SAME_OUTPUT_ATOL, equal_nan=True)
                    largest = max(largest, float(np.nanmax(np.abs(x.astype(np.float64) - y), initial=0.0)))
                elif not np.array_equal(x, y):
                    same, largest = False, np.inf
            bad += not same
    return bad, largest


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--backend", default="numpy", choices=("numpy", "warp-cpu", "warp-cuda"))
    parser.add_argument("--method", default=batch.BatchSettings.method, choices=("fit", "paper"),
                        help="the solve (default %(default)s, as lgi batch's)")
    parser.add_argument("--workers", default="1,2", help="comma-separated local Ray CPU counts (empty: no Ray row)")
    parser.add_argument("--takes", type=int, default=6)
    parser.add_argument("--frames", type=int, default=24, help="frames per take")
    parser.add_argument("--poses", type=int, default=300, help="range-of-motion poses of the default dataset")
    parser.add_argument("--weights", default="exact", choices=("exact", "opencl", "moderngl"),
                        help="the index's natural-neighbour weight method, also used to re-weight every frame "
                             "with missing markers (exact: NumPy on the worker's CPU; opencl/moderngl: rasterised)")
    parser.add_argument("--chunk-frames", type=int, default=0, help="frames per task (0: one task per take)")
    parser.add_argument("--gpus-per-task", type=float, default=1.0)
    parser.add_argument("--gpus", default="", help="warp-cuda: comma-separated GPU counts (one worker per GPU); "
                        "replaces --workers")
    parser.add_argument("--repeat", type=int, default=1, help="warm batches per row (the fastest is kept)")
    parser.add_argument("--no-serial", action="store_true", help="skip the serial baseline")
    parser.add_argument("--probe-timeout", type=float, default=120.0,
                        help="seconds a worker may take to start, import lgi_gpu and init Warp before its row is dropped")
    parser.add_argument("--missing", type=float, default=0.03,
                        help="share of marker samples missing, in runs of frames (the serial rows also solve "
                             "the same takes with none missing: the clean-take rate)")
    parser.add_argument("--sync", default="yes", choices=("yes", "no", "both"),
                        help="whether each output is synced to disk before it is published (lgi batch's default) "
                             "or not (lgi batch --no-sync); both: a row of each on the same warm workers")
    parser.add_argument("--cache-dir", default=os.environ.get("LGI_BENCH_CACHE", "/tmp/lgi_bench"))
    args = parser.parse_args(argv)
    syncs = {"yes": [True], "no": [False], "both": [True, False]}[args.sync]

    def log(line):
        print(line, file=sys.stderr, flush=True)

    load_before = os.getloadavg()[0]
    cache = Path(args.cache_dir)
    cache.mkdir(parents=True, exist_ok=True)
    index = cached_index(args.poses, cache, log, args.weights)
    # Removed however the run ends (the device's time limit sends SIGTERM, turned into SystemExit
    # below): 128 takes' outputs are ~5 GB a batch, and a killed run's folders filled a 64 GB disk.
    work = Path(tempfile.mkdtemp(prefix="bench_batch_"))
    try:
        # Set 0: the cold batch (and the serial warm-up); sets 1..repeat: the timed batches, each with
        # takes of its own (a batch of takes already solved would find their re-weightings cached).
        take_sets = [make_takes(index, args.takes, args.frames, work / f"takes{r}", r, args.missing)
                     for r in range(1 + max(1, args.repeat))]
        clean_sets = [make_takes(index, args.takes, args.frames, work / f"clean{r}", r, 0.0)
                      for r in range(1 + max(1, args.repeat))]
        takes = take_sets[1]  # the set whose outputs every row is compared on
        frames = args.takes * args.frames
        # Each distinct set of missing markers in a take is one re-weighting (cached per worker, 64 kept).
        distinct_masks = sum(len({tuple(r) for r in np.isnan(read_take_for_index(index, t).markers).any(axis=2)
                                  if r.any()}) for t in takes)
        settings = batch.BatchSettings(method=args.method, backend=args.backend, chunk_frames=args.chunk_frames or None,
                                       gpus_per_task=args.gpus_per_task)
        gpu = args.backend == "warp-cuda"
        gpu_counts = [int(g) for g in args.gpus.split(",") if g]
        if gpu_counts and not gpu:
            parser.error("--gpus needs --backend warp-cuda")
        visible = visible_gpus() if gpu else 0
        if gpu and visible == 0:
            print(f"not run: backend warp-cuda asked for, but Warp sees no CUDA device here (GPU counts {gpu_counts or [1]})")
            return 1
        rows = []
        not_run = [g for g in gpu_counts if g > visible]
        unanswered = []  # rows whose workers failed the probe
        # One row per local Ray: (CPUs, GPUs). With --gpus one worker (CPU) per GPU.
        configs = ([(g, g) for g in gpu_counts if g <= visible] if gpu_counts
                   else [(int(w), 1 if gpu else 0) for w in args.workers.split(",") if w])
        reference = None  # the first Ray row's outputs: later rows are checked equal to them
        if configs:
            import ray  # only the Ray rows need it: the serial rows run where Ray is not installed
        for n, n_gpus in configs:
            log(f"ray {n}: start")
            t = time.perf_counter()
            # Worker output reaches this process's stderr: on a machine seen only through its logs, a
            # worker's Warp or import error is the first thing to read.
            # WARNING: Ray's own warnings (a worker that failed to start, an unschedulable task, /dev/shm
            # too small) are what explains a hang on a machine seen only through its logs.
            ray.init(address="local", num_cpus=n, num_gpus=n_gpus, include_dashboard=False, logging_level="WARNING",
                     log_to_driver=True)
            init = time.perf_counter() - t
            if not probe_workers(ray, n_gpus, payload_nbytes(index), args.probe_timeout, log):
                ray.shutdown()
                unanswered.append(n)
                continue
            cold = batch.run_batch(index, take_sets[0], work / f"ray{n}_cold", settings=settings, log=log,
                                   sync_outputs=syncs[0])
            discard(work / f"ray{n}_cold")
            log(f"ray {n}: cold batch {cold.seconds:.1f} s")
            for sync in syncs:
                tag = "" if sync else "_nosync"
                def ray_batch(take_set, out, sync=sync):
                    cpu = time.process_time()
                    report = batch.run_batch(index, take_set, out, settings=settings, log=None, sync_outputs=sync)
                    return report, time.process_time() - cpu

                warms = timed_runs(take_sets, ray_batch, lambda r: work / f"ray{n}{tag}_set{r}", keep_first=True)
                warm, warm_cpu = min(warms, key=lambda run: run[0].seconds)
                # The same frames with nothing missing, on the same warm workers: this row's clean-take rate.
                cleans = timed_runs(clean_sets, ray_batch, lambda r: work / f"ray{n}{tag}_clean{r}", keep_first=False)
                clean = min((report for report, _ in cleans), key=lambda report: report.seconds)
                failed = cold.failed + [o for report, _ in warms + cleans for o in report.failed]
                if failed:
                    log(f"ray {n}: {len(failed)} failures, first: {failed[0].line()}")
                out = work / f"ray{n}{tag}_set1"
                if reference is None:
                    reference, equal = out, "-"
                else:
                    differ, largest = mismatches(reference, out, takes)
                    equal = (f"yes (within {largest:.1e})" if differ == 0
                             else f"no ({differ} takes differ, by up to {largest:.1e})")
                    discard(out)   # compared: only the reference row's outputs are kept (a row is ~5 GB at 128 takes)
                extensions = sum(o.extensions for o in warm.outcomes)
                name = f"ray, {n} GPU ({n} workers)" if gpu_counts else f"ray, {n} CPU" + (" + 1 GPU" if gpu else "")
                name += "" if sync else ", outputs not synced"
                if failed:   # a failed take ends early: the row's rates do not measure solves
                    name += f", NOT VALID: {len(failed)} takes failed"
                # This process's CPU time over the batch (all its threads, Ray's own among them) as a share of
                # one core: near or above 100% the driver's one Python thread, not the workers, sets the rate.
                driver = f"{warm_cpu / warm.seconds:.0%}"
                rows.append((name, n, f"{init:.1f} / {cold.seconds:.1f}", warm.seconds, clean.seconds, extensions, equal,
                             driver))
                # Each row as it is measured: a run cut short by its time limit still leaves its rows.
                log(f"row: {name}: {frames / warm.seconds:.0f} frames/s with gaps, {frames / clean.seconds:.0f} clean "
                    f"({clean.seconds / warm.seconds:.2f}x), driver CPU {driver}, equal to the first Ray row: {equal}")
            ray.shutdown()

        # The serial baseline runs after the Ray rows: with warp-cuda it gives this process a CUDA context,
        # and `lgi batch`'s driver never holds one while its workers start (on a GPU in exclusive-process
        # mode a second context would be refused).
        if not args.no_serial:
            log(f"serial: {args.takes} takes x {args.frames} frames")
            # The index's stitching state (the re-weighting's, ~0.7 s), built before the takes as run_batch's
            # driver builds it to ship it; then imports and Warp's compile on one take.
            index.stitching()
            serial(index, take_sets[0][:1], work / "warm", settings, syncs[0])
            def serial_run(take_set, out):
                return serial(index, take_set, out, settings, syncs[0])

            seconds = min(timed_runs(take_sets, serial_run, lambda r: work / f"serial_set{r}", keep_first=True))
            log(f"serial: {seconds:.2f} s, {frames / seconds:.0f} frames/s")
            clean_seconds = min(timed_runs(clean_sets, serial_run, lambda r: work / f"clean_serial{r}",
                                           keep_first=False))
            log(f"serial, clean takes: {clean_seconds:.2f} s, {frames / clean_seconds:.0f} frames/s")
            rows.insert(0, ("serial (no Ray)", 0, "-", seconds, clean_seconds, 0, "-", "-"))
            if reference is not None:   # every Ray row was compared with the first one, which is compared here
                bad, largest = mismatches(work / "serial_set1", reference, takes)
                log(f"{rows[1][0]}: {bad} outputs differ from the serial solve by more than {SAME_OUTPUT_ATOL:g} "
                    f"and two roundings (the largest difference {largest:.1e})")

        if not rows:
            print(f"no row could run: GPU counts {not_run} asked, {visible} GPU(s) here; rows whose workers "
                  f"failed the probe: {unanswered}")
            return 1
        base = next((r[3] for r in rows if r[1] == 1), rows[0][3])
        if not args.no_serial:
            print(f"\nwith {args.missing:.0%} of samples missing: {clean_seconds / seconds:.2f}x the clean-take rate "
                  f"(serial, {frames / seconds:.0f} against {frames / clean_seconds:.0f} frames/s)")
        print(f"\n{args.takes} takes x {args.frames} frames ({frames} frames), backend {args.backend}, "
              f"{index.n_shapes - 1} shapes, {index.n_bundles} markers, {index.n_vertices} vertices, "
              f"{args.weights} weights, {args.method} solve, {distinct_masks} distinct sets of missing markers, "
              f"chunks: {args.chunk_frames or 'per take'}; outputs {'synced' if syncs[0] else 'not synced'} before "
              f"they are published (serial, cold, and rows not marked); {os.cpu_count()} CPU cores here, load average "
              f"{load_before:.1f} before, {os.getloadavg()[0]:.1f} after\n")
        print(f"| run | Ray start / cold batch (s) | batch (s) | takes/s | frames/s, {args.missing:.0%} missing "
              "| frames/s, clean | vs clean | vs 1 worker | efficiency | overlap redos | equal to first Ray row "
              "| driver CPU, of one core | ms a take, per worker |")
        print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
        for name, n, cold, seconds, clean_seconds, ext, equal, driver in rows:
            efficiency = f"{base / seconds / n:.0%}" if n else "-"
            # What a take costs a worker with the others busy beside it (1 for the serial row): beside
            # perf/bench_processes.py's time a take, what a Ray task adds to a solve.
            per_take = 1e3 * max(n, 1) * seconds / args.takes
            print(f"| {name} | {cold} | {seconds:.2f} | {args.takes / seconds:.2f} | {frames / seconds:.1f} | "
                  f"{frames / clean_seconds:.1f} | {clean_seconds / seconds:.2f}x | {base / seconds:.2f}x | {efficiency} "
                  f"| {ext} | {equal} | {driver} | {per_take:.0f} |")
        for g in not_run:
            print(f"| ray, {g} GPU | not run: {visible} GPU(s) on this machine | | | | | | | | | | | |")
        for n in unanswered:
            print(f"| ray, {n} {'GPU' if gpu_counts else 'CPU'} | not run: its workers failed the probe (see the log) "
                  "| | | | | | | | | | | |")
        return 0
    finally:
        shutil.rmtree(work, ignore_errors=True)


def visible_gpus() -> int:
    """CUDA devices Warp sees here (0 when CUDA is absent), counted in a child process so that this
    one holds no CUDA context while Ray's workers create theirs."""
    import subprocess

    probe = "import warp as wp; wp.config.quiet = True; wp.init(); print(wp.get_cuda_device_count())"
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=300)
    lines = done.stdout.split()
    return int(lines[-1]) if done.returncode == 0 and lines and lines[-1].isdigit() else 0


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))   # `timeout`'s signal: main's cleanup runs
    sys.exit(main())
