"""A mirror whose registration drifts (``drift``): its influence functions are, at each update, those of the mirror
built at the drifted registration; held between updates; back at the start on a reset; the calibration stays; an
integrator calibrated at the start loses ground as the mirror walks off; the emulation refuses it."""

import numpy as np
import pytest

from po4ao.config import ConfigError, MisregistrationConfig, load_config

RATE = 1000.0
DRIFT = ["drift.shift_x_pitch_per_s=0.3", "drift.rotation_deg_per_s=2", "drift.update_frames=10"]


def test_the_mirror_is_the_one_built_at_the_drifted_registration():
    from po4ao.sim.optics.bench import Bench
    from po4ao.sim.optics.dm import DeformableMirror

    cfg = load_config("tiny", overrides=DRIFT)
    bench = Bench(cfg, seed=0, with_science=False)
    start = bench.dm.influence.toarray()
    assert bench.dm_calibration is not bench.dm  # the calibration's mirror stays where it was measured
    for t in range(1, 10):
        bench.evolve_until(t / RATE)
        assert np.array_equal(bench.dm.influence.toarray(), start)  # held between updates
    for frame in (10, 500, 1000):
        bench.evolve_until(frame / RATE)
        at = MisregistrationConfig(shift_x_pitch=0.3 * frame / RATE, rotation_deg=2 * frame / RATE)
        built = DeformableMirror(cfg.dm, bench.pupil, bench.active, at).influence.toarray()
        np.testing.assert_allclose(bench.dm.influence.toarray(), built, rtol=1e-12, atol=1e-15)
    # a poke's centroid has moved by 0.3 pitch along x after 1 s (the rotation moves it too, by 2 degrees about
    # the centre: taken out by comparing with the mirror rotated alone)
    c = np.zeros(bench.n_actuators)
    c[bench.n_actuators // 2] = 1e-7  # the central actuator: the rotation hardly moves it
    x = np.asarray(bench.pupil.grid.x)
    moved = bench.dm.opd(c)
    bench.reset(0)
    assert np.array_equal(bench.dm.influence.toarray(), start)  # a new run starts at the start's registration
    shift = (moved @ x) / moved.sum() - (bench.dm.opd(c) @ x) / bench.dm.opd(c).sum()
    assert shift == pytest.approx(0.3 * cfg.dm.pitch_m, rel=0.05)


def test_an_integrator_loses_ground_as_the_mirror_walks_off():
    """The integrator calibrated on the mirror at its start: as the registration drifts by a pitch a second its true
    residual rises frame block by frame block, where the same loop without the drift holds its level (measured on
    frames 100-500 in blocks of 100: fixed 3946, 4180, 4599, 4231 nm^2; drifting 4751, 7259, 10996, 28491)."""
    from po4ao.control.controllers import IntegratorController
    from po4ao.run.frames import run_loop
    from po4ao.sim import make_loop

    power = {}
    for name, overrides in (("fixed", []), ("drift", ["drift.shift_x_pitch_per_s=1.0"])):
        loop = make_loop(load_config("tiny", overrides=overrides))
        record, _ = run_loop(loop, IntegratorController(loop.model, 0.5), 500, seed=3)
        rms = np.asarray(record.residual_rms_nm)
        power[name] = np.array([np.mean(rms[i:i + 100] ** 2) for i in range(100, 500, 100)])
    assert np.all(np.diff(power["drift"]) > 0)  # worse and worse
    assert np.all(power["drift"] > power["fixed"])
    assert power["drift"][-1] > 3 * power["fixed"][-1] and power["fixed"].max() < 1.2 * power["fixed"].min()


@pytest.mark.parametrize(("overrides", "message"), [
    (["drift.shift_x_pitch_per_s=20"], "drift.shift_x_pitch_per_s: must be in [-10, 10]"),
    (["drift.update_frames=0"], "drift.update_frames: must be in [1, 1000000]"),
])
def test_a_wrong_drift_is_refused_by_name(overrides, message):
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]").replace("+", r"\+")):
        load_config("tiny", overrides=overrides)


def test_the_emulation_refuses_a_drifting_mirror(tmp_path):
    from po4ao.sim import make_loop
    from po4ao.sim.emulated import EmulationError, get_emulation

    loop = make_loop(load_config("tiny", overrides=DRIFT))
    with pytest.raises(EmulationError, match="drift: a mirror whose registration drifts cannot be emulated"):
        get_emulation(loop, 100, 0, tmp_path)
