"""The supervisor's judgement of the loop itself, while the fallback drives: is it lost?

A learned controller can leave the loop where the integrator cannot bring it back: the mirror walked out of the
sensor's capture range (measured on an 8 m, 0.4 m-pitch bench with a modulated pyramid: a policy-like walk-off to
about 1.1 um RMS, handed back to the integrator at gain 1, stayed at 1.0-1.4 um for 1500 frames with the mirror
at its stroke; with a 20 um stroke it grew to 4.4 um; flattened and closed again, it was back at 108 nm within 50
frames). Two signs, both of them things a real-time computer has:

* the observed power: the frame's and its running mean (time constant ``ema_frames``) both above ``trip_ratio``
  times the integrator's level, or the mirror at ``stroke_fraction`` of its stroke, for ``lost_frames`` frames in a
  row. The frame's own power must be high too: a loop the integrator is bringing back (after a few frames of
  extra delay, when a real-time computer was late and the mirror held) falls below the bound within frames, while
  the running mean still remembers the spike (measured at 1 kHz: seven frames late in a row gave a spike of 3.7x
  the level in RMS; the running mean stayed above twice the level for 50 frames, and the mirror was flattened,
  20 times in 300,000 frames, each a worse transient than the one it answered);
* for a non-modulated pyramid, whose saturated signal reads a residual of the usual size, the command itself:
  its controlled-mode coefficients, squared and each in units of its mean square while the plain integrator held
  the loop, averaging beyond ``lost_ratio`` (:class:`CommandLooks`).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

import numpy as np

from po4ao.config import SupervisorConfig
from po4ao.loop import LoopModel

LOOK_EVERY = 10
"""Frames between two looks at the command's modes for a lost loop (the statistic is one dense product)."""


class PowerWatch:
    """Frames in a row the loop has been above the integrator's level (or at the stroke) under the fallback."""

    def __init__(self, cfg: SupervisorConfig, stroke: float) -> None:
        self.cfg, self.stroke = cfg, float(stroke)
        self.reset()

    def reset(self) -> None:
        self.ema: float | None = None
        self.run = 0

    def update(self, power: float, reference: float, command: np.ndarray | None) -> bool:
        """One fallback frame of observed ``power``; whether this frame is a lost one (it and the running mean above
        the level, or the mirror at its stroke)."""
        cfg = self.cfg
        capped = min(power, cfg.spike_ratio * reference)
        self.ema = capped if self.ema is None else self.ema + (capped - self.ema) / cfg.ema_frames
        at_stroke = command is not None and max(float(command.max()), -float(command.min())) \
            >= cfg.stroke_fraction * self.stroke
        bound = cfg.trip_ratio * reference
        bad = (self.ema > bound and capped > bound) or at_stroke
        self.run = self.run + 1 if bad else 0
        return bad

    @property
    def lost(self) -> bool:
        return self.run >= self.cfg.lost_frames


class CommandLooks:
    """The command's coordinates (squared) in units of their usual values under the plain integrator."""

    def __init__(self, cfg: SupervisorConfig, coefficients: Callable[[np.ndarray], np.ndarray] | None) -> None:
        self.cfg = cfg
        self.coefficients = coefficients or (lambda c: np.asarray(c, dtype=np.float64).reshape(-1))
        self._looks: deque[np.ndarray] = deque(maxlen=cfg.reference_frames)
        self._sum: np.ndarray | None = None
        self.run = 0
        """Looks in a row at which the fallback's command was beyond ``lost_ratio``."""

    def clear(self) -> None:
        self._looks.clear()
        self._sum = None
        self.run = 0

    def look(self, command: np.ndarray) -> np.ndarray:
        return np.square(self.coefficients(command))

    def keep(self, look: np.ndarray) -> None:
        """A look at the plain integrator's command: part of what is usual."""
        if self._sum is None:
            self._sum = np.zeros_like(look)
        if len(self._looks) == self._looks.maxlen:
            self._sum -= self._looks[0]
        self._looks.append(look)
        self._sum += look

    def score(self, look: np.ndarray) -> float | None:
        """Mean over the coordinates of ``look`` in units of their mean under the plain integrator: about 1 while
        the loop holds. None before 10 looks."""
        if self._sum is None or len(self._looks) < 10:
            return None
        usual = self._sum / len(self._looks)
        return float(np.mean(look / np.maximum(usual, 1e-12 * float(usual.max()) + 1e-300)))

    def judge(self, look: np.ndarray) -> tuple[bool, float | None]:
        """(lost, score) after a look at the fallback's command: lost once it has been beyond ``lost_ratio`` at
        every look over the last ``lost_frames`` frames."""
        s = self.score(look)
        if s is None:
            return False, None
        self.run = self.run + 1 if s > self.cfg.lost_ratio else 0
        return self.run * LOOK_EVERY >= self.cfg.lost_frames, s


def command_coefficients(model: LoopModel) -> Callable[[np.ndarray], np.ndarray]:
    """A command image -> its coefficients on the model's controlled modes (in the model's inner product: nm RMS
    over the pupil for our bench's KL modes). One (n_modes, n_act) float32 product a call."""
    w = model.analysis.astype(np.float32)
    grid = model.grid

    def coefficients(command: np.ndarray) -> np.ndarray:
        return (w @ grid.to_vector(np.asarray(command, dtype=np.float32))).astype(np.float64)

    return coefficients
