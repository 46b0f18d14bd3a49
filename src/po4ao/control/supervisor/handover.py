"""The hand-over between the fallback and the primary: who drives, and what a version must do to keep driving.

The primary is any learned controller with the :class:`Supervisable` methods (PO4AO's agent, the EOF, a numpy step).

A version is *offered* (it passed a check), starts on *probation* at the next chance, and is *accepted* when its
mean observed power over ``probation_frames`` is at most ``probation_ratio`` times the integrator's level. A *trip*
hands the loop back in the same frame. Before any version was accepted, only a new version may try again; once the
hand-over was earned, the tripped version is given back after a hold-off (``holdoff_frames``) that doubles with each
further trip of that version. The frame's checks and the loop itself are :mod:`.core`'s.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Protocol

import numpy as np

from po4ao.config import SupervisorConfig


class Supervisable(Protocol):
    """What the supervisor needs from a learned controller (PO4AO's agent implements it)."""

    name: str
    version: int

    def reset(self) -> None: ...

    def propose(self, obs: np.ndarray) -> np.ndarray:
        """The action for ``o_t``; the observation enters the history, the action does not (yet)."""

    def commit(self, action: np.ndarray) -> None:
        """The action actually applied after :meth:`propose` (the proposal, or the fallback's)."""

    def observe(self, obs: np.ndarray, action: np.ndarray) -> None:
        """A frame another controller drove (history only)."""

    def load(self, snapshot: Any) -> None:
        """Load a new policy version."""

    # optional: ``ready`` (bool), False while the primary cannot drive yet after a reset (no probation starts);
    # ``conditions_changed()``, called when the supervisor measures the integrator's level anew because the loop
    # holds above it (the data of the conditions before are stale: the EOF forgets its rolling buffer)


FALLBACK, PROBATION, ACCEPTED = "fallback", "probation", "accepted"
"""Who drives: the fallback, or the primary on probation or accepted. A recovery is a fallback frame."""


@dataclass(frozen=True)
class Trip:
    """One hand-back to the integrator."""

    frame: int
    reason: str
    version: int
    mode: str
    """``probation`` or ``accepted``: what the primary was doing when it tripped."""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class HandOver:
    """Who drives (:attr:`mode`), the versions offered and failed, the trips and their hold-offs, the probation's
    sums and the running mean of the observed power a driving primary is judged on.

    ``events`` is the supervisor's log of (frame, text); the hand-over appends its changes of driver to it.
    """

    def __init__(self, cfg: SupervisorConfig, events: list[tuple[int, str]]) -> None:
        self.cfg, self.events = cfg, events
        self.mode = FALLBACK
        self.trips: list[Trip] = []
        self.accepted_once = False
        """The hand-over was earned once (in this run, or in training: :func:`~po4ao.control.supervisor.supervise`)."""
        self.offered: int | None = None
        """The version last offered (None: none yet, the primary may not drive)."""
        self.failed: int | None = None
        """The version that tripped last."""
        self.trip_count = 0
        """Trips of the loaded version since it was offered or accepted (the hold-off doubles with each)."""
        self.holdoff_until = 0
        """Frame before which a tripped version, once the hand-over was earned, may not drive again."""
        self.ema = 0.0
        """The running mean (time constant ``ema_frames``) of the observed power while the primary drives."""
        self._prob_sum, self._prob_n = 0.0, 0

    def reset(self) -> None:
        """A new run: the fallback drives; versions, trips and the hand-over earned are kept."""
        self.mode = FALLBACK
        self.ema = 0.0
        self._prob_sum, self._prob_n = 0.0, 0

    def offer(self, version: int, frame: int, level: float | None) -> None:
        """``version`` was loaded: its trips start from none, and if the primary drives it starts its probation."""
        self.offered = version
        self.trip_count = 0
        if self.mode != FALLBACK:
            self.start_probation(version, frame, self.mode, level)

    def may_try(self, frame: int) -> bool:
        """The offered version may take the loop (the loop's own conditions aside, :meth:`Supervisor._may_drive`):
        one that has not failed, or a failed one after its hold-off once the hand-over was earned."""
        if self.offered is None:
            return False
        if self.failed != self.offered:
            return True
        return self.accepted_once and frame >= self.holdoff_until

    def start_probation(self, version: int, frame: int, previous: str, level: float | None) -> None:
        """``version`` drives on probation from ``frame``; its running mean starts at the integrator's ``level``."""
        self.mode = PROBATION
        self._prob_sum, self._prob_n = 0.0, 0
        self.ema = level or 0.0
        self.events.append((frame, f"probation of policy v{version} (from {previous})"))

    def track(self, power: float, ref: float) -> None:
        """This frame's observed ``power`` into the running mean, capped at a spike (``spike_ratio`` x ``ref``)."""
        self.ema += (min(power, self.cfg.spike_ratio * ref) - self.ema) / self.cfg.ema_frames

    def trip(self, frame: int, reason: str, version: int) -> None:
        """Hand the loop back: logged, the version failed, its hold-off doubled."""
        self.trips.append(Trip(frame, reason, version, self.mode))
        self.events.append((frame, f"trip ({reason}) of policy v{version}: integrator drives"))
        self.failed = version
        self.trip_count += 1
        self.holdoff_until = frame + self.cfg.holdoff_frames * 2 ** (self.trip_count - 1)
        self.mode = FALLBACK

    def probation_step(self, power: float, ref: float, frame: int, version: int) -> str | None:
        """A probation frame of observed ``power`` against the integrator's level ``ref``; at the last, the version
        is accepted, or the reason it failed is returned (the caller trips it, as on any other reason)."""
        self._prob_sum += power
        self._prob_n += 1
        if self._prob_n < self.cfg.probation_frames:
            return None
        ratio = self._prob_sum / self._prob_n / ref
        if self.cfg.enabled and ratio > self.cfg.probation_ratio:
            return f"probation ({ratio:.2f}x the integrator's power)"
        self.mode = ACCEPTED
        self.accepted_once = True
        self.trip_count = 0
        self.events.append((frame, f"policy v{version} accepted ({ratio:.2f}x the integrator's power)"))
        return None
