"""The telemetry ring (``po4ao.rtc.ring``) and the learner's episode cutter: rows arrive in order, a reader too slow
loses the oldest and counts them, the writer never waits; a gap drops the episode it falls in."""

import os
import subprocess
import sys
import uuid

import numpy as np
import pytest

from po4ao.rtc.learner import EpisodeCutter
from po4ao.rtc.ring import RingError, TelemetryReader, TelemetryWriter


@pytest.fixture
def prefix():
    return f"po4ao-ring-{uuid.uuid4().hex[:8]}"


def _rows(first, n, width=5):
    return np.arange(first, first + n, dtype=np.float32)[:, None] * np.ones(width, np.float32)


def test_rows_arrive_in_order_and_a_slow_reader_counts_what_it_lost(prefix):
    w = TelemetryWriter(prefix, 5, capacity=64)
    try:
        r = TelemetryReader(prefix)
        for row in _rows(0, 40):
            w.write(row)
        first, rows = r.read()
        assert first == 0 and np.array_equal(rows, _rows(0, 40)) and r.lost == 0
        for row in _rows(40, 200):  # 200 rows into a ring of 64 while the reader is away: it keeps the newest 64
            w.write(row)
        first, rows = r.read()
        assert first == 240 - 64 and np.array_equal(rows, _rows(176, 64)) and r.lost == 136
        assert r.read()[1].shape == (0, 5) and r.writer_alive()
        r.close()
    finally:
        w.close()
    with pytest.raises(RingError, match="not found"):
        TelemetryReader(prefix)


def test_a_reader_in_another_process_does_not_remove_the_ring_when_it_ends(prefix):
    w = TelemetryWriter(prefix, 3, capacity=8)
    try:
        w.write(np.ones(3, np.float32))
        code = ("import sys; from po4ao.rtc.ring import TelemetryReader; "
                f"r = TelemetryReader({prefix!r}); print(r.read()[1].sum()); r.close()")
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
        assert out.stdout.strip() == "3.0", out.stderr
        w.write(np.ones(3, np.float32))  # the block is still there for the writer, and for a new reader
        assert TelemetryReader(prefix).read()[1].shape == (2, 3)
        assert os.path.exists(f"/dev/shm/{w.name}") or sys.platform != "linux"
    finally:
        w.close()


def test_episodes_are_cut_at_multiples_of_their_length_and_a_gap_drops_one():
    c = EpisodeCutter(10)
    done = c.feed(0, _rows(0, 25))
    assert [k for k, _ in done] == [0, 1]
    assert np.array_equal(done[1][1], _rows(10, 11))  # frames 10..20: the episode's ten and the next one's first
    done = c.feed(32, _rows(32, 25))  # frames 25..31 lost: episode 2 (20..30) is dropped, 3 (30..40) too
    assert c.dropped == [2] and [k for k, _ in done] == [4]
    assert np.array_equal(done[0][1], _rows(40, 11))


def test_realtime_scheduling_is_asked_for_and_given_back():
    """``--realtime``: pinned and SCHED_FIFO where the host allows it (else said, nothing changed); a process it
    starts goes back to the ordinary scheduler (run in a child: this test process keeps its own)."""
    code = ("import os; from po4ao.infra.threads import ordinary, realtime; print(realtime(0, 10)); ordinary(); "
            "print(os.sched_getscheduler(0), sorted(os.sched_getaffinity(0)) == list(range(os.cpu_count())))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.splitlines()
    assert out[0].startswith(("pinned to CPU 0", "not pinned")) and "SCHED_FIFO" in out[0], out
    assert out[1] == f"{os.SCHED_OTHER} True", out


def test_a_process_a_realtime_one_starts_starts_ordinary():
    """A learner the real-time controller spawns must not share its FIFO priority while it starts (it would hold
    the loop's CPU through its imports): the child's policy is read before it could change it itself."""
    code = ("import os, subprocess, sys; from po4ao.infra.threads import realtime; said = realtime(None, 10); "
            "child = subprocess.run([sys.executable, '-c', 'import os; print(os.sched_getscheduler(0))'], "
            "capture_output=True, text=True, check=True).stdout.strip(); "
            "print(said); print(os.sched_getscheduler(0) & ~getattr(os, 'SCHED_RESET_ON_FORK', 0), child)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.splitlines()
    if "SCHED_FIFO refused" in out[0]:
        pytest.skip(f"this host refuses SCHED_FIFO: {out[0]}")
    assert out[1] == f"{os.SCHED_FIFO} {os.SCHED_OTHER}", out


def test_cpu_without_realtime_is_one_line(capsys):
    from po4ao.cli import main

    assert main(["serve-bench", "--preset", "tiny", "--cpu", "0", "--frames", "10"]) == 2
    assert "--cpu: only with --realtime" in capsys.readouterr().err


@pytest.mark.parametrize("argv, needle", [(["--realtime-cpus", "0"], "--realtime-cpus: two CPU numbers"),
                                          (["--realtime-cpus", "0,4096"], "--realtime-cpus: two CPU numbers"),
                                          (["--set", "runtime.learner_cpus=[1,1]"], "runtime.learner_cpus: must be")])
def test_the_cores_of_the_loop_and_of_its_learner_are_checked_by_name(capsys, argv, needle):
    """``hil --realtime-cpus BENCH,CONTROLLER`` and ``runtime.learner_cpus``: a wrong one is one line naming it,
    before anything starts."""
    from po4ao.cli import main

    assert main(["hil", "--preset", "tiny", "--realtime", "--frames", "10", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err


def test_a_learner_behind_the_loop_trains_one_round_on_every_episode_that_came(prefix, tiny_cfg, tiny_env, tmp_path):
    """Four episodes are in the ring before the learner's first look (a round takes seconds on a CPU, an episode
    half a second at 1 kHz): it keeps each (one file each), then trains one round on them all, the hand-over round,
    and not one round an episode, which would fall ever further behind the loop."""
    import threading
    import time
    from dataclasses import replace

    from po4ao.control.controllers import IntegratorController
    from po4ao.rtc.learner import run_learner
    from po4ao.rtc.streamed import row_width

    T, episodes = 30, 4
    cfg = replace(tiny_cfg, po4ao=replace(tiny_cfg.po4ao, episode_frames=T, warmup_episodes=2,
                                          dynamics_iterations=3, policy_iterations=2,
                                          handover_dynamics_iterations=3, handover_policy_iterations=2,
                                          capacity_episodes=3))
    loop, model = tiny_env.loop, tiny_env.model
    ctl = IntegratorController(model, 0.5, command=loop.command)
    s = loop.reset(seed=1)
    ctl.reset(loop.command)
    w = TelemetryWriter(f"{prefix}.learner", row_width(model))
    try:
        for _ in range(episodes * T + 1):
            before = ctl.command
            obs = model.observe(s)
            s = loop.step(ctl.step(s))
            w.write(np.concatenate([obs, ctl.command - model.leak * before, [-1.0, 0.0]]).astype(np.float32))
        stop = threading.Event()
        out = tmp_path / "learner"
        result: dict = {}
        thread = threading.Thread(target=lambda: result.update(
            run_learner(prefix, model, cfg, 0.5, 0, out, log=lambda _: None, stop=stop)))
        thread.start()
        deadline = time.monotonic() + 120
        while not (out / "learner_report.json").exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        stop.set()
        thread.join(timeout=120)
    finally:
        w.close()
    rounds = result["rounds"]
    assert result["episodes_trained"] == result["episodes_kept"] == episodes
    assert result["capacity_episodes"] == 3 and result["episodes_held"] == 3  # the newest 3 of the 4
    assert len(list((out / "data").glob("episode-*.npz"))) == episodes
    assert len(rounds) == 1 and rounds[0]["episodes"] == episodes and rounds[0]["episode"] == episodes - 1
    assert rounds[0]["handover"] is True


def test_the_learner_never_keeps_everything(tiny_cfg):
    """A learner fed by telemetry runs without end: where the config keeps every episode (0, a bench training's
    default), its data set holds the newest ``LEARNER_CAPACITY_EPISODES``; a bound given is kept."""
    from dataclasses import replace

    from po4ao.rtc.learner import LEARNER_CAPACITY_EPISODES, learner_capacity

    assert tiny_cfg.po4ao.capacity_episodes == 0
    assert learner_capacity(tiny_cfg.po4ao) == LEARNER_CAPACITY_EPISODES
    assert learner_capacity(replace(tiny_cfg.po4ao, capacity_episodes=7)) == 7
