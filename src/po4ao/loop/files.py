"""A :class:`~po4ao.loop.model.LoopModel` on disk: FITS (the field's convention) or npz.

FITS layout: the primary header holds ``PO4AOLM`` (format, 1), ``NCTRL``, ``DELAY``, ``LEAK``, ``STROKE`` (0 for
none), ``RATE`` (Hz) and ``UNIT``; image extensions ``MASK`` ((ny, nx), non-zero at valid actuators), ``INDEX``
(optional: the flat cell of each vector element, row-major), ``REC`` ((n_act, n_signals)), ``M2C``
((n_act, n_modes)), and optionally ``INNER``, ``PISTON``, ``RECAPREC``. npz: the arrays ``mask``, ``index``,
``reconstructor``, ``modal_basis``, ``inner_product``, ``piston``, ``recapture_reconstructor`` (the optional ones may
be absent) and the scalars ``n_controlled``, ``delay_frames``, ``leak``, ``stroke``, ``frame_rate_hz``, ``unit``.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from po4ao.infra.filecheck import check_fits, read_npz
from po4ao.infra.io import atomic_write, save_npz
from po4ao.loop.errors import LoopModelError

FORMAT = 1
"""Version of the loop model's file layout (``PO4AOLM`` in FITS, ``format`` in npz)."""

_ARRAYS = {"reconstructor": "REC", "modal_basis": "M2C", "inner_product": "INNER", "piston": "PISTON",
           "recapture_reconstructor": "RECAPREC"}
_SCALARS = {"n_controlled": "NCTRL", "delay_frames": "DELAY", "leak": "LEAK", "stroke": "STROKE",
            "frame_rate_hz": "RATE", "unit": "UNIT"}
MAX_BYTES = 8 << 30


def _is_fits(path: Path) -> bool:
    return path.suffix.lower() in (".fits", ".fit", ".fts")


def write_model(model: Any, path: Path) -> Path:
    """Write ``model`` (a :class:`~po4ao.loop.model.LoopModel`) to ``path``: FITS by its suffix, else npz."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if _is_fits(path):
        from astropy.io import fits

        hdr = fits.Header()
        hdr["PO4AOLM"] = FORMAT
        for name, key in _SCALARS.items():
            value = getattr(model, name)
            hdr[key] = 0.0 if name == "stroke" and math.isinf(value) else value
        hdus = [fits.PrimaryHDU(header=hdr), fits.ImageHDU(model.grid.mask.astype(np.uint8), name="MASK"),
                fits.ImageHDU(model.grid.index, name="INDEX")]
        for name, ext in _ARRAYS.items():
            value = getattr(model, name)
            if value is not None:
                hdus.append(fits.ImageHDU(np.asarray(value), name=ext))
        hdul = fits.HDUList(hdus)
        atomic_write(path, lambda tmp: hdul.writeto(tmp, overwrite=True))
        return path
    arrays: dict[str, np.ndarray] = {"format": np.asarray(FORMAT), "mask": model.grid.mask.astype(np.uint8),
                                     "index": model.grid.index}
    for name in _ARRAYS:
        value = getattr(model, name)
        if value is not None:
            arrays[name] = np.asarray(value)
    for name in _SCALARS:
        arrays[name] = np.asarray(getattr(model, name))
    save_npz(path, arrays)
    return path


def read_model(path: Path) -> dict[str, Any]:
    """The fields of the loop model file ``path`` (``mask`` and ``index`` as arrays, the rest as the model's
    arguments); every problem of the file is a :class:`LoopModelError` naming it and the field."""
    try:
        if not path.is_file():
            raise LoopModelError(f"{path}: no such file")
        if path.stat().st_size > MAX_BYTES:
            raise LoopModelError(f"{path}: larger than {MAX_BYTES >> 30} GiB; not a loop model")
        return _read_fits(path) if _is_fits(path) else _read_npz(path)
    except OSError as exc:
        raise LoopModelError(f"{path}: unreadable ({exc.strerror or exc})") from None
    except LoopModelError as exc:
        if str(exc).startswith(str(path)):
            raise
        raise LoopModelError(f"{path}: {exc}") from None


def _read_fits(path: Path) -> dict[str, Any]:
    from astropy.io import fits
    from astropy.io.fits.verify import VerifyError

    # declared sizes and every card, before any data
    check_fits(path, LoopModelError, max_bytes=MAX_BYTES, what="loop model")
    try:
        with fits.open(path, memmap=False) as hdul:
            hdr = hdul[0].header
            data = {h.name: np.array(h.data) for h in hdul[1:] if h.data is not None}
            fmt = hdr.get("PO4AOLM")
            keys = {key: hdr[key] for key in _SCALARS.values() if key in hdr}
    except (ValueError, TypeError, KeyError, IndexError, EOFError, VerifyError) as exc:
        raise LoopModelError(f"unreadable FITS ({str(exc)[:120]})") from None
    if fmt != FORMAT:
        raise LoopModelError(f"PO4AOLM: not a po4ao loop model of format {FORMAT} (got {str(fmt)[:40]!r})")
    if "MASK" not in data:
        raise LoopModelError("MASK: missing extension")
    out: dict[str, Any] = {"mask": data["MASK"], "index": data.get("INDEX")}
    for name, ext in _ARRAYS.items():
        if ext in data:
            out[name] = data[ext]
        elif name in ("reconstructor", "modal_basis"):
            raise LoopModelError(f"{ext}: missing extension")
    for name, key in _SCALARS.items():
        if key in keys:
            out[name] = keys[key]
        elif name == "n_controlled":
            raise LoopModelError(f"{key}: missing header keyword")
    if out.get("stroke") == 0:
        out["stroke"] = math.inf
    return out


def _read_npz(path: Path) -> dict[str, Any]:
    data = read_npz(path, LoopModelError, max_bytes=MAX_BYTES, kinds={"unit": "U"}, what="loop model")
    for name in ("mask", "reconstructor", "modal_basis", "n_controlled"):
        if name not in data:
            raise LoopModelError(f"{name}: missing array")
    out: dict[str, Any] = {"mask": data["mask"], "index": data.get("index")}
    for name in _ARRAYS:
        if name in data:
            out[name] = data[name]
    for name in _SCALARS:
        if name in data:
            value = data[name]
            if value.shape != ():
                raise LoopModelError(f"{name}: must be a scalar, got shape {value.shape}")
            out[name] = str(value) if name == "unit" else value.item()
    return out
