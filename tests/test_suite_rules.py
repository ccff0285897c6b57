"""Rules the test suite keeps: speed is measured in perf/, never asserted in a test."""

from __future__ import annotations

import re
from pathlib import Path

TESTS = Path(__file__).resolve().parent
CLOCK = re.compile(r"\b(time\.(perf_counter|monotonic|time|process_time)(_ns)?|datetime\.(now|utcnow))\s*\(")


def test_no_test_reads_the_clock():
    """A wall-clock assert fails on a loaded machine while the code is right: timings go to perf/
    (perf/bench_unit_timings.py holds those the tests used to assert)."""
    readers = [f"{path.name}:{number}: {line.strip()}"
               for path in sorted(TESTS.glob("*.py"))
               for number, line in enumerate(path.read_text().splitlines(), start=1)
               if CLOCK.search(line) and path.name != Path(__file__).name]
    assert not readers, "tests read the clock:\n" + "\n".join(readers)


def test_the_slow_marker_is_registered_and_explained():
    import tomllib

    config = tomllib.loads((TESTS.parent / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]
    assert any(m.startswith("slow:") for m in config["markers"])
    assert "-m \"not slow\"" in (TESTS.parent / "README.md").read_text()
