"""The EOF predictor under the supervisor, as PO4AO runs: it never sends a non-finite or divergent command.

A linear predictor fitted on pseudo-open-loop data can be wrong for the loop it runs on (a loop whose optical gain,
delay or units the POL reconstruction does not know; conditions that changed since the fit), and a wrong predictor
in closed loop diverges. The supervisor (:mod:`po4ao.control.supervisor`) watches it with the checks it applies to
PO4AO: a non-finite or oversized increment, a residual spike, the residual power against the integrator's level,
the stroke; on a trip the integrator drives and the mirror goes back to its last good command. Every filter the law
fits (online, from its rolling buffer) is a new version, offered to the supervisor, which puts it on probation
against the integrator before it is accepted.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from po4ao.config import SupervisorConfig
from po4ao.control.eof import EOFLaw, LinearPredictor
from po4ao.control.supervisor.build import SupervisedLaw, supervise
from po4ao.loop import LoopModel


class EOFPrimary:
    """An :class:`~po4ao.control.eof.EOFLaw` as the supervisor's primary (:class:`~po4ao.control.supervisor.
    Supervisable`): its filters are the versions."""

    name = "eof"

    def __init__(self, law: EOFLaw) -> None:
        self.law = law
        self.version = 0

    def reset(self) -> None:
        self.law.reset()

    def propose(self, obs: np.ndarray) -> np.ndarray:
        return self.law.propose(obs)

    def commit(self, action: np.ndarray) -> None:
        self.law.commit(action)

    def observe(self, obs: np.ndarray, action: np.ndarray) -> None:
        self.law.observe(obs, action)

    @property
    def ready(self) -> bool:
        """Whether the filter may drive: fitted, its history full, the bootstrap after a reset over (until then the
        integrator drives and the filter records; no probation starts in a loop still closing)."""
        return self.law.ready

    def load(self, snapshot: Any) -> None:
        """A new filter: the law holds it already; ``snapshot`` is its version number."""
        self.version = int(snapshot)

    def conditions_changed(self) -> None:
        """The supervisor found the loop held above the integrator's level: the law's next filter is fitted on the
        frames from now on only (:meth:`~po4ao.control.eof.EOFLaw.forget`)."""
        self.law.forget()


class SupervisedEOF(SupervisedLaw):
    """``law`` under a supervisor of ``cfg`` on ``model``'s loop, the integrator of the law's gain its fallback.

    ``level``: the integrator's mean observed power (the model's unit squared) measured before (a tuning's integrator
    trial), used until this run has measured its own, so a tuned filter may drive from the start; ``handed_over``: a
    filter that trips is given back after its hold-off (it was accepted before)."""

    def __init__(self, law: EOFLaw, model: LoopModel, cfg: SupervisorConfig, level: float | None = None,
                 handed_over: bool = False) -> None:
        self.eof = law
        self.primary = EOFPrimary(law)
        self.supervisor = supervise(self.primary, model, cfg, law.gain, handed_over, level)
        self.name = "eof"
        self._offered: LinearPredictor | None = None
        self._versions = 0
        self._offer_new()

    def _offer_new(self) -> None:
        predictor = self.eof.predictor
        if predictor is not None and predictor is not self._offered:
            self._versions += 1
            self._offered = predictor
            self.supervisor.offer(self._versions)

    def _starts_from(self, image: np.ndarray | None) -> None:
        """The EOF's POL track starts from the loop's command too (its coefficients are absolute)."""
        if image is not None:
            self.eof.initial_command = image

    def reset(self) -> None:
        self.supervisor.reset()

    def act(self, obs: np.ndarray) -> np.ndarray:
        action = self.supervisor.act(obs)
        self._offer_new()  # a filter fitted in this frame goes on probation from the next
        return action

    def observe(self, obs: np.ndarray, action: np.ndarray) -> None:
        self.supervisor.observe(obs, action)
        self._offer_new()

    def commanded(self, command: np.ndarray) -> None:
        """The command the stage sent (its clip included): the EOF's POL track follows the mirror."""
        self.eof.commanded(command)

    def describe(self) -> dict[str, Any]:
        summary = self.supervisor.summary()
        return {**self.eof.describe(), "versions_offered": self._versions,
                "supervisor": {k: summary[k] for k in ("trips", "fallback_frames", "frames", "accepted", "restores",
                                                         "recoveries")}}
