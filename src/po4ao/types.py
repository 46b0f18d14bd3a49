"""Small typed objects shared across stages (no heavy imports here)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class ProjectionFactors(NamedTuple):
    """``P x = (x @ left) @ right`` (``complement`` False) or ``x - (x @ left) @ right`` (True), x a row vector."""

    left: np.ndarray
    right: np.ndarray
    complement: bool

    def apply(self, x: np.ndarray) -> np.ndarray:
        y = (x @ self.left) @ self.right
        return x - y if self.complement else y
