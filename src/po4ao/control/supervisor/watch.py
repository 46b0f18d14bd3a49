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
* but a loop the integrator *holds* above its level is not lost: the conditions changed (the seeing worsened, the
  wind rose) and the level with them. Held: over the ``lost_frames`` judged, the power did not grow (the second
  half's mean at most ``STEADY_GROWTH`` times the first's, and at most ``HELD_RATIO`` times the level), no
  actuator reached the stroke, and the command is of its usual size (at most ``command_ratio`` times its RMS under
  the plain integrator). Then the level is measured anew and the mirror is left alone. Flattening it there costs
  more than it saves: on the coarse 8 m bench at 8 mag,
  after a step from r0 0.15 m to 0.094 m and 1.5x the winds, the integrator held the loop at 29,000 nm^2; judged
  lost against the level before the step, the flattened mirror walked off for 400 frames to 327,000 nm^2, until the
  stroke. The walk-offs measured above sat at the stroke (1.1 um) or grew (to 4.4 um with a 20 um stroke);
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
HELD_RATIO = 10.0
"""A loop held above the level is at most this multiple of it: worse seeing raises a level a few times (r0 halved:
about 3.2x the fitting and servo errors), a walk-off far more (the leaky walk-off above: 740 nm against 108)."""
STEADY_GROWTH = 1.25
"""A loop above the level holds steady while the mean power of the last half of the frames judged is at most this
multiple of the first half's. The walk-off above grew 1.4x from one 25 frames to the next; the mean of 25 frames of a
held loop's power varies by a few percent."""


class PowerWatch:
    """Frames in a row the loop has been above the integrator's level (or at the stroke) under the fallback."""

    def __init__(self, cfg: SupervisorConfig, stroke: float) -> None:
        self.cfg, self.stroke = cfg, float(stroke)
        self._powers = np.zeros(cfg.lost_frames)
        """The run's last ``lost_frames`` capped powers (a ring, by ``run``)."""
        self.reset()

    def reset(self) -> None:
        self.ema: float | None = None
        self.run = 0
        self.stroke_in_run = False
        """An actuator was at the stroke in one of the run's frames."""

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
        if bad:
            self.stroke_in_run = self.stroke_in_run or at_stroke
            self._powers[self.run % cfg.lost_frames] = capped
            self.run += 1
        else:
            self.run, self.stroke_in_run = 0, False
        return bad

    @property
    def lost(self) -> bool:
        return self.run >= self.cfg.lost_frames

    def steady(self, reference: float) -> bool:
        """Over the last ``lost_frames`` frames of the run the power did not grow and ended within ``HELD_RATIO`` times
        ``reference`` (the last half's mean), and no actuator was at the stroke: the loop is held, at a level of its
        own."""
        n = self.cfg.lost_frames
        if self.run < n or self.stroke_in_run or n < 2:
            return False
        last = np.roll(self._powers, -(self.run % n))  # oldest first
        half = n // 2
        first, second = float(last[:half].mean()), float(last[half:].mean())
        return second <= STEADY_GROWTH * first and second <= HELD_RATIO * reference  # (the first half may hold a spike)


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
