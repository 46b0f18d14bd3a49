"""PO4AO as a pyRTC 2.x control law (``pip install 'po4ao[pyrtc]'``).

pyRTC runs a control law as a method of a :class:`pyrtc.loop.Loop` listed under ``functions:``: it reads the
``signal`` stream (the slopes) and writes the ``wfc`` stream, the *absolute modal* correction ``c`` that the
corrector turns into the mirror shape ``M2C c + flat``. pyRTC's integrator is ``c <- (1 - leaky_gain) c - g CM s``
with ``CM = pinv(IM)``, ``IM = ds/dc``: ``CM s`` are the coefficients that *reproduce* the residual.

:func:`loop_model_from_pyrtc` hands that calibration to po4ao's :class:`~po4ao.loop.LoopModel`, which works in
actuator commands (``v = command_scale * M2C c``, in the unit you name); :class:`PO4AOLoop` runs a
:class:`~po4ao.PO4AOController` on it, one :meth:`PO4AOLoop.po4ao_control` call a frame, and writes back
``c = A v / command_scale`` (``A`` the dual of the controlled modes). :class:`PacedHCIPyWFSensor` is pyRTC's HCIPy
sensor at a fixed frame rate, as a camera exposes.

pyRTC 2.1 checks the ``functions:`` of its built-in ``loop:`` section against :class:`pyrtc.loop.Loop` itself, so
a subclass's own law cannot be listed there: the PO4AO loop gets a section of its own (``po4ao:``, see
``examples/pyrtc/po4ao_hcipy.yaml``), beside the ``loop:`` section pyRTC requires.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar

import numpy as np
from pyrtc.hardware.hcipy_interface import HCIPyWFSensor
from pyrtc.loop import Loop

from po4ao.config import ConfigError, PO4AOConfig, RuntimeConfig, SupervisorConfig, ThreadsConfig
from po4ao.config.loader import section_from_dict
from po4ao.config.schema import _check, _finite, _within
from po4ao.control.controllers import IntegratorController, LoopController, SignalError
from po4ao.infra.threads import apply_threads
from po4ao.loop import ActuatorGrid, GridError, LoopModel, LoopModelError

PYRTC_REQUIREMENT = "pyrtcao[hcipy]==2.1.0"
"""The pyRTC this module was written and tested against (the ``pyrtc`` extra)."""


def loop_model_from_pyrtc(loop: Loop, m2c: np.ndarray, layout: np.ndarray | ActuatorGrid, *,
                          command_scale: float = 1.0, unit: str = "a.u.", delay_frames: int | None = None,
                          frame_rate_hz: float = 1000.0, stroke: float | None = None,
                          inner_product: np.ndarray | None = None) -> LoopModel:
    """pyRTC's calibration as po4ao's :class:`~po4ao.loop.LoopModel`.

    Parameters
    ----------
    loop
        A calibrated pyRTC loop: ``loop.cm`` (num_modes, signal_size), the modal gains, ``num_active_modes`` (the
        controlled modes, ``num_modes - num_dropped_modes``), ``leaky_gain``.
    m2c
        (n_act, num_modes) the corrector's mode-to-command matrix as applied (``corrector.f_M2C``, floating
        actuators included), pyRTC's actuator unit per modal coefficient.
    layout
        The corrector's 2-D valid-actuator mask (``corrector.layout``; pyRTC's actuator vector is
        ``layout[layout]``, row-major, which is :class:`~po4ao.ActuatorGrid`'s default order), or a grid.
    command_scale
        po4ao's command unit per pyRTC actuator unit (1e9: metres of HCIPy surface to nm).
    unit
        po4ao's command unit (a label; the warm-up noise ``PO4AOConfig.warmup_noise`` is in it).
    delay_frames
        Frames from a measurement to the first frame its command acts on; None: pyRTC's own
        (``loop: predictor: delay_frames``, 2 by default). ``loop.last_round_trip_frames`` is what pyRTC measured.
    stroke
        Largest command magnitude of one actuator, pyRTC's actuator unit (the corrector's ``command_cap``);
        None: unlimited.
    inner_product
        (n_act, n_act) the pupil inner product of commands in po4ao's unit (:func:`hcipy_inner_product`); None:
        Euclidean.

    Returns
    -------
    LoopModel
        ``reconstructor = -command_scale * M2C[:, :n] diag(f) CM[:n]`` (``f``: pyRTC's per-mode gain factors
        ``modal_gains / optical_gains``, so po4ao's integrator at ``loop.gain`` is pyRTC's), the increment that
        *corrects* at unit gain; ``modal_basis = M2C`` (its coefficients are pyRTC's times ``command_scale``),
        ``n_controlled = num_active_modes``, ``leak = 1 - leaky_gain``.
    """
    cm = np.asarray(loop.cm, dtype=np.float64)
    n_modes, n_sig = int(loop.num_modes), int(loop.signal_size)
    n = int(loop.num_active_modes)
    if cm.shape != (n_modes, n_sig):
        raise LoopModelError(f"loop.cm: expected shape ({n_modes}, {n_sig}) (num_modes, signal_size), got {cm.shape}")
    if not np.any(cm[:n]):
        raise LoopModelError("loop.cm: is zero: calibrate the loop first (compute_im, or im_file)")
    b = np.asarray(m2c, dtype=np.float64)
    if b.ndim != 2 or b.shape[1] != n_modes:
        raise LoopModelError(f"m2c: expected shape (n_act, {n_modes}) (the corrector's num_modes), got {b.shape}")
    try:
        grid = layout if isinstance(layout, ActuatorGrid) else ActuatorGrid(np.asarray(layout) > 0)
    except GridError as exc:
        raise LoopModelError(f"layout: {exc}") from None
    if grid.n_active != b.shape[0]:
        raise LoopModelError(f"layout: holds {grid.n_active} valid actuators, the m2c {b.shape[0]}")
    if not (math.isfinite(command_scale) and command_scale > 0):
        raise LoopModelError(f"command_scale: must be a positive number, got {command_scale!r:.40}")
    gain = float(loop.gain)
    factors = np.asarray(loop.effective_gains, dtype=np.float64)[:n] / gain if gain > 0 else np.ones(n)
    rec = -command_scale * (b[:, :n] * factors) @ cm[:n]
    delay = delay_frames if delay_frames is not None else int(getattr(loop, "predictor_delay", 2))
    cap = math.inf if stroke is None else float(stroke) * command_scale
    return LoopModel(grid=grid, reconstructor=rec, modal_basis=b, n_controlled=n, delay_frames=delay,
                     leak=1.0 - float(loop.leaky_gain), stroke=cap, frame_rate_hz=frame_rate_hz, unit=unit,
                     inner_product=inner_product)


def hcipy_inner_product(context: Any) -> np.ndarray:
    """The pupil inner product of an HCIPy system's mirror commands (``HCIPySystemContext``): ``W = F^T F / N``
    for the influence functions ``F`` (surface per unit actuator command) on the ``N`` pupil pixels, so
    ``v^T W v`` is the mean square over the pupil of the mirror surface of the command ``v``, in ``v``'s unit
    squared."""
    f = context.dm.influence_functions.transformation_matrix
    f = f.toarray() if hasattr(f, "toarray") else np.asarray(f)
    f = f[np.asarray(context.aperture) > 0.5]
    return np.asarray(f.T @ f / f.shape[0], dtype=np.float64)


@dataclass(frozen=True)
class PyRTCSettings:
    """The ``po4ao:`` mapping of the PO4AO loop's section (the rest of the section is pyRTC's Loop)."""

    unit: str = "a.u."
    """po4ao's command unit (a label); PO4AO's warm-up noise is in it."""
    command_scale: float = 1.0
    """po4ao's unit per pyRTC actuator unit (1e9: HCIPy's metres of surface to nm)."""
    frame_rate_hz: float = 1000.0
    """The loop's frame rate (reports; pyRTC does not know it)."""
    delay_frames: int = 0
    """Frames from a measurement to its command's first frame on the mirror (0: pyRTC's ``predictor.delay_frames``,
    2 by default)."""
    hcipy_metric: bool = False
    """Use the HCIPy mirror's pupil inner product (a soft-RTC HCIPy corrector only)."""
    seed: int = 0
    checkpoint: str = ""
    """A folder to save the training to after every episode ("" : none)."""
    step: str = ""
    """An exported npz step (``po4ao export --format npz``) to run under the supervisor its sidecar carries, in
    numpy alone, instead of training ("": train)."""
    m2c_file: str = ""
    """(.npy) the M2C when the loop has no corrector handed to it (hard-RTC); default: the ``wfc`` section's."""
    layout_file: str = ""
    """(.npy) the corrector's valid-actuator mask when the loop has no corrector handed to it."""
    torch_threads: int = 1
    blas_threads: int = 1
    config: PO4AOConfig = field(default_factory=PO4AOConfig)
    """PO4AO's settings (:class:`~po4ao.config.PO4AOConfig`, by field)."""
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    """How and where it runs (:class:`~po4ao.config.RuntimeConfig`: devices, the learner process)."""
    supervisor: SupervisorConfig = field(default_factory=SupervisorConfig)

    MOVED: ClassVar[dict[str, str]] = {f"config.{k}": f"runtime.{k}" for k in (
        "device", "inference_device", "concurrent", "learner_threads", "learner_restarts", "time_scale")}
    """Settings that moved from ``config`` to ``runtime`` (an older YAML still reads)."""

    def __post_init__(self) -> None:
        _finite(self, "po4ao")
        _check(self.command_scale > 0, "po4ao.command_scale", f"must be positive, got {self.command_scale:g}")
        _check(0 < self.frame_rate_hz <= 1e6, "po4ao.frame_rate_hz", f"must be in (0, 1e6], got {self.frame_rate_hz:g}")
        _within(self.delay_frames, 0, 100, "po4ao.delay_frames")
        _within(self.seed, 0, 2**31 - 1, "po4ao.seed")
        _within(self.torch_threads, 1, 256, "po4ao.torch_threads")
        _within(self.blas_threads, 1, 256, "po4ao.blas_threads")

    @classmethod
    def from_conf(cls, data: Any) -> PyRTCSettings:
        """From the YAML mapping; a bad field is refused in one line that names it (``po4ao.config.filters``)."""
        if data is None:
            return cls()
        try:
            return section_from_dict(cls, data, "po4ao")
        except ConfigError as exc:  # PO4AO's own sections name themselves 'po4ao.' and 'supervisor.': say where
            text = str(exc)
            head = text.split(":", 1)[0].split(".")
            if head[0] in ("supervisor", "runtime"):
                raise ConfigError("po4ao." + text) from None
            if head[0] == "po4ao" and len(head) == 2 and head[1] in {f.name for f in fields(PO4AOConfig)}:
                raise ConfigError("po4ao.config." + text[len("po4ao."):]) from None
            raise


class PO4AOLoop(Loop):
    """A pyRTC loop whose control law is PO4AO under its supervisor (list ``po4ao_control`` under ``functions``).

    Built by pyRTC's manager from the section's config; in soft-RTC mode give it ``resource: wfc`` (the section of
    the corrector) so it reads the corrector's M2C, layout and ``command_cap``; otherwise ``po4ao.m2c_file`` and
    ``po4ao.layout_file``. Calibrate it as any pyRTC loop (``compute_im``, ``im_file``), then :meth:`start_po4ao`
    (else the first frame does it) and start it. pyRTC's ``gain`` is PO4AO's integrator gain: the warm-up's, the
    policy's base and the supervisor's fallback.
    """

    EXTRA_CONFIG_KEYS = ("po4ao",)

    def __init__(self, conf: dict[str, Any], corrector: Any = None) -> None:
        self.settings = PyRTCSettings.from_conf(conf.get("po4ao"))
        apply_threads(ThreadsConfig(simulation=self.settings.blas_threads, training=self.settings.torch_threads))
        self.corrector = corrector
        self.controller: LoopController | None = None
        """The PO4AO controller driving the loop (an :class:`~po4ao.IntegratorController` after a failure)."""
        self.po4ao: Any = None
        """The :class:`~po4ao.PO4AOController` (kept after a failure, for its record)."""
        self.model: LoopModel | None = None
        self.failure: str | None = None
        """Why the loop fell back to po4ao's plain integrator (an exception in PO4AO itself), or None."""
        self.skipped_frames = 0
        """Frames with signals po4ao refused (NaN, wrong size): nothing was sent."""
        self._system = conf.get("_systemConfig", {})
        self._pending: list[tuple[Callable[[Any], Any], dict[str, Any], threading.Event]] = []
        self._lock = threading.Lock()
        self._sent: np.ndarray | None = None
        self._synthesis = self._analysis = np.zeros((0, 0))
        self._restart = True
        super().__init__(conf)

    # -- the hand-off ---------------------------------------------------------------------------------
    def loop_model(self) -> LoopModel:
        """This loop's calibration as a :class:`~po4ao.loop.LoopModel` (:func:`loop_model_from_pyrtc`)."""
        s, wfc = self.settings, self.corrector
        if wfc is not None:
            m2c, layout, cap = wfc.f_M2C, wfc.layout, getattr(wfc, "command_cap", None)
            if not isinstance(layout, np.ndarray):
                raise LoopModelError("corrector.layout: the corrector has no 2-D actuator layout (set_layout)")
        else:
            m2c_file = s.m2c_file or str(self._system.get("wfc", {}).get("m2c_file", ""))
            if not m2c_file or not s.layout_file:
                raise LoopModelError("po4ao.m2c_file: without 'resource: <corrector section>' the loop needs "
                                     "po4ao.m2c_file (or wfc.m2c_file) and po4ao.layout_file")
            m2c, layout = np.load(m2c_file), np.load(s.layout_file)
            cap = self._system.get("wfc", {}).get("command_cap")
        metric = None
        if s.hcipy_metric:
            if wfc is None or not hasattr(wfc, "context"):
                raise LoopModelError("po4ao.hcipy_metric: needs an HCIPy corrector handed to the loop (resource)")
            metric = hcipy_inner_product(wfc.context)
        return loop_model_from_pyrtc(self, m2c, layout, command_scale=s.command_scale, unit=s.unit,
                                     delay_frames=s.delay_frames or None, frame_rate_hz=s.frame_rate_hz,
                                     stroke=cap, inner_product=metric)

    def start_po4ao(self) -> Any:
        """Build the PO4AO controller on the present calibration and the mirror's present command (with
        ``config.concurrent``, its learner process starts now). Call it after calibrating, before starting."""
        from po4ao.control.po4ao.controller import PO4AOController

        if self.running:
            raise RuntimeError("start_po4ao: the loop is running; stop it first (the controller is its thread's)")
        s = self.settings
        self.close_po4ao()
        model = self.loop_model()
        self.model, self._synthesis = model, model.controlled_modes * s.command_scale
        self._analysis = model.analysis / s.command_scale
        command = self._command_of(self.read_stream("wfc", block=False))
        if s.step:  # a trained policy's step under its supervisor: no training, no torch in the frame
            from po4ao.rtc.supervised import load_supervised

            self.controller, self.failure, self._restart = load_supervised(s.step, model, command), None, True
            self.logger.info("PO4AO step %s ready under its supervisor: %s", s.step, model.describe())
            return self.controller
        self.po4ao = PO4AOController(model, self.gain, s.config, s.supervisor, seed=s.seed, runtime=s.runtime,
                                     command=command,
                                     checkpoint=s.checkpoint or None)
        self.controller, self.failure, self._restart = self.po4ao, None, True
        self.logger.info("PO4AO ready: %s; round trip measured %s frames", model.describe(),
                         self.last_round_trip_frames)
        return self.po4ao

    def _command_of(self, modes: np.ndarray) -> np.ndarray:
        """po4ao's actuator command of pyRTC's modal correction (its controlled modes)."""
        n = self.model.n_controlled if self.model is not None else 0
        return np.asarray(self._synthesis @ np.asarray(modes, dtype=np.float64).ravel()[:n])

    def _modes_of(self, command: np.ndarray) -> np.ndarray:
        """pyRTC's modal correction of po4ao's actuator command (zero beyond the controlled modes)."""
        c = np.zeros(self.num_modes, dtype=self.wfc_dtype)
        c[: self._analysis.shape[0]] = self._analysis @ command
        return c

    # -- the control law --------------------------------------------------------------------------------
    def ask(self, question: Callable[[Any], Any], timeout: float = 5.0) -> Any:
        """``question(controller)`` run in the loop's thread between two frames, and its answer: how another
        thread (a test, an RPC, a GUI) reads or changes the controller, which the loop's thread alone touches
        (e.g. ``ask(lambda ctl: ctl.supervisor.summary())``). A loop that is not running answers at once."""
        if not self.running:
            return question(self.controller)
        done = threading.Event()
        box: dict[str, Any] = {}
        with self._lock:
            self._pending.append((question, box, done))
        if not done.wait(timeout):
            raise TimeoutError(f"po4ao: the loop ran no frame within {timeout:g} s to answer")
        if "error" in box:
            raise box["error"]
        return box.get("answer")

    def _answer(self, ctl: LoopController) -> None:
        with self._lock:
            pending, self._pending = self._pending, []
        for question, box, done in pending:
            try:
                box["answer"] = question(ctl)
            except Exception as exc:  # noqa: BLE001 - the asker's error, raised again in its thread
                box["error"] = exc
            done.set()

    def po4ao_control(self) -> None:
        """One frame: read ``signal``, PO4AO under its supervisor, write the modal correction to ``wfc``."""
        slopes = self._read_signal(out=self._signal_buffer)
        if slopes is None:  # pyRTC's watchdog: no new frame (its action is taken)
            return
        if self.controller is None:
            self.logger.warning("PO4AO built in the loop's thread at its first frame (call start_po4ao first)")
            self.start_po4ao()
        ctl = self.controller
        assert ctl is not None
        current = self.read_stream("wfc", block=False, out=self._wfc_buffer)
        if self._restart:  # (re)started: the frames before are not this run's
            ctl.reset(self._command_of(current))
            self._restart = False
        elif self._sent is not None and not np.array_equal(current, self._sent):
            ctl.sync(self._command_of(current))  # the mirror was moved outside the loop (flatten, a push)
        self._answer(ctl)
        try:
            command = ctl.step(np.asarray(slopes, dtype=np.float32).ravel())
        except SignalError:
            self.skipped_frames += 1
            return
        except Exception as exc:  # PO4AO itself failed: po4ao's integrator holds the loop from the mirror's command
            self.logger.exception("PO4AO failed; po4ao's integrator drives from now on")
            self.failure = f"{type(exc).__name__}: {exc}"
            assert self.model is not None
            ctl = self.controller = IntegratorController(self.model, self.gain, self._command_of(current))
            command = ctl.step(np.asarray(slopes, dtype=np.float32).ravel())
        modes = self._modes_of(command)
        self.send_to_wfc(modes, slopes=slopes)
        self._sent = modes
        ctl.prepare()  # a numpy step's next-frame work that needs no new signals, once the command is out

    # -- lifecycle --------------------------------------------------------------------------------------
    def start(self) -> None:
        self._restart = True
        super().start()

    def close_po4ao(self) -> None:
        """Take the rounds still training and stop the learner process (a concurrent training)."""
        po4ao, self.po4ao, self.controller = self.po4ao, None, None
        if po4ao is not None:
            po4ao.close()

    def close(self, timeout: float | None = 2.0) -> None:
        super().close(timeout)
        self.close_po4ao()


class PacedHCIPyWFSensor(HCIPyWFSensor):
    """pyRTC's HCIPy Shack-Hartmann or pyramid sensor, exposing at most ``rate_hz`` frames a second of wall time.

    HCIPy's own sensor exposes as fast as the CPU lets it and advances the atmosphere one frame per exposure: its
    frame rate, hence the wind per second and the loop's lag in frames, are the CPU's of the moment (48-60 frames/s
    measured in a busy soft-RTC). A camera exposes at its frame rate; this one does (``rate_hz: 0``: as fast as
    it can).
    """

    EXTRA_CONFIG_KEYS = ("rate_hz",)

    def __init__(self, wfs_conf: dict[str, Any], context: Any) -> None:
        rate = wfs_conf.get("rate_hz", 0)
        if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not 0 <= rate <= 1e5:
            raise ConfigError(f"wfs.rate_hz: must be a number in [0, 1e5], got {rate!r:.40}")
        self.rate_hz = float(rate)
        self._due = 0.0
        super().__init__(wfs_conf, context)

    def expose(self) -> None:
        rate = self.rate_hz
        if rate > 0:
            now = time.perf_counter()
            if self._due > now:
                time.sleep(self._due - now)
            self._due = max(self._due, now) + 1.0 / rate
        super().expose()
