"""``PO4AOController``: PO4AO on your loop, one call a frame.

    ctl = PO4AOController(model, gain=0.5)           # model: your LoopModel; gain: your tuned integrator's
    ctl.reset(command_on_the_mirror)
    while running:
        command = ctl.step(signals)                   # send it; read the next frame's signals

Inside: Algorithm 1 (:class:`~po4ao.control.po4ao.algorithm.PO4AOTraining`): the warm-up's noisy integrator, then
the policy under its supervisor, with a training round after every ``episode_frames`` frames (the loop waits for
it: the round runs inside the ``step`` call that closes the episode), the earned hand-over, and the verified policy
kept for deployment. Everything it decides on is measured on the loop: observations, commands and the integrator's
level the supervisor measures while the plain integrator drives. :meth:`save` and :meth:`load` keep it across runs.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any, Self

import numpy as np

from po4ao.config import PO4AOConfig, RuntimeConfig, SupervisorConfig
from po4ao.control.controllers import LoopController
from po4ao.control.po4ao import PO4AOAgent
from po4ao.control.po4ao.algorithm import Episode, PO4AOTraining
from po4ao.control.po4ao.checkpoint import check_dataset, read_training, resume_state, write_checkpoint
from po4ao.control.po4ao.learning import ConcurrentLearning, SimulatedClock
from po4ao.control.po4ao.state import TrainingLog, TrainingState, Verified, episode_power
from po4ao.control.po4ao.trainer import RoundStats
from po4ao.control.supervisor import Supervisor
from po4ao.loop import LoopModel

EpisodeCallback = Callable[[int, Episode, RoundStats], None]


class PO4AOController(LoopController):
    """PO4AO (Nousiainen et al. 2022) with its safety supervisor, driven by your loop's frames.

    Parameters
    ----------
    model
        The loop's calibration and timing (:class:`~po4ao.loop.LoopModel`).
    gain
        The tuned integrator's gain: the warm-up's behaviour, the policy's base and the supervisor's fallback
        (:func:`po4ao.gain_search` tunes it on any loop, ``gain_search(loop)``, without any truth).
    config, supervisor
        PO4AO's and the supervisor's settings (the defaults are the paper's Table 1 and the package's).
    seed
        Fixes the networks' initial weights, the data set's draws and the warm-up's exploration noise.
    command
        The command on the mirror now (flat if None).
    checkpoint
        A folder to save the training to after every episode (None: only :meth:`save`).
    device
        Where the networks train (``auto``, ``cpu``, ``cuda``, ``cuda:1``; None: ``runtime.device``). The policy runs
        on ``runtime.inference_device``.
    runtime
        How and where it runs, apart from what it is (:class:`~po4ao.config.RuntimeConfig`: the devices, a learner
        process beside the loop with ``concurrent``, its threads and restarts). The default trains between frames on
        the first CUDA device, else the CPU.

    With ``runtime.concurrent`` the rounds train in a learner process beside the loop (:meth:`step` never waits for
    one); call :meth:`close` at the end (or use the controller as a context manager) to take the last round and stop
    the process.
    """

    def __init__(self, model: LoopModel, gain: float, config: PO4AOConfig | None = None,
                 supervisor: SupervisorConfig | None = None, seed: int = 0, command: np.ndarray | None = None,
                 checkpoint: str | Path | None = None, device: str | None = None,
                 runtime: RuntimeConfig | None = None) -> None:
        if not 0 < float(gain) <= 2:
            raise ValueError(f"gain: must be in (0, 2], got {gain}")
        if not (isinstance(seed, int) and 0 <= seed < 2**31):
            raise ValueError(f"seed: must be an integer in [0, 2^31), got {seed!r:.40}")
        if model.unit != "nm" and (config is None or config.warmup_noise == PO4AOConfig.warmup_noise):
            raise ValueError(f"config.warmup_noise: the warm-up's exploration noise is in the loop's command unit "
                             f"({model.unit!r}); the default {PO4AOConfig.warmup_noise:g} is nm for our benches: "
                             "set it for your loop (a few % of the open-loop residual)")
        state = TrainingState.new(model, config or PO4AOConfig(), supervisor or SupervisorConfig(), float(gain),
                                  int(seed), device, runtime)
        self._start(model, state, command, checkpoint)

    @classmethod
    def _from_state(cls, model: LoopModel, state: TrainingState, command: np.ndarray | None = None,
                    checkpoint: str | Path | None = None, clock: SimulatedClock | None = None) -> PO4AOController:
        """The package's own entry: go on with ``state`` (a resumed checkpoint, a new segment on our bench), with a
        simulated loop's ``clock`` for a concurrent learner (its time charged to the loop in frames)."""
        ctl = cls.__new__(cls)
        ctl._start(model, state, command, checkpoint, clock)
        return ctl

    def _start(self, model: LoopModel, state: TrainingState, command: np.ndarray | None,
               checkpoint: str | Path | None, clock: SimulatedClock | None = None) -> None:
        self.state = state
        self.segment = state.segments + 1
        """This run's training segment (a new one per controller made, or loaded)."""
        state.segments = self.segment
        agent = state.agent(model)
        sup = state.supervisor(agent, model)
        rng = np.random.default_rng([state.seed, self.segment, 7])
        rt = state.runtime
        learning = ConcurrentLearning(state.learner, state.buffer, clock, rt.learner_threads, rt.learner_restarts) \
            if rt.concurrent else None
        self.training = PO4AOTraining(state.learner, state.buffer, sup, state.gain, model.projection, model.grid,
                                      rng, first_episode=state.episodes_done, learning=learning)
        self.supervisor: Supervisor = sup
        self.checkpoint = None if checkpoint is None else Path(checkpoint)
        self.saved_config: dict[str, Any] | None = None
        """What :meth:`save` stores as the configuration (a simulated bench's whole config; default: the
        training's own sections)."""
        self.training.callbacks.append(self._record)
        self._extra: list[EpisodeCallback] = []
        super().__init__(model, self.training, command)
        self.reset(command)
        if state.handed_over:
            sup.offer(state.learner.snapshot())  # drives again once the integrator has closed this run's loop

    # -- the learner process ------------------------------------------------------------------------------
    @property
    def concurrent(self) -> bool:
        """Whether the rounds train in a learner process beside the loop."""
        return self.training.learning.concurrent

    @property
    def frame_versions(self) -> np.ndarray:
        """Per frame this controller drove: the policy version that drove it (-1: the integrator); a copy."""
        return np.array(self.training.frame_versions, dtype=np.int32)

    def restart_learner(self) -> None:
        """Start the learner process again now, from the last round received (a concurrent training only)."""
        learning = self.training.learning
        if not isinstance(learning, ConcurrentLearning):
            raise RuntimeError("restart_learner: this training has no learner process (runtime.concurrent is false)")  # noqa: TRY004
        learning.start()
        learning.events.append(f"learner process restarted by the user from policy v{self.state.learner.version}")

    def close(self) -> None:
        """Take the rounds still training and stop the learner process (a concurrent training; otherwise nothing to
        do). The checkpoint, if any, is written again with them."""
        if not self.concurrent:
            return
        self.training.close()
        if self.checkpoint is not None:
            self.save(self.checkpoint)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def finish(self, signals: np.ndarray) -> None:
        """At the end of a run: close the episode in progress with the last frame's ``signals`` if it has run its
        ``episode_frames`` (its round trains, as the next :meth:`step` would have done). No command is computed."""
        self.training.finish(self.model.grid.to_image(self.observe_signals(signals)))

    # -- the record -----------------------------------------------------------------------------------
    def on_episode(self, callback: EpisodeCallback) -> None:
        """Call ``callback(episode, data, round)`` after each episode's round (after the record is updated)."""
        self._extra.append(callback)

    @property
    def log(self) -> TrainingLog:
        """The training record (:class:`~po4ao.control.po4ao.state.TrainingLog`)."""
        return self.state.log

    @property
    def episode(self) -> int:
        """The episode in progress (0-based; the first ``warmup_episodes`` are the warm-up)."""
        return self.training.episode

    @property
    def handed_over(self) -> bool:
        return self.state.handed_over

    def _record(self, ep: int, data: Episode, stats: RoundStats) -> None:
        state, sup, log = self.state, self.supervisor, self.state.log
        power = episode_power(self.model, data.obs)
        level = sup.reference
        log.po4ao_reward.append(-power)
        log.integrator_level.append(level if level is not None else math.nan)
        for key in ("po4ao_rms_nm", "po4ao_strehl", "integrator_reward", "integrator_rms_nm", "integrator_strehl"):
            getattr(log, key).append(math.nan)  # truth: a loop that has it fills these in (po4ao.experiments.train)
        log.fallback_frames.append(float(np.sum(sup.fallback_frames[data.first_frame:])))
        log.lost_frames.append(float(np.sum(sup.lost_flags[data.first_frame:])))
        log.trips.append(float(len(sup.trips) - data.first_trip))
        log.dynamics_loss.append(stats.dynamics_loss)
        log.policy_loss.append(stats.policy_loss)
        log.validation_loss.append(float(np.mean(stats.validation_loss)) if stats.validation_loss else math.nan)
        log.validation_loss_members.append([float(v) for v in stats.validation_loss])
        log.handover_ratio.append(stats.check.ratio if stats.check else math.nan)
        log.policy_version.append(float(stats.version))
        log.train_seconds.append(stats.seconds)
        events = sup.events[data.first_event:] + [(sup.frame, e) for e in stats.events]
        if not data.usable:
            events.append((sup.frame, "episode added to the data set despite a recovery in it (the data set was "
                           "empty)" if data.added else "episode not added to the data set (a recovery in it)"))
        log.events.extend({"episode": ep, "frame": int(f), "event": e} for f, e in events)
        self._verify(ep, data, power, level)
        state.handed_over = sup.accepted_once
        state.integrator_level = level if level is not None else state.integrator_level
        state.episodes_done += 1
        for callback in self._extra:
            callback(ep, data, stats)
        if self.checkpoint is not None:
            self.save(self.checkpoint)

    def _verify(self, ep: int, data: Episode, power: float, level: float | None) -> None:
        """Keep the primary's version as verified if it drove all of episode ``ep`` and scored best this segment
        (its observed power over the integrator's level)."""
        state, log = self.state, self.state.log
        if (ep < state.po4ao.warmup_episodes or not data.usable or log.fallback_frames[-1] > 0 or log.trips[-1] > 0
                or level is None or level <= 0):
            return
        score = power / level
        v = state.verified
        agent = self.supervisor.primary
        if (v is None or v.segment != self.segment or score < v.score) and isinstance(agent, PO4AOAgent):
            state.verified = Verified(agent.snapshot(), ep, score, self.segment)

    # -- deployment, files ------------------------------------------------------------------------------
    def deployed(self, command: np.ndarray | None = None, level: float | None = None) -> LoopController:
        """The policy to deploy (the verified one, else the newest) under a fresh supervisor, with no more training,
        as a runnable controller: ``command = deployed.step(signals)``. What an evaluation, or an RTC after the
        training, runs. ``command``: the one on the mirror (default: this controller's); ``level``: the integrator
        level the supervisor starts from (default: the one measured in training)."""
        start = self.command if command is None else command
        return LoopController(self.model, deployed_supervisor(self.state, self.model, level), start)

    def export(self, path: str | Path, format: str = "npz", input: str = "signals") -> Any:
        """Write the deployed policy's real-time step to ``path`` (``npz``: numpy only; ``onnx``; ``torchscript``)
        with its sidecar ``<path>.json`` (:func:`po4ao.rtc.export.export_policy`). Returns what was written
        (:class:`~po4ao.rtc.export.ExportResult`). The sidecar carries the supervisor this controller runs under
        (its settings, the integrator's gain and level): :func:`po4ao.rtc.supervised.load_supervised` runs an npz
        step under it in numpy alone; an RTC running ONNX or TorchScript guards the step itself (docs:
        concepts/export)."""
        from po4ao.rtc.export import export_training

        return export_training(self.state, self.model, path, format, input)

    def save(self, path: str | Path) -> Path:
        """Write the training (weights, optimisers, data set, record, the loop it was trained on) to ``path``."""
        path = Path(path)
        write_checkpoint(self.state, path, self.model, self.saved_config)
        return path

    @classmethod
    def load(cls, path: str | Path, model: LoopModel, command: np.ndarray | None = None,
             checkpoint: str | Path | None = None, device: str | None = None,
             empty_data_set: bool = False, **settings: Any) -> PO4AOController:
        """Resume a training saved by :meth:`save` on ``model`` (refused, naming the field, if the checkpoint was
        trained on another grid, another set of controlled modes or another delay). ``settings`` may replace the
        checkpoint's ``config`` (:class:`PO4AOConfig`) and ``supervisor`` sections. A checkpoint whose data set
        (``data/``) is missing is refused unless ``empty_data_set`` (the data set then starts empty)."""
        unknown = set(settings) - {"config", "supervisor"}
        if unknown:
            raise TypeError(f"load: unknown setting {min(unknown)!r}; only 'config' and 'supervisor' replace "
                            "the checkpoint's")
        saved = read_training(path)
        check_dataset(saved, empty_data_set)
        for name in ("config", "supervisor"):
            if name in settings and settings[name] is not None:
                section = "po4ao" if name == "config" else "supervisor"
                saved.cfg = type(saved.cfg)(**{**{f: getattr(saved.cfg, f) for f in saved.cfg.__dataclass_fields__},
                                               section: settings[name]})
        state = resume_state(saved, model, device)
        ctl = cls._from_state(model, state, command, checkpoint)
        ctl.saved_config = saved.meta["config"] if isinstance(saved.meta.get("config"), dict) else None
        return ctl

    def describe(self) -> dict[str, Any]:
        s = self.state
        return {"episodes_done": s.episodes_done, "gain": s.gain, "handed_over": s.handed_over,
                "policy_version": s.learner.version, "integrator_level": s.integrator_level,
                "verified_episode": None if s.verified is None else s.verified.episode,
                "po4ao": asdict(s.po4ao), "supervisor": self.supervisor.summary()}


def deployed_supervisor(state: TrainingState, model: LoopModel, level: float | None = None) -> Supervisor:
    """The policy to deploy under a fresh supervisor, offered at once if the hand-over was earned in training."""
    agent = state.agent(model)
    sup = state.supervisor(agent, model)
    sup.primed_level = level if level is not None else state.integrator_level
    if state.handed_over:
        sup.offer(state.deployed())
    return sup
