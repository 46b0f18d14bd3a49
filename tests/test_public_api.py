"""The public API's contract: the names at the top level, the loop model's checks and files, the projection from any
basis, and our hcipy bench driven through the same API giving the same numbers as the CLI."""

import json
import math

import numpy as np
import pytest

import po4ao
from po4ao.cli import main


def _model(**kw):
    rng = np.random.default_rng(0)
    mask = np.zeros((6, 6), bool)
    mask[1:5, 1:5] = True
    n = int(mask.sum())
    m2c, _ = np.linalg.qr(rng.normal(size=(n, n)))
    args = {"grid": mask, "reconstructor": rng.normal(size=(n, 30)), "modal_basis": m2c, "n_controlled": 10}
    args.update(kw)
    return po4ao.LoopModel(**args)


def test_the_contract_is_at_the_top_level(tiny_env):
    for name in ("ActuatorGrid", "LoopModel", "AOLoop", "PO4AOController", "IntegratorController", "LoopController",
                 "gain_search", "tune_eof", "delay_check", "EOFConfig", "EOFController", "run_loop", "Modulation", "Diagnostics"):
        assert name in po4ao.__all__ and getattr(po4ao, name) is not None
    sim = tiny_env.loop  # our bench is one loop among others, with its capabilities stated
    assert isinstance(sim, po4ao.AOLoop) and isinstance(sim, po4ao.Diagnostics) and isinstance(sim, po4ao.Modulation)
    assert sim.replayable and isinstance(sim.model, po4ao.LoopModel)


@pytest.mark.parametrize("change, field", [
    ({"reconstructor": np.zeros((15, 30))}, "reconstructor"),
    ({"reconstructor": np.full((16, 30), np.nan)}, "reconstructor"),
    ({"n_controlled": 0}, "n_controlled"),
    ({"n_controlled": 17}, "n_controlled"),
    ({"n_controlled": 2.5}, "n_controlled"),
    ({"delay_frames": 0}, "delay_frames"),
    ({"leak": 1.5}, "leak"),
    ({"stroke": -1.0}, "stroke"),
    ({"frame_rate_hz": math.nan}, "frame_rate_hz"),
    ({"unit": "n\x1bm"}, "unit"),
    ({"inner_product": np.ones((16, 15))}, "inner_product"),
    ({"inner_product": np.triu(np.ones((16, 16)))}, "inner_product"),
    ({"modal_basis": np.zeros((16, 16))}, "modal_basis"),  # moves no actuator: does not span the mask
    ({"modal_basis": np.ones((16, 16))}, "modal_basis"),  # the controlled modes are not independent
    ({"grid": np.zeros((4, 4), bool)}, "grid"),
])
def test_a_bad_field_is_refused_in_one_line_that_names_it(change, field):
    with pytest.raises(po4ao.LoopModelError) as exc:
        _model(**change)
    assert str(exc.value).startswith(field) and "\n" not in str(exc.value)


@pytest.mark.parametrize("suffix", [".fits", ".npz"])
def test_the_model_round_trips_through_a_file(tmp_path, suffix):
    rng = np.random.default_rng(1)
    w = rng.normal(size=(16, 16))
    m = _model(inner_product=w @ w.T + 16 * np.eye(16), delay_frames=3, leak=0.99, stroke=2.0, unit="um",
               recapture_reconstructor=rng.normal(size=(16, 12)))
    path = m.save(tmp_path / f"loop{suffix}")
    back = po4ao.LoopModel.load(path)
    assert back.grid == m.grid and back.describe() == m.describe()
    for name in ("reconstructor", "modal_basis", "inner_product", "recapture_reconstructor"):
        np.testing.assert_array_equal(getattr(back, name), getattr(m, name))
    flat = _model()
    assert po4ao.LoopModel.load(flat.save(tmp_path / f"flat{suffix}")).stroke == math.inf


def test_a_bad_model_file_is_one_line_naming_the_file(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    for path, needle in ((bad, "not a readable loop model"), (tmp_path / "none.fits", "no such file")):
        with pytest.raises(po4ao.LoopModelError) as exc:
            po4ao.LoopModel.load(path)
        assert str(exc.value).startswith(str(path)) and needle in str(exc.value)
    m = _model()
    np.savez(tmp_path / "partial.npz", mask=m.grid.mask, reconstructor=m.reconstructor, n_controlled=3)
    with pytest.raises(po4ao.LoopModelError, match="modal_basis: missing"):
        po4ao.LoopModel.load(tmp_path / "partial.npz")


def test_grids_from_positions():
    square = np.stack(np.meshgrid(np.arange(5) * 0.4, np.arange(4) * 0.4), axis=-1).reshape(-1, 2)
    g = po4ao.ActuatorGrid.from_positions(square)
    assert g.shape == (4, 5) and g.n_active == 20 and np.array_equal(g.index, np.arange(20))
    with pytest.raises(po4ao.GridError, match="same grid cell"):
        po4ao.ActuatorGrid.from_positions(np.array([[0.0, 0.0], [0.1, 0.0], [1.0, 0.0]]), pitch=1.0)
    with pytest.raises(po4ao.GridError, match="positions"):
        po4ao.ActuatorGrid.from_positions(np.array([[0.0, np.nan]]))


@pytest.mark.parametrize("metric", [False, True])
def test_the_projection_from_any_basis_is_the_orthogonal_one(metric):
    """``P`` is idempotent, keeps the controlled modes, and is orthogonal in the given inner product; for a complete
    basis orthonormal in it, the cheaper complement form is the same projection (and is not used for another)."""
    rng = np.random.default_rng(2)
    n, nc = 40, 30
    basis = rng.normal(size=(n, n))
    w = None
    if metric:
        a = rng.normal(size=(n, n))
        w = a @ a.T + n * np.eye(n)
    chol = np.linalg.cholesky(basis.T @ (np.eye(n) if w is None else w) @ basis)
    orthonormal = basis @ np.linalg.inv(chol).T  # the same controlled span, orthonormal in w
    direct = po4ao.ProjectionFactors.from_basis(basis[:, :-1], nc, w, None)
    full = po4ao.ProjectionFactors.from_basis(orthonormal, nc, w, None)
    skew = po4ao.ProjectionFactors.from_basis(basis, nc, w, None)
    assert not direct.complement and full.complement and not skew.complement
    x = rng.normal(size=(5, n))
    px = direct.apply(x)
    np.testing.assert_allclose(full.apply(x), px, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(direct.apply(px), px, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(direct.apply(basis[:, :nc].T), basis[:, :nc].T, rtol=1e-4, atol=1e-4)
    gram = np.eye(n) if w is None else w
    residual = x - px
    np.testing.assert_allclose(residual @ gram @ basis[:, :nc], 0, atol=1e-3 * np.abs(x @ gram @ basis[:, :nc]).max())


@pytest.mark.e2e
def test_the_bench_through_the_public_api_gives_the_cli_numbers(tmp_path):
    """`po4ao train` on `tiny` and a user's loop around our simulated bench, written with the public API only (gain
    search, controller, frames, save), give the same training: the same gain, per-episode observed power, policy
    versions and hand-over, and the same weights."""
    import torch

    from po4ao.config import load_config
    from po4ao.sim import make_loop

    short = ["po4ao.warmup_episodes=3", "po4ao.handover_dynamics_iterations=20", "po4ao.handover_policy_iterations=10",
             "eval.gain_search_frames=90", "eval.gain_candidates=[0.4,0.7,1.0]"]
    out = tmp_path / "cli"
    assert main(["train", "--preset", "tiny", "--frames", "1000", "--seed", "4", "--no-eval", "--quiet", "--out",
                 str(out), *(a for kv in short for a in ("--set", kv))]) == 0
    cli = json.loads((out / "checkpoint" / "meta.json").read_text())

    cfg = load_config("tiny", overrides=short)
    loop = make_loop(cfg)
    search = po4ao.gain_search(loop, cfg.eval.gain_candidates, cfg.eval.gain_search_frames, seed=4)
    ctl = po4ao.PO4AOController(loop.model, search.gain, cfg.po4ao, cfg.supervisor, seed=4)
    signals = loop.reset(seed=4)
    ctl.reset(loop.command)
    for _ in range(5 * cfg.po4ao.episode_frames):
        signals = loop.step(ctl.step(signals))
    ctl.finish(signals)
    ctl.save(tmp_path / "api")
    api = json.loads((tmp_path / "api" / "meta.json").read_text())

    assert api["gain"] == cli["gain"] and api["episodes_done"] == cli["episodes_done"] == 5
    np.testing.assert_allclose(api["log"]["po4ao_reward"], cli["log"]["po4ao_reward"], rtol=1e-6)
    np.testing.assert_allclose(api["log"]["integrator_level"], cli["log"]["integrator_level"], rtol=1e-6)
    for key in ("policy_version", "fallback_frames", "trips"):
        assert api["log"][key] == cli["log"][key], key
    assert api["handed_over"] == cli["handed_over"] and api["loop_model"] == cli["loop_model"]
    a = torch.load(tmp_path / "api" / "weights.pt", weights_only=True)["policy"]
    b = torch.load(out / "checkpoint" / "weights.pt", weights_only=True)["policy"]
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6)


def test_a_zonal_model_projects_as_the_identity_and_a_controller_checks_its_arguments(tmp_path):
    """Every mode controlled (a zonal basis): the projection is the identity. A controller refuses a seed its
    checkpoint could not hold, the default warm-up noise on a loop whose unit is not nm, NaN signals, and an unknown
    setting on load; a training saved before its first episode loads back."""
    rng = np.random.default_rng(3)
    mask = np.ones((4, 4), bool)
    zonal = po4ao.LoopModel(grid=mask, reconstructor=rng.normal(size=(16, 20)), modal_basis=np.eye(16),
                            n_controlled=16)
    x = rng.normal(size=(3, 16))
    np.testing.assert_allclose(zonal.projection.apply(x), x)
    settings = po4ao.PO4AOConfig(history_obs=2, history_act=2, ensemble_size=2, filters=4, episode_frames=20,
                                 warmup_episodes=1)
    with pytest.raises(ValueError, match="seed"):
        po4ao.PO4AOController(zonal, 0.5, settings, seed=2**31)
    with pytest.raises(ValueError, match="warmup_noise"):
        po4ao.PO4AOController(zonal.with_changes(unit="um"), 0.5, settings)
    ctl = po4ao.PO4AOController(zonal, 0.5, settings)
    with pytest.raises(po4ao.SignalError, match="signals"):
        ctl.step(np.full(20, np.nan))
    ctl.save(tmp_path / "early")
    again = po4ao.PO4AOController.load(tmp_path / "early", zonal)
    assert again.state.episodes_done == 0
    with pytest.raises(TypeError, match="supervsior"):
        po4ao.PO4AOController.load(tmp_path / "early", zonal, supervsior=None)


def test_the_public_surface_is_what_an_rtc_user_needs(tmp_path):
    """``gain_search`` takes the loop itself; ``ctl.deployed()`` is a runnable LoopController under a fresh supervisor
    that never trains; ``ctl.export`` writes the deployed step; the constructor takes no internals; the warm-up
    noise has a neutral name, and its earlier name still reads (a checkpoint's config, an older file)."""
    import inspect

    from po4ao.config import config_from_dict, load_config
    from po4ao.rtc.runtime import NumpyStep
    from po4ao.sim import make_loop

    assert {"state", "clock", "noise_seed"}.isdisjoint(inspect.signature(po4ao.PO4AOController).parameters)
    cfg = load_config("tiny", overrides=["po4ao.warmup_episodes=1", "po4ao.episode_frames=60",
                                         "po4ao.handover_dynamics_iterations=5", "po4ao.handover_policy_iterations=5"])
    saved = cfg.to_dict()  # as a checkpoint's config.yaml of the previous format names it
    saved["po4ao"] = {**{k: v for k, v in saved["po4ao"].items() if k != "warmup_noise"}, "warmup_noise_nm": 7.0}
    assert config_from_dict(saved).po4ao.warmup_noise == 7.0
    # Table 1 apart from how it runs: the runtime fields moved to their own section, and still read where they were
    assert "concurrent" not in {f for f in po4ao.PO4AOConfig.__dataclass_fields__}
    saved["po4ao"] = {**saved["po4ao"], "concurrent": True, "learner_threads": 2}
    saved.pop("runtime")
    moved = config_from_dict(saved)
    assert moved.runtime.concurrent and moved.runtime.learner_threads == 2
    assert load_config("tiny", overrides=["po4ao.concurrent=true"]).runtime.concurrent
    assert load_config("tiny", overrides=["po4ao.warmup_noise_nm=3"]).po4ao.warmup_noise == 3.0
    loop = make_loop(cfg)
    search = po4ao.gain_search(loop, (0.4, 0.8), 60, seed=2)  # the loop itself: no Gym adapter, the seed by name
    ctl = po4ao.PO4AOController(loop.model, search.gain, cfg.po4ao, cfg.supervisor, seed=0)
    _, signals = po4ao.run_loop(loop, ctl, 3 * cfg.po4ao.episode_frames, seed=2)
    ctl.finish(signals)
    done = ctl.state.episodes_done
    deployed = ctl.deployed()
    assert isinstance(deployed, po4ao.LoopController) and deployed.law is not ctl.supervisor
    rec, _ = po4ao.run_loop(loop, deployed, 100, seed=3)
    assert np.all(np.isfinite(rec.observed_power)) and ctl.state.episodes_done == done  # no training in it
    result = ctl.export(tmp_path / "step.npz", "npz")
    step = NumpyStep.load(result.path)
    assert step.n_actuators == loop.model.n_actuators and result.version == ctl.state.deployed().version
