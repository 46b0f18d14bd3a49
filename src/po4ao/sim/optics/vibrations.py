"""Telescope vibrations: narrow lines on low-order Zernike modes, sampled at the loop's frame rate.

Each line is one mode's coefficient in time, ``x_t`` (m of RMS optical path over the pupil), of one of two kinds:

* damping 0: a sinusoid ``sqrt(2) a sin(2 pi f t + phase)``, its phase drawn from the seed (RMS ``a``);
* damping ``z`` in (0, 1): a resonance, the damped oscillator ``x'' + 2 z w x' + w^2 x = noise`` (``w = 2 pi f``)
  sampled at the frame interval ``dt``, i.e. the AR(2) process ``x_t = 2 r cos(w_d dt) x_{t-1} - r^2 x_{t-2} + e_t``
  with ``r = exp(-z w dt)`` and ``w_d = w sqrt(1 - z^2)``, the white drive ``e_t`` scaled so that the stationary
  variance is ``a^2``, and the run starting from the stationary distribution (no transient).

The lines are added to the turbulence's optical path (:class:`~po4ao.sim.optics.bench.Bench`), frame by frame.
"""

from __future__ import annotations

import hcipy
import numpy as np

from po4ao.config import VibrationConfig
from po4ao.sim.optics.pupil import Pupil

NM = 1e-9


def ar2_coefficients(frequency_hz: float, damping: float, rate_hz: float) -> tuple[float, float, float]:
    """``(phi1, phi2, drive)`` of a resonance of unit stationary variance: ``x_t = phi1 x_{t-1} + phi2 x_{t-2} +
    drive e_t`` with ``e_t`` standard normal."""
    w, dt = 2 * np.pi * frequency_hz, 1.0 / rate_hz
    r = np.exp(-damping * w * dt)
    phi1, phi2 = 2 * r * np.cos(w * np.sqrt(1 - damping**2) * dt), -r * r
    gamma0 = (1 - phi2) / ((1 + phi2) * ((1 - phi2) ** 2 - phi1**2))  # the variance for a unit drive
    return float(phi1), float(phi2), float(1 / np.sqrt(gamma0))


class Line:
    """One line's coefficient series, frame by frame (m)."""

    def __init__(self, frequency_hz: float, amplitude_m: float, damping: float, rate_hz: float) -> None:
        self.frequency_hz, self.amplitude_m, self.damping, self.rate_hz = frequency_hz, amplitude_m, damping, rate_hz
        if damping > 0:
            self.phi1, self.phi2, self.drive = ar2_coefficients(frequency_hz, damping, rate_hz)
        self.reset(np.random.default_rng(0))

    def reset(self, rng: np.random.Generator) -> None:
        """Frame 0 of a new run, drawn from ``rng``: the sinusoid's phase, or the resonance's first two values from
        its stationary distribution."""
        self.frame = 0
        if self.damping == 0:
            self.phase = float(rng.uniform(0, 2 * np.pi))
            self.value = self._sinusoid(0)
            return
        rho = self.phi1 / (1 - self.phi2)  # the lag-1 correlation of the stationary process
        a, b = rng.standard_normal(2)
        self._previous = self.amplitude_m * a
        self.value = self.amplitude_m * (rho * a + np.sqrt(1 - rho * rho) * b)
        self._rng = rng

    def _sinusoid(self, frame: int) -> float:
        return float(np.sqrt(2) * self.amplitude_m * np.sin(2 * np.pi * self.frequency_hz * frame / self.rate_hz
                                                             + self.phase))

    def advance(self) -> None:
        """The next frame's value."""
        self.frame += 1
        if self.damping == 0:
            self.value = self._sinusoid(self.frame)
            return
        nxt = (self.phi1 * self.value + self.phi2 * self._previous
               + self.drive * self.amplitude_m * float(self._rng.standard_normal()))
        self._previous, self.value = self.value, nxt


def unit_zernike(noll: int, pupil: Pupil, diameter_m: float) -> np.ndarray:
    """Zernike mode ``noll`` on the pupil grid, scaled to a unit RMS (piston-free) over the pupil's transmission,
    the weights :meth:`Bench.rms_nm` measures with: a coefficient of 1 nm is 1 nm RMS of optical path."""
    n, m = hcipy.noll_to_zernike(noll)
    z = np.asarray(hcipy.zernike(n, m, diameter_m, pupil.grid), dtype=np.float64)
    mask = pupil.mask
    w = np.asarray(pupil.aperture, dtype=np.float64)[mask]
    w = w / w.sum()
    z = z - float(np.dot(w, z[mask]))
    z[~mask] = 0.0
    return z / float(np.sqrt(np.dot(w, z[mask] ** 2)))


class Vibrations:
    """The lines of ``cfg`` on ``pupil`` at ``rate_hz``: :meth:`evolve_until` a time, :meth:`opd` their path (m)."""

    def __init__(self, cfg: VibrationConfig, pupil: Pupil, diameter_m: float, rate_hz: float, seed: int) -> None:
        self.cfg, self.rate_hz = cfg, float(rate_hz)
        self.modes = np.array([unit_zernike(j, pupil, diameter_m) for j in cfg.modes]).reshape(len(cfg.modes), -1)
        self.lines = [Line(f, a * NM, z, rate_hz) for f, a, z in zip(cfg.frequencies_hz, cfg.amplitudes_nm,
                                                                    cfg.damping)]
        self.reset(seed)

    def reset(self, seed: int) -> None:
        """Frame 0 of the run of ``seed`` (same seed, same series; its own draws, not the turbulence's)."""
        children = np.random.SeedSequence([int(seed), 0x76696272]).spawn(len(self.lines))
        for line, child in zip(self.lines, children):
            line.reset(np.random.default_rng(child))

    def evolve_until(self, t: float) -> None:
        """Advance every line to the frame of time ``t`` (s)."""
        frame = round(t * self.rate_hz)
        for line in self.lines:
            while line.frame < frame:
                line.advance()

    def coefficients(self) -> np.ndarray:
        """Each line's coefficient now (m RMS over the pupil)."""
        return np.array([line.value for line in self.lines])

    def opd(self) -> np.ndarray:
        """The lines' optical path on the pupil grid now (m)."""
        return self.coefficients() @ self.modes


def line_series(frequency_hz: float, amplitude_nm: float, damping: float, rate_hz: float, frames: int,
                seed: int = 0) -> np.ndarray:
    """``frames`` values (nm) of one line, as the bench plays it (for its tests and for reports)."""
    line = Line(frequency_hz, amplitude_nm, damping, rate_hz)
    line.reset(np.random.default_rng(seed))
    out = np.empty(frames)
    for i in range(frames):
        out[i] = line.value
        line.advance()
    return out
