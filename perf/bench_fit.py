"""Frames per second of the default solve (the neighbourhood fit), per backend, on the ICT face.

Usage::

    python perf/bench_fit.py                                   # numpy and warp-cpu, 408 shapes
    python perf/bench_fit.py --backends warp-cuda --shapes 408,1000 --frames 2000

Datasets and take as ``perf/bench_backends.py`` (the actor's range of motion with about
``--shapes`` shapes, the 150-marker default layout, the held-out take alex_rom_4 looped to
``--frames``), markers with 0.5 mm noise across and 1 mm along depth, given to the solve.

Rows, each the best of ``--repeat`` after a warm-up (Warp's compile is not counted):

* whole solve: ``pipeline.solve`` end to end, each repeat from a fresh start (nothing a solve of
  the take cached is kept: a new take of a batch) - the temporal filter, the all-present inverses and
  each set's corrections, the three fit stages on the backend, the meshes down - on all
  markers, and with 3% of the samples missing in runs (every new set of present markers then costs
  its small corrections, ``lgi_gpu.fallback.local_fit.downdates``, and a re-weighting of the
  stitching, cached within the take); the occlusions filled with the filter's estimate (the default:
  a set per frame inside a gap, as each filled sample has its own variance) and left out
  (``gap_estimates=False``);
* kernels alone: the three fit stages on one set of present markers with their inputs already on
  the device and the meshes left there (Warp backends only): what the GPU itself sustains;
* the all-present inverses: the backend's ``fit_operators`` stage alone, which every take pays once
  for its noise after the filter (on warp-cuda the local blocks on the device, the global one on
  the host; on numpy and warp-cpu all on the host), as frames/s of a take of ``--frames``.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from lgi_gpu.core import pipeline
from lgi_gpu.core.backends import get_backend, warp_available
from lgi_gpu.datasets import ict
from lgi_gpu.evaluation.metrics import format_table
from lgi_gpu.io.markers import corrupt_markers

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from pathlib import Path  # noqa: E402

from bench_backends import cached_index, take_markers  # noqa: E402

PARAMS = pipeline.SolveParams(noise_mm=(0.5, 1.0))
LEFT_OUT = pipeline.SolveParams(noise_mm=(0.5, 1.0), gap_estimates=False)   # occluded markers not filled


def log(message):
    print(message, file=sys.stderr, flush=True)


def best_of(repeat, fn, setup=None):
    times = []
    for _ in range(repeat):
        if setup is not None:
            setup()
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def fresh_take():
    """Forget what a solve of the take left cached (its re-weightings, its fit inverses), so each
    repeat costs what a new take of a batch does."""
    pipeline.clear_weight_cache()
    pipeline.clear_fit_cache()


def kernels_alone(backend_name, index, markers, repeat):
    """Seconds of the three fit stages on device-resident inputs, every marker present."""
    import warp as wp

    from lgi_gpu.fallback import local_fit as oracle
    from lgi_gpu.kernels import local_fit as kernels

    stages = get_backend(backend_name)
    model = pipeline.fit_model(index, PARAMS.rings)
    variance = np.tile((np.array([0.5, 0.5, 1.0]) * PARAMS.units_per_mm) ** 2, (index.n_bundles, 1))
    g, local = oracle.fit_operators(model, np.ones(index.n_bundles, bool), variance, PARAMS.global_prior,
                                    PARAMS.local_prior)
    arrays = stages._fit_arrays(model)
    device = stages.device
    n_frames = markers.shape[0]
    disp = wp.array((markers - model.rest[None]).reshape(n_frames, -1), dtype=wp.float64, device=device)
    n_rows = 3 * index.n_bundles
    g_d = wp.array(g[None], dtype=wp.float64, device=device)
    all_rows = wp.array(np.arange(n_rows, dtype=np.int32)[None], dtype=wp.int32, device=device)
    blocks = wp.array(local, dtype=wp.float64, device=device)
    frame_op = wp.zeros(n_frames, dtype=wp.int32, device=device)
    row_present = wp.ones((1, n_rows), dtype=wp.int32, device=device)

    def nothing_lost(n_blocks):  # a BlockCorrections of one set that lost nothing, on the device
        return (wp.zeros(n_blocks + 1, dtype=wp.int64, device=device), wp.zeros(1, dtype=wp.int64, device=device),
                wp.zeros(n_blocks + 1, dtype=wp.int64, device=device), wp.zeros(1, dtype=wp.float64, device=device), 0)

    none_missing, none_lost = nothing_lost(1), nothing_lost(index.n_bundles)
    every_frame = wp.array(np.arange(n_frames, dtype=np.int32), dtype=wp.int32, device=device)
    neutral = wp.array(index.neutral.astype(np.float64), dtype=wp.vec3d, device=device)
    csr = (wp.array(index.stitch_offsets.astype(np.int32), dtype=wp.int32, device=device),
           wp.array(index.stitch_bundles.astype(np.int32), dtype=wp.int32, device=device),
           wp.array(index.stitch_weights.astype(np.float64), dtype=wp.float64, device=device))
    groups = tuple(wp.array(a, dtype=wp.int32, device=device) for a in kernels.stitch_groups(
        index.stitch_offsets, index.stitch_bundles, index.n_bundles, kernels.BLEND_SHAPE[0]))

    def run():
        beta = kernels.global_coefficients(g_d, all_rows, frame_op, row_present, none_missing, disp)
        alpha = kernels.local_coefficients(arrays["gram"], blocks, arrays["rows"], frame_op, row_present, none_lost,
                                           disp, beta, PARAMS.global_prior)
        kernels.blend_fit(arrays["cross"], arrays["rows"], beta, alpha, every_frame, PARAMS.global_prior,
                          PARAMS.local_prior, neutral, *csr, groups)
        wp.synchronize_device(device)

    run()
    return best_of(repeat, run)


def inverses_alone(backend_name, index, repeat):
    """Seconds of the backend's fit_operators stage (once per take: its noise after the filter),
    until the inverses are ready where the coefficient stages read them."""
    stages = get_backend(backend_name)
    model = pipeline.fit_model(index, PARAMS.rings)
    variance = np.tile((np.array([0.5, 0.5, 1.0]) * PARAMS.units_per_mm) ** 2, (index.n_bundles, 1))

    def run():
        stages.fit_operators(model, variance, PARAMS.global_prior, PARAMS.local_prior)
        if backend_name.startswith("warp"):
            import warp as wp

            wp.synchronize_device(stages.device)

    run()
    return best_of(repeat, run)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--backends", default="numpy,warp-cpu")
    parser.add_argument("--shapes", default="408", help="comma-separated dataset sizes")
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--cache-dir", default="/tmp/lgi_bench")
    args = parser.parse_args(argv)
    cache = Path(args.cache_dir)
    cache.mkdir(parents=True, exist_ok=True)
    actor = ict.ActorFace()
    rows = []
    for n_shapes in [int(s) for s in args.shapes.split(",")]:
        index, _ = cached_index("base", n_shapes, actor, cache, log)
        clean = take_markers(index, actor, args.frames)
        noisy = corrupt_markers(clean, seed=0, missing_fraction=0.0)
        gappy = corrupt_markers(clean, seed=0)
        for name in args.backends.split(","):
            device = name.split("-", 1)[-1]
            if name.startswith("warp") and not warp_available(device):
                log(f"{name}: not available here, skipped")
                continue
            for label, markers, params in (("all markers", noisy, PARAMS), ("3% missing in runs", gappy, PARAMS),
                                           ("3% missing in runs, gaps left out", gappy, LEFT_OUT)):
                pipeline.solve(index, markers[:8], backend=name, params=params)  # compile, fit model
                seconds = best_of(args.repeat, lambda: pipeline.solve(index, markers, backend=name, params=params),
                                  setup=fresh_take)
                n_sets = np.unique(~np.isnan(markers).any(axis=2), axis=0).shape[0]
                rows.append({"shapes": n_shapes, "backend": name, "what": f"whole solve, {label} ({n_sets} sets)",
                             "frames": args.frames, "fps": args.frames / seconds})
                log(f"{rows[-1]}")
            if name.startswith("warp"):
                seconds = kernels_alone(name, index, noisy, args.repeat)
                rows.append({"shapes": n_shapes, "backend": name, "what": "kernels alone, device-resident",
                             "frames": args.frames, "fps": args.frames / seconds})
                log(f"{rows[-1]}")
            seconds = inverses_alone(name, index, args.repeat)
            rows.append({"shapes": n_shapes, "backend": name, "what": f"the all-present inverses: {seconds * 1e3:.1f} ms",
                         "frames": args.frames, "fps": args.frames / seconds})
            log(f"{rows[-1]}")
    print(format_table(rows, [("shapes", "shapes"), ("backend", "backend"), ("what", "what"), ("frames", "frames"),
                              ("fps", "frames/s")], floatfmt=".1f"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
