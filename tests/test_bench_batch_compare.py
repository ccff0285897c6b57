"""perf/bench_batch.py's check that a Ray row's outputs are the serial solve's: within rounding, not
bit for bit (a Ray worker sums the host's products on one BLAS thread, the driver on all)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

from lgi_gpu.batch import runner

BENCH_BATCH = Path(__file__).resolve().parents[1] / "perf" / "bench_batch.py"


def _mismatches():
    spec = importlib.util.spec_from_file_location("bench_batch_under_test", BENCH_BATCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.mismatches, module.SAME_OUTPUT_ATOL


def _write(folder: Path, name: str, **changes):
    folder.mkdir(exist_ok=True)
    rng = np.random.default_rng(0)
    arrays = {key: np.zeros(3) for key in runner.RESULT_KEYS}
    arrays["vertices"] = (10 + rng.random((2, 5, 3))).astype(np.float32)
    arrays["residual"] = rng.random((2, 4, 3))
    arrays["bundle_names"] = np.array(["a", "b", "c", "d"])
    for key, value in changes.items():
        arrays[key] = value
    np.savez(folder / f"{name}.npz", **arrays)
    return arrays


def test_outputs_agree_within_rounding_and_differ_beyond_it(tmp_path):
    mismatches, atol = _mismatches()
    reference = _write(tmp_path / "serial", "take_000")
    _write(tmp_path / "serial", "take_001")
    takes = [tmp_path / "takes" / "take_000.npz", tmp_path / "takes" / "take_001.npz"]
    # One float32 rounding on the meshes, a float64 one on the residual: the same outputs.
    vertices = np.nextafter(reference["vertices"], np.float32(np.inf))
    _write(tmp_path / "ray", "take_000", vertices=vertices, residual=np.nextafter(reference["residual"], 2.0))
    _write(tmp_path / "ray", "take_001")
    bad, largest = mismatches(tmp_path / "serial", tmp_path / "ray", takes)
    assert bad == 0 and 0 < largest < 1e-5
    # A mesh 10 x the tolerance off, a renamed bundle, a missing output: three takes that differ.
    _write(tmp_path / "off", "take_000", vertices=reference["vertices"] + np.float32(10 * atol + 1e-5))
    _write(tmp_path / "off", "take_001", bundle_names=np.array(["a", "b", "c", "e"]))
    assert mismatches(tmp_path / "serial", tmp_path / "off", takes)[0] == 2
    (tmp_path / "off" / "take_001.npz").unlink()
    assert mismatches(tmp_path / "serial", tmp_path / "off", takes)[0] == 2
    assert mismatches(tmp_path / "serial", tmp_path / "missing", takes)[0] == 2
