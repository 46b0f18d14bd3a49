"""The paper's Table 3: eleven three-layer CNN designs (filters, history ``k = m``), each trained from scratch
with the same PO4AO parameters on the same bench and seeds.

Per design: Strehl and reward ratio from the final evaluation (1000 frames by default, the paper's "last
1000 steps"), PO4AO training seconds per episode, and the policy network's inference time at batch 1 on
the ``vlt`` and ``elt`` actuator grids (41x41 and 121x121), measured here on this machine's CPU with torch's
current thread count. The paper's inference times are on a laptop GPU (Quadro RTX 3000), so only their
growth with filters and history compares; ``benchmarks/control_latency.py --device cuda`` is the GPU view.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from po4ao.config import load_config
from po4ao.control.po4ao.models import EnsembleConv
from po4ao.experiments.grid import Condition, fmt, run_grid, select


@dataclass(frozen=True)
class Design:
    name: str
    filters: int
    history: int
    """k = m, past observations and past actions."""
    paper_inference_ms: str
    """VLT / ELT, as the paper prints it."""
    paper_train_s: str
    paper_strehl_reward: str
    """Strehl (%) / reward at VLT 0 mag."""

    @property
    def condition(self) -> Condition:
        return Condition(self.name, (f"po4ao.filters={self.filters}", f"po4ao.history_obs={self.history}",
                                     f"po4ao.history_act={self.history}"))


DESIGNS = (
    Design("cnn1", 32, 10, "0.29 / 0.35", "1.4", "95.61 / -4101"),
    Design("cnn2", 32, 15, "0.30 / 0.37", "1.5", "95.69 / -3340"),
    Design("cnn3", 32, 20, "0.30 / 0.40", "1.6", "95.74 / -3029"),
    Design("cnn4", 32, 25, "0.30 / 0.43", "1.8", "95.75 / -2934"),
    Design("cnn5", 64, 10, "0.30 / 0.67", "2.0", "95.60 / -4002"),
    Design("cnn6", 64, 15, "0.31 / 0.70", "2.2", "95.75 / -3253"),
    Design("cnn7", 64, 20, "0.31 / 0.74", "2.5", "95.75 / -3052"),
    Design("cnn8", 64, 25, "0.32 / 0.79", "2.5", "95.76 / -2845"),
    Design("cnn9", 128, 10, "0.36 / 1.52", "3.7", "95.65 / -3656"),
    Design("cnn10", 128, 15, "0.37 / 1.58", "3.8", "95.71 / -2943"),
    Design("cnn11", 128, 20, "0.38 / 1.63", "4.7", "95.76 / -2847"),
)
"""Table 3 (the paper labels the sixth design "CNN 8" too; it is the 64-filter, 15-frame one)."""

DESCRIPTION = ("the paper's Table 3: 11 three-layer CNNs (filters x history), Strehl, reward, inference and "
               "training time")


def inference_ms(filters: int, history: int, grid: int, layers: int = 3, repeats: int = 20) -> float:
    """Median milliseconds of one policy-network forward at batch 1 on a ``grid`` x ``grid`` image with
    ``2 * history`` channels (random weights: the cost does not depend on their values)."""
    torch.manual_seed(0)
    net = EnsembleConv(1, 2 * history, filters, layers, 0.01).eval()
    x = torch.randn(1, 2 * history, grid, grid)
    times = []
    with torch.no_grad():
        net(x)  # warm the allocator
        for _ in range(repeats):
            t0 = time.perf_counter()
            net(x)
            times.append(time.perf_counter() - t0)
    times.sort()
    return 1e3 * times[len(times) // 2]


def run_cnn_table(preset: str, seeds: list[int], episodes: int, out: Path, workers: int = 1,
                  only: list[str] | None = None, base_overrides: tuple[str, ...] = (), cache_dir: str | None = None,
                  progress: bool = True, config_file: str | None = None, engine: str = "processes",
                  address: str | None = None, timing_repeats: int = 20) -> dict[str, Any]:
    designs = {d.name: d for d in DESIGNS}
    grid = select([d.condition for d in DESIGNS], only)
    sizes = {name: load_config(name).dm.actuators_across for name in ("vlt", "elt")}
    if progress:
        print(f"cnn-table: timing {len(grid)} policy network(s) at {sizes} actuators across, on this CPU")
    timing = {c.name: {f"inference_ms_{size}": inference_ms(designs[c.name].filters, designs[c.name].history, n,
                                                           repeats=timing_repeats)
                       for size, n in sizes.items()} for c in grid}
    extra = {"timing": {"device": "cpu", "torch_threads": torch.get_num_threads(), "grids": sizes,
                        "designs": timing},
             "paper": {d.name: {"figure": "Table 3", "filters": d.filters, "history": d.history,
                                "inference_ms_vlt_elt": d.paper_inference_ms, "train_s_per_episode": d.paper_train_s,
                                "strehl_reward_vlt_0mag": d.paper_strehl_reward} for d in DESIGNS}}
    return run_grid("cnn-table", preset, grid, seeds, episodes, out, _report, workers, base_overrides, cache_dir,
                    progress, config_file, extra=extra, engine=engine, address=address)


def _report(res: dict[str, Any]) -> str:
    t = res["timing"]
    lines = [f"# `cnn-table` on `{res['preset']}`", "", DESCRIPTION + ".", "",
             (f"Each design trained from scratch with the same PO4AO parameters, {res['episodes']} episodes per run, "
              f"seeds {res['seeds']}; {res['date']}, {res['machine']}. Strehl at the science wavelength and reward "
              f"ratio (integrator / PO4AO residual power on the observations) from the final evaluation. Inference: "
              f"the policy network at batch 1 on {t['grids']['vlt']}x{t['grids']['vlt']} (vlt) and "
              f"{t['grids']['elt']}x{t['grids']['elt']} (elt) grids, on this CPU with {t['torch_threads']} torch "
              f"thread(s); the paper's are on a laptop GPU. The paper's Strehl and reward are on its 8 m VLT, "
              f"ours on `{res['preset']}`. Command: `{res['command']}`."), "",
             ("| design | filters | k = m | paper: inference VLT / ELT (ms, GPU) | ours (ms, CPU) | paper: training "
              "s / episode (VLT) | ours (s, this bench) | paper: Strehl % / reward | ours: Strehl % int / PO4AO "
              "| reward ratio | runs |"), "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, agg in res["conditions"].items():
        p, tm = res["paper"][name], t["designs"].get(name, {})
        si, sp, rr = agg.get("strehl_integrator"), agg.get("strehl_po4ao"), agg.get("reward_ratio")
        tr = agg.get("train_seconds_per_episode")
        lines.append(
            f"| {name} | {p['filters']} | {p['history']} | {p['inference_ms_vlt_elt']} | "
            f"{fmt(tm.get('inference_ms_vlt'))} / {fmt(tm.get('inference_ms_elt'))} | {p['train_s_per_episode']} | "
            f"{fmt(tr and tr['mean'], '.1f')} | {p['strehl_reward_vlt_0mag']} | "
            f"{fmt(si and 100 * si['mean'])} / {fmt(sp and 100 * sp['mean'])} | {fmt(rr and rr['mean'])} | "
            f"{agg['runs']} ({agg['aborted']} aborted) |")
    return "\n".join(lines) + "\n"
