"""What one training run of an experiment will cost on this machine, measured before it starts.

A few loop frames (turbulence, mirror, sensor), science exposures and Adam steps of the dynamics ensemble
and the policy are timed at the bench's size (synthetic data of the right shape: the cost does not depend
on the values); the protocol's frame and step counts turn them into seconds per run. No calibration is
needed, so the estimate comes in seconds even where the calibration itself takes minutes.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from po4ao.config import Config
from po4ao.control.po4ao import EpisodeBuffer, PO4AOLearner
from po4ao.loop import ActuatorGrid, ProjectionFactors
from po4ao.sim.optics import Bench

HOURS = 3600.0


@dataclass(frozen=True)
class Costs:
    """Seconds per unit of work, measured on this machine."""

    frame: float
    """One loop frame: turbulence, mirror, sensor (with noise)."""
    science: float
    """One science exposure (PSF and coronagraph)."""
    dynamics_step: float
    """One Adam step of the dynamics ensemble at the configured batch."""
    policy_step: float
    """One Adam step of the policy through the planning horizon."""


def median_seconds(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time of ``repeats`` calls of ``fn``."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def measure_costs(cfg: Config, repeats: int = 3, bench: Bench | None = None) -> Costs:
    """Time each unit of work of ``cfg``'s bench and networks (a few seconds on `small`, tens on `vlt`);
    ``bench``: ``cfg``'s bench when the caller already built it (it is reset: the clock starts again at 0)."""
    if bench is None:
        bench = Bench(cfg, seed=0)
    else:
        bench.reset(0)
    rng = np.random.default_rng(0)
    clock = [0.0]
    flat = np.zeros(bench.n_actuators)

    def frame() -> np.ndarray:
        clock[0] += 1.0 / cfg.loop.frame_rate_hz
        bench.evolve_until(clock[0])
        res = bench.turbulence_opd() - bench.dm.opd(flat)
        bench.measure(res, rng)
        return res

    residual = frame()
    frame_s = median_seconds(frame, repeats)
    science_s = median_seconds(lambda: bench.expose(residual), repeats) if bench.science is not None else 0.0

    pc, n = cfg.po4ao, cfg.dm.actuators_across
    active = np.asarray(bench.active, dtype=bool).reshape(n, n)
    n_act = int(active.sum())
    width = max(1, n_act // 2)
    proj = ProjectionFactors(rng.normal(size=(n_act, width)).astype(np.float32) / np.sqrt(n_act),
                             rng.normal(size=(width, n_act)).astype(np.float32) / np.sqrt(width), False)
    learner = PO4AOLearner(pc, ActuatorGrid(active), proj, seed=0, delay=cfg.loop.delay_frames)
    buffer = EpisodeBuffer(pc.history_obs, pc.history_act, pc.ensemble_size, seed=0)
    frames = max(pc.history_obs, pc.history_act) + pc.planning_horizon + 64
    buffer.add_episode(rng.normal(size=(frames + 1, n, n)).astype(np.float32) * active,
                       rng.normal(size=(frames, n, n)).astype(np.float32) * active)
    learner.set_scale(buffer.obs[0])
    learner.fit_dynamics(buffer, 1)  # warm the kernels and the allocator
    learner.improve_policy(buffer, 1)
    dyn = median_seconds(lambda: learner.fit_dynamics(buffer, 1), repeats)
    pol = median_seconds(lambda: learner.improve_policy(buffer, 1), repeats)
    return Costs(frame_s, science_s, dyn, pol)


def run_seconds(costs: Costs, cfg: Config, episodes: int) -> float:
    """Seconds of one ``po4ao train`` of ``episodes`` episodes with its gain search and final evaluation:
    the integrator baseline and PO4AO each run every training frame, a training round follows every
    episode (plus the hand-over's extra steps once), and the evaluation runs three controllers."""
    e, p = cfg.eval, cfg.po4ao
    train_frames = 2 * episodes * p.episode_frames
    loop = len(e.gain_candidates) * e.gain_search_frames + train_frames + 3 * (e.settle_frames + e.frames)
    every = cfg.science.strehl_every
    science = 3 * e.frames + (train_frames // every if every else 0)
    steps = (episodes * p.dynamics_iterations + p.handover_dynamics_iterations) * costs.dynamics_step + (
        episodes * p.policy_iterations + p.handover_policy_iterations) * costs.policy_step
    return loop * costs.frame + science * costs.science + steps


def duration(seconds: float) -> str:
    """``42 s``, ``17 min`` or ``3.4 h``."""
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 2 * HOURS:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / HOURS:.1f} h"
