"""A linear emulation of one of our benches, cheap enough to serve at 1 kHz on a CPU: :class:`EmulatedLoop`.

The full bench costs milliseconds a frame (a pyramid's propagations); a real-time test of a controller needs the
loop at its real rate. The emulation keeps what a controller's timing and learning meet, and drops what costs:

* **the turbulence**: the full bench's own frozen-flow screens, evolved at the loop's frame rate and recorded as
  their least-squares fit on the mirror, frame by frame (``u_t``, command units), with the power the mirror cannot
  fit (the fitting error, ``e_t``) beside it. The same layers, winds and seed as the bench's;
* **the sensor**: linear in the residual on the mirror, ``s_t = D (u_t - v_t) + n_t``, with ``D`` the bench's
  interaction matrix (measured on the operating mirror where the calibration's registration differs from it), each
  controlled mode's response scaled by its *optical gain* as measured on the full bench's closed loop (push-pull of
  the mode on top of closed-loop residuals: a pyramid sees a mode less well with a residual on it than on a flat
  wavefront), and ``n_t`` white noise of the per-signal standard deviation measured on that closed loop (its photon
  noise at the closed loop's intensities);
* **the loop**: the same delay line, leak-free command stage, stroke clip and calibration (:class:`LoopModel`).

* **aliasing**: the sensor's noiseless signals of the part of the turbulence the mirror cannot fit, recorded frame
  by frame with the turbulence (``s_alias_t``), added to the linear response: what the sensor sees and no command
  can correct.

Dropped: the optical gain's change with the residual (it is the closed loop's mean at every residual), the
cross-terms between the fitted and the unfitted residual (the signals of the two are added), the sensor's
non-linearity far from the working point, and the science camera (no exposure: the truth is the residual's RMS,
total and in the controlled modes). A run longer than the recorded series plays it on backwards, then
forwards again (frozen flow played backwards is frozen flow with the wind reversed): ``facts()`` counts the turns.

:func:`record_emulation` measures it on a :class:`~po4ao.sim.SimulatedLoop`; :func:`get_emulation` caches it.
"""

from __future__ import annotations

import hashlib
import json
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from po4ao.errors import UserError
from po4ao.infra.filecheck import read_npz
from po4ao.infra.io import save_npz
from po4ao.loop import LoopModel
from po4ao.sim.calibration import default_cache_dir
from po4ao.sim.calibration.interaction import push_pull
from po4ao.sim.loop import NM, SimulatedLoop, mirror_command

DROPS = ("the optical gain's change with the residual (each mode's is the closed loop's mean)",
         "the sensor's cross-terms between the fitted and the unfitted residual (their signals are added)",
         "the sensor's non-linearity away from the working point", "the science camera")
TURBULENCE = "po4ao-emulation-turbulence/2"
RESPONSE = "po4ao-emulation-response/2"
_TURBULENCE_FIELDS = ("turbulence", "unfitted", "aliasing", "start", "seed")
_RESPONSE_FIELDS = ("response", "noise_std", "optical_gain", "gram", "piston")
MAX_EMULATION_BYTES = 4 << 30


class EmulationError(UserError, ValueError):
    """An emulation that cannot be built or read; the message names the file or the field."""


@dataclass(frozen=True)
class Emulation:
    """What :class:`EmulatedLoop` plays: the bench's linear response, its noise and its recorded turbulence."""

    response: np.ndarray
    """(n_signals, n_act) float32: the sensor's signals per command unit of residual on the mirror (the optical
    gains in)."""
    optical_gain: np.ndarray
    """(n_controlled,): each controlled mode's optical gain on the full bench's closed loop (1: as calibrated)."""
    noise_std: np.ndarray
    """(n_signals,) float32: each signal's noise standard deviation, measured on the closed loop."""
    turbulence: np.ndarray
    """(frames + 1, n_act) float32: the turbulence's least-squares fit on the mirror at each frame (command units)."""
    unfitted: np.ndarray
    """(frames + 1,) float32: the piston-removed mean square of what the mirror cannot fit (command unit^2)."""
    aliasing: np.ndarray
    """(frames + 1, n_signals) float32: the sensor's noiseless signals of the unfitted turbulence at each frame."""
    gram: np.ndarray
    """(n_act, n_act): the mirror's pupil inner product (``c^T G c`` is a shape's mean square over the pupil)."""
    piston: np.ndarray
    """(n_act,): the mirror's piston command (removed from the truth, as the bench's RMS removes it)."""
    start: np.ndarray
    """(n_act,): the command on the mirror at frame 0 (the bench's bootstrap: flat, or the fit on the controlled
    modes)."""
    seed: int
    """The turbulence's seed (the bench's :meth:`~po4ao.sim.SimulatedLoop.reset` seed it was recorded with)."""

    @property
    def frames(self) -> int:
        return int(self.turbulence.shape[0]) - 1

    def arrays(self, fields: tuple[str, ...] = _TURBULENCE_FIELDS + _RESPONSE_FIELDS) -> dict[str, np.ndarray]:
        """The named fields as arrays (what the cache files hold: the turbulence's, the response's)."""
        out = {"response": self.response, "optical_gain": self.optical_gain, "noise_std": self.noise_std,
               "turbulence": self.turbulence, "unfitted": self.unfitted, "aliasing": self.aliasing, "gram": self.gram,
               "piston": self.piston,
               "start": self.start, "seed": np.array(self.seed)}
        return {name: out[name] for name in fields}

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray], source: str) -> Emulation:
        def fail(field: str, why: str) -> EmulationError:
            return EmulationError(f"{source}: {field}: {why}")

        for name in _RESPONSE_FIELDS + _TURBULENCE_FIELDS:
            if name not in a:
                raise fail(name, "missing")
            if not np.all(np.isfinite(a[name])):
                raise fail(name, "holds NaN or infinite values")
        n_sig, n_act = a["response"].shape if a["response"].ndim == 2 else (-1, -1)
        shapes = {"noise_std": (n_sig,), "gram": (n_act, n_act), "piston": (n_act,), "start": (n_act,)}
        for name, shape in shapes.items():
            if a[name].shape != shape:
                raise fail(name, f"expected shape {shape}, got {a[name].shape}")
        t = a["turbulence"]
        if t.ndim != 2 or t.shape[1] != n_act or t.shape[0] < 2 or a["unfitted"].shape != (t.shape[0],):
            raise fail("turbulence, unfitted", f"expected (frames + 1, {n_act}) and (frames + 1,)")
        if a["aliasing"].shape != (t.shape[0], n_sig):
            raise fail("aliasing", f"expected shape {(t.shape[0], n_sig)}, got {a['aliasing'].shape}")
        if a["optical_gain"].ndim != 1 or not 0 < a["optical_gain"].size <= n_act:
            raise fail("optical_gain", f"expected (n_controlled,), got {a['optical_gain'].shape}")
        return cls(a["response"].astype(np.float32), a["optical_gain"].astype(np.float64),
                   a["noise_std"].astype(np.float32), t.astype(np.float32), a["unfitted"].astype(np.float32),
                   a["aliasing"].astype(np.float32),
                   a["gram"].astype(np.float64), a["piston"].astype(np.float64), a["start"].astype(np.float64),
                   int(a["seed"]))


class EmulatedLoop:
    """The linear emulation of a bench (see the module's docstring), frame by frame. Implements ``AOLoop`` and
    ``Diagnostics``.

    ``reset(seed)`` starts the recorded turbulence from its first frame and draws the noise from ``seed``:
    replayable (the same seed, the same numbers). Nothing is allocated per frame but the signals returned.
    """

    replayable = True

    def __init__(self, model: LoopModel, emulation: Emulation) -> None:
        e = emulation
        if e.response.shape != (model.n_signals, model.n_actuators):
            raise EmulationError(f"emulation: response is {e.response.shape[0]}x{e.response.shape[1]}, the loop "
                                 f"model has {model.n_signals} signals and {model.n_actuators} actuators")
        self.model, self.emulation = model, e
        self._D = np.ascontiguousarray(e.response, dtype=np.float32)
        self._std = e.noise_std.astype(np.float32)
        self._G = e.gram.astype(np.float64)
        p = e.piston
        self._pg = (self._G @ p) / float(p @ self._G @ p)  # the piston's dual: (pg . r) p is r's piston
        self._p = p
        self._analysis = np.asarray(model.analysis, dtype=np.float64)
        n_act = model.n_actuators
        self._r = np.zeros(n_act, np.float32)
        self._noise = np.zeros(model.n_signals, np.float32)
        self._stroke = model.stroke
        self._seed, self._t, self._i = 0, 0, 0
        """The frame, and its row in the recorded series."""
        self._rng = np.random.default_rng(0)
        self._sent = e.start.copy()
        self._delay: deque[np.ndarray] = deque()
        self._applied = e.start.copy()

    # -- the loop ---------------------------------------------------------------------------------------
    @property
    def command(self) -> np.ndarray:
        """The command last sent (clipped to the stroke), or the start's."""
        return self._sent.copy()

    @property
    def frame(self) -> int:
        return self._t

    @property
    def turns(self) -> int:
        """How many times this run has turned round at an end of the recorded series."""
        return self._t // self.emulation.frames

    def _index(self, t: int) -> int:
        n = self.emulation.frames
        i = t % (2 * n)
        return i if i <= n else 2 * n - i

    def reset(self, seed: int | None = None) -> np.ndarray:
        self._seed = int(seed) if seed is not None else int(np.random.default_rng().integers(0, 2**31 - 1))
        self._rng = np.random.default_rng([self._seed, 2])
        self._t, self._i = 0, 0
        self._sent = self.emulation.start.copy()
        self._applied = self._sent
        self._delay = deque(self._sent.copy() for _ in range(self.model.delay_frames - 1))
        return self._measure()

    def step(self, command: np.ndarray) -> np.ndarray:
        v = mirror_command(command, self._sent.shape[0], self._stroke, self._t + 1)
        self._sent = v
        self._delay.append(v)
        self._applied = self._delay.popleft()
        self._t += 1
        self._i = self._index(self._t)
        return self._measure()

    def _measure(self) -> np.ndarray:
        np.subtract(self.emulation.turbulence[self._i], self._applied, out=self._r, casting="unsafe")
        s = self._D @ self._r
        s += self.emulation.aliasing[self._i]
        self._rng.standard_normal(out=self._noise, dtype=np.float32)
        self._noise *= self._std
        s += self._noise
        return s

    # -- truth (reports only) ---------------------------------------------------------------------------
    def diagnostics(self, science: bool = False) -> dict[str, Any]:
        """The residual's RMS (command units, ``residual_rms_nm`` when they are nm): the mirror's share, piston
        removed, plus the turbulence the mirror cannot fit; with ``science`` its share in the controlled modes."""
        r = self._r.astype(np.float64)
        r = r - (self._pg @ r) * self._p
        fitted = float(r @ self._G @ r)
        info: dict[str, Any] = {"residual_rms_nm": float(np.sqrt(fitted + self.emulation.unfitted[self._i]))}
        if science:
            info["residual_controlled_rms_nm"] = float(np.linalg.norm(self._analysis @ r))
        return info

    def facts(self) -> dict[str, Any]:
        return {"emulated": True, "drops": list(DROPS), "series_frames": self.emulation.frames,
                "series_turns": self.turns, "turbulence_seed": self.emulation.seed}


# -- measuring it on the full bench -------------------------------------------------------------------------

def _zonal_response(loop: SimulatedLoop) -> np.ndarray:
    """The sensor's signals per nm of each actuator: the calibration's interaction matrix made zonal (a modal one
    through ``K^T G``), re-measured on the operating mirror where its registration is not the calibration's."""
    cal, bench, cfg = loop.calibration, loop.bench, loop.cfg
    if cfg.dm.calibration_misregistration != cfg.dm.misregistration:
        im = push_pull(lambda c: bench.measure(bench.dm.opd(c), None), cal.kl_modes, cfg.loop.poke_amplitude_m)
        modal = True
    else:
        im, modal = cal.interaction_matrix, cfg.loop.reconstructor == "modal"
    zonal = im @ (cal.kl_modes.T @ cal.gram) if modal else im
    return (zonal * NM).astype(np.float32)


def _closed_loop_noise_and_gains(loop: SimulatedLoop, frames: int, seed: int, gain: float,
                                 samples: int) -> tuple[np.ndarray, np.ndarray]:
    """On the full bench closed by an integrator of ``gain`` for ``frames`` frames (the first ten, while the loop
    closes, left out): each signal's noise (the noisy signals less the noiseless ones of the same residual), and each
    controlled mode's optical gain at ``samples`` of its residuals (a noiseless push-pull of the mode on top of the
    residual, read through the reconstructor and the mode's dual), averaged."""
    s = loop.reset(seed=seed)
    v = loop.command
    model, bench = loop.model, loop.bench
    amp = float(loop.cfg.loop.poke_amplitude_m)  # the calibration's push-pull amplitude
    at = set(np.linspace(10, frames + 9, max(samples, 1)).astype(int).tolist()) if samples else set()
    diffs, gains = [], []
    for t in range(frames + 10):
        v = np.clip(model.leak * v + gain * model.observe(s), -model.stroke, model.stroke)
        s = loop.step(v)
        if t >= 10:
            diffs.append(s - bench.measure(loop.residual_opd, None))
        if t in at:
            gains.append(loop.optical_gains(amp))
    og = np.mean(gains, axis=0) if gains else np.ones(model.n_controlled)
    return np.std(np.array(diffs), axis=0).astype(np.float32), og


def record_response(loop: SimulatedLoop, seed: int, noise_frames: int = 200, gain: float = 0.5,
                    gain_samples: int = 5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The emulated sensor of ``loop``'s bench: its response per command unit with the closed loop's optical gains
    in, its noise, and those gains (``gain_samples`` residuals of ``noise_frames`` closed-loop frames)."""
    cal = loop.calibration
    zonal = _zonal_response(loop)  # per nm
    noise, og = _closed_loop_noise_and_gains(loop, noise_frames, seed, gain, gain_samples)
    k = cal.controlled_modes
    response = zonal + (zonal @ k) @ ((og - 1.0)[:, None] * (k.T @ cal.gram))
    return response.astype(np.float32), noise, og


def record_turbulence(loop: SimulatedLoop, frames: int, seed: int,
                      progress: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``frames + 1`` frames of the bench's turbulence from ``seed``: its fit on the mirror (command units), the mean
    square it leaves unfitted, the sensor's noiseless signals of that unfitted part, and the command at frame 0.
    Leaves the bench reset."""
    bench = loop.bench
    loop.reset(seed=seed)
    start = loop.command.copy()
    bench.reset(seed)
    rate = loop.cfg.loop.frame_rate_hz
    flat = bench.measure(np.zeros(bench.pupil.grid.size), None)  # the sensor's offset of a flat wavefront
    turb = np.zeros((frames + 1, bench.n_actuators), np.float32)
    unfitted = np.zeros(frames + 1, np.float32)
    aliasing = np.zeros((frames + 1, flat.size), np.float32)
    for t in tqdm(range(frames + 1), desc="emulation: the turbulence", disable=not progress, leave=False):
        bench.evolve_until(t / rate)
        opd = bench.turbulence_opd()
        c = bench.fit(opd).astype(np.float64)
        turb[t] = c / NM
        rest = opd - bench.dm.opd(c)
        unfitted[t] = bench.rms_nm(rest) ** 2
        aliasing[t] = bench.measure(rest, None) - flat
    loop.reset(seed=seed)
    return turb, unfitted, aliasing, start


def record_emulation(loop: SimulatedLoop, frames: int, seed: int, noise_frames: int = 200, gain: float = 0.5,
                     progress: bool = False, gain_samples: int = 5) -> Emulation:
    """Measure the emulation of ``loop``'s bench: its response and optical gains and its noise (``noise_frames``
    frames closed by an integrator of ``gain``), and ``frames`` frames of its turbulence from ``seed`` (the bench's
    own screens). Leaves the bench reset."""
    if frames < 1:
        raise EmulationError(f"frames: must be >= 1, got {frames}")
    response, noise, og = record_response(loop, seed, noise_frames, gain, gain_samples)
    turb, unfitted, aliasing, start = record_turbulence(loop, frames, seed, progress)
    cal = loop.calibration
    return Emulation(response, og, noise, turb, unfitted, aliasing, cal.gram, cal.piston, start, int(seed))


PHYSICS = ("telescope", "atmosphere", "dm", "wfs", "loop")
"""The configuration's sections an emulation depends on (the bench and its turbulence; not the controllers')."""


def physics(cfg: Any) -> dict[str, Any]:
    """The sections of ``cfg`` that make the bench and its turbulence (the emulation's cache key)."""
    parts = {k: v for k, v in cfg.to_dict().items() if k in PHYSICS}
    # the disturbances only when they are on: an emulation recorded without them keeps its key
    if cfg.vibrations.modes:
        parts["vibrations"] = cfg.to_dict()["vibrations"]
    for name in ("evolution", "drift"):
        if getattr(cfg, name).active:
            parts[name] = cfg.to_dict()[name]
    return parts


def _key(parts: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _cached(path: Path, fields: tuple[str, ...]) -> dict[str, np.ndarray] | None:
    if not path.is_file():
        return None
    try:
        a = read_npz(path, EmulationError, max_bytes=MAX_EMULATION_BYTES, what="emulation")
    except EmulationError:
        return None  # a stale or broken cache file: measured again and replaced
    return a if all(name in a for name in fields) else None


def get_emulation(loop: SimulatedLoop, frames: int, seed: int, cache_dir: str | Path | None = None,
                  noise_frames: int = 200, gain: float = 0.5, progress: bool = False) -> Emulation:
    """:func:`record_emulation`, cached beside the calibration in two files: the turbulence
    (``emulation-turbulence-<preset>-<key>.npz``, by the configuration, ``frames`` and ``seed``) and the sensor's
    response, gains and noise (``emulation-response-<preset>-<key>.npz``)."""
    if loop.cfg.drift.active:  # the response is measured once, on one registration: a drifting mirror has none
        raise EmulationError("drift: a mirror whose registration drifts cannot be emulated (the emulation's sensor "
                             "response is the interaction matrix of one registration); run the full bench")
    d = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    config, preset = physics(loop.cfg), loop.cfg.preset
    tkey = _key({"config": config, "frames": frames, "seed": seed, "format": TURBULENCE})
    rkey = _key({"config": config, "seed": seed, "noise_frames": noise_frames, "gain": gain, "format": RESPONSE})
    tpath, rpath = d / f"emulation-turbulence-{preset}-{tkey}.npz", d / f"emulation-response-{preset}-{rkey}.npz"
    d.mkdir(parents=True, exist_ok=True)
    t = _cached(tpath, _TURBULENCE_FIELDS)
    if t is None:
        turb, unfitted, aliasing, start = record_turbulence(loop, frames, seed, progress)
        t = {"turbulence": turb, "unfitted": unfitted, "aliasing": aliasing, "start": start, "seed": np.array(seed)}
        save_npz(tpath, t, compressed=False)
    r = _cached(rpath, _RESPONSE_FIELDS)
    if r is None:
        response, noise, og = record_response(loop, seed, noise_frames, gain)
        cal = loop.calibration
        r = {"response": response, "noise_std": noise, "optical_gain": og, "gram": cal.gram, "piston": cal.piston}
        save_npz(rpath, r, compressed=False)
    return Emulation.from_arrays({**t, **r}, f"{tpath} and {rpath}")


def make_emulated_loop(loop: SimulatedLoop, frames: int, seed: int, cache_dir: str | Path | None = None,
                       progress: bool = False) -> EmulatedLoop:
    """The emulation of ``loop``'s bench over ``frames`` frames of the turbulence of ``seed``, ready to run."""
    return EmulatedLoop(loop.model, get_emulation(loop, frames, seed, cache_dir, progress=progress))
