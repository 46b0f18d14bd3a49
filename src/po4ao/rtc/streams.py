"""The shared-memory streams between a bench and its controller, as an RTC lays them out.

Four streams under one plain-name prefix ``P`` (pyshmem, futex-notified: a reader parks in the kernel until the
writer publishes, no core spins):

============  =============  ==========  ============================================================================
stream        written by     payload     meaning
============  =============  ==========  ============================================================================
``P.wfs``     the bench      float32     the sensor's signals of frame t; ``frame_id`` = t
``P.applied`` the bench      float32     the command on the DM input from frame t on (n_act); ``frame_id`` = t
``P.state``   the bench      float64     :data:`STATE_FIELDS`: status, frame, missed frames, pid, ...
``P.dm``      the controller float32     a command (n_act, absolute, the loop model's unit); ``frame_id`` = the frame
                                         whose signals it answers
============  =============  ==========  ============================================================================

Each writer creates its own streams, so a reader can tell a dead writer (``producer_alive``) from a slow one.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from po4ao.errors import UserError
from po4ao.infra.io import plain_name

STATE_FIELDS = ("status", "frame", "frames", "rate_hz", "missed", "lost_at", "pid", "overruns")
"""``P.state``'s float64 fields, in order."""
STATUS = {0: "starting", 1: "running", 2: "holding", 3: "done", 4: "failed"}
"""``P.state``'s status codes: ``holding`` is a bench whose controller was lost (the DM holds its last command)."""
STARTING, RUNNING, HOLDING, DONE, FAILED = range(5)


class StreamError(UserError, RuntimeError):
    """A stream is missing, of the wrong shape, or its writer is gone; the message names the stream."""


def _pyshmem() -> Any:
    try:
        import pyshmem
    except ImportError:  # pragma: no cover - pyshmem is a dependency of the rtc extra
        raise StreamError("the shared-memory bench needs pyshmem: pip install 'po4ao[rtc]'") from None
    return pyshmem


def check_prefix(prefix: str) -> str:
    """``prefix`` if it is a plain name (letters, digits, ``_.-``; it names files under /dev/shm)."""
    if not plain_name(prefix):
        raise StreamError(f"--streams: must be a plain name (letters, digits, '_', '.', '-'; at most 64), "
                          f"got {prefix!r:.80}")
    return prefix


@dataclass(frozen=True)
class StreamNames:
    prefix: str

    @property
    def wfs(self) -> str:
        return f"{self.prefix}.wfs"

    @property
    def applied(self) -> str:
        return f"{self.prefix}.applied"

    @property
    def state(self) -> str:
        return f"{self.prefix}.state"

    @property
    def dm(self) -> str:
        return f"{self.prefix}.dm"

    def all(self) -> tuple[str, ...]:
        return (self.wfs, self.applied, self.state, self.dm)


def create(name: str, size: int, dtype: Any = np.float32) -> Any:
    """Create stream ``name`` (replacing a dead writer's leftover of the same name; refused if a live process
    writes it)."""
    shm = _pyshmem()
    try:
        old = shm.open(name)
    except FileNotFoundError:
        old = None
    if old is not None:
        alive, pid = old.producer_alive(), old.creator_pid
        old.close()
        if alive:
            raise StreamError(f"stream {name}: already written by a running process (pid {pid}); stop it or choose "
                              "another --streams prefix")
        shm.unlink_quiet(name)
    try:
        return shm.create(name, shape=(int(size),), dtype=dtype, notify=True)
    except FileExistsError:  # another process created it in between
        raise StreamError(f"stream {name}: created by another process at the same time; choose another --streams "
                          "prefix") from None


def attach(name: str, size: int | None = None, timeout: float = 0.0, live: bool = True) -> Any:
    """Open stream ``name``, waiting up to ``timeout`` s for it to appear, checking its length. With ``live`` a
    stream whose writer is gone (a killed process's leftover) counts as not there yet."""
    shm = _pyshmem()
    deadline = time.monotonic() + timeout
    dead = False
    while True:
        try:
            s = shm.open(name)
            if not live or s.producer_alive():
                break
            s.close()
            dead = True
        except FileNotFoundError:
            pass
        except ValueError:  # its writer is still creating it (no metadata block yet)
            pass
        if time.monotonic() >= deadline:
            why = "left by a process that exited" if dead else "not found"
            raise StreamError(f"stream {name}: {why} (is the bench, or the controller, running with this --streams "
                              "prefix?)") from None
        time.sleep(0.02)
    if size is not None and tuple(s.shape) != (int(size),):
        s.close()
        raise StreamError(f"stream {name}: holds shape {tuple(s.shape)}, the loop model needs ({int(size)},)")
    return s


def unlink(names: tuple[str, ...]) -> None:
    shm = _pyshmem()
    for name in names:
        shm.unlink_quiet(name)


def state_dict(values: np.ndarray) -> dict[str, Any]:
    """``P.state``'s payload as a dict (status as its name)."""
    d: dict[str, Any] = {k: float(v) for k, v in zip(STATE_FIELDS, values, strict=True)}
    d["status"] = STATUS.get(int(d["status"]), "unknown")
    for k in ("frame", "frames", "missed", "lost_at", "pid", "overruns"):
        d[k] = int(d[k])
    return d
