"""The real-time step of a PO4AO policy in numpy alone: no torch, no allocation per frame, the frame split in two.

:class:`NumpyStep` runs what :class:`~po4ao.rtc.export.ExportedStep` computes (reconstruction, the policy's convolutions,
the integrator term, the KL projection, the histories), written for batch 1 on a CPU:

* every convolution is one GEMM over the whole grid: the image is kept padded and flattened, so the nine shifted
  copies a 3x3 kernel reads are nine contiguous slices (no index gather), and the bias rides in the GEMM on a row
  of ones; the last layer (one output channel) is a ``(9, C) x (C, cells)`` product read back at the actuators;
* the histories are rings: a new frame writes its own nine shifted rows, and the first layer's weights come
  pre-permuted for each position of the ring, so nothing shifts;
* the frame is split at the measurement. :meth:`NumpyStep.prepare` does everything that does not depend on the
  next signals (the first layer on the k-1 older observations and the m actions, about half the network's FLOPs
  at ``vlt`` size) and belongs in the time between sending a command and the next frame's last pixel;
  :meth:`NumpyStep.finish` is the latency: reconstruction, the newest observation's share of the first layer,
  the other layers, the projection. :meth:`NumpyStep.step` does both.

Threads: the products use numpy's BLAS; set its pool with threadpoolctl (``threadpool_limits(1)``) or
``OPENBLAS_NUM_THREADS`` before numpy is imported.

A step file (``po4ao export --format npz``) is an ``.npz`` of the network's own weights and the loop's geometry;
:meth:`NumpyStep.load` reads it without pickle and checks every array against the others.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from po4ao.infra.filecheck import read_npz
from po4ao.rtc.stepfile import (
    FORMAT,
    MAX_STEP_BYTES,
    StepFileError,
    check_laid_out,
    checked_arrays,
    layers,
    middle_layers,
)

__all__ = ["FORMAT", "NumpyStep", "StepFileError"]


class NumpyStep:
    """``increment = step(x)`` once a frame, with the last ``k`` observations and ``m`` actions held inside.

    ``x``: the ``(n_signals,)`` sensor signals, or the ``(n_actuators,)`` observation when built without a
    reconstructor. ``increment``: the action ``a_t`` on the actuator vector, in the command unit (the RTC applies
    ``v_t = clip(leak v_{t-1} + a_t, -stroke, stroke)``). Histories start at zero, as the exported steps' do.
    """

    def __init__(self, arrays: dict[str, Any], source: str = "arrays") -> None:
        """``arrays``: the fields :func:`po4ao.rtc.export.numpy_arrays` makes (the step file's); ``source`` names them
        in errors."""
        a = checked_arrays(arrays, source)
        self.k, self.m = int(a["k"]), int(a["m"])
        self.grid_shape = (int(a["grid_shape"][0]), int(a["grid_shape"][1]))
        self.index = a["index"].astype(np.int64)
        self.n_actuators = int(self.index.size)
        self._set_reconstructor(a.get("reconstructor"))
        self.scale, self.base_gain = float(a["scale"]), float(a["base_gain"])
        self.slope, self.complement = float(a["leaky_slope"]), bool(a["complement"])
        self._arrays: dict[str, np.ndarray] | None = a
        self._build(a)
        self.reset()

    # ---- construction -------------------------------------------------------------------------------------------
    def _build(self, a: dict[str, np.ndarray]) -> None:
        self._structure()
        self._take_laid_out(self._lay_out(a))
        self._buffers()

    def _set_reconstructor(self, rec: np.ndarray | None) -> None:
        """The reconstructor (None: the step takes observations) and what the step's input is then."""
        self.reconstructor = rec
        self.n_signals = None if rec is None else int(rec.shape[1])
        self._x_shape = (self.n_actuators if self.n_signals is None else self.n_signals,)

    def _structure(self) -> None:
        """What the grid alone fixes: the padded, flattened image and the index maps into it."""
        ny, nx = self.grid_shape
        n = self.n_actuators
        w = nx + 2
        self._P = (ny + 2) * w
        self._q0 = w + 1  # the first interior cell of the padded, flattened image
        self._L = (ny - 1) * w + nx  # interior rows, pad columns between them included (zeroed after each layer)
        shifts = np.array([dy * w + dx for dy in (-1, 0, 1) for dx in (-1, 0, 1)])  # torch's kernel order
        iy, ix = np.divmod(self.index, nx)
        self._pos = (iy + 1) * w + ix + 1  # each actuator's padded flat cell
        where = np.full(self._P, n, dtype=np.int64)  # padded cell -> actuator number, n: no actuator (a zero)
        where[self._pos] = np.arange(n)
        rows = self._q0 + np.arange(self._L)
        self._gather = where[rows[None, :] + shifts[:, None]]  # (9, L): a vector's nine shifted images
        self._shifts = shifts
        cols = rows % w
        self._junk = np.flatnonzero((cols == 0) | (cols == w - 1)).astype(np.intp)
        self._last_gather = (np.arange(9)[:, None] * self._P + self._pos[None, :] + shifts[:, None])

    def _lay_out(self, a: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The network's weights laid out for the frame (:meth:`laid_out`)."""
        k, m = self.k, self.m
        convs = [(a[f"conv{i}_weight"], a[f"conv{i}_bias"]) for i in range(layers(a))]
        f = np.float32
        # first layer: (F, C, 3, 3) in the state's scale (1/scale folded in), split by channel into rings
        w1, b1 = convs[0]
        w1 = (w1 / self.scale).reshape(w1.shape[0], k + m, 9).astype(f)
        w_obs = np.zeros((k, w1.shape[0], 9 * k), f)  # [p]: obs ring with the newest in slot p, left out
        for p in range(k):
            for slot in range(k):
                i = (slot - p - 1) % k
                if i != k - 1:
                    w_obs[p][:, slot::k] = w1[:, i, :]
        w_act = np.zeros((m, w1.shape[0], 9 * m), f)  # [q]: act ring with the newest in slot q
        for q in range(m):
            for slot in range(m):
                w_act[q][:, slot::m] = w1[:, k + (slot - q - 1) % m, :]
        out = {"w_new": np.ascontiguousarray(w1[:, k - 1, :]), "w_obs": w_obs, "w_act": w_act,
               "b1": b1.astype(f)[:, None]}
        # middle layers: (F_out, 9 F_in + 1) against the image's nine shifted copies and a row of ones
        for i, (wt, bt) in enumerate(convs[1:-1]):
            out[f"mid{i}"] = np.ascontiguousarray(np.concatenate([wt.transpose(0, 2, 3, 1).reshape(wt.shape[0], -1),
                                                                 bt[:, None]], axis=1)).astype(f)
        # last layer (one channel), the policy's output scale folded in: (9, F), read at each actuator
        w3, b3 = convs[-1]
        out["w_last"] = np.ascontiguousarray((w3[0] * self.scale).reshape(w3.shape[1], 9).T).astype(f)
        out["b_last"] = np.array(b3[0] * self.scale, f)
        out["left"] = np.ascontiguousarray(a["proj_left"], dtype=f)
        out["right"] = np.ascontiguousarray(a["proj_right"], dtype=f)
        if self.reconstructor is not None:
            out["reconstructor"] = np.ascontiguousarray(self.reconstructor, dtype=f)
        return out

    def _take_laid_out(self, w: dict[str, np.ndarray]) -> None:
        self._w_new, self._w_obs, self._w_act, self._b1 = w["w_new"], w["w_obs"], w["w_act"], w["b1"]
        self._mid = [w[f"mid{i}"] for i in range(middle_layers(w))]
        self._w_last, self._b_last = w["w_last"], np.float32(w["b_last"])
        self._left, self._right = w["left"], w["right"]
        if "reconstructor" in w:
            self.reconstructor = w["reconstructor"]

    def _buffers(self) -> None:
        """The frame's working arrays (allocated once)."""
        k, m, n, L, P, f = self.k, self.m, self.n_actuators, self._L, self._P, np.float32
        widths = [self._w_new.shape[0]] + [wt.shape[0] for wt in self._mid]
        self._obs_ring = np.zeros((9 * k, L), f)  # row o*k + slot: shift o of the frame in that slot
        self._act_ring = np.zeros((9 * m, L), f)
        self._images = [np.zeros((c, P), f) for c in widths]  # each hidden layer's padded output
        self._cols = [np.ones((9 * c + 1, L), f) for c in widths[:-1]]  # im2col of the middle layers' inputs
        self._partial = np.zeros((widths[0], L), f)
        self._b1_wide = np.ascontiguousarray(np.broadcast_to(self._b1, (widths[0], L)), dtype=f)
        """The first layer's bias on every column: a broadcast ufunc would allocate numpy's iteration buffers."""
        self._tmp = [np.zeros((c, L), f) for c in widths]
        self._pre = [np.zeros((c, L), f) for c in widths]  # each hidden layer's pre-activation, contiguous
        self._new = np.zeros((9, L), f)
        self._vec = np.zeros(n + 1, f)  # the newest observation, a zero after it
        self._inc = np.zeros(n + 1, f)  # the newest action, a zero after it
        self._amend = np.zeros(n + 1, f)  # the one before it as applied (amend_previous), a zero after it
        self._amended = np.zeros((9, L), f)
        self._last = np.zeros((9, P), f)
        self._taps = np.zeros((9, n), f)
        self._mode = np.zeros(self._left.shape[1], f)
        self._v = np.zeros(n, f)
        self._gv = np.zeros(n, f)

    def laid_out(self) -> dict[str, np.ndarray]:
        """The weights as the frame uses them (the first layer split by ring position, the scales folded in, the
        middle layers as GEMM operands): a learner hands a new version over in this form
        (:mod:`po4ao.rtc.versions`), so that the loop's process only reads them (the lay-out is Python work
        that would hold the interpreter's lock for milliseconds beside the frame)."""
        out = {"w_new": self._w_new, "w_obs": self._w_obs, "w_act": self._w_act, "b1": self._b1,
               "w_last": self._w_last, "b_last": np.array(self._b_last, np.float32), "left": self._left,
               "right": self._right}
        out.update({f"mid{i}": wt for i, wt in enumerate(self._mid)})
        if self.reconstructor is not None:
            out["reconstructor"] = self.reconstructor
        return out

    def header(self) -> dict[str, Any]:
        """What, beside :meth:`laid_out`, builds this step again (:meth:`from_laid_out`): JSON-ready."""
        return {"k": self.k, "m": self.m, "grid_shape": list(self.grid_shape), "index": self.index.tolist(),
                "scale": self.scale, "base_gain": self.base_gain, "leaky_slope": self.slope,
                "complement": self.complement}

    @classmethod
    def from_laid_out(cls, header: dict[str, Any], weights: dict[str, np.ndarray], source: str) -> NumpyStep:
        """A step from :meth:`header` and :meth:`laid_out` (a learner's version), every shape checked; it has no
        step file's fields (:meth:`arrays` and :meth:`save` refuse)."""
        self = cls.__new__(cls)
        h = check_laid_out(header, weights, source)
        self.k, self.m, self.grid_shape, self.index = h["k"], h["m"], h["grid_shape"], h["index"]
        self.scale, self.base_gain = h["scale"], h["base_gain"]
        self.slope, self.complement = h["slope"], h["complement"]
        self.n_actuators = int(self.index.size)
        self._set_reconstructor(weights.get("reconstructor"))
        self._arrays = None
        self._structure()
        self._take_laid_out(weights)
        self._buffers()
        self.reset()
        return self

    # ---- the frame ----------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Zero histories (the start of a run)."""
        self._obs_ring[:] = 0
        self._act_ring[:] = 0
        self._p, self._q = self.k - 1, self.m - 1  # ring slots of the newest observation and action
        self._pending = False
        self._prepared = False

    def _commit(self) -> None:
        """Write the last finished frame's observation and action into the rings."""
        if self._pending:
            self._obs_ring[self._p::self.k] = self._new
            self._q = (self._q + 1) % self.m
            np.take(self._inc, self._gather, out=self._new, mode="wrap")
            self._act_ring[self._q::self.m] = self._new
            self._pending = False

    def prepare(self) -> None:
        """The part of the next frame that the next signals do not change: call it after the command is sent."""
        self._commit()
        p_next = (self._p + 1) % self.k
        np.matmul(self._w_obs[p_next], self._obs_ring, out=self._partial)
        np.matmul(self._w_act[self._q], self._act_ring, out=self._tmp[0])
        self._partial += self._tmp[0]
        self._partial += self._b1_wide
        self._prepared = True

    def finish(self, x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The frame's latency: signals (or observation) in, increment out (into ``out`` if given)."""
        if not self._prepared:
            self.prepare()
        o = self._take_observation(x)
        q0, L = self._q0, self._L
        img = self._images[0]
        y = img[:, q0:q0 + L]
        np.matmul(self._w_new, self._new, out=self._tmp[0])
        np.add(self._partial, self._tmp[0], out=self._pre[0])
        self._activate(self._pre[0], self._tmp[0], y)
        for i, weights in enumerate(self._mid):
            cols, c = self._cols[i], img.shape[0]
            for j, s in enumerate(self._shifts):
                cols[j * c:(j + 1) * c] = img[:, q0 + s:q0 + s + L]
            img = self._images[i + 1]
            y = img[:, q0:q0 + L]
            np.matmul(weights, cols, out=self._pre[i + 1])
            self._activate(self._pre[i + 1], self._tmp[i + 1], y)
        np.matmul(self._w_last, img, out=self._last)
        np.take(self._last, self._last_gather, out=self._taps, mode="wrap")
        np.add.reduce(self._taps, axis=0, out=self._v)
        self._v += self._b_last
        np.multiply(o, self.base_gain, out=self._gv)
        self._v += self._gv  # the integrator term on the newest observation
        inc = self._inc[:-1]
        np.matmul(self._v, self._left, out=self._mode)
        np.matmul(self._mode, self._right, out=inc)
        if self.complement:
            np.subtract(self._v, inc, out=inc)
        self._p = (self._p + 1) % self.k
        self._pending, self._prepared = True, False
        if out is None:
            return inc.copy()
        out[:] = inc
        return out

    def commit(self, applied: np.ndarray) -> None:
        """The increment actually applied for the frame just finished (the proposal, or a supervisor's fallback's,
        ``(n_actuators,)``): it, not the proposal, enters the action history. Call it between :meth:`finish` and
        the next :meth:`prepare`; without it the proposal is taken as applied."""
        if not self._pending:
            raise RuntimeError("commit: no frame was finished since the last one was committed")
        np.copyto(self._inc[:-1], self._checked_vector(applied, "applied"), casting="same_kind")

    def amend_previous(self, applied: np.ndarray) -> None:
        """The increment actually applied for the frame before the one just finished (its command missed its
        boundary: the mirror got ``applied`` ``(n_actuators,)`` instead), into the action history in place of the
        one committed. Call it between :meth:`finish` (or :meth:`observe`) and the next :meth:`prepare`."""
        if not self._pending:
            raise RuntimeError("amend_previous: call it after a frame is finished and before the next is prepared")
        self._amend[:-1] = self._checked_vector(applied, "applied")
        np.take(self._amend, self._gather, out=self._amended, mode="wrap")
        self._act_ring[self._q::self.m] = self._amended

    def observe(self, x: np.ndarray, applied: np.ndarray) -> None:
        """A frame another controller drove (a warm-up, the supervisor's fallback): ``x`` (the signals, or the
        observation) enters the observation history and ``applied`` the action history; the network does not run."""
        self._commit()
        self._take_observation(x)
        self._p = (self._p + 1) % self.k
        np.copyto(self._inc[:-1], self._checked_vector(applied, "applied"), casting="same_kind")
        self._pending, self._prepared = True, False

    def take_histories(self, other: NumpyStep) -> None:
        """Go on from ``other``'s histories (a new policy version taking over a running loop at a frame boundary):
        nothing is recomputed, the rings are copied. Both must have the same ``k``, ``m`` and actuators."""
        if (other.k, other.m, other.grid_shape) != (self.k, self.m, self.grid_shape) \
                or not np.array_equal(other.index, self.index):
            raise StepFileError("take_histories: the two steps differ in k, m or actuators")
        other._commit()
        self._obs_ring[:] = other._obs_ring
        self._act_ring[:] = other._act_ring
        self._p, self._q = other._p, other._q
        self._pending = self._prepared = False

    def _take_observation(self, x: np.ndarray) -> np.ndarray:
        """The frame's observation (reconstructed from signals, or ``x`` itself) into its buffer and its nine shifted
        copies; returns the buffer."""
        x = self._checked_vector(x, "x", self._x_shape)
        o = self._vec[:-1]
        if self.reconstructor is not None:
            np.matmul(self.reconstructor, x, out=o)
        else:
            o[:] = x
        np.take(self._vec, self._gather, out=self._new, mode="wrap")
        return o

    def _checked_vector(self, v: np.ndarray, name: str, shape: tuple[int, ...] | None = None) -> np.ndarray:
        v = np.asarray(v, dtype=np.float32)
        want = shape or (self.n_actuators,)
        if v.shape != want:
            raise ValueError(f"{name}: expected shape {want}, got {v.shape}")
        return v

    def _activate(self, x: np.ndarray, tmp: np.ndarray, y: np.ndarray) -> None:
        """The leaky ReLU of the pre-activation ``x`` into the layer's block ``y`` of its padded image. ``x`` and
        ``tmp`` are contiguous: a ufunc on the image's strided block would allocate numpy's iteration buffers each
        frame, a copy into it does not."""
        np.multiply(x, self.slope, out=tmp)
        np.maximum(x, tmp, out=x)
        x[:, self._junk] = 0  # pad columns: the next layer reads them as the image's border
        np.copyto(y, x)

    def step(self, x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """:meth:`prepare` (if not done yet) and :meth:`finish`."""
        return self.finish(x, out)

    # ---- the state as images ------------------------------------------------------------------------------------
    def histories(self) -> tuple[np.ndarray, np.ndarray]:
        """The last ``k`` observations and ``m`` actions as ``(k, ny, nx)``, ``(m, ny, nx)`` images, oldest first,
        in the command unit (what the exported steps take and return)."""
        self._commit()
        return (self._ring_images(self._obs_ring, self.k, self._p), self._ring_images(self._act_ring, self.m, self._q))

    def set_histories(self, obs: np.ndarray, act: np.ndarray) -> None:
        """Start from these histories (oldest first; cells off the active actuators are taken as zero)."""
        self.reset()
        for ring, images, depth, name in ((self._obs_ring, obs, self.k, "obs"), (self._act_ring, act, self.m, "act")):
            images = np.asarray(images, dtype=np.float32)
            if images.shape != (depth, *self.grid_shape):
                raise ValueError(f"{name}: expected shape {(depth, *self.grid_shape)}, got {images.shape}")
            vec = np.zeros(self.n_actuators + 1, np.float32)
            for i in range(depth):  # channel i (oldest first) in slot i: the newest in slot depth-1
                vec[:-1] = images[i].reshape(-1)[self.index]
                ring[i::depth] = vec[self._gather]

    def _ring_images(self, ring: np.ndarray, depth: int, newest: int) -> np.ndarray:
        center = ring[4 * depth:5 * depth]  # shift (0, 0) of every slot: the image itself on the padded rows
        order = [(newest + 1 + i) % depth for i in range(depth)]
        out = np.zeros((depth, self.grid_shape[0] * self.grid_shape[1]), np.float32)
        out[:, self.index] = center[order][:, self._pos - self._q0]
        return out.reshape(depth, *self.grid_shape)

    # ---- files --------------------------------------------------------------------------------------------------
    def arrays(self) -> dict[str, np.ndarray]:
        """The fields this step was built from (what :meth:`save` writes)."""
        if self._arrays is None:
            raise StepFileError("arrays: this step was built from laid-out weights (a learner's version); its step "
                                "file is the version's .npz")
        return dict(self._arrays)

    def save(self, path: str | Path) -> None:
        """Write the step file (``np.savez``, no pickle) to ``path`` as it is given."""
        arrays = self.arrays()
        with open(path, "wb") as f:
            np.savez(f, **arrays)  # type: ignore[arg-type]

    @classmethod
    def load(cls, path: str | Path) -> NumpyStep:
        """Read a step file written by :meth:`save` (or ``po4ao export --format npz``)."""
        arrays = read_npz(path, StepFileError, max_bytes=MAX_STEP_BYTES, kinds={"format": "U"}, what="step file")
        return cls(arrays, str(path))
