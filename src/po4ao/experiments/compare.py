"""``po4ao compare``: every controller on one turbulence and noise per seed, in one table and one plot.

Per seed S, on the bench of the config:

1. the integrator gain is searched on seed S (as ``po4ao train`` does);
2. PO4AO, if asked, is trained on seed S (a ``po4ao train`` run folder under ``seed{S}/po4ao``), and its final
   evaluation (under its supervisor) is taken as it is;
3. the tuned classical controllers record the integrator at that gain on seed S for PO4AO's warm-up budget and
   fit on the record (modal gains, the EOF filter: :mod:`po4ao.tuning`);
4. every classical controller is evaluated as PO4AO's final evaluation is: seed ``S + eval.seed_offset``,
   ``eval.settle_frames`` of the integrator, then ``eval.frames`` with the science path on every frame. Same
   seed, same turbulence and, frame by frame, the same noise draws for all.

The per-seed results are kept in ``seed{S}/results.json``; a re-run skips the seeds already done there.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from po4ao.config import Config, dump_config
from po4ao.control.controllers import DivergedLaw
from po4ao.experiments.grid import excess_removed, fmt, write_results
from po4ao.experiments.registry import CONTROLLERS, DEFAULT_COMPARISON, Setup, build, canonical, label
from po4ao.experiments.train import run_training
from po4ao.infra.io import atomic_write_text
from po4ao.run.metrics import contrast_gains, corrected_band, median_in_range
from po4ao.run.rollout import evaluate, summarise
from po4ao.sim import make_loop
from po4ao.tuning import gain_search, record_pol, warmup_frames

DEFAULT_CONTROLLERS = DEFAULT_COMPARISON


def parse_controllers(text: str) -> list[str]:
    """``a,b,c`` -> canonical names, checked; raises ValueError naming the unknown one."""
    raw = [n.strip() for n in text.split(",")]
    if not any(raw):
        raise ValueError("expected at least one controller")
    if not all(raw):
        raise ValueError(f"an empty name in {text!r:.80} (a stray comma?)")
    names = [canonical(n) for n in raw]
    for n in names:
        if n not in CONTROLLERS:
            raise ValueError(f"unknown controller {n!r}; choose from {', '.join([*CONTROLLERS, 'reference'])}")
    if len(set(names)) != len(names):
        raise ValueError("a controller is named twice")
    return names


def _bands(control_radius: float) -> dict[str, tuple[float, float]]:
    return {"2-6": (2.0, 6.0), f"6-{control_radius:g}": (6.0, control_radius)}


def scalar_metrics(result: dict[str, Any], control_radius: float, lyot: bool) -> dict[str, float | None]:
    """The table's numbers of one controller's evaluation."""
    out: dict[str, float | None] = {"residual_rms_nm": result["residual_rms_nm"],
                                    "residual_controlled_rms_nm": result.get("residual_controlled_rms_nm"),
                                    "strehl": result["strehl"],
                                    "observed_power_nm2": result.get("power_mean", -result["reward_mean"])}
    prof = result.get("contrast_profile")
    profiles = ("raw_contrast", "speckle_variance") if lyot else ("raw_contrast",)
    for band, (lo, hi) in _bands(control_radius).items():
        for key in profiles:
            v = float("nan")
            if prof is not None and hi > lo:
                v = median_in_range(np.asarray(prof["separation_lambda_over_d"]), np.asarray(prof[key]), lo, hi)
            out[f"{key}_{band}"] = v if np.isfinite(v) else None
    return out


def compare_seed(cfg: Config, seed: int, controllers: Sequence[str], episodes: int, folder: Path,
                 cache_dir: str | Path | None = None, progress: bool = False) -> dict[str, Any]:
    """One seed of the comparison; writes and returns ``folder/results.json``'s content."""
    folder.mkdir(parents=True, exist_ok=True)
    loop = make_loop(cfg, cache_dir)
    search = gain_search(loop, cfg.eval.gain_candidates, cfg.eval.gain_search_frames, seed=seed, progress=progress)
    gain, scores = search.gain, search.scores
    results: dict[str, Any] = {}
    if "po4ao" in controllers:
        summary = _finished_training(folder / "po4ao", episodes)  # a comparison killed after training resumes here
        if summary is None:
            summary = run_training(cfg, seed, episodes, folder / "po4ao", cache_dir, progress)
        sv = summary["supervisor"]
        results["po4ao"] = {**summary["evaluation"]["po4ao"], "training": {
            "episodes": summary["episodes"], "frames": summary["frames"],
            "train_seconds_per_episode": summary["train_seconds_per_episode"],
            "worst_episode_rms_ratio": summary["worst_episode_rms_ratio"],
            "worst_episode_after_handover": sv.get("worst_episode_after_handover"),
            "frames_lost_after_handover": sv.get("frames_lost_after_handover"), "recoveries": sv.get("recoveries"),
            "trips": sv["trips"], "handed_over": sv["handed_over"], "reward_ratio": summary.get("reward_ratio")}}
    tuned = [n for n in controllers if n in ("modal-integrator", "eof")]
    record = record_pol(loop, seed, gain, warmup_frames(cfg), progress) if tuned else None
    eval_seed = seed + cfg.eval.seed_offset
    for name in controllers:
        if name == "po4ao":
            continue
        setup = Setup(gain, loop, cfg, seed, progress, record=record)
        ctrl = build(name, setup)
        try:
            tel = evaluate(loop, ctrl, eval_seed, cfg.eval.frames, cfg.eval.settle_frames, gain, progress)
        except DivergedLaw as exc:  # recorded as what it is; the other controllers still run
            results[name] = {"diverged": str(exc), **({"tuning": setup.tuning} if setup.tuning else {})}
            continue
        results[name] = summarise(tel, loop)
        if setup.tuning:
            results[name]["tuning"] = setup.tuning
        if hasattr(ctrl, "describe"):
            results[name]["after_evaluation"] = ctrl.describe()
    out = {"seed": seed, "eval_seed": eval_seed, "gain": gain, "gain_search": {str(k): v for k, v in scores.items()},
           "gain_search_details": search.describe(), "warmup_frames": warmup_frames(cfg), "controllers": list(controllers), "results": results,
           "control_radius_lambda_over_d": loop.control_radius_lambda_over_d}
    atomic_write_text(folder / "results.json", json.dumps(out, indent=2))
    return out


def _finished_training(folder: Path, episodes: int) -> dict[str, Any] | None:
    """The summary of a finished, evaluated PO4AO run of ``episodes`` in ``folder``, else None."""
    try:
        summary = json.loads((folder / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    ok = isinstance(summary, dict) and summary.get("episodes") == episodes and "evaluation" in summary
    return summary if ok else None


def _load_seed(folder: Path, controllers: Sequence[str]) -> dict[str, Any] | None:
    path = folder / "results.json"
    if not path.is_file():
        return None
    try:
        done = json.loads(path.read_text())
    except (OSError, ValueError):
        return None  # a damaged record is run again
    return done if isinstance(done, dict) and done.get("controllers") == list(controllers) else None


def _gains_over_integrator(results: dict[str, Any], name: str, control_radius: float) -> dict[str, float | None]:
    """``name``'s raw-contrast gain over the integrator on the same seed: the median over 2-6 lambda/D and the
    per-annulus extremes over :func:`~po4ao.run.metrics.corrected_band` (None where a profile is missing)."""
    it = results.get("integrator", {}).get("contrast_profile")
    own = results[name].get("contrast_profile")
    if it is None or own is None or "diverged" in results.get("integrator", {}):
        return {"contrast_gain_2-6": None, "contrast_gain_band_min": None, "contrast_gain_band_max": None}
    g = contrast_gains(it, own, control_radius)
    return {"contrast_gain_2-6": g.median_2_6, "contrast_gain_band_min": g.band_min,
            "contrast_gain_band_max": g.band_max}


def aggregate(seeds: list[dict[str, Any]], controllers: Sequence[str], lyot: bool) -> dict[str, Any]:
    """Mean and spread (sample standard deviation) over seeds of each controller's metrics, its residual power
    relative to the integrator's on the same seeds, and its seed-mean contrast profile."""
    cr = float(seeds[0]["control_radius_lambda_over_d"])
    table: dict[str, Any] = {}
    for name in controllers:
        ran = [s for s in seeds if "diverged" not in s["results"][name]]
        stats: dict[str, Any] = {"diverged_on_seeds": [s["seed"] for s in seeds if s not in ran]}
        if not ran:
            table[name] = stats
            continue
        rows = [scalar_metrics(s["results"][name], cr, lyot) for s in ran]
        for row, s in zip(rows, ran):
            it = s["results"].get("integrator", {}).get("residual_rms_nm")
            row["power_vs_integrator"] = (row["residual_rms_nm"] / it) ** 2 if it else None
            ref = s["results"].get("ideal", {}).get("residual_rms_nm")
            row["excess_removed"] = excess_removed(it, row["residual_rms_nm"], ref)
            row.update(_gains_over_integrator(s["results"], name, cr))
        for key in rows[0]:
            vals = [float(v) for r in rows if (v := r.get(key)) is not None]
            if vals:
                stats[key] = {"mean": float(np.mean(vals)),
                              "std": float(np.std(vals, ddof=1)) if len(vals) > 1 else 0.0, "n": len(vals)}
        profiles = [s["results"][name].get("contrast_profile") for s in ran]
        if all(p is not None for p in profiles):
            stats["contrast_profile"] = {
                "separation_lambda_over_d": profiles[0]["separation_lambda_over_d"],
                "raw_contrast": np.mean([p["raw_contrast"] for p in profiles], axis=0).tolist()}
        table[name] = stats
    return table


def _choices(seed_result: dict[str, Any]) -> dict[str, Any]:
    """One seed's tuning in a line: the integrator gain, the modal group gains, the EOF's history, regulariser and
    predictive gain (or 'integrator' where the plain integrator won the EOF's bench check)."""
    out: dict[str, Any] = {"integrator gain": seed_result["gain"]}
    for name, r in seed_result["results"].items():
        t = r.get("tuning", {})
        if name == "modal-integrator" and "group_gains" in t:
            out["modal group gains"] = t["group_gains"]
        if name == "eof" and "chosen" in t:
            out["EOF"] = (t["chosen"] if t["chosen"] == "integrator" else
                          f"history {t['history_frames']}, regularisation {t['regularization']:g}, "
                          f"predictive gain {t['predictive_gain']:g}"
                          + (f", vibration filter on {t['vibration']['lines']} lines" if t.get("vibration") else ""))
    return out


def report(result: dict[str, Any]) -> str:
    cr = result["control_radius_lambda_over_d"]
    lyot = result["lyot"]
    cols = [("residual RMS (nm)", "residual_rms_nm", ".1f"),
            ("in the controlled modes (nm)", "residual_controlled_rms_nm", ".1f"),
            ("residual power / integrator", "power_vs_integrator", ".2f"),
            ("share of the excess over the reference removed", "excess_removed", ".2f"),
            (f"Strehl at {result['science_wavelength_um']:.2f} um", "strehl", ".4f"),
            ("raw contrast 2-6 lambda/D", "raw_contrast_2-6", ".2e"),
            (f"raw contrast 6-{cr:g} lambda/D", f"raw_contrast_6-{cr:g}", ".2e"),
            ("raw-contrast gain over the integrator, median 2-6 lambda/D", "contrast_gain_2-6", ".2f")]
    if lyot:
        cols.append(("speckle variance 2-6 lambda/D", "speckle_variance_2-6", ".2e"))
    band_lo, band_hi = corrected_band(cr)
    lines = [f"# Controllers compared on `{result['preset']}`", "",
             (f"One turbulence and noise per seed for all controllers (evaluation seed = seed + "
             f"{result['seed_offset']}); seeds {result['seeds']}; {result['eval_frames']} evaluation frames after "
             f"{result['settle_frames']} of integrator settling; "
             + (f"PO4AO trained {result['episodes']} episodes; " if "po4ao" in result["controllers"] else "") +
             f"the tuned controllers recorded {result['warmup_frames']} integrator frames (PO4AO's warm-up). "
             f"Mean +- standard deviation over seeds. {result['date']}, {result['machine']}."), "",
             f"Command: `{result['command']}`", "",
             "| controller | " + " | ".join(c[0] for c in cols) + f" | per-annulus gain {band_lo:g}-{band_hi:g} lambda/D |",
             "|---" * (len(cols) + 2) + "|"]
    for name, stats in result["table"].items():
        cells = []
        for _, key, spec in cols:
            s = stats.get(key)
            cells.append("n/a" if s is None else f"{fmt(s['mean'], spec)} +- {fmt(s['std'], spec)}")
        lo, hi = stats.get("contrast_gain_band_min"), stats.get("contrast_gain_band_max")
        cells.append("n/a" if lo is None or hi is None else f"{lo['mean']:.1f}-{hi['mean']:.1f}x")
        diverged = stats.get("diverged_on_seeds")
        lines.append(f"| {label(name)}" + (f" (diverged on seeds {diverged})" if diverged else "") + " | "
                     + " | ".join(cells) + " |")
    lines += ["", ("Residual power / integrator: the true residual's mean square over the integrator's on the same "
                  "seed (PO4AO's 'reward ratio' is its inverse, on the observed residual). Per-annulus gain: the "
                  "smallest and largest raw-contrast gain over the integrator on the same seed among the 0.5 lambda/D "
                  "annuli of the band where the mirror corrects fully (`po4ao.run.metrics.corrected_band`), each the mean "
                  "over seeds."), "",
              "Tuning, per seed (the integrator gain; what the tuned controllers chose on the bench):", ""]
    for seed, t in result.get("tuning", {}).items():
        lines.append(f"- seed {seed}: " + "; ".join(f"{k} {v}" for k, v in t.items()))
    lines.append("")
    return "\n".join(lines)


def profile_figure(result: dict[str, Any], path: Path) -> None:
    from po4ao.experiments.report import contrast_figure

    profiles = {n: s["contrast_profile"] for n, s in result["table"].items() if "contrast_profile" in s}
    contrast_figure(profiles, result["control_radius_lambda_over_d"], path,
                    f"{result['preset']}: raw contrast, mean over seeds {result['seeds']}")


def run_compare(cfg: Config, controllers: Sequence[str], seeds: Sequence[int], episodes: int, out: Path,
                cache_dir: str | Path | None = None, progress: bool = False, command: str = "") -> dict[str, Any]:
    """Run (or complete) the comparison; writes ``results.json``, ``report.md`` and ``contrast_profiles.png``."""
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "config.yaml", dump_config(cfg))
    per_seed = []
    for seed in seeds:
        folder = out / f"seed{seed}"
        done = _load_seed(folder, controllers)
        if done is None:
            if progress:
                print(f"seed {seed}: {', '.join(controllers)}", flush=True)
            done = compare_seed(cfg, seed, controllers, episodes, folder, cache_dir, progress)
        per_seed.append(done)
    lyot = cfg.science.coronagraph == "lyot"
    result = {"preset": cfg.preset, "controllers": list(controllers), "seeds": list(seeds), "episodes": episodes,
              "command": command, "seed_offset": cfg.eval.seed_offset, "eval_frames": cfg.eval.frames,
              "settle_frames": cfg.eval.settle_frames, "warmup_frames": per_seed[0]["warmup_frames"],
              "science_wavelength_um": cfg.science.wavelength_m * 1e6, "lyot": lyot,
              "control_radius_lambda_over_d": per_seed[0]["control_radius_lambda_over_d"],
              "gains": {str(s["seed"]): s["gain"] for s in per_seed},
              "tuning": {str(s["seed"]): _choices(s) for s in per_seed},
              "table": aggregate(per_seed, controllers, lyot)}
    result = write_results(out, result, report)
    profile_figure(result, out / "contrast_profiles.png")
    return result
