"""Held-out benchmark (docs BENCHMARK.md): LGI against the tuned baselines on takes not in the dataset.

Usage::

    python perf/heldout_benchmark.py                       # default: 600 frames per take
    python perf/heldout_benchmark.py --frames 0            # every frame (slow on CPU: LGI ~5 frames/s)
    python perf/heldout_benchmark.py --frames 120 --out results.md

Setup, all from the project's embedded data:

* Dataset: ``ict.default_dataset()`` - the generic ICT actor (``ict.ActorFace``: jaw on a hinge,
  combination correctives, soft saturation; not a sum of blendshapes) through ~300 poses of the
  ``alex_rom_3`` range-of-motion take plus single shapes and in-betweens. Layout:
  ``layouts.default_layout`` (~150 markers on the narrow face, none on eyelids or in the lip gap).
* Reported takes: ``S07-001`` (a performance) and ``alex_rom_4`` (a second range of motion), neither
  in the dataset. Ground truth = ``ActorFace().displacements(take.weights)`` + neutral.
* Markers: the layout's surface points on the ground truth, corrupted by
  ``markers.corrupt_markers`` (0.5 mm per axis, 1 mm along depth z, 3% of samples missing in runs of
  ~15 frames), seeded per take.
* Methods, all on the same markers: LGI (``pipeline.build_index`` + ``pipeline.solve``); the
  blendshape fit with the dataset shapes as rig; the fit with the 53 clean ICT expressions as rig;
  RBF (thin-plate spline) interpolation of the marker displacements over the neutral, with tuned
  smoothing and, for reference, purely interpolating (smoothing 0).
* Tuning (an untuned baseline is a strawman): each fit's ridge and the RBF smoothing are chosen by
  least mean vertex error over the narrow face on a tuning take other than the reported one,
  with markers corrupted the same way (another seed). ``--tune-on cross`` (default) tunes the
  parameters used for S07-001 on alex_rom_4 and those for alex_rom_4 on S07-001: a held-out take
  tunes a held-out take. ``--tune-on rom3`` tunes once on alex_rom_3 frames that are not dataset
  poses (nor within 2 frames of one); those frames lie close to the dataset, which favours a weak
  ridge for the dataset-shape fit.
* ``--frames N`` takes N frames per take as ``--windows`` contiguous windows spread over the take
  (jitter needs consecutive frames; each window is solved on its own); 0 = every frame, one window.

Output: ONE markdown table (per take x method: vertex error mean / p95 / max in mm over the narrow
face, bundle residual max and mean in mm, jitter against the ground truth's own, frames/s, build
time), followed by what was tuned and on what. Printed, and written to ``--out``.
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

from lgi_gpu import ict, layouts, pipeline  # noqa: E402
from lgi_gpu.baselines import BlendshapeFit, RbfInterpolation, tune_parameter, tune_ridge  # noqa: E402
from lgi_gpu.markers import corrupt_markers  # noqa: E402
from lgi_gpu.metrics import bundle_residual, format_table, vertex_errors  # noqa: E402
from bench_common import frame_windows, log, window_jitter, write_report  # noqa: E402

UNITS_PER_MM = 0.1  # ICT is in centimetres
REPORTED = ("S07-001", "alex_rom_4")
RIDGE_GRID = tuple(float(v) for v in 10.0 ** np.arange(-3.0, 2.01, 0.5))
SMOOTHING_GRID = (0.0, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0, 300.0)
TAKE_SEED = {"S07-001": 11, "alex_rom_4": 12, "alex_rom_3": 13}
TUNE_SEED_OFFSET = 100  # tuning markers use other noise than reported markers of the same take



def tuning_frames(n_frames: int, count: int) -> np.ndarray:
    """``count`` frames spread evenly over a take (the fits and RBF need no temporal order)."""
    return np.unique(np.linspace(0, n_frames - 1, min(count, n_frames)).round().astype(int))


def ground_truth(actor, neutral, weights) -> np.ndarray:
    return (neutral[None].astype(np.float32) + actor.displacements(weights)).astype(np.float32)


def tune_all(dataset, layout, rig_ict, markers, truth, region) -> tuple[dict, dict]:
    """Tuned parameters (and score tables) of every baseline on one tuning set."""
    neutral = dataset.neutral
    params, scores = {}, {}
    for key, rig in (("fit-dataset", dataset.shapes), ("fit-ict", rig_ict)):
        start = time.perf_counter()
        best, s = tune_ridge(lambda r, rig=rig: BlendshapeFit(neutral, rig, layout, ridge=r), markers, truth,
                             RIDGE_GRID, region=region, units_per_mm=UNITS_PER_MM, return_scores=True)
        params[key], scores[key] = best, s
        log(f"    {key}: ridge {best:g} ({time.perf_counter() - start:.0f} s)")
    start = time.perf_counter()
    best, s = tune_parameter(lambda v: RbfInterpolation(neutral, layout, smoothing=v), markers, truth,
                             SMOOTHING_GRID, region=region, units_per_mm=UNITS_PER_MM, return_scores=True)
    params["rbf"], scores["rbf"] = best, s
    log(f"    rbf: smoothing {best:g} ({time.perf_counter() - start:.0f} s)")
    return params, scores


def run_windows(solve, markers_windows):
    """Solve each window; return the concatenated meshes and the solve seconds."""
    outputs, seconds = [], 0.0
    for markers in markers_windows:
        start = time.perf_counter()
        vertices = solve(markers)
        seconds += time.perf_counter() - start
        outputs.append(np.asarray(vertices, dtype=np.float32))
    return outputs, seconds



def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=600,
                        help="frames per reported take (0 = all; default 600, see the module docstring)")
    parser.add_argument("--windows", type=int, default=4, help="contiguous windows the frames are split into")
    parser.add_argument("--tune-frames", type=int, default=200, help="frames of the tuning take")
    parser.add_argument("--tune-on", choices=("cross", "rom3"), default="cross")
    parser.add_argument("--backend", default="numpy", help="LGI solve backend (numpy, warp-cpu, warp-cuda, auto)")
    parser.add_argument("--takes", default=",".join(REPORTED), help="comma-separated reported takes")
    parser.add_argument("--out", default=None, help="write the table (markdown) here")
    args = parser.parse_args(argv)
    takes = [t.strip() for t in args.takes.split(",") if t.strip()]
    wall = time.perf_counter()

    log("dataset: default_dataset() from alex_rom_3 ...")
    dataset = ict.default_dataset()
    layout = layouts.default_layout(dataset)
    region = int(dataset.marker_region)
    face = ict.load_ict_face()
    rig_ict = face.expressions
    actor = ict.ActorFace()
    log(f"  {dataset.n_shapes} shapes, {dataset.n_vertices} vertices, {layout.n_bundles} markers, "
        f"narrow face {region} vertices")
    start = time.perf_counter()
    index = pipeline.build_index(dataset, layout)
    build_seconds = time.perf_counter() - start
    log(f"  index build {build_seconds:.1f} s")

    # ---- reported takes: ground truth and markers
    data = {}
    for name in takes:
        take = ict.load_embedded_take(name)
        windows = frame_windows(take.n_frames, args.frames, args.windows)
        truth = [ground_truth(actor, dataset.neutral, take.weights[w]) for w in windows]
        rng_seed = TAKE_SEED.get(name, 0)
        markers = [corrupt_markers(layout.positions(t), seed=rng_seed + i, units_per_mm=UNITS_PER_MM)
                   for i, t in enumerate(truth)]
        data[name] = {"take": take, "windows": windows, "truth": truth, "markers": markers}
        log(f"take {name}: {sum(w.size for w in windows)} of {take.n_frames} frames in {len(windows)} window(s)")

    # ---- tuning
    def tuning_set(name, exclude=None):
        take = ict.load_embedded_take(name)
        candidates = np.arange(take.n_frames)
        if exclude is not None:
            candidates = candidates[~exclude]
        pick = candidates[tuning_frames(candidates.size, args.tune_frames)]
        truth = ground_truth(actor, dataset.neutral, take.weights[pick])
        markers = corrupt_markers(layout.positions(truth), seed=TAKE_SEED.get(name, 0) + TUNE_SEED_OFFSET,
                                  units_per_mm=UNITS_PER_MM)
        return pick, markers, truth

    tuned, tuning_notes = {}, []
    if args.tune_on == "rom3":
        rom = ict.load_embedded_take("alex_rom_3")
        used = np.array([int(n[4:]) for n in dataset.names if n.startswith("rom_")], dtype=np.int64)
        exclude = np.zeros(rom.n_frames, bool)
        for offset in range(-2, 3):
            exclude[np.clip(used + offset, 0, rom.n_frames - 1)] = True
        pick, markers, truth = tuning_set("alex_rom_3", exclude)
        log(f"tuning on alex_rom_3: {pick.size} frames not within 2 frames of a dataset pose")
        params, scores = tune_all(dataset, layout, rig_ict, markers, truth, region)
        for name in takes:
            tuned[name] = params
        tuning_notes.append((f"alex_rom_3 ({pick.size} frames spread over the take, none within 2 frames of "
                             f"the {used.size} dataset poses)", takes, params, scores))
    else:
        for name in takes:
            other = [t for t in REPORTED if t != name][0] if name in REPORTED else "alex_rom_4"
            cached = [n for n in tuning_notes if n[0].startswith(other)]
            if cached:
                cached[0][1].append(name)
                tuned[name] = cached[0][2]
                continue
            pick, markers, truth = tuning_set(other)
            log(f"tuning for {name} on {other}: {pick.size} frames")
            params, scores = tune_all(dataset, layout, rig_ict, markers, truth, region)
            tuned[name] = params
            tuning_notes.append((f"{other} ({pick.size} frames spread over the take, markers seed "
                                 f"{TAKE_SEED.get(other, 0) + TUNE_SEED_OFFSET})", [name], params, scores))

    # ---- reconstruct and measure
    rows = []
    for name in takes:
        d = data[name]
        params = tuned[name]
        n_frames = sum(w.size for w in d["windows"])
        truth_jitter = window_jitter(d["truth"], region)
        methods = [
            ("LGI", lambda m: pipeline.solve(index, m, backend=args.backend).vertices, build_seconds),
            (f"fit: dataset shapes (ridge {params['fit-dataset']:g})",
             BlendshapeFit(dataset.neutral, dataset.shapes, layout, ridge=params["fit-dataset"]).solve, None),
            (f"fit: 53 ICT expressions (ridge {params['fit-ict']:g})",
             BlendshapeFit(dataset.neutral, rig_ict, layout, ridge=params["fit-ict"]).solve, None),
            (f"RBF (smoothing {params['rbf']:g})",
             RbfInterpolation(dataset.neutral, layout, smoothing=params["rbf"]).solve, None),
        ]
        if params["rbf"] != 0.0:
            methods.append(("RBF, interpolating (smoothing 0)",
                            RbfInterpolation(dataset.neutral, layout, smoothing=0.0).solve, None))
        for label, solve, build in methods:
            log(f"{name}: {label} ...")
            outputs, seconds = run_windows(solve, d["markers"])
            pred = np.concatenate(outputs)
            truth = np.concatenate(d["truth"])
            markers = np.concatenate(d["markers"])
            err = vertex_errors(pred, truth, region, units_per_mm=UNITS_PER_MM)
            res = bundle_residual(layout, pred, markers, units_per_mm=UNITS_PER_MM)
            rows.append({
                "take": name, "method": label, "frames": n_frames,
                "mean": err["mean"], "p95": err["p95"], "max": err["max"],
                "res_max": res["max"], "res_mean": res["mean"],
                "jitter": window_jitter(outputs, region), "truth_jitter": truth_jitter,
                "fps": n_frames / seconds if seconds > 0 else float("nan"),
                "build": f"{build:.1f}" if build is not None else "",
            })
            log(f"  mean {err['mean']:.3f} p95 {err['p95']:.3f} max {err['max']:.2f} mm, residual max "
                f"{res['max']:.3g} mm, {rows[-1]['fps']:.1f} frames/s")
            del outputs, pred

    columns = [("take", "take"), ("method", "method"), ("frames", "frames"),
               ("mean", "error mean (mm)"), ("p95", "error p95 (mm)"), ("max", "error max (mm)"),
               ("res_max", "bundle residual max (mm)"), ("res_mean", "bundle residual mean (mm)"),
               ("jitter", "jitter (mm)"), ("truth_jitter", "truth jitter (mm)"),
               ("fps", "frames/s"), ("build", "index build (s)")]
    table = format_table(rows, columns, floatfmt=".3f")
    lines = [
        "# Held-out benchmark",
        "",
        f"Dataset: `default_dataset()` ({dataset.n_shapes} shapes from alex_rom_3 through the non-linear "
        f"ActorFace), {layout.n_bundles} markers (`default_layout`); errors over the narrow face "
        f"({region} vertices). Markers: 0.5 mm noise per axis, 1 mm along z, 3% missing in runs "
        f"(mean 15 frames). Frames: "
        + ("every frame" if args.frames <= 0 else f"{args.frames} per take in {args.windows} contiguous windows")
        + f". LGI backend `{args.backend}`. Machine: {platform.machine()}, {os.cpu_count()} CPUs, "
        f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}.",
        "",
        table,
        "Tuning (least mean vertex error over the narrow face; ridge grid 1e-3..1e2 cm^2 in half decades, "
        f"RBF smoothing grid {list(SMOOTHING_GRID)}):",
        "",
    ]
    for where, for_takes, params, scores in tuning_notes:
        lines.append(f"- on {where}, used for {', '.join(for_takes)}: "
                     f"dataset-shape fit ridge {params['fit-dataset']:g}, ICT fit ridge {params['fit-ict']:g}, "
                     f"RBF smoothing {params['rbf']:g}")
        for key in ("fit-dataset", "fit-ict", "rbf"):
            text = ", ".join(f"{v:g}: {s:.3f}" for v, s in scores[key].items())
            lines.append(f"  - {key} mean error (mm) by value: {text}")
    lines.append("")
    lines.append(f"Total wall time {time.perf_counter() - wall:.0f} s.")
    write_report(lines, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
