"""Deformable mirror: Gaussian influence functions on a square grid, with misregistration.

Commands are optical path (m) contributed by the mirror to the reflected wavefront
(twice the surface); the mirror *subtracts* it: ``residual = turbulence - dm_opd``.
"""

from __future__ import annotations

from dataclasses import replace

import hcipy
import numpy as np
import scipy.sparse as sp

from po4ao.config import DMConfig, DriftConfig, MisregistrationConfig
from po4ao.sim.optics.pupil import Pupil


def actuator_grid_positions(n: int, pitch: float) -> np.ndarray:
    """Nominal (x, y) positions (m) of an ``n x n`` grid centred on the pupil, row-major (y, then x)."""
    c = (np.arange(n) - (n - 1) / 2) * pitch
    yy, xx = np.meshgrid(c, c, indexing="ij")
    return np.stack([xx.ravel(), yy.ravel()], axis=1)


def misregister(pos: np.ndarray, pitch: float, mis: MisregistrationConfig) -> np.ndarray:
    """Apply magnification, rotation then shift (in pitches) to actuator positions."""
    th = np.deg2rad(mis.rotation_deg)
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    out = (pos * mis.magnification) @ rot.T
    return out + pitch * np.array([mis.shift_x_pitch, mis.shift_y_pitch])


def gaussian_influence_matrix(grid: hcipy.CartesianGrid, positions: np.ndarray, pitch: float,
                              coupling: float, cutoff_pitch: float = 3.0) -> sp.csc_matrix:
    """Sparse (n_pixels x n_actuators) matrix of Gaussian influence functions, peak 1.

    The influence of an actuator at its neighbour's position (one pitch away) equals ``coupling``.
    """
    x, y = np.asarray(grid.x), np.asarray(grid.y)
    a = np.log(coupling) / pitch**2
    rows, cols, vals = [], [], []
    for j, (px, py) in enumerate(positions):
        r2 = (x - px) ** 2 + (y - py) ** 2
        idx = np.nonzero(r2 < (cutoff_pitch * pitch) ** 2)[0]
        rows.append(idx)
        cols.append(np.full(idx.size, j))
        vals.append(np.exp(a * r2[idx]))
    return sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(grid.size, len(positions)))


def active_actuators(cfg: DMConfig, pupil: Pupil) -> np.ndarray:
    """Boolean mask (n*n) of actuators with at least ``cfg.active_threshold`` of their energy in the pupil.

    The energy of a whole Gaussian influence function is known in closed form, so
    functions hanging over the edge of the simulation grid are handled correctly.
    """
    pos = actuator_grid_positions(cfg.actuators_across, cfg.pitch_m)
    inf = gaussian_influence_matrix(pupil.grid, pos, cfg.pitch_m, cfg.coupling, cutoff_pitch=4.0)
    pixel_area = float(np.prod(pupil.grid.delta))
    a = np.asarray(pupil.aperture, dtype=float)
    inside = np.asarray(inf.multiply(inf).T @ a).ravel() * pixel_area
    total = np.pi * cfg.pitch_m**2 / (-2 * np.log(cfg.coupling))
    return inside / total >= cfg.active_threshold


class DeformableMirror:
    """The mirror in one registration; ``opd(command)`` gives its optical path on the pupil grid (m)."""

    def __init__(self, cfg: DMConfig, pupil: Pupil, active: np.ndarray, mis: MisregistrationConfig) -> None:
        self.cfg = cfg
        self.pupil = pupil
        self.active = active
        pos = misregister(actuator_grid_positions(cfg.actuators_across, cfg.pitch_m), cfg.pitch_m, mis)[active]
        self.influence = gaussian_influence_matrix(pupil.grid, pos, cfg.pitch_m, cfg.coupling)
        # hcipy's mirror holds surface heights; it reflects, so the path is twice the surface.
        self._dm = hcipy.DeformableMirror(hcipy.ModeBasis(self.influence, pupil.grid))
        self._influence_csr = self.influence.tocsr()

    @property
    def n_actuators(self) -> int:
        return int(self.active.sum())

    def opd(self, command: np.ndarray) -> np.ndarray:
        """Optical path (m) on the pupil grid for a command vector over the active actuators (m)."""
        self._dm.actuators = 0.5 * np.asarray(command, dtype=float)
        return np.asarray(self._dm.opd)

    def fit(self) -> LeastSquaresFit:
        return LeastSquaresFit(self._influence_csr, self.pupil.aperture)


class DriftingMirror:
    """The operating mirror whose registration drifts (``drift``): at time ``t`` its actuators sit where
    ``misregister`` puts them for ``start`` plus the drift's rates times ``t``, moved every ``drift.update_frames``
    frames (held in between). ``opd`` is its influence functions times the command, as :class:`DeformableMirror`'s;
    ``fit`` projects onto the mirror at the run's start (what a report's ideal sensor and its modal split read)."""

    def __init__(self, cfg: DMConfig, pupil: Pupil, active: np.ndarray, start: MisregistrationConfig,
                 drift: DriftConfig, rate_hz: float) -> None:
        self.cfg, self.pupil, self.active, self.start, self.drift = cfg, pupil, active, start, drift
        self.rate_hz = float(rate_hz)
        self._nominal = actuator_grid_positions(cfg.actuators_across, cfg.pitch_m)
        self._start = DeformableMirror(cfg, pupil, active, start)
        self.reset()

    @property
    def n_actuators(self) -> int:
        return int(self.active.sum())

    def misregistration_at(self, t: float) -> MisregistrationConfig:
        """The registration at ``t`` seconds from the run's start."""
        d, s = self.drift, self.start
        return replace(s, shift_x_pitch=s.shift_x_pitch + d.shift_x_pitch_per_s * t,
                       shift_y_pitch=s.shift_y_pitch + d.shift_y_pitch_per_s * t,
                       rotation_deg=s.rotation_deg + d.rotation_deg_per_s * t)

    def _move_to(self, frame: int) -> None:
        self.frame = frame
        mis = self.misregistration_at(frame / self.rate_hz)
        pos = misregister(self._nominal, self.cfg.pitch_m, mis)[self.active]
        self.influence = gaussian_influence_matrix(self.pupil.grid, pos, self.cfg.pitch_m, self.cfg.coupling).tocsr()

    def reset(self) -> None:
        """A new run: back at the start's registration."""
        self._move_to(0)

    def evolve_until(self, t: float) -> None:
        """The registration of the last update at or before time ``t`` (s)."""
        frame = round(t * self.rate_hz)
        frame -= frame % self.drift.update_frames
        if frame != self.frame:
            self._move_to(frame)

    def opd(self, command: np.ndarray) -> np.ndarray:
        """Optical path (m) on the pupil grid for a command over the active actuators (m): ``influence @ command``
        (twice the surface, which holds half the command)."""
        return np.asarray(self.influence @ np.asarray(command, dtype=float))

    def fit(self) -> LeastSquaresFit:
        return self._start.fit()


class LeastSquaresFit:
    """Least-squares projection of a pupil optical path onto the influence functions (the ideal sensor)."""

    def __init__(self, influence: sp.csr_matrix, aperture: np.ndarray) -> None:
        w = sp.diags(np.asarray(aperture, dtype=float))
        self._weighted_t = (influence.T @ w).tocsr().astype(np.float64)
        gram = (self._weighted_t @ influence).toarray()
        gram += 1e-9 * np.trace(gram) / gram.shape[0] * np.eye(gram.shape[0])
        self.gram = gram
        self._gram_inv = np.linalg.inv(gram).astype(np.float32)

    def __call__(self, opd: np.ndarray) -> np.ndarray:
        """Command (m) whose mirror shape best fits ``opd`` over the pupil."""
        rhs = (self._weighted_t @ np.asarray(opd)).astype(np.float32)
        return self._gram_inv @ rhs
