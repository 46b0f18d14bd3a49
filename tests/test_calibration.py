import warnings

import numpy as np
import pytest

from po4ao.config import load_config
from po4ao.control import Integrator
from po4ao.run.rollout import rollout
from po4ao.sim import make_env
from po4ao.sim.calibration import CacheError, cache_path, get_calibration, load_calibration, save_calibration


def test_kl_modes_are_pupil_orthonormal_and_piston_free(tiny_env):
    cal, bench = tiny_env.calibration, tiny_env.bench
    k = cal.kl_modes
    np.testing.assert_allclose(k.T @ cal.gram @ k, np.eye(k.shape[1]), atol=1e-8)
    w = bench.pupil.weights
    for i in range(k.shape[1]):
        opd = bench.dm.opd(k[:, i])
        assert abs(np.dot(w, opd)) < 1e-5  # no piston (a unit mode is 1 m RMS)


@pytest.mark.e2e
def test_kl_modes_diagonalise_the_turbulence(tiny_env):
    """KL modes are the turbulence's own modes: the coefficients of independent von Karman screens (fitted on
    the mirror) have variances ordered as ``kl_variances`` and are uncorrelated, within sampling noise."""
    from scipy.stats import spearmanr

    cal, bench = tiny_env.calibration, tiny_env.bench
    n = 100
    coeffs = []
    for seed in range(n):
        bench.reset(10_000 + seed)
        coeffs.append(cal.kl_modes.T @ (cal.gram @ bench.fit(bench.turbulence_opd())))
    c = np.asarray(coeffs)
    assert spearmanr(c.var(axis=0), cal.kl_variances).statistic > 0.95
    r = np.corrcoef(c.T)
    off = np.abs(r[np.triu_indices_from(r, 1)])
    assert off.mean() < 1.6 / np.sqrt(n)  # uncorrelated: |r| of order 1/sqrt(n)
    tiny_env.reset(seed=0)  # leave the shared bench as other tests expect it


def test_cache_round_trip_and_rebuild(tiny_cfg, tiny_env, tmp_path):
    cal = tiny_env.calibration
    path = tmp_path / "cal.fits"
    save_calibration(cal, path)
    back = load_calibration(path, cal.key, cal.n_actuators)
    np.testing.assert_array_equal(back.reconstructor, cal.reconstructor)
    np.testing.assert_array_equal(back.kl_modes, cal.kl_modes)
    with pytest.raises(CacheError, match="stale"):
        load_calibration(path, "0" * 16, cal.n_actuators)
    path.write_bytes(b"SIMPLE  = garbage")
    with pytest.raises(CacheError, match="unreadable"):
        load_calibration(path, cal.key, cal.n_actuators)


def test_corrupt_cache_is_rebuilt(tiny_cfg, tiny_env, tmp_path):
    path = cache_path(tiny_cfg, tmp_path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"not a fits file")
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        cal = get_calibration(tiny_cfg, tiny_env.bench, tmp_path)
    assert any("rebuilding calibration" in str(r.message) for r in rec)
    np.testing.assert_allclose(cal.reconstructor, tiny_env.calibration.reconstructor, rtol=1e-5, atol=1e-6)
    assert load_calibration(path, cal.key, cal.n_actuators).n_controlled == cal.n_controlled


def test_key_changes_with_what_determines_calibration(tiny_cfg):
    from po4ao.sim.calibration import calibration_key

    base = calibration_key(tiny_cfg)
    assert calibration_key(load_config("tiny", overrides=["wfs.magnitude=9"])) == base
    assert calibration_key(load_config("tiny", overrides=["loop.kl_fraction=0.5"])) != base
    assert calibration_key(load_config("tiny", overrides=["dm.calibration_misregistration.shift_x_pitch=0.2"])) != base


@pytest.mark.e2e
def test_tikhonov_reconstructor_closes_the_loop():
    env = make_env(load_config("tiny", overrides=["loop.reconstructor=tikhonov", "loop.tikhonov_alpha=0.01"]))
    obs = env.loop.reset(seed=1)
    info = env.loop.diagnostics()
    tel, _ = rollout(env.loop, Integrator(0.4), 200, obs)
    assert np.mean(tel.residual_rms_nm[-80:]) < 0.3 * info["residual_rms_nm"]


@pytest.mark.e2e
def test_misregistration_degrades_but_loop_still_closes():
    good = make_env(load_config("tiny"))
    bad = make_env(load_config("tiny", overrides=["dm.misregistration.shift_x_pitch=0.3",
                                               "dm.misregistration.rotation_deg=3"]))
    out, opened, late = [], [], []
    for env in (good, bad):
        obs = env.loop.reset(seed=1)
        info = env.loop.diagnostics()
        tel, _ = rollout(env.loop, Integrator(0.4), 200, obs)
        out.append(np.mean(tel.residual_rms_nm[-80:]))
        opened.append(info["residual_rms_nm"])
        late.append((np.mean(tel.residual_rms_nm[-80:-40]), np.mean(tel.residual_rms_nm[-40:])))
    assert out[1] > 1.3 * out[0]
    # ...but the loop still closes: well below open loop, and not growing
    assert out[1] < 0.5 * opened[1] and late[1][1] < 1.2 * late[1][0]


@pytest.mark.e2e
def test_bootstrap_reconstructor_is_cached_checked_and_rebuilt(tmp_path):
    """The modulated bootstrap's reconstructor: cached under its own key (another modulation, another file),
    read back as written, and a corrupt, NaN or wrong-shaped file is rebuilt with a warning."""
    from astropy.io import fits

    from po4ao.sim import make_env
    from po4ao.sim.calibration import bootstrap_cache_path, get_bootstrap_reconstructor

    cfg = load_config("tiny", overrides=["wfs.modulation_lambda_over_d=0", "wfs.modulation_steps=1",
                                         "wfs.pupil_separation=1.5", "loop.bootstrap=modulated"])
    env = make_env(cfg, tmp_path)
    path = bootstrap_cache_path(cfg, tmp_path)
    assert path.is_file()
    rec = env.loop._bootstrap_rec
    assert rec.shape == (env.n_actuators, env.bench.wfs.n_signals) and np.all(np.isfinite(rec))
    np.testing.assert_array_equal(get_bootstrap_reconstructor(cfg, env.bench, env.calibration, tmp_path), rec)
    other = load_config("tiny", overrides=["wfs.modulation_lambda_over_d=0", "wfs.modulation_steps=1",
                                           "wfs.pupil_separation=1.5", "loop.bootstrap=modulated",
                                           "loop.bootstrap_modulation_lambda_over_d=4"])
    assert bootstrap_cache_path(other, tmp_path) != path
    for bad in (b"not a fits file", np.full_like(rec, np.nan), rec[:, :-1]):
        if isinstance(bad, bytes):
            path.write_bytes(bad)
        else:
            fits.HDUList([fits.PrimaryHDU(header=fits.Header([("PO4AOKEY", path.stem.split("-")[-1])])),
                          fits.ImageHDU(bad, name="REC")]).writeto(path, overwrite=True)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            again = get_bootstrap_reconstructor(cfg, env.bench, env.calibration, tmp_path)
        assert any("rebuilding the bootstrap reconstructor" in str(w.message) for w in caught), bad
        np.testing.assert_allclose(again, rec, rtol=1e-6, atol=1e-9)


def test_the_run_that_measures_a_calibration_uses_what_the_cache_gives_later(tiny_cfg, tiny_env, tmp_path):
    """Same seed, same numbers, whether the calibration was measured in this run or read from the cache: the run
    that measures it uses the cached file's arrays (bit for bit, native byte order, C layout), since a product's
    rounding can depend on layout and byte order (measured: a tiny training's residuals differed in the 16th digit
    between the two)."""
    first = get_calibration(tiny_cfg, tiny_env.bench, tmp_path)
    again = get_calibration(tiny_cfg, tiny_env.bench, tmp_path)
    for name in ("kl_modes", "kl_variances", "gram", "interaction_matrix", "reconstructor", "active", "piston"):
        a, b = getattr(first, name), getattr(again, name)
        assert a.dtype == b.dtype and a.dtype.isnative and a.flags.c_contiguous and b.flags.c_contiguous, name
        np.testing.assert_array_equal(a, b)
