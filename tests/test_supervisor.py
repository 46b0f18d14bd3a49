"""The safety supervisor on the real `tiny` loop: policies that return NaN, explode or slowly diverge never
open the loop and never hand the environment a NaN; the learner rolls back a non-finite round."""

import math

import numpy as np
import pytest
import torch

from po4ao.config import SupervisorConfig
from po4ao.control import Integrator
from po4ao.control.supervisor import Supervisor, command_coefficients
from po4ao.run.rollout import rollout
from po4ao.sim import NM
from po4ao.tuning import gain_search


class _BadPolicy:
    """A stand-in for the PO4AO agent: the integrator's action, spoiled from frame ``start`` on."""

    name = "bad"

    def __init__(self, gain, mode, start=0):
        self.gain, self.mode, self.start = gain, mode, start
        self.version = 0
        self.t = 0
        self.recorded = 0

    def reset(self):
        self.t = 0

    def load(self, snapshot):
        self.version = snapshot

    def propose(self, obs):
        a = self.gain * obs
        k = self.t - self.start
        self.t += 1
        if k < 0:
            return a
        if self.mode == "nan":
            return np.full_like(obs, np.nan)
        if self.mode == "explode":
            return a * 1e4
        if self.mode == "weak":  # close to open loop: worse than the tuned integrator
            return 0.05 * obs
        # slow divergence: the loop gain creeps up until the loop goes unstable (beyond about 1.2)
        return a * (1 + 0.004 * k)

    def commit(self, action):
        pass

    def observe(self, obs, action):
        self.recorded += 1


@pytest.fixture(scope="module")
def tiny_gain(tiny_env):
    """The integrator gain these tests run at: fixed, since they test the supervisor and not the gain search (the
    walk-off and drift thresholds are sized against the integrator's own motion at this gain), and checked to be a
    stable gain whose observed power is within 15 % of the searched optimum's."""
    search = gain_search(tiny_env.loop, (0.4, 0.8), 150, seed=0)
    assert math.isfinite(search.scores[0.8]) and search.scores[0.8] <= 1.15 * search.scores[search.gain]
    return 0.8


def _run(env, gain, mode, frames=900, start=450, **cfg):
    sup_cfg = SupervisorConfig(reference_frames=100, probation_frames=50, holdoff_frames=100, **cfg)
    policy = _BadPolicy(gain, mode, start)
    sup = Supervisor(policy, Integrator(gain), sup_cfg, env.cfg.dm.stroke_m / NM, env.cfg.loop.leak)
    obs = env.loop.reset(seed=5)
    sup.reset(command=env.to_grid(env.loop.command))
    sup.offer(1)
    actions = []
    tel, _ = rollout(env.loop, sup, frames, obs, hook=lambda f: actions.append(f.action))
    return sup, np.asarray(tel.residual_rms_nm), np.asarray(actions)


@pytest.fixture(scope="module")
def integrator_rms(tiny_env, tiny_gain):
    obs = tiny_env.loop.reset(seed=5)
    tel, _ = rollout(tiny_env.loop, Integrator(tiny_gain), 900, obs)
    return np.asarray(tel.residual_rms_nm)


@pytest.mark.parametrize("mode, reasons", [("nan", {"non-finite action"}), ("explode", {"action size"}),
                                           ("drift", {"residual power", "residual spike"})])
@pytest.mark.e2e
def test_bad_policy_never_opens_the_loop(tiny_env, tiny_gain, integrator_rms, mode, reasons):
    sup, rms, actions = _run(tiny_env, tiny_gain, mode)
    assert np.all(np.isfinite(actions)), "the environment was handed a non-finite command"
    assert sup.trips and sup.trips[0].reason in reasons
    assert sup.trips[0].frame >= 450  # nothing tripped while the policy behaved
    # it drove (probation passed) before it went bad, and the integrator drove after the trip
    assert sup.accepted_once and any(not f for f in sup.fallback_frames) and sup.fallback_frames[-1]
    # the loop stays closed: the whole run, spikes included, stays near the integrator's own run
    assert rms[450:].max() < 3 * integrator_rms[450:].max()
    assert rms[450:].mean() < 1.5 * integrator_rms[450:].mean()
    summary = sup.summary()
    assert summary["trips"][0]["reason"] in reasons and summary["fallback_frames"] > 0


@pytest.mark.e2e
def test_holdoff_gives_the_policy_back_and_doubles(tiny_env, tiny_gain):
    sup, _, _ = _run(tiny_env, tiny_gain, "nan", frames=900, start=300)
    frames = [t.frame for t in sup.trips]
    # 100, then 200 frames of hold-off (a NaN policy trips on its first frame back)
    assert len(frames) == 3 and frames[1] - frames[0] == 100 and frames[2] - frames[1] == 200


def test_no_handover_before_an_offer_or_a_reference(tiny_env, tiny_gain):
    cfg = SupervisorConfig(reference_frames=100, probation_frames=50)
    policy = _BadPolicy(tiny_gain, "nan")
    sup = Supervisor(policy, Integrator(tiny_gain), cfg, 4000.0)
    obs = tiny_env.loop.reset(seed=5)
    sup.reset()
    rollout(tiny_env.loop, sup, 150, obs)  # no offer: the integrator drives, the policy's history is kept
    assert all(sup.fallback_frames) and policy.recorded == 150 and not sup.trips
    sup.offer(1)
    obs = tiny_env.loop.reset(seed=5)
    sup.reset()
    rollout(tiny_env.loop, sup, 150, obs)  # offered, but the integrator level is not measured yet
    assert sup.reference is None and all(sup.fallback_frames[150:])


@pytest.mark.e2e
def test_failed_probation_waits_for_a_new_version(tiny_env, tiny_gain):
    sup, _, _ = _run(tiny_env, tiny_gain, "weak", frames=700, start=0)
    assert len(sup.trips) == 1 and not sup.accepted_once and sup.trips[0].mode == "probation"
    n = len(sup.trips)
    obs = np.zeros(tiny_env.grid_shape, dtype=np.float32)
    for _ in range(400):
        sup.act(obs + 1.0)
    assert len(sup.trips) == n  # no retry of the failed version...
    sup.offer(2)
    sup.act(obs + 1.0)
    assert sup.driving == "probation"  # ...until a new one is offered


def test_rollback_on_a_non_finite_loss(tiny_env):
    from po4ao.config import PO4AOConfig
    from po4ao.control.po4ao import EpisodeBuffer, PO4AOLearner

    cfg = PO4AOConfig(history_obs=3, history_act=3, ensemble_size=3, filters=8, episode_frames=40)
    learner = PO4AOLearner(cfg, tiny_env.grid, tiny_env.model.projection, base_gain=0.5)
    rng = np.random.default_rng(0)
    n = tiny_env.grid_shape[0]
    buf = EpisodeBuffer(3, 3, 3, seed=0, validation_fraction=0.2)
    for _ in range(2):
        buf.add_episode(rng.normal(size=(41, n, n)).astype(np.float32) * tiny_env.active_mask,
                        rng.normal(size=(40, n, n)).astype(np.float32) * tiny_env.active_mask)
    learner.set_scale(buf.obs[0])
    good = learner.train_round(buf)
    assert not good.events and good.version == 1 and len(good.validation_loss) == 3
    pol = [p.detach().clone() for p in learner.policy.parameters()]
    dyn = [p.detach().clone() for p in learner.dynamics.parameters()]

    real_rollout = learner.loss.rollout

    def nan_rollout(state, policy, generator=None):
        loss, powers = real_rollout(state, policy, generator)
        return loss * float("nan"), powers

    learner.loss.rollout = nan_rollout
    real_dyn = learner._dynamics_loss
    learner._dynamics_loss = lambda *a: real_dyn(*a) * float("inf")
    bad = learner.train_round(buf)
    assert len(bad.events) == 2 and "dynamics rolled back" in bad.events[0] and "policy rolled back" in bad.events[1]
    assert bad.version == 1  # no new policy version
    for a, b in zip(pol, learner.policy.parameters()):
        assert torch.equal(a, b)
    for a, b in zip(dyn, learner.dynamics.parameters()):
        assert torch.equal(a, b)

    learner.loss.rollout, learner._dynamics_loss = real_rollout, real_dyn
    again = learner.train_round(buf)  # it carries on
    assert not again.events and again.version == 2 and np.isfinite(again.policy_loss)


@pytest.mark.e2e
def test_a_condition_that_opened_the_loop_now_stays_near_the_integrator(tmp_path):
    """`tiny`, seed 3, winds 40/60 m/s: before the supervisor, the integrator-based policy and the ensemble
    penalty, the policy opened the loop at the hand-over (117 -> 2470 -> 6247 nm while the integrator held
    107-124 nm on the same turbulence). Now no episode after the warm-up is above 1.5x the integrator's."""
    import json

    from po4ao.cli import main

    out = tmp_path / "run"
    assert main(["train", "--preset", "tiny", "--seed", "3", "--frames", "2000", "--no-eval", "--quiet",
                 "--set", "atmosphere.wind_speeds_mps=[40,60]", "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    z = np.load(out / "telemetry.npz")
    po, it = z["train_po4ao_episode_rms_nm"][5:], z["train_integrator_episode_rms_nm"][5:]
    assert len(po) == len(it) == 5
    assert np.all(po < 1.5 * it), (po, it)
    assert s["worst_episode_rms_ratio"] < 1.5 and s["supervisor"]["handed_over"]
    assert z["train_fallback_frames"][:5].tolist() == [200.0] * 5  # the integrator drove the warm-up


class _Ramp(_BadPolicy):
    """The integrator's action plus a constant push: the command walks off along ``push`` every frame."""

    def __init__(self, gain, push):
        super().__init__(gain, "ramp")
        self.push = push

    def propose(self, obs):
        return (self.gain * obs + self.push).astype(np.float32)


def _walk_off(restore_frames, bad_powers, delay=2, push_scale=3.0):
    """30 frames of the integrator, then the ramp offered: five frames at the integrator level, then frames of
    the given observed powers (in units of the level). Returns the commands sent and the supervisor."""
    n, gain = 8, 0.5
    rng = np.random.default_rng(0)
    push = push_scale * rng.normal(size=(n, n)).astype(np.float32)
    cfg = SupervisorConfig(reference_frames=30, probation_frames=50, restore_frames=restore_frames)
    sup = Supervisor(_Ramp(gain, push), Integrator(gain), cfg, stroke=1e6, leak=1.0, delay_frames=delay)
    sup.reset(command=np.zeros((n, n)))
    sup.primed_level = float(n * n)  # an observation of ones is at the level
    commands = [np.zeros((n, n))]
    for p in [1.0] * 35 + list(bad_powers):
        if len(commands) == 31:
            sup.offer(1)  # the integrator has driven 30 frames: its command moves 0.5 a frame per actuator
        commands.append(commands[-1] + sup.act(np.full((n, n), np.sqrt(p), dtype=np.float32)))
    return commands, sup


def test_a_trip_restores_the_last_command_before_the_walk_off():
    # the integrator drives frames 0-29, the ramp from frame 30 on: commands[31] is its first command and each
    # of its steps is beyond twice the integrator's move, so no later measurement vouches for one, though they
    # all look fine (as a pyramid's do while its optical gain collapses); the spike at frame 35 trips and the
    # mirror goes back to commands[30] in that one frame, whatever the delay
    for delay in (1, 2):
        commands, sup = _walk_off(restore_frames=10, bad_powers=[100.0], delay=delay)
        assert sup.trips[0].reason == "residual spike" and sup.restores == 1
        np.testing.assert_allclose(commands[-1], commands[30], atol=1e-4)


def test_no_restore_when_switched_off_stale_or_within_the_integrators_motion():
    commands, sup = _walk_off(restore_frames=0, bad_powers=[100.0])
    assert sup.trips and sup.restores == 0  # bumpless: the integrator's action on top of the command
    np.testing.assert_allclose(commands[-1] - commands[-2], 0.5 * np.full((8, 8), 10.0), atol=1e-4)
    # the last good measurement (frame 31, of commands[30]) is 4 frames old at the trip: beyond restore_frames 3
    commands, sup = _walk_off(restore_frames=3, bad_powers=[100.0])
    assert sup.trips and sup.restores == 0
    # a policy that moved the mirror no more than the integrator does: the old command would just be stale
    commands, sup = _walk_off(restore_frames=10, bad_powers=[100.0], push_scale=0.0)
    assert sup.trips and sup.restores == 0


def _ramp_on_tiny(env, gain, restore_frames):
    """The integrator closes `tiny` for 300 frames under the supervisor; then a policy that walks the command
    off along KL mode 10 (200 nm RMS more per frame) is offered. Residual of every frame after the offer."""
    k = env.calibration.controlled_modes[:, 10]
    push = env.to_grid(k / NM / env.bench.rms_nm(env.bench.dm.opd(k))) * 200.0
    cfg = SupervisorConfig(reference_frames=100, restore_frames=restore_frames)
    sup = Supervisor(_Ramp(gain, push), Integrator(gain), cfg, env.cfg.dm.stroke_m / NM, env.cfg.loop.leak,
                     env.cfg.loop.delay_frames)
    obs = env.loop.reset(seed=5)
    sup.reset(command=env.to_grid(env.loop.command))
    tel, obs = rollout(env.loop, sup, 300, obs)
    sup.offer(1)
    tel, _ = rollout(env.loop, sup, 60, obs)
    return sup, np.asarray(tel.residual_rms_nm)


@pytest.mark.e2e
def test_on_the_real_loop_the_restore_takes_the_walk_off_out_at_once(tiny_env, tiny_gain):
    plain, r_plain = _ramp_on_tiny(tiny_env, tiny_gain, restore_frames=0)
    fixed, r_fixed = _ramp_on_tiny(tiny_env, tiny_gain, restore_frames=10)
    assert plain.trips and fixed.trips and plain.trips[0].frame == fixed.trips[0].frame
    assert plain.restores == 0 and fixed.restores == 1
    t = fixed.trips[0].frame - 300 + 1  # the restored command is on the mirror from the next frame on
    # same frames up to the trip; right after it, the restore has taken the walk-off out, bumpless has not
    np.testing.assert_allclose(r_plain[:t], r_fixed[:t])
    assert r_fixed[t:t + 3].mean() < 0.7 * r_plain[t:t + 3].mean()
    # and the integrator, holding for the frame whose measurement is of the undone command, does not overshoot
    assert r_fixed[t:].mean() < r_plain[t:].mean()


_NON_MODULATED_TINY = ["wfs.modulation_lambda_over_d=0", "wfs.modulation_steps=1", "wfs.pupil_separation=1.5",
                       "wfs.field_stop_lambda_over_d=8"]


@pytest.fixture(scope="module")
def non_modulated_tiny():
    from po4ao.config import load_config
    from po4ao.sim import make_env

    return make_env(load_config("tiny", overrides=_NON_MODULATED_TINY + ["supervisor.recapture_frames=60"]))


def _kicked(env, recapture_frames, mode, amplitude_nm, frames=250, recover_lost=True):
    """The integrator (gain 0.9) closes the non-modulated `tiny` loop under the supervisor for 200 frames; then
    KL mode ``mode`` is kicked onto the mirror. Residual of the frames after the kick, and the supervisor."""
    cfg = SupervisorConfig(reference_frames=100, recapture_frames=recapture_frames, recover_lost=recover_lost)
    sup = Supervisor(_BadPolicy(0.9, "nan"), Integrator(0.9), cfg, env.cfg.dm.stroke_m / NM, env.cfg.loop.leak,
                     env.cfg.loop.delay_frames, env.cfg.supervisor.recapture_gain, command_coefficients(env.model))
    obs = env.loop.reset(seed=2)
    sup.reset(command=env.to_grid(env.loop.command))
    obs = rollout(env.loop, sup, 200, obs)[1]
    if amplitude_nm:
        env.kick(env.calibration.controlled_modes[:, mode] * amplitude_nm)
        sup.sync_command(env.to_grid(env.loop.command))
    tel, _ = rollout(env.loop, sup, frames, obs)
    return sup, np.asarray(tel.residual_rms_nm)


@pytest.mark.e2e
def test_a_lost_non_modulated_loop_is_recaptured_with_modulation(non_modulated_tiny):
    """A kick the non-modulated pyramid cannot recapture (measured: 1042 nm over the last 50 of 250 frames,
    from a level of 51.8 nm): its measurement stays at the usual level while the command's KL modes leave their
    range (50.6x their usual power); the supervisor sees the command, flattens the mirror, closes with the modulated
    pyramid, and the loop is back at its level (51.8 nm). No recapture where the integrator holds or recovers by
    itself."""
    env = non_modulated_tiny
    _, calm = _kicked(env, 60, 0, 0.0)
    level = calm[-50:].mean()
    lost, r_lost = _kicked(env, 0, 40, 400.0, recover_lost=False)  # nothing watches the loop
    assert r_lost[-50:].mean() > 4 * level and lost.recoveries == 0
    back, r_back = _kicked(env, 60, 40, 400.0)
    assert back.recaptures == 1 and any(e.startswith("loop lost") for _, e in back.events)
    assert not back.modulation_request and not env.loop.modulated  # the modulation is off again
    assert r_back[-50:].mean() < 1.2 * level
    for mode, amplitude in ((0, 0.0), (20, 200.0)):
        sup, r = _kicked(env, 60, mode, amplitude)
        assert sup.recaptures == 0 and r[-50:].mean() < 1.2 * level


def test_the_lost_loop_coordinates_are_the_commands_kl_coefficients_in_nm_rms(tiny_env):
    """A command image of KL mode i at ``a`` nm RMS over the pupil has coefficient ``a`` on mode i and 0 on the
    others (pupil-orthonormal modes); the supervisor scores each in units of its own usual mean square."""
    cal = tiny_env.calibration
    n = cal.n_controlled
    coefficients = command_coefficients(tiny_env.model)
    for mode in (0, n // 2, n - 1):
        command = tiny_env.to_grid(cal.controlled_modes[:, mode] * 30.0)
        assert tiny_env.bench.rms_nm(tiny_env.bench.dm.opd(cal.controlled_modes[:, mode] * 30e-9)) \
            == pytest.approx(30.0, rel=0.02)
        expected = np.zeros(n)
        expected[mode] = 30.0
        np.testing.assert_allclose(coefficients(command), expected, atol=1e-3)


_SATURABLE_TINY = ["atmosphere.wind_speeds_mps=[40,60]", "dm.stroke_m=2e-6"]
"""`tiny` with fast winds and a 2 um stroke: a mirror walked 1 um RMS off along a mix of the controlled modes is
out of the modulated pyramid's capture range, and the plain integrator at 0.8 does not bring it back (997 nm over
the last 100 of 400 frames; 1463 nm from 1.5 um; 600 nm it recovers from; measured), as on the coarse-pitch 8 m
bench of the issue (1.1 um held for 1500 frames at the stroke, 108 nm 50 frames after a flattening)."""


@pytest.fixture(scope="module")
def saturable_tiny():
    from po4ao.config import load_config
    from po4ao.sim import make_env

    return make_env(load_config("tiny", overrides=_SATURABLE_TINY))


def _mix(env):
    cal = env.calibration
    k = cal.controlled_modes
    mix = k @ np.random.default_rng(0).normal(size=k.shape[1])
    return mix / np.sqrt(mix @ cal.gram @ mix)  # 1 nm RMS over the pupil per nm


class _Saturate(_BadPolicy):
    """A policy that learned a wrong direction: a push of ``step`` nm RMS a frame along a fixed mix of the controlled
    modes, whatever it observes."""

    def __init__(self, direction, step):
        super().__init__(0.8, "push")
        self.direction, self.step = direction, step

    def propose(self, obs):
        return (self.step * self.direction).astype(np.float32)


def _supervised(env, policy, frames, walk_off_nm=0.0, **cfg):
    """The integrator (0.8) closes the loop under the supervisor for 300 frames; then either the mirror is walked
    off by ``walk_off_nm`` RMS along the mix (what a policy left it at: the supervisor is told of the command) or
    ``policy`` is offered. Residual per frame after that, the supervisor, the integrator's level."""
    sup_cfg = SupervisorConfig(reference_frames=100, **cfg)
    sup = Supervisor(policy, Integrator(0.8), sup_cfg, env.model.stroke, env.model.leak, env.model.delay_frames,
                     power=lambda img: float(env.model.power(env.from_grid(img))))
    obs = env.loop.reset(seed=5)
    sup.reset(command=env.to_grid(env.loop.command))
    tel, obs = rollout(env.loop, sup, 300, obs)
    level = float(np.mean(tel.residual_rms_nm[100:]))
    if walk_off_nm:
        env.kick(_mix(env) * walk_off_nm)
        sup.sync_command(env.to_grid(env.loop.command))
    else:
        sup.offer(1)
    tel, _ = rollout(env.loop, sup, frames, obs)
    return np.asarray(tel.residual_rms_nm), sup, level


@pytest.mark.e2e
def test_a_lost_loop_under_the_fallback_is_flattened_and_closed_again(saturable_tiny):
    """The issue's mechanism on a `tiny`-sized bench: the mirror walked out of the modulated pyramid's capture range,
    and the integrator drives a loop it cannot bring back. Judged on what it observes (its running residual above
    twice its level for 50 frames), the supervisor flattens the mirror and the integrator closes it again."""
    env = saturable_tiny
    held, plain, level = _supervised(env, _BadPolicy(0.8, "nan"), 400, 1000.0, recover_lost=False)
    assert plain.recoveries == 0 and held[-100:].mean() > 4 * level  # without the loop watch it stays lost
    back, sup, _ = _supervised(env, _BadPolicy(0.8, "nan"), 400, 1000.0)
    assert sup.recoveries == 1 and any(e.startswith("loop lost") for _, e in sup.events)
    lost_at = next(f for f, e in sup.events if e.startswith("loop lost")) - 300
    assert lost_at <= sup.cfg.lost_frames + 5  # detected as soon as the running residual has been high long enough
    recovered = lost_at + int(np.argmax(back[lost_at:] < 1.2 * level))
    assert recovered - lost_at <= 60, (lost_at, recovered)  # back at the integrator's level within 60 frames
    assert back[-100:].mean() < 1.2 * level
    lost = np.asarray(sup.lost_flags[300:])
    assert lost[5:lost_at + 1].all() and not lost[-50:].any()  # the lost frames are counted, the recovered ones not
    assert sup.summary()["frames_lost"] == int(lost.sum()) and sup.summary()["recoveries"] == 1
    # a walk-off the integrator recovers from by itself is left to it
    small, calm, _ = _supervised(env, _BadPolicy(0.8, "nan"), 400, 600.0)
    assert calm.recoveries == 0 and small[-100:].mean() < 1.2 * level


@pytest.mark.e2e
def test_a_stroke_trip_leaves_the_mirror_where_the_integrator_holds_it(saturable_tiny):
    """A policy drives the command to the stroke (only the stroke check is armed). The refused command never reaches
    the mirror. While a fresh good command vouches for the mirror's own, the integrator takes that over bumpless; had
    the mirror walked off from the good command, it is put back on it; with nothing fresh to vouch for it, the mirror
    is flattened and the loop closed again (never left on a state nobody knows the integrator holds). Each way the
    loop is back at the integrator's level."""
    env = saturable_tiny
    loose = {"trip_ratio": 1e3, "spike_ratio": 1e4, "action_ratio": 1e3, "command_ratio": 1e3, "stroke_fraction": 1.0}
    # at these winds the integrator's own command moves as much in 3 frames as a push of 100 nm a frame: those
    # pushes are usual moves and their commands are vouched for; pushes of 150 nm are not. Without restores
    # (``restore_frames`` 0) no chain of usual moves is kept, and nothing vouches for the mirror.
    for push, restore_frames, restores, recoveries in ((100.0, 10, 0, 0), (150.0, 10, 1, 0), (150.0, 0, 0, 1)):
        r, sup, level = _supervised(env, _Saturate(env.to_grid(_mix(env)), push), 400, restore_frames=restore_frames,
                                    **loose)
        assert sup.trips and sup.trips[0].reason == "stroke", sup.trips
        assert (sup.restores, sup.recoveries) == (restores, recoveries), (push, restore_frames, sup.events)
        assert r[-100:].mean() < 1.2 * level, (push, restore_frames, r[-100:].mean(), level)


@pytest.mark.e2e
def test_a_training_whose_policy_drives_the_mirror_to_the_stroke_keeps_its_episodes(saturable_tiny):
    """In training, once the policy has earned the loop, it pushes the mirror along the mix (100 nm a frame, only
    the stroke check armed) until the stroke trips it: the supervisor hands back a loop the integrator holds, and
    no episode after the hand-over is worse than 1.5x the integrator's on the same turbulence (the record's truth)."""
    from po4ao.config import load_config
    from po4ao.experiments.summary import build_summary
    from po4ao.experiments.train import new_controller, train_segment

    loose = ["supervisor.trip_ratio=1000", "supervisor.spike_ratio=10000", "supervisor.action_ratio=1000",
             "supervisor.command_ratio=1000", "supervisor.stroke_fraction=1.0"]
    cfg = load_config("tiny", overrides=_SATURABLE_TINY + loose + [
        "po4ao.warmup_episodes=3", "po4ao.handover_dynamics_iterations=60", "po4ao.handover_policy_iterations=30",
        "eval.gain_candidates=[0.4,0.6,0.8]", "eval.gain_search_frames=120"])
    env = saturable_tiny
    ctl, _ = new_controller(cfg, env.loop, 3, False)
    agent, push = ctl.supervisor.primary, 100.0 * env.to_grid(_mix(env))
    fault = {"left": None}
    propose = agent.propose

    def pushing(obs):
        action = propose(obs)
        if fault["left"] is None and ctl.supervisor.driving == "accepted":
            fault["left"] = 40
        if fault["left"]:
            fault["left"] -= 1
            return (action + push).astype(np.float32)
        return action

    agent.propose = pushing
    train_segment(ctl, env.loop, cfg, 8)
    s = build_summary(ctl.state, cfg, env.loop, None, 0)["supervisor"]
    assert fault["left"] is not None, "the policy never earned the loop"
    assert any("trip (stroke)" in e["event"] for e in s["events"]), s["events"]
    worst = s["worst_episode_after_handover"]
    assert worst["residual_rms_ratio"] is not None and worst["residual_rms_ratio"] < 1.5, worst
    assert s["frames_lost_after_handover"] < 100


@pytest.mark.e2e
def test_an_integrator_window_measures_the_level_anew_and_gives_the_loop_back(tiny_env, tiny_gain):
    """``integrator_window(n)``: the plain integrator drives the next n frames (no trip is recorded), the level is
    measured on them, and the policy comes back through probation."""
    sup_cfg = SupervisorConfig(reference_frames=100, probation_frames=50)
    sup = Supervisor(_BadPolicy(tiny_gain, "drift", start=10**9), Integrator(tiny_gain), sup_cfg,
                     tiny_env.model.stroke, tiny_env.model.leak)
    obs = tiny_env.loop.reset(seed=5)
    sup.reset(command=tiny_env.to_grid(tiny_env.loop.command))
    sup.offer(1)
    _, obs = rollout(tiny_env.loop, sup, 400, obs)
    assert sup.driving == "accepted"
    before = list(sup._refs)
    sup.integrator_window(100)
    _, obs = rollout(tiny_env.loop, sup, 100, obs)
    assert all(sup.fallback_frames[-100:]) and not sup.trips
    assert list(sup._refs) != before and len(sup._refs) == 100  # the level is the window's
    _, obs = rollout(tiny_env.loop, sup, 60, obs)
    assert not any(sup.fallback_frames[-55:]) and sup.driving == "accepted"
    assert any(e.startswith("integrator window") for _, e in sup.events)


@pytest.mark.e2e
def test_a_stale_level_is_measured_anew_and_the_mirror_left_alone(tiny_env, tiny_gain):
    """The level carried from training (``primed_level``) can be stale: here a third of the loop's real one, as if
    the seeing had worsened. The healthy loop is above it for ``lost_frames``, but the integrator holds it (its power
    steady, its command of the usual size): the supervisor measures the level anew and does not flatten the mirror."""
    sup_cfg = SupervisorConfig(reference_frames=100)
    primary, told = _BadPolicy(tiny_gain, "nan"), []
    primary.conditions_changed = lambda: told.append(sup.frame)  # the primary hears it (the EOF forgets its data)
    sup = Supervisor(primary, Integrator(tiny_gain), sup_cfg, tiny_env.model.stroke,
                     tiny_env.model.leak, power=lambda img: float(tiny_env.model.power(tiny_env.from_grid(img))))
    obs = tiny_env.loop.reset(seed=5)
    sup.reset(command=tiny_env.to_grid(tiny_env.loop.command))
    tel, obs = rollout(tiny_env.loop, sup, 300, obs)
    level = sup.reference
    assert level is not None and sup.recoveries == 0
    sup.primed_level = level / 3
    sup._refs.clear()  # as at the start of an evaluation: only the primed level is known
    tel, _ = rollout(tiny_env.loop, sup, 1200, obs)
    assert sup.recoveries == 0, sup.events
    assert any("holds the loop steady" in e and "measured anew" in e for _, e in sup.events), sup.events
    assert told == [f for f, e in sup.events if "measured anew" in e]
    assert sup.primed_level is None and sup.reference > level / 2  # the stale level is gone, the loop's measured
    assert np.mean(tel.residual_rms_nm[-200:]) < 1.2 * np.mean(tel.residual_rms_nm[:100])


def test_a_loop_the_integrator_is_bringing_back_is_not_lost():
    """The loss watch after a few late frames at 1 kHz: the power spikes for ten frames (capped at ``spike_ratio``)
    and falls back to the level; its running mean stays above ``trip_ratio`` for longer than ``lost_frames``, but the
    frames themselves do not, so the loop is not lost. A loop that stays high is lost after ``lost_frames``."""
    from po4ao.control.supervisor.watch import PowerWatch

    cfg = SupervisorConfig()
    transient = [30.0] * 10 + [1.0] * 200
    watch = PowerWatch(cfg, stroke=1.0)
    assert not any(watch.update(1.0, 1.0, None) for _ in range(100))
    flags, lost = [], []
    for p in transient:
        flags.append(watch.update(p, 1.0, None))
        lost.append(watch.lost)
    assert not any(lost) and sum(flags) == 10 and watch.run == 0
    ema = [1.0]  # the running mean alone: what judged such loops lost before
    for p in transient:
        ema.append(ema[-1] + (min(p, cfg.spike_ratio) - ema[-1]) / cfg.ema_frames)
    assert sum(e > cfg.trip_ratio for e in ema) > cfg.lost_frames
    held = PowerWatch(cfg, stroke=1.0)
    lost_at = next(i for i in range(500) if held.update(3.0, 1.0, None) and held.lost)
    assert lost_at == cfg.lost_frames - 1  # its first frame starts the running mean at 3x: lost from there


def test_a_loop_held_above_the_level_is_told_from_one_that_walks_off():
    """:meth:`PowerWatch.steady`: a run of ``lost_frames`` frames at 3x the level is steady; one that doubles over
    them (the coarse 8 m walk-off grew 1.4x in 20 frames) is not, nor one at 12x the level, nor one with an actuator
    at the stroke in any of its frames, nor a run not yet judged."""
    from po4ao.control.supervisor.watch import PowerWatch

    cfg = SupervisorConfig()
    n = cfg.lost_frames
    rng = np.random.default_rng(0)
    held = PowerWatch(cfg, stroke=1.0)
    for _ in range(n - 1):
        held.update(3.0 * (1 + 0.1 * rng.standard_normal()), 1.0, None)
    assert not held.steady(1.0)  # not judged yet
    held.update(3.0, 1.0, None)
    assert held.lost and held.steady(1.0)
    for _ in range(3 * n):  # the ring keeps the last n frames: still steady
        held.update(3.0 * (1 + 0.1 * rng.standard_normal()), 1.0, None)
    assert held.steady(1.0) and not held.steady(0.25)  # 12x a level of 0.25
    growing = PowerWatch(cfg, stroke=1.0)
    for i in range(n):
        growing.update(3.0 * 2.0 ** (i / n), 1.0, None)
    assert growing.lost and not growing.steady(1.0)
    at_stroke = PowerWatch(cfg, stroke=1.0)
    for i in range(n):
        at_stroke.update(3.0, 1.0, np.full(4, 0.95 if i == n // 2 else 0.1))
    assert at_stroke.lost and not at_stroke.steady(1.0)
    at_stroke.update(1.0, 1.0, None)  # back under the bound: a new run, the stroke forgotten
    assert at_stroke.run == 0 and not at_stroke.stroke_in_run


@pytest.mark.e2e
def test_no_version_takes_over_a_loop_whose_command_was_just_late(tiny_env, tiny_gain):
    """A served loop says when a command missed its boundary (``amend_applied``): the loop is in a transient, and a
    version offered then waits ``ema_frames`` frames before its probation starts."""
    sup_cfg = SupervisorConfig(reference_frames=100, probation_frames=50)
    sup = Supervisor(_BadPolicy(tiny_gain, "drift", start=10**9), Integrator(tiny_gain), sup_cfg,
                     tiny_env.model.stroke, tiny_env.model.leak)
    obs = tiny_env.loop.reset(seed=5)
    sup.reset(command=tiny_env.to_grid(tiny_env.loop.command))
    _, obs = rollout(tiny_env.loop, sup, 250, obs)
    assert sup.reference is not None and sup.driving == "fallback"
    late = sup.frame
    sup.amend_applied(np.zeros(tiny_env.model.grid.shape, np.float32))
    sup.offer(1)
    _, obs = rollout(tiny_env.loop, sup, sup_cfg.ema_frames, obs)
    assert sup.driving == "fallback"  # held back while the late frame's transient lasts
    _, obs = rollout(tiny_env.loop, sup, 5, obs)
    starts = [f for f, e in sup.events if e.startswith("probation")]
    assert sup.driving == "probation" and starts == [late + sup_cfg.ema_frames + 1], (starts, late)


def test_after_a_change_a_probation_is_judged_on_the_integrators_frames_of_now():
    """A level primed from training belongs to its conditions. Here the conditions worsen 3x while the policy (the
    integrator's own action) drives: it trips on the residual power, the integrator drives the hold-off, and once it
    has driven ``probation_frames`` of it, that is the level (3, not the primed 1), so the policy, no worse than the
    integrator, passes its probation. Judged against the primed level it would fail (3x it), again and again."""
    cfg = SupervisorConfig(reference_frames=300, probation_frames=100, holdoff_frames=150, recover_lost=False)
    sup = Supervisor(_BadPolicy(0.5, "drift", start=10**9), Integrator(0.5), cfg, stroke=1e9)
    sup.reset(command=np.zeros(4))
    sup.primed_level = 1.0
    sup.offer(1)

    def frames(n, power):
        for k in range(n):  # alternating signs: the integrator's command stays bounded
            sup.act(np.full(4, (-1) ** k * math.sqrt(power / 4), np.float32))

    frames(700, 1.0)
    assert sup.driving == "accepted" and not sup.trips and sup.reference == 1.0
    frames(100, 3.0)
    assert [t.reason for t in sup.trips] == ["residual power"] and sup.driving == "fallback"
    tripped = sup.trips[0].frame  # the integrator's action in that frame; it drives from the next
    frames(tripped + cfg.probation_frames - sup.frame, 3.0)
    assert sup.reference == 1.0  # fewer than probation_frames of its own: still the primed level
    frames(1, 3.0)
    assert sup.reference == pytest.approx(3.0)  # the integrator's frames of now
    frames(cfg.holdoff_frames + cfg.probation_frames + 10, 3.0)
    assert sup.driving == "accepted" and len(sup.trips) == 1, sup.events
