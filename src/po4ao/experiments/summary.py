"""A training's ``summary.json`` and run folder: what was learned, what it gained, and how the loop fared.

Every run reports the loop's own account of the training (the supervisor's: trips, fallback frames, frames lost,
recoveries, the worst episode after the hand-over), observed and, where the bench has it, true.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from po4ao.config import Config, dump_config
from po4ao.control.po4ao.state import TrainingLog, TrainingState
from po4ao.infra.io import atomic_write_text, save_npz
from po4ao.loop import AOLoop
from po4ao.run.metrics import contrast_gains, flat_metrics, true_vs_observed
from po4ao.run.rollout import bench_facts


def _finite(x: float) -> float | None:
    return float(x) if x is not None and math.isfinite(x) else None


def first_policy_episode(log: TrainingLog, warmup: int, frames: int) -> int | None:
    """The first episode after the warm-up in which the policy drove at least one frame."""
    return next((e for e in range(warmup, len(log.fallback_frames)) if log.fallback_frames[e] < frames), None)


def worst_after_handover(log: TrainingLog, first: int | None) -> dict[str, Any]:
    """The worst episode from the first one the policy drove: observed (power over the integrator's level) and,
    where a baseline was replayed, true (residual RMS over the baseline's on the same turbulence)."""
    if first is None:
        return {"episode": None, "observed_power_ratio": None, "residual_rms_ratio": None}
    seen = [(-r / lv, e) for e, (r, lv) in enumerate(zip(log.po4ao_reward, log.integrator_level))
            if e >= first and math.isfinite(r) and math.isfinite(lv) and lv > 0]
    truth = [(p / i, e) for e, (p, i) in enumerate(zip(log.po4ao_rms_nm, log.integrator_rms_nm))
             if e >= first and math.isfinite(p) and math.isfinite(i) and i > 0]
    worst = max(truth or seen, default=(None, None))
    return {"episode": worst[1], "observed_power_ratio": max(seen)[0] if seen else None,
            "residual_rms_ratio": max(truth)[0] if truth else None}


def build_summary(state: TrainingState, cfg: Config, loop: AOLoop, evaluation: dict | None, eval_frames: int,
                  gain_search: dict[str, Any] | None = None) -> dict:
    log = state.log
    W, T = cfg.po4ao.warmup_episodes, cfg.po4ao.episode_frames
    beat = next((e for e in range(W, len(log.po4ao_reward))
                 if log.po4ao_reward[e] > (log.integrator_reward[e] if math.isfinite(log.integrator_reward[e])
                                           else -log.integrator_level[e])), None)
    first = first_policy_episode(log, W, T)
    summary: dict[str, Any] = {
        "controller": "po4ao", "preset": cfg.preset, "frames": state.episodes_done * T, "seed": state.seed,
        "episode_frames": T, "warmup_episodes": W, "episodes": state.episodes_done, "gain": state.gain,
        "gain_search": {str(k): v for k, v in state.gain_scores.items()},
        **({"gain_search_details": gain_search} if gain_search else {}),
        "frames_to_beat_integrator": None if beat is None else (beat + 1) * T,
        "train_seconds_per_episode": float(np.mean(log.train_seconds)) if log.train_seconds else None,
        "training_mode": "concurrent" if cfg.runtime.concurrent else "paused",
        **({"time_scale": cfg.runtime.time_scale} if cfg.runtime.concurrent else {}),
        "train_device": str(state.learner.device),
        **bench_facts(loop), "eval_frames": eval_frames,
        "coronagraph": cfg.science.coronagraph,
        "lyot_mask_radius_lambda_over_d": cfg.science.lyot_mask_radius_lambda_over_d,
        "last_episode": {"po4ao_residual_rms_nm": _finite(log.po4ao_rms_nm[-1]) if log.po4ao_rms_nm else None,
                         "integrator_residual_rms_nm": (_finite(log.integrator_rms_nm[-1]) if log.integrator_rms_nm
                                                        else None)},
        "worst_episode_rms_ratio": log.worst_ratio(W),
        "deployed_policy": ({"version": state.verified.snapshot.version, "verified_on_episode": state.verified.episode,
                             "power_ratio_to_integrator_level": state.verified.score} if state.verified is not None
                            else {"version": state.learner.version, "verified_on_episode": None}),
        "supervisor": {
            "handed_over": state.handed_over,
            "first_policy_episode": first,
            "trips": int(sum(log.trips)), "fallback_frames_after_warmup": int(sum(log.fallback_frames[W:])),
            "frames_lost": int(np.nansum(log.lost_frames)),
            "frames_lost_after_handover": int(np.nansum(log.lost_frames[first:])) if first is not None else 0,
            "recoveries": sum(ev["event"].startswith("loop lost") for ev in log.events),
            "worst_episode_after_handover": worst_after_handover(log, first),
            "rollbacks": sum("rolled back" in ev["event"] for ev in log.events),
            "mirror_restores": sum(ev["event"].startswith("mirror restored") for ev in log.events),
            "recaptures": sum(ev["event"].startswith("loop lost") and "modulation on" in ev["event"]
                              for ev in log.events),
            "events": log.events,
        },
    }
    if evaluation is not None:
        po, it, ideal = evaluation["po4ao"], evaluation["integrator"], evaluation["ideal"]
        cr = loop.control_radius_lambda_over_d  # type: ignore[attr-defined]  # a simulator's evaluation
        gains = contrast_gains(it["contrast_profile"], po["contrast_profile"], cr)
        summary.update({
            "residual_rms_nm": po["residual_rms_nm"], "strehl": po["strehl"], "reward_mean": po["reward_mean"],
            "contrast_profile": po.get("contrast_profile"),
            "reward_ratio": it["reward_mean"] / po["reward_mean"],
            # the same in the loop model's inner product (the pupil-plane power of the observed residual)
            "power_ratio": it["power_mean"] / po["power_mean"],
            "reward_ratio_noiseless": (it["reward_mean_noiseless"] / po["reward_mean_noiseless"]
                                       if it.get("reward_mean_noiseless") and po.get("reward_mean_noiseless")
                                       else None),
            # what of the observed gain the science camera would see (truth, on a simulator)
            "true_vs_observed": true_vs_observed(it, po),
            "contrast_gain": gains.medians(), "contrast_gain_range": gains.band_range(),
            "strehl_integrator": it["strehl"], "strehl_po4ao": po["strehl"], "strehl_ideal": ideal["strehl"],
            "residual_rms_nm_integrator": it["residual_rms_nm"], "residual_rms_nm_ideal": ideal["residual_rms_nm"],
            "residual_controlled_rms_nm": {name: e.get("residual_controlled_rms_nm") for name, e in evaluation.items()},
            "evaluation": evaluation,
        })
        summary["supervisor"]["evaluation"] = {k: po["supervisor"][k] for k in
                                               ("trips", "fallback_frames", "recoveries", "frames_lost")}
    train = {"dynamics_loss": log.dynamics_loss[-1] if log.dynamics_loss else None,
             "validation_loss": log.validation_loss[-1] if log.validation_loss else None,
             "policy_loss": log.policy_loss[-1] if log.policy_loss else None,
             "seconds_per_episode": summary["train_seconds_per_episode"],
             "trips": summary["supervisor"]["trips"], "rollbacks": summary["supervisor"]["rollbacks"],
             "frames_lost": summary["supervisor"]["frames_lost"],
             "validation_loss_member": {str(e): v for e, v in
                                        enumerate(log.validation_loss_members[-1] if log.validation_loss_members else [])}}
    evals = {name: {k: v for k, v in e.items() if k != "contrast_profile"} for name, e in (evaluation or {}).items()}
    summary["metrics"] = flat_metrics({"train": train, "eval": evals})
    return summary


def write_outputs(out: Path, state: TrainingState, cfg: Config, summary: dict, arrays: dict[str, np.ndarray]) -> None:
    from po4ao.experiments.report import training_figures

    log = state.log
    arrays = dict(arrays)
    arrays.update({
        "train_po4ao_episode_reward": np.asarray(log.po4ao_reward),
        "train_po4ao_episode_strehl": np.asarray(log.po4ao_strehl),
        "train_po4ao_episode_rms_nm": np.asarray(log.po4ao_rms_nm),
        "train_integrator_episode_reward": np.asarray(log.integrator_reward),
        "train_integrator_episode_strehl": np.asarray(log.integrator_strehl),
        "train_integrator_episode_rms_nm": np.asarray(log.integrator_rms_nm),
        "train_integrator_level": np.asarray(log.integrator_level),
        "train_dynamics_loss": np.asarray(log.dynamics_loss), "train_policy_loss": np.asarray(log.policy_loss),
        "train_seconds": np.asarray(log.train_seconds),
        "train_validation_loss": np.asarray(log.validation_loss),
        "train_validation_loss_members": np.asarray([m for m in log.validation_loss_members if m] or np.zeros((0, 0))),
        "train_handover_ratio": np.asarray(log.handover_ratio),
        "train_fallback_frames": np.asarray(log.fallback_frames), "train_trips": np.asarray(log.trips),
        "train_lost_frames": np.asarray(log.lost_frames),
    })
    atomic_write_text(out / "config.yaml", dump_config(cfg))
    save_npz(out / "telemetry.npz", arrays)
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
    training_figures(out)
