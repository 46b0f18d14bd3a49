"""Robustness grid: PO4AO against the integrator tuned for each condition, one factor at a time around a
preset's conditions (plus a few combinations), several seeds each.

Each (condition, seed) is one full ``po4ao train`` (gain search on that condition, warm-up, policy
episodes, final evaluation) in its own folder under ``out``; a finished one (its ``summary.json`` exists) is
skipped on a re-run, and a run that fails is recorded with its error, not allowed to stop the grid.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import platform
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..config import Config, ConfigError, load_config
from ..io import atomic_write_text
from ..runner_po4ao import run_training
from ..threads import apply_threads, thread_environment

TARGETS = {"worst_episode_rms_ratio": 1.5, "reward_ratio": 1.5, "reward_ratio_at_preset": 3.0}


@dataclass(frozen=True)
class Condition:
    name: str
    overrides: tuple[str, ...]
    """``section.field=value`` lines, relative to the preset (wind factors are applied to its winds)."""


def conditions(cfg: Config) -> list[Condition]:
    """The grid around ``cfg``'s atmosphere and star: each factor alone, then a few combinations."""
    atm = cfg.atmosphere

    def winds(factor: float) -> str:
        return "atmosphere.wind_speeds_mps=[" + ",".join(f"{v * factor:g}" for v in atm.wind_speeds_mps) + "]"

    turned = "atmosphere.wind_directions_deg=[" + ",".join(f"{(d + 90) % 360:g}" for d in atm.wind_directions_deg) + "]"
    return [
        Condition("preset", ()),
        Condition("wind_x0.5", (winds(0.5),)),
        Condition("wind_x2", (winds(2.0),)),
        Condition("wind_dir+90", (turned,)),
        Condition("r0_8cm", ("atmosphere.r0_m=0.08",)),
        Condition("r0_12cm", ("atmosphere.r0_m=0.12",)),
        Condition("r0_20cm", ("atmosphere.r0_m=0.20",)),
        Condition("mag5", ("wfs.magnitude=5",)),
        Condition("mag9", ("wfs.magnitude=9",)),
        Condition("r0_12cm+mag5", ("atmosphere.r0_m=0.12", "wfs.magnitude=5")),
        Condition("wind_x2+mag5", (winds(2.0), "wfs.magnitude=5")),
    ]


def _run_one(preset: str, config_file: str | None, base_overrides: tuple[str, ...], cond: Condition, seed: int,
             episodes: int, out: str, cache_dir: str | None) -> dict[str, Any]:
    """One grid point, in a worker process. Never raises: an error is the result."""
    t0 = time.perf_counter()
    folder = Path(out) / f"{cond.name}__seed{seed}"
    try:
        cfg = load_config(preset, config_file, (*base_overrides, *cond.overrides))
        apply_threads(cfg.threads)
        summary = run_training(cfg, seed, episodes, folder, cache_dir)
        return {"condition": cond.name, "seed": seed, "folder": str(folder), **_metrics(summary)}
    except Exception as exc:  # noqa: BLE001 - a failed grid point is recorded, not fatal to the grid
        last = traceback.format_exception_only(type(exc), exc)[-1].strip()
        return {"condition": cond.name, "seed": seed, "folder": str(folder), "aborted": last,
                "wall_seconds": time.perf_counter() - t0}


def _metrics(s: dict[str, Any]) -> dict[str, Any]:
    cg = s.get("contrast_gain") or {}
    sv = s["supervisor"]
    return {"aborted": None, "gain": s["gain"], "reward_ratio": s.get("reward_ratio"),
            "contrast_gain_2_6": cg.get("2-6_lambda_over_d"),
            "residual_rms_nm_integrator": s.get("residual_rms_nm_integrator"),
            "residual_rms_nm_po4ao": s.get("residual_rms_nm"),
            "strehl_integrator": s.get("strehl_integrator"), "strehl_po4ao": s.get("strehl_po4ao"),
            "worst_episode_rms_ratio": s["worst_episode_rms_ratio"], "trips": sv["trips"],
            "fallback_frames_after_warmup": sv["fallback_frames_after_warmup"], "handed_over": sv["handed_over"],
            "first_policy_episode": sv["first_policy_episode"], "rollbacks": sv["rollbacks"],
            "eval_trips": len(s["evaluation"]["po4ao"]["supervisor"]["trips"]) if "evaluation" in s else None,
            "wall_seconds": s.get("wall_seconds")}


def _load_done(folder: Path, cond: Condition, seed: int) -> dict[str, Any] | None:
    path = folder / f"{cond.name}__seed{seed}" / "summary.json"
    if not path.is_file():
        return None
    try:
        return {"condition": cond.name, "seed": seed, "folder": str(path.parent),
                **_metrics(json.loads(path.read_text()))}
    except (OSError, ValueError, KeyError):
        return None


def run_robustness(preset: str, seeds: list[int], episodes: int, out: Path, workers: int = 1,
                   only: list[str] | None = None, base_overrides: tuple[str, ...] = (),
                   cache_dir: str | None = None, progress: bool = True,
                   config_file: str | None = None) -> dict[str, Any]:
    """Run (or complete) the grid; returns what ``results.json`` holds."""
    cfg = load_config(preset, config_file, base_overrides)
    grid = [c for c in conditions(cfg) if not only or c.name in only]
    if only and len(grid) != len(set(only)):
        known = ", ".join(c.name for c in conditions(cfg))
        raise ConfigError(f"--conditions: unknown name in {only}; known: {known}")
    out.mkdir(parents=True, exist_ok=True)
    results: list[dict[str, Any]] = []
    todo = []
    for cond in grid:
        for seed in seeds:
            done = _load_done(out, cond, seed)
            if done is not None:
                results.append(done)
            else:
                todo.append((cond, seed))
    if progress:
        print(f"robustness on {preset}: {len(grid)} conditions x {len(seeds)} seeds, {len(results)} done, "
              f"{len(todo)} to run on {workers} worker(s), {episodes} episodes each")
    os.environ.update(thread_environment(cfg.threads))  # the workers' BLAS pools, before they import numpy
    # spawn, not fork: a child forked from a process whose torch/OpenMP pools have run can hang on a lock it
    # inherited (seen: the test suite's worker slept forever)
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=max(1, workers), mp_context=context) as pool:
        futures = [pool.submit(_run_one, preset, config_file, base_overrides, c, s, episodes, str(out),
                               cache_dir) for c, s in todo]
        for fut in as_completed(futures):
            r = fut.result()
            results.append(r)
            if progress:
                what = (f"aborted: {r['aborted']}" if r["aborted"] else
                        f"reward ratio {r['reward_ratio']:.2f}, worst episode {r['worst_episode_rms_ratio']:.2f}x, "
                        f"{r['trips']} trips")
                print(f"  {r['condition']} seed {r['seed']}: {what}", flush=True)
            _write(out, preset, seeds, episodes, results)
    return _write(out, preset, seeds, episodes, results)


def _aggregate(rows: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in rows if not r.get("aborted")]

    def stat(key: str) -> dict[str, float] | None:
        v = np.array([r[key] for r in ok if r.get(key) is not None], dtype=float)
        return {"mean": float(v.mean()), "min": float(v.min()), "max": float(v.max())} if v.size else None

    return {"runs": len(rows), "aborted": len(rows) - len(ok),
            **{k: stat(k) for k in ("reward_ratio", "contrast_gain_2_6", "worst_episode_rms_ratio", "trips",
                                     "residual_rms_nm_integrator", "residual_rms_nm_po4ao")}}


def _write(out: Path, preset: str, seeds: list[int], episodes: int, rows: list[dict[str, Any]]) -> dict[str, Any]:
    rows = sorted(rows, key=lambda r: (r["condition"], r["seed"]))
    by_cond: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        by_cond.setdefault(r["condition"], []).append(r)
    result = {"experiment": "robustness", "preset": preset, "seeds": seeds, "episodes": episodes,
              "date": time.strftime("%Y-%m-%d"), "machine": f"{platform.machine()}, {os.cpu_count()} cores",
              "targets": TARGETS, "runs": rows, "conditions": {c: _aggregate(v) for c, v in by_cond.items()}}
    atomic_write_text(out / "results.json", json.dumps(result, indent=2))
    atomic_write_text(out / "report.md", _report(result))
    return result


def _fmt(v: Any, spec: str = ".2f") -> str:
    return "n/a" if v is None else format(v, spec)


def _report(res: dict[str, Any]) -> str:
    intro = (f"PO4AO against the integrator tuned for each condition (gain search on that condition), same "
             f"turbulence and noise. {res['episodes']} episodes per run, seeds {res['seeds']}; "
             f"{res['date']}, {res['machine']}.")
    targets = (f"Targets: no run aborts; worst episode after warm-up <= {TARGETS['worst_episode_rms_ratio']}x the "
               f"integrator's residual; reward ratio >= {TARGETS['reward_ratio']} where the integrator holds the "
               f"loop, >= {TARGETS['reward_ratio_at_preset']} at the preset.")
    header = ("| condition | seed | gain | residual int / PO4AO (nm) | reward ratio | contrast gain 2-6 | "
              "worst episode / int | trips | frames on int. after warm-up | first episode the policy drove |")
    lines = [f"# Robustness grid on `{res['preset']}`", "", intro, "", targets, "", header,
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["runs"]:
        if r.get("aborted"):
            lines.append(f"| {r['condition']} | {r['seed']} | ABORTED: {r['aborted']} |||||||||")
            continue
        lines.append(f"| {r['condition']} | {r['seed']} | {_fmt(r['gain'])} | "
                     f"{_fmt(r['residual_rms_nm_integrator'], '.1f')} / {_fmt(r['residual_rms_nm_po4ao'], '.1f')} | "
                     f"{_fmt(r['reward_ratio'])} | {_fmt(r['contrast_gain_2_6'])} | "
                     f"{_fmt(r['worst_episode_rms_ratio'])} | {r['trips']} | {r['fallback_frames_after_warmup']} | "
                     f"{_fmt(r['first_policy_episode'], 'd')} |")
    return "\n".join(lines) + "\n"
