"""A policy version as the learner hands it to a running loop: the numpy step's weights already laid out for the
frame, in one raw float32 file, and what builds the step from them, in JSON beside it.

The loop's process reads a version in a thread while the frame runs beside it, and both share the interpreter's
lock. Building a step from its step file (``.npz``: a zip of the network's own weights, every field checked, the
first layer laid out per ring position in Python loops) held that lock for 5-16 ms on this CPU, and the frames
beside it came late, several in a row (measured at 1 kHz). From this form the thread does one read into one array,
cuts views out of it and allocates the frame's buffers: 0.6-1.8 ms here, most of it in numpy.

``vNNNN.f32``: the arrays one after another, float32, in the order of ``layout``; ``vNNNN.f32.json``: ``format``,
``header`` (:meth:`~po4ao.rtc.runtime.NumpyStep.header`) and ``layout`` (each array's name and shape). The learner
writes the raw file first, then the JSON (each atomically), then names the version in ``latest.json``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from po4ao.infra.io import atomic_write, atomic_write_text
from po4ao.rtc.runtime import NumpyStep, StepFileError

FORMAT = "po4ao-step-weights/1"
MAX_VALUES = 1 << 28
"""The most values a version may hold (1 GiB of float32)."""


def save_version(step: NumpyStep, path: str | Path) -> None:
    """Write ``step`` as a version: ``path`` (the raw weights) and ``path.json``."""
    path = Path(path)
    weights = step.laid_out()
    layout = [[name, list(np.shape(value))] for name, value in weights.items()]
    flat = np.concatenate([np.asarray(v, np.float32).reshape(-1) for v in weights.values()])
    atomic_write(path, lambda tmp: flat.tofile(tmp))
    meta = {"format": FORMAT, "header": step.header(), "layout": layout}
    atomic_write_text(path.with_name(path.name + ".json"), json.dumps(meta) + "\n")


def load_version(path: str | Path) -> NumpyStep:
    """The step of the version ``path`` (:func:`save_version`); a missing, short, long or malformed file is
    refused (:class:`StepFileError`, naming the file and the field)."""
    path = Path(path)
    meta_path = path.with_name(path.name + ".json")
    try:
        meta: Any = json.loads(meta_path.read_text())
    except FileNotFoundError:
        raise StepFileError(f"{meta_path}: not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise StepFileError(f"{meta_path}: cannot be read ({str(exc)[:100]})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise StepFileError(f"{meta_path}: format: must be {FORMAT!r}")
    layout: Any = meta.get("layout")
    try:
        shapes = [(str(name), tuple(int(d) for d in shape)) for name, shape in layout]
    except (TypeError, ValueError, OverflowError):
        raise StepFileError(f"{meta_path}: layout: must be a list of [name, shape]") from None
    if any(len(shape) > 4 or any(d < 0 or d > MAX_VALUES for d in shape) for _, shape in shapes):
        raise StepFileError(f"{meta_path}: layout: a shape out of range (at most 4 dimensions, none negative)")
    sizes = [math.prod(shape) for _, shape in shapes]
    total = sum(sizes)
    if total > MAX_VALUES:
        raise StepFileError(f"{meta_path}: layout: {total} values, more than a version may hold")
    try:
        size = path.stat().st_size
        if size != 4 * total:
            raise StepFileError(f"{path}: holds {size // 4} values, its layout {total}")
        flat = np.fromfile(path, dtype=np.float32)
    except OSError as exc:
        raise StepFileError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    if flat.size != total:
        raise StepFileError(f"{path}: holds {flat.size} values, its layout {total}")
    weights: dict[str, np.ndarray] = {}
    at = 0
    for (name, shape), size in zip(shapes, sizes, strict=True):
        weights[name] = flat[at:at + size].reshape(shape)
        at += size
    header = meta.get("header")
    if not isinstance(header, dict):
        raise StepFileError(f"{meta_path}: header: missing")
    return NumpyStep.from_laid_out(header, weights, str(path))
