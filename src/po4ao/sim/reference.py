"""The paper's 'no noise, no temporal error' reference as a loop of its own (section 6.1)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from po4ao.sim.optics import ScienceCamera


class InstantaneousLoop:
    """The paper's 'no noise, no temporal error' reference as a loop: each :meth:`step` ignores the command it is
    sent and corrects the frame with the noiseless sensor (:meth:`SimulatedLoop.step_instantaneous`). Only a
    simulator can: it reads the truth. Its frames are the simulator's (the same turbulence, the same diagnostics)."""

    replayable = True

    def __init__(self, sim: Any) -> None:
        self.sim = sim
        """The :class:`~po4ao.sim.SimulatedLoop` it corrects (typed loosely: that module builds this one)."""
        self.model = sim.model

    @property
    def command(self) -> np.ndarray:
        return self.sim.command

    @property
    def science(self) -> ScienceCamera | None:
        return self.sim.science

    def reset(self, seed: int | None = None) -> np.ndarray:
        return self.sim.reset(seed=seed)

    def step(self, command: np.ndarray) -> np.ndarray:
        return self.sim.step_instantaneous()

    def diagnostics(self, science: bool = False) -> dict[str, Any]:
        return self.sim.diagnostics(science)

    def facts(self) -> dict[str, Any]:
        return self.sim.facts()
