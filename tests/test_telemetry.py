"""Telemetry in the AOT standard (po4ao.run.telemetry, po4ao.run.aot, po4ao.run.recording) and pretraining from it (po4ao.experiments.pretrain):
the exact round trip and its standard fields, refused files named in one line, the data set's conventions (a live
training and its own telemetry make the same episodes), the dynamics fitted off-policy from integrator telemetry
(held-out loss), another loop's telemetry refused, and the checkpoint ``train --resume`` continues."""

import contextlib
import io
import json
import sys
from dataclasses import fields, replace

import numpy as np
import pytest
import torch
from foreign_loop import ForeignLoop
from test_foreign_loop import _model as foreign_model

from po4ao.cli import main
from po4ao.control.controllers import IntegratorController
from po4ao.control.po4ao.checkpoint import read_training, resume_state
from po4ao.control.po4ao.controller import PO4AOController
from po4ao.control.po4ao.state import TrainingState
from po4ao.experiments.pretrain import TelemetryMismatch, dynamics_error, pretrain, pretrain_command, telemetry_episodes
from po4ao.loop import LoopModel
from po4ao.run.aot import read_aot, write_aot
from po4ao.run.frames import run_loop
from po4ao.run.recording import TelemetryRecorder, record_telemetry
from po4ao.run.telemetry import LoopTelemetry, TelemetryError

GAIN = 0.6


def _short(po4ao):
    return replace(po4ao, handover_dynamics_iterations=60, handover_policy_iterations=10)


def _differences(a: LoopTelemetry, b: LoopTelemetry) -> list[str]:
    def same(x, y):
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            return x is not None and y is not None and x.shape == y.shape and np.array_equal(x, y)
        return x == y

    out = [f.name for f in fields(LoopTelemetry) if f.name != "model" and not same(getattr(a, f.name), getattr(b, f.name))]
    return out + [f"model.{f.name}" for f in fields(LoopModel) if not same(getattr(a.model, f.name),
                                                                            getattr(b.model, f.name))]


@pytest.fixture(scope="module")
def recorded(tiny_env):
    """Integrator telemetry of `tiny`: 800 transitions on seed 11 (to learn from), 300 on seed 12 (held out)."""
    torch.set_num_threads(1)
    loop = tiny_env.loop
    train = record_telemetry(loop, IntegratorController(loop.model, GAIN), 801, seed=11)
    held = record_telemetry(loop, IntegratorController(loop.model, GAIN), 301, seed=12)
    return train, held


@pytest.mark.e2e
def test_aot_round_trip_is_exact_and_uses_the_standard_fields(recorded, tiny_env, tmp_path):
    aotpy = pytest.importorskip("aotpy")
    tel = recorded[0]
    assert tel.controller == "integrator" and tel.gain == GAIN and tel.seed == 11 and tel.sensor == "pyramid"
    assert tel.atmosphere is not None and tel.atmosphere.r0_m == tiny_env.cfg.atmosphere.r0_m
    assert tel.truth_residual_rms_nm is not None and np.all(tel.truth_residual_rms_nm > 0)
    path = write_aot(tel, tmp_path / "run.fits")
    back = read_aot(path)
    assert _differences(tel, back) == []
    # what another AO tool reads: the standard's own fields
    with pytest.warns(aotpy.io.fits._file.AOTVerificationWarning, match="PO4AO"):  # our extra table, set aside
        system = aotpy.AOSystem.read_from_file(str(path))
    loop = system.loops[0]
    m = tel.model
    np.testing.assert_array_equal(loop.commands.data, tel.commands)
    np.testing.assert_array_equal(loop.input_sensor.measurements.data.reshape(tel.frames, -1), tel.signals)
    np.testing.assert_array_equal(loop.control_matrix.data.reshape(m.n_actuators, -1), m.reconstructor)
    np.testing.assert_array_equal(loop.modes_to_commands.data, m.modal_basis)
    np.testing.assert_allclose(loop.residual_commands.data, tel.observations())
    assert (loop.framerate, loop.delay, loop.commands.unit) == (m.frame_rate_hz, m.delay_frames, "nm")
    assert loop.time_filter_num.data[0, 0] == GAIN
    assert loop.commanded_corrector.n_valid_actuators == m.n_actuators
    atm = system.atmosphere_params[0]
    assert atm.r0 == [0.16] and list(atm.layers_height.data[0]) == list(tiny_env.cfg.atmosphere.heights_m)
    # the same seed records the same numbers
    again = record_telemetry(tiny_env.loop, IntegratorController(m, GAIN), 40, seed=11)
    np.testing.assert_array_equal(again.signals, tel.signals[:40])


def test_a_foreign_loops_telemetry_round_trips_and_reads_from_the_standard_fields_alone(tmp_path):
    pytest.importorskip("aotpy")
    from astropy.io import fits

    loop = ForeignLoop(noise=0.005)
    model = loop.model = foreign_model(loop)
    tel = record_telemetry(loop, IntegratorController(model, 0.5), 60, seed=1)
    assert tel.atmosphere is None and tel.config is None and tel.truth_residual_rms_nm is None
    path = write_aot(tel, tmp_path / "foreign.fits")
    assert _differences(tel, read_aot(path)) == []
    with fits.open(path) as hdus:  # another system's file: no po4ao extra table
        fits.HDUList([h for h in hdus if h.name != "PO4AO"]).writeto(tmp_path / "plain.fits")
    plain = read_aot(tmp_path / "plain.fits")
    assert plain.model.grid == model.grid  # from the actuator coordinates (a hexagonal layout, not row-major)
    np.testing.assert_array_equal(plain.commands, tel.commands)
    assert plain.model.inner_product is None and plain.initial_command is None


def _edit(src, dst, name, change):
    from astropy.io import fits

    with fits.open(src) as hdus:
        change(hdus[name])
        hdus.writeto(dst)


def test_bad_files_are_refused_in_one_line_naming_the_file_and_the_field(recorded, tiny_env, tmp_path):
    pytest.importorskip("aotpy")
    good = write_aot(recorded[1], tmp_path / "good.fits")
    n_act, n_sig = tiny_env.model.n_actuators, tiny_env.model.n_signals
    cut = tmp_path / "cut.fits"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    tiny_env.model.save(tmp_path / "model.fits")

    def nan_command(h):
        h.data[3, 5] = np.nan

    def bad_delay(h):
        h.data["DELAY"][0] = 2.5

    cases = [(tmp_path / "none.fits", "no such file"), (cut, "not a readable AOT file"),
             (tmp_path / "model.fits", "not a readable AOT file")]
    for name, hdu, change, field in [
            ("matrix", "CONTROL MATRIX", lambda h: setattr(h, "data", np.zeros((n_act, 1, n_sig - 1), np.float32)),
             "control_matrix"),
            ("actmap", "PO4AO", lambda h: h.data["ACTMAP"].fill(-1), "ACTMAP"),
            ("nan", "DM COMMANDS", nan_command, "commands: holds NaN"),
            ("delay", "AOT_LOOPS", bad_delay, "delay: must be a whole number")]:
        _edit(good, tmp_path / f"{name}.fits", hdu, change)
        cases.append((tmp_path / f"{name}.fits", field))
    for path, field in cases:
        with pytest.raises(TelemetryError) as err:
            read_aot(path)
        text = str(err.value)
        assert text.startswith(str(path)) and field in text and "\n" not in text, text


def test_writes_are_whole_or_nothing_and_a_missing_extra_is_named(recorded, tmp_path, monkeypatch):
    pytest.importorskip("aotpy")
    from astropy.io import fits

    path = write_aot(recorded[1], tmp_path / "run.fits")
    before = path.read_bytes()

    def fail(self, name, **kw):
        with open(name, "wb") as f:
            f.write(b"SIMPLE  =    T half a file")
        raise OSError(28, "No space left on device")

    with monkeypatch.context() as mp:
        mp.setattr(fits.HDUList, "writeto", fail)
        with pytest.raises(OSError, match="run.fits: cannot be written"):
            write_aot(recorded[0], path)
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["run.fits"]
    monkeypatch.setitem(sys.modules, "aotpy", None)
    with pytest.raises(TelemetryError, match=r"po4ao\[aot\]"):
        read_aot(path)


@pytest.mark.e2e
def test_a_live_training_and_its_telemetry_make_the_same_episodes(tiny_cfg, tiny_env):
    """The conventions of the data set (which action pairs with which observation, the increments, the units): the
    warm-up episode a PO4AO training stores is the episode its own recorded telemetry becomes."""
    loop = tiny_env.loop
    pc = replace(tiny_cfg.po4ao, warmup_episodes=2)
    ctl = PO4AOController(loop.model, GAIN, pc, tiny_cfg.supervisor, seed=3)
    rec = TelemetryRecorder(loop)
    T = pc.episode_frames
    run_loop(rec, ctl, T + 1, seed=21)  # the step of frame T closes episode 0 with o_T
    tel = rec.telemetry(ctl.name)
    assert len(ctl.state.buffer) == 1
    (obs, act), = telemetry_episodes(tel, loop.model, T)
    scale = float(np.abs(ctl.state.buffer.obs[0]).max())
    np.testing.assert_allclose(obs, ctl.state.buffer.obs[0], rtol=1e-5, atol=1e-5 * scale)
    np.testing.assert_allclose(act, ctl.state.buffer.act[0], rtol=1e-5, atol=1e-5 * scale)
    assert np.abs(act - GAIN * obs[:-1]).max() > 1.0  # the warm-up's exploration noise is in the actions


@pytest.mark.e2e
def test_pretraining_fits_the_dynamics_on_held_out_telemetry(recorded, tiny_cfg, tiny_env):
    train, held = recorded
    model = tiny_env.model
    state = TrainingState.new(model, _short(tiny_cfg.po4ao), tiny_cfg.supervisor, GAIN, seed=0)
    state.learner.set_scale(model.grid.to_image(train.observations()))
    untrained = np.mean(dynamics_error(state.learner, held, model))
    result = pretrain(state, train, model)
    fitted = np.mean(dynamics_error(state.learner, held, model))
    assert fitted < 0.7 * untrained, (untrained, fitted)
    assert (result.episodes, result.frames, len(state.buffer)) == (4, 800, 4)  # kept in the data set, as episodes
    assert np.mean(result.validation_loss_after) < np.mean(result.validation_loss_before)
    assert state.episodes_done == 0 and "pretrained on 4 episodes" in state.log.events[-1]["event"]


def test_telemetry_of_another_loop_is_refused_naming_the_field(recorded, tiny_cfg, tiny_env):
    tel, model = recorded[1], tiny_env.model
    state = TrainingState.new(model, tiny_cfg.po4ao, tiny_cfg.supervisor, GAIN, seed=0)
    for field, change in [("delay_frames", {"delay_frames": 3}), ("n_controlled", {"n_controlled": 10}),
                          ("leak", {"leak": 0.99}), ("reconstructor", {"reconstructor": model.reconstructor * 1.1})]:
        other = LoopTelemetry(tel.signals, tel.commands, model.with_changes(**change))
        with pytest.raises(TelemetryMismatch, match=f"telemetry {field}:"):
            pretrain(state, other, model)
    loop = ForeignLoop()
    loop.model = foreign_model(loop)
    foreign = record_telemetry(loop, IntegratorController(loop.model, 0.5), 30, seed=0)
    with pytest.raises(TelemetryMismatch, match="telemetry grid:"):
        pretrain(state, foreign, model)
    assert len(state.buffer) == 0 and state.learner.scale == 0.0  # nothing was taken


@pytest.mark.e2e
def test_pretrain_command_writes_a_checkpoint_that_training_resumes(recorded, tiny_cfg, tiny_env, tmp_path):
    pytest.importorskip("aotpy")
    from po4ao.experiments.train import run_training

    cfg = replace(tiny_cfg, po4ao=_short(tiny_cfg.po4ao))
    path = write_aot(recorded[0], tmp_path / "integrator.fits")
    summary = pretrain_command(cfg, path, tmp_path / "run", seed=0, warmup_episodes=1, loop=tiny_env.loop)
    assert summary["gain"] == GAIN and summary["episodes"] == 4 and summary["warmup_episodes_left"] == 1
    saved = read_training(tmp_path / "run")
    assert saved.cfg.po4ao.warmup_episodes == 1
    state = resume_state(saved, tiny_env.model)
    assert len(state.buffer) == 4 and state.learner.scale > 0 and state.episodes_done == 0
    out = run_training(saved.cfg, 0, 1, tmp_path / "run", saved=saved, evaluate=False, loop=tiny_env.loop)
    assert out["episodes"] == 1
    assert resume_state(read_training(tmp_path / "run"), tiny_env.model).buffer.ids == [0, 1, 2, 3, 4]


@pytest.mark.e2e
def test_run_writes_its_telemetry(tmp_path):
    pytest.importorskip("aotpy")
    argv = ["run", "--preset", "tiny", "--gain", str(GAIN), "--frames", "60", "--seed", "2", "--quiet"]
    with contextlib.redirect_stdout(io.StringIO()):
        assert main([*argv, "--out", str(tmp_path / "run"), "--telemetry", str(tmp_path / "run.fits")]) == 0
    tel = read_aot(tmp_path / "run.fits")
    assert (tel.frames, tel.controller, tel.gain, tel.seed) == (60, "integrator", GAIN, 2)
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = main([*argv, "--controller", "ideal", "--out", str(tmp_path / "ref"),
                     "--telemetry", str(tmp_path / "ref.fits")])
    assert code == 2 and "--telemetry" in err.getvalue() and not (tmp_path / "ref").exists()


@pytest.mark.e2e
def test_pretrain_command_line(recorded, tmp_path):
    """`po4ao pretrain`: the checkpoint and its summary, the resume hint; another loop's telemetry is one line."""
    pytest.importorskip("aotpy")
    path = write_aot(recorded[0], tmp_path / "integrator.fits")
    short = ["--set", "po4ao.handover_dynamics_iterations=20", "--set", "po4ao.handover_policy_iterations=5"]
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(["pretrain", "--preset", "tiny", "--quiet", "--telemetry", str(path), "--warmup-episodes", "1",
                     "--out", str(tmp_path / "pre"), *short])
    assert code == 0
    assert "pretrained on 800 frames of integrator telemetry (4 episodes)" in out.getvalue()
    assert f"po4ao train --resume {tmp_path / 'pre'} --frames 1200" in out.getvalue()
    s = json.loads((tmp_path / "pre" / "pretrain.json").read_text())
    assert s["warmup_episodes_left"] == 1 and np.mean(s["validation_loss_after"]) < np.mean(s["validation_loss_before"])
    assert (tmp_path / "pre" / "checkpoint" / "weights.pt").exists()
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = main(["pretrain", "--preset", "tiny", "--quiet", "--telemetry", str(path), "--out",
                     str(tmp_path / "other"), "--set", "loop.delay_frames=3"])
    lines = err.getvalue().strip().splitlines()
    assert code == 2 and len(lines) == 1 and "delay_frames" in lines[0] and not (tmp_path / "other").exists()
