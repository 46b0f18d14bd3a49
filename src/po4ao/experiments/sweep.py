"""Where the tasks of a sweep run: worker processes on this machine, or Ray.

A *task* is a picklable module-level function and its arguments; :func:`run_tasks` yields each result as
it finishes, in completion order. The function must not raise (a grid point records its own error); if a
task dies anyway (a worker killed, a Ray node lost), ``on_error`` turns the exception into its result, and
the results already finished are kept. On Ray a lost worker loses its own task only; a process pool whose
worker is killed is broken, so every task not yet finished there is lost (a re-run does them).

- ``processes``: a pool of ``workers`` spawned processes (no ``fork``: a child forked from a process whose
  torch/OpenMP pools have run can hang on a lock it inherited).
- ``ray``: one Ray task per point, each reserving ``cpus_per_task`` CPUs, in a fresh worker process
  (``max_calls=1``: no state carried from one point to the next). With no ``address`` an embedded local
  instance is started with ``workers * cpus_per_task`` CPUs and shut down after; with one, the sweep joins
  that cluster (``"auto"``, or ``host:port``) and the cluster's size sets the parallelism. Either way the
  workers get ``env`` (the BLAS/OpenMP thread counts) in their environment before they import numpy.

Ray is the ``ray`` extra (``pip install 'po4ao[ray]'``); nothing else here needs it.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from typing import Any

from po4ao.errors import UserError

ENGINES = ("processes", "ray")
MAX_WORKERS = 1024
"""The most tasks at once on this machine (``--workers``; the command line allows fewer)."""
CONNECT_TIMEOUT_S = 10.0
"""How long ``--address`` has to answer a TCP connect before the sweep gives up (Ray itself retries for minutes)."""


class EngineError(UserError, ValueError):
    """A sweep engine cannot start (unknown kind, Ray missing, no cluster at the address)."""


@dataclass(frozen=True)
class Engine:
    kind: str = "processes"
    workers: int = 1
    """Tasks at once on this machine (``processes``, or an embedded Ray instance)."""
    address: str | None = None
    """Ray cluster to join (``ray`` only); None starts an embedded local instance."""
    cpus_per_task: int = 1
    """CPUs each task reserves (Ray's scheduler); the task's own thread pools should not exceed it."""
    env: dict[str, str] = field(default_factory=dict)
    """Environment of every worker (set before it imports numpy)."""

    def __post_init__(self) -> None:
        if self.kind not in ENGINES:
            raise EngineError(f"--engine: must be one of {', '.join(ENGINES)}, got {self.kind!r:.40}")
        if self.address is not None and self.kind != "ray":
            raise EngineError("--address: joins a Ray cluster; it needs --engine ray")
        if not 1 <= self.workers <= MAX_WORKERS:
            raise EngineError(f"--workers: must be in [1, {MAX_WORKERS}], got {self.workers}")
        if not 1 <= self.cpus_per_task <= 1024:
            raise EngineError(f"cpus per task: must be in [1, 1024], got {self.cpus_per_task}")
        if self.kind == "ray":
            _ray()  # missing Ray, or a cluster that does not answer, is said before any work
            if self.address is not None:
                probe_address(self.address)

    def describe(self) -> str:
        if self.kind == "processes":
            return f"{self.workers} worker process(es)"
        where = f"the Ray cluster at {self.address}" if self.address else f"a local Ray instance ({self.workers} workers)"
        return f"{where}, {self.cpus_per_task} CPU(s) per task"


Task = tuple[Any, ...]


def run_tasks(engine: Engine, fn: Callable[..., Any], tasks: Sequence[Task],
              on_error: Callable[[Task, BaseException], Any]) -> Iterator[Any]:
    """``fn(*task)`` for every task on ``engine``; yields the results as they finish."""
    if not tasks:
        return
    if engine.kind == "ray":
        yield from _run_ray(engine, fn, tasks, on_error)
        return
    os.environ.update(engine.env)  # spawned workers inherit it before they import numpy
    context = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=engine.workers, mp_context=context)
    try:
        futures = {pool.submit(fn, *t): t for t in tasks}
        for fut in as_completed(futures):
            try:
                yield fut.result()
            except Exception as exc:  # noqa: BLE001 - a lost worker loses its task, not the sweep
                yield on_error(futures[fut], exc)
    except BaseException:
        # Ctrl-C, SIGTERM (po4ao.cli turns it into an exception) or a consumer that stops: the workers stop too.
        # Leaving the pool's ``with`` block would wait for every running task to finish, for hours.
        _stop_workers(pool)
        raise
    pool.shutdown(wait=True)


def _stop_workers(pool: ProcessPoolExecutor) -> None:
    """Cancel what has not started and terminate the worker processes of ``pool`` at once."""
    processes = list((getattr(pool, "_processes", None) or {}).values())  # no public way to terminate them
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in processes:
        if proc.is_alive():
            proc.terminate()
    for proc in processes:
        proc.join(timeout=10)


def _call(fn: Callable[..., Any], *args: Any) -> Any:
    """What a Ray worker runs: ``fn`` travels as an argument, so any picklable callable will do."""
    return fn(*args)


def probe_address(address: str, timeout: float = CONNECT_TIMEOUT_S) -> None:
    """Refuse, in one line naming ``--address``, a Ray address that is malformed, that Ray cannot resolve (``auto``
    with no cluster running) or whose host:port does not answer a TCP connect within ``timeout`` seconds."""
    import socket

    def host_port(text: str) -> tuple[str, int]:
        host, sep, port = text.rpartition(":")
        host = host.strip("[]")  # [::1]:6379
        if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise EngineError(f"--address {address!r:.60}: expected 'auto' or host:port")
        return host, int(port)

    if not isinstance(address, str) or len(address) > 300:
        raise EngineError(f"--address {address!r:.60}: expected 'auto' or host:port")
    target = address.removeprefix("ray://")
    if target != "auto":
        host_port(target)
    try:  # the host:port ray.init will join ('auto': RAY_ADDRESS, else the cluster `ray start` recorded here)
        from ray._private.services import canonicalize_bootstrap_address
    except ImportError:  # another Ray layout: only host:port is probed
        if target == "auto":
            return
    else:
        try:
            target = canonicalize_bootstrap_address(target) or target
        except (OSError, ValueError) as exc:  # OSError: ConnectionError (no cluster), a host that does not resolve
            raise EngineError(f"--address {address}: {str(exc).splitlines()[0]:.200}") from None
    host, port = host_port(target)
    try:
        socket.create_connection((host, port), timeout=timeout).close()
    except OSError as exc:
        why = f"no answer within {timeout:g} s" if isinstance(exc, TimeoutError) else (exc.strerror or str(exc))
        tried = "" if address.removeprefix("ray://") == f"{host}:{port}" else f", tried {host}:{port}"
        raise EngineError(f"--address {address}: no Ray cluster answers there ({why}{tried})") from None


def _ray() -> Any:
    try:
        import ray
    except ImportError as exc:
        raise EngineError("--engine ray: Ray is not installed; install the extra: pip install 'po4ao[ray]'") from exc
    return ray


def _run_ray(engine: Engine, fn: Callable[..., Any], tasks: Sequence[Task],
             on_error: Callable[[Task, BaseException], Any]) -> Iterator[Any]:
    ray = _ray()
    started = False
    if not ray.is_initialized():
        runtime_env = {"env_vars": dict(engine.env)}
        try:
            if engine.address:
                ray.init(address=engine.address, runtime_env=runtime_env, log_to_driver=False,
                         logging_level=logging.ERROR)  # a failure is said in one line below
            else:
                # Ray nices its workers (15) by default; here they are the work, and at that niceness any other
                # process on the machine starves them (seen: 4 % of a core each beside two busy processes)
                os.environ.setdefault("RAY_worker_niceness", "0")
                ray.init(num_cpus=engine.workers * engine.cpus_per_task, include_dashboard=False,
                         runtime_env=runtime_env, log_to_driver=False)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            where = f"the Ray cluster at {engine.address!r}" if engine.address else "a local Ray instance"
            raise EngineError(f"--engine ray: cannot start or join {where}: {str(exc).splitlines()[0]:.200}") from exc
        started = True
    try:
        remote = ray.remote(num_cpus=engine.cpus_per_task, max_calls=1, max_retries=0)(_call)
        pending = {remote.remote(fn, *t): t for t in tasks}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            ref = done[0]
            task = pending.pop(ref)
            try:
                yield ray.get(ref)
            except Exception as exc:  # noqa: BLE001 - a lost worker or node loses its task, not the sweep
                yield on_error(task, exc)
    finally:
        if started:
            ray.shutdown()
