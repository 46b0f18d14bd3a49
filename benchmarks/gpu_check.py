"""The GPU check: one short prepared script (under 8 minutes) for a machine with a CUDA device.

    python benchmarks/gpu_check.py [--budget 420] [--device cuda]

Measures, on the GPU, the seconds of one PO4AO training round (the presets' dynamics and policy iterations on
synthetic episodes of the right shape) at ``vlt`` and ``elt`` size, and the control-step latency at batch 1 (eager
PyTorch, the pipeline the loop runs) at ``lab``, ``vlt`` and ``elt`` size, each part in its own process with a share
of ``--budget`` seconds. Writes ``benchmarks/results/training_time_cuda.json``, ``control_latency_cuda.json`` and
``gpu_check.json`` (what ran, how long, and each part's exit status). On a machine without CUDA it says so and
exits 1 without measuring anything (``--device cpu`` runs the same parts on the CPU, as a dry run).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _common import machine, write_json


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--budget", type=float, default=420.0, help="seconds for all parts together")
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--suffix", default=None, help="result files' suffix (default: the device type)")
    args = ap.parse_args()
    import torch

    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print("gpu_check: torch sees no CUDA device here; nothing measured (GPU numbers stay unmeasured)")
        return 1
    suffix = args.suffix or args.device.split(":")[0]
    parts = [
        ("training_time", [sys.executable, str(HERE / "training_time.py"), "--device", args.device, "--rounds", "3",
                           "--presets", "vlt", "elt", "--out", f"training_time_{suffix}.json"], 0.5),
        ("control_latency", [sys.executable, str(HERE / "control_latency.py"), "--device", args.device,
                             "--steps", "20000", "--elt-steps", "2000", "--presets", "lab", "vlt", "elt",
                             "--out", f"control_latency_{suffix}.json"], 0.5),
    ]
    report = {"machine": machine(), "device": args.device, "budget_s": args.budget, "parts": []}
    for name, cmd, share in parts:
        t0 = time.perf_counter()
        try:
            rc = subprocess.run(cmd, check=False, timeout=share * args.budget).returncode
        except subprocess.TimeoutExpired:
            rc = 124
        seconds = time.perf_counter() - t0
        print(f"gpu_check: {name}: exit {rc} in {seconds:.0f} s")
        report["parts"].append({"name": name, "command": cmd[1:], "exit": rc, "seconds": seconds})
    results = HERE / "results"
    for name in (f"training_time_{suffix}.json", f"control_latency_{suffix}.json"):
        if (results / name).exists():
            report[name] = json.loads((results / name).read_text())
    write_json(f"gpu_check_{suffix}.json" if suffix != "cuda" else "gpu_check.json", report)
    return 0 if all(p["exit"] == 0 for p in report["parts"]) else 2


if __name__ == "__main__":
    sys.exit(main())
