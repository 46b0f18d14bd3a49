"""Atomic file writes: a temporary file beside the target, then one rename (a crash leaves the old file or
none, never half of one). Files and folders get the permissions the user's umask gives new ones.

Temporary names carry the writer's process id (``.NAME.tmp-PID-XXXX``): whatever a killed process left
behind (SIGKILL runs no clean-up) is removed by the next writer of the same target once that process is gone.
A write that fails on the machine's side (no space left, a quota, a read-only or forbidden folder) is a
:class:`WriteError` naming the file, with its temporary removed. An output is claimed by one command at a time
(:func:`claim`: an OS lock, which dies with its process). A name read from a file passes :func:`plain_name`
before it becomes part of a path, and text from a file passes :func:`printable` before it reaches the terminal.
"""

from __future__ import annotations

import fcntl
import os
import re
import shutil
import tempfile
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from po4ao.errors import UserError

PLAIN_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
"""A name that may become part of a file name: letters, digits, ``_``, ``-`` and ``.`` (never ``..``), 64 at most."""


def plain_name(value: object) -> bool:
    """Whether ``value`` (read from a config, a checkpoint or a cache) may be used in a file name."""
    return isinstance(value, str) and PLAIN_NAME.fullmatch(value) is not None and ".." not in value


def printable(text: object, limit: int = 2000) -> str:
    """``text`` safe for a terminal, on one line: control and other non-printable characters escaped (an ANSI
    escape shows as ``\\x1b``, a newline as ``\\n``), cut to ``limit`` characters."""
    s = str(text)
    if len(s) > limit:
        s = s[:limit] + "..."
    return "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii") for c in s)


class WriteError(UserError, OSError):
    """A file could not be written (no space left, a quota, a read-only or forbidden folder); the message names it
    and says why, in one line."""

    path: str = ""
    reason: str = ""


def write_error(path: str | Path, exc: BaseException) -> WriteError:
    """``exc``, raised while writing ``path``, as a :class:`WriteError` naming ``path``."""
    reason = exc.reason if isinstance(exc, WriteError) else getattr(exc, "strerror", None)
    if not reason:
        reason = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else type(exc).__name__
    err = WriteError(f"{path}: cannot be written ({reason})")
    err.path, err.reason = str(path), reason
    return err


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists (this one, or another user's, counts)."""
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def temp_prefix(target: Path) -> str:
    return f".{target.name}.tmp-{os.getpid()}-"


_TEMP = re.compile(r"^\..+\.tmp-(\d+)-[A-Za-z0-9_]{8}$")
"""What :func:`temp_prefix` plus ``tempfile``'s eight random characters make."""


def remove_stale(target: Path) -> list[Path]:
    """Remove the temporaries in ``target``'s folder (of any target there) left by processes that no longer
    run; returns what went."""
    pattern = _TEMP
    removed: list[Path] = []
    try:
        entries = list(target.parent.iterdir())
    except OSError:
        return removed
    for entry in entries:
        m = pattern.match(entry.name)
        if m and not pid_alive(int(m.group(1))):
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry, ignore_errors=True)
            else:
                entry.unlink(missing_ok=True)
            removed.append(entry)
    return removed


def make_temp_dir(target: Path, on_stale: Callable[[Path], None] | None = None) -> Path:
    """A new folder beside ``target`` (same file system, so a rename moves it), with umask permissions. What a
    killed writer left beside it is removed first, each passed to ``on_stale`` if given."""
    for left in remove_stale(target):
        if on_stale is not None:
            on_stale(left)
    tmp = Path(tempfile.mkdtemp(prefix=temp_prefix(target), dir=target.parent))
    os.chmod(tmp, 0o777 & ~_umask())
    return tmp


def atomic_write(path: str | Path, write: Callable[[str], None]) -> None:
    """Call ``write(tmp_path)``, then rename the result onto ``path``."""
    path = Path(path)
    remove_stale(path)
    tmp = ""
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=temp_prefix(path))
        os.close(fd)
        write(tmp)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except OSError as exc:
        raise write_error(path, exc) from None
    finally:
        if tmp and os.path.exists(tmp):
            os.unlink(tmp)


def atomic_write_text(path: str | Path, text: str) -> None:
    def write(tmp: str) -> None:
        Path(tmp).write_text(text)

    atomic_write(path, write)


def probe_writable(path: Path, what: str, error: type[Exception], folder: bool = True) -> None:
    """Refuse, before any work, an output the machine will not let us write: a file is made and removed in the
    nearest existing folder on the way to ``path`` (``path`` itself for a folder that exists, else its parent; a
    read-only file system, a quota or a forbidden folder answers there). ``what`` names the option."""
    start = path if folder else path.parent
    anchor = next((p for p in (start, *start.parents) if p.exists()), Path.cwd())
    if not anchor.is_dir():
        raise error(f"{what} {path}: {anchor} is not a folder")
    try:
        fd, name = tempfile.mkstemp(prefix=".po4ao-probe-", dir=anchor)
        os.close(fd)
        os.unlink(name)
    except OSError as exc:
        raise error(f"{what} {path}: cannot be written ({exc.strerror or exc})") from None


def check_output_dir(target: Path, allow_existing: bool = False, error: type[Exception] = FileExistsError) -> None:
    """Refuse an output folder that a run must not write into or replace (see :func:`staged_dir`)."""
    try:
        _check_output_dir(target, allow_existing, error)
    except OSError as exc:  # a name over the limit, a folder we may not read
        raise error(f"--out {target}: cannot be written ({exc.strerror or exc})") from None


def _check_output_dir(target: Path, allow_existing: bool, error: type[Exception]) -> None:
    text = str(target)
    if not text.strip() or Path(os.path.abspath(target)) == Path.cwd() or target.name in ("", ".", ".."):
        raise error(f"--out {text!r}: name a new folder, not the current one")
    if target.is_symlink():
        raise error(f"--out {target}: is a symbolic link; give the real folder")
    if target.exists() and not target.is_dir():
        raise error(f"--out {target}: exists and is not a folder")
    for parent in target.parents:
        if parent.exists() and not parent.is_dir():
            raise error(f"--out {target}: {parent} is not a folder")
    if target.is_dir() and any(target.iterdir()) and not allow_existing:
        raise error(f"--out {target}: exists and is not empty; choose another folder")


@contextmanager
def staged_dir(target: Path, allow_existing: bool = False, error: type[Exception] = FileExistsError,
               on_stale: Callable[[Path], None] | None = None) -> Iterator[Path]:
    """Yield a temporary folder beside ``target``; on success it replaces ``target``, on error it is removed.

    Refused before any work (with ``error``): an empty path or the current folder (replacing it would delete
    it), a symbolic link, an existing file, and a non-empty folder unless ``allow_existing``."""
    check_output_dir(target, allow_existing, error)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = make_temp_dir(target, on_stale)
    except OSError as exc:
        raise error(f"--out {target}: cannot be written ({exc.strerror or exc})") from None
    try:
        yield tmp
    except WriteError as exc:  # named where the file was to be, not in the temporary folder
        shutil.rmtree(tmp, ignore_errors=True)
        raise write_error(exc.path.replace(str(tmp), str(target), 1), exc) from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    try:
        if target.exists():
            shutil.rmtree(target)
        os.replace(tmp, target)
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise write_error(target, exc) from None


def _take_lock(lock: Path) -> int | None:
    """A descriptor holding ``flock`` on ``lock`` (created if need be), or None while another process holds it."""
    while True:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666 & ~_umask())
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if isinstance(exc, BlockingIOError):
                return None
            raise
        try:  # its last holder may have removed the file between our open and our lock: take the new one
            if os.stat(lock).st_ino == os.fstat(fd).st_ino:
                return fd
        except FileNotFoundError:
            pass
        os.close(fd)


@contextmanager
def claim(target: Path, error: type[Exception] = FileExistsError) -> Iterator[None]:
    """Hold ``target`` (an output folder or file) for this process: a second claim, from any process, is refused
    with ``error`` until this one ends. The lock is ``flock`` on ``.NAME.lock`` beside ``target`` (beside, not
    inside: a staged folder replaces ``target`` whole); the OS drops it when its process dies, so a killed command's
    claim never blocks the next one. The lock file is removed on release."""
    lock = target.parent / f".{target.name}.lock"
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd = _take_lock(lock)
    except OSError as exc:
        raise error(f"--out {target}: cannot be claimed ({exc.strerror or exc})") from None
    if fd is None:
        raise error(f"--out {target}: in use by another po4ao command (lock {lock}); wait for it to end or choose "
                    "another folder")
    try:
        yield
    finally:
        lock.unlink(missing_ok=True)  # before the unlock: whoever opened this file sees it gone and retries
        os.close(fd)


def save_npz(path: str | Path, arrays: Mapping[str, np.ndarray], compressed: bool = True) -> None:
    """Plain arrays to ``.npz`` atomically (no pickles: object arrays are refused on load)."""

    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            save = np.savez_compressed if compressed else np.savez
            save(f, **arrays)  # type: ignore[arg-type]  # numpy's stub reads **kwds as allow_pickle

    atomic_write(path, write)
