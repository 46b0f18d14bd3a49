"""Record a run of any loop as :class:`~po4ao.run.telemetry.LoopTelemetry`, through the public loop protocol only.

:class:`TelemetryRecorder` is an :class:`~po4ao.loop.AOLoop` around another: every call passes through, and each
``step(v_t)`` is recorded with the signals ``s_t`` that ``v_t`` answers (the ones the previous call returned). Other
attributes (a simulator's capabilities and handles) are the wrapped loop's, so anything that drives the loop can drive
the recorder instead:

    tel = record_telemetry(loop, IntegratorController(loop.model, 0.5), frames=5000, seed=7)   # any AOLoop
    with recording(loop) as rec:                                   # ``po4ao run --telemetry``
        run_controller(rec, controller, frames, seed, eval_frames)
    write_aot(rec.telemetry(controller="integrator", gain=0.5), "run.fits")

On our simulated bench the record also carries the atmosphere, the configuration, the sensor kind, the actuator pitch
and the true residual of each frame (reports only). A frame measured in the sensor's recapture mode (another sensor's
signals) or moved by a reference that bypasses ``step`` is refused: the record is one sensor's closed loop.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

from po4ao.control.controllers import LoopController
from po4ao.loop import AOLoop, Diagnostics, LoopModel
from po4ao.run.telemetry import Atmosphere, LoopTelemetry, TelemetryError


class TelemetryRecorder:
    """Records the loop ``loop`` frame by frame (implements ``AOLoop``; other attributes are ``loop``'s)."""

    def __init__(self, loop: AOLoop) -> None:
        self.loop = loop
        self.model: LoopModel = loop.model
        self.replayable = bool(getattr(loop, "replayable", False))
        self.seed: int | None = None
        self._signals: list[np.ndarray] = []
        self._commands: list[np.ndarray] = []
        self._truth: list[float] = []
        self._pending: np.ndarray | None = None
        self._pending_truth = float("nan")
        self._initial: np.ndarray | None = None

    def __getattr__(self, name: str) -> Any:  # only called for what this class does not define
        if name == "loop":
            raise AttributeError(name)
        return getattr(self.loop, name)

    @property
    def command(self) -> np.ndarray:
        return self.loop.command

    @property
    def frames(self) -> int:
        return len(self._commands)

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Reset the loop; the record starts anew from its first frame."""
        signals = self.loop.reset(seed=seed)
        self.seed = seed
        self._signals, self._commands, self._truth = [], [], []
        self._initial = np.array(self.loop.command, dtype=np.float64)
        self._take(signals)
        return signals

    def step(self, command: np.ndarray) -> np.ndarray:
        if self._pending is None:
            raise TelemetryError("telemetry: the recorder was stepped before a reset (it records from a reset on)")
        self._signals.append(self._pending)
        self._commands.append(np.array(command, dtype=np.float64))
        self._truth.append(self._pending_truth)
        signals = self.loop.step(command)
        self._take(signals)
        return signals

    def instantaneous(self) -> Any:
        raise TelemetryError("telemetry: the reference moves the bench by itself (no command is sent): its frames are "
                             "not a closed loop's record")

    def _take(self, signals: np.ndarray) -> None:
        if getattr(self.loop, "modulated", False):
            raise TelemetryError(f"telemetry: frame {len(self._commands)} was measured in the sensor's recapture mode "
                                 "(another sensor's signals); a record holds one sensor's closed loop")
        self._pending = np.array(signals, dtype=np.float32)
        self._pending_truth = float("nan")
        if isinstance(self.loop, Diagnostics):
            self._pending_truth = float(self.loop.diagnostics().get("residual_rms_nm", np.nan))

    def telemetry(self, controller: str = "unknown", gain: float | None = None) -> LoopTelemetry:
        """The frames recorded since the last reset (each a command sent and the signals it answered)."""
        if not self._commands:
            raise TelemetryError("telemetry: no frame recorded (reset the loop, then step it)")
        truth = np.asarray(self._truth)
        extra: dict[str, Any] = {}
        cfg = _bench_config(self.loop)
        if cfg is not None:
            extra = {"atmosphere": Atmosphere.from_config(cfg.atmosphere), "config": cfg.to_dict(),
                     "sensor": cfg.wfs.kind, "actuator_pitch_m": cfg.dm.pitch_m, "name": f"po4ao {cfg.preset}"}
        return LoopTelemetry(signals=np.stack(self._signals), commands=np.stack(self._commands), model=self.model,
                             initial_command=self._initial, controller=controller, gain=gain,
                             truth_residual_rms_nm=truth if np.isfinite(truth).all() else None, seed=self.seed,
                             **extra)


def _bench_config(loop: AOLoop) -> Any:
    """The configuration of our simulated bench (None for any other loop)."""
    from po4ao.config import Config

    cfg = getattr(loop, "cfg", None)
    return cfg if isinstance(cfg, Config) else None


def _describe(controller: Any) -> tuple[str, float | None]:
    law = getattr(controller, "law", controller)
    gain = getattr(controller, "gain", getattr(law, "gain", None))
    return str(getattr(controller, "name", "unknown")), None if gain is None else float(gain)


@contextmanager
def recording(loop: AOLoop) -> Iterator[TelemetryRecorder]:
    """A recorder around ``loop``: drive it instead of ``loop`` inside the block, and every frame is recorded."""
    yield TelemetryRecorder(loop)


def record_telemetry(loop: AOLoop, controller: Any, frames: int, seed: int | None = None,
                     progress: bool = False) -> LoopTelemetry:
    """Run ``controller`` for ``frames`` frames from a reset (``seed``'s realisation on a replayable loop) and return
    the record.

    ``controller``: a :class:`~po4ao.control.controllers.LoopController` (signals in, commands out), or a bare law on the
    actuator grid's image (:class:`~po4ao.control.Controller`), which is wrapped in one. Either runs through the one
    frame path (:func:`po4ao.run_loop`). The controller's ``name`` and ``gain`` are recorded.
    """
    if not 1 <= int(frames) <= 10**8:
        raise ValueError(f"frames: must be in [1, 1e8], got {frames}")
    name, gain = _describe(controller)
    from po4ao.run.frames import loop_of, run_loop

    loop = loop_of(loop)  # a Gymnasium adapter: record the loop inside it
    if not isinstance(controller, LoopController):
        if not hasattr(controller, "act"):
            raise TypeError(f"controller: a loop is driven by a LoopController (signals in, commands out) or a law "
                            f"with act(), got {type(controller).__name__}")
        controller = LoopController(loop.model, controller)
    rec = TelemetryRecorder(loop)
    run_loop(rec, controller, int(frames), seed=seed, progress=progress)
    return rec.telemetry(name, gain)
