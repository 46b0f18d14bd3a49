"""PO4AO on an AO loop this project did not build (``foreign_loop.py``: numpy only, a hexagonal Gaussian-influence
mirror, a Shack-Hartmann-like slope sensor with read noise, frozen-flow turbulence, a two-frame delay, commands in
microns, the user's own calibration), driven only through the public API and without any truth. The loop's truth
(its true residual) is the test's, to judge with; po4ao never reads it.
"""

import numpy as np
import pytest
import torch
from foreign_loop import ForeignLoop

import po4ao
from po4ao.config import PO4AOConfig, SupervisorConfig

pytestmark = pytest.mark.e2e  # every test reads one PO4AO training on the foreign loop

LOOP = {"r0_px": 3.0, "noise": 0.005, "wind": (0.8, 0.32)}
"""Frozen flow at 0.27 of an actuator pitch a frame (like `small`): the integrator's error is mostly temporal."""
PO4AO = PO4AOConfig(history_obs=4, history_act=4, ensemble_size=3, filters=16, episode_frames=200, warmup_episodes=5,
                    warmup_noise=0.02, dynamics_iterations=20, policy_iterations=10)
"""`tiny`'s settings; the warm-up noise in the loop's unit (0.02 um)."""
EPISODES = 15
EVAL_SEED = 123


def _model(loop: ForeignLoop) -> po4ao.LoopModel:
    """What a user hands over: their actuator positions, reconstructor, M2C, the pupil inner product of their
    influence functions, the delay, the unit."""
    cal = loop.calibrate()
    return po4ao.LoopModel(grid=po4ao.ActuatorGrid.from_positions(loop.positions),
                           reconstructor=cal["reconstructor"], modal_basis=cal["modal_basis"],
                           n_controlled=cal["n_controlled"], delay_frames=2, unit="um",
                           inner_product=cal["inner_product"])


def true_power(loop: ForeignLoop, controller: po4ao.LoopController, seed: int, frames: int = 600,
               settle: int = 100, fault=None) -> np.ndarray:
    """The test's truth: the mean square of the true residual (um^2) per frame after ``settle``, from ``seed``'s
    realisation (the harness can replay its own loop; po4ao was never told it could)."""
    signals = loop.reset(seed)
    controller.reset(loop.command)
    out = []
    for t in range(frames):
        if fault is not None and t == settle:
            fault(controller)
        signals = loop.step(controller.step(signals))
        if t >= settle:
            out.append(loop.true_residual_rms() ** 2)
    return np.asarray(out)


@pytest.fixture(scope="module")
def foreign():
    torch.set_num_threads(1)
    loop = ForeignLoop(**LOOP)
    model = _model(loop)
    loop.model = model
    search = po4ao.gain_search(loop, (0.2, 0.4, 0.6, 0.8), 150)  # on the live loop
    ctl = po4ao.PO4AOController(model, search.gain, PO4AO, SupervisorConfig(), seed=0)
    signals = loop.reset(7)
    ctl.reset(loop.command)
    for _ in range(EPISODES * PO4AO.episode_frames):
        signals = loop.step(ctl.step(signals))
    ctl.finish(signals)
    return loop, model, search, ctl


def test_the_actuator_grid_of_a_hexagonal_mirror(foreign):
    loop, model, _, _ = foreign
    grid = model.grid
    # half a pitch between the rows' offsets: a grid of half the pitch in x, one actuator a cell, every other filled
    assert grid.n_active == len(loop.positions) and grid.shape[1] > grid.shape[0]
    v = np.arange(grid.n_active, dtype=float)
    np.testing.assert_array_equal(grid.to_vector(grid.to_image(v)), v)
    assert np.count_nonzero(grid.to_image(v + 1)) == grid.n_active
    x = np.round(loop.positions[:, 0] / 1.5).astype(int)  # the vector's order is the RTC's, not row-major
    assert not np.all(np.diff(grid.index) > 0)
    cols = grid.index % grid.shape[1]
    np.testing.assert_array_equal(cols - cols.min(), x - x.min())


def test_the_gain_search_found_the_edge_on_observations(foreign):
    loop, model, search, _ = foreign
    assert not isinstance(loop, po4ao.Diagnostics) and loop.replayable is False
    assert search.unstable_from is not None or search.bracketed
    # the gain chosen is the truth's best among the candidates too (within one step)
    stable = [g for g, score in search.scores.items() if np.isfinite(score)]
    truths = {g: true_power(loop, po4ao.IntegratorController(model, g), EVAL_SEED).mean() for g in stable}
    assert truths[search.gain] <= 1.05 * min(truths.values()), (search.gain, truths)


def test_po4ao_beats_the_tuned_integrator_on_a_foreign_loop(foreign):
    """Measured: 0.54x the integrator's true residual power (0.0051 against 0.0095 um^2); target at most 0.7x."""
    loop, model, search, ctl = foreign
    assert ctl.handed_over and ctl.state.episodes_done == EPISODES
    integrator = true_power(loop, po4ao.IntegratorController(model, search.gain), EVAL_SEED).mean()
    deployed = ctl.deployed(np.zeros(model.n_actuators))
    learned = true_power(loop, deployed, EVAL_SEED).mean()
    assert learned <= 0.7 * integrator, (learned, integrator)
    assert not deployed.law.trips


def test_the_training_record_is_what_the_loop_measured(foreign):
    """No truth in the record: the truth columns are NaN; the episodes are judged on observed power against the
    integrator level the supervisor measured, and the verified policy's score is that ratio."""
    _, _, _, ctl = foreign
    log = ctl.log
    W = PO4AO.warmup_episodes
    assert len(log.po4ao_reward) == EPISODES and np.all(np.isnan(log.po4ao_rms_nm))
    assert np.all(np.isnan(log.integrator_reward))
    level = np.asarray(log.integrator_level[W:])
    assert np.all(np.isfinite(level)) and np.all(level > 0)
    ratio = -np.asarray(log.po4ao_reward[W:]) / level
    assert ratio[-5:].max() < 0.8  # the policy drove the last episodes well below the integrator's level
    assert ctl.state.verified is not None
    ep = ctl.state.verified.episode
    assert ctl.state.verified.score == pytest.approx(-log.po4ao_reward[ep] / log.integrator_level[ep])


def test_the_supervisor_holds_the_foreign_loop_under_a_policy_fault(foreign):
    """A policy whose weights went wrong (a regressed round: the newest weights times -40) is offered mid-run: the
    supervisor trips on it within frames and the true residual stays near the integrator's."""
    loop, model, search, ctl = foreign
    integrator = true_power(loop, po4ao.IntegratorController(model, search.gain), EVAL_SEED)

    def sabotage(controller):
        bad = ctl.state.learner.snapshot()
        weights = {k: (v * -40.0 if v.is_floating_point() and v.ndim > 1 else v) for k, v in bad.weights.items()}
        controller.law.offer(type(bad)(weights, bad.scale, bad.version + 100))

    deployed = ctl.deployed(np.zeros(model.n_actuators))
    faulty = true_power(loop, deployed, EVAL_SEED, fault=sabotage)
    trips = deployed.law.trips
    assert trips and trips[0].frame <= 100 + 10, trips
    assert faulty.mean() < 1.5 * integrator.mean() and faulty.max() < 25 * integrator.max()


def test_a_saved_training_resumes_on_its_loop_only(foreign, tmp_path):
    _, model, _, ctl = foreign
    path = ctl.save(tmp_path / "ck")
    again = po4ao.PO4AOController.load(path, model)
    assert again.state.episodes_done == ctl.state.episodes_done and again.handed_over
    a, b = ctl.deployed().law, again.deployed().law
    obs = model.grid.to_image(np.random.default_rng(0).normal(size=model.n_actuators) * 0.01)
    np.testing.assert_array_equal(a.primary.propose(obs), b.primary.propose(obs))
    with pytest.raises(po4ao.CheckpointError, match="loop_model.delay_frames"):
        po4ao.PO4AOController.load(path, model.with_changes(delay_frames=3))
    with pytest.raises(po4ao.CheckpointError, match="loop_model.n_controlled"):
        po4ao.PO4AOController.load(path, model.with_changes(n_controlled=model.n_controlled - 5))


def test_the_classical_controllers_take_the_same_shape(foreign):
    """The modal integrator with equal gains is the integrator; an EOF predictor fitted on a recorded integrator
    loop (pseudo-open-loop coefficients: observations and commands only) predicts the frozen flow and beats it."""
    from po4ao.control.eof import search_predictor
    from po4ao.tuning import record_pol, steady

    loop, model, search, _ = foreign
    integrator = true_power(loop, po4ao.IntegratorController(model, search.gain), EVAL_SEED).mean()
    modal = po4ao.ModalIntegratorController(model, np.full(model.n_controlled, search.gain))
    assert true_power(loop, modal, EVAL_SEED).mean() == pytest.approx(integrator, rel=1e-3)
    pol = record_pol(loop, None, search.gain, 2000)
    predictor, _ = search_predictor(steady(pol), model.delay_frames, (1, 2, 3), (1e-4, 1e-3, 1e-2), 0.2)
    eof = po4ao.EOFController(model, predictor, search.gain, refit_every_frames=0, supervisor=None)  # the bare filter
    assert true_power(loop, eof, EVAL_SEED).mean() < 0.9 * integrator


def test_the_eof_is_tuned_on_a_foreign_loop_through_the_public_api(foreign):
    """``po4ao.tune_eof`` on the loop alone (observations and commands; no config of ours): history and regulariser
    searched on a recorded integrator loop, the predictive gain by trials on the loop, under the supervisor.
    Measured: 0.13x the integrator's true residual power over 2,000 frames (frozen flow, a light noise)."""
    loop, model, search, _ = foreign
    integrator = true_power(loop, po4ao.IntegratorController(model, search.gain), EVAL_SEED).mean()
    law, info = po4ao.tune_eof(loop, search.gain, po4ao.EOFConfig(history_candidates=(1, 2, 3), bootstrap_frames=100),
                               record_frames=2000, trial_frames=200)
    assert info["chosen"] != "integrator" and info["supervised"]
    assert info["held_out_prediction_power"] < info["held_out_integrator_power"]
    assert true_power(loop, po4ao.LoopController(model, law), EVAL_SEED).mean() < 0.5 * integrator
