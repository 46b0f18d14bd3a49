"""Science path at the science wavelength: PSF, Strehl and coronagraphic image."""

from __future__ import annotations

from typing import NamedTuple

import hcipy
import numpy as np

from po4ao.config import ScienceConfig
from po4ao.sim.optics.pupil import Pupil


class ScienceFrame(NamedTuple):
    """One science exposure, both images normalised by the peak of the unaberrated non-coronagraphic PSF."""

    strehl: float
    psf: np.ndarray
    coronagraphic: np.ndarray


class ScienceCamera:
    """Focal-plane camera with a perfect (Cavarroc et al. 2006) or a Lyot coronagraph in front of it."""

    def __init__(self, cfg: ScienceConfig, pupil: Pupil, control_radius_lambda_over_d: float) -> None:
        self.cfg = cfg
        self.pupil = pupil
        lam, d = cfg.wavelength_m, pupil.diameter_m
        radius = cfg.field_radius_lambda_over_d or 1.5 * control_radius_lambda_over_d
        self.field_radius_lambda_over_d = float(radius)
        self.focal_grid = hcipy.make_focal_grid(cfg.focal_sampling, radius, spatial_resolution=lam / d)
        self._prop = hcipy.FraunhoferPropagator(pupil.grid, self.focal_grid)
        self.shape = tuple(self.focal_grid.shape)
        self.separation_lambda_over_d = np.asarray(np.hypot(self.focal_grid.x, self.focal_grid.y)) / (lam / d)
        if cfg.coronagraph == "perfect":
            self._coronagraph: hcipy.OpticalElement = hcipy.PerfectCoronagraph(pupil.aperture, order=2)
            self._stop = None
        else:
            mask_grid = hcipy.make_focal_grid(8, cfg.lyot_mask_radius_lambda_over_d * 1.5, spatial_resolution=lam / d)
            mask = 1 - hcipy.make_circular_aperture(2 * cfg.lyot_mask_radius_lambda_over_d * lam / d)(mask_grid)
            stop = hcipy.make_circular_aperture(cfg.lyot_stop_fraction * d)(pupil.grid)
            self._coronagraph = hcipy.LyotCoronagraph(pupil.grid, mask, hcipy.Apodizer(stop))
            self._stop = hcipy.Apodizer(stop)
        flat = self._wavefront(np.zeros(pupil.grid.size))
        self._psf_peak = float(np.max(self._prop(flat).power))
        flat_stop = self._stop(flat) if self._stop is not None else flat
        self._contrast_peak = float(np.max(self._prop(flat_stop).power))

    def _wavefront(self, opd: np.ndarray) -> hcipy.Wavefront:
        k = 2 * np.pi / self.cfg.wavelength_m
        field = np.asarray(self.pupil.aperture) * np.exp(1j * k * np.asarray(opd))
        return hcipy.Wavefront(hcipy.Field(field, self.pupil.grid), self.cfg.wavelength_m)

    def strehl(self, opd: np.ndarray) -> float:
        """Strehl ratio from the focal-plane peak."""
        return float(np.max(self._prop(self._wavefront(opd)).power)) / self._psf_peak

    def expose(self, opd: np.ndarray) -> ScienceFrame:
        """PSF (normalised to the diffraction-limited peak) and coronagraphic image (raw contrast)."""
        wf = self._wavefront(opd)
        psf = np.asarray(self._prop(wf).power) / self._psf_peak
        coro = np.asarray(self._prop(self._coronagraph(wf)).power) / self._contrast_peak
        return ScienceFrame(float(psf.max()), psf.reshape(self.shape), coro.reshape(self.shape))
