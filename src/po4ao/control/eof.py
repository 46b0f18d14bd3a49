"""Empirical orthogonal functions (Guyon & Males 2017): linear predictive control on pseudo-open-loop modes.

Each frame, the pseudo-open-loop (POL) KL coefficients ``p_t = c(o_t) + c(v)`` (the observation plus the command
that acted in that frame) are stacked with the ``n - 1`` before them, and a linear filter predicts the POL
coefficients ``delay`` frames ahead, when the command set now first acts:

    p_hat_{t+d} = F [p_t, p_{t-1}, ..., p_{t-n+1}],     v <- (1 - g) v + g p_hat_{t+d}  (on the controlled modes)

(g = 1: the command is the prediction; g < 1 damps the loop the POL estimate closes when the sensor's optical
gain is not 1.)
``F`` is the regularised least-squares solution over a rolling buffer of POL coefficients,
``F = Y X^T (X X^T + alpha * mean(diag(X X^T)) I)^-1``, refitted every ``refit_every_frames``. With
``neighbours = k > 0`` mode i is predicted from the history of modes i-k..i+k only (modes of similar spatial
frequency in the KL order), which keeps the fit affordable on large benches. Until a filter is fitted, the history is
full and ``bootstrap_frames`` have passed since a reset, the controller is the integrator.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from po4ao.control.integrator import Integrator
from po4ao.control.modal import CommandTrack, ModalBasis
from po4ao.control.modal_integrator import replay_residual_power
from po4ao.control.vibration import VibrationPredictor


@dataclass
class LinearPredictor:
    """``p_hat_{t+delay} = weights @ concat(p_t, ..., p_{t-history+1})``."""

    weights: np.ndarray
    """(n_modes, n_modes * history), the newest frame's block first."""
    history: int
    delay: int
    regularization: float
    neighbours: int = 0
    """0: the full filter; k > 0: each mode from the modes within k of it (:func:`fit_from_moments`)."""

    def predict(self, stacked: np.ndarray) -> np.ndarray:
        return self.weights @ stacked


def regressors(pol: np.ndarray, history: int, delay: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``X_t = [p_t, ..., p_{t-history+1}]`` and targets ``Y_t = p_{t+delay}`` of a (T, n) POL record."""
    T, n = pol.shape
    rows = T - history - delay + 1
    if rows < 1:
        raise ValueError(f"a POL record of {T} frames is too short for history {history} and delay {delay}")
    X = np.empty((rows, n * history))
    for lag in range(history):
        X[:, lag * n:(lag + 1) * n] = pol[history - 1 - lag: history - 1 - lag + rows]
    Y = pol[history - 1 + delay: history - 1 + delay + rows]
    return X, Y


def _ridge(xtx: np.ndarray, xty: np.ndarray, alpha: float) -> np.ndarray:
    lam = alpha * max(float(np.mean(np.diag(xtx))), 1e-30)
    return np.linalg.solve(xtx + lam * np.eye(xtx.shape[0]), xty).T


def _neighbour_columns(n: int, history: int, k: int) -> list[np.ndarray]:
    lag_offsets = np.arange(history)[:, None] * n
    return [(lag_offsets + np.arange(max(0, i - k), min(n, i + k + 1))[None, :]).ravel() for i in range(n)]


def fit_from_moments(xtx: np.ndarray, xty: np.ndarray, n: int, history: int, alpha: float,
                     neighbours: int = 0) -> np.ndarray:
    """Predictor weights from ``X^T X`` and ``X^T Y``."""
    if neighbours <= 0:
        return _ridge(xtx, xty, alpha)
    weights = np.zeros((n, n * history))
    for i, cols in enumerate(_neighbour_columns(n, history, neighbours)):
        weights[i, cols] = _ridge(xtx[np.ix_(cols, cols)], xty[cols, i:i + 1], alpha)[0]
    return weights


def fit_predictor(pol: np.ndarray, history: int, delay: int, regularization: float,
                  neighbours: int = 0) -> LinearPredictor:
    """Fit the filter on a (T, n_modes) POL record."""
    X, Y = regressors(np.asarray(pol, dtype=np.float64), history, delay)
    w = fit_from_moments(X.T @ X, X.T @ Y, pol.shape[1], history, regularization, neighbours)
    return LinearPredictor(w, history, delay, regularization, int(neighbours))


def search_predictor(pol: np.ndarray, delay: int, histories: tuple[int, ...], regularizations: tuple[float, ...],
                     validation_fraction: float, neighbours: int | tuple[int, ...] = 0,
                     ) -> tuple[LinearPredictor, dict[str, float]]:
    """Choose history, regulariser and (given several) the band ``neighbours`` by the prediction error on the last
    ``validation_fraction`` of the record (the mean power of ``p_{t+d} - p_hat_{t+d}``: with a linear sensor, the
    residual power the loop would see), then refit on the whole record. Returns the predictor and the held-out
    error of every candidate."""
    pol = np.asarray(pol, dtype=np.float64)
    scores, (h, alpha, k) = held_out_search(pol, pol, None, delay, histories, regularizations, validation_fraction,
                                            neighbours)
    return fit_predictor(pol, h, delay, alpha, k), scores


def held_out_search(inputs: np.ndarray, targets: np.ndarray, offset: np.ndarray | None, delay: int,
                    histories: tuple[int, ...], regularizations: tuple[float, ...], validation_fraction: float,
                    neighbours: int | tuple[int, ...]) -> tuple[dict[str, float], tuple[int, float, int]]:
    """Every history, regulariser and band (``neighbours``: one or several; 0 the full filter) fitted on the first
    part of ``inputs`` (T, n) to predict it ``delay`` frames ahead, scored on the held-out part against ``targets``
    (T, n), the prediction made at frame t plus ``offset[t]`` (None: 0). Returns the held-out error of each (keyed
    ``history=h,regularization=a``, with ``,neighbours=k`` for a band) and the best ``(history, regularization,
    neighbours)``."""
    bands = sorted({int(k) for k in ((neighbours,) if isinstance(neighbours, int) else neighbours)})
    split = held_out_split(inputs.shape[0], validation_fraction)
    rows = inputs.shape[0] - split - delay
    truth = targets[split + delay:]
    if offset is not None:
        truth = truth - offset[split:split + rows]
    scores: dict[str, float] = {}
    best: tuple[float, int, float, int] | None = None
    for h in histories:
        Xa, Ya = regressors(inputs[:split], h, delay)
        Xv, _ = regressors(inputs[split - h + 1:], h, delay)
        xtx, xty = Xa.T @ Xa, Xa.T @ Ya
        for k in bands:
            for alpha in regularizations:
                w = fit_from_moments(xtx, xty, inputs.shape[1], h, alpha, k)
                err = float(np.mean(np.sum((truth - Xv @ w.T) ** 2, axis=1)))
                scores[f"history={h},regularization={alpha:g}" + (f",neighbours={k}" if k else "")] = err
                if best is None or err < best[0]:
                    best = (err, h, alpha, k)
    assert best is not None
    return scores, (best[1], best[2], best[3])


def held_out_split(frames: int, validation_fraction: float) -> int:
    """The first held-out frame of a record of ``frames`` whose last ``validation_fraction`` is held out."""
    return round(frames * (1 - validation_fraction))


def held_out_integrator_power(pol: np.ndarray, gain: float, delay: int, leak: float,
                              validation_fraction: float) -> float:
    """The residual power the integrator of ``gain`` leaves on the held-out frames of a POL record (replayed, a
    linear sensor): what a filter's held-out prediction error is set against."""
    split = held_out_split(pol.shape[0], validation_fraction)
    return float(replay_residual_power(pol, np.array([gain]), delay, leak, skip=split).sum())


def held_out_ratio(pol: np.ndarray, history: int, delay: int, regularization: float, neighbours: int, gain: float,
                   leak: float, validation_fraction: float = 0.2) -> float:
    """A filter's prediction error on the last ``validation_fraction`` of a POL record, fitted on the rest, over the
    residual the integrator of ``gain`` leaves on the same frames (replayed, a linear sensor): below 1, the filter
    predicts better than the integrator corrects; inf when it is not finite."""
    pol = np.asarray(pol, dtype=np.float64)
    split = held_out_split(pol.shape[0], validation_fraction)
    with np.errstate(over="ignore", invalid="ignore"):  # a diverged record scores inf, and is refused
        predictor = fit_predictor(pol[:split], history, delay, regularization, neighbours)
        Xv, Yv = regressors(pol[split - history + 1:], history, delay)
        err = float(np.mean(np.sum((Yv - Xv @ predictor.weights.T) ** 2, axis=1)))
        integ = held_out_integrator_power(pol, gain, delay, leak, validation_fraction)
        ratio = err / max(integ, 1e-300)
    return ratio if np.isfinite(ratio) else float("inf")


@dataclass(frozen=True)
class VibrationChoice:
    """The EOF with its vibration filter, as :func:`held_out_vibration` fitted it on a whole record."""

    vibration: VibrationPredictor
    predictor: LinearPredictor
    """The EOF's filter, fitted on the record without its lines."""
    line_free: np.ndarray
    """The record without its lines: the rolling buffer starts with it."""


def held_out_vibration(pol: np.ndarray, raw_error: float, delay: int, histories: tuple[int, ...],
                       regularizations: tuple[float, ...], validation_fraction: float,
                       neighbours: int | tuple[int, ...], n_modes: int,
                       frame_rate_hz: float, max_lines: int, threshold: float,
                       ) -> tuple[VibrationChoice | None, dict]:
    """The EOF with the vibration-aware Kalman filter of the first ``n_modes`` modes, if the record shows lines there
    and, on the held-out frames, the filter fitted on the record without its lines plus the lines predicted
    predicts the record better than ``raw_error`` (the plain filter's best held-out error, :func:`search_predictor`).
    Then both are identified and fitted again on the whole record. Returns that choice (or None) and what was
    measured."""
    pol = np.asarray(pol, dtype=np.float64)
    n_modes = min(int(n_modes), pol.shape[1])
    split = held_out_split(pol.shape[0], validation_fraction)
    try:
        trial = VibrationPredictor.identified(pol[:split], n_modes, frame_rate_hz, delay, max_lines, threshold)
    except ValueError as exc:  # a record too short to resolve a line
        return None, {"used": False, "why": str(exc)}
    info: dict = {"lines_found": trial.n_lines, "used": False}
    if trial.n_lines == 0:
        return None, info
    replayed = trial.replay(pol)
    ahead = np.zeros_like(pol)
    ahead[:, :n_modes] = replayed.lines_ahead
    scores, (h, alpha, k) = held_out_search(replayed.line_free, pol, ahead, delay, histories, regularizations,
                                            validation_fraction, neighbours)
    error = min(scores.values())
    info.update({"held_out_error_without": raw_error, "held_out_error_with": error, "used": error < raw_error})
    if not error < raw_error:
        return None, info
    chosen = VibrationPredictor.identified(pol, n_modes, frame_rate_hz, delay, max_lines, threshold)
    info.update({"history_frames": h, "regularization": alpha, "neighbours": k, **chosen.describe()})
    line_free = chosen.replay(pol).line_free
    return VibrationChoice(chosen, fit_predictor(line_free, h, delay, alpha, k), line_free), info


class EOFLaw:
    """POL linear predictive control with a rolling buffer and periodic refits.

    Parameters
    ----------
    basis : the controlled KL modes.
    predictor : a fitted filter, or None (the integrator drives, and the buffer fills, until the first refit).
    gain : the integrator gain used while no filter is fitted or the history is short.
    predictive_gain : g of the predictive update (1: the command is the prediction).
    delay, leak : the loop's (``loop.delay_frames``, ``loop.leak``).
    refit_every_frames, buffer_frames, neighbours, bootstrap_frames : as :class:`~po4ao.config.EOFConfig`
        (frames another controller drove, :meth:`observe`, count towards the bootstrap); a fitted ``predictor``
        brings its own history and regulariser, and a banded one its band, which the refits keep.
    vibration : a vibration-aware Kalman predictor (:class:`~po4ao.control.vibration.VibrationPredictor`) of the
        first modes (tip and tilt): it hears every frame's POL coefficients; the filter sees (and refits on) them
        without their filtered lines, and the lines predicted ``delay`` frames ahead are added to its prediction.
        Identified once (by the tuning, :func:`po4ao.tuning.tune_eof`, with ``predictor`` fitted on the line-free
        record); the refits leave it as it is.
    """

    def __init__(self, basis: ModalBasis, predictor: LinearPredictor | None, gain: float, delay: int, leak: float,
                 refit_every_frames: int = 500, buffer_frames: int = 5000, neighbours: int = 0,
                 history: int | None = None, regularization: float | None = None,
                 predictive_gain: float = 1.0, bootstrap_frames: int = 0,
                 vibration: VibrationPredictor | None = None) -> None:
        if not 0 < predictive_gain <= 1:
            raise ValueError(f"predictive_gain: must be in (0, 1], got {predictive_gain}")
        self.basis, self.predictor, self.gain = basis, predictor, float(gain)
        self._integrator = Integrator(gain)
        self.predictive_gain = float(predictive_gain)
        self.bootstrap_frames = int(bootstrap_frames)
        self.delay = int(delay)
        self.history = predictor.history if predictor is not None else int(history or 1)
        self.regularization = predictor.regularization if predictor is not None else float(regularization or 1e-2)
        self.refit_every = int(refit_every_frames)
        self.neighbours = predictor.neighbours if predictor is not None and predictor.neighbours else int(neighbours)
        self.track = CommandTrack(delay, leak, basis.n_modes)
        self.buffer: deque[np.ndarray] = deque(maxlen=int(buffer_frames))
        self.refits = 0
        """Filters fitted online (each one a new version of the predictor)."""
        self.check_refits = False
        """Score each refit against the integrator on held-out frames before it replaces the filter (:meth:`refit`)."""
        self.refused = 0
        """Refits refused by that check."""
        self.last_check: float | None = None
        """The last refit's held-out prediction error over the integrator's replayed residual."""
        self.name = "eof"
        if vibration is not None and not 0 < vibration.n_modes <= basis.n_modes:
            raise ValueError(f"vibration: predicts {vibration.n_modes} modes of {basis.n_modes}")
        self.vibration = vibration
        self._proposed = np.zeros(basis.n_modes)
        self._proposal: np.ndarray | None = None
        self.reset()

    @property
    def initial_command(self) -> np.ndarray:
        return self.basis.image(self.track.initial)

    @initial_command.setter
    def initial_command(self, image: np.ndarray) -> None:
        """The command the bench starts from (a bootstrapped loop), so the POL coefficients are absolute."""
        self.track.initial = self.basis.coefficients(image)
        self.track.reset()

    @property
    def min_fit_frames(self) -> int:
        """Frames the buffer must hold before a refit: twice the regressors, or all it can hold."""
        return min(int(self.buffer.maxlen or 0), 2 * self.history * self.basis.n_modes)

    def reset(self) -> None:
        """Forget the history and the command track (a new run); the fitted filter and the buffer (data of the
        same conditions) stay."""
        self.track.reset()
        if self.vibration is not None:
            self.vibration.reset()
        self.recent: deque[np.ndarray] = deque(maxlen=self.history)
        self._since_fit = 0
        self._since_reset = 0

    def _record(self, obs: np.ndarray) -> np.ndarray:
        c = self.basis.coefficients(obs)
        p = self.track.pol(c)
        if self.vibration is not None:  # the filter sees and learns the POL coefficients without their lines
            self.vibration.update(p)
            p[:self.vibration.n_modes] -= self.vibration.lines_now
        self.recent.appendleft(p)
        self.buffer.append(p)
        self._since_fit += 1
        self._since_reset += 1
        if self.refit_every and self._since_fit >= self.refit_every and len(self.buffer) >= self.min_fit_frames:
            self.refit()
        return c

    def forget(self) -> None:
        """The conditions changed: empty the rolling buffer, so the next refit (``refit_every_frames`` from now, on
        at least :attr:`min_fit_frames`) is fitted on the new conditions alone. The filter in use stays until then.
        On coarse8m_step the refit after the change, from a buffer straddling it, walked the mirror to the stroke
        within 55 frames of driving."""
        self.buffer.clear()
        self._since_fit = 0

    def refit(self) -> None:
        """Refit the filter on the rolling buffer (history and regulariser kept). With :attr:`check_refits`, a refit
        is first scored as the tuning scores a filter: fitted on the buffer's first 80 %, its prediction error on the
        last 20 % against the integrator's residual replayed on the same frames (:func:`held_out_ratio`); a filter
        that does not predict better than the integrator corrects is refused, and the one before it stays."""
        self._since_fit = 0
        pol = np.asarray(self.buffer)
        if self.check_refits:
            self.last_check = held_out_ratio(pol, self.history, self.delay, self.regularization, self.neighbours,
                                             self.gain, self.track.leak)
            if not self.last_check < 1:
                self.refused += 1
                return
        self.predictor = fit_predictor(pol, self.history, self.delay, self.regularization, self.neighbours)
        self.refits += 1

    def observe(self, obs: np.ndarray, action: np.ndarray) -> None:
        self._record(obs)
        self.track.push(self.basis.coefficients(action))

    @property
    def ready(self) -> bool:
        """Whether the next :meth:`propose` is the filter's (fitted, history full, bootstrap over), not the
        integrator's."""
        return (self.predictor is not None and len(self.recent) + 1 >= self.history
                and self._since_reset >= self.bootstrap_frames)

    def propose(self, obs: np.ndarray) -> np.ndarray:
        """The increment image for ``o_t`` (recorded); the command track hears the increment applied from
        :meth:`commit`. While no filter is fitted, the history is short or the bootstrap lasts: the integrator's."""
        c = self._record(obs)
        if self.predictor is None or len(self.recent) < self.history or self._since_reset <= self.bootstrap_frames:
            np.multiply(c, self.gain, out=self._proposed)
            self._proposal = self._integrator.act(obs)
            return self._proposal
        latest = self.track.latest
        prediction = self.predictor.predict(np.concatenate(self.recent))
        if self.vibration is not None:
            prediction[:self.vibration.n_modes] += self.vibration.lines_ahead
        target = latest + self.predictive_gain * (prediction - latest)
        np.subtract(target, self.track.leak * latest, out=self._proposed)
        self._proposal = self.basis.image(self._proposed)
        return self._proposal

    def commit(self, action: np.ndarray) -> None:
        """The increment applied after :meth:`propose`: the proposal (its modes exactly) or another's (a
        supervisor's fallback, in its modes)."""
        self.track.push(self._proposed if action is self._proposal else self.basis.coefficients(action))
        self._proposal = None

    def act(self, obs: np.ndarray) -> np.ndarray:
        action = self.propose(obs)
        self.commit(action)
        return action

    def commanded(self, command: np.ndarray) -> None:
        """The command the stage sent after :meth:`act` (grid image): the track follows it (with the stroke's clip)."""
        self.track.sent(self.basis.coefficients(command))

    def describe(self) -> dict:
        return {"history_frames": self.history, "regularization": self.regularization, "neighbours": self.neighbours,
                "predictive_gain": self.predictive_gain, "bootstrap_frames": self.bootstrap_frames,
                "refit_every_frames": self.refit_every, "refits": self.refits, "refused_refits": self.refused,
                "last_refit_held_out_ratio": self.last_check,
                "vibration": self.vibration.describe() if self.vibration is not None else None}
