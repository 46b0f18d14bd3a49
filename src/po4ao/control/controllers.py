"""Controllers for your own loop: sensor signals in, the absolute mirror command out, once a frame.

Every controller of the package (the integrator, the optimised modal integrator, the EOF predictor, PO4AO under its
supervisor) computes an *increment* from the observation image; :class:`LoopController` wraps one into what a
real-time computer runs::

    o_t = R s_t                      the observation (the loop model's reconstructor)
    a_t = law(o_t)                   the controller's increment, on the actuator grid's image
    v_t = clip(leak v_{t-1} + a_t)   the command stage (:class:`~po4ao.loop.CommandStage`)

so ``command = ctl.step(signals)``. The same arithmetic drives our simulated bench (:class:`~po4ao.run.gym.LoopEnv`).
"""

from __future__ import annotations

import numpy as np

from po4ao.config import SupervisorConfig
from po4ao.control.base import Controller
from po4ao.control.eof import EOFLaw, LinearPredictor
from po4ao.control.eof_supervised import SupervisedEOF
from po4ao.control.integrator import Integrator
from po4ao.control.modal import ModalBasis
from po4ao.control.modal_integrator import ModalIntegrator
from po4ao.control.vibration import VibrationPredictor
from po4ao.errors import UserError
from po4ao.loop import CommandStage, LoopModel
from po4ao.loop.command import all_finite
from po4ao.loop.grid import Gather

DEFAULT_SUPERVISOR = SupervisorConfig()


class SignalError(UserError, ValueError):
    """Signals or an observation the controller cannot use (wrong length, NaN): nothing is sent."""


class DivergedLaw(SignalError):
    """The law computed a non-finite increment: nothing is sent (the command on the mirror stays)."""


class LoopController:
    """A controller law at frame rate on a loop described by ``model``.

    Parameters
    ----------
    model
        The loop's calibration and timing.
    law
        The increment law (:class:`~po4ao.control.Controller`): ``act(o_t) -> a_t`` on grid images.
    command
        The command on the mirror when the loop starts (flat if None).
    """

    def __init__(self, model: LoopModel, law: Controller, command: np.ndarray | None = None) -> None:
        self.model = model
        self.law = law
        self.name = law.name
        self.stage = CommandStage(model, command)
        self.observation: np.ndarray | None = None
        """The last observation (n_act,) the controller acted on (command units)."""
        self.action: np.ndarray = np.zeros(model.grid.shape, dtype=np.float32)
        """The law's last increment ``a_t`` (grid image, command units), before the command stage."""
        self._recapture = False
        self._told = getattr(law, "commanded", None)
        n = model.n_actuators
        self._signals32: np.ndarray | None = None
        self._image = np.zeros(model.grid.shape, dtype=np.float32)
        """The law's input (the observation's image, zero off the actuators), the frame's: valid until the next."""
        self._increment = np.zeros(n)
        self._gather = Gather(model.grid)

    @property
    def command(self) -> np.ndarray:
        """The command last returned (n_act,), in the model's unit."""
        return self.stage.command

    @property
    def modulation_request(self) -> bool:
        """Whether the controller asks the loop for its sensor's recapture mode from the next frame on (the
        supervisor's recapture of a lost non-modulated loop). Pass it on to a loop that has the capability; the
        next signals are then read with ``model.recapture_reconstructor``."""
        return bool(getattr(self.law, "modulation_request", False))

    def reset(self, command: np.ndarray | None = None) -> None:
        """A new run: the law forgets its history; ``command`` is the one on the mirror (flat if None)."""
        self.stage.reset(command)
        if hasattr(self.law, "initial_command"):
            self.law.initial_command = self.model.grid.to_image(self.stage.command)
        self.law.reset()
        self._recapture = False
        self.observation = None

    def sync(self, command: np.ndarray) -> None:
        """The mirror's command was changed outside the controller (an offload, a test kick): go on from
        ``command``. A law that tracks the mirror (the supervisor) is told too."""
        self.stage.reset(command)
        sync = getattr(self.law, "sync_command", None)
        if sync is not None:
            sync(self.model.grid.to_image(self.stage.command))

    def continue_from(self, command: np.ndarray) -> None:
        """Go on from ``command``, the mirror's now, after frames this controller did not command (another drove,
        this one observed them). The law keeps its history; unlike :meth:`sync`, it is not told of a change."""
        self.stage.reset(command)

    def prepare(self) -> None:
        """The next frame's work that its signals do not change (a numpy step's first layer on the older history):
        call it once the command is sent, while the next frame is being measured. A law without such work does
        nothing."""
        prepare = getattr(self.law, "prepare", None)
        if prepare is not None:
            prepare()

    def amend_applied(self, increment: np.ndarray) -> None:
        """The increment ``(n_act,)`` the mirror actually got in answer to the previous frame, where it was not the one
        sent: that command missed its frame's boundary, so the mirror held the older one and took this one with the
        next (a served loop reads it from the bench, :class:`~po4ao.rtc.client.SharedMemoryLoop`). The command sent
        next is right as it is (commands are absolute); a law that keeps a history of its increments (the numpy
        step, the telemetry it streams) writes this one there. Call it after :meth:`step`, before :meth:`prepare`."""
        amend = getattr(self.law, "amend_applied", None)
        if amend is not None:
            amend(self.model.grid.to_image(np.asarray(increment, dtype=np.float64)).astype(np.float32))

    def _increment_of(self, action: np.ndarray) -> np.ndarray:
        """The law's increment image at the actuators, float64, in this controller's buffer."""
        grid = self.model.grid
        if action.shape != grid.shape:
            return grid.to_vector(np.asarray(action, dtype=np.float64))  # (to_vector says what is wrong)
        return self._gather.vector(action, self._increment)

    def observe_signals(self, signals: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The observation (n_act,) of one frame's ``signals``, checked (length, finite), read with the recapture
        reconstructor while the controller has asked for the recapture mode. ``out``: a float32 array ``(n_act,)``
        to write it into (a real-time computer's loop: nothing is allocated)."""
        s = np.asarray(signals)
        expected = self.model.n_signals
        rec = self.model.recapture_reconstructor
        if self._recapture and rec is not None:
            expected = rec.shape[1]
        if s.shape != (expected,):
            raise SignalError(f"signals: expected {expected} values, got shape {s.shape}")
        if not all_finite(s):
            raise SignalError("signals: hold NaN or infinite values (the sensor, or its read-out?); nothing sent")
        if out is not None and s.dtype != np.float32:  # the reconstructor is float32: the signals are read as such
            if self._signals32 is None or self._signals32.shape != s.shape:
                self._signals32 = np.zeros(s.shape, np.float32)
            np.copyto(self._signals32, s, casting="same_kind")
            s = self._signals32
        return self.model.observe(s, recapture=self._recapture and rec is not None, out=out)

    def step(self, signals: np.ndarray) -> np.ndarray:
        """One frame: the sensor's ``signals`` -> the absolute command to send now (a new array)."""
        return self.step_observation(self.observe_signals(signals))

    def step_observation(self, observation: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """One frame from the observation ``o_t`` ((n_act,), command units) instead of the signals. ``out``: a float64
        array ``(n_act,)`` for the command (else a new one is returned).

        The law is handed the observation's image in a buffer of this controller's, and :attr:`action` is the law's
        own array: both are the frame's, valid until the next (a law that keeps its input copies it)."""
        o = np.asarray(observation, dtype=np.float32)
        if o.shape != (self.model.n_actuators,):
            raise SignalError(f"observation: expected {self.model.n_actuators} values, got shape {o.shape}")
        if not all_finite(o):
            raise SignalError("observation: holds NaN or infinite values (the signals, or the reconstructor?); "
                              "nothing sent")
        self.observation = o
        grid = self.model.grid
        self._gather.image(o, self._image)  # (the image's other pixels stay zero)
        self.action = action = self.law.act(self._image)
        increment = self._increment_of(np.asarray(action))
        if not all_finite(increment):
            raise DivergedLaw(f"{self.name}: its increment holds NaN or infinite values (a diverged law?); nothing "
                              "sent, the command stays")
        command = self.stage.apply(increment, out)
        if self._told is not None:  # a law that follows the mirror (the EOF's command track) hears what was sent
            self._told(grid.to_image(command))
        self._recapture = self.modulation_request
        return command


class IntegratorController(LoopController):
    """The classical integrator ``v_t = leak v_{t-1} + g R s_t``."""

    def __init__(self, model: LoopModel, gain: float, command: np.ndarray | None = None) -> None:
        super().__init__(model, Integrator(gain), command)
        self.gain = float(gain)


class ModalIntegratorController(LoopController):
    """An integrator with one gain per controlled mode: ``v_t = leak v_{t-1} + K diag(g) A R s_t``."""

    def __init__(self, model: LoopModel, gains: np.ndarray, command: np.ndarray | None = None) -> None:
        super().__init__(model, ModalIntegrator(ModalBasis.of(model), gains), command)


class EOFController(LoopController):
    """The EOF predictor (Guyon & Males 2017) on the model's controlled modes: a linear filter of the last
    ``history`` pseudo-open-loop coefficient vectors predicts them ``delay`` frames ahead, refitted from a rolling
    buffer. ``predictor``: a fitted :class:`~po4ao.control.eof.LinearPredictor` (``fit_predictor`` or
    ``search_predictor`` on a recorded integrator loop, :func:`po4ao.tuning.record_pol`; or
    :func:`po4ao.tuning.tune_eof`, which searches the history and the regulariser and picks the predictive gain on
    the loop), or None to start as the integrator and fit from the buffer.

    ``supervisor``: the predictor runs under the supervisor PO4AO runs under (:class:`~po4ao.SupervisorConfig`): it
    never sends a non-finite or divergent command; on a trip the integrator of ``gain`` drives, and every refit is
    a new version that goes on probation against the integrator. Its refits are scored first: one that does not
    predict better on held-out frames than the integrator corrects is refused. ``level``: the integrator's mean
    observed power measured before (unit^2), so a tuned filter may drive from the start; without it the integrator
    drives until the supervisor has measured it (``2 reference_frames``, 600 frames by default), then the filter goes
    on probation. ``supervisor=None``: the bare filter, unwatched (refits unchecked too). ``vibration``: a
    vibration-aware Kalman predictor of the first modes (:class:`~po4ao.control.vibration.VibrationPredictor`,
    ``VibrationPredictor.identified`` on a POL record): the filter sees tip and tilt without their lines, and the
    lines predicted are added to its prediction."""

    def __init__(self, model: LoopModel, predictor: LinearPredictor | None, gain: float, predictive_gain: float = 1.0,
                 refit_every_frames: int = 500, buffer_frames: int = 5000, neighbours: int = 0, history: int = 2,
                 bootstrap_frames: int = 0, command: np.ndarray | None = None, regularization: float = 1e-2,
                 supervisor: SupervisorConfig | None = DEFAULT_SUPERVISOR, level: float | None = None,
                 vibration: VibrationPredictor | None = None) -> None:
        law = EOFLaw(ModalBasis.of(model), predictor, gain, model.delay_frames, model.leak, refit_every_frames,
                     buffer_frames, neighbours, history=history, regularization=regularization,
                     predictive_gain=predictive_gain, bootstrap_frames=bootstrap_frames, vibration=vibration)
        self.eof = law
        if supervisor is None:
            super().__init__(model, law, command)
            return
        law.check_refits = True
        super().__init__(model, SupervisedEOF(law, model, supervisor, level), command)
