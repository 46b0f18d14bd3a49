"""The controller interfaces shared by the integrator, the reference, PO4AO and the supervisor."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:  # the environment is only named in a signature
    from ..env import LoopEnv


@runtime_checkable
class Controller(Protocol):
    """Maps the observation ``o_t`` (actuator-grid image, command units) to the differential command ``a_t``.

    A controller that asks the loop for its sensor's recapture mode has a ``modulation_request`` attribute (the
    supervisor); whoever steps the loop passes it on."""

    name: str

    def reset(self) -> None:
        """Forget any internal state (history) before a new run."""

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Action for the observation of the current frame."""

    def observe(self, obs: np.ndarray, action: np.ndarray) -> None:
        """A frame another controller drove (``o_t`` and the ``a_t`` applied): controllers with a history
        keep it up to date, so they can take over at any frame; the others ignore it."""


@runtime_checkable
class BenchDriver(Protocol):
    """A reference that needs the simulator's truth and drives the bench itself (no real system could run
    it): the runner calls :meth:`drive` instead of ``act`` + ``env.step``."""

    name: str

    def reset(self) -> None: ...

    def observe(self, obs: np.ndarray, action: np.ndarray) -> None:
        """As :meth:`Controller.observe` (a reference without history ignores it)."""

    def drive(self, env: LoopEnv) -> tuple[np.ndarray, float, dict[str, Any]]:
        """Advance the bench one frame; return (observation, reward, info) as ``env.step`` does."""
