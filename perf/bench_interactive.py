"""Interactive preview latency: one frame (solve + blend) at a time, as a preview session does.

Times ``pipeline.solve`` on single frames of a held-out take (S07-001 through the actor model,
noisy markers) against the embedded default index, per backend, after a warm-up. The issue's CPU
target is 16 ms per frame on the ICT face.

Each series starts with an empty natural-neighbour weight cache, so every backend pays for the
same re-weightings: a frame whose set of missing markers is new to the series re-weights the
stitching (``--weight-method``: exact NumPy, or a rasteriser), later frames with that set reuse it.
The re-weighting frames are also reported apart. Occluded series come twice: frames spread evenly
over the take (nearly every frame a new missing set) and playback (consecutive frames, as a
preview session steps through a take).

    python perf/bench_interactive.py [--frames 200] [--backends numpy,warp-cpu]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from lgi_gpu import ict, layouts, pipeline
from lgi_gpu.backends import BACKENDS, get_backend
from lgi_gpu.markers import corrupt_markers


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--backends", default="numpy,warp-cpu,warp-cuda")
    parser.add_argument("--weight-method", default="exact", choices=("exact", "moderngl", "opencl", "auto"),
                        help="how missing markers re-weight the stitching (a build option of the index)")
    args = parser.parse_args()

    dataset = ict.default_dataset()
    layout = layouts.default_layout(dataset)
    index = pipeline.build_index(dataset, layout, params=pipeline.BuildParams(weight_method=args.weight_method),
                                 log=None)
    take = ict.load_embedded_take("S07-001").weights
    frames = np.linspace(0, take.shape[0] - 1, args.frames).astype(int)
    truth = dataset.neutral[None].astype(np.float64) + ict.ActorFace().displacements(take[frames])
    # Playback: consecutive frames (from the take's middle), occlusions in runs of ~15 frames as
    # corrupt_markers makes them; a new set of missing markers appears whenever one starts or ends.
    start = max(0, take.shape[0] // 2 - args.frames // 2)
    run = np.arange(start, min(take.shape[0], start + args.frames))
    run_truth = dataset.neutral[None].astype(np.float64) + ict.ActorFace().displacements(take[run])
    takes = {"all markers": corrupt_markers(layout.positions(truth), missing_fraction=0.0, seed=0),
             "3% occluded, frames spread over the take": corrupt_markers(layout.positions(truth),
                                                                        missing_fraction=0.03, seed=0),
             "3% occluded, playback (consecutive frames)": corrupt_markers(layout.positions(run_truth),
                                                                          missing_fraction=0.03, seed=0)}

    print(f"ICT face: {index.n_vertices} vertices, {index.n_shapes - 1} shapes, {index.n_bundles} bundles, "
          f"{index.n_simplices} simplices; {args.frames} single-frame solves per backend; re-weighting: {args.weight_method}\n")
    print("| backend | markers | median ms/frame | p95 ms/frame | frames/s (1/median) | re-weighting frames "
          "| their median ms |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for name in args.backends.split(","):
        if name not in BACKENDS:
            raise SystemExit(f"unknown backend {name!r}")
        try:
            get_backend(name)
        except ValueError as exc:
            print(f"| {name} | | unavailable: {exc} | | |")
            continue
        for label, markers in takes.items():
            for f in range(3):  # warm-up: kernel compiles, device upload
                pipeline.solve(index, markers[f:f + 1], backend=name)
            pipeline.clear_weight_cache()  # every series re-weights the same missing sets afresh
            times, new_set, seen = [], [], set()
            for f in range(len(markers)):
                missing = np.isnan(markers[f]).any(axis=1)
                new_set.append(missing.any() and missing.tobytes() not in seen)
                seen.add(missing.tobytes())
                start = time.perf_counter()
                pipeline.solve(index, markers[f:f + 1], backend=name)
                times.append(time.perf_counter() - start)
            times, new_set = np.array(times) * 1e3, np.array(new_set)
            reweighting = f"{np.median(times[new_set]):.1f}" if new_set.any() else "-"
            print(f"| {name} | {label} | {np.median(times):.1f} | {np.percentile(times, 95):.1f} | "
                  f"{1e3 / np.median(times):.0f} | {int(new_set.sum())} | {reweighting} |")


if __name__ == "__main__":
    main()
