"""Robustness grid: PO4AO against the integrator tuned for each condition, one factor at a time around a
preset's conditions (plus a few combinations), several seeds each (run by :mod:`.grid`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from po4ao.config import Config, load_config
from po4ao.experiments.geometry import coarse
from po4ao.experiments.grid import Condition, fmt, run_grid, select

TARGETS = {"worst_episode_rms_ratio": 1.5, "reward_ratio": 1.5, "reward_ratio_at_preset": 3.0}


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
        # the coarse-pitch 8 m geometry where the loop was once lost after the hand-over, at its winds and 2.5x
        Condition("coarse8m", coarse(1.0)),
        Condition("coarse8m_wind2.5", coarse(2.5)),
    ]


def run_robustness(preset: str, seeds: list[int], episodes: int, out: Path, workers: int = 1,
                   only: list[str] | None = None, base_overrides: tuple[str, ...] = (),
                   cache_dir: str | None = None, progress: bool = True,
                   config_file: str | None = None, engine: str = "processes",
                   address: str | None = None) -> dict[str, Any]:
    """Run (or complete) the grid; returns what ``results.json`` holds."""
    grid = select(conditions(load_config(preset, config_file, base_overrides)), only)
    return run_grid("robustness", preset, grid, seeds, episodes, out, _report, workers, base_overrides, cache_dir,
                    progress, config_file, extra={"targets": TARGETS}, engine=engine, address=address)


def _report(res: dict[str, Any]) -> str:
    intro = (f"PO4AO against the integrator tuned for each condition (gain search on that condition), same "
             f"turbulence and noise. {res['episodes']} episodes per run, seeds {res['seeds']}; "
             f"{res['date']}, {res['machine']}. Command: `{res['command']}`.")
    targets = (f"Targets: no run aborts; worst episode after warm-up <= {TARGETS['worst_episode_rms_ratio']}x the "
               f"integrator's residual; reward ratio >= {TARGETS['reward_ratio']} where the integrator holds the "
               f"loop, >= {TARGETS['reward_ratio_at_preset']} at the preset. The reward ratio is the issue's: observed power, "
               f"photon noise included, which caps it where noise dominates; 'noiseless' scores the same "
               f"evaluation frames as a noiseless sensor would (the residual's share only).")
    header = ("| condition | seed | gain | residual int / PO4AO / ref (nm) | excess removed | reward ratio | "
              "reward ratio, noiseless | contrast gain 2-6 | worst episode / int | worst after hand-over | trips | "
              "frames on int. after warm-up | frames lost after hand-over | recoveries | first episode the policy "
              "drove |")
    lines = [f"# Robustness grid on `{res['preset']}`", "", intro, "", targets, "",
             ("Excess removed: the share of the integrator's excess residual power over the delay-free noiseless "
              "reference that PO4AO removes, `(int^2 - po^2) / (int^2 - ref^2)`. Frames lost: frames the supervisor "
              "judged the loop above the integrator's level (or the mirror at its stroke) while the integrator "
              "drove, and those of a recovery."), "", header, "|---" * 15 + "|"]
    for r in res["runs"]:
        if r.get("aborted"):
            lines.append(f"| {r['condition']} | {r['seed']} | ABORTED: {r['aborted']} " + "|" * 13)
            continue
        lines.append(f"| {r['condition']} | {r['seed']} | {fmt(r['gain'])} | "
                     f"{fmt(r['residual_rms_nm_integrator'], '.1f')} / {fmt(r['residual_rms_nm_po4ao'], '.1f')} / "
                     f"{fmt(r.get('residual_rms_nm_reference'), '.1f')} | {fmt(r.get('excess_removed'))} | "
                     f"{fmt(r['reward_ratio'])} | {fmt(r.get('reward_ratio_noiseless'))} | {fmt(r['contrast_gain_2_6'])} | "
                     f"{fmt(r['worst_episode_rms_ratio'])} | {fmt(r.get('worst_episode_after_handover'))} | {r['trips']} | "
                     f"{r['fallback_frames_after_warmup']} | {fmt(r.get('frames_lost_after_handover'), 'd')} | "
                     f"{r.get('recoveries', 0)} | {fmt(r['first_policy_episode'], 'd')} |")
    return "\n".join(lines) + "\n"
