"""Where a default solve's GPU time goes: wall time per take and the GPU's activity per kernel,
graph and copy (Warp's CUDA timing, ``wp.timing_begin``), on warp-cuda.

Usage::

    python perf/profile_gpu_kernels.py                      # 300-frame takes with and without gaps, 1000 frames with
    python perf/profile_gpu_kernels.py --takes gaps:300 --repeat 8

Index and takes as ``perf/bench_batch.py``'s (the default ICT dataset of ``--poses`` poses, the
held-out take S07-001 through the actor, noise as ``corrupt_markers`` gives it, 3% of samples missing
in runs for a take with gaps). Each take kind is solved ``--repeat`` times, each a new take (new frames
and noise: nothing a solve cached serves the next), for its wall times, then once more under the
CUDA timer. The GPU activity is what the timer saw: kernels, captured graphs (the inverses' sweeps
are one graph each) and copies, summed per name; it overlaps the host's work, so it is a floor of
the take's time on this GPU, not a part of its wall time.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from bench_batch import cached_index, make_takes  # noqa: E402

from lgi_gpu.capture.takes import read_take_for_index  # noqa: E402
from lgi_gpu.core import pipeline  # noqa: E402
from lgi_gpu.core.backends import warp_available  # noqa: E402

MISSING = {"gaps": 0.03, "clean": 0.0}


def parse_takes(text: str) -> list[tuple[str, int]]:
    """``"gaps:300,clean:300"`` -> [("gaps", 300), ("clean", 300)]; ValueError naming a bad entry."""
    takes = []
    for entry in text.split(","):
        kind, _, frames = entry.partition(":")
        if kind not in MISSING or not frames.isdigit() or int(frames) < 1:
            raise ValueError(f"'{entry}' is not KIND:FRAMES with KIND gaps or clean and FRAMES > 0")
        takes.append((kind, int(frames)))
    return takes


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--poses", type=int, default=300, help="range-of-motion poses of the default dataset")
    parser.add_argument("--takes", default="gaps:300,clean:300,gaps:1000", help="KIND:FRAMES, comma-separated")
    parser.add_argument("--repeat", type=int, default=4, help="timed solves per take kind, each a new take")
    parser.add_argument("--top", type=int, default=10, help="names listed per take kind")
    parser.add_argument("--cache-dir", default="/tmp/lgi_bench")
    args = parser.parse_args(argv)
    try:
        takes = parse_takes(args.takes)
    except ValueError as error:
        parser.error(f"--takes: {error}")
    if args.repeat < 1:
        parser.error(f"--repeat must be at least 1, got {args.repeat}")
    if not warp_available("cuda"):
        print("not run: Warp sees no CUDA device here")
        return 1
    import warp as wp

    from lgi_gpu.kernels.stages import quiet_warp

    quiet_warp()
    cache = Path(args.cache_dir)
    cache.mkdir(parents=True, exist_ok=True)
    index = cached_index(args.poses, cache, lambda line: print(line, file=sys.stderr))
    folder = tempfile.TemporaryDirectory(prefix="profile_gpu_kernels_")   # removed at exit
    work = Path(folder.name)
    set_number = 0

    def new_take(n_frames: int, missing: float) -> np.ndarray:
        """bench_batch's take of a set of its own: other frames and noise than every take before."""
        nonlocal set_number
        set_number += 1
        path, = make_takes(index, 1, n_frames, work / f"set{set_number}", set_number, missing)
        return read_take_for_index(index, path).markers

    def solve(markers) -> float:
        wp.synchronize()
        start = time.perf_counter()
        pipeline.solve(index, markers, backend="warp-cuda")
        wp.synchronize()
        return time.perf_counter() - start

    solve(new_take(takes[0][1], MISSING[takes[0][0]]))   # Warp's compile and the index's upload
    print(f"{wp.get_device('cuda').name}, {index.n_shapes - 1} shapes, {index.n_bundles} markers")
    for kind, n_frames in takes:
        walls = [solve(new_take(n_frames, MISSING[kind])) * 1e3 for _ in range(args.repeat)]
        markers = new_take(n_frames, MISSING[kind])
        wp.synchronize()
        wp.timing_begin(cuda_filter=wp.TIMING_ALL)
        pipeline.solve(index, markers, backend="warp-cuda")
        wp.synchronize()
        results = wp.timing_end()
        per_name = defaultdict(lambda: [0.0, 0])
        for result in results:
            per_name[result.name][0] += result.elapsed
            per_name[result.name][1] += 1
        total = sum(ms for ms, _ in per_name.values())
        print(f"{kind}, {n_frames} frames: wall ms median {np.median(walls):.1f} (each: "
              f"{', '.join(f'{w:.1f}' for w in walls)}); GPU activity {total:.1f} ms")
        for name, (ms, count) in sorted(per_name.items(), key=lambda item: -item[1][0])[:args.top]:
            print(f"  {ms:8.2f} ms  x{count:<4d} {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
