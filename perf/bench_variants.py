"""The paper's solve and its variants in one table: LGI, LGI + jaw, LGI + temporal smoothing, the RBF variant, on a held-out take.

Usage::

    python perf/bench_variants.py                         # 300 frames of S07-001 in 5 windows
    python perf/bench_variants.py --frames 120 --windows 2 --cache /tmp/lgi_cache --out variants.md

Setup (the held-out benchmark's, perf/heldout_benchmark.py): dataset ``make_rom_dataset(alex_rom_3,
n_poses=--poses)`` (300 = ``default_dataset()``) through the non-linear ``ict.ActorFace``; layout
``default_layout`` (150 markers); reported take S07-001 (not in the dataset), ground truth = the
actor's meshes; markers = the layout's points on them corrupted by ``markers.corrupt_markers`` (0.5 mm
per axis, 1 mm in depth, 3% missing in runs of ~15 frames), seed 11 + window. ``--frames`` frames
are taken as ``--windows`` contiguous windows spread over the take (jitter and smoothing need
consecutive frames; each window is solved on its own).

Rows, all from the same markers:

* LGI: ``pipeline.solve`` (natural-neighbour stitching);
* LGI + jaw: ``jaw.solve_jaw`` through ``--bins`` jaw bins, angle given (the actor's) or estimated
  from the chin and lower-lip markers;
* LGI + smoothing: ``smoothing.smooth_solve``, central moving average of each bundle's shape
  weights over W frames, with the projection residual averaged too, or re-carried (marker minus
  the smoothed local geometry's bundle point: the surface passes through the markers again); also
  on the jaw path (estimated angle), where the average is in the unskinned space;
* LGI RBF variant: ``rbf_variant.RbfWeightBlend``, Gaussian RBF interpolation of the shape weights
  (constant term, Euclidean distance) plus a thin-plate interpolation of the remaining residuals;
  and, for reference, without that residual step.

Tuned on another take (alex_rom_4, ``--tune-frames`` frames in windows of 60, markers seed 112 +
window), by least mean vertex error over the narrow face: the smoothing window W (separately for
the averaged and re-carried residual) and the RBF width (a multiple of the mean bundle spacing).
``--smooth-reference`` adds an untuned short window (default 5 frames) for the lag/jitter trade-off.

Columns: vertex error mean / p95 / max (mm) over the narrow face, bundle residual max and mean (mm;
distance from each present marker to its surface point), jitter (mean norm of the vertex second
difference, mm) beside the ground truth's, and frames/s of the whole path on this machine (solve +
post-processing; a path that re-blends solves without the natural-neighbour blend first; no
natural-neighbour weights are cached from one row to the next).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from bench_common import cached, frame_windows, jaw_benchmark_face, log, window_jitter, write_report  # noqa: E402

from lgi_gpu.core import pipeline  # noqa: E402
from lgi_gpu.core.index import load_index, save_index  # noqa: E402
from lgi_gpu.datasets import ict
from lgi_gpu.evaluation.metrics import bundle_residual, format_table, vertex_errors  # noqa: E402
from lgi_gpu.io.markers import corrupt_markers  # noqa: E402
from lgi_gpu.variants.index_set import Blender, load_index_set, save_index_set  # noqa: E402
from lgi_gpu.variants.jaw import build_jaw_index, solve_jaw_detailed  # noqa: E402
from lgi_gpu.variants.rbf import RbfWeightBlend  # noqa: E402
from lgi_gpu.variants.smoothing import smooth_solve  # noqa: E402

PAPER = pipeline.SolveParams(method="paper")  # the paper's solve and its variants

UNITS_PER_MM = 0.1
REPORTED, TUNING = "S07-001", "alex_rom_4"
REPORTED_SEED, TUNING_SEED = 11, 112




def take_data(actor, dataset, layout, name, frames, windows, seed):
    take = ict.load_embedded_take(name)
    spans = frame_windows(take.n_frames, frames, windows)
    neutral = dataset.neutral[None].astype(np.float64)
    weights = [take.weights[s] for s in spans]
    truth = [neutral + actor.displacements(w) for w in weights]
    markers = [corrupt_markers(layout.positions(t), seed=seed + i, units_per_mm=UNITS_PER_MM)
               for i, t in enumerate(truth)]
    return {"spans": spans, "weights": weights, "truth": truth, "markers": markers}


def measure(layout, region, truth, markers, outputs, seconds, label):
    pred = np.concatenate(outputs)
    t = np.concatenate(truth)
    m = np.concatenate(markers)
    err = vertex_errors(pred, t, region, units_per_mm=UNITS_PER_MM)
    res = bundle_residual(layout, pred, m, units_per_mm=UNITS_PER_MM)
    row = {"method": label, "mean": err["mean"], "p95": err["p95"], "max": err["max"], "res_max": res["max"],
           "res_mean": res["mean"], "jitter": window_jitter(outputs, region),
           "truth_jitter": window_jitter(truth, region), "fps": pred.shape[0] / seconds if seconds > 0 else np.nan}
    log(f"  {label}: mean {err['mean']:.3f} p95 {err['p95']:.3f} max {err['max']:.2f} mm, residual max "
        f"{res['max']:.2g} mm, jitter {row['jitter']:.3f} (truth {row['truth_jitter']:.3f}), {row['fps']:.1f} frames/s")
    return row


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=300, help="frames of S07-001 (0 = all)")
    parser.add_argument("--windows", type=int, default=5)
    parser.add_argument("--poses", type=int, default=300)
    parser.add_argument("--bins", type=int, default=1, help="jaw bins")
    parser.add_argument("--overlap", type=float, default=0.25)
    parser.add_argument("--tune-frames", type=int, default=120, help="alex_rom_4 frames for tuning (windows of 60)")
    parser.add_argument("--smooth-windows", default="3,5,9,13,19,25,31")
    parser.add_argument("--smooth-reference", type=int, default=5,
                        help="also report this (untuned) window, residual averaged (0: no such row)")
    parser.add_argument("--rbf-widths", default="0.4,0.5,0.6,0.75,1.0,1.25",
                        help="Gaussian widths to tune over, in mean bundle spacings")
    parser.add_argument("--backend", default="numpy")
    parser.add_argument("--cache", default=None)
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    wall = time.perf_counter()
    cache = Path(args.cache) if args.cache else None
    if cache:
        cache.mkdir(parents=True, exist_ok=True)

    actor, rig, dataset, layout = jaw_benchmark_face(args.poses)
    region = int(dataset.marker_region)
    key = dataset.fingerprint() + layout.fingerprint()
    start = time.perf_counter()
    plain, hit = cached(cache, "plain", key, lambda: pipeline.build_index(dataset, layout, log=None),
                        save_index, load_index)
    build_plain = "cached" if hit else f"{time.perf_counter() - start:.1f} s"
    start = time.perf_counter()
    jaw_set, hit = cached(cache, f"jaw{args.bins}-o{args.overlap:g}", key,
                          lambda: build_jaw_index(dataset, layout, rig, bins=args.bins, overlap=args.overlap, log=None),
                          save_index_set, load_index_set)
    build_jaw = "cached" if hit else f"{time.perf_counter() - start:.1f} s"
    blender = Blender.from_index(plain)
    jaw_blender = jaw_set.blender()
    log(f"dataset {dataset.n_shapes} shapes, {layout.n_bundles} markers; builds: plain {build_plain}, jaw {build_jaw}")

    # ---- tuning on alex_rom_4
    tune = take_data(actor, dataset, layout, TUNING, args.tune_frames, max(1, args.tune_frames // 60), TUNING_SEED)
    tune_truth = np.concatenate(tune["truth"])
    tune_solves = [pipeline.solve(plain, m, backend=args.backend, params=PAPER) for m in tune["markers"]]

    def tune_error(outputs):
        return vertex_errors(np.concatenate(outputs), tune_truth, region, units_per_mm=UNITS_PER_MM)["mean"]

    scores = {"lgi": tune_error([r.vertices for r in tune_solves])}
    smooth_scores = {False: {}, True: {}}
    for window in [int(w) for w in args.smooth_windows.split(",")]:
        for recarry in (False, True):
            smooth_scores[recarry][window] = tune_error(
                [smooth_solve(blender, r, m, window=window, recarry=recarry).vertices
                 for r, m in zip(tune_solves, tune["markers"])])
    best_window = {rc: min(s, key=s.get) for rc, s in smooth_scores.items()}
    rbf_scores = {}
    for scale in [float(w) for w in args.rbf_widths.split(",")]:
        rbf = RbfWeightBlend(blender, width_scale=scale)
        rbf_scores[scale] = tune_error([rbf.solve(r, m) for r, m in zip(tune_solves, tune["markers"])])
    best_width = min(rbf_scores, key=rbf_scores.get)
    log(f"tuned on {TUNING}: smoothing window {best_window}, RBF width {best_width} x spacing")

    # Warm-up: an index derives its simplex matrices on first use; keep that out of the timings.
    solve_jaw_detailed(jaw_set, tune["markers"][0][:3], backend=args.backend)

    # ---- reported take
    data = take_data(actor, dataset, layout, REPORTED, args.frames, args.windows, REPORTED_SEED)
    truth, markers = data["truth"], data["markers"]
    n_frames = sum(s.size for s in data["spans"])
    rows = []

    def timed(fn):
        # Each path starts cold: no natural-neighbour weights cached from an earlier row's masks.
        blender.clear_cache()
        jaw_blender.clear_cache()
        outputs, seconds = [], 0.0
        for i, m in enumerate(markers):
            t0 = time.perf_counter()
            value = fn(i, m)
            seconds += time.perf_counter() - t0
            outputs.append(value)
        return outputs, seconds

    solves, t_lgi = timed(lambda i, m: pipeline.solve(plain, m, backend=args.backend, params=PAPER))
    rows.append(measure(layout, region, truth, markers, [r.vertices for r in solves], t_lgi,
                        "LGI (natural neighbours)"))
    angles = [actor.jaw_angle(w) for w in data["weights"]]
    jaw_given, t_given = timed(lambda i, m: solve_jaw_detailed(jaw_set, m, jaw=angles[i], backend=args.backend))
    rows.append(measure(layout, region, truth, markers, [s.result.vertices for s in jaw_given], t_given,
                        f"LGI + jaw ({args.bins} bin(s), angle given)"))
    jaw_est, t_est = timed(lambda i, m: solve_jaw_detailed(jaw_set, m, backend=args.backend))
    rows.append(measure(layout, region, truth, markers, [s.result.vertices for s in jaw_est], t_est,
                        f"LGI + jaw ({args.bins} bin(s), angle estimated)"))
    jaw_light, t_jaw_light = timed(lambda i, m: solve_jaw_detailed(jaw_set, m, backend=args.backend, vertices=False))
    angle_error = np.degrees(np.abs(np.concatenate([s.jaw[:, 0] for s in jaw_est]) - np.concatenate(angles)))
    # Smoothing and the RBF variant need only the chosen local geometry: their solves skip the blend.
    light, t_light = timed(lambda i, m: pipeline.solve(plain, m, backend=args.backend, params=PAPER, vertices=False))
    smoothing_runs = [(best_window[False], False, ""), (best_window[True], True, "")]
    if args.smooth_reference and args.smooth_reference != best_window[False]:
        smoothing_runs.insert(0, (args.smooth_reference, False, ", untuned"))
    for w, recarry, note in smoothing_runs:
        label = "re-carried" if recarry else "averaged"
        out, t = timed(lambda i, m: smooth_solve(blender, light[i], m, window=w, recarry=recarry).vertices)
        rows.append(measure(layout, region, truth, markers, out, t_light + t,
                            f"LGI + smoothing (W={w}{note}, residual {label})"))
    for recarry in (False, True):
        w = best_window[recarry]
        label = "re-carried" if recarry else "averaged"
        out, t = timed(lambda i, m: smooth_solve(jaw_blender, jaw_light[i].result, m, window=w, recarry=recarry,
                                                 jaw=jaw_light[i].jaw).vertices)
        rows.append(measure(layout, region, truth, markers, out, t_jaw_light + t,
                            f"LGI + jaw (estimated) + smoothing (W={w}, residual {label})"))
    rbf = RbfWeightBlend(blender, width_scale=best_width)
    out, t = timed(lambda i, m: rbf.solve(light[i], m))
    rows.append(measure(layout, region, truth, markers, out, t_light + t,
                        f"LGI RBF variant (width {best_width:g} x {rbf.spacing * 10:.1f} mm, + thin-plate residual)"))
    out, t = timed(lambda i, m: rbf.solve(light[i], m, residual_step=False))
    rows.append(measure(layout, region, truth, markers, out, t_light + t, "LGI RBF variant, no residual step"))

    columns = [("method", "method"), ("mean", "error mean (mm)"), ("p95", "error p95 (mm)"), ("max", "error max (mm)"),
               ("res_max", "bundle residual max (mm)"), ("res_mean", "bundle residual mean (mm)"),
               ("jitter", "jitter (mm)"), ("truth_jitter", "truth jitter (mm)"), ("fps", "frames/s")]
    table = format_table(rows, columns, floatfmt=".3f")
    lines = [
        "# Jaw, smoothing and RBF variants on a held-out take", "",
        f"Take {REPORTED}: {n_frames} frames in {len(data['spans'])} contiguous windows of "
        f"{data['spans'][0].size}; ground truth `ict.ActorFace`; dataset `make_rom_dataset(alex_rom_3, "
        f"n_poses={args.poses})` ({dataset.n_shapes} shapes), {layout.n_bundles} markers, errors over the narrow face "
        f"({region} vertices). Markers: 0.5 mm noise per axis, 1 mm in depth, 3% missing in runs. Index builds: "
        f"plain {build_plain}, jaw ({args.bins} bin(s), overlap {args.overlap:g}) {build_jaw}. Backend "
        f"`{args.backend}`; {platform.machine()}, {os.cpu_count()} CPUs, OPENBLAS_NUM_THREADS="
        f"{os.environ.get('OPENBLAS_NUM_THREADS')}.", "",
        table,
        f"Jaw angle estimated from the chin and lower-lip markers: mean error {angle_error.mean():.3f} deg, max "
        f"{angle_error.max():.3f} deg (range of motion 0 to {np.degrees(actor.theta_max):.2f} deg).", "",
        f"Tuned on {TUNING} ({sum(s.size for s in tune['spans'])} frames in windows of {tune['spans'][0].size}, "
        f"markers seed {TUNING_SEED}+window), mean vertex error (mm); LGI there: {scores['lgi']:.3f}.",
        "- smoothing window, residual averaged: "
        + ", ".join(f"{k}: {v:.3f}" for k, v in smooth_scores[False].items()),
        "- smoothing window, residual re-carried: "
        + ", ".join(f"{k}: {v:.3f}" for k, v in smooth_scores[True].items()),
        f"- RBF width (x mean bundle spacing {rbf.spacing * 10:.2f} mm): "
        + ", ".join(f"{k:g}: {v:.3f}" for k, v in rbf_scores.items()), "",
        f"Total wall time {time.perf_counter() - wall:.0f} s.",
    ]
    write_report(lines, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
