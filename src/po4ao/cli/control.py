"""``po4ao control``: its arguments (:func:`add_parser`) and what it does (:func:`run`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from po4ao.cli.common import (
    CLIError,
    add_common,
    add_controller,
    add_realtime,
    check_rate_and_gain,
    load_cfg,
    run_target,
    say,
    scheduling,
)
from po4ao.infra.io import (
    printable,
    staged_dir,
)


def add_parser(sub: Any) -> None:
    p = sub.add_parser("control", help="close a served loop through its streams with a controller (no truth "
                                       "crosses: what an RTC has)")
    add_common(p)
    p.add_argument("--streams", default="po4ao", metavar="PREFIX", help="the bench's stream prefix (default: po4ao)")
    p.add_argument("--model", required=True, metavar="FILE", help="the loop model (FITS or npz; a served bench "
                                                                   "writes its loop_model.fits)")
    add_controller(p)
    p.add_argument("--timeout", type=float, default=5.0, metavar="S",
                   help="the bench counts as lost after S seconds without a frame (default: 5; a bench whose "
                        "process is gone is noticed at once)")
    p.add_argument("--connect-timeout", type=float, default=60.0, metavar="S",
                   help="how long to wait for the bench's streams (default: 60 s)")
    p.add_argument("--frames", type=int, default=None, help="stop after this many frames (default: when the bench "
                                                            "finishes)")
    p.add_argument("--out", default=None, help="report folder (default runs/{preset}__control-{controller}__{seed}"
                                               "__{time})")
    add_realtime(p)


def _torch_threads(cfg: Any) -> None:
    """A controller process runs batch-1 steps: one torch thread unless the configuration names more."""
    import torch

    torch.set_num_threads(cfg.threads.training or 1)


def run(args: argparse.Namespace) -> int:
    from po4ao.rtc.session import BENCH_LOST, die_with_parent, run_control

    die_with_parent()

    # the integrator, a numpy step and the numpy frame load no torch
    torch = args.controller == "po4ao" and args.step is None and not args.numpy_frame
    cfg = load_cfg(args, torch=torch)
    gain = check_rate_and_gain(args, cfg)
    if torch:
        _torch_threads(cfg)
    model = Path(args.model)
    if not model.is_file():
        raise CLIError(f"--model {model}: no such file")
    scheduling_done = scheduling(args)
    target = run_target(args, cfg, f"control-{args.controller}")
    with staged_dir(target, error=CLIError) as tmp:
        report = run_control(model, args.streams, args.controller, cfg, gain, args.seed, tmp,
                             Path(args.checkpoint) if args.checkpoint else None, args.timeout, args.connect_timeout,
                             args.frames, log=say(args.quiet), step=Path(args.step) if args.step else None,
                             numpy_frame=args.numpy_frame, cache_dir=args.cache_dir, scheduling=scheduling_done)
    c = report["compute_ms"]
    print(f"{args.controller}: {report['frames_answered']} frames answered, {report['frames_skipped']} skipped"
          + (f"; compute median {c['median']:.3f} ms, p99 {c['p99']:.3f} ms" if c else ""))
    print(f"report: {target}")
    if report["bench_lost"]:
        print(f"po4ao: error: {printable(report['ended'])}", file=sys.stderr)
        return BENCH_LOST
    return 0
