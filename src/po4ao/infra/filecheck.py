"""Reading files without believing them: every array a file declares is checked against the bytes the file really
holds, and against the reader's own limit, before anything is allocated.

Two containers reach po4ao from outside: npz (step files, loop models, data sets) and FITS (loop models, AOT
telemetry). A few hundred bytes can declare an array of 10^12 elements in either, and numpy and astropy allocate
what a header declares before they read a byte of data. :func:`read_npz` reads each member's ``.npy`` header
first and compares its shape and dtype with the member's size in the archive (and that size with what its
compression can produce from the bytes stored); :func:`check_fits` walks the headers of a FITS file and compares
each HDU's declared data with the file's length, and parses every header card (astropy parses them lazily, so a
bad card would otherwise surface later, anywhere). Whatever the libraries raise becomes the caller's own error,
naming the file and the field. Standard library and numpy only (astropy on first use).
"""

from __future__ import annotations

import math
import warnings
import zipfile
import zlib
from pathlib import Path
from typing import IO, Any

import numpy as np

DEFLATE_MAX_RATIO = 1100
"""Deflate (and so ``np.savez_compressed``) expands a stored byte to at most about 1032 bytes: a member that
declares more than this many times its stored size lies about its size."""

REAL_KINDS = "biuf"
"""The dtype kinds of a numeric array po4ao reads: bool, signed and unsigned integers, floats (no complex, no
objects, no structured records)."""


def _fail(error: type[Exception], path: Path | str, what: str) -> Exception:
    return error(f"{path}: {what}")


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0][:120] if text else type(exc).__name__


def _member_header(f: IO[bytes]) -> tuple[tuple[int, ...], np.dtype, int]:
    """The shape, dtype and header length of the ``.npy`` stream ``f`` (positioned at its start)."""
    major, _minor = np.lib.format.read_magic(f)
    if major == 1:
        shape, _fortran, dtype = np.lib.format.read_array_header_1_0(f)
    elif major in (2, 3):
        shape, _fortran, dtype = np.lib.format.read_array_header_2_0(f)
    else:  # pragma: no cover - read_magic refuses others first
        raise ValueError(f"unknown .npy version {major}")
    return tuple(int(n) for n in shape), dtype, int(f.tell())


def read_npz(path: str | Path, error: type[Exception], *, max_bytes: int, kinds: dict[str, str] | None = None,
             default_kinds: str = REAL_KINDS, what: str = "npz file") -> dict[str, np.ndarray]:
    """The arrays of the npz file ``path``, each checked before it is read.

    :param error: the exception raised for any problem, with a message naming the file (and the array).
    :param max_bytes: the most all arrays together may hold once read (the reader's own limit).
    :param kinds: dtype kinds allowed per array name (``"U"`` for a text scalar, say); others get ``default_kinds``.
    :param what: what the file should be, for the message ("step file", "loop model").
    """
    path = Path(path)
    if not path.is_file():
        raise _fail(error, path, "no such file")
    kinds = kinds or {}
    out: dict[str, np.ndarray] = {}
    try:
        size = path.stat().st_size
        with zipfile.ZipFile(path) as z:
            members: list[tuple[str, zipfile.ZipInfo]] = []
            total = 0
            for info in z.infolist():
                name = info.filename.removesuffix(".npy")
                if not info.filename.endswith(".npy") or "/" in info.filename:
                    raise _fail(error, path, f"{info.filename}: not an array of an npz file")
                if any(name == seen for seen, _ in members):
                    raise _fail(error, path, f"{name}: stored twice")
                stored, declared = info.compress_size, info.file_size
                if stored > size:
                    raise _fail(error, path, f"{name}: declares {stored} stored bytes, the file holds {size}")
                limit = stored if info.compress_type == zipfile.ZIP_STORED else stored * DEFLATE_MAX_RATIO + 1024
                if declared > limit:
                    raise _fail(error, path, f"{name}: declares {declared} bytes from {stored} stored; not a real "
                                             "npz member")
                with z.open(info) as f:
                    shape, dtype, offset = _member_header(f)
                allowed = kinds.get(name, default_kinds)
                if dtype.hasobject or dtype.kind not in allowed or dtype.fields is not None:
                    raise _fail(error, path, f"{name}: dtype {dtype} is not allowed here (kinds {allowed!r})")
                nbytes = math.prod(shape) * dtype.itemsize
                if offset + nbytes != declared:
                    raise _fail(error, path, f"{name}: declares shape {shape} of {dtype} ({nbytes} bytes), but the "
                                             f"member holds {max(declared - offset, 0)}")
                total += nbytes
                if total > max_bytes:
                    raise _fail(error, path, f"{name}: the arrays exceed {max_bytes} bytes, the most this file may "
                                             "hold")
                members.append((name, info))
            for name, info in members:
                with z.open(info) as f:
                    out[name] = np.lib.format.read_array(f, allow_pickle=False)
    except error:
        raise
    except FileNotFoundError:
        raise _fail(error, path, "no such file") from None
    except OSError as exc:
        raise _fail(error, path, f"unreadable ({exc.strerror or str(exc)[:120]})") from None
    except (zipfile.BadZipFile, zlib.error, ValueError, EOFError, KeyError, NotImplementedError, RuntimeError,
            OverflowError, TypeError, SyntaxError) as exc:
        raise _fail(error, path, f"not a readable {what} ({_first_line(exc)})") from None
    return out


_BITPIX = {8: 1, 16: 2, 32: 4, 64: 8, -32: 4, -64: 8}


def _declared_bytes(header: Any) -> int:
    """The data size a FITS header declares (FITS 4.0, section 4.4.1): |BITPIX|/8 * GCOUNT * (PCOUNT + prod NAXISn)."""
    bitpix = header.get("BITPIX")
    naxis = header.get("NAXIS", 0)
    if not isinstance(bitpix, int) or bitpix not in _BITPIX:
        raise ValueError(f"BITPIX: {str(bitpix)[:40]} is not a FITS value")
    if not isinstance(naxis, int) or not 0 <= naxis <= 999:
        raise ValueError(f"NAXIS: {str(naxis)[:40]} is not a FITS value")
    axes = []
    for i in range(1, naxis + 1):
        n = header.get(f"NAXIS{i}")
        if not isinstance(n, int) or isinstance(n, bool) or n < 0:
            raise ValueError(f"NAXIS{i}: {str(n)[:40]} is not a length")
        axes.append(n)
    if naxis == 0:
        return 0
    pcount, gcount = header.get("PCOUNT", 0), header.get("GCOUNT", 1)
    if not isinstance(pcount, int) or not isinstance(gcount, int) or pcount < 0 or gcount < 0:
        raise ValueError(f"PCOUNT, GCOUNT: {str(pcount)[:20]}, {str(gcount)[:20]} are not counts")
    random_groups = axes[0] == 0 and header.get("GROUPS") is True
    cells = math.prod(axes[1:]) if random_groups else math.prod(axes)
    return _BITPIX[bitpix] * gcount * (pcount + cells)


def check_fits(path: str | Path, error: type[Exception], *, max_bytes: int, what: str = "FITS file") -> None:
    """Check the FITS file ``path`` before anything reads its data: every header card parses, and each HDU's data as
    its header declares it lies inside the file and within ``max_bytes`` in all. Raises ``error`` naming the file,
    the HDU and the keyword."""
    from astropy.io import fits
    from astropy.io.fits.verify import VerifyError

    path = Path(path)
    if not path.is_file():
        raise _fail(error, path, "no such file")
    where = "the primary header"
    try:
        size = path.stat().st_size
        total = 0
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # a truncated file or a bad card is a warning to astropy: refuse it
            with fits.open(path, memmap=False, lazy_load_hdus=True) as hdul:
                i = 0
                while True:
                    try:
                        hdu = hdul[i]
                    except IndexError:
                        break
                    where = f"HDU {i} ({hdu.name or 'PRIMARY'})"
                    for card in hdu.header.cards:  # parse every card now (astropy does it lazily)
                        _ = card.value
                    declared = _declared_bytes(hdu.header)
                    start = hdul.fileinfo(i)["datLoc"]
                    if start + declared > size:
                        raise _fail(error, path, f"{where}: its header declares {declared} bytes of data, the file "
                                                 f"holds {max(size - start, 0)} after it")
                    total += declared
                    if total > max_bytes:
                        raise _fail(error, path, f"{where}: the data exceed {max_bytes} bytes, the most this file "
                                                 "may hold")
                    i += 1
    except error:
        raise
    except OSError as exc:
        raise _fail(error, path, f"unreadable ({exc.strerror or str(exc)[:120]})") from None
    except (VerifyError, ValueError, TypeError, KeyError, IndexError, EOFError, OverflowError, UnicodeError,
            Warning) as exc:
        raise _fail(error, path, f"not a readable {what} ({where}: {_first_line(exc)})") from None
