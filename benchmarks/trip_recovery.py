"""Does the loop survive a learned controller that goes wrong? A rogue policy under the supervisor, with and
without restoring the last good command on the trip, and with and without recapturing a lost loop.

    python benchmarks/trip_recovery.py [--preset vlt] [--modes 300 mix] [--steps-nm 50 75 100 200]
        [--action-ratios 5 2] [--restore-frames 0 10] [--recapture-frames 0] [--frames 300] [--tag NAME]

The integrator (at the preset's gain) closes the loop for ``--settle`` frames; its mean observed power is
the supervisor's integrator level. Then a rogue policy is offered: the integrator's action plus a ramp in one
controlled KL mode (``mix``: a fixed random mix of all of them), ``step`` nm RMS more every frame, the way a
policy that has learned a wrong direction walks off. The supervisor (the preset's thresholds) trips on what
it sees (each ``action_ratio``), and hands the loop to the integrator, either bumpless (``restore_frames`` 0)
or after putting the mirror back on the last good command where it has walked off (``restore_frames`` > 0).
With ``recapture_frames`` > 0, a loop the fallback has lost (its command's modes beyond ``lost_ratio`` of their usual power) is
flattened and closed again with the modulated pyramid. The same turbulence, noise and fault in every run. ``trip_frame`` counts the supervisor's frames, the settle
included (the rogue drives from frame ``settle`` on); ``residual_peak_nm`` is the largest residual of the first
30 frames after the offer; ``recovered``: the mean residual of the last 100 frames is within 10 % of the run
where the rogue never drives. Writes benchmarks/results/trip_recovery_<preset>[_<tag>].json.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, write_json

from po4ao.config import load_config
from po4ao.control.integrator import Integrator
from po4ao.control.supervisor import Supervisor, command_coefficients
from po4ao.infra.threads import apply_threads
from po4ao.run.rollout import rollout
from po4ao.sim import NM, make_env


class Rogue:
    """The integrator's action plus a ramp along ``direction`` (grid image, nm for a unit RMS)."""

    name = "rogue"

    def __init__(self, gain: float, direction: np.ndarray, step_nm: float) -> None:
        self.gain, self.direction, self.step_nm = gain, direction, step_nm
        self.version = 0

    def reset(self) -> None:
        pass

    def load(self, snapshot: object) -> None:
        self.version = int(snapshot)  # type: ignore[call-overload]

    def propose(self, obs: np.ndarray) -> np.ndarray:
        return (self.gain * obs + self.step_nm * self.direction).astype(np.float32)

    def commit(self, action: np.ndarray) -> None:
        pass

    def observe(self, obs: np.ndarray, action: np.ndarray) -> None:
        pass


def run(env, cfg, gain: float, direction: np.ndarray | None, step_nm: float, restore_frames: int,
        action_ratio: float, seed: int, settle: int, frames: int, recapture_frames: int = 0) -> dict:
    obs = env.loop.reset(seed=seed)
    sup_cfg = dataclasses.replace(cfg.supervisor, restore_frames=restore_frames, action_ratio=action_ratio,
                                  recapture_frames=recapture_frames)
    rogue = Rogue(gain, np.zeros_like(obs) if direction is None else direction, step_nm)
    sup = Supervisor(rogue, Integrator(gain), sup_cfg, cfg.dm.stroke_m / NM, cfg.loop.leak, cfg.loop.delay_frames,
                     cfg.supervisor.recapture_gain, command_coefficients(env.model))
    sup.reset(command=env.to_grid(env.loop.command))
    tel, obs = rollout(env.loop, sup, settle, obs)  # nothing offered yet: the integrator drives
    sup.primed_level = float(np.mean(np.asarray(tel.reward[settle // 3:]) * -1.0))
    if direction is not None:
        sup.offer(1)
    tel, _ = rollout(env.loop, sup, frames, obs)
    r = np.asarray(tel.residual_rms_nm)
    trip = sup.trips[0] if sup.trips else None
    return {"residual_nm": r, "trip_frame": None if trip is None else trip.frame,
            "trip_reason": None if trip is None else trip.reason, "restored": sup.restores > 0,
            "recaptures": sup.recaptures,
            "rogue_frames": int(np.sum(~np.asarray(sup.fallback_frames)))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="vlt")
    ap.add_argument("--modes", nargs="+", default=["300", "mix"])
    ap.add_argument("--steps-nm", type=float, nargs="+", default=[50, 75, 100, 200])
    ap.add_argument("--restore-frames", type=int, nargs="+", default=[0, 10])
    ap.add_argument("--action-ratios", type=float, nargs="+", default=[5.0, 2.0])
    ap.add_argument("--recapture-frames", type=int, nargs="+", default=[0])
    ap.add_argument("--tag", default="", help="suffix of the result file's name")
    ap.add_argument("--settle", type=int, default=300)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.FIELD=VALUE")
    args = ap.parse_args()
    cfg = load_config(args.preset, overrides=args.overrides)
    if max(args.recapture_frames) > cfg.supervisor.recapture_frames:  # the bench needs the modulated pyramid
        cfg = dataclasses.replace(cfg, supervisor=dataclasses.replace(cfg.supervisor,
                                                                      recapture_frames=max(args.recapture_frames)))
    apply_threads(cfg.threads)
    env = make_env(cfg, progress=True)
    k = env.calibration.controlled_modes
    gain = cfg.loop.gain
    base = run(env, cfg, gain, None, 0.0, 0, 5.0, args.seed, args.settle, args.frames)["residual_nm"]
    level = float(np.mean(base[-100:]))
    print(f"{args.preset}: no fault, {level:.1f} nm over the last 100 frames", flush=True)
    rng = np.random.default_rng(args.seed)
    rows = []
    for mode in args.modes:
        if mode == "mix":
            shape = k @ rng.normal(size=k.shape[1])
        else:
            if not mode.isdigit() or int(mode) >= k.shape[1]:
                raise SystemExit(f"--modes: {mode!r} is neither 'mix' nor a controlled mode (0..{k.shape[1] - 1})")
            shape = k[:, int(mode)]
        # a unit RMS of optical path over the pupil, as a command image in nm per nm of ramp
        rms = env.bench.rms_nm(env.bench.dm.opd(shape))
        direction = env.to_grid(shape / NM / rms)
        for step, ratio, rf, rc in itertools.product(args.steps_nm, args.action_ratios, args.restore_frames,
                                                     args.recapture_frames):
            out = run(env, cfg, gain, direction, step, rf, ratio, args.seed, args.settle, args.frames, rc)
            r = out.pop("residual_nm")
            last = float(np.mean(r[-100:]))
            row = {"mode": mode, "step_nm": step, "action_ratio": ratio, "restore_frames": rf,
                   "recapture_frames": rc, **out,
                   "residual_peak_nm": float(r[:30].max()), "residual_last100_nm": last,
                   "recovered": bool(last <= 1.1 * level)}
            rows.append(row)
            print(f"  mode {mode}, {step:g} nm/frame, action_ratio {ratio:g}, restore_frames {rf}, recapture_frames "
                  f"{rc}: trip at frame {row['trip_frame']} ({row['trip_reason']}), {out['recaptures']} recaptures, "
                  f"peak {row['residual_peak_nm']:.0f} nm, "
                  f"last 100 {last:.1f} nm: {'recovered' if row['recovered'] else 'NOT recovered'}", flush=True)
    write_json(f"trip_recovery_{args.preset}{'_' + args.tag if args.tag else ''}.json",
               {"preset": args.preset, "gain": gain, "seed": args.seed, "settle": args.settle, "frames": args.frames,
                "supervisor": dataclasses.asdict(cfg.supervisor), "no_fault_last100_nm": level, "rows": rows,
                "machine": machine()})


if __name__ == "__main__":
    main()
