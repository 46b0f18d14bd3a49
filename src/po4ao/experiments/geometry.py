"""Learning on loops unlike our presets: one factor at a time around ``small`` (telescope and pitch, the wind's shift
per frame, the sensor's sampling), plus a coarse-pitch 8 m geometry at its own winds and at 2.5x them.

Each point is one ``po4ao compare`` seed (:func:`po4ao.experiments.compare.compare_seed`): the integrator gain searched on
observations, PO4AO trained, the tuned EOF predictor and the delay-free noiseless reference, every controller
evaluated on the same turbulence and noise. Reported per point: each one's true residual (total and in the
controlled modes), the share of the integrator's excess residual power over the reference that PO4AO and the EOF
remove, the contrast gain, and the turbulence's shift per frame in actuator pitches.

Targets (checked where the integrator is at least 10 % above the reference): PO4AO removes at least the EOF's share,
and at least half wherever the EOF removes half or more.
"""

from __future__ import annotations

import json
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from po4ao.config import Config, load_config
from po4ao.experiments.grid import Condition, command_line, excess_removed, fmt, point_config, select, write_results
from po4ao.experiments.sweep import Engine, run_tasks
from po4ao.infra.threads import apply_threads, cpus_per_task, thread_environment

DESCRIPTION = ("PO4AO, the tuned EOF and the reference across telescope, pitch, wind and sensor sampling, one "
               "factor at a time around small, plus a coarse 8 m geometry")
CONTROLLERS = ("integrator", "eof", "po4ao", "ideal")
POLICY_EPISODES = 20
"""PO4AO's episodes after the warm-up when ``--frames`` is not given. Measured at 10 (``--frames 10000``): on the
faster-wind points the training curve still rose at the last episode, and PO4AO tied the EOF (``wind_x2``: 0.919
against 0.920 of the excess removed; ``coarse8m_wind2.5``: 0.645 against a banded EOF's 0.649); ten more episodes
took it to 0.929 and 0.671."""

_COARSE = ("telescope.diameter_m=8", "telescope.pupil_pixels=80", "wfs.subapertures=20",
           "wfs.modulation_lambda_over_d=3", "wfs.modulation_steps=20", "dm.actuators_across=21", "dm.pitch_m=0.4",
           "dm.coupling=0.35", "atmosphere.r0_m=0.15", "atmosphere.L0_m=25",
           "atmosphere.heights_m=[0,1000,5000,10000,12000]", "atmosphere.cn2_fractions=[0.45,0.1,0.1,0.25,0.1]",
           "atmosphere.wind_directions_deg=[0,45,90,180,270]", "wfs.magnitude=8", "wfs.photons_per_frame_0mag=3.6e8")
"""An 8 m telescope with a 21x21 mirror at 0.4 m pitch, a 20x20 pyramid (3 lambda/D, 20 steps), five layers, 8 mag:
a loop unlike our presets, where the wind moves the turbulence 1/40 to 1/20 of a pitch a frame. (20 positions on the
modulation circle, about 1 lambda/D apart as OOPAO's default, read a tilt out to 3.2 lambda/D where the converged
sweep reads 4.1: ``benchmarks/modulation_sampling.py``; the disturbance grid's ``coarse8m_combined_dense`` runs 48.)"""
COARSE_WINDS = (10.0, 12.0, 11.0, 15.0, 20.0)


def coarse(factor: float = 1.0) -> tuple[str, ...]:
    winds = ",".join(f"{v * factor:g}" for v in COARSE_WINDS)
    return (*_COARSE, f"atmosphere.wind_speeds_mps=[{winds}]")


def conditions(cfg: Config) -> list[Condition]:
    winds = cfg.atmosphere.wind_speeds_mps

    def scaled(f: float) -> str:
        return "atmosphere.wind_speeds_mps=[" + ",".join(f"{v * f:g}" for v in winds) + "]"

    return [
        Condition("small", ()),
        Condition("wind_x0.25", (scaled(0.25),)),
        Condition("wind_x2", (scaled(2.0),)),
        Condition("pitch_0.25m", ("telescope.diameter_m=4", "dm.pitch_m=0.25")),
        Condition("pitch_0.4m", ("telescope.diameter_m=6.4", "dm.pitch_m=0.4")),
        Condition("wfs_32x32", ("wfs.subapertures=32",)),
        Condition("diameter_4m", ("telescope.diameter_m=4", "telescope.pupil_pixels=128", "dm.actuators_across=33",
                                  "wfs.subapertures=32")),
        Condition("coarse8m", coarse(1.0)),
        Condition("coarse8m_wind2.5", coarse(2.5)),
    ]


def shift_per_frame(cfg: Config) -> dict[str, float]:
    """How far the wind moves the turbulence in one frame, in actuator pitches (smallest, Cn2-weighted mean,
    largest over the layers)."""
    a = cfg.atmosphere
    s = np.asarray(a.wind_speeds_mps) / cfg.loop.frame_rate_hz / cfg.dm.pitch_m
    return {"min": float(s.min()), "weighted": float(np.dot(a.cn2_fractions, s)), "max": float(s.max())}


Measure = Callable[[dict[str, Any], Config], dict[str, Any]]
"""A grid's per-point numbers from a compare seed's ``results.json`` and the point's config."""


def _point(preset: str, config_file: str | None, base: tuple[str, ...], cond: Condition, seed: int, episodes: int,
           out: str, cache_dir: str | None, measure: Measure | None = None) -> dict[str, Any]:
    """One point in a worker process; never raises (an error is the result). ``measure``: the grid's numbers
    (default :func:`metrics`)."""
    from po4ao.experiments.compare import compare_seed

    t0 = time.perf_counter()
    folder = Path(out) / f"{cond.name}__seed{seed}"
    try:
        cfg = load_config(preset, config_file, (*base, *cond.overrides))
        apply_threads(cfg.threads)
        done = _finished(folder)
        result = done if done is not None else compare_seed(cfg, seed, CONTROLLERS, episodes, folder, cache_dir)
        return {"condition": cond.name, "seed": seed, "folder": str(folder), **(measure or metrics)(result, cfg),
                "wall_seconds": time.perf_counter() - t0}
    except Exception as exc:  # noqa: BLE001 - a failed point is recorded, not fatal to the grid
        last = traceback.format_exception_only(type(exc), exc)[-1].strip()
        return {"condition": cond.name, "seed": seed, "folder": str(folder), "aborted": last,
                "wall_seconds": time.perf_counter() - t0}


def _finished(folder: Path) -> dict[str, Any] | None:
    try:
        r = json.loads((folder / "results.json").read_text())
    except (OSError, ValueError):
        return None
    return r if isinstance(r, dict) and r.get("controllers") == list(CONTROLLERS) else None


def metrics(result: dict[str, Any], cfg: Config) -> dict[str, Any]:
    """The per-point numbers, from a compare seed's ``results.json``."""
    from po4ao.run.metrics import contrast_gains

    res = result["results"]
    cr = result["control_radius_lambda_over_d"]
    out: dict[str, Any] = {"aborted": None, "gain": result["gain"], "shift_per_frame_pitch": shift_per_frame(cfg),
                           "n_controlled_modes": None}
    for name in CONTROLLERS:
        r = res.get(name, {})
        out[f"residual_rms_nm_{name}"] = r.get("residual_rms_nm")
        out[f"residual_controlled_rms_nm_{name}"] = r.get("residual_controlled_rms_nm")
    it, ref = out["residual_rms_nm_integrator"], out["residual_rms_nm_ideal"]
    itc, refc = out["residual_controlled_rms_nm_integrator"], out["residual_controlled_rms_nm_ideal"]
    for name in ("eof", "po4ao"):
        out[f"excess_removed_{name}"] = excess_removed(it, out[f"residual_rms_nm_{name}"], ref)
        out[f"excess_removed_controlled_{name}"] = excess_removed(itc, out[f"residual_controlled_rms_nm_{name}"], refc)
        prof, base = res.get(name, {}).get("contrast_profile"), res.get("integrator", {}).get("contrast_profile")
        out[f"contrast_gain_2_6_{name}"] = contrast_gains(base, prof, cr).median_2_6 if prof and base else None
    out["integrator_over_reference"] = (it / ref) ** 2 if it and ref else None
    # the EOF tuner keeps the integrator when no fitted predictor beats it on the loop (a full filter over-fits its
    # recording on a large geometry: there the yardstick is the integrator, and a banded one, eof.neighbours, is not)
    out["eof_kept_integrator"] = res.get("eof", {}).get("tuning", {}).get("chosen") == "integrator"
    po = res.get("po4ao", {})
    out["po4ao_training"] = po.get("training")
    judged = out["integrator_over_reference"] is not None and out["integrator_over_reference"] >= 1.1 ** 2
    e, p = out["excess_removed_eof"], out["excess_removed_po4ao"]
    out["target_met"] = None if not judged or e is None or p is None else bool(p >= e and (e < 0.5 or p >= 0.5))
    return out


def grid_runner(experiment: str, conditions: Callable[[Config], list[Condition]], measure: Measure,
                report: Callable[[dict[str, Any]], str]) -> Callable[..., dict[str, Any]]:
    """The ``run_<experiment>(preset, seeds, episodes, out, workers=1, only=None, base_overrides=(), cache_dir=None,
    progress=True, config_file=None, engine="processes", address=None)`` of a grid of compare seeds."""

    def run(preset: str, seeds: list[int], episodes: int, out: Path, workers: int = 1, only: list[str] | None = None,
            base_overrides: tuple[str, ...] = (), cache_dir: str | None = None, progress: bool = True,
            config_file: str | None = None, engine: str = "processes", address: str | None = None) -> dict[str, Any]:
        cfg = load_config(preset, config_file, base_overrides)
        return run_compare_grid(experiment, select(conditions(cfg), only), measure, report, preset, seeds, episodes,
                                out, workers, base_overrides, cache_dir, progress, config_file, engine, address)

    return run


def run_compare_grid(experiment: str, grid: list[Condition], measure: Measure, report: Callable[[dict[str, Any]], str],
                     preset: str, seeds: list[int], episodes: int, out: Path, workers: int = 1,
                     base_overrides: tuple[str, ...] = (), cache_dir: str | None = None, progress: bool = True,
                     config_file: str | None = None, engine: str = "processes",
                     address: str | None = None) -> dict[str, Any]:
    """A grid of ``po4ao compare`` seeds (integrator, EOF, PO4AO, reference) over ``grid``'s conditions, measured per
    point by ``measure``, written with ``report`` after every point (a killed grid resumes point by point)."""
    cfg = load_config(preset, config_file, base_overrides)
    for cond in grid:  # every point's config is valid before any work
        point_config(preset, config_file, base_overrides, cond)
    runner = Engine(engine, workers, address, cpus_per_task(cfg.threads), thread_environment(cfg.threads))
    out.mkdir(parents=True, exist_ok=True)
    header = {"experiment": experiment, "preset": preset, "seeds": seeds, "episodes": episodes,
              "controllers": list(CONTROLLERS), "conditions_run": [c.name for c in grid],
              "command": command_line(experiment, preset, seeds, episodes, cfg.po4ao.episode_frames, base_overrides,
                                      config_file, [c.name for c in grid])}
    tasks = [(preset, config_file, base_overrides, c, s, episodes, str(out), cache_dir, measure)
             for c in grid for s in seeds]

    def lost(task: tuple[Any, ...], exc: BaseException) -> dict[str, Any]:
        return {"condition": task[3].name, "seed": task[4], "aborted": f"the worker was lost: {exc!s:.300}"}

    rows: list[dict[str, Any]] = []
    if progress:
        print(f"{experiment} on {preset}: {len(grid)} points x {len(seeds)} seeds on {runner.describe()}", flush=True)
    for r in run_tasks(runner, _point, tasks, lost):
        rows.append(r)
        if progress:
            what = (f"aborted: {r['aborted']}" if r.get("aborted") else
                    f"excess removed PO4AO {fmt(r['excess_removed_po4ao'])}, EOF {fmt(r['excess_removed_eof'])}")
            print(f"  {r['condition']} seed {r['seed']}: {what}", flush=True)
        result = write_results(out, {**header, "runs": sorted(rows, key=lambda x: (x["condition"], x["seed"]))},
                               report)
    return result if rows else write_results(out, {**header, "runs": []}, report)


def report_head(res: dict[str, Any], title: str) -> list[str]:
    """A compare grid's report: its title and what every point is."""
    return [f"# {title}, around `{res['preset']}`", "",
            (f"Per point: one `po4ao compare` seed with {', '.join(res['controllers'])} on the same turbulence and "
             f"noise; PO4AO trained {res['episodes']} episodes. {res['date']}, {res['machine']}. Command: "
             f"`{res['command']}`."), ""]


def report(res: dict[str, Any]) -> str:
    lines = [*report_head(res, "Learning across geometries"),
             ("Excess removed: the share of the integrator's excess residual power over the delay-free noiseless "
              "reference that a controller removes, `(int^2 - ctrl^2) / (int^2 - ref^2)`, on the true residual (all "
              "of it, and in the controlled modes). Target, where the integrator is at least 10 % above the "
              "reference: PO4AO's share at least the EOF's, and at least one half where the EOF's is."), "",
             ("| point | seed | shift / frame (pitch) | gain | residual int / EOF / PO4AO / ref (nm) | in the "
              "controlled modes (nm) | excess removed EOF / PO4AO | in the controlled modes | contrast gain 2-6 "
              "EOF / PO4AO | target |"),
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["runs"]:
        if r.get("aborted"):
            lines.append(f"| {r['condition']} | {r['seed']} | ABORTED: {r['aborted']} |||||||||")
            continue
        s = r["shift_per_frame_pitch"]
        res_ = " / ".join(fmt(r[f"residual_rms_nm_{n}"], ".1f") for n in ("integrator", "eof", "po4ao", "ideal"))
        ctl = " / ".join(fmt(r[f"residual_controlled_rms_nm_{n}"], ".1f") for n in ("integrator", "eof", "po4ao",
                                                                                    "ideal"))
        target = {None: "n/a (int within 10 % of ref)", True: "met", False: "NOT met"}[r["target_met"]]
        if r.get("eof_kept_integrator"):
            target += " (the EOF tuner kept the integrator)"
        lines.append(f"| {r['condition']} | {r['seed']} | {s['min']:.3f}-{s['max']:.3f} | {fmt(r['gain'])} | {res_} | "
                     f"{ctl} | {fmt(r['excess_removed_eof'])} / {fmt(r['excess_removed_po4ao'])} | "
                     f"{fmt(r['excess_removed_controlled_eof'])} / {fmt(r['excess_removed_controlled_po4ao'])} | "
                     f"{fmt(r['contrast_gain_2_6_eof'])} / {fmt(r['contrast_gain_2_6_po4ao'])} | {target} |")
    return "\n".join(lines) + "\n"


run_geometry = grid_runner("geometry", conditions, metrics, report)
