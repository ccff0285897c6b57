"""The index build's per-bundle stage (pruning, simplices, hull facets, the bundle's grid) on
several processes: :func:`map_bundles` runs :func:`lgi_gpu.fallback.index_build.bundle_simplices`
for every bundle and returns the results in bundle order, so the index is bit-identical whatever
the number of workers (:func:`lgi_gpu.core.pipeline.build_index`, ``workers=``).
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import tempfile
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool

import numpy as np

from lgi_gpu.fallback import index_build
from lgi_gpu.fallback.index_build import TetParams

__all__ = ["default_build_workers", "map_bundles", "resolve_workers"]


def default_build_workers() -> int:
    """Cores this process may run on (its CPU affinity where the OS reports one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


def resolve_workers(workers: int | None, n_bundles: int) -> int:
    """The process count a build uses: ``workers`` (None or 0: every core), at most one per bundle."""
    if workers is None or workers == 0:
        workers = default_build_workers()
    if int(workers) != workers or workers < 0:
        raise ValueError(f"workers must be a whole number >= 0 (0 or None: every core), got {workers!r}")
    return max(1, min(int(workers), n_bundles))


_THREAD_COUNT_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS",
                           "VECLIB_MAXIMUM_THREADS")


@contextlib.contextmanager
def _environment(**values: str):
    """Environment variables set for what starts inside the block (spawned processes), then restored."""
    saved = {name: os.environ.get(name) for name in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


_WORKER_INPUTS: dict = {}  # set once per build worker process by _init_build_worker


def _init_build_worker(arrays_path: str, tolerance: float, tets: TetParams, target_per_cell: float):
    # Every bundle's cloud (tens of MB for thousands of shapes) reaches each worker once, here,
    # not once per task. Through a file rather than the initializer's arguments: "spawn" pickles
    # those into a pipe that a worker failing at start-up never drains, which hangs the parent;
    # with small arguments the failure surfaces as BrokenProcessPool.
    with np.load(arrays_path) as arrays:
        _WORKER_INPUTS.update({name: arrays[name] for name in arrays.files})
    _WORKER_INPUTS.update(tolerance=tolerance, tets=tets, target_per_cell=target_per_cell)


def _bundle_simplices_in_worker(bundle: int) -> dict:
    w = _WORKER_INPUTS
    offsets = w["neighbour_offsets"]
    return index_build.bundle_simplices(w["bundle_points"], bundle, w["neighbours"][offsets[bundle]:offsets[bundle + 1]],
                             w["tolerance"], w["tets"], w["target_per_cell"])


def map_bundles(bundle_points, neighbour_offsets, neighbours, tolerance, tets, target_per_cell,
                workers: int, bar) -> list[dict]:
    """:func:`lgi_gpu.fallback.index_build.bundle_simplices` of every bundle, in bundle order, on
    ``workers`` processes (1: in this one); ``bar`` (a tqdm bar) advances per bundle."""
    n_bundles = bundle_points.shape[1]
    args = (tolerance, tets, target_per_cell)
    if workers == 1:
        parts = []
        for j in range(n_bundles):
            parts.append(index_build.bundle_simplices(
                bundle_points, j, neighbours[neighbour_offsets[j]:neighbour_offsets[j + 1]], *args))
            bar.update(1)
        return parts
    # "spawn": each worker is a fresh interpreter (it imports this module and the main script,
    # which must guard its work with `if __name__ == "__main__":`). The parent may hold threads
    # and device contexts (Warp/CUDA, OpenCL, GL, BLAS and tqdm threads) that "fork" would copy
    # half-initialised: forking after threads can deadlock. "forkserver" is safe too but
    # POSIX-only, with the same main-script rule. Spawning costs under a second of imports per
    # worker, next to builds of minutes.
    context = multiprocessing.get_context("spawn")
    parts = [None] * n_bundles
    with tempfile.TemporaryDirectory(prefix="lgi_build_") as folder:
        arrays_path = os.path.join(folder, "inputs.npz")
        np.savez(arrays_path, bundle_points=bundle_points, neighbour_offsets=neighbour_offsets, neighbours=neighbours)
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_init_build_worker,
                                   initargs=(arrays_path,) + args)
        try:
            # One task per bundle (only its index travels: tasks are cheap, and small ones balance
            # the load), results put back in bundle order. The workers start during these submits,
            # each with one BLAS/OpenMP thread: the processes are the parallelism, and N workers of
            # N BLAS threads each would oversubscribe the cores (joblib's loky does the same).
            with _environment(**{name: "1" for name in _THREAD_COUNT_VARIABLES}):
                futures = {pool.submit(_bundle_simplices_in_worker, j): j for j in range(n_bundles)}
            for future in as_completed(futures):
                parts[futures[future]] = future.result()
                bar.update(1)
        except BrokenProcessPool as exc:
            pool.shutdown(wait=False, cancel_futures=True)
            raise RuntimeError(
                "an index build worker died (out of memory, or it failed to start: a script that builds with "
                "workers != 1 must do so under `if __name__ == \"__main__\":`, since every spawned worker "
                "imports the main script)") from exc
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown()
    return parts
