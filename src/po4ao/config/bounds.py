"""What every config section is checked with: :class:`ConfigError`, the bounds declared beside each field
(:func:`bounded`, :class:`Bounds`) and the one validator that reads them (:func:`_bounds`), the few hand-written
checks for what no single field can say, and the shared floors."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any

from po4ao.errors import UserError


class ConfigError(UserError, ValueError):
    """A configuration value is missing, unknown or out of range."""


def _check(cond: bool, name: str, msg: str) -> None:
    if not cond:
        raise ConfigError(f"{name}: {msg}")


def _finite(section: Any, prefix: str) -> None:
    """Every number of a section (and of its tuples) is finite; ``nan``/``inf`` never reach the bench."""
    for f in fields(section):
        value = getattr(section, f.name)
        values = value if isinstance(value, tuple) else (value,)
        for v in values:
            if isinstance(v, float) and not math.isfinite(v):
                raise ConfigError(f"{prefix}.{f.name}: must be a finite number, got {v}")


def _within(value: float, low: float, high: float, name: str, unit: str = "") -> None:
    _check(low <= value <= high, name, f"must be in [{_fmt(low)}, {_fmt(high)}]{unit}, got {_fmt(value)}")


@dataclass(frozen=True)
class Bounds:
    """What a field may hold, declared beside it (:func:`bounded`) and read by one validator (:func:`_bounds`) and by
    the tests that probe every field at the edges of its range."""

    low: float | None = None
    high: float | None = None
    unit: str = ""
    low_open: bool = False
    high_open: bool = False
    or_zero: bool = False
    """0 is allowed besides the range (e.g. 0 = off)."""
    choices: tuple[str, ...] | None = None

    def describe(self) -> str:
        if self.choices is not None:
            return "must be " + " or ".join(repr(c) for c in self.choices)
        span = (f"{'(' if self.low_open else '['}{_fmt(self.low)}, {_fmt(self.high)}{')' if self.high_open else ']'}"
                f"{self.unit}")
        return f"must be 0 or in {span}" if self.or_zero else f"must be in {span}"

    def admits(self, value: Any) -> bool:
        if self.choices is not None:
            return isinstance(value, str) and value in self.choices
        if self.or_zero and value == 0:
            return True
        lo, hi = self.low, self.high
        above = lo is None or (value > lo if self.low_open else value >= lo)
        below = hi is None or (value < hi if self.high_open else value <= hi)
        return above and below


def bounded(default: Any, **bounds: Any) -> Any:
    """A config field with its default and its :class:`Bounds` (``low``, ``high``, ``unit``, ``low_open``,
    ``high_open``, ``or_zero``, ``choices``)."""
    return field(default=default, metadata={"bounds": Bounds(**bounds)})


def _fmt(v: Any) -> str:
    text = f"{v:g}" if isinstance(v, float) else str(v)
    return text if len(text) <= 24 else text[:20] + "..."  # a 400-digit integer is not printed whole


def _bounds(section: Any, prefix: str) -> None:
    """Every field of ``section`` with declared :class:`Bounds`: the right type (an integer for an int field, a number
    for a float, a string among the choices) and within its range; one :class:`ConfigError` naming the field."""
    hints = _hints(type(section))
    for f in fields(section):
        spec: Bounds | None = f.metadata.get("bounds")
        if spec is None:
            continue
        value, name = getattr(section, f.name), f"{prefix}.{f.name}"
        kind = hints[f.name]
        if spec.choices is None:
            ok_type = (isinstance(value, int) if kind is int else isinstance(value, (int, float))) \
                and not isinstance(value, bool)
            _check(ok_type, name, f"must be {'an integer' if kind is int else 'a number'}, got {value!r:.40}")
        if not spec.admits(value):
            shown = repr(value)[:40] if isinstance(value, str) else _fmt(value)
            raise ConfigError(f"{name}: {spec.describe()}, got {shown}")


def _hints(cls: type) -> dict[str, Any]:
    if cls not in _HINTS:
        import typing

        _HINTS[cls] = typing.get_type_hints(cls)
    return _HINTS[cls]


_HINTS: dict[type, dict[str, Any]] = {}


MAX_LAYERS = 32
"""Atmosphere layers (and other per-item lists) a config may hold."""

# Lower bounds. A field whose zero is refused gets a floor where the value stops meaning anything, so that a
# typo (1e-300 for 1e-3) is refused here instead of ending in a singular matrix or a division by zero later.
MIN_GAIN = 1e-3
"""Integrator gains (and their candidates): below 1e-3 the loop needs thousands of frames to close, i.e. it is
open; the smallest candidate on every preset is 0.05."""
MIN_RATE = 1e-8
"""Adam learning rates: a step under 1e-8 changes a float32 weight of order 1 by less than its rounding."""
NON_MODULATED_SEPARATION = 1.5
"""The least distance between a non-modulated pyramid's pupil images (diameters) that is known to hold the loop."""

MIN_SHARE = 0.01
"""Shares of a record or an episode held out, and other fractions whose zero is refused: under 1 % they hold
a handful of frames or none."""
