"""The controller's side of a served bench: :class:`SharedMemoryLoop` (an :class:`~po4ao.loop.AOLoop` over shared
memory) and :func:`control`, an RTC's main loop on it.

The loop knows only what an RTC knows: its :class:`~po4ao.loop.LoopModel` (the calibration file the bench wrote, or
yours), the signals of each frame and the command on the mirror. No truth crosses the streams, so every controller,
tuner and supervisor runs on it exactly as on a bench. ``step`` sends a command for the frame whose signals it
answers, then waits (in the kernel, no spinning) for the next frame. A controller slower than the bench sees the
newest frame and skips the ones in between: :attr:`SharedMemoryLoop.skipped` counts them.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from po4ao.control.controllers import LoopController
from po4ao.loop import LoopModel
from po4ao.rtc import streams as st
from po4ao.rtc.server import END_OF_RUN
from po4ao.run.frames import run_frames


class BenchLost(RuntimeError):
    """The bench's process is gone, or it published nothing for longer than the loop's timeout."""


class BenchFinished(Exception):
    """The bench ended its run (its last publication): a clean end, not an error."""


class SharedMemoryLoop:
    """A loop served behind the streams of ``prefix`` (:mod:`po4ao.rtc.streams`), described by ``model``.

    Parameters
    ----------
    model
        The loop's calibration (the served bench writes its own: ``loop_model.fits``).
    prefix
        The streams' prefix.
    timeout_s
        How long :meth:`step` waits for the next frame before the bench counts as lost (a bench whose process is
        gone is noticed within a quarter of a second).
    connect_timeout_s
        How long to wait for the bench's streams to appear.
    """

    replayable = False

    def __init__(self, model: LoopModel, prefix: str, timeout_s: float = 5.0, connect_timeout_s: float = 60.0) -> None:
        self.model = model
        self.names = st.StreamNames(st.check_prefix(prefix))
        self.timeout_s = float(timeout_s)
        # The bench creates its three streams one after another: each gets what is left of one connect deadline.
        deadline = time.monotonic() + float(connect_timeout_s)

        def left() -> float:
            return max(0.0, deadline - time.monotonic())

        self._wfs = st.attach(self.names.wfs, model.n_signals, left())
        self._applied = st.attach(self.names.applied, model.n_actuators, left())
        self._state = st.attach(self.names.state, len(st.STATE_FIELDS), left())
        self._dm: Any = None
        self._count = 0
        self.frame = -1
        """The bench frame whose signals :meth:`step` (or :meth:`reset`) returned last."""
        self.skipped = 0
        """Frames the bench published that this side never saw (it was busy when they came)."""
        self._command = np.asarray(self._applied.read(), dtype=np.float64)
        self.after_send: Callable[[], None] | None = None
        """Called in :meth:`step` once the command is written, before the wait for the next frame
        (:func:`control` sets the controller's :meth:`~po4ao.control.controllers.LoopController.prepare`)."""
        self.on_applied: Callable[[np.ndarray], None] | None = None
        """Called in :meth:`step`, before :attr:`after_send`, with the increment the mirror actually got between the
        previous frame this side answered and this one, when it is not the one sent (a command that missed its
        boundary: the bench held the older one, and applies this one with the next): read from the bench's
        ``applied`` stream with the frame's signals.
        (:func:`control` sets the controller's :meth:`~po4ao.control.controllers.LoopController.amend_applied`.)"""
        self.amended = 0
        """Frames whose previous increment the mirror got otherwise than sent (told to :attr:`on_applied`)."""
        self._sent = np.zeros(model.n_actuators, np.float32)
        """The command sent in answer to the previous frame this side answered."""
        self._seen = np.zeros(model.n_actuators, np.float32)
        """The mirror's command at that frame, as the bench's ``applied`` stream said (while :attr:`_have_seen`)."""
        self._have_seen = False
        self._seen_on_time = True
        self._amend: np.ndarray | None = None

    @property
    def command(self) -> np.ndarray:
        return self._command.copy()

    def state(self) -> dict[str, Any]:
        """The bench's state stream (status, frame, missed frames, ...)."""
        return st.state_dict(self._state.read())

    def _status(self) -> str:
        try:
            return str(self.state()["status"])
        except RuntimeError as exc:  # a bench that died writing it
            return f"unreadable ({exc})"

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Attach (create the command stream: the bench starts its clock once it sees it) and return the newest
        frame's signals. ``seed`` is ignored: the bench chose its own."""
        if self._dm is None:
            self._dm = st.create(self.names.dm, self.model.n_actuators)
        self._command = np.asarray(self._applied.read(), dtype=np.float64)
        np.copyto(self._sent, self._command, casting="same_kind")
        self._have_seen, self._seen_on_time, self._amend, self.amended = False, True, None, 0
        return self._next(after=0, since=None)

    def step(self, command: np.ndarray) -> np.ndarray:
        if self._dm is None:
            raise RuntimeError("step: call reset() first (it attaches to the bench)")
        v = np.asarray(command, dtype=np.float32)
        self._dm.write(v, frame_id=max(self.frame, 0))
        self._command = v.astype(np.float64)
        if self.on_applied is not None:
            if self._amend is not None:
                self.amended += 1
                self.on_applied(self._amend)
                self._amend = None
            np.copyto(self._sent, v)
        if self.after_send is not None:
            self.after_send()  # the next frame's work that needs no new signals, while they are on their way
        return self._next(after=self._count, since=self.frame)

    def _check_applied(self, frame: int) -> None:
        """Frame ``frame``'s command on the mirror (the bench writes it just before the frame's signals) against the
        one sent in answer to the previous frame this side answered: where either end of that increment was not on
        the mirror when it should have been, the increment the mirror actually got is kept for :attr:`on_applied`
        (told once this frame's command is sent, before :attr:`after_send`)."""
        try:
            pub = self._applied.read_publication()
        except RuntimeError:  # the bench died in the middle of a write: the next wait says so
            return
        if int(pub.frame_id) != frame:  # the bench has moved on already (this side is a frame late): unknown
            self._have_seen = False
            return
        applied = np.asarray(pub.payload, dtype=np.float32)
        on_time = bool(np.array_equal(applied, self._sent))
        if self._have_seen and not (on_time and self._seen_on_time):
            self._amend = applied.astype(np.float64) - self.model.leak * self._seen.astype(np.float64)
        np.copyto(self._seen, applied)
        self._have_seen, self._seen_on_time = True, on_time

    def _next(self, after: int, since: int | None) -> np.ndarray:
        deadline = time.monotonic() + self.timeout_s
        while True:
            try:
                self._wfs.wait_for_count(after=after, timeout=min(0.25, max(deadline - time.monotonic(), 0.0)))
                pub = self._wfs.read_publication()
                break
            except TimeoutError:
                if not self._wfs.producer_alive():
                    raise BenchLost(f"bench lost after frame {self.frame}: its process (pid {self._wfs.creator_pid}) "
                                    "exited") from None
                if time.monotonic() >= deadline:
                    raise BenchLost(f"bench lost after frame {self.frame}: no frame for {self.timeout_s:g} s "
                                    f"(bench status: {self._status()})") from None
            except RuntimeError as exc:  # pyshmem: the bench died in the middle of a write
                raise BenchLost(f"bench lost after frame {self.frame}: {exc}") from None
        self._count = pub.count
        frame = int(pub.frame_id)
        if frame == END_OF_RUN:
            raise BenchFinished(f"the bench finished its run after frame {self.frame}")
        if since is not None and frame > since + 1:
            self.skipped += frame - since - 1
        self.frame = frame
        if self.on_applied is not None:
            self._check_applied(frame)
        return np.asarray(pub.payload, dtype=np.float64)

    def close(self) -> None:
        """Detach; the command stream is removed (the bench then holds the last command)."""
        for s in (self._wfs, self._applied, self._state):
            s.close()
        if self._dm is not None:
            self._dm.close()
            st.unlink((self.names.dm,))
            self._dm = None


@dataclass
class ControlRecord:
    """The controller's side of a run: per frame it answered, the bench frame and the compute time (s)."""

    frames: list[int] = field(default_factory=list)
    compute_s: list[float] = field(default_factory=list)
    ended: str = ""
    lost: bool = False

    def summary(self, loop: SharedMemoryLoop) -> dict[str, Any]:
        c = np.array(self.compute_s) * 1e3
        stats = ({"median": float(np.median(c)), "p99": float(np.percentile(c, 99)), "worst": float(np.max(c))}
                 if c.size else None)
        return {"frames_answered": len(self.frames), "frames_skipped": loop.skipped, "increments_amended": loop.amended,
                "compute_ms": stats,
                "ended": self.ended, "bench_lost": self.lost}


def control(loop: SharedMemoryLoop, controller: LoopController, max_frames: int | None = None,
            on_frame: Callable[[int], None] | None = None) -> ControlRecord:
    """Close the loop until the bench finishes (or is lost, or ``max_frames`` frames): an RTC's main loop, the one
    frame path (:func:`po4ao.run.frames.run_frames`). A lost bench ends the run with :attr:`ControlRecord.lost` set, not
    an exception. ``on_frame(frame)``: as each command is about to be sent, with the bench frame it answers."""
    rec = ControlRecord()

    def sending(command: np.ndarray, compute_s: float) -> None:  # loop.frame: the frame whose signals it answers
        rec.compute_s.append(compute_s)
        rec.frames.append(loop.frame)
        if on_frame is not None:
            on_frame(loop.frame)

    loop.after_send = controller.prepare
    loop.on_applied = controller.amend_applied
    try:
        signals = loop.reset()
        controller.reset(loop.command)
        run_frames(loop, controller, max_frames if max_frames is not None else 2**62, signals, sending=sending)
        rec.ended = f"stopped after {len(rec.frames)} frames"
    except BenchFinished as end:
        rec.ended = str(end)
    except BenchLost as exc:
        rec.ended, rec.lost = str(exc), True
    return rec
