"""Metrics on hand-computed cases, and the markdown table."""

import numpy as np
import pytest

from lgi_gpu.core.model import BundleLayout
from lgi_gpu.evaluation.metrics import bundle_residual, format_table, jitter, vertex_errors


def test_vertex_errors_in_mm_over_the_region():
    truth = np.zeros((2, 4, 3))
    pred = truth.copy()
    pred[0, 0, 0] = 0.1   # 1 mm at 0.1 units per mm
    pred[1, 1, 1] = 0.3   # 3 mm
    pred[:, 3] = 100.0    # outside the region: ignored
    e = vertex_errors(pred, truth, region=3)
    assert e["max"] == pytest.approx(3.0)
    assert e["mean"] == pytest.approx(4.0 / 6.0)
    assert e["p95"] == pytest.approx(np.percentile([1, 0, 0, 0, 3, 0], 95))
    assert vertex_errors(pred, truth, None, units_per_mm=1.0)["max"] == pytest.approx(np.sqrt(3) * 100)


def test_vertex_errors_chunks_agree():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(2, 9, 5, 3))
    assert vertex_errors(a, b, chunk=2) == pytest.approx(vertex_errors(a, b, chunk=100))


def test_bundle_residual_skips_missing():
    layout = BundleLayout.from_vertices(["a", "b"], [0, 2])
    pred = np.zeros((1, 3, 3))
    markers = np.array([[[0.0, 0.0, 0.2], [np.nan, np.nan, np.nan]]])
    r = bundle_residual(layout, pred, markers)
    assert r["max"] == pytest.approx(2.0) and r["mean"] == pytest.approx(2.0)
    markers[0, 1] = [0.0, 0.1, 0.0]
    r = bundle_residual(layout, pred, markers)
    assert r["max"] == pytest.approx(2.0) and r["mean"] == pytest.approx(1.5)
    assert np.isnan(bundle_residual(layout, pred, np.full((1, 2, 3), np.nan))["max"])
    with pytest.raises(ValueError, match="markers"):
        bundle_residual(layout, pred, np.zeros((2, 2, 3)))


def test_jitter_of_constant_velocity_is_zero_and_of_a_kink_is_known():
    t = np.arange(6, dtype=float)
    v = np.zeros((6, 2, 3))
    v[:, :, 0] = 0.1 * t[:, None]  # uniform motion: no second difference
    assert jitter(v) == pytest.approx(0.0)
    v[3, 0, 1] = 0.1  # one vertex jumps 1 mm in one frame: second differences 1, -2, 1 mm
    expected = (1 + 2 + 1) / (4 * 2)
    assert jitter(v) == pytest.approx(expected)
    assert jitter(v, chunk=1) == pytest.approx(expected)
    assert jitter(v, region=1) == pytest.approx(4 / 4)
    with pytest.raises(ValueError, match="3 consecutive frames"):
        jitter(v[:2])


def test_format_table():
    rows = [{"take": "S07-001", "method": "LGI", "mean": 0.12345, "n": 3},
            {"take": "S07-001", "method": "a|b", "mean": float("nan")}]
    text = format_table(rows, ["take", ("method", "Method"), ("mean", "mean (mm)"), "n"])
    lines = text.splitlines()
    assert lines[0] == "| take | Method | mean (mm) | n |"
    assert lines[1] == "|---|---|---|---|"
    assert lines[2] == "| S07-001 | LGI | 0.123 | 3 |"
    assert lines[3] == "| S07-001 | a\\|b | nan |  |"
    with pytest.raises(ValueError):
        format_table(rows, [])
