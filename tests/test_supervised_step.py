"""The exported step under its supervisor, in numpy alone (``po4ao.rtc.supervised``): it sends what the deployed
torch controller sends on the same signals, a trip's fallback increment is what enters the step's history, a new
version takes over the running histories, the sidecar carries the supervisor, and no torch is imported."""

import json
import subprocess
import sys

import numpy as np
import pytest

from po4ao.cli import main
from po4ao.control.controllers import LoopController
from po4ao.control.po4ao.checkpoint import read_training, resume_state
from po4ao.control.po4ao.controller import deployed_supervisor
from po4ao.rtc.export import export_training
from po4ao.rtc.runtime import NumpyStep, StepFileError
from po4ao.rtc.supervised import StepVersion, load_supervised, observation_step, supervised_step, supervisor_of
from po4ao.sim import make_loop

FAST = ["--preset", "tiny", "--set", "po4ao.episode_frames=40", "--set", "po4ao.warmup_episodes=1",
        "--set", "eval.gain_candidates=[0.5]", "--set", "eval.gain_search_frames=30",
        "--set", "po4ao.handover_dynamics_iterations=5", "--set", "po4ao.handover_policy_iterations=5",
        "--set", "threads.training=1", "--set", "supervisor.reference_frames=40",
        "--set", "supervisor.probation_frames=20", "--quiet", "--no-eval"]
FRAMES = 300


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny training, its loop model, and its npz export; the hand-over counts as earned (120 frames are too
    few to earn it), so that the policy drives once offered, after its probation."""
    where = tmp_path_factory.mktemp("supervised")
    assert main(["train", *FAST, "--frames", "120", "--out", str(where / "run")]) == 0
    saved = read_training(where / "run" / "checkpoint")
    model = make_loop(saved.cfg).model
    state = resume_state(saved, model)
    state.handed_over = True
    export_training(state, model, where / "step.npz", "npz")
    model.save(where / "loop_model.fits")
    return state, model, where


@pytest.fixture(scope="module")
def closed(trained):
    """FRAMES frames of the tiny loop closed by the deployed torch controller: its signals, commands and supervisor."""
    state, model, _ = trained
    loop = make_loop(read_training(trained[2] / "run" / "checkpoint").cfg)
    ctl = LoopController(model, deployed_supervisor(state, model), loop.command)
    s = loop.reset(seed=5)
    signals, commands = [], []
    for _ in range(FRAMES):
        signals.append(s)
        commands.append(ctl.step(s))
        s = loop.step(commands[-1])
    return np.array(signals), np.array(commands), ctl.law


def test_the_sidecar_carries_the_supervisor(trained):
    state, _, where = trained
    meta = json.loads((where / "step.npz.json").read_text())["supervisor"]
    assert meta["integrator_gain"] == state.gain and meta["integrator_level"] == state.integrator_level
    assert meta["handed_over"] == state.handed_over is True
    assert meta["settings"]["trip_ratio"] == state.supervisor_cfg.trip_ratio


def test_the_numpy_frame_sends_what_the_deployed_controller_sends(trained, closed):
    """Frame by frame on the same signals: the same driver, the same commands (float32 rounding apart)."""
    _, model, where = trained
    signals, want, torch_sup = closed
    ctl = load_supervised(where / "step.npz", model)
    got = np.array([ctl.step(s) for s in signals])
    sup = supervisor_of(ctl)
    assert list(sup.fallback_frames) == list(torch_sup.fallback_frames)
    assert sum(1 for f in sup.fallback_frames if not f) >= 20  # the policy drove (a barely trained one may trip)
    assert [t.to_dict() for t in sup.trips] == [t.to_dict() for t in torch_sup.trips]
    scale = np.abs(want).max()
    assert np.abs(got - want).max() <= 2e-4 * scale, np.abs(got - want).max() / scale
    split = load_supervised(where / "step.npz", model)  # the frame split: the older history's share after sending
    again = []
    for s in signals:
        again.append(split.step(s))
        split.prepare()
    np.testing.assert_allclose(np.array(again), got, rtol=0, atol=1e-5 * scale)


def test_a_trip_puts_the_fallback_increment_into_the_step_history(trained, closed):
    """A policy that proposes a huge action trips at once; what the step remembers is the increment sent."""
    state, model, where = trained
    arrays = NumpyStep.load(where / "step.npz").arrays()
    arrays["conv2_bias" if "conv2_bias" in arrays else "conv1_bias"] = \
        arrays["conv2_bias" if "conv2_bias" in arrays else "conv1_bias"] + 1e3
    step = observation_step(arrays)
    assert closed[2].reference is not None
    ctl = supervised_step(step, model, state.supervisor_cfg, state.gain, handed_over=True,
                          level=closed[2].reference)
    sup = supervisor_of(ctl)
    signals = closed[0]
    before = ctl.command
    for s in signals[:3]:
        before = ctl.command
        ctl.step(s)
        if sup.trips:
            break
    assert sup.trips and sup.trips[0].reason in ("action size", "stroke", "command size"), sup.trips
    sent = ctl.command - model.leak * before  # the increment that reached the mirror (no clip on the tiny loop)
    newest = step.histories()[1][-1]
    np.testing.assert_allclose(model.grid.to_vector(newest), sent, rtol=0, atol=1e-4 * np.abs(sent).max() + 1e-9)


def test_a_new_version_takes_over_the_running_histories(trained, closed):
    _, model, where = trained
    ctl = load_supervised(where / "step.npz", model)
    for s in closed[0][:20]:
        ctl.step(s)
    sup = supervisor_of(ctl)
    old = sup.primary.step.histories()
    new = observation_step(NumpyStep.load(where / "step.npz").arrays())
    sup.offer(StepVersion(new, 7))
    assert sup.primary.step is new and sup.primary.version == 7
    for a, b in zip(old, new.histories()):
        np.testing.assert_array_equal(a, b)


def test_a_sidecar_without_the_supervisor_is_refused_by_name(trained, tmp_path):
    _, model, where = trained
    (tmp_path / "s.npz").write_bytes((where / "step.npz").read_bytes())
    meta = json.loads((where / "step.npz.json").read_text())
    for change, field in (({"supervisor": None}, "supervisor: missing"),
                          ({"supervisor": {**meta["supervisor"], "integrator_gain": float("nan")}},
                           "supervisor.integrator_gain"),
                          ({"supervisor": {**meta["supervisor"], "settings": {"trip_ratio": -1}}},
                           "trip_ratio: must be in")):
        (tmp_path / "s.npz.json").write_text(json.dumps({**meta, **change}))
        with pytest.raises(StepFileError, match=field.replace(".", r"\.")):
            load_supervised(tmp_path / "s.npz", model)
    (tmp_path / "s.npz.json").unlink()
    with pytest.raises(StepFileError, match="not found"):
        load_supervised(tmp_path / "s.npz", model)


def test_the_supervised_frame_runs_without_torch(trained, closed, tmp_path):
    """An RTC host in Python needs numpy (and astropy for the loop model) only: no torch is imported."""
    where = trained[2]
    np.save(tmp_path / "signals.npy", closed[0][:50])
    code = ("import sys; import numpy as np; from po4ao.loop import LoopModel; "
            "from po4ao.rtc.supervised import load_supervised, supervisor_of; "
            f"m = LoopModel.load({str(where / 'loop_model.fits')!r}); "
            f"c = load_supervised({str(where / 'step.npz')!r}, m); "
            f"[c.step(s) for s in np.load({str(tmp_path / 'signals.npy')!r})]; "
            "print('torch' in sys.modules, supervisor_of(c).frame)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert proc.stdout.split() == ["False", "50"], proc.stderr


class _Replay:
    """A loop that hands back prepared signals (float64, as a served bench's are read) and, like the served loop, lets
    the controller prepare its next frame once the command is sent: it allocates nothing itself."""

    def __init__(self, signals, controller):
        self.signals, self.controller, self.t = signals, controller, 0

    def step(self, command):
        self.controller.prepare()
        self.t += 1
        return self.signals[self.t % len(self.signals)]


@pytest.mark.parametrize("policy_drives", [True, False])
def test_the_supervised_frame_allocates_no_array(policy_drives):
    """The served controller's frame (:func:`run_frames` as :func:`po4ao.rtc.client.control` runs it: signals in,
    the supervisor, the numpy step, the command stage, the next frame prepared) allocates no array once running:
    the most memory a frame holds beyond what it started with stays below one actuator vector (float32) of a
    1,800-actuator loop, where the frame handles a dozen of them. Before the frame worked in its own buffers it
    held 30-67 kB (``small``: the power, the command checks, the memory of the mirror, the images)."""
    import tracemalloc

    from test_runtime import _disc, _random_step

    from po4ao.config import SupervisorConfig
    from po4ao.loop import LoopModel
    from po4ao.run.frames import run_frames

    mask = _disc(48, 48)
    torch_step, _, fake = _random_step(mask, 3, 3, 3, False, n_signals=64)
    from po4ao.rtc.export import ExportedStep, numpy_arrays

    step = NumpyStep(numpy_arrays(ExportedStep(torch_step.policy, 1.7, fake, "observation")))
    n = fake.n_actuators
    rng = np.random.default_rng(0)
    w = rng.normal(size=(n, n)) / np.sqrt(n)
    model = LoopModel(grid=mask, reconstructor=fake.reconstructor, modal_basis=np.eye(n),
                      n_controlled=n - 2, inner_product=w @ w.T + np.eye(n))
    wide = {"trip_ratio": 1e5, "spike_ratio": 1e6, "action_ratio": 1e6, "command_ratio": 1e6,
            "probation_ratio": 1e6, "reference_frames": 50, "probation_frames": 20}
    cfg = SupervisorConfig(**wide) if policy_drives else SupervisorConfig(reference_frames=50)
    ctl = supervised_step(step, model, cfg, 0.5, version=1, handed_over=policy_drives, level=1.0)
    sup = supervisor_of(ctl)
    signals = rng.normal(size=(500, 64)) * 0.1
    peaks = []

    def sending(command, compute_s):
        if loop.t >= 400:  # running: the policy accepted, or the integrator's level measured
            peaks.append(tracemalloc.get_traced_memory()[1] - start[0])
        start[0] = tracemalloc.get_traced_memory()[0]
        tracemalloc.reset_peak()

    start = [0]
    loop = _Replay(signals, ctl)
    tracemalloc.start()
    try:
        run_frames(loop, ctl, 600, signals[0], sending=sending)
    finally:
        tracemalloc.stop()
    assert sup.mode == ("accepted" if policy_drives else "fallback") and not sup.trips, sup.events[:3]
    assert len(peaks) == 200 and max(peaks) < 4 * n, (max(peaks), 4 * n)
