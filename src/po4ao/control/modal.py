"""KL-modal views of the actuator-grid observations and commands, shared by the modal controllers.

Units: a KL coefficient ``c = K^T G v`` of a command ``v`` in nm is the nm RMS over the pupil of that mode's
part of the mirror shape (``K^T G K = I``, :class:`~po4ao.calibration.Calibration`).
"""

from __future__ import annotations

from collections import deque
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from ..env import AOEnv


class ModalBasis:
    """Projection of grid images onto the controlled KL modes and back.

    Parameters
    ----------
    modes : (n_act, n_modes) controlled KL command vectors, pupil-orthonormal.
    gram : (n_act, n_act) pupil-mean Gram matrix of the influence functions.
    active : (n*n,) boolean mask of the active actuators on the grid.
    grid_shape : (n, n).
    """

    def __init__(self, modes: np.ndarray, gram: np.ndarray, active: np.ndarray, grid_shape: tuple[int, int]) -> None:
        self.modes = np.asarray(modes, dtype=np.float64)
        self.analysis = self.modes.T @ np.asarray(gram, dtype=np.float64)
        self.active_flat = np.flatnonzero(np.asarray(active).reshape(-1))
        self.grid_shape = tuple(grid_shape)
        if self.active_flat.size != self.modes.shape[0]:
            raise ValueError(f"modes: {self.modes.shape[0]} rows for {self.active_flat.size} active actuators")

    @classmethod
    def of(cls, env: AOEnv) -> ModalBasis:
        cal = env.calibration
        return cls(cal.controlled_modes, cal.gram, cal.active, env.grid_shape)

    @property
    def n_modes(self) -> int:
        return int(self.modes.shape[1])

    def coefficients(self, image: np.ndarray) -> np.ndarray:
        """Grid image (nm) -> KL coefficients (nm RMS)."""
        return self.analysis @ np.asarray(image, dtype=np.float64).reshape(-1)[self.active_flat]

    def image(self, coefficients: np.ndarray) -> np.ndarray:
        """KL coefficients (nm RMS) -> grid image (nm, float32)."""
        img = np.zeros(self.grid_shape[0] * self.grid_shape[1], dtype=np.float32)
        img[self.active_flat] = self.modes @ coefficients
        return img.reshape(self.grid_shape)


def radial_orders(n_modes: int) -> np.ndarray:
    """Radial order of each KL mode, read from its index as for Zernike polynomials: the j-th mode after
    piston (j = 1 is tip) has the smallest order n with ``(n + 1)(n + 2) / 2 >= j + 1``. KL modes of a
    Kolmogorov-like covariance come in nearly the Zernike order of spatial frequency."""
    j = np.arange(1, n_modes + 1)
    n = np.ceil((np.sqrt(8.0 * (j + 1) + 1) - 3) / 2).astype(int)
    return np.maximum(n, 1)


class CommandTrack:
    """The KL coefficients of the last ``delay`` mirror commands, followed from the actions as the
    environment applies them (``v <- leak * v + a``; clipping at the stroke is not followed).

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
        self._cmds.append(self.leak * self._cmds[-1] + action_coefficients)
