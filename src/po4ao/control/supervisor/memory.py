"""The supervisor's memory of the mirror: the commands it sent, the last *good* one, and how the plain integrator's
own command usually moves.

A measurement at the integrator's level vouches for the command it measured (with a delay of d frames, ``o_t``
measures the command sent ``d - 1`` frames before), if that command was reached from the last good one by a
*usual* move: at most ``restore_ratio`` times the RMS by which the plain integrator's command moves over as many
frames (the turbulence's share of a change). A pyramid's optical gain collapses at large residuals, so its
measurement alone can look fine while the mirror walks off; the chain of usual moves keeps a walked-off command from
being vouched for. On a trip the mirror can then be put back on the last good command in one frame.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from po4ao.config import SupervisorConfig
from po4ao.loop.command import next_command


class MeanWindow(deque[float]):
    """The last ``maxlen`` values and their mean, computed once after each change (a supervisor reads a window's
    mean several times a frame and changes it at most once)."""

    def __init__(self, maxlen: int) -> None:
        super().__init__(maxlen=maxlen)
        self._mean: float | None = None

    def append(self, value: float) -> None:
        super().append(value)
        self._mean = None

    def popleft(self) -> float:
        self._mean = None
        return super().popleft()

    def clear(self) -> None:
        super().clear()
        self._mean = None

    def mean(self) -> float:
        if self._mean is None:
            self._mean = float(np.mean(list(self)))
        return self._mean


class CommandMemory:
    """Commands sent since a reset (as frame-indexed images), the good-command chain and the integrator's motion.

    ``index`` counts frames since the reset (-1: the reset's own command). Commands are never changed in place.
    """

    def __init__(self, cfg: SupervisorConfig, leak: float, stroke: float, delay: int) -> None:
        self.cfg, self.leak, self.stroke, self.delay = cfg, float(leak), float(stroke), int(delay)
        self.reset(None)

    def reset(self, command: np.ndarray | None) -> None:
        self.command = None if command is None else np.asarray(command, dtype=np.float64).copy()
        """The command the mirror holds now (None: unknown, and the command checks are off)."""
        self._sent: deque[tuple[int, np.ndarray]] = deque([] if self.command is None else [(-1, self.command)],
                                                          maxlen=self.delay)
        self.good: tuple[int, int, np.ndarray] | None = None
        """(frame of the vouching measurement, frame the command was sent, the command)."""
        self._max_lag = self.cfg.restore_frames + self.delay - 1
        self._recent: deque[tuple[int, int, np.ndarray]] = deque(maxlen=self._max_lag)
        self._moves: dict[int, deque[tuple[int, float]]] = {}
        self._motion: dict[int, float | None] = {}
        """Mean of each lag's moves, computed once after a change (None: to compute)."""
        self._remembered = 0

    @property
    def known(self) -> bool:
        return self.command is not None

    def sync(self, command: np.ndarray, index: int) -> None:
        """The command was changed outside the loop: track it from now on; no earlier one is vouched for."""
        self.command = np.asarray(command, dtype=np.float64).copy()
        self._sent.append((index, self.command))
        self.good = None

    def next_command(self, action: np.ndarray) -> np.ndarray:
        """The command ``action`` would make (leak, then the stroke's clip, as the command stage applies them)."""
        assert self.command is not None
        return next_command(self.command, action, self.leak, self.stroke)

    def advance(self, action: np.ndarray, index: int) -> None:
        """The command the mirror now holds after ``action`` was sent at frame ``index``."""
        if self.command is not None:
            self.command = self.next_command(action)
            self._sent.append((index, self.command))

    def vouch(self, power: float, reference: float | None, now: int) -> None:
        """A measurement of ``power`` at frame ``now``: at most ``trip_ratio`` times the integrator's level, it
        vouches for the command it measured, if that was reached from the last good one by a usual move."""
        if reference is None or len(self._sent) < self.delay or power > self.cfg.trip_ratio * reference:
            return
        index, command = self._sent[0]
        if self.fresh(now) and self.walked_off(index, command) is not None:
            return
        self.good = (now, index, command)

    def fresh(self, now: int) -> bool:
        """Whether the last good command is at most ``restore_frames`` old."""
        return self.good is not None and now - self.good[0] <= self.cfg.restore_frames

    def walked_off(self, index: int, command: np.ndarray) -> float | None:
        """How far ``command`` (sent at frame ``index``) has moved from the last good one, in units of the
        integrator's usual move over as many frames, if beyond ``restore_ratio``; else None."""
        assert self.good is not None
        _, good_index, good = self.good
        usual = self._integrator_motion(index - good_index)
        walked = float(np.sum(np.square(command - good)))
        if usual is None or walked <= self.cfg.restore_ratio**2 * usual:
            return None
        return float(np.sqrt(walked / usual))

    def restore_target(self, now: int) -> tuple[np.ndarray, str] | None:
        """The last good command and the event's text, if it is fresh and the mirror has walked off from it."""
        if self.command is None or not self.fresh(now):
            return None
        assert self.good is not None
        lag = now - 1 - self.good[1]  # frames between the good command and the present one
        moved = self.walked_off(now - 1, self.command)
        if moved is None:
            return None
        return self.good[2], (f"mirror restored to the command of {lag} frames ago "
                              f"(it had moved {moved:.1f}x the integrator's usual)")

    def _integrator_motion(self, lag: int) -> float | None:
        """Mean ``||v_{i+lag} - v_i||^2`` over the pairs among the last ``reference_frames`` commands the plain
        integrator sent (None: fewer than 10 pairs)."""
        moves = self._moves.get(lag)
        if moves is None:
            return None
        first = self._remembered - self.cfg.reference_frames  # the oldest command still in the window
        while moves and moves[0][0] < first:
            moves.popleft()
            self._motion[lag] = None
        if len(moves) < 10:
            return None
        mean = self._motion.get(lag)
        if mean is None:
            mean = self._motion[lag] = float(np.mean([m for _, m in moves]))
        return mean

    def remember_integrator(self) -> None:
        """Keep the plain integrator's newest command (its motion per lag, up to the largest a restore asks for)."""
        if self.command is None or self.cfg.restore_frames == 0:
            return
        index, command = self._sent[-1]
        if self._recent:  # the earlier command of a pair up to _max_lag apart is among these: one product for all
            diff = np.array([v for _, _, v in self._recent]).reshape(len(self._recent), -1) - command.reshape(-1)
            moved = np.einsum("ij,ij->i", diff, diff)
            for (count, i, _), m in zip(self._recent, moved.tolist()):
                lag = index - i
                if lag <= self._max_lag:
                    pairs = self._moves.setdefault(lag, deque(maxlen=self.cfg.reference_frames))
                    pairs.append((count, m))
                    self._motion[lag] = None
        self._recent.append((self._remembered, index, command))
        self._remembered += 1
