"""The one frame path: any loop, any controller, frame by frame, as an RTC's main loop runs them.

    o_0 = controller.observe_signals(loop.reset())
    for each frame t:
        v_t = controller.step_observation(o_t)      the law's increment through the command stage
        (pass controller.modulation_request on, if the loop can switch its sensor)
        s_{t+1} = loop.step(v_t)
        o_{t+1} = controller.observe_signals(s_{t+1})
        hook(Frame)                                   the frame, its observed power, the truth if asked

Every driver of the package runs here: the training on our bench, the tuners' trials, the evaluations, ``compare``,
the served bench's controller and the pyRTC law step a :class:`~po4ao.control.controllers.LoopController` over an
:class:`~po4ao.loop.AOLoop` through :func:`run_frames`. Truth (a simulator's :class:`~po4ao.loop.Diagnostics`)
enters only in the :class:`Frame` handed to the hook, on the frames a driver asks for, and no controller sees it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from tqdm import tqdm

from po4ao.control.controllers import LoopController
from po4ao.loop import AOLoop, Diagnostics, Modulation


@dataclass
class Frame:
    """One frame of a run, as the hook sees it."""

    index: int
    """1-based within this :func:`run_frames` call."""
    observation: np.ndarray
    """``o_t`` (n_act,), what the controller acted on."""
    action: np.ndarray
    """The law's increment ``a_t`` (grid image) before the command stage."""
    command: np.ndarray
    """``v_t`` (n_act,), the command sent."""
    signals: np.ndarray
    """``s_{t+1}``, the loop's answer."""
    next_observation: np.ndarray
    """``o_{t+1}`` (n_act,), read from ``signals``."""
    power: float
    """``o_{t+1}``'s power in the loop model's inner product (computed once, here)."""
    compute_s: float = 0.0
    """The controller's time on this frame (s): reading ``s_t`` and computing ``v_t``, the loop's wait excluded."""
    truth: dict[str, Any] | None = None
    """The loop's :class:`~po4ao.loop.Diagnostics` of frame t+1 where the driver asked for them (reports only)."""


FrameHook = Callable[[Frame], None]


def loop_of(loop: Any) -> AOLoop:
    """The loop itself, given either a loop or a Gymnasium adapter around one (``LoopEnv(loop)``)."""
    inner = getattr(loop, "loop", None)
    return inner if inner is not None and hasattr(loop, "observation_space") else loop


class Truth:
    """Which frames a driver wants the truth of: every frame's ``residual_rms_nm`` (``every_frame``), a science
    exposure every ``science_every`` frames (0: never)."""

    def __init__(self, every_frame: bool = True, science_every: int = 0) -> None:
        self.every_frame = every_frame
        self.science_every = int(science_every)

    def of(self, loop: Diagnostics, index: int) -> dict[str, Any] | None:
        science = bool(self.science_every) and index % self.science_every == 0
        if not (science or self.every_frame):
            return None
        return loop.diagnostics(science=science)


def run_frames(loop: AOLoop, controller: LoopController, frames: int, signals: np.ndarray, *,
               hook: FrameHook | None = None, truth: Truth | None = None, progress: bool = False,
               desc: str = "", stop: Callable[[Frame], bool] | None = None,
               sending: Callable[[np.ndarray, float], None] | None = None) -> np.ndarray:
    """Run up to ``frames`` frames from ``signals`` (the last ones the loop returned) and return the last signals.
    ``stop(frame)``: end the run after a frame (a trial that went unstable). ``sending(command, compute_s)``: called
    with each command just before it is sent (what an RTC logs as it sends; a loop may end in its ``step``)."""
    switch = loop if isinstance(loop, Modulation) and controller.model.recapture_reconstructor is not None else None
    truthful = loop if truth is not None and isinstance(loop, Diagnostics) else None  # asked once, not every frame
    framed = hook is not None or stop is not None  # the served controller's loop builds no Frame, computes no power
    clock = time.perf_counter
    # the served controller's loop reads and commands in two observation buffers and a command buffer (nothing
    # allocated a frame); a framed one keeps each frame's arrays in its Frame
    n = controller.model.n_actuators
    buffers = None if framed else (np.zeros(n, np.float32), np.zeros(n, np.float32), np.zeros(n))
    t0 = clock()
    o = controller.observe_signals(signals, out=None if buffers is None else buffers[0])
    reading = clock() - t0
    model = controller.model
    for t in tqdm(range(1, frames + 1), desc=desc or controller.name, disable=not progress, leave=False,
                  mininterval=0.5):
        t0 = clock()
        command = controller.step_observation(o, out=None if buffers is None else buffers[2])
        compute = reading + clock() - t0
        if sending is not None:
            sending(command, compute)
        if switch is not None and controller.modulation_request != switch.modulated:
            switch.set_modulated(controller.modulation_request)
        signals = loop.step(command)
        t0 = clock()
        nxt = controller.observe_signals(signals, out=None if buffers is None else buffers[t % 2])
        reading = clock() - t0
        if framed:
            frame = Frame(t, o, np.array(controller.action), command, signals, nxt, float(model.power(nxt)), compute,
                          truth.of(truthful, t) if truth is not None and truthful is not None else None)
            if hook is not None:
                hook(frame)
            if stop is not None and stop(frame):
                break
        o = nxt
    return signals


@dataclass
class LoopRecord:
    """Per frame: the observed residual power the controller acted on (unit^2, the loop model's inner product), and
    the truth where the loop reports it (a simulator; NaN elsewhere)."""

    observed_power: list[float] = field(default_factory=list)
    residual_rms_nm: list[float] = field(default_factory=list)

    def mean_power(self, skip: int = 0) -> float:
        return float(np.mean(self.observed_power[skip:]))


def run_loop(loop: AOLoop, controller: LoopController, frames: int, signals: np.ndarray | None = None,
             seed: int | None = None, record: LoopRecord | None = None, progress: bool = False,
             ) -> tuple[LoopRecord, np.ndarray]:
    """Run ``frames`` frames; returns the record and the last signals (to go on from). Without ``signals`` the loop is
    reset first (``seed`` for a replayable one) and the controller starts from the loop's command."""
    rec = record if record is not None else LoopRecord()
    if signals is None:
        signals = loop.reset(seed=seed)
        controller.reset(loop.command)
    model = controller.model
    acted_on: list[float] = []  # o_t's power: the previous frame's o_{t+1}, computed once

    def note(f: Frame) -> None:
        rec.observed_power.append(acted_on.pop() if acted_on else float(model.power(f.observation)))
        acted_on.append(f.power)
        rec.residual_rms_nm.append(f.truth.get("residual_rms_nm", np.nan) if f.truth is not None else float("nan"))

    return rec, run_frames(loop, controller, frames, signals, hook=note, truth=Truth(), progress=progress)
