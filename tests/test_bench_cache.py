"""The benchmarks' index cache (perf/bench_common.py) tells apart every part of its key."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

BENCH_COMMON = Path(__file__).resolve().parents[1] / "perf" / "bench_common.py"


def _bench_common():
    spec = importlib.util.spec_from_file_location("bench_common", BENCH_COMMON)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _save(value, path):
    np.save(path.with_suffix(".tmp.npy"), value)
    path.with_suffix(".tmp.npy").replace(path)


def _load(path):
    return np.load(path, allow_pickle=False)


def test_keys_sharing_a_long_prefix_are_cached_apart(tmp_path):
    """Two layouts on one dataset share the dataset's 64-digit fingerprint at the key's start."""
    cached = _bench_common().cached
    dataset_part = "d" * 64
    first, hit = cached(tmp_path, "index", dataset_part + "a" * 64, lambda: np.arange(3), _save, _load)
    assert not hit and np.array_equal(first, np.arange(3))
    second, hit = cached(tmp_path, "index", dataset_part + "b" * 64, lambda: np.arange(5), _save, _load)
    assert not hit and np.array_equal(second, np.arange(5))
    again, hit = cached(tmp_path, "index", dataset_part + "a" * 64, lambda: np.arange(7), _save, _load)
    assert hit and np.array_equal(again, np.arange(3))
