"""``po4ao learn``: its arguments (:func:`add_parser`) and what it does (:func:`run`)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

from po4ao.cli.common import CLIError, add_common, load_cfg, say, seed_arg


def add_parser(sub: Any) -> None:
    p = sub.add_parser("learn", help="the learner beside a streamed PO4AO loop (po4ao control --numpy-frame starts "
                                     "it): reads the controller's telemetry ring, trains, publishes numpy steps")
    add_common(p)
    p.add_argument("--streams", default="po4ao", metavar="PREFIX", help="the controller's stream prefix")
    p.add_argument("--model", required=True, metavar="FILE", help="the loop model the controller runs on")
    p.add_argument("--gain", type=float, required=True, help="the integrator's gain (the policy's base)")
    p.add_argument("--seed", type=seed_arg, default=0)
    p.add_argument("--out", required=True, help="the learner's folder: data/, versions/, learner_state.pt, "
                                                "learner_report.json")
    p.add_argument("--connect-timeout", type=float, default=60.0, metavar="S",
                   help="how long to wait for the controller's telemetry ring (default: 60 s)")


def run(args: argparse.Namespace) -> int:
    from po4ao.infra.threads import ordinary
    from po4ao.loop import LoopModel
    from po4ao.rtc.learner import run_learner, stop_on_sigterm
    from po4ao.rtc.session import die_with_parent

    die_with_parent()
    stop = stop_on_sigterm()
    ordinary()  # started by a real-time controller: not its scheduler, nor its CPU
    cfg = load_cfg(args, torch=False)
    if cfg.runtime.learner_cpus:
        try:
            os.sched_setaffinity(0, set(cfg.runtime.learner_cpus))  # the cores the loop leaves it
        except (OSError, AttributeError, ValueError) as exc:
            raise CLIError(f"runtime.learner_cpus: {list(cfg.runtime.learner_cpus)} cannot be used here ({exc})") \
                from None
    os.nice(cfg.runtime.learner_nice)  # the bench and the controller first, on the cores it shares with them
    import torch

    torch.set_num_threads(cfg.runtime.learner_threads)
    if not 0 < args.gain <= 2:
        raise CLIError(f"--gain: must be in (0, 2], got {args.gain:g}")
    model = Path(args.model)
    if not model.is_file():
        raise CLIError(f"--model {model}: no such file")
    report = run_learner(args.streams, LoopModel.load(model), cfg, args.gain, args.seed, Path(args.out),
                         log=say(args.quiet), connect_timeout_s=args.connect_timeout, stop=stop)
    print(f"learner: {report['episodes_trained']} episodes trained, {len(report['published'])} versions published, "
          f"{report['frames_lost']} frames lost; {report['ended']}")
    return 0
