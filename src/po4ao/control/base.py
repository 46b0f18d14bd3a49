"""The controller interfaces shared by the integrator, the reference, PO4AO and the supervisor: an increment law on the actuator grid's image,
stepped by :class:`po4ao.control.controllers.LoopController`."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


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
