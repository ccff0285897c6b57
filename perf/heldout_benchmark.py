"""Held-out benchmark (docs/BENCHMARK.md): the default solve against the paper's and the tuned
baselines, on takes not in the dataset, at three marker qualities.

Usage::

    python perf/heldout_benchmark.py                                   # 300 frames per take, all qualities
    python perf/heldout_benchmark.py --frames 120 --tune-frames 80 --out results.md
    python perf/heldout_benchmark.py --backend warp-cpu --no-paper     # the fit's stages as Warp kernels

Setup, all from the project's embedded data (docs/BENCHMARK.md says why each choice):

* Dataset: ``ict.default_dataset()`` - the generic ICT actor (``ict.ActorFace``: jaw on a hinge,
  combination correctives, soft saturation; not a sum of blendshapes) through ~300 poses of the
  ``alex_rom_3`` range-of-motion take plus single shapes and in-betweens. Layout:
  ``layouts.default_layout`` (150 markers on the narrow face, none on eyelids or in the lip gap);
  ``--eyelid-markers`` adds one on each upper lid (``default_layout(eyelid_markers=True)``).
* Reported takes: ``S07-001`` (a performance) and ``alex_rom_4`` (a second range of motion), neither
  in the dataset. Ground truth = ``ActorFace().displacements(take.weights)`` + neutral.
* Marker qualities: clean (no noise), 0.25 mm per axis and 0.5 mm along depth z, 0.5 / 1 mm; each
  with 3% of samples missing in runs of ~15 frames (``markers.corrupt_markers``), seeded per take;
  ``--noise-draw K`` draws them anew (every seed moves by 1000 K), to see what of a max is luck.
* Methods, all on the same markers: the default solve (``method="fit"``) given the noise, and
  estimating it; the paper's solve (``method="paper"``); the blendshape fit with the dataset
  shapes as rig, per frame and on the markers after the same temporal filter the default solve
  uses (its tuned mode weight); the fit with the 53 clean ICT expressions as rig; RBF (thin-plate) interpolation of the
  marker displacements, tuned smoothing.
* Tuning, for every method with a setting, at each quality: the setting with the least mean vertex
  error over the narrow face on the *other* reported take (S07-001's settings on alex_rom_4 and the
  reverse), on ``--tune-frames`` frames in contiguous windows, markers corrupted alike with another
  seed. The fits' ridge, RBF's smoothing and the default solve's two priors with its temporal
  filter's mode weight are all tuned so (the priors on a 4 x 4 grid at the default mode weight, then
  the mode weight at those priors); the filtered fit gets the default solve's tuned filter.
* ``--frames N`` takes N frames per take as ``--windows`` contiguous windows spread over the take
  (jitter and the filter need consecutive frames; each window is solved on its own); 0 = every frame.

Columns: vertex error mean / p95 / max (mm, narrow face), the mean error over the fastest two
seconds of the reported frames (truth's vertex speed), bundle residual max / mean (mm), the jitter
(mean second-difference norm) as a multiple of the truth's own, frames per second. A second table
gives the default solve's ratios to the best per-frame baseline and to the filtered fit.
"""

from __future__ import annotations

import os

# Single-threaded BLAS unless the caller says otherwise: the baselines do many small solves, and on a
# small shared machine OpenBLAS's threads make a 150 x 150 solve 10-100x slower than one thread does
# (measured on the 2-core box: RBF 15 vs 270 frames/s). Must be set before NumPy is imported.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from bench_common import frame_windows, log, window_jitter, write_report  # noqa: E402

from lgi_gpu.core import pipeline  # noqa: E402
from lgi_gpu.datasets import ict, layouts
from lgi_gpu.evaluation.baselines import BlendshapeFit, RbfInterpolation  # noqa: E402
from lgi_gpu.evaluation.metrics import bundle_residual, format_table, vertex_errors  # noqa: E402
from lgi_gpu.fallback import temporal  # noqa: E402
from lgi_gpu.io.markers import corrupt_markers  # noqa: E402

UNITS_PER_MM = 0.1  # ICT is in centimetres
FPS = 30.0          # the ARKit takes
REPORTED = ("S07-001", "alex_rom_4")
QUALITIES = {"clean": (0.0, 0.0), "0.25/0.5 mm": (0.25, 0.5), "0.5/1 mm": (0.5, 1.0)}
RIDGE_GRID = tuple(float(v) for v in 10.0 ** np.arange(-5.0, 1.01, 0.5))
SMOOTHING_GRID = (0.0, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0)
# The default solve's settings, each grid with the default first (a tie picks it): the priors
# (global_prior, local_prior) as a full grid, then the filter's blend of shape modes and markers alone.
GLOBAL_PRIOR_GRID = (0.03, 0.02, 0.05, 0.1)
LOCAL_PRIOR_GRID = (0.01, 0.005, 0.02, 0.05)
PRIOR_GRID = tuple((g, lp) for g in GLOBAL_PRIOR_GRID for lp in LOCAL_PRIOR_GRID)
MODE_WEIGHT_GRID = (0.75, 1.0, 0.5, 0.0)
TAKE_SEED = {"S07-001": 11, "alex_rom_4": 12}
TUNE_SEED_OFFSET = 100      # tuning markers use other noise than reported markers of the same take
DRAW_SEED_STEP = 1000       # --noise-draw K moves every markers seed by K steps, clear of the others
FAST_SECONDS = 2.0


def ground_truth(actor, neutral, weights) -> np.ndarray:
    return (neutral[None].astype(np.float32) + actor.displacements(weights)).astype(np.float32)


def take_windows(actor, dataset, layout, name, frames, windows, quality, seed):
    """Truth and corrupted markers of contiguous windows of a take."""
    take = ict.load_embedded_take(name)
    spans = frame_windows(take.n_frames, frames, windows)
    noise, depth = QUALITIES[quality]
    truth = [ground_truth(actor, dataset.neutral, take.weights[w]) for w in spans]
    markers = [corrupt_markers(layout.positions(t), seed=seed + i, noise_mm=noise, depth_noise_mm=depth,
                               units_per_mm=UNITS_PER_MM) for i, t in enumerate(truth)]
    return truth, markers


def filtered(markers, quality, modes, mode_weight):
    """The default solve's temporal filter (the quality's noise, the dataset's shape modes at the
    markers, the default solve's tuned blend of them), for a per-frame baseline."""
    noise, depth = QUALITIES[quality]
    if noise == 0 and depth == 0:
        return markers
    variance = (np.array([noise, noise, depth]) * UNITS_PER_MM) ** 2
    return temporal.filter_markers(markers, variance, FPS, modes=modes, mode_weight=mode_weight).markers


def solve_windows(solve, markers_windows):
    """Solve each window; return the meshes per window and the solve seconds."""
    outputs, seconds = [], 0.0
    for markers in markers_windows:
        start = time.perf_counter()
        vertices = solve(markers)
        seconds += time.perf_counter() - start
        outputs.append(np.asarray(vertices, dtype=np.float32))
    return outputs, seconds


def mean_error(outputs, truth, region) -> float:
    return vertex_errors(np.concatenate(outputs), np.concatenate(truth), region, units_per_mm=UNITS_PER_MM)["mean"]


def tune(label, candidates, make_solve, markers, truth, region):
    """The candidate of least mean error on the tuning windows; also every candidate's score."""
    scores = {}
    for value in candidates:
        outputs, _ = solve_windows(make_solve(value), markers)
        scores[value] = mean_error(outputs, truth, region)
    best = min(scores, key=scores.get)
    log(f"    {label}: {best} ({', '.join(f'{k}: {v:.3f}' for k, v in scores.items())})")
    return best, scores


def fit_solver(index, backend, quality, settings, estimate=False):
    """The default solve with tuned ``settings`` (global prior, local prior, mode weight)."""
    noise = None if estimate else QUALITIES[quality]
    params = pipeline.SolveParams(noise_mm=noise, global_prior=settings[0], local_prior=settings[1],
                                  mode_weight=settings[2])
    return lambda m: pipeline.solve(index, m, backend=backend, params=params, fps=FPS).vertices


def fastest_span_error(outputs, truth, region, frames: int) -> float:
    """Mean vertex error (mm) over the ``frames`` consecutive reported frames where the truth moves
    fastest (mean vertex speed over the narrow face)."""
    best, best_speed = None, -1.0
    for w, t in enumerate(truth):
        if t.shape[0] < 2:
            continue
        speed = np.linalg.norm(np.diff(t[:, :region].astype(np.float64), axis=0), axis=2).mean(axis=1)
        length = min(frames, t.shape[0]) - 1
        run = np.convolve(speed, np.ones(length), mode="valid")
        start = int(np.argmax(run))
        if run[start] / length > best_speed:
            best_speed, best = run[start] / length, (w, start, start + length + 1)
    w, a, b = best
    return vertex_errors(outputs[w][a:b], truth[w][a:b], region, units_per_mm=UNITS_PER_MM)["mean"]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=300, help="frames per reported take (0 = all)")
    parser.add_argument("--windows", type=int, default=4, help="contiguous windows the frames are split into")
    parser.add_argument("--tune-frames", type=int, default=160, help="frames of the tuning take, in --windows windows")
    parser.add_argument("--backend", default="numpy", help="solve backend (numpy, warp-cpu, warp-cuda, auto)")
    parser.add_argument("--takes", default=",".join(REPORTED), help="comma-separated reported takes")
    parser.add_argument("--qualities", default=",".join(QUALITIES), help="comma-separated marker qualities")
    parser.add_argument("--no-paper", action="store_true", help="leave out the paper's solve (the slowest row)")
    parser.add_argument("--noise-draw", type=int, default=0,
                        help="another draw of the same noise and gaps: every markers seed moves by this many steps "
                             "(0 = the README's draw)")
    parser.add_argument("--eyelid-markers", action="store_true",
                        help="the default layout plus one marker on each upper lid (every method gets them)")
    parser.add_argument("--out", default=None, help="write the tables (markdown) here")
    args = parser.parse_args(argv)
    takes = [t.strip() for t in args.takes.split(",") if t.strip()]
    qualities = [q.strip() for q in args.qualities.split(",") if q.strip()]
    draw = DRAW_SEED_STEP * args.noise_draw
    wall = time.perf_counter()

    log("dataset: default_dataset() from alex_rom_3 ...")
    dataset = ict.default_dataset()
    layout = layouts.default_layout(dataset, eyelid_markers=args.eyelid_markers)
    region = int(dataset.marker_region)
    rig_ict = ict.load_ict_face().expressions
    actor = ict.ActorFace()
    start = time.perf_counter()
    index = pipeline.build_index(dataset, layout, workers=0)
    build_seconds = time.perf_counter() - start
    log(f"  {dataset.n_shapes} shapes, {layout.n_bundles} markers, index build {build_seconds:.1f} s")
    modes = pipeline.fit_model(index, pipeline.SolveParams().rings).gram   # the shapes' covariance at the markers

    rows, ratios, notes = [], [], []
    fast_frames = int(round(FAST_SECONDS * FPS))
    for quality in qualities:
        for name in takes:
            other = [t for t in REPORTED if t != name][0]
            log(f"[{quality}] {name}: tuning on {other}")
            tune_seed = TAKE_SEED[other] + TUNE_SEED_OFFSET + draw
            tune_truth, tune_markers = take_windows(actor, dataset, layout, other, args.tune_frames, args.windows,
                                                    quality, tune_seed)
            neutral = dataset.neutral
            # The priors at the default mode weight, then the mode weight at those priors.
            priors, prior_scores = tune("default solve (global prior, local prior, mode weight)",
                                        [(g, lp, MODE_WEIGHT_GRID[0]) for g, lp in PRIOR_GRID],
                                        lambda p: fit_solver(index, args.backend, quality, p),
                                        tune_markers, tune_truth, region)
            settings, weight_scores = tune("default solve (global prior, local prior, mode weight)",
                                           [priors[:2] + (w,) for w in MODE_WEIGHT_GRID],
                                           lambda p: fit_solver(index, args.backend, quality, p),
                                           tune_markers, tune_truth, region)
            setting_scores = {**prior_scores, **weight_scores}
            tune_filtered = [filtered(m, quality, modes, settings[2]) for m in tune_markers]
            ridge, _ = tune("fit ridge", RIDGE_GRID,
                            lambda r: BlendshapeFit(neutral, dataset.shapes, layout, ridge=r).solve,
                            tune_markers, tune_truth, region)
            ridge_f, _ = tune("filtered fit ridge", RIDGE_GRID,
                              lambda r: BlendshapeFit(neutral, dataset.shapes, layout, ridge=r).solve,
                              tune_filtered, tune_truth, region)
            ridge_ict, _ = tune("ICT fit ridge", RIDGE_GRID,
                                lambda r: BlendshapeFit(neutral, rig_ict, layout, ridge=r).solve,
                                tune_markers, tune_truth, region)
            smoothing, _ = tune("RBF smoothing", SMOOTHING_GRID,
                                lambda v: RbfInterpolation(neutral, layout, smoothing=v).solve,
                                tune_markers, tune_truth, region)
            notes.append(f"- {quality}, {name}: tuned on {other} ({args.tune_frames} frames, markers seed "
                         f"{tune_seed}): default solve (global prior, local prior, mode weight) "
                         f"{settings} (mean mm by candidate: "
                         f"{', '.join(f'{k}: {v:.3f}' for k, v in setting_scores.items())}); "
                         f"fit ridge {ridge:g}; filtered fit ridge {ridge_f:g}; ICT fit ridge {ridge_ict:g}; "
                         f"RBF smoothing {smoothing:g}")

            truth, markers = take_windows(actor, dataset, layout, name, args.frames, args.windows, quality,
                                          TAKE_SEED[name] + draw)
            fit_filtered = BlendshapeFit(neutral, dataset.shapes, layout, ridge=ridge_f).solve
            methods = [
                ("default solve (noise given)", fit_solver(index, args.backend, quality, settings), "lgi"),
                ("default solve (noise estimated)", fit_solver(index, args.backend, quality, settings, True), None),
            ]
            if not args.no_paper:
                paper = pipeline.SolveParams(method="paper")
                methods.append(("paper's solve (exact)",
                                lambda m: pipeline.solve(index, m, backend=args.backend, params=paper).vertices, None))
            methods += [
                (f"fit: dataset shapes (ridge {ridge:g})",
                 BlendshapeFit(neutral, dataset.shapes, layout, ridge=ridge).solve, "baseline"),
                (f"fit: dataset shapes, same filter (ridge {ridge_f:g})",
                 lambda m: fit_filtered(filtered(m, quality, modes, settings[2])), "filtered"),
                (f"fit: 53 ICT expressions (ridge {ridge_ict:g})",
                 BlendshapeFit(neutral, rig_ict, layout, ridge=ridge_ict).solve, "baseline"),
                (f"RBF (smoothing {smoothing:g})", RbfInterpolation(neutral, layout, smoothing=smoothing).solve,
                 "baseline"),
            ]
            n_frames = sum(m.shape[0] for m in markers)
            truth_jitter = window_jitter(truth, region)
            group = []
            for label, solve, role in methods:
                outputs, seconds = solve_windows(solve, markers)
                pred, all_truth, all_markers = np.concatenate(outputs), np.concatenate(truth), np.concatenate(markers)
                err = vertex_errors(pred, all_truth, region, units_per_mm=UNITS_PER_MM)
                res = bundle_residual(layout, pred, all_markers, units_per_mm=UNITS_PER_MM)
                row = {"take": name, "quality": quality, "method": label, "frames": n_frames,
                       "mean": err["mean"], "p95": err["p95"], "max": err["max"],
                       "fast": fastest_span_error(outputs, truth, region, fast_frames),
                       "res_max": res["max"], "res_mean": res["mean"],
                       "jitter": window_jitter(outputs, region) / truth_jitter,
                       "fps": n_frames / seconds if seconds > 0 else float("nan"), "role": role}
                rows.append(row)
                group.append(row)
                log(f"  {label}: mean {err['mean']:.3f} p95 {err['p95']:.3f} max {err['max']:.2f} mm, "
                    f"fast {row['fast']:.3f}, jitter x{row['jitter']:.2f}, {row['fps']:.1f} frames/s")
            lgi = next(r for r in group if r["role"] == "lgi")
            baselines = [r for r in group if r["role"] == "baseline"]
            filt = next(r for r in group if r["role"] == "filtered")
            ratio = {"take": name, "quality": quality}
            for key in ("mean", "p95", "max", "fast"):
                best = min(baselines, key=lambda r: r[key])
                ratio[key] = lgi[key] / best[key]
                ratio[key + "_f"] = lgi[key] / filt[key]
            ratio["jitter"] = lgi["jitter"]
            ratios.append(ratio)

    columns = [("take", "take"), ("quality", "markers"), ("method", "method"), ("frames", "frames"),
               ("mean", "error mean (mm)"), ("p95", "p95 (mm)"), ("max", "max (mm)"),
               ("fast", "fastest 2 s mean (mm)"), ("res_max", "bundle residual max (mm)"),
               ("res_mean", "residual mean (mm)"), ("jitter", "jitter / truth's"), ("fps", "frames/s")]
    ratio_columns = [("take", "take"), ("quality", "markers"),
                     ("mean", "mean / best baseline"), ("p95", "p95 / best"), ("max", "max / best"),
                     ("fast", "fastest 2 s / best"), ("mean_f", "mean / filtered fit"),
                     ("p95_f", "p95 / filtered fit"), ("max_f", "max / filtered fit"),
                     ("fast_f", "fastest 2 s / filtered fit"), ("jitter", "jitter / truth's")]
    lines = [
        "# Held-out benchmark",
        "",
        f"Dataset: `default_dataset()` ({dataset.n_shapes} shapes from alex_rom_3 through the non-linear "
        f"ActorFace), {layout.n_bundles} markers (`default_layout`"
        + (", eyelid_markers=True" if args.eyelid_markers else "") + f"); errors over the narrow face "
        f"({region} vertices). Markers: the quality's noise per axis / along z, 3% missing in runs "
        f"(mean 15 frames), noise draw {args.noise_draw}. Frames: "
        + ("every frame" if args.frames <= 0 else f"{args.frames} per take in {args.windows} contiguous windows")
        + f". Backend `{args.backend}`. Machine: {platform.machine()}, {os.cpu_count()} CPUs, "
        f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}. Index build {build_seconds:.1f} s.",
        "",
        format_table(rows, columns, floatfmt=".3f"),
        "The default solve (noise given) against the best per-frame baseline of each metric (fit: dataset "
        "shapes, fit: ICT expressions, RBF) and against the dataset-shape fit given the same temporal "
        "filter (below 1: the default solve is better):",
        "",
        format_table(ratios, ratio_columns, floatfmt=".2f"),
        "Tuning (least mean vertex error over the narrow face on the other take):",
        "",
        *notes,
        "",
        f"Total wall time {time.perf_counter() - wall:.0f} s.",
    ]
    write_report(lines, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
