"""Folds, pops and made-up motion: the default solve and the paper's on held-out takes at 30 and 60 Hz.

Usage::

    nice python perf/bench_folds.py --frames 120 --out docs/results/folds.md
    python perf/bench_folds.py --frames 60 --takes S07-001 --rates 60 --qualities clean --methods fit

What it measures, per take, frame rate, marker quality and method (the targets of a clean real take):

* **Folds.** A triangle (quads split along their 0-2 diagonal) is folded when its normal points
  against the neutral's; only the triangles that no dataset shape folds count
  (:func:`lgi_gpu.evaluation.metrics.never_flipped_triangles`), so the dataset itself has none. Reported: the
  frames with any fold and the most folded in one frame (target: 0, the dataset's own count).
* **Acceleration.** The surface's mean second-difference norm over the narrow face against the
  markers' own (the markers the solve was given, and the clean ones; target on a real 60 Hz take: at
  most 1.5x). The truth's row gives the ratio of a surface that is right.
* **Pops.** The largest single-frame vertex jump over the narrow face against the markers' largest
  (target: no larger), and the largest amount by which a vertex's single-frame jump exceeds the true
  vertex's, over the narrow face without the eyelids: a jump the truth does not make (0 for a surface
  that never moves faster than the truth; a lagging surface is not penalised here).
* **Unseen regions.** The eyelids carry no marker; their vertices are those the ICT rig's
  eyeBlink_L/R move most (at least 1 mm, more than any other expression). Reported: their largest
  displacement from the neutral against the truth's, and their largest error.

Takes: ``S07-001`` and ``alex_rom_4`` (held out from the dataset), as shipped (30 fps) and resampled
to 60 Hz by interpolating the ARKit weights in time (monotone cubic, PCHIP: no overshoot of the
weights' range) before the actor drives the face, so the 60 Hz face moves as smoothly as a face does.
Markers as in ``perf/heldout_benchmark.py``: the quality's noise per axis / along depth, 3% missing in
runs of 0.5 s (15 frames at 30 Hz, 30 at 60 Hz). ``--frames N`` takes N frames of the 30 fps take in
``--windows`` contiguous windows; the 60 Hz run covers the same seconds (2N frames). Each window is
solved on its own. The default solve runs as a user gets it (``SolveParams()``: the noise estimated
from the take); ``fit-no-fill`` the same with ``gap_estimates=False`` (occluded markers left out instead of
filled by the temporal filter's estimate); ``fit-per-marker`` with ``mode_weight=0`` (each marker filtered
alone, not in the dataset's shape modes); the paper's with ``SolveParams(method="paper")``.
"""

from __future__ import annotations

import os

# One BLAS thread: the solves are many small products; on a small shared machine threads slow them.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import shlex  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from bench_common import cached, frame_windows, log, write_report  # noqa: E402
from scipy.interpolate import PchipInterpolator  # noqa: E402

from lgi_gpu.core import pipeline  # noqa: E402
from lgi_gpu.core.index import load_index, save_index  # noqa: E402
from lgi_gpu.datasets import ict, layouts
from lgi_gpu.evaluation.metrics import (  # noqa: E402
    dominated_vertices,
    fold_counts,
    format_table,
    motion_statistics,
    never_flipped_triangles,
    vertex_errors,
)
from lgi_gpu.io.markers import corrupt_markers  # noqa: E402

UNITS_PER_MM = 0.1  # ICT is in centimetres
TAKE_FPS = 30.0     # the shipped ARKit takes
TAKES = ("S07-001", "alex_rom_4")
QUALITIES = {"clean": (0.0, 0.0), "0.5/1 mm": (0.5, 1.0)}
METHODS = {"fit": ("default solve", pipeline.SolveParams()),
           "fit-no-fill": ("default solve, gaps not filled", pipeline.SolveParams(gap_estimates=False)),
           "fit-per-marker": ("default solve, per-marker filter only", pipeline.SolveParams(mode_weight=0.0)),
           "paper": ("paper's solve", pipeline.SolveParams(method="paper"))}
TAKE_SEED = {"S07-001": 11, "alex_rom_4": 12}
GAP_SECONDS = 0.5           # mean occlusion, as the held-out benchmark's 15 frames at 30 Hz
EYELID_MIN_MM = 1.0


def resampled_weights(weights: np.ndarray, fps: float, rate: float) -> np.ndarray:
    """(N', 53) weights at ``rate`` Hz over the same seconds as ``weights`` at ``fps``."""
    if rate == fps:
        return weights
    seconds = np.arange(weights.shape[0]) / fps
    times = np.arange(0.0, seconds[-1] + 0.5 / rate, 1.0 / rate)
    times = times[times <= seconds[-1] + 1e-9]
    return np.clip(PchipInterpolator(seconds, weights, axis=0)(times), 0.0, 1.0)


def rate_spans(n_frames: int, frames: int, windows: int, fps: float, rate: float, n_resampled: int):
    """The 30 fps windows of :func:`frame_windows`, as frame indices at ``rate`` over the same seconds."""
    spans = frame_windows(n_frames, frames, windows)
    factor = rate / fps
    out = []
    for span in spans:
        start, stop = int(round(span[0] * factor)), int(round((span[-1] + 1) * factor))
        out.append(np.arange(start, min(stop, n_resampled)))
    return out


def take_windows(actor, dataset, layout, name, frames, windows, rate, quality, seed):
    """Truth meshes, clean markers and corrupted markers of the take's windows at ``rate`` Hz."""
    take = ict.load_embedded_take(name)
    weights = resampled_weights(take.weights, take.fps, rate)
    spans = rate_spans(take.n_frames, frames, windows, take.fps, rate, weights.shape[0])
    noise, depth = QUALITIES[quality]
    truth, clean, noisy = [], [], []
    for i, span in enumerate(spans):
        mesh = dataset.neutral[None].astype(np.float64) + actor.displacements(weights[span])
        truth.append(mesh)
        clean.append(layout.positions(mesh))
        noisy.append(corrupt_markers(clean[-1], seed=seed + i, noise_mm=noise, depth_noise_mm=depth,
                                     mean_gap_frames=GAP_SECONDS * rate, units_per_mm=UNITS_PER_MM))
    return truth, clean, noisy


def surface_row(meshes, truth, given, clean, neutral, triangles, counted, region, eyelids):
    """The fold, acceleration, pop and eyelid numbers of one set of meshes (a list of windows)."""
    all_meshes = np.concatenate(meshes)
    folds = fold_counts(all_meshes, neutral, triangles, counted)
    surface = motion_statistics([m[:, :region] for m in meshes], units_per_mm=UNITS_PER_MM)
    true_surface = motion_statistics([t[:, :region] for t in truth], units_per_mm=UNITS_PER_MM)
    markers = motion_statistics(given, units_per_mm=UNITS_PER_MM)
    clean_motion = motion_statistics(clean, units_per_mm=UNITS_PER_MM)
    all_truth = np.concatenate(truth)
    # A pop: a vertex jumps further in one frame than the truth's vertex does (a surface that lags the
    # truth changes its error too, but jumps less). The eyelids are left out here: there the truth
    # blinks and no marker sees it (they have their own columns).
    seen = np.setdiff1d(np.arange(region), eyelids)
    beyond = max(float((np.linalg.norm(np.diff(m[:, seen], axis=0), axis=2)
                        - np.linalg.norm(np.diff(t[:, seen], axis=0), axis=2)).max(initial=0.0))
                 for m, t in zip(meshes, truth)) / UNITS_PER_MM
    lid = np.linalg.norm(all_meshes[:, eyelids] - neutral[eyelids], axis=2).max() / UNITS_PER_MM
    lid_truth = np.linalg.norm(all_truth[:, eyelids] - neutral[eyelids], axis=2).max() / UNITS_PER_MM
    return {
        "frames": all_meshes.shape[0],
        "fold_frames": int(np.count_nonzero(folds)),
        "fold_max": int(folds.max()),
        "acc_ratio": surface["mean_acceleration"] / markers["mean_acceleration"],
        "acc_ratio_clean": surface["mean_acceleration"] / clean_motion["mean_acceleration"],
        "acc_truth": surface["mean_acceleration"] / true_surface["mean_acceleration"],
        "jump": surface["max_step"],
        "jump_truth": true_surface["max_step"],
        "beyond_truth": beyond,
        "marker_jump": markers["max_step"],
        "clean_jump": clean_motion["max_step"],
        "lid": lid,
        "lid_truth": lid_truth,
        "lid_error": vertex_errors(all_meshes[:, eyelids], all_truth[:, eyelids], None,
                                   units_per_mm=UNITS_PER_MM)["max"],
        "error": vertex_errors(all_meshes, all_truth, region, units_per_mm=UNITS_PER_MM)["mean"],
        "_folds": folds,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=120, help="frames per take at 30 fps (0 = all)")
    parser.add_argument("--windows", type=int, default=2, help="contiguous windows the frames are split into")
    parser.add_argument("--takes", default=",".join(TAKES))
    parser.add_argument("--rates", default="30,60", help="frame rates (Hz), comma-separated")
    parser.add_argument("--qualities", default=",".join(QUALITIES))
    parser.add_argument("--methods", default=",".join(METHODS))
    parser.add_argument("--backend", default="numpy")
    parser.add_argument("--cache", default=None, help="folder to keep the built index in between runs")
    parser.add_argument("--out", default=None, help="write the report (markdown) here")
    args = parser.parse_args(argv)
    takes = [t.strip() for t in args.takes.split(",") if t.strip()]
    try:
        rates = [float(r) for r in args.rates.split(",") if r.strip()]
    except ValueError:
        parser.error(f"--rates must be comma-separated frame rates in Hz, got {args.rates!r}")
    qualities = [q.strip() for q in args.qualities.split(",") if q.strip()]
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    for value, known, what in ((takes, TAKES, "--takes"), (qualities, QUALITIES, "--qualities"),
                               (methods, METHODS, "--methods")):
        unknown = [v for v in value if v not in known]
        if unknown:
            parser.error(f"{what}: unknown {unknown}; choose from {list(known)}")
    if not rates or any(not (np.isfinite(r) and r > 0) for r in rates):
        parser.error(f"--rates must be frame rates > 0, got {args.rates!r}")
    wall = time.perf_counter()

    dataset = ict.default_dataset()
    layout = layouts.default_layout(dataset)
    actor = ict.ActorFace()
    region = int(dataset.marker_region)
    cache = Path(args.cache) if args.cache else None
    if cache:
        cache.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    index, hit = cached(cache, "index", dataset.fingerprint() + layout.fingerprint(),
                        lambda: pipeline.build_index(dataset, layout, log=None, workers=0), save_index, load_index)
    build = "cached" if hit else f"{time.perf_counter() - start:.1f} s"
    neutral = dataset.neutral.astype(np.float64)
    triangles = dataset.triangles()
    counted = never_flipped_triangles(neutral, dataset.shapes, triangles)
    face = ict.load_ict_face()
    blinks = [face.expression_names.index(n) for n in ("eyeBlink_L", "eyeBlink_R")]
    eyelids = dominated_vertices(face.expressions, blinks, min_displacement=EYELID_MIN_MM * UNITS_PER_MM)
    log(f"{dataset.n_shapes} shapes, {layout.n_bundles} markers, index {build}; {counted.sum()} of "
        f"{triangles.shape[0]} triangles never folded by a dataset shape; {eyelids.size} eyelid vertices")

    rows = []
    for name in takes:
        for rate in rates:
            for quality in qualities:
                truth, clean, given = take_windows(actor, dataset, layout, name, args.frames, args.windows, rate,
                                                   quality, TAKE_SEED[name])
                row = surface_row(truth, truth, given, clean, neutral, triangles, counted, region, eyelids)
                rows.append({"take": name, "rate": f"{rate:g}", "quality": quality, "method": "truth", **row,
                             "fps": float("nan")})
                for key in methods:
                    label, params = METHODS[key]
                    meshes, seconds = [], 0.0
                    for markers in given:
                        start = time.perf_counter()
                        result = pipeline.solve(index, markers, backend=args.backend, params=params, fps=rate)
                        seconds += time.perf_counter() - start
                        meshes.append(np.asarray(result.vertices, dtype=np.float64))
                    row = surface_row(meshes, truth, given, clean, neutral, triangles, counted, region, eyelids)
                    row.update(take=name, rate=f"{rate:g}", quality=quality, method=label,
                               fps=row["frames"] / seconds)
                    rows.append(row)
                    log(f"{name} {rate:g} Hz {quality} {label}: folds in {row['fold_frames']} frames (max "
                        f"{row['fold_max']}), jump beyond truth {row['beyond_truth']:.2f} mm, acceleration x{row['acc_ratio']:.2f} (x{row['acc_ratio_clean']:.2f} "
                        f"clean), jump {row['jump']:.2f} mm (markers {row['marker_jump']:.2f}), eyelid "
                        f"{row['lid']:.2f} mm (truth {row['lid_truth']:.2f}), error {row['error']:.3f} mm, "
                        f"{row['fps']:.1f} frames/s")

    columns = [("take", "take"), ("rate", "Hz"), ("quality", "markers"), ("method", "method"), ("frames", "frames"),
               ("fold_frames", "frames with folds"), ("fold_max", "most folded in a frame"),
               ("acc_ratio", "acceleration / given markers'"), ("acc_ratio_clean", "acceleration / clean markers'"),
               ("acc_truth", "acceleration / truth's"), ("jump", "largest jump (mm)"), ("jump_truth", "truth's (mm)"),
               ("beyond_truth", "largest jump beyond the truth's (mm)"), ("marker_jump", "given markers' largest (mm)"),
               ("clean_jump", "clean markers' largest (mm)"), ("lid", "eyelid largest motion (mm)"),
               ("lid_truth", "truth's (mm)"), ("lid_error", "eyelid max error (mm)"),
               ("error", "error mean (mm)"), ("fps", "frames/s")]
    command = "python " + " ".join(shlex.quote(a) for a in [Path(sys.argv[0]).as_posix(), *(argv or sys.argv[1:])])
    lines = [
        "# Folds, pops and unseen motion",
        "",
        f"`{command}`",
        "",
        f"Dataset `default_dataset()` ({dataset.n_shapes} shapes), {layout.n_bundles} markers (`default_layout`). "
        f"Folds counted over the {int(counted.sum())} of {triangles.shape[0]} triangles that no dataset shape "
        f"folds; acceleration and jumps over the narrow face ({region} vertices); eyelids: {eyelids.size} "
        f"vertices. Frames: " + ("every frame" if args.frames <= 0 else
                                 f"{args.frames} per take at 30 fps in {args.windows} windows, the same seconds at "
                                 "other rates") + f". Backend `{args.backend}`. Machine: {platform.machine()}, "
        f"{os.cpu_count()} CPUs. Index build {build}.",
        "",
        format_table(rows, columns, floatfmt=".3g"),
        f"Total wall time {time.perf_counter() - wall:.0f} s.",
    ]
    write_report(lines, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
