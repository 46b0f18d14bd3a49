"""``po4ao evaluate``: its arguments (:func:`add_parser`) and what it does (:func:`run`)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from po4ao.cli.common import (
    CLIError,
    check_devices,
    check_positive,
    claim_output,
    preflight,
    print_summary,
)
from po4ao.infra.io import (
    check_output_dir,
    staged_dir,
)


def add_parser(sub: Any) -> None:
    p = sub.add_parser("evaluate", help="re-run the final evaluation of a saved PO4AO checkpoint")
    p.add_argument("--checkpoint", required=True, metavar="DIR", help="run folder or its checkpoint/ folder")
    p.add_argument("--config", default=None, metavar="FILE.yaml",
                   help="overrides of the checkpoint's config (atmosphere, star, noise, eval, supervisor only)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="one override (repeatable, at most 256 times), e.g. --set atmosphere.wind_speeds_mps=[20,30] "
                        "(evaluate on other winds)")
    p.add_argument("--frames", type=int, default=None, help="evaluation frames, 1 to 1e8 (default: eval.frames)")
    p.add_argument("--out", default=None)
    p.add_argument("--cache-dir", default=None)
    p.add_argument("--quiet", action="store_true")


def run(args: argparse.Namespace) -> int:
    from po4ao.config import changed_config
    from po4ao.control.po4ao.checkpoint import read_training, resume_state
    from po4ao.experiments.summary import build_summary, write_outputs
    from po4ao.experiments.train import conditions_changed, final_evaluation, integrator_level
    from po4ao.infra.threads import apply_threads
    from po4ao.sim import make_loop

    check_positive("frames", args.frames)
    saved = read_training(args.checkpoint)
    trained = saved.cfg
    cfg = saved.cfg = changed_config(saved.cfg, args.config, args.overrides)  # e.g. other winds
    apply_threads(cfg.threads)
    check_devices(cfg)
    preflight(cfg, args.cache_dir)
    src = Path(args.checkpoint)
    if src.name == "checkpoint":
        src = src.parent
    target = Path(args.out) if args.out else src / "evaluation"
    check_output_dir(target, allow_existing=args.out is None, error=CLIError)
    claim_output(target)
    loop = make_loop(cfg, args.cache_dir)
    state = resume_state(saved, loop.model)
    if conditions_changed(trained, cfg) or state.integrator_level is None:  # the supervisor's reference: the
        # integrator on these conditions (an older checkpoint's level is in another metric)
        state.integrator_level = integrator_level(loop, state.gain, state.seed, cfg.supervisor.reference_frames)
    frames = args.frames or cfg.eval.frames
    with staged_dir(target, allow_existing=args.out is None, error=CLIError) as tmp:
        evaluation, arrays = final_evaluation(state, loop, cfg, frames, not args.quiet)
        summary = build_summary(state, cfg, loop, evaluation, frames)
        write_outputs(tmp, state, cfg, summary, arrays)
    print_summary(summary)
    print(f"report: {target}")
    return 0
