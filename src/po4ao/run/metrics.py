"""Pure functions on science images and telemetry."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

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


def corrected_band(control_radius: float) -> tuple[float, float]:
    """The separations (lambda/D) where the mirror corrects fully: from 1 lambda/D (outside the coronagraph's
    core) to 3/4 of the control radius. Closer to the control radius every controller's correction rolls off (the
    reference's own gain over the integrator falls below 10x there on `small`), so the gains PO4AO can show
    live inside this band, as the paper's ranges "inside the control radius" do."""
    return 1.0, 0.75 * float(control_radius)


def contrast_gain_range(reference: dict, candidate: dict, lo: float, hi: float,
                        key: str = "raw_contrast") -> tuple[float, float] | None:
    """The smallest and largest per-annulus gain (``reference``'s ``key`` profile over ``candidate``'s) over the
    annuli whose centres lie in ``lo..hi`` (lambda/D): the paper's "20-90x" and "4-7x" are such ranges over
    separation, where :func:`contrast_gain` is one median. None if no finite annulus is in the range."""
    sep = np.asarray(reference["separation_lambda_over_d"], dtype=float)
    ratio = np.asarray(reference[key], dtype=float) / np.asarray(candidate[key], dtype=float)
    sel = (sep >= lo) & (sep <= hi) & np.isfinite(ratio)
    if not sel.any():
        return None
    return float(ratio[sel].min()), float(ratio[sel].max())


@dataclass(frozen=True)
class ContrastGains:
    """A candidate's gain over a reference, per separation band, from two ``contrast_profile`` dicts."""

    median_2_6: float | None
    """Median over 2-6 lambda/D of the per-annulus ratio reference / candidate."""
    median_outer: float | None
    """The same over 6 lambda/D to the control radius (None when the control radius is within 6)."""
    band: tuple[float, float]
    """:func:`corrected_band` of the control radius (lambda/D)."""
    band_min: float | None
    """The smallest per-annulus gain over ``band``."""
    band_max: float | None
    control_radius: float

    def medians(self) -> dict[str, float | None]:
        """``{"2-6_lambda_over_d": .., "6-CR_lambda_over_d": ..}`` as ``summary.json`` writes them."""
        return {"2-6_lambda_over_d": self.median_2_6, f"6-{self.control_radius:g}_lambda_over_d": self.median_outer}

    def band_range(self) -> dict[str, Any]:
        return {"from_lambda_over_d": self.band[0], "to_lambda_over_d": self.band[1], "min": self.band_min,
                "max": self.band_max}


def contrast_gains(reference: dict, candidate: dict, control_radius: float,
                   key: str = "raw_contrast") -> ContrastGains:
    """``candidate``'s gain over ``reference`` on the ``key`` profile (``raw_contrast`` or ``speckle_variance``):
    the medians over 2-6 lambda/D and beyond, and the per-annulus extremes over the corrected band."""
    band = corrected_band(control_radius)
    r = contrast_gain_range(reference, candidate, *band, key=key)
    return ContrastGains(contrast_gain(reference, candidate, 2.0, 6.0, key),
                         contrast_gain(reference, candidate, 6.0, control_radius, key), band,
                         r[0] if r else None, r[1] if r else None, float(control_radius))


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


def true_vs_observed(base: dict, candidate: dict) -> dict | None:
    """A controller's gain over ``base`` (the integrator) as the sensor saw it and as the truth has it, from two
    evaluation summaries of a simulator (:func:`po4ao.run.rollout.summarise`; None without the truth).

    The ratios (base over candidate, > 1: the candidate better): ``observed`` (the observed power), ``noiseless``
    (the observation a noiseless sensor would have given), ``true_controlled`` (the true residual in the controlled
    modes), ``true`` (all of it: what the science camera sees). The shares split the observed gain in logarithms
    (dB): ``share_noise``, the part that is the sensor's noise (a controller that only stopped amplifying noise, or
    fitted it); ``share_sensor``, the part the noiseless sensor saw but the controlled modes do not hold (aliasing,
    optical gain); ``share_true``, the part the science camera sees. They add up to 1 with the out-of-band part
    (``1 - share_noise - share_sensor - share_true``: the controlled modes' gain that the whole residual does not
    show). None where the observed gain is within 1 % of 1 (no gain to split)."""
    def ratio(key: str) -> float | None:
        a, b = base.get(key), candidate.get(key)
        return float(a / b) if isinstance(a, (int, float)) and isinstance(b, (int, float)) and a and b else None

    out: dict = {"observed": ratio("reward_mean"), "noiseless": ratio("reward_mean_noiseless"),
                 "true_controlled": ratio("residual_controlled_power_nm2"), "true": ratio("residual_power_nm2")}
    obs = out["observed"]
    if obs is None or out["true"] is None or abs(np.log(obs)) < np.log(1.01):
        return out if obs is not None else None
    lo = float(np.log(obs))
    clean = out["noiseless"] if out["noiseless"] is not None else obs
    inband = out["true_controlled"] if out["true_controlled"] is not None else clean
    out.update({"share_noise": (lo - float(np.log(clean))) / lo,
                "share_sensor": (float(np.log(clean)) - float(np.log(inband))) / lo,
                "share_true": float(np.log(out["true"])) / lo})
    return out
