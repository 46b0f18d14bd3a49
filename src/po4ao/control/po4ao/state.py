"""What a PO4AO training carries from episode to episode: the learner, the data set and the record.

Everything a training decides on is what the loop measures: the observed residual power of each episode, and the
integrator's level the supervisor measured while the plain integrator drove. A simulator's truth (the true
residual, the Strehl ratio, an integrator baseline replayed on the same turbulence) is recorded beside it, for
reports, and NaN where the loop has none.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from po4ao.config import PO4AOConfig, RuntimeConfig, SupervisorConfig
from po4ao.control.po4ao import EpisodeBuffer, PO4AOAgent, PO4AOLearner, PolicySnapshot
from po4ao.control.supervisor import Supervisor, supervise
from po4ao.infra.devices import inference_device, resolve_device
from po4ao.loop import LoopModel

PER_EPISODE = ("po4ao_reward", "po4ao_rms_nm", "po4ao_strehl", "integrator_reward", "integrator_rms_nm",
               "integrator_strehl", "integrator_level")
"""The record's lists that hold one entry per episode done (so a checkpoint's record always lines up)."""


@dataclass
class TrainingLog:
    """Per-episode curves of the learning and of the loop (means over each episode)."""

    po4ao_reward: list[float] = field(default_factory=list)
    """Observed: minus the mean observed power over the episode (unit^2, the loop model's metric), whoever drove."""
    integrator_level: list[float] = field(default_factory=list)
    """Observed: the plain integrator's mean observed power as the supervisor last measured it (unit^2; NaN before
    it is measured). What an episode is judged against on a loop that cannot be rewound."""
    po4ao_strehl: list[float] = field(default_factory=list)
    """Truth (a simulator's; NaN elsewhere): mean Strehl of the episode's science frames."""
    po4ao_rms_nm: list[float] = field(default_factory=list)
    """Truth: mean true residual RMS (nm)."""
    integrator_reward: list[float] = field(default_factory=list)
    """Truth: the integrator replayed on the same turbulence and noise (a simulator only; NaN elsewhere): minus its
    mean observed power, in the same metric."""
    integrator_strehl: list[float] = field(default_factory=list)
    integrator_rms_nm: list[float] = field(default_factory=list)
    dynamics_loss: list[float] = field(default_factory=list)
    policy_loss: list[float] = field(default_factory=list)
    validation_loss: list[float] = field(default_factory=list)
    """Mean over the members of the held-out dynamics loss after each round."""
    validation_loss_members: list[list[float]] = field(default_factory=list)
    """The held-out dynamics loss of each ensemble member after each round."""
    handover_ratio: list[float] = field(default_factory=list)
    """Predicted residual power of the policy over the integrator's (held-out windows; nan: no check)."""
    policy_version: list[float] = field(default_factory=list)
    fallback_frames: list[float] = field(default_factory=list)
    """Frames of each episode the integrator drove (all of them during warm-up)."""
    lost_frames: list[float] = field(default_factory=list)
    """Frames of each episode the supervisor judged the loop lost (above the integrator's level, or the mirror at
    its stroke, while the fallback drove), until it recovered it."""
    trips: list[float] = field(default_factory=list)
    """Supervisor trips in each episode."""
    train_seconds: list[float] = field(default_factory=list)
    events: list[dict] = field(default_factory=list)
    """Trips, hand-overs, rollbacks, recoveries: ``{"episode", "frame", "event"}``."""

    def to_dict(self) -> dict[str, list]:
        nested = ("events", "validation_loss_members")
        return {k: (list(v) if k in nested else [float(x) for x in v]) for k, v in self.__dict__.items()}

    @classmethod
    def from_dict(cls, d: dict[str, list], episodes: int | None = None) -> TrainingLog:
        """From :meth:`to_dict`; a per-episode list an older record lacks is filled with NaN to ``episodes``."""
        names = set(cls.__dataclass_fields__)
        log = cls(**{k: list(v) for k, v in d.items() if k in names})
        if episodes is not None:
            for key in PER_EPISODE + ("lost_frames",):
                values = getattr(log, key)
                if not values and episodes:
                    setattr(log, key, [math.nan] * episodes)
        return log

    def worst_ratio(self, first: int) -> float | None:
        """The worst episode from ``first`` on: its observed power over the integrator's level (or, where a
        replayed baseline exists, its true residual RMS over the baseline's)."""
        truth = [p / i for p, i in zip(self.po4ao_rms_nm[first:], self.integrator_rms_nm[first:])
                 if math.isfinite(p) and math.isfinite(i) and i > 0]
        if truth:
            return max(truth)
        seen = [-r / lv for r, lv in zip(self.po4ao_reward[first:], self.integrator_level[first:])
                if math.isfinite(r) and math.isfinite(lv) and lv > 0]
        return max(seen) if seen else None


@dataclass
class Verified:
    """The policy version that drove the best episode of a training segment: the whole episode on the policy
    (no fallback frame, no trip, no recapture), scored by its observed power over the integrator level the
    supervisor measured. What the RTC sees, nothing more."""

    snapshot: PolicySnapshot
    episode: int
    score: float
    """Observed power ratio, PO4AO / integrator level, of that episode (lower is better)."""
    segment: int
    """The training segment it was scored in; a later segment (maybe on other conditions) starts a new choice."""


@dataclass
class TrainingState:
    """A PO4AO training: its settings, its models and data, and its record."""

    po4ao: PO4AOConfig
    supervisor_cfg: SupervisorConfig
    seed: int
    gain: float
    learner: PO4AOLearner
    buffer: EpisodeBuffer
    log: TrainingLog
    gain_scores: dict[float, float] = field(default_factory=dict)
    episodes_done: int = 0
    segments: int = 0
    handed_over: bool = False
    """The policy has earned the loop at least once (passed its check and its probation)."""
    integrator_level: float | None = None
    """The supervisor's last measured integrator level (mean ||o_t||^2, unit^2), carried to evaluations."""
    verified: Verified | None = None
    """What an evaluation deploys; None until a policy has driven a whole episode (then the newest)."""
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    """How and where it runs (devices, the learner process)."""

    @classmethod
    def new(cls, model: LoopModel, po4ao: PO4AOConfig, supervisor: SupervisorConfig, gain: float, seed: int,
            device: str | None = None, runtime: RuntimeConfig | None = None) -> TrainingState:
        """``device``: where the networks train (None: ``runtime.device``)."""
        runtime = runtime or RuntimeConfig()
        learner, buffer = build_learner(model, po4ao, seed, gain, segments=0, device=device or runtime.device)
        return cls(po4ao, supervisor, seed, float(gain), learner, buffer, TrainingLog(), runtime=runtime)

    def deployed(self) -> PolicySnapshot:
        """The policy to deploy: the verified one, else the newest. The newest version comes out of the last
        training round and has never driven the loop; a round can regress (measured: one round in about 45 on
        the ideal sensor, 32 -> 40 nm)."""
        return self.verified.snapshot if self.verified is not None else self.learner.snapshot()

    def agent(self, model: LoopModel) -> PO4AOAgent:
        """An agent running the learner's current policy on ``model``'s grid."""
        lr = self.learner
        device = inference_device(self.runtime.inference_device, lr.device)
        return PO4AOAgent(lr.policy, lr.scale or 1.0, model.grid.shape, device, lr.version)

    def supervisor(self, agent: PO4AOAgent, model: LoopModel) -> Supervisor:
        """The supervised PO4AO controller: ``agent`` under watch, the tuned integrator as fallback."""
        return supervise(agent, model, self.supervisor_cfg, self.gain, self.handed_over)


def build_learner(model: LoopModel, po4ao: PO4AOConfig, seed: int, gain: float, segments: int,
                  device: str | None = None) -> tuple[PO4AOLearner, EpisodeBuffer]:
    """The one way to make the learner and its data set (new training and resume alike), both on ``device``
    (None: ``auto``, the first CUDA device if torch sees one, else the CPU)."""
    where = resolve_device(device or "auto", "runtime.device")
    learner = PO4AOLearner(po4ao, model.grid, model.projection, seed=seed, base_gain=gain,
                           delay=model.delay_frames, device=where, metric=model.metric())
    buffer = EpisodeBuffer(po4ao.history_obs, po4ao.history_act, po4ao.ensemble_size, po4ao.capacity_episodes,
                           seed=seed + 1 + segments, validation_fraction=po4ao.validation_fraction, device=where)
    return learner, buffer


def episode_power(model: LoopModel, obs: np.ndarray) -> float:
    """Mean observed power of an episode's frames (its ``o_1..o_T``: the frames its actions led to), in the model's
    metric."""
    return float(np.mean(model.power(model.grid.to_vector(np.asarray(obs[1:], dtype=np.float64)))))


