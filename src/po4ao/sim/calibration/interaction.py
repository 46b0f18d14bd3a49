"""Push-pull interaction matrices and reconstructors (paper section 4.2)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from tqdm import tqdm


def push_pull(signal: Callable[[np.ndarray], np.ndarray], commands: np.ndarray, amplitude: float,
              progress: bool = False, desc: str = "interaction matrix") -> np.ndarray:
    """Interaction matrix by push-pull.

    Parameters
    ----------
    signal : maps a command vector (m) to a noiseless sensor signal.
    commands : (n_act, n_modes) unit command patterns (columns).
    amplitude : poke amplitude (m) applied to each unit pattern, inside the sensor's linear range.

    Returns
    -------
    (n_signals, n_modes) matrix of signal per metre of pattern amplitude.
    """
    cols = []
    it = range(commands.shape[1])
    for i in tqdm(it, desc=desc, disable=not progress, leave=False):
        c = commands[:, i] * amplitude
        cols.append((signal(c) - signal(-c)) / (2 * amplitude))
    return np.stack(cols, axis=1).astype(np.float64)


def modal_reconstructor(interaction_modal: np.ndarray, modes: np.ndarray, n_controlled: int) -> np.ndarray:
    """``C = (D P_m)^+`` written in the KL basis: ``K_c (D K_c)^+``, shape (n_act, n_signals), float32."""
    dk = interaction_modal[:, :n_controlled]
    return (modes[:, :n_controlled] @ np.linalg.pinv(dk)).astype(np.float32)


def tikhonov_reconstructor(interaction_zonal: np.ndarray, alpha: float) -> np.ndarray:
    """``C = (D^T D + alpha' I)^-1 D^T`` with ``alpha' = alpha * max eig(D^T D)``, float32."""
    dtd = interaction_zonal.T @ interaction_zonal
    reg = alpha * float(np.linalg.eigvalsh(dtd).max())
    return np.linalg.solve(dtd + reg * np.eye(dtd.shape[0]), interaction_zonal.T).astype(np.float32)
