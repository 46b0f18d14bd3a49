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

import math
from collections import deque

import numpy as np

from po4ao.config import SupervisorConfig
from po4ao.loop.command import next_command


class MeanWindow(deque[float]):
    """The last ``maxlen`` values and their mean, kept as a running sum (a supervisor reads a window's mean several
    times a frame and changes it once: no list is built, nothing allocated). The sum is recomputed exactly each time
    the window has turned over, so rounding does not build up over a long run."""

    def __init__(self, maxlen: int) -> None:
        super().__init__(maxlen=maxlen)
        self._sum = 0.0
        self._since_exact = 0

    def append(self, value: float) -> None:
        value = float(value)
        if len(self) == self.maxlen:
            self._sum -= self[0]
        super().append(value)
        self._sum += value
        self._since_exact += 1
        if self._since_exact >= len(self):
            self._sum, self._since_exact = math.fsum(self), 0

    def popleft(self) -> float:
        value = super().popleft()
        self._sum -= value
        return value

    def clear(self) -> None:
        super().clear()
        self._sum, self._since_exact = 0.0, 0

    def mean(self) -> float:
        if not self:
            raise ValueError("mean of an empty window")
        return self._sum / len(self)


class CommandMemory:
    """Commands sent since a reset (as frame-indexed images), the good-command chain and the integrator's motion.

    ``index`` counts frames since the reset (-1: the reset's own command). The commands live in a ring of
    ``delay + 1`` preallocated images and the good one in an image of its own: a frame allocates none.
    :attr:`command` is the ring's newest image (read it, do not keep it past the next :meth:`advance`).
    """

    def __init__(self, cfg: SupervisorConfig, leak: float, stroke: float, delay: int) -> None:
        self.cfg, self.leak, self.stroke, self.delay = cfg, float(leak), float(stroke), int(delay)
        self._ring: np.ndarray | None = None
        self._good: np.ndarray = np.zeros(0)
        self._scratch: np.ndarray = np.zeros(0)
        self._action: np.ndarray = np.zeros(0)
        self.reset(None)

    def reset(self, command: np.ndarray | None) -> None:
        self.command: np.ndarray | None = None
        """The command the mirror holds now (None: unknown, and the command checks are off)."""
        self._slot = 0
        self._sent: deque[tuple[int, np.ndarray]] = deque(maxlen=self.delay)
        """The last ``delay`` commands sent: (frame sent, its image in the ring), oldest first."""
        if command is not None:
            self._push(-1, command)
        self.good: tuple[int, int, np.ndarray] | None = None
        """(frame of the vouching measurement, frame the command was sent, the command)."""
        self._max_lag = self.cfg.restore_frames + self.delay - 1
        self._recent: deque[tuple[int, int, int]] = deque(maxlen=self._max_lag)
        """The plain integrator's last commands: (count, frame sent, their row in :attr:`_recent_commands`)."""
        self._recent_commands: np.ndarray | None = None
        self._diff: np.ndarray | None = None
        self._moved: np.ndarray | None = None
        self._moves: dict[int, tuple[deque[int], MeanWindow]] = {}
        """Per lag: the counts of the pairs' later commands, and their moves (a running mean)."""
        self._remembered = 0

    def _next_image(self, like: np.ndarray) -> np.ndarray:
        """The ring's image the next command goes into (the ring is made, or made anew, for ``like``'s shape)."""
        if self._ring is None or self._ring.shape[1:] != like.shape:
            self._ring = np.zeros((self.delay + 1, *like.shape))
            self._good = np.zeros(like.shape)
            self._scratch = np.zeros(like.shape)
            self._action = np.zeros(like.shape)
            self._sent.clear()
            self.good = None
            self._slot = 0
        else:
            self._slot = (self._slot + 1) % self._ring.shape[0]
        return self._ring[self._slot]

    def _push(self, index: int, command: np.ndarray) -> None:
        """``command`` (sent at frame ``index``) is the mirror's now."""
        image = self._next_image(np.asarray(command))
        np.copyto(image, command)
        self._holds(index, image)

    def _holds(self, index: int, image: np.ndarray) -> None:
        """The ring's ``image``, sent at frame ``index``, is the mirror's command now."""
        self.command = image
        self._sent.append((index, image))

    @property
    def known(self) -> bool:
        return self.command is not None

    def sync(self, command: np.ndarray, index: int) -> None:
        """The command was changed outside the loop: track it from now on; no earlier one is vouched for."""
        self._push(index, np.asarray(command, dtype=np.float64))
        self.good = None

    def next_command(self, action: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The command ``action`` would make (leak, then the stroke's clip, as the command stage applies them), in
        ``out`` if given (else in a scratch image of this memory's, valid until the next call)."""
        assert self.command is not None
        return next_command(self.command, self._float64(action), self.leak, self.stroke,
                            out=self._scratch if out is None else out)

    def _float64(self, action: np.ndarray) -> np.ndarray:
        """``action`` as float64 (its own buffer: a ufunc on mixed types would allocate a buffer to cast in)."""
        if action.shape != self._action.shape:
            return np.asarray(action, dtype=np.float64)
        np.copyto(self._action, action)
        return self._action

    def advance(self, action: np.ndarray, index: int) -> None:
        """The command the mirror now holds after ``action`` was sent at frame ``index``."""
        if self.command is not None:
            previous = self.command
            image = self._next_image(previous)
            next_command(previous, self._float64(action), self.leak, self.stroke, out=image)
            self._holds(index, image)

    def vouch(self, power: float, reference: float | None, now: int) -> None:
        """A measurement of ``power`` at frame ``now``: at most ``trip_ratio`` times the integrator's level, it
        vouches for the command it measured, if that was reached from the last good one by a usual move."""
        if reference is None or len(self._sent) < self.delay or power > self.cfg.trip_ratio * reference:
            return
        index, command = self._sent[0]
        if self.fresh(now) and self.walked_off(index, command) is not None:
            return
        np.copyto(self._good, command)
        self.good = (now, index, self._good)

    def fresh(self, now: int) -> bool:
        """Whether the last good command is at most ``restore_frames`` old."""
        return self.good is not None and now - self.good[0] <= self.cfg.restore_frames

    def walked_off(self, index: int, command: np.ndarray) -> float | None:
        """How far ``command`` (sent at frame ``index``) has moved from the last good one, in units of the
        integrator's usual move over as many frames, if beyond ``restore_ratio``; else None."""
        assert self.good is not None
        _, good_index, good = self.good
        usual = self._integrator_motion(index - good_index)
        if usual is None:
            return None
        d = np.subtract(command, good, out=self._scratch)
        walked = float(np.sum(np.square(d, out=d)))
        if walked <= self.cfg.restore_ratio**2 * usual:
            return None
        return float(np.sqrt(walked / usual))

    def vouched(self, now: int) -> bool:
        """Whether a fresh good command vouches for the mirror's present one: restores on (``restore_frames`` 0
        keeps no chain of usual moves, so any command measured at the level would count as good), the good command
        fresh, and the mirror not walked off from it."""
        if self.command is None or not self.cfg.restore_frames or not self.fresh(now):
            return False
        return self.walked_off(now - 1, self.command) is None

    def restore_target(self, now: int) -> tuple[np.ndarray, str] | None:
        """The last good command (a copy) and the event's text, if it is fresh and the mirror has walked off from it."""
        if self.command is None or not self.fresh(now):
            return None
        assert self.good is not None
        lag = now - 1 - self.good[1]  # frames between the good command and the present one
        moved = self.walked_off(now - 1, self.command)
        if moved is None:
            return None
        return self.good[2].copy(), (f"mirror restored to the command of {lag} frames ago "
                                     f"(it had moved {moved:.1f}x the integrator's usual)")

    def _integrator_motion(self, lag: int) -> float | None:
        """Mean ``||v_{i+lag} - v_i||^2`` over the pairs among the last ``reference_frames`` commands the plain
        integrator sent (None: fewer than 10 pairs)."""
        pairs = self._moves.get(lag)
        if pairs is None:
            return None
        counts, moves = pairs
        first = self._remembered - self.cfg.reference_frames  # the oldest command still in the window
        while counts and counts[0] < first:
            counts.popleft()
            moves.popleft()
        if len(moves) < 10:
            return None
        return moves.mean()

    def remember_integrator(self) -> None:
        """Keep the plain integrator's newest command (its motion per lag, up to the largest a restore asks for)."""
        if self.command is None or self.cfg.restore_frames == 0:
            return
        index, command = self._sent[-1]
        flat = command.reshape(-1)
        if self._recent_commands is None or self._recent_commands.shape[1] != flat.size:
            self._recent_commands = np.zeros((self._max_lag, flat.size))
            self._diff = np.zeros_like(self._recent_commands)
            self._moved = np.zeros(self._max_lag)
        assert self._diff is not None and self._moved is not None
        n = len(self._recent)
        if n:  # the earlier command of a pair up to _max_lag apart is among these: one product for all, in place
            diff, moved = self._diff[:n], self._moved[:n]
            np.copyto(diff, flat)  # (a broadcast ufunc would allocate numpy's iteration buffers; a copy does not)
            np.subtract(self._recent_commands[:n], diff, out=diff)
            np.einsum("ij,ij->i", diff, diff, out=moved)
            for count, i, row in self._recent:
                lag = index - i
                if lag <= self._max_lag:
                    pairs = self._moves.get(lag)
                    if pairs is None:
                        window = self.cfg.reference_frames  # both drop their oldest together
                        pairs = self._moves[lag] = (deque(maxlen=window), MeanWindow(window))
                    pairs[0].append(count)
                    pairs[1].append(moved[row])
        # the oldest of a full window gives its row to the newest
        row = self._recent[0][2] if n == self._max_lag else n
        self._recent_commands[row] = flat
        self._recent.append((self._remembered, index, row))
        self._remembered += 1
