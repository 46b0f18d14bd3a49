"""PO4AO training (Algorithm 1 of the paper) against the well-tuned integrator on the same turbulence.

Algorithm 1, as run by :func:`train_po4ao`::

    initialise policy and dynamics randomly                      PO4AOLearner(...)
    while episodes remain:
        run the behaviour for T frames, append to the data set   warm-up: NoisyIntegrator, then PO4AOAgent
        fit the dynamics (Adam, bootstrap per member)            learner.fit_dynamics
        improve the policy through the frozen model, H steps     learner.improve_policy

The loop is continuous: the turbulence and the mirror carry on across episodes (training happens
"between frames", as in the paper's simulations). Each ``train`` call is one *segment* on its own
turbulence seed; ``--resume`` starts a new segment, and the integrator baseline is run on each segment's
realisation so the comparison stays like for like.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from argparse import Namespace
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from .config import Config, config_from_dict, dump_config, load_config
from .control import InstantaneousReference, Integrator
from .control.po4ao import (
    CheckpointError,
    EpisodeBuffer,
    NoisyIntegrator,
    PO4AOAgent,
    PO4AOLearner,
    load_checkpoint,
    save_checkpoint,
    warmup_sigma,
)
from .env import AOEnv
from .metrics import median_in_range
from .runner import Telemetry, bench_facts, evaluate, gain_search, rollout, run_dir, summarise

SEGMENT_STRIDE = 100_003


@dataclass
class TrainingLog:
    """Per-episode curves of both controllers (means over each episode)."""

    po4ao_reward: list[float] = field(default_factory=list)
    po4ao_strehl: list[float] = field(default_factory=list)
    po4ao_rms_nm: list[float] = field(default_factory=list)
    integrator_reward: list[float] = field(default_factory=list)
    integrator_strehl: list[float] = field(default_factory=list)
    integrator_rms_nm: list[float] = field(default_factory=list)
    dynamics_loss: list[float] = field(default_factory=list)
    policy_loss: list[float] = field(default_factory=list)
    train_seconds: list[float] = field(default_factory=list)

    def to_dict(self) -> dict[str, list[float]]:
        return {k: [float(x) for x in v] for k, v in self.__dict__.items()}

    @classmethod
    def from_dict(cls, d: dict[str, list[float]]) -> TrainingLog:
        return cls(**{k: list(v) for k, v in d.items()})


@dataclass
class TrainingState:
    cfg: Config
    seed: int
    gain: float
    gain_scores: dict[float, float]
    learner: PO4AOLearner
    buffer: EpisodeBuffer
    log: TrainingLog
    episodes_done: int = 0
    segments: int = 0


def _mean_episode(tel: Telemetry, start: int, frames: int) -> tuple[float, float, float]:
    r = np.asarray(tel.reward[start:start + frames])
    s = np.asarray(tel.strehl[start:start + frames])
    rms = np.asarray(tel.residual_rms_nm[start:start + frames])
    st = float(np.nanmean(s)) if np.isfinite(s).any() else float("nan")
    return float(r.mean()), st, float(rms.mean())


def _episode_recorder(obs_ep: list[np.ndarray], act_ep: list[np.ndarray], history: PO4AOAgent | None):
    """Hook that appends each frame to the episode lists and, while another controller drives the loop,
    keeps the agent's history up to date."""

    def hook(o: np.ndarray, a: np.ndarray, r: float, nxt: np.ndarray) -> None:
        if history is not None:
            history.record(o, a)
        act_ep.append(a)
        obs_ep.append(nxt)

    return hook


def new_state(cfg: Config, env: AOEnv, seed: int, progress: bool) -> TrainingState:
    if cfg.po4ao.torch_threads:
        torch.set_num_threads(cfg.po4ao.torch_threads)
    gain, scores = gain_search(env, seed, cfg.eval.gain_candidates, cfg.eval.gain_search_frames, progress)
    learner = PO4AOLearner(cfg.po4ao, env.active_mask, env.calibration.projection_factors(), seed=seed)
    buffer = EpisodeBuffer(cfg.po4ao.history_obs, cfg.po4ao.history_act, cfg.po4ao.ensemble_size,
                           cfg.po4ao.capacity_episodes, seed=seed + 1)
    return TrainingState(cfg, seed, gain, scores, learner, buffer, TrainingLog())


def train_po4ao(state: TrainingState, env: AOEnv, episodes: int, progress: bool = False,
                checkpoint_dir: Path | None = None) -> TrainingState:
    """Run ``episodes`` more episodes of Algorithm 1 (warm-up first if not done), then the integrator
    baseline for the same frames on the same turbulence and noise."""
    cfg, pc = state.cfg, state.cfg.po4ao
    T = pc.episode_frames
    seg_seed = state.seed + SEGMENT_STRIDE * state.segments
    science_every = cfg.science.strehl_every
    learner, buffer = state.learner, state.buffer
    projection = env.calibration.projection_factors()
    noise_rng = np.random.default_rng([seg_seed, 7])

    # Baseline first: the well-tuned integrator on this segment's realisation.
    obs, _ = env.reset(seed=seg_seed)
    env.science_every = science_every
    tel_int, _ = rollout(env, Integrator(state.gain), episodes * T, obs, science=True, progress=progress,
                         desc="integrator baseline")
    for e in range(episodes):
        r, s, rms = _mean_episode(tel_int, e * T, T)
        state.log.integrator_reward.append(r)
        state.log.integrator_strehl.append(s)
        state.log.integrator_rms_nm.append(rms)

    obs, _ = env.reset(seed=seg_seed)
    agent = PO4AOAgent(learner.policy, learner.scale or 1.0, env.grid_shape, learner.device)
    bar = tqdm(range(episodes), desc="PO4AO episodes", disable=not progress)
    for _ in bar:
        ep = state.episodes_done
        warm = ep < pc.warmup_episodes
        behaviour = (NoisyIntegrator(state.gain, warmup_sigma(ep, pc.warmup_episodes, pc.warmup_noise_nm),
                                     projection, env.active_mask, noise_rng) if warm else agent)
        obs_ep: list[np.ndarray] = [obs]
        act_ep: list[np.ndarray] = []
        tel, obs = rollout(env, behaviour, T, obs, science=True,
                           hook=_episode_recorder(obs_ep, act_ep, agent if warm else None))
        r, s, rms = _mean_episode(tel, 0, T)
        state.log.po4ao_reward.append(r)
        state.log.po4ao_strehl.append(s)
        state.log.po4ao_rms_nm.append(rms)
        buffer.add_episode(np.stack(obs_ep), np.stack(act_ep))
        if learner.scale == 0.0:
            learner.set_scale(np.stack(obs_ep))
            agent.scale = learner.scale
        stats = learner.train_round(buffer, handover=(ep == pc.warmup_episodes - 1))
        state.log.dynamics_loss.append(stats.dynamics_loss)
        state.log.policy_loss.append(stats.policy_loss)
        state.log.train_seconds.append(stats.seconds)
        state.episodes_done += 1
        bar.set_postfix(rms=f"{rms:.1f}nm", int_rms=f"{state.log.integrator_rms_nm[len(state.log.po4ao_rms_nm) - 1]:.1f}nm",
                        train=f"{stats.seconds:.1f}s")
        if checkpoint_dir is not None:
            write_checkpoint(state, checkpoint_dir)
    state.segments += 1
    if checkpoint_dir is not None:
        write_checkpoint(state, checkpoint_dir)
    return state


def write_checkpoint(state: TrainingState, path: Path) -> None:
    tensors = {"policy": state.learner.policy.state_dict(), "dynamics": state.learner.dynamics.state_dict(),
               "policy_optimizer": state.learner.pol_opt.state_dict(),
               "dynamics_optimizer": state.learner.dyn_opt.state_dict()}
    meta = {"config": state.cfg.to_dict(), "seed": state.seed, "gain": state.gain,
            "gain_scores": {str(k): v for k, v in state.gain_scores.items()}, "scale_nm": state.learner.scale,
            "episodes_done": state.episodes_done, "segments": state.segments, "log": state.log.to_dict(),
            "dataset": {"episodes": len(state.buffer), "windows": state.buffer.n_windows,
                        "episode_ids": list(state.buffer.ids)}}
    save_checkpoint(path, tensors, meta, state.buffer.to_arrays())


@dataclass
class SavedTraining:
    """A checkpoint read from disk, before it is attached to a bench."""

    cfg: Config
    meta: dict[str, Any]
    tensors: dict[str, Any]
    data: dict[str, np.ndarray] | None


def read_training(path: str | Path) -> SavedTraining:
    tensors, meta, data = load_checkpoint(path)
    try:
        cfg = config_from_dict(meta["config"])
        for key in ("seed", "gain", "gain_scores", "scale_nm", "episodes_done", "segments", "log"):
            meta[key]
    except KeyError as exc:
        raise CheckpointError(f"{path}: meta.json lacks {exc}") from None
    return SavedTraining(cfg, meta, tensors, data)


def resume_state(saved: SavedTraining, env: AOEnv) -> TrainingState:
    """Rebuild the networks for ``env`` and load the checkpoint's weights, optimisers and data set."""
    cfg, meta, t = saved.cfg, saved.meta, saved.tensors
    seed = int(meta["seed"])
    learner = PO4AOLearner(cfg.po4ao, env.active_mask, env.calibration.projection_factors(), seed=seed)
    try:
        learner.policy.load_state_dict(t["policy"])
        learner.dynamics.load_state_dict(t["dynamics"])
        learner.pol_opt.load_state_dict(t["policy_optimizer"])
        learner.dyn_opt.load_state_dict(t["dynamics_optimizer"])
    except (KeyError, RuntimeError, ValueError, TypeError) as exc:
        raise CheckpointError(f"weights do not fit this bench ({str(exc).splitlines()[0][:160]})") from None
    learner.scale = float(meta["scale_nm"])
    segments = int(meta["segments"])
    buffer = EpisodeBuffer(cfg.po4ao.history_obs, cfg.po4ao.history_act, cfg.po4ao.ensemble_size,
                           cfg.po4ao.capacity_episodes, seed=seed + 1 + segments)
    if saved.data is not None:
        try:
            buffer.load_arrays(saved.data)
        except KeyError as exc:
            raise CheckpointError(f"buffer.npz lacks {exc}") from None
    return TrainingState(cfg, seed, float(meta["gain"]), {float(k): v for k, v in meta["gain_scores"].items()},
                         learner, buffer, TrainingLog.from_dict(meta["log"]),
                         episodes_done=int(meta["episodes_done"]), segments=segments)


def final_evaluation(state: TrainingState, env: AOEnv, frames: int, progress: bool) -> tuple[dict, dict]:
    """Integrator, PO4AO and the reference on the evaluation seed; same settling for all."""
    cfg = state.cfg
    seed = state.seed + cfg.eval.seed_offset
    agent = PO4AOAgent(state.learner.policy, state.learner.scale, env.grid_shape, state.learner.device)
    state.learner.policy.eval()
    results, arrays = {}, {}
    for ctrl in (Integrator(state.gain), agent, InstantaneousReference()):
        tel = evaluate(env, ctrl, seed, frames, cfg.eval.settle_frames, state.gain, progress)
        results[ctrl.name] = summarise(tel, env)
        arrays.update(tel.arrays(f"eval_{ctrl.name}_"))
    return results, arrays


def contrast_gain(evaluation: dict, lo: float, hi: float) -> float | None:
    """Median over ``lo..hi`` (lambda/D) of integrator raw contrast over PO4AO's (None if the range is empty)."""
    if hi <= lo:
        return None
    a = evaluation["integrator"]["contrast_profile"]
    b = evaluation["po4ao"]["contrast_profile"]
    sep = np.asarray(a["separation_lambda_over_d"])
    ratio = np.asarray(a["raw_contrast"]) / np.asarray(b["raw_contrast"])
    value = median_in_range(sep, ratio, lo, hi)
    return None if not np.isfinite(value) else value


def build_summary(state: TrainingState, env: AOEnv, evaluation: dict | None, eval_frames: int) -> dict:
    cfg, log = state.cfg, state.log
    W, T = cfg.po4ao.warmup_episodes, cfg.po4ao.episode_frames
    beat = next((e for e in range(W, len(log.po4ao_reward)) if log.po4ao_reward[e] > log.integrator_reward[e]), None)
    summary: dict[str, Any] = {
        "controller": "po4ao", "preset": cfg.preset, "frames": state.episodes_done * T, "seed": state.seed,
        "episode_frames": T, "warmup_episodes": W, "episodes": state.episodes_done, "gain": state.gain,
        "gain_search": {str(k): v for k, v in state.gain_scores.items()},
        "frames_to_beat_integrator": None if beat is None else (beat + 1) * T,
        "train_seconds_per_episode": float(np.mean(log.train_seconds)) if log.train_seconds else None,
        **bench_facts(env), "eval_frames": eval_frames,
        "coronagraph": cfg.science.coronagraph,
        "lyot_mask_radius_lambda_over_d": cfg.science.lyot_mask_radius_lambda_over_d,
        "last_episode": {"po4ao_residual_rms_nm": log.po4ao_rms_nm[-1] if log.po4ao_rms_nm else None,
                         "integrator_residual_rms_nm": log.integrator_rms_nm[-1] if log.integrator_rms_nm else None},
    }
    if evaluation is not None:
        po, it, ideal = evaluation["po4ao"], evaluation["integrator"], evaluation["ideal"]
        cr = env.bench.control_radius_lambda_over_d
        summary.update({
            "residual_rms_nm": po["residual_rms_nm"], "strehl": po["strehl"], "reward_mean": po["reward_mean"],
            "contrast_profile": po.get("contrast_profile"),
            "reward_ratio": it["reward_mean"] / po["reward_mean"],
            "contrast_gain": {"2-6_lambda_over_d": contrast_gain(evaluation, 2.0, 6.0),
                              f"6-{cr:g}_lambda_over_d": contrast_gain(evaluation, 6.0, cr)},
            "strehl_integrator": it["strehl"], "strehl_po4ao": po["strehl"], "strehl_ideal": ideal["strehl"],
            "residual_rms_nm_integrator": it["residual_rms_nm"], "residual_rms_nm_ideal": ideal["residual_rms_nm"],
            "evaluation": evaluation,
        })
    return summary


def _atomic_write(path: Path, write) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_outputs(out: Path, state: TrainingState, summary: dict, arrays: dict[str, np.ndarray]) -> None:
    from .report import training_figures

    log = state.log
    arrays = dict(arrays)
    arrays.update({
        "train_po4ao_episode_reward": np.asarray(log.po4ao_reward),
        "train_po4ao_episode_strehl": np.asarray(log.po4ao_strehl),
        "train_po4ao_episode_rms_nm": np.asarray(log.po4ao_rms_nm),
        "train_integrator_episode_reward": np.asarray(log.integrator_reward),
        "train_integrator_episode_strehl": np.asarray(log.integrator_strehl),
        "train_integrator_episode_rms_nm": np.asarray(log.integrator_rms_nm),
        "train_dynamics_loss": np.asarray(log.dynamics_loss), "train_policy_loss": np.asarray(log.policy_loss),
        "train_seconds": np.asarray(log.train_seconds),
    })
    _atomic_write(out / "config.yaml", lambda p: Path(p).write_text(dump_config(state.cfg)))
    def write_npz(p: str) -> None:
        with open(p, "wb") as f:
            np.savez_compressed(f, **arrays)

    _atomic_write(out / "telemetry.npz", write_npz)
    _atomic_write(out / "summary.json", lambda p: Path(p).write_text(json.dumps(summary, indent=2)))
    training_figures(out)


def train_command(args: Namespace) -> int:
    from .cli import CLIError

    progress = not args.quiet
    saved = None
    if args.resume:
        saved = read_training(args.resume)
        cfg = saved.cfg
        out = Path(args.out) if args.out else Path(args.resume)
        if out.name == "checkpoint":
            out = out.parent
    else:
        cfg = load_config(args.preset, args.config, args.overrides)
        out = run_dir(args.out, cfg.preset, "po4ao", args.seed)
        if out.exists() and any(out.iterdir()):
            raise CLIError(f"--out {out}: exists and is not empty; choose another folder or use --resume")
    pc = cfg.po4ao
    frames = args.frames if args.frames is not None else (
        (pc.warmup_episodes + 10) * pc.episode_frames if not args.resume else 10 * pc.episode_frames)
    episodes = frames // pc.episode_frames
    if episodes < 1:
        raise CLIError(f"--frames: {frames} is less than one episode ({pc.episode_frames} frames)")
    t0 = time.perf_counter()
    env = AOEnv(cfg, cache_dir=args.cache_dir)
    if saved is not None:
        state = resume_state(saved, env)
    else:
        state = new_state(cfg, env, args.seed, progress)
    out.mkdir(parents=True, exist_ok=True)
    train_po4ao(state, env, episodes, progress, checkpoint_dir=out / "checkpoint")
    evaluation, arrays = (None, {}) if args.no_eval else final_evaluation(state, env, cfg.eval.frames, progress)
    summary = build_summary(state, env, evaluation, cfg.eval.frames)
    summary["wall_seconds"] = time.perf_counter() - t0
    write_outputs(out, state, summary, arrays)
    _print_summary(summary)
    print(f"report: {out}")
    return 0


def _print_summary(s: dict) -> None:
    print(f"PO4AO on {s['preset']}: {s['episodes']} episodes ({s['frames']} frames), integrator gain {s['gain']:.2f}, "
          f"{s['train_seconds_per_episode']:.2f} s training per episode")
    if "reward_ratio" in s:
        cg = s["contrast_gain"]
        print(f"  residual RMS: integrator {s['residual_rms_nm_integrator']:.1f} nm, PO4AO {s['residual_rms_nm']:.1f} nm,"
              f" reference {s['residual_rms_nm_ideal']:.1f} nm")
        print(f"  Strehl: integrator {s['strehl_integrator']:.4f}, PO4AO {s['strehl_po4ao']:.4f}, "
              f"reference {s['strehl_ideal']:.4f}")
        print(f"  reward ratio (integrator/PO4AO residual power) {s['reward_ratio']:.2f}; contrast gain "
              + ", ".join(f"{k}: {'n/a' if v is None else format(v, '.2f')}" for k, v in cg.items()))
    print(f"  first episode beating the integrator: "
          f"{'none' if s['frames_to_beat_integrator'] is None else str(s['frames_to_beat_integrator']) + ' frames'}")


def evaluate_command(args: Namespace) -> int:
    from .cli import staged_dir

    saved = read_training(args.checkpoint)
    cfg = saved.cfg
    env = AOEnv(cfg, cache_dir=args.cache_dir)
    state = resume_state(saved, env)
    frames = args.frames or cfg.eval.frames
    src = Path(args.checkpoint)
    if src.name == "checkpoint":
        src = src.parent
    target = Path(args.out) if args.out else src / "evaluation"
    with staged_dir(target, allow_existing=args.out is None) as tmp:
        evaluation, arrays = final_evaluation(state, env, frames, not args.quiet)
        summary = build_summary(state, env, evaluation, frames)
        write_outputs(tmp, state, summary, arrays)
    _print_summary(summary)
    print(f"report: {target}")
    return 0
