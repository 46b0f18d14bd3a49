"""``po4ao pretrain``: its arguments (:func:`add_parser`) and what it does (:func:`run`)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from po4ao.cli.common import (
    CLIError,
    add_common,
    load_cfg,
    need_aotpy,
    preflight,
    run_target,
    seed_arg,
)
from po4ao.infra.io import (
    staged_dir,
)


def add_parser(sub: Any) -> None:
    p = sub.add_parser("pretrain", help="start a PO4AO training from recorded telemetry (an AOT file of the same "
                                        "loop): its dynamics fitted off-policy, the warm-up shortened")
    add_common(p)
    p.add_argument("--telemetry", required=True, metavar="FILE.fits", help="the AOT file (po4ao run --telemetry, "
                   "serve-bench --telemetry, or a bench's own, of the same loop)")
    p.add_argument("--warmup-episodes", type=int, default=None, metavar="W",
                   help="the warm-up left to run after the pretraining (default: po4ao.warmup_episodes)")
    p.add_argument("--gain", type=float, default=None,
                   help="the integrator gain (default: the telemetry's integrator gain, else a gain search)")
    p.add_argument("--seed", type=seed_arg, default=0)
    p.add_argument("--out", default=None, help="training folder to continue with `po4ao train --resume` (default "
                                               "runs/{preset}__pretrain__{seed}__{time})")


def run(args: argparse.Namespace) -> int:
    from po4ao.experiments.pretrain import TelemetryMismatch, pretrain_command
    from po4ao.run.telemetry import TelemetryError

    cfg = load_cfg(args)
    source = Path(args.telemetry)
    if not source.is_file():
        raise CLIError(f"--telemetry {source}: no such file")
    need_aotpy()
    if args.warmup_episodes is not None and not 0 <= args.warmup_episodes <= 10**4:
        raise CLIError(f"--warmup-episodes: must be in [0, 10000], got {args.warmup_episodes}")
    if args.gain is not None and not (math.isfinite(args.gain) and 0 < args.gain <= 2):
        raise CLIError(f"--gain: must be in (0, 2], got {args.gain:g}")
    preflight(cfg, args.cache_dir)
    target = run_target(args, cfg, "pretrain")
    with staged_dir(target, error=CLIError) as tmp:
        try:
            s = pretrain_command(cfg, source, tmp, seed=args.seed, warmup_episodes=args.warmup_episodes,
                                 gain=args.gain, cache_dir=args.cache_dir, progress=not args.quiet)
        except (TelemetryError, TelemetryMismatch) as exc:
            raise CLIError(str(exc)) from None
    before, after = (sum(x) / len(x) for x in (s["validation_loss_before"], s["validation_loss_after"]))
    print(f"pretrained on {s['frames']} frames of {s['telemetry_controller']} telemetry ({s['episodes']} episodes): "
          f"held-out dynamics loss {before:.4g} -> {after:.4g}; gain {s['gain']:.3f}; "
          f"{s['warmup_episodes_left']} warm-up episodes left")
    episode = cfg.po4ao.episode_frames
    print(f"continue: po4ao train --resume {target} --frames {(s['warmup_episodes_left'] + 5) * episode}  "
          f"(the warm-up left and 5 policy episodes of {episode} frames)")
    return 0
