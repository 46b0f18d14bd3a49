"""PO4AO at a real loop's rate: the frame in numpy under the supervisor, the learner in its own process, fed by
telemetry.

The controller's process runs :class:`StreamedPO4AO` (a :class:`~po4ao.control.Controller`, no torch): the warm-up's
noisy integrator, then the newest policy version under the supervisor, the integrator as its fallback, exactly as
:class:`~po4ao.control.po4ao.algorithm.PO4AOTraining` drives them. Each frame it writes one row to a telemetry ring
(:mod:`.ring`): the observation ``o_t``, the increment ``a_t`` the mirror got (the one sent, or, where its command
missed the boundary, what the bench's ``applied`` stream says it got instead: :meth:`StreamedPO4AO.amend_applied`,
the same amendment the step's history takes), the version that drove and whether the supervisor was recovering
the loop. A row is written two frames late, once that is known. It never waits for the learner.

The learner (:mod:`po4ao.rtc.learner`, ``po4ao learn``, started beside it) copies the ring, cuts it into the same
episodes, keeps each in its data set and on disk once, trains a round after each, and publishes a version that
passed its hand-over check as a numpy step file (``versions/vNNNN.npz``, then ``versions/latest.json``).
:class:`VersionMailbox` watches that folder from a thread of the controller's process and reads the step there
(its weights come laid out for the frame, :mod:`.versions`: 0.6-1.8 ms of work, most of it in numpy, where
building the step from its ``.npz`` held the interpreter's lock the frame needs for 5-16 ms), and the frame takes it
at a boundary without waiting (:meth:`Supervisor.offer`). A killed learner leaves the loop on its last version.
"""

from __future__ import annotations

import json
import threading
import time
from array import array
from pathlib import Path
from typing import Any

import numpy as np

from po4ao.config import PO4AOConfig, SupervisorConfig
from po4ao.control.supervisor import SupervisedLaw, supervise
from po4ao.control.warmup import warmup_fallback
from po4ao.loop import LoopModel
from po4ao.loop.grid import Gather
from po4ao.rtc.ring import TelemetryWriter
from po4ao.rtc.runtime import NumpyStep, StepFileError
from po4ao.rtc.supervised import NumpyPrimary, StepVersion
from po4ao.rtc.versions import load_version

LATEST = "latest.json"


def row_width(model: LoopModel) -> int:
    """A telemetry row: ``o_t`` and ``a_t`` (actuator vectors), the driving version, the recovery flag."""
    return 2 * model.n_actuators + 2


class VersionMailbox:
    """The learner's newest version, read from ``folder`` by a thread of this process and built there; the frame
    takes it with :meth:`take` (a reference swap, no wait, no file read)."""

    def __init__(self, folder: Path, poll_s: float = 0.02) -> None:
        self.folder, self.poll_s = Path(folder), float(poll_s)
        self._ready: StepVersion | None = None
        self._seen = -1
        self.received: list[dict[str, Any]] = []
        """Every version built here: its number, the episode it was trained through, when it arrived (s)."""
        self.errors: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="po4ao-versions", daemon=True)
        self._thread.start()

    def _watch(self) -> None:
        from po4ao.infra.threads import ordinary

        ordinary()  # this thread only: the loop's thread keeps its real-time priority (Linux schedules threads)
        latest = self.folder / LATEST
        while not self._stop.wait(self.poll_s):
            try:
                meta = json.loads(latest.read_text())
                version = int(meta["version"])
            except (OSError, ValueError, KeyError, TypeError):
                continue  # not there yet, or being replaced
            if version <= self._seen:
                continue
            self._seen = version
            try:
                weights = meta.get("weights")
                step = (load_version(self.folder / str(weights)) if weights
                        else NumpyStep.load(self.folder / str(meta["file"])))
            except (StepFileError, OSError) as exc:
                self.errors.append(f"v{version}: {exc}")
                continue
            except Exception as exc:  # noqa: BLE001 - a version that breaks the reader must not end the watch
                self.errors.append(f"v{version}: {type(exc).__name__}: {str(exc)[:200]}")
                continue
            self.received.append({"version": version, "episode": int(meta.get("episode", -1)),
                                  "arrived_s": time.monotonic()})
            self._ready = StepVersion(step, version)

    def take(self) -> StepVersion | None:
        ready, self._ready = self._ready, None
        return ready

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)


class StreamedPO4AO(SupervisedLaw):
    """Algorithm 1's behaviour in the loop, torch-free: warm-up, then the learner's versions under the supervisor.
    Implements :class:`~po4ao.control.Controller` (run it in a :class:`~po4ao.control.controllers.LoopController`).

    ``writer``: the telemetry ring (None: no learner is fed); ``mailbox``: where the learner's versions come from.
    """

    name = "po4ao"

    def __init__(self, model: LoopModel, cfg: PO4AOConfig, supervisor: SupervisorConfig, gain: float, seed: int,
                 writer: TelemetryWriter | None, mailbox: VersionMailbox | None) -> None:
        self.model, self.cfg, self.gain = model, cfg, float(gain)
        self.primary = NumpyPrimary(None, model.grid, k=cfg.history_obs, m=cfg.history_act)
        self.supervisor = supervise(self.primary, model, supervisor, gain)
        self.writer, self.mailbox = writer, mailbox
        self.noise_rng = np.random.default_rng([seed, 1, 7])
        self.frame_versions = array("i")
        """Per frame: the version that drove it (-1: the integrator)."""
        self.offers: list[dict[str, int]] = []
        """Every version offered: its number and the frame (since the start) it was offered at."""
        self.frame = 0
        self.episode = 0
        self._rows = np.zeros((2, row_width(model)), np.float32)
        """Frame f's row is written at frame f + 2: by then the bench has said whether its increment was applied
        on time (:meth:`amend_applied`, after frame f + 1's command)."""
        self._gather = Gather(model.grid)
        self._interventions = 0
        self._flushed = False
        self._begin_episode()

    def reset(self) -> None:
        self.supervisor.reset()

    # -- the frame ------------------------------------------------------------------------------------------
    def _begin_episode(self) -> None:
        self.supervisor.set_fallback(*warmup_fallback(self.episode, self.cfg.warmup_episodes, self.cfg.warmup_noise,
                                                      self.gain, self.model.projection, self.model.grid, self.noise_rng))

    def act(self, obs: np.ndarray) -> np.ndarray:
        sup = self.supervisor
        if self.frame and self.frame % self.cfg.episode_frames == 0:
            self.episode += 1
            self._begin_episode()
        if self.mailbox is not None:
            version = self.mailbox.take()
            if version is not None and version.version != self.primary.version:
                sup.offer(version)
                self.offers.append({"version": version.version, "frame": self.frame})
        action = sup.act(obs)
        driving = -1 if sup.fallback_frames[-1] else int(self.primary.version)
        self.frame_versions.append(driving)
        if self.writer is not None:
            n = self.model.n_actuators
            row = self._rows[self.frame % 2]
            if self.frame >= 2:
                self.writer.write(row)  # frame - 2's, amended where its command was late
            interventions = sup.recaptures + sup.recoveries
            self._gather.vector(obs, row[:n])
            self._gather.vector(action, row[n:2 * n])
            row[2 * n] = driving
            row[2 * n + 1] = float(interventions != self._interventions or sup.recovering)
            self._interventions = interventions
        self.frame += 1
        return action

    def flush(self) -> None:
        """Write the rows still held back (the last two frames'), as they stand: once, at the end of a run (a row
        written after them would be numbered wrong)."""
        if self.writer is not None and not self._flushed:
            for frame in range(max(self.frame - 2, 0), self.frame):
                self.writer.write(self._rows[frame % 2])
            self._flushed = True

    def amend_applied(self, increment: np.ndarray) -> None:
        """The previous frame's increment as the mirror got it: into the step's history and its telemetry row."""
        super().amend_applied(increment)
        if self.writer is not None and self.frame >= 2:
            n = self.model.n_actuators
            self._gather.vector(increment, self._rows[self.frame % 2][n:2 * n])

    def summary(self) -> dict[str, Any]:
        """The supervisor's record, the versions offered, and what each drove."""
        versions = np.asarray(self.frame_versions)
        return {**self.supervisor.summary(), "offers": list(self.offers),
                "frames_by_policy": int(np.sum(versions >= 0)), "frames_by_integrator": int(np.sum(versions < 0)),
                "episodes": self.episode + 1}
