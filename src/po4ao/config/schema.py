"""Typed, frozen configuration of the bench, the loop and PO4AO.

Every value of the paper's Table 1 is a named field with its unit in the name
(``_m`` metres, ``_deg`` degrees, ``_hz`` hertz, ``_mps`` metres per second,
``_lambda_over_d`` in units of the diffraction angle at the named wavelength).
Each section validates itself in ``__post_init__`` and raises
:class:`ConfigError` naming ``section.field`` and the allowed range.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any, ClassVar

from po4ao.config.bench import (
    AtmosphereConfig,
    DMConfig,
    LoopConfig,
    MisregistrationConfig,
    ScienceConfig,
    TelescopeConfig,
    WFSConfig,
)
from po4ao.config.bounds import (
    MAX_LAYERS,
    MIN_GAIN,
    MIN_RATE,
    MIN_SHARE,
    NON_MODULATED_SEPARATION,
    Bounds,
    ConfigError,
    _check,
    _finite,
    _within,
    bounded,
)
from po4ao.config.disturbances import DriftConfig, EvolutionConfig, VibrationConfig
from po4ao.config.learning import PO4AOConfig, RuntimeConfig, SupervisorConfig
from po4ao.config.peers import EOFConfig, EvalConfig, ModalIntegratorConfig, ThreadsConfig

__all__ = ["MAX_LAYERS", "MIN_GAIN", "MIN_RATE", "MIN_SHARE", "NON_MODULATED_SEPARATION", "AtmosphereConfig", "Bounds",
           "Config", "ConfigError", "DMConfig", "DriftConfig", "EOFConfig", "EvalConfig", "EvolutionConfig", "LoopConfig",
           "MisregistrationConfig",
           "ModalIntegratorConfig", "PO4AOConfig", "RuntimeConfig", "ScienceConfig", "SupervisorConfig", "TelescopeConfig",
           "ThreadsConfig", "VibrationConfig", "WFSConfig", "_check", "_finite", "_within", "bounded", "check_memory",
           "estimated_memory_bytes"]


@dataclass(frozen=True)
class Config:
    """The whole configuration tree."""

    MOVED: ClassVar[dict[str, str]] = {f"po4ao.{k}": f"runtime.{k}" for k in (
        "device", "inference_device", "concurrent", "learner_threads", "learner_restarts", "time_scale")}
    """Fields that moved to another section (read where they were: a checkpoint's config, an older file, ``--set``)."""

    preset: str = "small"
    telescope: TelescopeConfig = field(default_factory=TelescopeConfig)
    atmosphere: AtmosphereConfig = field(default_factory=AtmosphereConfig)
    vibrations: VibrationConfig = field(default_factory=VibrationConfig)
    evolution: EvolutionConfig = field(default_factory=EvolutionConfig)
    drift: DriftConfig = field(default_factory=DriftConfig)
    dm: DMConfig = field(default_factory=DMConfig)
    wfs: WFSConfig = field(default_factory=WFSConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    science: ScienceConfig = field(default_factory=ScienceConfig)
    po4ao: PO4AOConfig = field(default_factory=PO4AOConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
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
        nyquist = self.loop.frame_rate_hz / 2
        _check(all(f < nyquist for f in self.vibrations.frequencies_hz), "vibrations.frequencies_hz",
               f"must be below half the frame rate ({nyquist:g} Hz: loop.frame_rate_hz / 2), got "
               f"{self.vibrations.frequencies_hz}")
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
