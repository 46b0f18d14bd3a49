"""``po4ao experiment``: its arguments (:func:`add_parser`) and what it does (:func:`run`)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from po4ao.cli.common import (
    MAX_WORKERS,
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
from po4ao.experiments.sweep import ENGINES, Engine, EngineError
from po4ao.infra.io import (
    check_output_dir,
)


def add_parser(sub: Any) -> None:
    p = sub.add_parser("experiment", help="run an experiment (a grid of trainings); --list to see them")
    add_common(p)
    p.add_argument("name", nargs="?", default=None, help="experiment name (see --list)")
    p.add_argument("--list", action="store_true", help="list the experiments")
    p.set_defaults(preset=None)  # each experiment has its own default preset (see --list)
    p.add_argument("--seeds", type=seed_arg, nargs="+", default=[0, 1],
                   help="1 to 64 distinct seeds in [0, 2^31), one training per condition each (default: 0 1)")
    p.add_argument("--frames", type=int, default=None,
                   help="training frames per run including warm-up, at most 1e8 (default: warm-up + 5 episodes; "
                        "elt-scale: + 2; geometry: + 20)")
    p.add_argument("--conditions", default=None, metavar="A,B,...",
                   help="comma-separated subset of the grid, each name once, none empty (default: all)")
    p.add_argument("--workers", type=int, default=1, help="runs in parallel (one process each), 1 to 64")
    p.add_argument("--engine", choices=ENGINES, default="processes",
                   help="where the runs go: worker processes here, or Ray tasks (needs the ray extra)")
    p.add_argument("--address", default=None, help="join this Ray cluster ('auto' or host:port; implies "
                                                   "--engine ray) instead of starting a local instance; refused if "
                                                   "it does not answer within 10 s")
    p.add_argument("--out", default=None, help="results folder (default runs/{preset}__{experiment}); re-running "
                                               "skips the runs already done there")


def run(args: argparse.Namespace) -> int:
    from po4ao.experiments.catalog import (
        DEFAULT_PRESETS,
        EXPERIMENTS,
        GRIDS,
        POLICY_EPISODES,
        PROTOCOL_OVERRIDES,
        run_experiment,
    )

    if args.list or args.name is None:
        for name, desc in EXPERIMENTS.items():
            print(f"{name:12s} {desc} [default preset: {DEFAULT_PRESETS[name]}]")
        return 0
    if args.name not in EXPERIMENTS:
        raise CLIError(f"experiment: unknown {args.name!r}; choose one of {', '.join(EXPERIMENTS)}")
    check_positive("frames", args.frames)
    check_positive("workers", args.workers, MAX_WORKERS)
    seeds = check_seeds(args.seeds)
    if args.name not in GRIDS:
        for flag, given in (("--conditions", args.conditions is not None), ("--workers", args.workers != 1),
                            ("--engine", args.engine != "processes"), ("--address", args.address is not None)):
            if given:
                raise CLIError(f"{flag}: {args.name} runs one protocol per seed, in sequence; only "
                               f"{', '.join(GRIDS)} take it")
    engine = "ray" if args.address is not None else args.engine
    if args.name in GRIDS:
        try:  # a missing Ray or a wrong flag is said before any work
            Engine(engine, args.workers, args.address)
        except EngineError as exc:
            raise CLIError(str(exc)) from None
    if args.preset is None:
        args.preset = DEFAULT_PRESETS[args.name]
    cfg = load_cfg(args, PROTOCOL_OVERRIDES.get(args.name, ()))
    only = None
    if args.conditions is not None:  # checked here, before any folder is made
        from po4ao.experiments.catalog import grid_conditions
        from po4ao.experiments.grid import parse_names, select

        only = parse_names(args.conditions)
        select(grid_conditions(args.name, args.preset, args.config, tuple(args.overrides)), only)
    episodes = episodes_for(args.frames, cfg.po4ao.warmup_episodes + POLICY_EPISODES.get(args.name, 5),
                         cfg.po4ao.episode_frames)
    preflight(cfg, args.cache_dir, episodes * cfg.po4ao.episode_frames)
    out = Path(args.out) if args.out is not None else Path("runs") / f"{cfg.preset}__{args.name}"
    check_output_dir(out, allow_existing=True, error=CLIError)  # a re-run completes the grid already there
    claim_output(out)
    check_writable(out)
    run_experiment(args.name, args.preset, seeds, episodes, out, workers=args.workers, only=only,
                   base_overrides=tuple(args.overrides), cache_dir=args.cache_dir, progress=not args.quiet,
                   config_file=args.config, engine=engine, address=args.address)
    print(f"report: {out / 'report.md'}")
    return 0
