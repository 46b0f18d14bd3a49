"""The 'no noise, no temporal error' reference of the paper (section 6.1)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from ..env import LoopEnv


class InstantaneousReference:
    """Corrects each frame instantaneously with the noiseless sensor (:meth:`po4ao.sim.SimulatedLoop.step_instantaneous`).
    It needs the bench's truth, so it is a :class:`~po4ao.control.BenchDriver`, not a controller a real system
    could run."""

    def __init__(self) -> None:
        self.name = "ideal"

    def reset(self) -> None:
        pass

    def observe(self, obs: np.ndarray, action: np.ndarray) -> None:
        pass  # no history: each frame is corrected from the truth

    def drive(self, env: LoopEnv) -> tuple[np.ndarray, float, dict[str, Any]]:
        step = getattr(env.loop, "step_instantaneous", None)
        if step is None:
            raise ValueError("the instantaneous reference needs a simulator's truth (po4ao.sim.SimulatedLoop)")
        obs, reward, _, _, info = env.absorb(step())
        return obs, reward, info
