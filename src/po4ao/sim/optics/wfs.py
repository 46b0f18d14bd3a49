"""Wavefront sensors: the pyramid (optics + estimator) and the ideal sensor.

Both take the residual optical path on the pupil grid (m) and return a float32 signal vector.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import hcipy
import numpy as np

from po4ao.config import WFSConfig
from po4ao.sim.optics.dm import LeastSquaresFit
from po4ao.sim.optics.pupil import Pupil


class WavefrontSensor(Protocol):
    """What the bench, the calibration and the environment use of a sensor."""

    @property
    def n_signals(self) -> int: ...

    linear: bool
    """True when one reconstruction of a noiseless measurement is exact (the ideal sensor); False when the
    response depends on the residual (the pyramid's optical gains), so references iterate."""

    def measure(self, opd: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        """Signal for a residual optical path (m) on the pupil grid; noiseless when ``rng`` is None."""


def valid_subapertures(pupil: Pupil, n_sub: int) -> np.ndarray:
    """(n_sub, n_sub) mask of the valid subapertures, from the pupil geometry: at least half illuminated
    (each pupil image is the pupil at one pixel per subaperture). Selecting by intensity would drop the dim
    edge of the unevenly lit pupil images of a non-modulated pyramid."""
    f = pupil.grid.shape[0] // n_sub
    fraction = np.asarray(pupil.aperture, dtype=float).reshape(n_sub, f, n_sub, f).mean(axis=(1, 3))
    return fraction >= 0.5


class PyramidSensor:
    """Pyramid WFS: optics (hcipy, modulated or not), detector (photon and read noise) and estimator.

    The four pupil images, ``pupil_separation`` diameters apart, fall on a detector ``(1 + separation)``
    diameters wide with ``detector_binning`` pixels per subaperture; a circular field stop of
    ``field_stop_lambda_over_d`` sits at the apex. Each pupil image is binned to ``subapertures`` pixels
    across. The estimator returns either the two normalised differences (``slopes``) or the valid pixels
    (``pixels``), both divided by the mean intensity per valid pixel (global normalisation) and with the
    flat-wavefront reference subtracted.
    """

    linear = False

    def __init__(self, cfg: WFSConfig, pupil: Pupil) -> None:
        self.cfg = cfg
        self.pupil = pupil
        d = pupil.diameter_m
        n_sub = cfg.subapertures
        self._bin = cfg.detector_binning
        m = n_sub * self._bin  # detector pixels across one pupil image
        self._offset = round(cfg.pupil_separation * m)  # first pixel of the far images (schema: whole)
        width_px = self._offset + m
        out_grid = hcipy.make_pupil_grid(width_px, width_px * d / m)
        extent = float(np.max(pupil.grid.delta * pupil.grid.dims))
        q = max(cfg.focal_sampling, int(np.ceil(width_px * d / m / extent - 1e-9)))
        num_airy = cfg.field_stop_lambda_over_d or None
        self._optics_plain = hcipy.PyramidWavefrontSensorOptics(
            pupil.grid, out_grid, separation=cfg.pupil_separation * d, pupil_diameter=d,
            wavelength_0=cfg.wavelength_m, q=q, num_airy=num_airy)
        if cfg.modulation_lambda_over_d > 0:
            self._optics = hcipy.ModulatedPyramidWavefrontSensorOptics(
                self._optics_plain, cfg.modulation_lambda_over_d * cfg.wavelength_m / d,
                num_steps=cfg.modulation_steps, fast_modulation_method=True)
        else:
            self._optics = self._optics_plain
        self._amplitude = np.asarray(pupil.aperture, dtype=complex)
        # hcipy's Wavefront.power is |E|^2 times the pixel area: normalise so the detector receives
        # exactly photons_per_frame photons for a flat wavefront (before the pyramid's spatial filter).
        self._norm = 1.0 / np.sqrt(np.sum(np.abs(self._amplitude) ** 2 * np.asarray(pupil.grid.weights)))
        self.n_sub = n_sub
        self.valid = valid_subapertures(pupil, n_sub)
        ref = self.image(np.zeros(pupil.grid.size), rng=None)
        self.reference = self._estimate(ref, subtract=False)

    def image(self, opd: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        """Binned detector image (photons) for a residual path ``opd`` (m); noise when ``rng`` is given."""
        k = 2 * np.pi / self.cfg.wavelength_m
        field = self._amplitude * np.exp(1j * k * np.asarray(opd)) * self._norm * np.sqrt(self.cfg.photons_per_frame)
        wf = hcipy.Wavefront(hcipy.Field(field, self.pupil.grid), self.cfg.wavelength_m)
        out = self._optics.forward(wf)
        if isinstance(out, list):
            power = np.sum([np.asarray(w.power) for w in out], axis=0) / len(out)
        else:
            power = np.asarray(out.power)
        img = self._bin_detector(power)
        if rng is not None:
            if self.cfg.photon_noise:
                img = rng.poisson(np.maximum(img, 0)).astype(float)
            if self.cfg.read_noise_e > 0:
                img = img + rng.normal(0.0, self.cfg.read_noise_e, img.shape)
        return img

    def _bin_detector(self, power: np.ndarray) -> np.ndarray:
        """Detector pixels summed to subapertures: the whole detector binned when the far pupil images start on
        a bin boundary (images touching: the default), else the four pupil images, stacked (4, n, n)."""
        b, s, o = self._bin, self.n_sub, self._offset
        w = o + s * b
        power = power.reshape(w, w)
        if o % b == 0:
            return power.reshape(w // b, b, w // b, b).sum(axis=(1, 3))
        m = s * b
        return np.stack([power[r:r + m, c:c + m].reshape(s, b, s, b).sum(axis=(1, 3))
                         for r, c in ((0, 0), (0, o), (o, 0), (o, o))])

    def _quadrants(self, img: np.ndarray) -> np.ndarray:
        """The four pupil images, each ``subapertures`` across (pixels between them are not read)."""
        if img.ndim == 3:
            return img
        s, o = self.n_sub, self._offset // self._bin
        return np.stack([img[r:r + s, c:c + s] for r, c in ((0, 0), (0, o), (o, 0), (o, o))])

    def _estimate(self, img: np.ndarray, subtract: bool = True) -> np.ndarray:
        q = self._quadrants(img)[:, self.valid]
        norm = q.sum() / q.shape[1]
        if norm <= 0:
            norm = 1.0
        if self.cfg.signal == "slopes":
            sx = (q[0] + q[2] - q[1] - q[3]) / norm
            sy = (q[0] + q[1] - q[2] - q[3]) / norm
            sig = np.concatenate([sx, sy])
        else:
            sig = q.ravel() / norm
        sig = sig.astype(np.float32)
        return sig - self.reference if subtract else sig

    @property
    def n_signals(self) -> int:
        return int(self.reference.size)

    def measure(self, opd: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        """Reference-subtracted, globally normalised signal for residual path ``opd`` (m)."""
        return self._estimate(self.image(opd, rng))


class IdealSensor:
    """Noiseless least-squares projection of the piston-free residual path onto the DM influence functions.

    Piston is removed first (the pupil-weighted mean): a sensor sees no piston, and the turbulence's piston
    (of order a micron) would otherwise be fitted and land in the KL modes through the reconstructor, which
    is orthogonal to piston in the pupil metric only."""

    linear = True

    def __init__(self, fit: LeastSquaresFit, aperture: np.ndarray) -> None:
        self._fit = fit
        w = np.asarray(aperture, dtype=float)
        self._weights = w / w.sum()
        self.n_signals = fit.gram.shape[0]

    def measure(self, opd: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        opd = np.asarray(opd)
        return self._fit(opd - float(self._weights @ opd))


def make_sensor(cfg: WFSConfig, pupil: Pupil, fit: Callable[[], LeastSquaresFit]) -> WavefrontSensor:
    """The sensor ``cfg.kind`` names; ``fit`` builds the mirror's least-squares fit (the ideal sensor's
    optics) only when needed."""
    if cfg.kind == "pyramid":
        return PyramidSensor(cfg, pupil)
    return IdealSensor(fit(), pupil.aperture)
