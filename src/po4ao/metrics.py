"""Pure functions on science images and telemetry."""

from __future__ import annotations

import numpy as np


def radial_profile(image: np.ndarray, separation: np.ndarray, max_radius: float,
                   bin_width: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Azimuthal mean of ``image`` in annuli of ``bin_width`` (lambda/D) out to ``max_radius``.

    Returns bin centres (lambda/D) and the mean value in each annulus.
    """
    sep = np.asarray(separation).ravel()
    img = np.asarray(image).ravel()
    edges = np.arange(0.0, max_radius + bin_width, bin_width)
    centres = 0.5 * (edges[1:] + edges[:-1])
    idx = np.digitize(sep, edges) - 1
    prof = np.full(centres.size, np.nan)
    for i in range(centres.size):
        sel = idx == i
        if sel.any():
            prof[i] = img[sel].mean()
    return centres, prof


def median_in_range(x: np.ndarray, y: np.ndarray, lo: float, hi: float) -> float:
    sel = (x >= lo) & (x <= hi) & np.isfinite(y)
    return float(np.median(y[sel])) if sel.any() else float("nan")


def marechal_strehl(rms_rad: np.ndarray | float) -> np.ndarray | float:
    """Extended Marechal approximation ``exp(-sigma^2)``."""
    return np.exp(-np.asarray(rms_rad) ** 2)


def episode_means(values: np.ndarray, episode_frames: int) -> np.ndarray:
    """Mean of ``values`` over consecutive episodes (nan-aware); a trailing partial episode is dropped."""
    n = len(values) // episode_frames
    if n == 0:
        return np.zeros(0)
    return np.nanmean(np.asarray(values[: n * episode_frames], dtype=float).reshape(n, episode_frames), axis=1)
