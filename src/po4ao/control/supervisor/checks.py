"""The checks of a proposed action before it is sent, and the command's usual size they compare it with.

An action is refused (the supervisor trips) when it is not finite, when the loop it leaves is far above the
integrator's level (one frame: ``spike_ratio``; the running mean: ``trip_ratio``), when the action itself is far
beyond the integrator's level (``action_ratio`` in RMS), or, where the command is known, when the command it makes
would take an actuator past ``stroke_fraction`` of the stroke or is ``command_ratio`` times its usual RMS. The
usual RMS is the command's while the plain integrator held the loop (:meth:`ActionChecks.keep_command`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from po4ao.config import SupervisorConfig
from po4ao.control.supervisor.memory import MeanWindow
from po4ao.loop.command import all_finite, square_sum


class ActionChecks:
    """The checks of :mod:`this module <.checks>`, allocating nothing per frame.

    ``power`` is the loop model's metric of an image; ``stroke`` and ``leak`` the mirror's stroke (command units)
    and the loop's leak, to predict the command an action makes (``leak * command + action``)."""

    def __init__(self, cfg: SupervisorConfig, stroke: float, leak: float,
                 power: Callable[[np.ndarray], float]) -> None:
        self.cfg, self.stroke, self.leak, self.power = cfg, float(stroke), float(leak), power
        self.command_level = MeanWindow(cfg.reference_frames)
        """The command's square sum over the last frames the plain integrator held the loop (its usual size)."""
        self._scratch: np.ndarray = np.zeros(0)
        self._leaked: np.ndarray = np.zeros(0)

    def clear(self) -> None:
        """A new run: the command's usual size is measured anew."""
        self.command_level.clear()

    def scratch_for(self, like: np.ndarray) -> np.ndarray:
        """A float64 image of ``like``'s shape for the frame's sums (kept: a frame allocates none)."""
        if self._scratch.shape != like.shape:
            self._scratch, self._leaked = np.zeros(like.shape), np.zeros(like.shape)
        return self._scratch

    def keep_command(self, command: np.ndarray) -> None:
        """A command of the plain integrator, holding the loop as usual: into the usual size."""
        self.command_level.append(square_sum(command, self.scratch_for(command)))

    def usual_command(self, command: np.ndarray) -> bool:
        """``command`` is at most ``command_ratio`` times its usual RMS (False while the usual size is unknown)."""
        if not self.command_level:
            return False
        return square_sum(command, self.scratch_for(command)) <= self.cfg.command_ratio**2 * self.command_level.mean()

    def refuse(self, obs_power: float, action: np.ndarray, ema: float, ref: float,
               command: np.ndarray | None) -> str | None:
        """Why ``action`` may not be sent (None: it may). ``obs_power``: this frame's observed power; ``ema``: its
        running mean while the primary drives; ``ref``: the integrator's level; ``command``: the mirror's (None:
        unknown, the command checks are off)."""
        cfg = self.cfg
        if not all_finite(action):
            return "non-finite action"
        if not cfg.enabled:
            return None
        if obs_power > cfg.spike_ratio * ref:
            return "residual spike"
        if ema > cfg.trip_ratio * ref:
            return "residual power"
        if self.power(action) > cfg.action_ratio**2 * ref:
            return "action size"
        if command is not None:
            nxt = self.scratch_for(command)
            np.copyto(nxt, action)  # (float64 first: a ufunc on mixed types would allocate a buffer to cast in)
            nxt += np.multiply(command, self.leak, out=self._leaked)
            if max(float(nxt.max()), -float(nxt.min())) > cfg.stroke_fraction * self.stroke:
                return "stroke"
            if self.command_level and square_sum(nxt, nxt) > cfg.command_ratio**2 * self.command_level.mean():
                return "command size"
        return None
