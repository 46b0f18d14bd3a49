"""The closed loop: delay, determinism, Gymnasium contract, integrator on three benches, gain search."""

import numpy as np
import pytest

from po4ao.config import load_config
from po4ao.control import InstantaneousReference, Integrator
from po4ao.run.rollout import rollout
from po4ao.sim import make_env
from po4ao.tuning import gain_search


def test_check_env(tiny_cfg):
    from gymnasium.utils.env_checker import check_env

    env = make_env(tiny_cfg)
    check_env(env, skip_render_check=True)


def test_same_seed_same_numbers(tiny_env):
    runs = []
    for seed in (4, 4, 5):
        obs = tiny_env.loop.reset(seed=seed)
        tel, _ = rollout(tiny_env.loop, Integrator(0.5), 30, obs)
        runs.append(np.asarray(tel.reward))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not np.allclose(runs[0], runs[2])


@pytest.mark.parametrize("delay", [1, 2, 3])
def test_delay_semantics(tiny_cfg, delay):
    """The command computed from frame t's measurement first acts on frame t + delay."""
    import dataclasses

    cfg = dataclasses.replace(tiny_cfg, loop=dataclasses.replace(tiny_cfg.loop, delay_frames=delay))
    env = make_env(cfg)
    poke = np.zeros(env.grid_shape, dtype=np.float32)
    poke[env.active_mask] = 50.0
    seqs = []
    for first in (np.zeros_like(poke), poke):
        env.reset(seed=2)
        res = []
        for t in range(delay + 2):
            env.step(first if t == 0 else np.zeros_like(poke))
            res.append(env.residual_opd.copy())
        seqs.append(res)
    for t in range(delay + 2):
        frame = t + 1
        same = np.allclose(seqs[0][t], seqs[1][t])
        assert same == (frame < delay), f"frame {frame}"


def test_bad_actions_are_refused(tiny_env):
    tiny_env.reset(seed=0)
    bad = np.zeros(tiny_env.grid_shape, dtype=np.float32)
    bad[4, 4] = np.nan
    with pytest.raises(ValueError, match="action"):
        tiny_env.step(bad)
    with pytest.raises(ValueError, match="shape"):
        tiny_env.step(np.zeros(3))


def _close(env, frames=300, gain=0.4):
    obs = env.loop.reset(seed=7)
    info = env.loop.diagnostics()
    open_loop = info["residual_rms_nm"]
    tel, _ = rollout(env.loop, Integrator(gain), frames, obs)
    return open_loop, float(np.mean(tel.residual_rms_nm[-100:]))


@pytest.mark.parametrize("preset", ["tiny", "small", "lab"])
@pytest.mark.e2e
def test_integrator_closes_the_loop(preset, tiny_env):
    env = tiny_env if preset == "tiny" else make_env(load_config(preset))
    open_loop, closed = _close(env)
    assert closed < 0.3 * open_loop, (open_loop, closed)


@pytest.mark.e2e
def test_reference_beats_integrator(tiny_env):
    _, closed = _close(tiny_env)
    obs = tiny_env.loop.reset(seed=7)
    tel, _ = rollout(tiny_env.loop, InstantaneousReference(), 150, obs)
    assert np.mean(tel.residual_rms_nm[-100:]) < 0.8 * closed


@pytest.mark.e2e
def test_gain_search_finds_interior_optimum(tiny_env):
    cands = (0.05, 0.3, 0.6, 0.9, 1.4)
    search = gain_search(tiny_env.loop, cands, 150, seed=3)
    best, scores = search.gain, search.scores
    assert best not in (cands[0], cands[-1])
    assert scores[best] < scores[cands[0]] and scores[best] < min(v for g, v in scores.items() if g > best)


@pytest.mark.e2e
def test_gain_search_goes_past_the_list_to_the_stability_edge_and_keeps_a_margin(tiny_env):
    """With the score still falling at the top of the list, the search goes on up (x1.15 a step) until the loop
    turns unstable, then keeps the best gain at most 1/1.25 of the unstable one. On `tiny` (2-frame delay) the
    integrator diverges a little above 1 (the delay's limit is 1 for a unit optical gain; the pyramid's is below)."""
    search = gain_search(tiny_env.loop, (0.2, 0.4), 150, seed=3)
    tried = sorted(search.scores)
    assert tried[:2] == [0.2, 0.4] and len(tried) > 2 and max(tried) > 0.4
    assert search.unstable_from is not None or search.bracketed
    if search.unstable_from is not None:
        assert search.gain <= search.unstable_from / search.margin
        assert not np.isfinite(search.scores[search.unstable_from])
    assert search.gain > 0.4  # the list alone would have stopped at 0.4: an under-tuned integrator


@pytest.mark.e2e
def test_gain_search_scores_observations_only(tiny_env):
    """The search reads no truth: on a loop stripped of its diagnostics it picks the same gain."""

    class Blind:  # the same simulated loop, without the Diagnostics capability
        replayable = True

        def __init__(self, sim):
            self.sim, self.model = sim, sim.model

        def reset(self, seed=None):
            return self.sim.reset(seed)

        def step(self, command):
            return self.sim.step(command)

        @property
        def command(self):
            return self.sim.command

    cands = (0.3, 0.6, 0.9)
    seeing = gain_search(tiny_env.loop, cands, 150, seed=3)
    blind = gain_search(Blind(tiny_env.loop), cands, 150, seed=3)
    assert blind.gain == seeing.gain and blind.scores == seeing.scores


def test_leak_and_stroke(tiny_cfg):
    import dataclasses

    cfg = dataclasses.replace(tiny_cfg, loop=dataclasses.replace(tiny_cfg.loop, leak=0.5),
                              dm=dataclasses.replace(tiny_cfg.dm, stroke_m=100e-9))
    env = make_env(cfg)
    env.reset(seed=0)
    a = np.zeros(env.grid_shape, dtype=np.float32)
    a[env.active_mask] = 80.0
    env.step(a)
    np.testing.assert_allclose(env.command, 80.0)  # nm
    env.step(a)
    np.testing.assert_allclose(env.command, 100.0)  # 0.5 * 80 + 80 = 120 nm, clipped to the stroke
    env.step(np.zeros_like(a))
    np.testing.assert_allclose(env.command, 50.0)
    np.testing.assert_allclose(env.loop.command, 50.0)  # what the bench holds is what the stage sent


def test_evaluation_exposes_every_frame_after_training_cadence(tiny_env):
    """The bug: `train` left the environment's science cadence at `strehl_every`, so the final evaluation
    exposed every 5th frame. The cadence is now an argument of each rollout and never sticks."""
    from po4ao.run.rollout import evaluate

    obs = tiny_env.loop.reset(seed=0)
    tel, _ = rollout(tiny_env.loop, Integrator(0.5), 20, obs, science_every=5)
    assert tel.n_science == 4 and tiny_env.science_every == 0
    tel = evaluate(tiny_env.loop, Integrator(0.5), 0, 20, 5, 0.5)
    assert tel.n_science == 20 and np.isfinite(tel.strehl).all()


def test_contrast_gain_is_the_median_ratio_in_range():
    from po4ao.run.metrics import contrast_gain

    sep = [1.0, 2.5, 3.5, 4.5, 7.0]
    ref = {"separation_lambda_over_d": sep, "raw_contrast": [1.0, 4.0, 6.0, 10.0, 1.0]}
    cand = {"separation_lambda_over_d": sep, "raw_contrast": [1.0, 1.0, 2.0, 2.0, 1.0]}
    assert contrast_gain(ref, cand, 2, 6) == 4.0  # median of 4, 3, 5
    assert contrast_gain(ref, cand, 6, 5) is None and contrast_gain(ref, cand, 8, 9) is None


def test_contrast_gain_range_is_the_per_annulus_extremes_in_range():
    from po4ao.run.metrics import contrast_gain_range, corrected_band

    sep = [0.5, 1.5, 2.5, 3.5, 6.5]
    ref = {"separation_lambda_over_d": sep, "raw_contrast": [90.0, 4.0, 6.0, 10.0, 1.0]}
    cand = {"separation_lambda_over_d": sep, "raw_contrast": [1.0, 1.0, 2.0, float("nan"), 1.0]}
    assert corrected_band(8) == (1.0, 6.0)
    # 0.5 (in the core) and 6.5 (near the control radius) are outside; the NaN annulus is skipped
    assert contrast_gain_range(ref, cand, *corrected_band(8)) == (3.0, 4.0)
    assert contrast_gain_range(ref, cand, 0, 7) == (1.0, 90.0)
    assert contrast_gain_range(ref, cand, 3, 3.4) is None


def test_a_kick_adds_its_shape_and_the_integrator_recovers(tiny_env):
    """``SimEnv.kick`` adds a mirror shape to the command: once through the delay line the residual carries it
    (a KL mode of 40 nm RMS adds in quadrature, within 25 %), and the closed loop, in the pyramid's linear
    range, takes it out again."""
    env = tiny_env
    k = env.calibration.controlled_modes
    obs = env.loop.reset(seed=7)
    tel, obs = rollout(env.loop, Integrator(0.5), 150, obs)
    before = float(np.mean(tel.residual_rms_nm[-50:]))
    env.kick(k[:, 3] * 40.0)
    after, obs = rollout(env.loop, Integrator(0.5), 150, obs)
    peak = max(after.residual_rms_nm[:5])  # the kick reaches the mirror through the delay line
    assert peak == pytest.approx(np.hypot(before, 40.0), rel=0.25), (before, peak)
    assert np.mean(after.residual_rms_nm[-50:]) < 1.2 * before
    with pytest.raises(ValueError, match="kick"):
        env.kick(np.full(k.shape[0], np.nan))
