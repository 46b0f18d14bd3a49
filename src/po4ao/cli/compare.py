"""``po4ao compare``: its arguments (:func:`add_parser`) and what it does (:func:`run`)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from po4ao.cli.common import (
    CLIError,
    add_common,
    check_positive,
    check_seeds,
    check_writable,
    claim_output,
    episodes_for,
    load_cfg,
    preflight,
    seed_arg,
)
from po4ao.experiments.registry import DEFAULT_COMPARISON, runnable
from po4ao.infra.io import (
    check_output_dir,
)


def add_parser(sub: Any) -> None:
    p = sub.add_parser("compare", help="every controller on the same turbulence and noise per seed, in one table")
    add_common(p)
    p.add_argument("--controllers", default=",".join(DEFAULT_COMPARISON),
                   help=f"comma-separated, each once, from {', '.join(runnable() + ('po4ao', 'reference'))} "
                        f"(default: {','.join(DEFAULT_COMPARISON)})")
    p.add_argument("--seeds", type=seed_arg, nargs="+", default=[0, 1, 2],
                   help="1 to 64 distinct seeds in [0, 2^31) (default: 0 1 2)")
    p.add_argument("--frames", type=int, default=None,
                   help="PO4AO's training frames including warm-up, at most 1e8 (default: warm-up + 10 episodes, as "
                        "`train`)")
    p.add_argument("--out", default=None, help="results folder (default runs/{preset}__compare); re-running skips "
                                               "the seeds already done there")


def run(args: argparse.Namespace) -> int:
    from po4ao.experiments.compare import parse_controllers, run_compare

    try:
        controllers = parse_controllers(args.controllers)
    except ValueError as exc:
        raise CLIError(f"--controllers: {exc}") from None
    check_seeds(args.seeds)
    check_positive("frames", args.frames)
    cfg = load_cfg(args)
    pc = cfg.po4ao
    episodes = episodes_for(args.frames, pc.warmup_episodes + 10, pc.episode_frames)
    if "po4ao" in controllers and episodes <= pc.warmup_episodes:
        raise CLIError(f"--frames: PO4AO needs more than its warm-up ({pc.warmup_episodes * pc.episode_frames} "
                       "frames) to be compared")
    preflight(cfg, args.cache_dir, episodes * pc.episode_frames)
    out = Path(args.out) if args.out is not None else Path("runs") / f"{cfg.preset}__compare"
    check_output_dir(out, allow_existing=True, error=CLIError)
    claim_output(out)
    check_writable(out)
    command = (f"po4ao compare --preset {args.preset} --controllers {','.join(controllers)} --seeds "
               + " ".join(map(str, args.seeds)) + (f" --frames {args.frames}" if args.frames else "")
               + "".join(f" --set {o}" for o in args.overrides) + (f" --config {args.config}" if args.config else ""))
    result = run_compare(cfg, controllers, list(args.seeds), episodes, out, args.cache_dir, not args.quiet, command)
    for name, stats in result["table"].items():
        rms, power, diverged = stats.get("residual_rms_nm"), stats.get("power_vs_integrator"), stats["diverged_on_seeds"]
        print(f"{name:17s} " + (f"residual {rms['mean']:6.1f} +- {rms['std']:4.1f} nm" if rms else "no result")
              + (f", power / integrator {power['mean']:.2f}" if power else "")
              + (f"; diverged on seeds {diverged}" if diverged else ""))
    print(f"report: {out / 'report.md'}")
    return 0
