"""Physics against theory: turbulence statistics, DM geometry, sensor linearity, Strehl, coronagraph."""

import numpy as np
import pytest

from po4ao.config import AtmosphereConfig, ConfigError, TelescopeConfig, load_config
from po4ao.sim.optics import Atmosphere, Bench, make_pupil, von_karman_structure_function
from po4ao.sim.optics.dm import actuator_grid_positions, gaussian_influence_matrix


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
    from po4ao.sim.optics import active_actuators

    cfg = load_config("lab")
    assert active_actuators(cfg.dm, make_pupil(cfg.telescope)).sum() == 97


@pytest.fixture(scope="module")
def tiny_bench(tiny_env):
    return tiny_env.bench


def test_pyramid_linearity(tiny_env):
    """A small KL mode is reconstructed with the right amplitude (within 3 %), in the linear range
    (2 and 10 nm RMS: a unit KL coefficient is 1 m RMS)."""
    bench, cal = tiny_env.bench, tiny_env.calibration
    modes = cal.kl_modes
    for i in (1, 10, cal.n_controlled - 5):
        for amp in (2e-9, 10e-9):
            opd = bench.dm.opd(modes[:, i] * amp)
            o = cal.reconstructor @ bench.measure(opd, None)
            coeff = modes.T @ cal.gram @ o
            assert coeff[i] / amp == pytest.approx(1.0, abs=0.03)
            others = np.delete(coeff, i)
            assert np.abs(others).max() < 0.05 * amp


def test_a_modulated_pyramid_reads_a_tilt_out_to_its_modulation_radius():
    """Geometric optics for a modulated pyramid: a tilt of a lambda/D moves the modulation circle (radius r) off the
    apex, and the tip signal is (2 / pi) arcsin(a / r), flat beyond a = r. In units of the small-signal slope it
    saturates at r pi / 2; from a = 4 to 7 lambda/D it is flat at r = 3 and grows 1.69x at r = 5. The sweep is
    sampled densely here (32 positions, 0.6-1 lambda/D apart): too few positions read a smaller range
    (benchmarks/modulation_sampling.py)."""
    amps = np.array([0.5, 4.0, 7.0])
    read = {}
    for r in (3.0, 5.0):
        cfg = load_config("tiny", overrides=[f"wfs.modulation_lambda_over_d={r:g}", "wfs.modulation_steps=32"])
        bench = Bench(cfg, with_science=False)
        x = np.asarray(bench.pupil.grid.x)
        tip = cfg.wfs.wavelength_m * x / cfg.telescope.diameter_m  # 1 lambda/D

        def signal(a: float, bench: Bench = bench, tip: np.ndarray = tip) -> np.ndarray:
            return bench.measure(a * tip, None)

        small = signal(0.05) - signal(-0.05)
        unit = small / np.linalg.norm(small)
        flat = signal(0.0)
        slope = np.linalg.norm(small) / 0.1
        read[r] = np.array([unit @ (signal(a) - flat) for a in amps]) / slope  # lambda/D of tilt, as read
    assert read[3.0][0] == pytest.approx(0.5, rel=0.05)  # linear at small tilt
    assert read[3.0][2] == pytest.approx(3.0 * np.pi / 2, rel=0.05)  # saturated at r pi / 2
    assert read[3.0][2] / read[3.0][1] == pytest.approx(1.0, abs=0.03)  # flat beyond the radius
    theory = 1.0 / ((2 / np.pi) * np.arcsin(4.0 / 5.0))  # 7 lambda/D is past the radius: the signal's full 1
    assert read[5.0][2] / read[5.0][1] == pytest.approx(theory, rel=0.05)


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


# --- sensor and convention fixes, against theory -------------------------------------------------------------

def _von_karman_psd(fx, fy, r0, L0):
    return 0.023 * r0 ** (-5 / 3) * (fx**2 + fy**2 + 1 / L0**2) ** (-11 / 6)


def fitting_variance(pitch, r0, L0):
    """Phase variance (rad^2, at the r0 wavelength) beyond the DM's square cut-off |fx|,|fy| < 1/(2 pitch):
    the von Karman PSD integrated outside the square, in polar form (8-fold symmetry)."""
    from scipy import integrate

    fc, a2 = 1 / (2 * pitch), 1 / L0**2
    inner = integrate.quad(lambda phi: 0.6 * ((fc / np.cos(phi)) ** 2 + a2) ** (-5 / 6), 0, np.pi / 4)[0]
    return 0.023 * r0 ** (-5 / 3) * 8 * inner


def frozen_flow_delay_variance(pitch, r0, L0, layers, tau, n=801):
    """Phase variance (rad^2) of the corrected band after a pure delay ``tau`` under frozen flow:
    sum over layers of cn2 share x integral of 2 (1 - cos(2 pi f.v tau)) PSD(f) over |fx|,|fy| < 1/(2 pitch)."""
    fc = 1 / (2 * pitch)
    f = np.linspace(-fc, fc, n)
    fx, fy = np.meshgrid(f, f)
    p = _von_karman_psd(fx, fy, r0, L0)
    total = 0.0
    for share, v, theta in layers:
        shift = 2 * np.pi * (fx * v * np.cos(theta) + fy * v * np.sin(theta)) * tau
        total += share * np.sum(2 * (1 - np.cos(shift)) * p) * (f[1] - f[0]) ** 2
    return total


def frozen_flow_delay_error_nm(cfg):
    """RMS (nm) of :func:`frozen_flow_delay_variance` for ``cfg``'s layers, mirror pitch and loop delay."""
    a = cfg.atmosphere
    layers = [(c, v, np.deg2rad(d)) for c, v, d in zip(a.cn2_fractions, a.wind_speeds_mps, a.wind_directions_deg)]
    tau = cfg.loop.delay_frames / cfg.loop.frame_rate_hz
    return np.sqrt(frozen_flow_delay_variance(cfg.dm.pitch_m, a.r0_m, a.L0_m, layers, tau)) \
        * a.r0_wavelength_m / (2 * np.pi) * 1e9


@pytest.fixture(scope="module")
def ideal_small():
    from po4ao.sim import make_env

    return make_env(load_config("small", overrides=["wfs.kind=ideal"]))


def test_ideal_sensor_reference_reaches_the_fitting_error(ideal_small):
    """Piston removed and no KL filtering: the instantaneous ideal correction leaves the fitting error only
    (it sat at 240-432 nm when the turbulence's piston leaked into the KL modes)."""
    env = ideal_small
    a = env.cfg.atmosphere
    assert env.calibration.n_controlled == env.calibration.kl_modes.shape[1]  # the identity filter
    theory = np.sqrt(fitting_variance(env.cfg.dm.pitch_m, a.r0_m, a.L0_m)) * a.r0_wavelength_m / (2 * np.pi) * 1e9
    env.reset(seed=3)
    ref = [env.step_instantaneous()[4]["residual_rms_nm"] for _ in range(120)]
    assert np.mean(ref[20:]) == pytest.approx(theory, rel=0.2)


@pytest.mark.e2e
def test_ideal_sensor_integrator_temporal_error_matches_frozen_flow(ideal_small):
    """Integrator on the ideal sensor: residual^2 - fitting^2 against the frozen-flow error of a pure
    ``delay_frames`` delay on the corrected band, within 1.5x (measured 1.06x at g 0.5, 0.80x at g 0.8)."""
    from po4ao.control.integrator import Integrator
    from po4ao.run.rollout import rollout

    env, cfg = ideal_small, ideal_small.cfg
    env.reset(seed=3)
    fit2 = np.mean(np.square([env.step_instantaneous()[4]["residual_rms_nm"] for _ in range(120)][20:]))
    theory = frozen_flow_delay_error_nm(cfg)
    for gain in (0.5, 0.8):
        obs = env.loop.reset(seed=3)
        rms = rollout(env.loop, Integrator(gain), 350, obs)[0].residual_rms_nm
        temporal = np.sqrt(np.mean(np.square(rms[100:])) - fit2)
        assert theory / 1.5 < temporal < 1.5 * theory, (gain, temporal, theory)


def test_dm_injection_is_the_screens_fit_onto_the_mirror(tiny_cfg):
    """``atmosphere.injection = dm`` plays the screen's least-squares fit on the mirror (the lab practice): the
    injected path lies in the mirror's span (fitting it again leaves nothing), and it is the orthogonal part
    of the pupil screen, so the two variances add up to the screen's (the fitting error is the rest)."""
    from dataclasses import replace

    dm_cfg = replace(tiny_cfg, atmosphere=replace(tiny_cfg.atmosphere, injection="dm"))
    pupil_bench, dm_bench = Bench(tiny_cfg, seed=5, with_science=False), Bench(dm_cfg, seed=5, with_science=False)
    for t in (0.0, 0.013):
        pupil_bench.evolve_until(t)
        dm_bench.evolve_until(t)
        screen, injected = pupil_bench.turbulence_opd(), dm_bench.turbulence_opd()
        refit = injected - dm_bench.dm.opd(dm_bench.fit(injected))
        assert dm_bench.rms_nm(refit) < 1e-3 * dm_bench.rms_nm(injected)
        fitting = pupil_bench.rms_nm(screen - injected)
        assert 0 < fitting < pupil_bench.rms_nm(screen)
        assert pupil_bench.rms_nm(injected) ** 2 + fitting**2 == pytest.approx(pupil_bench.rms_nm(screen) ** 2,
                                                                                 rel=0.02)


@pytest.mark.e2e
def test_with_dm_injection_the_integrator_leaves_the_temporal_error_alone():
    """Injected through the mirror there is no fitting error: the ideal-sensor reference corrects the frame to
    (numerically) nothing, and the integrator's whole residual is the frozen-flow error of the delay on the
    corrected band, within 1.5x, with no fitting term to subtract."""
    from po4ao.control.integrator import Integrator
    from po4ao.run.rollout import rollout
    from po4ao.sim import make_env

    env = make_env(load_config("small", overrides=["wfs.kind=ideal", "atmosphere.injection=dm"]))
    cfg = env.cfg
    env.reset(seed=3)
    ref = [env.step_instantaneous()[4]["residual_rms_nm"] for _ in range(30)]
    assert max(ref[5:]) < 0.5, ref
    theory = frozen_flow_delay_error_nm(cfg)
    obs = env.loop.reset(seed=3)
    rms = rollout(env.loop, Integrator(0.5), 350, obs)[0].residual_rms_nm
    temporal = np.sqrt(np.mean(np.square(rms[100:])))
    assert theory / 1.5 < temporal < 1.5 * theory, (temporal, theory)


def test_a_unit_kl_coefficient_is_one_metre_rms(tiny_env):
    """``K^T G K = I`` with ``G`` the pupil mean: the mirror shape of a unit coefficient has a mean square of
    1 m^2 over the pupil (it was 1/N_pix). ``rms_nm`` (piston-free, over the pixels more than half
    transmitting) is within 3 % of 1 m: it leaves out the partly lit edge pixels, where high-order modes are
    largest."""
    bench, k = tiny_env.bench, tiny_env.calibration.kl_modes
    w = np.asarray(bench.pupil.aperture, dtype=float)
    for i in (0, 5, 20, k.shape[1] - 1):
        shape = bench.dm_calibration.opd(k[:, i])
        assert np.sum(w * shape**2) / np.sum(w) == pytest.approx(1.0, rel=1e-6)
        assert bench.rms_nm(shape) * 1e-9 == pytest.approx(1.0, rel=0.03)


def test_wind_blows_from_the_stated_direction():
    """``wind_directions_deg`` is where the wind comes from: at 0 degrees the screen moves towards -x."""
    from po4ao.config import AtmosphereConfig

    pupil = make_pupil(TelescopeConfig(diameter_m=2.0, obstruction_ratio=0.0, pupil_pixels=64))
    n, dx = 64, pupil.grid.delta[0]
    for deg, expected in ((0.0, (-4, 0)), (90.0, (0, -4)), (180.0, (4, 0))):
        cfg = AtmosphereConfig(heights_m=(0.0,), cn2_fractions=(1.0,), wind_speeds_mps=(10.0,), wind_directions_deg=(deg,))
        atm = Atmosphere(cfg, pupil, 1)
        a = atm.opd().reshape(n, n)
        atm.evolve_until(4 * dx / 10.0)  # four pixels of travel
        b = atm.opd().reshape(n, n)[8:-8, 8:-8]
        errs = {(sx, sy): np.mean((b - np.roll(a, (sy, sx), axis=(0, 1))[8:-8, 8:-8]) ** 2)
                for sx in range(-6, 7) for sy in range(-6, 7)}
        assert min(errs, key=errs.get) == expected, deg


def _even_odd(cfg, rms_nm=20.0):
    bench = Bench(cfg, with_science=False)
    bench.reset(1)
    turb = bench.turbulence_opd()
    res = turb - bench.dm.opd(bench.fit(turb).astype(float))
    phi = res * rms_nm / bench.rms_nm(res)
    sp, sm = bench.measure(phi, None), bench.measure(-phi, None)
    return np.linalg.norm(sp + sm) / np.linalg.norm(sp - sm)


NON_MODULATED = ["wfs.modulation_lambda_over_d=0", "wfs.modulation_steps=1"]
SEPARATED = ["wfs.pupil_separation=1.5", "wfs.field_stop_lambda_over_d=8"]


def test_separated_pupil_images_cut_the_even_signal_of_a_non_modulated_pyramid():
    """The even (second-order) part of the signal at a 20 nm fitted residual: with the images touching,
    light spread outside each image interferes on its neighbours (measured 0.22 of the odd part on `tiny`);
    1.5 diameters apart with a field stop, 0.09. (The config refuses the touching non-modulated pyramid for a loop:
    here the sensor alone is measured, on a config put together without that check.)"""
    import dataclasses

    with pytest.raises(ConfigError, match="wfs.pupil_separation"):
        load_config("tiny", overrides=NON_MODULATED)
    separated_cfg = load_config("tiny", overrides=NON_MODULATED + SEPARATED)
    touching_cfg = load_config("tiny", overrides=NON_MODULATED + SEPARATED)
    object.__setattr__(touching_cfg, "wfs", dataclasses.replace(separated_cfg.wfs, pupil_separation=1.0,
                                                                field_stop_lambda_over_d=0.0))
    touching = _even_odd(touching_cfg)
    separated = _even_odd(separated_cfg)
    assert separated < 0.15 and separated < 0.6 * touching


@pytest.mark.e2e
def test_non_modulated_loop_holds_from_open_loop():
    from po4ao.control.integrator import Integrator
    from po4ao.run.rollout import rollout
    from po4ao.sim import make_env

    env = make_env(load_config("tiny", overrides=NON_MODULATED + SEPARATED))
    obs = env.loop.reset(seed=2)
    rms = rollout(env.loop, Integrator(0.9), 900, obs)[0].residual_rms_nm
    late, mid = np.mean(rms[-300:]), np.mean(rms[150:450])
    # closed (measured 53-55 nm per 300 frames over 1500; the modulated tiny at g 0.6: 58-62) and not drifting
    assert late < 75 and late < 1.2 * mid



def test_noiseless_observation_is_the_observation_without_photon_noise(tiny_cfg, _calibration_cache):
    import dataclasses

    from po4ao.sim import make_env

    for noise in (False, True):
        cfg = dataclasses.replace(tiny_cfg, wfs=dataclasses.replace(tiny_cfg.wfs, photon_noise=noise, magnitude=8))
        env = make_env(cfg)
        obs = env.loop.reset(seed=3)
        diffs = []
        for _ in range(5):
            obs, *_ = env.step(np.zeros(env.grid_shape, dtype=np.float32))
            diffs.append(float(np.sum((obs - env.noiseless_observation()) ** 2)))
        if noise:
            assert min(diffs) > 0
        else:
            assert max(diffs) < 1e-6 * float(np.sum(obs.astype(np.float64) ** 2))


@pytest.mark.e2e
def test_evaluation_scores_the_noiseless_reward_beside_the_observed_one(tiny_cfg, _calibration_cache):
    """Noise off: the two rewards agree. Noise on (8 mag): the observed power exceeds the noiseless power by
    the noise power, measured independently frame by frame as |o - o_noiseless|^2 (noise is independent of
    the residual, so the cross term averages out), within 20 %."""
    import dataclasses

    from po4ao.control import Integrator
    from po4ao.run.rollout import evaluate, rollout, summarise
    from po4ao.sim import make_env

    for noise in (False, True):
        cfg = dataclasses.replace(tiny_cfg, wfs=dataclasses.replace(tiny_cfg.wfs, photon_noise=noise, magnitude=8))
        env = make_env(cfg)
        s = summarise(evaluate(env.loop, Integrator(0.4), 5, 200, 50, 0.4), env.loop)
        if not noise:
            assert s["reward_mean_noiseless"] == pytest.approx(s["reward_mean"], rel=1e-9)
            continue
        observed, clean = -s["reward_mean"], -s["reward_mean_noiseless"]
        obs = env.loop.reset(seed=5)
        powers: list[float] = []
        rollout(env.loop, Integrator(0.4), 250, obs, hook=lambda f, loop=env.loop, powers=powers: powers.append(
            float(np.sum((f.next_observation.astype(np.float64) - loop.noiseless_observation()) ** 2))))
        assert observed > clean
        assert observed - clean == pytest.approx(np.mean(powers[50:]), rel=0.2)


@pytest.mark.e2e
def test_modulated_bootstrap_is_the_modulated_loop_then_hands_over_without_a_bump():
    """``loop.bootstrap=modulated`` on the non-modulated tiny pyramid, with the bootstrap modulated as the tiny
    preset's own pyramid (2 lambda/D, 8 steps; images apart and field stop as the run's) and no photon noise: its
    frames are, to float precision, the modulated loop's (same turbulence clock, same modes, another interaction matrix measured on them);
    then the non-modulated run starts where it ended, and its integrator holds that level."""
    from po4ao.control.integrator import Integrator
    from po4ao.run.rollout import rollout
    from po4ao.sim import make_env

    quiet = ["wfs.photon_noise=false"]
    modulated = make_env(load_config("tiny", overrides=quiet + SEPARATED))
    frames, gain = 60, 0.5
    obs = modulated.loop.reset(seed=4)
    expected = rollout(modulated.loop, Integrator(gain), frames, obs)[0].residual_rms_nm[-1]
    boot = make_env(load_config("tiny", overrides=quiet + NON_MODULATED + SEPARATED + [
        "loop.bootstrap=modulated", "loop.bootstrap_modulation_lambda_over_d=2", "loop.bootstrap_modulation_steps=8",
        f"loop.bootstrap_frames={frames}", f"loop.bootstrap_gain={gain}"]))
    obs = boot.loop.reset(seed=4)
    info = boot.loop.diagnostics()
    assert boot.bootstrap_residual_rms_nm == pytest.approx(expected, rel=1e-4)
    assert info["residual_rms_nm"] == boot.bootstrap_residual_rms_nm  # frame 0 is the bootstrap's last frame
    # open loop on this turbulence is far above it
    assert info["residual_rms_nm"] < 0.5 * boot.bench.rms_nm(boot.bench.turbulence_opd())
    rms = np.asarray(rollout(boot.loop, Integrator(0.9), 300, obs)[0].residual_rms_nm)
    # no bump at the switch (measured: 58.1 nm at the switch, at most 56.8 nm in the next 20 frames; open loop 252
    # nm) and held (57.1 nm over the last 100 frames)
    assert np.max(rms[:20]) < 1.5 * expected
    assert np.mean(rms[-100:]) < 75


def test_modulated_bootstrap_draws_its_own_photon_noise_and_is_reproducible():
    from po4ao.sim import make_env

    env = make_env(load_config("tiny", overrides=NON_MODULATED + SEPARATED + ["loop.bootstrap=modulated",
                                                                               "loop.bootstrap_frames=20"]))
    first = env.reset(seed=7)[0]
    again = env.reset(seed=7)[0]
    other = env.reset(seed=8)[0]
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, other)
