"""Drive any loop with any public controller, frame by frame: what an RTC's main loop does.

    signals = loop.reset()
    controller.reset(loop.command)
    for each frame:
        command = controller.step(signals)
        (pass controller.modulation_request on, if the loop can switch its sensor)
        signals = loop.step(command)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from tqdm import tqdm

from .controllers import LoopController
from .loop import AOLoop, Diagnostics, Modulation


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
    switch = loop if isinstance(loop, Modulation) else None
    truth = loop if isinstance(loop, Diagnostics) else None
    for _ in tqdm(range(frames), desc=controller.name, disable=not progress, leave=False, mininterval=0.5):
        command = controller.step(signals)
        o = controller.observation
        rec.observed_power.append(float(controller.model.power(o)) if o is not None else float("nan"))
        if switch is not None and controller.modulation_request != switch.modulated:
            switch.set_modulated(controller.modulation_request)
        signals = loop.step(command)
        rec.residual_rms_nm.append(truth.diagnostics().get("residual_rms_nm", np.nan) if truth is not None
                                   else float("nan"))
    return rec, signals
