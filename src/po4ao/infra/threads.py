"""Thread pools of one process: BLAS/OpenMP for the simulation, torch for training.

Call :func:`apply_threads` when a command starts and in every process the project starts (experiment
workers): on shared cores, oversubscribed BLAS threads made the same run 12x slower.
"""

from __future__ import annotations

import os

from po4ao.config import ThreadsConfig

_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def thread_environment(cfg: ThreadsConfig) -> dict[str, str]:
    """Variables that fix the BLAS/OpenMP pools of a process started with them (set before it imports numpy)."""
    return {name: str(cfg.simulation) for name in _ENV}


def apply_threads(cfg: ThreadsConfig, torch: bool = True) -> None:
    """Set this process's pools now: BLAS/OpenMP through threadpoolctl, torch through set_num_threads. ``torch``
    False: a process that must not load torch (a served bench, an RTC's numpy controller) sets BLAS only; should it
    import torch later anyway, it sets torch's pool when it does (:func:`torch_threads`)."""
    from threadpoolctl import threadpool_limits

    os.environ.update(thread_environment(cfg))  # for any child process
    threadpool_limits(limits=cfg.simulation)
    if torch:
        torch_threads(cfg)


def torch_threads(cfg: ThreadsConfig) -> None:
    """Set torch's intra-op pool (``training``; 0: one thread per core)."""
    import torch

    torch.set_num_threads(cfg.training if cfg.training else (os.cpu_count() or 1))


def cpus_per_task(cfg: ThreadsConfig) -> int:
    """CPUs a task with these pools should reserve from a scheduler: its largest pool (``training=0``, one
    thread per core, counts as one: on a shared machine the scheduler's share is what it gets)."""
    return max(1, cfg.simulation, cfg.training)


def realtime(cpu: int | None = None, priority: int = 50) -> str:
    """Run this process as an RTC's loop would: pinned to ``cpu`` (None: where it is) and under the real-time
    FIFO scheduler at ``priority`` (it then runs whenever it is ready, ahead of every ordinary process; it must
    block between frames, as the bench and the controller do). The processes and threads it starts afterwards
    start ordinary (``SCHED_RESET_ON_FORK``): a learner it spawns must not compete with its loop while it imports
    (measured: the first 1.5 s of a 1 kHz run missed 1400 frames when it did). Needs ``CAP_SYS_NICE`` (root, or a
    granted ``rtprio``); without it, or on a system without these calls, nothing changes. Returns what was done,
    for the report."""
    done = []
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {int(cpu)})
            done.append(f"pinned to CPU {cpu}")
        except (OSError, AttributeError, ValueError) as exc:
            done.append(f"not pinned ({exc})")
    try:
        policy = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
        os.sched_setscheduler(0, policy, os.sched_param(int(priority)))
        done.append(f"SCHED_FIFO priority {priority}")
    except (OSError, AttributeError) as exc:
        done.append(f"ordinary scheduling (SCHED_FIFO refused: {exc})")
    return ", ".join(done)


def ordinary() -> None:
    """Back to the ordinary scheduler on every CPU (a process a real-time one started inherits its policy)."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        os.sched_setaffinity(0, range(os.cpu_count() or 1))
    except (OSError, AttributeError):
        pass
