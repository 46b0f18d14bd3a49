"""Compare two run folders' ``summary.json`` number by number: what a refactor must leave unchanged.

    python tools/compare_summaries.py runs/before runs/after

Prints every value that differs (timings, folders and versions aside) and the count of those that agree; exits 1 if
any differs. Used for the one-frame-path change: ``po4ao train --preset tiny --seed 0`` before and after.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

SKIP = ("seconds", "wall", "time", "date", "path", "folder", "cache", "version_info")
"""Keys that hold when or where a run happened, not what it computed."""


def flatten(value: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(value, dict):
        return {k: v for key, item in value.items() for k, v in flatten(item, f"{prefix}.{key}" if prefix else key).items()}
    if isinstance(value, list):
        return {k: v for i, item in enumerate(value) for k, v in flatten(item, f"{prefix}[{i}]").items()}
    return {prefix: value}


def same(a: Any, b: Any) -> bool:
    return a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b))


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    a, b = (flatten(json.loads((Path(p) / "summary.json").read_text())) for p in argv)
    keys = [k for k in sorted(set(a) | set(b)) if not any(s in k.lower() for s in SKIP)]
    differ = [k for k in keys if not same(a.get(k, "<missing>"), b.get(k, "<missing>"))]
    for k in differ:
        print(f"  {k}: {a.get(k, '<missing>')!r} -> {b.get(k, '<missing>')!r}")
    print(f"{len(keys) - len(differ)} same, {len(differ)} differ")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
