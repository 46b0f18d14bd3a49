"""Cost of the EOF predictor: the control step (POL estimate, prediction, command) and a refit.

    python benchmarks/eof_cost.py [--repeats 200]

Geometries are those of the `small`, `lab` and `vlt` presets (controlled modes from the DM geometry and
``loop.kl_fraction``). Matrix values are random, which does not change the cost. The refit uses a buffer of
``eof.buffer_frames`` frames: the full filter (every mode from every mode) and the banded one (``neighbours=5``).
The ``vibration`` case adds the vibration-aware Kalman filter on tip and tilt (four lines each, the most the
tuner puts there by default). Writes benchmarks/results/eof_cost.json.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, timeit, write_json
from control_latency import geometry

from po4ao.control.eof import EOFLaw, LinearPredictor, fit_predictor
from po4ao.control.modal import ModalBasis
from po4ao.control.vibration import Line, ModeModel, VibrationPredictor
from po4ao.loop import ActuatorGrid


def shaken(frame_rate_hz: float = 1000.0) -> VibrationPredictor:
    lines = tuple(Line(f, 0.01, 10.0) for f in (18.0, 27.0, 47.0, 95.0))
    return VibrationPredictor([ModeModel(frame_rate_hz, 0.99, 1.0, 1.0, lines)] * 2, 2)


def run_case(preset: str, history: int, repeats: int, fit: bool, vibration: bool = False) -> dict:
    g = geometry(preset)
    rng = np.random.default_rng(0)
    n_act, n_c = g["n_actuators"], g["n_controlled"]
    modes = rng.normal(size=(n_act, n_c)) / np.sqrt(n_act)
    basis = ModalBasis(modes, np.linalg.pinv(modes), ActuatorGrid(g["active"]))
    weights = rng.normal(size=(n_c, n_c * history)) / (n_c * history)
    ctrl = EOFLaw(basis, LinearPredictor(weights, history, 2, 1e-4), 0.5, 2, 1.0, refit_every_frames=0,
                  vibration=shaken() if vibration else None)
    obs = rng.normal(size=(g["grid"], g["grid"])).astype(np.float32) * g["active"]
    for _ in range(history):
        ctrl.act(obs)
    out = {"preset": preset, "n_controlled": n_c, "history": history, "vibration": vibration,
           "act": timeit(lambda: ctrl.act(obs), repeats)}
    if fit:
        pol = rng.normal(size=(5000, n_c))
        for neighbours in (0, 5):
            t0 = time.perf_counter()
            fit_predictor(pol, history, 2, 1e-4, neighbours)
            out[f"fit_seconds_neighbours_{neighbours}"] = time.perf_counter() - t0
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=200)
    args = ap.parse_args()
    cases = [run_case("small", 2, args.repeats, fit=True), run_case("small", 2, args.repeats, fit=False, vibration=True),
             run_case("lab", 2, args.repeats, fit=True),
             run_case("vlt", 2, args.repeats, fit=False), run_case("vlt", 5, args.repeats, fit=False)]
    for c in cases:
        fits = ", ".join(f"{k}={v:.2f}" for k, v in c.items() if k.startswith("fit"))
        print(f"{c['preset']:6s} {c['n_controlled']:5d} modes, history {c['history']}"
              f"{' + vibration filter' if c['vibration'] else ''}: act median "
              f"{c['act']['median_ms']:.3f} ms, p99 {c['act']['p99_ms']:.3f} ms {fits}")
    write_json("eof_cost.json", {"machine": machine(), "cases": cases})


if __name__ == "__main__":
    main()
