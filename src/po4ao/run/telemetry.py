"""A loop's telemetry, checked field by field.

:class:`LoopTelemetry` is one run of a loop as its real-time computer saw it: the sensor signals ``s_t`` of each
frame, the absolute command ``v_t`` sent in answer to them (the loop model's unit), the
:class:`~po4ao.loop.LoopModel` (reconstructor, modal basis, valid actuators, delay, leak, stroke, frame rate), the
atmosphere where it is known (a simulated bench's configuration; None from a foreign loop), the controller and its
gain, and a simulator's truth for reports only. :func:`~po4ao.run.aot.write_aot` and
:func:`~po4ao.run.aot.read_aot` round-trip all of it as an AOT file (:mod:`po4ao.run.aot`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from po4ao.errors import UserError
from po4ao.loop import LoopModel

_SENSORS = ("pyramid", "ideal", "shack-hartmann", "unknown")


class TelemetryError(UserError, ValueError):
    """A telemetry record or file is bad or unreadable; the message names the file and the field."""


@dataclass(frozen=True)
class Atmosphere:
    """Turbulence parameters where they are known (a simulated bench's configuration); one entry per layer."""

    r0_m: float
    """Fried parameter of the whole profile at ``r0_wavelength_m`` (m)."""
    L0_m: float
    """Outer scale (m), the same for every layer."""
    heights_m: tuple[float, ...]
    cn2_fractions: tuple[float, ...]
    wind_speeds_mps: tuple[float, ...]
    wind_directions_deg: tuple[float, ...]
    """The bench's convention: where the wind blows from, degrees from +x towards +y in the pupil (not North/East)."""
    r0_wavelength_m: float = 500e-9

    @classmethod
    def from_config(cls, atm: Any) -> Atmosphere:
        """From a :class:`~po4ao.config.AtmosphereConfig`."""
        return cls(float(atm.r0_m), float(atm.L0_m), tuple(map(float, atm.heights_m)),
                   tuple(map(float, atm.cn2_fractions)), tuple(map(float, atm.wind_speeds_mps)),
                   tuple(map(float, atm.wind_directions_deg)), float(atm.r0_wavelength_m))


@dataclass(eq=False)
class LoopTelemetry:
    """One run of a loop, frame by frame: ``commands[t]`` is the command sent in answer to ``signals[t]``."""

    signals: np.ndarray
    """(T, n_signals) the sensor signals of each frame (float32, the sensor's unit)."""
    commands: np.ndarray
    """(T, n_act) the absolute command sent each frame, in ``model.unit`` (float64)."""
    model: LoopModel
    initial_command: np.ndarray | None = None
    """(n_act,) the command on the mirror before frame 0 (None: unknown; the first increment is then unknown)."""
    atmosphere: Atmosphere | None = None
    controller: str = "unknown"
    gain: float | None = None
    """The integrator gain of the controller that drove (None: not an integrator, or unknown)."""
    sensor: str = "unknown"
    """``pyramid``, ``ideal``, ``shack-hartmann`` or ``unknown``."""
    truth_residual_rms_nm: np.ndarray | None = None
    """(T,) a simulator's true residual RMS of each frame (nm): for reports only, never for learning."""
    seed: int | None = None
    name: str = "po4ao"
    config: dict[str, Any] | None = None
    """The simulated bench's configuration (``Config.to_dict()``), JSON-ready."""
    actuator_pitch_m: float | None = None
    """The mirror's actuator pitch (m), where known: the actuator coordinates are then in metres."""

    def __post_init__(self) -> None:
        m = self.model
        if not isinstance(m, LoopModel):
            raise TelemetryError(f"model: must be a LoopModel, got {type(m).__name__}")
        self.signals = _frames(self.signals, "signals", m.n_signals, np.float32)
        self.commands = _frames(self.commands, "commands", m.n_actuators, np.float64)
        if self.commands.shape[0] != self.signals.shape[0]:
            raise TelemetryError(f"commands: {self.commands.shape[0]} frames for {self.signals.shape[0]} frames of "
                                 "signals (one command per frame)")
        if self.initial_command is not None:
            self.initial_command = _frames(np.asarray(self.initial_command)[None], "initial_command",
                                           m.n_actuators, np.float64)[0]
        if self.truth_residual_rms_nm is not None:
            t = np.asarray(self.truth_residual_rms_nm, dtype=np.float64)
            if t.shape != (self.frames,):
                raise TelemetryError(f"truth_residual_rms_nm: expected {self.frames} values, got shape {t.shape}")
            self.truth_residual_rms_nm = t
        if self.config is not None:
            try:  # JSON-ready, and as it reads back (tuples become lists)
                self.config = json.loads(json.dumps(self.config))
            except (TypeError, ValueError) as exc:
                raise TelemetryError(f"config: must be JSON-ready ({str(exc)[:80]})") from None
            if not isinstance(self.config, dict):
                raise TelemetryError("config: must be a mapping")
        if self.sensor not in _SENSORS:
            raise TelemetryError(f"sensor: must be one of {', '.join(_SENSORS)}, got {str(self.sensor)[:40]!r}")
        if self.gain is not None and not (math.isfinite(self.gain) and self.gain > 0):
            raise TelemetryError(f"gain: must be a finite number > 0 or None, got {self.gain!r}")
        for name in ("controller", "name"):
            text = getattr(self, name)
            if not (isinstance(text, str) and text.isascii() and text.isprintable() and 0 < len(text) <= 64):
                raise TelemetryError(f"{name}: must be 1 to 64 printable ASCII characters, got {str(text)[:40]!r}")

    @property
    def frames(self) -> int:
        return int(self.signals.shape[0])

    @property
    def frame_rate_hz(self) -> float:
        return self.model.frame_rate_hz

    def observations(self) -> np.ndarray:
        """(T, n_act) ``o_t = R s_t`` (float32, command units), as :meth:`LoopModel.observe` computes it."""
        return self.signals @ self.model.reconstructor.T


def _frames(value: Any, name: str, width: int, dtype: type) -> np.ndarray:
    a = np.asarray(value)
    if a.ndim != 2 or a.shape[1] != width or a.shape[0] < 1 or a.dtype.kind not in "fiu":
        raise TelemetryError(f"{name}: expected a real (T, {width}) array with T >= 1, got {a.dtype} of shape "
                             f"{a.shape}")
    if not np.all(np.isfinite(a)):
        raise TelemetryError(f"{name}: holds NaN or infinite values")
    return np.ascontiguousarray(a, dtype=dtype)
