"""The supervisor's frame: the checks applied, a trip's restore, the loop judged and recovered (see the package's
docstring; who drives is :mod:`.handover`'s, the checks themselves :mod:`.checks`')."""

from __future__ import annotations

from array import array
from collections.abc import Callable
from typing import Any

import numpy as np

from po4ao.config import SupervisorConfig
from po4ao.control.base import Controller
from po4ao.control.integrator import Integrator
from po4ao.control.supervisor.checks import ActionChecks
from po4ao.control.supervisor.handover import FALLBACK, PROBATION, HandOver, Supervisable, Trip
from po4ao.control.supervisor.memory import CommandMemory, MeanWindow
from po4ao.control.supervisor.watch import LOOK_EVERY, CommandLooks, PowerWatch


class Supervisor:
    """Runs ``primary`` under watch, ``fallback`` otherwise. Implements :class:`~po4ao.control.Controller`.

    Parameters
    ----------
    primary, fallback
        The learned controller and the integrator (any controller; see :meth:`set_fallback`).
    cfg
        Thresholds (:class:`~po4ao.config.SupervisorConfig`).
    stroke, leak
        The mirror's stroke (command units) and the loop's leak, to predict the command.
    delay_frames
        The loop's delay: the observation of frame t measures the command sent ``delay_frames - 1`` frames
        earlier, which tells which command a good measurement vouches for.
    recapture_gain
        The integrator gain of a recapture, on the sensor's recapture mode.
    command_coefficients
        What a lost non-modulated loop is judged on (``recapture_frames`` > 0): a command image -> a vector of its
        coordinates (:func:`~po4ao.control.supervisor.command_coefficients`: its controlled modes). Default:
        every pixel of the image.
    """

    def __init__(self, primary: Supervisable, fallback: Controller, cfg: SupervisorConfig, stroke: float,
                 leak: float = 1.0, delay_frames: int = 2, recapture_gain: float = 0.5,
                 command_coefficients: Callable[[np.ndarray], np.ndarray] | None = None,
                 power: Callable[[np.ndarray], float] | None = None) -> None:
        self.primary, self.fallback, self.cfg = primary, fallback, cfg
        self.power = power or (lambda img: float(np.sum(np.square(img, dtype=np.float64))))
        """The power of an observation or action image (the loop model's metric; default the sum of squares)."""
        self.name = primary.name
        self.stroke, self.leak = float(stroke), float(leak)
        self.delay = int(delay_frames)
        self.recapture_gain = float(recapture_gain)
        self.memory = CommandMemory(cfg, leak, stroke, delay_frames)
        self.power_watch = PowerWatch(cfg, stroke)
        self.looks = CommandLooks(cfg, command_coefficients)
        self.checks = ActionChecks(cfg, stroke, leak, self.power)
        """The checks of a proposed action, and the command's usual size (:mod:`.checks`)."""
        self.restores = 0
        """Trips on which the mirror was put back on the last good command."""
        self.recoveries = 0
        """Lost loops the supervisor flattened and closed again (recaptures included)."""
        self.recaptures = 0
        """Recoveries closed with the sensor's recapture mode (the modulated pyramid)."""
        self.modulation_request = False
        """True while a recapture wants the sensor's recapture mode; whoever steps the loop passes it on
        (:func:`po4ao.run.rollout.rollout` calls ``env.set_modulated``)."""
        self.fallback_clean = True
        self.events: list[tuple[int, str]] = []
        """(frame, text) of every change of driver, for the log."""
        self.hand = HandOver(cfg, self.events)
        """Who drives, the versions offered and failed, the trips (:mod:`.handover`)."""
        self.fallback_frames = array("B")
        """Per frame since construction (one byte each): 1 where the fallback drove."""
        self.lost_flags = array("B")
        """Per frame since construction: True where the fallback drove a loop above the integrator's level (or the
        mirror at its stroke), or a recovery was under way."""
        self.frame = 0
        self._refs = MeanWindow(cfg.reference_frames)
        self.primed_level: float | None = None
        """An integrator level (unit^2) measured earlier, used until this run has measured its own."""
        self.initial_command: np.ndarray | None = None
        """The command image at a reset without one (None: unknown, and the command checks are off)."""
        self._fallback_out: np.ndarray = np.zeros(0, np.float32)
        self.reset()

    # -- set-up -------------------------------------------------------------------------------------
    def reset(self, command: np.ndarray | None = None) -> None:
        """A new run: the integrator closes the loop, the reference is measured anew; ``command`` (image) is the
        mirror's (default :attr:`initial_command`)."""
        self.primary.reset()
        self.fallback.reset()
        self.hand.reset()
        self.memory.reset(command if command is not None else self.initial_command)
        self._hold = 0
        """Frames left whose measurement is of a command the last restore or flattening undid: the fallback holds."""
        self._recapture_left = 0
        """Frames left of a recapture (the recapture mode's measurements, the recapture integrator drives)."""
        self._settle_until = 0
        """Frame (since the reset) before which a recovered loop is left to close: no probation, no judgement."""
        self._window_left = 0
        """Frames left of an integrator window (:meth:`integrator_window`)."""
        self._after_recovery = False
        """A recovery happened and the loop has not yet held at the integrator's level for ``reference_frames``."""
        self._look: np.ndarray | None = None
        self._primary_frame = -(10**9)
        """The last frame (since the reset) the primary drove."""
        self._late_frame = -(10**9)
        """The last frame (since the reset) the loop reported a late command at (:meth:`amend_applied`)."""
        self.modulation_request = False
        self._refs.clear()
        self.checks.clear()
        self.looks.clear()
        self.power_watch.reset()
        self._since_reset = 0

    def sync_command(self, command: np.ndarray) -> None:
        """The mirror's command was changed outside the loop (an offload, a disturbance test): track this one
        from now on. No earlier command is vouched for any more."""
        self.memory.sync(command, self._since_reset - 1)

    def set_fallback(self, controller: Controller, clean: bool = True) -> None:
        """Swap the fallback (e.g. the warm-up's noisy integrator). Only frames of a ``clean`` fallback (no
        exploration noise) feed the integrator level."""
        self.fallback, self.fallback_clean = controller, clean

    def integrator_window(self, frames: int) -> None:
        """The plain integrator drives the next ``frames`` frames whatever the primary's standing (no trip), and
        its level is measured on them; then the primary comes back through probation."""
        self.hand.mode = FALLBACK
        self._window_left = int(frames)
        self.events.append((self.frame, f"integrator window of {frames} frames: its level is measured anew"))

    def offer(self, snapshot: Any) -> None:
        """A policy version that passed its check: load it; it goes on probation at the next chance."""
        self.primary.load(snapshot)
        self.hand.offer(self.primary.version, self.frame, self.reference)

    # -- state --------------------------------------------------------------------------------------
    @property
    def reference(self) -> float | None:
        """The integrator's mean observed power (unit^2, :attr:`power`), or None while it is not measured yet.

        The run's own measurement counts once it holds ``probation_frames`` frames (as many as a probation is judged
        on), up to ``reference_frames``; until then the primed level, if any. A primed level is measured elsewhere
        (in training, over all its conditions): after a change of conditions, a policy on probation is judged
        against the integrator's frames of now, not against a level of other conditions."""
        cfg = self.cfg
        own = len(self._refs) >= min(cfg.reference_frames, cfg.probation_frames)
        ready = self._since_reset >= 2 * cfg.reference_frames and own
        return self._refs.mean() if ready else self.primed_level

    @property
    def mode(self) -> str:
        """Who drives: ``fallback``, ``probation`` or ``accepted`` (:data:`FALLBACK`, ...)."""
        return self.hand.mode

    @property
    def driving(self) -> str:
        return self.hand.mode

    @property
    def trips(self) -> list[Trip]:
        """Every hand-back to the integrator, in order."""
        return self.hand.trips

    @property
    def accepted_once(self) -> bool:
        """The hand-over was earned once: a version that trips is given back after its hold-off."""
        return self.hand.accepted_once

    @accepted_once.setter
    def accepted_once(self, value: bool) -> None:
        self.hand.accepted_once = bool(value)

    @property
    def recovering(self) -> bool:
        return self._recapture_left > 0 or self._hold > 0 or self._since_reset < self._settle_until

    def _may_drive(self) -> bool:
        if self.reference is None or self.recovering or self._window_left > 0:
            return False
        if not getattr(self.primary, "ready", True):
            return False  # a primary that is not ready to drive after a reset (the EOF's history, its bootstrap)
        if self._since_reset - self._late_frame <= self.cfg.ema_frames:
            return False  # a command was late a moment ago: the loop is in a transient, not the policy's to judge
        return self.hand.may_try(self.frame)

    def _trip(self, reason: str) -> None:
        self.hand.trip(self.frame, reason, self.primary.version)
        self.power_watch.reset()

    # -- the loop -----------------------------------------------------------------------------------
    def prepare(self) -> None:
        """The primary's work for the next frame that needs no new signals (:meth:`NumpyStep.prepare`), when it
        drives: call it once the command is sent. Nothing for a primary without it."""
        prepare = getattr(self.primary, "prepare", None)
        if prepare is not None and self.mode != FALLBACK:
            prepare()

    def amend_applied(self, increment: np.ndarray) -> None:
        """The previous frame's increment (image) as the mirror actually got it, where its command missed the
        boundary (:meth:`LoopController.amend_applied`): into the primary's action history, where it keeps one
        (:meth:`NumpyPrimary.amend_applied`), so that the policy reads the loop it is in. For ``ema_frames`` frames
        after, no version starts its probation: it would take over, and be judged on, a loop in the transient the
        late frames made (measured at 1 kHz: versions offered during such bursts tripped within 4 frames)."""
        amend = getattr(self.primary, "amend_applied", None)
        if amend is not None:
            amend(increment)
        self._late_frame = self._since_reset  # a disturbed loop: no version takes it over for ema_frames

    def _fallback_act(self, obs: np.ndarray) -> np.ndarray:
        """The fallback's increment; the plain integrator's into the supervisor's own image (the returned increment
        is valid until the next frame: whoever keeps it copies it)."""
        if type(self.fallback) is not Integrator:
            return self.fallback.act(obs)
        if self._fallback_out.shape != obs.shape:
            self._fallback_out = np.zeros(obs.shape, np.float32)
        return self.fallback.act(obs, out=self._fallback_out)

    def _closed(self) -> bool:
        """The loop has been closed long enough after a reset for its command to be the integrator's usual one."""
        return self._since_reset >= self.cfg.reference_frames // 3

    def observe(self, obs: np.ndarray, action: np.ndarray) -> None:
        """A frame another controller drove (e.g. the evaluation's settling integrator, the plain integrator: its
        command's size is what a lost loop is judged against)."""
        mem = self.memory
        mem.vouch(self.power(obs), self.reference, self._since_reset)
        self.primary.observe(obs, action)
        if self.cfg.recapture_frames and mem.command is not None and self._closed() \
                and self._since_reset % LOOK_EVERY == 0:
            self.looks.keep(self.looks.look(self.leak * mem.command + action))
        mem.advance(action, self._since_reset)
        if self._closed():
            mem.remember_integrator()
        self._since_reset += 1

    def act(self, obs: np.ndarray) -> np.ndarray:
        self._look = None
        if self._recapture_left > 0:
            return self._recapture_step(obs)
        p = self.power(obs)
        mem = self.memory
        mem.vouch(p, self.reference, self._since_reset)
        hand = self.hand
        if hand.mode == FALLBACK and self._may_drive():
            hand.start_probation(self.primary.version, self.frame, FALLBACK, self.reference)
        action = None
        by_fallback, restored, lost = True, False, False
        if hand.mode != FALLBACK:
            ref = self.reference
            assert ref is not None  # probation starts only with a reference
            hand.track(p, ref)
            proposal = self.primary.propose(obs)
            reason = self.checks.refuse(p, proposal, hand.ema, ref, mem.command)
            if reason is not None:
                self._trip(reason)
                fb = self._fallback_act(obs)
                target = mem.restore_target(self._since_reset)
                if target is not None and mem.command is not None:
                    self.restores += 1
                    self.events.append((self.frame, target[1]))
                    fb, restored = (target[0] - self.leak * mem.command).astype(np.float32), True
                    self._hold = self.delay - 1
                elif reason == "stroke" and mem.command is not None and not mem.vouched(self._since_reset):
                    # the refused command never reached the mirror; a mirror nothing vouches for is not known to hold
                    fb, lost = self._start_recovery("a command at the stroke"), True
                self.primary.commit(fb)
                action = fb
            else:
                self.primary.commit(proposal)
                action = proposal
                by_fallback = False
                self._primary_frame = self._since_reset
                if hand.mode == PROBATION:
                    failed = hand.probation_step(p, ref, self.frame, self.primary.version)
                    if failed is not None:
                        self._trip(failed)
        if action is None and self._hold > 0:
            # this measurement is of a command the restore undid: acting on it would undo the walk-off twice
            self._hold -= 1
            action = np.zeros_like(obs, dtype=np.float32)
            self.primary.observe(obs, action)
            restored = True
        if action is None:
            action = self._fallback_act(obs)
            why = self._judge(p, action)
            if why is not None:
                action, lost = self._start_recovery(why), True
            elif self.fallback_clean and self.looks.run == 0 and self.power_watch.run == 0 and not self.recovering:
                self._refs.append(p)
                if self._after_recovery and len(self._refs) == self.cfg.reference_frames:
                    self._after_recovery = False  # the recovered loop held at its level: the recovery worked
            self.primary.observe(obs, action)
        if by_fallback and self._window_left > 0:
            self._window_left -= 1
        self.fallback_frames.append(by_fallback)
        self.lost_flags.append(by_fallback and (lost or self.recovering or self.power_watch.run > 0))
        mem.advance(action, self._since_reset)
        if mem.command is not None and by_fallback and not lost:
            usual = self.looks.run == 0 and self.power_watch.run == 0 and not self.recovering
            if self.fallback_clean and usual and self._since_reset >= self.cfg.reference_frames:
                self.checks.keep_command(mem.command)
            # this frame's look at the command (the clip aside, the same), once the loop has closed after a reset,
            # and not in the first lost_frames after the primary drove: the loop it left may be lost already
            settled = self._since_reset - self._primary_frame > self.cfg.lost_frames
            if self.fallback_clean and usual and self._look is not None and settled and self._closed():
                self.looks.keep(self._look)
            if self.fallback_clean and usual and not restored and self._closed():
                mem.remember_integrator()
        self._since_reset += 1
        self.frame += 1
        return action

    # -- the loop judged, and recovered ---------------------------------------------------------------
    def _judge(self, power: float, action: np.ndarray) -> str | None:
        """Whether the loop the fallback drives is lost (after this frame's ``action``), and why; None if not."""
        ref = self.reference
        mem = self.memory
        if self.recovering:
            return None
        if self.cfg.recapture_frames and mem.command is not None and self._since_reset % LOOK_EVERY == 0:
            self._look = self.looks.look(self.leak * mem.command + action)
            lost, score = self.looks.judge(self._look)
            if lost:
                return f"the command's modes at {score:.1f}x their usual power for {self.cfg.lost_frames} frames"
        # a recovery flattens the mirror: only where its command is known
        if self.cfg.enabled and self.cfg.recover_lost and ref is not None and self._closed() and mem.command is not None:
            self.power_watch.update(power, ref, mem.next_command(action))
            if self.power_watch.lost:
                if self._after_recovery:
                    # lost again before the recovered loop ever held at the level: the level is what is wrong (the
                    # conditions changed since it was measured), not the loop
                    self._level_anew("the loop stays above the integrator's level after a recovery")
                    return None
                if self._held(mem.command, ref):
                    self._level_anew("the integrator holds the loop steady above its level, the command of its usual "
                                     "size")
                    return None
                return (f"above {self.cfg.trip_ratio:g}x the integrator's level or at the stroke for "
                        f"{self.cfg.lost_frames} frames under the integrator")
        return None

    def _held(self, command: np.ndarray, ref: float) -> bool:
        """The loop above the level ``ref`` is one the integrator holds, not a lost one (:mod:`.watch`): its power
        steady and within ``HELD_RATIO`` of the level, no actuator at the stroke, the command at most
        ``command_ratio`` times its usual RMS."""
        return self.power_watch.steady(ref) and self.checks.usual_command(command)

    def _level_anew(self, why: str) -> None:
        """The level is what is wrong (the conditions changed since it was measured), not the loop: measure it anew
        on the frames to come, and leave the mirror where it is."""
        self.primed_level = None
        self._refs.clear()
        self._after_recovery = False
        self.power_watch.reset()
        self.events.append((self.frame, f"{why}: the level is measured anew (the conditions changed?)"))
        changed = getattr(self.primary, "conditions_changed", None)
        if changed is not None:
            changed()

    def _start_recovery(self, why: str) -> np.ndarray:
        """Flatten the mirror and close the loop again: hold for the measurements of the commands the flattening
        undid, then (with ``recapture_frames``) integrate the sensor's recapture mode for as long, then the fallback
        drives. The integrator's level is measured anew once the loop has closed."""
        mem = self.memory
        assert mem.command is not None
        self.recoveries += 1
        recapture = self.cfg.recapture_frames > 0
        if recapture:
            self.recaptures += 1
            self._recapture_left = self.cfg.recapture_frames
            self.modulation_request = True
            how = f"modulation on for {self.cfg.recapture_frames} frames"
        else:
            how = "the integrator closes it again"
        self.events.append((self.frame, f"loop lost ({why}): mirror flattened, {how}"))
        self._hold = self.delay - 1
        self._settle_until = self._since_reset + self._hold + self._recapture_left + self.cfg.lost_frames
        mem.good = None
        self.looks.run = 0
        self.power_watch.reset()
        self._refs.clear()  # the level is measured again, on the loop closed anew
        self._after_recovery = True
        return (-self.leak * mem.command).astype(np.float32)

    def _recapture_step(self, obs: np.ndarray) -> np.ndarray:
        """One frame of a recapture: hold for the flattened commands' measurements, then integrate the recapture
        mode's measurement; at the last frame the modulation goes off."""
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
        self.lost_flags.append(True)
        self.memory.advance(action, self._since_reset)
        self._since_reset += 1
        self.frame += 1
        return action

    def summary(self) -> dict[str, Any]:
        return {"trips": [t.to_dict() for t in self.trips], "fallback_frames": int(np.sum(self.fallback_frames)),
                "frames": self.frame, "accepted": self.accepted_once, "restores": self.restores,
                "recoveries": self.recoveries, "recaptures": self.recaptures,
                "frames_lost": int(np.sum(self.lost_flags)),
                "events": [{"frame": f, "event": e} for f, e in self.events]}
