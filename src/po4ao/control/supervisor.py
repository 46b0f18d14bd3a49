"""A safety supervisor between a learned controller and the mirror.

It runs the loop as one :class:`~po4ao.control.Controller` and decides, frame by frame, who drives: the
learned controller (the *primary*, e.g. PO4AO) or the integrator (the *fallback*). Because both output
*differential* commands (``v_t = leak v_{t-1} + a_t``), switching between them in the middle of a frame is
bumpless: the mirror keeps its shape and only the increment changes hands.

What it watches, using only what a real-time computer has (the observation ``o_t``, the actions and the
command it sent; never simulation truth):

* the proposed action: non-finite values, an RMS far beyond the integrator's, a command beyond the stroke
  or with an RMS far beyond the integrator's command (when the command is known);
* the observed residual power ``||o_t||^2``: one frame far above the integrator's level (a spike), or a
  running mean (time constant ``ema_frames``) above ``trip_ratio`` times that level (a slow divergence).

The integrator's level is the mean ``||o_t||^2`` over the last frames the *plain* integrator drove (no
exploration noise); it is ready once the loop has been closed for a while after a reset.

Hand-over: the primary drives only after it is *offered* a policy version that has passed a check
(:meth:`offer`), then on probation for ``probation_frames``: it is accepted if its mean residual power is at
most ``probation_ratio`` times the integrator level. A trip hands the loop back in the same frame and is
logged with its reason. When the command is known, a trip also puts the mirror back on the last *good*
command, if that is at most ``restore_frames`` old and the mirror has walked off from it: the learned actions
since then, which may have left the residual beyond the integrator's capture range, are undone in one frame.
Good: its measurement (``delay_frames - 1`` frames later) showed at most ``trip_ratio`` times the integrator
level, and it was reached from the previous good command by a move the integrator's own command makes over as
many frames (within ``restore_ratio``): a pyramid's measurement alone can look fine while the mirror walks
off. Before any version has been accepted, only a new version can try again; after the hand-over has been
earned once, the loaded version is given back after a hold-off that doubles with every further trip of that
version (or earlier, when a new version is offered).
"""

from __future__ import annotations

from collections import deque
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import numpy as np

from ..config import SupervisorConfig
from .base import Controller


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


FALLBACK, PROBATION, ACCEPTED = "fallback", "probation", "accepted"


class Supervisor:
    """Runs ``primary`` under watch, ``fallback`` otherwise. Implements :class:`~po4ao.control.Controller`.

    Parameters
    ----------
    primary, fallback
        The learned controller and the integrator (any controller; see :meth:`set_fallback`).
    cfg
        Thresholds (:class:`~po4ao.config.SupervisorConfig`).
    stroke_nm, leak
        The mirror's stroke (nm of optical path) and the loop's leak, to predict the command.
    delay_frames
        The loop's delay: the observation of frame t measures the command sent ``delay_frames - 1`` frames
        earlier, which tells which command a good measurement vouches for.
    """

    def __init__(self, primary: Supervisable, fallback: Controller, cfg: SupervisorConfig, stroke_nm: float,
                 leak: float = 1.0, delay_frames: int = 2) -> None:
        self.primary, self.fallback, self.cfg = primary, fallback, cfg
        self.name = primary.name
        self.stroke_nm, self.leak = float(stroke_nm), float(leak)
        self.delay = int(delay_frames)
        self.restores = 0
        """Trips on which the mirror was put back on the last good command."""
        self.fallback_clean = True
        self.trips: list[Trip] = []
        self.events: list[tuple[int, str]] = []
        """(frame, text) of every change of driver, for the log."""
        self.fallback_frames: list[bool] = []
        """Per frame since construction: True where the fallback drove."""
        self.frame = 0
        self.accepted_once = False
        self._refs: deque[float] = deque(maxlen=cfg.reference_frames)
        self._cmd_refs: deque[float] = deque(maxlen=cfg.reference_frames)
        self._offered: int | None = None
        self._failed: int | None = None
        self._trip_count = 0
        self._holdoff_until = 0
        self.primed_level: float | None = None
        """An integrator level (nm^2) measured earlier, used until this run has measured its own."""
        self.initial_command_nm: np.ndarray | None = None
        """The command at a reset without one (None: unknown, and the command checks are off)."""
        self.reset()

    # -- set-up -------------------------------------------------------------------------------------
    def reset(self, command_nm: np.ndarray | None = None) -> None:
        """A new run (open loop): the integrator closes it, the reference is measured anew."""
        self.primary.reset()
        self.fallback.reset()
        self.mode = FALLBACK
        if command_nm is None:
            command_nm = self.initial_command_nm
        self._command = None if command_nm is None else np.asarray(command_nm, dtype=np.float64).copy()
        self._safe_command = None if self._command is None else self._command.copy()
        # (frame since reset, command after it; -1: the reset's) of the commands sent, newest last, and the last
        # command a measurement vouched for, with the frame of that measurement
        self._sent: deque[tuple[int, np.ndarray]] = deque([] if self._command is None else [(-1, self._command.copy())],
                                                          maxlen=self.delay)
        self._good: tuple[int, int, np.ndarray] | None = None
        # The plain integrator's motion (the turbulence's share of a change), kept as it comes so that a query
        # costs no vector work: its last commands (count, frame, command) and, per lag up to the largest a restore
        # asks for, (count of the earlier command, ||v_j - v_i||^2) of its pairs; the window is the last
        # reference_frames commands it sent
        self._max_lag = self.cfg.restore_frames + self.delay - 1
        self._recent: deque[tuple[int, int, np.ndarray]] = deque(maxlen=self._max_lag)
        self._moves: dict[int, deque[tuple[int, float]]] = {}
        self._remembered = 0
        self._hold = 0
        """Frames left whose measurement is of a command the last restore undid: the fallback holds."""
        self._refs.clear()
        self._cmd_refs.clear()
        self._since_reset = 0
        self._ema = 0.0
        self._prob_sum, self._prob_n = 0.0, 0

    def set_fallback(self, controller: Controller, clean: bool = True) -> None:
        """Swap the fallback (e.g. the warm-up's noisy integrator). Only frames of a ``clean`` fallback (no
        exploration noise) feed the integrator level."""
        self.fallback, self.fallback_clean = controller, clean

    def offer(self, snapshot: Any) -> None:
        """A policy version that passed its check: load it; it goes on probation at the next chance."""
        self.primary.load(snapshot)
        self._offered = self.primary.version
        self._trip_count = 0
        if self.mode != FALLBACK:
            self._start_probation(self.mode)

    # -- state --------------------------------------------------------------------------------------
    @property
    def reference(self) -> float | None:
        """The integrator's mean ``||o_t||^2`` (nm^2), or None while it is not measured yet."""
        ready = self._since_reset >= 2 * self.cfg.reference_frames and len(self._refs) == self.cfg.reference_frames
        return float(np.mean(self._refs)) if ready else self.primed_level

    @property
    def driving(self) -> str:
        return self.mode

    def _start_probation(self, previous: str) -> None:
        self.mode = PROBATION
        self._prob_sum, self._prob_n = 0.0, 0
        self._ema = self.reference or 0.0
        self.events.append((self.frame, f"probation of policy v{self.primary.version} (from {previous})"))

    def _may_drive(self) -> bool:
        if self.reference is None or self._offered is None:
            return False
        if self._failed != self._offered:
            return True  # a version that has not failed yet
        return self.accepted_once and self.frame >= self._holdoff_until

    def _trip(self, reason: str) -> None:
        v = self.primary.version
        self.trips.append(Trip(self.frame, reason, v, self.mode))
        self.events.append((self.frame, f"trip ({reason}) of policy v{v}: integrator drives"))
        self._failed = v
        self._trip_count += 1
        self._holdoff_until = self.frame + self.cfg.holdoff_frames * 2 ** (self._trip_count - 1)
        self.mode = FALLBACK

    # -- the loop -----------------------------------------------------------------------------------
    def _check(self, obs_power: float, action: np.ndarray, ref: float) -> str | None:
        cfg = self.cfg
        if not np.all(np.isfinite(action)):
            return "non-finite action"
        if not cfg.enabled:
            return None
        if obs_power > cfg.spike_ratio * ref:
            return "residual spike"
        if self._ema > cfg.trip_ratio * ref:
            return "residual power"
        if float(np.sum(np.square(action, dtype=np.float64))) > cfg.action_ratio**2 * ref:
            return "action size"
        if self._command is not None:
            nxt = self.leak * self._command + action
            if float(np.max(np.abs(nxt))) > cfg.stroke_fraction * self.stroke_nm:
                return "stroke"
            if self._cmd_refs and float(np.sum(np.square(nxt))) > cfg.command_ratio**2 * float(np.mean(self._cmd_refs)):
                return "command size"
        return None

    def _advance_command(self, action: np.ndarray) -> None:
        """The command the mirror now holds (as the environment applies it: leak, then the stroke clip)."""
        if self._command is not None:
            self._command = np.clip(self.leak * self._command + action, -self.stroke_nm, self.stroke_nm)
            self._sent.append((self._since_reset, self._command))  # never changed in place: no copy

    def _vouch(self, obs_power: float) -> None:
        """A measurement at the integrator's level vouches for the command it measured, if that command was
        reached from the last good one by a usual move. A pyramid's optical gain collapses at large residuals,
        so its measurement alone can look fine while the mirror walks off: the chain of usual moves keeps a
        walked-off command from being vouched for (until ``restore_frames`` have passed and the chain starts
        anew)."""
        ref = self.reference
        if ref is None or len(self._sent) < self.delay or obs_power > self.cfg.trip_ratio * ref:
            return
        index, command = self._sent[0]
        chain = self._good is not None and self._since_reset - self._good[0] <= self.cfg.restore_frames
        if chain and self._walked_off(index, command) is not None:
            return
        self._good = (self._since_reset, index, command)

    def _walked_off(self, index: int, command: np.ndarray) -> float | None:
        """How far ``command`` (sent at frame ``index``) has moved from the last good one, in units of the
        integrator's usual move over as many frames, if beyond ``restore_ratio``; else None."""
        assert self._good is not None
        _, good_index, good = self._good
        usual = self._integrator_motion(index - good_index)
        walked = float(np.sum(np.square(command - good)))
        if usual is None or walked <= self.cfg.restore_ratio**2 * usual:
            return None
        return float(np.sqrt(walked / usual))

    def _recovery(self, reason: str) -> np.ndarray | None:
        """The action that puts the mirror back after a trip, or None to hand over bumpless."""
        if self._command is None:
            return None
        target = None
        if self._good is not None and self._since_reset - self._good[0] <= self.cfg.restore_frames:
            lag = self._since_reset - 1 - self._good[1]  # frames between the good command and the present one
            moved = self._walked_off(self._since_reset - 1, self._command)
            if moved is not None:
                target = self._good[2]
                self.restores += 1
                text = (f"mirror restored to the command of {lag} frames ago "
                        f"(it had moved {moved:.1f}x the integrator's usual)")
                self.events.append((self.frame, text))
        if target is None and reason == "stroke" and self._safe_command is not None:
            # a saturated mirror goes back to the last command the integrator left
            target = self._safe_command
        return None if target is None else (target - self.leak * self._command).astype(np.float32)

    def _integrator_motion(self, lag: int) -> float | None:
        """Mean ``||v_{i+lag} - v_i||^2`` over the pairs among the last ``reference_frames`` commands the plain
        integrator sent (None: fewer than 10 pairs)."""
        moves = self._moves.get(lag)
        if moves is None:
            return None
        first = self._remembered - self.cfg.reference_frames  # the oldest command still in the window
        while moves and moves[0][0] < first:
            moves.popleft()
        return float(np.mean([m for _, m in moves])) if len(moves) >= 10 else None

    def observe(self, obs: np.ndarray, action: np.ndarray) -> None:
        """A frame another controller drove (e.g. the evaluation's settling integrator)."""
        self._vouch(float(np.sum(np.square(obs, dtype=np.float64))))
        self.primary.observe(obs, action)
        self._advance_command(action)
        self._remember_integrator()
        self._since_reset += 1

    def act(self, obs: np.ndarray) -> np.ndarray:
        p = float(np.sum(np.square(obs, dtype=np.float64)))
        self._vouch(p)
        if self.mode == FALLBACK and self._may_drive():
            self._start_probation(FALLBACK)
        action = None
        by_fallback, restored = True, False
        if self.mode != FALLBACK:
            ref = self.reference
            assert ref is not None  # probation starts only with a reference
            a = self.cfg.ema_frames
            self._ema += (min(p, self.cfg.spike_ratio * ref) - self._ema) / a
            proposal = self.primary.propose(obs)
            reason = self._check(p, proposal, ref)
            if reason is not None:
                self._trip(reason)
                fb = self.fallback.act(obs)
                restore = self._recovery(reason)
                if restore is not None:
                    fb, restored = restore, True
                    self._hold = self.delay - 1
                self.primary.commit(fb)
                action = fb
            else:
                self.primary.commit(proposal)
                action = proposal
                by_fallback = False
                if self.mode == PROBATION:
                    self._probation_step(p, ref)
        if action is None and self._hold > 0:
            # this measurement is of a command the restore undid: acting on it would undo the walk-off twice
            self._hold -= 1
            action = np.zeros_like(obs, dtype=np.float32)
            self.primary.observe(obs, action)
            restored = True
        if action is None:
            action = self.fallback.act(obs)
            self.primary.observe(obs, action)
            if self.fallback_clean:
                self._refs.append(p)
        self.fallback_frames.append(by_fallback)
        self._advance_command(action)
        if self._command is not None and by_fallback:
            self._safe_command = self._command.copy()
            if self.fallback_clean and self._since_reset >= self.cfg.reference_frames:
                self._cmd_refs.append(float(np.sum(np.square(self._command))))
            if self.fallback_clean and not restored:
                self._remember_integrator()
        self._since_reset += 1
        self.frame += 1
        return action

    def _remember_integrator(self) -> None:
        """Keep the plain integrator's command of this frame, once the loop has closed after a reset."""
        closed = self._since_reset >= self.cfg.reference_frames // 3
        if self._command is None or self.cfg.restore_frames == 0 or not closed:
            return
        index, command = self._sent[-1]
        for count, i, v in self._recent:  # the earlier command of a pair up to _max_lag apart is among these
            lag = index - i
            if lag <= self._max_lag:
                pairs = self._moves.setdefault(lag, deque(maxlen=self.cfg.reference_frames))
                pairs.append((count, float(np.sum(np.square(command - v)))))
        self._recent.append((self._remembered, index, command))
        self._remembered += 1

    def _probation_step(self, power: float, ref: float) -> None:
        self._prob_sum += power
        self._prob_n += 1
        if self._prob_n < self.cfg.probation_frames:
            return
        ratio = self._prob_sum / self._prob_n / ref
        if self.cfg.enabled and ratio > self.cfg.probation_ratio:
            self._trip(f"probation ({ratio:.2f}x the integrator's power)")
            return
        self.mode = ACCEPTED
        self.accepted_once = True
        self._trip_count = 0
        self.events.append((self.frame, f"policy v{self.primary.version} accepted ({ratio:.2f}x the integrator's power)"))

    def summary(self) -> dict[str, Any]:
        return {"trips": [t.to_dict() for t in self.trips], "fallback_frames": int(np.sum(self.fallback_frames)),
                "frames": self.frame, "accepted": self.accepted_once, "restores": self.restores,
                "events": [{"frame": f, "event": e} for f, e in self.events]}
