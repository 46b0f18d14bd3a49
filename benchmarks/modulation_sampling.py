"""How many positions a simulated modulation needs: the modulated pyramid's tip reading against a tilt, for a few
numbers of positions on the modulation circle, on each pyramid we run.

    python benchmarks/modulation_sampling.py [--steps 8 12 20 32 48 64]

A real modulator sweeps its circle within the exposure; the simulation averages ``wfs.modulation_steps`` images at
points of that circle. Geometric optics gives the continuous sweep's tip signal: (2 / pi) arcsin(a / r) for a tilt of
a lambda/D at radius r, flat past a = r. In units of its small-signal slope the signal reads a tilt "as a", and
saturates at r pi / 2. Per sensor and number of positions: the positions' spacing on the circle (lambda/D), the
small-signal slope (the signal's norm per lambda/D of tip), the reading at 0.5 r, r and 2 r lambda/D, and the most it
reads (``saturated``; r pi / 2 for the continuous sweep). Too few positions read a smaller range: on the coarse 8 m
pyramid at 3 lambda/D, 20 of them read a tilt to 3.2 lambda/D and 48 to 4.1, and the disturbance grid's
``coarse8m_combined`` loses its loop after the step at 20 and holds it at 32 and 48 (docs/concepts/benches.md).
Writes benchmarks/results/modulation_sampling.json.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, write_json


def sensors() -> dict[str, tuple[str, list[str]]]:
    from po4ao.experiments.geometry import coarse

    return {"tiny": ("tiny", []), "small": ("small", []), "lab": ("lab", []),
            "coarse8m": ("small", list(coarse(1.0)))}


def tip_reading(preset: str, overrides: list[str], steps: int, amps: np.ndarray) -> dict[str, Any]:
    from po4ao.config import load_config
    from po4ao.sim.optics import Bench

    cfg = load_config(preset, overrides=[*overrides, f"wfs.modulation_steps={steps}"])
    bench = Bench(cfg, with_science=False)
    tip = cfg.wfs.wavelength_m * np.asarray(bench.pupil.grid.x) / cfg.telescope.diameter_m  # 1 lambda/D

    def signal(a: float) -> np.ndarray:
        return np.asarray(bench.measure(a * tip, None), dtype=np.float64)

    small = signal(0.05) - signal(-0.05)
    slope = float(np.linalg.norm(small) / 0.1)
    unit = small / np.linalg.norm(small)
    flat = signal(0.0)
    reading = [float(unit @ (signal(a) - flat)) / slope for a in amps]
    r = cfg.wfs.modulation_lambda_over_d
    return {"modulation_lambda_over_d": r, "steps": steps, "spacing_lambda_over_d": 2 * np.pi * r / steps,
            "slope_per_lambda_over_d": slope, "reading_lambda_over_d": dict(zip((f"{a:g}" for a in amps), reading)),
            "saturated": max(reading), "continuous_saturated": r * np.pi / 2}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, nargs="+", default=[8, 12, 20, 32, 48, 64])
    args = ap.parse_args()
    from po4ao.config import load_config

    out: dict[str, Any] = {"benchmark": "modulation_sampling", "machine": machine(), "sensors": {}}
    t0 = time.perf_counter()
    for name, (preset, overrides) in sensors().items():
        r = load_config(preset, overrides=overrides).wfs.modulation_lambda_over_d
        if r <= 0:
            continue
        amps = np.array([0.5 * r, r, 2 * r])
        rows = []
        for steps in args.steps:
            row = tip_reading(preset, overrides, steps, amps)
            rows.append(row)
            print(f"{name:9s} r {r:g}  {steps:3d} positions ({row['spacing_lambda_over_d']:.2f} lambda/D apart): "
                  f"slope {row['slope_per_lambda_over_d']:.3f}, reads {row['saturated']:.2f} at most "
                  f"(continuous {row['continuous_saturated']:.2f})", flush=True)
        out["sensors"][name] = rows
    out["wall_seconds"] = time.perf_counter() - t0
    write_json("modulation_sampling.json", out)


if __name__ == "__main__":
    main()
