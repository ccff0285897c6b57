"""Index files: round trip without pickle, and refusal of wrong, stale or truncated files."""

from __future__ import annotations

import pickle
import zipfile
from dataclasses import fields

import numpy as np
import pytest

from lgi_gpu.core.index import FORMAT_VERSION, IndexFileError, LgiIndex, load_index, save_index
from lgi_gpu.core.pipeline import SolveParams  # noqa: E402

PAPER = SolveParams(method="paper")  # the paper's solve, whose internals these tests check


def test_round_trip_is_exact(small_index, tmp_path):
    path = save_index(small_index, tmp_path / "index.npz")
    loaded = load_index(path)
    for f in fields(LgiIndex):
        if f.name.startswith("_"):
            continue
        a, b = getattr(small_index, f.name), getattr(loaded, f.name)
        if isinstance(a, np.ndarray):
            assert a.shape == b.shape and np.array_equal(a, b), f.name
        else:
            assert a == b, f.name
    # Plain arrays only: the file opens without pickle.
    with np.load(path, allow_pickle=False) as data:
        assert int(data["format_version"]) == FORMAT_VERSION
    assert not list(tmp_path.glob("*.tmp"))


def test_solve_from_a_loaded_index_matches(small_index, tmp_path):
    from lgi_gpu.core.pipeline import solve

    loaded = load_index(save_index(small_index, tmp_path / "i.npz"))
    markers = small_index.bundle_points[[2, 5, 9]]
    np.testing.assert_array_equal(solve(loaded, markers, params=PAPER).vertices,
                                  solve(small_index, markers, params=PAPER).vertices)
    np.testing.assert_array_equal(solve(loaded, markers).vertices, solve(small_index, markers).vertices)


def test_truncated_file_is_refused(small_index, tmp_path):
    path = save_index(small_index, tmp_path / "index.npz")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(IndexFileError, match="truncated or corrupt"):
        load_index(path)


def test_a_corrupt_member_is_refused(small_index, tmp_path):
    """A flipped byte inside the largest array (read on a worker thread) is caught by its CRC."""
    import zipfile

    path = save_index(small_index, tmp_path / "index.npz")
    with zipfile.ZipFile(path) as archive:
        member = max(archive.infolist(), key=lambda info: info.compress_size)
    data = bytearray(path.read_bytes())
    data[member.header_offset + 30 + len(member.filename) + member.compress_size // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(IndexFileError, match=f"truncated or corrupt .*{member.filename}"):
        load_index(path)


def test_not_an_index_and_missing_file(tmp_path):
    other = tmp_path / "other.npz"
    np.savez(other, x=np.zeros(3))
    with pytest.raises(IndexFileError, match="not an lgi_gpu index"):
        load_index(other)
    with pytest.raises(IndexFileError, match="does not exist"):
        load_index(tmp_path / "nope.npz")
    # Not a zip at all: text, a .npy array (np.load would hand back an array) and a pickle (np.load's own
    # refusal would suggest loading it unsafely) are each called what they are not, with what to do.
    text = tmp_path / "text.npz"
    text.write_text("hello")
    array = tmp_path / "array.npz"
    with open(array, "wb") as stream:
        np.save(stream, np.zeros(3))
    pickled = tmp_path / "pickled.npz"
    pickled.write_bytes(pickle.dumps({"neutral": [0.0]}))
    for path in (text, array, pickled):
        with pytest.raises(IndexFileError, match=r"not an lgi_gpu index file \(not an NPZ archive\): build one"):
            load_index(path)


def test_other_format_version_is_refused(small_index, tmp_path):
    path = save_index(small_index, tmp_path / "index.npz")
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    arrays["format_version"] = np.array(FORMAT_VERSION + 1)
    np.savez(path, **arrays)
    with pytest.raises(IndexFileError, match="format version"):
        load_index(path)


def test_stale_index_is_refused(small_index, small_dataset, small_layout, factories, tmp_path):
    path = save_index(small_index, tmp_path / "index.npz")
    load_index(path, dataset_fingerprint=small_dataset.fingerprint(), layout_fingerprint=small_layout.fingerprint())
    changed = factories.grid_dataset(seed=1)
    with pytest.raises(IndexFileError, match="stale"):
        load_index(path, dataset_fingerprint=changed.fingerprint())
    with pytest.raises(IndexFileError, match="stale"):
        load_index(path, layout_fingerprint=factories.grid_layout(step=3).fingerprint())


def test_missing_member_is_refused(small_index, tmp_path):
    path = save_index(small_index, tmp_path / "index.npz")
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files if k != "simplex_shapes"}
    np.savez(path, **arrays)
    with pytest.raises(IndexFileError, match="simplex_shapes"):
        load_index(path)
    assert zipfile.is_zipfile(path)


def test_loaded_index_reweights_missing_markers_identically(small_index, tmp_path):
    from lgi_gpu.core.pipeline import solve

    loaded = load_index(save_index(small_index, tmp_path / "i.npz"))
    markers = small_index.bundle_points[[2, 5, 9]].copy()
    markers[0, 3] = np.nan
    markers[2, [1, 4]] = np.nan
    np.testing.assert_array_equal(solve(loaded, markers, params=PAPER).vertices,
                                  solve(small_index, markers, params=PAPER).vertices)
    np.testing.assert_array_equal(solve(loaded, markers).vertices, solve(small_index, markers).vertices)


def test_a_version_2_index_reads_as_having_no_marker_offsets(small_index, tmp_path):
    """Format 2 had no bundle offsets (every marker on the surface): it still loads, with zero offsets."""
    path = save_index(small_index, tmp_path / "index.npz")
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files if k != "bundle_offsets"}
    arrays["format_version"] = np.array(2)
    np.savez(path, **arrays)
    loaded = load_index(path)
    assert loaded.bundle_offsets.shape == (small_index.n_bundles, 3) and not loaded.bundle_offsets.any()
