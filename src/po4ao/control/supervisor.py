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

Recapture (``recapture_frames`` > 0): a non-modulated pyramid that has lost its loop reads a residual of the
usual size (its signal saturates), and the integrator cannot bring it back. The sign the real-time computer
has is the command: under the fallback it leaves its usual range. The supervisor looks at the command's
controlled KL coefficients every ``LOST_CHECK_EVERY`` frames, each in units of its mean square while the plain
integrator held the loop; when their mean stays beyond ``lost_ratio`` for ``lost_frames`` frames (about 1 while
the loop holds), the supervisor flattens the mirror, asks the bench
for the modulated pyramid (:attr:`modulation_request`, which the runner passes to the environment), holds for the
measurements of the commands it undid, and closes the loop again with an integrator at ``recapture_gain`` on the
modulated measurements, as at a bootstrap; then it asks for the modulation off and the fallback drives.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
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
"""Who drives: the fallback, or the primary on probation or accepted. A recapture is a fallback frame."""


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
    recapture_gain
        The integrator gain of a recapture, on the modulated pyramid (``loop.bootstrap_gain``).
    command_coefficients
        What a lost loop is judged on: a command image (nm) -> a vector of its coordinates; the runner gives its
        controlled KL coefficients (:func:`kl_coefficients`). Default: every pixel of the image.
        Each coordinate is measured in units of its own mean square while the plain integrator held the loop,
        so a walked-off high-order mode counts as much as a low-order one, though it hardly changes the RMS.
    """

    def __init__(self, primary: Supervisable, fallback: Controller, cfg: SupervisorConfig, stroke_nm: float,
                 leak: float = 1.0, delay_frames: int = 2, recapture_gain: float = 0.5,
                 command_coefficients: Callable[[np.ndarray], np.ndarray] | None = None) -> None:
        self._coefficients = command_coefficients or (lambda c: np.asarray(c, dtype=np.float64).reshape(-1))
        self._looks: deque[np.ndarray] = deque(maxlen=cfg.reference_frames)
        """Squared coefficients of the plain integrator's commands, one per look (the last ``reference_frames``)."""
        self._looks_sum: np.ndarray | None = None
        self.primary, self.fallback, self.cfg = primary, fallback, cfg
        self.name = primary.name
        self.stroke_nm, self.leak = float(stroke_nm), float(leak)
        self.delay = int(delay_frames)
        self.recapture_gain = float(recapture_gain)
        self.restores = 0
        """Trips on which the mirror was put back on the last good command."""
        self.recaptures = 0
        """Lost loops the supervisor closed again with the modulated pyramid."""
        self.modulation_request = False
        """True while a recapture wants the pyramid modulated; whoever steps the bench passes it on
        (:func:`po4ao.runner.rollout` calls ``env.set_modulated``)."""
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
        self._recapture_left = 0
        """Frames left of a recapture (the modulated pyramid's measurements, the recapture integrator drives)."""
        self._lost_run = 0
        """Looks in a row at which the fallback's command was beyond ``lost_ratio``."""
        self._look: np.ndarray | None = None
        """This frame's squared command coefficients, when it was looked at."""
        self._primary_frame = -(10**9)
        """The last frame (since the reset) the primary drove."""
        self.modulation_request = False
        self._refs.clear()
        self._cmd_refs.clear()
        self._looks.clear()
        self._looks_sum = None
        self._since_reset = 0
        self._ema = 0.0
        self._prob_sum, self._prob_n = 0.0, 0

    def sync_command(self, command_nm: np.ndarray) -> None:
        """The mirror's command was changed outside the loop (an offload, a disturbance test): track this one
        from now on. No earlier command is vouched for any more."""
        self._command = np.asarray(command_nm, dtype=np.float64).copy()
        self._sent.append((self._since_reset - 1, self._command))
        self._good = None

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
        """A frame another controller drove (e.g. the evaluation's settling integrator, the plain integrator: its
        command's size is what a lost loop is judged against)."""
        self._vouch(float(np.sum(np.square(obs, dtype=np.float64))))
        self.primary.observe(obs, action)
        closed = self._since_reset >= self.cfg.reference_frames // 3
        if self.cfg.recapture_frames and self._command is not None and closed \
                and self._since_reset % self.LOST_CHECK_EVERY == 0:
            self._keep_look(np.square(self._coefficients(self.leak * self._command + action)))
        self._advance_command(action)
        self._remember_integrator()
        self._since_reset += 1

    def act(self, obs: np.ndarray) -> np.ndarray:
        self._look = None
        if self._recapture_left > 0:
            return self._recapture_step(obs)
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
                self._primary_frame = self._since_reset
                if self.mode == PROBATION:
                    self._probation_step(p, ref)
        if action is None and self._hold > 0:
            # this measurement is of a command the restore undid: acting on it would undo the walk-off twice
            self._hold -= 1
            action = np.zeros_like(obs, dtype=np.float32)
            self.primary.observe(obs, action)
            restored = True
        lost = False
        if action is None:
            action = self.fallback.act(obs)
            lost = self._lost(action)
            if lost:
                action = self._start_recapture()
            elif self.fallback_clean and self._lost_run == 0:
                self._refs.append(p)
            self.primary.observe(obs, action)
        self.fallback_frames.append(by_fallback)
        self._advance_command(action)
        if self._command is not None and by_fallback and not lost:
            usual = self._lost_run == 0  # a command beyond lost_ratio is not the integrator's usual one
            if usual:
                self._safe_command = self._command.copy()
            if self.fallback_clean and usual and self._since_reset >= self.cfg.reference_frames:
                self._cmd_refs.append(float(np.sum(np.square(self._command))))
            # this frame's look at the command (the clip aside, the same), once the loop has closed after a reset,
            # and not in the first lost_frames after the primary drove: the loop it left may be lost already
            settled = self._since_reset - self._primary_frame > self.cfg.lost_frames
            if self.fallback_clean and usual and self._look is not None and settled \
                    and self._since_reset >= self.cfg.reference_frames // 3:
                self._keep_look(self._look)
            if self.fallback_clean and usual and not restored:
                self._remember_integrator()
        self._since_reset += 1
        self.frame += 1
        return action

    # -- recapture ----------------------------------------------------------------------------------
    LOST_CHECK_EVERY = 10
    """Frames between two looks at the command's size for a lost loop (the statistic is one dense product)."""

    def _lost(self, action: np.ndarray) -> bool:
        """Whether the fallback's command (after ``action``) has been beyond ``lost_ratio`` at every look over the
        last ``lost_frames`` frames. Between looks the last verdict stands."""
        if self.cfg.recapture_frames == 0 or self._command is None or self._since_reset % self.LOST_CHECK_EVERY:
            return False
        self._look = np.square(self._coefficients(self.leak * self._command + action))
        score = self._score(self._look)
        if score is None:
            return False
        self._lost_run = self._lost_run + 1 if score > self.cfg.lost_ratio else 0
        return self._lost_run * self.LOST_CHECK_EVERY >= self.cfg.lost_frames

    def _score(self, look: np.ndarray) -> float | None:
        """Mean over the coordinates of ``look`` (squared coefficients) in units of their mean under the plain
        integrator: about 1 while the loop holds. None before 10 looks."""
        if self._looks_sum is None or len(self._looks) < 10:
            return None
        usual = self._looks_sum / len(self._looks)
        return float(np.mean(look / np.maximum(usual, 1e-12 * float(usual.max()) + 1e-300)))

    def _keep_look(self, look: np.ndarray) -> None:
        if self._looks_sum is None:
            self._looks_sum = np.zeros_like(look)
        if len(self._looks) == self._looks.maxlen:
            self._looks_sum -= self._looks[0]
        self._looks.append(look)
        self._looks_sum += look

    def _start_recapture(self) -> np.ndarray:
        """Flatten the mirror and ask for the modulated pyramid; the next frames are the recapture's."""
        assert self._command is not None and self._look is not None
        score = self._score(self._look)  # the look that found the loop lost
        self.recaptures += 1
        text = (f"loop lost (the command's modes at {score:.1f}x their usual power for {self.cfg.lost_frames} frames): mirror "
                f"flattened, modulation on for {self.cfg.recapture_frames} frames")
        self.events.append((self.frame, text))
        self._recapture_left = self.cfg.recapture_frames
        self._hold = self.delay - 1  # measurements of the commands the flattening undid
        self._lost_run = 0
        self._good = None
        self.modulation_request = True
        return (-self.leak * self._command).astype(np.float32)

    def _recapture_step(self, obs: np.ndarray) -> np.ndarray:
        """One frame of a recapture: hold for the flattened commands' measurements, then integrate the
        modulated pyramid's measurement; at the last frame the modulation goes off."""
        self._recapture_left -= 1
        if self._hold > 0:
            self._hold -= 1
            action = np.zeros_like(obs, dtype=np.float32)
        else:
            action = (self.recapture_gain * np.asarray(obs, dtype=np.float32)).astype(np.float32)
        if self._recapture_left == 0:
            self.modulation_request = False
            self.events.append((self.frame, "recapture done: modulation off, integrator drives"))
        self.primary.observe(obs, action)
        self.fallback_frames.append(True)
        self._advance_command(action)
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
                "recaptures": self.recaptures,
                "events": [{"frame": f, "event": e} for f, e in self.events]}


def kl_coefficients(modes: np.ndarray, gram: np.ndarray, active: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """A command image (nm) -> its coefficients on the KL ``modes`` (n_act, n_modes; pupil-orthonormal in
    ``gram``, so the coefficients are nm RMS over the pupil); ``active`` is the grid's active-actuator mask. One
    (n_modes, n_act) float32 product a call."""
    w = (modes.T @ gram).astype(np.float32)
    idx = np.flatnonzero(np.asarray(active).reshape(-1))

    def coefficients(command_nm: np.ndarray) -> np.ndarray:
        return (w @ np.asarray(command_nm, dtype=np.float32).reshape(-1)[idx]).astype(np.float64)

    return coefficients
