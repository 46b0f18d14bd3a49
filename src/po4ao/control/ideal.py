"""The 'no noise, no temporal error' reference of the paper (section 6.1)."""

from __future__ import annotations

from typing import Any

import numpy as np


class InstantaneousReference:
    """Corrects each frame instantaneously with the noiseless sensor (:meth:`po4ao.sim.SimulatedLoop.instantaneous`).
    It needs the bench's truth, so no real system could run it: it is not a law that decides a command but a loop the
    simulator corrects by itself (:meth:`loop_of`), stepped through the same frame path with this law's zero
    increment (the command it is sent is ignored)."""

    def __init__(self) -> None:
        self.name = "ideal"

    def loop_of(self, loop: Any) -> Any:
        """``loop`` corrected by the simulator itself, frame by frame (:class:`~po4ao.loop.AOLoop`)."""
        make = getattr(loop, "instantaneous", None)
        if make is None:
            raise ValueError("the instantaneous reference needs a simulator's truth (po4ao.sim.SimulatedLoop)")
        return make()

    def reset(self) -> None:
        pass

    def observe(self, obs: np.ndarray, action: np.ndarray) -> None:
        pass  # no history: each frame is corrected from the truth

    def act(self, obs: np.ndarray) -> np.ndarray:
        return np.zeros_like(obs)
