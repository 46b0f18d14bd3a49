"""A loop served behind shared memory, as a bench sits behind its RTC: :func:`serve`.

The bench runs on its own clock. At each frame boundary it puts on the mirror the newest command it has received;
a command that answers an older frame than the last one published (or no new command at all) means the frame was
*missed*, and the mirror keeps what it had, as hardware does. Then it simulates the frame and publishes its signals.
Between publishing and the next boundary it sleeps on the command stream (a futex wait, no spinning), so it sees
each command arrive and times the loop: *latency* is a command's arrival minus the publication of the signals it
answers, both read on this process's monotonic clock.

Two clocks:

* ``rate_hz > 0``: boundaries every ``1/rate_hz`` s on an absolute schedule. A frame whose simulation runs past its
  boundary is an *overrun* (the bench itself was too slow); the schedule then restarts from that frame.
* ``rate_hz = 0`` (*lock-step*): each frame waits for the command answering the previous one, up to
  ``command_timeout_s``; the bench runs as fast as both sides can. Nothing is missed unless the controller stalls.

A controller that dies is noticed at the first missed frame after it (its ``dm`` stream's writer is gone): the bench
says so once, holds the last command (status ``holding``) and keeps running; a new controller that creates the
``dm`` stream again is taken on (re-attached) at a frame boundary.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from po4ao.loop import AOLoop, Diagnostics
from po4ao.rtc import streams as st

END_OF_RUN = 2**62
"""``frame_id`` of the bench's last ``wfs`` publication: the run is over (its payload repeats the last signals)."""


@dataclass(frozen=True)
class ServeSettings:
    """How the bench is served."""

    frames: int
    """Frames to run after frame 0."""
    rate_hz: float = 0.0
    """Frame rate of the bench's clock; 0: lock-step (each frame waits for its command)."""
    seed: int = 0
    """The loop's reset seed (a simulator's turbulence and noise)."""
    command_timeout_s: float = 2.0
    """Lock-step: how long a frame waits for its command before it is missed."""
    connect_timeout_s: float = 120.0
    """How long the bench waits for a controller to attach (create ``P.dm``) before frame 0."""
    record_signals: bool = True
    """Keep every frame's signals and applied command (the run's telemetry)."""

    def __post_init__(self) -> None:
        if not (isinstance(self.frames, int) and 1 <= self.frames <= 10**7):
            raise ValueError(f"frames: must be an integer in [1, 1e7], got {self.frames!r:.40}")
        if not (math.isfinite(self.rate_hz) and 0 <= self.rate_hz <= 1e5):
            raise ValueError(f"rate_hz: must be in [0, 1e5] (0: lock-step), got {self.rate_hz}")
        for name in ("command_timeout_s", "connect_timeout_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 < v <= 3600):
                raise ValueError(f"{name}: must be in (0, 3600] s, got {v}")


@dataclass
class BenchRecord:
    """Per frame t = 0..frames of a served run (times on the bench's monotonic clock, s)."""

    tick: np.ndarray
    """When frame t's command was put on the mirror (t >= 1)."""
    scheduled: np.ndarray
    """When that should have been, on the bench's clock (NaN in lock-step)."""
    published: np.ndarray
    """When frame t's signals were published."""
    arrived: np.ndarray
    """When the first command answering frame t arrived (NaN: none did, or a newer one replaced it before the bench
    looked: the stream holds the newest command only)."""
    answered: np.ndarray
    """The frame whose signals the command applied at frame t answers (-1: the loop's initial command)."""
    missed: np.ndarray
    """Frame t+1 started without a command answering frame t (the mirror held an older one)."""
    residual_rms_nm: np.ndarray
    """The loop's true residual of frame t where it reports one (a simulator; NaN elsewhere): reports only."""
    signals: np.ndarray | None = None
    commands: np.ndarray | None = None
    """The command applied at frame t (the mirror's input), with ``signals`` when recorded."""
    events: list[dict[str, Any]] = field(default_factory=list)
    overruns: int = 0
    lost_at: int = -1
    """The first frame missed because the controller was gone (-1: never)."""

    def arrays(self) -> dict[str, np.ndarray]:
        out = {k: getattr(self, k) for k in ("tick", "scheduled", "published", "arrived", "answered", "missed", "residual_rms_nm")}
        if self.signals is not None and self.commands is not None:
            out["signals"], out["commands"] = self.signals, self.commands
        return out


class _Commands:
    """The bench's side of ``P.dm``: waits for commands, keeps the newest, notes arrivals; notices a lost controller
    (its process gone, its stream removed or broken by a write it died in) and re-attaches a new one."""

    def __init__(self, names: st.StreamNames, n_act: int, rec: BenchRecord, log: Callable[[str], None]) -> None:
        self.names, self.n_act, self.rec, self.log = names, n_act, rec, log
        self.dm: Any = None
        self.count = 0
        self.newest: np.ndarray | None = None
        self.newest_frame = -1
        self.published = -1
        """The last frame published: a command answering a later one is not this run's."""
        self.lost = False
        self._broken: str | None = None
        self._retry = 0.0
        self._refused = False

    def attach(self, timeout: float) -> None:
        self.dm = st.attach(self.names.dm, self.n_act, timeout)  # a dead controller's leftover does not count
        self.count = 0

    def wait(self, until: float, want: int | None = None) -> None:
        """Take the commands that arrive before ``until`` (monotonic s); return early once one answers ``want``."""
        while self.dm is not None and not self.lost:
            remaining = until - time.monotonic()
            if remaining <= 0:
                return
            try:
                self.dm.wait_for_count(after=self.count, timeout=remaining)
                pub = self.dm.read_publication()
            except TimeoutError:
                return
            except RuntimeError as exc:  # pyshmem: the writer died mid-write; unusable until rewritten
                self._broken = str(exc)
                self.lost_now(self.published)
                break
            now = time.monotonic()
            self.count = pub.count
            f = int(pub.frame_id)
            if not 0 <= f <= self.published:
                continue  # not an answer to this run's frames
            if not np.all(np.isfinite(pub.payload)):
                if not self._refused:
                    self._refused = True
                    self.log(f"frame {f}: a command with NaN or infinite values was refused (the mirror holds)")
                    self.rec.events.append({"frame": f, "event": "non-finite command refused"})
                continue
            if math.isnan(self.rec.arrived[f]):
                self.rec.arrived[f] = now
            if f > self.newest_frame:
                self.newest, self.newest_frame = pub.payload.astype(np.float64), f
            if want is not None and self.newest_frame >= want:
                return
        if self.lost:  # nothing to wait for: keep the clock (lock-step: hold at up to 50 frames/s)
            left = until - time.monotonic()
            time.sleep(max(0.0, left if want is None else min(left, 0.02)))

    def _gone(self) -> str | None:
        """Why the controller counts as lost, or None."""
        if self._broken is not None:
            return f"its command stream is broken ({self._broken})"
        if not self.dm.producer_alive():
            return f"pid {self.dm.creator_pid} exited"
        try:
            now = st.attach(self.names.dm, live=False)
        except st.StreamError:
            return "its command stream was removed"
        same = now.instance_id == self.dm.instance_id
        now.close()
        return None if same else "its command stream was replaced"

    def lost_now(self, frame: int) -> None:
        why = self._gone() if not self.lost else None
        if why is None:
            return
        self.lost = True
        if self.rec.lost_at < 0:
            self.rec.lost_at = frame
        self.log(f"controller lost at frame {frame} ({why}): the mirror holds the last command")
        self.rec.events.append({"frame": frame, "event": f"controller lost ({why}); holding the last command"})

    def check_alive(self, frame: int) -> None:
        """At a missed frame: is the controller gone? Then say so once (the mirror holds); later, look for a new
        one, and take the answer it may already have sent."""
        if self.dm is None:
            return
        self.lost_now(frame)
        if not self.lost or time.monotonic() < self._retry:
            return
        self._retry = time.monotonic() + 0.25
        try:
            dm = st.attach(self.names.dm, self.n_act)
        except st.StreamError:
            return
        if dm.instance_id == self.dm.instance_id:
            dm.close()
            return
        self.dm.close()
        self.dm, self.count, self.lost, self.newest_frame, self._broken = dm, 0, False, -1, None
        self.log(f"controller re-attached at frame {frame} (pid {dm.creator_pid})")
        self.rec.events.append({"frame": frame, "event": f"controller re-attached (pid {dm.creator_pid})"})
        self.wait(time.monotonic() + 1e-4)

    def close(self) -> None:
        if self.dm is not None:
            self.dm.close()


def serve(loop: AOLoop, names: st.StreamNames, settings: ServeSettings,
          log: Callable[[str], None] = print) -> BenchRecord:
    """Serve ``loop`` behind the streams ``names`` for ``settings.frames`` frames; returns the run's record. The
    bench's streams are removed when it ends (however it ends)."""
    n = settings.frames
    truth = loop if isinstance(loop, Diagnostics) else None
    signals = np.asarray(loop.reset(seed=settings.seed), dtype=np.float32)
    n_sig, n_act = signals.size, loop.model.n_actuators
    nan = np.full(n + 1, np.nan)
    rec = BenchRecord(tick=nan.copy(), scheduled=nan.copy(), published=nan.copy(), arrived=nan.copy(), answered=np.full(n + 1, -1),
                      missed=np.zeros(n + 1, dtype=bool), residual_rms_nm=nan.copy())
    if settings.record_signals:
        rec.signals = np.zeros((n + 1, n_sig), dtype=np.float32)
        rec.commands = np.zeros((n + 1, n_act), dtype=np.float32)
    wfs = st.create(names.wfs, n_sig)
    applied = st.create(names.applied, n_act)
    state = st.create(names.state, len(st.STATE_FIELDS), np.float64)
    commands = _Commands(names, n_act, rec, log)
    values = np.zeros(len(st.STATE_FIELDS))
    values[st.STATE_FIELDS.index("frames")] = n
    values[st.STATE_FIELDS.index("rate_hz")] = settings.rate_hz
    values[st.STATE_FIELDS.index("pid")] = os.getpid()
    values[st.STATE_FIELDS.index("lost_at")] = -1

    def publish_state(status: int, frame: int) -> None:
        values[0], values[1] = status, frame
        values[st.STATE_FIELDS.index("missed")] = int(rec.missed.sum())
        values[st.STATE_FIELDS.index("lost_at")] = rec.lost_at
        values[st.STATE_FIELDS.index("overruns")] = rec.overruns
        state.write(values, frame_id=frame)

    current = np.asarray(loop.command, dtype=np.float64)
    try:
        applied.write(current, frame_id=0)
        publish_state(st.STARTING, 0)
        commands.attach(settings.connect_timeout_s)
        log(f"controller attached (pid {commands.dm.creator_pid}); running {n} frames "
            + (f"at {settings.rate_hz:g} Hz" if settings.rate_hz else "in lock-step"))
        period = 1.0 / settings.rate_hz if settings.rate_hz else 0.0
        answered_now = -1
        t_start = time.monotonic()
        for t in range(n + 1):
            if t:
                # the frame boundary: the newest command goes on the mirror
                if period:
                    rec.scheduled[t] = t_start + t * period
                    commands.wait(rec.scheduled[t])
                else:
                    commands.wait(time.monotonic() + settings.command_timeout_s, want=t - 1)
                if commands.newest_frame < t - 1:
                    commands.check_alive(t - 1)  # a new controller's answer is taken with it
                    rec.missed[t - 1] = commands.newest_frame < t - 1
                rec.tick[t] = time.monotonic()
                if commands.newest is not None and commands.newest_frame > answered_now:
                    current, answered_now = commands.newest, commands.newest_frame
                rec.answered[t] = answered_now
                signals = np.asarray(loop.step(current), dtype=np.float32)
            # the command on the mirror first (a few microseconds), so that a controller woken by frame t's signals
            # finds frame t's applied command beside them; then the signals, what a frame's latency counts from; the
            # bookkeeping below is in the controller's time. Stamped before the write: the reader it wakes may run at
            # once on this core and delay this process
            if t:
                applied.write(current, frame_id=t)
            rec.published[t] = time.monotonic()
            wfs.write(signals, frame_id=t)
            commands.published = t
            if truth is not None:
                rec.residual_rms_nm[t] = float(truth.diagnostics().get("residual_rms_nm", np.nan))
            if rec.signals is not None and rec.commands is not None:
                rec.signals[t], rec.commands[t] = signals, current
            if t == 0:
                t_start = rec.published[0]
            elif period and rec.published[t] > t_start + (t + 1) * period:
                rec.overruns += 1  # the bench's own frame ran past the next boundary: restart the schedule here
                t_start = rec.published[t] - t * period
            publish_state(st.HOLDING if commands.lost else st.RUNNING, t)
        commands.wait(time.monotonic() + (period or min(settings.command_timeout_s, 0.2)), want=n)  # the last answer
        publish_state(st.DONE, n)
        wfs.write(signals, frame_id=END_OF_RUN)
    except BaseException:
        publish_state(st.FAILED, commands.published)
        raise
    finally:
        commands.close()
        for s in (wfs, applied, state):
            s.close()
        st.unlink((names.wfs, names.applied, names.state))
    return rec


def summarise(rec: BenchRecord, settings: ServeSettings) -> dict[str, Any]:
    """The served run's timing in one JSON-ready dict (milliseconds): latency (command arrival minus the
    publication it answers) median, p99, p99.9 and worst; the clock's jitter (each boundary's lateness against its
    schedule, and the spread of the periods); missed frames; overruns; and the true residual where known."""
    n = len(rec.published) - 1
    lat = (rec.arrived - rec.published)[np.isfinite(rec.arrived)] * 1e3

    def stats(x: np.ndarray) -> dict[str, float | None]:
        if x.size == 0:
            return {"median": None, "p99": None, "p999": None, "worst": None}
        return {"median": float(np.median(x)), "p99": float(np.percentile(x, 99)),
                "p999": float(np.percentile(x, 99.9)), "worst": float(np.max(x))}

    ticks = rec.tick[1:]
    periods = np.diff(ticks) * 1e3
    jitter: dict[str, Any] = {"period_ms": stats(periods), "period_std_ms": float(np.std(periods))
                              if periods.size else None}
    if settings.rate_hz:
        jitter["boundary_late_ms"] = stats((ticks - rec.scheduled[1:]) * 1e3)  # the wake-up's lateness
    missed = rec.missed[:n]
    before_loss = missed[: rec.lost_at] if rec.lost_at >= 0 else missed
    sim = (rec.published[1:] - rec.tick[1:]) * 1e3
    rms = rec.residual_rms_nm[np.isfinite(rec.residual_rms_nm)]
    return {"frames": n, "clock": f"{settings.rate_hz:g} Hz" if settings.rate_hz else "lock-step",
            "rate_hz": settings.rate_hz, "seed": settings.seed,
            "latency_ms": stats(lat), "answered_frames": int(lat.size), "jitter": jitter,
            "missed_frames": int(missed.sum()), "missed_fraction": float(missed.mean()) if n else 0.0,
            "missed_before_loss": int(before_loss.sum()), "controller_lost_at": rec.lost_at,
            "overruns": rec.overruns, "bench_frame_ms": stats(sim),
            "achieved_rate_hz": float(n / (rec.published[n] - rec.published[0])) if n else None,
            "residual_rms_nm": float(np.mean(rms)) if rms.size else None,
            "residual_rms_nm_last_quarter": float(np.mean(rms[-max(rms.size // 4, 1):])) if rms.size else None,
            "events": rec.events}
