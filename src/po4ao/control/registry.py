"""One name -> controller registry for the CLI, the evaluations and the report labels.

A new classical controller is one file and one line here; ``trained`` controllers (PO4AO) are built by
their training command and only need their label.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from .base import BenchDriver, Controller
from .ideal import InstantaneousReference
from .integrator import Integrator


@dataclass(frozen=True)
class ControllerSpec:
    label: str
    """How figures and tables name it."""
    color: str
    style: str = "-"
    make: Callable[[float], Controller | BenchDriver] | None = None
    """Factory from the integrator gain (searched or given); None for trained controllers."""
    needs_gain: bool = False


CONTROLLERS: dict[str, ControllerSpec] = {
    "integrator": ControllerSpec("integrator", "tab:blue", make=Integrator, needs_gain=True),
    "ideal": ControllerSpec("no noise, no temporal error", "black", "--", make=lambda gain: InstantaneousReference()),
    "po4ao": ControllerSpec("PO4AO", "tab:red"),
}


def runnable() -> tuple[str, ...]:
    """Names ``po4ao run --controller`` accepts (the classical ones)."""
    return tuple(n for n, s in CONTROLLERS.items() if s.make is not None)


def make_controller(name: str, gain: float) -> Controller | BenchDriver:
    spec = CONTROLLERS[name]
    if spec.make is None:
        raise ValueError(f"controller {name!r} is trained, not built from a gain")
    return spec.make(gain)


def label(name: str) -> str:
    spec = CONTROLLERS.get(name)
    return spec.label if spec else name
