"""``LoopEnv``: any :class:`~po4ao.loop.protocol.AOLoop` as a Gymnasium environment, one loop frame per step.

Units and conventions
---------------------
* Observations and actions are images on the loop's actuator grid (:class:`~po4ao.loop.grid.ActuatorGrid`), in
  the loop's command unit (nm of optical path on our simulated bench), zero off the valid actuators.
* Observation ``o_t = R s_t``: the reconstructed residual of frame t (the increment that corrects it).
* Action ``a_t``: the differential command, applied by the loop model's command stage as
  ``v_t = clip(leak v_{t-1} + a_t, -stroke, stroke)`` (:class:`~po4ao.loop.command.CommandStage`); the integrator's
  action is ``g o_t``.
* Delay: the loop's own (``model.delay_frames``): the command computed from frame t acts from frame ``t + delay``.
* Reward of ``step(a_t)``: ``-||o_{t+1}||^2`` (unit^2), the paper's; ``info['observed_power']`` is the same
  observation's power in the loop model's inner product (what the tuners and the supervisor use).
* ``info`` holds the frame number and, from a loop with :class:`~po4ao.loop.protocol.Diagnostics` (a simulator),
  the truth of the frame (``residual_rms_nm``; on science frames ``science`` and ``strehl``). Controllers never see
  it: the runner records it as telemetry only, so a bench that has no truth runs the same code.
* ``reset(seed=S)``: a replayable loop replays ``S``'s turbulence and noise; a bench ignores the seed.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from po4ao.errors import UserError
from po4ao.loop import AOLoop, CommandStage, Diagnostics, LoopModel, Modulation


class NonFiniteAction(UserError, ValueError):
    """A controller proposed NaN or inf: the environment refuses it (nothing reaches the mirror)."""


class LoopEnv(gym.Env):
    """Closed-loop AO as a Gymnasium environment around ``loop`` (its model's command stage and reconstructor)."""

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (Gymnasium's class attribute)

    def __init__(self, loop: AOLoop, science_every: int = 0) -> None:
        super().__init__()
        self.loop = loop
        self.model: LoopModel = loop.model
        self.grid = self.model.grid
        self.grid_shape = self.grid.shape
        self.active_mask = self.grid.mask
        stroke = self.model.stroke
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=self.grid_shape, dtype=np.float32)
        self.action_space = gym.spaces.Box(-stroke, stroke, shape=self.grid_shape, dtype=np.float32)
        self.science_every = science_every
        """Ask the loop for a science exposure every this many frames (0 = never): ``info['science']``."""
        self.stage = CommandStage(self.model)
        self._t = 0
        self._modulated = False

    # -- conversions -----------------------------------------------------------------------------------
    def to_grid(self, vec: np.ndarray) -> np.ndarray:
        """Actuator vector -> grid image (float32)."""
        return self.grid.to_image(vec)

    def from_grid(self, img: np.ndarray) -> np.ndarray:
        """Grid image -> actuator vector."""
        return self.grid.to_vector(img)

    # -- state ------------------------------------------------------------------------------------------
    @property
    def frame(self) -> int:
        return self._t

    @property
    def command(self) -> np.ndarray:
        """The command last sent, over the actuators (the model's unit)."""
        return self.stage.command

    @property
    def command_image(self) -> np.ndarray:
        """The command last sent as a grid image: what a controller that follows the mirror starts from."""
        return self.to_grid(self.stage.command)

    @property
    def n_actuators(self) -> int:
        return self.model.n_actuators

    @property
    def can_modulate(self) -> bool:
        """Whether the loop can switch its sensor to the recapture mode (and the model can read it)."""
        return isinstance(self.loop, Modulation) and self.model.recapture_reconstructor is not None

    @property
    def modulated(self) -> bool:
        return self._modulated

    def set_modulated(self, on: bool) -> None:
        """Ask the loop for its recapture mode from the next measurement on (:class:`Modulation`)."""
        if on and not self.can_modulate:
            raise ValueError("set_modulated: this loop cannot switch its sensor (no Modulation capability or no "
                             "recapture_reconstructor in its model)")
        if isinstance(self.loop, Modulation):
            self.loop.set_modulated(on)
        self._modulated = bool(on)

    # -- the loop ---------------------------------------------------------------------------------------
    def _observe(self, signals: np.ndarray) -> np.ndarray:
        return self.model.observe(signals, recapture=self._modulated)

    def _info(self) -> dict[str, Any]:
        info: dict[str, Any] = {"frame": self._t}
        if isinstance(self.loop, Diagnostics):
            science = bool(self.science_every) and self._t % self.science_every == 0
            info.update(self.loop.diagnostics(science=science))
        return info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is None and getattr(self.loop, "replayable", False):
            seed = int(self.np_random.integers(0, 2**31 - 1))
        signals = self.loop.reset(seed=seed)
        self._modulated = bool(getattr(self.loop, "modulated", False))
        self.stage.reset(self.loop.command)
        self._t = 0
        return self.to_grid(self._observe(signals)), self._info()

    def step(self, action: np.ndarray):
        a = np.asarray(action, dtype=np.float64)
        if a.shape != self.grid_shape:
            raise ValueError(f"action: expected shape {self.grid_shape}, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise NonFiniteAction(f"action: contains NaN or infinite values at frame {self._t + 1} "
                                  "(a diverged controller?)")
        signals = self.loop.step(self.stage.apply(self.from_grid(a)))
        return self._after(signals)

    def absorb(self, signals: np.ndarray):
        """The frame a reference moved the loop through by itself (the simulator's instantaneous reference):
        take the loop's command as sent and its signals as this frame's. Returns what :meth:`step` returns."""
        self.stage.reset(self.loop.command)
        return self._after(signals)

    def _after(self, signals: np.ndarray):
        self._t += 1
        o = self._observe(signals)
        info = self._info()
        info["observed_power"] = float(self.model.power(o))
        return self.to_grid(o), -float(np.dot(o, o)), False, False, info
