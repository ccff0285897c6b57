"""The index build on several processes: the same index, bit for bit, as the serial build."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest

from lgi_gpu.core import build_workers, pipeline
from lgi_gpu.core.index import LgiIndex, load_index
from lgi_gpu.core.model import Dataset
from lgi_gpu.fallback import index_build

REPO = Path(__file__).resolve().parents[1]


def assert_same_index(a: LgiIndex, b: LgiIndex) -> None:
    """Every stored field equal: arrays in dtype, shape and bytes."""
    for f in fields(LgiIndex):
        if f.name.startswith("_"):
            continue
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape, f.name
            assert x.tobytes() == y.tobytes(), f.name
        else:
            assert x == y, f.name


@pytest.fixture(scope="module")
def pruned_dataset(factories) -> Dataset:
    """The grid dataset plus shapes that pruning must drop or keep: exact and near duplicates,
    a zero shape, and a bump in one corner (unmoving for the bundles far from it)."""
    base = factories.grid_dataset(n=13, n_shapes=24, seed=3)
    neutral = base.neutral
    corner = np.exp(-np.sum((neutral - neutral[0]) ** 2, axis=1) / 0.05)[:, None] * np.array([0.0, 0.0, 0.4])
    extra = np.stack([base.shapes[2], base.shapes[5] + 1e-9, np.zeros_like(neutral), corner, corner])
    return replace(base, shapes=np.concatenate([base.shapes, extra]),
                   names=base.names + ("dup_02", "near_05", "zero", "corner", "corner_dup"))


@pytest.fixture(scope="module")
def serial_index(pruned_dataset, factories):
    return pipeline.build_index(pruned_dataset, factories.grid_layout(), log=None, workers=1)


def test_two_workers_build_the_serial_index_bit_for_bit(pruned_dataset, factories, serial_index):
    lines = []
    parallel = pipeline.build_index(pruned_dataset, factories.grid_layout(), log=lines.append, workers=2)
    assert_same_index(serial_index, parallel)
    assert lines and lines[0].endswith("(2 workers)")
    # Pruning did something here (else the order of kept shapes would go untested).
    assert serial_index.cloud_shapes.size < serial_index.n_bundles * serial_index.n_shapes


def test_per_bundle_build_equals_the_one_pass_stages(pruned_dataset, factories, serial_index):
    """Stage 3 bundle by bundle and stage 4 over all simplices at once, as the build was written
    before its bundles became independent tasks."""
    index = serial_index
    extent = float(np.ptp(pruned_dataset.neutral, axis=0).max())
    tolerance = max(pipeline.BuildParams().tets.prune_tolerance, 1e-7 * extent)
    simplices = []
    for j in range(index.n_bundles):
        neighbours = index.neighbours[index.neighbour_offsets[j]:index.neighbour_offsets[j + 1]]
        kept = index_build.prune_point_cloud(index.bundle_points, j, neighbours, tolerance)
        np.testing.assert_array_equal(kept, index.cloud_shapes[index.cloud_offsets[j]:index.cloud_offsets[j + 1]])
        cloud = index_build.tetrahedralise_cloud(index.bundle_points[kept, j], pipeline.BuildParams().tets, tolerance)
        simplices.append(kept[cloud["simplices"]])
    simplices = np.concatenate(simplices)
    np.testing.assert_array_equal(simplices, index.simplex_shapes)
    owner = np.repeat(np.arange(index.n_bundles), np.diff(index.simplex_offsets))
    corners = index.bundle_points[simplices, owner[:, None], :]
    grid = index_build.build_uniform_grid(corners.min(axis=1), corners.max(axis=1), owner, index.n_bundles)
    for key, name in [("origin", "grid_origin"), ("cell_size", "grid_cell_size"), ("dims", "grid_dims"),
                      ("cell_offset", "grid_cell_offset"), ("cell_start", "grid_cell_start"),
                      ("cell_simplices", "grid_cell_simplices")]:
        got = getattr(index, name)
        assert got.dtype == grid[key].dtype and got.tobytes() == grid[key].tobytes(), name


def greedy_prune(points, bundle, neighbours, tolerance, allowed=None):
    """The pruning rule written out: each shape against every shape kept before it."""
    columns = np.concatenate([[bundle], np.asarray(neighbours, dtype=np.int64)])
    signature = points[:, columns, :].reshape(points.shape[0], -1)
    candidates = np.arange(points.shape[0]) if allowed is None else np.flatnonzero(allowed)
    kept = [0]
    for shape_id in candidates[candidates != 0]:
        if np.max(np.abs(signature[kept] - signature[shape_id]), axis=1).min() > tolerance:
            kept.append(int(shape_id))
    return np.asarray(kept, dtype=np.int64)


@pytest.mark.parametrize("tolerance", [0.0, 0.05, 0.3, -1.0])
def test_prune_equals_the_greedy_rule(tolerance):
    rng = np.random.default_rng(7)
    # 400 shapes over 5 bundles: clusters at the neutral and elsewhere, exact duplicates, pairs
    # at exactly the tolerance, and chains where a pruned shape must not prune the next one.
    points = rng.normal(size=(400, 5, 3))
    points[0] = 0.0
    points[1:60] = rng.normal(scale=0.01, size=(59, 5, 3))  # around the neutral
    points[60:90] = points[100] + rng.normal(scale=0.02, size=(30, 5, 3))
    points[150:170] = points[200:220]
    points[230] = points[231] + 0.05
    points[240:250] = points[250] + 0.04 * np.arange(10)[:, None, None]  # a chain, 0.04 apart
    points[1:, 4, 0] += 0.2 * (np.arange(1, 400) % 3 == 0)  # bundle 4 alone separates some
    for neighbours, allowed in [(np.array([1, 2]), None), (np.array([], dtype=np.int64), None),
                                (np.array([3, 4]), rng.random(400) < 0.6)]:
        got = index_build.prune_point_cloud(points, 0, neighbours, tolerance, allowed)
        expected = greedy_prune(points, 0, neighbours, tolerance, allowed)
        assert got.dtype == expected.dtype
        np.testing.assert_array_equal(got, expected)


def test_worker_count_resolution():
    cores = build_workers.default_build_workers()
    assert cores >= 1
    assert build_workers.resolve_workers(None, 1000) == build_workers.resolve_workers(0, 1000) == min(cores, 1000)
    assert build_workers.resolve_workers(1, 9) == 1
    assert build_workers.resolve_workers(64, 9) == 9  # never more processes than bundles
    for bad in (-1, 1.5):
        with pytest.raises(ValueError, match="workers"):
            build_workers.resolve_workers(bad, 9)


def test_cli_build_on_every_core_writes_the_serial_index(tmp_path):
    from lgi_gpu.cli.main import main
    from lgi_gpu.core.index import save_index
    from lgi_gpu.datasets.ict import default_dataset
    from lgi_gpu.datasets.layouts import default_layout

    assert main(["build", "--poses", "4", "--workers", "0", "--out", str(tmp_path / "cli.npz"), "--quiet"]) == 0
    dataset = default_dataset(n_poses=4)
    serial = pipeline.build_index(dataset, default_layout(dataset), log=None, workers=1)
    save_index(serial, tmp_path / "serial.npz")
    assert_same_index(load_index(tmp_path / "cli.npz"), load_index(tmp_path / "serial.npz"))


def test_unguarded_script_fails_with_advice_instead_of_hanging(tmp_path):
    """Spawned workers import the main script; one that builds at import time kills them. The
    parent must say so, not wait forever on a pipe no worker reads."""
    script = tmp_path / "unguarded.py"
    script.write_text(textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(REPO / "tests")!r})
        from conftest import grid_dataset, grid_layout
        from lgi_gpu.core.pipeline import build_index
        build_index(grid_dataset(n_shapes=8), grid_layout(), log=None, workers=2)
    """))
    result = subprocess.run([sys.executable, "-P", str(script)], capture_output=True, text=True, timeout=300,
                            cwd=tmp_path)
    assert result.returncode != 0
    assert 'if __name__ == "__main__":' in result.stderr


def test_index_sets_build_on_workers_to_the_serial_indexes(factories):
    # build_tag_index (and build_jaw_index, the same pass-through) hands `workers` to every entry's build.
    from lgi_gpu.variants.tag_clouds import build_tag_index

    base = factories.grid_dataset(n_shapes=16, seed=5)
    happy = np.zeros(16, dtype=bool)
    happy[:6] = True
    dataset = replace(base, tags={"happy": happy})
    layout = factories.grid_layout()
    lines = []
    serial = build_tag_index(dataset, layout, log=None, workers=1)
    parallel = build_tag_index(dataset, layout, log=lines.append, workers=2)
    assert serial.names == parallel.names
    for name in serial.names:
        assert_same_index(serial.entry(name).index, parallel.entry(name).index)
    assert any(line.endswith("(2 workers)") for line in lines)
