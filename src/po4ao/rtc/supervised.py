"""PO4AO's real-time frame in numpy alone, under its supervisor: what an RTC written in Python runs.

:class:`NumpyPrimary` puts a :class:`~po4ao.rtc.runtime.NumpyStep` where PO4AO's torch agent sits in training: the
supervisor's primary (:class:`~po4ao.control.supervisor.Supervisable`). The same supervisor code, with the same
settings and the same integrator fallback, watches it frame by frame; what the mirror was actually sent (the
proposal, or the fallback's increment on a trip) goes back into the step's action history, so the policy's next
frame sees the loop as it is.

* :func:`supervised_step` builds the runnable controller (a :class:`~po4ao.control.controllers.LoopController`:
  ``command = ctl.step(signals)``) from a step in memory;
* :func:`load_supervised` builds it from an exported step file (``po4ao export --format npz``) and its sidecar,
  which carries the supervisor's settings, the integrator's gain and level, and whether the hand-over was earned;
* :class:`StepVersion` is a new policy version as the learner hands it over: the step is built (its arrays checked,
  its weights laid out) where it arrived, and the frame only swaps it in (:meth:`Supervisor.offer`), the histories
  carried over by a copy.

Nothing here imports torch, and a frame allocates no array (the step, the supervisor, the command stage: each
works in its own buffers; ``tests/test_supervised_step.py`` measures it).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from po4ao.config import ConfigError, SupervisorConfig
from po4ao.config.loader import section_from_dict
from po4ao.control.controllers import LoopController
from po4ao.control.supervisor import Supervisor, supervise
from po4ao.loop import ActuatorGrid, LoopModel
from po4ao.loop.grid import Gather
from po4ao.rtc.runtime import NumpyStep, StepFileError

SIDECAR_SUPERVISOR = "supervisor"
"""The sidecar's key for the supervisor's settings, gain, level and hand-over (:func:`supervisor_meta`)."""


@dataclass(frozen=True)
class StepVersion:
    """A policy version ready to drive: its built step and its number (what :meth:`Supervisor.offer` takes)."""

    step: NumpyStep
    version: int


class NumpyPrimary:
    """A numpy step as the supervisor's primary: observation images in, increment images out (command units).

    The step must take observations (built without a reconstructor): the controller around it reconstructs. It may
    start without one (``step=None``, with the history lengths ``k`` and ``m``): it then keeps the last frames itself,
    and the first version it loads starts from them.
    """

    name = "po4ao"

    def __init__(self, step: NumpyStep | None, grid: ActuatorGrid, version: int = 0, k: int = 0, m: int = 0) -> None:
        if step is not None:
            self._check(step, grid)
            k, m = step.k, step.m
        self.step, self.grid, self.version = step, grid, int(version)
        n = grid.n_active
        self._x = np.zeros(n, np.float32)
        self._a = np.zeros(n, np.float32)
        self._proposal = np.zeros(grid.shape, np.float32)
        self._gather = Gather(grid)
        """The proposal's image (zero off the actuators): the frame's, valid until the next."""
        self._history = (np.zeros((max(k, 1), *grid.shape), np.float32), np.zeros((max(m, 1), *grid.shape), np.float32))
        """Without a step: the last ``k`` observations and ``m`` actions, oldest first."""

    @staticmethod
    def _check(step: NumpyStep, grid: ActuatorGrid) -> None:
        if step.n_signals is not None:
            raise StepFileError("step: takes signals (it holds a reconstructor); the supervised frame needs one built "
                                "on observations (NumpyStep(arrays without 'reconstructor'))")
        if step.grid_shape != grid.shape or not np.array_equal(step.index, grid.index):
            raise StepFileError(f"step: its actuators ({step.grid_shape[0]}x{step.grid_shape[1]} grid, "
                                f"{step.n_actuators} active) are not the loop model's")

    def reset(self) -> None:
        if self.step is not None:
            self.step.reset()
        for h in self._history:
            h[:] = 0

    def _vector(self, image: np.ndarray, out: np.ndarray) -> np.ndarray:
        return self._gather.vector(image, out)

    @staticmethod
    def _push(history: np.ndarray, image: np.ndarray) -> None:
        history[:-1] = history[1:]
        history[-1] = image

    def propose(self, obs: np.ndarray) -> np.ndarray:
        if self.step is None:
            raise RuntimeError("propose: no policy version loaded yet")
        self.step.finish(self._vector(obs, self._x), out=self._a)
        self._gather.image(self._a, self._proposal)  # (the image's other pixels stay zero)
        return self._proposal

    def commit(self, action: np.ndarray) -> None:
        if self.step is not None:
            self.step.commit(self._vector(action, self._a))

    def observe(self, obs: np.ndarray, action: np.ndarray) -> None:
        if self.step is None:
            self._push(self._history[0], obs)
            self._push(self._history[1], action)
            return
        self.step.observe(self._vector(obs, self._x), self._vector(action, self._a))

    def amend_applied(self, increment: np.ndarray) -> None:
        """The previous frame's increment (image) as the mirror got it (its command missed the boundary): it replaces
        the one in the action history. Call it after this frame's :meth:`commit` or :meth:`observe`."""
        if self.step is None:
            if self._history[1].shape[0] >= 2:  # (with one action kept, the previous one is not kept)
                self._history[1][-2] = increment
            return
        self.step.amend_previous(self._vector(increment, self._a))

    def load(self, snapshot: StepVersion) -> None:
        """Swap in a new version at this frame boundary; the histories go on (copied, nothing recomputed)."""
        self._check(snapshot.step, self.grid)
        if self.step is None:
            obs, act = self._history
            snapshot.step.set_histories(obs[-snapshot.step.k:], act[-snapshot.step.m:])
        elif snapshot.step is not self.step:  # (a deployment offers the step it already runs: nothing to carry)
            snapshot.step.take_histories(self.step)
        self.step, self.version = snapshot.step, int(snapshot.version)

    def prepare(self) -> None:
        """The next frame's work that its signals do not change (:meth:`NumpyStep.prepare`): call it after the
        command is sent."""
        if self.step is not None:
            self.step.prepare()


def observation_step(arrays: dict[str, Any], source: str = "arrays") -> NumpyStep:
    """A :class:`NumpyStep` on observations from a step's arrays (a signals step's reconstructor left out)."""
    return NumpyStep({k: v for k, v in arrays.items() if k != "reconstructor"}, source)


def supervised_step(step: NumpyStep, model: LoopModel, cfg: SupervisorConfig, gain: float, *,
                    version: int = 0, handed_over: bool = False, level: float | None = None,
                    command: np.ndarray | None = None) -> LoopController:
    """``step`` under the supervisor on ``model``'s loop, the integrator of ``gain`` as fallback, as a runnable
    controller. The version is offered at once when ``handed_over`` (the hand-over was earned in training): it
    drives after its probation, once the integrator's level is known (``level``, or measured on this run's first
    frames). ``command``: the one on the mirror."""
    primary = NumpyPrimary(step, model.grid, version)
    sup = supervise(primary, model, cfg, gain, handed_over, level)
    if handed_over:
        sup.offer(StepVersion(step, version))
    ctl = LoopController(model, sup, command)
    ctl.reset(ctl.command)  # the supervisor tracks the mirror from this command on (the offer stands)
    return ctl


def supervisor_meta(cfg: SupervisorConfig, gain: float, level: float | None, handed_over: bool) -> dict[str, Any]:
    """What an export's sidecar says of the supervisor the step must run under."""
    return {"settings": asdict(cfg), "integrator_gain": float(gain),
            "integrator_level": None if level is None else float(level), "handed_over": bool(handed_over)}


def load_supervised(path: str | Path, model: LoopModel, command: np.ndarray | None = None) -> LoopController:
    """The exported step file ``path`` (npz) under the supervisor its sidecar ``<path>.json`` describes, on ``model``
    (the loop it was exported for: the same actuators and signals). A missing or inconsistent sidecar is refused,
    naming the file and the field."""
    path = Path(path)
    sidecar = path.with_name(path.name + ".json")
    try:
        meta = json.loads(sidecar.read_text())
    except FileNotFoundError:
        raise StepFileError(f"{sidecar}: not found (the sidecar po4ao export writes beside the step)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise StepFileError(f"{sidecar}: cannot be read ({str(exc)[:120]})") from None
    if not isinstance(meta, dict) or meta.get("format") != "npz":
        raise StepFileError(f"{sidecar}: format: the supervised frame runs npz steps, got "
                            f"{str(meta.get('format') if isinstance(meta, dict) else meta)[:40]!r}")
    sup = meta.get(SIDECAR_SUPERVISOR)
    if not isinstance(sup, dict):
        raise StepFileError(f"{sidecar}: {SIDECAR_SUPERVISOR}: missing (a step exported before the supervisor "
                            "travelled with it: export it again)")
    try:
        cfg = section_from_dict(SupervisorConfig, sup.get("settings"), "supervisor.settings")
    except ConfigError as exc:
        raise StepFileError(f"{sidecar}: {exc}") from None
    gain, level = sup.get("integrator_gain"), sup.get("integrator_level")
    if not isinstance(gain, (int, float)) or not np.isfinite(gain) or gain < 0:
        raise StepFileError(f"{sidecar}: supervisor.integrator_gain: must be a finite number >= 0, got {gain!r}")
    if level is not None and (not isinstance(level, (int, float)) or not np.isfinite(level) or level <= 0):
        raise StepFileError(f"{sidecar}: supervisor.integrator_level: must be null or a number > 0, got {level!r}")
    if meta.get("n_signals") != model.n_signals:
        raise StepFileError(f"{sidecar}: n_signals: {meta.get('n_signals')}, the loop model has {model.n_signals}")
    step = observation_step(NumpyStep.load(path).arrays(), str(path))
    return supervised_step(step, model, cfg, float(gain), version=int(meta.get("policy_version", 0)),
                           handed_over=bool(sup.get("handed_over")), level=level, command=command)


def supervisor_of(controller: LoopController) -> Supervisor:
    """The supervisor inside a controller :func:`supervised_step` built (its trips, its summary, :meth:`offer`)."""
    law = controller.law
    if not isinstance(law, Supervisor):
        raise TypeError(f"{controller.name}: not a supervised controller")
    return law
