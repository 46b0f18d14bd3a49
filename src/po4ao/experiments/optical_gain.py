"""The paper's optical-gain experiment (Fig. "og"), and the bench's own modal optical gains beside it.

Per WFS wavelength (850 and 600 nm by default), in ``out/wfsNNNnm__seedS``:

1. PO4AO is trained on that bench (``trained/``, the usual training folder);
2. the integrator then drives the loop for ``eval.frames`` frames while the trained policy runs in shadow:
   it sees the same observations and the integrator's actions in its history, and what it *would* command
   is recorded, never applied. Per controlled KL mode, ``std(a_po4ao) / std(o_int)`` is PO4AO's effective
   modal gain on the integrator's loop (the paper's quantity);
3. beyond the paper (which used a semi-analytic model): the modal optical gains are measured on the bench.
   At a few closed-loop residuals, each controlled KL mode is pushed and pulled by ``probe_nm`` on top of
   the residual; the reconstructed response of that mode, over the calibrated one (1, about a flat
   wavefront), is its optical gain. A controller that compensates optical gains has its effective gain
   rising as the optical gain falls.

The report gives both per band of modes, and their ratios between the two wavelengths.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from po4ao.config import load_config
from po4ao.control.controllers import IntegratorController
from po4ao.control.po4ao import PO4AOAgent
from po4ao.control.po4ao.checkpoint import read_training, resume_state
from po4ao.experiments.grid import command_line, fmt, is_done, write_results
from po4ao.experiments.train import run_training
from po4ao.infra.io import save_npz
from po4ao.infra.threads import apply_threads
from po4ao.run.frames import Frame, run_frames
from po4ao.sim import NM, SimulatedLoop, make_loop

PAPER = ("PO4AO's modal gain std(a)/std(o) is higher at the shorter WFS wavelength, where the optical gains are "
         "lower: it compensates them (Fig. og)")
BANDS = (("low order", 0.0, 0.25), ("mid order", 0.25, 0.6), ("high order", 0.6, 1.0))
"""Bands of the controlled KL modes, as shares of their count."""


def shadow_gains(loop: SimulatedLoop, agent: PO4AOAgent, gain: float, seed: int, frames: int, settle: int,
                 probes: int, probe_nm: float) -> dict[str, np.ndarray]:
    """The integrator drives; the policy proposes in shadow. Returns per controlled mode the effective gains
    and the measured optical gains (mean over ``probes`` residual snapshots)."""
    cal = loop.calibration  # type: ignore[attr-defined]  # probes the simulated bench
    k = cal.controlled_modes
    gk = cal.gram @ k  # coefficient of a command vector on mode i: (G K)_i . v (K^T G K = I)
    grid = loop.model.grid
    signals = loop.reset(seed=seed)
    agent.reset()
    o_coef, a_coef = [], []
    probe_at = set(np.linspace(settle, settle + frames - 1, probes).astype(int).tolist())
    og = [loop.optical_gains(probe_nm * NM)] if 0 in probe_at else []

    def shadow(f: Frame) -> None:  # frame t = f.index - 1, seen after its step
        t = f.index - 1
        a_po = agent.propose(grid.to_image(f.observation))
        agent.commit(f.action)
        if t >= settle:
            o_coef.append(f.observation @ gk)
            a_coef.append(grid.to_vector(a_po) @ gk)
        if t + 1 in probe_at:  # the residual before frame t + 1's step
            og.append(loop.optical_gains(probe_nm * NM))

    run_frames(loop, IntegratorController(loop.model, gain, loop.command), settle + frames, signals, hook=shadow)
    o, a = np.asarray(o_coef), np.asarray(a_coef)
    so = o.std(axis=0)
    return {"std_obs": so, "std_po4ao": a.std(axis=0), "effective_gain": a.std(axis=0) / np.maximum(so, 1e-12),
            "optical_gain": np.mean(og, axis=0)}


def _bands(x: np.ndarray) -> dict[str, float]:
    """Median per band of modes (the first ten; then shares of the controlled modes)."""
    n = len(x)
    out = {"modes 1-10": float(np.median(x[:min(10, n)]))}
    for name, lo, hi in BANDS:
        a = int(lo * n)
        out[name] = float(np.median(x[a:max(int(hi * n), a + 1)]))
    return out


def run_optical_gain(preset: str, seeds: list[int], episodes: int, out: Path, wavelengths_nm: tuple[float, ...] = (850, 600),
                     probes: int = 3, probe_nm: float = 5.0, base_overrides: tuple[str, ...] = (),
                     cache_dir: str | None = None, progress: bool = True, config_file: str | None = None,
                     **_: Any) -> dict[str, Any]:
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for seed in seeds:
        for wl in wavelengths_nm:
            cfg = load_config(preset, config_file, (*base_overrides, f"wfs.wavelength_m={wl * 1e-9:g}"))
            apply_threads(cfg.threads)
            folder = out / f"wfs{wl:g}nm__seed{seed}"
            if not is_done(folder / "trained", cfg, episodes):
                run_training(cfg, seed, episodes, folder / "trained", cache_dir, progress, evaluate=False)
            saved = read_training(folder / "trained")
            loop = make_loop(cfg, cache_dir)
            state = resume_state(saved, loop.model)
            agent = state.agent(loop.model)
            agent.load(state.deployed())  # the version the loop would run: the verified one
            g = shadow_gains(loop, agent, state.gain, seed + cfg.eval.seed_offset, cfg.eval.frames,
                             cfg.eval.settle_frames, probes, probe_nm)
            save_npz(folder / "modal_gains.npz", g)
            rows.append({"seed": seed, "wavelength_nm": wl, "integrator_gain": state.gain,
                         "effective_gain": _bands(g["effective_gain"]), "optical_gain": _bands(g["optical_gain"]),
                         "folder": str(folder)})
            if progress:
                print(f"  {wl:g} nm seed {seed}: effective gain {rows[-1]['effective_gain']}, optical gain "
                      f"{rows[-1]['optical_gain']}", flush=True)
    frames = load_config(preset, config_file, base_overrides).po4ao.episode_frames
    res = write_results(out, {"experiment": "optical-gain", "preset": preset, "seeds": seeds, "episodes": episodes,
                              "command": command_line("optical-gain", preset, seeds, episodes, frames, base_overrides,
                                                      config_file),
                              "wavelengths_nm": list(wavelengths_nm), "probe_nm": probe_nm, "paper": PAPER,
                              "runs": rows}, _report)
    _figure(out, res)
    return res


def _report(res: dict[str, Any]) -> str:
    lines = [f"# `optical-gain` on `{res['preset']}`", "",
             (f"PO4AO trained at each WFS wavelength ({res['episodes']} episodes), then run in shadow beside the "
              f"integrator; optical gains probed with {res['probe_nm']:g} nm RMS push-pulls on the closed-loop "
              f"residual. {res['date']}, {res['machine']}. Command: `{res['command']}`."), "", f"Paper: {res['paper']}.", "",
             "| seed | WFS wavelength (nm) | band | PO4AO effective gain std(a)/std(o) | measured optical gain |",
             "|---|---|---|---|---|"]
    for r in res["runs"]:
        for band in r["effective_gain"]:
            lines.append(f"| {r['seed']} | {r['wavelength_nm']:g} | {band} | {fmt(r['effective_gain'][band])} | "
                         f"{fmt(r['optical_gain'][band])} |")
    return "\n".join(lines) + "\n"


def _figure(out: Path, res: dict[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from po4ao.experiments.report import save_figure

    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    for r in res["runs"]:
        z = np.load(Path(r["folder"]) / "modal_gains.npz")
        label = f"{r['wavelength_nm']:g} nm, seed {r['seed']}"
        ax[0].plot(z["effective_gain"], label=label)
        ax[1].plot(z["optical_gain"], label=label)
    ax[0].set(xlabel="KL mode", ylabel="std(a_PO4AO) / std(o_int)", title="PO4AO's effective modal gain")
    ax[1].set(xlabel="KL mode", ylabel="response / calibrated response", title="measured optical gain")
    for a in ax:
        a.legend()
        a.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, out / "optical_gain.png")
