"""Checkpoints: weights and optimiser states (tensors only), metadata as JSON, the data set as plain arrays.

Written to a temporary folder and renamed into place, so a crash leaves the previous checkpoint whole.
Loading uses ``torch.load(weights_only=True)`` and ``np.load(allow_pickle=False)``: a file carrying a
pickled object is refused, never executed.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ...io import save_npz

FORMAT_VERSION = 2
"""2: the policy carries its integrator base gain; the data set its held-out windows."""
WEIGHTS, META, DATA = "weights.pt", "meta.json", "buffer.npz"


class CheckpointError(ValueError):
    """A checkpoint is missing, corrupt or carries something other than tensors."""


def save_checkpoint(path: str | Path, tensors: dict[str, Any], meta: dict[str, Any],
                    data: dict[str, np.ndarray] | None = None) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        torch.save(tensors, tmp / WEIGHTS)
        (tmp / META).write_text(json.dumps({"format_version": FORMAT_VERSION, **meta}, indent=2))
        if data is not None:
            save_npz(tmp / DATA, data, compressed=False)
        old = None
        if path.exists():
            old = path.with_name(f".{path.name}.old")
            if old.exists():
                shutil.rmtree(old)
            os.replace(path, old)
        os.replace(tmp, path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def load_checkpoint(path: str | Path, with_data: bool = True) -> tuple[dict[str, Any], dict[str, Any],
                                                                      dict[str, np.ndarray] | None]:
    path = Path(path)
    if (path / "checkpoint").is_dir():
        path = path / "checkpoint"
    for name in (WEIGHTS, META):
        if not (path / name).is_file():
            raise CheckpointError(f"{path / name}: missing (is {path} a PO4AO checkpoint?)")
    try:
        meta = json.loads((path / META).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{path / META}: unreadable ({exc})") from None
    if meta.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{path / META}: unsupported format_version {meta.get('format_version')!r}")
    try:
        tensors = torch.load(path / WEIGHTS, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, ValueError, TypeError, AttributeError,
            KeyError, zipfile.BadZipFile) as exc:  # what torch.load raises for a refused or corrupt file
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(f"{path / WEIGHTS}: refused, not a plain tensor file ({first[:160]})") from None
    data = None
    if with_data and (path / DATA).is_file():
        try:
            with np.load(path / DATA, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as exc:
            raise CheckpointError(f"{path / DATA}: refused or corrupt ({str(exc)[:160]})") from None
    return tensors, meta, data
