"""PO4AO's peers on a loop we did not build: OOPAO's 8 m pyramid loop, driven through ``import po4ao`` alone.

The loop is the OOPAO tutorial's (OOPAO 1.0.0): an 8 m telescope (120 pixels across), a 20x20 pyramid modulated at
3 lambda/D (slope maps, photon noise, an 8 mag star in I band), a 21x21 Gaussian-coupled mirror (coupling 0.35), five
frozen-flow layers (r0 0.15 m, L0 25 m, winds 10-20 m/s), 1 kHz. Its calibration is the OOPAO user's: OOPAO's KL
basis, its interaction matrix of the first ``--modes`` KL modes (1 nm pokes), the modal reconstructor
``M2C @ pinv(D)``, commands in metres, a two-frame delay (the command computed from a frame acts from the frame after
the next, as in OOPAO's own closed loop). Nothing of our simulator is used: what po4ao sees is the
:class:`po4ao.LoopModel` built here and the loop's signals; the true residual (the residual OPD's RMS over the pupil)
is for the report only.

Each controller runs the same evaluation from the same seed: the integrator at the gain ``po4ao.gain_search``
picks, the EOF ``po4ao.tune_eof`` tunes (its history, regulariser and predictive gain on the loop's own records),
under its supervisor, and, with ``--po4ao EPISODES``, PO4AO trained on the loop. The seed gives the same phase
screens to every controller, but the same photon noise only while their commands agree: OOPAO draws it from
numpy's Poisson sampler, which consumes a number of random numbers that depends on the flux, so two loops that
differ in the last bit of one command draw different noise (of the same statistics) from then on. ``--floor``
measures, on the evaluation's phase screens, what no controller removes.

Install (OOPAO's dependencies are not the project's; its own environment, the project's lock plus OOPAO):
    make oopao-venv
    .venv-oopao/bin/python benchmarks/oopao_loop.py --winds 1 --out oopao.json
    .venv-oopao/bin/python benchmarks/oopao_loop.py --winds 2.5 --gain 0.968 --pol-check 3000   # the EOF's POL
    .venv-oopao/bin/python benchmarks/oopao_loop.py --winds 2.5 --floor    # what no controller removes (truth)
    .venv-oopao/bin/python benchmarks/oopao_loop.py --winds 1 --gain 0.805 --no-eof --po4ao 25   # PO4AO alone
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np

WINDS = (10.0, 12.0, 11.0, 15.0, 20.0)
DIRECTIONS = (0.0, 72.0, 144.0, 216.0, 288.0)
HEIGHTS = (0.0, 1000.0, 5000.0, 10000.0, 12000.0)
FRACTIONS = (0.45, 0.1, 0.1, 0.25, 0.1)


@contextlib.contextmanager
def quiet():
    """OOPAO prints a banner and tables while it builds; keep them off the report."""
    with contextlib.redirect_stdout(io.StringIO()):
        yield


class OOPAOLoop:
    """OOPAO's loop as a :class:`po4ao.AOLoop`, replayable (a seed gives the phase screens, and the photon noise
    while the commands are the same)."""

    replayable = True

    def __init__(self, winds: float = 1.0, modes: int = 300, magnitude: float = 8.0, stroke_m: float = 5e-6) -> None:
        import po4ao
        with quiet():
            from OOPAO.Atmosphere import Atmosphere
            from OOPAO.calibration.compute_KL_modal_basis import compute_KL_basis
            from OOPAO.calibration.InteractionMatrix import InteractionMatrix
            from OOPAO.DeformableMirror import DeformableMirror
            from OOPAO.Pyramid import Pyramid
            from OOPAO.Source import Source
            from OOPAO.Telescope import Telescope

            n_sub = 20
            self.tel = Telescope(resolution=6 * n_sub, diameter=8.0, samplingTime=1e-3, centralObstruction=0.0)
            self.ngs = Source(optBand="I", magnitude=magnitude)
            self.ngs * self.tel
            self.atm = Atmosphere(telescope=self.tel, r0=0.15, L0=25.0, windSpeed=[w * winds for w in WINDS],
                                  fractionalR0=list(FRACTIONS), windDirection=list(DIRECTIONS), altitude=list(HEIGHTS))
            self.atm.initializeAtmosphere(self.tel)
            self.dm = DeformableMirror(telescope=self.tel, nSubap=n_sub, mechCoupling=0.35)
            self.tel.resetOPD()
            self.ngs * self.tel
            self.wfs = Pyramid(nSubap=n_sub, telescope=self.tel, modulation=3, lightRatio=0.5, n_pix_separation=4,
                               psfCentering=False, postProcessing="slopesMaps_incidence_flux")
            m2c = compute_KL_basis(self.tel, self.atm, self.dm)
            self.tel.resetOPD()
            self.dm.coefs = 0
            self.ngs * self.tel
            calib = InteractionMatrix(ngs=self.ngs, tel=self.tel, dm=self.dm, wfs=self.wfs, M2C=m2c[:, :modes],
                                      stroke=1e-9, nMeasurements=50, noise="off")
            self.tel + self.atm  # the atmosphere goes in the beam once the calibration is done (OOPAO's coupling)
        self.wfs.cam.photonNoise = True
        self.wfs.nJobs = 2  # the pyramid's FFT threads: OOPAO's default (6-8) oversubscribes a 2-core machine
        reconstructor = -(m2c[:, :modes] @ calib.M)  # OOPAO's loop sends v - g M2C pinv(D) s: ours adds g R s
        pupil = self.tel.pupil.ravel().astype(bool)
        influence = np.asarray(self.dm.modes)[pupil]  # (pupil pixels, actuators), unit peak
        xy = np.asarray(self.dm.coordinates)
        self.model = po4ao.LoopModel(
            grid=po4ao.ActuatorGrid.from_positions(xy), reconstructor=reconstructor, modal_basis=m2c,
            n_controlled=modes, inner_product=influence.T @ influence / influence.shape[0], delay_frames=2, leak=1.0,
            stroke=stroke_m, frame_rate_hz=1000.0, unit="m")
        self.pupil = self.tel.pupil.astype(bool)
        self.calibration = {"modes": modes, "kl_modes": int(m2c.shape[1]), "actuators": int(m2c.shape[0]),
                            "signals": int(calib.D.shape[0]),
                            "condition_number": float(np.linalg.cond(calib.D))}
        self._sent = np.zeros(self.model.n_actuators)
        self._pending = np.zeros(self.model.n_actuators)

    def reset(self, seed: int | None = None) -> np.ndarray:
        s = 0 if seed is None else int(seed)
        with quiet():
            self.atm.generateNewPhaseScreen(seed=1000 * s + 17)
        self.wfs.cam.random_state_photon_noise = np.random.RandomState(s)
        self.dm.coefs = 0
        self._sent = np.zeros(self.model.n_actuators)
        self._pending = np.zeros(self.model.n_actuators)
        return self._frame()

    def _frame(self) -> np.ndarray:
        self.atm.update()
        self.tel * self.dm * self.wfs
        self._residual_nm = float(np.std(self.tel.OPD[self.pupil]) * 1e9)
        return np.array(self.wfs.signal, dtype=float)

    def step(self, command: np.ndarray) -> np.ndarray:
        # the command computed from the frame just read acts from the frame after the next one: two frames' delay
        self.dm.coefs = self._pending
        self._pending = np.clip(np.asarray(command, dtype=float), -self.model.stroke, self.model.stroke)
        self._sent = self._pending.copy()
        return self._frame()

    @property
    def command(self) -> np.ndarray:
        return self._sent.copy()

    def diagnostics(self, science: bool = False) -> dict[str, Any]:
        return {"residual_rms_nm": self._residual_nm}

    def facts(self) -> dict[str, Any]:
        return {"simulator": "OOPAO 1.0.0", **self.calibration}


def pol_check(loop: OOPAOLoop, gain: float, frames: int, seed: int, skip: int = 300) -> dict[str, Any]:
    """Is the EOF's pseudo-open loop right on this loop? An integrator of ``gain`` runs ``frames`` frames; each frame
    the POL coefficients ``c(o) + c(v)`` are formed from the command really on the mirror, and set against the
    truth, the least-squares mirror fit of the atmosphere's OPD (negated: the command that cancels it), and against
    :func:`po4ao.tuning.record_pol` on the same realisation. Also each mode's optical gain, ``c(o) / (truth - v)``."""
    from po4ao.control.modal import ModalBasis
    from po4ao.tuning.trials import record_pol

    m = loop.model
    analysis = ModalBasis.of(m).analysis
    pupil = loop.tel.pupil.ravel().astype(bool)
    fitter = np.linalg.pinv(np.asarray(loop.dm.modes)[pupil])  # pupil OPD -> the actuator command fitting it
    signals, v = loop.reset(seed), loop.command
    pol, truth, seen, acted = (np.empty((frames, analysis.shape[0])) for _ in range(4))
    for t in range(frames):
        on_mirror = np.asarray(loop.dm.coefs, dtype=float).ravel()
        obs = np.asarray(m.observe(signals), dtype=float)
        seen[t], acted[t] = analysis @ obs, analysis @ on_mirror
        pol[t] = seen[t] + acted[t]
        truth[t] = -(analysis @ (fitter @ np.asarray(loop.atm.OPD, dtype=float).ravel()[pupil]))
        v = v + gain * obs
        signals = loop.step(v)
    s = slice(skip, None)

    def power(x: np.ndarray) -> float:
        return float(np.mean(np.sum(x ** 2, axis=1)))

    error = truth[s] - acted[s]
    optical_gain = np.sum(seen[s] * error, axis=0) / np.sum(error ** 2, axis=0)
    replayed = record_pol(loop, seed, gain, frames)
    return {"gain": gain, "frames": frames, "pol_power": power(pol[s]), "truth_power": power(truth[s]),
            "pol_minus_truth_power": power(pol[s] - truth[s]),
            "pol_persistence_power": power(pol[s][2:] - pol[s][:-2]),
            "truth_persistence_power": power(truth[s][2:] - truth[s][:-2]),
            "record_pol_max_relative_difference": float(np.max(np.abs(replayed - pol)) / np.max(np.abs(pol))),
            "optical_gain_quartiles": [float(q) for q in np.percentile(optical_gain, [25, 50, 75])]}


def floor(loop: OOPAOLoop, frames: int, seed: int, skip: int) -> dict[str, Any]:
    """What no controller of this loop can remove, on the evaluation's realisation (truth only, for the report): the
    residual OPD's power after the least-squares fit of the atmosphere by the mirror in the controlled modes (the
    delay-free, noiseless reference), by every actuator (the fitting error), and by the controlled modes' fit of two
    frames before (a noiseless sensor with the loop's delay and no prediction: the temporal error of the delay)."""
    m = loop.model
    pupil = loop.tel.pupil.ravel().astype(bool)
    # piston-free, as the loop's residual (np.std over the pupil): the fits minimise that variance, and a command's
    # residual power is then exactly the reference's plus its error in the controlled modes (orthogonal parts)
    influence = np.asarray(loop.dm.modes)[pupil]
    influence = influence - influence.mean(axis=0)
    shapes = influence @ np.asarray(m.modal_basis)[:, :m.n_controlled]
    fit_modes, fit_all = np.linalg.pinv(shapes), np.linalg.pinv(influence)
    loop.reset(seed)
    keys = ("reference", "fitting_all_actuators", "delayed_two_frames")
    acc = {k: [] for k in keys}
    past: list[np.ndarray] = []
    for t in range(frames):
        loop.atm.update()
        opd = np.asarray(loop.atm.OPD, dtype=float).ravel()[pupil]
        opd = opd - opd.mean()
        c = fit_modes @ opd
        past = [*past[-2:], c]  # c_{t-2}, c_{t-1}, c_t
        if t < skip:
            continue
        lagged = past[0]
        for k, r in zip(keys, (opd - shapes @ c, opd - influence @ (fit_all @ opd), opd - shapes @ lagged)):
            acc[k].append(float(np.var(r)) * 1e18)
    return {f"{k}_power_nm2": float(np.mean(v)) for k, v in acc.items()} | {"frames": frames, "skip": skip}


def summary(rec: Any, frames_from: int) -> dict[str, float]:
    r = np.asarray(rec.residual_rms_nm[frames_from:], dtype=float)
    o = np.asarray(rec.observed_power[frames_from:], dtype=float)
    return {"true_residual_power_nm2": float(np.mean(r**2)), "true_residual_rms_nm": float(np.sqrt(np.mean(r**2))),
            "observed_power_m2": float(np.mean(o)), "finite": bool(np.all(np.isfinite(r)))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--winds", type=float, default=1.0, help="factor on the tutorial's wind speeds")
    ap.add_argument("--modes", type=int, default=300)
    ap.add_argument("--frames", type=int, default=3000, help="evaluation frames")
    ap.add_argument("--skip", type=int, default=500, help="first evaluation frames left out of the means")
    ap.add_argument("--record", type=int, default=5000, help="tune_eof's integrator record")
    ap.add_argument("--po4ao", type=int, default=0, help="PO4AO's training episodes (0: not run)")
    ap.add_argument("--no-eof", action="store_true", help="leave the EOF out (its figures from an earlier run)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--probe", action="store_true", help="build the loop, time 200 frames and stop")
    ap.add_argument("--gain", type=float, help="the integrator's gain (default: po4ao.gain_search's)")
    ap.add_argument("--pol-check", type=int, default=0, metavar="FRAMES",
                    help="check the EOF's pseudo-open loop against the truth over FRAMES frames and stop")
    ap.add_argument("--no-photon-noise", action="store_true",
                    help="the pyramid's camera without photon noise (OOPAO's Poisson draws consume a number of "
                         "random numbers that depends on the flux, so two loops whose commands differ in the last "
                         "bit see different noise from that frame on; without it they stay the same)")
    ap.add_argument("--floor", action="store_true",
                    help="measure what no controller can remove on the evaluation's realisation (truth) and stop")
    ap.add_argument("--out", type=Path)
    a = ap.parse_args(argv)

    import torch
    torch.set_num_threads(1)
    import po4ao

    t0 = time.perf_counter()
    loop = OOPAOLoop(a.winds, a.modes)
    built_s = time.perf_counter() - t0
    loop.wfs.cam.photonNoise = not a.no_photon_noise
    out: dict[str, Any] = {"command": " ".join(sys.argv), "loop": loop.facts(), "winds_factor": a.winds,
                           "built_s": built_s, "photon_noise": not a.no_photon_noise,
                           "evaluation_seed": 10_000 + a.seed, "frames": a.frames, "skip": a.skip, "results": {}}
    print(json.dumps(out["loop"]), f"built in {built_s:.0f} s", flush=True)

    def save() -> None:
        if a.out:  # after every result, atomically: a run cut off keeps what it measured
            tmp = a.out.with_suffix(a.out.suffix + ".part")
            tmp.write_text(json.dumps(out, indent=1, default=str))
            tmp.replace(a.out)

    if a.floor:
        t = time.perf_counter()
        out["floor"] = floor(loop, a.frames, 10_000 + a.seed, a.skip) | {"s": time.perf_counter() - t}
        print(json.dumps(out["floor"]), flush=True)
        save()
        return 0
    if a.probe:
        loop.reset(0)
        t = time.perf_counter()
        for _ in range(200):
            loop.step(loop.command)
        print(f"open loop: {(time.perf_counter() - t) / 200 * 1e3:.1f} ms a frame, "
              f"residual {loop.diagnostics()['residual_rms_nm']:.0f} nm", flush=True)
        return 0
    t = time.perf_counter()
    gain = a.gain if a.gain is not None else float(
        po4ao.gain_search(loop, [0.2, 0.3, 0.4, 0.5, 0.6, 0.7], frames=300, seed=a.seed).gain)
    out["gain_search"] = {"gain": gain, "searched": a.gain is None, "s": time.perf_counter() - t}
    print("gain", gain, flush=True)
    if a.pol_check:
        out["pol_check"] = pol_check(loop, gain, a.pol_check, a.seed)
        print(json.dumps(out["pol_check"]), flush=True)
        save()
        return 0

    def evaluate(name: str, controller: Any) -> None:
        t = time.perf_counter()
        rec, _ = po4ao.run_loop(loop, controller, a.frames, seed=10_000 + a.seed)
        res = summary(rec, a.skip)
        res["eval_s"] = time.perf_counter() - t
        sup = getattr(controller, "supervisor", None)
        if sup is not None and hasattr(sup, "summary"):
            res["trips"] = len(sup.summary().get("trips", []))
        out["results"][name] = res
        base = out["results"]["integrator"]["true_residual_power_nm2"]
        for r in out["results"].values():
            r["power_over_integrator"] = r["true_residual_power_nm2"] / base
        print(name, json.dumps(res), flush=True)
        save()


    evaluate("integrator", po4ao.IntegratorController(loop.model, gain))

    if not a.no_eof:
        t = time.perf_counter()
        law, info = po4ao.tune_eof(loop, gain, po4ao.EOFConfig(), seed=a.seed, record_frames=a.record)
        out["eof_tuning"] = {k: v for k, v in info.items() if isinstance(v, (int, float, str, bool, list, dict))}
        out["eof_tuning"]["s"] = time.perf_counter() - t
        print("eof chosen", info.get("chosen"), flush=True)
        evaluate("eof", po4ao.LoopController(loop.model, law))

    if a.po4ao:
        # the warm-up's exploration noise in the loop's unit: 40 nm per actuator, our benches' default, in metres
        settings = po4ao.PO4AOConfig(warmup_noise=40e-9)
        ctl = po4ao.PO4AOController(loop.model, gain, settings, seed=a.seed)
        t = time.perf_counter()
        signals = loop.reset(seed=a.seed)
        ctl.reset(loop.command)
        for _ in range(a.po4ao * settings.episode_frames):
            signals = loop.step(ctl.step(signals))
        ctl.finish(signals)
        out["po4ao_training"] = {"episodes": a.po4ao, "handed_over": bool(ctl.handed_over),
                                 "s": time.perf_counter() - t}
        evaluate("po4ao", ctl.deployed())

    return 0


if __name__ == "__main__":
    raise SystemExit(main())
