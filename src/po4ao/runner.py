"""Rollouts, evaluations and their telemetry, on any loop.

Everything here talks to the loop through :class:`~po4ao.env.LoopEnv` (any :class:`~po4ao.loop.AOLoop`) and to
controllers through :class:`~po4ao.control.Controller`, so the integrator, the reference and PO4AO are run alike.
The truth a simulator reports (``info``) is recorded as telemetry and never handed to a controller.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .control import BenchDriver, Controller, Integrator
from .env import LoopEnv
from .io import plain_name
from .loop import Diagnostics
from .metrics import mean_image, temporal_variance

StepHook = Callable[[np.ndarray, np.ndarray, float, np.ndarray], None]
"""Called after each frame with (obs, action, reward, next_obs)."""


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


def rollout(env: LoopEnv, controller: Controller | BenchDriver, frames: int, obs: np.ndarray, *, science_every: int = 0,
            telemetry: Telemetry | None = None, hook: StepHook | None = None, progress: bool = False,
            desc: str = "") -> tuple[Telemetry, np.ndarray]:
    """Run ``frames`` loop frames from observation ``obs``; returns the telemetry and the last observation.

    ``science_every``: expose the science camera every this many frames (1 = every frame, 0 = never); the
    environment's own cadence is restored afterwards.
    """
    tel = telemetry if telemetry is not None else Telemetry()
    saved = env.science_every
    env.science_every = science_every
    try:
        for _ in tqdm(range(frames), desc=desc, disable=not progress, leave=False, mininterval=0.5):
            if isinstance(controller, BenchDriver):
                nxt, reward, info = controller.drive(env)
                action = np.zeros_like(obs)
            else:
                action = controller.act(obs)
                # a controller may ask for the sensor's recapture mode (the supervisor's recapture of a lost loop)
                want = getattr(controller, "modulation_request", None)
                if want is not None and want != env.modulated:
                    env.set_modulated(want)
                nxt, reward, _, _, info = env.step(action)
            if hook is not None:
                hook(obs, action, reward, nxt)
            # simulator diagnostics (truth): a hardware backend leaves them out, and they are never fed back
            tel.residual_rms_nm.append(info.get("residual_rms_nm", np.nan))
            tel.residual_controlled_rms_nm.append(info.get("residual_controlled_rms_nm", np.nan))
            tel.reward.append(reward)
            tel.power.append(info.get("observed_power", -reward))
            tel.strehl.append(info.get("strehl", np.nan))
            tel.reward_noiseless.append(info.get("reward_noiseless", np.nan))
            if "science" in info:
                tel.add_science(info["science"])
            obs = nxt
    finally:
        env.science_every = saved
    return tel, obs


def evaluate(env: LoopEnv, controller: Controller | BenchDriver, seed: int, frames: int, settle_frames: int, settle_gain: float,
             progress: bool = False) -> Telemetry:
    """Reset to ``seed``, close the loop with the integrator for ``settle_frames``, then run ``controller``
    for ``frames`` with the science path on every frame. Every controller gets the same start."""
    obs, _ = env.reset(seed=seed)
    controller.reset()
    if settle_frames:
        settler = Integrator(settle_gain)
        _, obs = rollout(env, settler, settle_frames, obs, hook=lambda o, a, r, n: controller.observe(o, a))
    tel, _ = rollout(env, controller, frames, obs, science_every=1, progress=progress,
                     desc=f"evaluate {controller.name}")
    return tel


def summarise(tel: Telemetry, env: LoopEnv, window: slice | None = None) -> dict:
    """Scalar summary and the contrast profile of a telemetry record."""
    from .metrics import radial_profile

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
    }
    contrast, variance = tel.raw_contrast, tel.speckle_variance
    sci = science_camera(env)
    if contrast is not None and variance is not None and sci is not None:
        sep, prof = radial_profile(contrast, sci.separation_lambda_over_d, sci.field_radius_lambda_over_d)
        _, var = radial_profile(variance, sci.separation_lambda_over_d, sci.field_radius_lambda_over_d)
        out["contrast_profile"] = {"separation_lambda_over_d": sep.tolist(), "raw_contrast": prof.tolist(),
                                   "speckle_variance": var.tolist()}
    return out


def science_camera(env: LoopEnv):  # type: ignore[no-untyped-def]
    """The loop's science camera (its geometry), if it has one (a simulator's, for reports)."""
    return getattr(env.loop, "science", None) if isinstance(env.loop, Diagnostics) else None


def bench_facts(env: LoopEnv) -> dict:
    """The loop's geometry and timing facts that every ``summary.json`` carries (and a simulator's own)."""
    m = env.model
    facts = {"n_actuators": m.n_actuators, "n_controlled_modes": m.n_controlled, "frame_rate_hz": m.frame_rate_hz,
             "delay_frames": m.delay_frames, "command_unit": m.unit}
    if isinstance(env.loop, Diagnostics):
        facts.update(env.loop.facts())
    return facts


def run_dir(out: str | Path | None, preset: str, controller: str, seed: int) -> Path:
    """``out`` if given, else ``runs/{preset}__{controller}__{seed}__{time}``."""
    if out is not None:
        return Path(out)  # checked by the caller (po4ao.io.check_output_dir)
    if not plain_name(preset):
        raise ValueError(f"preset {str(preset)[:40]!r}: not a plain name; it cannot name a run folder")
    return Path("runs") / f"{preset}__{controller}__{seed}__{time.strftime('%Y%m%d-%H%M%S')}"


def science_window(frames: int, eval_frames: int) -> slice:
    """The frames a ``run`` summarises: the last ``eval_frames`` but at most the second half of the run."""
    return slice(frames - min(eval_frames, max(frames // 2, 1)), frames)


def run_controller(env: LoopEnv, controller: Controller | BenchDriver, frames: int, seed: int, eval_frames: int,
                   progress: bool = False) -> tuple[Telemetry, dict]:
    """One closed-loop run from the loop's start; the science path runs in the summarised window only (the last
    ``eval_frames``, at most the second half)."""
    obs, _ = env.reset(seed=seed)
    win = science_window(frames, eval_frames)
    tel, obs = rollout(env, controller, win.start, obs, progress=progress, desc=f"{controller.name} (closing)")
    tel, _ = rollout(env, controller, frames - win.start, obs, science_every=1, telemetry=tel, progress=progress,
                     desc=f"{controller.name} (science)")
    return tel, summarise(tel, env, win)
