"""The simulated bench: pupil, atmosphere, DM (operation and calibration registration), sensor, science camera.

Sign convention (used everywhere in the package): the residual optical path is
``turbulence - dm_opd(command)``. The interaction matrix is the sensor's response to the mirror's own
shape (as if that shape were turbulence), so the reconstructed observation ``o = C w`` is the command
that reproduces the residual, and *adding* it to the mirror cancels the residual.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from po4ao.config import Config
from po4ao.sim.optics.atmosphere import Atmosphere
from po4ao.sim.optics.dm import (
    DeformableMirror,
    DriftingMirror,
    LeastSquaresFit,
    active_actuators,
    actuator_grid_positions,
)
from po4ao.sim.optics.evolution import Evolution
from po4ao.sim.optics.pupil import make_pupil
from po4ao.sim.optics.science import ScienceCamera, ScienceFrame
from po4ao.sim.optics.vibrations import Vibrations
from po4ao.sim.optics.wfs import WavefrontSensor, make_sensor


class Bench:
    """One physical AO bench, advanced frame by frame with :meth:`evolve_until`."""

    def __init__(self, cfg: Config, seed: int = 0, with_science: bool = True) -> None:
        self.cfg = cfg
        self.pupil = make_pupil(cfg.telescope)
        self.active = active_actuators(cfg.dm, self.pupil)
        n = cfg.dm.actuators_across
        self.grid_shape = (n, n)
        self.actuator_positions = actuator_grid_positions(n, cfg.dm.pitch_m)[self.active]
        self.dm: DeformableMirror | DriftingMirror = (
            DriftingMirror(cfg.dm, self.pupil, self.active, cfg.dm.misregistration, cfg.drift, cfg.loop.frame_rate_hz)
            if cfg.drift.active else DeformableMirror(cfg.dm, self.pupil, self.active, cfg.dm.misregistration))
        if cfg.dm.calibration_misregistration == cfg.dm.misregistration and not cfg.drift.active:
            self.dm_calibration: DeformableMirror | DriftingMirror = self.dm
        else:
            self.dm_calibration = DeformableMirror(cfg.dm, self.pupil, self.active, cfg.dm.calibration_misregistration)
        self._fit: LeastSquaresFit | None = None
        self._piston: tuple[np.ndarray, np.ndarray] | None = None
        """The mirror's piston command and its dual ``G p / (p^T G p)`` (``dm`` injection removes it)."""
        self.wfs: WavefrontSensor = make_sensor(cfg.wfs, self.pupil, lambda: self.fit)
        self._bootstrap_wfs: WavefrontSensor | None = None
        self.atmosphere = Atmosphere(cfg.atmosphere, self.pupil, seed)
        self.vibrations = (Vibrations(cfg.vibrations, self.pupil, cfg.telescope.diameter_m, cfg.loop.frame_rate_hz, seed)
                           if cfg.vibrations.modes else None)
        self.evolution = (Evolution(cfg.evolution, cfg.atmosphere, cfg.loop.frame_rate_hz, seed)
                          if cfg.evolution.active else None)
        self.control_radius_lambda_over_d = cfg.telescope.diameter_m / cfg.dm.pitch_m / 2
        self.science = ScienceCamera(cfg.science, self.pupil, self.control_radius_lambda_over_d) if with_science else None
        self._mask = self.pupil.mask
        self._w = np.asarray(self.pupil.aperture, dtype=float)[self._mask]
        self._w = self._w / self._w.sum()

    @property
    def fit(self) -> LeastSquaresFit:
        """Least-squares projection onto the operating mirror (built on first use: dense at ELT scale)."""
        if self._fit is None:
            self._fit = self.dm.fit()
        return self._fit

    @property
    def n_actuators(self) -> int:
        return int(self.active.sum())

    def reset(self, seed: int) -> None:
        self.atmosphere.reset(seed)
        if self.vibrations is not None:
            self.vibrations.reset(seed)
        if self.evolution is not None:
            self.evolution.reset(seed)
        if isinstance(self.dm, DriftingMirror):
            self.dm.reset()

    def evolve_until(self, t: float) -> None:
        """Advance the disturbance to time ``t`` (s). An evolving atmosphere's layers move at the winds of the
        frame the step starts from (frozen flow over the step), then the conditions advance to ``t``."""
        if self.evolution is not None:
            self.atmosphere.set_wind(self.evolution.wind_speeds_mps(), self.evolution.wind_directions_deg())
        self.atmosphere.evolve_until(t)
        if self.evolution is not None:
            self.evolution.evolve_until(t)
        if isinstance(self.dm, DriftingMirror):
            self.dm.evolve_until(t)
        if self.vibrations is not None:
            self.vibrations.evolve_until(t)

    def turbulence_opd(self) -> np.ndarray:
        """The disturbance's optical path on the pupil grid (m): the phase screens themselves, or with
        ``atmosphere.injection = dm`` their least-squares fit played as a shape of the operating mirror, less
        its piston command (a bench plays piston-free screens; the mirror's piston is not a flat path, so
        left in, it would add a shape no controller is meant to correct). The telescope's vibrations
        (``vibrations``) are part of it, and an evolving r0 (``evolution``) scales the screens."""
        opd = self.atmosphere.opd()
        if self.evolution is not None:
            opd *= self.evolution.opd_scale()
        if self.vibrations is not None:
            opd = opd + self.vibrations.opd()
        if self.cfg.atmosphere.injection == "dm":
            if self._piston is None:
                p = self.fit(np.ones(self.pupil.grid.size)).astype(np.float64)
                self._piston = (p, self.fit.gram @ p / (p @ self.fit.gram @ p))
            p, dual = self._piston
            command = self.fit(opd).astype(np.float64)
            return self.dm.opd(command - p * (dual @ command))
        return opd

    def residual_opd(self, command: np.ndarray) -> np.ndarray:
        """Turbulence minus the mirror's optical path (m) for a command over the active actuators (m)."""
        return self.turbulence_opd() - self.dm.opd(command)

    def measure(self, opd: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        """Sensor signal for a residual path (noiseless when ``rng`` is None)."""
        return self.wfs.measure(opd, rng)

    def calibration_signal(self, command: np.ndarray, wfs: WavefrontSensor | None = None) -> np.ndarray:
        """Noiseless signal of the calibration-registration mirror shape alone (no turbulence), through ``wfs``
        (default: the loop's sensor; e.g. :attr:`bootstrap_wfs`)."""
        return (wfs or self.wfs).measure(self.dm_calibration.opd(command), None)

    @property
    def bootstrap_wfs(self) -> WavefrontSensor:
        """The same pyramid with its modulation set to ``loop.bootstrap_modulation_lambda_over_d`` (the
        sensor a ``modulated`` bootstrap closes the loop with); built on first use."""
        if self._bootstrap_wfs is None:
            if self.cfg.wfs.kind != "pyramid":
                raise ValueError("loop.bootstrap: a modulated bootstrap needs wfs.kind=pyramid")
            loop = self.cfg.loop
            wfs = replace(self.cfg.wfs, modulation_lambda_over_d=loop.bootstrap_modulation_lambda_over_d,
                          modulation_steps=loop.bootstrap_modulation_steps)
            self._bootstrap_wfs = make_sensor(wfs, self.pupil, lambda: self.fit)
        return self._bootstrap_wfs

    def rms_nm(self, opd: np.ndarray) -> float:
        """Piston-removed RMS of a pupil optical path (nm), from the path itself (never from a wrapped phase)."""
        x = np.asarray(opd)[self._mask]
        mean = float(np.dot(self._w, x))
        return float(np.sqrt(np.dot(self._w, (x - mean) ** 2))) * 1e9

    def expose(self, opd: np.ndarray) -> ScienceFrame:
        if self.science is None:
            raise RuntimeError("this bench was built without the science path")
        return self.science.expose(opd)
