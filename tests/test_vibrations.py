"""Telescope vibrations on the bench (``vibrations``): each line against its definition (a sinusoid's RMS, a
resonance's variance, frequency and width), seeded, in the pupil's RMS, and seen by the loop."""

import numpy as np
import pytest
from scipy.signal import welch

from po4ao.config import ConfigError, load_config
from po4ao.sim.optics.vibrations import ar2_coefficients, line_series

RATE = 1000.0


def test_a_sinusoid_has_its_rms_and_its_frequency():
    x = line_series(47.0, 12.0, 0.0, RATE, 4000, seed=3)  # 47 Hz for 4 s: a whole number of periods (188)
    assert np.sqrt(np.mean(x**2)) == pytest.approx(12.0, rel=1e-9)
    f, p = welch(x, fs=RATE, nperseg=2000)
    assert f[np.argmax(p)] == pytest.approx(47.0, abs=0.5)


def test_a_resonance_has_its_variance_its_frequency_and_its_width():
    """The damped oscillator sampled at the frame rate: stationary variance a^2 from the first frame (no transient),
    its power peaking at the line, about 2 z f wide at half power."""
    f0, a, z = 60.0, 8.0, 0.03
    x = line_series(f0, a, z, RATE, 400_000, seed=1)
    # its correlation time is 1 / (z w) = 88 frames: 400,000 frames hold about 2,300 independent stretches
    assert np.var(x) == pytest.approx(a**2, rel=0.1)
    assert np.var(x[:20_000]) == pytest.approx(a**2, rel=0.4)  # no start-up transient to wait for
    f, p = welch(x, fs=RATE, nperseg=8000)
    peak = f[np.argmax(p)]
    assert peak == pytest.approx(f0, abs=0.5)
    half = f[p >= p.max() / 2]
    width = half.max() - half.min()
    assert 0.6 * 2 * z * f0 <= width <= 1.6 * 2 * z * f0, width
    phi1, phi2, _ = ar2_coefficients(f0, z, RATE)
    assert abs(phi2) < 1 and abs(phi1) < 1 - phi2  # a stationary process


def test_the_same_seed_gives_the_same_lines():
    a, b, c = (line_series(30.0, 5.0, 0.05, RATE, 500, seed=s) for s in (7, 7, 8))
    assert np.array_equal(a, b) and not np.array_equal(a, c)


@pytest.mark.parametrize("overrides, field", [
    (["vibrations.modes=[2]"], "vibrations.frequencies_hz: needs one value per line"),
    (["vibrations.modes=[1]", "vibrations.frequencies_hz=[10]", "vibrations.amplitudes_nm=[1]",
      "vibrations.damping=[0]"], "vibrations.modes: must be Noll indices"),
    (["vibrations.modes=[2]", "vibrations.frequencies_hz=[500]", "vibrations.amplitudes_nm=[1]",
      "vibrations.damping=[0]"], "vibrations.frequencies_hz: must be below half the frame rate"),
    (["vibrations.modes=[2]", "vibrations.frequencies_hz=[10]", "vibrations.amplitudes_nm=[1]",
      "vibrations.damping=[1]"], "vibrations.damping: must be in [0, 1)"),
])
def test_a_wrong_line_is_refused_naming_the_field(overrides, field):
    with pytest.raises(ConfigError, match=field.replace("[", r"\[").replace(")", r"\)").replace("(", r"\(")):
        load_config("tiny", overrides=overrides)


TIP_LINE = ["vibrations.modes=[2]", "vibrations.frequencies_hz=[130]", "vibrations.amplitudes_nm=[40]",
            "vibrations.damping=[0]"]


def test_a_line_on_the_bench_is_its_rms_over_the_pupil_and_the_loop_sees_it():
    """On ``tiny``: the bench's disturbance with a 40 nm tip line at 130 Hz minus the one without is the line, 40 nm
    RMS over the pupil (the bench's own RMS); and the open loop's observed tip shows the line."""
    from po4ao.sim import make_loop

    plain, shaken = make_loop(load_config("tiny")), make_loop(load_config("tiny", overrides=TIP_LINE))
    rms = []
    for loop in (plain, shaken):
        loop.reset(seed=4)
    for t in range(1, 401):
        for loop in (plain, shaken):
            loop.bench.evolve_until(t / RATE)
        extra = shaken.bench.turbulence_opd() - plain.bench.turbulence_opd()
        rms.append(shaken.bench.rms_nm(extra))
    assert np.sqrt(np.mean(np.square(rms))) == pytest.approx(40.0, rel=0.02)
    seen = []
    for loop in (make_loop(load_config("tiny")), make_loop(load_config("tiny", overrides=TIP_LINE))):
        s = loop.reset(seed=4)
        flat, basis, tip = np.zeros(loop.model.n_actuators), loop.model.modal_basis, []
        for _ in range(1000):
            tip.append(np.linalg.lstsq(basis[:, :2], loop.model.observe(s), rcond=None)[0])  # the KL tip and tilt
            s = loop.step(flat)
        f, p = welch(np.array(tip), fs=RATE, nperseg=500, axis=0)
        seen.append(p.sum(axis=1))
    ratio = seen[1] / seen[0]
    line = np.argmin(np.abs(f - 130.0))
    assert ratio[line] > 10, ratio[line]  # the line, in what the sensor sees of the open loop's tip and tilt
    away = (np.abs(f - 130.0) > 10) & (f > 20)
    assert 0.5 < np.median(ratio[away]) < 2, np.median(ratio[away])  # and nothing else
