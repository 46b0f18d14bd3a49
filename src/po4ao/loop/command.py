"""The real-time computer's command stage: a controller's increment becomes the absolute command sent.

``v_t = clip(leak v_{t-1} + a_t, -stroke, stroke)``. Every controller here outputs increments (the integrator's
``g o_t``, PO4AO's projected action, the supervisor's choice between them), and both the Gymnasium environment
and the public controllers turn them into commands here, so the two paths compute the same numbers.
"""

from __future__ import annotations

import math

import numpy as np

from po4ao.loop.model import LoopModel


def all_finite(a: np.ndarray) -> bool:
    """Whether ``a`` holds no NaN or infinity: its sum is finite (nothing allocated), or, where that sum overflowed,
    every element is."""
    return math.isfinite(float(np.sum(a))) or bool(np.all(np.isfinite(a)))


def square_sum(a: np.ndarray, scratch: np.ndarray | None = None) -> float:
    """``sum(a**2)`` (``np.sum(np.square(a))``, the same number), squared into ``scratch`` if given (a float64 array of
    ``a``'s shape; it may be ``a`` itself), so that nothing is allocated."""
    if scratch is None:
        return float(np.sum(np.square(a)))
    return float(np.sum(np.square(a, out=scratch)))


def next_command(previous: np.ndarray, increment: np.ndarray, leak: float, stroke: float,
                 out: np.ndarray | None = None) -> np.ndarray:
    """``clip(leak v_{t-1} + a_t, -stroke, stroke)``: the one definition of the command's evolution, used by the
    stage below and by the supervisor's memory of the mirror (which asks what a proposed increment would send).
    ``out``: a float64 array of ``previous``'s shape to write it into (it may be ``previous`` itself), so that a
    frame allocates nothing; the numbers are the same either way."""
    if out is None:
        return np.clip(leak * previous + increment, -stroke, stroke)
    np.multiply(previous, leak, out=out)
    np.add(out, increment, out=out)
    return np.clip(out, -stroke, stroke, out=out)


class CommandStage:
    """Holds the command last sent and applies the leak and the stroke to each increment."""

    def __init__(self, model: LoopModel, command: np.ndarray | None = None) -> None:
        self.model = model
        self._v = np.zeros(model.n_actuators)
        self._increment = np.zeros(model.n_actuators)
        self.reset(command)

    def reset(self, command: np.ndarray | None = None) -> None:
        """Start from ``command`` (the one on the mirror; flat if None)."""
        if command is None:
            self._v[:] = 0
            return
        v = np.asarray(command, dtype=np.float64)
        if v.shape != (self.model.n_actuators,) or not np.all(np.isfinite(v)):
            raise ValueError(f"command: needs {self.model.n_actuators} finite actuator values, got shape {v.shape}")
        self._v[:] = v

    @property
    def command(self) -> np.ndarray:
        """The command last sent, (n_act,) float64 in the model's unit (a copy)."""
        return self._v.copy()

    def apply(self, increment: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The next command for the increment ``a_t`` ((n_act,) in the model's unit); returns it (a copy, or written
        into ``out``: then nothing is allocated)."""
        m = self.model
        np.copyto(self._increment, increment)
        next_command(self._v, self._increment, m.leak, m.stroke, out=self._v)
        if out is None:
            return self._v.copy()
        np.copyto(out, self._v)
        return out
