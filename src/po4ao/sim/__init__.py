"""Our simulated bench: the hcipy optics (:mod:`.optics`, the only place hcipy is imported), its calibration
(:mod:`.calibration`), and the bench as one :class:`~po4ao.loop.AOLoop` among others (:mod:`.loop`:
:class:`SimulatedLoop`, replayable, with the truth only reports read)."""

from po4ao.sim.loop import (
    NM,
    NonFiniteCommand,
    SimEnv,
    SimulatedLoop,
    loop_model,
    make_env,
    make_loop,
    needs_modulated_reconstructor,
)
from po4ao.sim.reference import InstantaneousLoop

__all__ = ["NM", "InstantaneousLoop", "NonFiniteCommand", "SimEnv", "SimulatedLoop", "loop_model", "make_env",
           "make_loop", "needs_modulated_reconstructor"]
