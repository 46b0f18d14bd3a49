"""Hardware in the loop on this machine: `po4ao hil` runs (the bench and the controller in two processes, talking
through shared memory), and what each costs in loop latency, jitter and missed frames.

    python benchmarks/hil_latency.py [--cases tiny:integrator:0 small:po4ao:50 ...] [--frames N] [--out NAME]

A case is PRESET:CONTROLLER:RATE_HZ[:FRAMES[:emulated]] (0: lock-step; FRAMES: default --frames; ``emulated``: the
bench's linear emulation, ``serve-bench --emulated``). CONTROLLER ``po4ao-step``: the npz step given by ``--step``,
under its supervisor, in numpy alone; ``po4ao-streamed``: PO4AO trained from scratch with the numpy frame and its
learner in a process of its own fed by the telemetry ring (``control --numpy-frame``). The integrator gain (PO4AO's
base and fallback) is the tuned one where it is known (--gain PRESET=G; `small`: 0.897, its gain search's choice),
else the configuration's loop.gain. Writes benchmarks/results/hil_latency.json with each case's
`hil.json` headline (and the load average when it ran: this 2-core machine is shared, say so beside a number).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, write_json

DEFAULT = ["tiny:integrator:0", "tiny:integrator:100", "tiny:po4ao:100", "small:integrator:0", "small:integrator:40",
           "small:po4ao:40:9000"]


def _quarters(path: Path) -> dict[str, list[float]] | None:
    """The run by quarters, from the bench's record: missed frames (fraction) and the true residual (nm RMS)."""
    import numpy as np

    if not path.is_file():
        return None
    rec = np.load(path)
    missed, rms = rec["missed"][:-1], rec["residual_rms_nm"]
    q = [slice(i * len(missed) // 4, (i + 1) * len(missed) // 4) for i in range(4)]
    return {"missed_fraction": [float(np.mean(missed[s])) for s in q],
            "residual_rms_nm": [float(np.nanmean(rms[s])) for s in q],
            "missed_in_first_10000": int(missed[:10000].sum())}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", nargs="+", default=DEFAULT)
    ap.add_argument("--frames", type=int, default=3000)
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="passed to every run")
    ap.add_argument("--gain", nargs="*", default=["small=0.897"], metavar="PRESET=G")
    ap.add_argument("--out", default="hil_latency.json")
    ap.add_argument("--realtime", action="store_true", help="every case with `hil --realtime` (pinned, SCHED_FIFO)")
    ap.add_argument("--realtime-cpus", default=None, metavar="BENCH,CONTROLLER",
                    help="with --realtime: `hil --realtime-cpus` (e.g. 0,0 with --set runtime.learner_cpus=[1])")
    ap.add_argument("--emulation-frames", type=int, default=None,
                    help="emulated cases: the turbulence series' length (a longer run plays it back and forth)")
    ap.add_argument("--step", default=None, help="the npz step of the po4ao-step cases (benchmarks/emulated_validation.py --export-step)")
    args = ap.parse_args()
    gains = dict(g.split("=") for g in args.gain)
    results = []
    for case in args.cases:
        preset, controller, rate, *rest = case.split(":")
        frames = int(rest[0]) if rest and rest[0] else args.frames
        emulated = "emulated" in rest[1:]
        extra = (["--emulated"] if emulated else []) + (["--realtime"] if args.realtime else []) \
            + (["--realtime-cpus", args.realtime_cpus] if args.realtime_cpus else [])
        if emulated and args.emulation_frames:
            extra += ["--emulation-frames", str(args.emulation_frames)]
        if controller == "po4ao-step":  # the exported npz step under its supervisor: no torch in the controller
            if not args.step:
                raise SystemExit(f"{case}: needs --step FILE.npz")
            controller, extra = "po4ao", [*extra, "--step", str(Path(args.step).resolve())]
        elif controller == "po4ao-streamed":  # the numpy frame, the learner in its own process fed by telemetry
            controller, extra = "po4ao", [*extra, "--numpy-frame"]
        with tempfile.TemporaryDirectory() as d:
            out = Path(d) / "hil"
            load0 = os.getloadavg()
            t0 = time.perf_counter()
            cmd = [sys.executable, "-m", "po4ao", "hil", "--preset", preset, "--controller", controller, "--frames",
                   str(frames), "--rate-hz", rate, "--out", str(out), "--quiet",
                   *(["--gain", gains[preset]] if preset in gains else []), *extra,
                   *[x for o in args.overrides for x in ("--set", o)]]
            r = subprocess.run(cmd, check=False, capture_output=True, text=True)
            if r.returncode != 0:
                print(f"{case}: failed ({r.returncode}): {r.stderr.strip()[-400:]}")
                continue
            h = json.loads((out / "hil.json").read_text())
            quarters = _quarters(out / "bench" / "bench_telemetry.npz")
        keep = {k: h[k] for k in ("clock", "latency_ms", "jitter", "missed_frames", "missed_fraction", "overruns",
                                  "achieved_rate_hz", "controller_compute_ms", "frames_skipped_by_controller",
                                  "residual_rms_nm", "residual_rms_nm_last_quarter", "events")}
        keep["emulated"] = emulated
        keep["increments_amended"] = h["control"].get("increments_amended")
        keep["by_quarter"] = quarters
        keep["scheduling"] = h.get("scheduling")
        keep["torch_in_controller"] = h.get("torch_in_controller")
        if h["control"].get("supervisor"):
            sup = h["control"]["supervisor"]
            keep["supervisor"] = {"trips": [t["reason"] for t in sup["trips"]], "fallback_frames": sup["fallback_frames"],
                                  "frames": sup["frames"], "recoveries": sup["recoveries"]}
        learner = h.get("learner")
        if learner:
            rep = learner.get("report") or {}
            rounds = rep.get("rounds", [])
            keep["learner"] = {"episodes_kept": rep.get("episodes_kept"), "episodes_trained": rep.get("episodes_trained"),
                               "rounds_trained": rep.get("rounds_trained"),
                               "frames_lost": rep.get("frames_lost"), "episodes_dropped": rep.get("episodes_dropped"),
                               "round_seconds_median": rep.get("round_seconds_median"),
                               "round_seconds": [r["seconds"] for r in rounds],
                               "round_episodes": [r.get("episodes", 1) for r in rounds],
                               "handover_round": next(({"seconds": r["seconds"], "episode": r["episode"]}
                                                       for r in rounds if r.get("handover")), None),
                               "published": rep.get("published"),
                               "offer_lag_frames": learner.get("offer_lag_frames"),
                               "drive_lag_frames": learner.get("drive_lag_frames"), "exit_code": learner.get("exit_code")}
            keep["frames_by_policy"] = h["control"]["supervisor"]["frames_by_policy"]
        po = h["control"].get("po4ao")
        if po:
            keep["po4ao"] = {k: po[k] for k in ("frames_by_policy", "frames_by_integrator", "handed_over",
                                                "policy_version", "episodes_done")}
        results.append({"case": case, "preset": preset, "controller": controller, "rate_hz": float(rate),
                        "gain": float(gains[preset]) if preset in gains else None,
                        "frames": frames, "seconds": time.perf_counter() - t0,
                        "load_average_before": load0, "load_average_after": os.getloadavg(), **keep})
        lat, per = keep["latency_ms"], keep["jitter"]["period_ms"]
        print(f"{case}: latency median {lat['median']:.3f} p99 {lat['p99']:.3f} worst {lat['worst']:.3f} ms; period "
              f"std {keep['jitter']['period_std_ms']:.3f} worst {per['worst']:.2f} ms; missed {keep['missed_frames']} "
              f"({100 * keep['missed_fraction']:.2f} %), overruns {keep['overruns']}; residual "
              f"{keep['residual_rms_nm']:.1f} nm (last quarter {keep['residual_rms_nm_last_quarter']:.1f})" + (f"; policy drove {po['frames_by_policy']}" if po else ""),
              flush=True)
        write_json(args.out, {"machine": machine(), "results": results})  # after every case: a long run keeps its cases


if __name__ == "__main__":
    main()
