"""The evaluation, the classical peers' tuning, and the thread pools."""

from __future__ import annotations

from dataclasses import dataclass

from po4ao.config.bounds import (
    MIN_GAIN,
    MIN_SHARE,
    _bounds,
    _check,
    _finite,
    bounded,
)


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation and the integrator gain search."""

    frames: int = bounded(1000, low=1, high=10**7)
    """Frames of each final evaluation (science path on)."""
    settle_frames: int = bounded(200, low=0, high=10**7)
    """Frames of integrator control before every evaluation, so each controller starts from a closed loop."""
    gain_candidates: tuple[float, ...] = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8)
    """Integrator gains tried by the gain search."""
    gain_search_frames: int = bounded(300, low=10, high=10**6)
    """Frames per candidate gain (the first third is discarded as transient)."""
    seed_offset: int = bounded(1000, low=0, high=2**31 - 1)
    """The evaluation turbulence uses seed + seed_offset, the same for every controller."""

    def __post_init__(self) -> None:
        _finite(self, "eval")
        _bounds(self, "eval")
        _check(1 <= len(self.gain_candidates) <= 64 and all(MIN_GAIN <= g <= 2 for g in self.gain_candidates),
               "eval.gain_candidates", f"must be a list of 1 to 64 gains in [{MIN_GAIN:g}, 2]")


@dataclass(frozen=True)
class ModalIntegratorConfig:
    """The optimised modal integrator (Gendron & Lena 1994): one integrator gain per group of KL modes."""

    orders_per_group: int = bounded(2, low=1, high=256)
    """KL modes are grouped by their radial order (estimated from the mode index as for Zernike
    polynomials, ``n = ceil((sqrt(8 j + 1) - 3) / 2)`` for the j-th mode, j = 1 the first after piston), this
    many orders to a group, each group with its own gain."""
    gain_candidates: tuple[float, ...] = (0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
    """Per-group gains tried when the gains are optimised on a recorded closed loop."""
    scale_candidates: tuple[float, ...] = (0.8, 1.0, 1.25, 1.5)
    """The optimised gain vector is then tried on the bench at these multiples (the replay assumes a linear
    sensor; the pyramid's optical gains below 1 call for more), each over ``eval.gain_search_frames``."""

    def __post_init__(self) -> None:
        _finite(self, "modal_integrator")
        _bounds(self, "modal_integrator")
        for name in ("gain_candidates", "scale_candidates"):
            values = getattr(self, name)
            _check(1 <= len(values) <= 64 and all(MIN_GAIN <= g <= 2 for g in values), f"modal_integrator.{name}",
                   f"must be a list of 1 to 64 values in [{MIN_GAIN:g}, 2]")


@dataclass(frozen=True)
class EOFConfig:
    """The empirical-orthogonal-function predictor (Guyon & Males 2017): a regularised least-squares linear
    prediction of the pseudo-open-loop KL coefficients ``loop.delay_frames`` ahead from their last frames."""

    history_candidates: tuple[int, ...] = (1, 2, 3, 5)
    """History lengths (frames of every controlled mode) tried by the search; one value fixes it."""
    regularization_candidates: tuple[float, ...] = (1e-6, 1e-5, 1e-4, 1e-3, 1e-2)
    """Ridge weights tried by the search, relative to the mean variance of the regressors; one value fixes it."""
    neighbours: int = bounded(0, low=0, high=10**4)
    """0: each mode is predicted from the history of all controlled modes (a full spatio-temporal filter).
    k > 0: from the history of the modes within k of it in the KL order (modes of similar spatial frequency),
    solved mode by mode; for large benches, where the full filter's size grows as (modes x history)^2."""
    neighbour_candidates: tuple[int, ...] = (1,)
    """Bands the search (:func:`po4ao.tune_eof`) tries besides ``neighbours``, kept where they predict the held-out
    frames better. On a loop of many modes and a short record the full filter overfits the slow low-order modes:
    on OOPAO's 8 m loop (300 modes, 2.5x the tutorial's winds, the 4,500 steady frames of a 5,000-frame record) its
    held-out error was 7.4x the integrator's replayed residual, the band k = 1 at 5 frames of history 0.46x
    (``benchmarks/oopao_loop.py``, ``benchmarks/results/oopao_w2.5*.json``). Empty: ``neighbours`` only."""
    gain_candidates: tuple[float, ...] = (0.5, 0.7, 0.8, 0.9, 1.0)
    """Gains g of the predictive update ``v <- (1 - g) v + g p_hat`` tried on the bench (g = 1: the command is the
    prediction). Below 1 it damps the POL loop where the pyramid's optical gain is far from 1, which biases the
    POL coefficients (``p = OG r + v``) and can make a pure predictor unstable. (With the vibration filter on
    ``small_vibrations`` seed 2, g = 1 diverged and 0.9 was the best of all: 0.8 and 0.9 are candidates for that.)
    Each candidate is scored over ``eval.gain_search_frames`` on the tuning seed; the plain integrator is a candidate too, so the result is
    never worse on that seed."""
    bootstrap_frames: int = bounded(200, low=0, high=10**6)
    """After a reset, the integrator drives this many frames (the EOF only records) before the prediction takes
    over, as a deployed EOF is switched on in a closed loop. Closing from open loop, where the pyramid's
    optical gain is far below 1, a pure predictor can diverge (measured on `small`: g = 1 diverged from open
    loop on all three seeds and held 40 nm once the integrator had closed the loop)."""
    refit_every_frames: int = bounded(500, low=0, high=10**7)
    """Refit the predictor from the rolling buffer every this many frames (0 = never refit after tuning)."""
    buffer_frames: int = bounded(5000, low=100, high=10**6)
    """Frames of pseudo-open-loop coefficients the rolling buffer keeps."""
    validation_fraction: float = bounded(0.2, low=MIN_SHARE, high=0.5, high_open=True)
    """Last share of the tuning record held out to score the history / regularisation candidates."""
    vibration_modes: int = bounded(2, low=0, high=64)
    """The first controlled KL modes (2: tip and tilt) whose lines a vibration-aware Kalman filter predicts
    (:mod:`po4ao.control.vibration`, the LQG of SPHERE's tip-tilt loop): identified on the tuning record, mode by
    mode; tried only if the record shows a line and the EOF with it predicts the held-out frames better than without,
    and then kept only if it scores better on the loop's trials; 0: never."""
    vibration_max_lines: int = bounded(4, low=1, high=16)
    """At most this many lines per mode."""
    vibration_threshold: float = bounded(6.0, low=2.0, high=1e6)
    """A peak of the record's spectrum is a line when it stands this many times above its baseline (the running
    median of the periodogram; 6: 7.8 dB, which noise alone, averaged over the record's windows, does not reach)."""

    def __post_init__(self) -> None:
        _finite(self, "eof")
        _bounds(self, "eof")
        _check(1 <= len(self.history_candidates) <= 16 and all(isinstance(n, int) and 1 <= n <= 64
                                                               for n in self.history_candidates),
               "eof.history_candidates", "must be a list of 1 to 16 integers in [1, 64]")
        _check(1 <= len(self.regularization_candidates) <= 16
               and all(1e-12 <= a <= 1e6 for a in self.regularization_candidates),  # 1e-12: above float64 rounding
               "eof.regularization_candidates", "must be a list of 1 to 16 values in [1e-12, 1e6]")
        _check(len(self.neighbour_candidates) <= 16 and all(isinstance(k, int) and 0 <= k <= 10**4
                                                             for k in self.neighbour_candidates),
               "eof.neighbour_candidates", "must be a list of at most 16 integers in [0, 10000]")
        _check(1 <= len(self.gain_candidates) <= 16 and all(MIN_GAIN <= g <= 1 for g in self.gain_candidates),
               "eof.gain_candidates", f"must be a list of 1 to 16 gains in [{MIN_GAIN:g}, 1]")


@dataclass(frozen=True)
class ThreadsConfig:
    """Thread pools of a process, set when a command (or a worker it starts) begins.

    The simulation's matrix products are small: a multi-threaded BLAS only waits on descheduled threads when
    another process shares the cores (measured: a 300-frame ``small`` run took 76 s with the default pools
    beside another busy process, 6 s with one BLAS thread). Training's convolutions do gain from threads."""

    simulation: int = bounded(1, low=1, high=256)
    """BLAS / OpenMP threads (numpy, scipy, hcipy)."""
    training: int = bounded(0, low=0, high=256)
    """torch threads on the CPU (0 = one per core)."""

    def __post_init__(self) -> None:
        _bounds(self, "threads")
