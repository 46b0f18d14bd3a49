"""The calibration of one bench: KL basis, interaction matrix, reconstructor; cached on disk as FITS.

The cache file is keyed by a hash of the configuration values that determine the calibration
(pupil, DM geometry and calibration registration, sensor optics and signal, KL and reconstructor
settings, turbulence statistics). A file whose key, shapes or values do not check out is rebuilt. Its name holds the
preset's, which must be a plain name; a cache path that cannot be written (a folder there, a read-only folder) is
refused before the calibration is measured, not after.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from astropy.io import fits
from astropy.io.fits.verify import VerifyError

from po4ao.config import Config
from po4ao.errors import UserError
from po4ao.infra.io import atomic_write, plain_name, printable
from po4ao.loop import ProjectionFactors
from po4ao.sim.calibration.interaction import modal_reconstructor, push_pull, tikhonov_reconstructor
from po4ao.sim.calibration.kl import kl_basis
from po4ao.sim.optics import Bench

CACHE_VERSION = 4
"""4: the Gram matrix is the pupil *mean* (a unit KL coefficient is 1 m RMS); the ideal sensor controls every mode."""


@dataclass
class Calibration:
    """Everything the controllers need from calibration, as plain arrays."""

    kl_modes: np.ndarray
    """(n_act, n_modes) pupil-orthonormal KL command vectors (piston excluded): ``K^T G K = I``, so a unit
    coefficient is a mirror shape of 1 m RMS over the pupil."""
    kl_variances: np.ndarray
    n_controlled: int
    """Number of leading KL modes the reconstructor and the PO4AO policy act on."""
    gram: np.ndarray
    """(n_act, n_act) pupil-mean inner products of the influence functions, ``F^T W F / sum(W)``: ``c^T G c`` is the
    mean square over the pupil of the mirror shape of command ``c``, so ``K^T G K = I`` makes a unit KL
    coefficient 1 m RMS over the pupil."""
    interaction_matrix: np.ndarray
    """(n_signals, n_modes) modal or (n_signals, n_act) zonal, signal per metre."""
    reconstructor: np.ndarray
    """(n_act, n_signals) float32: signal -> command (m)."""
    active: np.ndarray
    """(n*n,) boolean mask of active actuators on the grid."""
    piston: np.ndarray
    """(n_act,) command of a uniform 1 m piston over the pupil (least-squares)."""
    key: str

    @property
    def n_actuators(self) -> int:
        return int(self.active.sum())

    @property
    def controlled_modes(self) -> np.ndarray:
        return self.kl_modes[:, : self.n_controlled]

    def projection_factors(self) -> ProjectionFactors:
        """The pupil-orthogonal projection of a command onto the controlled KL modes (``B^+ B`` of the paper)
        as two thin float32 factors, never a dense n_act^2 matrix (the complement form, through the filtered modes
        and piston, when that is cheaper: :meth:`ProjectionFactors.from_basis`)."""
        return ProjectionFactors.from_basis(self.kl_modes, self.n_controlled, self.gram, self.piston)


def calibration_key(cfg: Config) -> str:
    """Hash of the configuration values that determine the calibration."""
    parts = {
        "version": CACHE_VERSION,
        "telescope": asdict(cfg.telescope),
        "dm": {k: v for k, v in asdict(cfg.dm).items() if k not in ("misregistration", "stroke_m")},
        "wfs": cfg.wfs.calibration_fields(),
        "loop": {k: getattr(cfg.loop, k) for k in ("kl_fraction", "reconstructor", "tikhonov_alpha",
                                                    "poke_amplitude_m")},
        "atmosphere": {"r0_m": cfg.atmosphere.r0_m, "r0_wavelength_m": cfg.atmosphere.r0_wavelength_m,
                       "L0_m": cfg.atmosphere.L0_m},
    }
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


def controlled_mode_count(cfg: Config, n_modes: int) -> int:
    """KL modes the reconstructor and the policy act on: ``loop.kl_fraction`` of them for the pyramid; all of
    them for the ideal sensor (it sees every mirror mode exactly: the paper's identity filter)."""
    if cfg.wfs.kind == "ideal":
        return n_modes
    return max(1, round(cfg.loop.kl_fraction * n_modes))


def build_calibration(cfg: Config, bench: Bench, progress: bool = False) -> Calibration:
    """Measure the calibration on the bench (noiseless, no turbulence, calibration registration)."""
    fit = bench.dm_calibration.fit()
    gram = fit.gram / float(np.sum(bench.pupil.aperture))
    piston = fit(np.ones(bench.pupil.grid.size))
    kl = kl_basis(gram, piston.astype(np.float64), bench.actuator_positions, cfg.atmosphere.r0_m, cfg.atmosphere.L0_m)
    n_modes = kl.modes.shape[1]
    n_controlled = controlled_mode_count(cfg, n_modes)
    amp = cfg.loop.poke_amplitude_m
    if cfg.loop.reconstructor == "modal":
        im = push_pull(bench.calibration_signal, kl.modes, amp, progress, desc="interaction matrix (KL)")
        rec = modal_reconstructor(im, kl.modes, n_controlled)
    else:
        eye = np.eye(bench.n_actuators)
        im = push_pull(bench.calibration_signal, eye, amp, progress, desc="interaction matrix (zonal)")
        rec = tikhonov_reconstructor(im, cfg.loop.tikhonov_alpha)
    return Calibration(kl_modes=kl.modes, kl_variances=kl.variances, n_controlled=n_controlled, gram=gram,
                       interaction_matrix=im, reconstructor=rec, active=bench.active.copy(),
                       piston=piston.astype(np.float64), key=calibration_key(cfg))


def default_cache_dir() -> Path:
    env = os.environ.get("PO4AO_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "po4ao"


def _cache_file(kind: str, cfg: Config, key: str, cache_dir: str | Path | None) -> Path:
    if not plain_name(cfg.preset):  # never a path of its own (``../x``, ``/x``) nor a control character
        raise CacheError(f"preset {str(cfg.preset)[:40]!r}: not a plain name (letters, digits, '_', '-', '.'); "
                         "it cannot name a calibration file")
    d = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    return d / f"{kind}-{cfg.preset}-{key}.fits"


def cache_path(cfg: Config, cache_dir: str | Path | None = None) -> Path:
    return _cache_file("calibration", cfg, calibration_key(cfg), cache_dir)


def check_cache_writable(path: Path) -> None:
    """Refuse, before a calibration is measured, a cache file that could not be written afterwards."""
    if path.is_dir() or (path.exists() and not path.is_file()):
        raise CacheError(f"{path}: is a folder (or not a file) where the calibration is cached; remove it")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path.parent):
            pass
    except OSError as exc:
        raise CacheError(f"{path}: cannot be written ({exc.strerror or exc}); choose another --cache-dir") from None


def check_cache(cfg: Config, cache_dir: str | Path | None = None) -> None:
    """What :func:`get_calibration` will need of the cache, checked before any work: a plain preset name, and a
    writable file where none is cached yet."""
    path = cache_path(cfg, cache_dir)
    if not path.is_file():
        check_cache_writable(path)


def save_calibration(cal: Calibration, path: Path) -> None:
    """Write atomically (temporary file, then rename): a crash leaves no half-written cache."""
    path.parent.mkdir(parents=True, exist_ok=True)
    hdr = fits.Header()
    hdr["PO4AOKEY"] = cal.key
    hdr["PO4AOVER"] = CACHE_VERSION
    hdr["NCTRL"] = cal.n_controlled
    hdus = fits.HDUList([
        fits.PrimaryHDU(header=hdr),
        fits.ImageHDU(cal.kl_modes, name="KLMODES"),
        fits.ImageHDU(cal.kl_variances, name="KLVAR"),
        fits.ImageHDU(cal.gram, name="GRAM"),
        fits.ImageHDU(cal.interaction_matrix, name="IM"),
        fits.ImageHDU(cal.reconstructor, name="REC"),
        fits.ImageHDU(cal.active.astype(np.uint8), name="ACTIVE"),
        fits.ImageHDU(cal.piston, name="PISTON"),
    ])
    atomic_write(path, lambda tmp: hdus.writeto(tmp, overwrite=True))


class CacheError(UserError, ValueError):
    """A calibration file is unreadable, stale or inconsistent."""


def load_calibration(path: Path, expected_key: str, n_actuators: int, n_signals: int | None = None,
                     active: np.ndarray | None = None, cfg: Config | None = None) -> Calibration:
    """Read a cached calibration and check it field by field against this bench (key, shapes, finite values,
    the active-actuator mask, the number of controlled modes); any mismatch is a :class:`CacheError`."""
    try:
        with fits.open(path, memmap=False) as hdul:
            hdr = hdul[0].header
            data = {h.name: _native(h.data) for h in hdul[1:]}
    except (OSError, ValueError, TypeError, KeyError, IndexError, EOFError, VerifyError) as exc:  # a corrupt file
        raise CacheError(f"{path}: unreadable FITS ({exc})") from None
    if hdr.get("PO4AOKEY") != expected_key or hdr.get("PO4AOVER") != CACHE_VERSION:
        raise CacheError(f"{path}: stale (key {str(hdr.get('PO4AOKEY'))[:40]!r} != {expected_key!r})")
    need = ("KLMODES", "KLVAR", "GRAM", "IM", "REC", "ACTIVE", "PISTON")
    missing = [n for n in need if n not in data]
    if missing:
        raise CacheError(f"{path}: missing extensions {missing}")
    nctrl = hdr.get("NCTRL")
    n_modes = data["KLMODES"].shape[1] if data["KLMODES"].ndim == 2 else 0
    if not isinstance(nctrl, int) or isinstance(nctrl, bool) or not 1 <= nctrl <= n_modes:
        raise CacheError(f"{path}: NCTRL {nctrl!r} is not a mode count in [1, {n_modes}]")
    if cfg is not None and nctrl != controlled_mode_count(cfg, n_modes):
        raise CacheError(f"{path}: NCTRL {nctrl} is not the {controlled_mode_count(cfg, n_modes)} controlled modes "
                         f"this config asks for")
    for name, ndim in (("KLMODES", 2), ("KLVAR", 1), ("GRAM", 2), ("IM", 2), ("REC", 2), ("ACTIVE", 1), ("PISTON", 1)):
        if data[name].ndim != ndim or data[name].dtype.kind not in "fiub":
            raise CacheError(f"{path}: {name} is not a {ndim}-d numeric array")
    cal = Calibration(kl_modes=data["KLMODES"], kl_variances=data["KLVAR"], n_controlled=nctrl,
                      gram=data["GRAM"], interaction_matrix=data["IM"], reconstructor=data["REC"].astype(np.float32),
                      active=data["ACTIVE"].astype(bool), piston=data["PISTON"], key=expected_key)
    if (cal.kl_modes.shape[0] != n_actuators or cal.reconstructor.shape[0] != n_actuators
            or cal.gram.shape != (n_actuators, n_actuators) or int(cal.active.sum()) != n_actuators):
        raise CacheError(f"{path}: shapes do not match this bench")
    if n_signals is not None and cal.reconstructor.shape[1] != n_signals:
        raise CacheError(f"{path}: {cal.reconstructor.shape[1]} sensor signals, this bench has {n_signals}")
    if active is not None and (cal.active.shape != active.shape or not np.array_equal(cal.active, active)):
        raise CacheError(f"{path}: ACTIVE is not this bench's active-actuator mask")
    if cal.piston.shape != (n_actuators,) or cal.kl_variances.shape != (n_modes,) \
            or cal.interaction_matrix.shape[0] != cal.reconstructor.shape[1]:
        raise CacheError(f"{path}: PISTON, KLVAR or IM shapes do not match the other extensions")
    for name, arr in (("KLMODES", cal.kl_modes), ("REC", cal.reconstructor), ("GRAM", cal.gram),
                      ("IM", cal.interaction_matrix), ("PISTON", cal.piston), ("KLVAR", cal.kl_variances)):
        if not np.all(np.isfinite(arr)):
            raise CacheError(f"{path}: non-finite values in {name}")
    return cal


def get_calibration(cfg: Config, bench: Bench, cache_dir: str | Path | None = None, progress: bool = False,
                    use_cache: bool = True) -> Calibration:
    """Load the cached calibration, or build (and cache) it when missing, stale or corrupt."""
    path = cache_path(cfg, cache_dir)
    key = calibration_key(cfg)
    if use_cache and path.is_file():
        try:
            return load_calibration(path, key, bench.n_actuators, bench.wfs.n_signals, bench.active, cfg)
        except CacheError as exc:
            warnings.warn(f"rebuilding calibration: {printable(exc)}", stacklevel=2)
    if use_cache:
        check_cache_writable(path)
    cal = build_calibration(cfg, bench, progress)
    if use_cache:
        save_calibration(cal, path)
        # the run that measured it uses what every later run will read: the same arrays, to the last bit and the
        # memory layout (a product's rounding can depend on it), so the same seed gives the same numbers either way
        return load_calibration(path, key, bench.n_actuators, bench.wfs.n_signals, bench.active, cfg)
    return cal


def _native(data: Any) -> np.ndarray:
    """A FITS array (big-endian on disk) in this machine's byte order, C-contiguous."""
    a = np.array(data)
    return np.ascontiguousarray(a.astype(a.dtype.newbyteorder("="), copy=False))


# -- the modulated bootstrap's reconstructor ----------------------------------------------------------------

def bootstrap_key(cfg: Config) -> str:
    """Hash of what the ``modulated`` bootstrap's reconstructor depends on: the main calibration and the
    bootstrap's modulation."""
    parts = {"calibration": calibration_key(cfg), "radius": cfg.loop.bootstrap_modulation_lambda_over_d,
             "steps": cfg.loop.bootstrap_modulation_steps}
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()[:16]


def bootstrap_cache_path(cfg: Config, cache_dir: str | Path | None = None) -> Path:
    return _cache_file("bootstrap", cfg, bootstrap_key(cfg), cache_dir)


def build_bootstrap_reconstructor(cfg: Config, bench: Bench, cal: Calibration, progress: bool = False) -> np.ndarray:
    """Push-pull of the controlled KL modes through the modulated pyramid (:attr:`Bench.bootstrap_wfs`) and
    its modal reconstructor, (n_act, n_signals) float32: the same modes as the main loop, another sensor."""
    sensor = bench.bootstrap_wfs
    im = push_pull(lambda c: bench.calibration_signal(c, sensor), cal.controlled_modes, cfg.loop.poke_amplitude_m,
                   progress, desc="bootstrap interaction matrix (modulated)")
    return modal_reconstructor(im, cal.kl_modes, cal.n_controlled)


def load_bootstrap_reconstructor(path: Path, expected_key: str, shape: tuple[int, int]) -> np.ndarray:
    """Read a cached bootstrap reconstructor; a wrong key, shape or a non-finite value is a :class:`CacheError`."""
    try:
        with fits.open(path, memmap=False) as hdul:
            key = hdul[0].header.get("PO4AOKEY")
            rec = np.array(hdul["REC"].data)
    except (OSError, ValueError, TypeError, KeyError, IndexError, EOFError, VerifyError) as exc:
        raise CacheError(f"{path}: unreadable FITS ({exc})") from None
    if key != expected_key:
        raise CacheError(f"{path}: stale (key {str(key)[:40]!r} != {expected_key!r})")
    if rec.shape != shape or rec.dtype.kind != "f":
        raise CacheError(f"{path}: REC is {rec.shape} {rec.dtype}, this bench needs {shape} floats")
    if not np.all(np.isfinite(rec)):
        raise CacheError(f"{path}: non-finite values in REC")
    return rec.astype(np.float32)


def get_bootstrap_reconstructor(cfg: Config, bench: Bench, cal: Calibration, cache_dir: str | Path | None = None,
                                progress: bool = False, use_cache: bool = True) -> np.ndarray:
    """Load the cached bootstrap reconstructor, or measure (and cache) it when missing, stale or corrupt."""
    path = bootstrap_cache_path(cfg, cache_dir)
    key = bootstrap_key(cfg)
    shape = (bench.n_actuators, bench.bootstrap_wfs.n_signals)
    if use_cache and path.is_file():
        try:
            return load_bootstrap_reconstructor(path, key, shape)
        except CacheError as exc:
            warnings.warn(f"rebuilding the bootstrap reconstructor: {printable(exc)}", stacklevel=2)
    if use_cache:
        check_cache_writable(path)
    rec = build_bootstrap_reconstructor(cfg, bench, cal, progress)
    if use_cache:
        hdr = fits.Header()
        hdr["PO4AOKEY"] = key
        hdus = fits.HDUList([fits.PrimaryHDU(header=hdr), fits.ImageHDU(rec, name="REC")])
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(path, lambda tmp: hdus.writeto(tmp, overwrite=True))
    return rec
