"""Atomic file writes: a temporary file beside the target, renamed over it only when complete.

A reader never sees a half-written file, and an interrupted write (an exception, Ctrl-C, a killed
worker) leaves the old file, or none, in place. The result gets ordinary permissions (the
process umask), not mkstemp's private 0600.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

__all__ = ["atomic_open", "atomic_path", "write_bytes"]


def _publish(temp: str, path: Path) -> None:
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(temp, 0o666 & ~umask)
    os.replace(temp, path)


@contextlib.contextmanager
def atomic_path(path, suffix: str = ""):
    """Yield a temporary path beside ``path`` (ending in ``suffix``, for writers that pick a format
    by extension, such as USD) and rename it over ``path`` once the block succeeds."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):  # a file where a folder of the path should be
        raise NotADirectoryError(f"cannot write {path}: a file is in the way of its folder {path.parent}") from None
    handle, temp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f".tmp{suffix}", dir=path.parent)
    os.close(handle)
    try:
        yield temp
        _publish(temp, path)
    except BaseException:
        if os.path.exists(temp):
            os.unlink(temp)
        raise


@contextlib.contextmanager
def atomic_open(path, mode: str = "wb", encoding: str | None = None):
    """Open a temporary file beside ``path`` for writing; flush, fsync and rename on success."""
    with atomic_path(path) as temp:
        with open(temp, mode, encoding=encoding) as stream:
            yield stream
            stream.flush()
            os.fsync(stream.fileno())


def write_bytes(path, payload: bytes) -> Path:
    """Write ``payload`` to ``path`` atomically; returns the path."""
    path = Path(path)
    with atomic_open(path) as stream:
        stream.write(payload)
    return path
