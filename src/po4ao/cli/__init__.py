"""Command line: ``po4ao presets | calibrate | run | train | evaluate | export | experiment | compare``, and the
real-time path ``serve-bench | control | hil`` (:mod:`po4ao.cli.rtc`).

Bad input (config values, files, checkpoints) prints one line naming the field or file and exits 2.
Run folders are written to a temporary sibling and renamed into place at the end, so an interrupted
or failed command leaves nothing half-written. A write the machine refuses (a full disk) is one line naming the
file. An output (``--out``) is claimed by one command at a time: a second one is refused while the first runs.
"""

from __future__ import annotations

import argparse
import errno
import sys
import warnings
from pathlib import Path
from typing import Any

from po4ao.cli.common import (
    _CLAIMS,
    MAX_WORKERS,
    CLIError,
    _aot_file,
    _claim,
    _common,
    _episodes,
    _load_cfg,
    _Parser,
    _positive,
    _preflight,
    _seed,
    _seeds,
    _writable,
    _write_summary,
)
from po4ao.cli.rtc import COMMANDS as RTC_COMMANDS
from po4ao.cli.rtc import add_parsers as add_rtc_parsers
from po4ao.experiments.registry import DEFAULT_COMPARISON, runnable
from po4ao.experiments.sweep import ENGINES, Engine, EngineError
from po4ao.infra.io import (
    atomic_write_text,
    check_output_dir,
    printable,
    probe_writable,
    remove_stale,
    save_npz,
    staged_dir,
)


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="po4ao", description="Policy Optimization for Adaptive Optics")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_Parser)
    sub.add_parser("presets", help="list the built-in presets")

    p = sub.add_parser("calibrate", help="build (or check) the cached calibration of a bench")
    _common(p)

    p = sub.add_parser("run", help="run one classical controller on the bench")
    _common(p)
    p.add_argument("--controller", choices=runnable(), default="integrator")
    p.add_argument("--gain", default="auto", help="integrator gain in [0.001, 2], or 'auto' for the gain search "
                                                 "(default)")
    p.add_argument("--frames", type=int, default=2000, help="frames to run, 1 to 1e8 (default: 2000)")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--out", default=None, help="run folder (default runs/{preset}__{controller}__{seed}__{time})")
    p.add_argument("--telemetry", default=None, metavar="FILE.fits",
                   help="also write the run's telemetry (signals, commands, the loop's matrices, the atmosphere) to "
                        "FILE as an AOT file (the aot extra)")

    p = sub.add_parser("train", help="train PO4AO and compare it with the well-tuned integrator")
    _common(p)
    p.add_argument("--frames", type=int, default=None,
                   help="training frames including warm-up, at most 1e8 (default: 10 episodes after warm-up)")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--out", default=None)
    p.add_argument("--resume", default=None, metavar="DIR", help="continue the training saved in DIR")
    p.add_argument("--empty-data-set", action="store_true",
                   help="with --resume: go on although the checkpoint's data set (buffer.npz) is missing, starting "
                        "the data set empty (refused otherwise)")
    p.add_argument("--no-eval", action="store_true", help="skip the final evaluation")
    p.add_argument("--concurrent", action="store_true",
                   help="train in a learner process beside the loop (po4ao.concurrent): the bench never pauses, the "
                        "learner's time is charged in frames at loop.frame_rate_hz")
    p.add_argument("--time-scale", type=float, default=None, metavar="S",
                   help="with --concurrent: the simulated clock runs S times slower (po4ao.time_scale; default 1)")
    p.add_argument("--device", default=None, help="where the networks train: auto, cpu, cuda, cuda:N (po4ao.device)")
    p.add_argument("--tensorboard", default=None, metavar="DIR",
                   help="write each episode's scalars for TensorBoard to DIR (the tensorboard extra)")

    p = sub.add_parser("experiment", help="run an experiment (a grid of trainings); --list to see them")
    _common(p)
    p.add_argument("name", nargs="?", default=None, help="experiment name (see --list)")
    p.add_argument("--list", action="store_true", help="list the experiments")
    p.set_defaults(preset=None)  # each experiment has its own default preset (see --list)
    p.add_argument("--seeds", type=_seed, nargs="+", default=[0, 1],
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

    p = sub.add_parser("compare", help="every controller on the same turbulence and noise per seed, in one table")
    _common(p)
    p.add_argument("--controllers", default=",".join(DEFAULT_COMPARISON),
                   help=f"comma-separated, each once, from {', '.join(runnable() + ('po4ao', 'reference'))} "
                        f"(default: {','.join(DEFAULT_COMPARISON)})")
    p.add_argument("--seeds", type=_seed, nargs="+", default=[0, 1, 2],
                   help="1 to 64 distinct seeds in [0, 2^31) (default: 0 1 2)")
    p.add_argument("--frames", type=int, default=None,
                   help="PO4AO's training frames including warm-up, at most 1e8 (default: warm-up + 10 episodes, as "
                        "`train`)")
    p.add_argument("--out", default=None, help="results folder (default runs/{preset}__compare); re-running skips "
                                               "the seeds already done there")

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

    p = sub.add_parser("export", help="write a checkpoint's deployed policy as one real-time step (ONNX, "
                                      "TorchScript or a numpy step file) and its JSON sidecar")
    p.add_argument("--checkpoint", required=True, metavar="DIR", help="run folder or its checkpoint/ folder")
    p.add_argument("--format", required=True, choices=("onnx", "torchscript", "npz"),
                   help="onnx (needs the onnx extra), torchscript, or npz (po4ao.rtc.runtime.NumpyStep: numpy only, the "
                        "fastest on a CPU)")
    p.add_argument("--out", required=True, metavar="PATH", help="the file to write; the sidecar is PATH.json")
    p.add_argument("--model", default=None, metavar="LOOPMODEL_FILE",
                   help="the loop model (FITS or npz) to run on (default: the checkpoint's simulated bench)")
    p.add_argument("--input", choices=("signals", "observation"), default="signals",
                   help="what the step takes: sensor signals (it reconstructs) or the observation o_t = R s_t")
    p.add_argument("--cache-dir", default=None)

    add_rtc_parsers(sub)
    return ap


def cmd_presets(args: argparse.Namespace) -> int:
    from po4ao.config import list_presets

    for name, desc in list_presets().items():
        print(f"{name:8s} {desc}")
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    from po4ao.sim.calibration import cache_path, get_calibration
    from po4ao.sim.optics import Bench

    cfg = _load_cfg(args)
    _preflight(cfg, args.cache_dir)
    bench = Bench(cfg, with_science=False)
    cal = get_calibration(cfg, bench, args.cache_dir, progress=not args.quiet)
    print(f"{cfg.preset}: {cal.n_actuators} active actuators, {cal.kl_modes.shape[1]} KL modes, "
          f"{cal.n_controlled} controlled, {cal.reconstructor.shape[1]} sensor signals")
    print(f"calibration: {cache_path(cfg, args.cache_dir)}")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from po4ao.config import dump_config
    from po4ao.control.controllers import DivergedLaw
    from po4ao.experiments.registry import CONTROLLERS, Setup, build
    from po4ao.experiments.report import run_figures
    from po4ao.run.rollout import bench_facts, run_controller, run_dir
    from po4ao.sim import make_loop
    from po4ao.tuning import gain_search

    _positive("frames", args.frames)
    cfg = _load_cfg(args)
    gain: float | None = None
    if args.gain != "auto":
        try:
            gain = float(args.gain)
        except ValueError:
            raise CLIError(f"--gain: expected a number or 'auto', got {args.gain!r:.40}") from None
        from po4ao.config.schema import MIN_GAIN

        if not MIN_GAIN <= gain <= 2:  # as loop.gain
            raise CLIError(f"--gain: must be in [{MIN_GAIN:g}, 2], got {gain:g}")
    _preflight(cfg, args.cache_dir)
    aot = _telemetry_target(args.telemetry, args.controller)
    target = run_dir(args.out, cfg.preset, args.controller, args.seed)
    check_output_dir(target, error=CLIError)
    _claim(target)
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
        _write_summary(tmp / "summary.json", summary)
        run_figures(tmp)
        if aot is not None:
            from po4ao.run.telemetry import write_aot

            write_aot(rec.telemetry(args.controller, gain if args.controller == "integrator" else None), aot)
    print(f"{args.controller} on {cfg.preset}: residual {summary['residual_rms_nm']:.1f} nm RMS, "
          f"Strehl {summary['strehl']:.3f} at {cfg.science.wavelength_m * 1e6:.2f} um"
          + (f", gain {gain:.2f}" if gain is not None else ""))
    print(f"report: {target}" + (f"; telemetry: {aot}" if aot is not None else ""))
    return 0


def _telemetry_target(text: str | None, controller: str) -> Path | None:
    """``run --telemetry FILE``: a controller that sends commands, and the file (:func:`_aot_file`)."""
    if text is None:
        return None
    if controller == "ideal":
        raise CLIError("--telemetry: the reference moves the bench by itself (no command is sent); record another "
                       "controller")
    return _aot_file(text)


def _recording(loop: Any, aot: Path | None) -> Any:
    """A recorder around ``loop`` to drive instead of it when telemetry is asked for (None otherwise)."""
    from contextlib import nullcontext

    from po4ao.run.recording import recording

    return recording(loop) if aot is not None else nullcontext()


def _check_devices(cfg: Any) -> None:
    """Refuse, before any work, a training or inference device this machine lacks (one line naming the field)."""
    from po4ao.infra.devices import inference_device, resolve_device

    inference_device(cfg.po4ao.inference_device, resolve_device(cfg.po4ao.device))


def _train_overrides(args: argparse.Namespace) -> list[str]:
    """``train``'s own flags as ``--set`` overrides (after the user's, so the flags win)."""
    extra = []
    if args.concurrent:
        extra.append("po4ao.concurrent=true")
    if args.time_scale is not None:
        if not args.concurrent:
            raise CLIError("--time-scale: only with --concurrent (a paused training charges no time)")
        extra.append(f"po4ao.time_scale={args.time_scale!r}")
    if args.device is not None:
        extra.append(f"po4ao.device={args.device}")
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


def cmd_train(args: argparse.Namespace) -> int:
    from po4ao.config import load_config
    from po4ao.control.po4ao.checkpoint import check_dataset, read_training
    from po4ao.experiments.train import run_training
    from po4ao.infra.threads import apply_threads
    from po4ao.run.rollout import run_dir

    _positive("frames", args.frames)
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
    _check_devices(cfg)
    board = _tensorboard_dir(args.tensorboard)
    pc = cfg.po4ao
    episodes = _episodes(args.frames, 10 if args.resume else pc.warmup_episodes + 10, pc.episode_frames)
    _preflight(cfg, args.cache_dir, (episodes + (saved.meta["episodes_done"] if saved else 0)) * pc.episode_frames)
    _claim(out)
    _writable(out)
    summary = run_training(cfg, args.seed, episodes, out, args.cache_dir, progress, saved, not args.no_eval,
                           tensorboard=board)
    _print_summary(summary)
    print(f"report: {out}")
    return 0


def _print_summary(s: dict) -> None:
    print(f"PO4AO on {s['preset']}: {s['episodes']} episodes ({s['frames']} frames), integrator gain {s['gain']:.2f}, "
          f"{s['train_seconds_per_episode']:.2f} s training per episode"
          + (f", concurrent (time scale {s['time_scale']:g})" if s.get("training_mode") == "concurrent" else ""))
    if "reward_ratio" in s:
        cg = s["contrast_gain"]
        print(f"  residual RMS: integrator {s['residual_rms_nm_integrator']:.1f} nm, PO4AO {s['residual_rms_nm']:.1f} nm,"
              f" reference {s['residual_rms_nm_ideal']:.1f} nm")
        print(f"  Strehl: integrator {s['strehl_integrator']:.4f}, PO4AO {s['strehl_po4ao']:.4f}, "
              f"reference {s['strehl_ideal']:.4f}")
        print(f"  reward ratio (integrator/PO4AO residual power) {s['reward_ratio']:.2f}; contrast gain "
              + ", ".join(f"{k}: {'n/a' if v is None else format(v, '.2f')}" for k, v in cg.items()))
        band = s.get("contrast_gain_range")
        if band and band["min"] is not None:
            print(f"  per-annulus contrast gain {band['min']:.1f}-{band['max']:.1f}x over "
                  f"{band['from_lambda_over_d']:g}-{band['to_lambda_over_d']:g} lambda/D")
    sv = s["supervisor"]
    print(f"  supervisor: {sv['trips']} trips, {sv['fallback_frames_after_warmup']} frames on the integrator after "
          f"warm-up, {sv.get('mirror_restores', 0)} mirror restores, {sv.get('recoveries', 0)} lost loops recovered "
          f"({sv.get('recaptures', 0)} with modulation), {sv.get('frames_lost_after_handover', 0)} frames lost after "
          f"the hand-over, {sv['rollbacks']} rollbacks; worst episode after warm-up "
          f"{'n/a' if s['worst_episode_rms_ratio'] is None else format(s['worst_episode_rms_ratio'], '.2f')}x "
          f"the integrator's residual")
    print(f"  first episode beating the integrator: "
          f"{'none' if s['frames_to_beat_integrator'] is None else str(s['frames_to_beat_integrator']) + ' frames'}")


def cmd_evaluate(args: argparse.Namespace) -> int:
    from po4ao.config import changed_config
    from po4ao.control.po4ao.checkpoint import read_training, resume_state
    from po4ao.experiments.summary import build_summary, write_outputs
    from po4ao.experiments.train import conditions_changed, final_evaluation, integrator_level
    from po4ao.infra.threads import apply_threads
    from po4ao.sim import make_loop

    _positive("frames", args.frames)
    saved = read_training(args.checkpoint)
    trained = saved.cfg
    cfg = saved.cfg = changed_config(saved.cfg, args.config, args.overrides)  # e.g. other winds
    apply_threads(cfg.threads)
    _check_devices(cfg)
    _preflight(cfg, args.cache_dir)
    src = Path(args.checkpoint)
    if src.name == "checkpoint":
        src = src.parent
    target = Path(args.out) if args.out else src / "evaluation"
    check_output_dir(target, allow_existing=args.out is None, error=CLIError)
    _claim(target)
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
    _print_summary(summary)
    print(f"report: {target}")
    return 0


def _export_target(text: str) -> Path:
    """``--out`` of an export: a file in an existing, writable folder (checked before any work)."""
    import tempfile

    out = Path(text)
    if not text.strip() or out.name in ("", ".", ".."):
        raise CLIError(f"--out {text!r}: name the file to write")
    if out.is_dir():
        raise CLIError(f"--out {out}: is a folder; name the file to write")
    folder = out.parent
    for p in (folder, *folder.parents):
        if p.exists() and not p.is_dir():
            raise CLIError(f"--out {out}: {p} is not a folder")
    if not folder.is_dir():
        raise CLIError(f"--out {out}: the folder {folder} does not exist")
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        raise CLIError(f"--out {out}: cannot be written ({exc.strerror or exc})") from None
    return out


def cmd_export(args: argparse.Namespace) -> int:
    from po4ao.control.po4ao.checkpoint import read_training
    from po4ao.loop import LoopModel, LoopModelError
    from po4ao.rtc.export import ExportError, check_format, export_checkpoint

    try:
        check_format(args.format)
        out = _export_target(args.out)
        model = None
        if args.model is not None:
            try:
                model = LoopModel.load(args.model)
            except LoopModelError as exc:
                raise CLIError(f"--model {exc}") from None
        saved = read_training(args.checkpoint)
        if model is None:
            _preflight(saved.cfg, args.cache_dir)
        _claim(out)  # the file and its sidecar are one pair: no second export may interleave its own
        result = export_checkpoint(saved, out, args.format, model, args.cache_dir, args.input)
    except ExportError as exc:
        raise CLIError(str(exc)) from None
    print(f"policy version {result.version} exported to {result.path} ({args.format}, input {args.input}, "
          f"{result.bytes} bytes, {result.seconds:.2f} s)")
    print(f"sidecar: {result.sidecar}")
    return 0


def cmd_experiment(args: argparse.Namespace) -> int:
    from po4ao.experiments import (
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
    _positive("frames", args.frames)
    _positive("workers", args.workers, MAX_WORKERS)
    seeds = _seeds(args.seeds)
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
    cfg = _load_cfg(args, PROTOCOL_OVERRIDES.get(args.name, ()))
    only = None
    if args.conditions is not None:  # checked here, before any folder is made
        from po4ao.experiments import grid_conditions
        from po4ao.experiments.grid import parse_names, select

        only = parse_names(args.conditions)
        select(grid_conditions(args.name, args.preset, args.config, tuple(args.overrides)), only)
    episodes = _episodes(args.frames, cfg.po4ao.warmup_episodes + POLICY_EPISODES.get(args.name, 5),
                         cfg.po4ao.episode_frames)
    _preflight(cfg, args.cache_dir, episodes * cfg.po4ao.episode_frames)
    out = Path(args.out) if args.out is not None else Path("runs") / f"{cfg.preset}__{args.name}"
    check_output_dir(out, allow_existing=True, error=CLIError)  # a re-run completes the grid already there
    _claim(out)
    _writable(out)
    run_experiment(args.name, args.preset, seeds, episodes, out, workers=args.workers, only=only,
                   base_overrides=tuple(args.overrides), cache_dir=args.cache_dir, progress=not args.quiet,
                   config_file=args.config, engine=engine, address=args.address)
    print(f"report: {out / 'report.md'}")
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from po4ao.experiments.compare import parse_controllers, run_compare

    try:
        controllers = parse_controllers(args.controllers)
    except ValueError as exc:
        raise CLIError(f"--controllers: {exc}") from None
    _seeds(args.seeds)
    _positive("frames", args.frames)
    cfg = _load_cfg(args)
    pc = cfg.po4ao
    episodes = _episodes(args.frames, pc.warmup_episodes + 10, pc.episode_frames)
    if "po4ao" in controllers and episodes <= pc.warmup_episodes:
        raise CLIError(f"--frames: PO4AO needs more than its warm-up ({pc.warmup_episodes * pc.episode_frames} "
                       "frames) to be compared")
    _preflight(cfg, args.cache_dir, episodes * pc.episode_frames)
    out = Path(args.out) if args.out is not None else Path("runs") / f"{cfg.preset}__compare"
    check_output_dir(out, allow_existing=True, error=CLIError)
    _claim(out)
    _writable(out)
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


COMMANDS = {"presets": cmd_presets, "calibrate": cmd_calibrate, "run": cmd_run, "train": cmd_train,
            "evaluate": cmd_evaluate, "export": cmd_export, "compare": cmd_compare,
            "experiment": cmd_experiment, **RTC_COMMANDS}


def main(argv: list[str] | None = None) -> int:
    from po4ao.errors import UserError

    args = build_parser().parse_args(argv)
    previous = _terminate_cleanly()
    show = warnings.formatwarning
    warnings.formatwarning = _one_line_warning
    try:
        return COMMANDS[args.command](args)
    except UserError as exc:  # every error a user can cause: one line, status 2
        print(f"po4ao: error: {printable(exc)}", file=sys.stderr)  # text from files too: escaped
        return 2
    except OSError as exc:
        if exc.errno not in MACHINE_FAULTS:
            raise
        print(f"po4ao: error: {printable(exc.filename or 'a file')}: {exc.strerror}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("po4ao: interrupted", file=sys.stderr)
        return 130
    except Terminated:
        print("po4ao: terminated", file=sys.stderr)
        return 143
    finally:
        _CLAIMS.close()
        warnings.formatwarning = show
        if previous is not None:
            import signal

            signal.signal(signal.SIGTERM, previous)


MACHINE_FAULTS = (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EIO, errno.EFBIG)
"""What the machine refuses (a full disk, a quota, a read-only or forbidden folder): one line, as a user error."""


def _one_line_warning(message, category, filename, lineno, line=None) -> str:  # type: ignore[no-untyped-def]
    return f"po4ao: warning: {printable(message)}\n"


class Terminated(BaseException):
    """SIGTERM, raised in the main thread so that every staged folder and temporary file is cleaned up."""


def _terminate_cleanly():  # type: ignore[no-untyped-def]
    """Turn SIGTERM into :class:`Terminated`; returns the previous handler (None off the main thread)."""
    import signal
    import threading

    def handler(signum: int, frame: object) -> None:
        raise Terminated()

    if threading.current_thread() is not threading.main_thread():
        return None
    return signal.signal(signal.SIGTERM, handler)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
