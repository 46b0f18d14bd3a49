"""Where Algorithm 1's training rounds run: between the loop's frames, or in a learner process beside the loop.

* :class:`InlineLearning`: the round runs inside the call that closes an episode; the loop waits for it (the paper's
  simulations). Deterministic: the same seed gives the same numbers.
* :class:`ConcurrentLearning`: a learner process (``torch.multiprocessing``, spawn) holds a copy of the learner and
  the data set; it is sent whole episodes and trains while the loop goes on with the policy it has. Each round's
  result (the new :class:`~po4ao.control.po4ao.PolicySnapshot`, its hand-over check, the learner's state) comes back
  and is taken at a frame boundary. The loop side keeps a mirror of the learner and the data set (for checkpoints,
  and to restart a learner that died from where the last round left it).

On a simulated loop, the learner's real time is charged to the loop by a :class:`SimulatedClock`: a round that took
``s`` seconds is taken ``ceil(s * frame_rate / time_scale)`` frames after it started, and while it trains the
simulation is never let run ahead of the wall clock (it waits for the learner if it would). The frames in between are
driven by the previous version, as on a bench running at its frame rate.
"""

from __future__ import annotations

import math
import os
import pickle
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
import torch.multiprocessing as mp

from po4ao.control.po4ao.agent import PolicySnapshot
from po4ao.control.po4ao.buffer import EpisodeBuffer, Split
from po4ao.control.po4ao.trainer import PO4AOLearner, RoundStats


@dataclass
class RoundResult:
    """One training round as the loop receives it."""

    stats: RoundStats
    snapshot: PolicySnapshot
    episode: int
    """The newest episode the round trained on."""
    state: dict[str, Any] | None = None
    """The learner's state after the round (a learner process's, for the loop side's mirror)."""
    ready_frame: int = 0
    """The loop frame from which the loop may take it."""


@dataclass
class SimulatedClock:
    """A simulated loop's time: ``frame_rate_hz`` frames a second of the learner's time, slowed ``time_scale``
    times (2: a training second costs half the frames)."""

    frame_rate_hz: float
    time_scale: float = 1.0

    def frames(self, seconds: float) -> int:
        return math.ceil(seconds * self.frame_rate_hz / self.time_scale)

    def seconds(self, frames: int) -> float:
        return frames * self.time_scale / self.frame_rate_hz


class InlineLearning:
    """Rounds in the loop's thread: :meth:`submit` trains at once, :meth:`poll` hands the result back."""

    concurrent = False

    def __init__(self, learner: PO4AOLearner, buffer: EpisodeBuffer) -> None:
        self.learner, self.buffer = learner, buffer
        self.events: list[str] = []
        self._ready: list[RoundResult] = []

    def submit(self, obs: Any, act: Any, added: bool, episode: int, handover: bool, frame: int) -> None:
        if added:
            self.buffer.add_episode(obs, act)
        if self.learner.scale == 0.0:
            self.learner.set_scale(obs)
        stats = self.learner.train_round(self.buffer, handover=handover)
        self._ready.append(RoundResult(stats, self.learner.snapshot(), episode, ready_frame=frame))

    def poll(self, frame: int) -> list[RoundResult]:
        out, self._ready = self._ready, []
        return out

    def drain(self, timeout: float | None = None) -> list[RoundResult]:
        return self.poll(0)

    def close(self) -> None:
        pass


def _dumps(obj: Any) -> bytes:
    return pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)


Message = tuple[Any, Any, "Split | None", int, bool]
"""One episode for the learner: (obs or None, act or None, its split or None if not data, episode index, hand-over)."""


def _learner_main(conn: Any, threads: int) -> None:
    """The learner process: build the copy from the first message, then train one round per message received.

    One message is one round (the loop sends every episode waiting as one list, and only while this process is
    idle), so the two ends never write large messages to each other at the same time."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=threads)
    torch.set_num_threads(threads)
    try:
        init = pickle.loads(conn.recv_bytes())  # from the loop's process, over its own pipe
        learner = PO4AOLearner(**init["spec"])
        learner.load_state(init["learner"])
        buffer = EpisodeBuffer(**init["buffer_spec"])
        if init["data"] is not None:
            buffer.load_arrays(init["data"])
        buffer.rng.bit_generator.state = init["rng"]
        conn.send_bytes(_dumps(("ready", os.getpid())))
        while True:
            tag, scale, episodes = pickle.loads(conn.recv_bytes())
            if tag == "stop":
                return
            t0 = time.perf_counter()
            for obs, act, split, _, _ in episodes:
                if split is not None:
                    buffer.add_split(obs, act, split)
            if scale and not learner.scale:
                learner.scale = scale
            stats = learner.train_round(buffer, handover=any(m[4] for m in episodes))
            stats.seconds = time.perf_counter() - t0
            newest = max(m[3] for m in episodes)
            conn.send_bytes(_dumps(("round", stats, learner.snapshot(), learner.state(), newest)))
    except (EOFError, OSError):
        return  # the loop's process is gone


@dataclass
class _Busy:
    """The learner is training the round sent at this frame and wall time."""

    frame: int
    wall: float
    handover: bool
    """The round includes the hand-over episode (re-sent if the learner dies in it)."""


class ConcurrentLearning:
    """Rounds in a learner process beside the loop; the loop never waits for one (except to keep a simulated clock
    honest, :class:`SimulatedClock`).

    The episodes that end while a round trains wait on the loop's side and go to the learner together when it is
    free, as one round (a real learner starts its next round on every episode arrived by then).

    Parameters
    ----------
    learner, buffer
        The loop side's learner and data set: the learner process starts from them (and restarts from them), and
        they are kept up to date with every round received.
    clock
        A simulated loop's clock (None: a real loop, whose results are taken as soon as they arrive).
    threads
        torch and BLAS threads of the learner process.
    restarts
        How many times a learner that died is started again (at the next episode); 0: never.
    start_timeout
        Seconds to wait for a new learner process to be ready.
    """

    concurrent = True

    def __init__(self, learner: PO4AOLearner, buffer: EpisodeBuffer, clock: SimulatedClock | None = None,
                 threads: int = 1, restarts: int = 3, start_timeout: float = 120.0) -> None:
        self.learner, self.buffer, self.clock = learner, buffer, clock
        self.threads, self.restarts, self.start_timeout = int(threads), int(restarts), float(start_timeout)
        self.events: list[str] = []
        """What happened to the learner process (exits, restarts), for the training record."""
        self.starts = 0
        """Learner processes started (the first one and the restarts)."""
        self.process: Any = None
        self._conn: Any = None
        self._starting: float | None = None
        """Wall time a learner process was started that has not reported ready yet."""
        self._busy: _Busy | None = None
        self._arrived: list[RoundResult] = []
        self._outbox: list[tuple[Message, int]] = []
        """Episodes not yet sent, with their submit frame."""
        self._handover_due = False
        """A hand-over round was lost with a learner that died: the next round is one."""
        self._last_ready = 0
        self.start(wait=True)

    # -- the process ------------------------------------------------------------------------------------
    @property
    def alive(self) -> bool:
        return self.process is not None and self.process.is_alive()

    def start(self, wait: bool = True) -> None:
        """Start a learner process from the loop side's learner and data set (a dead one's replacement), and from
        the newest round received but not yet taken. ``wait``: until it is ready (else :meth:`poll` sees it)."""
        self.close()
        if self._arrived and self._arrived[-1].state is not None:
            self.learner.load_state(self._arrived[-1].state)  # newer than the mirror: the versions go on from it
        if any(m[4] for m, _ in self._outbox):
            self._handover_due = True
        self._outbox = []  # their episodes are in the data set the new process starts from
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe()
        b = self.buffer
        init = {"spec": self.learner.spec, "learner": self.learner.state(),
                "buffer_spec": {"k": b.k, "m": b.m, "members": b.members, "capacity_episodes": b.capacity,
                                "validation_fraction": b.validation_fraction, "device": self.learner.spec["device"]},
                "data": b.to_arrays() if len(b) else None,
                # its own stream for the batches (the loop's draws the splits), deterministic
                "rng": b.rng.bit_generator.jumped(self.starts + 1).state}  # type: ignore[attr-defined]
        proc = ctx.Process(target=_learner_main, args=(child, self.threads), name="po4ao-learner", daemon=True)
        proc.start()
        child.close()
        payload = _dumps(init)
        # the child reads it once torch is imported: a thread writes it, so the loop does not wait for that
        writer = threading.Thread(target=self._write_init, args=(parent, payload), daemon=True)
        writer.start()
        self.process, self._conn, self._starting = proc, parent, time.perf_counter()
        self.starts += 1
        if wait and (not parent.poll(self.start_timeout) or not self._ready()):
            code = proc.exitcode
            self._stop_process()
            raise RuntimeError(f"the learner process did not start within {self.start_timeout:g} s (exit code {code})")

    @staticmethod
    def _write_init(conn: Any, payload: bytes) -> None:
        try:
            conn.send_bytes(payload)
        except (OSError, BrokenPipeError):
            pass  # the process died at once: poll sees it

    def _ready(self) -> bool:
        """Read the new process's ready message."""
        try:
            tag = pickle.loads(self._conn.recv_bytes())[0]
        except (EOFError, OSError):
            return False
        self._starting = None
        return tag == "ready"

    def _stop_process(self) -> None:
        if self.process is not None:
            if self.process.is_alive():
                self.process.kill()
            self.process.join(5)
        if self._conn is not None:
            self._conn.close()
        self.process, self._conn, self._busy, self._starting = None, None, None, None

    def close(self) -> None:
        """Stop the learner process (rounds not yet received are lost; :meth:`drain` first to keep them)."""
        if self.process is None:
            return
        try:
            if self.process.is_alive() and self._starting is None:
                self._conn.send_bytes(_dumps(("stop", 0.0, [])))  # tiny: never blocks
                self.process.join(5)
        except (OSError, EOFError, BrokenPipeError):
            pass
        self._stop_process()

    def _died(self, frame: int) -> None:
        code = self.process.exitcode if self.process is not None else None
        if self._busy is not None and self._busy.handover:
            self._handover_due = True
        self.events.append(f"frame {frame}: the learner process exited (code {code}); the loop goes on with policy "
                           f"v{self.learner.version}, the last round received")
        self._stop_process()

    # -- the loop's side --------------------------------------------------------------------------------
    def submit(self, obs: Any, act: Any, added: bool, episode: int, handover: bool, frame: int) -> None:
        """Hand the learner an episode (it enters the loop side's data set at once); never waits for training."""
        if self.process is not None and not self.process.is_alive():
            self._died(frame)
        if self.process is None and self.starts <= self.restarts:
            try:
                self.start(wait=False)  # from the data set without this episode: the message below brings it
                self.events.append(f"frame {frame}: learner process restarted ({self.starts - 1} of "
                                   f"{self.restarts}) from policy v{self.learner.version} and {len(self.buffer)} "
                                   "episodes")
            except (OSError, RuntimeError) as exc:
                self.events.append(f"frame {frame}: the learner process could not be restarted ({exc})")
                self._stop_process()
        split: Split | None = self.buffer.add_episode(obs, act) if added else None
        if self.learner.scale == 0.0:
            self.learner.set_scale(obs)
        if self.process is None:
            return  # no restarts left: the data set grows, nothing trains
        self._outbox.append(((obs if added else None, act if added else None, split, episode, handover), frame))
        self._send(frame)

    def _send(self, frame: int) -> None:
        """Send the episodes waiting, as one round, if the learner is free (and, with a simulated clock, once the
        clock has reached the end of the round before)."""
        if not self._outbox or self._conn is None or self._busy is not None or self._starting is not None:
            return
        if self.clock is not None and frame < self._last_ready:
            return
        episodes = [m for m, _ in self._outbox]
        handover = self._handover_due or any(m[4] for m in episodes)
        if self._handover_due:
            obs, act, split, ep, _ = episodes[-1]
            episodes[-1] = (obs, act, split, ep, True)
        try:
            self._conn.send_bytes(_dumps(("round", self.learner.scale, episodes)))
        except (OSError, BrokenPipeError):
            self._died(frame)
            return
        self._outbox, self._handover_due = [], False
        start = frame if self.clock is None else max(frame, self._last_ready)
        self._busy = _Busy(start, time.perf_counter(), handover)

    def _receive(self, frame: int) -> None:
        try:
            tag, stats, snapshot, state, newest = pickle.loads(self._conn.recv_bytes())
        except (EOFError, OSError):
            self._died(frame)
            return
        busy = self._busy
        assert busy is not None and tag == "round"
        ready = busy.frame + self.clock.frames(stats.seconds) if self.clock is not None else frame
        self._last_ready = ready
        self._arrived.append(RoundResult(stats, snapshot, newest, state, ready))
        self._busy = None

    def _check(self, frame: int) -> None:
        """Read what the learner process has sent, and notice its death."""
        if self._conn is None:
            return
        if self._starting is not None:
            if self._conn.poll():
                if not self._ready():
                    self._died(frame)
                    return
            elif not self.process.is_alive() or time.perf_counter() - self._starting > self.start_timeout:
                self._died(frame)
                return
        if self._busy is not None and self._conn.poll():
            self._receive(frame)
        if self._busy is not None and not self.process.is_alive() and not self._conn.poll():
            self._died(frame)

    def poll(self, frame: int) -> list[RoundResult]:
        """The rounds the loop may take at ``frame`` (the learner's mirror is updated with each)."""
        self._check(frame)
        if self._busy is not None and self.clock is not None and self._conn is not None:
            # keep the simulated clock behind the wall clock while the learner trains
            ahead = self.clock.seconds(frame - self._busy.frame) - (time.perf_counter() - self._busy.wall)
            if ahead > 0 and self._conn.poll(ahead):
                self._check(frame)
        self._send(frame)
        return self._take(lambda r: r.ready_frame <= frame)

    def _take(self, ready: Callable[[RoundResult], bool]) -> list[RoundResult]:
        out = [r for r in self._arrived if ready(r)]
        self._arrived = [r for r in self._arrived if not ready(r)]
        for r in out:
            if r.state is not None:
                self.learner.load_state(r.state)
        return out

    def drain(self, timeout: float | None = None) -> list[RoundResult]:
        """Train every episode still waiting and wait for the rounds (at most ``timeout`` s in all); return all
        results not yet taken."""
        t0 = time.perf_counter()
        while self._conn is not None and (self._outbox or self._busy is not None or self._starting is not None):
            if timeout is not None and time.perf_counter() - t0 >= timeout:
                break
            self._check(self._last_ready)
            if self._busy is None and self._starting is None:
                self._send(max([self._last_ready] + [f for _, f in self._outbox]))
            elif self._conn is not None:
                self._conn.poll(0.5)
        return self._take(lambda r: True)
