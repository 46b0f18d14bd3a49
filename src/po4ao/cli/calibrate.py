"""``po4ao calibrate``: its arguments (:func:`add_parser`) and what it does (:func:`run`)."""

from __future__ import annotations

import argparse
from typing import Any

from po4ao.cli.common import (
    add_common,
    load_cfg,
    preflight,
)


def add_parser(sub: Any) -> None:
    p = sub.add_parser("calibrate", help="build (or check) the cached calibration of a bench")
    add_common(p)


def run(args: argparse.Namespace) -> int:
    from po4ao.sim.calibration import cache_path, get_calibration
    from po4ao.sim.optics import Bench

    cfg = load_cfg(args)
    preflight(cfg, args.cache_dir)
    bench = Bench(cfg, with_science=False)
    cal = get_calibration(cfg, bench, args.cache_dir, progress=not args.quiet)
    print(f"{cfg.preset}: {cal.n_actuators} active actuators, {cal.kl_modes.shape[1]} KL modes, "
          f"{cal.n_controlled} controlled, {cal.reconstructor.shape[1]} sensor signals")
    print(f"calibration: {cache_path(cfg, args.cache_dir)}")
    return 0
