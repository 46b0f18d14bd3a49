"""How often the instantaneous reference loses a frame and starts it again from the mirror's fit, and what that
changes (``po4ao.sim.loop.REFERENCE_LOST``).

    python benchmarks/reference_restarts.py [--frames 1200] [--seed 10000]

For each point the reference runs ``--frames`` frames from ``--seed`` and reports its mean true residual power
(after the evaluation's settling frames), the frames it restarted, and the mirror's fit in the controlled modes on
the same frames. Where it restarted any frame, the reference as it was before the restarts (its rounds from the
last frame's command alone) runs again on the same frames, for comparison. The points: ``tiny`` through steps of
r0 to r0 / 3 and r0 / 6 at frame 100 (and without one), the disturbance grid's ``small``, ``step``, ``combined``,
``coarse8m_step``, ``coarse8m_vibrations`` and ``coarse8m_combined``, and ``lab``. Writes
benchmarks/results/reference_restarts.json.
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


def points() -> dict[str, tuple[str, list[str]]]:
    from po4ao.config import load_config
    from po4ao.experiments.disturbances import conditions

    grid = {c.name: list(c.overrides) for c in conditions(load_config("small"))}
    r0 = load_config("tiny").atmosphere.r0_m
    out = {"tiny": ("tiny", [])}
    for factor in (3, 6):
        out[f"tiny_r0/{factor}"] = ("tiny", ["evolution.series_times_s=[0.1, 0.101]",
                                             f"evolution.series_r0_m=[{r0}, {r0 / factor}]"])
    for name in ("small", "step", "combined", "coarse8m_step", "coarse8m_vibrations", "coarse8m_combined"):
        out[name] = ("small", grid[name])
    out["lab"] = ("lab", [])
    return out


def run(preset: str, overrides: list[str], frames: int, seed: int) -> dict[str, Any]:
    from po4ao.config import load_config
    from po4ao.sim import make_loop

    loop = make_loop(load_config(preset, overrides=overrides))
    ref = loop.instantaneous()
    ref.reset(seed=seed)
    power, fit = [], []
    for _ in range(frames):
        ref.step(loop.command)
        power.append(loop.diagnostics()["residual_rms_nm"] ** 2)
        fit.append(loop.fit_floor_nm2())
    skip = min(loop.cfg.eval.settle_frames, frames // 2)
    return {"power_nm2": float(np.mean(power[skip:])), "fit_power_nm2": float(np.mean(fit[skip:])),
            "last_100_power_nm2": float(np.mean(power[-100:])), "restarts": loop.reference_restarts,
            "skip": skip}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=1200)
    ap.add_argument("--seed", type=int, default=10_000)
    a = ap.parse_args(argv)

    import torch
    torch.set_num_threads(1)
    import po4ao.sim.loop as sim_loop

    results: dict[str, Any] = {}
    for name, (preset, overrides) in points().items():
        frames = 300 if preset == "tiny" else a.frames
        t = time.perf_counter()
        sim_loop.REFERENCE_LOST = 2.0
        res = run(preset, overrides, frames, a.seed)
        if res["restarts"]:
            sim_loop.REFERENCE_LOST = float("inf")  # the rounds from the last command alone, as before
            old = run(preset, overrides, frames, a.seed)
            res["without_restarts"] = {k: old[k] for k in ("power_nm2", "last_100_power_nm2")}
            sim_loop.REFERENCE_LOST = 2.0
        res |= {"preset": preset, "overrides": overrides, "frames": frames, "s": time.perf_counter() - t}
        results[name] = res
        print(name, {k: v for k, v in res.items() if k != "overrides"}, flush=True)
    write_json("reference_restarts.json", {"seed": a.seed, "threshold": 2.0, "points": results,
                                           "machine": machine()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
