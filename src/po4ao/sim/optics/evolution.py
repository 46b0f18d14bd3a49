"""Turbulence that evolves during a run (``evolution``): r0 and each layer's wind, frame by frame.

Each quantity is its series (linear between knots, held outside them; the atmosphere's value when no series is given)
times, or plus, a random walk: a mean-reverting (Ornstein-Uhlenbeck) process ``x`` of correlation time ``tau`` and
stationary spread ``s``, sampled exactly at the frame interval ``dt``,

    x_{k+1} = a x_k + s sqrt(1 - a^2) e_k,   a = exp(-dt / tau),  e_k standard normal,   x_0 = 0,

so that ``E[x_k^2] = s^2 (1 - a^(2k))`` and, once stationary, ``corr(x_k, x_{k+n}) = a^n``. The walks are
``ln(r0 / r0_series)``, every layer's ``ln(v / v_series)`` and every layer's direction offset (degrees), each drawn
from its own stream of the run's seed (the screens' draws are not touched: with the walk's spreads at 0 the bench is
the frozen-flow bench, frame for frame). With ``repeat_s`` the conditions start again every ``repeat_s``: the series'
clock returns to 0 and the walks to 0 (their draws go on), while the screens flow on.
"""

from __future__ import annotations

import numpy as np

from po4ao.config import AtmosphereConfig, EvolutionConfig

STREAM = 0x65766F6C
"""Mixed into the run's seed for the walks' draws (apart from the screens' and the vibrations')."""


def ou_coefficient(dt: float, time_scale: float) -> float:
    """``a = exp(-dt / tau)``: the walk's one-step correlation."""
    return float(np.exp(-dt / time_scale))


def knot_values(times: tuple[float, ...], values: tuple[float, ...], t: float, default: float) -> float:
    """A series at time ``t``: linear between knots, held outside them; ``default`` without values."""
    if not values:
        return default
    return float(np.interp(t, times, values))


class Evolution:
    """r0 and the winds of an :class:`~po4ao.config.AtmosphereConfig` under ``cfg``, at ``rate_hz`` frames a second.

    :meth:`evolve_until` a time, then read :meth:`r0_m`, :meth:`wind_speeds_mps`, :meth:`wind_directions_deg` and
    :meth:`opd_scale` (the factor on the screens' optical path)."""

    def __init__(self, cfg: EvolutionConfig, atmosphere: AtmosphereConfig, rate_hz: float, seed: int) -> None:
        self.cfg, self.atmosphere, self.rate_hz = cfg, atmosphere, float(rate_hz)
        self.n_layers = len(atmosphere.heights_m)
        self._a = ou_coefficient(1.0 / self.rate_hz, cfg.time_scale_s) if cfg.time_scale_s > 0 else 0.0
        spreads = np.concatenate([[cfg.r0_log_spread], np.full(self.n_layers, cfg.wind_speed_log_spread),
                                  np.full(self.n_layers, cfg.wind_direction_spread_deg)])
        self._drive = spreads * np.sqrt(1 - self._a * self._a)
        """Each walk's step: its stationary spread times ``sqrt(1 - a^2)``."""
        self._period = max(1, round(cfg.repeat_s * self.rate_hz)) if cfg.repeat_s > 0 else 0
        """Frames between the conditions' restarts (0: none; a repeat shorter than a frame is every frame)."""
        self.reset(seed)

    def reset(self, seed: int) -> None:
        """Frame 0 of the run of ``seed``: the walks at 0 (the configured conditions, or the series' first values)."""
        self.frame = 0
        self.state = np.zeros(1 + 2 * self.n_layers)
        """The walks: ``[ln r0 ratio, ln speed ratio per layer, direction offset per layer (degrees)]``."""
        self._rng = np.random.default_rng(np.random.SeedSequence([int(seed), STREAM]))

    def advance(self) -> None:
        """The next frame's walks."""
        self.frame += 1
        if self._period and self.frame % self._period == 0:
            self.state = np.zeros_like(self.state)  # the conditions start again
        elif self.cfg.time_scale_s > 0:
            self.state = self._a * self.state + self._drive * self._rng.standard_normal(self.state.size)

    def evolve_until(self, t: float) -> None:
        """Advance to the frame of time ``t`` (s)."""
        frame = round(t * self.rate_hz)
        while self.frame < frame:
            self.advance()

    @property
    def time_s(self) -> float:
        """The series' clock: the time since the run's start, or since the conditions last started again."""
        return (self.frame % self._period if self._period else self.frame) / self.rate_hz

    def r0_m(self) -> float:
        """r0 now (m, at the atmosphere's ``r0_wavelength_m``)."""
        c = self.cfg
        return knot_values(c.series_times_s, c.series_r0_m, self.time_s, self.atmosphere.r0_m) * float(
            np.exp(self.state[0]))

    def opd_scale(self) -> float:
        """The factor on the screens' optical path: ``(r0_atmosphere / r0) ** (5/6)`` (path variance as
        ``r0 ** (-5/3)``)."""
        return float((self.atmosphere.r0_m / self.r0_m()) ** (5 / 6))

    def wind_speeds_mps(self) -> np.ndarray:
        """Each layer's wind speed now (m/s)."""
        c = self.cfg
        scale = knot_values(c.series_times_s, c.series_wind_speed_scale, self.time_s, 1.0)
        walk = np.exp(self.state[1:1 + self.n_layers])
        return np.asarray(self.atmosphere.wind_speeds_mps, dtype=float) * scale * walk

    def wind_directions_deg(self) -> np.ndarray:
        """Each layer's wind direction now (degrees it blows from, as ``atmosphere.wind_directions_deg``)."""
        c = self.cfg
        offset = knot_values(c.series_times_s, c.series_wind_direction_offset_deg, self.time_s, 0.0)
        return np.asarray(self.atmosphere.wind_directions_deg, dtype=float) + offset + self.state[1 + self.n_layers:]
