"""Solo against side by side: does a second po4ao process slow a run beyond its share of the cores?

    python benchmarks/paired_threads.py [--preset small] [--frames 300]

Times ``po4ao run --gain 0.5 --frames N`` (a) alone, (b) two at once with the project's thread pools
(``threads.simulation: 1``), and (c) two at once with the BLAS/OpenMP pools left to their defaults (one
thread per core: the 12x slowdown the guide measured). The target: each of (b) at most about twice (a).
Writes benchmarks/results/paired_threads.json.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, write_json


def _start(preset: str, frames: int, out: Path, pinned: bool) -> subprocess.Popen:
    env = dict(os.environ)
    for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env.pop(k, None)
    cmd = [sys.executable, "-m", "po4ao", "run", "--preset", preset, "--gain", "0.5", "--frames", str(frames),
           "--out", str(out), "--quiet"]
    if not pinned:  # the pools a process gets when nothing sets them: one thread per core
        n = str(os.cpu_count() or 1)
        cmd += ["--set", f"threads.simulation={n}"]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _timed(preset: str, frames: int, n: int, pinned: bool, root: Path) -> list[float]:
    t0 = time.perf_counter()
    procs = [_start(preset, frames, root / f"run{time.time_ns()}_{i}", pinned) for i in range(n)]
    out = []
    for p in procs:
        _, err = p.communicate()
        if p.returncode != 0:
            raise SystemExit(f"po4ao run failed: {err.decode()[-300:]}")
        out.append(time.perf_counter() - t0)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="small")
    ap.add_argument("--frames", type=int, default=300)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        root = Path(d)
        _timed(args.preset, 20, 1, True, root)  # the calibration is cached before anything is timed
        solo = _timed(args.preset, args.frames, 1, True, root)[0]
        paired = _timed(args.preset, args.frames, 2, True, root)
        paired_default = _timed(args.preset, args.frames, 2, False, root)
    res = {"machine": machine(), "preset": args.preset, "frames": args.frames,
           "solo_seconds": solo, "paired_seconds": paired, "paired_default_pools_seconds": paired_default,
           "paired_over_solo": max(paired) / solo, "paired_default_over_solo": max(paired_default) / solo,
           "target_paired_over_solo": 2.0}
    write_json("paired_threads.json", res)
    print(res)


if __name__ == "__main__":
    main()
