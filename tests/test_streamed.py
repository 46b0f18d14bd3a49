"""PO4AO streamed (``po4ao control --numpy-frame``): the frame in numpy under the supervisor, with no torch in the
controller's process; the learner in its own, fed by the telemetry ring, writing each episode once and publishing
numpy steps that the loop takes at frame boundaries; a killed learner leaves the loop on its last version."""

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pyshmem")

pytestmark = pytest.mark.e2e

SHORT = ["--set", "po4ao.episode_frames=200", "--set", "po4ao.warmup_episodes=2", "--set",
         "supervisor.reference_frames=100", "--set", "po4ao.handover_dynamics_iterations=40", "--set",
         "po4ao.handover_policy_iterations=20", "--set", "runtime.learner_nice=0"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
       "PYTHONUNBUFFERED": "1"}


def test_the_streamed_loop_learns_beside_a_torch_free_frame(tmp_path):
    from po4ao.cli import main

    out = tmp_path / "hil"
    assert main(["hil", "--preset", "tiny", "--quiet", "--controller", "po4ao", "--numpy-frame", "--frames", "4000",
                 "--out", str(out), "--timeout", "600", *SHORT, "--set", "runtime.learner_cpus=[0]"]) == 0
    r = json.loads((out / "hil.json").read_text())
    assert r["torch_in_controller"] is False
    learner = r["learner"]
    rep = learner["report"]
    assert learner["exit_code"] == 0 and rep["frames_lost"] == 0 and rep["episodes_trained"] >= 2, rep
    assert rep["cpus"] == [0], rep["cpus"]  # runtime.learner_cpus: on the cores the loop leaves it
    data = sorted((out / "control" / "learner" / "data").glob("episode-*.npz"))
    assert len(data) == rep["episodes_kept"] >= rep["episodes_trained"]  # one file an episode, each written once
    ep = np.load(data[0])
    assert ep["obs"].shape[0] == 201 and ep["act"].shape[0] == 200
    # versions were published, taken at frame boundaries and offered; the policy drove some frames
    assert rep["published"] and learner["received"], learner
    sup = r["control"]["supervisor"]
    assert sup["offers"] and sup["frames_by_policy"] > 0, sup
    assert all(lag > 0 for lag in learner["offer_lag_frames"])
    assert r["control"]["frames_answered"] + r["control"]["frames_skipped"] >= 3900


def _learner_pid(prefix: str, timeout: float = 120) -> int:
    """The pid of the learner on ``prefix``'s streams (found in /proc by its command line)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for proc in Path("/proc").iterdir():
            try:
                args = (proc / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if b"learn" in args and prefix.encode() in args:
                return int(proc.name)
        time.sleep(0.1)
    raise AssertionError("no learner process")


def _published(where):
    """Whether the learner's record (written after each round, once its version is out) lists a version: killed
    after it, the learner leaves that record (killed between the version and the record, it would leave none)."""
    for report in where.glob(".ctl.tmp-*/learner/learner_report.json"):
        try:
            if json.loads(report.read_text()).get("published"):
                return True
        except (OSError, ValueError):  # (written atomically; a read as it is replaced may fail: look again)
            pass
    return False


def test_a_killed_learner_leaves_the_loop_on_its_last_version(tmp_path):
    prefix = f"po4ao-test-{uuid.uuid4().hex[:10]}"
    bench = subprocess.Popen([sys.executable, "-m", "po4ao", "serve-bench", "--preset", "tiny", "--quiet", "--streams",
                              prefix, "--frames", "3500", "--out", str(tmp_path / "bench"), "--connect-timeout", "120",
                              *SHORT], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=ENV, text=True)
    deadline = time.monotonic() + 300
    while not (tmp_path / "bench" / "bench.json").exists():
        assert bench.poll() is None and time.monotonic() < deadline, bench.stdout.read()
        time.sleep(0.05)
    ctl = subprocess.Popen([sys.executable, "-m", "po4ao", "control", "--preset", "tiny", "--quiet", "--streams", prefix,
                            "--model", str(tmp_path / "bench" / "loop_model.fits"), "--controller", "po4ao",
                            "--numpy-frame", "--out", str(tmp_path / "ctl"), *SHORT],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=ENV, text=True)
    try:
        pid = _learner_pid(prefix)
        deadline = time.monotonic() + 300
        while not _published(tmp_path):  # its first version is out, and its record says so
            assert ctl.poll() is None and time.monotonic() < deadline, ctl.stdout.read()
            time.sleep(0.05)
        os.kill(pid, signal.SIGKILL)
        text, _ = ctl.communicate(timeout=300)
        assert ctl.returncode == 0, text
        assert bench.wait(timeout=60) == 0
    finally:
        for p in (ctl, bench):
            if p.poll() is None:
                p.kill()
    r = json.loads((tmp_path / "ctl" / "control_report.json").read_text())
    learner = r["learner"]
    assert learner["exit_code"] == -signal.SIGKILL and not learner["alive_at_end"]
    assert learner["report"]["ended"] == "running" and learner["report"]["published"]  # its record up to its last round
    assert learner["received"] and r["frames_answered"] + r["frames_skipped"] >= 3400
    sup = r["supervisor"]
    assert sup["offers"] and sup["frames"] >= 3400  # the loop went on to the end, on the version it had
