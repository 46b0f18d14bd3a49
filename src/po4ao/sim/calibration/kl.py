"""Karhunen-Loeve modes of the DM by double diagonalisation (Gendron 1994).

1. Diagonalise the geometric covariance ``G = F^T W F`` of the influence functions ``F`` over the pupil
   (``W`` the normalised pupil weights): this gives a pupil-orthonormal basis of mirror shapes.
2. In that basis, diagonalise the von Karman covariance of the turbulence sampled at the actuator
   positions, with piston projected out; sort by decreasing variance.

The returned modes are actuator-command vectors (columns) that are orthonormal over the pupil:
``K^T G K = I``, so a coefficient of 1 m is 1 m RMS of optical path over the pupil.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.spatial.distance import cdist

from po4ao.sim.optics import von_karman_phase_covariance


class KLBasis(NamedTuple):
    modes: np.ndarray
    """(n_act, n_modes) command vectors, pupil-orthonormal, piston excluded, by decreasing variance."""
    variances: np.ndarray
    """Turbulence variance of each mode (rad^2 at the wavelength of r0, up to the sampling approximation)."""


def kl_basis(gram: np.ndarray, piston_command: np.ndarray, positions: np.ndarray, r0: float, L0: float,
             rel_cut: float = 1e-6) -> KLBasis:
    """Double diagonalisation.

    Parameters
    ----------
    gram : (n_act, n_act) pupil inner products of the influence functions, ``F^T W F``.
    piston_command : (n_act,) command whose mirror shape best fits a uniform piston.
    positions : (n_act, 2) actuator positions (m).
    r0, L0 : Fried parameter and outer scale (m) of the turbulence statistics.
    """
    s, u = np.linalg.eigh(gram)
    keep = s > rel_cut * s.max()
    s, u = s[keep], u[:, keep]
    sq = np.sqrt(s)
    cov_act = von_karman_phase_covariance(cdist(positions, positions), r0, L0)
    cov_c = (sq[:, None] * (u.T @ cov_act @ u)) * sq[None, :]
    p = sq * (u.T @ piston_command)
    p = p / np.linalg.norm(p)
    proj = np.eye(p.size) - np.outer(p, p)
    cov_c = proj @ cov_c @ proj
    lam, v = np.linalg.eigh(cov_c)
    # drop the eigenvector that is piston (eigenvalue ~0 after projection, largest overlap with p)
    piston_idx = int(np.argmax(np.abs(v.T @ p)))
    order = [i for i in np.argsort(lam)[::-1] if i != piston_idx]
    v, lam = v[:, order], lam[order]
    modes = (u / sq[None, :]) @ v
    return KLBasis(modes=modes, variances=np.maximum(lam, 0.0))
