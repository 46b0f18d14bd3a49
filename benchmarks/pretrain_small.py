"""Pretraining from recorded integrator telemetry on `small`: does it replace part of the warm-up?

    python benchmarks/pretrain_small.py [--seeds 0 1] [--policy-episodes 5] [--warmup-left 2] [--telemetry-seed 500]

1. Telemetry: the integrator at its tuned gain (searched on the telemetry's own turbulence, seed ``--telemetry-seed``,
   none of the training or evaluation seeds) for ``warmup_episodes x episode_frames`` transitions, written to an AOT
   file and read back (the path a bench's data takes). Twice: a plain integrator (what a bench records), and the
   warm-up's own noisy integrator (binary exploration noise falling linearly to zero over the same episodes), to
   measure whether the exploration noise matters.
2. Per training seed, on that seed's turbulence and evaluation (the same for all three):
   (a) ``scratch``: the preset's training, ``warmup_episodes`` of fresh warm-up then ``--policy-episodes``;
   (b) ``pretrained``: :func:`po4ao.experiments.pretrain.pretrain_command` on the plain telemetry (the same gain as (a)),
       then ``--warmup-left`` episodes of fresh warm-up and the same ``--policy-episodes``;
   (c) ``pretrained_noisy``: as (b) on the noisy telemetry.
   Reported: the final evaluation's true residual (nm) and Strehl of the deployed policy (the training's own final
   evaluation less the delay-free reference, to save time), the integrator's on the same evaluation, and the fresh
   warm-up frames each used.

Writes benchmarks/results/pretrain_small.json (after every run, so a partial result survives).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, write_json

from po4ao.config import load_config
from po4ao.control import Integrator
from po4ao.control.controllers import IntegratorController, LoopController
from po4ao.control.po4ao import NoisyIntegrator, warmup_sigma
from po4ao.control.po4ao.checkpoint import read_training, resume_state
from po4ao.control.po4ao.controller import deployed_supervisor
from po4ao.experiments.pretrain import pretrain_command
from po4ao.experiments.train import run_training
from po4ao.infra.threads import apply_threads
from po4ao.run.aot import read_aot, write_aot
from po4ao.run.frames import run_loop
from po4ao.run.recording import TelemetryRecorder
from po4ao.run.rollout import evaluate, summarise
from po4ao.run.telemetry import LoopTelemetry
from po4ao.sim import make_env
from po4ao.tuning import gain_search

SCRATCH = Path(os.environ.get("PO4AO_SCRATCH", "/work/scratch/pretrain_small"))


def record(env: Any, gain: float, seed: int, episodes: int, frames: int, noise_nm: float) -> LoopTelemetry:
    """``episodes x frames`` transitions of the integrator (plus the warm-up's noise schedule if ``noise_nm``)."""
    loop, model = env.loop, env.model
    rng = np.random.default_rng([seed, 7])
    law = NoisyIntegrator(gain, 0.0, model.projection, model.grid, rng)
    ctl = LoopController(model, law) if noise_nm else IntegratorController(model, gain)
    rec = TelemetryRecorder(loop)
    signals = rec.reset(seed=seed)
    ctl.reset(loop.command)
    for e in range(episodes):
        law.sigma = warmup_sigma(e, episodes, noise_nm)
        _, signals = run_loop(rec, ctl, frames + (e == episodes - 1), signals=signals)
    return rec.telemetry("noisy integrator" if noise_nm else "integrator", gain)


def final_evaluation(out: Path, env: Any, cfg: Any, integrator: bool = False) -> dict[str, Any]:
    """The final evaluation (as :func:`po4ao.experiments.train.final_evaluation`, less the delay-free reference), from
    the run's checkpoint: the deployed policy under a fresh supervisor on the seed's evaluation turbulence, and with
    ``integrator`` the tuned integrator on the same."""
    state = resume_state(read_training(out), env.model)
    seed = state.seed + cfg.eval.seed_offset
    sup = deployed_supervisor(state, env.model)  # evaluate starts it from the mirror's command
    out_: dict[str, Any] = {}
    for name, ctrl in (("po4ao", sup), ("integrator", Integrator(state.gain)))[: 2 if integrator else 1]:
        s = summarise(evaluate(env.loop, ctrl, seed, cfg.eval.frames, cfg.eval.settle_frames, state.gain), env.loop)
        out_[name] = {"residual_rms_nm": s["residual_rms_nm"], "strehl": s["strehl"]}
    out_["po4ao"]["supervisor"] = sup.summary()
    return out_


def brief(summary: dict[str, Any]) -> dict[str, Any]:
    keys = ("gain", "episodes", "warmup_episodes", "frames_to_beat_integrator", "wall_seconds")
    out = {k: summary.get(k) for k in keys}
    out["first_policy_episode"] = summary["supervisor"]["first_policy_episode"]
    out["last_episode_residual_rms_nm"] = summary["last_episode"]["po4ao_residual_rms_nm"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--policy-episodes", type=int, default=5)
    ap.add_argument("--warmup-left", type=int, default=2)
    ap.add_argument("--telemetry-seed", type=int, default=500)
    ap.add_argument("--preset", default="small", help="small (the measurement); tiny for a smoke run")
    ap.add_argument("--out", default="pretrain_small.json")
    args = ap.parse_args()
    cfg = load_config(args.preset)
    apply_threads(cfg.threads)
    pc = cfg.po4ao
    W, T, N = pc.warmup_episodes, pc.episode_frames, args.policy_episodes
    env = make_env(cfg)
    t0 = time.perf_counter()
    result: dict[str, Any] = {
        "machine": machine(), "preset": args.preset, "command": " ".join(["python", *sys.argv]),
        "protocol": {"warmup_episodes_scratch": W, "warmup_episodes_pretrained": args.warmup_left,
                     "policy_episodes": N, "episode_frames": T, "telemetry_seed": args.telemetry_seed,
                     "telemetry_transitions": W * T, "warmup_noise": pc.warmup_noise,
                     "eval_frames": cfg.eval.frames, "eval_seed": f"seed + {cfg.eval.seed_offset}"},
        "telemetry": {}, "runs": {}}
    search = gain_search(env.loop, cfg.eval.gain_candidates, cfg.eval.gain_search_frames, seed=args.telemetry_seed)
    files = {}
    for name, noise in (("plain", 0.0), ("noisy", pc.warmup_noise)):
        t1 = time.perf_counter()
        tel = record(env, search.gain, args.telemetry_seed, W, T, noise)
        files[name] = write_aot(tel, SCRATCH / f"telemetry_{args.preset}_{name}.fits")
        back = read_aot(files[name])
        assert np.array_equal(back.commands, tel.commands) and np.array_equal(back.signals, tel.signals)
        result["telemetry"][name] = {
            "controller": tel.controller, "gain": tel.gain, "frames": tel.frames, "seed": tel.seed,
            "true_residual_rms_nm": float(np.mean(tel.truth_residual_rms_nm[T:])),  # type: ignore[index]
            "file_bytes": files[name].stat().st_size, "seconds": time.perf_counter() - t1}
        print(f"telemetry {name}: gain {tel.gain:.2f}, {tel.frames} frames, true residual "
              f"{result['telemetry'][name]['true_residual_rms_nm']:.1f} nm", flush=True)
    for seed in args.seeds:
        runs: dict[str, Any] = {}
        result["runs"][str(seed)] = runs
        t1 = time.perf_counter()
        out = SCRATCH / f"{args.preset}_scratch_{seed}"
        scratch = run_training(cfg, seed, W + N, out, evaluate=False, loop=env.loop)
        ev = final_evaluation(out, env, cfg, integrator=True)
        runs["scratch"] = {**brief(scratch), "fresh_warmup_frames": W * T, "telemetry_frames": 0,
                           "residual_rms_nm": ev["po4ao"]["residual_rms_nm"], "strehl": ev["po4ao"]["strehl"],
                           "eval_supervisor": ev["po4ao"]["supervisor"], "integrator": ev["integrator"],
                           "seconds": time.perf_counter() - t1}
        write_json(args.out, result)
        print(f"seed {seed} scratch: {ev['po4ao']['residual_rms_nm']:.2f} nm (integrator "
              f"{ev['integrator']['residual_rms_nm']:.2f} nm), gain {scratch['gain']:.2f}", flush=True)
        for name in ("plain", "noisy"):
            t1 = time.perf_counter()
            out = SCRATCH / f"{args.preset}_pretrained_{name}_{seed}"
            pre = pretrain_command(cfg, files[name], out, seed=seed, warmup_episodes=args.warmup_left,
                                   gain=scratch["gain"], loop=env.loop)
            saved = read_training(out)
            summary = run_training(saved.cfg, seed, args.warmup_left + N, out, saved=saved, evaluate=False, loop=env.loop)
            ev = final_evaluation(out, env, saved.cfg)["po4ao"]
            runs[f"pretrained_{name}"] = {
                **brief(summary), "fresh_warmup_frames": args.warmup_left * T, "telemetry_frames": pre["frames"],
                "residual_rms_nm": ev["residual_rms_nm"], "strehl": ev["strehl"], "eval_supervisor": ev["supervisor"],
                "pretrain": {k: pre[k] for k in ("episodes", "frames", "rounds", "validation_loss_before",
                                                 "validation_loss_after", "seconds", "gain")},
                "seconds": time.perf_counter() - t1}
            write_json(args.out, result)
            print(f"seed {seed} pretrained ({name}): {ev['residual_rms_nm']:.2f} nm, held-out dynamics loss "
                  f"{np.mean(pre['validation_loss_before']):.3f} -> {np.mean(pre['validation_loss_after']):.3f}",
                  flush=True)
    table = {}
    for key in ("scratch", "pretrained_plain", "pretrained_noisy"):
        rms = [r[key]["residual_rms_nm"] for r in result["runs"].values() if key in r]
        table[key] = {"residual_rms_nm_mean": float(np.mean(rms)), "per_seed": rms,
                      "fresh_warmup_frames": result["runs"][str(args.seeds[0])][key]["fresh_warmup_frames"]}
    result["table"] = table
    result["seconds"] = time.perf_counter() - t0
    write_json(args.out, result)


if __name__ == "__main__":
    main()
