"""Calibration: KL basis, interaction matrix, reconstructors and their FITS cache."""

from po4ao.loop import ProjectionFactors
from po4ao.sim.calibration.calibration import (
    CacheError,
    Calibration,
    bootstrap_cache_path,
    build_bootstrap_reconstructor,
    build_calibration,
    cache_path,
    calibration_key,
    check_cache,
    default_cache_dir,
    get_bootstrap_reconstructor,
    get_calibration,
    load_calibration,
    save_calibration,
)
from po4ao.sim.calibration.interaction import modal_reconstructor, push_pull, tikhonov_reconstructor
from po4ao.sim.calibration.kl import KLBasis, kl_basis

__all__ = [
    "CacheError",
    "Calibration",
    "KLBasis",
    "ProjectionFactors",
    "bootstrap_cache_path",
    "build_bootstrap_reconstructor",
    "build_calibration",
    "cache_path",
    "calibration_key",
    "check_cache",
    "default_cache_dir",
    "get_bootstrap_reconstructor",
    "get_calibration",
    "kl_basis",
    "load_calibration",
    "modal_reconstructor",
    "push_pull",
    "save_calibration",
    "tikhonov_reconstructor",
]
