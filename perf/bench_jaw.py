"""Jaw path vs no jaw (the paper's section 6) on a face whose jaw really rotates.

Usage::

    python perf/bench_jaw.py                      # default dataset, bins 1 and 3, clean + noisy markers
    python perf/bench_jaw.py --poses 40 --bins 1  # quick
    python perf/bench_jaw.py --cache /tmp/lgi_cache --out jaw.md

Ground truth: :class:`lgi_gpu.datasets.ict.ActorFace` (the ICT face with a hinge jaw skinned by LBS, combination
correctives and soft saturation). Dataset: ``make_rom_dataset`` of alex_rom_3 (``--poses`` frames,
default 300 = ``default_dataset()``) through that actor, whose ``jaw`` column is each shape's jaw
angle. Layout: ``default_layout`` (150 markers). Both paths index the SAME dataset and get the SAME
markers:

* no jaw: ``pipeline.build_index`` + ``pipeline.solve``;
* jaw: ``jaw.build_jaw_index`` (shapes unskinned with Eq. 2, binned by jaw angle, each bin re-posed to
  its middle angle) + ``jaw.solve_jaw``, with the jaw angle per frame given (the actor's true angle,
  as a teeth tracker would give it) or estimated from the chin and lower-lip markers.

Poses: jawOpen 0.5 (a dataset shape: a sanity row), in-betweens 0.4 and 0.6 (not in the dataset),
jawOpen 0.3/0.5/0.7 each combined with 15 mouth and face expressions at 0.7 (smile, funnel, pucker,
stretch, frown, lower-lip down, roll, shrug, mouth left, press, brow up, cheek puff, mouth close,
sneer, dimple), and the frames of the held-out take S07-001 with jawOpen > 0.3. Markers clean, and
corrupted with ``markers.corrupt_markers`` (0.5 mm per axis, 1 mm in depth, 3% missing in runs).
Errors are over the narrow face (``dataset.marker_region``), in mm.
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
from bench_common import cached, jaw_benchmark_face, log, write_report  # noqa: E402

from lgi_gpu.core import pipeline  # noqa: E402
from lgi_gpu.core.index import load_index, save_index  # noqa: E402
from lgi_gpu.datasets import ict
from lgi_gpu.evaluation.metrics import bundle_residual, format_table, vertex_errors  # noqa: E402
from lgi_gpu.io.markers import corrupt_markers  # noqa: E402
from lgi_gpu.variants.index_set import load_index_set, save_index_set  # noqa: E402
from lgi_gpu.variants.jaw import build_jaw_index, solve_jaw_detailed  # noqa: E402

PAPER = pipeline.SolveParams(method="paper")  # the paper's solve and its variants

UNITS_PER_MM = 0.1
COMBINED = ("mouthSmile", "mouthFunnel", "mouthPucker", "mouthStretch", "mouthFrown", "mouthLowerDown",
            "mouthRollLower", "mouthShrugLower", "mouthLeft", "mouthPress", "browInnerUp", "cheekPuff",
            "mouthClose", "noseSneer", "mouthDimple")


def weights_of(names, **levels) -> np.ndarray:
    w = np.zeros(len(names))
    for key, value in levels.items():
        for name in (key, key + "_L", key + "_R"):
            if name in names:
                w[names.index(name)] = value
    return w


def pose_sets(actor, s07_every: int) -> list[tuple[str, np.ndarray]]:
    names = actor.expression_names
    sets = [("jawOpen 0.5 (a dataset shape)", weights_of(names, jawOpen=0.5)[None]),
            ("jawOpen 0.4 (in-between)", weights_of(names, jawOpen=0.4)[None]),
            ("jawOpen 0.6 (in-between)", weights_of(names, jawOpen=0.6)[None]),
            ("jawOpen 0.5 + mouthSmile 0.7", weights_of(names, jawOpen=0.5, mouthSmile=0.7)[None])]
    for level in (0.3, 0.5, 0.7):
        rows = np.stack([weights_of(names, jawOpen=level, **{other: 0.7}) for other in COMBINED])
        sets.append((f"jawOpen {level} + each of 15 expressions at 0.7", rows))
    take = ict.load_embedded_take("S07-001").weights
    frames = np.flatnonzero(take[:, names.index("jawOpen")] > 0.3)[::max(1, s07_every)]
    sets.append((f"S07-001 frames with jawOpen > 0.3 ({frames.size})", take[frames]))
    return sets


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--poses", type=int, default=300, help="range-of-motion poses in the dataset")
    parser.add_argument("--bins", default="1,3", help="comma-separated jaw bin counts to run")
    parser.add_argument("--overlap", type=float, default=0.25, help="jaw bin overlap (fraction of a bin)")
    parser.add_argument("--s07-every", type=int, default=2, help="every Nth S07-001 frame with jawOpen > 0.3")
    parser.add_argument("--backend", default="numpy")
    parser.add_argument("--cache", default=None, help="folder to keep built indexes in between runs")
    parser.add_argument("--out", default=None, help="write the markdown here")
    args = parser.parse_args(argv)
    wall = time.perf_counter()
    cache = Path(args.cache) if args.cache else None
    if cache:
        cache.mkdir(parents=True, exist_ok=True)
    bin_counts = [int(b) for b in args.bins.split(",") if b.strip()]

    actor, rig, dataset, layout = jaw_benchmark_face(args.poses)
    region = int(dataset.marker_region)
    key = dataset.fingerprint() + layout.fingerprint()
    log(f"dataset: {dataset.n_shapes} shapes, {layout.n_bundles} markers, jaw angles up to "
        f"{np.degrees(dataset.jaw.max()):.2f} deg")
    builds = {}
    start = time.perf_counter()
    plain, hit = cached(cache, "plain", key, lambda: pipeline.build_index(dataset, layout, log=None),
                        save_index, load_index)
    builds["no jaw"] = "cached" if hit else f"{time.perf_counter() - start:.1f}"
    jaw_sets = {}
    for bins in bin_counts:
        start = time.perf_counter()
        jaw_sets[bins], hit = cached(
            cache, f"jaw{bins}-o{args.overlap:g}", key,
            lambda bins=bins: build_jaw_index(dataset, layout, rig, bins=bins, overlap=args.overlap, log=None),
            save_index_set, load_index_set)
        builds[f"jaw, {bins} bin(s)"] = "cached" if hit else f"{time.perf_counter() - start:.1f}"
        log(f"jaw index, {bins} bins: " + ", ".join(
            f"{e.name} {e.shape_map.size - 1} shapes [{e.core[0]:.3f}, {e.core[1]:.3f}] rad"
            for e in jaw_sets[bins].entries))

    neutral = dataset.neutral[None].astype(np.float64)
    tables = []
    for condition in ("clean", "noisy"):
        rows = []
        for p, (label, w) in enumerate(pose_sets(actor, args.s07_every)):
            truth = neutral + actor.displacements(w)
            markers = layout.positions(truth)
            if condition == "noisy":
                markers = corrupt_markers(markers, seed=500 + p, units_per_mm=UNITS_PER_MM)
            angle = actor.jaw_angle(w)
            methods = [("no jaw", lambda m: (pipeline.solve(plain, m, backend=args.backend, params=PAPER).vertices, None))]
            for bins, index_set in jaw_sets.items():
                for given in (True, False):
                    def run(m, index_set=index_set, given=given):
                        solved = solve_jaw_detailed(index_set, m, jaw=angle if given else None, backend=args.backend)
                        return solved.result.vertices, solved.jaw[:, 0]
                    methods.append((f"jaw, {bins} bin(s), angle {'given' if given else 'estimated'}", run))
            for name, method in methods:
                vertices, used_angle = method(markers)
                err = vertex_errors(vertices, truth, region, units_per_mm=UNITS_PER_MM)
                res = bundle_residual(layout, vertices, markers, units_per_mm=UNITS_PER_MM)
                angle_err = (float(np.degrees(np.abs(used_angle - angle)).mean())
                             if used_angle is not None and "estimated" in name else None)
                rows.append({"pose": label, "frames": len(w), "method": name, "mean": err["mean"],
                             "p95": err["p95"], "max": err["max"], "res": res["max"], "angle": angle_err})
                log(f"{condition} | {label} | {name}: mean {err['mean']:.3f} p95 {err['p95']:.3f} "
                    f"max {err['max']:.2f} mm")
        columns = [("pose", "pose"), ("frames", "frames"), ("method", "method"), ("mean", "error mean (mm)"),
                   ("p95", "error p95 (mm)"), ("max", "error max (mm)"), ("res", "bundle residual max (mm)"),
                   ("angle", "angle error (deg)")]
        tables.append((condition, format_table(rows, columns, floatfmt=".3f")))

    lines = ["# Jaw path vs no jaw", "",
             f"Ground truth: `ict.ActorFace` (hinge jaw, LBS; correctives; saturation). Dataset: "
             f"`make_rom_dataset(alex_rom_3, n_poses={args.poses})`, {dataset.n_shapes} shapes, jaw angles 0 to "
             f"{np.degrees(dataset.jaw.max()):.2f} deg; {layout.n_bundles} markers (`default_layout`); errors over "
             f"the narrow face ({region} vertices). Jaw bins overlap {args.overlap:g}; bins uniform in angle, "
             "each re-posed to its middle angle. Build seconds: "
             + ", ".join(f"{k} {v}" for k, v in builds.items()) + ". "
             f"Backend `{args.backend}`, {platform.machine()}, {os.cpu_count()} CPUs.", ""]
    for condition, table in tables:
        lines += [f"## {condition} markers" + (" (0.5 mm per axis, 1 mm depth, 3% missing in runs)"
                                              if condition == "noisy" else ""), "", table]
    lines.append(f"Total wall time {time.perf_counter() - wall:.0f} s.")
    write_report(lines, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
