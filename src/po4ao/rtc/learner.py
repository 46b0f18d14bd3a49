"""The learner beside a streamed PO4AO loop (``po4ao learn``): the loop's telemetry in, policy versions out.

It copies the controller's telemetry ring (:mod:`.ring`) in a thread of its own, so that no row is lost while a
round trains, and cuts it into the loop's episodes (frames ``kT .. kT + T``, as
:class:`~po4ao.rtc.streamed.StreamedPO4AO` counts them). An episode with a frame the ring lost is dropped whole (the
count is reported); one in which the supervisor recovered the loop is not data for the dynamics (it is kept only
while the data set is empty), as in :class:`~po4ao.control.po4ao.algorithm.PO4AOTraining`.

Each episode is written once, as ``data/episode-NNNNN.npz`` (observations, increments, whether it was data): the
data set on disk grows by one file an episode, never rewritten. After each episode a round trains
(:meth:`PO4AOLearner.train_round`; the last warm-up episode's is the hand-over round); a version that passes its
hand-over check is published as a numpy step on observations (``versions/vNNNN.npz``, then ``versions/latest.json``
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
from pathlib import Path
from typing import Any

import numpy as np

from po4ao.config import Config
from po4ao.control.po4ao.algorithm import may_offer
from po4ao.control.po4ao.state import build_learner
from po4ao.infra.io import atomic_write, atomic_write_text, save_npz
from po4ao.loop import LoopModel
from po4ao.rtc.ring import RingError, TelemetryReader
from po4ao.rtc.streamed import LATEST


class _Copier:
    """Copies the ring every ``poll_s`` in a thread: rows wait in memory for the episode cutter."""

    def __init__(self, reader: TelemetryReader, poll_s: float = 0.002) -> None:
        self.reader, self.poll_s = reader, poll_s
        self._lock = threading.Lock()
        self._chunks: list[tuple[int, np.ndarray]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="po4ao-ring", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.poll_s):
            first, rows = self.reader.read()
            if len(rows):
                with self._lock:
                    self._chunks.append((first, rows))

    def take(self) -> list[tuple[int, np.ndarray]]:
        with self._lock:
            out, self._chunks = self._chunks, []
        return out

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        first, rows = self.reader.read()  # the last rows written
        if len(rows):
            self._chunks.append((first, rows))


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
    learner, buffer = build_learner(model, cfg.po4ao, seed, gain, 1, cfg.runtime.device)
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
    copier = _Copier(reader)
    cutter = EpisodeCutter(cfg.po4ao.episode_frames)
    n, grid, W = model.n_actuators, model.grid, cfg.po4ao.warmup_episodes
    rounds: list[dict[str, Any]] = []
    published: list[dict[str, Any]] = []
    episodes = 0
    t_start = time.monotonic()

    def handle(k: int, rows: np.ndarray) -> None:
        nonlocal episodes
        obs = grid.to_image(rows[:, :n])
        act = grid.to_image(rows[:-1, n:2 * n])
        usable = not bool(np.any(rows[:-1, 2 * n + 1] > 0))
        added = usable or len(buffer) == 0
        save_npz(out / "data" / f"episode-{k:05d}.npz", {"obs": obs, "act": act, "usable": np.array(usable),
                                                       "added": np.array(added)}, compressed=False)
        if added:
            buffer.add_episode(obs, act)
        if learner.scale == 0.0:
            learner.set_scale(obs)
        t0 = time.perf_counter()
        stats = learner.train_round(buffer, handover=k == W - 1)
        seconds = time.perf_counter() - t0
        check = stats.check
        rounds.append({"episode": k, "seconds": seconds, "version": stats.version, "dynamics_loss": stats.dynamics_loss,
                       "policy_loss": stats.policy_loss, "check_ratio": None if check is None else check.ratio,
                       "passed": None if check is None else check.passed, "added": added,
                       "frame_when_done": reader.next})
        episodes += 1
        if may_offer(k, W, stats, published[-1]["version"] if published else None):
            assert check is not None  # (may_offer checked it)
            _publish(learner, model, out / "versions", stats.version, k, reader.next)
            published.append({"version": stats.version, "episode": k, "episode_end_frame": (k + 1) * cutter.T,
                              "published_at_frame": reader.next, "seconds_after_start": time.monotonic() - t_start})
            log(f"policy v{stats.version} published (episode {k}, check {check.ratio:.2f})")
        atomic_write(out / "learner_state.pt", lambda tmp: torch.save(learner.state(), tmp))
        write_report("running")

    def write_report(ended: str) -> dict[str, Any]:
        """The record so far (after every round: a learner killed in the next one leaves this one)."""
        report = {"episodes_trained": episodes, "episodes_dropped": cutter.dropped, "frames_lost": reader.lost,
                  "frames_read": reader.next, "rounds": rounds, "published": published, "ended": ended,
                  "round_seconds_median": float(np.median([r["seconds"] for r in rounds])) if rounds else None}
        atomic_write_text(out / "learner_report.json", json.dumps(report, indent=1, default=float) + "\n")
        return report

    ended = "stopped"
    try:
        while not stop.is_set():
            chunks = copier.take()
            for first, rows in chunks:
                for k, episode in cutter.feed(first, rows):
                    handle(k, episode)
                    if stop.is_set():
                        break
            if not chunks:
                if not reader.writer_alive():
                    ended = "the controller's process ended"
                    break
                time.sleep(0.01)
    finally:
        copier.close()
        reader.close()
    return write_report(ended)


def _publish(learner: Any, model: LoopModel, folder: Path, version: int, episode: int, frame: int) -> None:
    """The learner's policy as a numpy step on observations (``vNNNN.npz``), then ``latest.json`` naming it."""
    from po4ao.rtc.export import numpy_step

    step = numpy_step(learner.snapshot(), model, "observation", policy=learner.policy)
    name = f"v{version:04d}.npz"
    atomic_write(folder / name, lambda tmp: step.save(tmp))
    atomic_write_text(folder / LATEST, json.dumps({"version": version, "episode": episode, "file": name,
                                                   "frame": frame}) + "\n")


def stop_on_sigterm() -> threading.Event:
    """An event SIGTERM sets (the learner finishes the round it is in, writes its report and exits)."""
    event = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: event.set())
    return event
