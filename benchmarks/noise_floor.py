"""The sensor-noise floor of the reward: how much of the integrator's observed residual power is photon noise.

    python benchmarks/noise_floor.py [--preset small] [--magnitudes 0 5 9] [--seeds 1011 1000] [--frames 1000]

The reward is ``-||o_t||^2`` on the *measured* observation, so it counts the sensor's noise, which no
controller can remove. Per magnitude and seed, the integrator (at the gain the robustness grid searched:
0.8, 0.8, 0.5 for 0, 5, 9 mag unless ``--gains``) closes the loop for 300 frames, then for ``--frames``
frames each observation is compared with the noiseless one of the same frame. ``ceiling`` = observed
power / noise power is the reward ratio of a controller that left no residual the sensor could see: no
reward-ratio target above it can be met. Writes benchmarks/results/noise_floor.json.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, write_json

from po4ao.config import load_config
from po4ao.control.integrator import Integrator
from po4ao.infra.threads import apply_threads
from po4ao.sim import make_env

GAINS = {0: 0.8, 5: 0.8, 9: 0.5}


def measure(preset: str, magnitude: float, gain: float, seed: int, frames: int, settle: int = 300) -> dict:
    cfg = load_config(preset, None, (f"wfs.magnitude={magnitude}",))
    apply_threads(cfg.threads)
    env = make_env(cfg)
    obs = env.loop.reset(seed=seed)
    ctl = Integrator(gain)
    observed, noise = [], []
    for t in range(settle + frames):
        obs, reward, *_ = env.step(ctl.act(obs))
        if t >= settle:
            observed.append(-reward)
            noise.append(float(np.sum((obs.astype(np.float64) - env.noiseless_observation()) ** 2)))
    p, n = float(np.mean(observed)), float(np.mean(noise))
    return {"magnitude": magnitude, "gain": gain, "seed": seed, "frames": frames, "observed_power_nm2": p,
            "noise_power_nm2": n, "noise_share": n / p, "ceiling": p / n}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="small")
    ap.add_argument("--magnitudes", type=float, nargs="+", default=[0, 5, 9])
    ap.add_argument("--gains", type=float, nargs="+", default=None)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1011, 1000])
    ap.add_argument("--frames", type=int, default=1000)
    args = ap.parse_args()
    gains = args.gains or [GAINS.get(int(m), 0.5) for m in args.magnitudes]
    rows = []
    for mag, gain in zip(args.magnitudes, gains):
        for seed in args.seeds:
            r = measure(args.preset, mag, gain, seed, args.frames)
            rows.append(r)
            print(f"{args.preset} {mag:g} mag, gain {gain}, seed {seed}: noise {100 * r['noise_share']:.1f} % of the "
                  f"observed power; reward-ratio ceiling {r['ceiling']:.2f}", flush=True)
    write_json("noise_floor.json", {"preset": args.preset, "rows": rows, "machine": machine()})


if __name__ == "__main__":
    main()
