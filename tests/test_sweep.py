"""Sweeps on worker processes and on Ray: every task runs once, a lost worker costs its own task only,
the experiment grid runs on a local Ray instance with two workers and a re-run skips what is done."""

import json
import operator
import os

import pytest
from conftest import QUICK

from po4ao.cli import main
from po4ao.experiments.sweep import Engine, EngineError, run_tasks


def _lost(task, exc):
    return ("lost", task[0], type(exc).__name__)


@pytest.mark.parametrize("kind", ["processes", "ray"])
@pytest.mark.e2e
def test_run_tasks_runs_each_task_once(kind):
    pytest.importorskip("ray") if kind == "ray" else None
    tasks = [(-n,) for n in range(5)]
    got = sorted(run_tasks(Engine(kind, workers=2, env={"OMP_NUM_THREADS": "1"}), abs, tasks, _lost))
    assert got == [0, 1, 2, 3, 4]


@pytest.mark.parametrize("kind", ["processes", "ray"])
@pytest.mark.e2e
def test_a_lost_worker_is_a_result_not_a_crash(kind):
    pytest.importorskip("ray") if kind == "ray" else None
    # os._exit kills the worker process itself
    tasks = [(abs, -2), (os._exit, 1), (abs, 5)]
    got = list(run_tasks(Engine(kind, workers=1 if kind == "processes" else 2), operator.call, tasks, _lost))
    assert len(got) == 3
    lost = [r for r in got if isinstance(r, tuple)]
    assert lost and all(r[0] == "lost" for r in lost) and os._exit in [r[1] for r in lost]
    if kind == "ray":  # Ray loses the killed worker's task only
        assert sorted(r for r in got if not isinstance(r, tuple)) == [2, 5]


def test_stopping_a_sweep_stops_its_workers():
    """A sweep that is interrupted (Ctrl-C, SIGTERM, or its consumer stops) terminates the running workers at
    once, instead of waiting for their tasks: here a task of 120 s, stopped after the first result."""
    import time

    sweep = run_tasks(Engine("processes", workers=2), time.sleep, [(0.0,), (120.0,)], _lost)
    assert next(sweep) is None  # the short task
    t0 = time.monotonic()
    sweep.close()
    assert time.monotonic() - t0 < 30


def test_engine_refuses_bad_settings():
    with pytest.raises(EngineError, match="--engine"):
        Engine("slurm")
    with pytest.raises(EngineError, match="--address"):
        Engine("processes", address="auto")
    with pytest.raises(EngineError, match="--workers"):
        Engine("processes", workers=0)


@pytest.mark.e2e
def test_ray_sweep_two_seeds_two_workers_on_tiny(tmp_path, capsys):
    pytest.importorskip("ray")
    out = tmp_path / "sweep"
    argv = ["experiment", "robustness", "--preset", "tiny", "--seeds", "0", "1", *QUICK,
            "--conditions", "mag5", "--engine", "ray", "--workers", "2", "--out", str(out), "--quiet"]
    assert main(argv) == 0
    res = json.loads((out / "results.json").read_text())
    assert sorted(r["seed"] for r in res["runs"]) == [0, 1]
    assert all(r["aborted"] is None and r["reward_ratio"] > 0 for r in res["runs"])
    agg = res["conditions"]["mag5"]
    assert agg["runs"] == 2 and agg["reward_ratio"]["min"] <= agg["reward_ratio"]["mean"] <= agg["reward_ratio"]["max"]
    for seed in (0, 1):  # each task ran with its share of the cores: one torch thread on two workers
        assert "training: 1" in (out / f"mag5__seed{seed}" / "config.yaml").read_text() or os.cpu_count() > 2
    stamps = {s: (out / f"mag5__seed{s}" / "summary.json").stat().st_mtime_ns for s in (0, 1)}
    assert main(argv) == 0  # both done: nothing re-run
    assert {s: (out / f"mag5__seed{s}" / "summary.json").stat().st_mtime_ns for s in (0, 1)} == stamps
