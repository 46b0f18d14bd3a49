"""Command line of the real-time path, ``po4ao serve-bench | control | hil`` (:mod:`po4ao.rtc.session`), and of a
bench's recorded telemetry, ``po4ao pretrain`` (:mod:`po4ao.experiments.pretrain`)."""

from __future__ import annotations

import argparse
import math
import shutil
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from po4ao.cli.common import CLIError, _aot_file, _claim, _common, _load_cfg, _need_aotpy, _positive, _preflight, _seed
from po4ao.infra.io import check_output_dir, printable, staged_dir

MAX_SERVED_FRAMES = 10**7


def add_parsers(sub: Any) -> None:
    """Add the three commands to the subparsers ``sub``."""
    p = sub.add_parser("serve-bench", help="run the simulated bench in this process behind shared-memory streams, "
                                           "on its own clock, until a controller has driven --frames frames")
    _common(p)
    p.add_argument("--streams", default="po4ao", metavar="PREFIX", help="stream prefix (default: po4ao): "
                   "PREFIX.wfs, PREFIX.applied, PREFIX.state from the bench, PREFIX.dm from the controller")
    p.add_argument("--frames", type=int, default=2000, help="frames to serve after frame 0 (default: 2000)")
    _clock(p)
    p.add_argument("--seed", type=_seed, default=0, help="the turbulence and noise seed")
    p.add_argument("--connect-timeout", type=float, default=120.0, metavar="S",
                   help="how long to wait for a controller before frame 0 (default: 120 s)")
    p.add_argument("--out", default=None, help="bench folder: its loop_model.fits, bench.json, and at the end "
                                               "bench_report.json (default runs/{preset}__bench__{seed}__{time})")
    p.add_argument("--telemetry", default=None, metavar="FILE.fits",
                   help="also write the run as an AOT file (the aot extra): each frame's signals and the command the "
                        "mirror got, the loop's matrices, the atmosphere")

    p = sub.add_parser("control", help="close a served loop through its streams with a controller (no truth "
                                       "crosses: what an RTC has)")
    _common(p)
    p.add_argument("--streams", default="po4ao", metavar="PREFIX", help="the bench's stream prefix (default: po4ao)")
    p.add_argument("--model", required=True, metavar="FILE", help="the loop model (FITS or npz; a served bench "
                                                                   "writes its loop_model.fits)")
    _controller(p)
    p.add_argument("--timeout", type=float, default=5.0, metavar="S",
                   help="the bench counts as lost after S seconds without a frame (default: 5; a bench whose "
                        "process is gone is noticed at once)")
    p.add_argument("--connect-timeout", type=float, default=60.0, metavar="S",
                   help="how long to wait for the bench's streams (default: 60 s)")
    p.add_argument("--frames", type=int, default=None, help="stop after this many frames (default: when the bench "
                                                            "finishes)")
    p.add_argument("--out", default=None, help="report folder (default runs/{preset}__control-{controller}__{seed}"
                                               "__{time})")

    p = sub.add_parser("hil", help="hardware in the loop: serve-bench and control as two processes; loop latency, "
                                   "jitter and missed frames")
    _common(p)
    _controller(p)
    p.add_argument("--frames", type=int, default=1000, help="frames to run (default: 1000)")
    _clock(p)
    p.add_argument("--timeout", type=float, default=3600.0, metavar="S", help="the longest the run may take "
                                                                             "(default: 3600 s)")
    p.add_argument("--telemetry", action="store_true", help="also write the bench's run as an AOT file, "
                                                            "bench/telemetry_aot.fits (the aot extra)")
    p.add_argument("--out", default=None, help="results folder: hil.json, bench/, control/, the two logs (default "
                                               "runs/{preset}__hil-{controller}__{seed}__{time})")


    p = sub.add_parser("pretrain", help="start a PO4AO training from recorded telemetry (an AOT file of the same "
                                        "loop): its dynamics fitted off-policy, the warm-up shortened")
    _common(p)
    p.add_argument("--telemetry", required=True, metavar="FILE.fits", help="the AOT file (po4ao run --telemetry, "
                   "serve-bench --telemetry, or a bench's own, of the same loop)")
    p.add_argument("--warmup-episodes", type=int, default=None, metavar="W",
                   help="the warm-up left to run after the pretraining (default: po4ao.warmup_episodes)")
    p.add_argument("--gain", type=float, default=None,
                   help="the integrator gain (default: the telemetry's integrator gain, else a gain search)")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--out", default=None, help="training folder to continue with `po4ao train --resume` (default "
                                               "runs/{preset}__pretrain__{seed}__{time})")


def _clock(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rate-hz", type=float, default=0.0, metavar="HZ",
                   help="the bench's frame rate; 0 (default): lock-step, each frame waits for its command (as fast "
                        "as both sides can); a command later than its frame boundary misses it and the mirror holds")


def _controller(p: argparse.ArgumentParser) -> None:
    p.add_argument("--controller", choices=("integrator", "po4ao"), default="integrator")
    p.add_argument("--gain", type=float, default=None, help="the integrator's gain (PO4AO's base and fallback), in "
                                                            "(0, 2] (default: loop.gain of the configuration)")
    p.add_argument("--checkpoint", default=None, metavar="DIR",
                   help="po4ao: run this training's deployed policy under its supervisor, without training (default: "
                        "train from scratch beside the loop, in a learner process)")
    p.add_argument("--seed", type=_seed, default=0)


def _target(args: argparse.Namespace, cfg: Any, kind: str) -> Path:
    from po4ao.run.rollout import run_dir

    target = run_dir(args.out, cfg.preset, kind, args.seed)
    check_output_dir(target, error=CLIError)
    _claim(target)
    return target


def _check(args: argparse.Namespace, cfg: Any) -> float:
    from po4ao.rtc.streams import check_prefix

    if getattr(args, "streams", None) is not None:
        check_prefix(args.streams)
    high = 10**7
    _positive("frames", args.frames, MAX_SERVED_FRAMES)
    for name in ("rate_hz", "timeout", "connect_timeout"):
        value = getattr(args, name, None)
        if value is not None and not (0 <= value <= (1e5 if name == "rate_hz" else high) and math.isfinite(value)):
            raise CLIError(f"--{name.replace('_', '-')}: out of range, got {value:g}")
    for name in ("timeout", "connect_timeout"):
        if getattr(args, name, 1) == 0:
            raise CLIError(f"--{name.replace('_', '-')}: must be positive")
    gain = getattr(args, "gain", None)
    gain = cfg.loop.gain if gain is None else gain
    if not 0 < gain <= 2:
        raise CLIError(f"--gain: must be in (0, 2], got {gain:g}")
    checkpoint = getattr(args, "checkpoint", None)
    if checkpoint is not None and args.controller != "po4ao":
        raise CLIError("--checkpoint: only with --controller po4ao")
    return float(gain)


def _say(quiet: bool) -> Callable[[str], None]:
    return (lambda _m: None) if quiet else (lambda m: print(f"po4ao: {printable(m)}", flush=True))


def cmd_serve_bench(args: argparse.Namespace) -> int:
    from po4ao.rtc import ServeSettings
    from po4ao.rtc.session import die_with_parent, serve_bench

    die_with_parent()  # started by `po4ao hil`: not one frame longer than it

    cfg = _load_cfg(args)
    _check(args, cfg)
    try:
        settings = ServeSettings(frames=args.frames, rate_hz=args.rate_hz, seed=args.seed,
                                 connect_timeout_s=args.connect_timeout)
    except ValueError as exc:
        raise CLIError(f"--{str(exc).replace('_s:', ':').replace('_', '-')}") from None
    _preflight(cfg, args.cache_dir)
    target = _target(args, cfg, "bench")
    aot = _aot_file(args.telemetry, made=target) if args.telemetry else None
    made = not target.exists()
    try:
        report = serve_bench(cfg, args.cache_dir, args.streams, settings, target, log=_say(False),
                             progress=not args.quiet, telemetry=aot)
    except BaseException:
        if made:
            shutil.rmtree(target, ignore_errors=True)  # nothing half-written: the folder was this command's
        raise
    _print_timing(report)
    print(f"report: {target}")
    for path, why in report["not_written"].items():  # the run's results stay; only what failed is named
        print(f"po4ao: error: {printable(path)}: not written ({printable(why)}); the rest of {target} is whole",
              file=sys.stderr)
    return 2 if report["not_written"] else 0


def cmd_control(args: argparse.Namespace) -> int:
    from po4ao.rtc.session import BENCH_LOST, die_with_parent, run_control

    die_with_parent()

    cfg = _load_cfg(args)
    _torch_threads(cfg)
    gain = _check(args, cfg)
    model = Path(args.model)
    if not model.is_file():
        raise CLIError(f"--model {model}: no such file")
    target = _target(args, cfg, f"control-{args.controller}")
    with staged_dir(target, error=CLIError) as tmp:
        report = run_control(model, args.streams, args.controller, cfg, gain, args.seed, tmp,
                             Path(args.checkpoint) if args.checkpoint else None, args.timeout, args.connect_timeout,
                             args.frames, log=_say(args.quiet))
    c = report["compute_ms"]
    print(f"{args.controller}: {report['frames_answered']} frames answered, {report['frames_skipped']} skipped"
          + (f"; compute median {c['median']:.3f} ms, p99 {c['p99']:.3f} ms" if c else ""))
    print(f"report: {target}")
    if report["bench_lost"]:
        print(f"po4ao: error: {printable(report['ended'])}", file=sys.stderr)
        return BENCH_LOST
    return 0


def cmd_hil(args: argparse.Namespace) -> int:
    from po4ao.rtc.session import run_hil

    cfg = _load_cfg(args)
    gain = _check(args, cfg)
    _preflight(cfg, args.cache_dir)
    if args.telemetry:
        _need_aotpy()
    common = ["--preset", args.preset, *(["--config", args.config] if args.config else []),
              *[x for o in args.overrides for x in ("--set", o)],
              *(["--cache-dir", args.cache_dir] if args.cache_dir else []), "--quiet"]
    target = _target(args, cfg, f"hil-{args.controller}")

    def said(left: Path) -> None:  # a killed hil's staging folder (its bench and controller died with it)
        print(f"po4ao: removed {printable(left)}, left by an earlier run that was killed before it finished",
              file=sys.stderr)

    with staged_dir(target, error=CLIError, on_stale=said) as tmp:
        report = run_hil(common, args.controller, args.frames, args.rate_hz, args.seed, gain, tmp,
                         Path(args.checkpoint).resolve() if args.checkpoint else None, args.timeout,
                         log=_say(args.quiet), telemetry=args.telemetry)
    _print_timing(report)
    c = report["controller_compute_ms"]
    if c:
        print(f"controller compute: median {c['median']:.3f} ms, p99 {c['p99']:.3f} ms; frames it skipped: "
              f"{report['frames_skipped_by_controller']}")
    print(f"report: {target}")
    return 0


def cmd_pretrain(args: argparse.Namespace) -> int:
    from po4ao.experiments.pretrain import TelemetryMismatch, pretrain_command
    from po4ao.run.telemetry import TelemetryError

    cfg = _load_cfg(args)
    source = Path(args.telemetry)
    if not source.is_file():
        raise CLIError(f"--telemetry {source}: no such file")
    _need_aotpy()
    if args.warmup_episodes is not None and not 0 <= args.warmup_episodes <= 10**4:
        raise CLIError(f"--warmup-episodes: must be in [0, 10000], got {args.warmup_episodes}")
    if args.gain is not None and not (math.isfinite(args.gain) and 0 < args.gain <= 2):
        raise CLIError(f"--gain: must be in (0, 2], got {args.gain:g}")
    _preflight(cfg, args.cache_dir)
    target = _target(args, cfg, "pretrain")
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


def _print_timing(r: dict[str, Any]) -> None:
    lat = r["latency_ms"]
    if lat["median"] is not None:
        print(f"loop latency: median {lat['median']:.3f} ms, p99 {lat['p99']:.3f} ms, worst {lat['worst']:.3f} ms "
              f"({r['clock']}, {r['achieved_rate_hz']:.1f} frames/s achieved)")
    per = r["jitter"]["period_ms"]
    if per["median"] is not None:
        print(f"frame period: median {per['median']:.3f} ms, std {r['jitter']['period_std_ms']:.3f} ms, worst "
              f"{per['worst']:.3f} ms; missed frames {r['missed_frames']} ({100 * r['missed_fraction']:.2f} %), "
              f"bench overruns {r['overruns']}")
    for e in r["events"]:
        print(f"  frame {e['frame']}: {e['event']}")
    if r.get("residual_rms_nm") is not None:
        print(f"true residual (reports only): {r['residual_rms_nm']:.1f} nm RMS over the run, "
              f"{r['residual_rms_nm_last_quarter']:.1f} nm over its last quarter")


def _torch_threads(cfg: Any) -> None:
    """A controller process runs batch-1 steps: one torch thread unless the configuration names more."""
    import torch

    torch.set_num_threads(cfg.threads.training or 1)


COMMANDS = {"serve-bench": cmd_serve_bench, "control": cmd_control, "hil": cmd_hil, "pretrain": cmd_pretrain}
