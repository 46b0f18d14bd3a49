"""The paper's experiments (sections 6 and 7) as grids of trainings, each with the paper's number beside ours.

Every condition is one ``po4ao train`` against the integrator with its gain searched on that condition
(so the integrator is re-tuned per magnitude, per wind), on the same turbulence and noise. The report
puts the paper's figure, its metric and its value next to ours (mean and range over the seeds).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from po4ao.experiments.grid import Condition, fmt, run_grid, select


@dataclass(frozen=True)
class PaperPoint:
    condition: Condition
    figure: str
    """Where the paper shows it."""
    metric: str
    """A key of :func:`.grid.metrics`."""
    paper: str
    """The paper's value, as the paper states it."""


@dataclass(frozen=True)
class PaperExperiment:
    name: str
    description: str
    preset: str
    """The preset it runs on unless ``--preset`` says otherwise."""
    points: tuple[PaperPoint, ...]


METRIC_NAMES = {"contrast_gain_2_6": "raw-contrast gain, median 2-6 lambda/D (integrator / PO4AO)",
                "contrast_gain_outer": "raw-contrast gain, median 6 lambda/D to the control radius",
                "speckle_variance_gain_2_6": "temporal speckle variance gain behind the Lyot, median 2-6 lambda/D"}

BAND_METRICS = {"contrast_gain_2_6": "contrast_gain_band", "speckle_variance_gain_2_6": "speckle_variance_gain_band"}
"""A median metric -> the prefix of its per-annulus extremes over the corrected band (:func:`.grid.metrics`)."""

PAPER = {e.name: e for e in (
    PaperExperiment("ideal-wfs", "ideal sensor, no noise, no KL filtering (paper Fig. 'nowfs': 20-90x contrast)",
                    "small", (
                        PaperPoint(Condition("ideal", ("wfs.kind=ideal",)), "Fig. nowfs (sect. 7.1)",
                                   "contrast_gain_2_6", "20-90x (ideal WFS)"),)),
    PaperExperiment("noise", "0 and 9 mag, the integrator re-tuned at each (paper: 4-7x and 3-9x contrast)",
                    "small", (
                        PaperPoint(Condition("mag0", ("wfs.magnitude=0",)), "Fig. contrast, 0 mag (sect. 7.2)",
                                   "contrast_gain_2_6", "4-7x"),
                        PaperPoint(Condition("mag9", ("wfs.magnitude=9",)), "Fig. contrast, 9 mag (sect. 7.2)",
                                   "contrast_gain_2_6", "3-9x"))),
    PaperExperiment("lab-winds", "the lab bench at 5, 15 and 30 m/s, the screen played on the woofer as on MagAO-X: "
                    "temporal speckle variance behind the Lyot (paper: 3-7x)", "lab", tuple(
                        PaperPoint(Condition(f"wind_{v}mps", (f"atmosphere.wind_speeds_mps=[{v}]",)),
                                   "Fig. magaox (sect. 8)", "speckle_variance_gain_2_6", "3-7x")
                        for v in (5, 15, 30))),
)}


def run_paper(name: str, preset: str | None, seeds: list[int], episodes: int, out: Path, workers: int = 1,
              only: list[str] | None = None, base_overrides: tuple[str, ...] = (), cache_dir: str | None = None,
              progress: bool = True, config_file: str | None = None, engine: str = "processes",
              address: str | None = None) -> dict[str, Any]:
    exp = PAPER[name]
    grid = select([p.condition for p in exp.points], only)
    points = {p.condition.name: p for p in exp.points}

    def report(res: dict[str, Any]) -> str:
        return _report(exp, points, res)

    return run_grid(name, preset or exp.preset, grid, seeds, episodes, out, report, workers, base_overrides,
                    cache_dir, progress, config_file,
                    extra={"paper": {n: {"figure": p.figure, "metric": p.metric, "value": p.paper}
                                     for n, p in points.items()}}, engine=engine, address=address)


def _report(exp: PaperExperiment, points: dict[str, PaperPoint], res: dict[str, Any]) -> str:
    lines = [f"# `{exp.name}` on `{res['preset']}`", "", exp.description + ".", "",
             (f"PO4AO against the integrator with its gain searched on each condition, same turbulence and noise; "
             f"{res['episodes']} episodes per run, seeds {res['seeds']}; {res['date']}, {res['machine']}. "
             f"Command: `{res['command']}`."), "",
             ("The paper states its gains as ranges over separation. Beside our median over a band, the last "
              "gain column gives the smallest and largest per-annulus gain from 1 lambda/D to 3/4 of the control "
              "radius, where the mirror corrects fully (`po4ao.run.metrics.corrected_band`), the mean over seeds of each."),
             "",
             ("| paper | condition | metric | paper's value | ours: mean [min, max] | ours: per-annulus range | runs "
             "| residual int / PO4AO (nm) | reward ratio | trips |"), "|---|---|---|---|---|---|---|---|---|---|"]
    for name, agg in res["conditions"].items():
        p = points[name]
        m = agg.get(p.metric)
        ours = "n/a" if m is None else f"{m['mean']:.2f} [{m['min']:.2f}, {m['max']:.2f}]"
        band = BAND_METRICS.get(p.metric)
        lo, hi = (agg.get(f"{band}_min"), agg.get(f"{band}_max")) if band else (None, None)
        spread = "n/a" if lo is None or hi is None else f"{lo['mean']:.1f}-{hi['mean']:.1f}x"
        ri, rp = agg.get("residual_rms_nm_integrator"), agg.get("residual_rms_nm_po4ao")
        rr, tr = agg.get("reward_ratio"), agg.get("trips")
        lines.append(f"| {p.figure} | {name} | {METRIC_NAMES.get(p.metric, p.metric)} | {p.paper} | {ours} | {spread} | "
                     f"{agg['runs']} ({agg['aborted']} aborted) | "
                     f"{fmt(ri and ri['mean'], '.1f')} / {fmt(rp and rp['mean'], '.1f')} | "
                     f"{fmt(rr and rr['mean'])} | {fmt(tr and tr['mean'], '.1f')} |")
    return "\n".join(lines) + "\n"
