"""``po4ao presets``: its arguments (:func:`add_parser`) and what it does (:func:`run`)."""

from __future__ import annotations

import argparse
from typing import Any


def add_parser(sub: Any) -> None:
    sub.add_parser("presets", help="list the built-in presets")


def run(args: argparse.Namespace) -> int:
    from po4ao.config import list_presets

    for name, desc in list_presets().items():
        print(f"{name:8s} {desc}")
    return 0
