"""Atomic writes: all or nothing, with ordinary permissions."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from lgi_gpu.io.atomic import atomic_open, publish_staged, remove_stale_temps, staged_open, temps_in_use


def test_interrupted_write_keeps_the_old_file_and_leaves_no_temp(tmp_path):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with atomic_open(target) as stream:
            stream.write(b"half of the new")
            raise RuntimeError("interrupted")
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]


def test_complete_write_replaces_with_umask_permissions(tmp_path):
    target = tmp_path / "sub" / "out.txt"
    with atomic_open(target, "w", encoding="utf-8") as stream:
        stream.write("new")
    assert target.read_text() == "new"
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~umask


def test_a_staged_file_appears_only_when_published_from_another_process(tmp_path):
    """A staged write leaves the old file in place, complete but hidden beside it; publishing it,
    here from another process than the writer, replaces the target whole and leaves no temporary."""
    import subprocess
    import sys

    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    with staged_open(target) as (stream, temp):
        stream.write(b"new contents")
    assert target.read_bytes() == b"old" and Path(temp).read_bytes() == b"new contents"
    assert Path(temp).parent == tmp_path and Path(temp).name.startswith(".out.bin.")
    subprocess.run([sys.executable, "-c", "import sys; from lgi_gpu.io.atomic import publish_staged; "
                    "publish_staged(sys.argv[1], sys.argv[2])", temp, str(target)], check=True)
    assert target.read_bytes() == b"new contents"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~umask


def test_a_failed_stage_or_publish_leaves_no_temporary(tmp_path):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with staged_open(target) as (stream, temp):
            stream.write(b"half")
            raise RuntimeError("interrupted")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]
    # A folder took the target's place between the write and its publishing: refused, nothing left.
    folder = tmp_path / "taken"
    with staged_open(folder) as (stream, temp):
        stream.write(b"whole")
    folder.mkdir()
    with pytest.raises(OSError):
        publish_staged(temp, folder)
    assert folder.is_dir() and not list(folder.iterdir())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.bin", "taken"]


def test_temps_in_use_are_those_of_running_processes(tmp_path):
    """A staged file of this process is in use; one a process that is gone left is not, and is what
    remove_stale_temps removes."""
    import subprocess
    import sys

    from lgi_gpu.io import atomic

    target = tmp_path / "out.npz"
    with staged_open(target) as (stream, live):
        stream.write(b"x")
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, check=True).stdout.strip()
    left = tmp_path / f".out.npz.{atomic._HOST}-{gone}.abc123.tmp"
    left.write_bytes(b"y")
    assert temps_in_use(target) == [Path(live)]
    assert remove_stale_temps(target) == [left] and temps_in_use(target) == [Path(live)]


def test_a_file_in_the_way_of_the_folder_is_named(small_index, tmp_path, capsys):
    """A file where a folder of the output path should be: an OSError that says so, which `lgi solve`
    prints as one line (exit status 2), and nothing written."""
    from lgi_gpu.cli.main import main
    from lgi_gpu.core.index import save_index
    from lgi_gpu.io.markers import write_markers

    (tmp_path / "blocked").write_text("a file")
    for target in (tmp_path / "blocked" / "out.bin", tmp_path / "blocked" / "deeper" / "out.bin"):
        with pytest.raises(NotADirectoryError, match=f"cannot write {target}: a file is in the way"):
            with atomic_open(target) as stream:
                stream.write(b"never")
    index_path = save_index(small_index, tmp_path / "index.npz")
    markers = tmp_path / "take.npz"
    write_markers(markers, small_index.bundle_points[:1], [str(n) for n in small_index.bundle_names])  # the neutral
    out = tmp_path / "blocked" / "result.npz"
    assert main(["solve", "--index", str(index_path), "--markers", str(markers), "--out", str(out), "--quiet"]) == 2
    assert f"lgi solve: error: cannot write {out}: a file is in the way" in capsys.readouterr().err
    assert (tmp_path / "blocked").read_text() == "a file"
