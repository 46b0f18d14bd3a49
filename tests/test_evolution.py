"""Turbulence that evolves during a run (``evolution``): the random walk against its definition (its spread, its
correlation time, its start), the series (linear between knots), r0 against hcipy's own Cn^2 law, the layers'
frozen flow at the changing winds, the seeding, the config's checks, and a loop closed on it."""

import numpy as np
import pytest

from po4ao.config import ConfigError, load_config
from po4ao.sim.optics.evolution import Evolution, ou_coefficient

RATE = 1000.0


def evolution(*overrides: str, seed: int = 0) -> Evolution:
    cfg = load_config("tiny", overrides=list(overrides))
    return Evolution(cfg.evolution, cfg.atmosphere, cfg.loop.frame_rate_hz, seed)


def test_the_walk_has_its_spread_and_its_correlation_time():
    """The Ornstein-Uhlenbeck walk sampled at the frame rate: its stationary spread ``s`` and its correlation
    ``exp(-n dt / tau)`` at a lag of ``n`` frames, on each quantity."""
    tau_frames = 20
    ev = evolution(f"evolution.time_scale_s={tau_frames / RATE}", "evolution.r0_log_spread=0.3",
                   "evolution.wind_speed_log_spread=0.2", "evolution.wind_direction_spread_deg=10")
    assert ev.r0_m() == ev.atmosphere.r0_m  # it starts at the configured conditions
    assert np.array_equal(ev.wind_speeds_mps(), np.asarray(ev.atmosphere.wind_speeds_mps, dtype=float))
    frames = 100_000  # 5,000 correlation times
    x = np.empty((frames, ev.state.size))
    for k in range(frames):
        ev.advance()
        x[k] = ev.state
    x = x[10 * tau_frames:]
    spreads = np.array([0.3] + [0.2] * ev.n_layers + [10.0] * ev.n_layers)
    assert np.std(x, axis=0) == pytest.approx(spreads, rel=0.05)
    for lag in (tau_frames, 2 * tau_frames):
        corr = [np.corrcoef(x[:-lag, i], x[lag:, i])[0, 1] for i in range(x.shape[1])]
        assert corr == pytest.approx([ou_coefficient(lag / RATE, tau_frames / RATE)] * x.shape[1], abs=0.03)
    # the logarithm is the walk: r0 and the speeds are their values times exp(x)
    assert np.log(ev.r0_m() / ev.atmosphere.r0_m) == pytest.approx(ev.state[0], rel=1e-12)


def test_the_walk_starts_at_zero_and_grows_to_its_spread():
    """``E[x_k^2] = s^2 (1 - a^(2k))`` over many runs (seeds): the run starts at the configured conditions."""
    tau = 0.05
    k = 25
    ends = []
    ev = evolution(f"evolution.time_scale_s={tau}", "evolution.r0_log_spread=0.5")
    for seed in range(2000):
        ev.reset(seed)
        assert ev.state[0] == 0
        ev.evolve_until(k / RATE)
        ends.append(ev.state[0])
    a = ou_coefficient(1 / RATE, tau)
    assert np.var(ends) == pytest.approx(0.25 * (1 - a ** (2 * k)), rel=0.1)


def test_a_series_is_linear_between_knots_and_held_outside_them():
    ev = evolution("evolution.series_times_s=[0.1, 0.3]", "evolution.series_r0_m=[0.2, 0.1]",
                   "evolution.series_wind_speed_scale=[1, 3]", "evolution.series_wind_direction_offset_deg=[0, 90]")
    speeds = np.asarray(ev.atmosphere.wind_speeds_mps, dtype=float)
    dirs = np.asarray(ev.atmosphere.wind_directions_deg, dtype=float)
    for t, r0, scale, offset in ((0.0, 0.2, 1, 0), (0.1, 0.2, 1, 0), (0.2, 0.15, 2, 45), (0.3, 0.1, 3, 90),
                                 (0.5, 0.1, 3, 90)):
        ev.evolve_until(t)
        assert ev.r0_m() == pytest.approx(r0, rel=1e-12)
        assert ev.wind_speeds_mps() == pytest.approx(speeds * scale, rel=1e-12)
        assert ev.wind_directions_deg() == pytest.approx(dirs + offset, abs=1e-9)


def test_a_step_in_r0_is_the_bench_at_the_new_r0():
    """After a step from r0 to r0 / 2 the bench's disturbance is, frame for frame, that of the bench configured
    at r0 / 2 (the same screens, hcipy's own Cn^2 scaling); before it, that of the bench at r0; the step scales the
    path by 2^(5/6), the path variance by 2^(5/3) (Kolmogorov)."""
    from po4ao.sim import make_loop

    r0 = load_config("tiny").atmosphere.r0_m
    step = make_loop(load_config("tiny", overrides=["evolution.series_times_s=[0.05, 0.051]",
                                                     f"evolution.series_r0_m=[{r0}, {r0 / 2}]"]))
    before = make_loop(load_config("tiny"))
    after = make_loop(load_config("tiny", overrides=[f"atmosphere.r0_m={r0 / 2}"]))
    for loop in (step, before, after):
        loop.reset(seed=5)
    for t in range(1, 81):
        for loop in (step, before, after):
            loop.bench.evolve_until(t / RATE)
        same = before if t <= 50 else after
        assert np.allclose(step.bench.turbulence_opd(), same.bench.turbulence_opd(), rtol=1e-9, atol=1e-18), t
    ratio = step.bench.rms_nm(step.bench.turbulence_opd()) / before.bench.rms_nm(before.bench.turbulence_opd())
    assert ratio == pytest.approx(2 ** (5 / 6), rel=1e-9)


def test_the_layers_move_at_the_evolving_winds():
    """Frozen flow between frames: each layer's screen has moved by the sum over frames of its velocity then, the
    wind at a step's start holding over the step (a speed doubled and turned by 90 degrees from frame 101)."""
    from po4ao.sim import make_loop

    loop = make_loop(load_config("tiny", overrides=["evolution.series_times_s=[0.1, 0.1005]",
                                                     "evolution.series_wind_speed_scale=[1, 2]",
                                                     "evolution.series_wind_direction_offset_deg=[0, 90]"]))
    loop.reset(seed=2)
    frames = 180
    for t in range(1, frames + 1):
        loop.bench.evolve_until(t / RATE)
    atm = loop.cfg.atmosphere
    for i, layer in enumerate(loop.bench.atmosphere.layers):
        v, theta = atm.wind_speeds_mps[i], np.deg2rad(atm.wind_directions_deg[i])
        turned = theta + np.pi / 2
        # frames 0..100 start at the configured wind; frames 101..179 at twice it, turned
        expected = 101 / RATE * v * np.array([np.cos(theta), np.sin(theta)]) \
            + (frames - 101) / RATE * 2 * v * np.array([np.cos(turned), np.sin(turned)])
        assert layer.center == pytest.approx(expected, abs=1e-12), i
    loop.reset(seed=2)  # a new run starts at the configured winds again
    for layer, v, d in zip(loop.bench.atmosphere.layers, atm.wind_speeds_mps, atm.wind_directions_deg):
        assert np.hypot(*layer.velocity) == pytest.approx(v)
        assert np.degrees(np.arctan2(layer.velocity[1], layer.velocity[0])) % 360 == pytest.approx(d % 360, abs=1e-9)


def test_the_walk_is_seeded_apart_from_the_screens():
    """Same seed, same walk; another seed, another; and the screens are the frozen-flow bench's: with only r0
    walking, the disturbance is the plain bench's times one number a frame."""
    from po4ao.sim import make_loop

    walk = ["evolution.time_scale_s=0.02", "evolution.r0_log_spread=0.3"]
    runs = []
    for seed in (3, 3, 4):
        ev = evolution(*walk, seed=seed)
        ev.evolve_until(0.2)
        runs.append(ev.r0_m())
    assert runs[0] == runs[1] != runs[2]
    walking, plain = make_loop(load_config("tiny", overrides=walk)), make_loop(load_config("tiny"))
    for loop in (walking, plain):
        loop.reset(seed=3)
    scales = []
    for t in range(1, 60):
        for loop in (walking, plain):
            loop.bench.evolve_until(t / RATE)
        a, b = walking.bench.turbulence_opd(), plain.bench.turbulence_opd()
        scale = float(a @ b / (b @ b))
        assert np.allclose(a, scale * b, rtol=1e-9, atol=1e-18)
        scales.append(scale)
    assert scales[-1] == pytest.approx(walking.bench.evolution.opd_scale(), rel=1e-12)
    assert np.std(scales) > 0.01  # r0 did walk


def test_repeated_conditions_start_again_while_the_screens_flow_on():
    """``evolution.repeat_s``: every ``P`` frames the series' clock returns to its first knot and the walks to 0, so
    each stretch of ``P`` frames is a run from the configured conditions (the walk's ``E[x_k^2] = s^2 (1 - a^(2k))``
    at ``k`` frames into a stretch, over many stretches of one run); the screens do not restart: on the bench, a step
    in r0 undone at the restart leaves the plain bench's own screens, frame for frame."""
    from po4ao.sim import make_loop

    tau, period, k = 0.05, 40, 25
    ev = evolution(f"evolution.time_scale_s={tau}", "evolution.r0_log_spread=0.5", f"evolution.repeat_s={period / RATE}")
    at_k, at_start = [], []
    for _ in range(2000):
        for j in range(period):
            ev.advance()
            if j == k - 1:
                at_k.append(ev.state[0])
        at_start.append(ev.state[0])
    assert at_start == [0.0] * len(at_start)  # every stretch starts at the configured conditions
    a = ou_coefficient(1 / RATE, tau)
    assert np.var(at_k) == pytest.approx(0.25 * (1 - a ** (2 * k)), rel=0.1)
    assert np.var(at_k) < 0.8 * 0.25  # without the restarts it would be stationary (0.25)

    r0 = load_config("tiny").atmosphere.r0_m
    step = ["evolution.series_times_s=[0.02, 0.021]", f"evolution.series_r0_m=[{r0}, {r0 / 2}]"]
    repeated = make_loop(load_config("tiny", overrides=[*step, "evolution.repeat_s=0.05"]))
    plain = make_loop(load_config("tiny"))
    for loop in (repeated, plain):
        loop.reset(seed=4)
    for t in range(1, 131):
        for loop in (repeated, plain):
            loop.bench.evolve_until(t / RATE)
        scale = 2 ** (5 / 6) if 21 <= t % 50 else 1.0  # after the step, until the stretch ends (frames 50, 100)
        assert np.allclose(repeated.bench.turbulence_opd(), scale * plain.bench.turbulence_opd(),
                           rtol=1e-9, atol=1e-18), t


@pytest.mark.parametrize(("overrides", "message"), [
    (["evolution.r0_log_spread=0.2"], "evolution.r0_log_spread: a spread needs evolution.time_scale_s > 0 s"),
    (["evolution.time_scale_s=1", "evolution.r0_log_spread=2"], "evolution.r0_log_spread: must be in [0, 1]"),
    (["evolution.series_times_s=[0, 1]", "evolution.series_r0_m=[0.1]"], "evolution.series_r0_m: needs one value"),
    (["evolution.series_times_s=[1, 0.5]", "evolution.series_r0_m=[0.1, 0.2]"],
     "evolution.series_times_s: must be >= 0 s and increasing"),
    (["evolution.series_times_s=[0, 1]"], "evolution.series_times_s: knots without a series"),
    (["evolution.series_r0_m=[0.1]"], "evolution.series_r0_m: needs one value per knot"),
    (["evolution.series_times_s=[0]", "evolution.series_wind_speed_scale=[-1]"],
     "evolution.series_wind_speed_scale: must be in [0, 50]"),
    (["evolution.repeat_s=1"], "evolution.repeat_s: nothing to repeat"),
    (["evolution.series_times_s=[0.5, 0.6]", "evolution.series_r0_m=[0.1, 0.2]", "evolution.repeat_s=0.6"],
     "evolution.repeat_s: must exceed the series' last knot"),
    (["evolution.time_scale_s=1", "evolution.repeat_s=-1"], "evolution.repeat_s: must be 0 or in"),
])
def test_a_wrong_evolution_is_refused_by_name(overrides, message):
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        load_config("tiny", overrides=overrides)


def test_the_integrator_follows_a_step_to_worse_seeing():
    """A closed integrator loop on ``tiny`` through a step from r0 to r0 / 2: before the step it is the loop at r0,
    and 100 frames after it the loop at r0 / 2 (the same screens), to within what the two loops' own histories leave;
    the true residual power rises by at least about the law's 2^(5/3) (measured 4.45: more, as the pyramid's optical
    gain falls with the larger residual and the integrator's loop gain with it)."""
    from po4ao.control.controllers import IntegratorController
    from po4ao.run.frames import run_loop
    from po4ao.sim import make_loop

    r0 = load_config("tiny").atmosphere.r0_m
    step = ["evolution.series_times_s=[0.2, 0.201]", f"evolution.series_r0_m=[{r0}, {r0 / 2}]"]
    rms = {}
    for name, overrides in (("step", step), ("r0", []), ("half", [f"atmosphere.r0_m={r0 / 2}"])):
        loop = make_loop(load_config("tiny", overrides=overrides))
        record, _ = run_loop(loop, IntegratorController(loop.model, 0.5), 400, seed=7)
        rms[name] = np.asarray(record.residual_rms_nm)
    assert np.allclose(rms["step"][:200], rms["r0"][:200], rtol=1e-9)
    late = slice(300, 400)
    assert np.mean(rms["step"][late] ** 2) == pytest.approx(np.mean(rms["half"][late] ** 2), rel=0.05)
    rise = np.mean(rms["step"][late] ** 2) / np.mean(rms["step"][100:200] ** 2)
    assert rise > 0.8 * 2 ** (5 / 3), rise


def test_the_reference_holds_through_a_step_the_pyramid_cannot_follow():
    """The instantaneous reference through a step from r0 to r0 / 6 in 1 ms on ``tiny``: rounds started from the
    last frame's command lost the frame at the step and walked away (measured: 70 million nm^2 after 200 frames,
    against the mirror's fit of 19,000); the reference starts a lost frame again from the fit, so it stays within
    the pyramid's reach of the fit (measured 1.1-1.6x before and after); where it holds (no step, or r0 / 3) no
    frame restarts, so it is the same, to the bit, as with rounds from the last frame alone."""
    from po4ao.sim import make_loop

    r0 = load_config("tiny").atmosphere.r0_m
    for factor, restarts in ((6.0, True), (3.0, False), (1.0, False)):  # 1: the same r0 after the "step"
        loop = make_loop(load_config("tiny", overrides=["evolution.series_times_s=[0.1, 0.101]",
                                                        f"evolution.series_r0_m=[{r0}, {r0 / factor}]"]))
        ref = loop.instantaneous()
        ref.reset(seed=3)
        power, fit = [], []
        for _ in range(300):
            ref.step(loop.command)
            power.append(loop.diagnostics()["residual_rms_nm"] ** 2)
            fit.append(loop.fit_floor_nm2())
        after = slice(150, 300)
        ratio = np.mean(power[after]) / np.mean(fit[after])
        assert 1.0 < ratio < 2.0, (factor, ratio)
        assert (loop.reference_restarts > 0) is restarts, (factor, loop.reference_restarts)
        assert loop.facts()["reference_restarts"] == loop.reference_restarts
