"""The classical peers of PO4AO: the optimised modal integrator and the EOF predictor, and ``po4ao compare``."""

import json

import numpy as np
import pytest

from po4ao.cli import main
from po4ao.control import Integrator
from po4ao.control.eof import EOFLaw, regressors, search_predictor
from po4ao.control.eof_supervised import SupervisedEOF
from po4ao.control.modal import ModalBasis, radial_orders
from po4ao.control.modal_integrator import ModalIntegrator, optimal_group_gains, replay_residual_power
from po4ao.experiments.registry import Setup, build
from po4ao.loop import ActuatorGrid
from po4ao.run.rollout import evaluate, summarise
from po4ao.tuning import gain_search, record_pol, warmup_frames


def frozen_flow(frames: int, seed: int = 1, noise: float = 0.01) -> np.ndarray:
    """(frames, 64) samples of a von-Karman-like screen blown across an 8x8 window at (0.37, 0.21) px/frame."""
    rng = np.random.default_rng(seed)
    n = 64
    k = np.fft.fftfreq(n)
    kx, ky = np.meshgrid(k, k)
    kk = np.hypot(kx, ky)
    kk[0, 0] = 1
    spectrum = kk ** (-11 / 6)
    spectrum[0, 0] = 0
    screen = np.fft.fft2(rng.standard_normal((n, n))) * spectrum
    out = np.empty((frames, 64))
    for t in range(frames):
        shifted = np.real(np.fft.ifft2(screen * np.exp(-2j * np.pi * (kx * 0.37 * t + ky * 0.21 * t))))
        out[t] = shifted[20:28, 20:28].ravel()
    out /= out.std()
    return out + noise * rng.standard_normal(out.shape)


def test_eof_predicts_frozen_flow_far_better_than_persistence():
    p = frozen_flow(3000)
    predictor, scores = search_predictor(p[:2400], 2, (1, 2, 3, 5), (1e-6, 1e-4, 1e-2), 0.2)
    assert len(scores) == 12
    X, Y = regressors(p[2400:], predictor.history, 2)
    err = np.mean(np.sum((Y - X @ predictor.weights.T) ** 2, axis=1))
    persistence = np.mean(np.sum((p[2400 + 2:] - p[2400:-2]) ** 2, axis=1))
    assert err < 0.25 * persistence  # measured 0.04
    assert predictor.history > 1  # the motion needs more than one frame


def test_neighbour_predictor_is_banded_and_still_predicts():
    p = frozen_flow(2000)
    full, _ = search_predictor(p, 2, (3,), (1e-4,), 0.2)
    banded, _ = search_predictor(p, 2, (3,), (1e-4,), 0.2, neighbours=2)
    w = banded.weights.reshape(64, 3, 64).transpose(0, 2, 1)  # (predicted mode, source mode, lag)
    i, j = np.indices((64, 64))
    assert np.all(w[np.abs(i - j) > 2] == 0) and np.all(w[np.abs(i - j) <= 2] != 0)
    X, Y = regressors(p[1600:], 3, 2)
    persistence = np.mean(np.sum((p[1602:] - p[1600:-2]) ** 2, axis=1))
    for pred in (full, banded):
        assert np.mean(np.sum((Y - X @ pred.weights.T) ** 2, axis=1)) < persistence


def many_modes_few_frames(frames: int = 900, n: int = 120, seed: int = 3) -> np.ndarray:
    """(frames, n) POL-like record of a large loop: each mode a damped oscillator (AR(2)) of variance falling with
    its index, the first three also a slow random walk of large variance (a big telescope's low orders)."""
    rng = np.random.default_rng(seed)
    x = np.zeros((frames + 200, n))
    e = rng.standard_normal((frames + 200, n))
    for t in range(2, frames + 200):
        x[t] = 1.9 * x[t - 1] - 0.905 * x[t - 2] + e[t]
    x = x[200:] * (1.0 + np.arange(n)) ** -1.5
    x[:, :3] += np.cumsum(rng.standard_normal((frames, 3)), axis=0) * 3.0
    return x + 0.01 * rng.standard_normal(x.shape) * x.std(0)


@pytest.mark.parametrize("seed", [3, 4])
def test_the_search_takes_a_band_where_the_full_filter_overfits(seed):
    """With 360 regressors and 720 training frames the full filter fits the slow modes' wander into every other
    mode; the band k = 1 (9 regressors a mode) predicts the held-out frames better, and the search takes it (as
    on OOPAO's 8 m loop, ``EOFConfig.neighbour_candidates``)."""
    p = many_modes_few_frames(seed=seed)
    pred, scores = search_predictor(p, 2, (1, 2, 3), (1e-6, 1e-4, 1e-2), 0.2, (0, 1))
    full = min(v for k, v in scores.items() if "neighbours" not in k)
    band = min(v for k, v in scores.items() if k.endswith(",neighbours=1"))
    assert len(scores) == 18 and pred.neighbours == 1
    assert band < 0.95 * full  # measured 0.77 (seed 3) and 0.85 (seed 4)
    # the law refits with the band it was given, not the constructor's default (0: the full filter)
    n = p.shape[1]
    basis = ModalBasis(np.eye(n), np.eye(n), ActuatorGrid(np.ones((1, n), dtype=bool)))
    law = EOFLaw(basis, pred, 0.5, 2, 1.0, refit_every_frames=0, buffer_frames=len(p))
    law.buffer.extend(p)
    law.refit()
    w = law.predictor.weights.reshape(n, pred.history, n)
    i, j = np.indices((n, n))
    assert law.predictor.neighbours == 1 and np.all(w.transpose(0, 2, 1)[np.abs(i - j) > 1] == 0)


def test_replayed_integrator_on_white_noise_matches_theory():
    """With a one-frame delay the integrator's rejection of white noise has power 2 / (2 - g) of the input."""
    rng = np.random.default_rng(0)
    pol = rng.standard_normal((20000, 40))
    gains = np.array([0.2, 0.5, 1.0])
    power = replay_residual_power(pol, gains, delay=1).mean(axis=1)
    np.testing.assert_allclose(power, 2 / (2 - gains), rtol=0.03)


def test_optimal_gains_follow_signal_to_noise():
    """Pure noise wants the lowest gain; a strong random walk under little noise wants a high one."""
    rng = np.random.default_rng(0)
    noise = rng.standard_normal((6000, 3))
    walk = np.cumsum(rng.standard_normal((6000, 3)), axis=0) + 0.1 * rng.standard_normal((6000, 3))
    groups = np.array([0, 0, 0, 1, 1, 1])
    gains = optimal_group_gains(np.concatenate([noise, walk], axis=1), groups, (0.05, 0.2, 0.5, 0.8), delay=2)
    assert np.all(gains[:3] == 0.05) and np.all(gains[3:] >= 0.5)


def test_radial_orders_are_zernike_like():
    assert radial_orders(9).tolist() == [1, 1, 2, 2, 2, 3, 3, 3, 3]


@pytest.fixture(scope="module")
def tiny_tuning(tiny_env):
    gain = gain_search(tiny_env.loop, tiny_env.cfg.eval.gain_candidates, tiny_env.cfg.eval.gain_search_frames, seed=0).gain
    return gain, record_pol(tiny_env, 0, gain, warmup_frames(tiny_env.cfg))


def _evaluate(env, ctrl, gain):
    cfg = env.cfg
    return evaluate(env.loop, ctrl, 1000, cfg.eval.frames, cfg.eval.settle_frames, gain)


@pytest.mark.e2e
def test_modal_integrator_with_equal_gains_is_the_integrator(tiny_env, tiny_tuning, tiny_cfg):
    """Frame by frame to float precision without photon noise. With it, a Poisson draw is discontinuous in
    the intensity, so a rounding difference of 1e-8 can flip one photon and the runs part; their means agree."""
    from dataclasses import replace

    from po4ao.sim import make_env

    gain, _ = tiny_tuning
    quiet = make_env(replace(tiny_cfg, wfs=replace(tiny_cfg.wfs, photon_noise=False)))
    for env, rtol in ((quiet, 1e-5), (tiny_env, None)):
        basis = ModalBasis.of(env.model)
        a = _evaluate(env, Integrator(gain), gain)
        b = _evaluate(env, ModalIntegrator(basis, np.full(basis.n_modes, gain)), gain)
        if rtol is not None:
            np.testing.assert_allclose(b.residual_rms_nm, a.residual_rms_nm, rtol=rtol)
        else:
            assert np.mean(b.residual_rms_nm) == pytest.approx(np.mean(a.residual_rms_nm), rel=0.01)


def test_modal_integrator_applies_each_modes_gain(tiny_env):
    basis = ModalBasis.of(tiny_env.model)
    gains = np.linspace(0.1, 0.9, basis.n_modes)
    c = np.random.default_rng(0).standard_normal(basis.n_modes)
    action = ModalIntegrator(basis, gains).act(basis.image(c))
    np.testing.assert_allclose(basis.coefficients(action), gains * c, rtol=1e-5, atol=1e-6)


@pytest.mark.e2e
def test_eof_beats_the_integrator_on_tiny(tiny_env, tiny_tuning):
    """Same realisation (evaluation seed), same noise draws: the tuned EOF leaves less residual."""
    gain, pol = tiny_tuning
    integ = summarise(_evaluate(tiny_env, Integrator(gain), gain), tiny_env.loop)
    setup = Setup(gain, tiny_env, tiny_env.cfg, 0, record=pol)
    eof = build("eof", setup)
    assert isinstance(eof, SupervisedEOF)  # under the supervisor PO4AO runs under
    result = summarise(_evaluate(tiny_env, eof, gain), tiny_env.loop)
    assert eof.supervisor.accepted_once and not eof.supervisor.trips  # the filter drove, and was never handed back
    assert result["residual_rms_nm"] < 0.9 * integ["residual_rms_nm"]  # measured 40 nm against 54 nm
    assert setup.tuning["held_out_prediction_power"] < setup.tuning["held_out_integrator_power"]
    assert setup.tuning["history_frames"] in tiny_env.cfg.eof.history_candidates
    scores = setup.tuning["observed_scores"]
    assert setup.tuning["chosen"] == min(scores, key=scores.get) != "integrator"


def test_eof_predictive_gain_moves_the_command_part_way(tiny_env):
    """v <- (1 - g) v + g p_hat: with a filter that predicts zero, g = 0.5 halves the command each frame."""
    from po4ao.control.eof import LinearPredictor

    basis = ModalBasis.of(tiny_env.model)
    n = basis.n_modes
    ctrl = EOFLaw(basis, LinearPredictor(np.zeros((n, n)), 1, 2, 1e-3), 0.5, 2, 1.0, refit_every_frames=0,
                         predictive_gain=0.5)
    c0 = np.random.default_rng(0).standard_normal(n)
    ctrl.initial_command = basis.image(c0)
    action = ctrl.act(np.zeros(basis.grid_shape, dtype=np.float32))
    np.testing.assert_allclose(basis.coefficients(action), -0.5 * c0, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="predictive_gain"):
        EOFLaw(basis, None, 0.5, 2, 1.0, predictive_gain=1.5)


@pytest.mark.e2e
def test_eof_refits_from_its_rolling_buffer(tiny_env, tiny_tuning):
    gain, pol = tiny_tuning
    from po4ao.control.eof import fit_predictor

    ctrl = EOFLaw(ModalBasis.of(tiny_env.model), fit_predictor(pol, 2, 2, 1e-4), gain, 2, 1.0,
                         refit_every_frames=100, buffer_frames=400)
    ctrl.buffer.extend(pol[-400:])
    before = ctrl.predictor.weights.copy()
    tel = _evaluate(tiny_env, ctrl, gain)
    assert ctrl.refits >= 2 and not np.array_equal(ctrl.predictor.weights, before)
    assert np.all(np.isfinite(tel.residual_rms_nm))


@pytest.mark.e2e
def test_eof_forgets_its_buffer_when_the_conditions_change(tiny_env, tiny_tuning):
    """``forget`` (the supervisor found the loop held above the integrator's level): the rolling buffer empties and
    the filter in use stays; the next refit comes ``refit_every_frames`` later, on the frames since only."""
    gain, pol = tiny_tuning
    from po4ao.control.eof import fit_predictor

    ctrl = EOFLaw(ModalBasis.of(tiny_env.model), fit_predictor(pol, 2, 2, 1e-4), gain, 2, 1.0,
                  refit_every_frames=100, buffer_frames=400)
    ctrl.buffer.extend(pol[-400:])
    kept = ctrl.predictor
    ctrl.forget()
    assert len(ctrl.buffer) == 0 and ctrl.predictor is kept
    _evaluate(tiny_env, ctrl, gain)
    assert ctrl.refits >= 1 and ctrl.predictor is not kept
    assert len(ctrl.buffer) <= 400 and not any(np.array_equal(row, pol[-1]) for row in ctrl.buffer)


@pytest.mark.e2e
def test_run_cli_tunes_and_records(tmp_path, capsys):
    out = tmp_path / "eof"
    assert main(["run", "--preset", "tiny", "--controller", "eof", "--frames", "300", "--out", str(out),
                 "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["controller"] == "eof" and "held_out_error" in summary["tuning"]
    assert "eof on tiny" in capsys.readouterr().out


@pytest.mark.e2e
def test_compare_one_table_same_turbulence(tmp_path, capsys, tiny_env, tiny_tuning):
    out = tmp_path / "cmp"
    args = ["compare", "--preset", "tiny", "--controllers", "integrator,modal-integrator,eof,reference",
            "--seeds", "0", "--out", str(out), "--quiet"]
    assert main(args) == 0
    result = json.loads((out / "results.json").read_text())
    table = result["table"]
    assert list(table) == ["integrator", "modal-integrator", "eof", "ideal"]
    report = (out / "report.md").read_text()
    assert (out / "contrast_profiles.png").is_file() and "EOF predictor" in report and "- seed 0: integrator gain" in report
    # the integrator in the table is the integrator of the evaluation seed, as a direct evaluation gives it
    gain, _ = tiny_tuning
    direct = summarise(_evaluate(tiny_env, Integrator(gain), gain), tiny_env.loop)
    assert table["integrator"]["residual_rms_nm"]["mean"] == pytest.approx(direct["residual_rms_nm"], rel=1e-9)
    assert table["ideal"]["residual_rms_nm"]["mean"] < table["eof"]["residual_rms_nm"]["mean"]
    assert table["eof"]["power_vs_integrator"]["mean"] < 0.9
    # the gains over the integrator on the same seed: 1 for the integrator itself; the reference's is the larger
    assert table["integrator"]["contrast_gain_2-6"]["mean"] == pytest.approx(1.0)
    assert table["integrator"]["contrast_gain_band_min"]["mean"] == pytest.approx(1.0)
    assert table["ideal"]["contrast_gain_2-6"]["mean"] > table["eof"]["contrast_gain_2-6"]["mean"] > 1
    eof = table["eof"]
    assert eof["contrast_gain_band_min"]["mean"] <= eof["contrast_gain_band_max"]["mean"]
    assert f"| {eof['contrast_gain_band_min']['mean']:.1f}-{eof['contrast_gain_band_max']['mean']:.1f}x |" in report
    # a re-run finds the seed done and leaves its record as it was
    before = (out / "seed0" / "results.json").read_text()
    assert main(args) == 0
    assert (out / "seed0" / "results.json").read_text() == before


@pytest.mark.parametrize("argv, message", [
    (["--controllers", "integrator,foo"], "--controllers: unknown controller 'foo'"),
    (["--controllers", "eof,eof"], "--controllers: a controller is named twice"),
    (["--seeds", "1", "1"], "--seeds: 1 named twice"),
    (["--set", "eof.history_candidates=[0]"], "eof.history_candidates"),
    (["--set", "modal_integrator.scale_candidates=[3]"], "modal_integrator.scale_candidates"),
])
def test_compare_refuses_bad_input_in_one_line(tmp_path, capsys, argv, message):
    assert main(["compare", "--preset", "tiny", "--out", str(tmp_path / "x"), *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "x").exists()
