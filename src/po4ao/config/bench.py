"""The simulated bench's sections: telescope, atmosphere, mirror (and its misregistration), sensor, loop, science
camera. The disturbances beyond frozen-flow turbulence are in :mod:`po4ao.config.disturbances`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

from po4ao.config.bounds import (
    MAX_LAYERS,
    MIN_GAIN,
    MIN_SHARE,
    _bounds,
    _check,
    _finite,
    _within,
    bounded,
)


@dataclass(frozen=True)
class TelescopeConfig:
    """Telescope pupil."""

    # 10 cm: the smallest telescopes fitted with AO are tens of centimetres
    diameter_m: float = bounded(2.0, low=0.1, high=100, unit=" m")
    """Telescope diameter (m)."""
    obstruction_ratio: float = bounded(0.14, low=0, high=1, high_open=True)
    """Central obstruction diameter as a fraction of the pupil diameter (0 to <1)."""
    pupil_pixels: int = bounded(64, low=8, high=2048)
    """Simulation samples across the pupil (the optical-path grid)."""

    def __post_init__(self) -> None:
        _finite(self, "telescope")
        _bounds(self, "telescope")


@dataclass(frozen=True)
class AtmosphereConfig:
    """Multi-layer frozen-flow von Karman turbulence (defined as optical path)."""

    # r0 of 1 mm is twenty times the worst seeing on any site: the screen's phase at the pupil sampling would be
    # hundreds of radians per pixel
    r0_m: float = bounded(0.16, low=1e-3, high=100, unit=" m")
    """Fried parameter of the whole profile at ``r0_wavelength_m`` (m)."""
    r0_wavelength_m: float = bounded(500e-9, low=1e-7, high=1e-4)
    """Wavelength at which ``r0_m`` is given (m)."""
    # an outer scale under 1 cm leaves no turbulence at the scales a bench samples (1/L0^2 dominates the spectrum)
    L0_m: float = bounded(30.0, low=0.01, high=1e5, unit=" m")
    """Outer scale, the same for every layer (m)."""
    heights_m: tuple[float, ...] = (0.0, 4000.0, 10000.0)
    """Layer altitudes (m)."""
    cn2_fractions: tuple[float, ...] = (0.5, 0.35, 0.15)
    """Share of the integrated Cn^2 in each layer (sums to 1)."""
    wind_speeds_mps: tuple[float, ...] = (10.0, 26.0, 35.0)
    """Wind speed of each layer (m/s)."""
    wind_directions_deg: tuple[float, ...] = (0.0, 45.0, 180.0)
    """Direction each layer's wind blows *from* (the meteorological convention), in degrees from +x towards +y:
    at 0 degrees the turbulence moves towards -x. (Measured and tested: ``test_physics``.)"""
    injection: str = bounded("pupil", choices=("pupil", "dm"))
    """Where the turbulence enters: ``pupil`` (a phase screen in the pupil: the mirror leaves its fitting error)
    or ``dm`` (the screen's least-squares fit onto the operating mirror, as a lab bench plays a phase screen
    across its own DM: every disturbance is correctable and there is no fitting error)."""

    def __post_init__(self) -> None:
        _finite(self, "atmosphere")
        _bounds(self, "atmosphere")
        n = len(self.heights_m)
        _check(1 <= n <= MAX_LAYERS, "atmosphere.heights_m", f"needs 1 to {MAX_LAYERS} layers, got {n}")
        _check(all(0 <= h <= 1e5 for h in self.heights_m), "atmosphere.heights_m", "must be in [0, 1e5] m")
        for name in ("cn2_fractions", "wind_speeds_mps", "wind_directions_deg"):
            _check(len(getattr(self, name)) == n, f"atmosphere.{name}",
                   f"needs one value per layer ({n}), got {len(getattr(self, name))}")
        _check(all(f >= 0 for f in self.cn2_fractions) and abs(sum(self.cn2_fractions) - 1) < 1e-6,
               "atmosphere.cn2_fractions", f"must be >= 0 and sum to 1, got {self.cn2_fractions}")
        _check(all(0 <= v <= 500 for v in self.wind_speeds_mps), "atmosphere.wind_speeds_mps",
               "must be in [0, 500] m/s")
        _check(all(-360 <= d <= 720 for d in self.wind_directions_deg), "atmosphere.wind_directions_deg",
               "must be in [-360, 720] degrees")


@dataclass(frozen=True)
class MisregistrationConfig:
    """Geometric misregistration of the DM with respect to the pupil and sensor."""

    shift_x_pitch: float = 0.0
    """Shift along x in actuator pitches."""
    shift_y_pitch: float = 0.0
    """Shift along y in actuator pitches."""
    rotation_deg: float = 0.0
    """Rotation about the pupil centre (degrees)."""
    magnification: float = 1.0
    """Scale of the actuator pattern (1 = nominal)."""

    NAME: ClassVar[str] = "dm.*misregistration"
    """How its errors name it: the loader puts the real field (``dm.misregistration`` or
    ``dm.calibration_misregistration``) in place of it."""

    def __post_init__(self) -> None:
        _finite(self, self.NAME)
        _bounds(self, self.NAME)
        for name in ("shift_x_pitch", "shift_y_pitch"):
            _within(getattr(self, name), -10, 10, f"{self.NAME}.{name}", " pitches")
        _within(self.rotation_deg, -360, 360, f"{self.NAME}.rotation_deg", " degrees")
        _check(0.5 < self.magnification < 2, f"{self.NAME}.magnification",
               f"must be in (0.5, 2), got {self.magnification}")


@dataclass(frozen=True)
class DMConfig:
    """Deformable mirror with Gaussian influence functions on a square grid."""

    actuators_across: int = bounded(17, low=3, high=256)
    """Actuators across the square grid."""
    # 1 mm on the primary: a hundred times finer than any mirror built or planned (ELT XAO: about 20 cm)
    pitch_m: float = bounded(0.125, low=1e-3, high=10, unit=" m")
    """Actuator pitch projected on the primary (m)."""
    # under 1 % coupling the Gaussian is under a third of a pitch wide: the pupil between actuators is unreached
    coupling: float = bounded(0.3, low=MIN_SHARE, high=1, high_open=True)
    """Influence of an actuator at its neighbour's position (0 to 1)."""
    # an actuator with under 1 % of its influence in the pupil is hardly seen: a near-null interaction column
    active_threshold: float = bounded(0.5, low=MIN_SHARE, high=1)
    """Minimum share of an influence function's energy inside the pupil for the actuator to be active."""
    # 100 nm of optical path: less than a closed loop's own residual on these benches, so the mirror would
    # saturate on the seeing (the smallest MEMS strokes are microns)
    stroke_m: float = bounded(4e-6, low=1e-7, high=1e-3, unit=" m")
    """Maximum absolute command per actuator, as optical path (m); commands are clipped to it."""
    misregistration: MisregistrationConfig = field(default_factory=MisregistrationConfig)
    """Misregistration during operation."""
    calibration_misregistration: MisregistrationConfig = field(default_factory=MisregistrationConfig)
    """Misregistration while the interaction matrix is measured."""

    def __post_init__(self) -> None:
        _finite(self, "dm")
        _bounds(self, "dm")


@dataclass(frozen=True)
class WFSConfig:
    """Wavefront sensor: pyramid (modulated or not) or ideal."""

    kind: str = bounded("pyramid", choices=("pyramid", "ideal"))
    """``pyramid`` or ``ideal`` (noiseless least-squares projection of the residual onto the DM)."""
    subapertures: int = bounded(16, low=4, high=512)
    """Pyramid pupil images are binned to this many pixels across."""
    # 0 or at least half a lambda/D: a smaller circle keeps the PSF's core on the apex (no modulation, in effect)
    modulation_lambda_over_d: float = bounded(2.0, low=0.5, high=50, or_zero=True)
    """Modulation radius (lambda/D at the WFS wavelength); 0 = non-modulated."""
    modulation_steps: int = bounded(12, low=1, high=256)
    """Tip-tilt positions per modulation cycle, evenly on its circle (a real modulator sweeps it within the frame).
    Too few (1 lambda/D apart or more) make another sensor: more sensitive, with a smaller range. Measured
    (benchmarks/modulation_sampling.py) on the coarse 8 m pyramid at 3 lambda/D, the tip reading saturates at 4.1
    lambda/D of tilt with 48 positions (0.4 lambda/D apart), 3.2 with 20 (OOPAO's default density, about 1 lambda/D
    apart) and 2.3 with 12; on ``small`` and ``tiny`` at 2 lambda/D, at 2.5-2.7 with 32 or more and 1.3 with 8 (their
    presets', with 1.8x the converged small-signal slope on ``small``). Converged from about 0.4 lambda/D apart; each
    position costs one propagation."""
    focal_sampling: int = bounded(2, low=2, high=16)
    """Pixels per lambda/D on the pyramid's focal plane (its apex and facets); raised to what the detector's
    width needs (e.g. 3 for pupil images 1.5 diameters apart)."""
    pupil_separation: float = bounded(1.0, low=1, high=4, unit=" pupil diameters")
    """Distance between the centres of neighbouring pupil images on the detector, in pupil diameters (1: the
    images touch; a non-modulated pyramid needs more, its light spreads outside each geometric image)."""
    # 0 or at least 1 lambda/D: a smaller stop cuts into the PSF's core
    field_stop_lambda_over_d: float = bounded(0.0, low=1, high=1000, or_zero=True)
    """Radius of the circular field stop at the pyramid's apex (lambda/D at the WFS wavelength); 0 keeps the
    whole simulated focal plane (``telescope.pupil_pixels / 2`` lambda/D)."""
    detector_binning: int = bounded(2, low=1, high=8)
    """Simulated detector pixels per subaperture across, summed before the estimator."""
    signal: str = bounded("slopes", choices=("slopes", "pixels"))
    """``slopes`` (two normalised differences) or ``pixels`` (normalised valid pixels)."""
    wavelength_m: float = bounded(0.85e-6, low=1e-7, high=1e-4, unit=" m")
    """Sensing wavelength (m)."""
    magnitude: float = bounded(0.0, low=-10, high=30)
    """Guide-star magnitude."""
    photons_per_frame_0mag: float = bounded(7.7e6, low=1, high=1e15, unit=" photons")
    """Photons per frame collected by the whole aperture from a 0 mag star."""
    photon_noise: bool = True
    """Poisson noise on the detector."""
    read_noise_e: float = bounded(0.0, low=0, high=1e4, unit=" electrons")
    """Gaussian read noise per detector pixel (electrons RMS)."""

    def __post_init__(self) -> None:
        _finite(self, "wfs")
        _bounds(self, "wfs")
        offset = self.pupil_separation * self.subapertures * self.detector_binning
        _check(abs(offset - round(offset)) < 1e-6, "wfs.pupil_separation",
               f"times wfs.subapertures x wfs.detector_binning must be a whole number of detector pixels, got "
               f"{offset:g}")
        _check(self.field_stop_lambda_over_d == 0 or self.field_stop_lambda_over_d > self.modulation_lambda_over_d,
               "wfs.field_stop_lambda_over_d", "must be 0 (none) or larger than the modulation radius")

    @property
    def photons_per_frame(self) -> float:
        return self.photons_per_frame_0mag * 10 ** (-0.4 * self.magnitude)

    NOISE_FIELDS = ("magnitude", "photons_per_frame_0mag", "photon_noise", "read_noise_e")
    """Fields that change the detector noise only: a calibration (noiseless) does not depend on them."""

    def calibration_fields(self) -> dict[str, Any]:
        """The fields that determine a (noiseless) calibration."""
        from dataclasses import asdict

        return {k: v for k, v in asdict(self).items() if k not in self.NOISE_FIELDS}


@dataclass(frozen=True)
class LoopConfig:
    """Loop timing, calibration and the integrator."""

    # 1 Hz: below it the wind carries the turbulence across a 2 m pupil between two frames (no AO loop)
    frame_rate_hz: float = bounded(1000.0, low=1, high=1e6, unit=" Hz")
    """Loop frame rate (Hz)."""
    delay_frames: int = bounded(2, low=1, high=100)
    """Total delay: the command computed from frame t's measurement first acts on frame t+delay."""
    gain: float = bounded(0.5, low=MIN_GAIN, high=2)
    """Integrator gain used when no gain search is run."""
    # under 0.01 the command is forgotten every frame: no integrator left
    leak: float = bounded(1.0, low=MIN_SHARE, high=1)
    """Leak factor of the command update v_t = leak * v_{t-1} + a_t (1 = no leak)."""
    kl_fraction: float = bounded(0.85, low=MIN_SHARE, high=1)
    """Share of the (non-piston) KL modes that are controlled."""
    reconstructor: str = bounded("modal", choices=("modal", "tikhonov"))
    """``modal`` (C = (D P_m)^+ in the KL basis) or ``tikhonov`` (zonal, (D^T D + alpha I)^-1 D^T)."""
    tikhonov_alpha: float = bounded(1e-2, low=0, high=1e6)
    """Tikhonov regularisation relative to the largest eigenvalue of D^T D."""
    # 1 pm: a push-pull's phase at the WFS is then about 1e-5 rad, still 1e8 times float64's rounding of the
    # field; at 1e-300 m it rounds to nothing and the interaction matrix is zero (an SVD that cannot converge)
    poke_amplitude_m: float = bounded(10e-9, low=1e-12, high=1e-6, unit=" m")
    """Push-pull amplitude of each calibration mode, as optical path RMS over the pupil (m)."""
    bootstrap: str = bounded("none", choices=("none", "fit", "modulated"))
    """How a run starts: ``none`` (open loop, flat mirror); ``fit`` (the mirror starts at the least-squares
    fit of the turbulence on the controlled modes, as if the loop had been closed before: the ideal of a
    bootstrap, free); or ``modulated`` (what a real non-modulated pyramid does: before frame 0 the integrator
    closes the loop from a flat mirror with the pyramid modulated at ``bootstrap_modulation_lambda_over_d``
    and its own interaction matrix, for ``bootstrap_frames`` frames, then the modulation is switched off and
    the run starts, with the commands in flight kept). A non-modulated pyramid cannot close from open loop."""
    # the bootstrap's modulation is there to widen the pyramid's linear range: at least 1 lambda/D
    bootstrap_modulation_lambda_over_d: float = bounded(3.0, low=1, high=50, unit=" lambda/D")
    """Modulation radius of the ``modulated`` bootstrap (lambda/D at the WFS wavelength)."""
    bootstrap_modulation_steps: int = bounded(12, low=1, high=256)
    """Tip-tilt positions per modulation cycle of the ``modulated`` bootstrap."""
    bootstrap_frames: int = bounded(100, low=1, high=10**5)
    """Frames the ``modulated`` bootstrap closes the loop for before the run's frame 0."""
    bootstrap_gain: float = bounded(0.5, low=MIN_GAIN, high=2)
    """Integrator gain of the ``modulated`` bootstrap."""

    def __post_init__(self) -> None:
        _finite(self, "loop")
        _bounds(self, "loop")


@dataclass(frozen=True)
class ScienceConfig:
    """Science path: PSF, Strehl and coronagraph."""

    wavelength_m: float = bounded(1.65e-6, low=1e-7, high=1e-4, unit=" m")
    """Science wavelength (m)."""
    coronagraph: str = bounded("perfect", choices=("perfect", "lyot"))
    """``perfect`` (Cavarroc et al. 2006) or ``lyot``."""
    # a mask under half a lambda/D blocks no starlight; a stop under a tenth of the pupil passes 1 % of the light
    lyot_mask_radius_lambda_over_d: float = bounded(2.5, low=0.5, high=50, unit=" lambda/D")
    """Radius of the Lyot focal-plane mask (lambda/D at the science wavelength)."""
    lyot_stop_fraction: float = bounded(0.95, low=0.1, high=1)
    """Lyot stop diameter as a fraction of the pupil diameter."""
    focal_sampling: int = bounded(4, low=2, high=16)
    """Focal-plane pixels per lambda/D."""
    field_radius_lambda_over_d: float = bounded(0.0, low=1, high=200, or_zero=True)
    """Half-width of the science image (lambda/D); 0 picks 1.5x the DM control radius."""
    strehl_every: int = bounded(10, low=1, high=10**6)
    """During training, the science path runs every this many frames to give the Strehl curve."""

    def __post_init__(self) -> None:
        _finite(self, "science")
        _bounds(self, "science")
