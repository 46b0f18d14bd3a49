"""The paper's data-mismatch experiment (sect. 7): train on other winds, evaluate on the true ones, recover.

Per seed, in ``out/seedS``:

1. ``trained/``: PO4AO trained with the wind speeds halved and the directions turned by 90 degrees;
2. ``evaluated/``: that checkpoint evaluated on the preset's winds against the integrator whose gain is
   searched on those winds (the paper: PO4AO still better close to the star, more wind-driven halo further
   out);
3. ``recovered/``: training goes on, on the preset's winds, with a data set bounded to
   ``capacity_episodes`` episodes; the report gives the PO4AO / integrator power ratio of each episode
   and how many frames it took to get back to the ratio the mismatched training reached on its own winds.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from po4ao.config import load_config
from po4ao.control.po4ao.checkpoint import read_training, resume_state
from po4ao.experiments.grid import command_line, fmt, is_done, write_results
from po4ao.experiments.summary import build_summary, write_outputs
from po4ao.experiments.train import controller_for, final_evaluation, integrator_level, run_training, train_segment
from po4ao.infra.threads import apply_threads
from po4ao.run.metrics import contrast_gains
from po4ao.sim import make_loop
from po4ao.tuning import gain_search

PAPER = "PO4AO still better than the integrator close to the star; more wind-driven halo further out (Fig. mismatch)"


def mismatched(wind_speeds: tuple[float, ...], directions: tuple[float, ...]) -> tuple[str, ...]:
    """Overrides of the training winds: speeds halved, directions turned by 90 degrees."""
    return ("atmosphere.wind_speeds_mps=[" + ",".join(f"{v * 0.5:g}" for v in wind_speeds) + "]",
            "atmosphere.wind_directions_deg=[" + ",".join(f"{(d + 90) % 360:g}" for d in directions) + "]")


def _ratio(log: dict[str, list[float]], e: int) -> float:
    return float(log["integrator_reward"][e] / log["po4ao_reward"][e])  # rewards are -power: int/po4ao power


def run_one(preset: str, seed: int, episodes: int, recover_episodes: int, capacity: int, out: Path,
            base_overrides: tuple[str, ...] = (), cache_dir: str | None = None, progress: bool = False,
            config_file: str | None = None) -> dict[str, Any]:
    original = load_config(preset, config_file, base_overrides)
    apply_threads(original.threads)
    train_cfg = load_config(preset, config_file, (*base_overrides, *mismatched(
        original.atmosphere.wind_speeds_mps, original.atmosphere.wind_directions_deg)))
    trained, evaluated, recovered = out / "trained", out / "evaluated", out / "recovered"
    if not is_done(trained, train_cfg, episodes):
        run_training(train_cfg, seed, episodes, trained, cache_dir, progress, evaluate=False)
    saved = read_training(trained)
    own_log = saved.meta["log"]
    own_ratio = _ratio(own_log, len(own_log["po4ao_reward"]) - 1)
    eval_cfg = dataclasses.replace(saved.cfg, atmosphere=original.atmosphere)
    eval_cfg = dataclasses.replace(eval_cfg, po4ao=dataclasses.replace(eval_cfg.po4ao, capacity_episodes=capacity))
    saved.cfg = eval_cfg
    loop = make_loop(eval_cfg, cache_dir)
    state = resume_state(saved, loop.model)
    state.gain = gain_search(loop, eval_cfg.eval.gain_candidates, eval_cfg.eval.gain_search_frames, seed=seed, progress=progress).gain
    # the supervisor compares with the integrator on the true winds, not with the level of the training winds
    state.integrator_level = integrator_level(loop, state.gain, seed, eval_cfg.supervisor.reference_frames)
    evaluation, arrays = final_evaluation(state, loop, eval_cfg, eval_cfg.eval.frames, progress)
    summary = build_summary(state, eval_cfg, loop, evaluation, eval_cfg.eval.frames)
    evaluated.mkdir(parents=True, exist_ok=True)
    write_outputs(evaluated, state, eval_cfg, summary, arrays)

    start = state.episodes_done
    ctl = controller_for(eval_cfg, loop, state)
    train_segment(ctl, loop, eval_cfg, recover_episodes, progress, checkpoint_dir=recovered / "checkpoint")
    rec = build_summary(state, eval_cfg, loop, None, eval_cfg.eval.frames)
    recovered.mkdir(parents=True, exist_ok=True)
    write_outputs(recovered, state, eval_cfg, rec, {})
    log = state.log.to_dict()
    ratios = [_ratio(log, e) for e in range(start, state.episodes_done)]
    back = next((i for i, r in enumerate(ratios) if own_ratio is not None and r >= 0.9 * own_ratio), None)
    gains = contrast_gains(evaluation["integrator"]["contrast_profile"], evaluation["po4ao"]["contrast_profile"],
                           loop.control_radius_lambda_over_d)
    return {"seed": seed, "integrator_gain_on_true_winds": state.gain,
            "contrast_gain_2_6": gains.median_2_6, "contrast_gain_outer": gains.median_outer,
            "residual_rms_nm_integrator": evaluation["integrator"]["residual_rms_nm"],
            "residual_rms_nm_po4ao": evaluation["po4ao"]["residual_rms_nm"],
            "ratio_on_own_winds": own_ratio, "recovery_ratios": ratios,
            "frames_to_recover": None if back is None else (back + 1) * eval_cfg.po4ao.episode_frames,
            "capacity_episodes": capacity}


def run_mismatch(preset: str, seeds: list[int], episodes: int, out: Path, recover_episodes: int = 5,
                 capacity: int = 5, base_overrides: tuple[str, ...] = (), cache_dir: str | None = None,
                 progress: bool = True, config_file: str | None = None, **_: Any) -> dict[str, Any]:
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for seed in seeds:
        rows.append(run_one(preset, seed, episodes, recover_episodes, capacity, out / f"seed{seed}",
                            base_overrides, cache_dir, progress, config_file))
        if progress:
            r = rows[-1]
            print(f"  seed {seed}: contrast gain 2-6 {fmt(r['contrast_gain_2_6'])}, outer "
                  f"{fmt(r['contrast_gain_outer'])}; frames to recover {r['frames_to_recover']}", flush=True)
    frames = load_config(preset, config_file, base_overrides).po4ao.episode_frames
    return write_results(out, {"experiment": "data-mismatch", "preset": preset, "seeds": seeds, "episodes": episodes,
                               "command": command_line("data-mismatch", preset, seeds, episodes, frames, base_overrides,
                                                       config_file),
                               "recover_episodes": recover_episodes, "paper": PAPER, "runs": rows}, _report)


def _report(res: dict[str, Any]) -> str:
    lines = [f"# `data-mismatch` on `{res['preset']}`", "",
             (f"Trained with the wind speeds halved and directions turned by 90 degrees ({res['episodes']} episodes), "
             f"evaluated on the preset's winds against the integrator tuned on them, then trained on for "
             f"{res['recover_episodes']} episodes on the preset's winds. {res['date']}, {res['machine']}. Command: "
             f"`{res['command']}`."),
             "", f"Paper: {res['paper']}.", "",
             ("| seed | contrast gain 2-6 lambda/D | contrast gain 6 lambda/D to control radius | residual int / PO4AO (nm) | "
             "power ratio on its own winds | power ratio per episode after the switch | frames to recover |"),
             "|---|---|---|---|---|---|---|"]
    for r in res["runs"]:
        seq = ", ".join(f"{x:.2f}" for x in r["recovery_ratios"])
        lines.append(f"| {r['seed']} | {fmt(r['contrast_gain_2_6'])} | {fmt(r['contrast_gain_outer'])} | "
                     f"{r['residual_rms_nm_integrator']:.1f} / {r['residual_rms_nm_po4ao']:.1f} | "
                     f"{fmt(r['ratio_on_own_winds'])} | {seq} | {r['frames_to_recover']} |")
    mean = np.mean([r["contrast_gain_2_6"] for r in res["runs"] if r["contrast_gain_2_6"] is not None] or [np.nan])
    lines += ["", f"Mean contrast gain 2-6 lambda/D: {mean:.2f}."]
    return "\n".join(lines) + "\n"
