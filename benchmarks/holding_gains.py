"""Does any integrator gain hold a disturbance point's loop? The integrator alone, at a few gains, on one point of
``po4ao experiment disturbances`` and one seed: the evaluation that the grid runs (its seed, settling and evaluated
frames, the same turbulence and noise), with the seeing the point's walks and change give that seed.

    python benchmarks/holding_gains.py [--point coarse8m_combined_repeated] [--seeds 1] [--gains 0.4 0.6 0.92]
        [--set wfs.modulation_lambda_over_d=5 ...] [--tag NAME]

Per seed: r0 over the evaluation's frames before and after the change (mean, least; from the point's evolution
alone, no optics), and per gain the true residual power over the evaluation, before and after the change, and in
20-frame blocks. A gain that holds the loop after the change stays near the reference; when every gain climbs
away from it the conditions are past what the sensor closes on, whatever the controller. ``--set`` changes the
bench (a wider modulation, say) on top of the point's overrides. Writes
benchmarks/results/holding_gains_<point>[_<tag>].json.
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

from po4ao.config import Config, ThreadsConfig, changed_config, load_config
from po4ao.experiments.disturbances import conditions, step_frame
from po4ao.experiments.registry import Setup, build
from po4ao.infra.threads import apply_threads
from po4ao.run.rollout import BLOCK, evaluate, summarise
from po4ao.sim import make_loop
from po4ao.sim.optics.evolution import Evolution


def point_config(point: str, extra: list[str]) -> Config:
    cfg = load_config("small")
    points = {c.name: c for c in conditions(cfg)}
    if point not in points:
        raise SystemExit(f"--point: no point {point!r}; choose from {', '.join(points)}")
    return changed_config(cfg, None, (*points[point].overrides, *extra), allowed=("",))


def seeing(cfg: Config, eval_seed: int, change: int) -> dict[str, Any]:
    """r0 (m) over the evaluation's frames (its settling ones first), before and after frame ``change``."""
    ev = Evolution(cfg.evolution, cfg.atmosphere, cfg.loop.frame_rate_hz, eval_seed)
    r0 = np.empty(cfg.eval.settle_frames + cfg.eval.frames)
    for k in range(r0.size):
        ev.evolve_until(k / cfg.loop.frame_rate_hz)
        r0[k] = ev.r0_m()
    out = {}
    for name, part in (("before", r0[:change]), ("after", r0[change:])):
        if part.size:
            out[name] = {"r0_mean_m": float(part.mean()), "r0_least_m": float(part.min())}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--point", default="coarse8m_combined_repeated")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1])
    ap.add_argument("--gains", type=float, nargs="+", default=[0.4, 0.6, 0.92])
    ap.add_argument("--set", dest="extra", action="append", default=[], metavar="SECTION.FIELD=VALUE")
    ap.add_argument("--tag", default="")
    args = ap.parse_args()
    apply_threads(ThreadsConfig(simulation=1, training=1))
    cfg = point_config(args.point, args.extra)
    loop = make_loop(cfg)
    changes = bool(cfg.evolution.series_times_s)
    # evaluated frames before the change, as the grid's report counts them
    at = step_frame(cfg) - cfg.eval.settle_frames if changes else cfg.eval.frames
    runs = []
    for seed in args.seeds:
        eval_seed = seed + cfg.eval.seed_offset
        run: dict[str, Any] = {"seed": seed, "eval_seed": eval_seed,
                               "seeing": seeing(cfg, eval_seed, cfg.eval.settle_frames + at), "gains": {}}
        for gain in args.gains:
            t0 = time.perf_counter()
            ctrl = build("integrator", Setup(gain, loop, cfg, seed, False, record=None))
            tel = evaluate(loop, ctrl, eval_seed, cfg.eval.frames, cfg.eval.settle_frames, gain, False)
            s = summarise(tel, loop)
            blocks = [float(b) for b in s["residual_power_nm2_by_20_frames"]]
            k = at // BLOCK
            run["gains"][f"{gain:g}"] = {
                "residual_power_nm2": float(s["residual_power_nm2"]),
                "before_change_nm2": float(np.mean(blocks[:k])) if k else None,
                "after_change_nm2": float(np.mean(blocks[k:])) if changes else None,
                "residual_power_nm2_by_20_frames": blocks, "seconds": time.perf_counter() - t0}
            g = run["gains"][f"{gain:g}"]
            print(f"seed {seed} gain {gain:g}: {g['residual_power_nm2']:,.0f} nm^2"
                  + (f" (before the change {g['before_change_nm2']:,.0f}, after {g['after_change_nm2']:,.0f})"
                     if changes else "") + f", {g['seconds']:.0f} s", flush=True)
        runs.append(run)
    name = f"holding_gains_{args.point}" + (f"_{args.tag}" if args.tag else "") + ".json"
    write_json(name, {"benchmark": "holding_gains", "point": args.point, "extra_overrides": args.extra,
                      "evaluated_frames_before_change": at, "runs": runs, "machine": machine(),
                      "command": "python benchmarks/holding_gains.py " + " ".join(sys.argv[1:])})


if __name__ == "__main__":
    main()
