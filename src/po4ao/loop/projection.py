"""``ProjectionFactors``: the projection of a command onto the controlled modes as two thin factors.

PO4AO's policy output is projected onto the controlled modes (the paper's ``B^+ B``). On an ELT mirror the dense
``n_act x n_act`` matrix would cost tens of millions of multiply-adds a frame; two thin factors cost
``2 n_act n_c``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class ProjectionFactors(NamedTuple):
    """``P x = (x @ left) @ right`` (``complement`` False) or ``x - (x @ left) @ right`` (True), x a row vector
    (or a batch of rows) of actuator values."""

    left: np.ndarray
    right: np.ndarray
    complement: bool

    def apply(self, x: np.ndarray) -> np.ndarray:
        y = (x @ self.left) @ self.right
        return x - y if self.complement else y

    @classmethod
    def from_basis(cls, modal_basis: np.ndarray, n_controlled: int, inner_product: np.ndarray | None = None,
                   piston: np.ndarray | None = None) -> ProjectionFactors:
        """The projection onto the span of the first ``n_controlled`` columns of ``modal_basis`` (an M2C:
        (n_act, n_modes) command per unit modal coefficient), orthogonal in ``inner_product`` ((n_act, n_act),
        e.g. the influence functions' pupil Gram matrix; None: the Euclidean product of actuator values).

        ``P = K_c (K_c^T W K_c)^-1 K_c^T W``, applied to rows as ``x @ (W K_c (K_c^T W K_c)^-1) @ K_c^T``. When
        the basis with ``piston`` (the one shape it leaves out, if any) spans every command, its filtered modes are
        orthogonal to the controlled ones in ``W`` (as KL modes are) and fewer modes are filtered than kept, the
        equal and cheaper ``I - P_rest`` is used instead, ``P_rest`` projecting on the filtered modes and piston.
        """
        k = np.asarray(modal_basis, dtype=np.float64)
        n_act, n_modes = k.shape
        if not 1 <= n_controlled <= n_modes:
            raise ValueError(f"n_controlled: must be in [1, {n_modes}], got {n_controlled}")
        rest = k[:, n_controlled:]
        if piston is not None:
            rest = np.concatenate([rest, np.asarray(piston, dtype=np.float64).reshape(-1, 1)], axis=1)
        complete = n_modes + (piston is not None) == n_act
        if complete and rest.shape[1] == 0:  # every mode controlled: the projection is the identity
            return cls(np.zeros((n_act, 0), np.float32), np.zeros((0, n_act), np.float32), True)
        if complete and rest.shape[1] < n_controlled and _orthogonal(k[:, :n_controlled], rest, inner_product):
            return cls(*_factors(rest, inner_product), True)
        return cls(*_factors(k[:, :n_controlled], inner_product), False)


def _orthogonal(a: np.ndarray, b: np.ndarray, w: np.ndarray | None, samples: int = 24) -> bool:
    """Whether the columns of ``a`` and ``b`` are orthogonal in ``w``, checked on up to ``samples`` columns of each
    (fixed draws: a basis built non-orthogonal fails on almost any pair)."""
    rng = np.random.default_rng(0)
    ia = rng.choice(a.shape[1], min(samples, a.shape[1]), replace=False)
    ib = rng.choice(b.shape[1], min(samples, b.shape[1]), replace=False)
    sa, sb = a[:, ia], b[:, ib]
    wb = sb if w is None else w @ sb
    cross = sa.T @ wb
    na = np.sqrt(np.abs(np.sum(sa * (sa if w is None else w @ sa), axis=0)))
    nb = np.sqrt(np.abs(np.sum(sb * wb, axis=0)))
    return bool(np.max(np.abs(cross) / np.outer(na, nb)) < 1e-6)


def _factors(k: np.ndarray, w: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """``(W K (K^T W K)^-1, K^T)`` in float32, ``K`` (n_act, n) of full column rank in ``W``."""
    from scipy.linalg import LinAlgError, cho_factor, cho_solve

    wk = k if w is None else np.asarray(w, dtype=np.float64) @ k
    gram = k.T @ wk
    try:
        factor = cho_factor(gram)
    except LinAlgError:
        raise ValueError("modal_basis: the modes are not linearly independent in the inner product "
                         "(their Gram matrix is not positive definite)") from None
    left = cho_solve(factor, wk.T).T
    return left.astype(np.float32), k.T.astype(np.float32)
