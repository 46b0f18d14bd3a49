"""Multi-layer, infinite (non-wrapping) frozen-flow von Karman turbulence, as optical path."""

from __future__ import annotations

import hcipy
import numpy as np
from scipy.special import gamma, kv

from po4ao.config import AtmosphereConfig
from po4ao.sim.optics.pupil import Pupil


class Atmosphere:
    """Frozen-flow layers on the pupil grid; :meth:`opd` gives the summed optical path (m).

    Turbulence is kept as optical path difference, so the phase at any wavelength is
    ``2 pi opd / wavelength`` and r0 scales as ``wavelength^(6/5)``.
    """

    def __init__(self, cfg: AtmosphereConfig, pupil: Pupil, seed: int) -> None:
        self.cfg = cfg
        self.pupil = pupil
        self.seed: int | None = None
        self.layers: list[hcipy.InfiniteAtmosphericLayer] = []
        self.reset(seed)

    def reset(self, seed: int) -> None:
        """Back to t = 0 with the realisation of ``seed`` (same seed, same screens)."""
        if seed == self.seed:
            for layer in self.layers:
                layer.reset()
            self.set_wind(np.asarray(self.cfg.wind_speeds_mps), np.asarray(self.cfg.wind_directions_deg))
            return
        cn2_total = hcipy.Cn_squared_from_fried_parameter(self.cfg.r0_m, self.cfg.r0_wavelength_m)
        children = np.random.SeedSequence(seed).spawn(len(self.cfg.heights_m))
        self.layers = []
        velocities = wind_velocities(self.cfg.wind_speeds_mps, self.cfg.wind_directions_deg)
        for i, h in enumerate(self.cfg.heights_m):
            layer = hcipy.InfiniteAtmosphericLayer(
                self.pupil.grid, self.cfg.cn2_fractions[i] * cn2_total, self.cfg.L0_m,
                velocity=velocities[i], height=h, use_interpolation=True, seed=np.random.default_rng(children[i]))
            self.layers.append(layer)
        self.seed = seed

    def set_wind(self, speeds_mps: np.ndarray, directions_deg: np.ndarray) -> None:
        """Each layer's wind from now on (an evolving atmosphere: frozen flow at the new velocity)."""
        for layer, v in zip(self.layers, wind_velocities(speeds_mps, directions_deg)):
            layer.velocity = v

    def evolve_until(self, t: float) -> None:
        """Advance every layer to time ``t`` (s)."""
        for layer in self.layers:
            layer.evolve_until(t)

    def opd(self) -> np.ndarray:
        """Summed optical path difference of all layers on the pupil grid (m)."""
        total = np.zeros(self.pupil.grid.size)
        for layer in self.layers:
            total += np.asarray(layer.phase_for(1.0))
        return total / (2 * np.pi)


def wind_velocities(speeds_mps: np.ndarray | tuple[float, ...],
                    directions_deg: np.ndarray | tuple[float, ...]) -> list[np.ndarray]:
    """hcipy's ``velocity`` of each layer (m/s, x and y) for winds blowing *from* ``directions_deg``: hcipy moves a
    layer's screen against its ``velocity``, so a velocity along theta makes the turbulence travel towards theta +
    180 degrees, i.e. a wind blowing from theta."""
    theta = np.deg2rad(np.asarray(directions_deg, dtype=float))
    v = np.asarray(speeds_mps, dtype=float)
    return [np.array([s * np.cos(a), s * np.sin(a)]) for s, a in zip(v, theta)]


def von_karman_phase_covariance(r: np.ndarray, r0: float, L0: float) -> np.ndarray:
    """Phase covariance B(r) (rad^2) of von Karman turbulence at the wavelength where r0 is given."""
    r = np.asarray(r, dtype=float)
    c = (gamma(11 / 6) / (2 ** (5 / 6) * np.pi ** (8 / 3))) * (24 / 5 * gamma(6 / 5)) ** (5 / 6)
    c *= (L0 / r0) ** (5 / 3)
    x = 2 * np.pi * np.maximum(r, 1e-12) / L0
    out = c * x ** (5 / 6) * kv(5 / 6, x)
    zero = c * gamma(5 / 6) / 2 ** (1 / 6)
    return np.where(r < 1e-12, zero, out)


def von_karman_structure_function(r: np.ndarray, r0: float, L0: float) -> np.ndarray:
    """Phase structure function D(r) = 2 (B(0) - B(r)) (rad^2); tends to 6.88 (r/r0)^(5/3) for L0 -> inf."""
    return 2 * (von_karman_phase_covariance(np.zeros(1), r0, L0)[0] - von_karman_phase_covariance(r, r0, L0))
