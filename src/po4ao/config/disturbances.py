"""The disturbances beyond frozen-flow turbulence: telescope vibrations (:class:`VibrationConfig`), turbulence whose
strength and winds change during a run (:class:`EvolutionConfig`) and a mirror whose registration drifts
(:class:`DriftConfig`). Each is off by default, so a preset without them is the bench it always was."""

from __future__ import annotations

from dataclasses import dataclass
from itertools import pairwise
from typing import ClassVar

from po4ao.config.bounds import _bounds, _check, _finite, bounded


@dataclass(frozen=True)
class VibrationConfig:
    """Telescope vibrations: narrow lines on chosen low-order modes, added to the turbulence's optical path frame by
    frame (the tip-tilt lines of 10-100 Hz that wind shake, cryocoolers and fans put on a telescope's low orders).
    One value per line in each field; no line by default. Each line's series is drawn from the run's seed."""

    modes: tuple[int, ...] = ()
    """Each line's Zernike mode over the pupil, by its Noll index (2: tip, 3: tilt, 4: focus, ... up to 66)."""
    frequencies_hz: tuple[float, ...] = ()
    """Each line's frequency (Hz; below half the loop's frame rate)."""
    amplitudes_nm: tuple[float, ...] = ()
    """Each line's RMS optical path over the pupil and in time (nm)."""
    damping: tuple[float, ...] = ()
    """Each line's damping ratio: 0, a sinusoid of random phase; in (0, 1), a resonance driven by white noise (a
    damped oscillator sampled at the frame rate): its line is about ``2 damping frequency`` wide at half power, and
    its phase wanders on a time of ``1 / (2 pi damping frequency)``."""

    def __post_init__(self) -> None:
        _finite(self, "vibrations")
        n = len(self.modes)
        _check(n <= 32, "vibrations.modes", f"at most 32 lines, got {n}")
        for name in ("frequencies_hz", "amplitudes_nm", "damping"):
            _check(len(getattr(self, name)) == n, f"vibrations.{name}",
                   f"needs one value per line ({n}, as vibrations.modes), got {len(getattr(self, name))}")
        _check(all(type(j) is int and 2 <= j <= 66 for j in self.modes), "vibrations.modes",
               f"must be Noll indices in [2, 66] (2: tip, 3: tilt), got {self.modes}")
        _check(all(f > 0 for f in self.frequencies_hz), "vibrations.frequencies_hz", "must be > 0 Hz")
        _check(all(0 <= a <= 1e5 for a in self.amplitudes_nm), "vibrations.amplitudes_nm", "must be in [0, 1e5] nm")
        _check(all(0 <= z < 1 for z in self.damping), "vibrations.damping", "must be in [0, 1)")


@dataclass(frozen=True)
class EvolutionConfig:
    """Turbulence that evolves during a run: the Fried parameter and each layer's wind speed and direction follow a
    given time series, a random walk, or both (the walk about the series); between frames every layer is frozen
    flow at its wind of that frame. The seeing and the winds change over minutes on sky; a simulated run of a few
    seconds shows that with a time scale of seconds.

    The random walk of each quantity is a mean-reverting (Ornstein-Uhlenbeck) process of correlation time
    ``time_scale_s``, started at 0 (the run starts at the configured conditions): ``ln(r0 / r0_series)``, each layer's
    ``ln(v / v_series)`` and its direction offset, each with its stationary spread below, each layer's its own. A
    changed r0 scales the whole screen (its optical path by ``(r0_atmosphere / r0) ** (5/6)``, the Kolmogorov law); a
    changed wind moves the layer's screen at the new velocity from that frame on."""

    time_scale_s: float = bounded(0.0, low=1e-3, high=1e5, unit=" s", or_zero=True)
    """Correlation time of the random walk (s); 0: no random walk (the series alone, if given)."""
    r0_log_spread: float = bounded(0.0, low=0.0, high=1.0)
    """Stationary standard deviation of ``ln r0`` about its series (0.2: r0 within +-22 % two thirds of the time;
    the seeing at a good site spreads about 0.3 over a night)."""
    wind_speed_log_spread: float = bounded(0.0, low=0.0, high=1.0)
    """Stationary standard deviation of each layer's ``ln`` wind speed about its series."""
    wind_direction_spread_deg: float = bounded(0.0, low=0.0, high=180.0, unit=" degrees")
    """Stationary standard deviation of each layer's wind direction about its series (degrees)."""
    series_times_s: tuple[float, ...] = ()
    """Times of the series' knots (s from the run's start, increasing); the values are linear between knots and held
    before the first and after the last (two knots close together make a step)."""
    series_r0_m: tuple[float, ...] = ()
    """r0 at each knot (m, at ``atmosphere.r0_wavelength_m``); empty: the atmosphere's ``r0_m`` throughout."""
    series_wind_speed_scale: tuple[float, ...] = ()
    """Every layer's wind speed at each knot, as a multiple of its ``atmosphere.wind_speeds_mps``; empty: 1."""
    series_wind_direction_offset_deg: tuple[float, ...] = ()
    """Every layer's wind direction at each knot, as an offset from its ``atmosphere.wind_directions_deg``; empty: 0."""
    repeat_s: float = bounded(0.0, low=1e-3, high=1e5, unit=" s", or_zero=True)
    """The conditions start again every this many seconds (0: never): the series from its first knot, the walks from
    0, the screens flowing on. A long run then meets what a run of this length meets, again and again (a
    training meets the evaluation's change of conditions each time from the configured ones), instead of wandering
    ever further from where every run starts. Longer than the series' last knot."""

    SERIES: ClassVar[tuple[str, ...]] = ("series_r0_m", "series_wind_speed_scale", "series_wind_direction_offset_deg")

    def __post_init__(self) -> None:
        _finite(self, "evolution")
        _bounds(self, "evolution")
        for name in ("r0_log_spread", "wind_speed_log_spread", "wind_direction_spread_deg"):
            _check(getattr(self, name) == 0 or self.time_scale_s > 0, f"evolution.{name}",
                   "a spread needs evolution.time_scale_s > 0 s (the random walk's correlation time)")
        times = self.series_times_s
        _check(len(times) <= 1024, "evolution.series_times_s", f"at most 1024 knots, got {len(times)}")
        _check(all(t >= 0 for t in times) and all(b > a for a, b in pairwise(times)), "evolution.series_times_s",
               f"must be >= 0 s and increasing, got {times[:8]}")
        for name in self.SERIES:
            values = getattr(self, name)
            _check(len(values) in (0, len(times)) and (values == () or len(times) > 0), f"evolution.{name}",
                   f"needs one value per knot ({len(times)}, as evolution.series_times_s) or none, got {len(values)}")
        _check(all(1e-3 <= r <= 100 for r in self.series_r0_m), "evolution.series_r0_m", "must be in [0.001, 100] m")
        _check(all(0 <= s <= 50 for s in self.series_wind_speed_scale), "evolution.series_wind_speed_scale",
               "must be in [0, 50]")
        _check(all(-360 <= d <= 360 for d in self.series_wind_direction_offset_deg),
               "evolution.series_wind_direction_offset_deg", "must be in [-360, 360] degrees")
        _check(not times or any(getattr(self, name) for name in self.SERIES), "evolution.series_times_s",
               "knots without a series: give series_r0_m, series_wind_speed_scale or series_wind_direction_offset_deg")
        _check(self.repeat_s == 0 or self.active, "evolution.repeat_s",
               "nothing to repeat: give a random walk (evolution.time_scale_s and a spread) or a series")
        _check(self.repeat_s == 0 or not times or self.repeat_s > times[-1], "evolution.repeat_s",
               f"must exceed the series' last knot ({times[-1] if times else 0:g} s), got {self.repeat_s:g} s")

    @property
    def active(self) -> bool:
        """Whether anything evolves (else the bench is frozen flow at the atmosphere's values)."""
        return self.time_scale_s > 0 or bool(self.series_times_s)


@dataclass(frozen=True)
class DriftConfig:
    """The mirror's registration on the pupil and the sensor drifting during a run (flexure, thermal drift): its
    shift and rotation move at constant rates from ``dm.misregistration`` at the run's start, while the loop's
    calibration (``dm.calibration_misregistration``) stays where it was measured. Off by default."""

    shift_x_pitch_per_s: float = bounded(0.0, low=-10.0, high=10.0, unit=" pitches/s")
    """Rate of the shift along x (actuator pitches per second)."""
    shift_y_pitch_per_s: float = bounded(0.0, low=-10.0, high=10.0, unit=" pitches/s")
    """Rate of the shift along y (actuator pitches per second)."""
    rotation_deg_per_s: float = bounded(0.0, low=-360.0, high=360.0, unit=" degrees/s")
    """Rate of the rotation about the pupil centre (degrees per second)."""
    update_frames: int = bounded(10, low=1, high=10**6)
    """The mirror's influence functions are moved every this many frames (held in between): at 1 kHz and 0.1 pitch
    per second, 10 frames move them by 1/1000 of a pitch."""

    def __post_init__(self) -> None:
        _finite(self, "drift")
        _bounds(self, "drift")

    @property
    def active(self) -> bool:
        return bool(self.shift_x_pitch_per_s or self.shift_y_pitch_per_s or self.rotation_deg_per_s)
