"""The real-time computer's command stage: a controller's increment becomes the absolute command sent.

``v_t = clip(leak v_{t-1} + a_t, -stroke, stroke)``. Every controller here outputs increments (the integrator's
``g o_t``, PO4AO's projected action, the supervisor's choice between them), and both the Gymnasium environment
and the public controllers turn them into commands here, so the two paths compute the same numbers.
"""

from __future__ import annotations

import numpy as np

from po4ao.loop.model import LoopModel


def next_command(previous: np.ndarray, increment: np.ndarray, leak: float, stroke: float) -> np.ndarray:
    """``clip(leak v_{t-1} + a_t, -stroke, stroke)``: the one definition of the command's evolution, used by the
    stage below and by the supervisor's memory of the mirror (which asks what a proposed increment would send)."""
    return np.clip(leak * previous + increment, -stroke, stroke)


class CommandStage:
    """Holds the command last sent and applies the leak and the stroke to each increment."""

    def __init__(self, model: LoopModel, command: np.ndarray | None = None) -> None:
        self.model = model
        self._v = np.zeros(model.n_actuators)
        self.reset(command)

    def reset(self, command: np.ndarray | None = None) -> None:
        """Start from ``command`` (the one on the mirror; flat if None)."""
        if command is None:
            self._v = np.zeros(self.model.n_actuators)
            return
        v = np.asarray(command, dtype=np.float64)
        if v.shape != (self.model.n_actuators,) or not np.all(np.isfinite(v)):
            raise ValueError(f"command: needs {self.model.n_actuators} finite actuator values, got shape {v.shape}")
        self._v = v.copy()

    @property
    def command(self) -> np.ndarray:
        """The command last sent, (n_act,) float64 in the model's unit (a copy)."""
        return self._v.copy()

    def apply(self, increment: np.ndarray) -> np.ndarray:
        """The next command for the increment ``a_t`` ((n_act,) in the model's unit); returns it (a copy)."""
        m = self.model
        self._v = next_command(self._v, np.asarray(increment, dtype=np.float64), m.leak, m.stroke)
        return self._v.copy()
