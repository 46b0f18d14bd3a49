"""Trials on observations: the integrator gain, a pseudo-open-loop record, the modal gains, on any loop.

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

from po4ao.config import Config, ModalIntegratorConfig
from po4ao.control.base import Controller
from po4ao.control.controllers import DivergedLaw, LoopController
from po4ao.control.integrator import Integrator
from po4ao.control.modal import CommandTrack, ModalBasis
from po4ao.control.modal_integrator import ModalIntegrator, mode_groups, optimal_group_gains
from po4ao.loop import AOLoop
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
