"""The ceiling a disk puts on ``lgi batch``: files of one output's size written by several processes,
each synced to disk before the next (as ``lgi batch`` publishes outputs) or not (``--no-sync``).

Usage::

    python perf/bench_disk.py                          # into a temporary folder
    python perf/bench_disk.py --folder /scratch/caches --files 64 --processes 1,8

A 300-frame take's output is 37 MB on the ICT face (its meshes in float32), so a batch whose outputs
are synced cannot publish them faster than the synced rate here, whatever the GPU does. The bytes are
random (a disk or file system that compresses would flatter zeros). The rate is the files' bytes over
the wall time from the first write to the last sync; each process fills its buffer before the clock
starts. The files are removed after each row.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

OUTPUT_BYTES = 37 * 2 ** 20   # a 300-frame take's output on the ICT face


def write_files(folder: str, process: int, count: int, size: int, sync: bool, start_at: float) -> float:
    """Write ``count`` files of ``size`` random bytes, each synced when ``sync``; seconds from ``start_at``."""
    payload = np.random.default_rng(process).integers(0, 256, size, dtype=np.uint8).tobytes()
    while time.time() < start_at:
        time.sleep(0.001)
    for k in range(count):
        with open(os.path.join(folder, f"p{process}_{k}.bin"), "wb") as stream:
            stream.write(payload)
            if sync:
                stream.flush()
                os.fsync(stream.fileno())
    return time.time() - start_at


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--folder", help="where to write (default: a temporary folder)")
    parser.add_argument("--files", type=int, default=64, help="files per row, shared among the processes")
    parser.add_argument("--megabytes", type=float, default=OUTPUT_BYTES / 2 ** 20, help="MiB a file")
    parser.add_argument("--processes", default="1,8", help="comma-separated process counts")
    args = parser.parse_args(argv)
    counts = [int(p) for p in args.processes.split(",") if p]
    if args.files < 1 or args.megabytes <= 0 or not counts or min(counts) < 1:
        parser.error("--files, --megabytes and every process count must be positive")
    size = int(args.megabytes * 2 ** 20)
    with tempfile.TemporaryDirectory(prefix="bench_disk_", dir=args.folder) as folder:
        print(f"{args.files} files of {size / 1e6:.1f} MB into {folder}")
        print("| processes | synced | seconds | GB/s | outputs/s |\n| --- | --- | --- | --- | --- |")
        for sync in (True, False):
            for processes in counts:
                each = [args.files // processes + (p < args.files % processes) for p in range(processes)]
                start_at = time.time() + 1.0 + 0.05 * processes   # every process filled its buffer
                with ProcessPoolExecutor(processes) as pool:
                    seconds = max(pool.map(write_files, [folder] * processes, range(processes), each,
                                           [size] * processes, [sync] * processes, [start_at] * processes))
                print(f"| {processes} | {'yes' if sync else 'no'} | {seconds:.2f} | "
                      f"{args.files * size / seconds / 1e9:.2f} | {args.files / seconds:.1f} |", flush=True)
                for path in Path(folder).iterdir():
                    path.unlink()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
