"""``po4ao export``: the exported real-time step (TorchScript, ONNX through onnxruntime, the numpy step file)
computes what the agent
computes, frame after frame, with its state carried by the caller; the sidecar says what an RTC needs; the CLI; and
nothing half-written on any failure."""

import copy
import hashlib
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from po4ao.cli import main
from po4ao.control.controllers import LoopController
from po4ao.control.po4ao import PO4AOAgent
from po4ao.control.po4ao.checkpoint import read_training, resume_state
from po4ao.rtc.export import ExportedStep, ExportError, export_checkpoint, export_policy, load_step
from po4ao.sim import make_loop

FAST = ["--preset", "tiny", "--set", "po4ao.episode_frames=40", "--set", "po4ao.warmup_episodes=1",
        "--set", "eval.gain_candidates=[0.5]", "--set", "eval.gain_search_frames=30",
        "--set", "po4ao.handover_dynamics_iterations=5", "--set", "po4ao.handover_policy_iterations=5",
        "--set", "threads.training=1", "--quiet", "--no-eval"]
FRAMES = 1000
FORMATS = ["torchscript", "onnx", "npz"]


def _needs(fmt):
    if fmt == "onnx":  # CI installs the extra (.[onnx]); skipped only where it is not installed
        pytest.importorskip("onnx")
        pytest.importorskip("onnxruntime")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A tiny training (one warm-up episode, one policy episode): a checkpoint whose policy has been trained."""
    out = tmp_path_factory.mktemp("export") / "run"
    assert main(["train", *FAST, "--frames", "80", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def trained(run):
    saved = read_training(run / "checkpoint")
    model = make_loop(saved.cfg).model
    return resume_state(saved, model), model


@pytest.fixture(scope="module")
def policy(trained):
    """The deployed policy with every layer of its trunk perturbed, so that its correction is as large as the
    integrator's term and goes through the leaky ReLUs (a just-trained tiny policy is nearly the integrator)."""
    state, _ = trained
    snap = state.deployed()
    net = copy.deepcopy(state.learner.policy)
    net.load_state_dict(snap.weights)
    gen = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for conv in net.net.convs:
            conv.weight.add_(torch.randn(conv.weight.shape, generator=gen) * 0.1)
            conv.bias.add_(torch.randn(conv.bias.shape, generator=gen) * 0.05)
    return net, snap.scale, snap.version


@pytest.fixture(scope="module")
def sequence(trained, policy):
    """1000 frames of time-correlated random signals (observations about the policy's scale), what the agent
    returns for them (its increments, on vectors) and the commands a LoopController sends."""
    _, model = trained
    net, scale, version = policy
    rng = np.random.default_rng(0)
    w = rng.standard_normal((FRAMES, model.n_signals))
    s = np.empty_like(w)
    s[0] = w[0]
    for t in range(1, FRAMES):
        s[t] = 0.95 * s[t - 1] + np.sqrt(1 - 0.95**2) * w[t]
    s *= scale / np.sqrt(np.mean((s @ model.reconstructor.T.astype(np.float64)) ** 2))
    signals = s.astype(np.float32)
    grid = model.grid
    agent = PO4AOAgent(net, scale, grid.shape, version=version)
    obs, incs = [], []
    for x in signals:
        o = model.observe(x)
        obs.append(o)
        incs.append(grid.to_vector(agent.act(grid.to_image(o))))
    ctl = LoopController(model, PO4AOAgent(net, scale, grid.shape, version=version))
    commands = np.array([ctl.step(x) for x in signals])
    return {"signals": signals, "observation": np.array(obs), "increments": np.array(incs), "agent": agent,
            "commands": commands}


@pytest.mark.e2e
def test_the_policy_correction_is_not_trivial(trained, policy, sequence):
    """What the agreement test compares is the network's own output, not just the integrator's ``g P o_t``."""
    _, model = trained
    net = policy[0]
    integ = float(net.base_gain) * model.projection.apply(sequence["observation"])
    inc = sequence["increments"]
    assert np.abs(inc - integ).max() > 0.3 * np.abs(inc).max()


@pytest.mark.parametrize("kind", ["signals", "observation"])
@pytest.mark.parametrize("fmt", FORMATS)
def test_exported_step_matches_the_agent_over_1000_frames(trained, policy, sequence, tmp_path, fmt, kind):
    _needs(fmt)
    _, model = trained
    net, scale, version = policy
    path = tmp_path / f"step.{fmt}"
    result = export_policy(PO4AOAgent(net, scale, model.grid.shape, version=version), model, path, fmt, input=kind)
    assert result.path == path and path.is_file() and result.bytes == path.stat().st_size
    meta = json.loads(result.sidecar.read_text())
    step = load_step(path, fmt)
    oh = np.zeros((meta["k"], *model.grid.shape), np.float32)  # the RTC's state: zeros at the start
    ah = np.zeros((meta["m"], *model.grid.shape), np.float32)
    v = np.zeros(model.n_actuators)
    stroke = np.inf if meta["stroke"] is None else meta["stroke"]
    got, commands = [], []
    for x in sequence[kind]:
        inc, oh, ah = step(x, oh, ah)
        got.append(inc)
        v = np.clip(meta["leak"] * v + inc, -stroke, stroke)  # the RTC's command stage, from the sidecar
        commands.append(v)
    got = np.array(got)
    want = sequence["increments"]
    assert got.shape == want.shape == (FRAMES, model.n_actuators) and got.dtype == np.float32
    err = float(np.abs(got - want).max())
    print(f"{fmt}/{kind}: max |exported - agent| over {FRAMES} frames {err:.3g} (max |a| {np.abs(want).max():.4g}), "
          f"{result.bytes} bytes, export {result.seconds:.2f} s")
    assert err <= 1e-5 * float(np.abs(want).max()) + 1e-6 * scale
    # the histories the RTC carries are the agent's own rings, in the command unit
    # (to float32 precision of the largest value: the numpy step sums in another order than torch)
    agent = sequence["agent"]
    for have, ring in ((oh, agent.obs_ring), (ah, agent.act_ring)):
        ref = ring.window().numpy() * agent.scale
        np.testing.assert_allclose(have, ref, rtol=0, atol=1e-5 * float(np.abs(ref).max()) + 1e-5 * scale)
    ref = sequence["commands"]
    np.testing.assert_allclose(np.array(commands), ref, rtol=0, atol=1e-5 * float(np.abs(ref).max()) + 1e-6 * scale)


@pytest.mark.parametrize("fmt", FORMATS)
def test_sidecar_fields(trained, run, tmp_path, fmt):
    _needs(fmt)
    state, model = trained
    path = tmp_path / "policy.bin"
    result = export_checkpoint(run, path, fmt, model=model)
    meta = json.loads((tmp_path / "policy.bin.json").read_text())
    snap = state.deployed()
    ny, nx = model.grid.shape
    k, m = state.po4ao.history_obs, state.po4ao.history_act
    assert result.sidecar == tmp_path / "policy.bin.json" and result.version == snap.version
    expected = {"format": fmt, "input": "signals", "k": k, "m": m, "n_signals": model.n_signals,
                "n_actuators": model.n_actuators, "grid_shape": [ny, nx], "grid_index": model.grid.index.tolist(),
                "delay_frames": model.delay_frames, "leak": model.leak, "stroke": model.stroke, "gain": state.gain,
                "unit": "nm", "scale": snap.scale, "policy_version": snap.version,
                "frame_rate_hz": model.frame_rate_hz, "file": "policy.bin", "bytes": path.stat().st_size,
                "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}
    for key, value in expected.items():
        assert meta[key] == value, key
    assert meta["base_gain"] == pytest.approx(state.gain) and meta["po4ao_version"]
    assert meta["inputs"] == [{"name": "signals", "shape": [model.n_signals], "dtype": "float32"},
                              {"name": "obs_history", "shape": [k, ny, nx], "dtype": "float32"},
                              {"name": "act_history", "shape": [m, ny, nx], "dtype": "float32"}]
    assert meta["outputs"] == [{"name": "increment", "shape": [model.n_actuators], "dtype": "float32"},
                               {"name": "new_obs_history", "shape": [k, ny, nx], "dtype": "float32"},
                               {"name": "new_act_history", "shape": [m, ny, nx], "dtype": "float32"}]
    # the file's own inputs and outputs are the ones the sidecar names
    step = load_step(path, fmt)
    outs = step(*(np.zeros(i["shape"], np.float32) for i in meta["inputs"]))
    assert [list(o.shape) for o in outs] == [o["shape"] for o in meta["outputs"]]
    if fmt == "onnx":
        import onnxruntime as ort

        sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        assert [(i.name, i.shape) for i in sess.get_inputs()] == [(i["name"], i["shape"]) for i in meta["inputs"]]
        assert [(o.name, o.shape) for o in sess.get_outputs()] == [(o["name"], o["shape"]) for o in meta["outputs"]]


def test_observation_input_and_an_infinite_stroke(trained, policy, tmp_path):
    _, model = trained
    net, scale, version = policy
    free = model.with_changes(stroke=float("inf"))
    result = export_policy(PO4AOAgent(net, scale, model.grid.shape, version=version), free, tmp_path / "s.pt",
                           "torchscript", input="observation")
    meta = json.loads(result.sidecar.read_text())
    assert meta["stroke"] is None and meta["input"] == "observation"  # null, not the non-JSON Infinity
    assert meta["inputs"][0] == {"name": "observation", "shape": [model.n_actuators], "dtype": "float32"}


def test_cli_end_to_end(run, trained, tmp_path, capsys):
    _needs("onnx")
    state, model = trained
    out = tmp_path / "policy.onnx"
    assert main(["export", "--checkpoint", str(run), "--format", "onnx", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert str(out) in printed and f"{out}.json" in printed and str(out.stat().st_size) in printed
    assert f"version {state.deployed().version}" in printed
    npz = tmp_path / "policy.npz"
    assert main(["export", "--checkpoint", str(run), "--format", "npz", "--out", str(npz)]) == 0
    assert json.loads((tmp_path / "policy.npz.json").read_text())["format"] == "npz"
    # on a loop model given as a file, reconstructing itself; the deployed policy, unperturbed, against the agent
    lm = model.save(tmp_path / "loop.npz")
    ts = tmp_path / "policy.pt"
    assert main(["export", "--checkpoint", str(run / "checkpoint"), "--format", "torchscript", "--out", str(ts),
                 "--model", str(lm), "--input", "observation"]) == 0
    meta = json.loads((tmp_path / "policy.pt.json").read_text())
    assert meta["input"] == "observation" and meta["format"] == "torchscript"
    snap = state.deployed()
    agent = PO4AOAgent(state.learner.policy, snap.scale, model.grid.shape)
    agent.load(snap)
    step = load_step(ts, "torchscript")
    oh = np.zeros((meta["k"], *model.grid.shape), np.float32)
    ah = np.zeros((meta["m"], *model.grid.shape), np.float32)
    rng = np.random.default_rng(1)
    for _ in range(50):
        o = (rng.standard_normal(model.n_actuators) * snap.scale).astype(np.float32)
        want = model.grid.to_vector(agent.act(model.grid.to_image(o)))
        inc, oh, ah = step(o, oh, ah)
        assert np.abs(inc - want).max() <= 1e-5 * np.abs(want).max() + 1e-6 * snap.scale


def _one_line_error(capsys, argv, needle):
    try:
        code = main(argv)
    except SystemExit as exc:  # a usage error, from argparse
        code = exc.code
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("po4ao: error:") and needle in err[0], err


def test_cli_bad_input_one_line_nothing_written(run, trained, tmp_path, capsys):
    _, model = trained
    out = tmp_path / "out"
    out.mkdir()
    target = str(out / "p.onnx")
    base = ["export", "--checkpoint", str(run), "--format", "torchscript", "--out", target]
    (tmp_path / "a_file").write_text("x")
    other = model.with_changes(delay_frames=3).save(tmp_path / "other.npz")
    cases = [
        (["export", "--checkpoint", str(tmp_path / "nope"), "--format", "onnx", "--out", target], "nope"),
        (["export", "--checkpoint", str(run), "--format", "tflite", "--out", target], "--format"),
        (["export", "--checkpoint", str(run), "--out", target], "--format"),
        (base[:-1] + [str(out)], "is a folder"),
        (base[:-1] + [str(tmp_path / "missing" / "p.onnx")], "does not exist"),
        (base[:-1] + [str(tmp_path / "a_file" / "p.onnx")], "is not a folder"),
        (base[:-1] + [""], "--out"),
        (base + ["--model", str(tmp_path / "nope.npz")], "--model"),
        (base + ["--model", str(tmp_path / "a_file")], "--model"),
        (base + ["--model", str(other)], "loop_model.delay_frames"),
        (base + ["--input", "pixels"], "--input"),
    ]
    for argv, needle in cases:
        _one_line_error(capsys, argv, needle)
    assert list(out.iterdir()) == []


@pytest.mark.e2e
def test_cli_bad_checkpoint_no_traceback_in_a_real_process(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "po4ao", "export", "--checkpoint", str(tmp_path / "nope"),
                           "--format", "torchscript", "--out", str(tmp_path / "p.pt")],
                          capture_output=True, text=True, check=False)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and "nope" in proc.stderr
    assert list(tmp_path.iterdir()) == []


def test_missing_onnx_extra_is_named(run, trained, tmp_path, capsys, monkeypatch):
    _, model = trained
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import fails as if not installed
    with pytest.raises(ExportError, match=r"po4ao\[onnx\]"):
        export_checkpoint(run, tmp_path / "p.onnx", "onnx", model=model)
    _one_line_error(capsys, ["export", "--checkpoint", str(run), "--format", "onnx", "--out",
                             str(tmp_path / "p.onnx")], "onnx")
    assert list(tmp_path.iterdir()) == []


def test_policy_that_does_not_fit_the_loop_is_refused(trained, policy, tmp_path):
    _, model = trained
    net, scale, _ = policy
    with pytest.raises(ExportError, match="grid.index"):
        ExportedStep(net, scale, model.with_changes(grid=type(model.grid)(model.grid.mask, model.grid.index[::-1])))
    with pytest.raises(ExportError, match="scale"):
        ExportedStep(net, 0.0, model)
    with pytest.raises(ExportError, match="input"):
        ExportedStep(net, scale, model, input="pixels")
    with pytest.raises(ExportError, match="format"):
        export_policy(PO4AOAgent(net, scale, model.grid.shape), model, tmp_path / "x", "tflite")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("fmt", FORMATS)
def test_nothing_half_written_when_export_fails(trained, policy, tmp_path, monkeypatch, fmt):
    """A failure after the file is written (here in its check) leaves neither a file nor a temporary, and an
    earlier export at the same path whole."""
    _needs(fmt)
    import po4ao.rtc.export as ex

    _, model = trained
    net, scale, version = policy
    agent = PO4AOAgent(net, scale, model.grid.shape, version=version)
    path = tmp_path / f"p.{fmt}"
    def killed(*args):
        raise RuntimeError("killed in the check")

    with monkeypatch.context() as mp:
        mp.setattr(ex, "_check", killed)
        with pytest.raises(RuntimeError, match="killed"):
            export_policy(agent, model, path, fmt)
    assert list(tmp_path.iterdir()) == []
    export_policy(agent, model, path, fmt)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    assert sorted(before) == [path.name, path.name + ".json"]
    # a written file that is not the policy (a writer gone wrong) is caught by the check, and refused
    wrong = copy.deepcopy(net)
    with torch.no_grad():
        wrong.net.convs[-1].bias.add_(1.0)
    name = f"_write_{fmt}"
    writer = getattr(ex, name)
    mp_step = ExportedStep(wrong, scale, model)
    monkeypatch.setattr(ex, name, lambda step, tmp: writer(mp_step, tmp))
    agent.version += 1
    with pytest.raises(ExportError, match="differs"):
        export_policy(agent, model, path, fmt)
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before
