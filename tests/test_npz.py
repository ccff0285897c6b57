"""lgi_gpu.io.npz: archives np.load reads back exactly, floats stored, integers deflated."""

from __future__ import annotations

import io
import zipfile

import numpy as np
import pytest

from lgi_gpu.io.npz import write_npz_stream


def test_round_trip_and_member_methods():
    rng = np.random.default_rng(3)
    arrays = {"vertices": rng.normal(size=(5, 40, 3)).astype(np.float32), "ids": np.repeat(np.arange(50), 20),
              "present": rng.random((5, 7)) > 0.5, "name": np.array("take"), "empty": np.zeros((0, 3))}
    stream = io.BytesIO()
    write_npz_stream(stream, arrays)
    stream.seek(0)
    with np.load(stream, allow_pickle=False) as back:
        assert sorted(back.files) == sorted(arrays)
        for key, value in arrays.items():
            assert back[key].dtype == value.dtype and np.array_equal(back[key], value), key
    methods = {i.filename: i.compress_type for i in zipfile.ZipFile(stream).infolist()}
    assert methods["vertices.npy"] == methods["empty.npy"] == zipfile.ZIP_STORED
    assert methods["ids.npy"] == methods["present.npy"] == zipfile.ZIP_DEFLATED
    # The repetitive ids deflate: the archive is smaller than the raw ids alone.
    assert zipfile.ZipFile(stream).getinfo("ids.npy").compress_size < arrays["ids"].nbytes / 4


def test_object_arrays_are_refused_by_name():
    with pytest.raises(ValueError, match="'labels'"):
        write_npz_stream(io.BytesIO(), {"labels": np.array([{"a": 1}], dtype=object)})


def test_write_npz_names_the_file_and_publishes_nothing_on_refusal(tmp_path):
    from lgi_gpu.io.export import write_npz

    target = tmp_path / "result.npz"
    with pytest.raises(ValueError, match=r"result\.npz.*'labels'"):
        write_npz(target, vertices=np.zeros((2, 3), np.float32), labels=np.array([None, 1], dtype=object))
    assert list(tmp_path.iterdir()) == []  # no target, no temporary file


def test_is_npz_archive_tells_an_archive_from_what_np_load_would_misread(tmp_path):
    from lgi_gpu.io.npz import is_npz_archive

    archive, empty_archive = tmp_path / "a.npz", tmp_path / "empty.npz"
    np.savez(archive, x=np.zeros(3))
    np.savez(empty_archive)
    truncated = tmp_path / "cut.npz"
    truncated.write_bytes(archive.read_bytes()[:40])   # a reader then says truncated, not "not an archive"
    array, pickled, text, nothing = (tmp_path / name for name in ("x.npz", "p.npz", "t.npz", "0.npz"))
    with open(array, "wb") as stream:
        np.save(stream, np.zeros(3))
    pickled.write_bytes(b"\x80\x04\x95" + bytes(20))   # a pickle's protocol-4 opening
    text.write_text("vertices")
    nothing.write_bytes(b"")
    assert [is_npz_archive(p) for p in (archive, empty_archive, truncated)] == [True, True, True]
    assert [is_npz_archive(p) for p in (array, pickled, text, nothing)] == [False, False, False, False]


def _with_unknown_zip_version(path):
    """The archive at ``path`` with its first member's 'version needed to extract' set to 11.9, which
    zipfile refuses with NotImplementedError (not one of the errors of a cut or garbled zip)."""
    data = bytearray(path.read_bytes())
    entry = data.find(b"PK\x01\x02")   # the first central-directory record
    data[entry + 6] = 119
    path.write_bytes(bytes(data))


def test_an_archive_zipfile_cannot_read_is_a_readers_error_naming_the_file(small_index, tmp_path):
    from lgi_gpu.capture.takes import read_take
    from lgi_gpu.core.index import IndexFileError, load_index, save_index

    take = tmp_path / "take.npz"
    np.savez(take, markers=np.zeros((2, 1, 3)), names=np.array(["a"]))
    _with_unknown_zip_version(take)
    with pytest.raises(ValueError, match=r"take\.npz: not a markers file: its NPZ archive is unreadable "
                                         r"\(NotImplementedError"):
        read_take(take, bundle_names=["a"])
    index = save_index(small_index, tmp_path / "index.npz")
    _with_unknown_zip_version(index)
    with pytest.raises(IndexFileError, match=r"index\.npz' is truncated or corrupt \(NotImplementedError"):
        load_index(index)


def test_read_error_text_is_one_line_with_the_type():
    from lgi_gpu.io.npz import read_error_text

    assert read_error_text(ValueError("Header info length (58230) is large.\nTo allow loading, adjust ...")) == \
        "ValueError: Header info length (58230) is large."
    assert read_error_text(EOFError()) == "EOFError"


def test_require_npz_archive_raises_the_readers_error_in_one_line(tmp_path):
    from lgi_gpu.io.npz import require_npz_archive

    class ReaderError(ValueError):
        pass

    (tmp_path / "text.npz").write_text("hello")
    with pytest.raises(ReaderError, match=r"text\.npz: not a thing \(not an NPZ archive\): make one"):
        require_npz_archive(tmp_path / "text.npz", "a thing", "make one", ReaderError)
    with pytest.raises(ReaderError, match=r": cannot be read: "):   # a folder cannot be opened as a file
        require_npz_archive(tmp_path, "a thing", "make one", ReaderError)
    np.savez(tmp_path / "a.npz", x=np.zeros(2))
    require_npz_archive(tmp_path / "a.npz", "a thing", "make one")
