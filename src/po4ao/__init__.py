"""po4ao: Policy Optimization for Adaptive Optics (Nousiainen et al. 2022), on your loop or on our simulated bench.

The public API (what users write against; everything else may move):

* :class:`ActuatorGrid`: an RTC's actuator vector <-> the policy's 2-D image.
* :class:`LoopModel`: the loop's calibration and timing (reconstructor, modal basis, delay, leak, stroke, rate).
* :class:`AOLoop`: the protocol a loop implements (``reset``, ``step(command) -> signals``, ``command``), with the
  optional capabilities :class:`Modulation` and :class:`Diagnostics`.
* :class:`PO4AOController`: Algorithm 1 with its supervisor, ``command = ctl.step(signals)`` once a frame.
* :class:`IntegratorController`, :class:`ModalIntegratorController`, :class:`EOFController`,
  :class:`LoopController`: the classical controllers in the same shape; :func:`gain_search` tunes the integrator and
  :func:`tune_eof` the EOF predictor (settings :class:`EOFConfig`) on observations, :func:`delay_check` measures
  the loop's delay; :func:`run_loop` drives any loop with any of them.

Names are imported on first use, so ``import po4ao`` stays light.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

from po4ao.version import __version__ as __version__

_EXPORTS = {
    "ActuatorGrid": "po4ao.loop", "LoopModel": "po4ao.loop", "AOLoop": "po4ao.loop", "Modulation": "po4ao.loop",
    "Diagnostics": "po4ao.loop", "ProjectionFactors": "po4ao.loop", "LoopModelError": "po4ao.loop",
    "GridError": "po4ao.loop",
    "LoopController": "po4ao.control.controllers", "IntegratorController": "po4ao.control.controllers",
    "ModalIntegratorController": "po4ao.control.controllers", "SignalError": "po4ao.control.controllers",
    "EOFController": "po4ao.control.controllers",
    "PO4AOController": "po4ao.control.po4ao.controller", "LoopEnv": "po4ao.run.gym", "gain_search": "po4ao.tuning",
    "tune_eof": "po4ao.tuning", "delay_check": "po4ao.tuning", "EOFConfig": "po4ao.config",
    "run_loop": "po4ao.run.frames", "LoopRecord": "po4ao.run.frames",
    "PO4AOConfig": "po4ao.config", "RuntimeConfig": "po4ao.config", "SupervisorConfig": "po4ao.config", "CheckpointError": "po4ao.control.po4ao",
}

__all__ = ["AOLoop", "ActuatorGrid", "CheckpointError", "Diagnostics", "EOFConfig", "EOFController", "GridError", "IntegratorController", "LoopController",
           "LoopEnv", "LoopModel", "LoopModelError", "LoopRecord", "ModalIntegratorController", "Modulation",
           "PO4AOConfig", "PO4AOController", "ProjectionFactors", "RuntimeConfig", "SignalError", "SupervisorConfig", "delay_check",
           "gain_search", "run_loop", "tune_eof"]

if TYPE_CHECKING:
    from po4ao.config import EOFConfig, PO4AOConfig, RuntimeConfig, SupervisorConfig
    from po4ao.control.controllers import (
        EOFController,
        IntegratorController,
        LoopController,
        ModalIntegratorController,
        SignalError,
    )
    from po4ao.control.po4ao import CheckpointError
    from po4ao.control.po4ao.controller import PO4AOController
    from po4ao.loop import (
        ActuatorGrid,
        AOLoop,
        Diagnostics,
        GridError,
        LoopModel,
        LoopModelError,
        Modulation,
        ProjectionFactors,
    )
    from po4ao.run.frames import LoopRecord, run_loop
    from po4ao.run.gym import LoopEnv
    from po4ao.tuning import delay_check, gain_search, tune_eof


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'po4ao' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])
