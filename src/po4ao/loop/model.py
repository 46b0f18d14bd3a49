"""``LoopModel``: what a controller knows of an AO loop, as a real-time computer knows it.

The actuator layout, the reconstructor, the modal basis and which modes are controlled, the delay, the leak, the
stroke and the frame rate: the calibration and the timing of the loop, and nothing of its turbulence. Built from
numpy arrays or read from a FITS or npz file; every field is checked when the model is made, and a bad one is
refused in one line that names it.

Conventions
-----------
* A *command* is a vector of the valid actuators (in the RTC's order, :class:`~po4ao.loop.grid.ActuatorGrid`), in
  the loop's command unit (:attr:`LoopModel.unit`: nm of optical path for our simulated bench; metres, microns or
  volts elsewhere). The controllers send absolute commands.
* The *observation* ``o_t = R s_t`` (``R`` the reconstructor, ``s_t`` the sensor signals of frame t) is the command
  *increment that corrects* the residual at unit gain: the integrator sends ``v_t = leak v_{t-1} + g o_t``. A
  reconstructor of the other sign is passed negated.
* The modal basis (M2C) holds one command per column (per unit modal coefficient), most significant first; the
  first ``n_controlled`` are the controlled modes, onto which PO4AO projects its actions. Mode coefficients are
  read with the dual basis in ``inner_product`` (Euclidean if None).
* Delay: the command computed from the measurement of frame t first acts on the mirror in frame
  ``t + delay_frames`` (2 for the paper's loops: one frame of sensor integration and read-out, one of computation
  and mirror settling).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from po4ao.loop.errors import GridError, LoopModelError
from po4ao.loop.files import read_model, write_model
from po4ao.loop.grid import ActuatorGrid
from po4ao.loop.projection import ProjectionFactors

MAX_DELAY = 100
"""Version of the on-disk layout written by :meth:`LoopModel.save`."""


def _matrix(value: Any, name: str, rows: int | None = None, cols: int | None = None) -> np.ndarray:
    try:
        a = np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise LoopModelError(f"{name}: not an array ({exc})") from None
    if a.ndim != 2 or a.dtype.kind not in "fiu":
        raise LoopModelError(f"{name}: must be a 2-D real array, got {a.dtype} of shape {a.shape}")
    if (rows is not None and a.shape[0] != rows) or (cols is not None and a.shape[1] != cols):
        want = f"({rows if rows is not None else 'any'}, {cols if cols is not None else 'any'})"
        raise LoopModelError(f"{name}: expected shape {want}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise LoopModelError(f"{name}: holds NaN or infinite values")
    return a


def _number(value: Any, name: str, low: float, high: float, integer: bool = False,
            low_open: bool = False) -> Any:
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    if ok and integer:
        ok = float(value) == int(value)
    if not ok:
        raise LoopModelError(f"{name}: must be {'an integer' if integer else 'a number'}, got {str(value)[:40]!r}")
    v = int(value) if integer else float(value)
    if math.isnan(v) or v > high or v < low or (low_open and v == low):
        bracket = "(" if low_open else "["
        raise LoopModelError(f"{name}: must be in {bracket}{low:g}, {high:g}], got {v:g}")
    return v


SPARSE_FROM = 256
"""Above this many actuators a metric that is mostly zeros is applied as a sparse matrix."""


def power_operator(w: np.ndarray) -> Any:
    """A metric ``W`` (n_act, n_act) as the cheapest operator to apply: a scipy CSR matrix where it is large and
    sparse (the Gram matrix of local influence functions has about a hundred non-zeros a row: the ELT's costs 1e6
    products instead of 1e8), else the dense array. The one rule for every residual power of the package: the
    tuners' and the supervisor's (:meth:`LoopModel.power`) and PO4AO's objective (its trainer)."""
    if w.shape[0] > SPARSE_FROM:
        import scipy.sparse as sp

        cut = np.abs(w) > 1e-12 * float(np.abs(w).max())
        if cut.mean() < 0.2:
            return sp.csr_matrix(np.where(cut, w, 0.0))
    return w


@dataclass(frozen=True, eq=False)
class LoopModel:
    """The calibration and timing of one AO loop (see the module's conventions for signs and units)."""

    grid: ActuatorGrid
    """Where each actuator of the command vector sits on the policy's image."""
    reconstructor: np.ndarray
    """(n_act, n_signals): sensor signals -> the command increment that corrects the residual (float32)."""
    modal_basis: np.ndarray
    """(n_act, n_modes) M2C: one command per unit modal coefficient, most significant mode first."""
    n_controlled: int
    """How many leading modes of ``modal_basis`` the loop controls (PO4AO's projection, the modal views)."""
    delay_frames: int = 2
    """Frames from a measurement to the first frame its command acts on (>= 1)."""
    leak: float = 1.0
    """The integrator's leak: ``v_t = leak v_{t-1} + a_t`` (1: none)."""
    stroke: float = math.inf
    """Largest command magnitude of one actuator (command units); commands are clipped to +-stroke."""
    frame_rate_hz: float = 1000.0
    unit: str = "nm"
    """The command unit (a label for reports: the numbers are the loop's own)."""
    inner_product: np.ndarray | None = None
    """(n_act, n_act) inner product of commands for the modal views, the projection and the tuners' scores (e.g.
    the influence functions' pupil Gram matrix, so that a coefficient is RMS over the pupil and ``o^T W o`` the mean
    square over the pupil of the observed residual's mirror shape); None: Euclidean. Give it where you can: the
    Euclidean power of actuator values over-weights the modes the sensor sees poorly (noise-dominated, yet a small
    optical path per unit command), and an integrator gain tuned on it comes out too low (measured on our ``small``
    bench: 0.5 and 65.9 nm against 0.9 and 53.3 nm in the pupil metric, which the true residual agrees with)."""
    piston: np.ndarray | None = None
    """(n_act,) the command of a uniform piston when the modal basis leaves exactly it out (optional: lets the
    projection use its cheaper complement form)."""
    recapture_reconstructor: np.ndarray | None = None
    """(n_act, n_signals') the reconstructor of the sensor in its recapture mode (a modulated pyramid, for a loop
    whose sensor is not modulated), for loops that can switch (:class:`~po4ao.loop.protocol.Modulation`)."""

    def __post_init__(self) -> None:
        grid = self.grid
        if not isinstance(grid, ActuatorGrid):
            try:
                grid = ActuatorGrid(grid)
            except GridError as exc:
                raise LoopModelError(f"grid: {exc}") from None
            object.__setattr__(self, "grid", grid)
        n = grid.n_active
        rec = _matrix(self.reconstructor, "reconstructor", rows=n)
        object.__setattr__(self, "reconstructor", np.ascontiguousarray(rec, dtype=np.float32))
        m2c = _matrix(self.modal_basis, "modal_basis", rows=n)
        object.__setattr__(self, "modal_basis", m2c.astype(np.float64))
        n_modes = m2c.shape[1]
        object.__setattr__(self, "n_controlled", _number(self.n_controlled, "n_controlled", 1, n_modes,
                                                         integer=True))
        object.__setattr__(self, "delay_frames", _number(self.delay_frames, "delay_frames", 1, MAX_DELAY,
                                                         integer=True))
        object.__setattr__(self, "leak", _number(self.leak, "leak", 0.0, 1.0, low_open=True))
        object.__setattr__(self, "stroke", _number(self.stroke, "stroke", 0.0, math.inf, low_open=True))
        object.__setattr__(self, "frame_rate_hz", _number(self.frame_rate_hz, "frame_rate_hz", 0.0, 1e6,
                                                          low_open=True))
        if not isinstance(self.unit, str) or not self.unit.isprintable() or not 1 <= len(self.unit) <= 16:
            raise LoopModelError(f"unit: must be a short printable label such as 'nm', got {str(self.unit)[:20]!r}")
        dead = np.flatnonzero(~np.any(m2c != 0, axis=1))
        if dead.size:
            y, x = divmod(int(grid.index[dead[0]]), grid.shape[1])
            raise LoopModelError(f"modal_basis: actuator {dead[0]} (grid cell {y}, {x}) is moved by no mode: the "
                                 f"basis does not span the mask ({dead.size} such actuators)")
        if self.inner_product is not None:
            w = _matrix(self.inner_product, "inner_product", rows=n, cols=n)
            if not np.allclose(w, w.T, rtol=1e-6, atol=1e-12 * float(np.abs(w).max() or 1)):
                raise LoopModelError("inner_product: must be symmetric")
            object.__setattr__(self, "inner_product", w.astype(np.float64))
        if self.piston is not None:
            p = np.asarray(self.piston, dtype=np.float64)
            if p.shape != (n,) or not np.all(np.isfinite(p)):
                raise LoopModelError(f"piston: must be {n} finite values, got shape {p.shape}")
            object.__setattr__(self, "piston", p)
        if self.recapture_reconstructor is not None:
            r = _matrix(self.recapture_reconstructor, "recapture_reconstructor", rows=n)
            object.__setattr__(self, "recapture_reconstructor", np.ascontiguousarray(r, dtype=np.float32))
        try:
            self.analysis  # noqa: B018 (the controlled modes must be independent: checked now, kept)
        except ValueError as exc:
            raise LoopModelError(str(exc)) from None

    # -- facts ------------------------------------------------------------------------------------------
    @property
    def n_actuators(self) -> int:
        return self.grid.n_active

    @property
    def n_signals(self) -> int:
        return int(self.reconstructor.shape[1])

    @property
    def n_modes(self) -> int:
        return int(self.modal_basis.shape[1])

    @property
    def controlled_modes(self) -> np.ndarray:
        """(n_act, n_controlled) the controlled columns of the modal basis."""
        return self.modal_basis[:, : self.n_controlled]

    @cached_property
    def analysis(self) -> np.ndarray:
        """(n_controlled, n_act) the dual of the controlled modes: ``analysis @ v`` are the coefficients of the
        W-orthogonal projection of ``v`` on them (``K^T W`` for a basis orthonormal in W)."""
        k = self.controlled_modes
        wk = k if self.inner_product is None else self.inner_product @ k
        gram = k.T @ wk
        from scipy.linalg import LinAlgError, cho_factor, cho_solve

        try:
            factor = cho_factor(gram)
        except LinAlgError:
            raise ValueError("modal_basis: the controlled modes are not linearly independent in the inner "
                             "product (their Gram matrix is not positive definite)") from None
        return cho_solve(factor, wk.T)

    @cached_property
    def projection(self) -> ProjectionFactors:
        """The projection of a command onto the controlled modes, as two thin float32 factors (the policy's)."""
        return ProjectionFactors.from_basis(self.modal_basis, self.n_controlled, self.inner_product, self.piston)

    # -- per frame ----------------------------------------------------------------------------------------
    def observe(self, signals: np.ndarray, recapture: bool = False, out: np.ndarray | None = None) -> np.ndarray:
        """The observation (command units, float32) of one frame's sensor ``signals``; ``recapture``: they come
        from the sensor's recapture mode (:attr:`recapture_reconstructor`). ``out``: a float32 array ``(n_act,)`` to
        write it into (then, for float32 signals, nothing is allocated)."""
        rec = self.reconstructor
        if recapture:
            if self.recapture_reconstructor is None:
                raise ValueError("recapture: this loop model has no recapture_reconstructor")
            rec = self.recapture_reconstructor
        s = np.asarray(signals, dtype=np.float32)
        if s.shape != (rec.shape[1],):
            raise ValueError(f"signals: expected {rec.shape[1]} values, got shape {s.shape}")
        if out is None:
            return rec @ s
        return np.matmul(rec, s, out=out)

    @cached_property
    def power_operator(self) -> Any:
        """:attr:`inner_product` as the cheapest operator to apply (:func:`power_operator`); None when Euclidean."""
        return None if self.inner_product is None else power_operator(self.inner_product)

    def power(self, observation: np.ndarray) -> np.ndarray | float:
        """The residual power of observations ((..., n_act)): ``o^T W o`` in :attr:`inner_product` (Euclidean if
        None), in the command unit squared. What the tuners score and the supervisor watches."""
        o = np.asarray(observation, dtype=np.float64)
        w = self.power_operator
        if w is None:
            return np.sum(o * o, axis=-1)
        wo = (w @ o.reshape(-1, o.shape[-1]).T).T.reshape(o.shape)
        return np.sum(wo * o, axis=-1)

    def metric(self) -> np.ndarray | None:
        """:attr:`inner_product` scaled so that its trace is ``n_act`` (a white command then has the same power in it
        as in the Euclidean product): PO4AO's objective in the model's metric. None when Euclidean."""
        w = self.inner_product
        if w is None:
            return None
        return w * (self.n_actuators / float(np.trace(w)))

    def describe(self) -> dict[str, Any]:
        """The scalars of the model (for summaries)."""
        return {"n_actuators": self.n_actuators, "grid": list(self.grid.shape), "n_signals": self.n_signals,
                "n_modes": self.n_modes, "n_controlled": self.n_controlled, "delay_frames": self.delay_frames,
                "leak": self.leak, "stroke": self.stroke, "frame_rate_hz": self.frame_rate_hz, "unit": self.unit}

    def with_changes(self, **fields: Any) -> LoopModel:
        """A copy with some fields replaced (checked again)."""
        from dataclasses import fields as dc_fields

        values = {f.name: getattr(self, f.name) for f in dc_fields(self)}
        values.update(fields)
        return LoopModel(**values)

    # -- files --------------------------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Write the model as FITS (``.fits``) or npz (anything else), atomically."""
        return write_model(self, Path(path))

    @classmethod
    def load(cls, path: str | Path) -> LoopModel:
        """Read a model written by :meth:`save` (or by hand in the same layout: see :mod:`po4ao.loop.files`)."""
        path = Path(path)
        fields = read_model(path)  # every problem of the file itself is a LoopModelError naming it
        try:
            mask = fields.pop("mask")
            index = fields.pop("index", None)
            try:
                grid = ActuatorGrid(np.asarray(mask), None if index is None else np.asarray(index))
            except GridError as exc:
                raise LoopModelError(str(exc)) from None
            return cls(grid=grid, **fields)
        except LoopModelError as exc:
            raise LoopModelError(f"{path}: {exc}") from None
        except TypeError as exc:  # a missing required field
            raise LoopModelError(f"{path}: {str(exc).split('__init__() ')[-1]}") from None
