"""``AOEnv``: one AO loop frame per step, as a Gymnasium environment.

Units and conventions
---------------------
* Observations and actions are images on the ``n x n`` actuator grid, in **nanometres of optical path**,
  zero off the active actuators.
* Observation ``o_t = C w_t``: the reconstructed residual of frame t (the command that reproduces it).
* Action ``a_t``: the differential command, applied as ``v_t = leak * v_{t-1} + a_t`` and clipped to the
  stroke. The integrator's action is ``g * o_t``.
* Delay: the command computed from the measurement of frame t first acts on frame ``t + delay_frames``.
* Reward of ``step(a_t)``: ``-||o_{t+1}||^2`` (nm^2).
* ``info`` holds the frame number and the simulator's *diagnostics*: the true residual RMS
  (``residual_rms_nm``) and, on science frames, ``science`` and ``strehl``. Controllers never see them (the
  runner records them as telemetry only), so a hardware backend that has no truth can stand in.
* ``reset(seed=S)`` fixes the turbulence and the noise: the photon noise of frame t is drawn from a
  generator seeded by ``(S, t)``, so two controllers run with the same seed see the same turbulence and,
  frame by frame, the same noise draws.
"""

from __future__ import annotations

from collections import deque
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from .calibration import Calibration, get_bootstrap_reconstructor, get_calibration
from .config import Config
from .optics import Bench, ScienceCamera, ScienceFrame

NM = 1e-9


class NonFiniteAction(ValueError):
    """A controller proposed NaN or inf: the bench refuses it (nothing reaches the mirror)."""


class AOEnv(gym.Env):
    """Closed-loop AO bench: delay line, noise and reward around a :class:`~po4ao.optics.Bench`."""

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (Gymnasium's class attribute)

    def __init__(self, cfg: Config, bench: Bench, calibration: Calibration, science_every: int = 0,
                 bootstrap_reconstructor: np.ndarray | None = None) -> None:
        super().__init__()
        if needs_modulated_reconstructor(cfg) and bootstrap_reconstructor is None:
            raise ValueError("loop.bootstrap=modulated or supervisor.recapture_frames: the environment needs the "
                             "modulated pyramid's reconstructor (make_env measures it, or "
                             "calibration.get_bootstrap_reconstructor)")
        self._bootstrap_rec = bootstrap_reconstructor
        self.bootstrap_residual_rms_nm: float | None = None
        """True residual RMS (nm) at the end of the last ``modulated`` bootstrap; None for the other starts."""
        self._modulated = False
        self._t0 = 0
        """Frames that passed before frame 0 (the ``modulated`` bootstrap's): the turbulence's clock starts there."""
        self.cfg = cfg
        self.bench = bench
        self.calibration = calibration
        self.grid_shape = self.bench.grid_shape
        self.active_mask = self.bench.active.reshape(self.grid_shape)
        self._active_flat = np.flatnonzero(self.bench.active)
        n = self.bench.n_actuators
        stroke_nm = cfg.dm.stroke_m / NM
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=self.grid_shape, dtype=np.float32)
        self.action_space = gym.spaces.Box(-stroke_nm, stroke_nm, shape=self.grid_shape, dtype=np.float32)
        self.science_every = science_every
        """Run the science path every this many frames (0 = never); its result is ``info['science']``."""
        self._rec = self.calibration.reconstructor
        self._v = np.zeros(n)
        self._delay: deque[np.ndarray] = deque()
        self._t = 0
        self._seed = 0
        self._residual = np.zeros(self.bench.pupil.grid.size)

    # -- conversions -------------------------------------------------------------------------------
    def to_grid(self, vec: np.ndarray) -> np.ndarray:
        """Active-actuator vector -> grid image (float32)."""
        img = np.zeros(self.grid_shape[0] * self.grid_shape[1], dtype=np.float32)
        img[self._active_flat] = vec
        return img.reshape(self.grid_shape)

    def from_grid(self, img: np.ndarray) -> np.ndarray:
        """Grid image -> active-actuator vector."""
        return np.asarray(img).reshape(-1)[self._active_flat]

    # -- what the runner may know of the bench ------------------------------------------------------
    @property
    def science(self) -> ScienceCamera | None:
        """The science camera (its geometry: separations, field radius), or None without one."""
        return self.bench.science

    @property
    def control_radius_lambda_over_d(self) -> float:
        return self.bench.control_radius_lambda_over_d

    @property
    def n_actuators(self) -> int:
        return self.bench.n_actuators

    # -- loop ---------------------------------------------------------------------------------------
    @property
    def frame(self) -> int:
        return self._t

    @property
    def command(self) -> np.ndarray:
        """Current command ``v_t`` over the active actuators (m)."""
        return self._v.copy()

    def kick(self, command: np.ndarray) -> None:
        """Add ``command`` (m, over the active actuators) to the mirror's command at once: a disturbance of the
        loop's state, for measuring how far from its working point a controller recaptures the loop."""
        command = np.asarray(command, dtype=float)
        if command.shape != self._v.shape or not np.all(np.isfinite(command)):
            raise ValueError(f"kick: needs {self._v.shape[0]} finite actuator values, got shape {command.shape}")
        self._v = self._v + command

    @property
    def command_image_nm(self) -> np.ndarray:
        """Current command as a grid image (nm): what a controller that follows the mirror starts from."""
        return self.to_grid(self._v / NM)

    @property
    def residual_opd(self) -> np.ndarray:
        """Residual optical path of the current frame on the pupil grid (m)."""
        return self._residual

    def _noise_rng(self) -> np.random.Generator:
        return np.random.default_rng([self._seed, self._t])

    @property
    def modulated(self) -> bool:
        """Whether the pyramid is modulated for a recapture (:meth:`set_modulated`)."""
        return self._modulated

    def set_modulated(self, on: bool) -> None:
        """Switch the ``loop.bootstrap_modulation_*`` modulation on or off, from the next measurement on: the
        observation is then the modulated pyramid's, reconstructed with its own interaction matrix (in the same
        units and modes). What a real bench does to recapture a non-modulated loop it has lost. ``reset``
        switches it off."""
        if on and self._bootstrap_rec is None:
            raise ValueError("set_modulated: this environment has no modulated reconstructor (loop.bootstrap="
                             "modulated or supervisor.recapture_frames > 0 builds one)")
        self._modulated = bool(on)

    def _reconstruct(self, rng: np.random.Generator | None) -> np.ndarray:
        """The command (m) that reproduces this frame's residual, as the sensor in use measures it (the modulated
        pyramid while :attr:`modulated`); noiseless when ``rng`` is None."""
        if self._modulated:
            assert self._bootstrap_rec is not None
            return self._bootstrap_rec @ self.bench.bootstrap_wfs.measure(self._residual, rng)
        return self._rec @ self.bench.measure(self._residual, rng)

    def _observe(self, noisy: bool = True) -> np.ndarray:
        return self._reconstruct(self._noise_rng() if noisy else None) / NM

    def noiseless_observation(self) -> np.ndarray:
        """This frame's observation as a noiseless sensor would give it (grid image, nm): for diagnostics
        such as the noise floor, never for a controller."""
        return self.to_grid(self._observe(noisy=False))

    @staticmethod
    def _reward(o: np.ndarray) -> float:
        """The paper's reward: minus the observed residual power ``||o||^2`` (nm^2)."""
        return -float(np.dot(o, o))

    def _info(self, noiseless: np.ndarray | None = None) -> dict[str, Any]:
        """Diagnostics of this frame; ``noiseless``: this frame's observation when it was already noiseless."""
        info: dict[str, Any] = {"frame": self._t, "residual_rms_nm": self.bench.rms_nm(self._residual)}
        if self.science_every and self._t % self.science_every == 0:
            frame: ScienceFrame = self.bench.expose(self._residual)
            info["science"] = frame
            info["strehl"] = frame.strehl
            # what a noiseless sensor would have scored (truth, on science frames only: one more sensor pass)
            o = self._observe(noisy=False) if noiseless is None else noiseless
            info["reward_noiseless"] = self._reward(o)
        return info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._seed = int(seed) if seed is not None else int(self.np_random.integers(0, 2**31 - 1))
        self.bench.reset(self._seed)
        self._t = 0
        self._t0 = 0
        self._modulated = False
        if self.cfg.loop.bootstrap == "modulated":
            self._modulated_bootstrap()
        else:
            self._v = self._bootstrap_command()
            self._delay = deque(self._v.copy() for _ in range(self.cfg.loop.delay_frames - 1))
            self._residual = self.bench.residual_opd(self._v)
        obs = self.to_grid(self._observe())
        return obs, self._info()

    def _modulated_bootstrap(self) -> None:
        """Close the loop from a flat mirror with the modulated pyramid and its own reconstructor: an integrator
        at ``loop.bootstrap_gain`` for ``loop.bootstrap_frames`` frames, with the loop's delay, leak, stroke and
        photon noise (its own draws). Then the modulation is off: frame 0 is measured by the run's sensor, the
        commands in flight stay in flight, and the turbulence goes on from where the bootstrap left it."""
        loop = self.cfg.loop
        self._v = np.zeros(self.bench.n_actuators)
        self._delay = deque(self._v.copy() for _ in range(loop.delay_frames - 1))
        self._residual = self.bench.residual_opd(self._v)
        self._modulated = True
        for _ in range(loop.bootstrap_frames):
            rng = np.random.default_rng([self._seed, self._t + 1, 1])  # not the run's draws of the same frame
            self._advance(loop.bootstrap_gain * self._reconstruct(rng))
        self._modulated = False
        self._t0, self._t = self._t, 0
        self.bootstrap_residual_rms_nm = self.bench.rms_nm(self._residual)

    def _bootstrap_command(self) -> np.ndarray:
        """The starting command: flat, or (``loop.bootstrap = fit``) the fit of the turbulence on the
        controlled modes, i.e. a loop that was already closed when the run begins."""
        if self.cfg.loop.bootstrap == "none":
            return np.zeros(self.bench.n_actuators)
        fit = self.bench.fit(self.bench.turbulence_opd()).astype(np.float64)
        k = self.calibration.controlled_modes
        return k @ (k.T @ (self.calibration.gram @ fit))

    def step(self, action: np.ndarray):
        a = np.asarray(action, dtype=np.float64)
        if a.shape != self.grid_shape:
            raise ValueError(f"action: expected shape {self.grid_shape}, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise NonFiniteAction(f"action: contains NaN or infinite values at frame {self._t + 1} "
                                  "(a diverged controller?)")
        self._advance(self.from_grid(a) * NM)
        o = self._observe()
        return self.to_grid(o), self._reward(o), False, False, self._info()

    def _advance(self, increment_m: np.ndarray) -> None:
        """One frame: ``v <- leak v + increment`` clipped to the stroke, through the delay line; the turbulence
        moves on and the residual is that of the command the delay brings to the mirror."""
        stroke = self.cfg.dm.stroke_m
        self._v = np.clip(self.cfg.loop.leak * self._v + increment_m, -stroke, stroke)
        self._delay.append(self._v.copy())
        applied = self._delay.popleft()
        self._t += 1
        self.bench.evolve_until((self._t0 + self._t) / self.cfg.loop.frame_rate_hz)
        self._residual = self.bench.residual_opd(applied)

    def step_instantaneous(self, iterations: int | None = None):
        """The 'no noise, no temporal error' reference frame.

        Advance the turbulence, then correct *this* frame with the noiseless sensor: ``iterations`` rounds
        of ``v <- v + C w(residual)`` on the same frozen turbulence (1 for the ideal sensor, where one
        round is the exact projection; 3 for the pyramid). Limited by fitting error, and for the pyramid
        also by aliasing and the filtered modes. Returns the same five values as :meth:`step`.
        """
        if iterations is None:
            iterations = 1 if self.bench.wfs.linear else 3
        self._t += 1
        self.bench.evolve_until((self._t0 + self._t) / self.cfg.loop.frame_rate_hz)
        turb = self.bench.turbulence_opd()
        for _ in range(iterations):
            res = turb - self.bench.dm.opd(self._v)
            self._v = self._v + self._rec @ self.bench.measure(res, None)
        self._residual = turb - self.bench.dm.opd(self._v)
        o = self._observe(noisy=False)
        return self.to_grid(o), self._reward(o), False, False, self._info(noiseless=o)


def needs_modulated_reconstructor(cfg: Config) -> bool:
    """Whether a run of ``cfg`` may modulate its pyramid: a ``modulated`` bootstrap or a supervisor's recapture."""
    return cfg.loop.bootstrap == "modulated" or cfg.supervisor.recapture_frames > 0


def make_env(cfg: Config, cache_dir: str | Path | None = None, progress: bool = False) -> AOEnv:
    """The simulated bench of ``cfg`` with its calibration (loaded from the cache, or measured and cached), and
    for ``loop.bootstrap = modulated`` the modulated pyramid's reconstructor too."""
    bench = Bench(cfg)
    cal = get_calibration(cfg, bench, cache_dir, progress=progress)
    boot = None
    if needs_modulated_reconstructor(cfg):
        boot = get_bootstrap_reconstructor(cfg, bench, cal, cache_dir, progress=progress)
    return AOEnv(cfg, bench, cal, bootstrap_reconstructor=boot)
