"""The numpy step's inputs checked: a step file's fields (:func:`checked_arrays`) and a learner's laid-out weights
(:func:`check_laid_out`). :class:`StepFileError` names the file and the field."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from po4ao.errors import UserError
from po4ao.infra.filecheck import REAL_KINDS
from po4ao.loop.grid import MAX_GRID

FORMAT = "po4ao-numpy-step/1"
MAX_STEP_BYTES = 8 << 30
"""The most a step file's arrays may hold once read (a 40 m telescope's reconstructor is well under 1 GiB)."""
_SCALARS = ("k", "m", "scale", "base_gain", "leaky_slope", "complement")


class StepFileError(UserError, ValueError):
    """A step file or array set that cannot be run; the message names the file and the field."""


def layers(a: dict[str, np.ndarray]) -> int:
    n = 0
    while f"conv{n}_weight" in a:
        n += 1
    return n


def middle_layers(weights: dict[str, np.ndarray]) -> int:
    """The middle layers among laid-out weights (``mid0``, ``mid1``, ...)."""
    return sum(1 for key in weights if key.startswith("mid"))


def checked_arrays(arrays: dict[str, Any], source: str) -> dict[str, np.ndarray]:
    """The arrays as numpy, every shape checked against the others; :class:`StepFileError` names the field."""

    def fail(field: str, why: str) -> StepFileError:
        return StepFileError(f"{source}: {field}: {why}")

    a: dict[str, np.ndarray] = {}
    for name, value in arrays.items():
        try:
            a[name] = np.asarray(value)
        except (TypeError, ValueError):
            raise fail(name, "is not an array") from None
        if name != "format" and (a[name].dtype.kind not in REAL_KINDS or a[name].dtype.fields is not None):
            raise fail(name, f"must be a real array, got dtype {a[name].dtype}")
    fmt = a.get("format")
    if fmt is None or fmt.shape != () or str(fmt) != FORMAT:
        raise fail("format", f"must be {FORMAT!r}, got {str(fmt)[:40] if fmt is not None else 'none'}")
    for name in (*_SCALARS, "grid_shape", "index", "proj_left", "proj_right", "conv0_weight"):
        if name not in a:
            raise fail(name, "missing")
    for name in _SCALARS:
        if a[name].shape != () or a[name].dtype.kind not in "biuf" or not math.isfinite(float(a[name])):
            raise fail(name, f"must be a finite number, got {str(a[name])[:40]}")
    for name, value in a.items():
        if value.dtype.kind in "iufb" and value.size and not np.all(np.isfinite(value)):
            raise fail(name, "holds NaN or infinite values")
    k, m = int(a["k"]), int(a["m"])
    if not (k >= 1 and m >= 1 and k == float(a["k"]) and m == float(a["m"])):
        raise fail("k, m", f"must be whole numbers >= 1, got {a['k']}, {a['m']}")
    if not float(a["scale"]) > 0:
        raise fail("scale", f"must be > 0, got {float(a['scale'])}")
    shape = a["grid_shape"]
    if shape.shape != (2,) or shape.dtype.kind not in "iu" or shape.min() < 1 or shape.max() > MAX_GRID:
        raise fail("grid_shape", f"must be two whole numbers from 1 to {MAX_GRID}, got {shape.tolist()[:4]}")
    cells = int(shape[0]) * int(shape[1])
    index = a["index"]
    if index.ndim != 1 or index.dtype.kind not in "iu" or index.size < 1 or index.min() < 0 or index.max() >= cells \
            or np.unique(index).size != index.size:
        raise fail("index", f"must be distinct cells of the {shape[0]}x{shape[1]} grid")
    n = index.size
    depth = layers(a)
    if depth < 2:
        raise fail("conv1_weight", "missing: the policy has at least two layers")
    width = k + m
    for i in range(depth):
        wt, bt = a[f"conv{i}_weight"], a.get(f"conv{i}_bias")
        last = i == depth - 1
        if wt.ndim != 4 or wt.shape[1] != width or wt.shape[2:] != (3, 3) or (last and wt.shape[0] != 1):
            raise fail(f"conv{i}_weight", f"expected ({'1' if last else 'F'}, {width}, 3, 3), got {wt.shape}")
        if bt is None or bt.shape != (wt.shape[0],):
            raise fail(f"conv{i}_bias", f"expected ({wt.shape[0]},), got {None if bt is None else bt.shape}")
        width = wt.shape[0]
    left, right = a["proj_left"], a["proj_right"]
    if left.ndim != 2 or left.shape[0] != n or right.shape != (left.shape[1], n):
        raise fail("proj_left, proj_right", f"expected ({n}, w) and (w, {n}), got {left.shape}, {right.shape}")
    rec = a.get("reconstructor")
    if rec is not None and (rec.ndim != 2 or rec.shape[0] != n or rec.shape[1] < 1):
        raise fail("reconstructor", f"expected ({n}, n_signals), got {rec.shape}")
    return a


def check_laid_out(header: dict[str, Any], weights: dict[str, np.ndarray], source: str) -> dict[str, Any]:
    """A version's header (``k``, ``m``, ``grid_shape``, ``index``, the scalars) parsed, and every laid-out weight's
    shape checked against it and the others (:meth:`~po4ao.rtc.runtime.NumpyStep.laid_out`)."""

    def fail(field: str, why: str) -> StepFileError:
        return StepFileError(f"{source}: {field}: {why}")

    try:
        k, m = int(header["k"]), int(header["m"])
        grid_shape = (int(header["grid_shape"][0]), int(header["grid_shape"][1]))
        index = np.asarray(header["index"], dtype=np.int64)
        scalars = {"scale": float(header["scale"]), "base_gain": float(header["base_gain"]),
                   "slope": float(header["leaky_slope"]), "complement": bool(header["complement"])}
        whole = all(isinstance(header[key], int) and not isinstance(header[key], bool) for key in ("k", "m"))
        if not whole or not isinstance(header["complement"], bool):
            raise ValueError("k and m must be whole numbers, complement true or false")
    except (KeyError, TypeError, ValueError, IndexError, OverflowError) as exc:
        raise fail("header", f"incomplete or malformed ({str(exc)[:80]})") from None
    cells = grid_shape[0] * grid_shape[1]
    if not (k >= 1 and m >= 1 and 1 <= min(grid_shape) and max(grid_shape) <= MAX_GRID and index.ndim == 1
            and index.size >= 1 and index.min() >= 0 and index.max() < cells and np.unique(index).size == index.size
            and scalars["scale"] > 0 and math.isfinite(scalars["base_gain"]) and math.isfinite(scalars["slope"])):
        raise fail("header", "k, m, grid_shape, index or scale out of range")
    n = int(index.size)
    for name, value in weights.items():
        if value.dtype != np.float32 or not np.all(np.isfinite(value)):
            raise fail(name, "must be finite float32 values")
    f1 = weights["w_new"].shape[0] if "w_new" in weights and weights["w_new"].ndim == 2 else 0
    want: dict[str, tuple[int, ...]] = {"w_new": (f1, 9), "w_obs": (k, f1, 9 * k), "w_act": (m, f1, 9 * m),
                                        "b1": (f1, 1), "b_last": ()}
    width = f1
    for i in range(middle_layers(weights)):
        wt = weights.get(f"mid{i}")
        if wt is None or wt.ndim != 2 or wt.shape[1] != 9 * width + 1:
            raise fail(f"mid{i}", f"expected (F, {9 * width + 1}), got {None if wt is None else wt.shape}")
        width = wt.shape[0]
    want["w_last"] = (9, width)
    left = weights.get("left")
    modes = left.shape[1] if left is not None and left.ndim == 2 else -1
    want["left"], want["right"] = (n, modes), (modes, n)
    for name, shape in want.items():
        if name not in weights or weights[name].shape != shape:
            raise fail(name, f"expected shape {shape}, got {weights[name].shape if name in weights else 'none'}")
    rec = weights.get("reconstructor")
    if rec is not None and (rec.ndim != 2 or rec.shape[0] != n):
        raise fail("reconstructor", f"expected ({n}, n_signals), got {rec.shape}")
    return {"k": k, "m": m, "grid_shape": grid_shape, "index": index, **scalars}
