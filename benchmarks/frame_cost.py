"""Milliseconds per loop frame, split into atmosphere, DM, sensor, reconstruction and science path.

    python benchmarks/frame_cost.py [--presets tiny small lab vlt] [--frames 30]

Writes benchmarks/results/frame_cost.json. The calibration is built (or read from the cache) first and
its cost reported. For `elt`, pass `--presets elt`: the bench is built and one frame of each part is
timed; the calibration cost is estimated from the sensor time (2 pokes per mode) rather than run.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parent))
from _common import machine, timeit, write_json

from po4ao.config import load_config
from po4ao.sim.calibration import cache_path, get_calibration
from po4ao.sim.optics import Bench


def bench_preset(name: str, frames: int, calibrate: bool) -> dict:
    cfg = load_config(name)
    t0 = time.perf_counter()
    bench = Bench(cfg, seed=0)
    build_s = time.perf_counter() - t0
    out: dict = {"preset": name, "n_actuators": bench.n_actuators, "pupil_pixels": cfg.telescope.pupil_pixels,
                 "wfs": f"{cfg.wfs.kind} {cfg.wfs.subapertures}x{cfg.wfs.subapertures} "
                        f"mod {cfg.wfs.modulation_lambda_over_d} lambda/D x {cfg.wfs.modulation_steps}",
                 "build_seconds": build_s}
    t = [0.0]
    cmd = np.zeros(bench.n_actuators)

    def atm():
        t[0] += 1e-3
        bench.evolve_until(t[0])
        return bench.turbulence_opd()

    turb = atm()
    res = turb - bench.dm.opd(cmd)
    rng = np.random.default_rng(0)
    out["atmosphere"] = timeit(atm, frames)
    out["dm"] = timeit(lambda: bench.dm.opd(cmd), frames)
    out["sensor"] = timeit(lambda: bench.measure(res, rng), frames)
    out["science"] = timeit(lambda: bench.expose(res), max(5, frames // 3))
    out["n_signals"] = int(bench.wfs.n_signals)
    if calibrate:
        cached = cache_path(cfg).exists()
        t0 = time.perf_counter()
        cal = get_calibration(cfg, bench, progress=True)
        out["calibration_seconds"] = time.perf_counter() - t0
        out["calibration_from_cache"] = cached
        rec = cal.reconstructor
        w = bench.measure(res, rng)
        out["reconstruction"] = timeit(lambda: rec @ w, frames * 3)
        out["reconstructor_shape"] = list(rec.shape)
        out["reconstructor_dtype"] = str(rec.dtype)
    else:
        n_modes = bench.n_actuators - 1
        out["calibration_estimate_seconds"] = 2 * n_modes * out["sensor"]["median_ms"] / 1e3
        out["calibration_note"] = ("not run here: estimated as 2 pokes per KL mode; build it once on a larger "
                                   "machine with `po4ao calibrate --preset elt` and copy the FITS file into the "
                                   "cache folder")
    wfs_path = out["atmosphere"]["median_ms"] + out["dm"]["median_ms"] + out["sensor"]["median_ms"]
    if "reconstruction" in out:
        wfs_path += out["reconstruction"]["median_ms"]
    out["wfs_path_ms"] = wfs_path
    out["with_science_ms"] = wfs_path + out["science"]["median_ms"]
    print(f"{name}: {bench.n_actuators} act, WFS path {wfs_path:.1f} ms/frame "
          f"(atm {out['atmosphere']['median_ms']:.1f}, dm {out['dm']['median_ms']:.2f}, sensor "
          f"{out['sensor']['median_ms']:.1f}, rec {out.get('reconstruction', {}).get('median_ms', float('nan')):.2f})"
          f", + science {out['science']['median_ms']:.1f} ms")
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--presets", nargs="+", default=["tiny", "small", "lab", "vlt"])
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--out", default="frame_cost.json")
    args = ap.parse_args()
    results = [bench_preset(p, args.frames, calibrate=(p != "elt")) for p in args.presets]
    write_json(args.out, {"machine": machine(), "results": results})


if __name__ == "__main__":
    main()
