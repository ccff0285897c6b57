"""What the accuracy benchmarks share: progress lines on stderr and a file cache of built indexes.

Imported as a sibling module (``python perf/bench_jaw.py`` puts ``perf/`` on ``sys.path``).
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

import numpy as np

ICT_UNITS_PER_MM = 0.1  # the ICT face is in centimetres


def log(message: str) -> None:
    """Progress on stderr, so stdout holds only the tables."""
    print(message, file=sys.stderr, flush=True)


def cached(cache: Path | None, name: str, fingerprint: str, build, save, load):
    """``build()``, or load it from ``cache`` by the inputs' fingerprint.

    Returns ``(value, hit)``. ``save(value, path)`` must write atomically (the index writers do), so an
    interrupted run never leaves a file that a later run would load. ``cache=None`` always builds.
    The file is named by a digest of the whole ``fingerprint`` (callers join several, such as the
    dataset's and the layout's: each part must tell the files apart).
    """
    if cache is None:
        return build(), False
    path = cache / f"{name}-{hashlib.sha256(fingerprint.encode()).hexdigest()[:20]}.npz"
    if path.is_file():
        return load(path), True
    value = build()
    save(value, path)
    return value, False


def write_report(lines: list[str], out) -> str:
    """Join ``lines`` into the report, print it, and write it atomically to ``out`` when given."""
    from lgi_gpu.io.atomic import atomic_open

    report = "\n".join(lines) + "\n"
    print(report)
    if out:
        with atomic_open(out, "w", encoding="utf-8") as stream:
            stream.write(report)
    return report


def frame_windows(n_frames: int, frames: int, windows: int) -> list[np.ndarray]:
    """Frame indices of ``windows`` contiguous windows, ``frames`` in all, spread over the take
    (0, or at least the take: every frame, one window)."""
    if frames <= 0 or frames >= n_frames:
        return [np.arange(n_frames)]
    windows = max(1, min(windows, frames // 3))
    length = frames // windows
    starts = np.linspace(0, n_frames - length, windows).round().astype(int)
    return [np.arange(s, s + length) for s in starts]


def window_jitter(windows, region: int, units_per_mm: float = ICT_UNITS_PER_MM) -> float:
    """Mean second-difference norm (mm) pooled over windows, each window its own sequence."""
    from lgi_gpu.evaluation.metrics import jitter

    total, count = 0.0, 0
    for vertices in windows:
        if vertices.shape[0] < 3:
            continue
        n = (vertices.shape[0] - 2) * region
        total += jitter(vertices, region, units_per_mm=units_per_mm) * n
        count += n
    return total / count if count else float("nan")


def jaw_benchmark_face(poses: int):
    """The jaw benchmarks' face: the ICT actor, its jaw hinge, the alex_rom_3 range-of-motion dataset of
    ``poses`` poses on that actor (seed 0) and the default layout. Returns (actor, rig, dataset, layout)."""
    from lgi_gpu.datasets import ict, layouts
    from lgi_gpu.variants.jaw import JawRig

    actor = ict.ActorFace()
    dataset = ict.make_rom_dataset(ict.load_embedded_take("alex_rom_3").weights, n_poses=poses, seed=0, actor=actor)
    return actor, JawRig.from_actor(actor), dataset, layouts.default_layout(dataset)
