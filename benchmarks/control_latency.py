"""Control-step latency at batch 1: reconstruction (C w), policy network and KL projection together.

    python benchmarks/control_latency.py [--device cpu|cuda] [--repeats 300]

Geometries are those of the `lab`, `vlt` and `elt` presets (active actuators from the DM geometry, sensor
signals from the pupil at the sensor's sampling); matrix values are random, which does not change the cost.
Writes benchmarks/results/control_latency[_cuda].json.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, timeit, write_json

from po4ao.config import load_config
from po4ao.control.po4ao import KLProjection, PO4AOAgent, Policy, RealTimePipeline
from po4ao.loop import ActuatorGrid
from po4ao.optics import active_actuators, make_pupil, valid_subapertures


def geometry(preset: str) -> dict:
    cfg = load_config(preset)
    pupil = make_pupil(cfg.telescope)
    active = active_actuators(cfg.dm, pupil).reshape(cfg.dm.actuators_across, -1)
    n_valid = int(valid_subapertures(pupil, cfg.wfs.subapertures).sum())  # the sensor's own rule
    n_signals = 2 * n_valid if cfg.wfs.signal == "slopes" else 4 * n_valid
    return {"preset": preset, "grid": int(cfg.dm.actuators_across), "n_actuators": int(active.sum()),
            "n_signals": n_signals, "n_controlled": round(cfg.loop.kl_fraction * (active.sum() - 1)),
            "k": cfg.po4ao.history_obs, "m": cfg.po4ao.history_act, "filters": cfg.po4ao.filters,
            "active": active}


def run_case(g: dict, device: torch.device, repeats: int) -> dict:
    rng = np.random.default_rng(0)
    n_act, n_c = g["n_actuators"], g["n_controlled"]
    # the cheaper of the two equal forms, as Calibration.projection_factors picks it
    complement = (n_act - n_c) < n_c
    width = n_act - n_c if complement else n_c
    left = torch.as_tensor(rng.normal(size=(n_act, width)).astype(np.float32) / np.sqrt(n_act))
    right = torch.as_tensor(rng.normal(size=(width, n_act)).astype(np.float32) / np.sqrt(width))
    idx = torch.as_tensor(np.flatnonzero(g["active"].ravel()))
    proj = KLProjection(left, right, idx, (g["grid"], g["grid"]), complement)
    policy = Policy(g["k"], g["m"], g["filters"], 3, 0.01, proj).to(device).eval()
    agent = PO4AOAgent(policy, 1.0, (g["grid"], g["grid"]), device)
    rec = (rng.normal(size=(n_act, g["n_signals"])) / np.sqrt(g["n_signals"])).astype(np.float32)  # nm per signal
    pipe = RealTimePipeline(agent, rec, ActuatorGrid(g["active"]))
    w = torch.as_tensor(rng.normal(size=g["n_signals"]).astype(np.float32), device=device)
    x = torch.zeros(1, g["k"] + g["m"], g["grid"], g["grid"], device=device)
    img = torch.zeros(1, g["grid"], g["grid"], device=device)

    def sync(fn):
        def wrapped():
            fn()
            if device.type == "cuda":
                torch.cuda.synchronize()
        return wrapped

    with torch.inference_mode():
        out = {k: v for k, v in g.items() if k != "active"}
        out["projection_form"] = "complement" if complement else "direct"
        out["projection_width"] = width
        out["full_step"] = timeit(sync(lambda: pipe(w)), repeats, warmup=20)
        out["reconstruction_only"] = timeit(sync(lambda: torch.mv(pipe.rec, w)), repeats, warmup=20)
        out["policy_network_only"] = timeit(sync(lambda: policy.net(x)), repeats, warmup=20)
        out["kl_projection_only"] = timeit(sync(lambda: proj(img)), repeats, warmup=20)
    out["device"] = str(device)
    print(f"{g['preset']} ({g['grid']}x{g['grid']}, {n_act} act, {g['n_signals']} signals) on {device}: full step "
          f"median {out['full_step']['median_ms']:.3f} ms, p99 {out['full_step']['p99_ms']:.3f} ms "
          f"(rec {out['reconstruction_only']['median_ms']:.3f}, net {out['policy_network_only']['median_ms']:.3f}, "
          f"proj {out['kl_projection_only']['median_ms']:.3f})")
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeats", type=int, default=300)
    ap.add_argument("--presets", nargs="+", default=["lab", "vlt", "elt"])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    args = ap.parse_args()
    device = torch.device(args.device)
    results = []
    geoms = [geometry(p) for p in args.presets]
    for threads in (args.threads if device.type == "cpu" else [torch.get_num_threads()]):
        torch.set_num_threads(threads)
        for g in geoms:
            r = run_case(g, device, args.repeats if g["grid"] < 100 else max(30, args.repeats // 10))
            r["torch_threads"] = threads
            results.append(r)
    name = "control_latency.json" if device.type == "cpu" else f"control_latency_{device.type}.json"
    write_json(name, {"machine": machine(), "results": results})


if __name__ == "__main__":
    main()
