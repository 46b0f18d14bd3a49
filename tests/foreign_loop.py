"""An AO loop this project did not build: numpy only, written from scratch for the tests, with its own conventions.

* A circular pupil of ``PUPIL`` pixels; frozen-flow turbulence: one periodic von Karman phase screen (FFT) blown
  across the pupil at ``wind`` pixels per frame (bilinear sub-pixel shifts), in microns of optical path.
* A Gaussian-influence mirror on a *hexagonal* actuator layout (so the RTC's vector is not a square grid): the
  actuators within the pupil plus a margin, in the order of their angle around the centre (not row-major).
* A linear Shack-Hartmann-like sensor: x and y phase gradients averaged over square subapertures, plus Gaussian read
  noise; a two-frame delay line (the command computed from frame t acts from frame t + 2).
* Commands in microns. The calibration is the user's: push-pull interaction matrix, a modal basis from the SVD of
  the interaction matrix (mirror eigenmodes, strongest first), a modal reconstructor on the leading 80 %.

It knows its own truth (:meth:`ForeignLoop.true_residual_rms`), which the tests use to judge; po4ao never sees it.
"""

from __future__ import annotations

import numpy as np

PUPIL = 24
"""Pupil diameter (pixels)."""
SUB = 3
"""Subaperture side (pixels): an 8x8 lenslet grid."""


def von_karman_screen(n: int, r0_px: float, L0_px: float, rng: np.random.Generator) -> np.ndarray:
    """A periodic (n, n) phase screen of optical path (microns at 0.5 um, r0 in pixels)."""
    f = np.fft.fftfreq(n)
    fx, fy = np.meshgrid(f, f)
    f2 = fx**2 + fy**2 + 1.0 / L0_px**2
    psd = 0.023 * r0_px ** (-5.0 / 3.0) * f2 ** (-11.0 / 6.0)
    psd[0, 0] = 0.0
    c = (rng.standard_normal((n, n)) + 1j * rng.standard_normal((n, n))) * np.sqrt(psd)
    phase = np.real(np.fft.ifft2(c)) * n  # rad at 0.5 um
    return phase * 0.5 / (2 * np.pi)  # microns of optical path


def hexagonal_actuators(pitch: float, radius: float) -> np.ndarray:
    """(n, 2) positions (pixels, centred) of a hexagonal layout within ``radius``, ordered by angle then radius."""
    pts = []
    rows = int(radius / (pitch * np.sqrt(3) / 2)) + 2
    for j in range(-rows, rows + 1):
        y = j * pitch * np.sqrt(3) / 2
        off = 0.5 * pitch if j % 2 else 0.0
        for i in range(-rows - 1, rows + 2):
            x = i * pitch + off
            if np.hypot(x, y) <= radius:
                pts.append((x, y))
    p = np.asarray(pts)
    order = np.lexsort((np.hypot(p[:, 0], p[:, 1]), np.round(np.arctan2(p[:, 1], p[:, 0]), 6)))
    return p[order]


class ForeignLoop:
    """The loop, frame by frame (``step(command) -> signals``); ``replayable`` is False: po4ao must not rewind it."""

    replayable = False

    def __init__(self, wind: tuple[float, float] = (0.9, 0.35), noise: float = 0.02, seed: int = 0,
                 r0_px: float = 5.0, pitch: float = 3.0, delay: int = 2) -> None:
        self.rng_seed = seed
        n = PUPIL
        y, x = np.mgrid[0:n, 0:n] - (n - 1) / 2
        self.pupil = np.hypot(x, y) <= n / 2
        self.positions = hexagonal_actuators(pitch, n / 2 + 0.6 * pitch)
        # Gaussian influence functions, 0.3 coupling at one pitch
        d2 = (x[None] - self.positions[:, 0, None, None]) ** 2 + (y[None] - self.positions[:, 1, None, None]) ** 2
        self.influence = np.exp(np.log(0.3) * d2 / pitch**2)  # (n_act, n, n), microns per micron
        nsub = n // SUB
        cells = self.pupil.reshape(nsub, SUB, nsub, SUB).mean(axis=(1, 3))
        self.valid = cells >= 0.5
        self.wind = np.asarray(wind, dtype=float)
        self.noise = float(noise)
        self.delay = int(delay)
        self.r0_px = r0_px
        self.screen = von_karman_screen(256, r0_px, 60.0, np.random.default_rng(seed))
        self.reset(seed)

    # -- physics --------------------------------------------------------------------------------------
    def mirror(self, command: np.ndarray) -> np.ndarray:
        return np.tensordot(command, self.influence, axes=1)

    def turbulence(self, t: int) -> np.ndarray:
        """The screen under the pupil at frame t (bilinear, periodic)."""
        n, big = PUPIL, self.screen.shape[0]
        sx, sy = self.wind * t
        ix, fx = int(np.floor(sx)), sx - np.floor(sx)
        iy, fy = int(np.floor(sy)), sy - np.floor(sy)
        rows = (np.arange(n + 1) + iy) % big
        cols = (np.arange(n + 1) + ix) % big
        w = self.screen[np.ix_(rows, cols)]
        return ((1 - fy) * ((1 - fx) * w[:-1, :-1] + fx * w[:-1, 1:]) + fy * ((1 - fx) * w[1:, :-1] + fx * w[1:, 1:]))

    def sense(self, opd: np.ndarray, noisy: bool = True) -> np.ndarray:
        """Mean x and y gradients over each valid subaperture (inside the pupil only), plus read noise."""
        m = self.pupil
        gx = np.zeros_like(opd)
        gy = np.zeros_like(opd)
        gx[:, :-1] = (opd[:, 1:] - opd[:, :-1]) * (m[:, 1:] & m[:, :-1])
        gy[:-1, :] = (opd[1:, :] - opd[:-1, :]) * (m[1:, :] & m[:-1, :])
        nsub = PUPIL // SUB
        sx = gx.reshape(nsub, SUB, nsub, SUB).mean(axis=(1, 3))[self.valid]
        sy = gy.reshape(nsub, SUB, nsub, SUB).mean(axis=(1, 3))[self.valid]
        s = np.concatenate([sx, sy])
        if noisy and self.noise:
            s = s + self.noise * self._rng.standard_normal(s.size)
        return s

    # -- the loop (what po4ao drives) ------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> np.ndarray:
        """A new run from a flat mirror; the seed (a test harness's choice) picks where on the screen it starts and
        the noise draws."""
        s = self.rng_seed if seed is None else int(seed)
        self._rng = np.random.default_rng([s, 1])
        self._t0 = int(np.random.default_rng([s, 2]).integers(0, 10_000))
        self._t = 0
        self._v = np.zeros(len(self.positions))
        self._line = [self._v.copy() for _ in range(self.delay - 1)]
        self._residual = self.turbulence(self._t0) - self.mirror(self._v)
        return self.sense(self._residual)

    def step(self, command: np.ndarray) -> np.ndarray:
        self._v = np.asarray(command, dtype=float).copy()
        self._line.append(self._v)
        applied = self._line.pop(0)
        self._t += 1
        self._residual = self.turbulence(self._t0 + self._t) - self.mirror(applied)
        return self.sense(self._residual)

    @property
    def command(self) -> np.ndarray:
        return self._v.copy()

    # -- the test's own truth --------------------------------------------------------------------------
    def true_residual_rms(self) -> float:
        r = self._residual[self.pupil]
        return float(np.sqrt(np.mean((r - r.mean()) ** 2)))

    # -- the user's calibration ------------------------------------------------------------------------
    def calibrate(self, amplitude: float = 0.01, controlled: float = 0.8) -> dict[str, np.ndarray | int]:
        """Push-pull interaction matrix, SVD modal basis, modal reconstructor (what a user brings to po4ao)."""
        n_act = len(self.positions)
        im = np.stack([(self.sense(self.mirror(amplitude * e), False) - self.sense(self.mirror(-amplitude * e), False))
                       / (2 * amplitude) for e in np.eye(n_act)], axis=1)
        u, sv, vt = np.linalg.svd(im, full_matrices=False)
        m2c = vt.T  # command per unit modal coefficient, strongest first
        nc = round(controlled * int(np.sum(sv > 1e-6 * sv[0])))
        # modal reconstructor: signals -> the command increment that corrects the residual
        rec = m2c[:, :nc] @ np.diag(1.0 / sv[:nc]) @ u[:, :nc].T
        f = self.influence[:, self.pupil]  # the influence functions over the pupil
        gram = f @ f.T / self.pupil.sum()  # pupil-mean inner product of commands
        return {"interaction_matrix": im, "modal_basis": m2c, "n_controlled": nc, "reconstructor": rec,
                "inner_product": gram}

    def fitting_rms(self, frames: int = 200, seed: int = 0) -> float:
        """The mirror's best fit of the turbulence, frame by frame (no delay, no noise): the floor of any controller."""
        self.reset(seed)
        f = self.influence[:, self.pupil]
        pinv = np.linalg.pinv(f.T)
        out = []
        for t in range(frames):
            turb = self.turbulence(self._t0 + t)[self.pupil]
            r = turb - f.T @ (pinv @ turb)
            out.append(np.mean((r - r.mean()) ** 2))
        return float(np.sqrt(np.mean(out)))
