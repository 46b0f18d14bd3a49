"""ELT scale (paper sect. 6-7: Figs. pcs_train and pcs_contrast, Table 3's ELT column): PO4AO on the 40 m bench.

Per run, in ``out``:

1. the bench's calibration, loaded from the cache or built once (an estimate of its cost is printed first,
   then progress bars); the build time is recorded;
2. timing on the calibrated bench: one simulated loop frame, the integrator's control step and PO4AO's
   control step as deployed (history ring, policy network, projection onto the controlled KL modes), at
   batch 1 on this machine, median and 99th percentile;
3. ``seedS/``: a short closed loop, the same protocol as ``po4ao train`` (gain search, noisy-integrator
   warm-up, Algorithm 1, final evaluation against the integrator on the same turbulence and noise), with
   the warm-up and the evaluation shortened by :data:`SHORT` (``--set`` overrides them) and
   :data:`POLICY_EPISODES` episodes after the warm-up unless ``--frames`` says otherwise.

The paper ran its ELT case on a GPU and to convergence (46 000 frames); on a CPU the short loop shows that
the pipeline runs at this size and what each part costs, not the converged gain.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from po4ao.config import Config, load_config
from po4ao.control.controllers import IntegratorController
from po4ao.control.po4ao import PO4AOAgent
from po4ao.control.po4ao.state import build_learner
from po4ao.experiments.cost import duration, measure_costs, median_seconds, run_seconds
from po4ao.experiments.grid import command_line, fmt, is_done, metrics, write_results
from po4ao.experiments.train import run_training
from po4ao.infra.threads import apply_threads
from po4ao.sim import SimulatedLoop, needs_modulated_reconstructor
from po4ao.sim.calibration import cache_path, get_bootstrap_reconstructor, get_calibration
from po4ao.sim.optics import Bench

DESCRIPTION = "the 40 m bench: calibration built once (cached), PO4AO's inference and training time, a short loop"

SHORT = ("po4ao.warmup_episodes=2", "eval.frames=200", "eval.settle_frames=100", "eval.gain_search_frames=150",
         "eval.gain_candidates=[0.3,0.4,0.5,0.6]")
"""The short loop's protocol, applied before the user's ``--set`` (which wins)."""

POLICY_EPISODES = 2
"""Episodes after the warm-up when ``--frames`` is not given."""

PAPER = {"inference_ms": "0.37 ms (CNN 2 at ELT size, laptop GPU; Table 3)",
         "train_s_per_episode": "7 s (ELT, laptop GPU; sect. 6)",
         "loop": "PO4AO better than the average integrator right after the warm-up (Fig. pcs_train)"}


def _quantiles(seconds: list[float]) -> dict[str, float]:
    ms = 1e3 * np.asarray(seconds)
    return {"median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)), "repeats": int(ms.size)}


def calibrate(cfg: Config, cache_dir: str | None, progress: bool) -> tuple[SimulatedLoop, dict[str, Any]]:
    """The calibrated bench, with what the calibration cost (or that it came from the cache)."""
    t0 = time.perf_counter()
    bench = Bench(cfg)
    built_s = time.perf_counter() - t0
    path = cache_path(cfg, cache_dir)
    stamp = path.stat().st_mtime_ns if path.is_file() else None
    cached = stamp is not None
    info: dict[str, Any] = {"bench_build_seconds": built_s, "cache": str(path), "cached": cached,
                            "n_actuators": int(bench.n_actuators), "n_signals": int(bench.wfs.n_signals)}
    if not cached:
        flat = np.zeros(bench.n_actuators)
        info["sensor_pass_seconds"] = median_seconds(lambda: bench.calibration_signal(flat), 3)
        info["estimate_seconds"] = 2 * bench.n_actuators * info["sensor_pass_seconds"]
        if progress:
            print(f"elt-scale: no cached calibration for {cfg.preset}; building it: about "
                  f"{duration(info['estimate_seconds'])} for the {2 * bench.n_actuators} push-pull sensor passes "
                  f"({1e3 * info['sensor_pass_seconds']:.0f} ms each here), plus the KL basis; cached in {path}",
                  flush=True)
    t0 = time.perf_counter()
    cal = get_calibration(cfg, bench, cache_dir, progress=progress)
    info["calibration_seconds"] = time.perf_counter() - t0
    info["cached"] = cached and path.stat().st_mtime_ns == stamp  # a stale or corrupt cache is rebuilt
    info["n_controlled_modes"] = int(cal.n_controlled)
    boot = None
    if needs_modulated_reconstructor(cfg):
        boot = get_bootstrap_reconstructor(cfg, bench, cal, cache_dir, progress=progress)
    return SimulatedLoop(cfg, bench, cal, bootstrap_reconstructor=boot), info


def timing(loop: SimulatedLoop, cfg: Config, seed: int, frames: int = 20, repeats: int = 50) -> dict[str, Any]:
    """Loop frame, integrator step and PO4AO step (untrained weights: the cost does not depend on them)."""
    signals = loop.reset(seed=seed)
    ctl = IntegratorController(loop.model, cfg.loop.gain, loop.command)
    grid = loop.model.grid
    step, act, seen = [], [], []
    for _ in range(frames):  # timed by hand: the frame path's two halves apart
        t0 = time.perf_counter()
        command = ctl.step(signals)
        t1 = time.perf_counter()
        signals = loop.step(command)
        act.append(t1 - t0)
        step.append(time.perf_counter() - t1)
        seen.append(grid.to_image(ctl.observe_signals(signals)))
    obs = seen[-1]
    learner, _ = build_learner(loop.model, cfg.po4ao, seed, cfg.loop.gain, segments=0)
    learner.set_scale(np.stack(seen))  # as training fixes it from the first episode
    agent = PO4AOAgent(learner.policy, learner.scale, grid.shape, learner.device, learner.version)
    agent.act(obs)  # warm the allocator
    po = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        agent.act(obs)
        po.append(time.perf_counter() - t0)
    return {"frame": _quantiles(step), "integrator_step": _quantiles(act), "po4ao_step": _quantiles(po),
            "grid": list(grid.shape), "torch_threads": torch.get_num_threads(), "device": str(learner.device)}


def run_elt_scale(preset: str, seeds: list[int], episodes: int, out: Path, base_overrides: tuple[str, ...] = (),
                  cache_dir: str | None = None, progress: bool = True, config_file: str | None = None,
                  **_: Any) -> dict[str, Any]:
    """Calibrate (or load), time, then run the short loop once per seed; returns what ``results.json`` holds.
    A seed whose ``summary.json`` exists is not run again."""
    cfg = load_config(preset, config_file, (*SHORT, *base_overrides))
    apply_threads(cfg.threads)
    out.mkdir(parents=True, exist_ok=True)
    loop, cal = calibrate(cfg, cache_dir, progress)
    times = timing(loop, cfg, seeds[0])
    if progress:
        per_seed = run_seconds(measure_costs(cfg, bench=loop.bench), cfg, episodes)  # type: ignore[attr-defined]
        print(f"elt-scale: one loop frame {times['frame']['median_ms']:.0f} ms, PO4AO's control step "
              f"{times['po4ao_step']['median_ms']:.1f} ms here; the short loop ({episodes} episodes of "
              f"{cfg.po4ao.episode_frames} frames, training and evaluation) takes about {duration(per_seed)} "
              f"per seed", flush=True)
    rows = []
    for seed in seeds:
        folder = out / f"seed{seed}"
        done = is_done(folder, cfg, episodes)
        summary = (json.loads((folder / "summary.json").read_text()) if done
                   else run_training(cfg, seed, episodes, folder, cache_dir, progress, loop=loop))
        rows.append({"seed": seed, "folder": str(folder), **metrics(summary),
                     "episodes": summary["episodes"], "warmup_episodes": summary["warmup_episodes"]})
        if progress:
            r = rows[-1]
            print(f"  seed {seed}: residual {fmt(r['residual_rms_nm_integrator'], '.1f')} -> "
                  f"{fmt(r['residual_rms_nm_po4ao'], '.1f')} nm, reward ratio {fmt(r['reward_ratio'])}, "
                  f"{fmt(r['train_seconds_per_episode'], '.1f')} s of training per episode", flush=True)
    return write_results(out, {"experiment": "elt-scale", "preset": preset, "seeds": seeds, "episodes": episodes,
                               "command": command_line("elt-scale", preset, seeds, episodes, cfg.po4ao.episode_frames,
                                                       base_overrides, config_file),
                               "overrides": [*SHORT, *base_overrides], "calibration": cal, "timing": times,
                               "paper": PAPER, "runs": rows}, _report)


def _report(res: dict[str, Any]) -> str:
    cal, t = res["calibration"], res["timing"]
    est = cal.get("estimate_seconds")
    how = ("loaded from the cache" if cal["cached"] else f"built here in {duration(cal['calibration_seconds'])}"
           + (f" (estimated {duration(est)})" if est else " (a stale cache, rebuilt)"))
    lines = [f"# `elt-scale` on `{res['preset']}`", "", DESCRIPTION[0].upper() + DESCRIPTION[1:] + ".", "",
             (f"{cal['n_actuators']} active actuators, {cal['n_controlled_modes']} controlled KL modes, "
              f"{cal['n_signals']} sensor signals; calibration {how}. {res['date']}, {res['machine']}; "
              f"torch on {t['device']} with {t['torch_threads']} thread(s). Command: `{res['command']}`; overrides (the protocol's, then --set): "
              f"{', '.join(res['overrides'])}."), "",
             "| quantity | paper | ours (median / p99) |", "|---|---|---|"]

    def row(what: str, paper: str, q: dict[str, float], spec: str) -> str:
        return f"| {what} | {paper} | {q['median_ms']:{spec}} / {q['p99_ms']:{spec}} ms |"

    lines += [row(f"PO4AO control step at batch 1 ({t['grid'][0]}x{t['grid'][1]})", res["paper"]["inference_ms"],
                  t["po4ao_step"], ".2f"),
              row("integrator control step", "", t["integrator_step"], ".2f"),
              row("one simulated loop frame (turbulence, mirror, sensor)", "", t["frame"], ".0f"), "",
              ("| seed | episodes (warm-up) | training s / episode (paper: 7) | residual int / PO4AO (nm) | "
               "reward ratio | contrast gain 2-6 | worst episode / int | trips | PO4AO took over |"),
              "|---|---|---|---|---|---|---|---|---|"]
    for r in res["runs"]:
        lines.append(f"| {r['seed']} | {r['episodes']} ({r['warmup_episodes']}) | "
                     f"{fmt(r['train_seconds_per_episode'], '.1f')} | "
                     f"{fmt(r['residual_rms_nm_integrator'], '.1f')} / {fmt(r['residual_rms_nm_po4ao'], '.1f')} | "
                     f"{fmt(r['reward_ratio'])} | {fmt(r['contrast_gain_2_6'])} | "
                     f"{fmt(r['worst_episode_rms_ratio'])} | {r['trips']} | {'yes' if r['handed_over'] else 'no'} |")
    lines += ["", (f"Paper: {res['paper']['loop']}. The paper trained to convergence (46 000 frames) on a GPU; "
                   "this short loop shows the pipeline at this size and its costs.")]
    return "\n".join(lines) + "\n"
