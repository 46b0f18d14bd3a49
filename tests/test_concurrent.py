"""Training beside the loop: a learner process fed whole episodes, its versions taken at frame boundaries, the loop
never waiting (the simulated clock aside), a killed learner leaving the loop on its last version and restarted.
Also the device settings. On the numpy loop of ``foreign_loop.py`` through the public API."""

import itertools
import os
import signal
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import torch
from foreign_loop import ForeignLoop

import po4ao
from po4ao.config import ConfigError, PO4AOConfig, RuntimeConfig, SupervisorConfig
from po4ao.control.po4ao.learning import ConcurrentLearning, SimulatedClock
from po4ao.infra.devices import resolve_device

PO4AO = PO4AOConfig(history_obs=4, history_act=4, ensemble_size=2, filters=8, episode_frames=120, warmup_episodes=3,
                    warmup_noise=0.02, dynamics_iterations=10, policy_iterations=5, handover_dynamics_iterations=40,
                    handover_policy_iterations=20)
RUNTIME = RuntimeConfig(concurrent=True, learner_threads=1, learner_restarts=1)
FAST = SimulatedClock(1000.0, time_scale=1e6)
"""Every round costs one frame of this clock: the loop waits for the learner at the next frame (to keep its clock
behind the wall clock), so the versions arrive at once, whatever the machine's load."""


def _clocked(model, cfg, clock, runtime=RUNTIME):
    """PO4AO on a simulated loop's clock (the package's own entry: the learner's time charged in frames)."""
    from po4ao.control.po4ao.controller import PO4AOController
    from po4ao.control.po4ao.state import TrainingState

    state = TrainingState.new(model, cfg, SupervisorConfig(), 0.5, 0, runtime=runtime)
    return PO4AOController._from_state(model, state, clock=clock)


@pytest.fixture
def controllers():
    """Controllers made in a test, closed (their learner processes stopped) even when it fails."""
    made: list = []
    yield made
    for ctl in made:
        ctl.training.learning.close()


@pytest.fixture
def alarm():
    """Fail instead of hang: SIGALRM after the given seconds."""
    def handler(signum, frame):
        raise TimeoutError("the loop hung")

    previous = signal.signal(signal.SIGALRM, handler)
    yield lambda seconds: signal.alarm(seconds)
    signal.alarm(0)
    signal.signal(signal.SIGALRM, previous)


def _model(loop: ForeignLoop) -> po4ao.LoopModel:
    cal = loop.calibrate()
    return po4ao.LoopModel(grid=po4ao.ActuatorGrid.from_positions(loop.positions),
                           reconstructor=cal["reconstructor"], modal_basis=cal["modal_basis"],
                           n_controlled=cal["n_controlled"], delay_frames=2, unit="um",
                           inner_product=cal["inner_product"])


@pytest.fixture(scope="module")
def loop_and_model():
    torch.set_num_threads(1)
    loop = ForeignLoop(r0_px=3.0, noise=0.005, wind=(0.8, 0.32))
    return loop, _model(loop)


def _drive(loop, ctl, frames, signals, at=None):
    for t in range(frames):
        if at is not None and t in at:
            at[t](ctl)
        signals = loop.step(ctl.step(signals))
    return signals


@pytest.mark.e2e
def test_versions_arrive_beside_the_loop_and_a_killed_learner_is_replaced(loop_and_model, controllers):
    loop, model = loop_and_model
    T = PO4AO.episode_frames
    ctl = _clocked(model, PO4AO, FAST)
    controllers.append(ctl)
    learning = ctl.training.learning
    assert isinstance(learning, ConcurrentLearning) and ctl.concurrent and learning.alive
    first_pid = learning.process.pid
    signals = loop.reset(3)
    ctl.reset(loop.command)
    signals = _drive(loop, ctl, 7 * T, signals)
    versions = np.asarray(ctl.frame_versions)
    assert versions.size == 7 * T  # one entry a frame
    assert (versions[:PO4AO.warmup_episodes * T] == -1).all()  # the warm-up: the integrator drove
    driven = versions[versions >= 0]
    assert driven.size > 0, "no policy version drove the loop after the hand-over"
    assert (np.diff(driven) >= 0).all()  # versions only move forward
    assert ctl.state.learner.version >= driven.max()  # the loop side's mirror follows the rounds

    # kill the learner: the loop goes on, on the version it has, until a new process trains the next one
    kill_frame = len(ctl.frame_versions)
    on_kill = ctl.state.learner.version
    os.kill(first_pid, signal.SIGKILL)
    learning.process.join(10)
    assert not learning.alive
    signals = _drive(loop, ctl, 1, signals)  # closes the episode: the death is seen, a new process started
    assert learning.starts == 2 and learning.process.pid != first_pid
    signals = _drive(loop, ctl, 3 * T, signals)
    after = ctl.frame_versions[kill_frame:]
    assert (after[after >= 0][:1] <= on_kill).all()  # the first frames after the kill: the old version or the integrator
    ctl.close()
    texts = [e["event"] for e in ctl.log.events]
    assert any("learner process exited (code -9)" in t for t in texts), texts
    assert any("learner process restarted (1 of 1)" in t for t in texts), texts
    assert learning.starts == 2 and not learning.alive  # closed
    assert ctl.state.learner.version > on_kill  # the new process trained on
    assert len(ctl.log.po4ao_reward) == ctl.episode  # the record has every episode, kill or not


@pytest.mark.e2e
def test_no_restart_left_keeps_the_loop_running(loop_and_model, controllers):
    loop, model = loop_and_model
    T = PO4AO.episode_frames
    ctl = _clocked(model, PO4AO, FAST, replace(RUNTIME, learner_restarts=0))
    controllers.append(ctl)
    signals = loop.reset(4)
    ctl.reset(loop.command)
    ctl.training.learning.process.kill()
    ctl.training.learning.process.join(10)
    _drive(loop, ctl, 3 * T + 1, signals)
    assert not ctl.training.learning.alive
    assert ctl.state.learner.version == 0 and len(ctl.state.buffer) == 3  # data kept, nothing trained
    ctl.restart_learner()  # the user's restart
    assert ctl.training.learning.alive
    ctl.close()
    # recorded with the next episode's record
    assert any("restarted by the user" in e for e in ctl.training.learning.events)


def test_clock_charges_frames_for_learner_time():
    clock = SimulatedClock(1000.0, 2.0)
    assert clock.frames(1.0) == 500 and clock.frames(0.0011) == 1
    assert clock.seconds(500) == pytest.approx(1.0)


@pytest.mark.e2e
def test_a_round_arrives_no_earlier_than_its_charge(loop_and_model, controllers):
    """A round's version is taken ceil(seconds * rate / time_scale) frames after it began, not when it arrives."""
    loop, model = loop_and_model
    T = PO4AO.episode_frames
    clock = SimulatedClock(1000.0, 10.0)
    cfg = replace(PO4AO, warmup_episodes=1, handover_dynamics_iterations=0, handover_policy_iterations=0)
    ctl = _clocked(model, cfg, clock)
    controllers.append(ctl)
    taken: list[tuple[int, int, float]] = []
    original = ctl.training._take

    def spy(result):
        taken.append((ctl.supervisor.frame, result.ready_frame, result.stats.seconds))
        original(result)

    ctl.training._take = spy
    signals = loop.reset(5)
    ctl.reset(loop.command)
    _drive(loop, ctl, 12 * T, signals)
    assert taken, "no round was taken in twelve episodes"
    _, ready, seconds = taken[0]
    assert ready >= T + clock.frames(seconds)  # the first round began when the first episode closed, at frame T
    for (_, r0, _), (_, r1, s1) in itertools.pairwise(taken):  # one round at a time: each begins after the one before
        assert r1 >= r0 + clock.frames(s1)


@pytest.mark.e2e
def test_a_real_loop_never_blocks_on_large_episodes(loop_and_model, controllers, alarm):
    """No clock (a bench): results are taken when they arrive. Episodes of about 1 MB each, ending while rounds
    train, go to the learner together when it is free (both ends never write large messages at once)."""
    loop, model = loop_and_model
    T = 600
    cfg = replace(PO4AO, episode_frames=T, warmup_episodes=2)
    ctl = po4ao.PO4AOController(model, 0.5, cfg, SupervisorConfig(), seed=0, runtime=RUNTIME)
    controllers.append(ctl)
    alarm(240)
    signals = loop.reset(6)
    ctl.reset(loop.command)
    _drive(loop, ctl, 5 * T, signals)
    ctl.close()
    assert ctl.state.learner.version >= 1 and len(ctl.state.buffer) == 4  # the 5th episode closes at the next frame
    assert all(np.isfinite(ctl.log.po4ao_reward))


def test_paused_mode_is_the_default_and_has_no_process(loop_and_model):
    _, model = loop_and_model
    ctl = po4ao.PO4AOController(model, 0.5, PO4AO, seed=0)  # no runtime given: rounds between frames
    assert not ctl.concurrent
    ctl.close()  # nothing to do


def test_device_settings():
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ConfigError, match="runtime.device"):
        RuntimeConfig(device="gpu")
    with pytest.raises(ConfigError, match="runtime.inference_device"):
        RuntimeConfig(inference_device="tpu")
    RuntimeConfig(inference_device="same")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="runtime.device: 'cuda' asked for"):
            resolve_device("cuda")


@pytest.mark.e2e
def test_cli_time_scale_needs_concurrent(tmp_path):
    r = subprocess.run([sys.executable, "-m", "po4ao.cli", "train", "--preset", "tiny", "--time-scale", "2",
                        "--out", str(tmp_path / "x")], check=False, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--time-scale" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "x").exists()


@pytest.mark.e2e
def test_cli_refuses_a_missing_cuda_device_before_any_work(tmp_path):
    if torch.cuda.is_available():
        pytest.skip("this machine has a CUDA device")
    r = subprocess.run([sys.executable, "-m", "po4ao.cli", "train", "--preset", "tiny", "--device", "cuda",
                        "--out", str(tmp_path / "x")], check=False, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "runtime.device: 'cuda'" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "x").exists()


@pytest.mark.e2e
def test_gpu_check_measures_nothing_without_cuda():
    if torch.cuda.is_available():
        pytest.skip("this machine has a CUDA device")
    script = os.path.join(os.path.dirname(__file__), "..", "benchmarks", "gpu_check.py")
    r = subprocess.run([sys.executable, script], check=False, capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "no CUDA device" in r.stdout
