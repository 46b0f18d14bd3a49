"""Tuning the classical controllers on the turbulence they will be compared on (as the integrator gain is).

Each tuner starts from the integrator at its searched gain, records the closed loop for the same budget as
PO4AO's warm-up (``po4ao.warmup_episodes * po4ao.episode_frames``), and fits on that record. Bench scores are the
mean true residual RMS over the last two thirds of a run (the first third is the closing transient), as in the
integrator's gain search: a simulator diagnostic, never fed to a controller.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from tqdm import tqdm

from .base import Controller
from .eof import EOFController, search_predictor
from .integrator import Integrator
from .modal import CommandTrack, ModalBasis
from .modal_integrator import ModalIntegrator, mode_groups, optimal_group_gains, replay_residual_power

if TYPE_CHECKING:
    from ..env import AOEnv


def bench_score(env: AOEnv, controller: Controller, seed: int, frames: int, skip: int | None = None) -> float:
    """Mean residual RMS (nm) over ``frames`` from open loop on ``seed`` after the first ``skip`` (default: a
    third, the closing transient); inf if the run produced a non-finite residual or action."""
    obs, _ = env.reset(seed=seed)
    controller.reset()
    rms = []
    for _ in range(frames):
        action = controller.act(obs)
        if not np.all(np.isfinite(action)):
            return float("inf")
        obs, _, _, _, info = env.step(action)
        rms.append(info["residual_rms_nm"])
    tail = np.asarray(rms[frames // 3 if skip is None else skip:])
    return float(np.mean(tail)) if np.all(np.isfinite(tail)) else float("inf")


def record_pol(env: AOEnv, seed: int, gain: float, frames: int, progress: bool = False) -> np.ndarray:
    """(frames, n_modes) pseudo-open-loop KL coefficients (nm) of an integrator loop of gain ``gain``."""
    basis = ModalBasis.of(env)
    obs, _ = env.reset(seed=seed)
    track = CommandTrack(env.cfg.loop.delay_frames, env.cfg.loop.leak, basis.n_modes)
    track.initial = basis.coefficients(env.command_image_nm)  # flat, or the bootstrap fit
    track.reset()
    integrator = Integrator(gain)
    pol = np.empty((frames, basis.n_modes))
    for t in tqdm(range(frames), desc="recording the integrator", disable=not progress, leave=False):
        c = basis.coefficients(obs)
        pol[t] = track.pol(c)
        track.push(gain * c)  # the integrator's action, g * o, in modes
        obs, *_ = env.step(integrator.act(obs))
    return pol


def steady(pol: np.ndarray) -> np.ndarray:
    """A record without its first tenth: the loop closing from open loop, where the pyramid's optical gain is
    far below its closed-loop value and the POL coefficients are wrong."""
    return pol[pol.shape[0] // 10:]


def warmup_frames(env: AOEnv) -> int:
    """PO4AO's warm-up budget: the frames every tuned classical controller may record first."""
    return env.cfg.po4ao.warmup_episodes * env.cfg.po4ao.episode_frames


def tune_modal_integrator(env: AOEnv, seed: int, gain: float, pol: np.ndarray | None = None,
                          progress: bool = False) -> tuple[ModalIntegrator, dict[str, Any]]:
    """Per-group gains by replay on the record, then the gain vector's scale by bench runs on ``seed`` (the
    uniform integrator at ``gain`` is one of the candidates, so the result is never worse on the bench)."""
    cfg = env.cfg.modal_integrator
    basis = ModalBasis.of(env)
    if pol is None:
        pol = record_pol(env, seed, gain, warmup_frames(env), progress)
    pol = steady(pol)
    groups = mode_groups(basis.n_modes, cfg.orders_per_group)
    replayed = optimal_group_gains(pol, groups, cfg.gain_candidates, env.cfg.loop.delay_frames, env.cfg.loop.leak)
    frames = env.cfg.eval.gain_search_frames
    candidates = {f"x{s:g}": np.minimum(replayed * s, 2.0) for s in cfg.scale_candidates}
    candidates["uniform"] = np.full(basis.n_modes, float(gain))
    scores = {k: bench_score(env, ModalIntegrator(basis, g), seed, frames)
              for k, g in tqdm(candidates.items(), desc="modal gains on the bench", disable=not progress, leave=False)}
    best = min(scores, key=lambda k: scores[k])
    ctrl = ModalIntegrator(basis, candidates[best], groups)
    info = {"replayed_group_gains": [float(replayed[groups == k][0]) for k in range(int(groups.max()) + 1)],
            "bench_scores_nm": scores, "chosen": best, **ctrl.describe()}
    return ctrl, info


def tune_eof(env: AOEnv, seed: int, gain: float, pol: np.ndarray | None = None,
             progress: bool = False) -> tuple[Controller, dict[str, Any]]:
    """History and regulariser by the held-out prediction error on the record; the filter is then fitted on
    all of it, and the rolling buffer starts with its last ``eof.buffer_frames`` frames. The predictive gain is
    chosen on the bench among ``eof.gain_candidates`` and the plain integrator (if the integrator wins, it is
    what this returns, and the summary says so)."""
    cfg = env.cfg.eof
    delay = env.cfg.loop.delay_frames
    if pol is None:
        pol = record_pol(env, seed, gain, warmup_frames(env), progress)
    pol = steady(pol)
    predictor, scores = search_predictor(pol, delay, cfg.history_candidates, cfg.regularization_candidates,
                                         cfg.validation_fraction, cfg.neighbours)
    basis = ModalBasis.of(env)

    def make(g: float) -> EOFController:
        ctrl = EOFController(basis, predictor, gain, delay, env.cfg.loop.leak, cfg.refit_every_frames,
                             cfg.buffer_frames, cfg.neighbours, predictive_gain=g,
                             bootstrap_frames=cfg.bootstrap_frames)
        ctrl.buffer.extend(pol[-cfg.buffer_frames:])
        return ctrl

    # each candidate from open loop: its bootstrap, then the search's frames, scored after their first third
    frames = cfg.bootstrap_frames + env.cfg.eval.gain_search_frames
    skip = cfg.bootstrap_frames + env.cfg.eval.gain_search_frames // 3
    bench: dict[str, float] = {"integrator": bench_score(env, Integrator(gain), seed, frames, skip)}
    for g in tqdm(cfg.gain_candidates, desc="EOF gain on the bench", disable=not progress, leave=False):
        # scored with refits off: each candidate starts from the same filter and the same buffer
        trial = make(g)
        trial.refit_every = 0
        bench[f"{g:g}"] = bench_score(env, trial, seed, frames, skip)
    best = min(bench, key=lambda k: bench[k])
    split = round(pol.shape[0] * (1 - cfg.validation_fraction))
    # the integrator's residual over the same held-out frames under the same linear-sensor model
    integ = float(replay_residual_power(pol, np.array([gain]), delay, env.cfg.loop.leak, skip=split).sum())
    info: dict[str, Any] = {"held_out_error_nm2": scores, "held_out_integrator_power_nm2": integ,
                            "held_out_prediction_power_nm2": min(scores.values()), "bench_scores_nm": bench,
                            "chosen": best}
    if best == "integrator":
        return Integrator(gain), info
    ctrl = make(float(best))
    info.update(ctrl.describe())
    return ctrl, info
