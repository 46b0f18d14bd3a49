"""A telemetry ring in shared memory: one writer (the loop) that never waits, one reader (the learner) that counts
what it was too slow to copy.

The block (``multiprocessing.shared_memory``, named ``<prefix>.telemetry``) holds a header and ``capacity`` rows of
``width`` float32 values. Frame ``i`` is written to row ``i % capacity``; then the header's count is set to ``i + 1``
(an aligned 8-byte store after the row's: on x86 and ARMv8 a reader that sees the count sees the row, as long as
it copies the row and reads the count again before trusting it, which :meth:`TelemetryReader.read` does). A reader
``capacity`` frames or more behind has lost the oldest rows: it skips to the oldest row still there and counts the
frames it skipped. The writer is never told and never waits.

Header (int64): magic, width, capacity, count, writer pid.
"""

from __future__ import annotations

import os
from multiprocessing import resource_tracker, shared_memory

import numpy as np

from po4ao.infra.io import pid_alive

MAGIC = 0x504F34414F524E47  # "PO4AORNG"
_HEADER = 8  # int64 slots (5 used)


class RingError(RuntimeError):
    """A ring that cannot be created or attached (the message names it)."""


def ring_name(prefix: str) -> str:
    return f"{prefix}.telemetry".replace("/", "_")


class TelemetryWriter:
    """The loop's side: :meth:`write` one row a frame (copies ``width`` values; no allocation, no wait)."""

    def __init__(self, prefix: str, width: int, capacity: int = 16384) -> None:
        self.name = ring_name(prefix)
        try:
            old = shared_memory.SharedMemory(self.name)
        except FileNotFoundError:
            pass
        else:  # a killed run's leftover
            old.close()
            old.unlink()
        size = _HEADER * 8 + capacity * width * 4
        self._shm = shared_memory.SharedMemory(self.name, create=True, size=size)
        self._head = np.ndarray((_HEADER,), np.int64, self._shm.buf, 0)
        self._rows = np.ndarray((capacity, width), np.float32, self._shm.buf, _HEADER * 8)
        self._head[:] = 0
        self._head[1], self._head[2], self._head[4] = width, capacity, os.getpid()
        self._head[0] = MAGIC
        self.width, self.capacity, self.count = int(width), int(capacity), 0

    def write(self, row: np.ndarray) -> None:
        self._rows[self.count % self.capacity] = row
        self.count += 1
        self._head[3] = self.count

    def close(self) -> None:
        if self._shm is not None:
            del self._head, self._rows
            self._shm.close()
            try:
                self._shm.unlink()
            except FileNotFoundError:
                pass
            self._shm = None  # type: ignore[assignment]


class TelemetryReader:
    """The learner's side: :meth:`read` copies every row written since the last call (or those still there)."""

    def __init__(self, prefix: str) -> None:
        self.name = ring_name(prefix)
        try:
            self._shm = shared_memory.SharedMemory(self.name)
        except FileNotFoundError:
            raise RingError(f"ring {self.name}: not found (is the controller running with this prefix?)") from None
        head = np.ndarray((_HEADER,), np.int64, self._shm.buf, 0)
        if int(head[4]) != os.getpid():
            # a reader does not own the block: keep Python's resource tracker (which registers every attach before
            # Python 3.13) from removing it when this process ends
            try:
                resource_tracker.unregister(self._shm._name, "shared_memory")  # type: ignore[attr-defined]
            except (KeyError, AttributeError):
                pass
        if int(head[0]) != MAGIC:
            self._shm.close()
            raise RingError(f"ring {self.name}: not a po4ao telemetry ring")
        self._head = head
        self.width, self.capacity = int(head[1]), int(head[2])
        self.writer_pid = int(head[4])
        self._rows = np.ndarray((self.capacity, self.width), np.float32, self._shm.buf, _HEADER * 8)
        self.next = 0
        """The next frame to copy."""
        self.lost = 0
        """Frames overwritten before they were copied."""

    def read(self) -> tuple[int, np.ndarray]:
        """(first frame, rows): the rows written since the last call, in order (frames ``first .. first + n - 1``).
        Rows overwritten before they were copied are skipped and counted in :attr:`lost`."""
        count = int(self._head[3])
        if count - self.next > self.capacity:
            self.lost += count - self.capacity - self.next
            self.next = count - self.capacity
        first = self.next
        n = count - first
        idx = np.arange(first, count) % self.capacity
        rows = self._rows[idx].copy()
        # rows the writer overwrote while they were being copied (it went round since ``count``) are not trusted
        after = int(self._head[3])
        stale = max(0, after - self.capacity - first)
        if stale:
            rows = rows[min(stale, n):]
            self.lost += min(stale, n)
            first += min(stale, n)
        self.next = count
        return first, rows

    def writer_alive(self) -> bool:
        return pid_alive(self.writer_pid)

    def close(self) -> None:
        if self._shm is not None:
            del self._head, self._rows
            self._shm.close()
            self._shm = None  # type: ignore[assignment]
