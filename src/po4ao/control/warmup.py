"""Warm-up behaviour (paper section 6.2): the integrator plus binary noise ``sigma x``, ``x in {-1, 1}``,
projected on the controlled KL modes, with sigma falling linearly to zero in the last warm-up episode."""

from __future__ import annotations

from typing import Any

import numpy as np

from po4ao.control.integrator import Integrator
from po4ao.loop import ActuatorGrid, ProjectionFactors


def warmup_sigma(episode: int, warmup_episodes: int, sigma0: float) -> float:
    """Noise amplitude of warm-up episode ``episode`` (0-based): ``sigma0`` first, 0 in the last."""
    if episode >= warmup_episodes:
        return 0.0
    if warmup_episodes == 1:
        return sigma0
    return sigma0 * (1.0 - episode / (warmup_episodes - 1))


class NoisyIntegrator:
    """``a_t = g o_t + sigma P x_t``. Implements :class:`~po4ao.control.Controller`."""

    def __init__(self, gain: float, sigma: float, projection: ProjectionFactors, grid: ActuatorGrid,
                 rng: np.random.Generator) -> None:
        """``sigma``: the noise amplitude per actuator before the projection (command units)."""
        self.name = "noisy integrator"
        self.gain, self.sigma = float(gain), float(sigma)
        self.projection = projection
        self.grid = grid
        self.rng = rng

    def reset(self) -> None:
        pass

    def observe(self, obs: np.ndarray, action: np.ndarray) -> None:
        pass

    def noise(self) -> np.ndarray:
        x = self.rng.choice(np.array([-1.0, 1.0], dtype=np.float32), size=self.grid.n_active)
        return self.sigma * self.grid.to_image(self.projection.apply(x))

    def act(self, obs: np.ndarray) -> np.ndarray:
        a = (self.gain * np.asarray(obs)).astype(np.float32)
        return a + self.noise() if self.sigma > 0 else a


def warmup_fallback(episode: int, warmup_episodes: int, sigma0: float, gain: float, projection: ProjectionFactors,
                    grid: ActuatorGrid, rng: np.random.Generator) -> tuple[Any, bool]:
    """The supervisor's fallback for episode ``episode`` and whether it is *clean* (no exploration noise: its frames
    measure the integrator's level): the noisy integrator in the warm-up, the plain one after."""
    sigma = warmup_sigma(episode, warmup_episodes, sigma0)
    if sigma > 0:
        return NoisyIntegrator(gain, sigma, projection, grid, rng), False
    return Integrator(gain), True
