"""Our simulated bench as one :class:`~po4ao.loop.protocol.AOLoop` among others.

:class:`SimulatedLoop` wraps the hcipy bench (:mod:`po4ao.sim.optics`) and its calibration (:mod:`po4ao.sim.calibration`):
it holds the mirror's delay line and the turbulence clock, takes absolute commands in nm of optical path and
returns the pyramid's (or the ideal sensor's) signals with photon noise. Its :class:`~po4ao.loop.model.LoopModel`
is the calibration seen as a real-time computer sees it (the reconstructor in nm per signal unit, the KL modes as
the modal basis, pupil-orthonormal in the influence functions' Gram matrix). It also states its capabilities:
``replayable`` (the same seed gives the same turbulence and, frame by frame, the same noise draws), a modulated
recapture (:meth:`set_modulated`) and the truth of each frame (:meth:`diagnostics`), which only reports read.
"""

from __future__ import annotations

from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from po4ao.config import Config
from po4ao.errors import UserError
from po4ao.loop import ActuatorGrid, LoopModel
from po4ao.run.gym import LoopEnv
from po4ao.sim.calibration import Calibration, get_bootstrap_reconstructor, get_calibration
from po4ao.sim.optics import Bench, ScienceCamera
from po4ao.sim.reference import InstantaneousLoop

NM = 1e-9
REFERENCE_LOST = 2.0
"""The instantaneous reference has lost a frame when its residual power is above this many times that of the
mirror's least-squares fit of the frame's turbulence in the controlled modes (plus 1 nm^2): it starts that frame's
rounds again from the fit (:meth:`SimulatedLoop.step_instantaneous`). Where it holds, its residual sits at 1.1-1.6x
the fit's (the aliasing and the filtered modes): measured on tiny at r0 and at r0 / 6."""


def loop_model(cfg: Config, calibration: Calibration, grid_shape: tuple[int, int],
               recapture_reconstructor: np.ndarray | None = None) -> LoopModel:
    """The bench's calibration and timing as a :class:`LoopModel` (commands and observations in nm)."""
    grid = ActuatorGrid(calibration.active.reshape(grid_shape))
    rec_m = None if recapture_reconstructor is None else recapture_reconstructor / NM
    return LoopModel(grid=grid, reconstructor=calibration.reconstructor / NM, modal_basis=calibration.kl_modes,
                     n_controlled=calibration.n_controlled, delay_frames=cfg.loop.delay_frames, leak=cfg.loop.leak,
                     stroke=cfg.dm.stroke_m / NM, frame_rate_hz=cfg.loop.frame_rate_hz, unit="nm",
                     inner_product=calibration.gram, piston=calibration.piston, recapture_reconstructor=rec_m)


class SimulatedLoop:
    """The simulated bench, frame by frame (implements ``AOLoop``, ``Modulation`` and ``Diagnostics``).

    ``step(v)`` puts command ``v`` (nm, absolute) into the delay line; the command computed from the measurement of
    frame t acts from frame ``t + delay_frames``. The photon noise of frame t is drawn from a generator seeded by
    ``(seed, t)``.
    """

    replayable = True

    def __init__(self, cfg: Config, bench: Bench, calibration: Calibration,
                 bootstrap_reconstructor: np.ndarray | None = None) -> None:
        if needs_modulated_reconstructor(cfg) and bootstrap_reconstructor is None:
            raise ValueError("loop.bootstrap=modulated or supervisor.recapture_frames: the bench needs the "
                             "modulated pyramid's reconstructor (make_loop measures it, or "
                             "calibration.get_bootstrap_reconstructor)")
        self.cfg, self.bench, self.calibration = cfg, bench, calibration
        self.model = loop_model(cfg, calibration, bench.grid_shape, bootstrap_reconstructor)
        self._rec = calibration.reconstructor
        self._bootstrap_rec = bootstrap_reconstructor
        self.bootstrap_residual_rms_nm: float | None = None
        """True residual RMS (nm) at the end of the last ``modulated`` bootstrap; None for the other starts."""
        self._modulated = False
        self._t0 = 0
        """Frames that passed before frame 0 (the ``modulated`` bootstrap's): the turbulence's clock starts there."""
        self.reference_restarts = 0
        """Frames where the instantaneous reference lost the frame and started again from the fit (this run)."""
        self._v = np.zeros(bench.n_actuators)
        """The mirror's command (m)."""
        self._sent: np.ndarray | None = None
        """The command last sent through :meth:`step`, as sent (nm, clipped to the stroke); None once anything else
        moved the mirror (a reset, a kick, the reference)."""
        self._delay: deque[np.ndarray] = deque()
        self._t = 0
        self._seed = 0
        self._residual = np.zeros(bench.pupil.grid.size)

    # -- facts of the bench (for reports) -------------------------------------------------------------
    @property
    def science(self) -> ScienceCamera | None:
        """The science camera (its geometry: separations, field radius), or None without one."""
        return self.bench.science

    @property
    def control_radius_lambda_over_d(self) -> float:
        return self.bench.control_radius_lambda_over_d

    @property
    def frame(self) -> int:
        return self._t

    @property
    def command(self) -> np.ndarray:
        """The command last sent (nm, over the active actuators): exactly the one :meth:`step` took, clipped to the
        stroke."""
        return self._sent.copy() if self._sent is not None else self._v / NM

    @property
    def residual_opd(self) -> np.ndarray:
        """Residual optical path of the current frame on the pupil grid (m)."""
        return self._residual

    # -- the loop ---------------------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> np.ndarray:
        self._seed = int(seed) if seed is not None else int(np.random.default_rng().integers(0, 2**31 - 1))
        self.bench.reset(self._seed)
        self._t = 0
        self._t0 = 0
        self._modulated = False
        self._sent = None
        self.reference_restarts = 0
        if self.cfg.loop.bootstrap == "modulated":
            self._modulated_bootstrap()
        else:
            self._v = self._bootstrap_command()
            self._delay = deque(self._v.copy() for _ in range(self.cfg.loop.delay_frames - 1))
            self._residual = self.bench.residual_opd(self._v)
        return self._measure(self._noise_rng())

    def step(self, command: np.ndarray) -> np.ndarray:
        v = mirror_command(command, self._v.shape[0], self.model.stroke, self._t + 1)
        self._advance(v * NM)
        self._sent = v
        return self._measure(self._noise_rng())

    def _advance(self, command_m: np.ndarray) -> None:
        """One frame: the command (within the stroke) enters the delay line, the turbulence moves on, and the
        residual is that of the command the delay brings to the mirror."""
        self._v = command_m
        self._delay.append(self._v.copy())
        applied = self._delay.popleft()
        self._t += 1
        self.bench.evolve_until((self._t0 + self._t) / self.cfg.loop.frame_rate_hz)
        self._residual = self.bench.residual_opd(applied)

    def _noise_rng(self) -> np.random.Generator:
        return np.random.default_rng([self._seed, self._t])

    def _measure(self, rng: np.random.Generator | None) -> np.ndarray:
        """This frame's signals, from the sensor in use (the modulated pyramid while :attr:`modulated`)."""
        if self._modulated:
            return self.bench.bootstrap_wfs.measure(self._residual, rng)
        return self.bench.measure(self._residual, rng)

    def _reconstruct_m(self, rng: np.random.Generator | None) -> np.ndarray:
        rec = self._bootstrap_rec if self._modulated else self._rec
        assert rec is not None
        return rec @ self._measure(rng)

    def _bootstrap_command(self) -> np.ndarray:
        """The starting command: flat, or (``loop.bootstrap = fit``) the fit of the turbulence on the controlled
        modes, i.e. a loop that was already closed when the run begins."""
        if self.cfg.loop.bootstrap == "none":
            return np.zeros(self.bench.n_actuators)
        return self._controlled_fit(self.bench.turbulence_opd())

    def _controlled_fit(self, opd: np.ndarray) -> np.ndarray:
        """The command (m) of the mirror's least-squares fit of ``opd`` in the controlled modes (the truth)."""
        fit = self.bench.fit(opd).astype(np.float64)
        k = self.calibration.controlled_modes
        return k @ (k.T @ (self.calibration.gram @ fit))

    def _fit_and_floor(self, turb: np.ndarray) -> tuple[np.ndarray, float]:
        """The controlled modes' fit of ``turb`` (its command, m) and the residual power it leaves (nm^2): the
        delay-free, noiseless floor of the frame."""
        fitted = self._controlled_fit(turb)
        return fitted, self.bench.rms_nm(turb - self.bench.dm.opd(fitted)) ** 2

    def _modulated_bootstrap(self) -> None:
        """Close the loop from a flat mirror with the modulated pyramid and its own reconstructor: an integrator at
        ``loop.bootstrap_gain`` for ``loop.bootstrap_frames`` frames, with the loop's delay, leak, stroke and photon
        noise (its own draws). Then the modulation is off: frame 0 is measured by the run's sensor, the commands in
        flight stay in flight, and the turbulence goes on from where the bootstrap left it."""
        loop = self.cfg.loop
        self._v = np.zeros(self.bench.n_actuators)
        self._delay = deque(self._v.copy() for _ in range(loop.delay_frames - 1))
        self._residual = self.bench.residual_opd(self._v)
        self._modulated = True
        for _ in range(loop.bootstrap_frames):
            rng = np.random.default_rng([self._seed, self._t + 1, 1])  # not the run's draws of the same frame
            stroke = self.cfg.dm.stroke_m
            self._advance(np.clip(loop.leak * self._v + loop.bootstrap_gain * self._reconstruct_m(rng), -stroke, stroke))
        self._modulated = False
        self._t0, self._t = self._t, 0
        self.bootstrap_residual_rms_nm = self.bench.rms_nm(self._residual)

    # -- capabilities -------------------------------------------------------------------------------------
    @property
    def modulated(self) -> bool:
        """Whether the pyramid is modulated for a recapture (:meth:`set_modulated`)."""
        return self._modulated

    def set_modulated(self, on: bool) -> None:
        """Switch the ``loop.bootstrap_modulation_*`` modulation on or off, from the next measurement on: the
        signals are then the modulated pyramid's (read with ``model.recapture_reconstructor``). What a real bench
        does to recapture a non-modulated loop it has lost. ``reset`` switches it off."""
        if on and self._bootstrap_rec is None:
            raise ValueError("set_modulated: this bench has no modulated reconstructor (loop.bootstrap=modulated "
                             "or supervisor.recapture_frames > 0 builds one)")
        self._modulated = bool(on)

    def diagnostics(self, science: bool = False) -> dict[str, Any]:
        """Truth of this frame: the true residual RMS; with ``science`` a science exposure (``science``,
        ``strehl``) and the reward a noiseless sensor would have given (``reward_noiseless``)."""
        info: dict[str, Any] = {"residual_rms_nm": self.bench.rms_nm(self._residual)}
        if science and self.bench.science is not None:
            frame = self.bench.expose(self._residual)
            info["science"] = frame
            info["strehl"] = frame.strehl
            # the residual's share in the controlled modes (its least-squares fit on the mirror, on those modes):
            # what a controller can act on, and where the contrast inside the control radius comes from
            cal = self.calibration
            fit = self.bench.fit(self._residual).astype(np.float64)
            coef = cal.controlled_modes.T @ (cal.gram @ fit)
            info["residual_controlled_rms_nm"] = float(np.sqrt(np.sum(coef**2))) / NM
            o = self.noiseless_observation()
            info["reward_noiseless"] = -float(np.dot(o, o))
        return info

    def facts(self) -> dict[str, Any]:
        sci = self.bench.science
        return {"control_radius_lambda_over_d": self.control_radius_lambda_over_d,
                "field_radius_lambda_over_d": sci.field_radius_lambda_over_d if sci else None,
                "bootstrap": self.cfg.loop.bootstrap,
                # the true residual the last ``modulated`` bootstrap left before frame 0 (None for the other starts)
                "bootstrap_residual_rms_nm": self.bootstrap_residual_rms_nm,
                "reference_restarts": self.reference_restarts}

    # -- simulator only -----------------------------------------------------------------------------------
    def optical_gains(self, amplitude_m: float) -> np.ndarray:
        """Each controlled mode's optical gain at this frame's residual: a noiseless push-pull of the mode (amplitude
        ``amplitude_m``, m RMS) on top of the residual, read through the reconstructor and the mode's dual (1: the
        sensor's calibrated response). For reports and emulations, never for a controller."""
        bench, cal, res = self.bench, self.calibration, self._residual
        k = cal.controlled_modes
        dual = cal.gram @ k  # a command's coefficient on mode i is dual[:, i] @ command (K^T G K = I)
        out = np.empty(k.shape[1])
        for i in range(k.shape[1]):
            shape = bench.dm.opd(k[:, i] * amplitude_m)
            plus = cal.reconstructor @ bench.measure(res + shape, None)
            minus = cal.reconstructor @ bench.measure(res - shape, None)
            out[i] = float((plus - minus) @ dual[:, i]) / (2 * amplitude_m)
        return out

    def fit_floor_nm2(self) -> float:
        """The residual power (nm^2) the mirror's least-squares fit of this frame's turbulence in the controlled
        modes leaves: what the instantaneous reference's restarts are judged against. For reports only."""
        return self._fit_and_floor(self.bench.turbulence_opd())[1]

    def noiseless_observation(self) -> np.ndarray:
        """This frame's observation (nm, over the active actuators) as a noiseless sensor would give it: for
        diagnostics such as the noise floor, never for a controller."""
        rec = self.model.recapture_reconstructor if self._modulated else self.model.reconstructor
        assert rec is not None
        return rec @ self._measure(None)

    def kick(self, command_nm: np.ndarray) -> None:
        """Add ``command_nm`` (over the active actuators) to the mirror's command at once: a disturbance of the
        loop's state, for measuring how far from its working point a controller recaptures the loop. The next
        command sent replaces it (a controller that tracks the mirror must be told: ``sync``)."""
        c = np.asarray(command_nm, dtype=float)
        if c.shape != self._v.shape or not np.all(np.isfinite(c)):
            raise ValueError(f"kick: needs {self._v.shape[0]} finite actuator values, got shape {c.shape}")
        self._v = self._v + c * NM
        self._sent = None

    def instantaneous(self) -> InstantaneousLoop:
        """This bench as the paper's instantaneous reference (:class:`InstantaneousLoop`), sharing its state."""
        return InstantaneousLoop(self)

    def step_instantaneous(self, iterations: int | None = None) -> np.ndarray:
        """The 'no noise, no temporal error' reference frame: advance the turbulence, then correct *this* frame
        with the noiseless sensor, ``iterations`` rounds of ``v <- v + C w(residual)`` on the same frozen turbulence
        (1 for the ideal sensor, where one round is the exact projection; 3 for the pyramid). Limited by fitting
        error, and for the pyramid also by aliasing and the filtered modes. A frame the rounds lost (residual power
        above ``REFERENCE_LOST`` times the fit's, plus 1 nm^2) is closed again from the mirror's fit of the
        turbulence, kept if it leaves less (:attr:`reference_restarts` counts them). Returns the noiseless signals."""
        if iterations is None:
            iterations = 1 if self.bench.wfs.linear else 3
        self._t += 1
        self.bench.evolve_until((self._t0 + self._t) / self.cfg.loop.frame_rate_hz)
        turb = self.bench.turbulence_opd()

        def closed(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            for _ in range(iterations):
                v = v + self._rec @ self.bench.measure(turb - self.bench.dm.opd(v), None)
            return v, turb - self.bench.dm.opd(v)

        self._v, self._residual = closed(self._v)
        # a jump of the turbulence (a step of r0) can throw the pyramid out of its range, and rounds started from
        # the last frame's command then walk away for good (tiny at r0 / 6: about 10^3 times the fit on average,
        # benchmarks/reference_restarts.py); a reference that lost the frame starts again from the truth's fit, as
        # an operator closes a lost loop
        fitted, floor = self._fit_and_floor(turb)
        power = self.bench.rms_nm(self._residual) ** 2
        if power > REFERENCE_LOST * floor + 1.0:
            v, residual = closed(fitted)
            if self.bench.rms_nm(residual) ** 2 < power:
                self._v, self._residual = v, residual
                self.reference_restarts += 1
        self._sent = None
        return self._measure(None)


class NonFiniteCommand(UserError, ValueError):
    """A controller sent NaN or inf: the bench refuses it (nothing reaches the mirror)."""


def mirror_command(command: np.ndarray, n_act: int, stroke: float, frame: int) -> np.ndarray:
    """A command as a simulated mirror takes it at ``frame``: ``n_act`` finite values (else refused: a wrong
    length, or :class:`NonFiniteCommand`), clipped to the stroke (the mirror cannot go further)."""
    v = np.asarray(command, dtype=np.float64)
    if v.shape != (n_act,):
        raise ValueError(f"command: expected {n_act} actuator values, got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise NonFiniteCommand(f"command: contains NaN or infinite values at frame {frame} (a diverged controller?)")
    return np.clip(v, -stroke, stroke)


def needs_modulated_reconstructor(cfg: Config) -> bool:
    """Whether a run of ``cfg`` may modulate its pyramid: a ``modulated`` bootstrap or a supervisor's recapture."""
    return cfg.loop.bootstrap == "modulated" or cfg.supervisor.recapture_frames > 0


class SimEnv(LoopEnv):
    """The simulated bench as a Gymnasium environment (images in nm), with the simulator's own handles: its config,
    optics and calibration, and the truth-only steps (the instantaneous reference, a kick, the noiseless
    observation). What only a simulator can do is reached here, never through the generic :class:`LoopEnv`."""

    loop: SimulatedLoop

    def __init__(self, loop: SimulatedLoop, science_every: int = 0) -> None:
        super().__init__(loop, science_every)

    @property
    def cfg(self) -> Config:
        return self.loop.cfg

    @property
    def bench(self) -> Bench:
        return self.loop.bench

    @property
    def calibration(self) -> Calibration:
        return self.loop.calibration

    @property
    def science(self) -> ScienceCamera | None:
        return self.loop.science

    @property
    def control_radius_lambda_over_d(self) -> float:
        return self.loop.control_radius_lambda_over_d

    @property
    def bootstrap_residual_rms_nm(self) -> float | None:
        return self.loop.bootstrap_residual_rms_nm

    @property
    def residual_opd(self) -> np.ndarray:
        """Residual optical path of the current frame on the pupil grid (m)."""
        return self.loop.residual_opd

    def kick(self, command_nm: np.ndarray) -> None:
        """Add a mirror shape (nm, over the active actuators) to the command at once (:meth:`SimulatedLoop.kick`);
        the environment's command stage follows it."""
        self.loop.kick(command_nm)
        self.stage.reset(self.loop.command)

    def noiseless_observation(self) -> np.ndarray:
        """This frame's observation as a noiseless sensor would give it (grid image, nm): diagnostics only."""
        return self.to_grid(self.loop.noiseless_observation())

    def step_instantaneous(self, iterations: int | None = None):  # type: ignore[no-untyped-def]
        """The 'no noise, no temporal error' reference frame (:meth:`SimulatedLoop.step_instantaneous`); returns
        what :meth:`step` returns."""
        return self.absorb(self.loop.step_instantaneous(iterations))


def make_env(cfg: Config, cache_dir: str | Path | None = None, progress: bool = False) -> SimEnv:
    """:func:`make_loop`'s bench as a Gymnasium environment (images in nm)."""
    return SimEnv(make_loop(cfg, cache_dir, progress))


def make_loop(cfg: Config, cache_dir: str | Path | None = None, progress: bool = False) -> SimulatedLoop:
    """The simulated bench of ``cfg`` with its calibration (loaded from the cache, or measured and cached), and,
    when a run may modulate its pyramid, the modulated pyramid's reconstructor too."""
    bench = Bench(cfg)
    cal = get_calibration(cfg, bench, cache_dir, progress=progress)
    boot = None
    if needs_modulated_reconstructor(cfg):
        boot = get_bootstrap_reconstructor(cfg, bench, cal, cache_dir, progress=progress)
    return SimulatedLoop(cfg, bench, cal, bootstrap_reconstructor=boot)
