"""Atomic file writes: a temporary file beside the target, renamed over it only when complete.

A reader never sees a half-written file, and an interrupted write (an exception, Ctrl-C, a killed
worker) leaves the old file, or none, in place. The result gets ordinary permissions (the
process umask), not mkstemp's private 0600.

A temporary file is named ``.<target name>.<host>-<pid>.<random>.tmp[suffix]``. A process killed
outright (SIGKILL, a power cut) cannot remove its own, so every write to a path first removes the
temporary files of earlier writes to that same path whose process, on this host, is gone.

:func:`check_output_file` and :func:`check_output_dir` let a command check where it will write
before it does any work: a folder in the way, a file in the way of a folder, a folder that cannot be
written, an empty path.
"""

from __future__ import annotations

import contextlib
import os
import re
import socket
import tempfile
import time
from pathlib import Path

__all__ = ["atomic_open", "atomic_path", "staged_open", "publish_staged", "write_bytes", "check_output_file",
           "check_output_dir", "remove_stale_temps", "temps_in_use"]

_HOST = re.sub(r"[^A-Za-z0-9_]", "_", socket.gethostname())[:40] or "host"
# mkstemp's names before the host and pid were part of them: removed once older than this.
_LEGACY_STALE_SECONDS = 3600.0


def _publish(temp: str, path: Path) -> None:
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(temp, 0o666 & ~umask)
    os.replace(temp, path)


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def remove_stale_temps(path, suffix: str = "") -> list[Path]:
    """Remove the temporary files that earlier, killed writes to ``path`` left beside it.

    Only names of this module's pattern for exactly this target are considered: those of a process
    of this host that no longer runs, and unattributed ones (older releases) untouched for an hour.
    Returns the removed paths.
    """

    path = Path(path)
    ours = _temp_name_pattern(path, suffix)
    legacy = re.compile(re.escape(f".{path.name}.") + r"[a-z0-9_]{8}" + re.escape(f".tmp{suffix}") + "$")
    removed = []
    try:
        entries = list(os.scandir(path.parent))
    except OSError:
        return removed
    for entry in entries:
        if not entry.name.startswith(f".{path.name}."):
            continue
        match = ours.match(entry.name)
        try:
            if match:
                stale = match["host"] == _HOST and not _pid_alive(int(match["pid"]))
            elif legacy.match(entry.name):
                stale = time.time() - entry.stat().st_mtime > _LEGACY_STALE_SECONDS
            else:
                continue
            if stale and entry.is_file(follow_symlinks=False):
                os.unlink(entry.path)
                removed.append(Path(entry.path))
        except OSError:  # gone meanwhile, or not ours to remove: leave it
            continue
    return removed


def _temp_name_pattern(path: Path, suffix: str) -> re.Pattern:
    return re.compile(re.escape(f".{path.name}.") + r"(?P<host>[A-Za-z0-9_]+)-(?P<pid>\d+)\.[A-Za-z0-9_]+"
                      + re.escape(f".tmp{suffix}") + "$")


def temps_in_use(path, suffix: str = "") -> list[Path]:
    """The temporary files beside ``path`` of writes by processes of this host that still run (what
    :func:`remove_stale_temps` leaves of this host's)."""
    path = Path(path)
    ours = _temp_name_pattern(path, suffix)
    try:
        names = [entry.name for entry in os.scandir(path.parent)]
    except OSError:
        return []
    matches = [(name, ours.match(name)) for name in names if name.startswith(f".{path.name}.")]
    return [path.parent / name for name, match in matches
            if match and match["host"] == _HOST and _pid_alive(int(match["pid"]))]


def _temp_beside(path: Path, suffix: str) -> str:
    """A new empty temporary file beside ``path`` (its folder made), stale ones of ``path`` removed."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):  # a file where a folder of the path should be
        raise NotADirectoryError(f"cannot write {path}: a file is in the way of its folder {path.parent}") from None
    if path.is_dir():
        raise IsADirectoryError(f"cannot write {path}: it is a folder; give a file path")
    remove_stale_temps(path, suffix)
    try:
        handle, temp = tempfile.mkstemp(prefix=f".{path.name}.{_HOST}-{os.getpid()}.", suffix=f".tmp{suffix}",
                                        dir=path.parent)
    except OSError as exc:
        raise OSError(f"cannot write {path}: {exc.strerror or exc} (in its folder {path.parent})") from None
    os.close(handle)
    return temp


def _remove(temp: str) -> None:
    if os.path.exists(temp):
        os.unlink(temp)


@contextlib.contextmanager
def atomic_path(path, suffix: str = ""):
    """Yield a temporary path beside ``path`` (ending in ``suffix``, for writers that pick a format
    by extension, such as USD) and rename it over ``path`` once the block succeeds."""
    path = Path(path)
    temp = _temp_beside(path, suffix)
    try:
        yield temp
        _publish(temp, path)
    except BaseException:
        _remove(temp)
        raise


@contextlib.contextmanager
def atomic_open(path, mode: str = "wb", encoding: str | None = None, sync: bool = True):
    """Open a temporary file beside ``path`` for writing; flush, fsync and rename on success.
    Without ``sync`` it is renamed without waiting for the disk: whole after any process's crash,
    but a power loss may then leave it empty or lose it."""
    with atomic_path(path) as temp:
        with open(temp, mode, encoding=encoding) as stream:
            yield stream
            stream.flush()
            if sync:
                os.fsync(stream.fileno())


@contextlib.contextmanager
def staged_open(path, mode: str = "wb"):
    """Open a temporary file beside ``path`` for writing and leave it there, complete but neither
    synced nor renamed: yields ``(stream, temp)``; :func:`publish_staged` ``(temp, path)`` finishes
    the write later, in any process of this machine (a batch's worker writes an output, its driver
    publishes it, so the worker's solve does not wait for the disk). Removed on an error."""
    path = Path(path)
    temp = _temp_beside(path, "")
    try:
        with open(temp, mode) as stream:
            yield stream, temp
    except BaseException:
        _remove(temp)
        raise


def publish_staged(temp, path, sync: bool = True) -> Path:
    """Sync the complete file ``temp`` (:func:`staged_open`) to disk and rename it over ``path``, as
    :func:`atomic_open` ends (``sync`` as there); ``temp`` is removed if that fails. Returns ``path``."""
    path = Path(path)
    try:
        if sync:
            handle = os.open(temp, os.O_RDONLY)
            try:
                os.fsync(handle)   # syncs the file's data, whichever process wrote it
            finally:
                os.close(handle)
        _publish(temp, path)
    except BaseException:
        _remove(temp)
        raise
    return path


def write_bytes(path, payload: bytes) -> Path:
    """Write ``payload`` to ``path`` atomically; returns the path."""
    path = Path(path)
    with atomic_open(path) as stream:
        stream.write(payload)
    return path


def _nearest_existing(folder: Path) -> Path:
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    return folder


def _probe_folder(folder: Path, path: Path, option: str) -> None:
    """Raise OSError naming ``path`` and ``option`` unless a file can be created in ``folder`` (or, where
    it does not exist yet, in the nearest existing folder above it, where it would be made)."""
    existing = _nearest_existing(folder)
    if not existing.is_dir():
        which = "" if existing == folder else f", {existing} is a file"
        raise NotADirectoryError(f"cannot write {path}: a file is in the way of its folder {folder} ({option}{which})")
    try:
        handle, probe = tempfile.mkstemp(prefix=".lgi-write-check.", dir=existing)
    except OSError as exc:
        raise OSError(f"cannot write {path} ({option}): the folder {existing} is not writable "
                      f"({exc.strerror or exc}); give a path in a folder you can write") from None
    os.close(handle)
    os.unlink(probe)


def check_output_file(path, option: str = "output") -> Path:
    """Check, before any work, that ``path`` can be written as a file; return it as a Path.

    Raises ValueError for an empty path or an existing folder, OSError for a folder of the path that is
    a file or cannot be written; each names ``option`` and the path.
    """
    if path is None or not str(path).strip():
        raise ValueError(f"{option} is empty: give a file path")
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{option} {str(path)!r} is an existing folder: give a file path")
    _probe_folder(path.parent, path, option)
    return path


def check_output_dir(path, option: str = "output folder") -> Path:
    """Check, before any work, that ``path`` is or can be made a writable folder; return it as a Path."""
    if path is None or not str(path).strip():
        raise ValueError(f"{option} is empty: give a folder path")
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{option} {str(path)!r} is a file, not a folder")
    _probe_folder(path, path, option)
    return path
