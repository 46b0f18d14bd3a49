"""PO4AO components: shapes and masks, projection, batched ensemble, frozen model, data windows, warm-up,
history, checkpoints."""

import json

import numpy as np
import pytest
import torch

from po4ao.config import PO4AOConfig
from po4ao.control.po4ao import (
    CheckpointError,
    DynamicsEnsemble,
    EpisodeBuffer,
    HistoryRing,
    PO4AOAgent,
    PO4AOLearner,
    load_checkpoint,
    save_checkpoint,
    shift_state,
    warmup_sigma,
)


def _learner(env, **kw):
    cfg = PO4AOConfig(history_obs=3, history_act=3, ensemble_size=3, filters=8, episode_frames=40, **kw)
    return PO4AOLearner(cfg, env.grid, env.model.projection, seed=0)


def test_batched_ensemble_equals_members():
    torch.manual_seed(0)
    mask = torch.ones(7, 7)
    dyn = DynamicsEnsemble(4, 3, 2, 8, 3, 0.01, mask)
    state = torch.randn(5, 4, 5, 7, 7)
    action = torch.randn(5, 4, 7, 7)
    out = dyn.forward_members(state, action)
    for e in range(4):
        x = torch.cat([state[:, e], action[:, e].unsqueeze(1)], dim=1)
        torch.testing.assert_close(out[:, e:e + 1], dyn.net.member_forward(e, x), rtol=1e-5, atol=1e-5)
    shared = dyn(state[:, 0], action[:, 0])
    members = torch.stack([dyn.net.member_forward(e, torch.cat([state[:, 0], action[:, 0, None]], 1))[:, 0]
                           for e in range(4)], 1).mean(1)
    torch.testing.assert_close(shared, members, rtol=1e-5, atol=1e-5)


def test_shapes_and_masks(tiny_env):
    learner = _learner(tiny_env)
    n = tiny_env.grid_shape[0]
    s = torch.randn(6, 6, n, n)
    a = learner.policy(s)
    o = learner.dynamics(s, a)
    assert a.shape == (6, n, n) and o.shape == (6, n, n)
    off = ~torch.as_tensor(tiny_env.active_mask)
    assert torch.all(a[:, off] == 0) and torch.all(o[:, off] == 0)


def test_projection_is_idempotent_and_filters_modes(tiny_env):
    learner = _learner(tiny_env)
    proj = learner.policy.projection
    cal = tiny_env.calibration
    x = torch.randn(4, *tiny_env.grid_shape)
    px = proj(x)
    torch.testing.assert_close(proj(px), px, rtol=1e-4, atol=1e-4)

    def as_img(vec):
        return torch.as_tensor(np.stack([tiny_env.to_grid(v) for v in vec.T]))

    filtered = as_img(cal.kl_modes[:, cal.n_controlled:])
    kept = as_img(cal.kl_modes[:, :cal.n_controlled])
    assert proj(filtered).abs().max() < 1e-4 * filtered.abs().max()
    torch.testing.assert_close(proj(kept), kept, rtol=1e-3, atol=1e-4)
    width = min(cal.n_controlled, cal.kl_modes.shape[1] - cal.n_controlled + 1)
    assert proj.left.shape == (cal.n_actuators, width)  # thin factors, no n_act^2 matrix


def _filled_buffer(members=3, k=3, m=3, episodes=3, T=30, n=5):
    buf = EpisodeBuffer(k, m, members, seed=0)
    for e in range(episodes):
        obs = np.full((T + 1, n, n), float(e), dtype=np.float32) + np.arange(T + 1)[:, None, None] * 1e-3
        act = np.full((T, n, n), float(e), dtype=np.float32)
        buf.add_episode(obs, act)
    return buf


def test_windows_never_cross_episodes():
    buf = _filled_buffer()
    batch = [x.numpy() for x in buf.sample_members(200)]  # tensors on the data set's device
    assert buf.sample_members(1).state.device == buf.device
    batch = type(buf.sample_members(1))(*batch)
    assert batch.state.shape == (200, 3, 6, 5, 5)
    for arr in (batch.state, batch.action[:, :, None], batch.next_obs[:, :, None]):
        ep = np.floor(arr[..., 0, 0] + 1e-6)  # the episode id is the integer part
        assert np.all(ep == ep[..., :1])
    ids = np.floor(batch.state[..., 0, 0, 0])
    np.testing.assert_array_equal(np.floor(batch.next_obs[..., 0, 0]), ids)
    # time ordering inside a window: observations increase by one frame per channel
    frac = batch.state[..., :3, 0, 0] - np.floor(batch.state[..., :3, 0, 0])
    np.testing.assert_allclose(np.diff(frac, axis=-1), 1e-3, atol=1e-4)
    states = buf.sample_states(100).numpy()
    assert np.all(np.floor(states[:, :, 0, 0]) == np.floor(states[:, :1, 0, 0]))


def test_bootstrap_differs_per_member_and_capacity():
    buf = _filled_buffer(members=3)
    assert not np.array_equal(buf._boot[0][0], buf._boot[1][0])
    small = EpisodeBuffer(3, 3, 2, capacity_episodes=2, seed=0)
    for e in range(4):
        small.add_episode(np.full((31, 5, 5), e, np.float32), np.full((30, 5, 5), e, np.float32))
    assert len(small) == 2 and small.ids == [2, 3]
    assert set(np.unique(small.sample_states(50)[:, 0, 0, 0].numpy())) <= {2.0, 3.0}
    np.testing.assert_array_equal(small.obs[1][:, 0, 0], 3.0)  # the survivors' frames moved to the front intact


def test_buffer_refuses_bad_episodes():
    buf = EpisodeBuffer(3, 3, 2)
    with pytest.raises(ValueError, match="T\\+1"):
        buf.add_episode(np.zeros((10, 5, 5)), np.zeros((10, 5, 5)))
    bad = np.zeros((31, 5, 5))
    bad[3, 1, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        buf.add_episode(bad, np.zeros((30, 5, 5)))


def test_warmup_schedule():
    sig = [warmup_sigma(e, 10, 2.0) for e in range(12)]
    assert sig[0] == 2.0 and sig[9] == 0.0 and sig[10] == 0.0
    np.testing.assert_allclose(np.diff(sig[:10]), -2.0 / 9)


def test_history_ring_order():
    ring = HistoryRing(3, (2, 2), torch.device("cpu"))
    for v in range(5):
        ring.push(torch.full((2, 2), float(v)))
    np.testing.assert_array_equal(ring.window()[:, 0, 0].numpy(), [2.0, 3.0, 4.0])


def test_shift_state():
    s = torch.arange(6.0).reshape(1, 6, 1, 1).expand(1, 6, 2, 2).clone()
    out = shift_state(s, torch.full((1, 2, 2), 9.0), torch.full((1, 2, 2), 7.0), 3)
    np.testing.assert_array_equal(out[0, :, 0, 0].numpy(), [1, 2, 9, 4, 5, 7])


def _trained(env):
    learner = _learner(env)
    rng = np.random.default_rng(0)
    buf = EpisodeBuffer(3, 3, 3, seed=0)
    n = env.grid_shape[0]
    mask = env.active_mask
    for _ in range(2):
        buf.add_episode(rng.normal(size=(41, n, n)).astype(np.float32) * mask,
                        rng.normal(size=(40, n, n)).astype(np.float32) * mask)
    learner.set_scale(buf.obs[0])
    return learner, buf


def test_policy_step_changes_no_dynamics_weight(tiny_env):
    learner, buf = _trained(tiny_env)
    learner.fit_dynamics(buf, 3)
    before = [p.detach().clone() for p in learner.dynamics.parameters()]
    pol_before = [p.detach().clone() for p in learner.policy.parameters()]
    learner.improve_policy(buf, 3)
    for a, b in zip(before, learner.dynamics.parameters()):
        assert torch.equal(a, b)
    assert any(not torch.equal(a, b) for a, b in zip(pol_before, learner.policy.parameters()))
    assert all(p.requires_grad for p in learner.dynamics.parameters())


def test_checkpoint_round_trip_gives_identical_actions(tiny_env, tmp_path):
    learner, buf = _trained(tiny_env)
    learner.fit_dynamics(buf, 2)
    learner.improve_policy(buf, 2)
    tensors = {"policy": learner.policy.state_dict(), "dynamics": learner.dynamics.state_dict(),
               "policy_optimizer": learner.pol_opt.state_dict()}
    save_checkpoint(tmp_path / "ck", tensors, {"scale_nm": learner.scale}, buf.to_arrays())
    t, meta, data = load_checkpoint(tmp_path / "ck")
    other = _learner(tiny_env)
    other.policy.load_state_dict(t["policy"])
    other.dynamics.load_state_dict(t["dynamics"])
    other.pol_opt.load_state_dict(t["policy_optimizer"])
    buf2 = EpisodeBuffer(3, 3, 3)
    buf2.load_arrays(data)
    np.testing.assert_array_equal(buf2.obs[1], buf.obs[1])
    agents = [PO4AOAgent(lr.policy, meta["scale_nm"] if lr is other else learner.scale, tiny_env.grid_shape)
              for lr in (learner, other)]
    rng = np.random.default_rng(1)
    for _ in range(6):
        o = rng.normal(size=tiny_env.grid_shape).astype(np.float32) * 50 * tiny_env.active_mask
        np.testing.assert_array_equal(agents[0].act(o), agents[1].act(o))


class _Payload:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import os
        return (os.system, (f"touch {self.marker}",))


def test_crafted_pickle_checkpoint_is_refused(tmp_path):
    ck = tmp_path / "ck"
    save_checkpoint(ck, {"policy": {}}, {"x": 1})
    marker = tmp_path / "pwned"
    torch.save({"policy": _Payload(marker)}, ck / "weights.pt")
    with pytest.raises(CheckpointError, match="refused"):
        load_checkpoint(ck)
    assert not marker.exists()
    np.savez(ck / "buffer.npz", evil=np.array([_Payload(marker)], dtype=object))
    torch.save({"policy": {}}, ck / "weights.pt")
    with pytest.raises(CheckpointError, match="buffer.npz"):
        load_checkpoint(ck)
    assert not marker.exists()
    (ck / "buffer.npz").unlink()  # the same in an episode file of a data set folder
    (ck / "data").mkdir()
    np.savez(ck / "data" / "episode-000000.npz", obs=np.array([_Payload(marker)], dtype=object))
    (ck / "meta.json").write_text(json.dumps({"format_version": 5, "x": 1,
                                              "dataset": {"episode_ids": [0], "next_id": 1}}))
    with pytest.raises(CheckpointError, match="episode-000000.npz"):
        load_checkpoint(ck)
    assert not marker.exists()


def test_missing_checkpoint(tmp_path):
    with pytest.raises(CheckpointError, match="missing"):
        load_checkpoint(tmp_path)


def test_training_is_deterministic_with_a_seed(tiny_env):
    params = []
    for _ in range(2):
        learner, buf = _trained(tiny_env)
        learner.fit_dynamics(buf, 3)
        learner.improve_policy(buf, 3)
        params.append([p.detach().clone() for p in learner.policy.parameters()])
    for a, b in zip(*params):
        assert torch.equal(a, b)


def test_projection_forms_agree(tiny_env):
    """The direct (K_c K_c^T G) and complement (I - K_r K_r^T G) forms are the same projection."""
    from po4ao.loop import ProjectionFactors

    cal = tiny_env.calibration
    k = cal.controlled_modes
    direct = ProjectionFactors(cal.gram @ k, k.T, False)
    p = cal.piston / np.sqrt(cal.piston @ cal.gram @ cal.piston)
    rest = np.concatenate([cal.kl_modes[:, cal.n_controlled:], p[:, None]], axis=1)
    compl = ProjectionFactors(cal.gram @ rest, rest.T, True)
    x = np.random.default_rng(0).normal(size=(5, cal.n_actuators))
    np.testing.assert_allclose(direct.apply(x), compl.apply(x), atol=1e-8)
    assert cal.projection_factors().complement  # tiny keeps 85 % of its modes: the complement is thinner


def test_warmup_noise_lies_in_the_controlled_subspace(tiny_env):
    """The binary exploration noise is projected on the controlled KL modes: no filtered mode, no piston,
    nothing off the active actuators."""
    from po4ao.control.po4ao import NoisyIntegrator

    cal = tiny_env.calibration
    noisy = NoisyIntegrator(0.5, 40.0, cal.projection_factors(), tiny_env.grid, np.random.default_rng(0))
    for _ in range(3):
        img = noisy.noise()
        assert np.all(img[~tiny_env.active_mask] == 0)
        x = tiny_env.from_grid(img).astype(np.float64)
        coeffs = cal.kl_modes.T @ (cal.gram @ x)  # pupil-orthonormal KL coefficients
        piston = cal.piston @ cal.gram @ x / np.sqrt(cal.piston @ cal.gram @ cal.piston)
        kept = np.sum(coeffs[:cal.n_controlled] ** 2)
        assert np.sum(coeffs[cal.n_controlled:] ** 2) < 1e-8 * kept and piston**2 < 1e-8 * kept
        assert np.sqrt(kept) > 0


def test_bootstrap_fit_starts_a_closed_loop():
    """`loop.bootstrap: fit` starts the mirror at the fit of the turbulence on the controlled modes: the
    first residual is far below open loop and the integrator holds it."""
    from po4ao.config import load_config
    from po4ao.control import Integrator
    from po4ao.run.rollout import rollout
    from po4ao.sim import make_loop

    open_loop = make_loop(load_config("tiny"))
    fit_loop = make_loop(load_config("tiny", overrides=["loop.bootstrap=fit"]))
    open_loop.reset(seed=4)
    signals = fit_loop.reset(seed=4)
    open_info, fit_info = open_loop.diagnostics(), fit_loop.diagnostics()
    assert fit_info["residual_rms_nm"] < 0.3 * open_info["residual_rms_nm"]
    tel, _ = rollout(fit_loop, Integrator(0.5), 60, signals)
    assert max(tel.residual_rms_nm) < 3 * fit_info["residual_rms_nm"]


def _pol_ensemble(k=4, m=4, delay=2, n=7):
    torch.manual_seed(1)
    dyn = DynamicsEnsemble(3, k, m, 8, 3, 0.01, torch.ones(n, n), delay=delay)
    for p in dyn.parameters():  # a trained-looking network, not the zero start
        torch.nn.init.normal_(p, std=0.3)
    return dyn


@pytest.mark.parametrize("delay", [1, 2, 3])
def test_pol_dynamics_act_through_the_calibrated_loop_only(delay):
    """The action that reaches the mirror by t+1 moves the prediction by exactly -1, whatever the weights;
    the actions too recent to reach it do not move it at all."""
    k, m, n = 4, 4, 7
    dyn = _pol_ensemble(k, m, delay, n)
    state, action = torch.randn(5, k + m, n, n), torch.randn(5, n, n)
    base = dyn.members_on(state, action)
    bump = torch.randn(n, n)
    acting = (lambda s, a: (s, a + bump)) if delay == 1 else None
    if delay > 1:
        def acting(s, a):
            s = s.clone()
            s[:, k + m + 1 - delay] += bump
            return s, a
    s2, a2 = acting(state, action)
    torch.testing.assert_close(dyn.members_on(s2, a2) - base, -bump.expand_as(base), rtol=0, atol=1e-5)
    for age in range(delay - 1):  # a_t .. a_{t+2-d}
        s3, a3 = state.clone(), action.clone()
        if age == 0:
            a3 = a3 + bump
        else:
            s3[:, k + m - age] += bump
        torch.testing.assert_close(dyn.members_on(s3, a3), base, rtol=0, atol=1e-6)


def test_pol_dynamics_start_as_the_linear_loop_and_see_increments():
    k, m, n, d = 3, 3, 5, 2
    dyn = DynamicsEnsemble(2, k, m, 8, 3, 0.01, torch.ones(n, n), delay=d)
    state, action = torch.randn(4, k + m, n, n), torch.randn(4, n, n)
    out = dyn.members_on(state, action)  # untrained: o_t - a_{t-1}, for every member
    expect = (state[:, k - 1] - state[:, k + m - 1]).unsqueeze(1).expand_as(out)
    torch.testing.assert_close(out, expect)
    x, _ = dyn.inputs(state, action)  # the increments dp_t = o_t - o_{t-1} + a_{t-2}, newest first
    torch.testing.assert_close(x[:, 0], state[:, k - 1] - state[:, k - 2] + state[:, k + m - 2])
    torch.testing.assert_close(x[:, -1], state[:, k - 1])
    assert x.shape[1] == dyn.channels == min(k - 1, m - d + 1) + 1


def test_pol_dynamics_refuse_a_delay_the_state_cannot_hold(tiny_env):
    from po4ao.config import ConfigError, load_config

    with pytest.raises(ValueError, match="delay"):
        DynamicsEnsemble(2, 3, 1, 8, 3, 0.01, torch.ones(5, 5), delay=2)
    with pytest.raises(ConfigError, match="po4ao.history_act"):
        load_config("tiny", None, ("loop.delay_frames=3", "po4ao.history_act=2"))


def test_rollout_noise_is_measured_and_the_check_is_repeatable(tiny_env):
    learner = _learner(tiny_env, validation_fraction=0.25)
    learner.scale = 1.0
    buf = EpisodeBuffer(3, 3, 3, seed=0, validation_fraction=0.25)
    rng = np.random.default_rng(0)
    n = tiny_env.grid_shape[0]
    mask = tiny_env.active_mask.astype(np.float32)
    for _ in range(2):
        obs = rng.normal(size=(41, n, n)).astype(np.float32) * mask
        buf.add_episode(obs, rng.normal(size=(40, n, n)).astype(np.float32) * mask * 0.1)
    std = learner.estimate_observation_noise(buf)
    assert std is not None and std.shape == (n, n)
    active = torch.as_tensor(tiny_env.active_mask)
    # white unit-variance observations: nothing is predictable, so the error std is about 1 (plus model error)
    assert 0.7 < float(std[active].mean()) < 2.0 and float(std[~active].abs().max()) == 0.0
    learner.loss.noise_std = std
    learner.base_gain = 0.5
    one, two = learner.check_handover(buf), learner.check_handover(buf)
    assert one is not None and one.policy_power == two.policy_power and one.integrator_power == two.integrator_power


def test_checkpoints_from_before_a_field_keep_what_they_were_trained_with():
    from po4ao.control.po4ao.checkpoint import _with_old_defaults

    old = {"po4ao": {"history_obs": 15}, "loop": {"gain": 0.5}}
    got = _with_old_defaults(old)
    assert got["po4ao"] == {"dynamics_input": "state", "rollout_noise": False, "history_obs": 15}
    assert _with_old_defaults({"po4ao": {"dynamics_input": "pol"}})["po4ao"]["dynamics_input"] == "pol"
    # before format 4 the policy minimised the Euclidean power: a resumed old training keeps that objective
    assert _with_old_defaults(old, 3)["po4ao"]["objective"] == "euclidean" and "objective" not in got["po4ao"]


def test_an_episode_with_a_recapture_is_not_data_for_the_dynamics():
    """Algorithm 1 adds every episode to the data set except one in which the supervisor recovered a lost loop
    (another sensor's measurements, frames far off the working point), unless the data set is still empty."""
    from types import SimpleNamespace

    from po4ao.control.po4ao.algorithm import PO4AOTraining
    from po4ao.control.po4ao.buffer import EpisodeBuffer
    from po4ao.control.po4ao.trainer import RoundStats
    from po4ao.loop import ActuatorGrid

    rng = np.random.default_rng(0)
    recovered = [True, False, True, False]  # a recovery inside episodes 0 and 2
    seen: list[tuple[int, bool, int]] = []
    buffer = EpisodeBuffer(k=2, m=2, members=1)
    learner = SimpleNamespace(cfg=SimpleNamespace(warmup_episodes=1, warmup_noise=0.0, episode_frames=20),
                              scale=1.0, train_round=lambda buf, handover: RoundStats(0.0, 0.0, 0.0),
                              snapshot=lambda: None, version=0)

    class Sup:
        frame, trips, events, recaptures, recoveries = 0, [], [], 0, 0
        primary = SimpleNamespace(version=0)
        modulation_request = False
        cfg = SimpleNamespace(level_window_every=0, reference_frames=100)

        def __init__(self) -> None:
            self.fallback_frames: list[bool] = []

        def set_fallback(self, controller, clean):
            pass

        def act(self, obs):
            self.frame += 1
            self.fallback_frames.append(True)
            if self.frame % 20 == 10 and recovered[(self.frame - 1) // 20]:
                self.recoveries += 1
            return rng.normal(size=(3, 3))

    algo = PO4AOTraining(learner, buffer, Sup(), 0.5, None, ActuatorGrid(np.ones((3, 3), bool)), rng)
    algo.callbacks.append(lambda ep, data, stats: seen.append((ep, data.added, len(buffer))))
    obs = rng.normal(size=(3, 3))
    for _ in range(80):
        algo.act(obs)
    algo.finish(obs)
    # the first has a recovery but the data set is empty: kept (and said so); the third is left out
    assert seen == [(0, True, 1), (1, True, 2), (2, False, 2), (3, True, 3)]


def test_the_policy_objective_and_the_supervisor_measure_one_power():
    """One power metric: PO4AO's objective (the trainer's ResidualPower) is the loop model's power, the one the
    supervisor and the tuners measure, scaled to the metric's trace, with the same sparse operator above 256
    actuators."""
    import po4ao
    from po4ao.control.po4ao.trainer import ResidualPower

    n = 18  # 324 actuators: above SPARSE_FROM
    xy = np.stack(np.unravel_index(np.arange(n * n), (n, n)), 1)
    d2 = ((xy[:, None] - xy[None]) ** 2).sum(-1)
    w = np.exp(-d2 / 0.8) * (d2 <= 4)  # the Gram matrix of local influence functions: banded
    model = po4ao.LoopModel(grid=np.ones((n, n), bool), reconstructor=np.eye(n * n), modal_basis=np.eye(n * n),
                            n_controlled=n * n, inner_product=w)
    assert not isinstance(model.power_operator, np.ndarray)  # applied as a sparse matrix
    power = ResidualPower(torch.tensor(model.grid.index), n * n, model.metric(), torch.device("cpu"))
    o = np.random.default_rng(0).normal(size=(4, n * n))
    got = power(torch.tensor(model.grid.to_image(o)))
    want = model.power(o) * (n * n / np.trace(w)) / (n * n)
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-4)


class _Episodes:
    """A data set as a checkpoint writes it (:class:`po4ao.control.po4ao.files.Episodes`), counting the episodes
    it is asked to serialise."""

    def __init__(self, episodes, saved_files=None):
        self.ids, self._episodes, self.asked = list(episodes), episodes, []
        self.saved_files = {} if saved_files is None else saved_files

    def episode_arrays(self, eid):
        self.asked.append(eid)
        v = self._episodes[eid]
        return {"obs": np.full((4, 2, 2), v, np.float32), "act": np.full((3, 2, 2), v, np.float32),
                "val": np.zeros(0, np.int64), "boot_0": np.zeros((0, 2), np.int64)}


def test_a_checkpoint_writes_each_episode_once_and_only_its_own_files(tmp_path):
    """Saved after every episode, a training writes each episode's file once: the next checkpoint links the files its
    last one wrote (the same inode) and serialises only the new episode. Another data set saved to the same folder
    (another run) links nothing; a file changed on disk since it was written is written again from memory."""
    ck = tmp_path / "ck"

    def save(episodes):
        meta = {"dataset": {"episode_ids": episodes.ids, "next_id": max(episodes.ids) + 1,
                            "episodes": len(episodes.ids)}}
        save_checkpoint(ck, {"policy": {}}, meta, episodes=episodes)
        return episodes.asked

    def grow(episodes, more):  # the same data set, an episode later (its record of the files goes on)
        return _Episodes({**{e: episodes._episodes[e] for e in episodes.ids}, **more}, episodes.saved_files)

    first = ck / "data" / "episode-000000.npz"
    a = _Episodes({0: 1.0})
    assert save(a) == [0]
    inode = first.stat().st_ino
    a = grow(a, {1: 2.0})
    assert save(a) == [1] and first.stat().st_ino == inode
    a = _Episodes({1: 2.0, 2: 3.0}, a.saved_files)  # the oldest evicted
    assert save(a) == [2] and not first.exists()
    assert save(_Episodes({1: 5.0, 2: 6.0})) == [1, 2]  # another run's data set: nothing linked
    data = load_checkpoint(ck)[2]
    assert data["ids"].tolist() == [1, 2] and data["obs_1"][0, 0, 0] == 5.0 and data["act_2"][0, 0, 0] == 6.0
    b = _Episodes({1: 5.0, 2: 6.0, 3: 7.0}, a.saved_files)  # a's record: its files were replaced since
    assert save(b) == [1, 2, 3]
    c = grow(b, {4: 8.0})
    damaged = ck / "data" / "episode-000001.npz"
    damaged.write_bytes(b"not an npz")  # damaged on disk after its save: written again from memory
    assert save(c) == [1, 4]
    assert load_checkpoint(ck)[2]["obs_1"][0, 0, 0] == 5.0
