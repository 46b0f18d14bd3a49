"""``po4ao train``: its arguments (:func:`add_parser`) and what it does (:func:`run`)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from po4ao.cli.common import (
    CLIError,
    add_common,
    check_devices,
    check_positive,
    check_writable,
    claim_output,
    episodes_for,
    preflight,
    print_summary,
    seed_arg,
)
from po4ao.infra.io import (
    check_output_dir,
    probe_writable,
    remove_stale,
)


def add_parser(sub: Any) -> None:
    p = sub.add_parser("train", help="train PO4AO and compare it with the well-tuned integrator")
    add_common(p)
    p.add_argument("--frames", type=int, default=None,
                   help="training frames including warm-up, at most 1e8 (default: 10 episodes after warm-up)")
    p.add_argument("--seed", type=seed_arg, default=0)
    p.add_argument("--out", default=None)
    p.add_argument("--resume", default=None, metavar="DIR", help="continue the training saved in DIR")
    p.add_argument("--empty-data-set", action="store_true",
                   help="with --resume: go on although the checkpoint's data set (data/) is missing, starting "
                        "the data set empty (refused otherwise)")
    p.add_argument("--no-eval", action="store_true", help="skip the final evaluation")
    p.add_argument("--concurrent", action="store_true",
                   help="train in a learner process beside the loop (runtime.concurrent): the bench never pauses, the "
                        "learner's time is charged in frames at loop.frame_rate_hz")
    p.add_argument("--time-scale", type=float, default=None, metavar="S",
                   help="with --concurrent: the simulated clock runs S times slower (runtime.time_scale; default 1)")
    p.add_argument("--device", default=None, help="where the networks train: auto, cpu, cuda, cuda:N (runtime.device)")
    p.add_argument("--tensorboard", default=None, metavar="DIR",
                   help="write each episode's scalars for TensorBoard to DIR (the tensorboard extra)")


def _train_overrides(args: argparse.Namespace) -> list[str]:
    """``train``'s own flags as ``--set`` overrides (after the user's, so the flags win)."""
    extra = []
    if args.concurrent:
        extra.append("runtime.concurrent=true")
    if args.time_scale is not None:
        if not args.concurrent:
            raise CLIError("--time-scale: only with --concurrent (a paused training charges no time)")
        extra.append(f"runtime.time_scale={args.time_scale!r}")
    if args.device is not None:
        extra.append(f"runtime.device={args.device}")
    return list(args.overrides or []) + extra


def _tensorboard_dir(text: str | None) -> Path | None:
    """``--tensorboard DIR``: the extra installed and DIR a folder that can be made (checked before any work)."""
    if text is None:
        return None
    from po4ao.experiments.tensorboard import EXTRA

    folder = Path(text)
    if not text.strip():
        raise CLIError("--tensorboard: name a folder")
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        raise CLIError(f"--tensorboard {folder}: needs the tensorboard package ({EXTRA})") from None
    for p in (folder, *folder.parents):
        if p.exists() and not p.is_dir():
            raise CLIError(f"--tensorboard {folder}: {p} is not a folder")
    probe_writable(folder, "--tensorboard", CLIError)  # refused now, not after the first episode
    return folder


def run(args: argparse.Namespace) -> int:
    from po4ao.config import load_config
    from po4ao.control.po4ao.checkpoint import check_dataset, read_training
    from po4ao.experiments.train import run_training
    from po4ao.infra.threads import apply_threads
    from po4ao.run.rollout import run_dir

    check_positive("frames", args.frames)
    if args.empty_data_set and not args.resume:
        raise CLIError("--empty-data-set: only with --resume (a new training's data set starts empty)")
    args.overrides = _train_overrides(args)
    progress = not args.quiet
    saved = None
    if args.resume:
        from po4ao.config import CHANGEABLE_ON_CHECKPOINT, TRAINING_RATES, changed_config

        saved = read_training(args.resume)
        check_dataset(saved, empty=args.empty_data_set)
        # training goes on under other turbulence, noise or rates if asked (the paper's data mismatch);
        # the geometry and the networks are the checkpoint's
        cfg = changed_config(saved.cfg, args.config, args.overrides, CHANGEABLE_ON_CHECKPOINT + TRAINING_RATES)
        saved.cfg = cfg
        out = Path(args.out) if args.out else Path(args.resume)
        if out.name == "checkpoint":
            out = out.parent
    else:
        cfg = load_config(args.preset, args.config, args.overrides)
        out = run_dir(args.out, cfg.preset, "po4ao", args.seed)
    check_output_dir(out, allow_existing=True, error=CLIError)  # after it, `out` is a folder or absent
    if saved is None and out.is_dir():
        remove_stale(out / "checkpoint")  # a run killed before its first checkpoint left only these
        if any(out.iterdir()):
            raise CLIError(f"--out {out}: exists and is not empty; choose another folder or use --resume")
    apply_threads(cfg.threads)
    check_devices(cfg)
    board = _tensorboard_dir(args.tensorboard)
    pc = cfg.po4ao
    episodes = episodes_for(args.frames, 10 if args.resume else pc.warmup_episodes + 10, pc.episode_frames)
    preflight(cfg, args.cache_dir, (episodes + (saved.meta["episodes_done"] if saved else 0)) * pc.episode_frames)
    claim_output(out)
    check_writable(out)
    summary = run_training(cfg, args.seed, episodes, out, args.cache_dir, progress, saved, not args.no_eval,
                           tensorboard=board)
    print_summary(summary)
    print(f"report: {out}")
    return 0
