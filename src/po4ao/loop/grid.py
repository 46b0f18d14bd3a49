"""``ActuatorGrid``: the mapping between an RTC's actuator vector and the policy's 2-D image.

A real-time computer holds a mirror command as a vector of its valid actuators, in its own order. PO4AO's
networks are convolutional: they see the same command as an image on a rectangular grid, zero where there is
no actuator. One object does that mapping, both ways, for single vectors and for batches.
"""

from __future__ import annotations

import numpy as np

from po4ao.loop.errors import GridError

MAX_GRID = 1024
"""The largest grid side (cells) a mapping may have: an ELT mirror is 121 across."""


class ActuatorGrid:
    """Valid actuators of a mirror placed on a rectangular grid.

    Parameters
    ----------
    mask
        (ny, nx) boolean image, True at the cells that hold a valid actuator.
    index
        (n_act,) flat cell index (row-major into ``mask``) of each element of the RTC's actuator vector, in the
        RTC's order. Default: the mask's True cells in row-major order (y first, then x), the convention of most
        RTCs and of :meth:`from_mask`.

    Vectors are ``(..., n_act)``, images ``(..., ny, nx)``; images are zero off the valid actuators.
    """

    def __init__(self, mask: np.ndarray, index: np.ndarray | None = None) -> None:
        m = np.asarray(mask)
        if m.ndim != 2 or m.dtype.kind not in "biu":
            raise GridError(f"mask: must be a 2-D boolean image, got {m.dtype} of shape {m.shape}")
        if not (1 <= m.shape[0] <= MAX_GRID and 1 <= m.shape[1] <= MAX_GRID):
            raise GridError(f"mask: each side must be 1 to {MAX_GRID} cells, got {m.shape}")
        m = m.astype(bool)
        if not m.any():
            raise GridError("mask: holds no valid actuator")
        if index is None:
            idx = np.flatnonzero(m)
        else:
            idx = np.asarray(index)
            if idx.ndim != 1 or idx.dtype.kind not in "iu":
                raise GridError(f"index: must be a 1-D integer array, got {idx.dtype} of shape {idx.shape}")
            if idx.size != int(m.sum()) or not np.array_equal(np.sort(idx), np.flatnonzero(m)):
                raise GridError(f"index: must list each of the mask's {int(m.sum())} valid cells once, "
                                f"got {idx.size} entries")
        self._mask = m
        self._mask.setflags(write=False)
        self._index = idx.astype(np.int64)
        self._index.setflags(write=False)

    # -- construction -----------------------------------------------------------------------------------
    @classmethod
    def from_mask(cls, mask: np.ndarray) -> ActuatorGrid:
        """The valid cells of ``mask``, the actuator vector in row-major order."""
        return cls(mask)

    @classmethod
    def from_positions(cls, positions: np.ndarray, pitch: float | None = None) -> ActuatorGrid:
        """The nearest rectangular grid of actuators at ``positions`` ((n_act, 2) x, y in any length unit).

        Each axis is read on its own: the distinct coordinates along it (within a quarter of the pitch) are its
        grid lines when they are evenly spaced, so a square grid maps one to one, and a hexagonal one (rows
        offset by half a pitch) maps onto a grid of half the pitch in x, every other cell filled. Otherwise the
        coordinates are rounded to multiples of ``pitch``. ``pitch`` defaults to the median distance between
        nearest neighbours. Two actuators in one cell are refused (give a smaller ``pitch``).
        """
        pos = np.asarray(positions, dtype=np.float64)
        if pos.ndim != 2 or pos.shape[1] != 2 or pos.shape[0] < 1:
            raise GridError(f"positions: must be an (n_act, 2) array of x, y, got shape {pos.shape}")
        if not np.all(np.isfinite(pos)):
            raise GridError("positions: hold NaN or infinite values")
        if pitch is None:
            pitch = _nearest_neighbour_pitch(pos)
        if not (np.isfinite(pitch) and pitch > 0):
            raise GridError(f"pitch: must be a finite length > 0, got {pitch}")
        cells = np.stack([_axis_indices(pos[:, 1], pitch), _axis_indices(pos[:, 0], pitch)], axis=1)
        shape = tuple(int(s) for s in cells.max(axis=0) + 1)
        if max(shape) > MAX_GRID:
            raise GridError(f"positions: the grid at pitch {pitch:g} would be {shape[0]}x{shape[1]} cells "
                            f"(at most {MAX_GRID} a side); check the pitch and the units")
        flat = cells[:, 0] * shape[1] + cells[:, 1]
        uniq, counts = np.unique(flat, return_counts=True)
        if (counts > 1).any():
            a, b = np.flatnonzero(flat == uniq[counts > 1][0])[:2]
            raise GridError(f"positions: actuators {a} and {b} fall into the same grid cell at pitch {pitch:g}; "
                            "give a smaller pitch")
        mask = np.zeros(shape, dtype=bool)
        mask.reshape(-1)[flat] = True
        return cls(mask, flat)

    # -- facts --------------------------------------------------------------------------------------------
    @property
    def mask(self) -> np.ndarray:
        """(ny, nx) read-only boolean image of the valid actuators."""
        return self._mask

    @property
    def index(self) -> np.ndarray:
        """(n_act,) read-only flat cell index of each vector element (row-major into :attr:`mask`)."""
        return self._index

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self._mask.shape[0]), int(self._mask.shape[1]))

    @property
    def n_active(self) -> int:
        return int(self._index.size)

    # -- the mapping --------------------------------------------------------------------------------------
    def to_image(self, vector: np.ndarray, dtype: type = np.float32) -> np.ndarray:
        """``(..., n_act)`` actuator values -> ``(..., ny, nx)`` image, zero off the valid actuators."""
        v = np.asarray(vector)
        if v.shape[-1:] != (self.n_active,):
            raise ValueError(f"vector: last axis must hold the {self.n_active} actuators, got shape {v.shape}")
        lead = v.shape[:-1]
        img: np.ndarray = np.zeros((*lead, self._mask.size), dtype=dtype)
        img[..., self._index] = v
        return img.reshape(*lead, *self.shape)

    def to_vector(self, image: np.ndarray) -> np.ndarray:
        """``(..., ny, nx)`` image -> ``(..., n_act)`` values at the valid actuators (in the RTC's order)."""
        img = np.asarray(image)
        if img.shape[-2:] != self.shape:
            raise ValueError(f"image: last two axes must be the grid {self.shape}, got shape {img.shape}")
        return img.reshape(*img.shape[:-2], self._mask.size)[..., self._index]

    def __eq__(self, other: object) -> bool:
        return (isinstance(other, ActuatorGrid) and np.array_equal(self._mask, other._mask)
                and np.array_equal(self._index, other._index))

    def __hash__(self) -> int:
        return hash((self.shape, self._index.tobytes()))

    def __repr__(self) -> str:
        return f"ActuatorGrid({self.n_active} actuators on {self.shape[0]}x{self.shape[1]})"


class Gather:
    """:meth:`ActuatorGrid.to_vector` and :meth:`~ActuatorGrid.to_image` of single frames into arrays the caller
    keeps, allocating nothing (what a real-time frame needs; the grid's own methods return new arrays).

    It gathers and scatters with a writable ``intp`` copy of the grid's index (``np.take`` and ``np.put`` copy a
    read-only one, as the grid's is, at every call) and in ``np.take``'s ``wrap`` mode (its default ``raise`` mode
    buffers the output; the indices are valid, so the two agree). An image of another dtype than the vector it is
    gathered into is gathered at its own precision into a scratch vector kept for that dtype, then cast: the same
    numbers as ``to_vector`` and a cast."""

    def __init__(self, grid: ActuatorGrid) -> None:
        self.grid = grid
        self._index = np.array(grid.index, dtype=np.intp)
        self._scratch: dict[np.dtype, np.ndarray] = {}

    def vector(self, image: np.ndarray, out: np.ndarray) -> np.ndarray:
        """``image`` (``grid.shape``)'s values at the actuators, into ``out`` (``(n_act,)``, any float dtype)."""
        image = np.asarray(image)
        if image.shape != self.grid.shape:  # (to_vector says what is wrong; a wrapped gather would not)
            np.copyto(out, self.grid.to_vector(image), casting="unsafe")
            return out
        flat = image.reshape(-1)
        if flat.dtype == out.dtype:
            return np.take(flat, self._index, out=out, mode="wrap")
        scratch = self._scratch.get(flat.dtype)
        if scratch is None:
            scratch = self._scratch[flat.dtype] = np.zeros(self.grid.n_active, flat.dtype)
        np.take(flat, self._index, out=scratch, mode="wrap")
        np.copyto(out, scratch, casting="unsafe")
        return out

    def image(self, vector: np.ndarray, out: np.ndarray) -> np.ndarray:
        """``vector`` (``(n_act,)``) into the image ``out`` (``grid.shape``) at the actuators; its other cells are
        left as they are (zero, for an image only this writes into)."""
        np.put(out, self._index, vector)
        return out


def _nearest_neighbour_pitch(pos: np.ndarray) -> float:
    if pos.shape[0] < 2:
        return 1.0
    from scipy.spatial import cKDTree

    d, _ = cKDTree(pos).query(pos, k=2)
    return float(np.median(d[:, 1]))


def _axis_indices(coord: np.ndarray, pitch: float) -> np.ndarray:
    """Grid index along one axis: the evenly spaced grid lines of the coordinates if they have them (within a
    quarter pitch), else the coordinates rounded to multiples of ``pitch``."""
    tol = 0.25 * pitch
    order = np.sort(coord)
    starts = np.concatenate([[True], np.diff(order) > tol])
    levels = np.array([grp.mean() for grp in np.split(order, np.flatnonzero(starts)[1:])])
    lo = float(coord.min())
    if levels.size > 1:
        step = float(np.min(np.diff(levels)))
        steps = (levels - levels[0]) / step
        if step > tol and np.all(np.abs(steps - np.round(steps)) * step <= tol):
            return np.round((coord - levels[0]) / step).astype(np.int64)
    return np.round((coord - lo) / pitch).astype(np.int64)
