"""Checkpoints: weights and optimiser states (tensors only), metadata as JSON, the data set as plain arrays.

The data set is a folder, ``data/``, of one file per episode (``episode-NNNNNN.npz``: its observations, actions,
held-out windows and each member's bootstrap sample). An episode never changes once taken, so it is written once:
the next checkpoint of the same data set links the files its last one wrote (a hard link; a copy where the file
system has none), where they are unchanged, and writes only the episodes that came since. Saved after every episode, a training writes each frame
once rather than the whole data set again each time (format 4's ``buffer.npz``, which still loads).

Written to a temporary folder and renamed into place, so a crash leaves the previous checkpoint whole, and so does
a write that fails (a full disk): it is a :class:`~po4ao.infra.io.WriteError` naming the file.
Loading uses ``torch.load(weights_only=True)`` and ``np.load(allow_pickle=False)``: a file carrying a
pickled object is refused, never executed.
"""

from __future__ import annotations

import json
import os
import pickle
import re
import shutil
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from po4ao.errors import UserError
from po4ao.infra.filecheck import read_npz
from po4ao.infra.io import atomic_write_text, make_temp_dir, save_npz, write_error

FORMAT_VERSION = 5
"""2: the policy carries its integrator base gain; the data set its held-out windows. 3: the integrator
baseline is logged with each episode (a checkpoint's record always lines up) and a segment counts from
its start. 4: the loop model's signature is stored, the integrator level is in the loop model's metric, the record
has the level and the lost frames per episode, and the learner's generator is saved. 5: the data set is a folder
of one file per episode, each written once (``meta.json``'s ``dataset`` records its ``next_id``)."""
SUPPORTED_VERSIONS = (2, 3, 4, 5)
"""Version 2 loads too: an interrupted one's record is trimmed to line up on resume."""
MAX_META_BYTES = 64 << 20
MAX_DATA_BYTES = 16 << 30
"""The most a data set file may hold once read (the machine's memory is the real bound; a claim above it is a lie)."""
WEIGHTS, META, DATA, DATA_DIR = "weights.pt", "meta.json", "buffer.npz", "data"
_REAL_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64, torch.uint8, torch.int8, torch.int16,
                torch.int32, torch.int64, torch.bool)


class CheckpointError(UserError, ValueError):
    """A checkpoint is missing, corrupt or carries something other than tensors."""


class Episodes(Protocol):
    """A data set as a checkpoint writes it: its episodes' ids (oldest first), each episode's arrays, and the files
    this data set's own last checkpoint wrote (``saved_files``: episode id -> the file's inode, size and modification
    time; kept in memory, and updated by each save)."""

    ids: list[int]
    saved_files: dict[int, tuple[int, int, int]]

    def episode_arrays(self, eid: int) -> dict[str, np.ndarray]: ...


def episode_file(eid: int) -> str:
    return f"episode-{eid:06d}.npz"


_EPISODE_ARRAYS = re.compile(r"(obs|act|val|boot_(\d+))")


def _stamp(path: Path) -> tuple[int, int, int] | None:
    try:
        st = path.stat()
    except OSError:
        return None
    return st.st_ino, st.st_size, st.st_mtime_ns


def _write_episodes(folder: Path, previous: Path, episodes: Episodes, at: list[str]) -> dict[int, tuple[int, int, int]]:
    """Each episode of ``episodes`` into ``folder``: linked from the checkpoint at ``previous`` where that holds the
    very file this data set's last save wrote (the same inode, size and modification time: not another run's file
    at the same path, nor one changed since), else written from memory. Returns the new files' stamps; ``at[0]``
    names the file in hand (for a write error's message)."""
    folder.mkdir()
    stamps: dict[int, tuple[int, int, int]] = {}
    for eid in episodes.ids:
        name = episode_file(eid)
        at[0] = f"{DATA_DIR}/{name}"
        old = previous / DATA_DIR / name
        known = episodes.saved_files.get(eid)
        if known is not None and _stamp(old) == known:
            try:
                os.link(old, folder / name)
            except OSError:  # a file system without hard links
                shutil.copy2(old, folder / name)
        else:
            save_npz(folder / name, episodes.episode_arrays(eid), compressed=False)
        stamp = _stamp(folder / name)
        if stamp is not None:
            stamps[eid] = stamp
    return stamps


def _read_episodes(path: Path, meta: dict[str, Any]) -> dict[str, np.ndarray]:
    """The data set folder of the checkpoint at ``path`` as one mapping (what ``EpisodeBuffer.load_arrays`` takes):
    the episodes ``meta.json`` records, each file checked before it is read."""
    where = path / META
    dataset = meta.get("dataset")
    ids = dataset.get("episode_ids") if isinstance(dataset, dict) else None
    next_id = dataset.get("next_id") if isinstance(dataset, dict) else None
    if not (isinstance(ids, list) and all(type(i) is int and 0 <= i < 10**7 for i in ids)):
        raise CheckpointError(f"{where}: dataset.episode_ids: must be a list of episode numbers (below 1e7)")
    if type(next_id) is not int or not 0 <= next_id <= 10**7:
        raise CheckpointError(f"{where}: dataset.next_id: must be an integer in [0, 1e7]")
    count = dataset.get("episodes") if isinstance(dataset, dict) else None
    if count is not None and count != len(ids):
        raise CheckpointError(f"{where}: dataset.episode_ids: lists {len(ids)} episodes, dataset.episodes records "
                              f"{str(count)[:20]}")
    data: dict[str, np.ndarray] = {"ids": np.asarray(ids, dtype=np.int64), "next_id": np.asarray(next_id)}
    left = MAX_DATA_BYTES
    for eid in ids:
        f = path / DATA_DIR / episode_file(eid)
        if not f.is_file():
            raise CheckpointError(f"{f}: missing (meta.json records episode {eid} in the data set)")
        arrays = read_npz(f, CheckpointError, max_bytes=left, what="data set episode")
        for key, value in arrays.items():
            match = _EPISODE_ARRAYS.fullmatch(key)
            if match is None:
                raise CheckpointError(f"{f}: {key}: not an array of an episode (obs, act, val, boot_N)")
            member = match.group(2)
            data[f"boot_{eid}_{member}" if member is not None else f"{key}_{eid}"] = value
            left -= value.nbytes
    return data


def save_checkpoint(path: str | Path, tensors: dict[str, Any], meta: dict[str, Any],
                    data: dict[str, np.ndarray] | None = None, episodes: Episodes | None = None) -> Path:
    """Write a checkpoint to ``path`` (a folder, replaced whole): ``tensors`` in ``weights.pt``, ``meta`` in
    ``meta.json``, and the data set: ``episodes`` into ``data/`` (each episode once, see the module), or ``data``
    (plain arrays) into ``buffer.npz``."""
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
        stamps = None
        if episodes is not None:
            at = [DATA_DIR]
            name = DATA_DIR
            try:
                stamps = _write_episodes(tmp / DATA_DIR, path, episodes, at)
            finally:
                name = at[0]
        elif data is not None:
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
        if stamps is not None and episodes is not None:
            episodes.saved_files = stamps  # the files now in place, which the next save may link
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
    if with_data and (path / DATA_DIR).is_dir():
        data = _read_episodes(path, meta)
    elif with_data and (path / DATA).is_file():
        data = read_npz(path / DATA, CheckpointError, max_bytes=MAX_DATA_BYTES, what="data set")
    return tensors, meta, data


def data_name(folder: str | Path) -> str:
    """What the data set of the checkpoint ``folder`` is called in a message: its folder, or the older file."""
    folder = Path(folder)
    return f"{folder / DATA_DIR}/" if (folder / DATA_DIR).is_dir() or not (folder / DATA).is_file() else str(folder / DATA)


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
