"""The one way to put a learned controller under the supervisor on a loop: PO4AO's torch agent in training and
evaluation, and the numpy step an RTC runs (:mod:`po4ao.rtc.supervised`), get the same checks with the same
settings."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from po4ao.config import SupervisorConfig
from po4ao.control.integrator import Integrator
from po4ao.control.supervisor.core import Supervisable, Supervisor
from po4ao.control.supervisor.watch import command_coefficients
from po4ao.loop import LoopModel


def image_power(model: LoopModel) -> Callable[[np.ndarray], float]:
    """An observation image -> its power in the model's metric (:meth:`LoopModel.power`)."""
    grid = model.grid

    def power(img: np.ndarray) -> float:
        return float(model.power(grid.to_vector(img)))

    return power


def supervise(primary: Supervisable, model: LoopModel, cfg: SupervisorConfig, gain: float,
              handed_over: bool = False, level: float | None = None) -> Supervisor:
    """``primary`` under watch on ``model``'s loop, the integrator of ``gain`` as its fallback. ``handed_over``: the
    hand-over was earned already (in training), so a version that trips is given back after its hold-off;
    ``level``: an integrator level (the loop's unit squared) measured earlier, used until this run has its own."""
    sup = Supervisor(primary, Integrator(gain), cfg, model.stroke, model.leak, model.delay_frames, cfg.recapture_gain,
                     command_coefficients(model) if cfg.recapture_frames else None, image_power(model))
    sup.accepted_once = bool(handed_over)
    sup.primed_level = level
    return sup


class SupervisedLaw:
    """What a law built around a supervisor (PO4AO's training, the streamed numpy frame) hands on to it: the
    recapture request, the mirror's command, the history of frames another controller drove. Subclasses set
    :attr:`supervisor`."""

    supervisor: Supervisor

    @property
    def modulation_request(self) -> bool:
        """The supervisor's request for the sensor's recapture mode (passed on by whoever steps the loop)."""
        return self.supervisor.modulation_request

    def sync_command(self, command: np.ndarray) -> None:
        """The mirror's command changed outside the loop: the supervisor tracks it from now on."""
        self.supervisor.sync_command(command)

    @property
    def initial_command(self) -> np.ndarray | None:
        """The command image the supervisor starts from at a reset (None: unknown)."""
        return self.supervisor.initial_command

    @initial_command.setter
    def initial_command(self, image: np.ndarray | None) -> None:
        self.supervisor.initial_command = image

    def observe(self, obs: np.ndarray, action: np.ndarray) -> None:
        self.supervisor.observe(obs, action)

    def prepare(self) -> None:
        """The primary's next-frame work that needs no new signals (:meth:`Supervisor.prepare`)."""
        self.supervisor.prepare()

    def amend_applied(self, increment: np.ndarray) -> None:
        """The previous frame's increment as the mirror got it (:meth:`Supervisor.amend_applied`)."""
        self.supervisor.amend_applied(increment)
