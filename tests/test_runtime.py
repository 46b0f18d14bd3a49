"""``po4ao.rtc.runtime.NumpyStep``: the numpy real-time step computes what the torch step computes, on any grid, ring
position and split of the frame; its file is checked field by field; it runs without torch."""

import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from po4ao.control.po4ao import KLProjection, Policy
from po4ao.loop import ActuatorGrid
from po4ao.rtc.export import ExportedStep, numpy_arrays
from po4ao.rtc.runtime import NumpyStep, StepFileError


def _random_step(mask, k, m, layers, complement, n_signals=23, seed=0):
    """A policy with every weight random (no zero last layer) on ``mask``, its torch step and its numpy step; the
    weights small enough that the actions, fed back through the history, stay bounded."""
    rng = np.random.default_rng(seed)
    grid = ActuatorGrid(mask)
    n = int(grid.index.size)
    width = 3 if complement else n - 2
    left = torch.as_tensor(rng.normal(size=(n, width)).astype(np.float32) / np.sqrt(n))
    right = torch.as_tensor(rng.normal(size=(width, n)).astype(np.float32) / np.sqrt(width))
    proj = KLProjection(left, right, torch.as_tensor(grid.index.copy()), grid.shape, complement)
    torch.manual_seed(seed)
    policy = Policy(k, m, 8, layers, 0.1, proj, base_gain=0.4)
    with torch.no_grad():
        for p in policy.net.parameters():
            p.copy_(torch.randn_like(p) * 0.12)
    rec = (rng.normal(size=(n, n_signals)) / np.sqrt(n_signals)).astype(np.float32)
    model = SimpleNamespace(grid=grid, reconstructor=rec, n_actuators=n, n_signals=n_signals)
    torch_step = ExportedStep(policy, 1.7, model, "signals")
    return torch_step, NumpyStep(numpy_arrays(torch_step)), model


def _disc(ny, nx):
    y, x = np.mgrid[:ny, :nx]
    return ((y - (ny - 1) / 2) / (ny / 2)) ** 2 + ((x - (nx - 1) / 2) / (nx / 2)) ** 2 <= 1.0


@pytest.mark.parametrize("shape, k, m, layers, complement", [
    ((7, 7), 3, 3, 3, False),
    ((6, 9), 4, 2, 4, True),   # non-square grid, k != m, two middle layers
    ((5, 8), 1, 5, 2, False),  # one observation (the newest alone), no middle layer
])
def test_matches_the_torch_step_frame_after_frame(shape, k, m, layers, complement):
    """200 frames, the frame split at varying places (prepare long before finish, twice, or not at all): every
    increment and both histories agree with the torch step to float32 precision of the largest value."""
    torch_step, step, model = _random_step(_disc(*shape), k, m, layers, complement)
    rng = np.random.default_rng(1)
    oh, ah = torch.zeros(k, *shape), torch.zeros(m, *shape)
    worst = 0.0
    for t in range(200):
        x = rng.normal(size=model.n_signals).astype(np.float32) * 2.0
        with torch.no_grad():
            want, oh, ah = torch_step(torch.as_tensor(x), oh, ah)
        if t % 3 == 1:
            step.prepare()
        if t % 5 == 2:
            step.prepare()
        got = step.finish(x) if t % 2 else step.step(x)
        scale = float(np.abs(want.numpy()).max())
        worst = max(worst, float(np.abs(got - want.numpy()).max()) / scale)
    assert worst < 1e-5, worst
    obs, act = step.histories()
    for have, ref in ((obs, oh.numpy()), (act, ah.numpy())):
        assert have.shape == ref.shape
        np.testing.assert_allclose(have, ref, rtol=0, atol=1e-5 * float(np.abs(ref).max()))
    assert 0.5 < np.abs(want.numpy()).max() < 100  # the outputs compared are neither near zero nor diverging


def test_reset_and_set_histories():
    torch_step, step, model = _random_step(_disc(7, 7), 3, 2, 3, True)
    rng = np.random.default_rng(2)
    xs = rng.normal(size=(6, model.n_signals)).astype(np.float32)
    first = [step.step(x) for x in xs]
    step.reset()
    again = [step.step(x) for x in xs]
    np.testing.assert_array_equal(np.array(first), np.array(again))  # same inputs, same numbers
    # any histories, as the torch step would take them (off the actuators zero)
    mask = torch.as_tensor(model.grid.mask, dtype=torch.float32)
    oh, ah = torch.randn(3, 7, 7) * mask, torch.randn(2, 7, 7) * mask
    step.set_histories(oh.numpy(), ah.numpy())
    o2, a2 = step.histories()
    np.testing.assert_array_equal(o2, oh.numpy())
    np.testing.assert_array_equal(a2, ah.numpy())
    with torch.no_grad():
        want, _, _ = torch_step(torch.as_tensor(xs[0]), oh, ah)
    got = step.step(xs[0])
    assert np.abs(got - want.numpy()).max() <= 1e-5 * np.abs(want.numpy()).max()
    with pytest.raises(ValueError, match="obs"):
        step.set_histories(np.zeros((2, 7, 7)), ah.numpy())
    with pytest.raises(ValueError, match="x: expected shape"):
        step.step(np.zeros(model.n_signals + 1))
    out = np.empty(model.n_actuators, np.float32)
    assert step.step(xs[1], out) is out


def test_file_round_trip_and_every_bad_field_named(tmp_path):
    _, step, model = _random_step(_disc(6, 6), 2, 2, 3, False)
    path = tmp_path / "step.npz"
    step.save(path)
    loaded = NumpyStep.load(path)
    x = np.ones(model.n_signals, np.float32)
    np.testing.assert_array_equal(loaded.step(x), step.step(x))
    good = step.arrays()

    def refused(change, needle):
        arrays = dict(good)
        change(arrays)
        bad = tmp_path / "bad.npz"
        with open(bad, "wb") as f:
            np.savez(f, **arrays)
        with pytest.raises(StepFileError, match=needle) as info:
            NumpyStep.load(bad)
        assert str(bad) in str(info.value)

    refused(lambda a: a.update(format=np.array("something-else")), "format")
    refused(lambda a: a.pop("proj_left"), "proj_left: missing")
    refused(lambda a: a.update(conv1_weight=a["conv1_weight"][:, :3]), "conv1_weight")
    refused(lambda a: a.update(conv0_bias=np.full_like(a["conv0_bias"], np.nan)), "conv0_bias: holds NaN")
    refused(lambda a: a.update(scale=np.array(-1.0)), "scale")
    refused(lambda a: a.update(k=np.array(2.5)), "k, m")
    refused(lambda a: a.update(index=a["index"] + 100), "index")
    refused(lambda a: a.update(reconstructor=a["reconstructor"][1:]), "reconstructor")
    refused(lambda a: a.update(grid_shape=np.array([6.0, 6.0])), "grid_shape")
    with pytest.raises(StepFileError, match="no such file"):
        NumpyStep.load(tmp_path / "nope.npz")
    (tmp_path / "text.npz").write_text("not a zip")
    with pytest.raises(StepFileError, match="text.npz: not a readable step file"):
        NumpyStep.load(tmp_path / "text.npz")
    with open(tmp_path / "pickled.npz", "wb") as f:  # an object array would need pickle: never loaded
        np.savez(f, **{**good, "k": np.array([{"a": 1}], dtype=object)})
    with pytest.raises(StepFileError, match="pickled.npz"):
        NumpyStep.load(tmp_path / "pickled.npz")


def test_observation_input():
    torch_step, _, model = _random_step(_disc(7, 7), 2, 2, 3, False)
    obs_step = ExportedStep(torch_step.policy, 1.7, model, "observation")
    step = NumpyStep(numpy_arrays(obs_step))
    assert step.reconstructor is None and step.n_signals is None
    o = np.random.default_rng(3).normal(size=model.n_actuators).astype(np.float32)
    with torch.no_grad():
        want = obs_step(torch.as_tensor(o), *obs_step.example_inputs()[1:])[0].numpy()
    assert np.abs(step.step(o) - want).max() <= 1e-5 * np.abs(want).max()


def test_runs_without_torch(tmp_path):
    """An RTC host needs numpy only: importing and running the step loads no torch."""
    _, step, model = _random_step(_disc(6, 6), 2, 2, 3, False)
    step.save(tmp_path / "s.npz")
    code = ("import sys; from po4ao.rtc.runtime import NumpyStep; import numpy as np; "
            f"s = NumpyStep.load({str(tmp_path / 's.npz')!r}); s.step(np.ones({model.n_signals}, np.float32)); "
            "print('torch' in sys.modules)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert proc.stdout.strip() == "False", proc.stderr


def test_a_late_increment_amended_is_as_if_it_had_been_committed():
    """``amend_previous``: the increment the mirror got for the frame before (its command missed the boundary)
    replaces the one committed. From the frame after the amendment on, the step computes what a step that had been
    given that increment in the first place computes; the frame in between used the one committed, as a real frame
    must (the bench says it only after the next command)."""
    _, a, model = _random_step(_disc(7, 7), 3, 3, 3, False)
    _, b, _ = _random_step(_disc(7, 7), 3, 3, 3, False)
    rng = np.random.default_rng(3)
    xs = rng.normal(size=(12, model.n_signals)).astype(np.float32)
    acts = rng.normal(size=(12, model.n_actuators)).astype(np.float32)
    late = 5
    applied = np.zeros(model.n_actuators, np.float32)  # the mirror held: nothing of frame 5's increment yet
    out_a, out_b = [], []
    for t in range(12):
        out_a.append(a.finish(xs[t]))
        a.commit(acts[t])
        if t == late + 1:
            a.amend_previous(applied)
        a.prepare()
        out_b.append(b.finish(xs[t]))
        b.commit(applied if t == late else acts[t])
        b.prepare()
    np.testing.assert_array_equal(np.array(out_a[:late + 1]), np.array(out_b[:late + 1]))
    assert np.abs(out_a[late + 1] - out_b[late + 1]).max() > 1e-3  # frame 6 saw frame 5's increment as committed
    np.testing.assert_allclose(np.array(out_a[late + 2:]), np.array(out_b[late + 2:]), rtol=0, atol=1e-6)
    np.testing.assert_array_equal(a.histories()[1], b.histories()[1])
    with pytest.raises(RuntimeError, match="amend_previous"):
        a.amend_previous(applied)  # after prepare: the frame it would amend is already in use


def test_a_version_read_back_from_its_laid_out_weights_computes_what_the_step_computes(tmp_path):
    """``po4ao.rtc.versions``: a learner's version in the form the loop reads it (weights laid out, one raw file and
    its JSON) is the same step, bit for bit; a file that lies about its size, a missing JSON, a wrong shape or a
    NaN is refused, naming the file and the field."""
    import json

    from po4ao.rtc.versions import load_version, save_version

    _, step, model = _random_step(_disc(7, 7), 3, 2, 4, True)
    save_version(step, tmp_path / "v.f32")
    again = load_version(tmp_path / "v.f32")
    rng = np.random.default_rng(4)
    for _ in range(6):
        x = rng.normal(size=model.n_signals).astype(np.float32)
        np.testing.assert_array_equal(step.step(x), again.step(x))
    with pytest.raises(StepFileError, match="laid-out weights"):
        again.arrays()
    raw = (tmp_path / "v.f32").read_bytes()
    (tmp_path / "short.f32").write_bytes(raw[:-4])
    (tmp_path / "short.f32.json").write_text((tmp_path / "v.f32.json").read_text())
    with pytest.raises(StepFileError, match="short.f32: holds"):
        load_version(tmp_path / "short.f32")
    with pytest.raises(StepFileError, match="none.f32.json: not found"):
        load_version(tmp_path / "none.f32")
    meta = json.loads((tmp_path / "v.f32.json").read_text())
    wrong = {**meta, "layout": [[name, [*shape[:-1], shape[-1] + 1]] if name == "w_last" else [name, shape]
                                for name, shape in meta["layout"]]}
    (tmp_path / "wrong.f32").write_bytes(raw + b"\0" * 4 * 9)
    (tmp_path / "wrong.f32.json").write_text(json.dumps(wrong))
    with pytest.raises(StepFileError, match="w_last: expected shape"):
        load_version(tmp_path / "wrong.f32")
    bad = np.frombuffer(raw, np.float32).copy()
    bad[3] = np.nan
    bad.tofile(tmp_path / "nan.f32")
    (tmp_path / "nan.f32.json").write_text((tmp_path / "v.f32.json").read_text())
    with pytest.raises(StepFileError, match="nan.f32: w_new: must be finite"):
        load_version(tmp_path / "nan.f32")


@pytest.mark.parametrize("change, field", [
    ({"header": {"k": float("inf")}}, "header"),
    ({"header": {"k": 2.5}}, "header"),
    ({"header": {"complement": "false"}}, "header"),
    ({"header": {"scale": 10**400}}, "header"),
    ({"layout": "negative"}, "layout"),
])
def test_a_version_with_a_hostile_header_or_layout_is_refused_by_name(tmp_path, change, field):
    """Values json accepts but a version cannot hold (an infinite or fractional k, a string flag, a number beyond a
    float, a negative dimension) are a StepFileError naming the field, never another exception."""
    import json

    from po4ao.rtc.versions import load_version, save_version

    _, step, _ = _random_step(_disc(7, 7), 3, 2, 3, False)
    save_version(step, tmp_path / "v.f32")
    meta = json.loads((tmp_path / "v.f32.json").read_text())
    if "header" in change:
        meta["header"].update(change["header"])
        text = json.dumps(meta).replace("1e+400", "1" + "0" * 400)
    else:
        meta["layout"] = [[name, [-s for s in shape] if len(shape) == 2 else shape] for name, shape in meta["layout"]]
        text = json.dumps(meta)
    (tmp_path / "v.f32.json").write_text(text)
    with pytest.raises(StepFileError, match=field):
        load_version(tmp_path / "v.f32")
