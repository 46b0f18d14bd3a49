"""Train PO4AO on a preset's emulated loop (through the public API) and export its npz step with the supervisor.

    python benchmarks/emulated_step.py [--preset small] [--episodes 10] [--gain G] [--seed 0] --out FILE.npz

The step a 1 kHz run drives (``benchmarks/hil_latency.py``, case controller ``po4ao-step``): trained on the same
emulation the served bench plays (seed ``--seed``'s turbulence, recorded from the bench's screens), so that the
policy meets the loop it learned. Prints the training's trips and the deployed policy's true residual against the
integrator's on seed ``--seed + 100``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="small")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--gain", type=float, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()

    import po4ao
    from po4ao.config import load_config
    from po4ao.infra.threads import apply_threads
    from po4ao.sim import make_loop
    from po4ao.sim.emulated import EmulatedLoop, get_emulation

    cfg = load_config(args.preset)
    apply_threads(cfg.threads)
    gain = args.gain if args.gain is not None else cfg.loop.gain
    pc = cfg.po4ao
    frames = (pc.warmup_episodes + args.episodes) * pc.episode_frames
    full = make_loop(cfg)
    loop = EmulatedLoop(full.model, get_emulation(full, frames + 1, args.seed, progress=True))
    t0 = time.perf_counter()
    ctl = po4ao.PO4AOController(full.model, gain, config=pc, supervisor=cfg.supervisor, seed=args.seed)
    po4ao.run_loop(loop, ctl, frames, seed=args.seed, progress=True)
    print(f"trained {frames} frames in {time.perf_counter() - t0:.0f} s; trips {len(ctl.supervisor.trips)}; "
          f"handed over {ctl.state.handed_over}")
    held = EmulatedLoop(full.model, get_emulation(full, 2001, args.seed + 100))
    power = {}
    for name, c in (("integrator", po4ao.IntegratorController(full.model, gain)), ("po4ao", ctl.deployed())):
        rec, _ = po4ao.run_loop(held, c, 2000, seed=args.seed + 100)
        power[name] = float(np.mean(np.square(rec.residual_rms_nm[500:])))
    print(f"held-out true residual: integrator {np.sqrt(power['integrator']):.1f} nm, po4ao "
          f"{np.sqrt(power['po4ao']):.1f} nm ({power['integrator'] / power['po4ao']:.2f}x less power)")
    result = ctl.export(args.out, "npz")
    print(f"exported policy v{result.version} to {result.path}")


if __name__ == "__main__":
    main()
