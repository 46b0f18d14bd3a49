"""Checkpoints: weights and optimiser states (tensors only), metadata as JSON, the data set as plain arrays.

Written to a temporary folder and renamed into place, so a crash leaves the previous checkpoint whole, and so does
a write that fails (a full disk): it is a :class:`~po4ao.infra.io.WriteError` naming the file.
Loading uses ``torch.load(weights_only=True)`` and ``np.load(allow_pickle=False)``: a file carrying a
pickled object is refused, never executed.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from po4ao.errors import UserError
from po4ao.infra.filecheck import read_npz
from po4ao.infra.io import atomic_write_text, make_temp_dir, save_npz, write_error

FORMAT_VERSION = 4
"""2: the policy carries its integrator base gain; the data set its held-out windows. 3: the integrator
baseline is logged with each episode (a checkpoint's record always lines up) and a segment counts from
its start. 4: the loop model's signature is stored, the integrator level is in the loop model's metric, the record
has the level and the lost frames per episode, and the learner's generator is saved."""
SUPPORTED_VERSIONS = (2, 3, 4)
"""Version 2 loads too: an interrupted one's record is trimmed to line up on resume."""
MAX_META_BYTES = 64 << 20
MAX_DATA_BYTES = 16 << 30
"""The most a data set file may hold once read (the machine's memory is the real bound; a claim above it is a lie)."""
WEIGHTS, META, DATA = "weights.pt", "meta.json", "buffer.npz"
_REAL_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64, torch.uint8, torch.int8, torch.int16,
                torch.int32, torch.int64, torch.bool)


class CheckpointError(UserError, ValueError):
    """A checkpoint is missing, corrupt or carries something other than tensors."""


def save_checkpoint(path: str | Path, tensors: dict[str, Any], meta: dict[str, Any],
                    data: dict[str, np.ndarray] | None = None) -> Path:
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        recover_checkpoint(path)
        tmp = make_temp_dir(path)
    except OSError as exc:
        raise write_error(path, exc) from None
    old = None
    name = WEIGHTS  # the file being written, for the message if the machine refuses it
    try:
        with open(tmp / WEIGHTS, "wb") as f:  # a file object: a failed write is an OSError (torch's own writer
            torch.save(tensors, f)  # raises a RuntimeError without the reason)
        if data is not None:
            name = DATA
            save_npz(tmp / DATA, data, compressed=False)
        # meta.json last: a folder with it is complete (recover_checkpoint relies on that)
        name = META
        atomic_write_text(tmp / META, json.dumps({"format_version": FORMAT_VERSION, **meta}, indent=2))
        name = ""
        if path.exists():
            old = path.with_name(f".{path.name}.old")
            if old.exists():
                shutil.rmtree(old)
            os.replace(path, old)
        fault("checkpoint-swap")  # between the two renames: only the hidden folders hold a checkpoint
        os.replace(tmp, path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if old is not None and old.is_dir() and not path.exists():
            os.replace(old, path)  # an exception inside the swap: the previous checkpoint goes back
        if isinstance(exc, OSError):  # the previous checkpoint stands
            raise write_error(path / name if name else path, exc) from None
        raise
    return path


def recover_checkpoint(path: Path) -> Path | None:
    """Put a checkpoint back at ``path`` after a crash inside the swap of :func:`save_checkpoint`.

    A crash between its two renames leaves no ``path`` but the previous checkpoint in ``.NAME.old`` and the
    new, complete one in a temporary folder (complete: it holds ``meta.json``, written last). The newest
    complete one is renamed into place; returns ``path`` if one was recovered, else None."""
    if path.exists():
        return None
    candidates = [p for p in path.parent.glob(f".{path.name}.tmp-*") if (p / META).is_file() and (p / WEIGHTS).is_file()]
    old = path.with_name(f".{path.name}.old")
    if not candidates and (old / META).is_file():
        candidates = [old]
    if not candidates:
        return None
    best = max(candidates, key=lambda p: (p / META).stat().st_mtime)
    os.replace(best, path)
    return path


FAULT_HOOK: Callable[[str], None] | None = None
"""Tests set this to simulate a crash at a named point (e.g. raise, or ``os._exit``)."""


_FAULT_COUNTS: dict[str, int] = {}


def fault(point: str) -> None:
    """A crash-injection point. ``PO4AO_FAULT=POINT:N`` makes the process die (``os._exit``, no clean-up,
    as SIGKILL or a power cut) the N-th time it passes ``POINT``; tests use it from a subprocess."""
    if FAULT_HOOK is not None:
        FAULT_HOOK(point)
        return
    spec = os.environ.get("PO4AO_FAULT", "")
    name, _, count = spec.partition(":")
    if name == point:
        _FAULT_COUNTS[point] = _FAULT_COUNTS.get(point, 0) + 1
        if _FAULT_COUNTS[point] >= int(count or 1):
            os._exit(137)


def load_checkpoint(path: str | Path, with_data: bool = True) -> tuple[dict[str, Any], dict[str, Any],
                                                                      dict[str, np.ndarray] | None]:
    path = Path(path)
    if not path.exists():
        recover_checkpoint(path)
    elif not (path / META).exists():
        recover_checkpoint(path / "checkpoint")
    if (path / "checkpoint").is_dir():
        path = path / "checkpoint"
    for name in (WEIGHTS, META):
        if not (path / name).is_file():
            raise CheckpointError(f"{path / name}: missing (is {path} a PO4AO checkpoint?)")
    try:
        if (path / META).stat().st_size > MAX_META_BYTES:
            raise CheckpointError(f"{path / META}: larger than {MAX_META_BYTES >> 20} MiB; not a checkpoint")
        meta = json.loads((path / META).read_bytes().decode("utf-8"))
    except (OSError, ValueError, RecursionError) as exc:  # ValueError: bad JSON or not UTF-8
        first = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(f"{path / META}: unreadable ({first})") from None
    if not isinstance(meta, dict):
        raise CheckpointError(f"{path / META}: must hold a mapping, got {type(meta).__name__}")
    if meta.get("format_version") not in SUPPORTED_VERSIONS:
        raise CheckpointError(f"{path / META}: unsupported format_version {str(meta.get('format_version'))[:40]!r}")
    try:
        tensors = torch.load(path / WEIGHTS, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, ValueError, TypeError, AttributeError,
            KeyError, zipfile.BadZipFile) as exc:  # what torch.load raises for a refused or corrupt file
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(f"{path / WEIGHTS}: refused, not a plain tensor file ({first[:160]})") from None
    if not isinstance(tensors, dict) or not all(isinstance(k, str) for k in tensors):
        raise CheckpointError(f"{path / WEIGHTS}: must hold a mapping of named state dicts, got "
                              f"{type(tensors).__name__}")
    odd = _odd_tensor(tensors)
    if odd:
        raise CheckpointError(f"{path / WEIGHTS}: {odd}")
    data = None
    if with_data and (path / DATA).is_file():
        data = read_npz(path / DATA, CheckpointError, max_bytes=MAX_DATA_BYTES, what="data set")
    return tensors, meta, data


def _odd_tensor(obj: Any) -> str | None:
    """What is wrong with the first tensor of a nested state dict that is not real (complex, quantised), or None."""

    def odd(name: str, t: torch.Tensor) -> str | None:
        if t.dtype not in _REAL_DTYPES:  # complex and quantised dtypes among the others
            return f"{name or 'a tensor'}: dtype {t.dtype} is not a real tensor"
        return None

    return find_tensor(obj, odd)


def find_tensor(obj: Any, problem: Callable[[str, torch.Tensor], str | None], name: str = "") -> str | None:
    """``problem(name, tensor)`` for the first tensor of a nested state dict (dicts, lists, tuples) that has one,
    else None; ``name`` is its dotted path (``policy.net.0.weight``)."""
    if isinstance(obj, torch.Tensor):
        return problem(name, obj)
    items: list[tuple[Any, Any]]
    if isinstance(obj, dict):
        items = list(obj.items())
    elif isinstance(obj, (list, tuple)):
        items = list(enumerate(obj))
    else:
        return None
    for k, v in items:
        found = find_tensor(v, problem, f"{name}.{k}" if name else str(k))
        if found:
            return found
    return None
