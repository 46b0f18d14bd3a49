"""Seconds per PO4AO training round (dynamics + policy iterations of one episode) at the `lab` and `vlt`
grid sizes, with the presets' PO4AO parameters, on synthetic data of the right shape.

    python benchmarks/training_time.py [--device cpu|cuda] [--rounds 3] [--presets lab vlt elt] [--out NAME]

Writes benchmarks/results/training_time[_cuda].json. The paper's reference is 1.5 s per episode at VLT
scale on a laptop GPU; real time would be the 0.5 s that one 500-frame episode lasts at 1 kHz.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, write_json
from control_latency import geometry

from po4ao.config import load_config
from po4ao.control.po4ao import EpisodeBuffer, PO4AOLearner
from po4ao.loop import ActuatorGrid, ProjectionFactors


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--presets", nargs="+", default=["lab", "vlt"])
    ap.add_argument("--out", default=None, help="result file name (default training_time[_cuda].json)")
    args = ap.parse_args()
    results = []
    for preset in args.presets:
        cfg = load_config(preset).po4ao
        g = geometry(preset)
        active = g["active"]
        rng = np.random.default_rng(0)
        n_act, n_c = g["n_actuators"], g["n_controlled"]
        proj = ProjectionFactors(rng.normal(size=(n_act, n_c)).astype(np.float32) / np.sqrt(n_act),
                                 rng.normal(size=(n_c, n_act)).astype(np.float32) / np.sqrt(n_c), False)
        learner = PO4AOLearner(cfg, ActuatorGrid(active), proj, seed=0, device=args.device)
        buf = EpisodeBuffer(cfg.history_obs, cfg.history_act, cfg.ensemble_size, seed=0, device=args.device)
        T, n = cfg.episode_frames, g["grid"]
        for _ in range(2):
            buf.add_episode(rng.normal(size=(T + 1, n, n)).astype(np.float32) * active,
                            rng.normal(size=(T, n, n)).astype(np.float32) * active)
        learner.set_scale(buf.obs[0])
        learner.train_round(buf)  # warm-up of the allocator and kernels
        times, dyn, pol = [], [], []
        for _ in range(args.rounds):
            t0 = time.perf_counter()
            learner.fit_dynamics(buf)
            t1 = time.perf_counter()
            learner.improve_policy(buf)
            if args.device.startswith("cuda"):
                torch.cuda.synchronize()
            t2 = time.perf_counter()
            dyn.append(t1 - t0)
            pol.append(t2 - t1)
            times.append(t2 - t0)
        r = {"preset": preset, "grid": n, "k": cfg.history_obs, "m": cfg.history_act, "ensemble": cfg.ensemble_size,
             "filters": cfg.filters, "batch": cfg.batch_size, "dynamics_iterations": cfg.dynamics_iterations,
             "policy_iterations": cfg.policy_iterations, "planning_horizon": cfg.planning_horizon,
             "seconds_per_round_median": float(np.median(times)), "dynamics_seconds": float(np.median(dyn)),
             "policy_seconds": float(np.median(pol)), "episode_seconds_at_frame_rate": T / 1000.0,
             "device": args.device}
        print(f"{preset} ({n}x{n}): {r['seconds_per_round_median']:.2f} s per round "
              f"(dynamics {r['dynamics_seconds']:.2f} s, policy {r['policy_seconds']:.2f} s) on {args.device}")
        results.append(r)
    name = args.out or ("training_time.json" if args.device == "cpu" else "training_time_cuda.json")
    write_json(name, {"machine": machine(), "results": results})


if __name__ == "__main__":
    main()
