"""What a training that checkpoints after every episode writes: the data set as one file rewritten each time
(format 4's ``buffer.npz``) against one file per episode, each written once (format 5's ``data/``).

    python benchmarks/checkpoint_writes.py [--episodes 40] [--frames 500] [--grid 17]

Fills a data set with random episodes of ``--frames`` frames on a ``--grid`` square actuator image (``small``: 500
frames on 17x17) and saves a checkpoint after each, both ways, into a temporary folder. Writes
``benchmarks/results/checkpoint_writes.json``: per way, the bytes written over the run and the seconds of the last
save and of all saves together.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, write_json


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--frames", type=int, default=500)
    ap.add_argument("--grid", type=int, default=17)
    ap.add_argument("--out", default="checkpoint_writes.json")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import numpy as np
    import torch

    torch.set_num_threads(1)
    from po4ao.control.po4ao import EpisodeBuffer, save_checkpoint

    rng = np.random.default_rng(0)
    results = {}
    for way in ("rewritten", "once"):
        buffer = EpisodeBuffer(4, 4, 3, seed=0, validation_fraction=0.1)
        written, seconds, last = 0, 0.0, 0.0
        with tempfile.TemporaryDirectory() as tmp:
            ck = Path(tmp) / "checkpoint"
            for _ in range(args.episodes):
                shape = (args.frames, args.grid, args.grid)
                buffer.add_episode(rng.normal(size=(shape[0] + 1, *shape[1:])).astype(np.float32),
                                   rng.normal(size=shape).astype(np.float32))
                meta = {"dataset": {"episode_ids": list(buffer.ids), "next_id": buffer.next_id, "uid": buffer.uid,
                                    "episodes": len(buffer)}}
                before = _bytes(ck)
                t0 = time.perf_counter()
                if way == "rewritten":
                    save_checkpoint(ck, {"policy": {}}, meta, buffer.to_arrays())
                else:
                    save_checkpoint(ck, {"policy": {}}, meta, episodes=buffer)
                last = time.perf_counter() - t0
                seconds += last
                written += _new_bytes(ck, before)
        results[way] = {"bytes_written": written, "seconds_all_saves": seconds, "seconds_last_save": last}
        print(f"{way}: {written / 2**20:.0f} MiB written over {args.episodes} saves, {seconds:.2f} s in all, "
              f"the last save {last * 1e3:.0f} ms")
    write_json(args.out, {"machine": machine(), "episodes": args.episodes, "frames": args.frames, "grid": args.grid,
                          "results": results})


def _bytes(folder: Path) -> dict[int, int]:
    """The files under ``folder`` by inode, with their sizes (a hard-linked file is the same inode: not written)."""
    if not folder.exists():
        return {}
    return {p.stat().st_ino: p.stat().st_size for p in folder.rglob("*") if p.is_file()}


def _new_bytes(folder: Path, before: dict[int, int]) -> int:
    return sum(size for ino, size in _bytes(folder).items() if ino not in before)


if __name__ == "__main__":
    main()
