"""Atomic file writes: a temporary file beside the target, then one rename (a crash leaves the old file or
none, never half of one). Files and folders get the permissions the user's umask gives new ones.

Temporary names carry the writer's process id (``.NAME.tmp-PID-XXXX``): whatever a killed process left
behind (SIGKILL runs no clean-up) is removed by the next writer of the same target once that process is gone.
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path

import numpy as np


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _alive(pid: int) -> bool:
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
        if m and not _alive(int(m.group(1))):
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry, ignore_errors=True)
            else:
                entry.unlink(missing_ok=True)
            removed.append(entry)
    return removed


def make_temp_dir(target: Path) -> Path:
    """A new folder beside ``target`` (same file system, so a rename moves it), with umask permissions."""
    remove_stale(target)
    tmp = Path(tempfile.mkdtemp(prefix=temp_prefix(target), dir=target.parent))
    os.chmod(tmp, 0o777 & ~_umask())
    return tmp


def atomic_write(path: str | Path, write: Callable[[str], None]) -> None:
    """Call ``write(tmp_path)``, then rename the result onto ``path``."""
    path = Path(path)
    remove_stale(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=temp_prefix(path))
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def atomic_write_text(path: str | Path, text: str) -> None:
    def write(tmp: str) -> None:
        Path(tmp).write_text(text)

    atomic_write(path, write)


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
def staged_dir(target: Path, allow_existing: bool = False,
               error: type[Exception] = FileExistsError) -> Iterator[Path]:
    """Yield a temporary folder beside ``target``; on success it replaces ``target``, on error it is removed.

    Refused before any work (with ``error``): an empty path or the current folder (replacing it would delete
    it), a symbolic link, an existing file, and a non-empty folder unless ``allow_existing``."""
    check_output_dir(target, allow_existing, error)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = make_temp_dir(target)
    except OSError as exc:
        raise error(f"--out {target}: cannot be written ({exc.strerror or exc})") from None
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if target.exists():
        shutil.rmtree(target)
    os.replace(tmp, target)


def save_npz(path: str | Path, arrays: Mapping[str, np.ndarray], compressed: bool = True) -> None:
    """Plain arrays to ``.npz`` atomically (no pickles: object arrays are refused on load)."""

    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            save = np.savez_compressed if compressed else np.savez
            save(f, **arrays)  # type: ignore[arg-type]  # numpy's stub reads **kwds as allow_pickle

    atomic_write(path, write)
