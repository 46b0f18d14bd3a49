"""PO4AO on our simulated bench: ``po4ao train`` and ``po4ao evaluate``.

The training itself is :class:`~po4ao.control.po4ao.controller.PO4AOController`, the same object a user drives on their
own loop; here it is driven by the runner's rollouts through the one frame path, ``command = ctl.step(signals)``
(:func:`po4ao.run.frames.run_frames`), over the simulated loop. What the bench adds is
truth, for the report only: each ``train`` call is one *segment* on its own turbulence seed, and the integrator is
first run on that very realisation (the simulator can replay it), so that the training curve compares the two
controllers like for like; the true residual and the Strehl ratio of every episode are recorded beside the
observed power. ``--resume`` starts a new segment. Nothing recorded here is fed back to the training.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from po4ao.config import Config
from po4ao.control import Integrator
from po4ao.control.ideal import InstantaneousReference
from po4ao.control.po4ao.algorithm import Episode
from po4ao.control.po4ao.checkpoint import SavedTraining, resume_state
from po4ao.control.po4ao.controller import PO4AOController, deployed_supervisor
from po4ao.control.po4ao.learning import SimulatedClock
from po4ao.control.po4ao.state import TrainingState
from po4ao.control.po4ao.trainer import RoundStats
from po4ao.experiments.summary import build_summary, write_outputs
from po4ao.run.rollout import Telemetry, evaluate, rollout, summarise
from po4ao.sim import SimulatedLoop, make_loop
from po4ao.tuning import gain_search

SEGMENT_STRIDE = 100_003


def new_controller(cfg: Config, loop: SimulatedLoop, seed: int, progress: bool) -> tuple[PO4AOController, dict[str, Any]]:
    """A new training on ``loop``, the integrator gain searched on observations first; returns it and the search."""
    search = gain_search(loop, cfg.eval.gain_candidates, cfg.eval.gain_search_frames, seed=seed, progress=progress)
    state = TrainingState.new(loop.model, cfg.po4ao, cfg.supervisor, search.gain, seed)
    state.gain_scores = dict(search.scores)
    return controller_for(cfg, loop, state), search.describe()


def resumed_controller(cfg: Config, loop: SimulatedLoop, saved: SavedTraining) -> PO4AOController:
    return controller_for(cfg, loop, resume_state(saved, loop.model))


def controller_for(cfg: Config, loop: SimulatedLoop, state: TrainingState) -> PO4AOController:
    """The controller that goes on with ``state`` on ``loop`` (a new segment), checkpoints storing ``cfg``: the same
    object, with the same seeds, as a user's ``PO4AOController(model, gain, cfg.po4ao, cfg.supervisor, seed)``."""
    clock = SimulatedClock(loop.model.frame_rate_hz, cfg.runtime.time_scale) if cfg.runtime.concurrent else None
    ctl = PO4AOController._from_state(loop.model, state, clock=clock)
    ctl.saved_config = cfg.to_dict()
    return ctl


def segment_seed(ctl: PO4AOController) -> int:
    """The turbulence seed of the controller's segment (a new realisation per segment)."""
    return ctl.state.seed + SEGMENT_STRIDE * (ctl.segment - 1)


def _mean(values: list[float], start: int, frames: int) -> float:
    a = np.asarray(values[start:start + frames], dtype=float)
    return float(np.nanmean(a)) if np.isfinite(a).any() else float("nan")


def train_segment(ctl: PO4AOController, loop: SimulatedLoop, cfg: Config, episodes: int, progress: bool = False,
                  checkpoint_dir: Path | None = None, tensorboard: Path | None = None) -> np.ndarray:
    """``episodes`` more episodes of Algorithm 1 on this segment's turbulence, after the integrator baseline for
    the same frames on the same turbulence and noise (replayed: a simulator diagnostic). Returns the policy version
    that drove each frame (-1: the integrator). A concurrent training's learner is stopped at the end, after its
    last round."""
    T = cfg.po4ao.episode_frames
    seed = segment_seed(ctl)
    science_every = cfg.science.strehl_every
    start = ctl.state.episodes_done
    # Baseline first: the tuned integrator on this segment's realisation. Each episode's baseline entry is logged
    # with the PO4AO episode on the same frames, so the record lines up at every checkpoint.
    signals = loop.reset(seed=seed)
    base, _ = rollout(loop, Integrator(ctl.state.gain), episodes * T, signals, science_every=science_every,
                      progress=progress, desc="integrator baseline")
    signals = loop.reset(seed=seed)
    ctl.reset(loop.command)
    tel = Telemetry()
    bar = tqdm(total=episodes, desc="PO4AO episodes", disable=not progress)

    def truth(ep: int, data: Episode, stats: RoundStats) -> None:
        log, k = ctl.state.log, (ep - start) * T
        log.po4ao_rms_nm[-1] = _mean(tel.residual_rms_nm, k, T)
        log.po4ao_strehl[-1] = _mean(tel.strehl, k, T)
        log.integrator_reward[-1] = -_mean(base.power, k, T)
        log.integrator_rms_nm[-1] = _mean(base.residual_rms_nm, k, T)
        log.integrator_strehl[-1] = _mean(base.strehl, k, T)
        bar.update()
        bar.set_postfix(rms=f"{log.po4ao_rms_nm[-1]:.1f}nm", int_rms=f"{log.integrator_rms_nm[-1]:.1f}nm",
                        fallback=int(log.fallback_frames[-1]), train=f"{stats.seconds:.1f}s")

    ctl.on_episode(truth)
    board = None
    if tensorboard is not None:  # after `truth`: each episode's point has the replayed baseline in it
        from po4ao.experiments.tensorboard import TensorBoardLog

        board = TensorBoardLog(tensorboard)
        board.attach(ctl)
    ctl.checkpoint = checkpoint_dir
    first = len(ctl.frame_versions)
    try:
        # the controller an RTC runs, frame by frame: ``command = ctl.step(signals)``
        _, last = rollout(loop, ctl, episodes * T, signals, science_every=science_every, telemetry=tel)
        ctl.finish(last)  # the last episode's round (and checkpoint)
        ctl.close()  # concurrent: the rounds still training are taken and the checkpoint written with them
    finally:
        ctl.training.learning.close()  # interrupted: stop a learner process at once (the last checkpoint stands)
        bar.close()
        if board is not None:
            board.close()
    return ctl.frame_versions[first:]


def integrator_level(loop: SimulatedLoop, gain: float, seed: int, frames: int) -> float:
    """The plain integrator's mean observed power (the loop model's metric, as the supervisor measures it) on
    ``loop``'s conditions: ``frames`` frames after as many to close the loop, on ``seed``'s turbulence. It is the
    supervisor's reference when the conditions changed since training (other winds, another star): the level
    training measured belongs to the old ones, and a policy no worse than the integrator on stronger turbulence would
    trip against it."""
    signals = loop.reset(seed=seed)
    tel, _ = rollout(loop, Integrator(gain), 2 * frames, signals)
    return float(np.mean(tel.power[frames:]))


def conditions_changed(before: Config, after: Config) -> bool:
    """Whether the turbulence, the star or the detector noise differ (what a checkpoint may change)."""
    return before.atmosphere != after.atmosphere or before.wfs != after.wfs


def final_evaluation(state: TrainingState, loop: SimulatedLoop, cfg: Config, frames: int,
                     progress: bool) -> tuple[dict, dict]:
    """Integrator, PO4AO (the deployed policy under a fresh supervisor, as it would be deployed) and the reference
    on the evaluation seed; same settling for all. The supervisor starts from the integrator level measured in
    training; its trips and fallback frames are reported with PO4AO's result."""
    seed = state.seed + cfg.eval.seed_offset
    sup = deployed_supervisor(state, loop.model)  # evaluate starts it from the mirror's command (flat, or the fit)
    results, arrays = {}, {}
    for ctrl in (Integrator(state.gain), sup, InstantaneousReference()):
        tel = evaluate(loop, ctrl, seed, frames, cfg.eval.settle_frames, state.gain, progress)
        results[ctrl.name] = summarise(tel, loop)
        arrays.update(tel.arrays(f"eval_{ctrl.name}_"))
    results["po4ao"]["supervisor"] = sup.summary()  # it drove the evaluated frames only (settling is observed)
    results["po4ao"]["supervisor"]["primed_level_nm2"] = state.integrator_level  # what it compared with
    return results, arrays


def run_training(cfg: Config, seed: int, episodes: int, out: Path, cache_dir: str | Path | None = None,
                 progress: bool = False, saved: SavedTraining | None = None, evaluate: bool = True,
                 loop: SimulatedLoop | None = None, tensorboard: Path | None = None) -> dict:
    """One ``po4ao train``: build (or resume) the training, run ``episodes`` of Algorithm 1 with checkpoints in
    ``out/checkpoint``, evaluate, and write the run folder. Returns the summary. ``loop``: ``cfg``'s calibrated
    bench when the caller already has it (made here otherwise). ``tensorboard``: a folder for each episode's scalars
    (:mod:`po4ao.experiments.tensorboard`)."""
    t0 = time.perf_counter()
    loop = loop if loop is not None else make_loop(cfg, cache_dir)
    search = None
    if saved is not None:
        ctl = resumed_controller(cfg, loop, saved)
    else:
        ctl, search = new_controller(cfg, loop, seed, progress)
    out.mkdir(parents=True, exist_ok=True)
    versions = train_segment(ctl, loop, cfg, episodes, progress, checkpoint_dir=out / "checkpoint",
                             tensorboard=tensorboard)
    evaluation, arrays = final_evaluation(ctl.state, loop, cfg, cfg.eval.frames, progress) if evaluate else (None, {})
    arrays["train_policy_version"] = versions
    summary = build_summary(ctl.state, cfg, loop, evaluation, cfg.eval.frames, search)
    summary["wall_seconds"] = time.perf_counter() - t0
    write_outputs(out, ctl.state, cfg, summary, arrays)
    return summary
