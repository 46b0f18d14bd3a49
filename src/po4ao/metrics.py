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


def contrast_gain(reference: dict, candidate: dict, lo: float, hi: float, key: str = "raw_contrast") -> float | None:
    """Median over ``lo..hi`` (lambda/D) of ``reference``'s ``key`` profile (raw contrast, or the temporal
    ``speckle_variance``) over ``candidate``'s (each a ``contrast_profile`` dict of a summary); None if the range
    is empty or the median is not finite."""
    if hi <= lo:
        return None
    sep = np.asarray(reference["separation_lambda_over_d"])
    ratio = np.asarray(reference[key], dtype=float) / np.asarray(candidate[key], dtype=float)
    value = median_in_range(sep, ratio, lo, hi)
    return None if not np.isfinite(value) else value


def mean_image(image_sum: np.ndarray, n: int) -> np.ndarray:
    """Mean of ``n`` accumulated images (e.g. the raw contrast: coronagraphic images over the unaberrated
    peak, averaged over the science frames)."""
    return image_sum / n


def temporal_variance(image_sum: np.ndarray, square_sum: np.ndarray, n: int) -> np.ndarray:
    """Per-pixel variance over ``n`` frames from the sum and the sum of squares (the speckle variance)."""
    m = image_sum / n
    return np.maximum(square_sum / n - m**2, 0.0)


def flat_metrics(summary: dict, prefix: str = "") -> dict[str, float]:
    """Namespaced scalar metrics (``eval/po4ao/strehl``, ``train/...``) from nested summaries."""
    out: dict[str, float] = {}
    for key, value in summary.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flat_metrics(value, name + "/"))
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            out[name] = float(value)
    return out
