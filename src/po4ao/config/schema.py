"""Typed, frozen configuration of the bench, the loop and PO4AO.

Every value of the paper's Table 1 is a named field with its unit in the name
(``_m`` metres, ``_deg`` degrees, ``_hz`` hertz, ``_mps`` metres per second,
``_lambda_over_d`` in units of the diffraction angle at the named wavelength).
Each section validates itself in ``__post_init__`` and raises
:class:`ConfigError` naming ``section.field`` and the allowed range.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar

from po4ao.errors import UserError


class ConfigError(UserError, ValueError):
    """A configuration value is missing, unknown or out of range."""


def _check(cond: bool, name: str, msg: str) -> None:
    if not cond:
        raise ConfigError(f"{name}: {msg}")


def _finite(section: Any, prefix: str) -> None:
    """Every number of a section (and of its tuples) is finite; ``nan``/``inf`` never reach the bench."""
    for f in fields(section):
        value = getattr(section, f.name)
        values = value if isinstance(value, tuple) else (value,)
        for v in values:
            if isinstance(v, float) and not math.isfinite(v):
                raise ConfigError(f"{prefix}.{f.name}: must be a finite number, got {v}")


def _within(value: float, low: float, high: float, name: str, unit: str = "") -> None:
    def fmt(v: float) -> str:
        text = f"{v:g}" if isinstance(v, float) else str(v)
        return text if len(text) <= 24 else text[:20] + "..."  # a 400-digit integer is not printed whole

    _check(low <= value <= high, name, f"must be in [{fmt(low)}, {fmt(high)}]{unit}, got {fmt(value)}")


MAX_LAYERS = 32
"""Atmosphere layers (and other per-item lists) a config may hold."""

# Lower bounds. A field whose zero is refused gets a floor where the value stops meaning anything, so that a
# typo (1e-300 for 1e-3) is refused here instead of ending in a singular matrix or a division by zero later.
MIN_GAIN = 1e-3
"""Integrator gains (and their candidates): below 1e-3 the loop needs thousands of frames to close, i.e. it is
open; the smallest candidate on every preset is 0.05."""
MIN_RATE = 1e-8
"""Adam learning rates: a step under 1e-8 changes a float32 weight of order 1 by less than its rounding."""
NON_MODULATED_SEPARATION = 1.5
"""The least distance between a non-modulated pyramid's pupil images (diameters) that is known to hold the loop."""

MIN_SHARE = 0.01
"""Shares of a record or an episode held out, and other fractions whose zero is refused: under 1 % they hold
a handful of frames or none."""


@dataclass(frozen=True)
class TelescopeConfig:
    """Telescope pupil."""

    diameter_m: float = 2.0
    """Telescope diameter (m)."""
    obstruction_ratio: float = 0.14
    """Central obstruction diameter as a fraction of the pupil diameter (0 to <1)."""
    pupil_pixels: int = 64
    """Simulation samples across the pupil (the optical-path grid)."""

    def __post_init__(self) -> None:
        _finite(self, "telescope")
        # 10 cm: the smallest telescopes fitted with AO are tens of centimetres
        _within(self.diameter_m, 0.1, 100, "telescope.diameter_m", " m")
        _check(0 <= self.obstruction_ratio < 1, "telescope.obstruction_ratio",
               f"must be in [0, 1), got {self.obstruction_ratio}")
        _within(self.pupil_pixels, 8, 2048, "telescope.pupil_pixels")


@dataclass(frozen=True)
class AtmosphereConfig:
    """Multi-layer frozen-flow von Karman turbulence (defined as optical path)."""

    r0_m: float = 0.16
    """Fried parameter of the whole profile at ``r0_wavelength_m`` (m)."""
    r0_wavelength_m: float = 500e-9
    """Wavelength at which ``r0_m`` is given (m)."""
    L0_m: float = 30.0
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
    injection: str = "pupil"
    """Where the turbulence enters: ``pupil`` (a phase screen in the pupil: the mirror leaves its fitting error)
    or ``dm`` (the screen's least-squares fit onto the operating mirror, as a lab bench plays a phase screen
    across its own DM: every disturbance is correctable and there is no fitting error)."""

    def __post_init__(self) -> None:
        _finite(self, "atmosphere")
        # r0 of 1 mm is twenty times the worst seeing on any site: the screen's phase at the pupil sampling would be
        # hundreds of radians per pixel
        _within(self.r0_m, 1e-3, 100, "atmosphere.r0_m", " m")
        _check(1e-7 <= self.r0_wavelength_m <= 1e-4, "atmosphere.r0_wavelength_m", "must be in [1e-7, 1e-4] m")
        # an outer scale under 1 cm leaves no turbulence at the scales a bench samples (1/L0^2 dominates the spectrum)
        _within(self.L0_m, 0.01, 1e5, "atmosphere.L0_m", " m")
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
        _check(self.injection in ("pupil", "dm"), "atmosphere.injection",
               f"must be 'pupil' or 'dm', got {self.injection!r:.40}")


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
        for name in ("shift_x_pitch", "shift_y_pitch"):
            _within(getattr(self, name), -10, 10, f"{self.NAME}.{name}", " pitches")
        _within(self.rotation_deg, -360, 360, f"{self.NAME}.rotation_deg", " degrees")
        _check(0.5 < self.magnification < 2, f"{self.NAME}.magnification",
               f"must be in (0.5, 2), got {self.magnification}")


@dataclass(frozen=True)
class DMConfig:
    """Deformable mirror with Gaussian influence functions on a square grid."""

    actuators_across: int = 17
    """Actuators across the square grid."""
    pitch_m: float = 0.125
    """Actuator pitch projected on the primary (m)."""
    coupling: float = 0.3
    """Influence of an actuator at its neighbour's position (0 to 1)."""
    active_threshold: float = 0.5
    """Minimum share of an influence function's energy inside the pupil for the actuator to be active."""
    stroke_m: float = 4e-6
    """Maximum absolute command per actuator, as optical path (m); commands are clipped to it."""
    misregistration: MisregistrationConfig = field(default_factory=MisregistrationConfig)
    """Misregistration during operation."""
    calibration_misregistration: MisregistrationConfig = field(default_factory=MisregistrationConfig)
    """Misregistration while the interaction matrix is measured."""

    def __post_init__(self) -> None:
        _finite(self, "dm")
        _within(self.actuators_across, 3, 256, "dm.actuators_across")
        # 1 mm on the primary: a hundred times finer than any mirror built or planned (ELT XAO: about 20 cm)
        _within(self.pitch_m, 1e-3, 10, "dm.pitch_m", " m")
        # under 1 % coupling the Gaussian is under a third of a pitch wide: the pupil between actuators is unreached
        _check(MIN_SHARE <= self.coupling < 1, "dm.coupling", f"must be in [{MIN_SHARE:g}, 1), got {self.coupling}")
        # an actuator with under 1 % of its influence in the pupil is hardly seen: a near-null interaction column
        _within(self.active_threshold, MIN_SHARE, 1, "dm.active_threshold")
        # 100 nm of optical path: less than a closed loop's own residual on these benches, so the mirror would
        # saturate on the seeing (the smallest MEMS strokes are microns)
        _within(self.stroke_m, 1e-7, 1e-3, "dm.stroke_m", " m")


@dataclass(frozen=True)
class WFSConfig:
    """Wavefront sensor: pyramid (modulated or not) or ideal."""

    kind: str = "pyramid"
    """``pyramid`` or ``ideal`` (noiseless least-squares projection of the residual onto the DM)."""
    subapertures: int = 16
    """Pyramid pupil images are binned to this many pixels across."""
    modulation_lambda_over_d: float = 2.0
    """Modulation radius (lambda/D at the WFS wavelength); 0 = non-modulated."""
    modulation_steps: int = 12
    """Tip-tilt positions per modulation cycle."""
    focal_sampling: int = 2
    """Pixels per lambda/D on the pyramid's focal plane (its apex and facets); raised to what the detector's
    width needs (e.g. 3 for pupil images 1.5 diameters apart)."""
    pupil_separation: float = 1.0
    """Distance between the centres of neighbouring pupil images on the detector, in pupil diameters (1: the
    images touch; a non-modulated pyramid needs more, its light spreads outside each geometric image)."""
    field_stop_lambda_over_d: float = 0.0
    """Radius of the circular field stop at the pyramid's apex (lambda/D at the WFS wavelength); 0 keeps the
    whole simulated focal plane (``telescope.pupil_pixels / 2`` lambda/D)."""
    detector_binning: int = 2
    """Simulated detector pixels per subaperture across, summed before the estimator."""
    signal: str = "slopes"
    """``slopes`` (two normalised differences) or ``pixels`` (normalised valid pixels)."""
    wavelength_m: float = 0.85e-6
    """Sensing wavelength (m)."""
    magnitude: float = 0.0
    """Guide-star magnitude."""
    photons_per_frame_0mag: float = 7.7e6
    """Photons per frame collected by the whole aperture from a 0 mag star."""
    photon_noise: bool = True
    """Poisson noise on the detector."""
    read_noise_e: float = 0.0
    """Gaussian read noise per detector pixel (electrons RMS)."""

    def __post_init__(self) -> None:
        _finite(self, "wfs")
        _check(self.kind in ("pyramid", "ideal"), "wfs.kind", f"must be 'pyramid' or 'ideal', got {self.kind!r:.40}")
        _within(self.subapertures, 4, 512, "wfs.subapertures")
        # 0 or at least half a lambda/D: a smaller circle keeps the PSF's core on the apex (no modulation, in effect)
        _check(self.modulation_lambda_over_d == 0 or 0.5 <= self.modulation_lambda_over_d <= 50,
               "wfs.modulation_lambda_over_d", f"must be 0 (non-modulated) or in [0.5, 50], got "
               f"{self.modulation_lambda_over_d:g}")
        _within(self.modulation_steps, 1, 256, "wfs.modulation_steps")
        _within(self.focal_sampling, 2, 16, "wfs.focal_sampling")
        _within(self.pupil_separation, 1, 4, "wfs.pupil_separation", " pupil diameters")
        # 0 or at least 1 lambda/D: a smaller stop cuts into the PSF's core
        _check(self.field_stop_lambda_over_d == 0 or 1 <= self.field_stop_lambda_over_d <= 1000,
               "wfs.field_stop_lambda_over_d", f"must be 0 (none) or in [1, 1000], got "
               f"{self.field_stop_lambda_over_d:g}")
        _within(self.detector_binning, 1, 8, "wfs.detector_binning")
        offset = self.pupil_separation * self.subapertures * self.detector_binning
        _check(abs(offset - round(offset)) < 1e-6, "wfs.pupil_separation",
               f"times wfs.subapertures x wfs.detector_binning must be a whole number of detector pixels, got "
               f"{offset:g}")
        _check(self.field_stop_lambda_over_d == 0 or self.field_stop_lambda_over_d > self.modulation_lambda_over_d,
               "wfs.field_stop_lambda_over_d", "must be 0 (none) or larger than the modulation radius")
        _check(self.signal in ("slopes", "pixels"), "wfs.signal",
               f"must be 'slopes' or 'pixels', got {self.signal!r:.40}")
        _within(self.wavelength_m, 1e-7, 1e-4, "wfs.wavelength_m", " m")
        _within(self.magnitude, -10, 30, "wfs.magnitude")
        _within(self.photons_per_frame_0mag, 1, 1e15, "wfs.photons_per_frame_0mag", " photons")  # (a 0 mag star)
        _within(self.read_noise_e, 0, 1e4, "wfs.read_noise_e", " electrons")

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

    frame_rate_hz: float = 1000.0
    """Loop frame rate (Hz)."""
    delay_frames: int = 2
    """Total delay: the command computed from frame t's measurement first acts on frame t+delay."""
    gain: float = 0.5
    """Integrator gain used when no gain search is run."""
    leak: float = 1.0
    """Leak factor of the command update v_t = leak * v_{t-1} + a_t (1 = no leak)."""
    kl_fraction: float = 0.85
    """Share of the (non-piston) KL modes that are controlled."""
    reconstructor: str = "modal"
    """``modal`` (C = (D P_m)^+ in the KL basis) or ``tikhonov`` (zonal, (D^T D + alpha I)^-1 D^T)."""
    tikhonov_alpha: float = 1e-2
    """Tikhonov regularisation relative to the largest eigenvalue of D^T D."""
    poke_amplitude_m: float = 10e-9
    """Push-pull amplitude of each calibration mode, as optical path RMS over the pupil (m)."""
    bootstrap: str = "none"
    """How a run starts: ``none`` (open loop, flat mirror); ``fit`` (the mirror starts at the least-squares
    fit of the turbulence on the controlled modes, as if the loop had been closed before: the ideal of a
    bootstrap, free); or ``modulated`` (what a real non-modulated pyramid does: before frame 0 the integrator
    closes the loop from a flat mirror with the pyramid modulated at ``bootstrap_modulation_lambda_over_d``
    and its own interaction matrix, for ``bootstrap_frames`` frames, then the modulation is switched off and
    the run starts, with the commands in flight kept). A non-modulated pyramid cannot close from open loop."""
    bootstrap_modulation_lambda_over_d: float = 3.0
    """Modulation radius of the ``modulated`` bootstrap (lambda/D at the WFS wavelength)."""
    bootstrap_modulation_steps: int = 12
    """Tip-tilt positions per modulation cycle of the ``modulated`` bootstrap."""
    bootstrap_frames: int = 100
    """Frames the ``modulated`` bootstrap closes the loop for before the run's frame 0."""
    bootstrap_gain: float = 0.5
    """Integrator gain of the ``modulated`` bootstrap."""

    def __post_init__(self) -> None:
        _finite(self, "loop")
        # 1 Hz: below it the wind carries the turbulence across a 2 m pupil between two frames (no AO loop)
        _within(self.frame_rate_hz, 1, 1e6, "loop.frame_rate_hz", " Hz")
        _check(isinstance(self.delay_frames, int) and 1 <= self.delay_frames <= 100, "loop.delay_frames",
               f"must be an integer in [1, 100], got {self.delay_frames}")
        _within(self.gain, MIN_GAIN, 2, "loop.gain")
        # under 0.01 the command is forgotten every frame: no integrator left
        _within(self.leak, MIN_SHARE, 1, "loop.leak")
        _within(self.kl_fraction, MIN_SHARE, 1, "loop.kl_fraction")
        _check(self.reconstructor in ("modal", "tikhonov"), "loop.reconstructor",
               f"must be 'modal' or 'tikhonov', got {self.reconstructor!r}")
        _within(self.tikhonov_alpha, 0, 1e6, "loop.tikhonov_alpha")
        # 1 pm: a push-pull's phase at the WFS is then about 1e-5 rad, still 1e8 times float64's rounding of the
        # field; at 1e-300 m it rounds to nothing and the interaction matrix is zero (an SVD that cannot converge)
        _within(self.poke_amplitude_m, 1e-12, 1e-6, "loop.poke_amplitude_m", " m")
        _check(self.bootstrap in ("none", "fit", "modulated"), "loop.bootstrap",
               f"must be 'none', 'fit' or 'modulated', got {self.bootstrap!r:.40}")
        # the bootstrap's modulation is there to widen the pyramid's linear range: at least 1 lambda/D
        _within(self.bootstrap_modulation_lambda_over_d, 1, 50, "loop.bootstrap_modulation_lambda_over_d", " lambda/D")
        _within(self.bootstrap_modulation_steps, 1, 256, "loop.bootstrap_modulation_steps")
        _check(isinstance(self.bootstrap_frames, int) and 1 <= self.bootstrap_frames <= 10**5, "loop.bootstrap_frames",
               f"must be an integer in [1, 100000], got {self.bootstrap_frames}")
        _within(self.bootstrap_gain, MIN_GAIN, 2, "loop.bootstrap_gain")


@dataclass(frozen=True)
class ScienceConfig:
    """Science path: PSF, Strehl and coronagraph."""

    wavelength_m: float = 1.65e-6
    """Science wavelength (m)."""
    coronagraph: str = "perfect"
    """``perfect`` (Cavarroc et al. 2006) or ``lyot``."""
    lyot_mask_radius_lambda_over_d: float = 2.5
    """Radius of the Lyot focal-plane mask (lambda/D at the science wavelength)."""
    lyot_stop_fraction: float = 0.95
    """Lyot stop diameter as a fraction of the pupil diameter."""
    focal_sampling: int = 4
    """Focal-plane pixels per lambda/D."""
    field_radius_lambda_over_d: float = 0.0
    """Half-width of the science image (lambda/D); 0 picks 1.5x the DM control radius."""
    strehl_every: int = 10
    """During training, the science path runs every this many frames to give the Strehl curve."""

    def __post_init__(self) -> None:
        _finite(self, "science")
        _within(self.wavelength_m, 1e-7, 1e-4, "science.wavelength_m", " m")
        _check(self.coronagraph in ("perfect", "lyot"), "science.coronagraph",
               f"must be 'perfect' or 'lyot', got {self.coronagraph!r}")
        # a mask under half a lambda/D blocks no starlight; a stop under a tenth of the pupil passes 1 % of the light
        _within(self.lyot_mask_radius_lambda_over_d, 0.5, 50, "science.lyot_mask_radius_lambda_over_d", " lambda/D")
        _within(self.lyot_stop_fraction, 0.1, 1, "science.lyot_stop_fraction")
        _within(self.focal_sampling, 2, 16, "science.focal_sampling")
        _check(self.field_radius_lambda_over_d == 0 or 1 <= self.field_radius_lambda_over_d <= 200,
               "science.field_radius_lambda_over_d", f"must be 0 (1.5x the control radius) or in [1, 200], got "
               f"{self.field_radius_lambda_over_d:g}")
        _within(self.strehl_every, 1, 10**6, "science.strehl_every")


@dataclass(frozen=True)
class PO4AOConfig:
    """PO4AO hyper-parameters (paper Tables 1 and 2, section 6.2)."""

    RENAMED: ClassVar[dict[str, str]] = {"warmup_noise_nm": "warmup_noise"}
    """Earlier field names, still read (a checkpoint's config, an older file or ``--set`` line)."""

    history_obs: int = 15
    """k: past observations in the state."""
    history_act: int = 15
    """m: past actions in the state."""
    ensemble_size: int = 5
    """Dynamics models in the ensemble."""
    filters: int = 32
    """Convolution filters per hidden layer."""
    layers: int = 3
    """Convolution layers (3x3, padding 1)."""
    leaky_slope: float = 0.01
    """Negative slope of the Leaky ReLU."""
    planning_horizon: int = 4
    """H: model steps the policy is optimised over."""
    episode_frames: int = 500
    """T: frames per episode."""
    warmup_episodes: int = 10
    """Episodes of integrator plus binary noise before the policy takes over."""
    warmup_noise: float = 40.0
    """Binary exploration noise in the first warm-up episode, per actuator before projection, in the loop's command
    unit (nm of optical path on our benches: the default is for them; a loop in another unit sets its own); it falls
    linearly to zero in the last warm-up episode."""
    dynamics_iterations: int = 15
    """Adam steps on the dynamics per episode."""
    policy_iterations: int = 10
    """Adam steps on the policy per episode."""
    handover_dynamics_iterations: int = 300
    """Extra Adam steps on the dynamics after the last warm-up episode, before the policy takes over."""
    handover_policy_iterations: int = 150
    """Extra Adam steps on the policy after the last warm-up episode."""
    batch_size: int = 32
    """Mini-batch size."""
    grad_clip: float = 1.0
    """Gradient-norm clip of the dynamics updates (0 = off)."""
    dynamics_lr: float = 1e-3
    """Adam learning rate of the dynamics."""
    policy_lr: float = 1e-3
    """Adam learning rate of the policy."""
    action_penalty: float = 0.0
    """Weight of ||a||^2 in the policy loss (0 = off, as in the paper)."""
    capacity_episodes: int = 0
    """Keep only this many newest episodes in the data set (0 = keep everything)."""
    policy_base: str = "integrator"
    """``integrator``: the policy is the tuned integrator plus a learned, KL-projected correction,
    ``pi(s) = P(g o_t + F(s))`` with ``F`` starting at zero, so an untrained policy is the integrator;
    ``none``: ``pi(s) = P F(s)`` from scratch, as written in the paper."""
    disagreement_penalty: float = 1.0
    """Weight of the ensemble's disagreement (variance across members of the predicted ``o_{t+1}``) in the
    policy loss; it keeps the policy where the models agree, i.e. near the data (0 = off)."""
    validation_fraction: float = 0.1
    """Share of each episode's windows held out from fitting: the validation loss and the hand-over check."""
    dynamics_input: str = "pol"
    """``pol``: the calibrated loop is built into the dynamics models, ``o_{t+1} = o_t - a_{t+1-d} + Δp``, and
    the networks predict the pseudo-open-loop increment ``Δp`` from the POL increments in the state and the
    newest observation (identifiable whatever the controller that made the data); ``state``: the networks
    read the raw state and action, as in the paper (see :class:`~po4ao.control.po4ao.DynamicsEnsemble`)."""
    rollout_noise: bool = True
    """In the policy's model rollout, the observation fed into the next state is the ensemble mean plus
    Gaussian noise with the per-actuator variance of the models' held-out error (photon noise and what the
    models cannot predict), so the policy trains on states as noisy as the bench's (false: the mean alone)."""
    handover_margin: float = 0.02
    """A policy version is offered to the loop only if its predicted residual power over the planning horizon,
    on held-out windows, is below ``(1 - margin)`` times the integrator's through the same models."""
    objective: str = "model"
    """The residual power the policy minimises through the model: ``model`` (in the loop model's inner product,
    the mean square over the pupil of the residual's mirror shape for our bench) or ``euclidean`` (the paper's
    ``||o||^2`` over the actuators). The two agree where actuator values weigh like optical path; where they do not
    (a basis whose poorly seen modes move little optical path per unit command), a policy minimising the Euclidean
    power trades the optical path for the noise of those modes: measured on a loop with a hexagonal mirror and a
    Shack-Hartmann sensor, 0.5x the integrator's Euclidean power and 3.5x its true residual power."""
    device: str = "auto"
    """Where the networks train: ``auto`` (the first CUDA device if torch sees one, else the CPU), ``cpu``,
    ``cuda`` or ``cuda:N``. The data set lives there too."""
    inference_device: str = "cpu"
    """Where the policy runs in the loop (``auto``, ``cpu``, ``cuda[:N]``; ``same``: the training device). The CPU
    by default: at batch 1 a small network's step is latency-bound, and a CUDA launch costs tens of microseconds."""
    concurrent: bool = False
    """Train beside the loop, in a learner process, instead of between its frames (the loop never waits for a
    round: the frames that pass while one trains are driven by the previous version)."""
    learner_threads: int = 1
    """torch and BLAS threads of the learner process (``concurrent``)."""
    learner_restarts: int = 3
    """Times a learner process that died is started again, at the next episode, from the last round received."""
    time_scale: float = 1.0
    """A simulated loop only (``concurrent``): its clock runs this many times slower than the loop's frame rate
    while charging the learner's time (2: a second of training costs half ``loop.frame_rate_hz`` frames)."""

    def __post_init__(self) -> None:
        _finite(self, "po4ao")
        for name, high in (("history_obs", 256), ("history_act", 256), ("ensemble_size", 64), ("filters", 1024),
                           ("layers", 32), ("planning_horizon", 64), ("episode_frames", 10**6),
                           ("dynamics_iterations", 10**6), ("policy_iterations", 10**6), ("batch_size", 65536)):
            _within(getattr(self, name), 1, high, f"po4ao.{name}")
        _check(self.layers >= 2, "po4ao.layers", "must be >= 2")
        _within(self.warmup_episodes, 0, 10**4, "po4ao.warmup_episodes")
        _within(self.warmup_noise, 0, 1e4, "po4ao.warmup_noise", " (the loop's unit)")
        _within(self.leaky_slope, 0, 1, "po4ao.leaky_slope")
        _check(self.episode_frames > max(self.history_obs, self.history_act) + self.planning_horizon,
               "po4ao.episode_frames", "must exceed max(history_obs, history_act) + planning_horizon")
        _within(self.dynamics_lr, MIN_RATE, 10, "po4ao.dynamics_lr")
        _within(self.policy_lr, MIN_RATE, 10, "po4ao.policy_lr")
        _within(self.action_penalty, 0, 1e6, "po4ao.action_penalty")
        _within(self.grad_clip, 0, 1e6, "po4ao.grad_clip")
        _within(self.handover_dynamics_iterations, 0, 10**6, "po4ao.handover_dynamics_iterations")
        _within(self.handover_policy_iterations, 0, 10**6, "po4ao.handover_policy_iterations")
        _within(self.capacity_episodes, 0, 10**6, "po4ao.capacity_episodes")
        _check(self.policy_base in ("integrator", "none"), "po4ao.policy_base",
               f"must be 'integrator' or 'none', got {self.policy_base!r:.40}")
        _within(self.disagreement_penalty, 0, 1e6, "po4ao.disagreement_penalty")
        _check(self.dynamics_input in ("pol", "state"), "po4ao.dynamics_input",
               f"must be 'pol' or 'state', got {self.dynamics_input!r:.40}")
        _check(MIN_SHARE <= self.validation_fraction < 0.5, "po4ao.validation_fraction",
               f"must be in [{MIN_SHARE:g}, 0.5), got {self.validation_fraction:g}")
        _check(0 <= self.handover_margin < 1, "po4ao.handover_margin", "must be in [0, 1)")
        _check(self.objective in ("model", "euclidean"), "po4ao.objective",
               f"must be 'model' or 'euclidean', got {self.objective!r:.40}")
        for name, extra in (("device", ""), ("inference_device", "|same")):
            value = getattr(self, name)
            _check(isinstance(value, str) and re.fullmatch(r"auto|cpu|cuda(:\d{1,2})?" + extra, value) is not None,
                   f"po4ao.{name}", f"must be auto, cpu, cuda or cuda:N{', same' if extra else ''}; got {value!r:.40}")
        _check(isinstance(self.concurrent, bool), "po4ao.concurrent", "must be true or false")
        _within(self.learner_threads, 1, 256, "po4ao.learner_threads")
        _within(self.learner_restarts, 0, 1000, "po4ao.learner_restarts")
        _check(0.01 <= self.time_scale <= 1e4, "po4ao.time_scale", "must be in [0.01, 1e4]")


@dataclass(frozen=True)
class SupervisorConfig:
    """The safety supervisor between a learned controller and the mirror: it watches every frame and hands
    the loop to the integrator, in the same frame, when the learned controller misbehaves."""

    enabled: bool = True
    """Arm the supervisor (off: the policy drives unchecked once offered, as in the paper)."""
    reference_frames: int = 300
    """Integrator level: mean observed residual power (in the loop model's inner product) over the last this many
    frames the plain integrator drove."""
    ema_frames: int = 20
    """Time constant (frames) of the running residual power compared with the integrator level."""
    trip_ratio: float = 2.0
    """Trip when the running residual power exceeds this multiple of the integrator level."""
    spike_ratio: float = 25.0
    """Trip when one frame's residual power exceeds this multiple of the integrator level."""
    action_ratio: float = 5.0
    """Trip when a proposed action's RMS exceeds this multiple of the integrator level's RMS."""
    stroke_fraction: float = 0.9
    """Trip when a proposed command would take an actuator beyond this share of the stroke."""
    command_ratio: float = 2.0
    """Trip when the command's RMS exceeds this multiple of its RMS while the integrator drove. This catches
    a command walking off in a direction the sensor sees poorly (a pyramid's optical gain collapses at large
    residuals, so the observed power alone can stay low while the true residual grows). A stroke trip (a mirror
    near saturation is not a state the integrator is known to hold) puts the mirror back on the last good command
    if there is a fresh one (``restore_frames``), else flattens it and closes the loop again; every other trip hands
    over bumpless, unless the mirror is restored."""
    probation_frames: int = 100
    """A newly offered policy drives this many frames on probation before it is accepted."""
    probation_ratio: float = 1.05
    """Probation passes if the policy's mean residual power is at most this multiple of the integrator level."""
    holdoff_frames: int = 250
    """After a trip of an accepted policy, the integrator drives at least this long (doubling with every
    further trip of the same version) before the policy is given back, unless a new version is offered."""
    restore_frames: int = 10
    """On a trip, put the mirror back on the last *good* command if that is at most this many frames old and
    the command has walked off from it (``restore_ratio``); 0: never (every trip but the stroke's hands over
    bumpless). Good: its measurement had at most ``trip_ratio`` times the integrator level, and it was reached
    from the previous good command by a usual move. A few frames of large learned actions can leave the
    residual beyond what the integrator recaptures (a non-modulated pyramid's linear range is small:
    ``benchmarks/trip_recovery.py``); undoing them takes one frame. Beyond this age the turbulence has moved
    on and the old command is no better."""
    restore_ratio: float = 2.0
    """A move is *usual* if its RMS is at most this multiple of the RMS by which the plain integrator's own
    command moves over as many frames (the turbulence's share of a change). A restore from a command the
    present one has not walked off from would cost more in temporal error than the learned actions did."""
    recover_lost: bool = True
    """Judge the loop while the fallback drives: when the running observed power (time constant ``ema_frames``)
    stays above ``trip_ratio`` times the integrator's level, or an actuator at ``stroke_fraction`` of the stroke,
    for ``lost_frames`` frames in a row, the loop is lost (the integrator cannot bring it back: measured on a
    coarse-pitch 8 m bench, a walk-off to 1.1 um stayed there for 1500 frames). The mirror is flattened and the
    loop closed again (with ``recapture_frames`` of the modulated pyramid where set), and the integrator's level is
    measured anew."""
    recapture_frames: int = 0
    """Close a lost loop again with the sensor's recapture mode (0: with the sensor as it is): the mirror is
    flattened and an integrator at ``recapture_gain`` closes the loop with the pyramid modulated
    (``loop.bootstrap_modulation_*``, its own interaction matrix) for this many frames; then the modulation goes
    off and the fallback drives. What a real non-modulated pyramid does when it has lost its loop (it does not
    close from a flat mirror); needs ``wfs.kind: pyramid``. Also judges the command's modes (``lost_ratio``)."""
    recapture_gain: float = 0.5
    """The integrator gain of a recapture, on the modulated pyramid."""
    level_window_every: int = 0
    """In training, every this many episodes after the warm-up the plain integrator drives the first
    ``reference_frames`` frames of the episode, so that its level is measured anew (0: never; the level is then the
    one measured when the integrator last drove). For conditions that drift (the seeing over a long training on
    sky); on a simulator's stationary turbulence the level does not drift: on ``small`` the replayed integrator's
    observed power varied by 5 % (CV) episode to episode around the level measured at the hand-over."""
    lost_ratio: float = 2.0
    """The loop counts as lost when, for ``lost_frames`` frames in a row under the fallback, the command's
    controlled KL coefficients, squared and each in units of its mean square while the plain integrator held the
    loop, average beyond this (about 1 while the loop holds: 1.16-1.37 measured on ``vlt``). A lost
    non-modulated pyramid reads a residual of the usual size (its signal saturates): what leaves its range is
    the mirror's command."""
    lost_frames: int = 50
    """Frames in a row the command must stay beyond ``lost_ratio`` before a recapture."""

    def __post_init__(self) -> None:
        _finite(self, "supervisor")
        for name in ("reference_frames", "ema_frames", "probation_frames", "holdoff_frames"):
            _check(isinstance(getattr(self, name), int) and 1 <= getattr(self, name) <= 10**7, f"supervisor.{name}",
                   f"must be an integer in [1, 1e7], got {getattr(self, name)}")
        _check(1 < self.trip_ratio <= 1e6, "supervisor.trip_ratio", f"must be in (1, 1e6], got {self.trip_ratio}")
        _check(self.trip_ratio <= self.spike_ratio <= 1e6, "supervisor.spike_ratio",
               f"must be in [supervisor.trip_ratio, 1e6], got {self.spike_ratio:g}")
        # ratios whose zero is refused: under 0.01 the supervisor trips on every frame
        _within(self.action_ratio, MIN_SHARE, 1e6, "supervisor.action_ratio")
        _within(self.stroke_fraction, MIN_SHARE, 1, "supervisor.stroke_fraction")
        _check(1 < self.command_ratio <= 1e6, "supervisor.command_ratio",
               f"must be in (1, 1e6], got {self.command_ratio:g}")
        _within(self.probation_ratio, MIN_SHARE, 1e6, "supervisor.probation_ratio")
        _within(self.restore_ratio, 1, 1e6, "supervisor.restore_ratio")
        _check(isinstance(self.restore_frames, int) and 0 <= self.restore_frames <= 10**4, "supervisor.restore_frames",
               f"must be an integer in [0, 1e4], got {self.restore_frames}")
        _check(isinstance(self.recapture_frames, int) and 0 <= self.recapture_frames <= 10**5,
               "supervisor.recapture_frames", f"must be an integer in [0, 1e5], got {self.recapture_frames}")
        _within(self.recapture_gain, MIN_GAIN, 2, "supervisor.recapture_gain")
        _check(1 < self.lost_ratio <= 1e6, "supervisor.lost_ratio", f"must be in (1, 1e6], got {self.lost_ratio}")
        _check(isinstance(self.lost_frames, int) and 1 <= self.lost_frames <= 10**5, "supervisor.lost_frames",
               f"must be an integer in [1, 1e5], got {self.lost_frames}")
        _check(isinstance(self.level_window_every, int) and 0 <= self.level_window_every <= 10**6,
               "supervisor.level_window_every", f"must be an integer in [0, 1e6], got {self.level_window_every}")


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation and the integrator gain search."""

    frames: int = 1000
    """Frames of each final evaluation (science path on)."""
    settle_frames: int = 200
    """Frames of integrator control before every evaluation, so each controller starts from a closed loop."""
    gain_candidates: tuple[float, ...] = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8)
    """Integrator gains tried by the gain search."""
    gain_search_frames: int = 300
    """Frames per candidate gain (the first third is discarded as transient)."""
    seed_offset: int = 1000
    """The evaluation turbulence uses seed + seed_offset, the same for every controller."""

    def __post_init__(self) -> None:
        _finite(self, "eval")
        _within(self.frames, 1, 10**7, "eval.frames")
        _within(self.settle_frames, 0, 10**7, "eval.settle_frames")
        _check(1 <= len(self.gain_candidates) <= 64 and all(MIN_GAIN <= g <= 2 for g in self.gain_candidates),
               "eval.gain_candidates", f"must be a list of 1 to 64 gains in [{MIN_GAIN:g}, 2]")
        _within(self.gain_search_frames, 10, 10**6, "eval.gain_search_frames")
        _within(self.seed_offset, 0, 2**31 - 1, "eval.seed_offset")


@dataclass(frozen=True)
class ModalIntegratorConfig:
    """The optimised modal integrator (Gendron & Lena 1994): one integrator gain per group of KL modes."""

    orders_per_group: int = 2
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
        _check(isinstance(self.orders_per_group, int) and 1 <= self.orders_per_group <= 256,
               "modal_integrator.orders_per_group", f"must be an integer in [1, 256], got {self.orders_per_group}")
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
    neighbours: int = 0
    """0: each mode is predicted from the history of all controlled modes (a full spatio-temporal filter).
    k > 0: from the history of the modes within k of it in the KL order (modes of similar spatial frequency),
    solved mode by mode; for large benches, where the full filter's size grows as (modes x history)^2."""
    gain_candidates: tuple[float, ...] = (0.5, 0.7, 1.0)
    """Gains g of the predictive update ``v <- (1 - g) v + g p_hat`` tried on the bench (g = 1: the command is the
    prediction). Below 1 it damps the POL loop where the pyramid's optical gain is far from 1, which biases the
    POL coefficients (``p = OG r + v``) and can make a pure predictor unstable. Each candidate is scored over
    ``eval.gain_search_frames`` on the tuning seed; the plain integrator is a candidate too, so the result is
    never worse on that seed."""
    bootstrap_frames: int = 200
    """After a reset, the integrator drives this many frames (the EOF only records) before the prediction takes
    over, as a deployed EOF is switched on in a closed loop. Closing from open loop, where the pyramid's
    optical gain is far below 1, a pure predictor can diverge (measured on `small`: g = 1 diverged from open
    loop on all three seeds and held 40 nm once the integrator had closed the loop)."""
    refit_every_frames: int = 500
    """Refit the predictor from the rolling buffer every this many frames (0 = never refit after tuning)."""
    buffer_frames: int = 5000
    """Frames of pseudo-open-loop coefficients the rolling buffer keeps."""
    validation_fraction: float = 0.2
    """Last share of the tuning record held out to score the history / regularisation candidates."""

    def __post_init__(self) -> None:
        _finite(self, "eof")
        _check(1 <= len(self.history_candidates) <= 16 and all(isinstance(n, int) and 1 <= n <= 64
                                                               for n in self.history_candidates),
               "eof.history_candidates", "must be a list of 1 to 16 integers in [1, 64]")
        _check(1 <= len(self.regularization_candidates) <= 16
               and all(1e-12 <= a <= 1e6 for a in self.regularization_candidates),  # 1e-12: above float64 rounding
               "eof.regularization_candidates", "must be a list of 1 to 16 values in [1e-12, 1e6]")
        _check(1 <= len(self.gain_candidates) <= 16 and all(MIN_GAIN <= g <= 1 for g in self.gain_candidates),
               "eof.gain_candidates", f"must be a list of 1 to 16 gains in [{MIN_GAIN:g}, 1]")
        _check(isinstance(self.neighbours, int) and 0 <= self.neighbours <= 10**4, "eof.neighbours",
               f"must be an integer in [0, 1e4], got {self.neighbours}")
        _within(self.refit_every_frames, 0, 10**7, "eof.refit_every_frames")
        _within(self.bootstrap_frames, 0, 10**6, "eof.bootstrap_frames")
        _within(self.buffer_frames, 100, 10**6, "eof.buffer_frames")
        _check(MIN_SHARE <= self.validation_fraction < 0.5, "eof.validation_fraction",
               f"must be in [{MIN_SHARE:g}, 0.5), got {self.validation_fraction:g}")


@dataclass(frozen=True)
class ThreadsConfig:
    """Thread pools of a process, set when a command (or a worker it starts) begins.

    The simulation's matrix products are small: a multi-threaded BLAS only waits on descheduled threads when
    another process shares the cores (measured: a 300-frame ``small`` run took 76 s with the default pools
    beside another busy process, 6 s with one BLAS thread). Training's convolutions do gain from threads."""

    simulation: int = 1
    """BLAS / OpenMP threads (numpy, scipy, hcipy)."""
    training: int = 0
    """torch threads on the CPU (0 = one per core)."""

    def __post_init__(self) -> None:
        _check(isinstance(self.simulation, int) and 1 <= self.simulation <= 256, "threads.simulation",
               f"must be an integer in [1, 256], got {self.simulation}")
        _check(isinstance(self.training, int) and 0 <= self.training <= 256, "threads.training",
               f"must be an integer in [0, 256], got {self.training}")


@dataclass(frozen=True)
class Config:
    """The whole configuration tree."""

    preset: str = "small"
    telescope: TelescopeConfig = field(default_factory=TelescopeConfig)
    atmosphere: AtmosphereConfig = field(default_factory=AtmosphereConfig)
    dm: DMConfig = field(default_factory=DMConfig)
    wfs: WFSConfig = field(default_factory=WFSConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    science: ScienceConfig = field(default_factory=ScienceConfig)
    po4ao: PO4AOConfig = field(default_factory=PO4AOConfig)
    supervisor: SupervisorConfig = field(default_factory=SupervisorConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    modal_integrator: ModalIntegratorConfig = field(default_factory=ModalIntegratorConfig)
    eof: EOFConfig = field(default_factory=EOFConfig)
    threads: ThreadsConfig = field(default_factory=ThreadsConfig)

    def __post_init__(self) -> None:
        # the preset names cache files and run folders: a plain name, whatever file it was read from
        _check(isinstance(self.preset, str) and re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}", self.preset) is not None
               and ".." not in self.preset, "preset",
               f"must be a plain name (letters, digits, '_', '-', '.'; 64 at most), got {ascii(self.preset)[:70]}")
        # Cross-section checks: the DM grid must cover the pupil.
        dm_extent = (self.dm.actuators_across - 1) * self.dm.pitch_m
        _check(self.po4ao.dynamics_input != "pol" or self.loop.delay_frames <= self.po4ao.history_act,
               "po4ao.history_act", f"must be >= loop.delay_frames = {self.loop.delay_frames} for "
               "po4ao.dynamics_input=pol (a POL increment needs the action that acted in its frame)")
        _check(self.po4ao.dynamics_input != "pol" or self.po4ao.history_obs >= 2, "po4ao.history_obs",
               "must be >= 2 for po4ao.dynamics_input=pol")
        _check(dm_extent >= 0.95 * self.telescope.diameter_m - 1e-9, "dm.actuators_across",
               f"the {self.dm.actuators_across}x{self.dm.actuators_across} grid at {self.dm.pitch_m} m pitch spans "
               f"{dm_extent:.3f} m and does not cover the {self.telescope.diameter_m} m pupil")
        _check(dm_extent <= 2.0 * self.telescope.diameter_m, "dm.pitch_m",
               f"the DM grid spans {dm_extent:.3f} m, more than twice the pupil; check dm.pitch_m")
        if self.loop.bootstrap == "modulated":
            _check(self.wfs.kind == "pyramid", "loop.bootstrap",
                   "'modulated' needs wfs.kind=pyramid (the ideal sensor closes from open loop)")
        if self.supervisor.recapture_frames > 0:
            _check(self.wfs.kind == "pyramid", "supervisor.recapture_frames",
                   "a recapture modulates the pyramid: needs wfs.kind=pyramid (or 0)")
            _check(self.supervisor.recapture_frames > self.loop.delay_frames, "supervisor.recapture_frames",
                   f"must be 0 or more than loop.delay_frames ({self.loop.delay_frames})")
        if self.loop.bootstrap == "modulated" or self.supervisor.recapture_frames > 0:
            stop = self.wfs.field_stop_lambda_over_d
            _check(stop == 0 or stop > self.loop.bootstrap_modulation_lambda_over_d,
                   "loop.bootstrap_modulation_lambda_over_d",
                   f"must be smaller than the field stop (wfs.field_stop_lambda_over_d = {stop:g})")
        if self.wfs.kind == "pyramid":
            _check(self.telescope.pupil_pixels % self.wfs.subapertures == 0, "wfs.subapertures",
                   f"telescope.pupil_pixels ({self.telescope.pupil_pixels}) must be a multiple of it "
                   f"({self.wfs.subapertures})")
            # A non-modulated pyramid spreads light outside each pupil image; with the images touching it interferes
            # on the neighbours and the integrator integrates the even signal it adds: the loop runs away (`small`,
            # searched gain: 1.8-2.8 um, Strehl 0.07-0.14; `tiny`: even/odd 0.22). 1.5 diameters apart it holds
            # (`small`, 3000 frames from open loop at the searched gain 0.92: 53.6 nm with a 16 lambda/D field stop,
            # 55.2 nm without; `vlt`: about 61 nm).
            w = self.wfs
            _check(w.modulation_lambda_over_d > 0 or w.pupil_separation >= NON_MODULATED_SEPARATION,
                   "wfs.pupil_separation",
                   f"a non-modulated pyramid (wfs.modulation_lambda_over_d=0) needs its pupil images apart, got "
                   f"{w.pupil_separation:g} (1: touching): set wfs.pupil_separation={NON_MODULATED_SEPARATION:g} "
                   f"(documented with wfs.field_stop_lambda_over_d={w.subapertures} and loop.bootstrap=modulated)")

    def to_dict(self) -> dict[str, Any]:
        from dataclasses import asdict

        return asdict(self)


def estimated_memory_bytes(cfg: Config, training_frames: int = 0) -> dict[str, float]:
    """A rough upper estimate of the memory a run needs, by part (bytes), to refuse early what cannot fit.

    The DM's influence matrix (dense, on the pupil grid), the interaction matrix with its reconstructor and
    decompositions, and PO4AO's data set (observations and actions on the actuator grid, float32)."""
    n_grid = cfg.dm.actuators_across ** 2
    n_act = 0.8 * n_grid
    per_subap = 2 if cfg.wfs.signal == "slopes" else 4
    n_signals = per_subap * cfg.wfs.subapertures ** 2 if cfg.wfs.kind == "pyramid" else n_act
    focal = (cfg.telescope.pupil_pixels * cfg.wfs.focal_sampling * 2) ** 2 * 16 * 4
    return {"dm influence": 8.0 * n_grid * cfg.telescope.pupil_pixels ** 2,
            "calibration": 8.0 * 4 * n_act * max(n_signals, n_act),
            "sensor": float(focal),
            "data set": 4.0 * 2 * n_grid * training_frames}


def check_memory(cfg: Config, training_frames: int = 0, available: float | None = None) -> None:
    """Refuse a configuration whose estimated memory exceeds this machine's (``available`` bytes)."""
    import os

    if available is None:
        try:
            available = float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
        except (ValueError, OSError, AttributeError):  # not a POSIX machine: no check
            return
    parts = estimated_memory_bytes(cfg, training_frames)
    total = sum(parts.values())
    if total > available:
        worst = max(parts, key=lambda k: parts[k])
        fields_of = {"dm influence": "dm.actuators_across, telescope.pupil_pixels",
                     "calibration": "dm.actuators_across, wfs.subapertures",
                     "sensor": "telescope.pupil_pixels, wfs.focal_sampling", "data set": "--frames"}
        raise ConfigError(f"{fields_of[worst]}: this run needs about {total / 2**30:.3g} GiB "
                          f"({worst}: {parts[worst] / 2**30:.3g} GiB), more than this machine's "
                          f"{available / 2**30:.3g} GiB")
