"""The vibration-aware Kalman predictor of tip and tilt (:mod:`po4ao.control.vibration`), against its definition:
the AR(2) of a damped oscillator (its poles, its variance), the identification of lines in a record (frequencies,
RMS, the noise floor; no line where there is none), the steady-state filter's prediction error (the Riccati
solution's, measured on the model's own realisation) and its lead over least-squares prediction on a record with
lines; then on the bench: the tuner engages it where there are lines, and it lowers the true residual."""

import numpy as np
import pytest

from po4ao.control.eof import fit_predictor, regressors
from po4ao.control.vibration import (
    Line,
    ModeModel,
    ModePredictor,
    VibrationPredictor,
    ar2_line,
    ar2_variance_gain,
    identify,
)

RATE = 1000.0
DELAY = 2


def realise(model: ModeModel, frames: int, seed: int, parts: bool = False):
    """A realisation of ``model``: the noiseless coefficient and the measured one (and each component's series)."""
    rng = np.random.default_rng(seed)
    A, Q, C, R = model.state_space()
    scale = np.sqrt(np.diag(Q))
    s, out = np.zeros(A.shape[0]), np.empty((frames + 3000, A.shape[0]))
    for t in range(out.shape[0]):
        s = A @ s + scale * rng.standard_normal(s.size)  # Q is diagonal: one innovation per component
        out[t] = s
    x = out[3000:] @ C
    y = x + rng.normal(0.0, np.sqrt(R), frames)
    return (x, y, out[3000:, ::2]) if parts else (x, y)


def turbulence(rms: float, corner_hz: float, noise_rms: float, lines: tuple[Line, ...]) -> ModeModel:
    a = float(np.exp(-2 * np.pi * corner_hz / RATE))
    return ModeModel(RATE, a, rms**2 / ar2_variance_gain(2 * a, -a * a), noise_rms**2, lines)


SHAKEN = turbulence(100.0, 2.0, 25.0, (Line(18.0, 0.01, 20.0), Line(95.0, 1e-3, 12.0)))


def test_a_line_is_a_damped_oscillator():
    """Its AR(2)'s poles are ``exp(-z w T +- i w T sqrt(1 - z^2))``, and its variance per innovation the AR(2)'s."""
    a1, a2 = ar2_line(47.0, 0.02, RATE)
    poles = np.roots([1, -a1, -a2])
    w = 2 * np.pi * 47.0 / RATE
    assert np.allclose(np.abs(poles), np.exp(-0.02 * w))
    assert np.allclose(np.abs(np.angle(poles)), w * np.sqrt(1 - 0.02**2))
    model = ModeModel(RATE, 0.5, 1e-12, 1e-12, (Line(47.0, 0.02, 10.0),))
    x, _ = realise(model, 200_000, 1)
    assert np.std(x) == pytest.approx(10.0, rel=0.03)


@pytest.mark.parametrize("seed", [2, 3, 4])
def test_lines_are_identified_with_their_frequency_rms_and_the_noise(seed):
    """Each line's frequency within a bin of the periodogram, its RMS within 30 % of the record's own (a resonance's
    amplitude wanders: a record of 5 s holds a draw of it, not the stationary RMS), the noise within 10 %."""
    _, y, parts = realise(SHAKEN, 5000, seed, parts=True)
    model = identify(y, RATE)
    found = [ln.frequency_hz for ln in model.lines]
    assert len(found) == 2
    df = RATE / 1024
    assert abs(found[0] - 18.0) < df and abs(found[1] - 95.0) < df
    for line, part in zip(model.lines, parts[:, 1:].T, strict=True):
        assert line.rms == pytest.approx(np.std(part), rel=0.3)
    assert np.sqrt(model.noise_variance) == pytest.approx(25.0, rel=0.1)


def test_no_line_is_found_where_there_is_none():
    for seed in range(5):
        plain = turbulence(100.0, 2.0, 25.0, ())
        assert identify(realise(plain, 5000, 10 + seed)[1], RATE).lines == ()


@pytest.mark.parametrize("corner_hz, noise_rms, damping", [(2.0, 25.0, 1e-3), (0.05, 0.3, 1e-4), (0.05, 1e-3, 1e-4)])
def test_the_riccati_solution_is_scipys_and_solves_the_equation(corner_hz, noise_rms, damping):
    """The doubling algorithm's covariance satisfies the Riccati equation and is scipy's solution, down to a turbulence
    corner of 0.05 Hz and lines of damping 1e-4 (poles within 3e-4 of the unit circle)."""
    from scipy.linalg import solve_discrete_are

    from po4ao.control.vibration import riccati

    model = turbulence(1000.0, corner_hz, noise_rms, (Line(18.0, damping, 20.0), Line(95.0, damping, 12.0)))
    A, Q, C, R = model.state_space()
    P = riccati(A, C, Q, R)
    residual = P - (A @ P @ A.T - np.outer(A @ P @ C, C @ P @ A.T) / (C @ P @ C + R) + Q)
    assert np.linalg.norm(residual) < 1e-9 * np.linalg.norm(P)
    reference = solve_discrete_are(A.T, C[:, None], Q, np.array([[R]]))
    assert np.linalg.norm(P - reference) < 1e-8 * np.linalg.norm(P)


def test_the_filters_prediction_error_is_the_riccati_solutions():
    """On the model's own realisation, the steady-state filter's error ``delay`` frames ahead has the variance the
    Riccati solution gives."""
    x, y = realise(SHAKEN, 100_000, 3)
    pred = ModePredictor(SHAKEN, DELAY)
    ahead = np.array([pred.update(v) for v in y])
    err = x[1000 + DELAY:] - ahead[1000:-DELAY]
    assert np.var(err) == pytest.approx(pred.prediction_error_variance(), rel=0.03)


def test_identified_lines_are_predicted_better_than_by_least_squares():
    """Identified on 5,000 frames, the filter predicts the next record's noiseless coefficient with less error than
    a least-squares linear predictor of any history up to 20 frames fitted on the same frames (the EOF's filter on
    one mode), and close to the true model's filter."""
    _, train = realise(SHAKEN, 5000, 4)
    x, y = realise(SHAKEN, 20_000, 5)
    ident = VibrationPredictor.identified(train[:, None], 1, RATE, DELAY)
    kalman = np.var(x[DELAY + 500:] - ident.replay(y[:, None]).whole[500:-DELAY, 0])
    best_ls = np.inf
    for h in (1, 2, 3, 5, 10, 20):
        lp = fit_predictor(train[:, None], h, DELAY, 1e-6)
        X, _ = regressors(y[:, None], h, DELAY)
        best_ls = min(best_ls, float(np.var(x[h - 1 + DELAY:] - X @ lp.weights[0])))
    optimum = ModePredictor(SHAKEN, DELAY).prediction_error_variance()
    assert kalman < 0.75 * best_ls, (kalman, best_ls)
    assert kalman < 1.25 * optimum, (kalman, optimum)


def test_the_law_learns_the_record_without_its_lines_and_adds_them_predicted(tiny_env):
    """Online, :class:`~po4ao.control.eof.EOFLaw` keeps in its buffer the POL coefficients without their filtered
    lines, as the tuner cleans its record (:meth:`VibrationPredictor.replay`), so its refits fit what the tuner
    fitted; and its prediction is the filter's plus the lines predicted ``delay`` frames ahead."""
    from po4ao.control.eof import EOFLaw, LinearPredictor
    from po4ao.control.modal import ModalBasis

    basis = ModalBasis.of(tiny_env.model)
    n, T = basis.n_modes, 3000
    rng = np.random.default_rng(6)
    pol = rng.normal(0.0, 5.0, (T, n))
    pol[:, 0], pol[:, 1] = realise(SHAKEN, T, 7)[1], realise(SHAKEN, T, 8)[1]
    seen = np.array([basis.coefficients(basis.image(p)) for p in pol])  # the float32 image, as the loop hands it
    vib = VibrationPredictor.identified(seen, 2, RATE, DELAY)
    assert vib.n_lines >= 2
    replayed = vib.replay(seen)  # (from reset, and resets it)
    expected, ahead = replayed.line_free, replayed.lines_ahead[-1]
    for i, mode in enumerate(vib.modes):  # the stacked step is each mode's filter
        for p in seen[:, i]:
            mode.update(float(p))
        assert mode.lines_ahead == pytest.approx(ahead[i], rel=1e-9, abs=1e-9)
    zero = LinearPredictor(np.zeros((n, n)), 1, DELAY, 1e-3)
    law = EOFLaw(basis, zero, 0.5, DELAY, 1.0, refit_every_frames=0, buffer_frames=T, vibration=vib)
    blank = np.zeros(basis.grid.shape, np.float32)
    for p in seen[:-1]:
        law.observe(basis.image(p), blank)  # another controller drove: a flat mirror, so the POL is the observation
    np.testing.assert_allclose(np.asarray(law.buffer), expected[:-1], atol=1e-6 * np.abs(seen).max())
    step = basis.coefficients(law.propose(basis.image(seen[-1])))  # the last frame: the filter (zero) + the lines
    np.testing.assert_allclose(step[:2], ahead, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(step[2:], 0.0, atol=1e-4)


LINES = ("vibrations.modes=[2,3]", "vibrations.frequencies_hz=[60,85]", "vibrations.amplitudes_nm=[30,30]",
         "vibrations.damping=[0.01,0.01]")
"""Two resonances on ``tiny``'s tip and tilt, above its loop's bandwidth (damped: their phase wanders)."""


def _true_power(loop, law, frames: int, seed: int) -> float:
    from po4ao.control.controllers import LoopController
    from po4ao.run.frames import run_loop

    record, _ = run_loop(loop, LoopController(loop.model, law), frames, seed=seed)
    return float(np.mean(np.square(record.residual_rms_nm[frames // 2:])))


@pytest.mark.e2e
def test_the_tuner_engages_the_filter_on_lines_and_it_lowers_the_true_residual():
    """On ``tiny`` with two resonances: the tuner finds them in the integrator's record (within a bin of the
    periodogram), the EOF with the filter predicts the held-out frames better than without and scores better on the
    loop (both are tried there), and what the lines add to
    the EOF's true residual (over the EOF on ``tiny`` without them, same turbulence) falls by a fifth at least (same
    record, same seeds). Without lines the tuner finds none, and the EOF is the one without the filter."""
    from po4ao.config import EOFConfig, load_config
    from po4ao.sim import make_loop
    from po4ao.tuning import record_pol, tune_eof

    gain, seed = 0.6, 3
    power = {}
    for name, overrides in (("shaken", LINES), ("calm", ())):
        loop = make_loop(load_config("tiny", overrides=overrides))
        args = {"seed": seed, "trial_frames": 300, "pol": record_pol(loop, seed, gain, 3000), "check_delay": False}
        with_filter, info = tune_eof(loop, gain, EOFConfig(gain_candidates=(1.0,)), **args)
        without, plain_info = tune_eof(loop, gain, EOFConfig(gain_candidates=(1.0,), vibration_modes=0), **args)
        chosen = info["vibration_selection"]
        assert plain_info["vibration_selection"] is None
        power[name] = (_true_power(loop, with_filter, 1000, seed + 1), _true_power(loop, without, 1000, seed + 1))
        if name == "calm":
            assert chosen == {"lines_found": 0, "used": False}
            assert power["calm"][0] == power["calm"][1]
            continue
        assert chosen["used"] and chosen["held_out_error_with"] < chosen["held_out_error_without"]
        assert {"1", "1+vibration"} <= set(info["observed_scores"]) and info["chosen"] == "1+vibration"
        found = np.asarray([ln["frequency_hz"] for m in chosen["models"] for ln in m["lines"]])
        for f in (60.0, 85.0):
            assert np.min(np.abs(found - f)) < 1.0, found
    calm = power["calm"][1]
    cost_with, cost_without = power["shaken"][0] - calm, power["shaken"][1] - calm
    assert cost_without > 0 and cost_with < 0.8 * cost_without, power
