"""``AOLoop``: what po4ao needs of an AO loop, yours or ours.

A loop is anything that takes an absolute mirror command and returns the next frame's sensor signals, and knows
its own :class:`~po4ao.loop.model.LoopModel`. That is all a controller, a tuner, the supervisor or the training
uses. Everything else a loop may offer is an optional *capability*, stated by implementing its protocol:

* :class:`Modulation`: the sensor can switch to a recapture mode (a non-modulated pyramid modulated), with
  :attr:`LoopModel.recapture_reconstructor` for its signals. Used by the supervisor to recapture a lost loop.
* :class:`Diagnostics`: the loop knows the truth of a frame (the true residual, a science image). A simulator
  can; a bench cannot. It is recorded for reports only, never used to decide anything.

And one stated fact: ``replayable``. A simulator that, reset with the same seed, replays the same turbulence and
noise lets a comparison run two controllers on the very same realisation. A telescope cannot: on such a loop every
score is measured on the loop as it runs, one window after another.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from po4ao.loop.model import LoopModel


@runtime_checkable
class AOLoop(Protocol):
    """An AO loop driven frame by frame.

    Each :meth:`step` is one frame: the command sent now starts to act ``model.delay_frames`` frames after the
    measurement it was computed from (the loop's own delay line: a bench has it in hardware), and the signals
    returned are the sensor's measurement of the next frame.
    """

    model: LoopModel
    """The loop's calibration and timing."""
    replayable: bool
    """True if ``reset(seed=S)`` replays the same turbulence and noise for the same S (a simulator)."""

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Start a run (a replayable loop from ``seed``'s realisation; a bench ignores it) and return the
        signals of its first frame. The command already on the mirror is :attr:`command` (a loop may start
        closed)."""
        ...

    def step(self, command: np.ndarray) -> np.ndarray:
        """Send ``command`` ((n_act,) absolute, in the model's unit) and return the next frame's signals."""
        ...

    @property
    def command(self) -> np.ndarray:
        """The command last sent (or the one the loop started with), (n_act,) in the model's unit."""
        ...


@runtime_checkable
class Modulation(Protocol):
    """A loop whose sensor can switch to its recapture mode (e.g. a non-modulated pyramid, modulated)."""

    @property
    def modulated(self) -> bool: ...

    def set_modulated(self, on: bool) -> None:
        """Switch from the next measurement on; the signals are then read with the recapture reconstructor."""
        ...


@runtime_checkable
class Diagnostics(Protocol):
    """A loop that knows the truth of its frames (a simulator). For reports only."""

    def diagnostics(self, science: bool = False) -> dict[str, Any]:
        """Truth of the current frame: ``residual_rms_nm`` at least; with ``science`` also a science exposure
        (``science``, ``strehl``) and whatever else the loop measures."""
        ...

    def facts(self) -> dict[str, Any]:
        """What the loop knows of itself for a report (geometry, how it started), JSON-ready."""
        ...
