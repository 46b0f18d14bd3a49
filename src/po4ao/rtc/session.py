"""The three processes of a hardware-in-the-loop run, as functions: :func:`serve_bench` (the simulated bench behind
its streams), :func:`run_control` (a controller closing the loop through them) and :func:`run_hil` (both, started
as separate processes, and their timing in one report).

Files of a served bench's folder: ``loop_model.fits`` (its calibration: what the controller is given),
``bench.json`` (the streams' prefix and sizes; the streams come up right after it), and at the end ``bench_report.json`` (timing, missed
frames, events; the true residual for reports) and ``bench_telemetry.npz`` (per frame: signals, the applied
command, times). A controller's folder: ``control_report.json``, ``control_frames.npz`` (per frame it answered: the
bench frame and its compute time, ms) and, for PO4AO, its ``checkpoint``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from po4ao.errors import UserError
from po4ao.infra.io import atomic_write_text, save_npz
from po4ao.rtc.server import ServeSettings, serve, summarise
from po4ao.rtc.streams import StreamNames, check_prefix

CONTROLLERS = ("integrator", "po4ao")
BENCH_LOST = 3
"""``po4ao control``'s exit status when the bench was lost (its report is still written)."""


class SessionError(UserError, RuntimeError):
    """A hardware-in-the-loop run could not be carried out; the message says which side and why."""


def _json(path: Path, data: dict[str, Any]) -> None:
    atomic_write_text(path, json.dumps(data, indent=1, default=float) + "\n")


def serve_bench(cfg: Any, cache_dir: str | None, prefix: str, settings: ServeSettings, out: Path,
                log: Callable[[str], None] = print, progress: bool = False, telemetry: Path | None = None,
                emulated: bool = False, emulation_frames: int | None = None,
                scheduling: str = "ordinary scheduling") -> dict[str, Any]:
    """Serve ``cfg``'s simulated bench behind the streams ``prefix`` until its frames are run; write its folder
    ``out`` (see the module) and return its report. ``telemetry``: also write the run as an AOT file there (the
    ``aot`` extra): each frame's signals and the command the mirror got, the loop's matrices, the atmosphere.
    ``emulated``: serve the bench's linear emulation (:class:`~po4ao.sim.emulated.EmulatedLoop`, its turbulence
    recorded from the bench's screens for ``emulation_frames`` (default: the run's) and the run's seed, cached), fast
    enough for a 1 kHz clock."""
    from po4ao.sim import make_loop

    names = StreamNames(check_prefix(prefix))
    loop: Any = make_loop(cfg, cache_dir, progress=progress)
    if emulated:
        from po4ao.sim.emulated import make_emulated_loop

        loop = make_emulated_loop(loop, emulation_frames or settings.frames + 1, settings.seed, cache_dir,
                                  progress=progress)
    if telemetry is not None:
        from po4ao.run.recording import TelemetryRecorder

        loop = TelemetryRecorder(loop)
    out.mkdir(parents=True, exist_ok=True)
    loop.model.save(out / "loop_model.fits")
    _json(out / "bench.json", {"streams": prefix, "pid": os.getpid(), "preset": cfg.preset,
                               "model": "loop_model.fits", "n_signals": loop.model.n_signals,
                               "n_actuators": loop.model.n_actuators, "frames": settings.frames,
                               "rate_hz": settings.rate_hz, "seed": settings.seed,
                               "stream_names": list(names.all())})
    log(f"bench {cfg.preset} serving on streams {prefix}.* (pid {os.getpid()}); waiting for a controller")
    rec = serve(loop, names, settings, log)
    report = {"preset": cfg.preset, **summarise(rec, settings), "facts": loop.facts(),
              "frame_rate_hz_model": loop.model.frame_rate_hz, "scheduling": scheduling}
    # the run is over: each output from here on is written on its own, and one the machine refuses costs only
    # itself (the report names it under "not_written"; what was written stays)
    missing: dict[str, str] = {}

    def attempt(path: Path, write: Callable[[], object]) -> None:
        try:
            write()
        except (OSError, ValueError) as exc:
            missing[str(path)] = getattr(exc, "reason", "") or getattr(exc, "strerror", "") or str(exc)[:160]

    attempt(out / "bench_telemetry.npz", lambda: save_npz(out / "bench_telemetry.npz", rec.arrays()))
    if telemetry is not None:
        from po4ao.run.aot import write_aot

        # the controller is the other process's
        attempt(telemetry, lambda: write_aot(loop.telemetry(controller="served"), telemetry))
        if str(telemetry) not in missing:
            report["telemetry"] = str(telemetry)
    report["not_written"] = missing  # the report last: a failure to write it is named in what is returned
    attempt(out / "bench_report.json", lambda: _json(out / "bench_report.json", report))
    return report


def build_controller(name: str, model: Any, cfg: Any, gain: float, seed: int, command: np.ndarray,
                     checkpoint: Path | None, step: Path | None = None) -> Any:
    """The controller ``name`` on ``model``: the integrator at ``gain``; PO4AO training beside the loop (a learner
    process: the loop never waits for a round), or, with ``checkpoint``, its deployed policy under the supervisor;
    with ``step``, an exported step file under the supervisor its sidecar carries, in numpy alone (no torch)."""
    from po4ao.control.controllers import IntegratorController

    if name == "integrator":
        return IntegratorController(model, gain, command=command)
    if step is not None:
        from po4ao.rtc.supervised import load_supervised

        return load_supervised(step, model, command)
    from po4ao.control.po4ao.controller import PO4AOController

    if checkpoint is not None:
        return PO4AOController.load(checkpoint, model, command=command).deployed(command)
    return PO4AOController(model, gain, config=cfg.po4ao, runtime=replace(cfg.runtime, concurrent=True),
                           supervisor=cfg.supervisor, seed=seed, command=command)


def run_control(model_path: Path, prefix: str, name: str, cfg: Any, gain: float, seed: int, out: Path,
                checkpoint: Path | None = None, timeout_s: float = 5.0, connect_timeout_s: float = 60.0,
                max_frames: int | None = None, log: Callable[[str], None] = print,
                step: Path | None = None, numpy_frame: bool = False, cache_dir: str | None = None,
                scheduling: str = "ordinary scheduling") -> dict[str, Any]:
    """Close the loop served behind ``prefix`` with controller ``name`` until the bench finishes or is lost; write
    ``out/control_report.json``, ``out/control_frames.npz`` (and PO4AO's checkpoint) and return the report
    (``bench_lost`` says how it ended).
    ``numpy_frame``: PO4AO's frame in numpy here, its learner in a process of its own (:func:`start_streamed`)."""
    from po4ao.loop import LoopModel
    from po4ao.rtc.client import SharedMemoryLoop, control

    model = LoopModel.load(model_path)
    loop = SharedMemoryLoop(model, prefix, timeout_s=timeout_s, connect_timeout_s=connect_timeout_s)
    streamed = None
    try:
        if numpy_frame:
            streamed = start_streamed(model_path, model, prefix, cfg, gain, seed, loop.command, out, cache_dir)
            ctl = streamed.controller
        else:
            ctl = build_controller(name, model, cfg, gain, seed, loop.command, checkpoint, step)
        log(f"{name} attached to streams {prefix}.* (pid {os.getpid()})")
        try:
            rec = control(loop, ctl, max_frames=max_frames)
        finally:
            close = getattr(ctl, "close", None)
            if callable(close):
                close()  # a learner process: take the rounds in flight and stop it
        report: dict[str, Any] = {"controller": name, "gain": gain, "seed": seed, "streams": prefix,
                                  "step": None if step is None else str(step), "scheduling": scheduling,
                                  "torch_imported": "torch" in sys.modules, **rec.summary(loop)}
        po4ao_module = sys.modules.get("po4ao.control.po4ao.controller")
        if po4ao_module is not None and isinstance(ctl, po4ao_module.PO4AOController):
            versions = ctl.frame_versions
            report["po4ao"] = {**ctl.describe(), "frames_by_policy": int(np.sum(versions >= 0)),
                               "frames_by_integrator": int(np.sum(versions < 0)),
                               "learner_events": list(ctl.training.learning.events)}
            ctl.save(out / "checkpoint")
        elif hasattr(ctl.law, "summary"):
            report["supervisor"] = ctl.law.summary()
        if streamed is not None:
            report["learner"] = streamed.finish()
            streamed = None
    finally:
        if streamed is not None:
            streamed.stop()
        loop.close()
    out.mkdir(parents=True, exist_ok=True)
    save_npz(out / "control_frames.npz", {"bench_frame": np.asarray(rec.frames, dtype=np.int64),
                                          "compute_ms": np.asarray(rec.compute_s, dtype=np.float32) * 1e3})
    _json(out / "control_report.json", report)
    log(rec.ended)
    return report


class Streamed:
    """A streamed PO4AO controller (:class:`~po4ao.rtc.streamed.StreamedPO4AO`), its telemetry ring, the mailbox of
    its versions and its learner process (``po4ao learn``)."""

    def __init__(self, controller: Any, writer: Any, mailbox: Any, process: subprocess.Popen[bytes],
                 folder: Path, log_file: Any) -> None:
        self.controller, self.writer, self.mailbox, self.process = controller, writer, mailbox, process
        self.folder, self._log_file = folder, log_file

    def stop(self, timeout_s: float = 60.0) -> int | None:
        """Stop the learner (SIGTERM: it finishes its round and writes its report), then the ring and the mailbox."""
        flush = getattr(self.controller.law, "flush", None)
        if callable(flush):
            flush()  # the last two frames' rows
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self.mailbox.close()
        self.writer.close()
        self._log_file.close()
        return self.process.returncode

    def finish(self) -> dict[str, Any]:
        """Stop everything; the learner's record beside the controller's: versions received and offered, and two
        lags from the end of the episode a version was trained through: to the frame it was offered at, and to the
        first frame it drove (its probation's first; absent for one that never drove)."""
        alive = self.process.poll() is None
        code = self.stop()
        law = self.controller.law
        path = self.folder / "learner_report.json"
        learned = json.loads(path.read_text()) if path.is_file() else None
        episode_of = {r["version"]: r["episode"] for r in self.mailbox.received}
        T = law.cfg.episode_frames
        lags = [o["frame"] - (episode_of[o["version"]] + 1) * T for o in law.offers if o["version"] in episode_of]
        versions = np.asarray(law.frame_versions)
        driven = {}
        for v, episode in episode_of.items():
            first = np.flatnonzero(versions == v)
            if first.size:
                driven[v] = int(first[0]) - (episode + 1) * T
        return {"alive_at_end": alive, "exit_code": code, "received": self.mailbox.received,
                "errors": self.mailbox.errors, "offer_lag_frames": lags,
                "drive_lag_frames": [driven[v] for v in sorted(driven)], "report": learned,
                "folder": str(self.folder)}


def start_streamed(model_path: Path, model: Any, prefix: str, cfg: Any, gain: float, seed: int,
                   command: np.ndarray, out: Path, cache_dir: str | None = None) -> Streamed:
    """The torch-free PO4AO frame on ``model`` and its learner process on the telemetry ring of ``prefix``; the
    learner's folder is ``out/learner``."""
    import yaml

    from po4ao.config.loader import dump_config
    from po4ao.control.controllers import LoopController
    from po4ao.rtc.ring import TelemetryWriter
    from po4ao.rtc.streamed import StreamedPO4AO, VersionMailbox, row_width

    folder = out / "learner"
    (folder / "versions").mkdir(parents=True, exist_ok=True)
    sys.setswitchinterval(5e-4)  # the mailbox thread gives the GIL back within half a frame
    writer = TelemetryWriter(f"{prefix}.learner", row_width(model))
    mailbox = VersionMailbox(folder / "versions")
    law = StreamedPO4AO(model, cfg.po4ao, cfg.supervisor, gain, seed, writer, mailbox)
    controller = LoopController(model, law, command)
    controller.reset(command)
    config = out / "learner_config.yaml"  # the whole configuration, over its preset: the learner's is this one
    sections = {k: v for k, v in yaml.safe_load(dump_config(cfg)).items() if k != "preset"}
    config.write_text(yaml.safe_dump(sections, sort_keys=False))
    env = child_environment()
    log_file = open(out / "learner.log", "w")  # noqa: SIM115 - kept open for the process's life, closed in stop()
    cmd = [sys.executable, "-m", "po4ao", "learn", "--preset", cfg.preset, "--config", str(config), "--quiet",
           "--streams", prefix, "--model", str(model_path), "--gain", f"{gain:.17g}", "--seed", str(seed),
           "--out", str(folder), *(["--cache-dir", cache_dir] if cache_dir else [])]
    process = subprocess.Popen(cmd, stdout=log_file, stderr=subprocess.STDOUT, env=env)
    return Streamed(controller, writer, mailbox, process, folder, log_file)


def _tail(path: Path, lines: int = 6) -> str:
    try:
        text = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return " | ".join(text[-lines:])


PARENT_ENV = "PO4AO_DIE_WITH"
"""Set by :func:`run_hil` to its own pid in its children's environment: a child that finds it calls
:func:`die_with_parent` first thing."""


def child_environment() -> dict[str, str]:
    """The environment of a process this one starts (a served bench, a controller, a learner): one BLAS thread,
    unbuffered output, and ``$PO4AO_DIE_WITH`` so that it dies with this process."""
    return {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
            "PYTHONUNBUFFERED": "1", PARENT_ENV: str(os.getpid())}


def die_with_parent() -> None:
    """Make this process end with the parent named in ``$PO4AO_DIE_WITH``: on Linux the kernel sends it SIGTERM
    when that parent dies, even by SIGKILL (``PR_SET_PDEATHSIG``); if the parent is already gone, exit now. Nothing
    where the variable is unset; elsewhere than Linux only the check (the parent's own clean-up stops its children,
    a SIGKILL of it cannot)."""
    wanted = os.environ.get(PARENT_ENV)
    if not wanted or not wanted.isdigit():
        return
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM), 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
    if os.getppid() != int(wanted):  # the parent died before the prctl took effect
        raise SessionError(f"the parent process {wanted} is gone; not starting")


def run_hil(common: Sequence[str], controller: str, frames: int, rate_hz: float, seed: int, gain: float, out: Path,
            checkpoint: Path | None = None, timeout_s: float = 600.0, log: Callable[[str], None] = print,
            telemetry: bool = False, emulated: bool = False, step: Path | None = None,
            numpy_frame: bool = False, emulation_frames: int | None = None, realtime: bool = False,
            realtime_cpus: tuple[int, int] = (0, 1)) -> dict[str, Any]:
    """Start ``po4ao serve-bench`` and ``po4ao control`` as two processes (one BLAS and one torch thread each) on
    the streams of a fresh prefix, wait for both, and write ``out/hil.json`` from their reports. ``common``: the
    configuration arguments both get (``--preset``, ``--set``, ...)."""
    prefix = f"po4ao-hil-{os.getpid()}-{int(time.time() * 1e3) % 10**6}"
    env = child_environment()
    cmd = [sys.executable, "-m", "po4ao"]
    bench_dir, control_dir = out / "bench", out / "control"
    out.mkdir(parents=True, exist_ok=True)
    bench_log, control_log = out / "bench.log", out / "control.log"
    with open(bench_log, "w") as blog, open(control_log, "w") as clog:
        bench = subprocess.Popen([*cmd, "serve-bench", *common, "--streams", prefix, "--frames", str(frames),
                                  "--rate-hz", f"{rate_hz:g}", "--seed", str(seed), "--out", str(bench_dir),
                                  *(["--telemetry", str(bench_dir / "telemetry_aot.fits")] if telemetry else []),
                                  *(["--emulated"] if emulated else []),
                                  *(["--emulation-frames", str(emulation_frames)] if emulation_frames else []),
                                  *(["--realtime", "--cpu", str(realtime_cpus[0])] if realtime else [])],
                                 stdout=blog, stderr=subprocess.STDOUT, env=env)
        ctl: subprocess.Popen[bytes] | None = None
        try:
            deadline = time.monotonic() + timeout_s
            while not (bench_dir / "bench.json").exists():
                if bench.poll() is not None:
                    raise SessionError(f"the bench exited ({bench.returncode}) before serving: {_tail(bench_log)}")
                if time.monotonic() > deadline:
                    raise SessionError(f"the bench did not come up in {timeout_s:g} s: {_tail(bench_log)}")
                time.sleep(0.1)
            log(f"bench up on streams {prefix}.*; starting the {controller} controller")
            ctl = subprocess.Popen([*cmd, "control", *common, "--streams", prefix, "--model",
                                    str(bench_dir / "loop_model.fits"), "--controller", controller, "--gain",
                                    f"{gain:g}", "--seed", str(seed), "--out", str(control_dir),
                                    *(["--checkpoint", str(checkpoint)] if checkpoint else []),
                                    *(["--step", str(step)] if step else []),
                                    *(["--numpy-frame"] if numpy_frame else []),
                                    *(["--realtime", "--cpu", str(realtime_cpus[1] % (os.cpu_count() or 1))]
                                      if realtime else [])],
                                   stdout=clog, stderr=subprocess.STDOUT, env=env)
            # both polled (so a dead one is reaped at once, and the other sees it gone); a failed controller stops
            # the bench
            ctl_rc = bench_rc = None
            while ctl_rc is None or bench_rc is None:
                ctl_rc, bench_rc = ctl.poll(), bench.poll()
                if ctl_rc is not None and ctl_rc not in (0, BENCH_LOST) and bench_rc is None:
                    bench.terminate()
                if time.monotonic() > deadline:
                    raise SessionError(f"the run took longer than {timeout_s:g} s: bench {_tail(bench_log)}; "
                                       f"controller {_tail(control_log)}")
                time.sleep(0.05)
        finally:
            for p in (ctl, bench):
                if p is not None and p.poll() is None:
                    p.terminate()
                    try:
                        p.wait(timeout=10)
                    except subprocess.TimeoutExpired:
                        p.kill()
    if ctl_rc not in (0, BENCH_LOST):
        raise SessionError(f"the controller failed ({ctl_rc}): {_tail(control_log)}")
    if bench_rc != 0:
        raise SessionError(f"the bench failed ({bench_rc}): {_tail(bench_log)}")
    b = json.loads((bench_dir / "bench_report.json").read_text())
    c = json.loads((control_dir / "control_report.json").read_text())
    report = {"preset": b["preset"], "controller": controller, "frames": frames, "clock": b["clock"],
              "latency_ms": b["latency_ms"], "jitter": b["jitter"], "missed_frames": b["missed_frames"],
              "missed_fraction": b["missed_fraction"], "overruns": b["overruns"],
              "achieved_rate_hz": b["achieved_rate_hz"], "controller_compute_ms": c["compute_ms"],
              "frames_skipped_by_controller": c["frames_skipped"], "residual_rms_nm": b["residual_rms_nm"],
              "residual_rms_nm_last_quarter": b["residual_rms_nm_last_quarter"],
              "events": b["events"], "bench": b, "control": c,
              "emulated": emulated, "torch_in_controller": c.get("torch_imported"), "learner": c.get("learner"),
              "scheduling": {"bench": b.get("scheduling"), "controller": c.get("scheduling")},
              "processes": "bench and controller in separate processes, 1 BLAS thread and 1 torch thread each"}
    _json(out / "hil.json", report)
    return report
