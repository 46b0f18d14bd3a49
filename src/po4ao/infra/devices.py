"""Torch devices from the configuration's names (``auto``, ``cpu``, ``cuda``, ``cuda:N``)."""

from __future__ import annotations

import torch

from po4ao.config import ConfigError


def resolve_device(name: str, field: str = "runtime.device") -> torch.device:
    """The device ``name`` stands for on this machine: ``auto`` is the first CUDA device if torch sees one, else the
    CPU. A CUDA device this machine lacks is refused in one line naming ``field``."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"{field}: {name!r} asked for, but torch sees no CUDA device on this machine "
                              "(use auto or cpu)")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ConfigError(f"{field}: {name!r} asked for, but torch sees {torch.cuda.device_count()} CUDA "
                              "device(s)")
    return device


def inference_device(name: str, training: torch.device) -> torch.device:
    """Where the policy runs: ``same`` is the training device."""
    return training if name == "same" else resolve_device(name, "runtime.inference_device")
