"""The 'no noise, no temporal error' reference of the paper (section 6.1)."""

from __future__ import annotations

import numpy as np


class InstantaneousReference:
    """Marker controller: the runner corrects each frame instantaneously with the noiseless sensor
    (:meth:`po4ao.env.AOEnv.step_instantaneous`). It needs the bench's truth, so it has no ``act``
    that a real system could run; ``instantaneous = True`` tells the runner to use that path."""

    instantaneous = True

    def __init__(self) -> None:
        self.name = "ideal"

    def reset(self) -> None:
        pass

    def act(self, obs: np.ndarray) -> np.ndarray:  # pragma: no cover - never called by the runner
        raise RuntimeError("the instantaneous reference is run through AOEnv.step_instantaneous")
