"""The loop's delay, measured (:func:`delay_check`): a small white dither on the integrator's increments, and the
observation's response to it by lag. The EOF's pseudo-open loop needs the loop's real delay."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from po4ao.control.controllers import LoopController
from po4ao.control.integrator import Integrator
from po4ao.control.modal import ModalBasis
from po4ao.loop import AOLoop
from po4ao.run.frames import Frame, loop_of, run_frames


@dataclass
class DelayCheck:
    """What :func:`delay_check` measured: the loop's declared delay and the one its response says."""

    declared: int
    measured: int
    response: dict[int, float]
    """For each lag k (frames): the observation's response to a command dither sent k frames before (the mean over
    the controlled modes of ``-<c(o_t) - c(o_{t-1}), w_{t-k}> / <w^2>``: the mode's optical gain at the loop's delay,
    0 before it, causally)."""

    @property
    def agrees(self) -> bool:
        return self.measured == self.declared

    def describe(self) -> dict[str, Any]:
        return {"declared": self.declared, "measured": self.measured, "agrees": self.agrees,
                "response": {str(k): v for k, v in self.response.items()}}


class _Dithered:
    """The integrator plus a white dither of ``amplitude`` (command units, each controlled mode, +-1 draws) on its
    increments; ``dither`` records what was sent."""

    name = "dithered integrator"

    def __init__(self, basis: ModalBasis, gain: float, amplitude: float, frames: int, seed: int) -> None:
        self.basis, self.integrator = basis, Integrator(gain)
        self.dither = amplitude * np.random.default_rng(seed).choice([-1.0, 1.0], size=(frames, basis.n_modes))
        self.t = 0

    def reset(self) -> None:
        self.integrator.reset()
        self.t = 0

    def act(self, obs: np.ndarray) -> np.ndarray:
        w = self.dither[min(self.t, len(self.dither) - 1)]
        self.t += 1
        return np.asarray(self.integrator.act(obs), dtype=np.float32) + self.basis.image(w)

    def observe(self, obs: np.ndarray, action: np.ndarray) -> None:
        pass


def delay_check(loop: AOLoop, gain: float, frames: int = 1000, *, amplitude: float | None = None,
                seed: int | None = None, max_lag: int = 6) -> DelayCheck:
    """The loop's delay, measured: the integrator of ``gain`` drives ``frames`` frames with a small white dither on
    its increments (``amplitude`` in command units on every controlled mode; default a fifth of the observed RMS per
    mode over the first 100 frames), and the observation's change is correlated with the dither sent k frames
    before. A command acts first ``delay_frames`` frames after the measurement it answers, so the response is 0
    below the delay (causally), the mode's optical gain at it, and the integrator's correction of it after: the
    measured delay is the lag of the largest response.

    The pseudo-open-loop reconstruction of the EOF needs the loop's real delay: measured on the foreign loop, the
    online EOF diverged with the delay declared one frame off either way, where the integrator held."""
    loop = loop_of(loop)
    model = loop.model
    basis = ModalBasis.of(model)
    if not 200 <= int(frames) <= 10**6:
        raise ValueError(f"frames: must be in [200, 1e6], got {frames}")
    if not 1 <= int(max_lag) <= 64:
        raise ValueError(f"max_lag: must be in [1, 64], got {max_lag}")
    obs = np.empty((frames, basis.n_modes))

    def record(f: Frame) -> None:
        obs[f.index - 1] = basis.coefficients(model.grid.to_image(f.observation))

    signals = loop.reset(seed=seed)
    if amplitude is None:
        signals = run_frames(loop, LoopController(model, Integrator(gain), loop.command), 100, signals, hook=record)
        amplitude = 0.2 * float(np.sqrt(np.mean(obs[50:100] ** 2)))
    if not (math.isfinite(amplitude) and amplitude > 0):
        raise ValueError(f"amplitude: must be a positive number of command units, got {amplitude}")
    law = _Dithered(basis, gain, amplitude, frames, 0 if seed is None else int(seed))
    run_frames(loop, LoopController(model, law, loop.command), frames, signals, hook=record)
    change = np.diff(obs, axis=0)  # change[t - 1] = c_t - c_{t-1}
    w = law.dither
    skip = frames // 10
    response = {}
    for k in range(1, max_lag + 1):
        # frame t's change against the dither of frame t - k (the increment sent after o_{t-k})
        t = np.arange(max(skip, k), frames)
        response[k] = float(-np.mean(np.sum(change[t - 1] * w[t - k], axis=1)) / (amplitude**2 * basis.n_modes))
    measured = max(response, key=lambda k: response[k])
    return DelayCheck(model.delay_frames, measured, response)
