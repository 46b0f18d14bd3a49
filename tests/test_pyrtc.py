"""PO4AO as a pyRTC 2.x control law, end to end in pyRTC's soft-RTC mode (every component a thread of this process)
on pyRTC's HCIPy simulated hardware, headless: ``examples/pyrtc/po4ao_hcipy.yaml`` with small training settings and
private stream names. One run (the module's fixture) calibrates the bench as pyRTC does, measures it open loop, lets
PO4AO close it and train beside it, then offers it broken policies and breaks PO4AO itself; the tests judge the
record. The loop's signal is read on its own stream handle; the true residual (HCIPy's turbulence plus the mirror, in
nm of optical path) only by the test, never by po4ao.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pyrtc")
pytest.importorskip("hcipy")

import torch
import yaml
from pyrtc.manager import RTCManager
from pyrtc.streams import clear_shms, open_stream

import po4ao
from po4ao.config import ConfigError
from po4ao.rtc.pyrtc import PO4AOLoop, PyRTCSettings, loop_model_from_pyrtc

# every test reads one soft-RTC pyRTC run with PO4AO: its threads keep an 80 Hz loop, alone on the cores
pytestmark = [pytest.mark.e2e, pytest.mark.solo]

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "pyrtc" / "po4ao_hcipy.yaml"
WINDOW = 80
"""Frames of one measurement (a second at the sensor's 80 Hz)."""
TRAINING = {"episode_frames": 100, "warmup_episodes": 2, "history_obs": 2, "history_act": 2, "ensemble_size": 2,
            "filters": 8, "layers": 2, "dynamics_iterations": 10, "policy_iterations": 5, "batch_size": 16,
            "handover_dynamics_iterations": 20, "handover_policy_iterations": 10, "warmup_noise": 5.0}
RUNTIME = {"concurrent": True, "learner_threads": 1, "device": "cpu"}
SUPERVISOR = {"reference_frames": 80, "probation_frames": 40, "holdoff_frames": 400}
STREAMS = {"wfs": {"output_streams": ("wfs_raw", "wfs")},
           "slopes": {"input_streams": ("wfs",), "output_streams": ("signal", "signal_2d")},
           "wfc": {"output_streams": ("wfc", "wfc_2d")},
           "loop": {"input_streams": ("signal",), "output_streams": ("wfc",)},
           "po4ao": {"input_streams": ("signal",), "output_streams": ("wfc",)}}


def _config(folder: Path) -> tuple[Path, list[str]]:
    """The example with the test's training settings and stream names of its own (no other pyRTC is disturbed)."""
    conf = yaml.safe_load(EXAMPLE.read_text())
    prefix = f"po4aotest{os.getpid()}_"
    for section, roles in STREAMS.items():
        for direction, names in roles.items():
            conf[section][direction] = {name: prefix + name for name in names}
    settings = conf["po4ao"]["po4ao"]
    settings["config"].update(TRAINING)
    settings["runtime"].update(RUNTIME)
    settings["supervisor"].update(SUPERVISOR)
    settings["checkpoint"] = str(folder / "po4ao")
    path = folder / "po4ao_hcipy.yaml"
    path.write_text(yaml.safe_dump(conf))
    names = sorted({prefix + n for roles in STREAMS.values() for ns in roles.values() for n in ns})
    return path, names


def true_residual_nm(context) -> float:
    """The test's truth: RMS over the pupil of the turbulence plus the mirror (nm of optical path, piston out)."""
    wl = float(context.param["wfs_wavelength"])
    with context.lock:
        opd = np.asarray(context.layer.phase_for(wl)) * wl / (2 * np.pi) + 2 * np.asarray(context.dm.surface)
    return float(np.std(opd[np.asarray(context.aperture) > 0.5]) * 1e9)


class Probe:
    """Reads every ``signal`` frame on a read-only handle of its own: mean square slope (pixels^2) per frame, and
    the true residual every 8th frame."""

    def __init__(self, name: str, context) -> None:
        self.stream, self.context = open_stream(name, readonly=True), context
        self.count = int(self.stream.count)

    def window(self, frames: int = WINDOW) -> dict[str, float]:
        power, truth = [], []
        for i in range(frames):
            publication = self.stream.read_after_publication(self.count, timeout=10.0)
            self.count = int(publication.count)
            power.append(float(np.mean(np.square(np.asarray(publication.payload, dtype=np.float64)))))
            if i % 8 == 0:
                truth.append(true_residual_nm(self.context))
        return {"power": float(np.mean(power)), "truth_nm": float(np.mean(truth))}


def _seed_turbulence(context) -> None:
    """The same turbulence every run: pyRTC seeds numpy's global generator before it builds its layer, and hcipy
    0.7's layer draws from a generator of its own, unseeded. Without this the open loop's window saw 103 to 327 nm
    RMS from run to run (a 2 m pupil, L0 25 m: one window is 1.6 m of flow), and a closed loop at its floor (65 to
    105 nm) fell short of a fixed fraction of a low one."""
    with context.lock:
        context.layer.rng = np.random.default_rng(int(context.param["seed"]))
        context.layer.reset(make_independent_realization=True)


def _calibration(loop: PO4AOLoop) -> dict[str, float]:
    """What the measured interaction matrix looks like (said when a test fails): its columns' norms against their
    median, and its condition number (here every run measured the same matrix: 0.22 and 1.94 of the median)."""
    im = np.asarray(loop.im, dtype=np.float64)
    norms = np.linalg.norm(im, axis=0)
    s = np.linalg.svd(im, compute_uv=False)
    return {"column_min": float(norms.min() / np.median(norms)), "column_max": float(norms.max() / np.median(norms)),
            "condition": float(s[0] / s[-1])}


def _until(loop: PO4AOLoop, done, timeout: float) -> None:
    end = time.monotonic() + timeout
    while not loop.ask(done, timeout=60.0):
        if time.monotonic() > end:
            raise TimeoutError(f"the pyRTC loop did not get there within {timeout:g} s")
        time.sleep(0.1)


def _variant(ctl, factor: float, bump: int):
    """The newest policy, its weights times ``factor`` (NaN, or -40: a round that went wrong), as a new version."""
    snap = ctl.state.learner.snapshot()
    weights = {k: (v * factor if v.is_floating_point() and v.ndim > 1 else v) for k, v in snap.weights.items()}
    return type(snap)(weights, snap.scale, snap.version + bump)


def _offer(loop: PO4AOLoop, snapshot) -> int:
    """Offer a version between two frames; the supervisor's frame then."""
    def offer(ctl):
        ctl.supervisor.offer(snapshot)
        return ctl.supervisor.frame
    return int(loop.ask(offer))


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    torch.set_num_threads(1)
    path, names = _config(tmp_path_factory.mktemp("pyrtc"))
    clear_shms(names)
    manager = RTCManager.from_config_file(path)
    r: dict = {"t0": time.perf_counter()}
    probe = None
    try:
        manager.build()
        hcipy, wfs, slopes = (manager.get_component(n) for n in ("hcipy", "wfs", "slopes"))
        _seed_turbulence(hcipy.context)
        loop: PO4AOLoop = manager.get_component("po4ao")
        r["loop"], r["context"] = loop, hcipy.context
        for name in ("hcipy", "wfc", "wfs", "slopes"):
            manager.start_component(name)
        # pyRTC's calibration, atmosphere off, the sensor as fast as it goes
        rate, wfs.rate_hz = wfs.rate_hz, 0.0
        slopes.take_ref_slopes()
        loop.compute_im()
        wfs.rate_hz = rate
        r["calibrated_s"] = time.perf_counter() - r["t0"]
        r["calibration"] = _calibration(loop)
        probe = Probe(slopes.output_stream_name("signal"), hcipy.context)
        hcipy.add_atmosphere()
        r["open"] = probe.window()
        loop.start_po4ao()  # the learner process starts here
        manager.start_component("po4ao")
        W = TRAINING["warmup_episodes"]
        # the warm-up, and the hand-over round's version offered and on probation, or refused by its check
        _until(loop, lambda ctl: ctl.episode >= W + 1 and ctl.supervisor.reference is not None, 120)
        r["armed"] = loop.ask(lambda ctl: {"reference": ctl.supervisor.reference, "enabled": ctl.supervisor.cfg.enabled,
                                           "offered": any("probation" in e for _, e in ctl.supervisor.events)})
        r["closed"] = probe.window()
        if loop.ask(lambda ctl: ctl.supervisor.driving) == "fallback":
            # its check refused it on so short a training, or probation did: offer the newest weights anyway
            _offer(loop, loop.ask(lambda ctl: _variant(ctl, 1.0, 50)))
        start = loop.ask(lambda ctl: ctl.supervisor.frame)
        r["policy"] = probe.window()
        r["policy_frames"], r["policy_span"], r["policy_trips"] = loop.ask(
            lambda ctl: (*_drove(ctl.frame_versions[start:]), [t for t in ctl.supervisor.trips if t.frame >= start]))
        r["driving"] = loop.ask(lambda ctl: ctl.supervisor.driving)
        for how, factor, bump in (("nan", torch.nan, 100), ("diverging", -40.0, 200)):
            at = _offer(loop, loop.ask(lambda ctl, f=factor, b=bump: _variant(ctl, f, b)))
            window = probe.window()
            trips = loop.ask(lambda ctl, at=at: [t for t in ctl.supervisor.trips if t.frame >= at])
            commands = loop.ask(lambda ctl: ctl.command.copy())
            r[how] = {"at": at, "trips": trips, "window": window, "command_finite": bool(np.all(np.isfinite(commands)))}

        def crash(ctl):
            def step(signals):
                raise RuntimeError("a bug in PO4AO")
            ctl.step = step
        loop.ask(crash)
        r["crashed"] = probe.window()
        r["failure"], r["after_crash"] = loop.failure, type(loop.controller).__name__
        # the training's deployed policy exported as an npz step, run by the same law under its supervisor
        step = Path(loop.settings.checkpoint).parent / "step.npz"
        loop.po4ao.export(step, "npz")
        manager.stop_component("po4ao")
        loop.settings = replace(loop.settings, step=str(step))
        loop.start_po4ao()
        manager.start_component("po4ao")
        # a restart's first frames may spike (the turbulence went on while the law was stopped) and trip the step at
        # once: past one hold-off, the supervisor gives the step back (the hand-over was earned)
        _until(loop, lambda ctl: ctl.law.frame >= SUPERVISOR["holdoff_frames"] + SUPERVISOR["probation_frames"], 60)
        r["stepped"] = probe.window()
        r["stepped_supervisor"] = loop.ask(lambda ctl: ctl.law.summary())
        r["stepped_controller"] = type(loop.controller.law.primary).__name__
        r["stepped_handed_over"] = json.loads(Path(f"{step}.json").read_text())["supervisor"]["handed_over"]
        r["seconds"] = time.perf_counter() - r["t0"]
        print({k: v for k, v in r.items() if k not in ("loop", "context")})
        yield r
    finally:
        if probe is not None:
            probe.stream.close()
        manager.close()
        clear_shms(names)


def test_the_loop_closes_under_po4ao(run):
    """The warm-up's integrator (PO4AO's fallback) takes the open loop's slope power and true residual well down."""
    open_, closed = run["open"], run["closed"]
    assert closed["power"] < 0.4 * open_["power"], (open_, closed, run["armed"], run["calibration"])
    assert closed["truth_nm"] < 0.8 * open_["truth_nm"], (open_, closed, run["armed"], run["calibration"])


def _drove(versions: np.ndarray) -> tuple[int, int]:
    """Frames a policy drove among ``versions`` (a frame's version, -1 for the fallback's), and the frames from the
    first it drove to the last: its start may wait on the supervisor (a late command holds a probation back for
    ``ema_frames``: a soft RTC on a loaded machine sends some), not what it does once it drives."""
    drove = np.flatnonzero(versions >= 0)
    return int(drove.size), int(versions.size - drove[0]) if drove.size else 0


def test_the_supervisor_is_armed_and_the_policy_drives(run):
    armed = run["armed"]
    assert armed["enabled"] and armed["reference"] is not None and armed["reference"] > 0
    # the policy drove after the hand-over: from its first frame to the window's end, or until the supervisor
    # handed the loop back
    assert run["policy_frames"] >= SUPERVISOR["probation_frames"] // 2, run["policy_frames"]
    assert run["policy_frames"] >= run["policy_span"] - 5 or run["policy_trips"], (
        run["policy_frames"], run["policy_span"], run["policy_trips"])
    assert run["policy"]["power"] < 0.4 * run["open"]["power"], (run["open"], run["policy"])


@pytest.mark.parametrize("how", ["nan", "diverging"])
def test_the_integrator_takes_over_from_a_broken_policy(run, how):
    """A policy version gone wrong is tripped within frames of driving; the integrator keeps the loop closed."""
    fault = run[how]
    assert fault["trips"], fault
    first = fault["trips"][0]
    assert first.frame - fault["at"] <= (1 if how == "nan" else 10), fault
    if how == "nan":
        assert first.reason == "non-finite action"
    assert fault["command_finite"]
    assert fault["window"]["power"] < 0.5 * run["open"]["power"], (run["open"], fault["window"])


def test_a_crash_in_po4ao_leaves_the_loop_to_the_integrator(run):
    assert run["failure"] is not None and "a bug in PO4AO" in run["failure"]
    assert run["after_crash"] == "IntegratorController"
    assert run["crashed"]["power"] < 0.4 * run["open"]["power"], (run["open"], run["crashed"])


def test_the_hand_off_maps_pyrtc_to_the_loop_model(run):
    """Signs and units: po4ao's observation at unit gain cancels what pyRTC's integrator reads (``-CM s``, in the
    actuator commands of po4ao's unit); the grid is the corrector's layout, in pyRTC's actuator order."""
    loop = run["loop"]
    model = loop.model
    wfc = loop.corrector
    assert model.grid.shape == wfc.layout.shape and np.array_equal(model.grid.mask, wfc.layout)
    assert model.n_controlled == loop.num_active_modes and model.unit == "nm" and model.delay_frames == 2
    s = np.random.default_rng(1).normal(size=loop.signal_size).astype(np.float32)
    pyrtc_increment = -(loop.cm @ s)[: model.n_controlled]  # pyRTC's integrator at unit gain, modal
    po4ao_increment = model.observe(s)  # actuator commands, nm
    np.testing.assert_allclose(loop._modes_of(po4ao_increment)[: model.n_controlled], pyrtc_increment,
                               rtol=1e-4, atol=1e-6 * np.abs(pyrtc_increment).max())
    np.testing.assert_allclose(po4ao_increment, 1e9 * wfc.f_M2C[:, : model.n_controlled] @ pyrtc_increment,
                               rtol=1e-3, atol=1e-4 * np.abs(po4ao_increment).max())


def test_the_hand_off_from_files(run, tmp_path):
    """Without the corrector handed to it (``resource``), the loop reads the M2C and the layout from files."""
    loop = run["loop"]
    wfc, settings = loop.corrector, loop.settings
    np.save(tmp_path / "m2c.npy", wfc.f_M2C)
    np.save(tmp_path / "layout.npy", wfc.layout)
    try:
        loop.corrector = None
        loop.settings = replace(settings, hcipy_metric=False, m2c_file=str(tmp_path / "m2c.npy"),
                                layout_file=str(tmp_path / "layout.npy"))
        from_files = loop.loop_model()
        loop.settings = replace(settings, hcipy_metric=False, layout_file="")
        with pytest.raises(po4ao.LoopModelError, match="^po4ao.m2c_file"):
            loop.loop_model()
    finally:
        loop.corrector, loop.settings = wfc, settings
    np.testing.assert_array_equal(from_files.reconstructor, loop.model.reconstructor)
    assert from_files.grid == loop.model.grid and from_files.inner_product is None


def test_wrong_calibrations_are_refused_naming_the_field(run):
    loop = run["loop"]
    wfc = loop.corrector
    with pytest.raises(po4ao.LoopModelError, match="^m2c: expected shape"):
        loop_model_from_pyrtc(loop, wfc.f_M2C[:, :-1], wfc.layout)
    with pytest.raises(po4ao.LoopModelError, match="^layout: holds"):
        loop_model_from_pyrtc(loop, wfc.f_M2C, np.ones((9, 9), bool))
    with pytest.raises(ConfigError, match="^po4ao.config.filters"):
        PyRTCSettings.from_conf({"config": {"filters": 0}})
    with pytest.raises(ConfigError, match="^po4ao.gain: unknown field"):
        PyRTCSettings.from_conf({"gain": 0.3})
    # the runtime settings were under config before: still read there, refused in both places at once
    assert PyRTCSettings.from_conf({"config": {"concurrent": True}}).runtime.concurrent
    with pytest.raises(ConfigError, match="config.device: moved to runtime.device"):
        PyRTCSettings.from_conf({"config": {"device": "cpu"}, "runtime": {"device": "cpu"}})


def test_an_exported_step_runs_as_the_law_under_its_supervisor(run):
    """``po4ao.step``: the training's exported npz step, under the supervisor its sidecar carries, closes the loop."""
    assert run["stepped_controller"] == "NumpyPrimary"
    sup = run["stepped_supervisor"]
    assert sup["frames"] >= WINDOW - 5, sup
    assert run["stepped_handed_over"] and sup["fallback_frames"] < sup["frames"], sup  # the policy drove
    assert run["stepped"]["power"] < 0.4 * run["open"]["power"], (run["open"], run["stepped"])

