"""Algorithm 1 of the paper (PO4AO), with the safe hand-over, frame by frame, in one place.

    initialise policy and dynamics randomly                       PO4AOLearner (policy = integrator + 0)
    while episodes remain:
        run the behaviour for T frames, append to D               act(): the supervisor drives; the episode is kept
            (warm-up: the integrator plus binary noise; then the policy under the supervisor)
        fit the dynamics (Adam, bootstrap per member)             _end_episode: learner.train_round (fit_dynamics)
        improve the policy through the frozen model, H steps      learner.train_round (improve_policy)
        offer the new version if the models, on held-out          supervisor.offer(learner.snapshot())
            windows, predict it beats the integrator

:class:`PO4AOTraining` is a controller (it implements :class:`~po4ao.control.Controller`): whoever runs the loop
calls ``act(o_t)`` every frame and sends the increment it returns; after every T frames the episode is closed at
the next call (its last observation is the next episode's first), the round trains, and per-episode callbacks log
and checkpoint. Where the round trains is :attr:`PO4AOTraining.learning`'s choice (:mod:`.learning`): between frames,
the loop waiting (the paper's simulations), or in a learner process beside the loop, whose new versions are taken at
a frame boundary (:attr:`PO4AOTraining.frame_versions` records which version drove each frame). It knows
nothing of where the loop is: our simulator, a user's simulation or a bench.
"""

from __future__ import annotations

from array import array
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from po4ao.config import PO4AOConfig
from po4ao.control.po4ao.buffer import EpisodeBuffer
from po4ao.control.po4ao.learning import ConcurrentLearning, InlineLearning, RoundResult
from po4ao.control.po4ao.trainer import PO4AOLearner, RoundStats
from po4ao.control.supervisor import SupervisedLaw, Supervisor
from po4ao.control.warmup import warmup_fallback
from po4ao.loop import ActuatorGrid, ProjectionFactors


@dataclass
class Episode:
    """One episode as the loop saw it: ``obs`` o_0..o_T and ``act`` a_0..a_{T-1} (command units)."""

    obs: np.ndarray
    act: np.ndarray
    usable: bool = True
    """False for an episode that is not data for the dynamics (the supervisor recaptured a lost loop in it, or
    recovered one); it is kept only while the data set is empty."""
    added: bool = False
    """Whether the episode went into the data set."""
    first_frame: int = 0
    """The supervisor's frame count when the episode began (its record of trips and events is indexed by it)."""
    first_trip: int = 0
    first_event: int = 0


EpisodeCallback = Callable[[int, Episode, RoundStats], None]
"""Called after each episode's training round with (episode index, episode, round statistics)."""


def may_offer(episode: int, warmup_episodes: int, stats: RoundStats, current: int | None) -> bool:
    """Whether the round trained through ``episode`` gives a version to offer: from the hand-over round on (the last
    warm-up episode's), one that passed its hand-over check and is not the ``current`` one."""
    check = stats.check
    return episode >= warmup_episodes - 1 and check is not None and check.passed and stats.version != current


class PO4AOTraining(SupervisedLaw):
    """Algorithm 1 driven by the loop's frames. Implements :class:`~po4ao.control.Controller`.

    Parameters
    ----------
    learner, buffer, supervisor
        The two models and their optimisers, the data set, and the supervisor whose primary is the agent that
        runs the policy (``supervisor.primary``).
    gain
        The tuned integrator gain: the warm-up's behaviour and the supervisor's fallback.
    projection, grid
        The controlled modes' projection and the actuator grid (for the warm-up's exploration noise).
    noise_rng
        The warm-up noise's generator.
    first_episode
        Episodes already done (a resumed training continues the warm-up schedule where it stopped).
    learning
        Where the rounds train (default: :class:`~.learning.InlineLearning`, the loop waits).
    """

    name = "po4ao"

    def __init__(self, learner: PO4AOLearner, buffer: EpisodeBuffer, supervisor: Supervisor, gain: float,
                 projection: ProjectionFactors, grid: ActuatorGrid, noise_rng: np.random.Generator,
                 first_episode: int = 0, learning: InlineLearning | ConcurrentLearning | None = None) -> None:
        self.learner, self.buffer, self.supervisor = learner, buffer, supervisor
        self.learning = learning if learning is not None else InlineLearning(learner, buffer)
        self.frame_versions = array("i")
        """Per frame driven: the policy version that drove it (-1: the integrator, the warm-up's or the
        supervisor's fallback)."""
        self._fresh: list[RoundResult] = []
        self.gain, self.projection, self.grid, self.noise_rng = float(gain), projection, grid, noise_rng
        self.cfg: PO4AOConfig = learner.cfg
        self.episode = int(first_episode)
        """Index of the episode in progress."""
        self.callbacks: list[EpisodeCallback] = []
        self._obs: list[np.ndarray] = []
        self._act: list[np.ndarray] = []
        self._marks: tuple[int, int, int, int] = (0, 0, 0, 0)
        self._begin_episode()

    # -- the controller ---------------------------------------------------------------------------------
    @property
    def frames_in_episode(self) -> int:
        return len(self._act)

    def reset(self) -> None:
        """A new run of the loop: the episode in progress is dropped (its frames are not data any more)."""
        self.supervisor.reset()
        self._begin_episode()

    def act(self, obs: np.ndarray) -> np.ndarray:
        if len(self._act) == self.cfg.episode_frames:
            self.finish(obs)
        self._collect()
        self._obs.append(np.array(obs, dtype=np.float32))  # (a copy: the image is its frame's)
        sup = self.supervisor
        action = sup.act(obs)
        self.frame_versions.append(-1 if sup.fallback_frames[-1] else int(sup.primary.version))
        self._act.append(np.array(action, dtype=np.float32))
        return action

    def _collect(self) -> None:
        """Take the rounds ready at this frame boundary: a version that passed its check is offered."""
        for result in self.learning.poll(self.supervisor.frame):
            self._take(result)

    def _take(self, r: RoundResult) -> None:
        if may_offer(r.episode, self.cfg.warmup_episodes, r.stats, self.supervisor.primary.version):
            self.supervisor.offer(r.snapshot)
        self._fresh.append(r)

    def close(self) -> None:
        """Wait for the rounds still training (a learner process's), take them, and stop the learner."""
        for result in self.learning.drain():
            self._take(result)
        self.learning.close()

    def finish(self, obs: np.ndarray) -> RoundStats | None:
        """Close the episode in progress with its last observation ``obs`` if it has run its T frames: the data
        set takes it, the round trains, the callbacks run, the next episode begins. None if it had not."""
        if len(self._act) < self.cfg.episode_frames:
            return None
        self._obs.append(np.array(obs, dtype=np.float32))  # (a copy: the image is its frame's)
        return self._end_episode()

    # -- episodes ---------------------------------------------------------------------------------------
    def _begin_episode(self) -> None:
        sup = self.supervisor
        sup.set_fallback(*warmup_fallback(self.episode, self.cfg.warmup_episodes, self.cfg.warmup_noise, self.gain,
                                          self.projection, self.grid, self.noise_rng))
        every = sup.cfg.level_window_every
        after = self.episode - self.cfg.warmup_episodes
        if every and after > 0 and after % every == 0:
            sup.integrator_window(sup.cfg.reference_frames)
        self._obs, self._act = [], []
        self._marks = (sup.frame, len(sup.trips), len(sup.events), sup.recaptures + sup.recoveries)

    def _end_episode(self) -> RoundStats:
        sup, buffer = self.supervisor, self.buffer
        frame, trip, event, interventions = self._marks
        # a recapture's frames are another sensor's measurements, and a lost loop's far off the working point:
        # such an episode is not data for the dynamics
        usable = sup.recaptures + sup.recoveries == interventions
        data = Episode(np.stack(self._obs), np.stack(self._act), usable, first_frame=frame, first_trip=trip,
                       first_event=event)
        data.added = data.usable or len(buffer) == 0
        ep = self.episode
        self.learning.submit(data.obs, data.act, data.added, ep, ep == self.cfg.warmup_episodes - 1, sup.frame)
        self._collect()  # inline: this episode's round; concurrent: whatever is ready now
        stats = self._episode_stats()
        for callback in self.callbacks:
            callback(ep, data, stats)
        self.episode += 1
        self._begin_episode()
        return stats

    def _episode_stats(self) -> RoundStats:
        """The rounds taken during the episode that just ended, as one record: the newest round's losses and
        check, the seconds of all of them, their events and the learner process's (none taken: NaN losses)."""
        fresh, self._fresh = self._fresh, []
        events = [e for r in fresh for e in r.stats.events] + self.learning.events
        self.learning.events = []
        if not fresh:
            return RoundStats(float("nan"), float("nan"), 0.0, [], events, None, self.learner.version)
        last = fresh[-1].stats
        return RoundStats(last.dynamics_loss, last.policy_loss, float(sum(r.stats.seconds for r in fresh)),
                          last.validation_loss, events, last.check, last.version)
