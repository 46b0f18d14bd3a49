"""Physics against theory: turbulence statistics, DM geometry, sensor linearity, Strehl, coronagraph."""

import numpy as np
import pytest

from po4ao.config import AtmosphereConfig, TelescopeConfig, load_config
from po4ao.optics import Atmosphere, Bench, make_pupil, von_karman_structure_function
from po4ao.optics.dm import actuator_grid_positions, gaussian_influence_matrix


def test_structure_function_matches_von_karman():
    """Phase structure function of the simulated screens (at the r0 wavelength) against theory."""
    r0, L0, lam = 0.2, 30.0, 500e-9
    pupil = make_pupil(TelescopeConfig(diameter_m=4.0, obstruction_ratio=0.0, pupil_pixels=64))
    cfg = AtmosphereConfig(r0_m=r0, L0_m=L0, heights_m=(0.0,), cn2_fractions=(1.0,), wind_speeds_mps=(10.0,),
                           wind_directions_deg=(0.0,))
    lags = np.array([2, 4, 8, 16])
    acc = np.zeros(lags.size)
    count = 0
    for seed in range(12):
        atm = Atmosphere(cfg, pupil, seed)
        for t in (0.0, 0.4, 0.8):  # the wind moves the screen by a full width between samples
            atm.evolve_until(t)
            phase = (2 * np.pi * atm.opd() / lam).reshape(64, 64)
            for i, lag in enumerate(lags):
                dx = phase[:, lag:] - phase[:, :-lag]
                dy = phase[lag:, :] - phase[:-lag, :]
                acc[i] += 0.5 * (np.mean(dx**2) + np.mean(dy**2))
            count += 1
    measured = acc / count
    theory = von_karman_structure_function(lags * 4.0 / 64, r0, L0)
    np.testing.assert_allclose(measured, theory, rtol=0.2)
    # and the 5/3 law at small separations (the infinite-L0 limit 6.88 (r/r0)^(5/3))
    small = 6.88 * (lags[0] * 4.0 / 64 / r0) ** (5 / 3)
    assert measured[0] == pytest.approx(small, rel=0.25)


def test_opd_gives_consistent_phases_across_wavelengths():
    pupil = make_pupil(TelescopeConfig(diameter_m=1.0, obstruction_ratio=0.0, pupil_pixels=32))
    atm = Atmosphere(AtmosphereConfig(heights_m=(0.0,), cn2_fractions=(1.0,), wind_speeds_mps=(5.0,),
                                      wind_directions_deg=(0.0,)), pupil, 3)
    opd = atm.opd()
    layer = atm.layers[0]
    for lam in (0.5e-6, 0.85e-6, 1.65e-6):
        np.testing.assert_allclose(np.asarray(layer.phase_for(lam)), 2 * np.pi * opd / lam, rtol=1e-10)


def test_gaussian_influence_coupling():
    import hcipy

    pitch, coupling = 0.2, 0.3
    pos = actuator_grid_positions(3, pitch)
    grid = hcipy.CartesianGrid(hcipy.UnstructuredCoords((pos[:, 0], pos[:, 1])))
    m = gaussian_influence_matrix(grid, pos, pitch, coupling).toarray()
    centre = 4
    assert m[centre, centre] == pytest.approx(1.0)
    assert m[centre + 1, centre] == pytest.approx(coupling)  # nearest neighbour
    assert m[0, centre] == pytest.approx(coupling**2)  # diagonal neighbour at sqrt(2) pitch


def test_active_actuators_match_alpao97():
    from po4ao.optics import active_actuators

    cfg = load_config("lab")
    assert active_actuators(cfg.dm, make_pupil(cfg.telescope)).sum() == 97


@pytest.fixture(scope="module")
def tiny_bench(tiny_env):
    return tiny_env.bench


def test_pyramid_linearity(tiny_env):
    """A small KL mode is reconstructed with the right amplitude (within 3 %), in the linear range."""
    bench, cal = tiny_env.bench, tiny_env.calibration
    modes = cal.kl_modes
    for i in (1, 10, cal.n_controlled - 5):
        for amp in (10e-9, 30e-9):
            opd = bench.dm.opd(modes[:, i] * amp)
            o = cal.reconstructor @ bench.measure(opd, None)
            coeff = modes.T @ cal.gram @ o
            assert coeff[i] / amp == pytest.approx(1.0, abs=0.03)
            others = np.delete(coeff, i)
            assert np.abs(others).max() < 0.05 * amp


def test_pyramid_photon_noise_scales_with_flux(tiny_cfg):
    """Signal noise RMS follows 1/sqrt(flux): 5 magnitudes = 100x flux = 10x noise."""
    import dataclasses

    res = []
    for mag in (0.0, 5.0):
        cfg = dataclasses.replace(tiny_cfg, wfs=dataclasses.replace(tiny_cfg.wfs, magnitude=mag))
        bench = Bench(cfg, with_science=False)
        opd = np.zeros(bench.pupil.grid.size)
        rng = np.random.default_rng(0)
        noise = np.std([bench.measure(opd, rng) for _ in range(40)], axis=0).mean()
        res.append(noise)
        img = bench.wfs.image(opd, None)
        assert img.sum() == pytest.approx(cfg.wfs.photons_per_frame, rel=0.02)
    assert res[1] / res[0] == pytest.approx(10.0, rel=0.15)


def test_perfect_coronagraph_removes_flat_wavefront(tiny_bench):
    frame = tiny_bench.expose(np.zeros(tiny_bench.pupil.grid.size))
    assert frame.strehl == pytest.approx(1.0, abs=1e-9)
    assert frame.coronagraphic.max() < 1e-12


def test_strehl_follows_marechal(tiny_bench, tiny_env):
    """Strehl = exp(-sigma^2) for small aberrations of mid-order KL modes."""
    rng = np.random.default_rng(1)
    modes = tiny_env.calibration.kl_modes[:, 5:40]
    lam = tiny_bench.cfg.science.wavelength_m
    for target_rad in (0.1, 0.2, 0.3):
        opd = tiny_bench.dm.opd(modes @ rng.normal(size=modes.shape[1]))
        rms = tiny_bench.rms_nm(opd) * 1e-9
        opd *= target_rad * lam / (2 * np.pi) / rms
        sigma = 2 * np.pi * tiny_bench.rms_nm(opd) * 1e-9 / lam
        assert tiny_bench.science.strehl(opd) == pytest.approx(np.exp(-sigma**2), abs=0.01)


def test_lyot_coronagraph_suppresses_on_axis_light():
    cfg = load_config("lab")
    bench = Bench(cfg)
    frame = bench.expose(np.zeros(bench.pupil.grid.size))
    sci = bench.science
    outside = sci.separation_lambda_over_d.reshape(sci.shape) > 4
    assert frame.coronagraphic.max() < 0.05  # the mask and stop remove most of the star
    assert frame.coronagraphic[outside].max() < 1e-2
