"""corrupt_markers statistics, bundle positions, marker file round trips and errors, and the one reader:
every command reads a marker file the same way (formats, units, label mapping, refusals)."""

import json
from types import SimpleNamespace

import numpy as np
import pytest

from lgi_gpu.batch import runner as batch
from lgi_gpu.capture.takes import read_take, read_take_for_index, write_trc
from lgi_gpu.cli.capture_support import read_take_for_solve
from lgi_gpu.cli.main import build_parser
from lgi_gpu.core.index import save_index
from lgi_gpu.core.model import BundleLayout
from lgi_gpu.io.markers import bundle_positions, corrupt_markers, write_markers


def test_bundle_positions_are_the_layout_points():
    layout = BundleLayout(("a", "b"), np.array([[0, 1, 2], [1, 2, 3]]),
                          np.array([[1.0, 0.0, 0.0], [0.25, 0.25, 0.5]]))
    vertices = np.arange(2 * 4 * 3, dtype=float).reshape(2, 4, 3)
    got = bundle_positions(layout, vertices)
    assert got.shape == (2, 2, 3)
    np.testing.assert_allclose(got[1, 0], vertices[1, 0])
    np.testing.assert_allclose(got[0, 1], 0.25 * vertices[0, 1] + 0.25 * vertices[0, 2] + 0.5 * vertices[0, 3])


def test_noise_has_the_requested_std_per_axis():
    clean = np.zeros((2000, 50, 3))
    noisy = corrupt_markers(clean, noise_mm=0.5, depth_noise_mm=1.0, depth_axis=2, missing_fraction=0.0,
                            seed=1, units_per_mm=0.1)
    std = np.std(noisy.reshape(-1, 3), axis=0)
    np.testing.assert_allclose(std, [0.05, 0.05, 0.1], rtol=0.02)
    assert abs(np.mean(noisy)) < 1e-3
    # another depth axis, and units of millimetres
    noisy = corrupt_markers(clean, noise_mm=0.5, depth_noise_mm=2.0, depth_axis=0, missing_fraction=0.0,
                            seed=1, units_per_mm=1.0)
    np.testing.assert_allclose(np.std(noisy.reshape(-1, 3), axis=0), [2.0, 0.5, 0.5], rtol=0.02)


def test_missing_fraction_is_exact_and_comes_in_runs():
    clean = np.ones((1000, 40, 3))
    noisy = corrupt_markers(clean, missing_fraction=0.05, mean_gap_frames=15, seed=2)
    missing = np.isnan(noisy)
    assert np.array_equal(missing[..., 0], missing[..., 1]) and np.array_equal(missing[..., 0], missing[..., 2])
    missing = missing[..., 0]
    assert missing.sum() == round(0.05 * 1000 * 40)
    # runs: count the starts of gaps per marker; the mean gap length must be well above one frame
    starts = missing & ~np.vstack([np.zeros((1, 40), bool), missing[:-1]])
    mean_run = missing.sum() / starts.sum()
    assert 8 < mean_run < 30
    # present samples are the clean ones plus noise (noise std 0.05 and 0.1 units here)
    assert np.nanmax(np.abs(noisy - 1.0)) < 1.0


def test_corruption_is_seeded_and_keeps_nans():
    clean = np.random.default_rng(0).normal(size=(100, 10, 3))
    clean[5, 3] = np.nan
    a = corrupt_markers(clean, seed=7)
    b = corrupt_markers(clean, seed=7)
    c = corrupt_markers(clean, seed=8)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(np.nan_to_num(a), np.nan_to_num(c))
    assert np.all(np.isnan(a[5, 3]))


def test_corrupt_rejects_bad_input():
    with pytest.raises(ValueError, match="clean markers"):
        corrupt_markers(np.zeros((10, 3)))
    with pytest.raises(ValueError, match="missing_fraction"):
        corrupt_markers(np.zeros((10, 3, 3)), missing_fraction=1.5)


# ----------------------------------------------------------------------------------- file round trips

def read_markers(path):
    """A marker file's markers and names as written: the reader with the file's own labels."""
    take = read_take(path)
    return take.markers, take.bundle_names


@pytest.mark.parametrize("suffix", [".npz", ".csv"])
def test_round_trip(tmp_path, suffix):
    rng = np.random.default_rng(0)
    markers = rng.normal(size=(7, 4, 3))
    markers[2, 1] = np.nan
    names = ("brow_L", "brow_R", "chin", "nose.tip")
    path = tmp_path / f"take{suffix}"
    write_markers(path, markers, names)
    got, got_names = read_markers(path)
    assert got_names == names
    np.testing.assert_array_equal(got, markers)  # exact, NaN in the same places
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temporary left behind


def test_csv_reads_empty_and_nan_as_missing(tmp_path):
    path = tmp_path / "hand.csv"
    path.write_text("frame,a_x,a_y,a_z,b_x,b_y,b_z\n0,1,2,3,,,\n1,nan,5,6,7,8,9\n")
    markers, names = read_markers(path)
    assert names == ("a", "b")
    assert np.all(np.isnan(markers[0, 1])) and np.all(np.isnan(markers[1, 0]))  # partial -> whole marker
    np.testing.assert_array_equal(markers[1, 1], [7, 8, 9])


def test_csv_columns_in_any_axis_order_and_a_units_line(tmp_path):
    path = tmp_path / "hand.csv"
    path.write_text("# units: mm\nframe,a_x,a_z,a_y\n0,10,30,20\n")
    markers, names = read_markers(path)
    assert names == ("a",)
    np.testing.assert_allclose(markers[0, 0], [1.0, 2.0, 3.0])  # mm read into the dataset's cm


@pytest.mark.parametrize("text, match", [
    ("", "empty"),
    ("time,a_x,a_y,a_z\n0,1,2,3\n", "bad header"),
    ("frame,a_x,a_y\n0,1,2\n", "lack an x, y or z column"),
    ("frame,a_x,a_y,a_w\n0,1,2,3\n", "bad header column 'a_w'"),
    ("frame,a_x,a_y,a_z\n0,1,2\n", "line 2: 3 fields, the header has 4"),
    ("frame,a_x,a_y,a_z\n0,1,two,3\n", "'two' is not a number"),
    ("frame,a_x,a_y,a_z,a_x\n0,1,2,3,4\n", "repeats label 'a'"),
])
def test_bad_csv_names_the_file(tmp_path, text, match):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ValueError, match=match) as info:
        read_markers(path)
    assert "bad.csv" in str(info.value)


def test_bad_npz_names_the_file(tmp_path):
    path = tmp_path / "bad.npz"
    np.savez(path, markers=np.zeros((3, 2, 2)), names=np.array(["a", "b"]))
    with pytest.raises(ValueError, match=r"bad\.npz.*\(F, J, 3\)"):
        read_markers(path)
    np.savez(path, markers=np.zeros((3, 2, 3)), names=np.array(["a"]))
    with pytest.raises(ValueError, match=r"bad\.npz: 1 names for 2 markers"):
        read_markers(path)
    np.savez(path, points=np.zeros((3, 2, 3)))
    with pytest.raises(ValueError, match=r"bad\.npz.*'markers' and 'names'"):
        read_markers(path)
    for fps in (np.array([]), np.array(["fast"])):
        np.savez(path, markers=np.zeros((3, 2, 3)), names=np.array(["a", "b"]), fps=fps)
        with pytest.raises(ValueError, match=r"bad\.npz: not a readable marker NPZ"):
            read_markers(path)
    np.savez(path, markers=np.zeros((3, 2, 3)), names=np.array(["a", "b"]), units=np.array("inch"))
    with pytest.raises(ValueError, match=r"bad\.npz: units: unknown length unit 'inch'"):
        read_markers(path)
    path.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match=r"bad\.npz: not a markers file"):
        read_markers(path)


def test_infinite_samples_name_the_first_and_say_to_write_nan(tmp_path):
    path = tmp_path / "take.npz"
    markers = np.zeros((4, 2, 3))
    markers[2, 1, 0] = np.inf
    markers[3, 0, 2] = -np.inf
    np.savez(path, markers=markers, names=np.array(["a", "b"]))
    with pytest.raises(ValueError, match=r"take\.npz: 2 marker samples hold infinite coordinates "
                                         r"\(first: frame 2, marker 'b'\); write them as NaN"):
        read_take(path)


def test_write_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError, match=r"x\.csv.*2 names for 3 markers"):
        write_markers(tmp_path / "x.csv", np.zeros((2, 3, 3)), ["a", "b"])
    with pytest.raises(ValueError, match=r"x\.csv.*\(F, J, 3\)"):
        write_markers(tmp_path / "x.csv", np.zeros((2, 3)), ["a", "b"])
    with pytest.raises(ValueError, match="cannot be written to CSV"):
        write_markers(tmp_path / "x.csv", np.zeros((1, 1, 3)), ["a,b"])
    with pytest.raises(ValueError, match=r"x\.txt.*unknown marker file format"):
        write_markers(tmp_path / "x.txt", np.zeros((1, 1, 3)), ["a"])
    with pytest.raises(ValueError, match="no such marker file"):
        read_markers(tmp_path / "missing.npz")
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------- one reader, every command

def _names(index):
    return [str(n) for n in index.bundle_names]


def _clean(index, frames: int = 8) -> np.ndarray:
    """The markers of the index's own shapes 1..frames (inside its clouds), NaN gaps in two samples."""
    markers = np.array(index.bundle_points[1:frames + 1], dtype=np.float64)
    markers[2, 1] = np.nan
    markers[5, 4] = np.nan
    return markers


def _write_c3d(path, markers_mm, labels, fps=60.0):
    ezc3d = pytest.importorskip("ezc3d")
    c3d = ezc3d.c3d()
    c3d["parameters"]["POINT"]["RATE"]["value"] = [fps]
    c3d["parameters"]["POINT"]["LABELS"]["value"] = tuple(labels)
    c3d["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    points = np.ones((4, markers_mm.shape[1], markers_mm.shape[0]))
    points[:3] = markers_mm.transpose(2, 1, 0)
    c3d["data"]["points"] = points
    c3d.write(str(path))


def _take_file(index, folder, fmt: str):
    """The same take in format ``fmt``; (path, extra options, what the file states, atol of the units).

    CSV and NPZ are written in the dataset's units (exact); TRC and C3D in mm with the labels in
    reverse order under another name, mapped by a mapping file (C3D stores float32: 1e-5 cm).
    """
    markers = _clean(index)
    names = _names(index)
    if fmt in ("npz", "csv"):
        path = folder / f"take.{fmt}"
        write_markers(path, markers, names)
        return path, [], 0.0
    labels = [f"Actor:L{k}" for k in range(len(names))][::-1]
    mapping = folder / "mapping.json"
    mapping.write_text(json.dumps({f"L{k}": name for k, name in enumerate(names)}))
    reordered = 10.0 * markers[:, ::-1]  # cm -> mm, in the labels' order
    path = folder / f"take.{fmt}"
    if fmt == "trc":
        write_trc(path, reordered, labels, fps=60.0, units="mm")
        return path, ["--mapping", mapping], 1e-12
    _write_c3d(path, np.nan_to_num(reordered), labels)  # C3D: a missing point is (0, 0, 0)
    return path, ["--mapping", mapping], 1e-5


@pytest.fixture(scope="module")
def index_path(small_index, tmp_path_factory):
    return save_index(small_index, tmp_path_factory.mktemp("index") / "index.npz")


@pytest.mark.parametrize("fmt", ["npz", "csv", "trc", "c3d"])
def test_solve_and_batch_read_a_file_into_the_same_markers(small_index, index_path, tmp_path, fmt):
    """Through each command's own parser and reading function: identical arrays, and the take's truth
    within the float precision of the file's units."""
    path, extra, atol = _take_file(small_index, tmp_path, fmt)
    parser = build_parser()
    solve_args = parser.parse_args([str(a) for a in ["solve", "--index", index_path, "--markers", path, *extra]])
    batch_args = parser.parse_args([str(a) for a in ["batch", "--index", index_path, "--out-dir", tmp_path / "out",
                                                     path, *extra]])
    solved = read_take_for_solve(small_index, solve_args, log=lambda line: None).markers
    batched = batch.read_batch_take(small_index, batch_args.takes[0], mapping=batch_args.mapping,
                                    units=batch_args.units).markers
    np.testing.assert_array_equal(batched, solved)
    truth = _clean(small_index)
    np.testing.assert_array_equal(np.isnan(solved), np.isnan(truth))
    np.testing.assert_allclose(solved, truth, rtol=0, atol=atol)


def test_units_given_to_batch_are_read_as_solve_reads_them(small_index, tmp_path):
    """A CSV in mm (it cannot say so): --units mm scales it by 0.1 through both commands; without, the
    spread check refuses it the same way through both."""
    path = tmp_path / "take_mm.csv"
    write_markers(path, 10.0 * _clean(small_index), _names(small_index))
    args = SimpleNamespace(markers=path, mapping=None, units="mm", fps=None)
    solved = read_take_for_solve(small_index, args, log=lambda line: None).markers
    np.testing.assert_array_equal(batch.read_batch_take(small_index, path, units="mm").markers, solved)
    np.testing.assert_allclose(solved, _clean(small_index), rtol=1e-15, atol=0)  # x * 10 * 0.1
    errors = []
    for read in (lambda: read_take_for_solve(small_index, SimpleNamespace(**{**vars(args), "units": None}),
                                             log=lambda line: None),
                 lambda: batch.read_batch_take(small_index, path)):
        with pytest.raises(ValueError, match="are the units wrong") as info:
            read()
        errors.append(str(info.value))
    assert errors[0] == errors[1] and str(path) in errors[0]


def test_render_and_preview_read_through_the_same_reader():
    """Every command that reads a take against an index calls read_take_for_index (no second reader)."""
    import inspect

    from lgi_gpu.cli import render
    from lgi_gpu.cli.capture_support import read_take_for_view
    from lgi_gpu.viz import preview

    calls = {render.cmd_render: "read_take_for_view(", read_take_for_view: "read_take_for_solve(",
             preview.session_from_args: "read_take_for_index(", batch.read_batch_take: "read_take_for_index(",
             read_take_for_solve: "read_take_for_index("}
    for function, reader in calls.items():
        assert reader in inspect.getsource(function), function.__qualname__


BAD_FILES = {
    "empty.npz": b"",
    "noise.npz": b"\x00\x01 random bytes, not a zip",
    "header.csv": b"time,a_x,a_y,a_z\n0,1,2,3\n",
    "field.csv": b"frame,a_x,a_y,a_z\n0,1,two,3\n",
    "take.trc": b"not a trc\n1\n2\n3\n4\n",
    "take.txt": b"frame,a_x,a_y,a_z\n",
}


def _one_error_line(run_lgi, argv):
    code, _, err = run_lgi(argv)
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if "error:" in line]
    assert len(lines) == 1, err
    return code, lines[0]


@pytest.mark.parametrize("name", sorted(BAD_FILES))
@pytest.mark.parametrize("command", ["solve", "solve-set", "layout-from-take"])
def test_a_bad_marker_file_is_one_line_naming_it_and_exit_2(small_index, index_path, tmp_path, run_lgi, name,
                                                             command):
    path = tmp_path / name
    path.write_bytes(BAD_FILES[name])
    if command == "layout-from-take":
        argv = [command, "--take", path, "--out", tmp_path / "layout.json"]
    else:
        argv = [command, "--index", index_path, "--markers", path, "--out", tmp_path / "r.npz", "--quiet"]
    code, line = _one_error_line(run_lgi, argv)
    assert code == 2 and str(path) in line, line
    # batch reports the take with the same reason (its other takes go on): the same reader's message
    with pytest.raises(ValueError) as info:
        batch.read_batch_take(small_index, path)
    assert " ".join(str(info.value).split()) in line
    assert not (tmp_path / "r.npz").exists() and not (tmp_path / "layout.json").exists()


def test_a_missing_marker_file_is_one_line_naming_it(index_path, tmp_path, run_lgi):
    path = tmp_path / "nowhere.csv"
    code, line = _one_error_line(run_lgi, ["solve", "--index", index_path, "--markers", path, "--out",
                                           tmp_path / "r.npz"])
    assert code == 2 and str(path) in line and "no such marker file" in line


def test_read_take_for_index_orders_by_the_index_and_refuses_other_bundles(small_index, tmp_path):
    markers, names = _clean(small_index), _names(small_index)
    path = tmp_path / "shuffled.npz"
    order = np.random.default_rng(1).permutation(len(names))
    write_markers(path, markers[:, order], [names[k] for k in order])
    np.testing.assert_array_equal(read_take_for_index(small_index, path).markers, markers)
    write_markers(path, markers, names[:-1] + ["stranger"])
    with pytest.raises(ValueError, match=r"shuffled\.npz: 1 labels are neither bundles of the index.*stranger"):
        read_take_for_index(small_index, path)
