"""Where learning must beat linear prediction: telescope vibrations, turbulence that evolves, and a change of
conditions, each alone and combined, on ``small`` and on the coarse 8 m geometry.

Each point is one ``po4ao compare`` seed (:func:`po4ao.experiments.compare.compare_seed`): the integrator gain searched
on observations, PO4AO trained, the EOF tuned on the loop (under the supervisor, refitted online, with its
vibration-aware Kalman filter on tip and tilt where the record shows lines), and the delay-free
noiseless reference, every controller evaluated on the same turbulence and noise. Reported per point: each one's
true residual power (total and in the controlled modes), PO4AO's power against the EOF's, the contrast gain, what of
the observed gain the science camera sees (:func:`po4ao.run.metrics.true_vs_observed`), and, where the conditions
change during the evaluation, the frames each controller takes to settle after the change.

Target (issue 36): PO4AO ahead of the tuned EOF at every point, and at least 1.3x ahead in true residual power where
the disturbance is non-stationary or a vibration line sits above the loop's bandwidth.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from po4ao.config import Config, changed_config
from po4ao.experiments.geometry import CONTROLLERS, coarse, grid_runner, metrics, report_head
from po4ao.experiments.grid import Condition, fmt
from po4ao.run.metrics import true_vs_observed
from po4ao.run.rollout import BLOCK

DESCRIPTION = ("PO4AO against the tuned EOF under vibrations, evolving turbulence and a change of conditions, alone "
               "and combined, on small and on the coarse 8 m geometry")
POLICY_EPISODES = 20
"""PO4AO's episodes after the warm-up when ``--frames`` is not given (as the geometry grid)."""
TARGET = 1.3
"""PO4AO's true residual power at most the EOF's over this where the disturbance is non-stationary or vibrating."""

VIBRATIONS = ("vibrations.modes=[2,3,2,3]", "vibrations.frequencies_hz=[18,27,47,95]",
              "vibrations.amplitudes_nm=[20,15,10,12]", "vibrations.damping=[0.01,0.005,0,0]")
"""``small_vibrations``' lines: two tip-tilt resonances below the bandwidth, sinusoids at 47 Hz and 95 Hz (above it)."""
EVOLVING = ("evolution.time_scale_s=2", "evolution.r0_log_spread=0.25", "evolution.wind_speed_log_spread=0.3",
            "evolution.wind_direction_spread_deg=20")
"""``small_evolving``'s walks: r0 and every layer's wind wander on a 2 s correlation time."""
STEP_R0, STEP_WIND = 0.625, 1.5
"""The change of conditions: r0 to 0.625 of its value (the seeing 1.6x worse) and every wind 1.5x faster, in 1 ms."""
STEP_AT = 0.4
"""The change falls this far into the evaluation (after its settling frames)."""
DENSE = ("wfs.modulation_steps=48",)
"""The coarse geometry's pyramid with its modulation sampled densely: 48 positions on its 3 lambda/D circle
(0.39 lambda/D apart) instead of 20 (0.94 apart, OOPAO's default density). At 20 the simulated pyramid reads a tilt
out to 3.2 lambda/D, against 4.1 for the converged sweep (``benchmarks/modulation_sampling.py``), and no loop it closes
holds ``coarse8m_combined`` after the step (the integrator alone climbs to 329,000 nm^2 from about frame 580); at 48
the integrator holds it (28,673 nm^2 over the evaluation, seed 0)."""


def repeat(cfg: Config) -> tuple[str, ...]:
    """The conditions started again every evaluation's length (its settling and evaluated frames), rounded up to
    whole episodes: a training run of many episodes then meets, again and again, the conditions the evaluation meets
    (its change included, each time from the configured conditions) instead of one change early in its warm-up and
    walks wandering ever further from the evaluation's. The evaluation itself is shorter than one stretch."""
    T = cfg.po4ao.episode_frames
    frames = -(-(cfg.eval.settle_frames + cfg.eval.frames) // T) * T
    return (f"evolution.repeat_s={frames / cfg.loop.frame_rate_hz:g}",)


def step_frame(cfg: Config) -> int:
    """The run's frame of the change: the evaluation's settling frames plus ``STEP_AT`` of its frames (training runs
    meet it at the same time from their start, early in the warm-up)."""
    return cfg.eval.settle_frames + round(STEP_AT * cfg.eval.frames)


def step(cfg: Config) -> tuple[str, ...]:
    t = step_frame(cfg) / cfg.loop.frame_rate_hz
    r0 = cfg.atmosphere.r0_m
    return (f"evolution.series_times_s=[{t:g},{t + 1e-3:g}]", f"evolution.series_r0_m=[{r0:g},{r0 * STEP_R0:g}]",
            f"evolution.series_wind_speed_scale=[1,{STEP_WIND:g}]")


def conditions(cfg: Config) -> list[Condition]:
    # on the coarse 8 m geometry the full EOF filter over-fits its record (the geometry grid measured it: the tuner
    # kept the integrator); the banded filter is the EOF there
    big = (*coarse(1.0), "eof.neighbours=10")
    coarse_cfg = _with(cfg, big)  # (its step starts from its own r0)
    points = []
    for prefix, base, at in (("", (), cfg), ("coarse8m_", big, coarse_cfg)):
        name = prefix.rstrip("_") or cfg.preset
        points += [Condition(name, base),
                   Condition(f"{prefix}vibrations", (*base, *VIBRATIONS)),
                   Condition(f"{prefix}evolving", (*base, *EVOLVING)),
                   Condition(f"{prefix}step", (*base, *step(at))),
                   Condition(f"{prefix}combined", (*base, *VIBRATIONS, *EVOLVING, *step(at)))]
    dense = (*big, *DENSE, *VIBRATIONS, *EVOLVING, *step(coarse_cfg))
    points.append(Condition("coarse8m_combined_dense", dense))
    # the coarse points whose conditions change, with the conditions started again every evaluation's length
    # (``combined`` swept densely, the others as they were measured)
    again = repeat(coarse_cfg)
    points += [Condition("coarse8m_evolving_repeated", (*big, *EVOLVING, *again)),
               Condition("coarse8m_step_repeated", (*big, *step(coarse_cfg), *again)),
               Condition("coarse8m_combined_repeated", (*dense, *again))]
    return points


def _with(cfg: Config, overrides: tuple[str, ...]) -> Config:
    return changed_config(cfg, None, overrides, allowed=("",))


def settle_frames(blocks: list[float] | None, at: int, tolerance: float = 0.1) -> int | None:
    """Frames after the change (evaluation frame ``at``) until the true residual power, over three blocks of
    ``BLOCK`` frames, first comes within ``tolerance`` of its level over the evaluation's last 10 blocks; None if it
    never does, or the evaluation is too short to say."""
    if not blocks:
        return None
    b = np.asarray(blocks)
    first = at // BLOCK
    if b.size < first + 13:
        return None
    level = float(np.mean(b[-10:]))
    for k in range(first, b.size - 2):
        if np.mean(b[k:k + 3]) <= (1 + tolerance) * level:
            return (k - first) * BLOCK
    return None


def measure(result: dict[str, Any], cfg: Config) -> dict[str, Any]:
    """The geometry grid's numbers (:func:`~po4ao.experiments.geometry.metrics`) and this grid's: the true residual
    power of PO4AO against the EOF's, what of each one's observed gain the science camera sees, the frames to settle
    after a change, and the target."""
    out = metrics(result, cfg)
    res = result["results"]

    def power(name: str, key: str = "residual_power_nm2") -> float | None:
        v = res.get(name, {}).get(key)
        return float(v) if isinstance(v, (int, float)) else None

    for key, label in (("residual_power_nm2", ""), ("residual_controlled_power_nm2", "controlled_")):
        e, p = power("eof", key), power("po4ao", key)
        out[f"{label}power_ratio_eof_over_po4ao"] = e / p if e and p else None
        for name in CONTROLLERS:
            out[f"{label}residual_power_nm2_{name}"] = power(name, key)
    for name in ("eof", "po4ao"):
        base, cand = res.get("integrator"), res.get(name)
        out[f"true_vs_observed_{name}"] = true_vs_observed(base, cand) if base and cand else None
    changes = bool(cfg.evolution.series_times_s)
    at = step_frame(cfg) - cfg.eval.settle_frames
    out["change_at_eval_frame"] = at if changes else None
    out["settle_frames"] = ({name: settle_frames(res.get(name, {}).get(f"residual_power_nm2_by_{BLOCK}_frames"), at)
                             for name in CONTROLLERS} if changes else None)
    eof = res.get("eof", {})
    chosen = (eof.get("tuning") or {}).get("vibration_selection") or {}
    out["eof_vibration_lines"] = chosen.get("lines") if chosen.get("used") else 0
    out["eof_trips"] = len(((eof.get("after_evaluation") or {}).get("supervisor") or {}).get("trips") or [])
    hard = bool(cfg.vibrations.modes) or cfg.evolution.active
    out["hard"] = hard
    ratio = out["power_ratio_eof_over_po4ao"]
    out["target_met"] = None if ratio is None else bool(ratio >= (TARGET if hard else 1.0))
    return out


def report(res: dict[str, Any]) -> str:
    lines = [*report_head(res, "Vibrations, evolving turbulence and a change of conditions"),
             ("True residual power (nm^2), total and in the controlled modes; EOF / PO4AO: the EOF's power over "
              "PO4AO's (above 1: PO4AO ahead). Seen: the share of PO4AO's observed gain over the integrator that "
              "the true residual shows (the rest is the sensor's noise, aliasing and optical gain). Settle: frames "
              "after the change until the residual is within 10 % of its final level (20-frame blocks). Target: "
              f"PO4AO ahead of the EOF everywhere, {TARGET:g}x where the disturbance is non-stationary or vibrating."),
             "",
             ("| point | seed | power int / EOF / PO4AO / ref | controlled modes | EOF / PO4AO (total, controlled) | "
              "contrast gain 2-6 EOF / PO4AO | seen (PO4AO, EOF) | settle int / EOF / PO4AO | target |"),
             "|---|---|---|---|---|---|---|---|---|"]
    for r in res["runs"]:
        if r.get("aborted"):
            lines.append(f"| {r['condition']} | {r['seed']} | ABORTED: {r['aborted']} |||||||")
            continue
        names = ("integrator", "eof", "po4ao", "ideal")
        total = " / ".join(fmt(r.get(f"residual_power_nm2_{n}"), ".0f") for n in names)
        inband = " / ".join(fmt(r.get(f"controlled_residual_power_nm2_{n}"), ".0f") for n in names)
        ratios = f"{fmt(r.get('power_ratio_eof_over_po4ao'))}, {fmt(r.get('controlled_power_ratio_eof_over_po4ao'))}"
        seen = ", ".join(fmt((r.get(f"true_vs_observed_{n}") or {}).get("share_true")) for n in ("po4ao", "eof"))
        settle = r.get("settle_frames")
        settled = " / ".join(fmt(settle.get(n), "d") if settle.get(n) is not None else "-" for n in names[:3]) \
            if settle else "n/a"
        target = {None: "n/a", True: "met", False: "NOT met"}[r.get("target_met")]
        if r.get("eof_kept_integrator"):
            target += " (the EOF tuner kept the integrator)"
        if r.get("eof_vibration_lines"):
            target += f" (the EOF's Kalman filter on {r['eof_vibration_lines']} lines)"
        if r.get("eof_trips"):
            target += f" (the EOF tripped {r['eof_trips']}x)"
        lines.append(f"| {r['condition']} | {r['seed']} | {total} | {inband} | {ratios} | "
                     f"{fmt(r['contrast_gain_2_6_eof'])} / {fmt(r['contrast_gain_2_6_po4ao'])} | {seen} | {settled} | "
                     f"{target} |")
    return "\n".join(lines) + "\n"


run_disturbances = grid_runner("disturbances", conditions, measure, report)
