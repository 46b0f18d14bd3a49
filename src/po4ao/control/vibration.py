"""Vibration-aware prediction of the low-order modes: a Kalman filter on lines identified in their pseudo-open loop.

Telescope vibrations put narrow lines on tip and tilt (structural resonances, cryocoolers, fans: 10-100 Hz, the ones
that dominate SPHERE's and Keck's low-order residuals). A short linear filter of the pseudo-open-loop (POL) history
(the EOF's) cannot resolve a line from the turbulence and the noise on the same mode; the LQG controllers of SPHERE
and GPI do it with a model (Petit et al. 2008, Meimon et al. 2010): each line is a damped oscillator driven by white
noise, the turbulence a slow process, the sensor adds white noise, and a steady-state Kalman filter of that model
predicts the POL coefficient ``delay`` frames ahead.

Here, per mode (the first ``n`` controlled KL modes: tip and tilt), from a POL record:

* **identification** (:func:`identify`): the record's averaged periodogram (Hann windows, half overlapping), its
  baseline (a running median, which keeps a monotone spectrum and drops narrow peaks), the turbulence and the noise
  fitted to the baseline (a double real pole ``a`` at corner ``f_c``: ``x_t = 2a x_{t-1} - a^2 x_{t-2} + w_t``, plus
  a white floor), and every peak ``threshold`` times above the baseline a line: its frequency (the peak, refined by a
  parabola), its damping (its half-power width, less the window's) and its variance (its excess power over the
  baseline);
* **the model** (:meth:`ModeModel.state_space`): each component an AR(2) of state ``(x_t, x_{t-1})``, the line of
  frequency f and damping z with ``a1 = 2 exp(-z w T) cos(w T sqrt(1 - z^2))``, ``a2 = -exp(-2 z w T)``, its
  innovation variance the one that gives the line's variance; the measurement the sum of the components plus noise;
* **prediction** (:class:`ModePredictor`): the steady-state Kalman filter (the discrete algebraic Riccati equation's
  solution, :func:`riccati`), updated with each frame's POL coefficient, then ``C A^delay`` of the filtered state.

The turbulence's own model here is crude (one slow process per mode); the EOF's spatio-temporal filter predicts
the turbulence of tip and tilt better from every mode's history. So the EOF uses the filter for the lines alone
(:class:`VibrationPredictor`): it takes each frame's filtered lines out of the POL coefficients its filter sees and
learns from, and adds the lines predicted ``delay`` frames ahead to its filter's prediction.

The identification needs only what a real-time computer records (the POL coefficients of an integrator loop); no
simulation truth is read.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

HANN_HALF_POWER_BINS = 1.44
"""The half-power width of a Hann window's main lobe, in bins: a pure sinusoid's peak is this wide."""
MIN_DAMPING, MAX_DAMPING = 1e-4, 0.2


@dataclass(frozen=True)
class Line:
    """One vibration line of a mode's POL coefficient."""

    frequency_hz: float
    damping: float
    """Damping ratio of the oscillator (its line about ``2 damping frequency`` wide at half power)."""
    rms: float
    """Its RMS (the record's unit)."""

    def describe(self) -> dict[str, float]:
        return {"frequency_hz": self.frequency_hz, "damping": self.damping, "rms": self.rms}


def ar2_line(frequency_hz: float, damping: float, frame_rate_hz: float) -> tuple[float, float]:
    """``(a1, a2)`` of a damped oscillator sampled at the frame rate: ``x_t = a1 x_{t-1} + a2 x_{t-2} + w_t``."""
    w = 2 * np.pi * frequency_hz / frame_rate_hz
    r = np.exp(-damping * w)
    return float(2 * r * np.cos(w * np.sqrt(1 - damping**2))), float(-(r**2))


def ar2_variance_gain(a1: float, a2: float) -> float:
    """Stationary variance of an AR(2) per unit innovation variance."""
    return float((1 - a2) / ((1 + a2) * ((1 - a2) ** 2 - a1**2)))


@dataclass(frozen=True)
class ModeModel:
    """A mode's POL coefficient: turbulence (a double pole ``turbulence_pole``) + lines + white noise."""

    frame_rate_hz: float
    turbulence_pole: float
    turbulence_innovation: float
    """Innovation variance of the turbulence's AR(2)."""
    noise_variance: float
    lines: tuple[Line, ...]

    def components(self) -> list[tuple[float, float, float]]:
        """``(a1, a2, innovation variance)`` of each AR(2) component: the turbulence first, then each line."""
        a = self.turbulence_pole
        out = [(2 * a, -(a**2), self.turbulence_innovation)]
        for line in self.lines:
            a1, a2 = ar2_line(line.frequency_hz, line.damping, self.frame_rate_hz)
            out.append((a1, a2, line.rms**2 / ar2_variance_gain(a1, a2)))
        return out

    def state_space(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """``(A, Q, C, R)``: ``s_{t+1} = A s_t + q_t`` (cov Q), ``y_t = C s_t + n_t`` (var R)."""
        comps = self.components()
        n = 2 * len(comps)
        A, Q, C = np.zeros((n, n)), np.zeros((n, n)), np.zeros(n)
        for k, (a1, a2, q) in enumerate(comps):
            i = 2 * k
            A[i, i], A[i, i + 1], A[i + 1, i] = a1, a2, 1.0
            Q[i, i] = q
            C[i] = 1.0
        return A, Q, C, float(self.noise_variance)

    def describe(self) -> dict:
        return {"turbulence_corner_hz": float(-np.log(self.turbulence_pole) * self.frame_rate_hz / (2 * np.pi)),
                "turbulence_rms": float(np.sqrt(self.turbulence_innovation
                                                * ar2_variance_gain(*self.components()[0][:2]))),
                "noise_rms": float(np.sqrt(self.noise_variance)), "lines": [ln.describe() for ln in self.lines]}


def riccati(A: np.ndarray, C: np.ndarray, Q: np.ndarray, R: float, max_iterations: int = 200) -> np.ndarray:
    """The steady-state prior covariance ``P = A P A' - A P C' (C P C' + R)^-1 C P A' + Q`` of the filter of
    ``s_{t+1} = A s_t + q_t``, ``y_t = C s_t + n_t``, by the structured doubling algorithm (it converges quadratically,
    and stays well behaved with poles next to the unit circle: narrow lines, a slow turbulence)."""
    n = A.shape[0]
    Ak, G, H, eye = A.T.copy(), np.outer(C, C) / R, Q.copy(), np.eye(n)
    for _ in range(max_iterations):
        W = np.linalg.solve(eye + G @ H, eye)
        A_next = Ak @ W @ Ak
        G_next = G + Ak @ W @ G @ Ak.T
        H_next = H + Ak.T @ H @ W @ Ak
        converged = np.linalg.norm(H_next - H) <= 1e-13 * np.linalg.norm(H_next)
        Ak, G, H = A_next, 0.5 * (G_next + G_next.T), 0.5 * (H_next + H_next.T)
        if converged:
            return H
    raise ValueError("the Kalman filter's Riccati equation did not converge (an unstable model?)")


def periodogram(x: np.ndarray, segment: int) -> np.ndarray:
    """Averaged periodogram of ``x`` (Hann windows of ``segment`` frames, half overlapping, means removed), bins
    0..segment/2, normalised so that ``(P_0 + 2 sum P_k + P_{N/2}) / N`` is the variance."""
    x = np.asarray(x, dtype=np.float64)
    window = np.hanning(segment)
    starts = range(0, x.size - segment + 1, segment // 2)
    frames = np.stack([x[s:s + segment] - x[s:s + segment].mean() for s in starts])
    spectra = np.abs(np.fft.rfft(frames * window, axis=1)) ** 2
    return spectra.mean(axis=0) / np.sum(window**2)


def running_median(p: np.ndarray, width: int) -> np.ndarray:
    half = width // 2
    padded = np.pad(p, half, mode="edge")
    return np.array([np.median(padded[k:k + width]) for k in range(p.size)])


def _fit_turbulence(freq: np.ndarray, baseline: np.ndarray, frame_rate_hz: float) -> tuple[float, float, float]:
    """``(pole, innovation variance, noise variance)`` of the turbulence + floor that best fit the baseline in
    relative error, the corner searched on a grid."""
    z = np.exp(-2j * np.pi * freq / frame_rate_hz)
    weight = np.sqrt(freq[0] / freq)  # every decade of frequency counts alike (the baseline's bins are linear)
    best: tuple[float, float, float, float] | None = None
    for corner in np.geomspace(0.05, frame_rate_hz / 4, 48):
        a = float(np.exp(-2 * np.pi * corner / frame_rate_hz))
        shape = 1.0 / np.abs(1 - a * z) ** 4
        design = np.stack([shape / baseline, 1.0 / baseline], axis=1) * weight[:, None]
        coef, *_ = np.linalg.lstsq(design, weight, rcond=None)
        if coef[0] <= 0 or coef[1] < 0:  # one component alone (a negative one is not a spectrum)
            only = design[:, :1] if coef[0] > 0 else design[:, 1:]
            c, *_ = np.linalg.lstsq(only, weight, rcond=None)
            coef = np.array([max(c[0], 1e-30), 0.0]) if coef[0] > 0 else np.array([1e-30, max(c[0], 0.0)])
        err = float(np.sum((design @ coef - weight) ** 2))
        if best is None or err < best[0]:
            best = (err, a, float(coef[0]), float(coef[1]))
    assert best is not None
    return best[1], best[2], max(best[3], 1e-30)


def identify(series: np.ndarray, frame_rate_hz: float, max_lines: int = 4, threshold: float = 6.0,
             segment: int | None = None) -> ModeModel:
    """A mode's model from its POL record ``series`` (T,): the turbulence, the noise floor and up to ``max_lines``
    lines, each a peak at least ``threshold`` times its baseline (module docstring)."""
    x = np.asarray(series, dtype=np.float64)
    if segment is None:
        segment = int(min(2048, 2 ** np.floor(np.log2(max(x.size // 4, 64)))))
    if x.size < 2 * segment:
        raise ValueError(f"a record of {x.size} frames is too short to identify lines (needs {2 * segment})")
    p = periodogram(x, segment)
    df = frame_rate_hz / segment
    freq = np.arange(p.size) * df
    baseline = np.maximum(running_median(p, 15), 1e-300)
    pole, innovation, noise = _fit_turbulence(freq[1:], baseline[1:], frame_rate_hz)
    # a noise floor fitted at 0 would make the filter trust every frame blindly (and its Riccati equation singular):
    # the sensor's noise is at least a hundredth of the spectrum's lowest baseline
    noise = max(noise, 1e-2 * float(baseline[1:].min()))
    excess = p - baseline
    lines: list[Line] = []
    candidates = [k for k in range(3, p.size - 1)
                  if p[k] >= threshold * baseline[k] and p[k] >= p[k - 1] and p[k] >= p[k + 1]]
    for k in sorted(candidates, key=lambda k: -excess[k]):
        if len(lines) >= max_lines:
            break
        lp = np.log(p[k - 1:k + 2])
        curvature = lp[0] - 2 * lp[1] + lp[2]
        shift = 0.5 * (lp[0] - lp[2]) / curvature if curvature < 0 else 0.0
        f0 = (k + float(np.clip(shift, -0.5, 0.5))) * df
        if any(abs(f0 - ln.frequency_hz) < 3 * df for ln in lines):
            continue
        half = excess[k] / 2
        lo, hi = k, k
        while lo > 1 and excess[lo - 1] > half:
            lo -= 1
        while hi < p.size - 2 and excess[hi + 1] > half:
            hi += 1
        # the half-power crossings, interpolated linearly on each side
        left = lo - (excess[lo] - half) / max(excess[lo] - excess[lo - 1], 1e-300)
        right = hi + (excess[hi] - half) / max(excess[hi] - excess[hi + 1], 1e-300)
        width_hz = max(right - left - HANN_HALF_POWER_BINS, 0.5) * df
        damping = float(np.clip(width_hz / (2 * f0), MIN_DAMPING, MAX_DAMPING))
        span = slice(max(k - 3, 1), min(k + 4, p.size))
        variance = 2 * float(np.sum(np.maximum(excess[span], 0))) / segment
        lines.append(Line(float(f0), damping, float(np.sqrt(variance))))
    return ModeModel(float(frame_rate_hz), pole, innovation, noise, tuple(sorted(lines, key=lambda ln: ln.frequency_hz)))


class ModePredictor:
    """The steady-state Kalman filter of one mode's model: each frame's POL coefficient in; the whole coefficient
    predicted ``delay`` frames ahead, and its lines' part, now (filtered) and ahead, out."""

    def __init__(self, model: ModeModel, delay: int) -> None:
        self.model = model
        A, Q, C, R = model.state_space()
        P = riccati(A, C, Q, R)
        """The prior (one-step predicted) state covariance."""
        self.A, self.C = A, C
        self.gain = P @ C / float(C @ P @ C + R)
        """The Kalman gain of the measurement update."""
        ahead = np.linalg.matrix_power(A, int(delay))
        self.ahead = C @ ahead
        """``C A^delay``: the filtered state -> the prediction ``delay`` frames ahead."""
        lines = C.copy()
        lines[:2] = 0.0  # the turbulence's component is the first
        self.lines_now_row, self.lines_ahead_row = lines, lines @ ahead
        self.prior_covariance = P
        self.delay = int(delay)
        self.reset()

    def reset(self) -> None:
        self.prior = np.zeros(self.A.shape[0])
        self.post = np.zeros(self.A.shape[0])

    def update(self, y: float) -> float:
        """The frame's POL coefficient in; the prediction for ``delay`` frames ahead out."""
        self.post = self.prior + self.gain * (y - self.C @ self.prior)
        self.prior = self.A @ self.post
        return float(self.ahead @ self.post)

    @property
    def lines_now(self) -> float:
        """The lines' part of the last coefficient, filtered."""
        return float(self.lines_now_row @ self.post)

    @property
    def lines_ahead(self) -> float:
        """The lines' part predicted ``delay`` frames ahead."""
        return float(self.lines_ahead_row @ self.post)

    def prediction_error_variance(self) -> float:
        """The model's variance of ``s_{t+delay} - prediction`` (s the noiseless coefficient) in steady state."""
        A, C, P = self.A, self.C, self.prior_covariance
        Q = self.model.state_space()[1]
        S = P - np.outer(self.gain, C @ P)  # the filtered (posterior) covariance
        for _ in range(self.delay):
            S = A @ S @ A.T + Q
        return float(C @ S @ C)


@dataclass(frozen=True)
class Replayed:
    """A :class:`VibrationPredictor` run over a POL record (T frames)."""

    whole: np.ndarray
    """(T, n_modes): row t the prediction of the whole coefficients (the model's) for frame t + delay."""
    lines_ahead: np.ndarray
    """(T, n_modes): row t the prediction of their lines for frame t + delay."""
    line_free: np.ndarray
    """(T, modes): the record without its lines (each frame's filtered lines taken out of the first n_modes)."""


class VibrationPredictor:
    """One :class:`ModePredictor` per mode for the first ``len(models)`` controlled modes, stepped together (their
    states stacked, their matrices block-diagonal: a frame is five small products). Beside a linear predictor of the
    turbulence (the EOF's filter, :class:`~po4ao.control.eof.EOFLaw`), it takes the lines out of the POL
    coefficients the filter sees (:attr:`lines_now`) and puts them back predicted (:attr:`lines_ahead`)."""

    def __init__(self, models: list[ModeModel], delay: int) -> None:
        self.models = list(models)
        self.modes = [ModePredictor(m, delay) for m in self.models]
        self.n_modes = len(self.modes)
        sizes = [m.A.shape[0] for m in self.modes]
        starts = np.concatenate([[0], np.cumsum(sizes)])
        n = int(starts[-1])
        self._A = np.zeros((n, n))
        self._C, self._gain = np.zeros((self.n_modes, n)), np.zeros((n, self.n_modes))
        self._now, self._ahead = np.zeros((self.n_modes, n)), np.zeros((self.n_modes, n))
        self._whole = np.zeros((self.n_modes, n))
        for i, m in enumerate(self.modes):
            block = slice(int(starts[i]), int(starts[i + 1]))
            self._A[block, block] = m.A
            self._C[i, block], self._gain[block, i] = m.C, m.gain
            self._now[i, block], self._ahead[i, block] = m.lines_now_row, m.lines_ahead_row
            self._whole[i, block] = m.ahead
        self._prior = np.zeros(n)
        self._post = np.zeros(n)
        self.lines_now = np.zeros(self.n_modes)
        """The lines' part of the last frame's POL coefficients, filtered (this predictor's buffer)."""
        self.lines_ahead = np.zeros(self.n_modes)
        """The lines' part predicted ``delay`` frames ahead (this predictor's buffer)."""

    @classmethod
    def identified(cls, pol: np.ndarray, n_modes: int, frame_rate_hz: float, delay: int, max_lines: int = 4,
                   threshold: float = 6.0) -> VibrationPredictor:
        """Identified on the first ``n_modes`` columns of a (T, modes) POL record."""
        return cls([identify(pol[:, i], frame_rate_hz, max_lines, threshold) for i in range(n_modes)], delay)

    @property
    def n_lines(self) -> int:
        return sum(len(m.lines) for m in self.models)

    def reset(self) -> None:
        self._prior[:] = 0.0
        self._post[:] = 0.0
        self.lines_now[:] = 0.0
        self.lines_ahead[:] = 0.0

    def update(self, pol: np.ndarray) -> None:
        """The frame's POL coefficients (of at least ``n_modes`` modes) in: :attr:`lines_now` and
        :attr:`lines_ahead` follow."""
        np.add(self._prior, self._gain @ (pol[:self.n_modes] - self._C @ self._prior), out=self._post)
        np.matmul(self._A, self._post, out=self._prior)
        np.matmul(self._now, self._post, out=self.lines_now)
        np.matmul(self._ahead, self._post, out=self.lines_ahead)

    def replay(self, pol: np.ndarray) -> Replayed:
        """The filter run over a (T, modes) POL record from reset (and reset after): its predictions and the record
        without its lines (:class:`Replayed`)."""
        self.reset()
        line_free = np.array(pol, dtype=np.float64, copy=True)
        whole, lines = np.empty((len(pol), self.n_modes)), np.empty((len(pol), self.n_modes))
        for t, row in enumerate(line_free):
            self.update(row)
            whole[t], lines[t] = self._whole @ self._post, self.lines_ahead
            row[:self.n_modes] -= self.lines_now
        self.reset()
        return Replayed(whole, lines, line_free)

    def describe(self) -> dict:
        return {"modes": self.n_modes, "lines": self.n_lines, "models": [m.describe() for m in self.models]}
