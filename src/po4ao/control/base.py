"""The controller interface shared by the integrator, the reference and PO4AO."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Controller(Protocol):
    """Maps the observation ``o_t`` (actuator-grid image, nm) to the differential command ``a_t`` (nm)."""

    name: str

    def reset(self) -> None:
        """Forget any internal state (history) before a new run."""

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Action for the observation of the current frame."""
