"""What every command of the command line shares: the user error, the output claim, the common arguments, the
bounds on counts and the checks made before any work. Imported by :mod:`po4ao.cli` and :mod:`po4ao.cli.rtc`."""

from __future__ import annotations

import argparse
import json
from contextlib import ExitStack
from pathlib import Path
from typing import NoReturn

from po4ao.errors import UserError
from po4ao.infra.io import atomic_write_text, claim, probe_writable


class CLIError(UserError):
    """A user error: printed as one line, exit code 2."""


_CLAIMS = ExitStack()
"""The outputs this command holds (:func:`_claim`), released when :func:`main` returns."""


def _claim(out: Path) -> None:
    """Claim ``out`` for the rest of the command: another po4ao command writing there is refused in one line (a
    killed one's claim dies with it)."""
    _CLAIMS.enter_context(claim(out, CLIError))


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="small", help="built-in preset (see `po4ao presets`); default: small")
    p.add_argument("--config", default=None, metavar="FILE.yaml", help="YAML file of overrides, by section")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override one field (repeatable, at most 256 times), e.g. --set wfs.magnitude=9")
    p.add_argument("--cache-dir", default=None, help="calibration cache folder (default: $PO4AO_CACHE or "
                                                     "~/.cache/po4ao)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (``po4ao: error: ...``) and exit 2, like every other user error."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"po4ao: error: {message}\n")


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:  # also an integer of thousands of digits
        raise argparse.ArgumentTypeError(f"expected an integer seed, got {text!r:.40}") from None
    if not 0 <= value < 2**31:
        raise argparse.ArgumentTypeError(f"must be in [0, 2^31), got {text:.40}")
    return value


MAX_FRAMES = 10**8
"""The most frames one command runs (28 hours of a 1 kHz loop; days of simulation on a CPU)."""


def _positive(name: str, value: int | None, high: int = MAX_FRAMES) -> None:
    if value is not None and not 1 <= value <= high:
        raise CLIError(f"--{name}: must be in [1, {high}], got {str(value)[:40]}")


MAX_SEEDS = 64
"""The most ``--seeds`` one command takes: each is a whole training (or a comparison of every controller)."""
MAX_WORKERS = 64
"""The most ``--workers`` (processes, or tasks of a local Ray instance) an experiment runs at once."""


def _seeds(seeds: list[int]) -> list[int]:
    """``--seeds``, refused when there are more than :data:`MAX_SEEDS` or one is named twice."""
    if len(seeds) > MAX_SEEDS:
        raise CLIError(f"--seeds: at most {MAX_SEEDS} seeds, got {len(seeds)}")
    twice = sorted({s for s in seeds if seeds.count(s) > 1})
    if twice:
        raise CLIError(f"--seeds: {', '.join(map(str, twice[:5]))} named twice; name each seed once")
    return list(seeds)


def _preflight(cfg, cache_dir: str | None, frames: int = 0) -> None:  # type: ignore[no-untyped-def]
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


def _writable(out: Path) -> None:
    """Prove ``out`` (a folder written in place, as training's) writable before any work, without creating it: the
    work creates it, after its own checks, so a command refused on the way leaves no empty folder behind."""
    import tempfile

    folder = next((p for p in (out, *out.parents) if p.exists()), Path.cwd())  # it, or where it will be made
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        raise CLIError(f"--out {out}: cannot be written ({exc.strerror or exc})") from None


def _episodes(frames: int | None, default_episodes: int, episode_frames: int) -> int:
    """Whole episodes in ``--frames`` (``default_episodes`` when not given); at least one."""
    frames = frames if frames is not None else default_episodes * episode_frames
    if frames < episode_frames:
        raise CLIError(f"--frames: {frames} is less than one episode ({episode_frames} frames)")
    return frames // episode_frames


def _load_cfg(args: argparse.Namespace, protocol: tuple[str, ...] = ()):
    """The config of ``args``; ``protocol``: an experiment's own overrides, before the user's (which win)."""
    from po4ao.config import load_config
    from po4ao.infra.threads import apply_threads

    cfg = load_config(args.preset, args.config, (*protocol, *args.overrides))
    apply_threads(cfg.threads)
    return cfg


def _write_summary(path: Path, summary: dict) -> None:
    atomic_write_text(path, json.dumps(summary, indent=2, allow_nan=True))


def _need_aotpy() -> None:
    """``--telemetry``: the aot extra is installed (checked before any work)."""
    from po4ao.run.telemetry import EXTRA

    try:
        import aotpy  # noqa: F401
    except ImportError:
        raise CLIError(f"--telemetry: AOT files need the aotpy package ({EXTRA})") from None


def _aot_file(text: str, made: Path | None = None) -> Path:
    """``--telemetry FILE``: the aot extra installed, FILE a file (not a folder) in a folder that exists or is
    ``made`` by the command itself (checked before any work)."""
    _need_aotpy()
    path = Path(text)
    if not text.strip() or (path.exists() and not path.is_file()):
        raise CLIError(f"--telemetry {text!r}: name the file to write")
    if not path.parent.is_dir() and (made is None or path.parent.resolve() != made.resolve()):
        raise CLIError(f"--telemetry {path}: the folder {path.parent} does not exist")
    probe_writable(path, "--telemetry", CLIError, folder=False)  # refused now, not after the whole run
    return path
