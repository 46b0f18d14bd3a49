"""The experiments by name, and running one.

``EXPERIMENTS`` maps a name to a one-line description; ``po4ao experiment --list`` prints it, and
:func:`run_experiment` runs one.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from po4ao.experiments.cnn_table import DESCRIPTION as CNN_TABLE
from po4ao.experiments.disturbances import DESCRIPTION as DISTURBANCES
from po4ao.experiments.disturbances import POLICY_EPISODES as DISTURBANCE_POLICY_EPISODES
from po4ao.experiments.elt_scale import DESCRIPTION as ELT_SCALE
from po4ao.experiments.elt_scale import POLICY_EPISODES as ELT_POLICY_EPISODES
from po4ao.experiments.elt_scale import SHORT as ELT_SHORT
from po4ao.experiments.geometry import DESCRIPTION as GEOMETRY
from po4ao.experiments.geometry import POLICY_EPISODES as GEOMETRY_POLICY_EPISODES
from po4ao.experiments.paper import PAPER

EXPERIMENTS = {
    "robustness": "PO4AO vs the per-condition tuned integrator over winds, r0 and magnitudes (one factor at a time)",
    **{name: exp.description for name, exp in PAPER.items()},
    "data-mismatch": "train on halved, turned winds; evaluate on the true ones; recover with a bounded data set",
    "optical-gain": "PO4AO's effective modal gains at WFS 850 and 600 nm, beside the bench's measured optical gains",
    "cnn-table": CNN_TABLE,
    "elt-scale": ELT_SCALE,
    "geometry": GEOMETRY,
    "disturbances": DISTURBANCES,
}

GRIDS = ("robustness", "cnn-table", "geometry", "disturbances", *PAPER)
"""The experiments that are a grid of conditions: they take ``--conditions`` and run ``--workers`` in parallel.
The others (``data-mismatch``, ``optical-gain``, ``elt-scale``) follow one protocol per seed, in sequence."""

DEFAULT_PRESETS = {"robustness": "small", "data-mismatch": "small", "optical-gain": "small", "cnn-table": "small",
                   "geometry": "small", "disturbances": "small",
                   "elt-scale": "elt", **{name: exp.preset for name, exp in PAPER.items()}}

PROTOCOL_OVERRIDES = {"elt-scale": ELT_SHORT}
"""Overrides an experiment's protocol puts before the user's ``--set`` (so that the user's win)."""

POLICY_EPISODES = {"elt-scale": ELT_POLICY_EPISODES, "geometry": GEOMETRY_POLICY_EPISODES,
                   "disturbances": DISTURBANCE_POLICY_EPISODES}
"""Episodes after the warm-up when ``--frames`` is not given (5 for the others)."""


def grid_conditions(name: str, preset: str, config_file: str | None = None,
                    base_overrides: tuple[str, ...] = ()) -> list[Any]:
    """The conditions (:class:`.grid.Condition`) of grid experiment ``name`` on ``preset`` with the user's config
    file and ``--set`` lines (the robustness and geometry grids follow the preset's winds), before any work: so
    that ``--conditions`` is checked before a folder is made."""
    if name not in GRIDS:
        raise ValueError(f"{name}: not a grid experiment")
    if name in ("robustness", "geometry", "disturbances"):
        from po4ao.config import load_config

        cfg = load_config(preset, config_file, base_overrides)
        if name == "robustness":
            from po4ao.experiments.robustness import conditions
        elif name == "geometry":
            from po4ao.experiments.geometry import conditions
        else:
            from po4ao.experiments.disturbances import conditions
        return conditions(cfg)
    if name == "cnn-table":
        from po4ao.experiments.cnn_table import DESIGNS

        return [d.condition for d in DESIGNS]
    return [p.condition for p in PAPER[name].points]


def run_experiment(name: str, preset: str, seeds: list[int], episodes: int, out: Path, **kw: Any) -> dict[str, Any]:
    """Run (or complete) experiment ``name``; ``kw`` as :func:`.grid.run_grid`'s optional arguments (``workers`` and
    ``only`` for the :data:`GRIDS` only)."""
    if name not in GRIDS:
        for key, default in (("workers", 1), ("only", None), ("engine", "processes"), ("address", None)):
            if kw.pop(key, default) not in (None, default):
                raise ValueError(f"{name}: runs one protocol per seed, in sequence; it takes no {key}")
    if name == "robustness":
        from po4ao.experiments.robustness import run_robustness

        return run_robustness(preset, seeds, episodes, out, **kw)
    if name == "geometry":
        from po4ao.experiments.geometry import run_geometry

        return run_geometry(preset, seeds, episodes, out, **kw)
    if name == "disturbances":
        from po4ao.experiments.disturbances import run_disturbances

        return run_disturbances(preset, seeds, episodes, out, **kw)
    if name == "cnn-table":
        from po4ao.experiments.cnn_table import run_cnn_table

        return run_cnn_table(preset, seeds, episodes, out, **kw)
    if name == "optical-gain":
        from po4ao.experiments.optical_gain import run_optical_gain

        return run_optical_gain(preset, seeds, episodes, out, **kw)
    if name == "data-mismatch":
        from po4ao.experiments.mismatch import run_mismatch

        return run_mismatch(preset, seeds, episodes, out, **kw)
    if name == "elt-scale":
        from po4ao.experiments.elt_scale import run_elt_scale

        return run_elt_scale(preset, seeds, episodes, out, **kw)
    from po4ao.experiments.paper import run_paper

    return run_paper(name, preset, seeds, episodes, out, **kw)
