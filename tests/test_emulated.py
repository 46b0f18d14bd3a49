"""The emulated loop (``po4ao.sim.emulated``): its signals are its definition (a linear response to the residual on
the mirror with the closed loop's optical gains, two frames of delay, the unfitted turbulence's signals, white noise
of the measured level), it replays, its cache is checked, and on the same turbulence the integrator leaves the
residual the full bench leaves (within 10 %)."""

from dataclasses import replace

import numpy as np
import pytest

from po4ao.control.controllers import IntegratorController
from po4ao.sim.emulated import EmulatedLoop, Emulation, EmulationError, get_emulation, record_emulation

FRAMES = 400


@pytest.fixture(scope="module")
def full(tiny_env):
    return tiny_env.loop


@pytest.fixture(scope="module")
def emulation(full):
    return record_emulation(full, FRAMES, seed=3, noise_frames=100)


def test_signals_are_the_linear_response_to_the_delayed_residual(full, emulation):
    quiet = replace(emulation, noise_std=np.zeros_like(emulation.noise_std))
    loop = EmulatedLoop(full.model, quiet)
    s0 = loop.reset(seed=1)
    np.testing.assert_allclose(s0, quiet.response @ (quiet.turbulence[0] - quiet.start).astype(np.float32)
                               + quiet.aliasing[0], rtol=1e-5, atol=1e-7)
    rng = np.random.default_rng(0)
    sent = [quiet.start]
    for t in range(1, 6):
        v = rng.normal(scale=20.0, size=full.model.n_actuators)
        s = loop.step(v)
        sent.append(loop.command)
        applied = sent[t - 1]  # the command sent at step t - 1 acts at frame t: two frames after its measurement
        want = quiet.response @ (quiet.turbulence[t] - applied).astype(np.float32) + quiet.aliasing[t]
        np.testing.assert_allclose(s, want, rtol=1e-4, atol=1e-6 * np.abs(want).max())


def test_the_optical_gains_are_a_closed_loop_pyramids(full, emulation):
    """Each controlled mode's gain measured on the closed loop: below 1 (a residual on the pyramid lowers its
    response) and above 0.2 on a loop that closes; the response is the calibration's with them on the modes."""
    og = emulation.optical_gain
    assert og.shape == (full.model.n_controlled,) and 0.2 < float(np.median(og)) < 1.0, og
    cal = full.calibration
    k = cal.controlled_modes
    modal = emulation.response @ k  # signals per nm of each controlled mode (its coefficient: 1 nm RMS)
    calibrated = cal.interaction_matrix[:, : k.shape[1]] * 1e-9
    np.testing.assert_allclose(modal, calibrated * og[None, :].astype(np.float32), rtol=1e-3,
                               atol=1e-4 * float(np.abs(calibrated).max()))


def test_the_aliasing_is_the_sensors_view_of_the_unfitted_turbulence(full, emulation):
    """Each frame's aliasing signals are the pyramid's of what the mirror cannot fit: zero where nothing is left."""
    assert emulation.aliasing.shape == (FRAMES + 1, full.model.n_signals)
    power = np.mean(emulation.aliasing**2, axis=1)
    assert np.all(power > 0) and np.corrcoef(power, emulation.unfitted)[0, 1] > 0.3  # more unfitted, more aliasing


def test_the_noise_is_white_at_the_measured_level(full, emulation):
    flat = replace(emulation, turbulence=np.zeros_like(emulation.turbulence), aliasing=np.zeros_like(emulation.aliasing),
                   start=np.zeros_like(emulation.start))
    loop = EmulatedLoop(full.model, flat)
    loop.reset(seed=4)
    draws = np.array([loop.step(np.zeros(full.model.n_actuators)) for _ in range(2000)])
    ratio = draws.std(axis=0) / emulation.noise_std
    assert abs(float(np.median(ratio)) - 1) < 0.05, np.median(ratio)
    lag1 = np.mean(draws[1:] * draws[:-1]) / np.mean(draws**2)
    assert abs(lag1) < 0.05  # white in time
    assert emulation.noise_std.min() > 0  # photon noise on every signal of the tiny bench


def test_replayable_and_played_on_backwards_past_its_end(full, emulation):
    loop = EmulatedLoop(full.model, emulation)

    def run(seed, frames):
        s = [loop.reset(seed=seed)]
        s += [loop.step(loop.command) for _ in range(frames)]
        return np.array(s)

    a, b = run(5, 30), run(5, 30)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, run(6, 30))  # another noise draw
    assert loop._index(FRAMES + 1) == FRAMES - 1 and loop._index(2 * FRAMES) == 0  # backwards, then forwards


def test_the_integrator_leaves_the_residual_the_full_bench_leaves(full, emulation):
    """The same turbulence (seed 3), the same gain: the true residual RMS within 10 %."""
    def residual(loop):
        s = loop.reset(seed=3)
        ctl = IntegratorController(full.model, 0.5, command=loop.command)
        r = []
        for _ in range(FRAMES):
            s = loop.step(ctl.step(s))
            r.append(loop.diagnostics()["residual_rms_nm"])
        return float(np.sqrt(np.mean(np.square(r[FRAMES // 4:]))))

    emulated, bench = residual(EmulatedLoop(full.model, emulation)), residual(full)
    assert 0.9 < emulated / bench < 1.1, (emulated, bench)
    flat = EmulatedLoop(full.model, replace(emulation, start=np.zeros_like(emulation.start)))
    flat.reset(seed=3)
    open_loop = []
    for _ in range(FRAMES):
        flat.step(np.zeros(full.model.n_actuators))
        open_loop.append(flat.diagnostics()["residual_rms_nm"])
    assert bench < 0.5 * float(np.sqrt(np.mean(np.square(open_loop))))  # a closed loop, not a flat mirror


def test_the_cache_is_checked_and_a_bad_file_replaced(full, tmp_path):
    a = get_emulation(full, 20, seed=2, cache_dir=tmp_path, noise_frames=20)
    (turbulence,) = tmp_path.glob("emulation-turbulence-*.npz")
    (response,) = tmp_path.glob("emulation-response-*.npz")
    b = get_emulation(full, 20, seed=2, cache_dir=tmp_path, noise_frames=20)
    np.testing.assert_array_equal(a.turbulence, b.turbulence)
    np.testing.assert_array_equal(a.response, b.response)
    for path in (turbulence, response):
        path.write_bytes(b"not an npz")
        c = get_emulation(full, 20, seed=2, cache_dir=tmp_path, noise_frames=20)
        np.testing.assert_array_equal(a.turbulence, c.turbulence)
        np.testing.assert_array_equal(a.response, c.response)
    arrays = a.arrays()
    arrays["noise_std"] = arrays["noise_std"][:-1]
    with pytest.raises(EmulationError, match="noise_std: expected shape"):
        Emulation.from_arrays(arrays, "x.npz")
    arrays = a.arrays()
    arrays["turbulence"] = arrays["turbulence"] * np.nan
    with pytest.raises(EmulationError, match="turbulence: holds NaN"):
        Emulation.from_arrays(arrays, "x.npz")
