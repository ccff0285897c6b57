"""Interactive preview latency: one frame (solve + blend) at a time, as a preview session does.

Times ``pipeline.solve`` on single frames of a held-out take (S07-001 through the actor model,
noisy markers) against the embedded default index, per backend, after a warm-up.

Occlusions stay off the critical path: the index's locality tables (each marker's removal) are
built once, as at build time, and a session that opens a take prepares every distinct set of
missing markers of the take in one call (``pipeline.prepare_frame_solves``: the batched
re-weighting, and for the fit its inverses), reported apart as the take's preparation; playback
then only looks them up.
The target (2 CPU cores, any machine, so a ratio): playback with occlusions at p95 no more than 1.3x
the all-markers median, per backend. A last series re-weights on the fly instead (each new set
when its frame comes), for comparison. The machine's load average is printed: on a shared box
the ratio is what to compare.

    python perf/bench_interactive.py [--frames 200] [--backends numpy,warp-cpu] [--method fit|paper]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from lgi_gpu.core import pipeline
from lgi_gpu.core.backends import BACKENDS, get_backend
from lgi_gpu.datasets import ict, layouts
from lgi_gpu.io.markers import corrupt_markers


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--backends", default="numpy,warp-cpu")
    parser.add_argument("--method", default="fit", choices=("paper", "fit"),
                        help="the solve: the default fit (a new set of missing markers costs its re-weighting and "
                             "the fit's small corrections, lgi_gpu.fallback.local_fit.downdates) or the paper's")
    parser.add_argument("--weight-method", default="exact", choices=("exact", "moderngl", "opencl", "auto"),
                        help="how missing markers re-weight the stitching (a build option of the index)")
    args = parser.parse_args()
    params = pipeline.SolveParams(method=args.method)

    dataset = ict.default_dataset()
    layout = layouts.default_layout(dataset)
    index = pipeline.build_index(dataset, layout, params=pipeline.BuildParams(weight_method=args.weight_method),
                                 log=None)
    take = ict.load_embedded_take("S07-001").weights
    # Playback: consecutive frames (from the take's middle), occlusions in runs of ~15 frames as
    # corrupt_markers makes them; a new set of missing markers appears whenever one starts or ends.
    start = max(0, take.shape[0] // 2 - args.frames // 2)
    run = np.arange(start, min(take.shape[0], start + args.frames))
    run_truth = dataset.neutral[None].astype(np.float64) + ict.ActorFace().displacements(take[run])
    markers_all = corrupt_markers(layout.positions(run_truth), missing_fraction=0.0, seed=0)
    markers_gaps = corrupt_markers(layout.positions(run_truth), missing_fraction=0.03, seed=0)
    gaps = np.isnan(markers_gaps).any(axis=2)
    distinct = np.unique(gaps[gaps.any(axis=1)], axis=0)
    start = time.perf_counter()
    index.stitching().removal_tables.precompute()
    tables_s = time.perf_counter() - start

    print(f"ICT face: {index.n_vertices} vertices, {index.n_shapes - 1} shapes, {index.n_bundles} bundles; "
          f"{len(run)} consecutive frames, {int(gaps.any(axis=1).sum())} with gaps, {len(distinct)} distinct sets of "
          f"missing markers; solve: {args.method}; re-weighting: {args.weight_method}; locality tables {tables_s:.1f} s (once per index); "
          f"load average before {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores\n")
    print("| backend | series | median ms/frame | p95 ms/frame | p95 / all-markers median | take preparation s |")
    print("|---|---|---:|---:|---:|---:|")
    for name in args.backends.split(","):
        if name not in BACKENDS:
            raise SystemExit(f"unknown backend {name!r}")
        try:
            get_backend(name)
        except ValueError as exc:
            print(f"| {name} | unavailable: {exc} | | | | |")
            continue
        for f in range(3):  # warm-up: kernel compiles, device upload
            pipeline.solve(index, markers_gaps[f:f + 1], backend=name, params=params)
        # All markers and the prepared occluded playback alternate frame by frame, so the load of a
        # shared machine falls on both alike; the on-the-fly series runs after them.
        pipeline.clear_weight_cache()  # every backend prepares the same missing sets afresh
        pipeline.clear_fit_cache()
        start = time.perf_counter()
        pipeline.prepare_frame_solves(index, ~distinct, backend=name, params=params)
        preparation = time.perf_counter() - start
        times = {"all markers": [], "3% occluded, playback, take prepared": []}
        for f in range(len(run)):
            for label, markers in zip(times, (markers_all, markers_gaps)):
                start = time.perf_counter()
                pipeline.solve(index, markers[f:f + 1], backend=name, params=params)
                times[label].append(time.perf_counter() - start)
        pipeline.clear_weight_cache()
        pipeline.clear_fit_cache()
        times["3% occluded, playback, re-weighting on the fly"] = []
        for f in range(len(run)):
            start = time.perf_counter()
            pipeline.solve(index, markers_gaps[f:f + 1], backend=name, params=params)
            times["3% occluded, playback, re-weighting on the fly"].append(time.perf_counter() - start)
        baseline = np.median(times["all markers"]) * 1e3
        for label, series in times.items():
            series = np.array(series) * 1e3
            median, p95 = np.median(series), np.percentile(series, 95)
            prepared = f"{preparation:.2f}" if "prepared" in label else "-"
            print(f"| {name} | {label} | {median:.1f} | {p95:.1f} | {p95 / baseline:.2f} | {prepared} |")
    print(f"\nload average after {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
