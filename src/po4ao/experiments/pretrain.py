"""Pretraining PO4AO from recorded telemetry: the dynamics learned off-policy, before the loop is ever driven.

The paper's dynamics model is fitted on whatever data the loop produced; a bench that already has telemetry of its
integrator (an AOT file: :mod:`po4ao.run.aot`) can hand it over in place of part of the warm-up. The telemetry is
turned into the data set's episodes in exactly the conventions of a live training
(:class:`~po4ao.control.po4ao.algorithm.PO4AOTraining`):

* ``o_t = R s_t`` on the actuator grid's image (the controller's observation of frame t, command units);
* ``a_t = v_t - leak v_{t-1}``: the increment the command stage applied in answer to ``o_t`` (``v_{-1}`` the command
  on the mirror before frame 0; without it the record starts at frame 1). The delay is in the data, as live: ``a_t``
  acts from frame ``t + delay``, and the dynamics model learns it (or has it built in, ``dynamics_input = pol``);
* episodes of ``episode_frames`` actions, each ending on the observation the next one starts from; the raw units
  (the learner's scale is set from the first episode, as live, if the training has none yet).

The episodes **stay in the data set**, as episodes (each with its held-out windows and the members' bootstrap), so the
training goes on fitting them with its own; then one round per telemetry episode trains, as the warm-up would have
after each of its episodes, the last with the hand-over's extra iterations. The telemetry's loop model must be the
training's (grid, delay, controlled modes, leak, unit, reconstructor): another loop's data is refused naming the
field. :func:`pretrain_command` writes a checkpoint of a new training so pretrained that ``po4ao train --resume``
continues, with fewer warm-up episodes.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from po4ao.control.po4ao import EpisodeBuffer, PO4AOLearner
from po4ao.control.po4ao.buffer import Split
from po4ao.control.po4ao.checkpoint import loop_signature, write_checkpoint
from po4ao.control.po4ao.controller import PO4AOController
from po4ao.control.po4ao.state import TrainingState
from po4ao.errors import UserError
from po4ao.infra.io import atomic_write_text, check_output_dir
from po4ao.loop import LoopModel
from po4ao.run.aot import read_aot
from po4ao.run.telemetry import LoopTelemetry


class TelemetryMismatch(UserError, ValueError):
    """The telemetry was recorded on another loop than the training's; the message names the field."""


@dataclass
class PretrainResult:
    episodes: int
    """Telemetry episodes added to the data set."""
    frames: int
    """Transitions (an observation, its action and the next observation) they hold."""
    rounds: int
    validation_loss_before: list[float]
    """Held-out loss of each member on the telemetry's validation windows, before the rounds (normalised units)."""
    validation_loss_after: list[float]
    dynamics_loss: float
    """The last round's training loss."""
    policy_version: int
    seconds: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def check_model(recorded: LoopModel, model: LoopModel) -> None:
    """Refuse telemetry of a loop other than ``model``'s, naming the first field that differs."""

    def refuse(name: str, theirs: Any, ours: Any) -> TelemetryMismatch:
        return TelemetryMismatch(f"telemetry {name}: the recording's loop has {str(theirs)[:60]}, the training's "
                                 f"{str(ours)[:60]}")

    if recorded.grid != model.grid:
        raise refuse("grid", recorded.grid, model.grid)
    for name in ("delay_frames", "n_controlled", "leak", "unit", "n_signals"):
        if getattr(recorded, name) != getattr(model, name):
            raise refuse(name, getattr(recorded, name), getattr(model, name))
    a, b = recorded.reconstructor, model.reconstructor
    if not np.allclose(a, b, rtol=1e-4, atol=1e-6 * float(np.abs(b).max() or 1.0)):
        worst = float(np.abs(a - b).max() / (np.abs(b).max() or 1.0))
        raise refuse("reconstructor", f"another matrix (largest difference {worst:.2g} of the largest entry)",
                     "its own")
    sa, sb = loop_signature(recorded)["projection_signature"], loop_signature(model)["projection_signature"]
    if not np.allclose(sa, sb, rtol=1e-3, atol=1e-6):
        raise refuse("modal_basis", "controlled modes spanning another space", "its own")


def telemetry_episodes(telemetry: LoopTelemetry, model: LoopModel, episode_frames: int,
                       min_frames: int = 1) -> list[tuple[np.ndarray, np.ndarray]]:
    """The record as the data set's episodes ``(obs (L+1, ny, nx), act (L, ny, nx))`` of ``episode_frames`` actions
    (the last one shorter, kept if it has at least ``min_frames``), float32 images in command units."""
    grid = model.grid
    obs = telemetry.observations()
    v = telemetry.commands
    if telemetry.initial_command is not None:
        act = v - model.leak * np.vstack([telemetry.initial_command[None], v[:-1]])
    else:  # a_0 is unknown: the record starts at frame 1
        act, obs = v[1:] - model.leak * v[:-1], obs[1:]
    n = obs.shape[0] - 1  # transitions: every frame kept but the last has its next observation
    episodes = []
    for start in range(0, n, episode_frames):
        length = min(episode_frames, n - start)
        if length < min_frames:
            break
        episodes.append((grid.to_image(obs[start:start + length + 1]), grid.to_image(act[start:start + length])))
    return episodes


def dynamics_error(learner: PO4AOLearner, telemetry: LoopTelemetry, model: LoopModel,
                   episode_frames: int | None = None, max_windows: int = 1024) -> list[float]:
    """Each ensemble member's one-step prediction error (the dynamics loss, normalised units) on the last
    ``max_windows`` windows of ``telemetry`` (held-out data: nothing is fitted)."""
    cfg = learner.cfg
    held = EpisodeBuffer(cfg.history_obs, cfg.history_act, cfg.ensemble_size, device=learner.device)
    for i, (obs, act) in enumerate(telemetry_episodes(telemetry, model, episode_frames or cfg.episode_frames,
                                                      held.t_min + 1)):
        times = np.arange(held.t_min, act.shape[0])  # every window held out, none for fitting
        held.add_split(obs, act, Split(i, times, [np.zeros(0, dtype=np.int64)] * cfg.ensemble_size))
    if not held.validation_pairs().size:
        raise TelemetryMismatch(f"telemetry: {telemetry.frames} frames hold no window of the state's history")
    return learner.validation_loss(held, max_windows)


def pretrain(target: PO4AOController | TrainingState, telemetry: LoopTelemetry, model: LoopModel | None = None, *,
             episode_frames: int | None = None, handover: bool = True, source: str = "telemetry") -> PretrainResult:
    """Add ``telemetry`` to the training's data set as episodes and train on it, one round per episode.

    ``target``: a :class:`PO4AOController` (its loop model is used; a concurrent one's learner process is restarted
    from the pretrained state) or a :class:`TrainingState` with its ``model``. ``handover``: the last round adds the
    hand-over's extra iterations (as after the last warm-up episode). ``source`` names the data in the record."""
    t0 = time.perf_counter()
    if isinstance(target, PO4AOController):
        state, model = target.state, target.model if model is None else model
    else:
        state = target
        if model is None:
            raise ValueError("model: pretraining a TrainingState needs the loop model it trains on")
    if model is None:
        raise ValueError("model: missing")
    check_model(telemetry.model, model)
    learner, buffer = state.learner, state.buffer
    episodes = telemetry_episodes(telemetry, model, episode_frames or state.po4ao.episode_frames,
                                  buffer.t_min + 10)
    if not episodes:
        raise TelemetryMismatch(f"telemetry: {telemetry.frames} frames make no episode of more than "
                                f"{buffer.t_min + 9} actions (the state's history and a few windows)")
    if learner.scale == 0.0:
        learner.set_scale(episodes[0][0])
    splits = [buffer.add_episode(obs, act) for obs, act in episodes]
    held = min(sum(s.val.size for s in splits), 1024)  # the telemetry's held-out windows: the newest in the data set
    before = learner.validation_loss(buffer, held)
    stats = None
    for i in range(len(episodes)):
        stats = learner.train_round(buffer, handover=handover and i == len(episodes) - 1)
        for event in stats.events:
            state.log.events.append({"episode": state.episodes_done, "frame": 0, "event": f"pretraining: {event}"})
    assert stats is not None
    after = learner.validation_loss(buffer, held)
    frames = int(sum(a.shape[0] for _, a in episodes))
    state.log.events.append({"episode": state.episodes_done, "frame": 0, "event": (
        f"pretrained on {len(episodes)} episodes ({frames} frames) of {source} ({telemetry.controller}): held-out "
        f"dynamics loss {np.mean(before):.4g} -> {np.mean(after):.4g}")})
    learning = target.training.learning if isinstance(target, PO4AOController) else None
    if learning is not None and learning.concurrent:
        learning.start()  # type: ignore[union-attr]  # the learner process goes on from the pretrained state
    return PretrainResult(len(episodes), frames, len(episodes), before, after, stats.dynamics_loss, learner.version,
                          time.perf_counter() - t0)


def pretrain_command(cfg: Any, telemetry_path: str | Path, out: str | Path, *, seed: int = 0,
                     warmup_episodes: int | None = None, gain: float | None = None, cache_dir: str | Path | None = None,
                     loop: Any = None, progress: bool = False) -> dict[str, Any]:
    """``po4ao pretrain``: a new training of ``cfg``'s bench pretrained on the telemetry at ``telemetry_path``,
    written as ``out/checkpoint`` (and ``out/pretrain.json``); ``po4ao train --resume out`` continues it.

    ``warmup_episodes``: the warm-up left to run (stored in the checkpoint's config; default: the config's).
    ``gain``: the integrator gain (default: the telemetry's integrator gain, else a gain search on ``seed``).
    ``loop``: ``cfg``'s bench when the caller has it (made here otherwise). Returns the summary written. Refused before
    any work: an ``out`` that exists and is not empty (``FileExistsError``), a bad file (``TelemetryError``), another
    loop's telemetry (:class:`TelemetryMismatch`)."""
    from po4ao.sim import make_loop
    from po4ao.tuning import gain_search

    out = Path(out)
    check_output_dir(out)
    telemetry = read_aot(telemetry_path)
    if warmup_episodes is not None:
        cfg = replace(cfg, po4ao=replace(cfg.po4ao, warmup_episodes=int(warmup_episodes)))
    loop = loop if loop is not None else make_loop(cfg, cache_dir)
    check_model(telemetry.model, loop.model)  # before any work
    scores: dict[float, float] = {}
    if gain is None and telemetry.gain is not None and telemetry.controller == "integrator":
        gain = telemetry.gain
    if gain is None:
        search = gain_search(loop, cfg.eval.gain_candidates, cfg.eval.gain_search_frames, seed=seed, progress=progress)
        gain, scores = search.gain, dict(search.scores)
    state = TrainingState.new(loop.model, cfg.po4ao, cfg.supervisor, float(gain), seed)
    state.gain_scores = scores
    result = pretrain(state, telemetry, loop.model, source=Path(telemetry_path).name)
    out.mkdir(parents=True, exist_ok=True)
    write_checkpoint(state, out / "checkpoint", loop.model, cfg.to_dict())
    summary = {"telemetry": str(telemetry_path), "telemetry_frames": telemetry.frames,
               "telemetry_controller": telemetry.controller, "telemetry_gain": telemetry.gain,
               "telemetry_seed": telemetry.seed, "seed": seed, "gain": float(gain),
               "warmup_episodes_left": cfg.po4ao.warmup_episodes, **result.to_dict()}
    atomic_write_text(out / "pretrain.json", json.dumps(summary, indent=2))
    return summary
