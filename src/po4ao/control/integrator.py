"""The classical integrator ``v_t = leak * v_{t-1} + g C w_t`` (the environment applies the leak)."""

from __future__ import annotations

import numpy as np


class Integrator:
    """Integrator with gain ``gain``: its differential command is ``g * o_t`` (``o_t = C w_t``)."""

    def __init__(self, gain: float) -> None:
        if not 0 < gain <= 2:
            raise ValueError(f"gain: must be in (0, 2], got {gain}")
        self.gain = float(gain)
        self.name = "integrator"

    def reset(self) -> None:
        pass

    def observe(self, obs: np.ndarray, action: np.ndarray) -> None:
        pass

    def act(self, obs: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """``g o_t`` (float32), written into ``out`` (a float32 array of the observation's shape) if given: a frame
        of a real-time computer then allocates nothing."""
        if out is None:
            return (self.gain * np.asarray(obs)).astype(np.float32)
        return np.multiply(np.asarray(obs), self.gain, out=out, casting="same_kind")
