"""What every command of the command line shares: the user error, the output claim_output, the common arguments, the
bounds on counts and the checks made before any work. Imported by every command's module."""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable
from contextlib import ExitStack
from pathlib import Path
from typing import Any, NoReturn

from po4ao.errors import UserError
from po4ao.infra.io import atomic_write_text, check_output_dir, claim, printable, probe_writable


class CLIError(UserError):
    """A user error: printed as one line, exit code 2."""


CLAIMS = ExitStack()
"""The outputs this command holds (:func:`claim_output`), released when :func:`main` returns."""


def claim_output(out: Path) -> None:
    """Claim ``out`` for the rest of the command: another po4ao command writing there is refused in one line (a
    killed one's claim_output dies with it)."""
    CLAIMS.enter_context(claim(out, CLIError))


def add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="small", help="built-in preset (see `po4ao presets`); default: small")
    p.add_argument("--config", default=None, metavar="FILE.yaml", help="YAML file of overrides, by section")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override one field (repeatable, at most 256 times), e.g. --set wfs.magnitude=9")
    p.add_argument("--cache-dir", default=None, help="calibration cache folder (default: $PO4AO_CACHE or "
                                                     "~/.cache/po4ao)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


class Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (``po4ao: error: ...``) and exit 2, like every other user error."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"po4ao: error: {message}\n")


def seed_arg(text: str) -> int:
    try:
        value = int(text)
    except ValueError:  # also an integer of thousands of digits
        raise argparse.ArgumentTypeError(f"expected an integer seed, got {text!r:.40}") from None
    if not 0 <= value < 2**31:
        raise argparse.ArgumentTypeError(f"must be in [0, 2^31), got {text:.40}")
    return value


MAX_FRAMES = 10**8
"""The most frames one command runs (28 hours of a 1 kHz loop; days of simulation on a CPU)."""


def check_positive(name: str, value: int | None, high: int = MAX_FRAMES) -> None:
    if value is not None and not 1 <= value <= high:
        raise CLIError(f"--{name}: must be in [1, {high}], got {str(value)[:40]}")


MAX_SEEDS = 64
"""The most ``--seeds`` one command takes: each is a whole training (or a comparison of every controller)."""
MAX_WORKERS = 64
"""The most ``--workers`` (processes, or tasks of a local Ray instance) an experiment runs at once."""


def check_seeds(seeds: list[int]) -> list[int]:
    """``--seeds``, refused when there are more than :data:`MAX_SEEDS` or one is named twice."""
    if len(seeds) > MAX_SEEDS:
        raise CLIError(f"--seeds: at most {MAX_SEEDS} seeds, got {len(seeds)}")
    twice = sorted({s for s in seeds if seeds.count(s) > 1})
    if twice:
        raise CLIError(f"--seeds: {', '.join(map(str, twice[:5]))} named twice; name each seed once")
    return list(seeds)


def preflight(cfg, cache_dir: str | None, frames: int = 0) -> None:  # type: ignore[no-untyped-def]
    """What can be checked before any expensive step: memory for this bench and these frames, the cache folder and
    the calibration file (writable if it is to be built)."""
    from po4ao.config.schema import check_memory
    from po4ao.sim.calibration import check_cache, default_cache_dir

    check_memory(cfg, frames)
    folder = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    flag = "--cache-dir" if cache_dir is not None else "calibration cache ($PO4AO_CACHE)"
    for p in (folder, *folder.parents):
        if p.exists() and not p.is_dir():
            raise CLIError(f"{flag} {folder}: {p} is not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CLIError(f"{flag} {folder}: cannot be created ({exc.strerror or exc})") from None
    check_cache(cfg, cache_dir)


def check_writable(out: Path) -> None:
    """Prove ``out`` (a folder written in place, as training's) writable before any work, without creating it: the
    work creates it, after its own checks, so a command refused on the way leaves no empty folder behind."""
    import tempfile

    folder = next((p for p in (out, *out.parents) if p.exists()), Path.cwd())  # it, or where it will be made
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        raise CLIError(f"--out {out}: cannot be written ({exc.strerror or exc})") from None


def episodes_for(frames: int | None, default_episodes: int, episode_frames: int) -> int:
    """Whole episodes in ``--frames`` (``default_episodes`` when not given); at least one."""
    frames = frames if frames is not None else default_episodes * episode_frames
    if frames < episode_frames:
        raise CLIError(f"--frames: {frames} is less than one episode ({episode_frames} frames)")
    return frames // episode_frames


def load_cfg(args: argparse.Namespace, protocol: tuple[str, ...] = (), torch: bool = True):
    """The config of ``args``; ``protocol``: an experiment's own overrides, before the user's (which win). The
    process's thread pools are set from it (``torch`` False: BLAS only, torch is not loaded)."""
    from po4ao.config import load_config
    from po4ao.infra.threads import apply_threads

    cfg = load_config(args.preset, args.config, (*protocol, *args.overrides))
    apply_threads(cfg.threads, torch=torch)
    return cfg


def write_summary(path: Path, summary: dict) -> None:
    atomic_write_text(path, json.dumps(summary, indent=2, allow_nan=True))


def need_aotpy() -> None:
    """``--telemetry``: the aot extra is installed (checked before any work)."""
    from po4ao.run.aot import EXTRA

    try:
        import aotpy  # noqa: F401
    except ImportError:
        raise CLIError(f"--telemetry: AOT files need the aotpy package ({EXTRA})") from None


def aot_file(text: str, made: Path | None = None) -> Path:
    """``--telemetry FILE``: the aot extra installed, FILE a file (not a folder) in a folder that exists or is
    ``made`` by the command itself (checked before any work)."""
    need_aotpy()
    path = Path(text)
    if not text.strip() or (path.exists() and not path.is_file()):
        raise CLIError(f"--telemetry {text!r}: name the file to write")
    if not path.parent.is_dir() and (made is None or path.parent.resolve() != made.resolve()):
        raise CLIError(f"--telemetry {path}: the folder {path.parent} does not exist")
    probe_writable(path, "--telemetry", CLIError, folder=False)  # refused now, not after the whole run
    return path


def check_devices(cfg: Any) -> None:
    """Refuse, before any work, a training or inference device this machine lacks (one line naming the field)."""
    from po4ao.infra.devices import inference_device, resolve_device

    inference_device(cfg.runtime.inference_device, resolve_device(cfg.runtime.device))


def print_summary(s: dict) -> None:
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


MAX_SERVED_FRAMES = 10**7


def add_clock(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rate-hz", type=float, default=0.0, metavar="HZ",
                   help="the bench's frame rate; 0 (default): lock-step, each frame waits for its command (as fast "
                        "as both sides can); a command later than its frame boundary misses it and the mirror holds")


def add_realtime(p: argparse.ArgumentParser, hil: bool = False) -> None:
    p.add_argument("--realtime", action="store_true",
                   help=("run the bench and the controller as an RTC would: each pinned to a CPU of its own and under "
                         "the real-time FIFO scheduler (needs CAP_SYS_NICE; else said in the report, and ignored); "
                         "the learner stays an ordinary process" if hil else
                         "run this process under the real-time FIFO scheduler (needs CAP_SYS_NICE; else said in the "
                         "report, and ignored)"))
    if not hil:
        p.add_argument("--cpu", type=int, default=None, help="with --realtime: pin this process to this CPU")
    else:
        p.add_argument("--realtime-cpus", default="0,1", metavar="BENCH,CONTROLLER",
                       help=("with --realtime: the CPUs the bench and the controller are pinned to (default 0,1; the "
                             "same one for both leaves the other cores to a learner: runtime.learner_cpus)"))


def scheduling(args: argparse.Namespace) -> str:
    """``--realtime`` (``--cpu``): this process pinned and under SCHED_FIFO where allowed; what was done, for the
    report."""
    if not args.realtime:
        if args.cpu is not None:
            raise CLIError("--cpu: only with --realtime")
        return "ordinary scheduling"
    from po4ao.infra.threads import realtime

    return realtime(args.cpu)


def add_emulated(p: argparse.ArgumentParser) -> None:
    p.add_argument("--emulated", action="store_true",
                   help="serve the bench's linear emulation (its interaction matrix with the closed loop's optical "
                        "gains, its noise, its turbulence and aliasing recorded from its own screens): about 0.1 ms a "
                        "frame, for a 1 kHz clock")
    p.add_argument("--emulation-frames", type=int, default=None, metavar="N",
                   help="with --emulated: record N frames of turbulence (default: the run's); a longer run plays them "
                        "backwards, then forwards again")


def add_controller(p: argparse.ArgumentParser) -> None:
    p.add_argument("--controller", choices=("integrator", "po4ao"), default="integrator")
    p.add_argument("--gain", type=float, default=None, help="the integrator's gain (PO4AO's base and fallback), in "
                                                            "(0, 2] (default: loop.gain of the configuration)")
    p.add_argument("--checkpoint", default=None, metavar="DIR",
                   help="po4ao: run this training's deployed policy under its supervisor, without training (default: "
                        "train from scratch beside the loop, in a learner process)")
    p.add_argument("--step", default=None, metavar="FILE.npz",
                   help="po4ao: run this exported step (po4ao export --format npz) under the supervisor its sidecar "
                        "carries, in numpy alone: the controller process imports no torch")
    p.add_argument("--numpy-frame", action="store_true",
                   help="po4ao, training: the frame in numpy under the supervisor (no torch in the controller's "
                        "process), the learner in a process of its own fed by a telemetry ring (po4ao learn), its "
                        "versions taken at frame boundaries")
    p.add_argument("--seed", type=seed_arg, default=0)


def run_target(args: argparse.Namespace, cfg: Any, kind: str) -> Path:
    from po4ao.run.rollout import run_dir

    target = run_dir(args.out, cfg.preset, kind, args.seed)
    check_output_dir(target, error=CLIError)
    claim_output(target)
    return target


def check_rate_and_gain(args: argparse.Namespace, cfg: Any) -> float:
    from po4ao.rtc.streams import check_prefix

    if getattr(args, "streams", None) is not None:
        check_prefix(args.streams)
    high = 10**7
    check_positive("frames", args.frames, MAX_SERVED_FRAMES)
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
    emulation = getattr(args, "emulation_frames", None)
    if emulation is not None:
        if not getattr(args, "emulated", False):
            raise CLIError("--emulation-frames: only with --emulated")
        check_positive("emulation_frames", emulation, MAX_SERVED_FRAMES)
    checkpoint, step = getattr(args, "checkpoint", None), getattr(args, "step", None)
    for name, value in (("checkpoint", checkpoint), ("step", step)):
        if value is not None and args.controller != "po4ao":
            raise CLIError(f"--{name}: only with --controller po4ao")
    if checkpoint is not None and step is not None:
        raise CLIError("--step: not with --checkpoint (a step file is the exported policy of one)")
    if getattr(args, "numpy_frame", False) and (args.controller != "po4ao" or checkpoint or step):
        raise CLIError("--numpy-frame: only with --controller po4ao, training (not with --checkpoint or --step)")
    if step is not None and not Path(step).is_file():
        raise CLIError(f"--step {printable(step)}: no such file")
    return float(gain)


def say(quiet: bool) -> Callable[[str], None]:
    return (lambda _m: None) if quiet else (lambda m: print(f"po4ao: {printable(m)}", flush=True))


def print_timing(r: dict[str, Any]) -> None:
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
