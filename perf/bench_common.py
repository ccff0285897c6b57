"""What the accuracy benchmarks share: progress lines on stderr and a file cache of built indexes.

Imported as a sibling module (``python perf/bench_jaw.py`` puts ``perf/`` on ``sys.path``).
"""

from __future__ import annotations

import sys
from pathlib import Path


def log(message: str) -> None:
    """Progress on stderr, so stdout holds only the tables."""
    print(message, file=sys.stderr, flush=True)


def cached(cache: Path | None, name: str, fingerprint: str, build, save, load):
    """``build()``, or load it from ``cache`` by the inputs' fingerprint.

    Returns ``(value, hit)``. ``save(value, path)`` must write atomically (the index writers do), so an
    interrupted run never leaves a file that a later run would load. ``cache=None`` always builds.
    """
    if cache is None:
        return build(), False
    path = cache / f"{name}-{fingerprint[:16]}.npz"
    if path.is_file():
        return load(path), True
    value = build()
    save(value, path)
    return value, False


def write_report(lines: list[str], out) -> str:
    """Join ``lines`` into the report, print it, and write it atomically to ``out`` when given."""
    from lgi_gpu.atomic import atomic_open

    report = "\n".join(lines) + "\n"
    print(report)
    if out:
        with atomic_open(out, "w", encoding="utf-8") as stream:
            stream.write(report)
    return report
