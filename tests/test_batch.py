"""Batch solves on Ray (lgi_gpu.batch.runner): equal to the serial solve, chunking, failures, reruns, retries.

One local Ray (2 CPU workers) serves the whole module: starting it costs ~8 s, so it is started
once and shut down at the end. Tests that need no Ray (the overlap rule, fingerprints) come first
and do not start it.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest

from lgi_gpu.batch import runner as batch
from lgi_gpu.cli import main as cli
from lgi_gpu.core.pipeline import SolveParams, solve
from lgi_gpu.io.markers import write_markers

PAPER = SolveParams(method="paper")  # the paper's solve, whose internals (chunks) these tests check
PAPER_BATCH = batch.BatchSettings(method="paper")

ray = pytest.importorskip("ray")

STICKY = 1.0  # a temporal weight this large keeps choices for long: chains re-synchronise slowly


def make_take(index, n_frames: int, seed: int, gap=None) -> np.ndarray:
    """Markers of a smooth random walk through the index's shapes, with noise and an optional gap.

    gap : (bundle, first frame, stop frame), a marker occluded over those frames
    """
    rng = np.random.default_rng(seed)
    n_shapes = index.n_shapes - 1
    knots = rng.uniform(0, 0.6, size=(n_frames // 8 + 2, n_shapes)) * (rng.random((n_frames // 8 + 2, n_shapes)) < 0.3)
    t = np.linspace(0, len(knots) - 1, n_frames)
    weights = np.stack([np.interp(t, np.arange(len(knots)), knots[:, s]) for s in range(n_shapes)], axis=1)
    points = index.bundle_points
    markers = points[0][None] + np.einsum("fs,sjd->fjd", weights, points[1:] - points[0][None])
    markers = markers + rng.normal(scale=0.01, size=markers.shape)
    if gap is not None:
        markers[gap[1]:gap[2], gap[0]] = np.nan
    return markers


def write_take(index, path, markers):
    write_markers(path, markers, [str(n) for n in index.bundle_names])
    return path


def assert_same_as_serial(index, output, markers, params=None):
    """The output equals pipeline.solve of the whole take with ``params`` (default: the default
    solve, as the batch's), exactly (numpy backend)."""
    want = solve(index, markers, params=params or SolveParams())
    with np.load(output, allow_pickle=False) as got:
        for key in ("simplex", "shape_ids", "weights", "inside", "residual", "present"):
            np.testing.assert_array_equal(got[key], getattr(want, key), err_msg=key)
        np.testing.assert_array_equal(got["vertices"], want.vertices.astype(np.float32))


# ------------------------------------------------------------------------------------ no Ray needed

def test_overlap_start_counts_present_samples_per_bundle():
    present = np.ones((40, 3), dtype=bool)
    assert batch.overlap_start(present, 0, 5) == 0
    assert batch.overlap_start(present, 20, 5) == 15
    assert batch.overlap_start(present, 3, 5) == 0  # fewer frames than the overlap: from the start
    present[10:20, 1] = False  # bundle 1 occluded over the 10 frames before the chunk
    assert batch.overlap_start(present, 20, 5) == 5  # back to bundle 1's 5th last present sample
    present[:20, 2] = False  # bundle 2 never present before the chunk: no state to rebuild
    assert batch.overlap_start(present, 20, 5) == 5
    present[:8, 1] = False  # bundle 1 has only 2 present samples (8, 9) before frame 20: all of them
    assert batch.overlap_start(present, 20, 5) == 8


def test_entry_state_is_the_last_choice_of_each_bundle():
    simplex = np.array([[3, -1, 7, -1],
                        [4, 5, -1, -1],
                        [-1, -1, -1, -1]])
    np.testing.assert_array_equal(batch.entry_state(simplex), [4, 5, 7, -1])
    np.testing.assert_array_equal(batch.entry_state(simplex, initial=[0, 0, 0, 9]), [4, 5, 7, 9])
    np.testing.assert_array_equal(batch.entry_state(simplex[:0], initial=[1, 2, 3, 4]), [1, 2, 3, 4])


def test_naive_chunks_differ_from_the_whole_take(small_index):
    """Why the check exists: a short overlap alone does not reproduce the sticky serial choices."""
    markers = make_take(small_index, 48, seed=1)
    params = SolveParams(method="paper", temporal_weight=STICKY)
    whole = solve(small_index, markers, params=params, vertices=False).simplex
    differs = 0
    for start in range(8, 48, 8):
        lead = batch.overlap_start(np.ones(markers.shape[:2], bool), start, 1)
        part = solve(small_index, markers[lead:start + 8], params=params, vertices=False).simplex[start - lead:]
        differs += not np.array_equal(part, whole[start:start + 8])
    assert differs > 0


def test_settings_and_fingerprints(small_index, monkeypatch):
    assert batch.BatchSettings(backend="warp-cuda").num_gpus == 1.0
    assert batch.BatchSettings(backend="numpy").num_gpus == 0.0
    with pytest.raises(ValueError, match="backend"):
        batch.BatchSettings(backend="cuda")
    with pytest.raises(ValueError, match="overlap"):
        batch.BatchSettings(overlap=0)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="gpus_per_task must be > 0"):
            batch.BatchSettings(backend="warp-cuda", gpus_per_task=bad)
    for bad in (float("nan"), -0.5):
        with pytest.raises(ValueError, match="temporal_weight must be a finite number >= 0"):
            batch.BatchSettings(temporal_weight=bad)
    markers = make_take(small_index, 5, seed=0)
    base = batch.index_fingerprint(small_index)
    one = batch.solve_fingerprint(base, markers, PAPER_BATCH)
    assert one == batch.solve_fingerprint(base, markers.copy(), batch.BatchSettings(method="paper", chunk_frames=2))
    assert one != batch.solve_fingerprint(base, markers + 1e-9, PAPER_BATCH)
    assert one != batch.solve_fingerprint(base, markers, batch.BatchSettings(method="paper", temporal_weight=0.02))
    assert one != batch.solve_fingerprint("other index", markers, PAPER_BATCH)
    fit = batch.solve_fingerprint(base, markers, batch.BatchSettings())
    assert one != fit  # the default solve, the fit
    # A solve default that changes (here the occlusion fill) changes the fingerprint: such outputs are solved again.
    monkeypatch.setattr(batch.BatchSettings, "solve_params", lambda self: SolveParams(gap_estimates=False))
    assert fit != batch.solve_fingerprint(base, markers, batch.BatchSettings())
    monkeypatch.undo()
    with pytest.raises(ValueError, match="split the paper's solve only"):
        batch.BatchSettings(chunk_frames=2)  # the fit filters each take whole
    with pytest.raises(ValueError, match="method"):
        batch.BatchSettings(method="blendshape")


def test_an_index_is_hashed_once_and_a_copy_with_other_params_has_its_own_fingerprint(small_index, monkeypatch):
    """The index's fingerprint is kept per index object: asked again it is not recomputed; a
    ``dataclasses.replace`` copy with other params (which shares the derived arrays) gets its own."""
    import dataclasses

    hashed = []
    real = batch._index_fingerprint
    monkeypatch.setattr(batch, "_index_fingerprint", lambda index: hashed.append(index) or real(index))
    index = dataclasses.replace(small_index)
    first = batch.index_fingerprint(index)
    assert batch.index_fingerprint(index) == first and hashed == [index]
    other = dataclasses.replace(index, params={**index.params, "weight_resolution": 3})
    assert other._derived is index._derived          # what a cache kept with the derived arrays would share
    assert batch.index_fingerprint(other) != first and len(hashed) == 2
    assert first == real(small_index)                # the same fields, the same hash


def test_output_names_and_globs(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    for p in ("a/x.npz", "a/y.csv", "b/x.npz", "a/notes.txt"):
        (tmp_path / p).write_text("")
    got = batch.expand_takes([str(tmp_path / "a" / "*"), str(tmp_path / "a" / "x.npz")])
    assert got == [tmp_path / "a" / "x.npz", tmp_path / "a" / "y.csv"]  # no .txt, no duplicate
    with pytest.raises(ValueError, match="matches"):
        batch.expand_takes([str(tmp_path / "c" / "*.npz")])
    with pytest.raises(ValueError, match="not a file"):
        batch.expand_takes([str(tmp_path / "missing.npz")])
    with pytest.raises(ValueError, match="several takes"):
        batch.output_paths(batch.expand_takes([str(tmp_path / "**" / "x.npz")]), tmp_path / "out")


def test_local_ray_resources_that_cannot_run_a_task_are_refused(small_index, tmp_path):
    """Checked before Ray starts: num_cpus=0 would make Ray abort in C++ without a message."""
    assert not ray.is_initialized()
    with pytest.raises(ValueError, match="num_cpus must be at least 1"):
        batch.run_batch(small_index, [], tmp_path / "out", num_cpus=0, log=None)
    with pytest.raises(ValueError, match="num_gpus must be >= 0"):
        batch.run_batch(small_index, [], tmp_path / "out", num_gpus=-1, log=None)
    assert not ray.is_initialized()


def free_port() -> int:
    import socket

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def test_an_address_where_no_cluster_answers_is_refused_at_once():
    """Ray would retry such an address for minutes; the batch names it instead."""
    port = free_port()  # bound and released: nothing listens there now
    for address in (f"127.0.0.1:{port}", f"ray://127.0.0.1:{port}"):
        with pytest.raises(ValueError, match=f"address '{address}': no Ray cluster answers there"):
            batch._check_cluster_address(address, timeout=2.0)
    for address in ("127.0.0.1", "ray://host", ":6379", "host:port"):
        with pytest.raises(ValueError, match="expected host:port"):
            batch._check_cluster_address(address)
    batch._check_cluster_address(None)  # a local Ray, and "auto", are Ray's to resolve
    batch._check_cluster_address("auto")


def test_tasks_write_outputs_only_on_a_cluster_of_this_machine():
    """Where any live node is another machine, its workers may not see the driver's files: the
    driver writes. Dead nodes do not count; a cluster with no live node is not this machine."""
    class FakeRay:
        def __init__(self, nodes):
            self.util = type("util", (), {"get_node_ip_address": staticmethod(lambda: "10.0.0.1")})
            self._nodes = nodes

        def nodes(self):
            return self._nodes

    here, there = {"Alive": True, "NodeManagerAddress": "10.0.0.1"}, {"Alive": True, "NodeManagerAddress": "10.0.0.2"}
    assert batch._cluster_is_this_machine(FakeRay([here, dict(here)]))
    assert not batch._cluster_is_this_machine(FakeRay([here, there]))
    assert batch._cluster_is_this_machine(FakeRay([here, dict(there, Alive=False)]))
    assert not batch._cluster_is_this_machine(FakeRay([]))


# --------------------------------------------------------------------------------------- on Ray

@pytest.fixture(scope="module")
def local_ray():
    # log_to_driver=False: worker stdout/stderr (a killed worker's last words) stay in Ray's logs.
    ray.init(address="local", num_cpus=2, include_dashboard=False, logging_level="ERROR", log_to_driver=False)
    yield
    ray.shutdown()


@pytest.fixture
def takes(small_index, tmp_path):
    """Three small takes of different lengths, one with a marker occluded across frames 10-24."""
    specs = [(40, 0, (3, 10, 25)), (47, 1, None), (33, 2, None)]
    paths, markers = [], {}
    for n, seed, gap in specs:
        m = make_take(small_index, n, seed, gap)
        path = write_take(small_index, tmp_path / "takes" / f"take{seed}.npz", m)
        paths.append(path)
        markers[path] = m
    return paths, markers


@pytest.mark.parametrize("method, workers_write", [("fit", True), ("paper", True), ("fit", False)])
def test_batch_equals_serial_solve(local_ray, small_index, takes, tmp_path, method, workers_write, monkeypatch):
    """The default batch solves what the default `lgi solve` does (the fit); --method paper the paper's.
    On a cluster of this machine the tasks read the takes and stage the outputs, which the driver
    publishes; elsewhere (a cluster whose workers do not see the driver's files) the driver reads
    and writes: the same files."""
    assert batch._cluster_is_this_machine(ray)   # the local Ray
    monkeypatch.setattr(batch, "_cluster_is_this_machine", lambda ray: workers_write)
    paths, markers = takes
    settings = batch.BatchSettings(method=method)
    report = batch.run_batch(small_index, paths, tmp_path / "out", settings=settings, log=None)
    assert [o.status for o in report.outcomes] == ["solved"] * 3
    for path in paths:
        outcome = report.outcome(path)
        assert outcome.frames == markers[path].shape[0] and outcome.chunks == 1
        assert_same_as_serial(small_index, outcome.output, markers[path], params=settings.solve_params())


def test_output_format_is_that_of_lgi_solve(local_ray, small_index, takes, tmp_path):
    paths, markers = takes
    report = batch.run_batch(small_index, paths[:1], tmp_path / "out", log=None)  # the default solve
    cli.save_result(tmp_path / "serial.npz", solve(small_index, markers[paths[0]]), small_index)
    with np.load(tmp_path / "serial.npz") as want, np.load(report.outcomes[0].output) as got:
        assert set(got.files) == set(want.files) | {batch.FINGERPRINT_KEY, batch.TAKE_KEY}
        for key in want.files:
            np.testing.assert_array_equal(got[key], want[key], err_msg=key)
            assert got[key].dtype == want[key].dtype
        assert str(got[batch.TAKE_KEY]) == str(paths[0])


@pytest.mark.parametrize("temporal_weight, overlap", [(0.01, 16), (STICKY, 1)])
def test_chunked_equals_whole_take(local_ray, small_index, takes, tmp_path, temporal_weight, overlap):
    """Chunks of 8 frames (one boundary inside an occlusion) give the whole-take solve exactly.

    With the sticky weight and an overlap of 1 sample, some chunks enter with another state than
    the whole-take solve: the check must catch them and extend their overlaps (extensions > 0).
    """
    paths, markers = takes
    settings = batch.BatchSettings(method="paper", temporal_weight=temporal_weight, chunk_frames=8, overlap=overlap)
    report = batch.run_batch(small_index, paths, tmp_path / "out", settings=settings, log=None)
    assert [o.status for o in report.outcomes] == ["solved"] * 3
    for path in paths:
        outcome = report.outcome(path)
        assert outcome.chunks == -(-markers[path].shape[0] // 8)
        assert_same_as_serial(small_index, outcome.output, markers[path], settings.solve_params())
    extensions = sum(o.extensions for o in report.outcomes)
    if temporal_weight == STICKY:
        assert extensions > 0


def test_warp_batch_equals_its_serial_solve(local_ray, small_index, takes, tmp_path, warp_device):
    """Ray workers on a Warp backend (Warp started in each worker): the batch, chunked across an
    occlusion, equals the serial solve on that backend. Choices exactly; floats exactly on the CPU
    and within 1e-5 (float32 round-off of unit-scale positions) on CUDA, whose kernels may sum in
    another order from run to run."""
    backend = f"warp-{warp_device}"
    if backend == "warp-cuda" and ray_gpus() < 1:
        pytest.skip("the local Ray has no GPU for a warp-cuda task")
    paths, markers = takes
    report = batch.run_batch(small_index, paths[:2], tmp_path / "out", log=None,
                             settings=batch.BatchSettings(method="paper", backend=backend, chunk_frames=16))
    assert [o.status for o in report.outcomes] == ["solved"] * 2, [o.line() for o in report.outcomes]
    assert report.backend == backend
    tolerance = 1e-5 if backend == "warp-cuda" else 0.0
    for path in paths[:2]:
        want = solve(small_index, markers[path], backend=backend, params=PAPER)
        with np.load(report.outcome(path).output, allow_pickle=False) as got:
            for key in ("simplex", "shape_ids", "inside", "present"):
                np.testing.assert_array_equal(got[key], getattr(want, key), err_msg=key)
            for key in ("weights", "residual"):
                np.testing.assert_allclose(got[key], getattr(want, key), rtol=0, atol=tolerance, err_msg=key)
            np.testing.assert_allclose(got["vertices"], want.vertices.astype(np.float32), rtol=0, atol=tolerance)


@pytest.mark.parametrize("sync_outputs", [True, False])
def test_the_driver_syncs_what_the_tasks_staged_unless_told_not_to(local_ray, small_index, takes, tmp_path,
                                                                   monkeypatch, sync_outputs):
    """On a cluster of this machine each output is synced to disk by the driver before it is renamed
    into place (the tasks only stage it); with sync_outputs=False (lgi batch --no-sync) it is renamed
    at once. Either way the outputs are the serial solve's and no temporary is left."""
    import lgi_gpu.io.atomic as atomic

    synced = []
    real_fsync = atomic.os.fsync
    monkeypatch.setattr(atomic.os, "fsync", lambda fd: (synced.append(fd), real_fsync(fd))[1])
    paths, markers = takes
    out = tmp_path / "out"
    report = batch.run_batch(small_index, paths, out, log=None, sync_outputs=sync_outputs)
    assert [o.status for o in report.outcomes] == ["solved"] * 3
    assert len(synced) == (3 if sync_outputs else 0)
    assert sorted(p.name for p in out.iterdir()) == sorted(f"{p.stem}.npz" for p in paths)
    for path in paths:
        assert_same_as_serial(small_index, report.outcome(path).output, markers[path])


def test_relative_paths_are_the_drivers_whatever_the_workers_folder(local_ray, small_index, takes, tmp_path,
                                                                   monkeypatch):
    """Takes and an out-dir given relative to the driver's working folder are read and written there
    by workers started elsewhere (Ray's workers keep the folder they started in); each output records
    its take as it was given."""
    paths, markers = takes
    monkeypatch.chdir(tmp_path)   # the workers of the module's Ray started in another folder
    relative = [p.relative_to(tmp_path) for p in paths]
    report = batch.run_batch(small_index, relative, Path("relative_out"), log=None)
    assert [o.status for o in report.outcomes] == ["solved"] * 3
    for given, path in zip(relative, paths):
        written = tmp_path / "relative_out" / f"{path.stem}.npz"
        assert_same_as_serial(small_index, written, markers[path])
        with np.load(written) as archive:
            assert str(archive[batch.TAKE_KEY]) == str(given)


def test_bad_takes_are_reported_and_the_rest_finish(local_ray, small_index, takes, tmp_path):
    paths, markers = takes
    broken = tmp_path / "takes" / "broken.csv"
    broken.write_text("frame,x\n0,1\n")
    renamed = tmp_path / "takes" / "renamed.npz"
    write_markers(renamed, markers[paths[0]], [f"other{j}" for j in range(small_index.n_bundles)])
    shuffled = tmp_path / "takes" / "shuffled.npz"  # the same markers in another order: fine
    write_markers(shuffled, markers[paths[2]][:, ::-1], [str(n) for n in small_index.bundle_names][::-1])
    boom_frames = markers[paths[1]].shape[0]

    def failing_solve(index, window, **kwargs):  # the solve itself raises for one take
        if window.shape[0] == boom_frames:
            raise RuntimeError("solver exploded")
        return solve(index, window, **kwargs)

    lines = []
    report = batch.run_batch(small_index, [broken, *paths, renamed, shuffled], tmp_path / "out",
                             log=lines.append, solve_fn=failing_solve)
    status = {o.take.name: o.status for o in report.outcomes}
    assert status == {"broken.csv": "failed", "take0.npz": "solved", "take1.npz": "failed", "take2.npz": "solved",
                      "renamed.npz": "failed", "shuffled.npz": "solved"}
    assert_same_as_serial(small_index, report.outcome(shuffled).output, markers[paths[2]])
    assert "bad header" in report.outcome(broken).error
    # the reason lgi solve gives for the same file (one reader)
    assert "labels are neither bundles of the index nor in the mapping" in report.outcome(renamed).error
    assert report.outcome(paths[1]).error == "RuntimeError: solver exploded"
    assert not report.outcome(paths[1]).output.exists()
    assert any(line.endswith(f"] {paths[1]}: failed: RuntimeError: solver exploded") for line in lines)
    # One line per take, counting up to 6, with the time left until the last.
    counted = [line for line in lines if line.startswith("[")]
    assert [line.split("]")[0].split(",")[0] for line in counted] == [f"[{k}/6" for k in range(1, 7)]
    assert all(" left]" in line for line in counted[1:-1]) and " left]" not in counted[-1]
    assert_same_as_serial(small_index, report.outcome(paths[2]).output, markers[paths[2]])


def test_an_output_a_task_cannot_write_fails_its_take_only(local_ray, small_index, takes, tmp_path):
    """A folder where one take's output goes: that take fails with what the write said (the task
    solved it, then could not write), the others are written."""
    paths, _ = takes
    out = tmp_path / "out"
    (out / f"{paths[1].stem}.npz").mkdir(parents=True)
    report = batch.run_batch(small_index, paths, out, log=None)
    assert [o.status for o in report.outcomes] == ["solved", "failed", "solved"]
    assert report.outcomes[1].error.startswith(f"writing {out / paths[1].stem}.npz: ")
    assert (out / f"{paths[1].stem}.npz").is_dir() and not [p for p in out.iterdir() if p.name.endswith(".tmp")]


def test_an_out_dir_that_cannot_be_a_folder_is_refused_before_any_solve(local_ray, small_index, takes, tmp_path):
    """A file where the output folder should be fails at once, naming it (not after every take has
    been solved and then failed to write)."""
    paths, _ = takes
    (tmp_path / "blocked").write_text("a file, not a folder")

    def no_solve(*args, **kwargs):
        raise AssertionError("a take was solved")

    for out_dir in (tmp_path / "blocked", tmp_path / "blocked" / "sub"):
        with pytest.raises(ValueError, match=f"out_dir {out_dir}: cannot be created as a folder"):
            batch.run_batch(small_index, paths, out_dir, log=None, solve_fn=no_solve)
    batch.run_batch(small_index, [], tmp_path / "new" / "deep", log=None)  # missing parents are made
    assert (tmp_path / "new" / "deep").is_dir()


def test_rerun_skips_finished_outputs_only(local_ray, small_index, takes, tmp_path):
    paths, markers = takes
    out = tmp_path / "out"
    first = batch.run_batch(small_index, paths, out, log=None)
    assert len(first.solved) == 3
    stamps = {p: os.stat(first.outcome(p).output).st_mtime_ns for p in paths}

    # Damage one output (truncated), make another stale (its take changed), leave a temp file behind.
    damaged = first.outcome(paths[0]).output
    damaged.write_bytes(damaged.read_bytes()[: damaged.stat().st_size // 2])
    changed = markers[paths[1]].copy()
    changed[5, 2] += 0.05
    write_take(small_index, paths[1], changed)
    (out / ".take2.npz.abc.tmp").write_bytes(b"half")
    assert not batch.finished_output(damaged, "x", 1)

    second = batch.run_batch(small_index, paths, out, log=None)
    assert {o.take: o.status for o in second.outcomes} == {paths[0]: "solved", paths[1]: "solved",
                                                           paths[2]: "skipped"}
    assert os.stat(second.outcome(paths[2]).output).st_mtime_ns == stamps[paths[2]]
    assert_same_as_serial(small_index, damaged, markers[paths[0]])
    assert_same_as_serial(small_index, second.outcome(paths[1]).output, changed)

    # Another temporal weight is another solve: nothing is skipped; --force solves everything again.
    third = batch.run_batch(small_index, paths, out, settings=batch.BatchSettings(temporal_weight=0.02), log=None)
    assert len(third.solved) == 3
    assert len(batch.run_batch(small_index, paths, out, settings=batch.BatchSettings(temporal_weight=0.02),
                               log=None).skipped) == 3
    assert len(batch.run_batch(small_index, paths, out, settings=batch.BatchSettings(temporal_weight=0.02),
                               force=True, log=None).solved) == 3


def test_outputs_are_written_atomically(small_index, tmp_path, monkeypatch):
    result = solve(small_index, make_take(small_index, 4, seed=0), params=PAPER)
    target = batch.save_batch_result(tmp_path / "r.npz", result, small_index, "f1")
    before = target.read_bytes()

    real_write_array = np.lib.format.write_array
    calls = []

    def crash(member, array, **kwargs):  # the disk fills up after the first member
        if calls:
            member.write(b"partial")
            raise OSError("disk full")
        calls.append(1)
        real_write_array(member, array, **kwargs)

    monkeypatch.setattr(np.lib.format, "write_array", crash)
    with pytest.raises(OSError):
        batch.save_batch_result(target, result, small_index, "f2")
    assert target.read_bytes() == before  # the old output is intact
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.npz"]  # and no temporary file is left


def test_killed_worker_is_retried(local_ray, small_index, takes, tmp_path):
    """A worker that dies (os._exit) on its first attempt: Ray re-runs the task, the take is solved."""
    paths, markers = takes
    victim_frames = markers[paths[0]].shape[0]
    flag = str(tmp_path / "killed-once")

    def dying_solve(index, window, **kwargs):
        if window.shape[0] == victim_frames and not os.path.exists(flag):
            open(flag, "w").close()
            os._exit(1)  # the worker process dies: a system failure, not an exception
        return solve(index, window, **kwargs)

    report = batch.run_batch(small_index, paths, tmp_path / "out", log=None, solve_fn=dying_solve)
    assert os.path.exists(flag)  # the worker really died once
    assert [o.status for o in report.outcomes] == ["solved"] * 3
    assert_same_as_serial(small_index, report.outcome(paths[0]).output, markers[paths[0]])

    # Without retries the same death is reported as that take's failure; the others still finish.
    os.unlink(flag)
    report = batch.run_batch(small_index, paths, tmp_path / "out0", settings=batch.BatchSettings(max_retries=0),
                             log=None, solve_fn=dying_solve)
    assert [o.status for o in report.outcomes] == ["failed", "solved", "solved"]
    assert "died" in report.outcomes[0].error.lower() or "crash" in report.outcomes[0].error.lower()


def test_a_stalled_batch_says_what_it_waits_for(local_ray, small_index, takes, tmp_path):
    """Tasks that finish nothing for longer than stall_seconds: the log names how many are pending and
    the cluster's free resources, and the batch still completes."""
    paths, _ = takes

    def slow_solve(index, window, **kwargs):
        time.sleep(1.5)
        return solve(index, window, **kwargs)

    lines = []
    report = batch.run_batch(small_index, paths[:1], tmp_path / "out", log=lines.append, solve_fn=slow_solve,
                             stall_seconds=0.5)
    waits = [line for line in lines if line.startswith("waiting:")]
    assert waits and "1 pending" in waits[0] and "free resources" in waits[0]
    assert [o.status for o in report.outcomes] == ["solved"]

    lines = []
    batch.run_batch(small_index, paths[:1], tmp_path / "out2", log=lines.append)  # default: nothing to report
    assert not any(line.startswith("waiting:") for line in lines)


def test_a_weight_probe_that_cannot_start_says_what_it_waits_for(local_ray, small_index, takes, tmp_path):
    """The weight-method probe waits like any task: while both CPUs are taken it logs the waiting
    line, then the batch goes on."""
    import dataclasses

    paths, _ = takes
    auto_index = dataclasses.replace(small_index, params={**small_index.params, "weight_method": "auto"})
    def hold_a_cpu():
        time.sleep(2.5)

    busy = [ray.remote(hold_a_cpu).options(num_cpus=1).remote() for _ in range(2)]  # the cluster's 2 CPUs
    lines = []
    report = batch.run_batch(auto_index, paths[:1], tmp_path / "out", log=lines.append, stall_seconds=0.5)
    ray.get(busy)
    waits = [line for line in lines if line.startswith("waiting:")]
    assert waits and "1 pending" in waits[0]
    assert lines.index(waits[0]) < next(k for k, line in enumerate(lines) if line.startswith("weights auto:"))
    assert [o.status for o in report.outcomes] == ["solved"]


def test_auto_is_decided_for_the_cluster():
    auto = batch.BatchSettings(backend="auto")
    assert batch.cluster_backend(auto, 0).backend == "numpy"
    assert batch.cluster_backend(auto, 0).num_gpus == 0
    on_gpus = batch.cluster_backend(auto, 4)
    assert on_gpus.backend == "warp-cuda" and on_gpus.num_gpus == 1.0  # its tasks ask Ray for a GPU
    half = batch.BatchSettings(backend="auto", gpus_per_task=2.0)
    assert batch.cluster_backend(half, 1).backend == "numpy"  # not enough GPU for one task
    assert batch.cluster_backend(batch.BatchSettings(backend="numpy"), 8).backend == "numpy"  # only auto changes


def test_auto_batch_on_a_cpu_cluster_solves_with_numpy(local_ray, small_index, takes, tmp_path):
    paths, markers = takes
    if ray_gpus() > 0:
        pytest.skip("this Ray cluster has a GPU: auto means warp-cuda here (covered by the unit test above)")
    lines = []
    report = batch.run_batch(small_index, paths, tmp_path / "out", settings=batch.BatchSettings(backend="auto"),
                             log=lines.append)
    assert report.backend == "numpy" and any("backend auto: numpy" in line for line in lines)
    assert [o.status for o in report.outcomes] == ["solved"] * len(paths)
    assert_same_as_serial(small_index, report.outcome(paths[0]).output, markers[paths[0]])


def test_an_auto_weight_method_is_decided_once_for_the_cluster(local_ray, small_index, takes, tmp_path):
    """An index built with weight_method "auto" re-weights the same way in every task: decided on one
    worker, passed to all (a chunk rasterised next to a chunk solved exactly would not stitch alike)."""
    import dataclasses

    from lgi_gpu.stitching.nn_weights import NaturalNeighbourSession

    paths, markers = takes  # take0 loses a marker over frames 10-24: it re-weights
    auto_index = dataclasses.replace(small_index, params={**small_index.params, "weight_method": "auto"})

    def decided_solve(index, window, **kwargs):
        if index.params["weight_method"] == "auto":
            raise AssertionError("the task was left to resolve weight_method auto itself")
        return solve(index, window, **kwargs)

    lines = []
    report = batch.run_batch(auto_index, paths[:1], tmp_path / "out", log=lines.append, solve_fn=decided_solve,
                             settings=batch.BatchSettings(method="paper", chunk_frames=16))
    assert [o.status for o in report.outcomes] == ["solved"], lines
    here = NaturalNeighbourSession(small_index.stitching(), method="auto")  # this machine's answer
    here.close()
    assert report.weight_method == here.method != "auto"
    assert any(f"weights auto: {here.method} on every task" in line for line in lines)
    if report.weight_method == "exact":  # on a CPU: the same as the exact index's serial solve
        assert_same_as_serial(small_index, report.outcome(paths[0]).output, markers[paths[0]], PAPER)


def test_a_failing_weight_probe_stops_the_batch_with_its_reason(local_ray, small_index, takes, tmp_path, capsys):
    """Every take needs the probe's answer, so a probe that raises on its worker stops the batch
    before any take starts, with the worker's reason (not a Ray traceback); nothing is written."""
    import dataclasses

    from lgi_gpu.core.index import save_index

    paths, _ = takes
    # A raster resolution out of range: the worker's first rasteriser raises ValueError.
    broken = dataclasses.replace(small_index, params={**small_index.params, "weight_method": "auto",
                                                      "weight_resolution": 3})
    with pytest.raises(batch.BatchError, match=r"probe task .* failed \(ValueError: resolution must be in") as info:
        batch.run_batch(broken, paths[:1], tmp_path / "out", log=None)
    assert "no take was started" in str(info.value) and "lgi build --weights exact" in str(info.value)
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())
    index_path = save_index(broken, tmp_path / "broken.npz")
    assert cli.main(["batch", "--index", str(index_path), "--out-dir", str(tmp_path / "o"), "--quiet",
                     str(paths[0])]) == 1
    err = capsys.readouterr().err
    assert err.startswith("lgi batch: error: weights auto:") and "Traceback" not in err


def test_the_probe_and_the_tasks_share_one_fetch_of_the_index(local_ray, small_index, monkeypatch):
    """A worker fetches the index once per batch: resolving "auto" makes a shallow copy with the
    resolved method, not a second fetch and deserialisation of the whole index."""
    import dataclasses

    import ray

    auto_index = dataclasses.replace(small_index, params={**small_index.params, "weight_method": "auto"})
    box = ("key", [ray.put(batch._index_payload(auto_index))], None)
    fetches = []
    real_get = ray.get
    monkeypatch.setattr(ray, "get", lambda ref: fetches.append(ref) or real_get(ref))
    monkeypatch.setattr(batch, "_WORKER_INDEX", {})
    probed = batch._worker_index(box)  # the probe's view: "auto"
    resolved = batch._worker_index((box[0], box[1], "exact"))  # the tasks' view: the cluster's answer
    assert len(fetches) == 1
    assert probed.params["weight_method"] == "auto" and resolved.params["weight_method"] == "exact"
    assert resolved.shapes is probed.shapes and resolved.stitching() is probed.stitching()
    assert batch._worker_index((box[0], box[1], "exact")) is resolved  # derived caches persist per task
    batch._worker_index(("other", box[1], "exact"))  # a new batch's index replaces the old one
    assert len(fetches) == 2 and set(batch._WORKER_INDEX) == {"other", ("other", "exact")}


def ray_gpus() -> float:
    import ray

    return ray.cluster_resources().get("GPU", 0)


def test_gpu_backend_needs_a_gpu_in_the_cluster(local_ray, small_index, takes, tmp_path):
    paths, _ = takes
    with pytest.raises(ValueError, match="GPU"):
        batch.run_batch(small_index, paths, tmp_path / "out", settings=batch.BatchSettings(backend="warp-cuda"),
                        log=None)


def test_cli_batch(local_ray, small_index, takes, tmp_path, capsys):
    from lgi_gpu.core.index import load_index, save_index

    paths, markers = takes
    index_path = save_index(small_index, tmp_path / "index.npz")
    # Compared with the serial solve of the loaded index: a loaded index rebuilds its stitching from
    # float32 arrays and blends frames with missing markers ~1e-8 away from the in-memory one.
    loaded = load_index(index_path)
    listing = tmp_path / "list.txt"
    listing.write_text(f"# takes\n{paths[2]}\n")
    (tmp_path / "takes" / "broken.csv").write_text("frame\n")
    argv = ["batch", "--index", str(index_path), "--out-dir", str(tmp_path / "out"), "--method", "paper",
            "--chunk-frames", "16", "--takes-from", str(listing), "--quiet", str(tmp_path / "takes" / "take[01].npz")]
    assert cli.main(argv) == 0
    assert "3 solved, 0 skipped, 0 failed" in (out := capsys.readouterr().out)
    assert "backend numpy, exact weights" in out  # what the tasks ran, "auto" resolved
    for path in paths:
        assert_same_as_serial(loaded, tmp_path / "out" / path.name, markers[path], PAPER)
    assert cli.main(argv + [str(tmp_path / "takes" / "*.csv")]) == 1
    captured = capsys.readouterr()
    assert "0 solved, 3 skipped, 1 failed" in captured.out
    assert "broken.csv: failed" in captured.err
    assert cli.main(["batch", "--index", str(index_path), "--out-dir", str(tmp_path / "o"),
                     str(tmp_path / "nothing*.npz")]) == 2
    capsys.readouterr()
    # Chunks without --method paper: one line, exit 2, nothing solved.
    assert cli.main(["batch", "--index", str(index_path), "--out-dir", str(tmp_path / "chunked"), "--chunk-frames", "8",
                     str(paths[0])]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--chunk-frames" in err[0] and "--method paper" in err[0]
    assert not (tmp_path / "chunked").exists()
    # --no-sync: the default solve's outputs, renamed into place without waiting for the disk.
    assert cli.main(["batch", "--index", str(index_path), "--out-dir", str(tmp_path / "unsynced"), "--no-sync",
                     "--quiet", str(paths[0])]) == 0
    assert "1 solved, 0 skipped, 0 failed" in capsys.readouterr().out
    assert_same_as_serial(loaded, tmp_path / "unsynced" / paths[0].name, markers[paths[0]])


def test_a_capture_in_mm_with_other_labels_solves_through_batch_as_through_solve(local_ray, small_index, takes,
                                                                                 tmp_path, capsys):
    """One reader and one solve: a TRC take in mm whose labels a mapping renames gives `lgi batch` exactly
    the result of `lgi solve` (both the default solve, at the take's 30 Hz), array for array."""
    import json

    from lgi_gpu.capture.takes import write_trc
    from lgi_gpu.core.index import save_index

    paths, markers = takes
    index_path = save_index(small_index, tmp_path / "index.npz")
    names = [str(n) for n in small_index.bundle_names]
    labels = [f"L{k}" for k in range(len(names))]
    (tmp_path / "map.json").write_text(json.dumps(dict(zip(labels, names))))
    take = tmp_path / "capture.trc"
    write_trc(take, 10.0 * markers[paths[0]], labels, fps=30.0, units="mm")  # the index is in cm
    common = ["--index", str(index_path), "--mapping", str(tmp_path / "map.json"), "--quiet"]
    assert cli.main(["solve", "--markers", str(take), "--out", str(tmp_path / "solved.npz"), *common]) == 0
    assert cli.main(["batch", "--out-dir", str(tmp_path / "out"), str(take), *common]) == 0
    assert "1 solved" in capsys.readouterr().out
    with np.load(tmp_path / "solved.npz") as solved, np.load(tmp_path / "out" / "capture.npz") as batched:
        assert set(batched.files) == set(solved.files) | {batch.FINGERPRINT_KEY, batch.TAKE_KEY}
        for key in solved.files:
            np.testing.assert_array_equal(batched[key], solved[key], err_msg=key)


def test_a_shadowing_lgi_gpu_folder_is_refused(small_index, takes, tmp_path, monkeypatch):
    """Ray puts the working directory on its workers' sys.path: another lgi_gpu/ there would be
    imported by every worker. Refused before Ray starts (no local_ray fixture needed)."""
    paths, _ = takes
    (tmp_path / "checkout" / "lgi_gpu").mkdir(parents=True)
    (tmp_path / "checkout" / "lgi_gpu" / "__init__.py").write_text("")
    monkeypatch.chdir(tmp_path / "checkout")
    with pytest.raises(ValueError, match="another lgi_gpu/ package"):
        batch.run_batch(small_index, paths, tmp_path / "out", log=None)
    assert not (tmp_path / "out").exists()


def test_cli_batch_on_an_existing_cluster_at_an_address(small_index, takes, tmp_path):
    """`lgi batch --address host:port` runs on a cluster started apart (`ray start --head`), in a
    process of its own as a TD would run it, and matches the serial solve; a port where nothing
    listens is refused with its name, not retried for minutes (the timeout only guards the test)."""
    import signal
    import socket
    import subprocess
    import sys

    from lgi_gpu.core.index import load_index, save_index

    paths, markers = takes
    index_path = save_index(small_index, tmp_path / "index.npz")
    port = free_port()
    ray_cli = os.path.join(os.path.dirname(sys.executable), "ray")
    head_log = tmp_path / "ray-head.log"  # a file, not a pipe nobody reads (a full pipe would stall the head)
    with open(head_log, "wb") as log:
        head = subprocess.Popen([ray_cli, "start", "--head", "--block", "--port", str(port), "--num-cpus", "1",
                                 "--include-dashboard", "false", "--disable-usage-stats"],
                                start_new_session=True, stdout=log, stderr=subprocess.STDOUT)
    lgi = [sys.executable, "-m", "lgi_gpu.cli.main", "batch", "--index", str(index_path), "--quiet"]
    try:
        for _ in range(600):  # a hang guard of at least 2 minutes, not a speed check: no clock is read
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert head.poll() is None, head_log.read_text()
                time.sleep(0.2)
        else:
            pytest.fail(f"the Ray head did not listen after 600 polls: {head_log.read_text()}")
        run = subprocess.run(lgi + ["--out-dir", str(tmp_path / "out"), "--address", f"127.0.0.1:{port}",
                                    *map(str, paths)], cwd=tmp_path, capture_output=True, text=True, timeout=240)
        assert run.returncode == 0, run.stderr
        assert "3 solved, 0 skipped, 0 failed" in run.stdout
        loaded = load_index(index_path)
        for path in paths:
            assert_same_as_serial(loaded, tmp_path / "out" / path.name, markers[path])
    finally:
        # The head, its raylet and workers are one process group. SIGTERM first, for a clean stop;
        # Ray's graceful stop can take ~30 s, so then SIGKILL.
        os.killpg(head.pid, signal.SIGTERM)
        try:
            head.wait(5)
        except subprocess.TimeoutExpired:
            pass
        try:
            os.killpg(head.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        head.wait(60)
    refused = subprocess.run(lgi + ["--out-dir", str(tmp_path / "out2"), "--address", f"127.0.0.1:{port}",
                                    str(paths[0])], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert refused.returncode == 2 and f"address '127.0.0.1:{port}': no Ray cluster answers there" in refused.stderr
    assert not (tmp_path / "out2" / paths[0].name).exists()


def test_an_interrupted_cli_batch_keeps_whole_outputs_and_a_rerun_finishes(local_ray, small_index, tmp_path):
    """Ctrl-C (SIGINT) during `lgi batch`: exit status 130 and one line, no traceback; every output
    on disk is a complete one (the writes in flight finish, none is half-written) and a rerun
    skips exactly those and solves the rest."""
    import signal
    import subprocess
    import sys

    from lgi_gpu.core.index import load_index, save_index

    index_path = save_index(small_index, tmp_path / "index.npz")
    # Enough work on one worker (~6 s) that the interrupt lands mid-batch.
    paths = [write_take(small_index, tmp_path / "takes" / f"t{k:02d}.npz", make_take(small_index, 200, k))
             for k in range(30)]
    out_dir = tmp_path / "out"
    argv = ["batch", "--index", str(index_path), "--out-dir", str(out_dir), str(tmp_path / "takes" / "*.npz")]
    child = subprocess.Popen([sys.executable, "-m", "lgi_gpu.cli.main", *argv, "--num-cpus", "1"], cwd=tmp_path,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    for line in child.stdout:
        if ": solved " in line:
            child.send_signal(signal.SIGINT)
            break
    _, err = child.communicate(timeout=120)
    assert child.returncode == 130, err
    assert "lgi batch: interrupted" in err and "Traceback" not in err
    written = sorted(out_dir.glob("*.npz"))
    assert 1 <= len(written) < len(paths)
    assert sorted(p.name for p in out_dir.iterdir()) == [p.name for p in written]  # no temporary left
    report = batch.run_batch(load_index(index_path), paths, out_dir, log=None)
    assert sorted(Path(o.take).name for o in report.skipped) == [p.name for p in written]
    assert len(report.solved) == len(paths) - len(written) and not report.failed
