"""Inference time of the paper's 11 Table 3 policy networks, all in one process on an otherwise idle machine.

    python benchmarks/cnn_inference.py [--threads 1] [--repeats 50]

`po4ao experiment cnn-table` times each design at the start of its own run, and here those runs had other runs
beside them: the same 64-filter network measured 1.9 ms in one run and 5.2 ms in another. This benchmark times
every design in the same conditions, one after the other, so the designs can be ranked. It uses the
experiment's own timer (`po4ao.experiments.cnn_table.inference_ms`: the policy network at batch 1, random
weights) at the VLT's and the ELT's grids (41x41, 121x121). Writes benchmarks/results/cnn_inference.json.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, write_json

from po4ao.config import load_config
from po4ao.experiments.cnn_table import DESIGNS, inference_ms


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1, as the experiment's runs)")
    ap.add_argument("--repeats", type=int, default=50)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    sizes = {name: load_config(name).dm.actuators_across for name in ("vlt", "elt")}
    designs = {}
    for d in DESIGNS:
        designs[d.name] = {"filters": d.filters, "history": d.history, "paper_ms_vlt_elt": d.paper_inference_ms,
                           **{f"inference_ms_{size}": inference_ms(d.filters, d.history, n, repeats=args.repeats)
                              for size, n in sizes.items()}}
        t = designs[d.name]
        print(f"{d.name:6s} {d.filters:4d} filters, k = {d.history:2d}: {t['inference_ms_vlt']:7.2f} ms at "
              f"{sizes['vlt']}x{sizes['vlt']}, {t['inference_ms_elt']:7.2f} ms at {sizes['elt']}x{sizes['elt']}")
    write_json("cnn_inference.json", {"machine": machine(), "grids": sizes, "repeats": args.repeats,
                                      "designs": designs})


if __name__ == "__main__":
    main()
