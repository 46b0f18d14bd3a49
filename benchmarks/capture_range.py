"""Capture range of the integrator: how large a kick of one KL mode the closed loop recovers from.

    python benchmarks/capture_range.py [--preset vlt] [--modes 0 2 5 30 300] [--kicks-nm 200 400 800]

The integrator (at the preset's gain) closes the loop for 200 frames, then the mirror's command is kicked
by one controlled KL mode of the given RMS (a unit KL coefficient is 1 m RMS) and the loop runs on for
``--frames`` (the kick reaches the mirror through the loop's delay, so ``residual_peak_nm`` is the largest
residual of the first 10 frames). A non-modulated pyramid is linear over a small range only: past it the measurement saturates
and the loop may not come back. ``recovered``: the mean residual of the last 100 frames is within 10 % of
the same run without a kick. Writes benchmarks/results/capture_range_<preset>.json.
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
from po4ao.run.rollout import rollout
from po4ao.sim import make_env


def after_kick(env, gain: float, shape: np.ndarray, seed: int, frames: int) -> np.ndarray:
    obs = env.loop.reset(seed=seed)
    _, obs = rollout(env.loop, Integrator(gain), 200, obs)
    env.kick(shape)
    tel, _ = rollout(env.loop, Integrator(gain), frames, obs)
    return np.asarray(tel.residual_rms_nm)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="vlt")
    ap.add_argument("--modes", type=int, nargs="+", default=[0, 2, 5, 30, 300])
    ap.add_argument("--kicks-nm", type=float, nargs="+", default=[200, 400, 800])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--seed", type=int, default=5)
    args = ap.parse_args()
    cfg = load_config(args.preset)
    apply_threads(cfg.threads)
    env = make_env(cfg, progress=True)
    k = env.calibration.controlled_modes
    gain = cfg.loop.gain
    base = after_kick(env, gain, np.zeros(k.shape[0]), args.seed, args.frames)
    level = float(np.mean(base[-100:]))
    rows = []
    for mode in args.modes:
        if mode >= k.shape[1]:
            raise SystemExit(f"--modes: {mode} is not a controlled mode (0..{k.shape[1] - 1})")
        for kick in args.kicks_nm:
            r = after_kick(env, gain, k[:, mode] * kick, args.seed, args.frames)  # nm
            last = float(np.mean(r[-100:]))
            rows.append({"mode": mode, "kick_nm": kick, "residual_peak_nm": float(r[:10].max()),
                         "residual_at_100_nm": float(np.mean(r[80:120])), "residual_last100_nm": last,
                         "recovered": bool(last <= 1.1 * level)})
            print(f"{args.preset}: KL mode {mode}, kick {kick:g} nm -> {last:.1f} nm after {args.frames} frames "
                  f"(no kick: {level:.1f}); {'recovered' if rows[-1]['recovered'] else 'NOT recovered'}", flush=True)
    write_json(f"capture_range_{args.preset}.json", {"preset": args.preset, "gain": gain, "seed": args.seed,
                                                     "frames": args.frames, "no_kick_last100_nm": level,
                                                     "rows": rows, "machine": machine()})


if __name__ == "__main__":
    main()
