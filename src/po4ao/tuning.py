"""Tuning on observations: the integrator gain, the modal gains and the EOF predictor, on any loop.

Every score here is what a real-time computer can measure: the mean observed residual power over the last two
thirds of a trial (the first third is the transient), in the loop model's inner product (``o^T W o``: for our bench
the mean square over the pupil of the observed residual's mirror shape; :meth:`~po4ao.loop.LoopModel.power`), and
whether the trial stayed stable. On a
replayable loop (a simulator) every candidate is tried from the same realisation, so their scores differ by the
controller only; on a loop that cannot be rewound (a bench) the trials follow one another on the loop as it runs.
No true residual is read: a simulator's truth is for reports.

The integrator gain is searched upwards until the score's minimum is bracketed or the loop turns unstable, so
that no learned controller is measured against an under-tuned integrator (:func:`gain_search`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from tqdm import tqdm

from po4ao.config import Config, EOFConfig, ModalIntegratorConfig, SupervisorConfig
from po4ao.control.base import Controller
from po4ao.control.controllers import DEFAULT_SUPERVISOR, DivergedLaw, LoopController
from po4ao.control.eof import EOFLaw, LinearPredictor, held_out_integrator_power, held_out_vibration, search_predictor
from po4ao.control.eof_supervised import SupervisedEOF
from po4ao.control.integrator import Integrator
from po4ao.control.modal import CommandTrack, ModalBasis
from po4ao.control.modal_integrator import ModalIntegrator, mode_groups, optimal_group_gains
from po4ao.control.vibration import VibrationPredictor
from po4ao.loop import AOLoop, LoopModelError
from po4ao.run.frames import Frame, loop_of, run_frames

GAINS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8)
"""The integrator gains :func:`gain_search` tries first (then upwards, until the optimum is bracketed)."""

GROWTH = 2.0
"""A trial is unstable when the mean observed power of its last third is more than this times that of the first
third of its scored frames (the loop diverging), or when it produced a non-finite value."""
ABORT_RATIO = 10.0
"""A trial is stopped as unstable once its observed power, averaged over ``ABORT_FRAMES`` frames, exceeds this times
the best score so far: on a bench, an unstable gain is not left to run its whole window."""
ABORT_FRAMES = 20
GAIN_STEP = 1.15
"""Beyond the candidate list, the gain search goes up in steps of this factor."""
MAX_GAIN = 2.0
GAIN_MARGIN = 1.1
"""The chosen gain is at most the lowest unstable gain tried over this (a gain margin of 1.1, 0.8 dB): tuned for the
least residual, as a comparison needs, yet not at the edge, where the evaluation's other turbulence realisation (and
on sky the pyramid's changing optical gain) could tip it over. The edge is located to within one bisection of the
ladder's step (about 7 %)."""


@dataclass
class Trial:
    score: float
    """Mean observed power over the scored frames (unit^2, the model's inner product); inf if unstable."""
    stable: bool
    frames: int


class Trials:
    """Runs candidate controllers for a score on ``loop``: each from ``seed``'s realisation on a replayable loop,
    one after the other on the loop as it runs otherwise (the first starts the loop). Each trial steps a
    :class:`~po4ao.control.controllers.LoopController` through the one frame path (:func:`po4ao.run.frames.run_frames`)."""

    def __init__(self, loop: AOLoop, seed: int | None) -> None:
        self.loop, self.seed = loop_of(loop), seed
        self.replay = bool(getattr(self.loop, "replayable", False))
        self.signals: np.ndarray | None = None

    def run(self, controller: Controller, frames: int, skip: int | None = None,
            abort_above: float | None = None) -> Trial:
        loop = self.loop
        signals = loop.reset(seed=self.seed) if self.replay or self.signals is None else self.signals
        ctl = LoopController(loop.model, controller)
        ctl.reset(loop.command)  # a controller that follows the mirror starts from its command
        skip = frames // 3 if skip is None else skip
        powers: list[float] = []
        unstable = [False]

        def score(f: Frame) -> None:
            powers.append(f.power)
            self.signals = f.signals  # a loop that cannot be rewound goes on from here

        def stop(f: Frame) -> bool:
            t = len(powers) - 1
            if abort_above is not None and t >= skip + ABORT_FRAMES \
                    and np.mean(powers[-ABORT_FRAMES:]) > ABORT_RATIO * abort_above:
                unstable[0] = True
            return unstable[0]

        try:
            self.signals = run_frames(loop, ctl, frames, signals, hook=score, stop=stop)
        except DivergedLaw:  # nothing was sent
            unstable[0] = True
        scored = np.asarray(powers[skip:])
        stable = not unstable[0] and scored.size >= 3 and bool(np.all(np.isfinite(scored)))
        if stable:
            third = max(scored.size // 3, 1)
            stable = float(np.mean(scored[-third:])) <= GROWTH * float(np.mean(scored[:third]))
        return Trial(float(np.mean(scored)) if stable else math.inf, stable, len(powers))


@dataclass
class GainSearch:
    """What :func:`gain_search` tried and chose."""

    gain: float
    scores: dict[float, float] = field(default_factory=dict)
    """Mean observed power (unit^2) of every gain tried; inf for an unstable one."""
    unstable_from: float | None = None
    """The lowest gain tried that was unstable (None: none was)."""
    bracketed: bool = False
    """Whether the score rose twice in a row past its minimum (the optimum is inside the range tried)."""
    margin: float = GAIN_MARGIN

    def describe(self) -> dict[str, Any]:
        return {"gain": self.gain, "scores": {f"{g:g}": s for g, s in self.scores.items()},
                "unstable_from": self.unstable_from, "bracketed": self.bracketed, "gain_margin": self.margin,
                "score": "mean observed residual power (unit^2, in the loop model's inner product) over the last two "
                         "thirds of each trial"}


def gain_search(loop: AOLoop, candidates: Sequence[float] = GAINS, frames: int = 300, *, seed: int | None = None,
                progress: bool = False, step: float = GAIN_STEP, max_gain: float = MAX_GAIN,
                margin: float = GAIN_MARGIN) -> GainSearch:
    """The integrator gain of least observed residual power on ``loop``, searched upwards: ``frames`` frames per
    trial, from ``seed``'s realisation on a replayable loop (a simulator), one after the other on a live loop.

    The candidates are tried in increasing order; then, while the score's minimum is not bracketed (two rises in
    a row after it), the gain goes on up in steps of ``step`` to at most ``max_gain``. A gain whose trial is
    unstable ends the search, after one more trial half way (geometrically) from the last stable gain. The choice is
    the best-scoring stable gain at most ``unstable_from / margin``; when the score was still falling at the largest
    such gain tried, the limit itself is tried too.
    """
    gains = sorted({float(g) for g in candidates})
    if not gains or gains[0] <= 0:
        raise ValueError(f"candidates: need positive gains, got {list(candidates)}")
    if not 10 <= int(frames) <= 10**6:
        raise ValueError(f"frames: must be in [10, 1e6], got {frames}")
    trials = Trials(loop, seed)
    result = GainSearch(gain=gains[0], margin=margin)
    best, rises = math.inf, 0
    bar = tqdm(desc="gain search", disable=not progress, leave=False)

    def trial_at(gain: float) -> Trial:
        trial = trials.run(Integrator(gain), frames, abort_above=best if math.isfinite(best) else None)
        bar.update()
        result.scores[gain] = trial.score
        return trial

    g = gains[0]
    i = 0
    while True:
        trial = trial_at(g)
        if not trial.stable:
            result.unstable_from = g
            stable = [k for k, v in result.scores.items() if math.isfinite(v)]
            if stable:  # locate the edge better: one trial half way (geometrically) from the last stable gain
                mid = round(math.sqrt(max(stable) * g), 3)
                if max(stable) < mid < g and not trial_at(mid).stable:
                    result.unstable_from = mid
            break
        if trial.score < best:
            best, rises = trial.score, 0
        else:
            rises += 1
            if rises >= 2:
                result.bracketed = True
                break
        i += 1
        if i < len(gains):
            g = gains[i]
        elif g < max_gain:
            g = min(max_gain, round(g * step, 3))
        else:
            break
    limit = math.inf if result.unstable_from is None else result.unstable_from / margin
    allowed = {k: v for k, v in result.scores.items() if math.isfinite(v) and k <= limit}
    if allowed and math.isfinite(limit):
        top = max(allowed)
        edge = round(limit, 3)
        if min(allowed, key=lambda k: allowed[k]) == top and top < edge <= limit:
            # the score still fell at the largest gain the margin allows: try the margin's limit itself
            trial = trial_at(edge)
            if trial.stable:
                allowed[edge] = trial.score
    bar.close()
    if not allowed:
        raise ValueError(f"gain search: no stable integrator gain at most {limit:g} (the lowest unstable, "
                         f"{result.unstable_from:g}, over the margin {margin:g}) among {sorted(result.scores)}; give "
                         "lower candidates")
    result.gain = min(allowed, key=lambda k: allowed[k])
    return result


def observed_score(loop: AOLoop, controller: Controller, seed: int | None, frames: int,
                   skip: int | None = None) -> float:
    """Mean observed residual power over ``frames`` after the first ``skip`` (default: a third), from ``seed``'s
    realisation on a replayable loop (else on the loop as it runs); inf if the trial was unstable."""
    return Trials(loop, seed).run(controller, frames, skip).score


def record_pol(loop: AOLoop, seed: int | None, gain: float, frames: int, progress: bool = False) -> np.ndarray:
    """(frames, n_modes) pseudo-open-loop coefficients (command units) of an integrator loop of gain ``gain``, from
    ``seed``'s realisation (a bench: from now)."""
    loop = loop_of(loop)
    model = loop.model
    basis = ModalBasis.of(model)
    signals = loop.reset(seed=seed)
    track = CommandTrack(model.delay_frames, model.leak, basis.n_modes)
    track.initial = basis.coefficients(model.grid.to_image(loop.command))  # flat, or the bootstrap fit
    track.reset()
    pol = np.empty((frames, basis.n_modes))

    def record(f: Frame) -> None:
        c = basis.coefficients(model.grid.to_image(f.observation))
        pol[f.index - 1] = track.pol(c)
        track.push(gain * c)  # the integrator's action, g * o, in modes

    ctl = LoopController(model, Integrator(gain), loop.command)
    run_frames(loop, ctl, frames, signals, hook=record, progress=progress, desc="recording the integrator")
    return pol


@dataclass
class DelayCheck:
    """What :func:`delay_check` measured: the loop's declared delay and the one its response says."""

    declared: int
    measured: int
    response: dict[int, float]
    """For each lag k (frames): the observation's response to a command dither sent k frames before (the mean over
    the controlled modes of ``-<c(o_t) - c(o_{t-1}), w_{t-k}> / <w^2>``: the mode's optical gain at the loop's delay,
    0 before it, causally)."""

    @property
    def agrees(self) -> bool:
        return self.measured == self.declared

    def describe(self) -> dict[str, Any]:
        return {"declared": self.declared, "measured": self.measured, "agrees": self.agrees,
                "response": {str(k): v for k, v in self.response.items()}}


class _Dithered:
    """The integrator plus a white dither of ``amplitude`` (command units, each controlled mode, +-1 draws) on its
    increments; ``dither`` records what was sent."""

    name = "dithered integrator"

    def __init__(self, basis: ModalBasis, gain: float, amplitude: float, frames: int, seed: int) -> None:
        self.basis, self.integrator = basis, Integrator(gain)
        self.dither = amplitude * np.random.default_rng(seed).choice([-1.0, 1.0], size=(frames, basis.n_modes))
        self.t = 0

    def reset(self) -> None:
        self.integrator.reset()
        self.t = 0

    def act(self, obs: np.ndarray) -> np.ndarray:
        w = self.dither[min(self.t, len(self.dither) - 1)]
        self.t += 1
        return np.asarray(self.integrator.act(obs), dtype=np.float32) + self.basis.image(w)

    def observe(self, obs: np.ndarray, action: np.ndarray) -> None:
        pass


def delay_check(loop: AOLoop, gain: float, frames: int = 1000, *, amplitude: float | None = None,
                seed: int | None = None, max_lag: int = 6) -> DelayCheck:
    """The loop's delay, measured: the integrator of ``gain`` drives ``frames`` frames with a small white dither on
    its increments (``amplitude`` in command units on every controlled mode; default a fifth of the observed RMS per
    mode over the first 100 frames), and the observation's change is correlated with the dither sent k frames
    before. A command acts first ``delay_frames`` frames after the measurement it answers, so the response is 0
    below the delay (causally), the mode's optical gain at it, and the integrator's correction of it after: the
    measured delay is the lag of the largest response.

    The pseudo-open-loop reconstruction of the EOF needs the loop's real delay: measured on the foreign loop, the
    online EOF diverged with the delay declared one frame off either way, where the integrator held."""
    loop = loop_of(loop)
    model = loop.model
    basis = ModalBasis.of(model)
    if not 200 <= int(frames) <= 10**6:
        raise ValueError(f"frames: must be in [200, 1e6], got {frames}")
    if not 1 <= int(max_lag) <= 64:
        raise ValueError(f"max_lag: must be in [1, 64], got {max_lag}")
    obs = np.empty((frames, basis.n_modes))

    def record(f: Frame) -> None:
        obs[f.index - 1] = basis.coefficients(model.grid.to_image(f.observation))

    signals = loop.reset(seed=seed)
    if amplitude is None:
        signals = run_frames(loop, LoopController(model, Integrator(gain), loop.command), 100, signals, hook=record)
        amplitude = 0.2 * float(np.sqrt(np.mean(obs[50:100] ** 2)))
    if not (math.isfinite(amplitude) and amplitude > 0):
        raise ValueError(f"amplitude: must be a positive number of command units, got {amplitude}")
    law = _Dithered(basis, gain, amplitude, frames, 0 if seed is None else int(seed))
    run_frames(loop, LoopController(model, law, loop.command), frames, signals, hook=record)
    change = np.diff(obs, axis=0)  # change[t - 1] = c_t - c_{t-1}
    w = law.dither
    skip = frames // 10
    response = {}
    for k in range(1, max_lag + 1):
        # frame t's change against the dither of frame t - k (the increment sent after o_{t-k})
        t = np.arange(max(skip, k), frames)
        response[k] = float(-np.mean(np.sum(change[t - 1] * w[t - k], axis=1)) / (amplitude**2 * basis.n_modes))
    measured = max(response, key=lambda k: response[k])
    return DelayCheck(model.delay_frames, measured, response)


def steady(pol: np.ndarray) -> np.ndarray:
    """A record without its first tenth: the loop closing from open loop, where the pyramid's optical gain is
    far below its closed-loop value and the POL coefficients are wrong."""
    return pol[pol.shape[0] // 10:]


def warmup_frames(cfg: Config) -> int:
    """PO4AO's warm-up budget: the frames every tuned classical controller may record first."""
    return cfg.po4ao.warmup_episodes * cfg.po4ao.episode_frames


def tune_modal_integrator(loop: AOLoop, cfg: Config, seed: int | None, gain: float, pol: np.ndarray | None = None,
                          progress: bool = False) -> tuple[ModalIntegrator, dict[str, Any]]:
    """Per-group gains by replay on the record, then the gain vector's scale by trials on the loop (the uniform
    integrator at ``gain`` is one of the candidates, so the result is never worse there)."""
    mc: ModalIntegratorConfig = cfg.modal_integrator
    basis = ModalBasis.of(loop.model)
    delay, leak = loop.model.delay_frames, loop.model.leak
    if pol is None:
        pol = record_pol(loop, seed, gain, warmup_frames(cfg), progress)
    pol = steady(pol)
    groups = mode_groups(basis.n_modes, mc.orders_per_group)
    replayed = optimal_group_gains(pol, groups, mc.gain_candidates, delay, leak)
    frames = cfg.eval.gain_search_frames
    candidates = {f"x{s:g}": np.minimum(replayed * s, 2.0) for s in mc.scale_candidates}
    candidates["uniform"] = np.full(basis.n_modes, float(gain))
    trials = Trials(loop, seed)
    scores = {k: trials.run(ModalIntegrator(basis, g), frames).score
              for k, g in tqdm(candidates.items(), desc="modal gains on the loop", disable=not progress, leave=False)}
    best = min(scores, key=lambda k: scores[k])
    ctrl = ModalIntegrator(basis, candidates[best], groups)
    info = {"replayed_group_gains": [float(replayed[groups == k][0]) for k in range(int(groups.max()) + 1)],
            "observed_scores": scores, "chosen": best, **ctrl.describe()}
    return ctrl, info


def tune_eof(loop: AOLoop, gain: float, settings: EOFConfig | None = None, *, seed: int | None = None,
             record_frames: int = 5000, trial_frames: int = 300, pol: np.ndarray | None = None,
             supervisor: SupervisorConfig | None = DEFAULT_SUPERVISOR, check_delay: bool = True,
             progress: bool = False) -> tuple[Controller, dict[str, Any]]:
    """The EOF predictor tuned on ``loop`` from observations alone: any :class:`~po4ao.loop.AOLoop`, ours or yours.

    An integrator of ``gain`` is recorded for ``record_frames`` frames (or ``pol``, such a record, is given:
    :func:`record_pol`); the history and the regulariser of ``settings`` (:class:`~po4ao.config.EOFConfig`) are
    chosen by the held-out prediction error on the record, and the filter is fitted on all of it, the rolling buffer
    starting with its last ``settings.buffer_frames`` frames. The predictive gain is then chosen by trials of
    ``settings.bootstrap_frames + trial_frames`` frames on the loop among ``settings.gain_candidates`` and the plain
    integrator (from ``seed``'s realisation on a replayable loop, one after the other on a live one). With
    ``settings.vibration_modes`` (default 2: tip and tilt), lines in those modes' record are identified and a
    vibration-aware Kalman filter predicts them (:mod:`po4ao.control.vibration`), if with it the EOF predicts the
    held-out frames better; then every predictive gain is tried with and without it on the loop (``chosen``:
    ``"1+vibration"``, for one), and the loop decides.

    Returns the law (for :class:`~po4ao.LoopController`) and what was tried: under ``supervisor`` (default on, the
    checks PO4AO runs under: :class:`~po4ao.control.eof_supervised.SupervisedEOF`, primed with the integrator trial's
    level), the bare :class:`~po4ao.control.eof.EOFLaw` with ``supervisor=None``, or the integrator itself if it
    scored best (the information says so).

    ``check_delay`` (default): first the loop's delay is measured (:func:`delay_check`); a loop whose delay is not
    the model's ``delay_frames`` is refused (:class:`~po4ao.loop.LoopModelError`), since a predictor fitted on the
    pseudo-open loop of a wrong delay diverges."""
    ec = settings if settings is not None else EOFConfig()
    loop = loop_of(loop)
    delay, leak = loop.model.delay_frames, loop.model.leak
    checked = delay_check(loop, gain, seed=seed) if check_delay else None
    if checked is not None and not checked.agrees:
        raise LoopModelError(
            f"loop_model.delay_frames: the model says {delay}, but the loop answers a command {checked.measured} "
            f"frames after the measurement it was computed from (a dithered integrator's response by lag: "
            + ", ".join(f"{k}: {v:.2f}" for k, v in checked.response.items())
            + "); the EOF's pseudo-open loop needs the loop's real delay: fix the model's delay_frames")
    if pol is None:
        pol = record_pol(loop, seed, gain, record_frames, progress)
    pol = steady(pol)
    predictor, scores = search_predictor(pol, delay, ec.history_candidates, ec.regularization_candidates,
                                         ec.validation_fraction, ec.neighbours)
    # each variant: (filter, its buffer, the vibration filter or None); "+vibration" where the record shows lines and
    # the EOF with the filter predicted the held-out frames better: then both go on trial on the loop
    variants: dict[str, tuple[LinearPredictor, np.ndarray, VibrationPredictor | None]] = {"": (predictor, pol, None)}
    vibration_info = None
    if ec.vibration_modes > 0:
        vibration, line_free, vibration_info = held_out_vibration(
            pol, min(scores.values()), delay, ec.history_candidates, ec.regularization_candidates,
            ec.validation_fraction, ec.neighbours, ec.vibration_modes, loop.model.frame_rate_hz,
            ec.vibration_max_lines, ec.vibration_threshold)
        if vibration is not None and line_free is not None:
            variants["+vibration"] = (line_free, vibration.clean(pol), vibration)
    basis = ModalBasis.of(loop.model)
    frames = ec.bootstrap_frames + trial_frames
    skip = ec.bootstrap_frames + trial_frames // 3
    trials = Trials(loop, seed)
    observed: dict[str, float] = {"integrator": trials.run(Integrator(gain), frames, skip).score}
    level = observed["integrator"] if math.isfinite(observed["integrator"]) else None

    def make(key: str, refit: bool = True) -> EOFLaw | SupervisedEOF:
        g, variant = key.split("+", 1)[0], key[len(key.split("+", 1)[0]):]
        filt, buffer, vib = variants[variant]
        law = EOFLaw(basis, filt, gain, delay, leak, ec.refit_every_frames if refit else 0, ec.buffer_frames,
                     ec.neighbours, predictive_gain=float(g), bootstrap_frames=ec.bootstrap_frames, vibration=vib)
        law.buffer.extend(buffer[-ec.buffer_frames:])
        if supervisor is None:
            return law
        law.check_refits = True
        return SupervisedEOF(law, loop.model, supervisor, level)

    keys = [f"{g:g}{variant}" for variant in variants for g in ec.gain_candidates]
    for key in tqdm(keys, desc="EOF gain on the loop", disable=not progress, leave=False):
        # scored with refits off: each candidate starts from the same filter and the same buffer
        observed[key] = trials.run(make(key, refit=False), frames, skip).score
    best = min(observed, key=lambda k: observed[k])
    if vibration_info is not None and vibration_info.get("used"):
        # the held-out frames preferred the filter; the loop has the last word
        vibration_info["used"] = best.endswith("+vibration")
        vibration_info["held_out_better"] = True
    # the integrator's residual over the same held-out frames under the same linear-sensor model
    integ = held_out_integrator_power(pol, gain, delay, leak, ec.validation_fraction)
    info: dict[str, Any] = {"held_out_error": scores, "held_out_integrator_power": integ,
                            "held_out_prediction_power": min(scores.values()), "observed_scores": observed,
                            "chosen": best, "supervised": supervisor is not None, "integrator_level": level,
                            "delay_check": checked.describe() if checked is not None else None,
                            "vibration_selection": vibration_info}
    if best == "integrator":
        return Integrator(gain), info
    ctrl = make(best)
    info.update(ctrl.describe())
    return ctrl, info
