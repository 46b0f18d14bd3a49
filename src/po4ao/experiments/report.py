"""Figures from saved runs (``telemetry.npz`` and ``summary.json``); nothing here re-simulates. Each figure is written
atomically (:func:`save_figure`): a full disk leaves no half-written image, and says so in one line."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from po4ao.experiments.registry import CONTROLLERS
from po4ao.infra.io import atomic_write

COLORS = {name: spec.color for name, spec in CONTROLLERS.items()}
STYLES = {name: spec.style for name, spec in CONTROLLERS.items()}
LABELS = {name: spec.label for name, spec in CONTROLLERS.items()}


def _load(run: Path) -> tuple[dict, dict[str, np.ndarray]]:
    summary = json.loads((run / "summary.json").read_text())
    with np.load(run / "telemetry.npz", allow_pickle=False) as z:
        tel = {k: z[k] for k in z.files}
    return summary, tel


def save_figure(fig, path: Path) -> Path:  # type: ignore[no-untyped-def]
    """Write ``fig`` to ``path`` (its format from the suffix) through a temporary file, and close it."""
    try:
        atomic_write(path, lambda tmp: fig.savefig(tmp, format=Path(path).suffix.lstrip("."), dpi=110))
    finally:
        plt.close(fig)
    return path


def _contrast_axes(ax, profiles: dict[str, dict], control_radius: float | None) -> None:
    for name, prof in profiles.items():
        ax.semilogy(prof["separation_lambda_over_d"], prof["raw_contrast"], STYLES.get(name, "-"),
                    color=COLORS.get(name), label=LABELS.get(name, name))
    cr = control_radius
    if cr:
        ax.axvline(cr, color="grey", lw=0.8, ls=":", label="control radius")
    ax.set_xlabel("separation (lambda/D)")
    ax.set_ylabel("raw contrast")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)


def contrast_figure(profiles: dict[str, dict], control_radius: float | None, path: Path, title: str) -> Path:
    """Raw-contrast profiles of several controllers on one plot (``po4ao compare``)."""
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    _contrast_axes(ax, profiles, control_radius)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    save_figure(fig, path)
    return path


def _image(ax, img: np.ndarray, extent: float, title: str, vmin: float, vmax: float):
    im = ax.imshow(np.log10(np.maximum(img, 1e-12)), origin="lower", cmap="inferno", vmin=vmin, vmax=vmax,
                   extent=(-extent, extent, -extent, extent))
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("lambda/D")
    return im


def run_figures(run: str | Path) -> list[Path]:
    """Figures of a single-controller ``po4ao run``: time series, contrast profile and 2-D contrast."""
    run = Path(run)
    summary, tel = _load(run)
    name = summary["controller"]
    out = []
    fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    t = np.arange(len(tel["residual_rms_nm"])) / summary.get("frame_rate_hz", 1000.0)
    axes[0].semilogy(t, tel["residual_rms_nm"], color=COLORS.get(name))
    axes[0].set_ylabel("residual RMS (nm)")
    st = tel["strehl"]
    ok = np.isfinite(st)
    axes[1].plot(t[ok], st[ok], ".", ms=2, color=COLORS.get(name))
    axes[1].set_ylabel("Strehl")
    axes[1].set_xlabel("time (s)")
    fig.suptitle(f"{summary['preset']}: {LABELS.get(name, name)}")
    fig.tight_layout()
    out.append(run / "timeseries.png")
    save_figure(fig, out[-1])
    if "raw_contrast" in tel:
        fig, ax = plt.subplots(1, 2, figsize=(10, 4))
        _contrast_axes(ax[0], {name: summary["contrast_profile"]}, summary.get("control_radius_lambda_over_d"))
        ext = summary["field_radius_lambda_over_d"]
        im = _image(ax[1], tel["raw_contrast"], ext, "raw contrast (log10)", -7, -2)
        fig.colorbar(im, ax=ax[1])
        fig.tight_layout()
        out.append(run / "contrast.png")
        save_figure(fig, out[-1])
    return out


def training_figures(run: str | Path) -> list[Path]:
    """Figures of ``po4ao train``: the paper-style training curve and the final contrast comparison."""
    run = Path(run)
    summary, tel = _load(run)
    out = []
    ep = summary["episode_frames"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for name in ("integrator", "po4ao"):
        r = tel.get(f"train_{name}_episode_reward")
        s = tel.get(f"train_{name}_episode_strehl")
        if r is None:
            continue
        frames = (np.arange(len(r)) + 1) * ep
        axes[0].plot(frames, r, "-o", ms=3, color=COLORS[name], label=LABELS[name])
        if s is not None and np.isfinite(s).any():
            axes[1].plot(frames, s, "-o", ms=3, color=COLORS[name], label=LABELS[name])
    level = tel.get("train_integrator_level")
    if level is not None and np.isfinite(level).any():  # what the training is judged against on any loop
        axes[0].plot((np.arange(len(level)) + 1) * ep, -level, "--", color=COLORS["integrator"],
                     label="integrator level (measured by the supervisor)")
    warm = summary.get("warmup_episodes", 0) * ep
    for ax, lab in zip(axes, ("minus the observed power per frame (nm^2)", "Strehl")):
        if warm:
            ax.axvline(warm, color="grey", ls="--", label="end of warm-up")
        ax.set_xlabel("frames")
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"{summary['preset']}: training (seed {summary['seed']})")
    fig.tight_layout()
    out.append(run / "training.png")
    save_figure(fig, out[-1])

    names = [n for n in ("integrator", "po4ao", "ideal") if f"eval_{n}_raw_contrast" in tel]
    if names:
        fig, ax = plt.subplots(figsize=(6, 4))
        _contrast_axes(ax, {n: summary["evaluation"][n]["contrast_profile"] for n in names},
                       summary.get("control_radius_lambda_over_d"))
        ax.set_title(f"raw contrast, {summary['eval_frames']} frames")
        fig.tight_layout()
        out.append(run / "contrast_profile.png")
        save_figure(fig, out[-1])
        fig, axes = plt.subplots(1, len(names), figsize=(4 * len(names), 3.6))
        axes = np.atleast_1d(axes)
        ext = summary["field_radius_lambda_over_d"]
        for ax, name in zip(axes, names):
            im = _image(ax, tel[f"eval_{name}_raw_contrast"], ext, LABELS[name], -7, -2)
        fig.colorbar(im, ax=list(axes), label="log10 raw contrast")
        out.append(run / "contrast_images.png")
        save_figure(fig, out[-1])
        if summary.get("coronagraph") == "lyot":
            out.append(_speckle_variance_figure(run, summary, names))
    return out


def _speckle_variance_figure(run: Path, summary: dict, names: list[str]) -> Path:
    """Temporal speckle variance behind the Lyot coronagraph (the paper's MagAO-X comparison)."""
    fig, ax = plt.subplots(figsize=(6, 4))
    for name in names:
        prof = summary["evaluation"][name]["contrast_profile"]
        ax.semilogy(prof["separation_lambda_over_d"], prof["speckle_variance"], STYLES.get(name, "-"),
                    color=COLORS.get(name), label=LABELS.get(name, name))
    iwa = summary.get("lyot_mask_radius_lambda_over_d")
    if iwa:
        ax.axvline(iwa, color="grey", lw=0.8, label="coronagraph IWA")
    ax.set_xlabel("separation (lambda/D)")
    ax.set_ylabel("temporal speckle variance")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = run / "speckle_variance.png"
    save_figure(fig, path)
    return path
