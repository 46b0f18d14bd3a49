"""``po4ao hil``: its arguments (:func:`add_parser`) and what it does (:func:`run`)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

from po4ao.cli.common import (
    CLIError,
    add_clock,
    add_common,
    add_controller,
    add_emulated,
    add_realtime,
    check_rate_and_gain,
    load_cfg,
    need_aotpy,
    preflight,
    print_timing,
    run_target,
    say,
)
from po4ao.infra.io import (
    printable,
    staged_dir,
)


def add_parser(sub: Any) -> None:
    p = sub.add_parser("hil", help="hardware in the loop: serve-bench and control as two processes; loop latency, "
                                   "jitter and missed frames")
    add_common(p)
    add_controller(p)
    p.add_argument("--frames", type=int, default=1000, help="frames to run (default: 1000)")
    add_clock(p)
    add_emulated(p)
    add_realtime(p, hil=True)
    p.add_argument("--timeout", type=float, default=3600.0, metavar="S", help="the longest the run may take "
                                                                             "(default: 3600 s)")
    p.add_argument("--telemetry", action="store_true", help="also write the bench's run as an AOT file, "
                                                            "bench/telemetry_aot.fits (the aot extra)")
    p.add_argument("--out", default=None, help="results folder: hil.json, bench/, control/, the two logs (default "
                                               "runs/{preset}__hil-{controller}__{seed}__{time})")


def realtime_cpus(text: str) -> tuple[int, int]:
    """``--realtime-cpus BENCH,CONTROLLER`` as two CPU numbers (one message naming the option if not)."""
    parts = text.split(",")
    n = os.cpu_count() or 1
    if len(parts) != 2 or not all(p.strip().isdigit() and int(p) < n for p in parts):
        raise CLIError(f"--realtime-cpus: two CPU numbers below {n} (this machine's), as BENCH,CONTROLLER; got "
                       f"{text[:40]!r}")
    return int(parts[0]), int(parts[1])


def run(args: argparse.Namespace) -> int:
    from po4ao.rtc.session import run_hil

    cfg = load_cfg(args, torch=False)  # it only starts the two processes
    gain = check_rate_and_gain(args, cfg)
    cpus = realtime_cpus(args.realtime_cpus)
    preflight(cfg, args.cache_dir)
    if args.telemetry:
        need_aotpy()
    common = ["--preset", args.preset, *(["--config", args.config] if args.config else []),
              *[x for o in args.overrides for x in ("--set", o)],
              *(["--cache-dir", args.cache_dir] if args.cache_dir else []), "--quiet"]
    target = run_target(args, cfg, f"hil-{args.controller}")

    def said(left: Path) -> None:  # a killed hil's staging folder (its bench and controller died with it)
        print(f"po4ao: removed {printable(left)}, left by an earlier run that was killed before it finished",
              file=sys.stderr)

    with staged_dir(target, error=CLIError, on_stale=said) as tmp:
        report = run_hil(common, args.controller, args.frames, args.rate_hz, args.seed, gain, tmp,
                         Path(args.checkpoint).resolve() if args.checkpoint else None, args.timeout,
                         log=say(args.quiet), telemetry=args.telemetry, emulated=args.emulated,
                         step=Path(args.step).resolve() if args.step else None, numpy_frame=args.numpy_frame,
                         emulation_frames=args.emulation_frames, realtime=args.realtime, realtime_cpus=cpus)
    print_timing(report)
    c = report["controller_compute_ms"]
    if c:
        print(f"controller compute: median {c['median']:.3f} ms, p99 {c['p99']:.3f} ms; frames it skipped: "
              f"{report['frames_skipped_by_controller']}")
    print(f"report: {target}")
    return 0
