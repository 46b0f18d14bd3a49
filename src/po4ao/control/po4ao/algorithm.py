"""Algorithm 1 of the paper (PO4AO), with the safe hand-over, in one place.

    initialise policy and dynamics randomly                       PO4AOLearner (policy = integrator + 0)
    while episodes remain:
        run the behaviour for T frames, append to D               run_episode(supervisor); buffer.add_episode
            (warm-up: the integrator plus binary noise; then the policy under the supervisor)
        fit the dynamics (Adam, bootstrap per member)             learner.train_round: fit_dynamics
        improve the policy through the frozen model, H steps      learner.train_round: improve_policy
        offer the new version if the models, on held-out          supervisor.offer(learner.snapshot())
            windows, predict it beats the integrator

The loop is continuous: turbulence and mirror carry on across episodes (training happens between frames,
as in the paper's simulations). The environment is reached only through ``run_episode``, and logging,
checkpoints and progress through per-episode callbacks, so this file knows nothing of the simulator.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ...types import ProjectionFactors
from ..integrator import Integrator
from ..supervisor import Supervisor
from .buffer import EpisodeBuffer
from .trainer import PO4AOLearner, RoundStats
from .warmup import NoisyIntegrator, warmup_sigma


@dataclass
class Episode:
    """One episode as the loop saw it: ``obs`` o_0..o_T and ``act`` a_0..a_{T-1} (nm), and whatever the
    caller's ``run_episode`` wants its callbacks to see (telemetry)."""

    obs: np.ndarray
    act: np.ndarray
    extra: Any = None
    usable: bool = True
    """False for an episode that is not data for the dynamics (the supervisor recaptured a lost loop in it);
    it is kept only while the data set is empty."""
    added: bool = False
    """Set by :func:`run_po4ao`: whether the episode went into the data set."""


EpisodeCallback = Callable[[int, Episode, RoundStats], None]
"""Called after each episode's training round with (episode index, episode, round statistics)."""


def run_po4ao(learner: PO4AOLearner, buffer: EpisodeBuffer, supervisor: Supervisor,
              run_episode: Callable[[Supervisor], Episode], first_episode: int, episodes: int, gain: float,
              projection: ProjectionFactors, active_mask: np.ndarray, noise_rng: np.random.Generator,
              callbacks: Sequence[EpisodeCallback] = ()) -> None:
    """Run episodes ``first_episode .. first_episode + episodes - 1`` of Algorithm 1."""
    cfg = learner.cfg
    warmup = cfg.warmup_episodes
    for ep in range(first_episode, first_episode + episodes):
        sigma = warmup_sigma(ep, warmup, cfg.warmup_noise_nm)
        fallback = (NoisyIntegrator(gain, sigma, projection, active_mask, noise_rng) if sigma > 0
                    else Integrator(gain))
        supervisor.set_fallback(fallback, clean=sigma == 0)
        data = run_episode(supervisor)
        data.added = data.usable or len(buffer) == 0
        if data.added:
            buffer.add_episode(data.obs, data.act)
        if learner.scale == 0.0:
            learner.set_scale(data.obs)
        stats = learner.train_round(buffer, handover=ep == warmup - 1)
        if ep >= warmup - 1 and stats.check is not None and stats.check.passed \
                and stats.version != supervisor.primary.version:
            supervisor.offer(learner.snapshot())
        for callback in callbacks:
            callback(ep, data, stats)
