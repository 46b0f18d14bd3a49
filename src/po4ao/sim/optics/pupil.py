"""Telescope pupil on the simulation grid."""

from __future__ import annotations

from dataclasses import dataclass

import hcipy
import numpy as np

from po4ao.config import TelescopeConfig


@dataclass
class Pupil:
    """The pupil grid (m) and the aperture transmission sampled on it."""

    grid: hcipy.CartesianGrid
    aperture: hcipy.Field
    diameter_m: float

    @property
    def mask(self) -> np.ndarray:
        """Boolean mask of pupil pixels with transmission above one half."""
        return np.asarray(self.aperture) > 0.5

    @property
    def weights(self) -> np.ndarray:
        """Transmission normalised to sum to one (for pupil averages)."""
        a = np.asarray(self.aperture, dtype=float)
        return a / a.sum()


def make_pupil(cfg: TelescopeConfig) -> Pupil:
    """Circular, centrally obstructed pupil sampled with ``cfg.pupil_pixels`` across."""
    grid = hcipy.make_pupil_grid(cfg.pupil_pixels, cfg.diameter_m)
    if cfg.obstruction_ratio > 0:
        shape = hcipy.make_obstructed_circular_aperture(cfg.diameter_m, cfg.obstruction_ratio)
    else:
        shape = hcipy.make_circular_aperture(cfg.diameter_m)
    aperture = hcipy.evaluate_supersampled(shape, grid, 4)
    return Pupil(grid=grid, aperture=aperture, diameter_m=cfg.diameter_m)
