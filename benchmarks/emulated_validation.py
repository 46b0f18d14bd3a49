"""The emulated loop against the full bench it was recorded from, on the same turbulence and seeds.

    python benchmarks/emulated_validation.py [--preset small] [--seeds 0 1] [--episodes 10] [--gain G]

For each seed, on the full bench (:class:`~po4ao.sim.SimulatedLoop`) and on its linear emulation
(:class:`~po4ao.sim.emulated.EmulatedLoop`, its turbulence recorded from the same screens):

* the integrator at one gain, the true residual over the evaluation run;
* PO4AO trained through the public API (``PO4AOController.step``, warm-up and ``--episodes`` policy episodes) on a
  training turbulence (seed ``s``), then its deployed policy against the integrator on an evaluation turbulence
  (seed ``s + 100``): the gain is the integrator's true residual power over PO4AO's.

Writes ``benchmarks/results/emulated_validation_<preset>.json``: each number on both loops and their ratio (the
issue's bar: the integrator's residual and PO4AO's gain each within 10 %).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, write_json


def _true_power(loop, controller, frames: int, seed: int, skip: int) -> float:
    import po4ao

    rec, _ = po4ao.run_loop(loop, controller, frames, seed=seed)
    r = np.asarray(rec.residual_rms_nm[skip:])
    return float(np.mean(r**2))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="small")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--episodes", type=int, default=10, help="policy episodes after the warm-up")
    ap.add_argument("--gain", type=float, default=None, help="the integrator's gain (default: loop.gain)")
    ap.add_argument("--eval-frames", type=int, default=1000)
    ap.add_argument("--full-from", default=None, metavar="JSON",
                    help="take the full bench's rows from this earlier result (the same preset, seeds and protocol: "
                         "the full bench does not depend on the emulation)")
    ap.add_argument("--export-step", default=None, metavar="FILE.npz",
                    help="export the last seed's emulated-trained policy as an npz step with its supervisor")
    args = ap.parse_args()
    import json

    earlier = {c["seed"]: c["full"] for c in json.loads(Path(args.full_from).read_text())["cases"]} \
        if args.full_from else {}

    from threadpoolctl import threadpool_limits

    import po4ao
    from po4ao.config import load_config
    from po4ao.infra.threads import apply_threads
    from po4ao.sim import make_loop
    from po4ao.sim.emulated import EmulatedLoop, get_emulation

    cfg = load_config(args.preset)
    apply_threads(cfg.threads)
    threadpool_limits(1)
    gain = args.gain if args.gain is not None else cfg.loop.gain
    pc = cfg.po4ao
    train_frames = (pc.warmup_episodes + args.episodes) * pc.episode_frames
    full = make_loop(cfg)
    model = full.model
    skip = args.eval_frames // 4
    cases = []
    for seed in args.seeds:
        t0 = time.perf_counter()
        train_emu = EmulatedLoop(model, get_emulation(full, train_frames + 1, seed))
        eval_emu = EmulatedLoop(model, get_emulation(full, args.eval_frames + 1, seed + 100))
        record_s = time.perf_counter() - t0
        row: dict = {"seed": seed, "emulation_record_s": record_s}
        for name, train_loop, eval_loop in (("full", full, full), ("emulated", train_emu, eval_emu)):
            if name == "full" and seed in earlier:
                row[name] = {**earlier[seed], "from": args.full_from}
                print(seed, name, row[name], flush=True)
                continue
            t0 = time.perf_counter()
            integ = _true_power(eval_loop, po4ao.IntegratorController(model, gain), args.eval_frames, seed + 100,
                                skip)
            ctl = po4ao.PO4AOController(model, gain, config=pc, supervisor=cfg.supervisor, seed=seed)
            po4ao.run_loop(train_loop, ctl, train_frames, seed=seed)
            trained_s = time.perf_counter() - t0
            learned = _true_power(eval_loop, ctl.deployed(), args.eval_frames, seed + 100, skip)
            row[name] = {"integrator_rms_nm": float(np.sqrt(integ)), "po4ao_rms_nm": float(np.sqrt(learned)),
                         "po4ao_gain": integ / learned, "seconds": time.perf_counter() - t0,
                         "training_s": trained_s, "trips": len(ctl.supervisor.trips)}
            print(seed, name, row[name], flush=True)
            if name == "emulated" and args.export_step:
                ctl.export(args.export_step, "npz")
                row["exported_step"] = args.export_step
        row["integrator_ratio"] = row["emulated"]["integrator_rms_nm"] / row["full"]["integrator_rms_nm"]
        row["gain_ratio"] = row["emulated"]["po4ao_gain"] / row["full"]["po4ao_gain"]
        cases.append(row)
    out = {"preset": args.preset, "gain": gain, "episodes": args.episodes, "train_frames": train_frames,
           "eval_frames": args.eval_frames, "eval_skip": skip, "cases": cases,
           "integrator_ratio_mean": float(np.mean([c["integrator_ratio"] for c in cases])),
           "gain_ratio_mean": float(np.mean([c["gain_ratio"] for c in cases])),
           "command": " ".join(["python", "benchmarks/emulated_validation.py", *sys.argv[1:]]),
           "machine": machine(), "note": "2 shared cores; nothing else ran beside it unless said in the note"}
    write_json(f"emulated_validation_{args.preset}.json", out)
    print({k: out[k] for k in ("integrator_ratio_mean", "gain_ratio_mean")})


if __name__ == "__main__":
    main()
