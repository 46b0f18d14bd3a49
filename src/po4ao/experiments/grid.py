"""A grid of trainings: one full ``po4ao train`` per (condition, seed), in parallel worker processes.

Each point runs in its own folder ``out/CONDITION__seedS`` (gain search on that condition, warm-up, policy
episodes, final evaluation); a finished one (its ``summary.json`` exists) is skipped on a re-run, and a
point that fails is recorded with its error, never allowed to stop the grid. ``results.json`` (every run,
and mean/min/max per condition) and ``report.md`` (the experiment's own table) are rewritten after every
point, atomically. The points run as tasks of :mod:`po4ao.experiments.sweep`: worker processes here, or Ray (local or a
cluster).
"""

from __future__ import annotations

import json
import os
import platform
import shlex
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from po4ao.config import Config, ConfigError, config_from_dict, flat_fields, load_config, read_yaml_file
from po4ao.experiments.cost import HOURS, Costs, duration, measure_costs, run_seconds
from po4ao.experiments.sweep import Engine, run_tasks
from po4ao.experiments.train import run_training
from po4ao.infra.io import atomic_write_text
from po4ao.infra.threads import apply_threads, cpus_per_task, thread_environment
from po4ao.run.metrics import contrast_gains


@dataclass(frozen=True)
class Condition:
    name: str
    overrides: tuple[str, ...]
    """``section.field=value`` lines, relative to the preset."""


Report = Callable[[dict[str, Any]], str]
"""Writes ``report.md`` from what ``results.json`` holds."""

AGGREGATED = ("reward_ratio", "reward_ratio_noiseless", "contrast_gain_2_6", "contrast_gain_outer", "speckle_variance_gain_2_6",
              "contrast_gain_band_min", "contrast_gain_band_max", "speckle_variance_gain_band_min",
              "speckle_variance_gain_band_max",
              "worst_episode_rms_ratio", "trips", "residual_rms_nm_integrator", "residual_rms_nm_po4ao",
              "excess_removed", "frames_lost_after_handover", "worst_episode_after_handover",
              "strehl_integrator", "strehl_po4ao", "train_seconds_per_episode")


def _gains(s: dict[str, Any]) -> dict[str, float | None]:
    """The evaluation's gains over the integrator (:func:`~po4ao.run.metrics.contrast_gains`): raw contrast and speckle
    variance, the median over 2-6 lambda/D and the per-annulus extremes over the corrected band (from the profiles,
    so older summaries get them too)."""
    out: dict[str, float | None] = {}
    for name, key in (("contrast_gain", "raw_contrast"), ("speckle_variance_gain", "speckle_variance")):
        try:
            ev = s["evaluation"]
            g = contrast_gains(ev["integrator"]["contrast_profile"], ev["po4ao"]["contrast_profile"],
                               s["control_radius_lambda_over_d"], key=key)
            out[f"{name}_band_min"], out[f"{name}_band_max"] = g.band_min, g.band_max
            if key == "speckle_variance":
                out["speckle_variance_gain_2_6"] = g.median_2_6
        except (KeyError, TypeError, ValueError):
            out[f"{name}_band_min"] = out[f"{name}_band_max"] = None
            if key == "speckle_variance":
                out["speckle_variance_gain_2_6"] = None
    return out


def excess_removed(integrator: float | None, controller: float | None, reference: float | None) -> float | None:
    """The share of the integrator's excess residual power over the reference that a controller removes:
    ``(int^2 - ctrl^2) / (int^2 - ref^2)`` (residual RMS in, None where one is missing or there is no excess)."""
    if integrator is None or controller is None or reference is None or integrator <= reference:
        return None
    return (integrator**2 - controller**2) / (integrator**2 - reference**2)


def metrics(s: dict[str, Any]) -> dict[str, Any]:
    """The per-run numbers a grid reports, from a training's ``summary.json``."""
    cg = s.get("contrast_gain") or {}
    outer = next((v for k, v in cg.items() if k != "2-6_lambda_over_d"), None)
    sv = s["supervisor"]
    return {"aborted": None, "gain": s["gain"], "reward_ratio": s.get("reward_ratio"),
            "reward_ratio_noiseless": s.get("reward_ratio_noiseless"),
            "contrast_gain_2_6": cg.get("2-6_lambda_over_d"), "contrast_gain_outer": outer,
            **_gains(s),
            "residual_rms_nm_integrator": s.get("residual_rms_nm_integrator"),
            "residual_rms_nm_po4ao": s.get("residual_rms_nm"),
            "residual_rms_nm_reference": s.get("residual_rms_nm_ideal"),
            "excess_removed": excess_removed(s.get("residual_rms_nm_integrator"), s.get("residual_rms_nm"),
                                             s.get("residual_rms_nm_ideal")),
            "frames_lost_after_handover": sv.get("frames_lost_after_handover"),
            "recoveries": sv.get("recoveries", 0),
            "worst_episode_after_handover": (sv.get("worst_episode_after_handover") or {}).get("residual_rms_ratio"),
            "strehl_integrator": s.get("strehl_integrator"), "strehl_po4ao": s.get("strehl_po4ao"),
            "worst_episode_rms_ratio": s["worst_episode_rms_ratio"], "trips": sv["trips"],
            "fallback_frames_after_warmup": sv["fallback_frames_after_warmup"], "handed_over": sv["handed_over"],
            "first_policy_episode": sv["first_policy_episode"], "rollbacks": sv["rollbacks"],
            "mirror_restores": sv.get("mirror_restores", 0),
            "recaptures": sv.get("recaptures", 0),
            "eval_trips": len(s["evaluation"]["po4ao"]["supervisor"]["trips"]) if "evaluation" in s else None,
            "train_seconds_per_episode": s.get("train_seconds_per_episode"),
            "wall_seconds": s.get("wall_seconds")}


def _run_one(preset: str, config_file: str | None, base_overrides: tuple[str, ...], cond: Condition, seed: int,
             episodes: int, out: str, cache_dir: str | None) -> dict[str, Any]:
    """One grid point, in a worker process. Never raises: an error is the result."""
    t0 = time.perf_counter()
    folder = Path(out) / f"{cond.name}__seed{seed}"
    try:
        cfg = load_config(preset, config_file, (*base_overrides, *cond.overrides))
        apply_threads(cfg.threads)
        summary = run_training(cfg, seed, episodes, folder, cache_dir)
        return {"condition": cond.name, "seed": seed, "folder": str(folder), **metrics(summary)}
    except Exception as exc:  # noqa: BLE001 - a failed grid point is recorded, not fatal to the grid
        last = traceback.format_exception_only(type(exc), exc)[-1].strip()
        return {"condition": cond.name, "seed": seed, "folder": str(folder), "aborted": last,
                "wall_seconds": time.perf_counter() - t0}


def is_done(folder: Path, cfg: Config, episodes: int) -> bool:
    """Whether ``folder`` holds a finished run of ``cfg`` over ``episodes`` episodes (its ``summary.json``), so that
    a re-run may keep it. A finished run made with other settings is refused with a :class:`ConfigError` that names
    the folder and the first field that differs: kept, it would be reported as this command's. The thread pools
    are not compared (they change how fast, not what)."""
    if not (folder / "summary.json").is_file():
        return False
    where = f"--out: {folder} holds a finished run"
    try:
        saved = config_from_dict(read_yaml_file(folder / "config.yaml"))
        ran = json.loads((folder / "summary.json").read_text()).get("episodes", episodes)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{where} whose config.yaml or summary.json cannot be read ({exc}); remove the folder "
                          "or choose another --out") from None
    before, now = _fields(saved), _fields(cfg)
    for key in sorted(set(before) | set(now)):
        if before.get(key) != now.get(key):
            raise ConfigError(f"{where} made with {key} = {before.get(key)!r}, where this command has "
                              f"{now.get(key)!r}; re-run with that run's settings or choose another --out")
    if ran != episodes:
        raise ConfigError(f"{where} of {ran} episodes, where this command trains {episodes} (--frames); re-run "
                          "with that run's settings or choose another --out")
    return True


def _fields(cfg: Config) -> dict[str, Any]:
    return {k: v for k, v in flat_fields(cfg).items() if not k.startswith("threads.")}


def _load_done(folder: Path, cond: Condition, seed: int, cfg: Config, episodes: int) -> dict[str, Any] | None:
    path = folder / f"{cond.name}__seed{seed}" / "summary.json"
    if not is_done(path.parent, cfg, episodes):
        return None
    try:
        return {"condition": cond.name, "seed": seed, "folder": str(path.parent),
                **metrics(json.loads(path.read_text()))}
    except (OSError, ValueError, KeyError):
        return None


def aggregate(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean, min and max over the finished runs of one condition."""
    ok = [r for r in rows if not r.get("aborted")]

    def stat(key: str) -> dict[str, float] | None:
        v = np.array([r[key] for r in ok if r.get(key) is not None], dtype=float)
        return {"mean": float(v.mean()), "min": float(v.min()), "max": float(v.max())} if v.size else None

    return {"runs": len(rows), "aborted": len(rows) - len(ok), **{k: stat(k) for k in AGGREGATED}}


def parse_names(text: str, flag: str = "--conditions") -> list[str]:
    """``"a,b,c"`` -> ``["a", "b", "c"]``, checked by :func:`check_names`."""
    return check_names([n.strip() for n in text.split(",")], flag)


def check_names(names: Sequence[str], flag: str = "--conditions") -> list[str]:
    """Refuse, with a :class:`ConfigError` naming ``flag``, no names at all, an empty one (``a,,b``: a stray comma)
    and one given twice."""
    if not any(names):
        raise ConfigError(f"{flag}: name at least one")
    if not all(names):
        raise ConfigError(f"{flag}: an empty name in {','.join(names)!r:.80} (a stray comma?)")
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ConfigError(f"{flag}: {', '.join(twice)[:80]} named twice; name each once")
    return list(names)


def select(conditions: Sequence[Condition], only: list[str] | None) -> list[Condition]:
    """The conditions named in ``only`` (None: all of them), in the grid's order; an empty ``only``, an empty name,
    a name given twice or one the grid does not have is refused."""
    if only is None:
        return list(conditions)
    check_names(only)
    known = [c.name for c in conditions]
    unknown = [n for n in only if n not in known]
    if unknown:
        raise ConfigError(f"--conditions: unknown {', '.join(unknown)[:80]}; known: {', '.join(known)}")
    return [c for c in conditions if c.name in only]


def point_config(preset: str, config_file: str | None, base_overrides: tuple[str, ...], cond: Condition) -> Config:
    """The config of one grid point; a refusal names the field, then the condition."""
    try:
        return load_config(preset, config_file, (*base_overrides, *cond.overrides))
    except ConfigError as exc:
        raise ConfigError(f"{exc} (in condition {cond.name})") from None


def run_grid(experiment: str, preset: str, grid: Sequence[Condition], seeds: list[int], episodes: int, out: Path,
             report: Report, workers: int = 1, base_overrides: tuple[str, ...] = (), cache_dir: str | None = None,
             progress: bool = True, config_file: str | None = None, extra: dict[str, Any] | None = None,
             engine: str = "processes", address: str | None = None) -> dict[str, Any]:
    """Run (or complete) ``grid`` x ``seeds``, ``workers`` points at once on ``engine`` (:mod:`po4ao.experiments.sweep`);
    returns what ``results.json`` holds."""
    cfg = load_config(preset, config_file, base_overrides)
    command = command_line(experiment, preset, seeds, episodes, cfg.po4ao.episode_frames, base_overrides, config_file,
                           [c.name for c in grid])
    if cfg.threads.training == 0 and (workers > 1 or engine != "processes"):
        # "one torch thread per core" in every one of several tasks oversubscribes the cores: give each its share
        share = 1 if address else max(1, (os.cpu_count() or 1) // max(1, workers))
        base_overrides = (*base_overrides, f"threads.training={share}")
        cfg = load_config(preset, config_file, base_overrides)
    runner = Engine(engine, workers, address, cpus_per_task(cfg.threads), thread_environment(cfg.threads))
    # every point's config is valid before any work
    points = {cond.name: point_config(preset, config_file, base_overrides, cond) for cond in grid}
    out.mkdir(parents=True, exist_ok=True)
    results: list[dict[str, Any]] = []
    todo = []
    for cond in grid:
        for seed in seeds:
            done = _load_done(out, cond, seed, points[cond.name], episodes)
            if done is not None:
                results.append(done)
            else:
                todo.append((cond, seed))
    header = {"experiment": experiment, "preset": preset, "seeds": seeds, "episodes": episodes,
              "conditions_run": [c.name for c in grid], "command": command, **(extra or {})}
    if progress:
        print(f"{experiment} on {preset}: {len(grid)} conditions x {len(seeds)} seeds, {len(results)} done, "
              f"{len(todo)} to run on {runner.describe()}, {episodes} episodes each")
        if todo:
            _print_estimate(preset, config_file, base_overrides, [c for c, _ in todo], episodes, workers)
    tasks = [(preset, config_file, base_overrides, c, s, episodes, str(out), cache_dir) for c, s in todo]

    def lost(task: tuple[Any, ...], exc: BaseException) -> dict[str, Any]:
        cond, seed = task[3], task[4]
        last = traceback.format_exception_only(type(exc), exc)[-1].strip()
        return {"condition": cond.name, "seed": seed, "folder": str(out / f"{cond.name}__seed{seed}"),
                "aborted": f"the worker was lost: {last:.300}"}

    started = time.perf_counter()
    for k, r in enumerate(run_tasks(runner, _run_one, tasks, lost), start=1):
        results.append(r)
        if progress:
            what = (f"aborted: {r['aborted']}" if r["aborted"] else
                    f"reward ratio {r['reward_ratio']:.2f}, worst episode {r['worst_episode_rms_ratio']:.2f}x, "
                    f"{r['trips']} trips")
            left = (time.perf_counter() - started) / k * (len(tasks) - k)
            print(f"  {r['condition']} seed {r['seed']}: {what} [{k}/{len(tasks)}, about {duration(left)} left]",
                  flush=True)
        _write(out, header, results, report)
    return _write(out, header, results, report)


def _print_estimate(preset: str, config_file: str | None, base_overrides: tuple[str, ...],
                    conditions: list[Condition], episodes: int, workers: int) -> None:
    """Say what the runs will cost here before any starts (measured: :mod:`.cost`); warn when it is hours."""
    measured: dict[Any, Costs] = {}
    total = 0.0
    for cond in conditions:
        cfg = load_config(preset, config_file, (*base_overrides, *cond.overrides))
        # what a run costs does not depend on the turbulence or the star: one measurement per bench and networks
        key = (cfg.telescope, cfg.dm, repr(cfg.wfs.calibration_fields()), cfg.science, cfg.po4ao)
        if key not in measured:
            measured[key] = measure_costs(cfg)
        total += run_seconds(measured[key], cfg, episodes)
    first = next(iter(measured.values()))
    wall = total / max(1, min(workers, len(conditions)))
    print(f"  about {duration(total / len(conditions))} per run here ({1e3 * first.frame:.0f} ms a loop frame, "
          f"{first.dynamics_step:.2f} + {first.policy_step:.2f} s a dynamics + policy step), about {duration(wall)} "
          f"for the {len(conditions)} to run with {workers} at once", flush=True)
    if wall > HOURS:
        print("  that is hours on this machine: more workers on more cores, or a Ray cluster (--engine ray "
              "--address), shorten it; a re-run keeps what is done", flush=True)


def _write(out: Path, header: dict[str, Any], rows: list[dict[str, Any]], report: Report) -> dict[str, Any]:
    rows = sorted(rows, key=lambda r: (r["condition"], r["seed"]))
    by_cond: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        by_cond.setdefault(r["condition"], []).append(r)
    return write_results(out, {**header, "runs": rows, "conditions": {c: aggregate(v) for c, v in by_cond.items()}},
                         report)


def command_line(experiment: str, preset: str, seeds: Sequence[int], episodes: int, episode_frames: int,
                 overrides: Sequence[str] = (), config_file: str | None = None,
                 conditions: Sequence[str] | None = None) -> str:
    """The ``po4ao experiment`` command that runs this experiment again as it ran: every flag that changes a
    number (the frames always explicit, the user's ``--set`` in their order), none that only changes where or
    how fast (``--workers``, ``--engine``, ``--out``)."""
    argv = ["po4ao", "experiment", experiment, "--preset", preset, "--seeds", *map(str, seeds),
            "--frames", str(episodes * episode_frames)]
    if conditions:
        argv += ["--conditions", ",".join(conditions)]
    if config_file:
        argv += ["--config", config_file]
    for o in overrides:
        argv += ["--set", o]
    return shlex.join(argv)


def write_results(out: Path, result: dict[str, Any], report: Report) -> dict[str, Any]:
    """Stamp ``result`` with the date and the machine, then write ``results.json`` and ``report.md`` atomically."""
    result = {**result, "date": time.strftime("%Y-%m-%d"), "machine": f"{platform.machine()}, {os.cpu_count()} cores"}
    atomic_write_text(out / "results.json", json.dumps(result, indent=2))
    atomic_write_text(out / "report.md", report(result))
    return result


def fmt(v: Any, spec: str = ".2f") -> str:
    return "n/a" if v is None else format(v, spec)
