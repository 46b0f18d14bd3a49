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
from importlib import import_module
from types import ModuleType

from po4ao.cli.common import CLAIMS, Parser
from po4ao.infra.io import printable

COMMANDS = ("presets", "calibrate", "run", "train", "experiment", "compare", "evaluate", "export", "serve-bench",
            "control", "learn", "hil", "pretrain")
"""Every command, each a module of this package (``serve-bench``: :mod:`po4ao.cli.serve_bench`) with
``add_parser(sub)`` and ``run(args) -> int``."""


def command(name: str) -> ModuleType:
    return import_module(f"po4ao.cli.{name.replace('-', '_')}")


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(prog="po4ao", description="Policy Optimization for Adaptive Optics")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=Parser)
    for name in COMMANDS:
        command(name).add_parser(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    from po4ao.errors import UserError

    args = build_parser().parse_args(argv)
    previous = _terminate_cleanly()
    show = warnings.formatwarning
    warnings.formatwarning = _one_line_warning
    try:
        return int(command(args.command).run(args))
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
        CLAIMS.close()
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
