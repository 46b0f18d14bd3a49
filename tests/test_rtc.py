"""The bench behind shared memory (po4ao.rtc): served in its own process, closed from another through the public
loop protocol, with real clocks, late commands and killed processes."""

import json
import os
import signal
import subprocess
import sys
import time
import uuid

import numpy as np
import pytest

pytest.importorskip("pyshmem")

import po4ao
from po4ao.rtc import SharedMemoryLoop, StreamError, control
from po4ao.rtc import streams as st

ENV = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
       "PYTHONUNBUFFERED": "1"}


def _prefix():
    return f"po4ao-test-{uuid.uuid4().hex[:10]}"


def _serve(tmp_path, prefix, frames, rate_hz=0.0, seed=3, name="bench", extra=()):
    out = tmp_path / name
    proc = subprocess.Popen([sys.executable, "-m", "po4ao", "serve-bench", "--preset", "tiny", "--quiet",
                             "--streams", prefix, "--frames", str(frames), "--rate-hz", str(rate_hz), "--seed",
                             str(seed), "--out", str(out), "--connect-timeout", "120", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=ENV, text=True)
    deadline = time.monotonic() + 300
    while not (out / "bench.json").exists():
        assert proc.poll() is None, proc.stdout.read()
        assert time.monotonic() < deadline, "the bench did not come up"
        time.sleep(0.05)
    return proc, out


def _finish(proc, timeout=120):
    text, _ = proc.communicate(timeout=timeout)
    return proc.returncode, text


def _control_until(tmp_path, prefix, out, frame, name="ctl"):
    """`po4ao control` on the served bench (report folder ``name``), once the bench has run ``frame`` frames."""
    ctl = subprocess.Popen([sys.executable, "-m", "po4ao", "control", "--preset", "tiny", "--quiet", "--streams",
                            prefix, "--model", str(out / "loop_model.fits"), "--out", str(tmp_path / name)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=ENV, text=True)
    _until_frame(prefix, frame, ctl)
    return ctl


def _until_frame(prefix, frame, alive=None, timeout=120):
    """Wait until the bench has run ``frame`` frames (while ``alive``, a process, keeps running)."""
    deadline = time.monotonic() + timeout
    while _state_frame(prefix) < frame:
        assert time.monotonic() < deadline and (alive is None or alive.poll() is None), \
            alive.communicate() if alive is not None else "the bench did not get there"
        time.sleep(0.02)


def _state_frame(prefix):
    try:
        s = st.attach(f"{prefix}.state", len(st.STATE_FIELDS))
    except StreamError:
        return -1
    try:
        return st.state_dict(s.read())["frame"]
    finally:
        s.close()


@pytest.mark.e2e
def test_lock_step_served_loop_is_the_in_process_loop(tmp_path):
    """Lock-step, nothing missed: the served bench's truth, frame by frame, is the same loop run in one process
    (with the streams' float32 signals and commands)."""
    from po4ao.config import load_config
    from po4ao.sim import make_loop

    aot = pytest.importorskip("aotpy") and tmp_path / "bench" / "run.fits"
    frames, prefix = 60, _prefix()
    proc, out = _serve(tmp_path, prefix, frames, extra=("--telemetry", str(aot)))
    model = po4ao.LoopModel.load(out / "loop_model.fits")
    loop = SharedMemoryLoop(model, prefix)
    rec = control(loop, po4ao.IntegratorController(model, 0.5, command=loop.command))
    loop.close()
    code, text = _finish(proc)
    assert code == 0, text
    assert not rec.lost and "finished" in rec.ended and len(rec.frames) == frames + 1
    bench = np.load(out / "bench_telemetry.npz")
    report = json.loads((out / "bench_report.json").read_text())
    assert report["missed_frames"] == 0 and report["answered_frames"] == frames + 1
    assert report["latency_ms"]["median"] > 0 and np.all(bench["answered"][1:] == np.arange(frames))

    ref = make_loop(load_config("tiny"))
    s = ref.reset(seed=3).astype(np.float32).astype(np.float64)
    ctl = po4ao.IntegratorController(ref.model, 0.5, command=ref.command)
    truth = [ref.diagnostics()["residual_rms_nm"]]
    for _ in range(frames):
        v = ctl.step(s).astype(np.float32).astype(np.float64)
        s = ref.step(v).astype(np.float32).astype(np.float64)
        truth.append(ref.diagnostics()["residual_rms_nm"])
    np.testing.assert_array_equal(bench["residual_rms_nm"], np.array(truth))
    assert truth[-1] < 0.7 * truth[5]  # and the loop closed

    from po4ao.run.aot import read_aot  # the run as an AOT file: each frame's signals and the command they got

    tel = read_aot(aot)
    assert tel.frames == frames and tel.controller == "served" and tel.atmosphere is not None
    np.testing.assert_array_equal(tel.signals, bench["signals"][:-1])
    np.testing.assert_allclose(tel.commands, bench["commands"][1:], rtol=0, atol=1e-6 * np.abs(tel.commands).max())


@pytest.mark.e2e
def test_a_late_command_misses_its_frame_and_the_mirror_holds(tmp_path):
    """At 40 Hz a controller that stalls 60 ms at frames 8 and 16 misses them: the bench keeps the previous
    command on the mirror, applies the late one at a later boundary, and counts every missed frame."""
    frames, prefix, stall = 30, _prefix(), {8, 16}
    proc, out = _serve(tmp_path, prefix, frames, rate_hz=40)
    model = po4ao.LoopModel.load(out / "loop_model.fits")
    loop = SharedMemoryLoop(model, prefix)

    def slow(frame):
        if frame in stall:
            time.sleep(0.06)

    amended: dict[int, np.ndarray] = {}
    sent: dict[int, np.ndarray] = {}

    class Recording(po4ao.IntegratorController):
        def step_observation(self, observation, out=None):
            before = self.command
            command = super().step_observation(observation, out)
            sent[loop.frame] = command - model.leak * before
            return command

        def amend_applied(self, increment):
            amended[loop.frame] = np.array(increment)  # for the frame answered before this one

    rec = control(loop, Recording(model, 0.5, command=loop.command), on_frame=slow)
    loop.close()
    code, text = _finish(proc)
    assert code == 0, text
    b = np.load(out / "bench_telemetry.npz")
    missed, answered, commands = b["missed"], b["answered"], b["commands"]
    # the controller heard of its late answers from the bench's applied stream: the increment history it ends with
    # (each frame's increment as sent, or as amended at the next frame it answered) is, between every two frames it
    # answered, the one the mirror got (the bench's own record of what it applied), the late frames included
    assert amended and loop.amended == len(amended)
    history = dict(sent)
    for g, increment in amended.items():
        history[rec.frames[rec.frames.index(g) - 1]] = increment
    for p, g in zip(rec.frames[:-1], rec.frames[1:]):
        want = commands[g].astype(np.float64) - model.leak * commands[p]
        np.testing.assert_allclose(history[p], want, rtol=0, atol=1e-5 * max(np.abs(want).max(), 1.0), err_msg=str(p))
    late = [p for p, g in zip(rec.frames[:-1], rec.frames[1:]) if not np.allclose(sent[p], history[p])]
    assert late and all(missed[p] or missed[p - 1] or g > p + 1 for p, g in zip(rec.frames[:-1], rec.frames[1:])
                        if p in late), (late, missed.nonzero())
    report = json.loads((out / "bench_report.json").read_text())
    assert missed[8] and missed[16], missed.nonzero()
    assert report["missed_frames"] == int(missed[:frames].sum()) >= 2
    for t in range(1, frames + 1):
        if not missed[t - 1]:
            assert answered[t] == t - 1
        else:  # frame t started without the answer to frame t-1: an older command is on the mirror
            assert answered[t] < t - 1
            if answered[t] == answered[t - 1]:  # and nothing newer came: the mirror held what it had
                np.testing.assert_array_equal(commands[t], commands[t - 1])
    # a stalled answer came late (its latency is the stall) or was superseded by a newer one before the bench looked
    for f in stall:
        late = b["arrived"][f] - b["published"][f]
        assert np.isnan(late) or late >= 0.06
    assert rec.frames and loop.skipped >= 1  # the controller saw the newest frame after its stall, not the missed


@pytest.mark.e2e
def test_a_killed_controller_leaves_the_bench_holding_the_last_command(tmp_path):
    frames, prefix = 120, _prefix()
    proc, out = _serve(tmp_path, prefix, frames, rate_hz=50)
    ctl = _control_until(tmp_path, prefix, out, 30)
    ctl.send_signal(signal.SIGKILL)
    ctl.wait()
    code, text = _finish(proc)
    assert code == 0, text
    assert "controller lost at frame" in text and "holds the last command" in text
    report = json.loads((out / "bench_report.json").read_text())
    lost = report["controller_lost_at"]
    assert 30 <= lost < frames and report["events"][0]["event"].startswith("controller lost")
    b = np.load(out / "bench_telemetry.npz")
    held = b["commands"][lost + 1:]
    assert np.all(held == held[0]) and np.all(b["missed"][lost:frames])  # every later frame held the same command
    assert not (tmp_path / "ctl").exists()  # the killed controller left no report folder
    st.unlink((f"{prefix}.dm",))  # its command stream (a later bench would skip it: its writer is gone)


@pytest.mark.e2e
def test_a_killed_bench_is_reported_by_the_controller_in_one_line(tmp_path):
    frames, prefix = 100000, _prefix()
    proc, out = _serve(tmp_path, prefix, frames, rate_hz=50)
    ctl = _control_until(tmp_path, prefix, out, 20)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    t0 = time.monotonic()
    _, stderr = ctl.communicate(timeout=60)
    assert ctl.returncode == 3, stderr
    assert time.monotonic() - t0 < 10
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and "bench lost after frame" in lines[0] and "exited" in lines[0], stderr
    report = json.loads((tmp_path / "ctl" / "control_report.json").read_text())
    assert report["bench_lost"] and report["frames_answered"] >= 20
    # the dead bench's streams are left in /dev/shm; a new bench on the same prefix replaces them
    s = st.create(f"{prefix}.wfs", 4)
    s.close()
    st.unlink(st.StreamNames(prefix).all())


@pytest.mark.e2e
def test_hil_runs_po4ao_beside_the_loop_with_its_supervisor(tmp_path):
    """`po4ao hil`: two processes, PO4AO training in its learner process (the loop never waits for a round): the
    policy earns the hand-over and drives, the integrator fallback drove the warm-up, and the timing is reported."""
    from po4ao.cli import main

    out = tmp_path / "hil"
    code = main(["hil", "--preset", "tiny", "--quiet", "--controller", "po4ao", "--frames", "1700", "--out", str(out),
                 "--set", "po4ao.warmup_episodes=3", "--set", "po4ao.handover_dynamics_iterations=20",
                 "--set", "po4ao.handover_policy_iterations=10", "--timeout", "600"])
    assert code == 0
    r = json.loads((out / "hil.json").read_text())
    p = r["control"]["po4ao"]
    assert p["frames_by_policy"] > 0 and p["frames_by_integrator"] >= 600, p
    assert p["supervisor"]["accepted"] and r["control"]["frames_answered"] + r["control"]["frames_skipped"] >= 1300
    assert r["latency_ms"]["median"] > 0 and r["missed_frames"] >= 0 and r["clock"] == "lock-step"
    assert (out / "control" / "checkpoint" / "weights.pt").exists()


def test_bad_streams_and_models_are_one_line(tmp_path, capsys):
    from po4ao.cli import main

    assert main(["control", "--preset", "tiny", "--streams", "../x", "--model", str(tmp_path / "m.fits")]) == 2
    assert main(["control", "--preset", "tiny", "--streams", "ok", "--model", str(tmp_path / "m.fits")]) == 2
    with pytest.raises(StreamError, match="not found"):
        st.attach(f"{_prefix()}.wfs")
    prefix = _prefix()
    wfs = st.create(f"{prefix}.wfs", 5)
    try:
        with pytest.raises(StreamError, match=r"\.wfs: holds shape \(5,\)"):
            st.attach(f"{prefix}.wfs", 7)
        with pytest.raises(StreamError, match="already written by a running process"):
            st.create(f"{prefix}.wfs", 5)
    finally:
        wfs.close()
        st.unlink((f"{prefix}.wfs",))
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "--streams" in err[0] and "no such file" in err[1]


def test_a_waiting_controller_sleeps_in_the_kernel(tiny_env):
    """No spinning: a controller waiting for a frame that does not come uses almost no CPU, then reports the silent
    bench (whose process is alive: here, this one) after its timeout."""
    from po4ao.rtc import BenchLost

    model, prefix = tiny_env.loop.model, _prefix()
    names = st.StreamNames(prefix)
    own = [st.create(names.wfs, model.n_signals), st.create(names.applied, model.n_actuators),
           st.create(names.state, len(st.STATE_FIELDS), np.float64)]
    try:
        loop = SharedMemoryLoop(model, prefix, timeout_s=0.8)
        t0, c0 = time.monotonic(), time.process_time()
        with pytest.raises(BenchLost, match=r"no frame for 0.8 s \(bench status: starting\)"):
            loop.reset()
        assert time.monotonic() - t0 >= 0.75 and time.process_time() - c0 < 0.1
        loop.close()
    finally:
        for s in own:
            s.close()
        st.unlink(names.all())


@pytest.mark.e2e
def test_a_new_controller_is_taken_on_after_a_lost_one(tmp_path):
    """The bench holds after its controller is killed, then takes on the next one that attaches, at a frame
    boundary, and the loop closes again."""
    frames, prefix = 400, _prefix()
    proc, out = _serve(tmp_path, prefix, frames, rate_hz=50)
    first = _control_until(tmp_path, prefix, out, 20)
    first.send_signal(signal.SIGKILL)
    first.wait()
    _until_frame(prefix, 40, timeout=60)
    second = _control_until(tmp_path, prefix, out, 0, name="ctl2")
    code, text = _finish(proc, timeout=180)
    second.communicate(timeout=60)
    assert code == 0 and second.returncode == 0, text
    report = json.loads((out / "bench_report.json").read_text())
    events = [e["event"] for e in report["events"]]
    assert events[0].startswith("controller lost") and events[1].startswith("controller re-attached"), events
    back = report["events"][1]["frame"]
    b = np.load(out / "bench_telemetry.npz")
    assert np.all(b["missed"][report["controller_lost_at"]:back]) and b["missed"][back + 5:frames].mean() < 0.05
    assert b["answered"][-1] == frames - 1  # the new controller answered to the end
    st.unlink((f"{prefix}.dm",))


def test_a_killed_writers_leftover_stream_is_not_taken_for_a_live_one():
    """A stream left in /dev/shm by a killed process (a bench's `wfs`, a controller's `dm`) is not attached to as if
    its writer were there: the reader waits for a live one, then says what it found."""
    name = f"{_prefix()}.dm"
    code = (f"import numpy as np, time; from po4ao.rtc import streams as st; s = st.create({name!r}, 3); "
            "s.write(np.ones(3), frame_id=500); print('up', flush=True); time.sleep(60)")
    writer = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, env=ENV, text=True)
    try:
        assert writer.stdout.readline().strip() == "up"
        live = st.attach(name, 3)
        live.close()
        writer.send_signal(signal.SIGKILL)
        writer.wait()
        with pytest.raises(StreamError, match="left by a process that exited"):
            st.attach(name, 3, timeout=0.3)
        st.create(name, 3).close()  # and a new writer replaces it
    finally:
        writer.kill()
        st.unlink((name,))
