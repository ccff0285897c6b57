"""Every bad input a new user's probe found, through the ``lgi`` command line.

Each test feeds one bad input to ``main([...])`` (or to ``lgi`` in a subprocess where a signal is
involved) and asserts what the user sees: one line on stderr that names the input, exit status 2
(130 for Ctrl-C), no traceback, no NaN in an output, no input overwritten, no file half-written.
"""

from __future__ import annotations

import hashlib
import io
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from lgi_gpu.cli.main import build_parser
from lgi_gpu.core.index import save_index
from lgi_gpu.io.markers import write_markers
from lgi_gpu.io.npz import write_npz_stream

README = Path(__file__).resolve().parents[1] / "README.md"


# ------------------------------------------------------------------------------------------ helpers

@pytest.fixture(scope="module")
def index_path(small_index, tmp_path_factory):
    return save_index(small_index, tmp_path_factory.mktemp("index") / "index.npz")


def _names(index):
    return [str(n) for n in index.bundle_names]


def _take(index, folder: Path, name: str = "take.npz", markers=None) -> Path:
    """Eight frames: the markers of dataset shapes 1..8 (an index's own shapes: inside its clouds)."""
    if markers is None:
        markers = _clean_markers(index)
    path = folder / name
    write_markers(path, markers, _names(index))
    return path


def _clean_markers(index, frames: int = 8) -> np.ndarray:
    return np.array(index.bundle_points[1:frames + 1], dtype=np.float64)


def _error_line(err: str) -> str:
    """The one error line of stderr (progress bars and warnings aside); fails on a traceback."""
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if "error:" in line]
    assert len(lines) == 1, err
    return lines[0]


def _refused(run_lgi, argv, *needles):
    """``run_lgi(argv)`` exits 2 with one error line holding every needle; returns that line."""
    code, out, err = run_lgi(argv)
    assert code == 2, (code, out, err)
    line = _error_line(err)
    for needle in needles:
        assert needle in line, (needle, line)
    return line


def _digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _rewrite_index(src: Path, dst: Path, **changes) -> Path:
    """A copy of the index file ``src`` with some members replaced (a corrupt or hand-edited index)."""
    with np.load(src, allow_pickle=False) as data:
        arrays = {name: data[name] for name in data.files}
    for name, change in changes.items():
        arrays[name] = change(arrays[name].copy())
    buffer = io.BytesIO()
    write_npz_stream(buffer, arrays)
    dst.write_bytes(buffer.getvalue())
    return dst


def _solve_must_not_run(monkeypatch):
    import lgi_gpu.cli.main
    import lgi_gpu.core.pipeline

    def refuse(*args, **kwargs):
        raise AssertionError("the solve ran: the bad input was not refused first")

    for module in (lgi_gpu.core.pipeline, lgi_gpu.cli.main):  # lgi solve calls it by cli.main's name
        monkeypatch.setattr(module, "solve", refuse)


# ------------------------------------------------------------------------------------ options

@pytest.mark.parametrize("command", ["solve", "build", "batch"])
def test_an_unknown_option_names_the_subcommand(run_lgi, command):
    """The refusal and its pointer to help name ``lgi COMMAND`` as typed, not the top-level usage."""
    line = _refused(run_lgi, [command, "--no-such-option"], f"lgi {command}: error:", f"see lgi {command} --help")
    assert "COMMAND" not in line, line


def test_a_value_that_looks_like_an_option_says_how_to_write_it(small_index, index_path, tmp_path, run_lgi):
    """``--noise-mm -1,2``: argparse reads the value as an option; the line says to write ``--noise-mm=-1,2``,
    and that form is then refused for what it is, a negative noise."""
    take = _take(small_index, tmp_path)
    argv = ["solve", "--index", index_path, "--markers", take, "--out", tmp_path / "r.npz"]
    _refused(run_lgi, argv + ["--noise-mm", "-1,2"], "--noise-mm", "--option=VALUE")
    line = _refused(run_lgi, argv + ["--noise-mm=-1,2"], "--noise-mm")
    assert "--option=VALUE" not in line and not (tmp_path / "r.npz").exists()


# ------------------------------------------------------------------------------------- marker files

def test_zero_byte_markers_file_is_one_line_naming_it(index_path, tmp_path, run_lgi):
    empty = tmp_path / "empty.npz"
    empty.write_bytes(b"")
    _refused(run_lgi, ["solve", "--index", index_path, "--markers", empty, "--out", tmp_path / "r.npz", "--quiet"],
              str(empty), "not a markers file", "empty")
    assert not (tmp_path / "r.npz").exists()


def test_random_bytes_markers_file_is_not_a_markers_file(index_path, tmp_path, run_lgi):
    noise = tmp_path / "noise.npz"
    noise.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    line = _refused(run_lgi, ["solve", "--index", index_path, "--markers", noise, "--out", tmp_path / "r.npz",
                              "--quiet"], str(noise), "not a markers file")
    assert "pickle" not in line


# ------------------------------------------------------------------------------------- index files

@pytest.mark.parametrize("member, change, named", [
    ("simplex_shapes", lambda a: (a.__setitem__((0, 0), 10**6), a)[1], "simplex_shapes"),
    ("grid_cell_simplices", lambda a: (a.__setitem__(0, 10**6), a)[1], "grid_cell_simplices"),
    ("simplex_offsets", lambda a: (a.__setitem__(-1, a[-1] + 5), a)[1], "simplex_offsets"),
    ("stitch_bundles", lambda a: (a.__setitem__(0, -1), a)[1], "stitch_bundles"),
], ids=["simplex-id", "grid-entry", "offsets", "negative-bundle"])
@pytest.mark.parametrize("command", ["solve", "verify"])
def test_an_index_with_out_of_range_ids_is_refused_as_corrupt_at_load(index_path, small_index, tmp_path, run_lgi,
                                                                      member, change, named, command):
    bad = _rewrite_index(index_path, tmp_path / "bad.npz", **{member: change})
    argv = ["verify", "--index", bad, "--quiet"] if command == "verify" else \
        ["solve", "--index", bad, "--markers", _take(small_index, tmp_path), "--out", tmp_path / "r.npz", "--quiet"]
    _refused(run_lgi, argv, str(bad), "corrupt", named, "rebuild")
    assert not (tmp_path / "r.npz").exists()


@pytest.mark.parametrize("command", ["solve", "verify"])
def test_an_index_whose_shapes_hold_nan_is_refused_at_load(index_path, small_index, tmp_path, run_lgi, command):
    def poison(shapes):
        shapes[3, 5, 1] = np.nan
        return shapes

    bad = _rewrite_index(index_path, tmp_path / "nan.npz", shapes=poison)
    argv = ["verify", "--index", bad, "--quiet"] if command == "verify" else \
        ["solve", "--index", bad, "--markers", _take(small_index, tmp_path), "--out", tmp_path / "r.npz", "--quiet"]
    _refused(run_lgi, argv, str(bad), "corrupt", "shapes", "NaN")
    assert not (tmp_path / "r.npz").exists()


def test_an_index_set_with_an_out_of_range_id_is_refused_at_load(small_dataset, small_layout, small_index, tmp_path,
                                                                 run_lgi):
    from dataclasses import replace

    from lgi_gpu.variants.index_set import save_index_set
    from lgi_gpu.variants.tag_clouds import build_tag_index

    half = np.arange(small_dataset.n_shapes) < small_dataset.n_shapes // 2
    tagged = replace(small_dataset, tags={"first": half, "second": ~half})
    index_set = build_tag_index(tagged, small_layout, log=None)
    good = save_index_set(index_set, tmp_path / "tags.npz")
    index_set.entries[0].index.simplex_shapes[0, 0] = 10**6  # a file whose arrays disagree, as a bad edit makes
    bad = save_index_set(index_set, tmp_path / "bad_tags.npz")
    take = _take(small_index, tmp_path)
    code, _, err = run_lgi(["solve", "--index", good, "--markers", take, "--out", tmp_path / "r.npz", "--quiet"])
    assert code == 0, err
    _refused(run_lgi, ["solve", "--index", bad, "--markers", take, "--out", tmp_path / "r2.npz", "--quiet"],
              str(bad), "corrupt", "simplex_shapes")
    assert not (tmp_path / "r2.npz").exists()


def test_verify_fails_on_any_nan_in_the_reconstruction(index_path, monkeypatch, run_lgi):
    """Whatever makes a reconstruction NaN, verify exits 1 and says so: never 'max vertex error nan'."""
    import lgi_gpu.core.pipeline

    real = lgi_gpu.core.pipeline.solve

    def nan_solve(index, markers, **kwargs):
        from dataclasses import replace

        result = real(index, markers, **kwargs)
        vertices = result.vertices.copy()
        vertices[0, 0, 0] = np.nan
        return replace(result, vertices=vertices)

    monkeypatch.setattr(lgi_gpu.core.pipeline, "solve", nan_solve)
    code, out, err = run_lgi(["verify", "--index", index_path, "--quiet"])
    assert code == 1
    assert "FAILED" in out and "NaN" in out
    assert "error nan" not in out


@pytest.mark.parametrize("extra", [[], ["--smooth", "3"]], ids=["plain", "smooth"])
def test_a_solve_that_gives_nan_writes_nothing(small_index, index_path, tmp_path, run_lgi, monkeypatch, extra):
    """Never NaN in an output: whatever went wrong upstream, the result is refused, not written."""
    import lgi_gpu.core.pipeline

    real = lgi_gpu.core.pipeline.solve

    def poison(result):
        from dataclasses import replace

        vertices = np.array(result.vertices, dtype=np.float64)
        if vertices.size:  # a solve asked for no blend (the smoothing blends again) has none to poison
            vertices[3, 0, 0] = np.nan
        return replace(result, vertices=vertices)

    def nan_solve(index, markers, **kwargs):
        return poison(real(index, markers, **kwargs))

    import lgi_gpu.cli.main

    for module in (lgi_gpu.core.pipeline, lgi_gpu.cli.main):  # lgi solve calls it by cli.main's name
        monkeypatch.setattr(module, "solve", nan_solve)
    if extra:  # the set solve blends again after smoothing: the NaN comes from there
        import lgi_gpu.cli.set_commands

        real_smooth = lgi_gpu.cli.set_commands.smooth_solve
        monkeypatch.setattr(lgi_gpu.cli.set_commands, "smooth_solve",
                            lambda *a, **k: poison(real_smooth(*a, **k)))
    out = tmp_path / "r.npz"
    _refused(run_lgi, ["solve", "--index", index_path, "--markers", _take(small_index, tmp_path), "--out", out,
                       "--quiet", *extra], str(out), "not written", "NaN", "first 3")
    assert not out.exists()


# ----------------------------------------------------------------------------------------- markers

@pytest.mark.parametrize("extra", [[], ["--smooth", "3"], ["--usd", "take.usda"]], ids=["plain", "smooth", "usd"])
def test_a_marker_sample_at_1e30_is_refused_like_inf(small_index, index_path, tmp_path, run_lgi, extra):
    markers = _clean_markers(small_index)
    markers[2, 3] = [1e30, 0.0, 0.0]
    take = _take(small_index, tmp_path, markers=markers)
    extra = [str(tmp_path / e) if e.endswith(".usda") else e for e in extra]
    _refused(run_lgi, ["solve", "--index", index_path, "--markers", take, "--out", tmp_path / "r.npz", "--quiet",
                       *extra], str(take), "beyond any plausible face extent", "frame 2")
    assert not (tmp_path / "r.npz").exists() and not (tmp_path / "take.usda").exists()


def test_validate_markers_refuses_a_sample_at_1e30(small_index):
    from lgi_gpu.core.pipeline import validate_markers

    markers = _clean_markers(small_index)
    markers[1, 0, 2] = -1e30
    with pytest.raises(ValueError, match="beyond any plausible face extent"):
        validate_markers(markers, small_index.n_bundles)


def test_validate_markers_makes_a_partly_missing_marker_missing_without_touching_the_input(small_index):
    from lgi_gpu.core.model import missing_markers
    from lgi_gpu.core.pipeline import validate_markers

    markers = _clean_markers(small_index)
    markers[1, 0, 2] = np.nan    # one coordinate lost: the whole marker is missing
    markers[2, 1] = np.nan
    given = markers.copy()
    checked = validate_markers(markers, small_index.n_bundles)
    assert np.isnan(checked[1, 0]).all() and np.isnan(checked[2, 1]).all()
    np.testing.assert_array_equal(checked[~missing_markers(given)], given[~missing_markers(given)])
    np.testing.assert_array_equal(markers, given)   # NaN compares equal here: the caller's array as given
    expected = np.isnan(given).any(axis=2)
    np.testing.assert_array_equal(missing_markers(given), expected)


@pytest.mark.parametrize("transform, needles", [
    (lambda m: m * 2.0, ["about 2.1 times the size", "units", "--units"]),
    (lambda m: m * 2.54, ["about 2.6 times the size", "inches", "--units"]),
    (lambda m: m + np.array([100.0, 0.0, 0.0]), ["offset about 1001 mm", "coordinate frame", "--stabilise"]),
], ids=["x2", "inches", "translated-1m"])
def test_markers_far_outside_every_cloud_are_refused_saying_units_or_frame(small_index, index_path, tmp_path, run_lgi,
                                                                           monkeypatch, transform, needles):
    take = _take(small_index, tmp_path, markers=transform(_clean_markers(small_index)))
    _solve_must_not_run(monkeypatch)
    _refused(run_lgi, ["solve", "--index", index_path, "--markers", take, "--out", tmp_path / "r.npz", "--quiet"],
              str(take), "far", "outside every cloud", *needles)
    monkeypatch.undo()
    # The user who knows better solves anyway.
    code, _, err = run_lgi(["solve", "--index", index_path, "--markers", take, "--out", tmp_path / "r.npz",
                            "--quiet", "--skip-frame-check"])
    assert code == 0, err and (tmp_path / "r.npz").is_file()


def test_a_translated_take_solves_with_stabilise(small_index, index_path, tmp_path, run_lgi):
    take = _take(small_index, tmp_path, markers=_clean_markers(small_index) + np.array([100.0, 0.0, 0.0]))
    code, out, err = run_lgi(["solve", "--index", index_path, "--markers", take, "--out", tmp_path / "r.npz",
                              "--quiet", "--stabilise"])
    assert code == 0, err


def test_all_nan_frames_are_warned_and_marked_in_the_result(small_index, index_path, tmp_path, run_lgi):
    markers = _clean_markers(small_index)
    markers[[2, 5]] = np.nan
    take = _take(small_index, tmp_path, markers=markers)
    out = tmp_path / "r.npz"
    code, _, err = run_lgi(["solve", "--index", index_path, "--markers", take, "--out", out, "--quiet"])
    assert code == 0, err
    assert "warning" in err and "2 of 8 frames" in err and "no marker" in err and "empty_frames" in err
    with np.load(out, allow_pickle=False) as result:
        assert result["empty_frames"].tolist() == [False, False, True, False, False, True, False, False]
        assert np.all(np.isfinite(result["vertices"]))


def test_all_nan_frames_are_marked_through_the_set_solve_too(small_index, index_path, tmp_path, run_lgi):
    markers = _clean_markers(small_index)
    markers[0] = np.nan
    take = _take(small_index, tmp_path, markers=markers)
    out = tmp_path / "r.npz"
    code, _, err = run_lgi(["solve", "--index", index_path, "--markers", take, "--out", out, "--quiet",
                            "--smooth", "3"])
    assert code == 0, err
    assert "1 of 8 frames" in err
    with np.load(out, allow_pickle=False) as result:
        assert result["empty_frames"].tolist() == [True] + [False] * 7


def test_only_three_markers_present_says_too_few_markers(small_index, index_path, tmp_path, run_lgi):
    markers = _clean_markers(small_index)
    markers[:, 3:] = np.nan
    take = _take(small_index, tmp_path, markers=markers)
    line = _refused(run_lgi, ["solve", "--index", index_path, "--markers", take, "--out", tmp_path / "r.npz",
                              "--quiet"], str(take), "too few markers", "at most 3 of the index's 9 bundles")
    assert "units" not in line


# ------------------------------------------------------------------------------------------- paths

@pytest.mark.parametrize("which", ["--markers", "--index"])
def test_out_equal_to_an_input_is_refused_before_any_work(small_index, index_path, tmp_path, run_lgi, monkeypatch,
                                                          which):
    import shutil

    index_copy = Path(shutil.copy(index_path, tmp_path / "index.npz"))
    take = _take(small_index, tmp_path)
    before = {p: _digest(p) for p in (index_copy, take)}
    target = take if which == "--markers" else index_copy
    _solve_must_not_run(monkeypatch)
    _refused(run_lgi, ["solve", "--index", index_copy, "--markers", take, "--out", target, "--quiet"],
              "--out", str(target), which, "overwritten")
    # Through another spelling of the same path, and for the other outputs.
    _refused(run_lgi, ["solve", "--index", index_copy, "--markers", take, "--out", tmp_path / "r.npz",
                       "--usd", tmp_path / "." / target.name, "--quiet"], "--usd", which)
    assert {p: _digest(p) for p in (index_copy, take)} == before


def test_build_out_equal_to_the_layout_is_refused_before_any_work(small_layout, tmp_path, run_lgi, monkeypatch):
    import lgi_gpu.datasets.ict
    from lgi_gpu.datasets.layouts import save_layout

    layout = tmp_path / "layout.json"
    save_layout(small_layout, layout)
    before = _digest(layout)

    def no_dataset(*args, **kwargs):
        raise AssertionError("the dataset was loaded: the bad --out was not refused first")

    monkeypatch.setattr(lgi_gpu.datasets.ict, "default_dataset", no_dataset)
    for command in (["build"], ["build-set", "--kind", "jaw"]):
        _refused(run_lgi, [*command, "--layout", layout, "--out", layout, "--quiet"], "--out", "--layout",
                  "overwritten")
    assert _digest(layout) == before


def _unwritable_folder(tmp_path: Path) -> Path:
    if os.geteuid() == 0:  # root writes through any permission bits: a folder no one can create files in
        return Path("/proc")
    folder = tmp_path / "readonly"
    folder.mkdir()
    folder.chmod(0o555)
    return folder


@pytest.mark.parametrize("case", ["read-only folder", "existing folder", "empty"])
def test_an_unwritable_out_is_refused_before_the_solve_naming_it(small_index, index_path, tmp_path, run_lgi,
                                                                 monkeypatch, case):
    take = _take(small_index, tmp_path)
    if case == "read-only folder":
        out, needles = _unwritable_folder(tmp_path) / "result.npz", ["not writable"]
    elif case == "existing folder":
        out, needles = tmp_path / "a_folder", ["is an existing folder"]
        out.mkdir()
    else:
        out, needles = "", ["--out is empty"]
    _solve_must_not_run(monkeypatch)
    line = _refused(run_lgi, ["solve", "--index", index_path, "--markers", take, "--out", out, "--quiet"],
                     "--out", *needles)
    assert ".tmp" not in line
    if case != "empty":
        assert str(out) in line


def test_obj_dir_that_is_a_file_is_refused_before_any_output_is_written(small_index, index_path, tmp_path, run_lgi,
                                                                         monkeypatch):
    take = _take(small_index, tmp_path)
    blocker = tmp_path / "frames"
    blocker.write_text("a file")
    _solve_must_not_run(monkeypatch)
    _refused(run_lgi, ["solve", "--index", index_path, "--markers", take, "--out", tmp_path / "r.npz",
                       "--obj-dir", blocker, "--quiet"], "--obj-dir", str(blocker), "is a file")
    assert not (tmp_path / "r.npz").exists() and blocker.read_text() == "a file"


_DYING_SOLVE = textwrap.dedent("""
    import os, signal, sys
    import lgi_gpu.io.export

    def dying_write(stream, arrays):
        stream.write(b"half of a result " * 4096)
        stream.flush()
        os.kill(os.getpid(), signal.SIGKILL)

    lgi_gpu.io.export.write_npz_stream = dying_write
    from lgi_gpu.cli.main import main
    sys.exit(main(sys.argv[1:]))
""")


def test_a_write_killed_by_sigkill_leaves_a_temp_file_that_the_next_write_removes(small_index, index_path, tmp_path,
                                                                                   run_lgi):
    take = _take(small_index, tmp_path)
    out = tmp_path / "result.npz"
    out.write_bytes(b"the previous result")
    argv = ["solve", "--index", str(index_path), "--markers", str(take), "--out", str(out), "--quiet"]
    killed = subprocess.run([sys.executable, "-c", _DYING_SOLVE, *argv], capture_output=True, text=True, timeout=300)
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    stale = [p for p in tmp_path.iterdir() if p.name.startswith(".result.npz.") and p.name.endswith(".tmp")]
    assert len(stale) == 1 and stale[0].stat().st_size > 0
    assert out.read_bytes() == b"the previous result"
    code, _, err = run_lgi(argv)
    assert code == 0, err
    assert not stale[0].exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.npz", "take.npz"]
    with np.load(out, allow_pickle=False) as result:
        assert result["vertices"].shape[0] == 8


def test_a_temp_file_of_a_live_writer_is_left_alone(tmp_path):
    """Only temp files whose writer is gone are removed: a concurrent write to the same path keeps its own."""
    from lgi_gpu.io.atomic import _HOST, atomic_open

    target = tmp_path / "out.bin"
    live = tmp_path / f".out.bin.{_HOST}-{os.getppid()}.abcdefgh.tmp"  # the parent of this process: alive
    live.write_bytes(b"in flight")
    other_target = tmp_path / f".other.bin.{_HOST}-999999999.abcdefgh.tmp"
    other_target.write_bytes(b"not ours to judge")
    with atomic_open(target) as stream:
        stream.write(b"new")
    assert live.exists() and other_target.exists() and target.read_bytes() == b"new"


def test_stale_temp_files_of_older_releases_and_other_hosts(tmp_path):
    """mkstemp names without host and pid (older releases) go once untouched for an hour; another host's
    temp files are never judged from here (its processes cannot be seen)."""
    from lgi_gpu.io.atomic import atomic_open

    target = tmp_path / "out.bin"
    old = tmp_path / ".out.bin.k2j4_x9q.tmp"
    old.write_bytes(b"killed long ago")
    os.utime(old, (0, 0))
    young = tmp_path / ".out.bin.a1b2c3d4.tmp"
    young.write_bytes(b"maybe in flight")
    elsewhere = tmp_path / ".out.bin.another_host-1.abcdefgh.tmp"
    elsewhere.write_bytes(b"another machine's")
    with atomic_open(target) as stream:
        stream.write(b"new")
    assert not old.exists() and young.exists() and elsewhere.exists()


# -------------------------------------------------------------------------------------------- demo

def _demo_must_not_build(monkeypatch):
    import lgi_gpu.datasets.ict

    def refuse(*args, **kwargs):
        raise AssertionError("the demo started building: the bad option was not refused first")

    monkeypatch.setattr(lgi_gpu.datasets.ict, "default_dataset", refuse)


@pytest.mark.parametrize("argv, needles", [
    (["--frames", "-5"], ["--frames", ">= 1"]),
    (["--frames", "0"], ["--frames", ">= 1"]),
    (["--frames", "99999"], ["--frames 99999", "frames"]),
    (["--take", "NOPE"], ["--take 'NOPE'", "S07-001"]),
], ids=["frames-negative", "frames-zero", "frames-beyond-the-take", "unknown-take"])
def test_demo_refuses_bad_options_before_any_work(tmp_path, run_lgi, monkeypatch, argv, needles):
    _demo_must_not_build(monkeypatch)
    out = tmp_path / "demo"
    _refused(run_lgi, ["demo", "--out", out, "--quiet", *argv], *needles)
    assert not out.exists()


# ---------------------------------------------------------------------------------------- numbers

@pytest.mark.parametrize("argv, needles", [
    (["verify", "--index", "{index}", "--threshold-mm", "nan"], ["--threshold-mm", "finite"]),
    (["verify", "--index", "{index}", "--threshold-mm", "-1"], ["--threshold-mm", "> 0"]),
    (["solve", "--index", "{index}", "--markers", "{take}", "--obj-every", "-3"], ["--obj-every", ">= 1"]),
    (["solve", "--index", "{index}", "--markers", "{take}", "--fps", "nan"], ["--fps", "finite"]),
    (["solve", "--index", "{index}", "--markers", "{take}", "--fps", "-5"], ["--fps", "> 0"]),
    (["solve", "--index", "{index}", "--markers", "{take}", "--temporal-weight", "inf"], ["--temporal-weight"]),
    (["solve", "--index", "{index}", "--markers", "{take}", "--motion-scale", "0"], ["--motion-scale", "> 0"]),
    (["solve-set", "--index", "{index}", "--markers", "{take}", "--obj-every", "0"], ["--obj-every"]),
], ids=["threshold-nan", "threshold-negative", "obj-every-negative", "fps-nan", "fps-negative", "temporal-inf",
        "motion-scale-zero", "solve-set-obj-every"])
def test_numbers_that_mean_nothing_are_refused(small_index, index_path, tmp_path, run_lgi, monkeypatch, argv, needles):
    take = _take(small_index, tmp_path)
    _solve_must_not_run(monkeypatch)
    argv = [a.format(index=index_path, take=take) for a in argv]
    _refused(run_lgi, [*argv, "--out", tmp_path / "r.npz"] if argv[0] != "verify" else argv, *needles)
    assert not (tmp_path / "r.npz").exists()


# ----------------------------------------------------------------------------------------- dataset

def test_a_dataset_whose_shapes_all_equal_the_neutral_is_warned(factories, small_layout, tmp_path, run_lgi):
    from lgi_gpu.datasets.layouts import save_layout
    from lgi_gpu.datasets.obj_folder import write_obj

    neutral, faces, uv, face_uv = factories.grid_mesh()
    folder = tmp_path / "dataset"
    write_obj(folder / "neutral.obj", neutral, faces, uv=uv, face_uv=face_uv)
    for k in range(3):
        write_obj(folder / f"still_{k}.obj", neutral, faces, uv=uv, face_uv=face_uv)
    save_layout(small_layout, tmp_path / "layout.json")
    code, _, err = run_lgi(["build", "--dataset", folder, "--layout", tmp_path / "layout.json", "--out",
                            tmp_path / "index.npz", "--workers", "1", "--quiet"])
    assert "does not move these bundles" in err and "every one of its 3 shapes" in err
    assert code == 0, err


def _grid_obj_dataset(factories, folder: Path, shapes) -> Path:
    from lgi_gpu.datasets.obj_folder import write_obj

    neutral, faces, uv, face_uv = factories.grid_mesh()
    write_obj(folder / "neutral.obj", neutral, faces, uv=uv, face_uv=face_uv)
    for k, shape in enumerate(shapes):
        write_obj(folder / f"shape_{k}.obj", neutral + shape, faces, uv=uv, face_uv=face_uv)
    return folder


def test_opencl_weights_without_the_linker_are_one_line_not_an_abort(factories, small_layout, tmp_path, run_lgi,
                                                                      monkeypatch):
    """PoCL aborts the process at its first kernel launch when binutils' ld is missing (a fresh machine):
    ``--weights opencl`` is refused with one line instead, and the rasteriser tests skip, naming binutils."""
    import shutil

    from lgi_gpu.datasets.layouts import save_layout
    from lgi_gpu.stitching import nn_weights

    ok, device = nn_weights.platform_available("opencl")
    if not ok or "pthread" not in device.lower() and "cpu" not in device.lower():
        pytest.skip(f"the OpenCL device here is not PoCL's CPU device: {device}")
    real_which = shutil.which
    monkeypatch.setattr(shutil, "which", lambda name, *a, **k: None if name == "ld" else real_which(name, *a, **k))
    ok, why = nn_weights.platform_available("opencl")
    assert not ok and "binutils" in why
    neutral = factories.grid_mesh()[0]
    folder = _grid_obj_dataset(factories, tmp_path / "dataset", factories.smooth_shapes(neutral, 6, seed=1))
    save_layout(small_layout, tmp_path / "layout.json")
    _refused(run_lgi, ["build", "--dataset", folder, "--layout", tmp_path / "layout.json", "--out",
                       tmp_path / "index.npz", "--weights", "opencl", "--workers", "1", "--quiet"],
              "opencl", "not available", "binutils")
    assert not (tmp_path / "index.npz").exists()


def test_a_dataset_that_moves_only_some_bundles_names_the_still_ones(factories, small_layout, capsys):
    from lgi_gpu.cli.common import warn_static_bundles
    from lgi_gpu.core.model import Dataset

    neutral, faces, uv, face_uv = factories.grid_mesh()
    shapes = np.zeros((2,) + neutral.shape)
    moved = small_layout.triangles[0, 0]
    shapes[0, moved] = [0.0, 0.0, 0.5]
    dataset = Dataset(neutral, faces, uv, face_uv, shapes, ("a", "b"))
    static = warn_static_bundles(dataset, small_layout)
    assert static.sum() == small_layout.n_bundles - 1 and not static[0]
    err = capsys.readouterr().err
    assert f"({small_layout.n_bundles - 1} of {small_layout.n_bundles})" in err and small_layout.names[1] in err


# --------------------------------------------------------------------------------------- interrupts

_SLOW_SOLVE = textwrap.dedent("""
    import functools, sys, time
    import lgi_gpu.core.pipeline

    @functools.wraps(lgi_gpu.core.pipeline.solve)  # its signature: the command line reads its defaults from it
    def slow_solve(*args, **kwargs):
        print("solving", flush=True)
        time.sleep(120)

    lgi_gpu.core.pipeline.solve = slow_solve
    from lgi_gpu.cli.main import main
    sys.exit(main(sys.argv[1:]))
""")


def test_ctrl_c_in_lgi_solve_exits_130_with_one_line(small_index, index_path, tmp_path):
    take = _take(small_index, tmp_path)
    process = subprocess.Popen([sys.executable, "-c", _SLOW_SOLVE, "solve", "--index", str(index_path), "--markers",
                                str(take), "--out", str(tmp_path / "r.npz"), "--quiet"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        for line in process.stdout:
            if line.strip() == "solving":
                break
        process.send_signal(signal.SIGINT)
        _, err = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "lgi solve: interrupted" in lines[0]
    assert not (tmp_path / "r.npz").exists()


# -------------------------------------------------------------------------------------------- help

def test_help_lists_every_command_with_one_line_each(run_lgi):
    code, out, _ = run_lgi(["--help"])
    assert code == 0
    assert "``" not in out
    parser = build_parser()
    commands = next(a for a in parser._actions if isinstance(a, type(parser._subparsers._group_actions[0])))
    names = list(commands.choices)
    assert len(names) >= 13
    lines = out.splitlines()
    for name in names:
        rows = [line for line in lines if line.split()[:1] == [name]]
        assert len(rows) == 1, (name, out)
        assert len(rows[0].split()) > 2  # the name and a description on the same line
        following = lines[lines.index(rows[0]) + 1] if lines.index(rows[0]) + 1 < len(lines) else ""
        assert following.split()[:1] in ([], *[[n] for n in names]), (name, following)  # no wrapped remainder


# ---------------------------------------------------------------------------------------- progress

def test_verify_shows_a_progress_bar_from_the_start(index_path, small_index, run_lgi):
    code, out, err = run_lgi(["verify", "--index", index_path])
    assert code == 0, err
    assert out.splitlines()[0].startswith("verifying 24 shapes")
    assert "verifying" in err and "0/24" in err


def test_demo_step_3_shows_a_progress_bar_from_the_start(small_dataset, small_layout, small_index, tmp_path, run_lgi,
                                                         monkeypatch):
    """The demo's verification (step 3) draws its bar before the first shape is solved; the build and the
    held-out take are stood in for by the small grid case (the real ones take minutes)."""
    import lgi_gpu.cli.main
    import lgi_gpu.core.pipeline

    monkeypatch.setattr(lgi_gpu.cli.main, "default_dataset", lambda *a, **k: small_dataset)
    monkeypatch.setattr(lgi_gpu.cli.main, "default_layout", lambda *a, **k: small_layout)
    monkeypatch.setattr(lgi_gpu.cli.main, "build_index", lambda *a, **k: small_index)

    def stop(*args, **kwargs):  # step 4 would drive the ICT actor: the test ends here, as Ctrl-C would
        raise KeyboardInterrupt

    monkeypatch.setattr(lgi_gpu.cli.main, "ActorFace", stop)
    code, out, err = run_lgi(["demo", "--out", tmp_path / "demo", "--frames", "10"])
    assert code == 130
    assert "3/4 verification" in out and "verifying" in err and "0/24" in err


def test_readme_says_how_long_the_install_takes():
    head = README.read_text().split("\n## ")[0]
    assert "pip -q" in head and "prints nothing" in head and "about 2 minutes" in head


def test_an_npz_output_under_another_name_is_written_with_a_warning(small_index, index_path, tmp_path, run_lgi):
    # `--out take.obj` still gets the NPZ result (numpy reads it by its bytes), and stderr says so.
    take = _take(small_index, tmp_path)
    out = tmp_path / "take.obj"
    code, _, err = run_lgi(["solve", "--index", index_path, "--markers", take, "--out", out, "--quiet"])
    assert code == 0, err
    warning = [line for line in err.splitlines() if "warning" in line and "take.obj" in line]
    assert len(warning) == 1 and "NPZ archive" in warning[0] and "name it .npz" in warning[0], err
    assert "--obj-dir" in warning[0]
    with np.load(out, allow_pickle=False) as result:
        assert np.all(np.isfinite(result["vertices"]))
    code, _, err = run_lgi(["solve", "--index", index_path, "--markers", take, "--out", tmp_path / "R.NPZ",
                            "--quiet"])
    assert code == 0 and "NPZ archive" not in err, err
