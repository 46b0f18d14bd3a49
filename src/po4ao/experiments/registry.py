"""One name -> controller registry for the CLI, the comparisons and the report labels.

A new classical controller is one file and one line here. A controller is built from a :class:`Setup`: the
integrator gain (searched or given) and, for the tuned ones (modal gains, EOF), the loop, the config and the seed
of the turbulence they are tuned on. ``trained`` controllers (PO4AO) are built by their training command and only
need their label.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from po4ao.control.base import Controller
from po4ao.control.ideal import InstantaneousReference
from po4ao.control.integrator import Integrator

if TYPE_CHECKING:
    from po4ao.config import Config
    from po4ao.loop import AOLoop


@dataclass
class Setup:
    """What a controller factory may use."""

    gain: float
    loop: AOLoop | None = None
    cfg: Config | None = None
    seed: int = 0
    progress: bool = False
    tuning: dict[str, Any] = field(default_factory=dict)
    """Filled by tuned factories: what they chose and the scores behind it (for the summary)."""
    record: Any = None
    """An integrator POL record (:func:`~po4ao.tuning.record_pol`) tuned factories may share."""


def _tuned(kind: str) -> Callable[[Setup], Controller]:
    def make(setup: Setup) -> Controller:
        from po4ao import tuning

        if setup.loop is None or setup.cfg is None:
            raise ValueError(f"controller {kind!r} is tuned on a loop: give the loop and the config")
        cfg = setup.cfg
        if kind == "eof":
            ctrl, info = tuning.tune_eof(setup.loop, setup.gain, cfg.eof, seed=setup.seed,
                                         record_frames=tuning.warmup_frames(cfg),
                                         trial_frames=cfg.eval.gain_search_frames, pol=setup.record,
                                         supervisor=cfg.supervisor, progress=setup.progress)
        else:
            ctrl, info = tuning.tune_modal_integrator(setup.loop, cfg, setup.seed, setup.gain, setup.record,
                                                      setup.progress)
        setup.tuning.update(info)
        return ctrl

    return make


@dataclass(frozen=True)
class ControllerSpec:
    label: str
    """How figures and tables name it."""
    color: str
    style: str = "-"
    make: Callable[[Setup], Controller] | None = None
    """Factory; None for trained controllers."""
    needs_gain: bool = False
    """Built on the searched integrator gain."""


CONTROLLERS: dict[str, ControllerSpec] = {
    "integrator": ControllerSpec("integrator", "tab:blue", make=lambda s: Integrator(s.gain), needs_gain=True),
    "modal-integrator": ControllerSpec("modal integrator", "tab:green", make=_tuned("modal-integrator"),
                                       needs_gain=True),
    "eof": ControllerSpec("EOF predictor", "tab:purple", make=_tuned("eof"), needs_gain=True),
    "ideal": ControllerSpec("no noise, no temporal error", "black", "--", make=lambda s: InstantaneousReference()),
    "po4ao": ControllerSpec("PO4AO", "tab:red"),
}

DEFAULT_COMPARISON = ("integrator", "modal-integrator", "eof", "po4ao", "reference")
"""What ``po4ao compare`` runs unless told."""

ALIASES = {"reference": "ideal"}
"""Other names the commands accept."""


def canonical(name: str) -> str:
    return ALIASES.get(name, name)


def runnable() -> tuple[str, ...]:
    """Names ``po4ao run --controller`` accepts (the classical ones)."""
    return tuple(n for n, s in CONTROLLERS.items() if s.make is not None)


def make_controller(name: str, gain: float, loop: AOLoop | None = None, cfg: Config | None = None, seed: int = 0,
                    progress: bool = False) -> Controller:
    return build(name, Setup(gain, loop, cfg, seed, progress))


def build(name: str, setup: Setup) -> Controller:
    spec = CONTROLLERS[canonical(name)]
    if spec.make is None:
        raise ValueError(f"controller {name!r} is trained, not built from a gain")
    return spec.make(setup)


def label(name: str) -> str:
    spec = CONTROLLERS.get(canonical(name))
    return spec.label if spec else name
