"""The one way to put a learned controller under the supervisor on a loop: PO4AO's torch agent in training and
evaluation, and the numpy step an RTC runs (:mod:`po4ao.rtc.supervised`), get the same checks with the same
settings."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from po4ao.config import SupervisorConfig
from po4ao.control.integrator import Integrator
from po4ao.control.supervisor.core import Supervisor
from po4ao.control.supervisor.handover import Supervisable
from po4ao.control.supervisor.watch import command_coefficients
from po4ao.loop import LoopModel
from po4ao.loop.grid import Gather


class ImagePower:
    """An observation image -> its power in the model's metric: the number :meth:`LoopModel.power` gives for the
    image's actuators, computed in preallocated buffers (a frame allocates nothing; a large sparse metric, as on
    the ELT, takes :meth:`LoopModel.power` itself)."""

    def __init__(self, model: LoopModel) -> None:
        self.model, self.grid = model, model.grid
        self._gather = Gather(model.grid)
        w = model.power_operator
        self._w = w if w is None or isinstance(w, np.ndarray) else None
        self._sparse = w is not None and self._w is None
        n = model.n_actuators
        self._o = np.zeros((n, 1))
        self._wo = np.zeros((n, 1))
        self._product = np.zeros(n)

    def __call__(self, img: np.ndarray) -> float:
        img = np.asarray(img)
        if self._sparse or img.shape != self.grid.shape:
            return float(self.model.power(self.grid.to_vector(img)))
        o = self._gather.vector(img, self._o[:, 0])
        if self._w is None:
            return float(np.sum(np.multiply(o, o, out=self._product)))
        np.matmul(self._w, self._o, out=self._wo)
        return float(np.sum(np.multiply(self._wo[:, 0], o, out=self._product)))


def image_power(model: LoopModel) -> Callable[[np.ndarray], float]:
    """An observation image -> its power in the model's metric (:meth:`LoopModel.power`), allocating nothing
    (:class:`ImagePower`)."""
    return ImagePower(model)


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
        self._starts_from(image)

    def _starts_from(self, image: np.ndarray | None) -> None:
        """What else starts from the loop's command at a reset (nothing here; the EOF's POL track)."""

    def observe(self, obs: np.ndarray, action: np.ndarray) -> None:
        self.supervisor.observe(obs, action)

    def prepare(self) -> None:
        """The primary's next-frame work that needs no new signals (:meth:`Supervisor.prepare`)."""
        self.supervisor.prepare()

    def amend_applied(self, increment: np.ndarray) -> None:
        """The previous frame's increment as the mirror got it (:meth:`Supervisor.amend_applied`)."""
        self.supervisor.amend_applied(increment)
