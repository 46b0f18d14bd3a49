"""A crash never loses or corrupts training: kills at random moments and inside the checkpoint swap resume
with a record that lines up episode for episode with the integrator baseline; no debris, umask permissions."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from po4ao.cli import main
from po4ao.control.po4ao import files as ckpt
from po4ao.infra.io import remove_stale, staged_dir

FAST = ["--preset", "tiny", "--set", "po4ao.episode_frames=40", "--set", "po4ao.warmup_episodes=2",
        "--set", "eval.gain_candidates=[0.5]", "--set", "eval.gain_search_frames=30",
        "--set", "po4ao.handover_dynamics_iterations=10", "--set", "po4ao.handover_policy_iterations=5",
        "--set", "threads.training=1", "--quiet", "--no-eval", "--seed", "4"]
PAIRED = ("reward", "rms_nm", "strehl")


def _po4ao(*args, env_extra=None, **kw):
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", **(env_extra or {}))
    return subprocess.Popen([sys.executable, "-m", "po4ao", *args], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def _meta(run):
    return json.loads((run / "checkpoint" / "meta.json").read_text())


def _assert_aligned(meta):
    log, done = meta["log"], meta["episodes_done"]
    for key in PAIRED:
        assert len(log[f"po4ao_{key}"]) == len(log[f"integrator_{key}"]) == done, key
    for key in ("fallback_frames", "trips", "dynamics_loss", "policy_version"):
        assert len(log[key]) == done, key


def _debris(run):
    return sorted(p.name for p in run.rglob(".*"))


@pytest.mark.e2e
def test_crash_inside_the_checkpoint_swap_recovers_the_newest_and_resumes_aligned(tmp_path):
    """Killed (as by a power cut) between the two renames of the third checkpoint: only hidden folders
    hold checkpoints. Resume finds the newest; nothing of the three finished episodes is lost."""
    whole = tmp_path / "whole"
    assert main(["train", *FAST, "--frames", "120", "--out", str(whole)]) == 0
    run = tmp_path / "crashed"
    proc = _po4ao("train", *FAST, "--frames", "240", "--out", str(run), env_extra={"PO4AO_FAULT": "checkpoint-swap:3"})
    proc.communicate(timeout=300)
    assert proc.returncode == 137
    assert not (run / "checkpoint").exists() and (run / ".checkpoint.old").is_dir()

    recovered = ckpt.load_checkpoint(run)[1]  # recovers in place
    assert (run / "checkpoint").is_dir()
    assert recovered["episodes_done"] == 3
    reference = _meta(whole)
    for key in PAIRED:  # the same episodes as an uninterrupted run: same seed, same numbers
        assert recovered["log"][f"po4ao_{key}"] == reference["log"][f"po4ao_{key}"]
        assert recovered["log"][f"integrator_{key}"] == reference["log"][f"integrator_{key}"]

    assert main(["train", "--resume", str(run), "--frames", "80", "--quiet", "--no-eval"]) == 0
    meta = _meta(run)
    assert meta["episodes_done"] == 5 and meta["segments"] == 2
    _assert_aligned(meta)
    assert _debris(run) == []


@pytest.mark.parametrize("trial", [0, 1])
@pytest.mark.e2e
def test_sigkill_at_a_random_moment_resumes_aligned(tmp_path, trial):
    """SIGKILL (no clean-up runs) at a random moment of a training; resume (or restart, if no checkpoint
    was finished) must work, the record must line up, and no temporary folder may be left."""
    rng = np.random.default_rng(100 + trial)
    run = tmp_path / "run"
    proc = _po4ao("train", *FAST, "--frames", "400", "--out", str(run))
    time.sleep(float(rng.uniform(4.0, 12.0)))
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    if proc.returncode == 0:  # finished before the kill: still a valid record
        _assert_aligned(_meta(run))
        return
    try:
        before = ckpt.load_checkpoint(run)[1]["episodes_done"]
    except ckpt.CheckpointError:
        before = None
    if before is None:  # killed before the first checkpoint: a fresh start into the same folder works
        args = ["train", *FAST, "--frames", "80", "--out", str(run)]
    else:
        args = ["train", "--resume", str(run), "--frames", "80", "--quiet", "--no-eval"]
    assert main(args) == 0
    meta = _meta(run)
    assert meta["episodes_done"] == (before or 0) + 2
    _assert_aligned(meta)
    assert _debris(run) == []


def test_fault_hook_inside_swap_keeps_a_checkpoint(tmp_path):
    path = tmp_path / "checkpoint"
    ckpt.save_checkpoint(path, {"w": torch.zeros(2)}, {"n": 1})

    def crash(point):
        raise KeyboardInterrupt(point)

    ckpt.FAULT_HOOK = crash
    try:
        with pytest.raises(KeyboardInterrupt):
            ckpt.save_checkpoint(path, {"w": torch.ones(2)}, {"n": 2})
    finally:
        ckpt.FAULT_HOOK = None
    # an exception (not a kill) cleans its own temporary folder: the previous checkpoint is recovered
    _, meta, _ = ckpt.load_checkpoint(path)
    assert meta["n"] == 1
    ckpt.save_checkpoint(path, {"w": torch.ones(2)}, {"n": 3})
    assert ckpt.load_checkpoint(path)[1]["n"] == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint"]


def _dead_pid():
    p = subprocess.Popen(["true"])
    p.wait()
    return p.pid


def test_debris_of_a_killed_process_is_removed_and_outputs_follow_the_umask(tmp_path):
    target = tmp_path / "run"
    dead = _dead_pid()
    stale = tmp_path / f".run.tmp-{dead}-abc_1234"
    stale.mkdir()
    (stale / "half.npz").write_bytes(b"x")
    other = tmp_path / f".summary.json.tmp-{dead}-zz9_abcd"  # another target's, same dead writer
    other.write_text("half")
    live = tmp_path / f".run.tmp-{os.getpid()}-xyz_5678"  # ours, alive: kept
    live.mkdir()
    mine = tmp_path / ".run.tmp-notours"  # not our pattern: never touched
    mine.write_text("user file")
    old = os.umask(0o022)
    try:
        with staged_dir(target) as tmp:
            (tmp / "summary.json").write_text("{}")
            from po4ao.infra.io import atomic_write_text

            atomic_write_text(tmp / "config.yaml", "a: 1\n")
    finally:
        os.umask(old)
    assert not stale.exists() and not other.exists() and live.exists() and mine.exists()
    assert oct(target.stat().st_mode & 0o777) == oct(0o755)
    assert oct((target / "config.yaml").stat().st_mode & 0o777) == oct(0o644)
    live.rmdir()
    mine.unlink()
    assert remove_stale(target) == []


@pytest.mark.e2e
def test_sigterm_leaves_nothing_behind(tmp_path):
    target = tmp_path / "run"
    proc = _po4ao("run", "--preset", "tiny", "--frames", "200000", "--out", str(target), "--quiet")
    deadline = time.time() + 120
    while not any(p.name.startswith(".run.tmp-") for p in tmp_path.iterdir()):
        assert time.time() < deadline and proc.poll() is None, proc.communicate()
        time.sleep(0.2)
    time.sleep(1.0)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143 and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []
