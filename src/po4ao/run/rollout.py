"""Rollouts, evaluations and their telemetry, on any loop.

Everything here steps a :class:`~po4ao.control.controllers.LoopController` over an :class:`~po4ao.loop.AOLoop` through the
one frame path (:func:`po4ao.run.frames.run_frames`); a bare law (:class:`~po4ao.control.Controller`) is wrapped in one,
so the integrator, the reference and PO4AO are run alike. The truth a simulator reports (its
:class:`~po4ao.loop.Diagnostics`) is recorded as telemetry in the frame hook and never handed to a controller.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from po4ao.control import Controller, InstantaneousReference, Integrator
from po4ao.control.controllers import LoopController
from po4ao.infra.io import plain_name
from po4ao.loop import AOLoop, Diagnostics
from po4ao.run.frames import Frame, Truth, run_frames
from po4ao.run.metrics import mean_image, temporal_variance

StepHook = Callable[[Frame], None]
"""Called after each frame with the :class:`~po4ao.run.frames.Frame`."""

Driven = LoopController | Controller | InstantaneousReference
"""What a rollout runs: a loop controller, or a bare law on the actuator grid's image (wrapped in one)."""


def as_controller(loop: AOLoop, controller: Driven) -> tuple[AOLoop, LoopController]:
    """The loop to step and the :class:`LoopController` to step it with, going on from the mirror's command. The
    paper's instantaneous reference is not a controller but a loop the simulator corrects by itself (it needs the
    truth): its frames are stepped on that loop."""
    if isinstance(controller, LoopController):
        controller.continue_from(loop.command)
        return loop, controller
    if isinstance(controller, InstantaneousReference):
        loop = controller.loop_of(loop)
    return loop, LoopController(loop.model, controller, loop.command)


@dataclass
class Telemetry:
    """Per-frame loop telemetry and accumulated science images."""

    residual_rms_nm: list[float] = field(default_factory=list)
    residual_controlled_rms_nm: list[float] = field(default_factory=list)
    """The true residual's RMS in the controlled modes (science frames; NaN elsewhere)."""
    reward: list[float] = field(default_factory=list)
    power: list[float] = field(default_factory=list)
    """Observed power in the loop model's inner product (``info['observed_power']``)."""
    strehl: list[float] = field(default_factory=list)
    reward_noiseless: list[float] = field(default_factory=list)
    """The reward a noiseless sensor would have given (science frames; NaN elsewhere): the residual's share
    of the reward without the photon and read noise that no controller can remove."""
    n_science: int = 0
    psf_sum: np.ndarray | None = None
    coro_sum: np.ndarray | None = None
    coro_sq_sum: np.ndarray | None = None

    def add_science(self, frame) -> None:
        if self.psf_sum is None:
            self.psf_sum = np.zeros_like(frame.psf)
            self.coro_sum = np.zeros_like(frame.coronagraphic)
            self.coro_sq_sum = np.zeros_like(frame.coronagraphic)
        self.psf_sum += frame.psf
        self.coro_sum += frame.coronagraphic
        self.coro_sq_sum += frame.coronagraphic**2
        self.n_science += 1

    @property
    def mean_psf(self) -> np.ndarray | None:
        return None if self.psf_sum is None else mean_image(self.psf_sum, self.n_science)

    @property
    def raw_contrast(self) -> np.ndarray | None:
        """Mean coronagraphic image over the science frames, over the unaberrated non-coronagraphic peak."""
        return None if self.coro_sum is None else mean_image(self.coro_sum, self.n_science)

    @property
    def speckle_variance(self) -> np.ndarray | None:
        """Temporal variance of the coronagraphic image (in raw-contrast units squared)."""
        if self.coro_sum is None or self.coro_sq_sum is None:
            return None
        return temporal_variance(self.coro_sum, self.coro_sq_sum, self.n_science)

    def arrays(self, prefix: str) -> dict[str, np.ndarray]:
        out = {f"{prefix}residual_rms_nm": np.asarray(self.residual_rms_nm),
               f"{prefix}reward": np.asarray(self.reward), f"{prefix}strehl": np.asarray(self.strehl)}
        science = {"raw_contrast": self.raw_contrast, "speckle_variance": self.speckle_variance, "psf": self.mean_psf}
        out.update({f"{prefix}{k}": v for k, v in science.items() if v is not None})
        return out


def rollout(loop: AOLoop, controller: Driven, frames: int, signals: np.ndarray, *, science_every: int = 0,
            telemetry: Telemetry | None = None, hook: StepHook | None = None, progress: bool = False,
            desc: str = "") -> tuple[Telemetry, np.ndarray]:
    """Run ``frames`` loop frames from ``signals`` (the last the loop returned); returns the telemetry and the last
    signals. ``science_every``: a science exposure every this many frames (1 = every frame, 0 = never)."""
    tel = telemetry if telemetry is not None else Telemetry()
    loop, ctl = as_controller(loop, controller)

    def record(f: Frame) -> None:
        if hook is not None:
            hook(f)
        o = f.next_observation
        info = f.truth or {}  # a simulator's diagnostics (truth): a bench has none, and they are never fed back
        tel.residual_rms_nm.append(info.get("residual_rms_nm", np.nan))
        tel.residual_controlled_rms_nm.append(info.get("residual_controlled_rms_nm", np.nan))
        tel.reward.append(-float(np.dot(o, o)))
        tel.power.append(f.power)
        tel.strehl.append(info.get("strehl", np.nan))
        tel.reward_noiseless.append(info.get("reward_noiseless", np.nan))
        if "science" in info:
            tel.add_science(info["science"])

    last = run_frames(loop, ctl, frames, signals, hook=record, truth=Truth(science_every=science_every),
                      progress=progress, desc=desc or ctl.name)
    return tel, last


def evaluate(loop: AOLoop, controller: Driven, seed: int, frames: int, settle_frames: int, settle_gain: float,
             progress: bool = False) -> Telemetry:
    """Reset to ``seed``, close the loop with the integrator for ``settle_frames`` (``controller`` observes them),
    then run ``controller`` for ``frames`` with the science path on every frame. Every controller gets the same
    start."""
    signals = loop.reset(seed=seed)
    drive, ctl = as_controller(loop, controller)
    ctl.reset(loop.command)
    if settle_frames:
        grid = loop.model.grid

        def follow(f: Frame) -> None:
            ctl.law.observe(grid.to_image(f.observation), f.action)

        _, signals = rollout(loop, Integrator(settle_gain), settle_frames, signals, hook=follow)
    tel, _ = rollout(drive, ctl, frames, signals, science_every=1, progress=progress, desc=f"evaluate {ctl.name}")
    return tel


BLOCK = 20
"""Frames per block of the true residual's time course in a summary (what a change of conditions is read from)."""


def summarise(tel: Telemetry, loop: AOLoop, window: slice | None = None) -> dict:
    """Scalar summary and the contrast profile of a telemetry record."""
    from po4ao.run.metrics import radial_profile

    window = window or slice(None)
    rms = np.asarray(tel.residual_rms_nm)[window]
    rew = np.asarray(tel.reward)[window]
    st = np.asarray(tel.strehl)[window]
    clean = np.asarray(tel.reward_noiseless)[window]
    inband = np.asarray(tel.residual_controlled_rms_nm)[window]
    out: dict = {
        # truth, where the loop reports it (a simulator); None on a bench
        "residual_rms_nm": float(np.mean(rms)) if rms.size and np.isfinite(rms).all() else None,
        "residual_controlled_rms_nm": float(np.nanmean(inband)) if np.isfinite(inband).any() else None,
        "strehl": float(np.nanmean(st)) if np.isfinite(st).any() else None,
        "reward_mean": float(np.mean(rew)),
        "power_mean": float(np.mean(np.asarray(tel.power)[window])),
        "reward_mean_noiseless": float(np.nanmean(clean)) if np.isfinite(clean).any() else None,
        # the true residual's mean power (nm^2), all of it and in the controlled modes, and its time course
        "residual_power_nm2": float(np.mean(rms**2)) if rms.size and np.isfinite(rms).all() else None,
        "residual_controlled_power_nm2": float(np.nanmean(inband**2)) if np.isfinite(inband).any() else None,
        f"residual_power_nm2_by_{BLOCK}_frames": ([float(np.mean(rms[i:i + BLOCK] ** 2)) for i in
                                                  range(0, rms.size - BLOCK + 1, BLOCK)]
                                                 if rms.size and np.isfinite(rms).all() else None),
    }
    contrast, variance = tel.raw_contrast, tel.speckle_variance
    sci = science_camera(loop)
    if contrast is not None and variance is not None and sci is not None:
        sep, prof = radial_profile(contrast, sci.separation_lambda_over_d, sci.field_radius_lambda_over_d)
        _, var = radial_profile(variance, sci.separation_lambda_over_d, sci.field_radius_lambda_over_d)
        out["contrast_profile"] = {"separation_lambda_over_d": sep.tolist(), "raw_contrast": prof.tolist(),
                                   "speckle_variance": var.tolist()}
    return out


def science_camera(loop: AOLoop) -> Any:
    """The loop's science camera (its geometry), if it has one (a simulator's, for reports)."""
    return getattr(loop, "science", None) if isinstance(loop, Diagnostics) else None


def bench_facts(loop: AOLoop) -> dict:
    """The loop's geometry and timing facts that every ``summary.json`` carries (and a simulator's own)."""
    m = loop.model
    facts = {"n_actuators": m.n_actuators, "n_controlled_modes": m.n_controlled, "frame_rate_hz": m.frame_rate_hz,
             "delay_frames": m.delay_frames, "command_unit": m.unit}
    if isinstance(loop, Diagnostics):
        facts.update(loop.facts())
    return facts


def run_dir(out: str | Path | None, preset: str, controller: str, seed: int) -> Path:
    """``out`` if given, else ``runs/{preset}__{controller}__{seed}__{time}``."""
    if out is not None:
        return Path(out)  # checked by the caller (po4ao.infra.io.check_output_dir)
    if not plain_name(preset):
        raise ValueError(f"preset {str(preset)[:40]!r}: not a plain name; it cannot name a run folder")
    return Path("runs") / f"{preset}__{controller}__{seed}__{time.strftime('%Y%m%d-%H%M%S')}"


def science_window(frames: int, eval_frames: int) -> slice:
    """The frames a ``run`` summarises: the last ``eval_frames`` but at most the second half of the run."""
    return slice(frames - min(eval_frames, max(frames // 2, 1)), frames)


def run_controller(loop: AOLoop, controller: Driven, frames: int, seed: int, eval_frames: int,
                   progress: bool = False) -> tuple[Telemetry, dict]:
    """One closed-loop run from the loop's start; the science path runs in the summarised window only (the last
    ``eval_frames``, at most the second half)."""
    signals = loop.reset(seed=seed)
    drive, ctl = as_controller(loop, controller)
    win = science_window(frames, eval_frames)
    tel, signals = rollout(drive, ctl, win.start, signals, progress=progress, desc=f"{ctl.name} (closing)")
    tel, _ = rollout(drive, ctl, frames - win.start, signals, science_every=1, telemetry=tel, progress=progress,
                     desc=f"{ctl.name} (science)")
    return tel, summarise(tel, loop, win)
