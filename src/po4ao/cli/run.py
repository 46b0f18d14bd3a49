"""``po4ao run``: its arguments (:func:`add_parser`) and what it does (:func:`run`)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from po4ao.cli.common import (
    CLIError,
    add_common,
    aot_file,
    check_positive,
    claim_output,
    load_cfg,
    preflight,
    seed_arg,
    write_summary,
)
from po4ao.experiments.registry import runnable
from po4ao.infra.io import (
    atomic_write_text,
    check_output_dir,
    save_npz,
    staged_dir,
)


def add_parser(sub: Any) -> None:
    p = sub.add_parser("run", help="run one classical controller on the bench")
    add_common(p)
    p.add_argument("--controller", choices=runnable(), default="integrator")
    p.add_argument("--gain", default="auto", help="integrator gain in [0.001, 2], or 'auto' for the gain search "
                                                 "(default)")
    p.add_argument("--frames", type=int, default=2000, help="frames to run, 1 to 1e8 (default: 2000)")
    p.add_argument("--seed", type=seed_arg, default=0)
    p.add_argument("--out", default=None, help="run folder (default runs/{preset}__{controller}__{seed}__{time})")
    p.add_argument("--telemetry", default=None, metavar="FILE.fits",
                   help="also write the run's telemetry (signals, commands, the loop's matrices, the atmosphere) to "
                        "FILE as an AOT file (the aot extra)")


def _telemetry_target(text: str | None, controller: str) -> Path | None:
    """``run --telemetry FILE``: a controller that sends commands, and the file (:func:`aot_file`)."""
    if text is None:
        return None
    if controller == "ideal":
        raise CLIError("--telemetry: the reference moves the bench by itself (no command is sent); record another "
                       "controller")
    return aot_file(text)


def _recording(loop: Any, aot: Path | None) -> Any:
    """A recorder around ``loop`` to drive instead of it when telemetry is asked for (None otherwise)."""
    from contextlib import nullcontext

    from po4ao.run.recording import recording

    return recording(loop) if aot is not None else nullcontext()


def run(args: argparse.Namespace) -> int:
    from po4ao.config import dump_config
    from po4ao.control.controllers import DivergedLaw
    from po4ao.experiments.registry import CONTROLLERS, Setup, build
    from po4ao.experiments.report import run_figures
    from po4ao.run.rollout import bench_facts, run_controller, run_dir
    from po4ao.sim import make_loop
    from po4ao.tuning import gain_search

    check_positive("frames", args.frames)
    cfg = load_cfg(args)
    gain: float | None = None
    if args.gain != "auto":
        try:
            gain = float(args.gain)
        except ValueError:
            raise CLIError(f"--gain: expected a number or 'auto', got {args.gain!r:.40}") from None
        from po4ao.config.schema import MIN_GAIN

        if not MIN_GAIN <= gain <= 2:  # as loop.gain
            raise CLIError(f"--gain: must be in [{MIN_GAIN:g}, 2], got {gain:g}")
    preflight(cfg, args.cache_dir)
    aot = _telemetry_target(args.telemetry, args.controller)
    target = run_dir(args.out, cfg.preset, args.controller, args.seed)
    check_output_dir(target, error=CLIError)
    claim_output(target)
    with staged_dir(target, error=CLIError) as tmp:
        loop = make_loop(cfg, args.cache_dir)
        scores, details = None, None
        if CONTROLLERS[args.controller].needs_gain:
            if gain is None:
                search = gain_search(loop, cfg.eval.gain_candidates, cfg.eval.gain_search_frames, seed=args.seed,
                                     progress=not args.quiet)
                gain, scores, details = search.gain, {str(k): v for k, v in search.scores.items()}, search.describe()
        else:
            gain = None
        setup = Setup(gain if gain is not None else cfg.loop.gain, loop, cfg, args.seed, not args.quiet)
        controller = build(args.controller, setup)  # the tuned ones record and fit on this seed first
        try:
            with _recording(loop, aot) as rec:
                tel, summ = run_controller(rec if rec is not None else loop, controller, args.frames, args.seed, cfg.eval.frames,
                                           progress=not args.quiet)
        except DivergedLaw as exc:
            raise CLIError(f"{args.controller} diverged: {exc}; nothing was written") from None
        summary = {"controller": args.controller, "preset": cfg.preset, "frames": args.frames, "seed": args.seed,
                   "gain": gain, "gain_search": scores, **({"gain_search_details": details} if details else {}),
                   **({"tuning": setup.tuning} if setup.tuning else {}),
                   **summ, **bench_facts(loop)}
        atomic_write_text(tmp / "config.yaml", dump_config(cfg))
        save_npz(tmp / "telemetry.npz", tel.arrays(""))
        write_summary(tmp / "summary.json", summary)
        run_figures(tmp)
        if aot is not None:
            from po4ao.run.aot import write_aot

            write_aot(rec.telemetry(args.controller, gain if args.controller == "integrator" else None), aot)
    print(f"{args.controller} on {cfg.preset}: residual {summary['residual_rms_nm']:.1f} nm RMS, "
          f"Strehl {summary['strehl']:.3f} at {cfg.science.wavelength_m * 1e6:.2f} um"
          + (f", gain {gain:.2f}" if gain is not None else ""))
    print(f"report: {target}" + (f"; telemetry: {aot}" if aot is not None else ""))
    return 0
