"""corrupt_markers statistics, bundle positions, and marker file round trips and errors."""

import numpy as np
import pytest

from lgi_gpu.markers import bundle_positions, corrupt_markers, read_markers, write_markers
from lgi_gpu.model import BundleLayout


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


@pytest.mark.parametrize("text, match", [
    ("", "empty"),
    ("time,a_x,a_y,a_z\n0,1,2,3\n", "bad header"),
    ("frame,a_x,a_y\n0,1,2\n", "bad header"),
    ("frame,a_x,a_z,a_y\n0,1,2,3\n", "bad header columns"),
    ("frame,a_x,a_y,a_z\n0,1,2\n", "line 2 has 3 fields"),
    ("frame,a_x,a_y,a_z\n0,1,two,3\n", "'two' is not a number"),
    ("frame,a_x,a_y,a_z\nzero,1,2,3\n", "not an integer"),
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
    np.savez(path, points=np.zeros((3, 2, 3)))
    with pytest.raises(ValueError, match=r"bad\.npz.*'markers' and 'names'"):
        read_markers(path)
    path.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match=r"bad\.npz"):
        read_markers(path)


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
