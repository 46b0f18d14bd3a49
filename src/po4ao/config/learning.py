"""PO4AO's hyper-parameters (the paper's Table 1), how and where it runs, and the safety supervisor's settings."""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import ClassVar

from po4ao.config.bounds import (
    MIN_GAIN,
    MIN_RATE,
    MIN_SHARE,
    _bounds,
    _check,
    _finite,
    bounded,
)


@dataclass(frozen=True)
class PO4AOConfig:
    """PO4AO hyper-parameters (paper Tables 1 and 2, section 6.2)."""

    RENAMED: ClassVar[dict[str, str]] = {"warmup_noise_nm": "warmup_noise"}
    """Earlier field names, still read (a checkpoint's config, an older file or ``--set`` line)."""

    history_obs: int = bounded(15, low=1, high=256)
    """k: past observations in the state."""
    history_act: int = bounded(15, low=1, high=256)
    """m: past actions in the state."""
    ensemble_size: int = bounded(5, low=1, high=64)
    """Dynamics models in the ensemble."""
    filters: int = bounded(32, low=1, high=1024)
    """Convolution filters per hidden layer."""
    layers: int = bounded(3, low=2, high=32)
    """Convolution layers (3x3, padding 1)."""
    leaky_slope: float = bounded(0.01, low=0, high=1)
    """Negative slope of the Leaky ReLU."""
    planning_horizon: int = bounded(4, low=1, high=64)
    """H: model steps the policy is optimised over."""
    episode_frames: int = bounded(500, low=1, high=10**6)
    """T: frames per episode."""
    warmup_episodes: int = bounded(10, low=0, high=10**4)
    """Episodes of integrator plus binary noise before the policy takes over."""
    warmup_noise: float = bounded(40.0, low=0, high=1e4, unit=" (the loop's unit)")
    """Binary exploration noise in the first warm-up episode, per actuator before projection, in the loop's command
    unit (nm of optical path on our benches: the default is for them; a loop in another unit sets its own); it falls
    linearly to zero in the last warm-up episode."""
    dynamics_iterations: int = bounded(15, low=1, high=10**6)
    """Adam steps on the dynamics per episode."""
    policy_iterations: int = bounded(10, low=1, high=10**6)
    """Adam steps on the policy per episode."""
    handover_dynamics_iterations: int = bounded(300, low=0, high=10**6)
    """Extra Adam steps on the dynamics after the last warm-up episode, before the policy takes over."""
    handover_policy_iterations: int = bounded(150, low=0, high=10**6)
    """Extra Adam steps on the policy after the last warm-up episode."""
    batch_size: int = bounded(32, low=1, high=65536)
    """Mini-batch size."""
    grad_clip: float = bounded(1.0, low=0, high=1e6)
    """Gradient-norm clip of the dynamics updates (0 = off)."""
    dynamics_lr: float = bounded(1e-3, low=MIN_RATE, high=10)
    """Adam learning rate of the dynamics."""
    policy_lr: float = bounded(1e-3, low=MIN_RATE, high=10)
    """Adam learning rate of the policy."""
    action_penalty: float = bounded(0.0, low=0, high=1e6)
    """Weight of ||a||^2 in the policy loss (0 = off, as in the paper)."""
    capacity_episodes: int = bounded(0, low=0, high=10**6)
    """Keep only this many newest episodes in the data set (0 = keep everything, the paper's ever-growing data set, for a
    training on a bench; the learner fed by telemetry, ``po4ao learn``, which runs without end, then keeps its newest
    20). After a change of conditions a bounded data set recovers sooner: measured on ``small`` after a change of
    winds, 5 episodes got back in 2,500 frames, everything (15 episodes of the old winds) in 3,000."""
    policy_base: str = bounded("integrator", choices=("integrator", "none"))
    """``integrator``: the policy is the tuned integrator plus a learned, KL-projected correction,
    ``pi(s) = P(g o_t + F(s))`` with ``F`` starting at zero, so an untrained policy is the integrator;
    ``none``: ``pi(s) = P F(s)`` from scratch, as written in the paper."""
    disagreement_penalty: float = bounded(1.0, low=0, high=1e6)
    """Weight of the ensemble's disagreement (variance across members of the predicted ``o_{t+1}``) in the
    policy loss; it keeps the policy where the models agree, i.e. near the data (0 = off)."""
    validation_fraction: float = bounded(0.1, low=MIN_SHARE, high=0.5, high_open=True)
    """Share of each episode's windows held out from fitting: the validation loss and the hand-over check."""
    dynamics_input: str = bounded("pol", choices=("pol", "state"))
    """``pol``: the calibrated loop is built into the dynamics models, ``o_{t+1} = o_t - a_{t+1-d} + Δp``, and
    the networks predict the pseudo-open-loop increment ``Δp`` from the POL increments in the state and the
    newest observation (identifiable whatever the controller that made the data); ``state``: the networks
    read the raw state and action, as in the paper (see :class:`~po4ao.control.po4ao.DynamicsEnsemble`)."""
    rollout_noise: bool = True
    """In the policy's model rollout, the observation fed into the next state is the ensemble mean plus
    Gaussian noise with the per-actuator variance of the models' held-out error (photon noise and what the
    models cannot predict), so the policy trains on states as noisy as the bench's (false: the mean alone)."""
    handover_margin: float = bounded(0.02, low=0, high=1, high_open=True)
    """A policy version is offered to the loop only if its predicted residual power over the planning horizon,
    on held-out windows, is below ``(1 - margin)`` times the integrator's through the same models."""
    objective: str = bounded("model", choices=("model", "euclidean"))
    """The residual power the policy minimises through the model: ``model`` (in the loop model's inner product,
    the mean square over the pupil of the residual's mirror shape for our bench) or ``euclidean`` (the paper's
    ``||o||^2`` over the actuators). The two agree where actuator values weigh like optical path; where they do not
    (a basis whose poorly seen modes move little optical path per unit command), a policy minimising the Euclidean
    power trades the optical path for the noise of those modes: measured on a loop with a hexagonal mirror and a
    Shack-Hartmann sensor, 0.5x the integrator's Euclidean power and 3.5x its true residual power."""
    def __post_init__(self) -> None:
        _finite(self, "po4ao")
        _bounds(self, "po4ao")
        _check(self.episode_frames > max(self.history_obs, self.history_act) + self.planning_horizon,
               "po4ao.episode_frames", "must exceed max(history_obs, history_act) + planning_horizon")


@dataclass(frozen=True)
class RuntimeConfig:
    """How and where PO4AO runs, not what it is (that is :class:`PO4AOConfig`, the paper's Table 1): the devices,
    whether the rounds train in a learner process beside the loop, its threads and restarts, a simulated loop's
    time scale. A checkpoint may be resumed or evaluated with other values."""

    device: str = "auto"
    """Where the networks train: ``auto`` (the first CUDA device if torch sees one, else the CPU), ``cpu``,
    ``cuda`` or ``cuda:N``. The data set lives there too."""
    inference_device: str = "cpu"
    """Where the policy runs in the loop (``auto``, ``cpu``, ``cuda[:N]``; ``same``: the training device). The CPU
    by default: at batch 1 a small network's step is latency-bound, and a CUDA launch costs tens of microseconds."""
    concurrent: bool = False
    """Train beside the loop, in a learner process, instead of between its frames (the loop never waits for a
    round: the frames that pass while one trains are driven by the previous version)."""
    learner_threads: int = bounded(1, low=1, high=256)
    """torch and BLAS threads of the learner process (``concurrent``)."""
    learner_restarts: int = bounded(3, low=0, high=1000)
    """Times a learner process that died is started again, at the next episode, from the last round received."""
    learner_nice: int = bounded(19, low=0, high=19)
    """The niceness of the streamed loop's learner process (``po4ao control --numpy-frame``): 19, the lowest
    priority, lets the bench and the controller run first on cores the learner shares with them."""
    learner_cpus: tuple[int, ...] = ()
    """The CPUs the streamed loop's learner process may run on (empty: every CPU). Give it cores the loop does not
    use (``po4ao hil --realtime-cpus``), so that its training never shares a core with the frame."""
    time_scale: float = bounded(1.0, low=0.01, high=1e4)
    """A simulated loop only (``concurrent``): its clock runs this many times slower than the loop's frame rate
    while charging the learner's time (2: a second of training costs half ``loop.frame_rate_hz`` frames)."""

    def __post_init__(self) -> None:
        _finite(self, "runtime")
        _bounds(self, "runtime")
        for name, extra in (("device", ""), ("inference_device", "|same")):
            value = getattr(self, name)
            _check(isinstance(value, str) and re.fullmatch(r"auto|cpu|cuda(:\d{1,2})?" + extra, value) is not None,
                   f"runtime.{name}", f"must be auto, cpu, cuda or cuda:N{', same' if extra else ''}; got {value!r:.40}")
        _check(isinstance(self.concurrent, bool), "runtime.concurrent", "must be true or false")
        _check(all(type(c) is int and 0 <= c < 4096 for c in self.learner_cpus) and len(set(self.learner_cpus))
               == len(self.learner_cpus), "runtime.learner_cpus", "must be distinct CPU numbers in [0, 4096)")


@dataclass(frozen=True)
class SupervisorConfig:
    """The safety supervisor between a learned controller and the mirror: it watches every frame and hands
    the loop to the integrator, in the same frame, when the learned controller misbehaves."""

    enabled: bool = True
    """Arm the supervisor (off: the policy drives unchecked once offered, as in the paper)."""
    reference_frames: int = bounded(300, low=1, high=10**7)
    """Integrator level: mean observed residual power (in the loop model's inner product) over the last this many
    frames the plain integrator drove (a run's own frames count once there are ``probation_frames`` of them; until
    then a level primed from training, if any)."""
    ema_frames: int = bounded(20, low=1, high=10**7)
    """Time constant (frames) of the running residual power compared with the integrator level."""
    trip_ratio: float = bounded(2.0, low=1, high=1e6, low_open=True)
    """Trip when the running residual power exceeds this multiple of the integrator level."""
    spike_ratio: float = 25.0
    """Trip when one frame's residual power exceeds this multiple of the integrator level."""
    # ratios whose zero is refused: under 0.01 the supervisor trips on every frame
    action_ratio: float = bounded(5.0, low=MIN_SHARE, high=1e6)
    """Trip when a proposed action's RMS exceeds this multiple of the integrator level's RMS."""
    stroke_fraction: float = bounded(0.9, low=MIN_SHARE, high=1)
    """Trip when a proposed command would take an actuator beyond this share of the stroke."""
    command_ratio: float = bounded(2.0, low=1, high=1e6, low_open=True)
    """Trip when the command's RMS exceeds this multiple of its RMS while the integrator drove. This catches
    a command walking off in a direction the sensor sees poorly (a pyramid's optical gain collapses at large
    residuals, so the observed power alone can stay low while the true residual grows). A stroke trip puts the
    mirror back on the last good command if there is a fresh one it has walked off from (``restore_frames``), hands
    over bumpless if a fresh good command vouches for the mirror's own, else flattens the mirror and closes the loop
    again (a mirror walked towards its stroke is not a state the integrator is known to hold); every other trip
    hands over bumpless, unless the mirror is restored."""
    probation_frames: int = bounded(100, low=1, high=10**7)
    """A newly offered policy drives this many frames on probation before it is accepted."""
    probation_ratio: float = bounded(1.05, low=MIN_SHARE, high=1e6)
    """Probation passes if the policy's mean residual power is at most this multiple of the integrator level."""
    holdoff_frames: int = bounded(250, low=1, high=10**7)
    """After a trip of an accepted policy, the integrator drives at least this long (doubling with every
    further trip of the same version) before the policy is given back, unless a new version is offered."""
    restore_frames: int = bounded(10, low=0, high=10**4)
    """On a trip, put the mirror back on the last *good* command if that is at most this many frames old and
    the command has walked off from it (``restore_ratio``); 0: never (every trip but the stroke's hands over
    bumpless). Good: its measurement had at most ``trip_ratio`` times the integrator level, and it was reached
    from the previous good command by a usual move. A few frames of large learned actions can leave the
    residual beyond what the integrator recaptures (a non-modulated pyramid's linear range is small:
    ``benchmarks/trip_recovery.py``); undoing them takes one frame. Beyond this age the turbulence has moved
    on and the old command is no better."""
    restore_ratio: float = bounded(2.0, low=1, high=1e6)
    """A move is *usual* if its RMS is at most this multiple of the RMS by which the plain integrator's own
    command moves over as many frames (the turbulence's share of a change). A restore from a command the
    present one has not walked off from would cost more in temporal error than the learned actions did."""
    recover_lost: bool = True
    """Judge the loop while the fallback drives: when the observed power, the frame's and its running mean (time
    constant ``ema_frames``), stays above ``trip_ratio`` times the integrator's level, or an actuator at
    ``stroke_fraction`` of the stroke,
    for ``lost_frames`` frames in a row, the loop is lost (the integrator cannot bring it back: measured on a
    coarse-pitch 8 m bench, a walk-off to 1.1 um stayed there for 1500 frames). The mirror is flattened and the
    loop closed again (with ``recapture_frames`` of the modulated pyramid where set), and the integrator's level is
    measured anew."""
    recapture_frames: int = bounded(0, low=0, high=10**5)
    """Close a lost loop again with the sensor's recapture mode (0: with the sensor as it is): the mirror is
    flattened and an integrator at ``recapture_gain`` closes the loop with the pyramid modulated
    (``loop.bootstrap_modulation_*``, its own interaction matrix) for this many frames; then the modulation goes
    off and the fallback drives. What a real non-modulated pyramid does when it has lost its loop (it does not
    close from a flat mirror); needs ``wfs.kind: pyramid``. Also judges the command's modes (``lost_ratio``)."""
    recapture_gain: float = bounded(0.5, low=MIN_GAIN, high=2)
    """The integrator gain of a recapture, on the modulated pyramid."""
    level_window_every: int = bounded(0, low=0, high=10**6)
    """In training, every this many episodes after the warm-up the plain integrator drives the first
    ``reference_frames`` frames of the episode, so that its level is measured anew (0: never; the level is then the
    one measured when the integrator last drove). For conditions that drift (the seeing over a long training on
    sky); on a simulator's stationary turbulence the level does not drift: on ``small`` the replayed integrator's
    observed power varied by 5 % (CV) episode to episode around the level measured at the hand-over."""
    lost_ratio: float = bounded(2.0, low=1, high=1e6, low_open=True)
    """The loop counts as lost when, for ``lost_frames`` frames in a row under the fallback, the command's
    controlled KL coefficients, squared and each in units of its mean square while the plain integrator held the
    loop, average beyond this (about 1 while the loop holds: 1.16-1.37 measured on ``vlt``). A lost
    non-modulated pyramid reads a residual of the usual size (its signal saturates): what leaves its range is
    the mirror's command."""
    lost_frames: int = bounded(50, low=1, high=10**5)
    """Frames in a row the command must stay beyond ``lost_ratio`` before a recapture."""

    def __post_init__(self) -> None:
        _finite(self, "supervisor")
        _bounds(self, "supervisor")
        _check(self.trip_ratio <= self.spike_ratio <= 1e6, "supervisor.spike_ratio",
               f"must be in [supervisor.trip_ratio, 1e6], got {self.spike_ratio:g}")
