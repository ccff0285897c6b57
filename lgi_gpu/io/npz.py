"""How every ``.npz`` the package writes is laid out: plain arrays, readable by ``np.load``.

Float members (vertices, shapes, distances) are stored, not deflated: float32 geometry compresses by
about 6 % at some 35 MB/s, which made compression, not the GPU, the bottleneck of a batch solve. Integer
and boolean members (simplex ids, the containment grid, presence masks) deflate 2-3x and are
compressed at level 1, as small as level 6 within 5 % and twice as fast.
"""

from __future__ import annotations

import lzma
import tokenize
import zipfile
import zlib
from typing import BinaryIO

import numpy as np

__all__ = ["NPZ_READ_ERRORS", "is_npz_archive", "require_npz_archive", "read_error_text", "write_npz_stream"]


def write_npz_stream(stream: BinaryIO, arrays: dict) -> None:
    """Write ``arrays`` (name -> array-like) to the open binary ``stream`` as an ``.npz`` archive.

    Raises
    ------
    ValueError
        An array holds Python objects (it could only be read back with pickle).
    """
    with zipfile.ZipFile(stream, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1,
                         allowZip64=True) as archive:
        for name, value in arrays.items():
            value = np.asanyarray(value)
            if value.dtype.kind == "O":
                raise ValueError(f"array {name!r} holds Python objects; only plain arrays are written")
            # ZipFile.open(name, "w") takes the archive's current method, so switch it per member.
            archive.compression = zipfile.ZIP_STORED if value.dtype.kind in "fc" else zipfile.ZIP_DEFLATED
            with archive.open(f"{name}.npy", "w", force_zip64=True) as member:
                if value.flags.c_contiguous and value.dtype.kind in "fc":
                    # numpy's own header, then the array's memory as it is: write_array would copy
                    # it first in 16 MB pieces (a take's meshes are a few hundred MB).
                    np.lib.format.write_array_header_1_0(member, np.lib.format.header_data_from_array_1_0(value))
                    member.write(memoryview(value.reshape(-1)).cast("B"))
                else:
                    np.lib.format.write_array(member, value, allow_pickle=False)


# What reading a damaged archive raises besides ValueError:
# - a cut or garbled zip: BadZipFile, EOFError;
# - a garbled member: zlib.error, or lzma.LZMAError (OSError from bz2) where a header names those methods;
# - a header naming a zip version or method zipfile lacks: NotImplementedError;
# - a member flagged encrypted: RuntimeError;
# - a garbled .npy header, which numpy tokenizes and compares: tokenize.TokenError, TypeError;
# - a member missing from the directory: KeyError; the file itself: OSError.
NPZ_READ_ERRORS = (zipfile.BadZipFile, EOFError, zlib.error, lzma.LZMAError, NotImplementedError, RuntimeError,
                   tokenize.TokenError, TypeError, KeyError, OSError)

_ZIP_MAGICS = (b"PK\x03\x04", b"PK\x05\x06")   # a zip's first entry, or an empty zip


def is_npz_archive(path) -> bool:
    """Whether the file at ``path`` starts as a ZIP archive does (an ``.npz`` is one), before numpy sees it.

    ``np.load`` hands back an array for a ``.npy`` file, and refuses a pickle with advice to load it
    unsafely; a reader asks this first to say instead what the file is not. A truncated archive still
    starts as one: ``np.load`` then fails on it, and the reader says it is truncated or corrupt.

    Raises
    ------
    OSError
        The file cannot be read.
    """
    with open(path, "rb") as stream:
        return stream.read(4) in _ZIP_MAGICS


def require_npz_archive(path, what: str, how: str, error: type[ValueError] = ValueError) -> None:
    """Refuse, in one line naming ``path``, a file that cannot be read or is not an archive.

    Parameters
    ----------
    what : str
        What the file should be ("an lgi_gpu index file").
    how : str
        How to make one ("build one with `lgi build`").
    error : ValueError subclass
        The reader's own error.
    """
    try:
        is_zip = is_npz_archive(path)
    except OSError as exc:
        raise error(f"{path}: cannot be read: {exc.strerror or exc}") from None
    if not is_zip:
        raise error(f"{path}: not {what} (not an NPZ archive): {how}")


def read_error_text(exc: BaseException) -> str:
    """One line for a reader's message: the error's type and its first line (numpy's run to several)."""
    lines = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {lines[0].strip() if lines else ''}".rstrip(": ")
