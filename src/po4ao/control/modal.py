"""KL-modal views of the actuator-grid observations and commands, shared by the modal controllers.

Units: a coefficient ``c = A v`` of a command ``v`` (``A`` the dual of the controlled modes in the loop model's inner
product, :attr:`~po4ao.loop.LoopModel.analysis`) is in the command's unit; for our bench's KL modes, orthonormal in
the pupil Gram matrix, it is the nm RMS over the pupil of that mode's part of the mirror shape.
"""

from __future__ import annotations

from collections import deque
from typing import TYPE_CHECKING

import numpy as np

from po4ao.loop import ActuatorGrid

if TYPE_CHECKING:
    from po4ao.loop import LoopModel


class ModalBasis:
    """Projection of grid images onto the controlled modes and back.

    Parameters
    ----------
    modes : (n_act, n_modes) controlled mode commands.
    analysis : (n_modes, n_act) their dual (``analysis @ modes = I``).
    grid : the actuator grid (:class:`~po4ao.loop.ActuatorGrid`).
    """

    def __init__(self, modes: np.ndarray, analysis: np.ndarray, grid: ActuatorGrid) -> None:
        self.modes = np.asarray(modes, dtype=np.float64)
        self.analysis = np.asarray(analysis, dtype=np.float64)
        self.grid = grid
        self.grid_shape = grid.shape
        if grid.n_active != self.modes.shape[0] or self.analysis.shape != self.modes.shape[::-1]:
            raise ValueError(f"modes: {self.modes.shape} and analysis {self.analysis.shape} do not fit "
                             f"{grid.n_active} actuators")

    @classmethod
    def of(cls, model: LoopModel) -> ModalBasis:
        return cls(model.controlled_modes, model.analysis, model.grid)

    @property
    def n_modes(self) -> int:
        return int(self.modes.shape[1])

    def coefficients(self, image: np.ndarray) -> np.ndarray:
        """Grid image -> mode coefficients."""
        return self.analysis @ self.grid.to_vector(np.asarray(image, dtype=np.float64))

    def image(self, coefficients: np.ndarray) -> np.ndarray:
        """Mode coefficients -> grid image (float32)."""
        return self.grid.to_image(self.modes @ coefficients)


def radial_orders(n_modes: int) -> np.ndarray:
    """Radial order of each KL mode, read from its index as for Zernike polynomials: the j-th mode after
    piston (j = 1 is tip) has the smallest order n with ``(n + 1)(n + 2) / 2 >= j + 1``. KL modes of a
    Kolmogorov-like covariance come in nearly the Zernike order of spatial frequency."""
    j = np.arange(1, n_modes + 1)
    n = np.ceil((np.sqrt(8.0 * (j + 1) + 1) - 3) / 2).astype(int)
    return np.maximum(n, 1)


class CommandTrack:
    """The KL coefficients of the last ``delay`` mirror commands, followed from the actions as the command stage
    applies them (``v <- leak * v + a``), or, where the law is told the command sent (:meth:`sent`, through
    :class:`~po4ao.control.controllers.LoopController`), that command itself, its clip at the stroke included.

    With it, the pseudo-open-loop (POL) coefficients of the turbulence seen in frame t are
    ``p_t = c(o_t) + c(v)`` of the command applied in that frame, ``delay - 1`` actions before the latest.
    """

    def __init__(self, delay: int, leak: float, shape: int | tuple[int, ...]) -> None:
        """``shape``: the modes, or (candidates, modes) to follow several loops at once."""
        self.delay, self.leak = int(delay), float(leak)
        self.initial = np.zeros(shape)
        self.reset()

    def reset(self) -> None:
        self._cmds: deque[np.ndarray] = deque((self.initial.copy() for _ in range(self.delay)), maxlen=self.delay)

    @property
    def latest(self) -> np.ndarray:
        return self._cmds[-1]

    @property
    def applied(self) -> np.ndarray:
        """The command acting in the frame of the newest observation."""
        return self._cmds[0]

    def pol(self, obs_coefficients: np.ndarray) -> np.ndarray:
        """POL coefficients of the frame whose observation has these coefficients."""
        return obs_coefficients + self.applied

    def push(self, action_coefficients: np.ndarray) -> None:
        """The command an increment makes, as the command stage would (``v <- leak v + a``, without the clip)."""
        self._cmds.append(self.leak * self._cmds[-1] + action_coefficients)

    def sent(self, command_coefficients: np.ndarray) -> None:
        """The command actually sent for the last increment pushed (its leak and its clip at the stroke included),
        in place of what :meth:`push` derived: the track then follows the mirror, not a model of it."""
        self._cmds[-1] = np.asarray(command_coefficients, dtype=np.float64)
