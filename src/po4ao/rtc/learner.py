"""The learner beside a streamed PO4AO loop (``po4ao learn``): the loop's telemetry in, policy versions out.

It copies the controller's telemetry ring (:mod:`.ring`) in a thread of its own, so that no row is lost while a
round trains, and cuts it into the loop's episodes (frames ``kT .. kT + T``, as
:class:`~po4ao.rtc.streamed.StreamedPO4AO` counts them). An episode with a frame the ring lost is dropped whole (the
count is reported); one in which the supervisor recovered the loop is not data for the dynamics (it is kept only
while the data set is empty), as in :class:`~po4ao.control.po4ao.algorithm.PO4AOTraining`.

Each episode is written once, as it completes, by the copying thread (``data/episode-NNNNN.npz``: observations,
increments, whether it is data): the data set on disk grows by one file an episode, never rewritten. Then a round
trains (:meth:`PO4AOLearner.train_round`; the first one with the last warm-up episode in is the hand-over round). A learner slower than the loop (a round of
seconds on a CPU, against an episode of half a second at 1 kHz) does not queue a round per episode, which would fall
ever further behind: every episode that came while a round trained joins the data set, and one round trains on
them all, so a version is never more than about two rounds behind the loop. A version that passes its
hand-over check is published as a numpy step on observations (``versions/vNNNN.npz``, the step file, and
``vNNNN.f32``, its weights laid out for the loop's frame, :mod:`po4ao.rtc.versions`; then ``versions/latest.json``
names it) and the learner's state is written (``learner_state.pt``). ``learner_report.json`` holds the record, written
after every round (``ended: running``) and at the end.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from po4ao.config import Config, PO4AOConfig
from po4ao.control.po4ao.algorithm import may_offer
from po4ao.control.po4ao.state import build_learner
from po4ao.infra.io import atomic_write, atomic_write_text, save_npz
from po4ao.loop import LoopModel
from po4ao.rtc.ring import RingError, TelemetryReader
from po4ao.rtc.streamed import LATEST


class _Copier:
    """Copies the ring every ``poll_s`` in a thread, cuts it into episodes and writes each one as it completes
    (``data/episode-NNNNN.npz``): the disk takes one episode's write an episode, never a round's backlog at once
    (measured at 1 kHz: 430 episodes, 470 MB, written in one burst after the hand-over round, came with bursts of
    missed frames in the loop). The episodes wait in memory for the next round."""

    def __init__(self, reader: TelemetryReader, cutter: EpisodeCutter, grid: Any, n: int, folder: Path,
                 poll_s: float = 0.002) -> None:
        self.reader, self.cutter, self.grid, self.n, self.folder, self.poll_s = reader, cutter, grid, n, folder, poll_s
        self._lock = threading.Lock()
        self._episodes: list[tuple[int, np.ndarray, np.ndarray, bool]] = []
        self.error: BaseException | None = None
        """What ended the thread, if anything did (a disk error writing an episode): :meth:`take` raises it."""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="po4ao-ring", daemon=True)
        self._thread.start()

    def _cut(self) -> int:
        """Copy what the ring holds and keep the episodes it completes; the rows copied."""
        first, rows = self.reader.read()
        n = self.n
        done = []
        for k, ep in self.cutter.feed(first, rows) if len(rows) else ():
            obs = self.grid.to_image(ep[:, :n])
            act = self.grid.to_image(ep[:-1, n:2 * n])
            usable = not bool(np.any(ep[:-1, 2 * n + 1] > 0))
            save_npz(self.folder / f"episode-{k:05d}.npz", {"obs": obs, "act": act, "usable": np.array(usable)},
                     compressed=False)
            done.append((k, obs, act, usable))
        if done:  # one read's episodes together: a round does not split them
            with self._lock:
                self._episodes.extend(done)
        return len(rows)

    def _run(self) -> None:
        try:
            while not self._stop.wait(self.poll_s):
                self._cut()
        except BaseException as exc:  # noqa: BLE001 - handed to the main thread by take()
            self.error = exc

    def take(self) -> list[tuple[int, np.ndarray, np.ndarray, bool]]:
        """The episodes completed since the last call: (number, observations, increments, whether it is data)."""
        if self.error is not None:
            raise self.error
        with self._lock:
            out, self._episodes = self._episodes, []
        return out

    def close(self) -> None:
        """Stop the thread, then copy the last rows written (only once the thread is gone: the cutter and the
        reader are not shared)."""
        self._stop.set()
        self._thread.join(timeout=60.0)
        if not self._thread.is_alive() and self.error is None:
            self._cut()


class EpisodeCutter:
    """Rows (frame-numbered) -> whole episodes of ``T`` frames: ``(k, rows[kT .. kT + T])``. A gap drops the episode
    it falls in."""

    def __init__(self, frames: int) -> None:
        self.T = int(frames)
        self._start = 0
        self._rows: list[np.ndarray] = []
        self.dropped: list[int] = []
        """Episodes dropped for a gap in the ring."""

    def _expected(self) -> int:
        return self._start + len(self._rows)

    def feed(self, first: int, rows: np.ndarray) -> list[tuple[int, np.ndarray]]:
        done: list[tuple[int, np.ndarray]] = []
        if first > self._expected():  # frames lost: the episode they fall in is not whole
            if self._rows:
                self.dropped.append(self._start // self.T)
            nxt = -(-first // self.T) * self.T  # the next episode boundary at or after the gap
            self._rows, self._start = [], nxt
        for i, row in enumerate(rows):
            frame = first + i
            if frame < self._start:
                continue
            self._rows.append(row)
            if len(self._rows) == self.T + 1:  # the episode's T frames and the next one's first observation
                done.append((self._start // self.T, np.stack(self._rows)))
                self._rows, self._start = [self._rows[-1]], self._start + self.T
        return done


LEARNER_CAPACITY_EPISODES = 20
"""The learner's data set holds at most this many newest episodes where ``po4ao.capacity_episodes`` is 0 (a bench
training's "keep everything"): a learner fed by telemetry runs without end, and an ever-growing data set would hold
conditions long gone (measured on ``small`` after a change of winds: a data set of 5 episodes got back to its ratio
in 2,500 frames, one that kept the 15 episodes of the old winds in 3,000, and was 10 % behind after 8 episodes) and
grow the memory without bound."""


def learner_capacity(po4ao: PO4AOConfig) -> int:
    """The learner's data set size: ``po4ao.capacity_episodes``, or :data:`LEARNER_CAPACITY_EPISODES` where it is 0."""
    return int(po4ao.capacity_episodes) or LEARNER_CAPACITY_EPISODES


def run_learner(prefix: str, model: LoopModel, cfg: Config, gain: float, seed: int, out: Path,
                log: Callable[[str], None] = print, connect_timeout_s: float = 60.0,
                stop: threading.Event | None = None) -> dict[str, Any]:
    """Learn from the telemetry ring of the controller on ``prefix`` until it ends (its ring removed or its process
    gone) or ``stop`` is set (SIGTERM sets it); write ``out`` (see the module) and return the report."""
    import torch

    stop = stop or threading.Event()
    out.mkdir(parents=True, exist_ok=True)
    (out / "data").mkdir(exist_ok=True)
    (out / "versions").mkdir(exist_ok=True)
    bounded = replace(cfg.po4ao, capacity_episodes=learner_capacity(cfg.po4ao))
    learner, buffer = build_learner(model, bounded, seed, gain, 1, cfg.runtime.device)
    deadline = time.monotonic() + connect_timeout_s
    while True:
        try:
            reader = TelemetryReader(f"{prefix}.learner")
            break
        except RingError:
            if time.monotonic() > deadline or stop.is_set():
                raise
            time.sleep(0.05)
    log(f"learner attached to the telemetry of pid {reader.writer_pid} (pid {os.getpid()})")
    cutter = EpisodeCutter(cfg.po4ao.episode_frames)
    n, grid, W = model.n_actuators, model.grid, cfg.po4ao.warmup_episodes
    copier = _Copier(reader, cutter, grid, n, out / "data")
    rounds: list[dict[str, Any]] = []
    published: list[dict[str, Any]] = []
    episodes = 0
    t_start = time.monotonic()

    handed_over = False
    trained = 0

    def keep(obs: np.ndarray, act: np.ndarray, usable: bool) -> None:
        """An episode (on disk already) into the data set, if it is data."""
        nonlocal episodes
        if usable or len(buffer) == 0:
            buffer.add_episode(obs, act)
        if learner.scale == 0.0:
            learner.set_scale(obs)
        episodes += 1

    def train(last: int, count: int) -> None:
        """One round on the data set through episode ``last`` (``count`` episodes came since the last round); the
        hand-over round once the warm-up's last episode is in."""
        nonlocal handed_over, trained
        trained = episodes
        handover = not handed_over and last >= W - 1
        handed_over = handed_over or handover
        t0 = time.perf_counter()
        stats = learner.train_round(buffer, handover=handover)
        seconds = time.perf_counter() - t0
        check = stats.check
        rounds.append({"episode": last, "episodes": count, "handover": handover, "seconds": seconds,
                       "version": stats.version, "dynamics_loss": stats.dynamics_loss,
                       "policy_loss": stats.policy_loss, "check_ratio": None if check is None else check.ratio,
                       "passed": None if check is None else check.passed, "frame_when_done": reader.next})
        if may_offer(last, W, stats, published[-1]["version"] if published else None):
            assert check is not None  # (may_offer checked it)
            _publish(learner, model, out / "versions", stats.version, last, reader.next)
            published.append({"version": stats.version, "episode": last, "episode_end_frame": (last + 1) * cutter.T,
                              "published_at_frame": reader.next, "seconds_after_start": time.monotonic() - t_start})
            log(f"policy v{stats.version} published (episode {last}, check {check.ratio:.2f})")
        atomic_write(out / "learner_state.pt", lambda tmp: torch.save(learner.state(), tmp))
        write_report("running")

    def write_report(ended: str) -> dict[str, Any]:
        """The record so far (after every round: a learner killed in the next one leaves this one)."""
        report = {"episodes_kept": episodes, "episodes_trained": trained, "rounds_trained": len(rounds),
                  "capacity_episodes": bounded.capacity_episodes, "episodes_held": len(buffer),
                  "episodes_dropped": cutter.dropped, "frames_lost": reader.lost, "frames_read": reader.next,
                  "rounds": rounds, "published": published, "ended": ended,
                  "cpus": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
                  "round_seconds_median": float(np.median([r["seconds"] for r in rounds])) if rounds else None}
        atomic_write_text(out / "learner_report.json", json.dumps(report, indent=1, default=float) + "\n")
        return report

    ended = "stopped"
    try:
        while not stop.is_set():
            done = copier.take()
            for _, obs, act, usable in done:
                keep(obs, act, usable)
            if done and not stop.is_set():
                train(done[-1][0], len(done))  # behind the loop: one round on everything that came meanwhile
            if not done:
                if not reader.writer_alive():
                    ended = "the controller's process ended"
                    break
                time.sleep(0.01)
    finally:
        copier.close()
        if copier.error is None:
            for _, obs, act, usable in copier.take():  # on disk already: counted, and kept (no round trains them)
                keep(obs, act, usable)
        reader.close()
    return write_report(ended)


def _publish(learner: Any, model: LoopModel, folder: Path, version: int, episode: int, frame: int) -> None:
    """The learner's policy as a numpy step on observations (``vNNNN.npz``), then ``latest.json`` naming it."""
    from po4ao.rtc.export import numpy_step
    from po4ao.rtc.versions import save_version

    step = numpy_step(learner.snapshot(), model, "observation", policy=learner.policy)
    name = f"v{version:04d}.npz"
    atomic_write(folder / name, lambda tmp: step.save(tmp))  # the step file, for export and inspection
    save_version(step, folder / f"v{version:04d}.f32")  # what the loop reads: laid out for its frame
    atomic_write_text(folder / LATEST, json.dumps({"version": version, "episode": episode, "file": name,
                                                   "weights": f"v{version:04d}.f32", "frame": frame}) + "\n")


def stop_on_sigterm() -> threading.Event:
    """An event SIGTERM sets (the learner finishes the round it is in, writes its report and exits)."""
    event = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: event.set())
    return event
