"""``po4ao serve-bench``: its arguments (:func:`add_parser`) and what it does (:func:`run`)."""

from __future__ import annotations

import argparse
import shutil
import sys
from typing import Any

from po4ao.cli.common import (
    CLIError,
    add_clock,
    add_common,
    add_emulated,
    add_realtime,
    aot_file,
    check_rate_and_gain,
    load_cfg,
    preflight,
    print_timing,
    run_target,
    say,
    scheduling,
    seed_arg,
)
from po4ao.infra.io import (
    printable,
)


def add_parser(sub: Any) -> None:
    p = sub.add_parser("serve-bench", help="run the simulated bench in this process behind shared-memory streams, "
                                           "on its own clock, until a controller has driven --frames frames")
    add_common(p)
    p.add_argument("--streams", default="po4ao", metavar="PREFIX", help="stream prefix (default: po4ao): "
                   "PREFIX.wfs, PREFIX.applied, PREFIX.state from the bench, PREFIX.dm from the controller")
    p.add_argument("--frames", type=int, default=2000, help="frames to serve after frame 0 (default: 2000)")
    add_clock(p)
    p.add_argument("--seed", type=seed_arg, default=0, help="the turbulence and noise seed")
    p.add_argument("--connect-timeout", type=float, default=120.0, metavar="S",
                   help="how long to wait for a controller before frame 0 (default: 120 s)")
    p.add_argument("--out", default=None, help="bench folder: its loop_model.fits, bench.json, and at the end "
                                               "bench_report.json (default runs/{preset}__bench__{seed}__{time})")
    add_emulated(p)
    add_realtime(p)
    p.add_argument("--telemetry", default=None, metavar="FILE.fits",
                   help="also write the run as an AOT file (the aot extra): each frame's signals and the command the "
                        "mirror got, the loop's matrices, the atmosphere")


def run(args: argparse.Namespace) -> int:
    from po4ao.rtc import ServeSettings
    from po4ao.rtc.session import die_with_parent, serve_bench

    die_with_parent()  # started by `po4ao hil`: not one frame longer than it

    cfg = load_cfg(args, torch=False)  # the bench loads no torch: its core is the loop's
    scheduling_done = scheduling(args)
    check_rate_and_gain(args, cfg)
    try:
        # per-frame signals and commands in bench_telemetry.npz up to a million frames (about 5 GB at `small`'s
        # 408 signals beyond); the timing and the truth always
        settings = ServeSettings(frames=args.frames, rate_hz=args.rate_hz, seed=args.seed,
                                 connect_timeout_s=args.connect_timeout,
                                 record_signals=args.frames <= 200_000 or args.telemetry is not None)
    except ValueError as exc:
        raise CLIError(f"--{str(exc).replace('_s:', ':').replace('_', '-')}") from None
    preflight(cfg, args.cache_dir)
    target = run_target(args, cfg, "bench")
    aot = aot_file(args.telemetry, made=target) if args.telemetry else None
    made = not target.exists()
    try:
        report = serve_bench(cfg, args.cache_dir, args.streams, settings, target, log=say(False),
                             progress=not args.quiet, telemetry=aot, emulated=args.emulated,
                             emulation_frames=args.emulation_frames, scheduling=scheduling_done)
    except BaseException:
        if made:
            shutil.rmtree(target, ignore_errors=True)  # nothing half-written: the folder was this command's
        raise
    print_timing(report)
    print(f"report: {target}")
    for path, why in report["not_written"].items():  # the run's results stay; only what failed is named
        print(f"po4ao: error: {printable(path)}: not written ({printable(why)}); the rest of {target} is whole",
              file=sys.stderr)
    return 2 if report["not_written"] else 0
