"""The EOF predictor under the supervisor (``EOFController``'s default): a divergent filter is handed back to the
integrator before it loses the loop (and the same filter unwatched does lose it), a filter fitted online drives only
once it predicts better than the integrator corrects, and a refit that does not is refused."""

import numpy as np
import pytest

from po4ao.config import load_config
from po4ao.control.controllers import DivergedLaw, EOFController, IntegratorController
from po4ao.control.eof import EOFLaw, LinearPredictor, held_out_ratio
from po4ao.control.integrator import Integrator
from po4ao.control.modal import ModalBasis
from po4ao.run.frames import run_loop
from po4ao.tuning import observed_score

SEED = 11
GAIN = 0.6


@pytest.fixture(scope="module")
def tiny():
    from po4ao.sim import make_loop

    loop = make_loop(load_config("tiny"))
    return loop, observed_score(loop, Integrator(GAIN), SEED, 300)


def true_rms(loop, controller, frames):
    try:
        record, _ = run_loop(loop, controller, frames, seed=SEED)
    except DivergedLaw:
        return np.array([np.inf])
    return np.asarray(record.residual_rms_nm)


def explosive(model) -> LinearPredictor:
    """A filter that predicts 3x the newest POL coefficients: in closed loop, a command that grows each frame."""
    n = ModalBasis.of(model).n_modes
    return LinearPredictor(3.0 * np.eye(n), 1, model.delay_frames, 1e-3)


def test_a_divergent_filter_is_handed_back_to_the_integrator(tiny):
    loop, level = tiny
    integ = true_rms(loop, IntegratorController(loop.model, GAIN), 500)
    bare = true_rms(loop, EOFController(loop.model, explosive(loop.model), GAIN, refit_every_frames=0,
                                        bootstrap_frames=100, supervisor=None), 500)
    assert not np.all(np.isfinite(bare)) or np.mean(bare[-100:] ** 2) > 100 * np.mean(integ[-100:] ** 2)
    watched = EOFController(loop.model, explosive(loop.model), GAIN, refit_every_frames=0, bootstrap_frames=100,
                            level=level)
    rms = true_rms(loop, watched, 500)
    sup = watched.law.supervisor
    assert sup.trips and sup.trips[0].frame >= 100  # it drove after the bootstrap, and was handed back
    assert np.all(np.isfinite(rms))
    assert np.mean(rms[-200:] ** 2) < 1.2 * np.mean(integ[-200:] ** 2)  # the integrator's loop again


def test_a_filter_fitted_online_drives_once_it_beats_the_integrator(tiny):
    """``EOFController(model, None, gain)`` from open loop: the integrator drives while the buffer fills; each refit
    is scored on held-out frames and offered; the supervisor accepts it; the loop ends below the integrator's."""
    loop, level = tiny
    integ = true_rms(loop, IntegratorController(loop.model, GAIN), 2000)
    online = EOFController(loop.model, None, GAIN, refit_every_frames=300, buffer_frames=1200, history=2,
                           bootstrap_frames=100, level=level)
    rms = true_rms(loop, online, 2000)
    info = online.law.describe()
    assert info["versions_offered"] >= 2 and info["last_refit_held_out_ratio"] < 1
    assert info["supervisor"]["accepted"] and not info["supervisor"]["trips"]
    assert np.mean(rms[-500:] ** 2) < 0.9 * np.mean(integ[-500:] ** 2)


def test_a_refit_worse_than_the_integrator_is_refused(tiny):
    """On a random walk (what an integrator follows best) a filter regularised to predict almost nothing leaves
    more than the integrator: the check refuses it and the law keeps the filter it had (none)."""
    loop, _ = tiny
    basis = ModalBasis.of(loop.model)
    walk = np.cumsum(np.random.default_rng(0).standard_normal((600, basis.n_modes)), axis=0)
    assert held_out_ratio(walk, 1, 2, 1e6, 0, GAIN, 1.0) > 1
    law = EOFLaw(basis, None, GAIN, 2, 1.0, refit_every_frames=0, buffer_frames=600, history=1, regularization=1e6)
    law.check_refits = True
    law.buffer.extend(walk)
    law.refit()
    assert law.predictor is None and law.refused == 1 and law.last_check > 1


def _foreign(real: int, declared: int):
    """The foreign loop (a linear slope sensor, commands in microns) with a delay of ``real`` frames, its model
    declaring ``declared``."""
    from foreign_loop import ForeignLoop

    import po4ao

    loop = ForeignLoop(wind=(0.8, 0.32), noise=0.005, r0_px=3.0, delay=real)
    cal = loop.calibrate()
    loop.model = po4ao.LoopModel(grid=po4ao.ActuatorGrid.from_positions(loop.positions),
                                 reconstructor=cal["reconstructor"], modal_basis=cal["modal_basis"],
                                 n_controlled=cal["n_controlled"], delay_frames=declared, unit="um",
                                 inner_product=cal["inner_product"])
    return loop


def test_the_loops_delay_is_measured(tiny):
    """A dithered integrator's response by lag: 0 before the delay (causally), the sensor's optical gain at it (1 for
    a linear sensor, below 1 for the pyramid), whatever the model declares."""
    from po4ao.tuning import delay_check

    check = delay_check(_foreign(3, 2), 0.4, 1000)
    assert check.measured == 3 and check.declared == 2 and not check.agrees
    assert check.response[3] == pytest.approx(1.0, abs=0.05)  # measured 1.009
    assert abs(check.response[1]) < 0.05 and abs(check.response[2]) < 0.05
    loop, _ = tiny
    check = delay_check(loop, GAIN, 1000, seed=SEED)
    assert check.agrees and 0.5 < check.response[2] < 1.0  # the modulated pyramid's optical gain (measured 0.93)
    assert abs(check.response[1]) < 0.05


def test_a_wrong_delay_is_refused_by_the_tuner_and_held_by_the_supervisor():
    """Declared 2 where the loop has 3: ``tune_eof`` refuses it naming the field; the online EOF fitted on that pseudo-
    open loop loses the loop bare, and under the supervisor stays at the integrator's (measured 1.00x, 4 trips)."""
    from test_foreign_loop import true_power

    import po4ao
    from po4ao.loop import LoopModelError

    loop = _foreign(3, 2)
    with pytest.raises(LoopModelError, match="loop_model.delay_frames: the model says 2, but the loop answers a "
                                             "command 3 frames after"):
        po4ao.tune_eof(loop, 0.2, record_frames=500)
    gain = 0.2
    integ = true_power(loop, po4ao.IntegratorController(loop.model, gain), 123, frames=2500, settle=1000).mean()
    try:
        bare = true_power(loop, po4ao.EOFController(loop.model, None, gain, supervisor=None), 123, frames=2500,
                          settle=1000).mean()
    except DivergedLaw:
        bare = np.inf
    assert not bare < 10 * integ
    watched = po4ao.EOFController(loop.model, None, gain)
    held = true_power(loop, watched, 123, frames=2500, settle=1000).mean()
    assert held < 1.1 * integ and watched.law.supervisor.trips
