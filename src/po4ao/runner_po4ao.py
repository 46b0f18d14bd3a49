"""PO4AO training runs: the integrator baseline, Algorithm 1 on the bench, checkpoints, the final evaluation.

Algorithm 1 itself is :func:`po4ao.control.po4ao.algorithm.run_po4ao`; this module gives it the bench (one
episode of the simulated loop at a time) and the per-episode logging and checkpoint callbacks. Each
``train`` call is one *segment* on its own turbulence seed; ``--resume`` starts a new segment, and the
integrator baseline is run on each segment's realisation so the comparison stays like for like.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from .config import Config, ConfigError, config_from_dict, dump_config
from .control import Integrator
from .control.po4ao import (
    CheckpointError,
    EpisodeBuffer,
    PO4AOAgent,
    PO4AOLearner,
    PolicySnapshot,
    load_checkpoint,
    save_checkpoint,
)
from .control.po4ao.algorithm import Episode, run_po4ao
from .control.po4ao.trainer import RoundStats
from .control.registry import make_controller
from .control.supervisor import Supervisor, kl_coefficients
from .env import NM, AOEnv, make_env
from .io import atomic_write_text, save_npz
from .metrics import contrast_gain, contrast_gain_range, corrected_band, flat_metrics
from .runner import Telemetry, bench_facts, evaluate, gain_search, rollout, summarise

SEGMENT_STRIDE = 100_003


@dataclass
class TrainingLog:
    """Per-episode curves of both controllers (means over each episode) and of the learning."""

    po4ao_reward: list[float] = field(default_factory=list)
    po4ao_strehl: list[float] = field(default_factory=list)
    po4ao_rms_nm: list[float] = field(default_factory=list)
    integrator_reward: list[float] = field(default_factory=list)
    integrator_strehl: list[float] = field(default_factory=list)
    integrator_rms_nm: list[float] = field(default_factory=list)
    dynamics_loss: list[float] = field(default_factory=list)
    policy_loss: list[float] = field(default_factory=list)
    validation_loss: list[float] = field(default_factory=list)
    """Mean over the members of the held-out dynamics loss after each round."""
    validation_loss_members: list[list[float]] = field(default_factory=list)
    """The held-out dynamics loss of each ensemble member after each round."""
    handover_ratio: list[float] = field(default_factory=list)
    """Predicted residual power of the policy over the integrator's (held-out windows; nan: no check)."""
    policy_version: list[float] = field(default_factory=list)
    fallback_frames: list[float] = field(default_factory=list)
    """Frames of each episode the integrator drove (all of them during warm-up)."""
    trips: list[float] = field(default_factory=list)
    """Supervisor trips in each episode."""
    train_seconds: list[float] = field(default_factory=list)
    events: list[dict] = field(default_factory=list)
    """Trips, hand-overs, rollbacks: ``{"episode", "frame", "event"}``."""

    def to_dict(self) -> dict[str, list]:
        nested = ("events", "validation_loss_members")
        return {k: (list(v) if k in nested else [float(x) for x in v]) for k, v in self.__dict__.items()}

    @classmethod
    def from_dict(cls, d: dict[str, list]) -> TrainingLog:
        names = set(cls.__dataclass_fields__)
        return cls(**{k: list(v) for k, v in d.items() if k in names})


@dataclass
class Verified:
    """The policy version that drove the best episode of a training segment: the whole episode on the policy
    (no fallback frame, no trip, no recapture), scored by its observed power over the integrator baseline's on the
    same turbulence and noise, so a segment's luck in the turbulence cancels. What the RTC sees, nothing more."""

    snapshot: PolicySnapshot
    episode: int
    score: float
    """Observed power ratio, PO4AO / integrator, of that episode (lower is better)."""
    segment: int
    """The training segment it was scored in; a later segment (maybe on other conditions) starts a new choice."""


@dataclass
class TrainingState:
    cfg: Config
    seed: int
    gain: float
    gain_scores: dict[float, float]
    learner: PO4AOLearner
    buffer: EpisodeBuffer
    log: TrainingLog
    episodes_done: int = 0
    segments: int = 0
    handed_over: bool = False
    """The policy has earned the loop at least once (passed its check and its probation)."""
    integrator_level_nm2: float | None = None
    """The supervisor's last measured integrator level (mean ||o_t||^2), carried to evaluations."""
    verified: Verified | None = None
    """What the final evaluation deploys; None until a policy has driven a whole episode (then the newest)."""

    def deployed(self) -> PolicySnapshot:
        """The policy to deploy: the verified one, else the newest. The newest version comes out of the last
        training round and has never driven the loop; a round can regress (measured: one round in about 45 on
        the ideal sensor, 32 -> 40 nm)."""
        return self.verified.snapshot if self.verified is not None else self.learner.snapshot()


def _mean_episode(tel: Telemetry, start: int, frames: int) -> tuple[float, float, float]:
    r = np.asarray(tel.reward[start:start + frames])
    s = np.asarray(tel.strehl[start:start + frames])
    rms = np.asarray(tel.residual_rms_nm[start:start + frames])
    st = float(np.nanmean(s)) if np.isfinite(s).any() else float("nan")
    return float(r.mean()), st, float(rms.mean())


def _episode_recorder(obs_ep: list[np.ndarray], act_ep: list[np.ndarray]):
    """Hook that appends each frame to the episode lists."""

    def hook(o: np.ndarray, a: np.ndarray, r: float, nxt: np.ndarray) -> None:
        act_ep.append(a)
        obs_ep.append(nxt)

    return hook


def new_state(cfg: Config, env: AOEnv, seed: int, progress: bool) -> TrainingState:
    gain, scores = gain_search(env, seed, cfg.eval.gain_candidates, cfg.eval.gain_search_frames, progress)
    learner, buffer = build_learner(cfg, env, seed, gain, segments=0)
    return TrainingState(cfg, seed, gain, scores, learner, buffer, TrainingLog())


def build_learner(cfg: Config, env: AOEnv, seed: int, gain: float, segments: int) -> tuple[PO4AOLearner, EpisodeBuffer]:
    """The one way to make the learner and its data set (new training and resume alike)."""
    learner = PO4AOLearner(cfg.po4ao, env.active_mask, env.calibration.projection_factors(), seed=seed,
                           base_gain=gain, delay=cfg.loop.delay_frames)
    buffer = EpisodeBuffer(cfg.po4ao.history_obs, cfg.po4ao.history_act, cfg.po4ao.ensemble_size,
                           cfg.po4ao.capacity_episodes, seed=seed + 1 + segments,
                           validation_fraction=cfg.po4ao.validation_fraction)
    return learner, buffer


def lost_loop_coefficients(env: AOEnv) -> Callable[[np.ndarray], np.ndarray] | None:
    """What the supervisor judges a lost loop on (``supervisor.recapture_frames`` > 0): the command's controlled
    KL coefficients. None when recapture is off."""
    if env.cfg.supervisor.recapture_frames == 0:
        return None
    cal = env.calibration
    return kl_coefficients(cal.controlled_modes, cal.gram, env.active_mask)


def make_supervisor(state: TrainingState, agent: PO4AOAgent, env: AOEnv) -> Supervisor:
    """The supervised PO4AO controller: ``agent`` under watch, the tuned integrator as fallback."""
    cfg = state.cfg
    sup = Supervisor(agent, Integrator(state.gain), cfg.supervisor, cfg.dm.stroke_m / NM, cfg.loop.leak,
                     cfg.loop.delay_frames, cfg.loop.bootstrap_gain, lost_loop_coefficients(env))
    sup.accepted_once = state.handed_over
    return sup


def train_po4ao(state: TrainingState, env: AOEnv, episodes: int, progress: bool = False,
                checkpoint_dir: Path | None = None) -> TrainingState:
    """Run ``episodes`` more episodes of Algorithm 1 (warm-up first if not done), then the integrator
    baseline for the same frames on the same turbulence and noise."""
    cfg, pc = state.cfg, state.cfg.po4ao
    T = pc.episode_frames
    seg_seed = state.seed + SEGMENT_STRIDE * state.segments
    # The segment counts as begun: a checkpoint written during it resumes on a new realisation, never by
    # replaying this one's turbulence again.
    state.segments += 1
    segment = state.segments
    start = state.episodes_done
    science_every = cfg.science.strehl_every
    learner, buffer = state.learner, state.buffer
    projection = env.calibration.projection_factors()
    noise_rng = np.random.default_rng([seg_seed, 7])

    # Baseline first: the well-tuned integrator on this segment's realisation. Each episode's baseline entry
    # is logged together with the PO4AO episode on the same frames, so the record lines up at every checkpoint.
    obs, _ = env.reset(seed=seg_seed)
    tel_int, _ = rollout(env, Integrator(state.gain), episodes * T, obs, science_every=science_every, progress=progress,
                         desc="integrator baseline")

    obs, _ = env.reset(seed=seg_seed)
    agent = PO4AOAgent(learner.policy, learner.scale or 1.0, env.grid_shape, learner.device, learner.version)
    sup = make_supervisor(state, agent, env)
    sup.reset(command_nm=env.command_image_nm)
    if state.handed_over:
        sup.offer(learner.snapshot())  # drives again once the integrator has closed this segment's loop
    bar = tqdm(total=episodes, desc="PO4AO episodes", disable=not progress)
    loop = {"obs": obs}

    def run_episode(controller: Supervisor) -> Episode:
        obs_ep: list[np.ndarray] = [loop["obs"]]
        act_ep: list[np.ndarray] = []
        marks = (sup.frame, len(sup.trips), len(sup.events))
        recaptures = sup.recaptures
        tel, loop["obs"] = rollout(env, controller, T, loop["obs"], science_every=science_every,
                                   hook=_episode_recorder(obs_ep, act_ep))
        # a recapture's frames are another sensor's measurements, and the lost frames before it far off the
        # working point: such an episode is not data for the dynamics
        return Episode(np.stack(obs_ep), np.stack(act_ep), (tel, marks), usable=sup.recaptures == recaptures)

    def log_episode(ep: int, data: Episode, stats: RoundStats) -> None:
        tel, (first_frame, first_trip, first_event) = data.extra
        r, s, rms = _mean_episode(tel, 0, T)
        log = state.log
        ri, si, rmsi = _mean_episode(tel_int, (ep - start) * T, T)
        log.integrator_reward.append(ri)
        log.integrator_strehl.append(si)
        log.integrator_rms_nm.append(rmsi)
        log.po4ao_reward.append(r)
        log.po4ao_strehl.append(s)
        log.po4ao_rms_nm.append(rms)
        log.fallback_frames.append(float(np.sum(sup.fallback_frames[first_frame:])))
        log.trips.append(float(len(sup.trips) - first_trip))
        _verify(state, sup, ep, data, r / ri if ri < 0 else float("inf"), segment)
        log.dynamics_loss.append(stats.dynamics_loss)
        log.policy_loss.append(stats.policy_loss)
        log.validation_loss.append(float(np.mean(stats.validation_loss)) if stats.validation_loss else float("nan"))
        log.validation_loss_members.append([float(v) for v in stats.validation_loss])
        log.handover_ratio.append(stats.check.ratio if stats.check else float("nan"))
        log.policy_version.append(float(stats.version))
        log.train_seconds.append(stats.seconds)
        events = sup.events[first_event:] + [(sup.frame, e) for e in stats.events]
        if not data.usable:
            events.append((sup.frame, "episode added to the data set despite a recapture in it (the data set was "
                           "empty)" if data.added else "episode not added to the data set (a recapture in it)"))
        log.events.extend({"episode": ep, "frame": int(f), "event": e} for f, e in events)
        state.handed_over = sup.accepted_once
        state.integrator_level_nm2 = sup.reference if sup.reference is not None else state.integrator_level_nm2
        state.episodes_done += 1
        bar.update()
        bar.set_postfix(rms=f"{rms:.1f}nm", int_rms=f"{log.integrator_rms_nm[len(log.po4ao_rms_nm) - 1]:.1f}nm",
                        fallback=int(log.fallback_frames[-1]), train=f"{stats.seconds:.1f}s")
        if checkpoint_dir is not None:
            write_checkpoint(state, checkpoint_dir)

    run_po4ao(learner, buffer, sup, run_episode, state.episodes_done, episodes, state.gain, projection,
              env.active_mask, noise_rng, callbacks=(log_episode,))
    bar.close()
    return state


def _verify(state: TrainingState, sup: Supervisor, ep: int, data: Episode, score: float, segment: int) -> None:
    """Keep the primary's version as verified if it drove all of episode ``ep`` and scored best this segment."""
    if (ep < state.cfg.po4ao.warmup_episodes or not data.usable or state.log.fallback_frames[-1] > 0
            or state.log.trips[-1] > 0 or not math.isfinite(score) or not isinstance(sup.primary, PO4AOAgent)):
        return
    v = state.verified
    if v is None or v.segment != segment or score < v.score:
        state.verified = Verified(sup.primary.snapshot(), ep, score, segment)


def write_checkpoint(state: TrainingState, path: Path) -> None:
    tensors = {"policy": state.learner.policy.state_dict(), "dynamics": state.learner.dynamics.state_dict(),
               "policy_optimizer": state.learner.pol_opt.state_dict(),
               "dynamics_optimizer": state.learner.dyn_opt.state_dict()}
    v = state.verified
    if v is not None:
        tensors["verified_policy"] = v.snapshot.weights
    meta = {"config": state.cfg.to_dict(), "seed": state.seed, "gain": state.gain,
            "gain_scores": {str(k): v for k, v in state.gain_scores.items()}, "scale_nm": state.learner.scale,
            "episodes_done": state.episodes_done, "segments": state.segments, "log": state.log.to_dict(),
            "policy_version": state.learner.version, "handed_over": state.handed_over,
            "integrator_level_nm2": state.integrator_level_nm2,
            "verified": None if v is None else {"version": v.snapshot.version, "episode": v.episode, "score": v.score,
                                                "segment": v.segment},
            "dataset": {"episodes": len(state.buffer), "windows": state.buffer.n_windows,
                        "episode_ids": list(state.buffer.ids)}}
    save_checkpoint(path, tensors, meta, state.buffer.to_arrays())


@dataclass
class SavedTraining:
    """A checkpoint read from disk, before it is attached to a bench."""

    cfg: Config
    meta: dict[str, Any]
    tensors: dict[str, Any]
    data: dict[str, np.ndarray] | None


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _finite_number(v: Any) -> bool:
    return _is_number(v) and math.isfinite(v)


def validate_meta(meta: Any, where: str) -> None:
    """Check a checkpoint's ``meta.json`` field by field (types, ranges, finiteness, lengths of the record);
    raise :class:`CheckpointError` naming the first bad field."""

    def bad(field_: str, why: str) -> CheckpointError:
        return CheckpointError(f"{where}: {field_} {why}")

    if not isinstance(meta, dict):
        raise bad("meta.json", f"must hold a mapping, got {type(meta).__name__}")
    for key in ("config", "seed", "gain", "gain_scores", "scale_nm", "episodes_done", "segments", "log"):
        if key not in meta:
            raise bad(key, "is missing")
    if not isinstance(meta["config"], dict):
        raise bad("config", "must be a mapping")
    if not (_is_int(meta["seed"]) and 0 <= meta["seed"] < 2**31):
        raise bad("seed", f"must be an integer in [0, 2^31), got {str(meta['seed'])[:40]!r}")
    if not (_finite_number(meta["gain"]) and 0 < meta["gain"] <= 2):
        raise bad("gain", f"must be a number in (0, 2], got {str(meta['gain'])[:40]!r}")
    if not (_finite_number(meta["scale_nm"]) and meta["scale_nm"] > 0):
        raise bad("scale_nm", f"must be a finite number > 0, got {str(meta['scale_nm'])[:40]!r}")
    gs = meta["gain_scores"]
    if not isinstance(gs, dict) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in gs.values()):
        raise bad("gain_scores", "must map gains to numbers")
    try:
        if not all(math.isfinite(float(k)) for k in gs):
            raise ValueError
    except ValueError:
        raise bad("gain_scores", "keys must be gains") from None
    for key, low in (("episodes_done", 0), ("segments", 0), ("policy_version", 0)):
        v = meta.get(key, 0)
        if not (_is_int(v) and low <= v <= 10**7):
            raise bad(key, f"must be an integer in [{low}, 1e7], got {str(v)[:40]!r}")
    if not isinstance(meta.get("handed_over", False), bool):
        raise bad("handed_over", "must be true or false")
    level = meta.get("integrator_level_nm2")
    if level is not None and not (_finite_number(level) and level > 0):
        raise bad("integrator_level_nm2", f"must be null or a finite number > 0, got {str(level)[:40]!r}")
    ver = meta.get("verified")
    if ver is not None:
        if not isinstance(ver, dict):
            raise bad("verified", "must be null or a mapping")
        for key in ("version", "episode", "segment"):
            if not (_is_int(ver.get(key)) and 0 <= ver[key] <= 10**7):
                raise bad(f"verified.{key}", f"must be an integer in [0, 1e7], got {str(ver.get(key))[:40]!r}")
        if not (_finite_number(ver.get("score")) and ver["score"] > 0):
            raise bad("verified.score", f"must be a finite number > 0, got {str(ver.get('score'))[:40]!r}")
    log = meta["log"]
    if not isinstance(log, dict):
        raise bad("log", "must be a mapping of lists")
    names = set(TrainingLog.__dataclass_fields__)
    for key, values in log.items():
        if key not in names:
            raise bad(f"log.{str(key)[:40]}", "is not a field of the training record")
        if not isinstance(values, list):
            raise bad(f"log.{key}", "must be a list")
        if key == "events":
            if not all(isinstance(e, dict) for e in values):
                raise bad("log.events", "must be a list of mappings")
        elif key == "validation_loss_members":
            if not all(isinstance(v, list) and all(_is_number(x) for x in v) for v in values):
                raise bad(f"log.{key}", "must be a list of lists of numbers")
        elif not all(_is_number(v) for v in values):
            raise bad(f"log.{key}", "must be a list of numbers")
    done = meta["episodes_done"]
    per_episode = ["po4ao_reward", "po4ao_rms_nm", "po4ao_strehl"]
    if meta.get("format_version") != 2:  # version 2 logged a segment's baseline up front (trimmed on resume)
        per_episode += ["integrator_reward", "integrator_rms_nm", "integrator_strehl"]
    for key in per_episode:
        if len(log.get(key, [])) != done:
            raise bad(f"log.{key}", f"has {len(log.get(key, []))} entries for {done} episodes done")


OLD_DEFAULTS = {"po4ao": {"dynamics_input": "state", "rollout_noise": False}}
"""What a checkpoint saved before a field existed was trained with (the field's default has since changed)."""


def _with_old_defaults(config: Any) -> Any:
    if not isinstance(config, dict):
        return config
    out = dict(config)
    for section, fields in OLD_DEFAULTS.items():
        if isinstance(out.get(section), dict):
            out[section] = {**fields, **out[section]}
    return out


def read_training(path: str | Path) -> SavedTraining:
    tensors, meta, data = load_checkpoint(path)
    where = f"{path}/meta.json" if not str(path).endswith("meta.json") else str(path)
    validate_meta(meta, where)
    try:
        cfg = config_from_dict(_with_old_defaults(meta["config"]))
    except ConfigError as exc:
        raise CheckpointError(f"{where}: config: {exc}") from None
    groups = ["policy", "dynamics", "policy_optimizer", "dynamics_optimizer"]
    for group in groups + (["verified_policy"] if meta.get("verified") is not None else []):
        if group not in tensors:
            raise CheckpointError(f"{path}: weights.pt lacks {group!r}")
    bad = _non_finite(tensors)
    if bad:
        raise CheckpointError(f"{path}: weights.pt: {bad} holds NaN or infinite values")
    return SavedTraining(cfg, meta, tensors, data)


def _non_finite(obj: Any, name: str = "") -> str | None:
    """The name of the first tensor in a nested state dict with a NaN or inf, else None."""
    if isinstance(obj, torch.Tensor):
        return name if obj.is_floating_point() and not bool(torch.isfinite(obj).all()) else None
    if isinstance(obj, dict):
        items: list[tuple[Any, Any]] = list(obj.items())
    elif isinstance(obj, (list, tuple)):
        items = list(enumerate(obj))
    else:
        return None
    for k, v in items:
        found = _non_finite(v, f"{name}.{k}" if name else str(k))
        if found:
            return found
    return None


def resume_state(saved: SavedTraining, env: AOEnv) -> TrainingState:
    """Rebuild the networks for ``env`` and load the checkpoint's weights, optimisers and data set."""
    cfg, meta, t = saved.cfg, saved.meta, saved.tensors
    seed = int(meta["seed"])
    segments = int(meta["segments"])
    learner, buffer = build_learner(cfg, env, seed, float(meta["gain"]), segments)
    try:
        learner.policy.load_state_dict(t["policy"])
        learner.dynamics.load_state_dict(t["dynamics"])
        learner.pol_opt.load_state_dict(t["policy_optimizer"])
        learner.dyn_opt.load_state_dict(t["dynamics_optimizer"])
    except (KeyError, RuntimeError, ValueError, TypeError) as exc:
        raise CheckpointError(f"weights do not fit this bench ({str(exc).splitlines()[0][:160]})") from None
    policy_gain = float(learner.policy.base_gain)
    if cfg.po4ao.policy_base == "integrator" and not math.isclose(policy_gain, float(meta["gain"]), rel_tol=1e-6):
        raise CheckpointError(f"weights.pt: the policy's base gain {policy_gain:.4g} is not meta.json's gain "
                              f"{float(meta['gain']):.4g}")
    learner.scale = float(meta["scale_nm"])
    learner.version = int(meta.get("policy_version", 0))
    learner.mark_good()
    verified = None
    if meta.get("verified") is not None:
        ver = meta["verified"]
        snap = PolicySnapshot(t["verified_policy"], learner.scale, int(ver["version"]))
        try:  # the same network as the policy's: it must fit this bench as the policy does
            PO4AOAgent(learner.policy, learner.scale, env.grid_shape).load(snap)
        except (RuntimeError, ValueError, TypeError) as exc:
            raise CheckpointError(f"weights.pt: verified_policy does not fit this bench "
                                  f"({str(exc).splitlines()[0][:160]})") from None
        verified = Verified(snap, int(ver["episode"]), float(ver["score"]), int(ver["segment"]))
    if saved.data is not None:
        try:
            buffer.load_arrays(saved.data, env.grid_shape)
        except KeyError as exc:
            raise CheckpointError(f"buffer.npz lacks {exc}") from None
        except ValueError as exc:
            raise CheckpointError(f"buffer.npz: {exc}") from None
    log = TrainingLog.from_dict(meta["log"])
    done = int(meta["episodes_done"])
    if len(log.integrator_reward) > done:  # a version-2 checkpoint written inside a segment
        for key in ("integrator_reward", "integrator_rms_nm", "integrator_strehl"):
            setattr(log, key, getattr(log, key)[:done])
        segments += 1  # that segment's turbulence is not replayed
    return TrainingState(cfg, seed, float(meta["gain"]), {float(k): v for k, v in meta["gain_scores"].items()},
                         learner, buffer, log,
                         episodes_done=int(meta["episodes_done"]), segments=segments,
                         handed_over=bool(meta.get("handed_over", False)),
                         integrator_level_nm2=meta.get("integrator_level_nm2"), verified=verified)


def integrator_level(env: AOEnv, gain: float, seed: int, frames: int) -> float:
    """The plain integrator's mean observed power ``||o_t||^2`` (nm^2) on ``env``'s conditions: ``frames``
    frames after as many to close the loop, on ``seed``'s turbulence. It is the supervisor's reference when the
    conditions changed since training (other winds, another star): the level training measured belongs to
    the old ones, and a policy no worse than the integrator on stronger turbulence would trip against it."""
    obs, _ = env.reset(seed=seed)
    tel, _ = rollout(env, Integrator(gain), 2 * frames, obs)
    return float(-np.mean(tel.reward[frames:]))


def conditions_changed(before: Config, after: Config) -> bool:
    """Whether the turbulence, the star or the detector noise differ (what a checkpoint may change)."""
    return before.atmosphere != after.atmosphere or before.wfs != after.wfs


def final_evaluation(state: TrainingState, env: AOEnv, frames: int, progress: bool) -> tuple[dict, dict]:
    """Integrator, PO4AO (under its supervisor, as it would be deployed) and the reference on the
    evaluation seed; same settling for all. The supervisor starts from the integrator level measured in
    training; its trips and fallback frames are reported with PO4AO's result."""
    cfg = state.cfg
    seed = state.seed + cfg.eval.seed_offset
    agent = PO4AOAgent(state.learner.policy, state.learner.scale, env.grid_shape, state.learner.device,
                       state.learner.version)
    sup = make_supervisor(state, agent, env)
    sup.primed_level = state.integrator_level_nm2
    env.reset(seed=seed)  # the starting command (flat, or the bootstrap fit) is known to the controller
    sup.initial_command_nm = env.command_image_nm
    if state.handed_over:
        sup.offer(state.deployed())
    results, arrays = {}, {}
    for ctrl in (make_controller("integrator", state.gain), sup, make_controller("ideal", state.gain)):
        tel = evaluate(env, ctrl, seed, frames, cfg.eval.settle_frames, state.gain, progress)
        results[ctrl.name] = summarise(tel, env)
        arrays.update(tel.arrays(f"eval_{ctrl.name}_"))
    results["po4ao"]["supervisor"] = sup.summary()  # it drove the evaluated frames only (settling is observed)
    results["po4ao"]["supervisor"]["primed_level_nm2"] = state.integrator_level_nm2  # what it compared with
    return results, arrays


def _gain_range(integrator: dict, po4ao: dict, control_radius: float) -> dict[str, Any]:
    """The per-annulus raw-contrast gain's smallest and largest value over :func:`~po4ao.metrics.corrected_band`."""
    lo, hi = corrected_band(control_radius)
    r = contrast_gain_range(integrator, po4ao, lo, hi)
    return {"from_lambda_over_d": lo, "to_lambda_over_d": hi, "min": r and r[0], "max": r and r[1]}


def build_summary(state: TrainingState, env: AOEnv, evaluation: dict | None, eval_frames: int) -> dict:
    cfg, log = state.cfg, state.log
    W, T = cfg.po4ao.warmup_episodes, cfg.po4ao.episode_frames
    beat = next((e for e in range(W, len(log.po4ao_reward)) if log.po4ao_reward[e] > log.integrator_reward[e]), None)
    ratios = [p / i for p, i in zip(log.po4ao_rms_nm[W:], log.integrator_rms_nm[W:])]
    summary: dict[str, Any] = {
        "controller": "po4ao", "preset": cfg.preset, "frames": state.episodes_done * T, "seed": state.seed,
        "episode_frames": T, "warmup_episodes": W, "episodes": state.episodes_done, "gain": state.gain,
        "gain_search": {str(k): v for k, v in state.gain_scores.items()},
        "frames_to_beat_integrator": None if beat is None else (beat + 1) * T,
        "train_seconds_per_episode": float(np.mean(log.train_seconds)) if log.train_seconds else None,
        **bench_facts(env), "eval_frames": eval_frames,
        "coronagraph": cfg.science.coronagraph,
        "lyot_mask_radius_lambda_over_d": cfg.science.lyot_mask_radius_lambda_over_d,
        "last_episode": {"po4ao_residual_rms_nm": log.po4ao_rms_nm[-1] if log.po4ao_rms_nm else None,
                         "integrator_residual_rms_nm": log.integrator_rms_nm[-1] if log.integrator_rms_nm else None},
        "worst_episode_rms_ratio": max(ratios) if ratios else None,
        "deployed_policy": ({"version": state.verified.snapshot.version, "verified_on_episode": state.verified.episode,
                             "power_ratio_to_integrator": state.verified.score} if state.verified is not None
                            else {"version": state.learner.version, "verified_on_episode": None}),
        "supervisor": {
            "handed_over": state.handed_over,
            "first_policy_episode": next((e for e in range(W, len(log.fallback_frames))
                                          if log.fallback_frames[e] < T), None),
            "trips": int(sum(log.trips)), "fallback_frames_after_warmup": int(sum(log.fallback_frames[W:])),
            "rollbacks": sum("rolled back" in ev["event"] for ev in log.events),
            "mirror_restores": sum(ev["event"].startswith("mirror restored") for ev in log.events),
            "recaptures": sum(ev["event"].startswith("loop lost") for ev in log.events),
            "events": log.events,
        },
    }
    if evaluation is not None:
        po, it, ideal = evaluation["po4ao"], evaluation["integrator"], evaluation["ideal"]
        cr = env.control_radius_lambda_over_d
        summary.update({
            "residual_rms_nm": po["residual_rms_nm"], "strehl": po["strehl"], "reward_mean": po["reward_mean"],
            "contrast_profile": po.get("contrast_profile"),
            "reward_ratio": it["reward_mean"] / po["reward_mean"],
            "reward_ratio_noiseless": (it["reward_mean_noiseless"] / po["reward_mean_noiseless"]
                                       if it.get("reward_mean_noiseless") and po.get("reward_mean_noiseless")
                                       else None),
            "contrast_gain": {"2-6_lambda_over_d": contrast_gain(it["contrast_profile"], po["contrast_profile"], 2, 6),
                              f"6-{cr:g}_lambda_over_d": contrast_gain(it["contrast_profile"], po["contrast_profile"],
                                                                       6, cr)},
            "contrast_gain_range": _gain_range(it["contrast_profile"], po["contrast_profile"], cr),
            "strehl_integrator": it["strehl"], "strehl_po4ao": po["strehl"], "strehl_ideal": ideal["strehl"],
            "residual_rms_nm_integrator": it["residual_rms_nm"], "residual_rms_nm_ideal": ideal["residual_rms_nm"],
            "evaluation": evaluation,
        })
    train = {"dynamics_loss": log.dynamics_loss[-1] if log.dynamics_loss else None,
             "validation_loss": log.validation_loss[-1] if log.validation_loss else None,
             "policy_loss": log.policy_loss[-1] if log.policy_loss else None,
             "seconds_per_episode": summary["train_seconds_per_episode"],
             "trips": summary["supervisor"]["trips"], "rollbacks": summary["supervisor"]["rollbacks"],
             "validation_loss_member": {str(e): v for e, v in
                                        enumerate(log.validation_loss_members[-1] if log.validation_loss_members else [])}}
    evals = {name: {k: v for k, v in e.items() if k != "contrast_profile"} for name, e in (evaluation or {}).items()}
    summary["metrics"] = flat_metrics({"train": train, "eval": evals})
    return summary


def write_outputs(out: Path, state: TrainingState, summary: dict, arrays: dict[str, np.ndarray]) -> None:
    from .report import training_figures

    log = state.log
    arrays = dict(arrays)
    arrays.update({
        "train_po4ao_episode_reward": np.asarray(log.po4ao_reward),
        "train_po4ao_episode_strehl": np.asarray(log.po4ao_strehl),
        "train_po4ao_episode_rms_nm": np.asarray(log.po4ao_rms_nm),
        "train_integrator_episode_reward": np.asarray(log.integrator_reward),
        "train_integrator_episode_strehl": np.asarray(log.integrator_strehl),
        "train_integrator_episode_rms_nm": np.asarray(log.integrator_rms_nm),
        "train_dynamics_loss": np.asarray(log.dynamics_loss), "train_policy_loss": np.asarray(log.policy_loss),
        "train_seconds": np.asarray(log.train_seconds),
        "train_validation_loss": np.asarray(log.validation_loss),
        "train_validation_loss_members": np.asarray([m for m in log.validation_loss_members if m] or np.zeros((0, 0))),
        "train_handover_ratio": np.asarray(log.handover_ratio),
        "train_fallback_frames": np.asarray(log.fallback_frames), "train_trips": np.asarray(log.trips),
    })
    atomic_write_text(out / "config.yaml", dump_config(state.cfg))
    save_npz(out / "telemetry.npz", arrays)
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
    training_figures(out)


def run_training(cfg: Config, seed: int, episodes: int, out: Path, cache_dir: str | Path | None = None,
                 progress: bool = False, saved: SavedTraining | None = None, evaluate: bool = True,
                 env: AOEnv | None = None) -> dict:
    """One ``po4ao train``: build (or resume) the state, run ``episodes`` of Algorithm 1 with checkpoints in
    ``out/checkpoint``, evaluate, and write the run folder. Returns the summary. ``env``: ``cfg``'s calibrated
    bench when the caller already has it (made here otherwise)."""
    t0 = time.perf_counter()
    env = env if env is not None else make_env(cfg, cache_dir)
    state = resume_state(saved, env) if saved is not None else new_state(cfg, env, seed, progress)
    out.mkdir(parents=True, exist_ok=True)
    train_po4ao(state, env, episodes, progress, checkpoint_dir=out / "checkpoint")
    evaluation, arrays = final_evaluation(state, env, cfg.eval.frames, progress) if evaluate else (None, {})
    summary = build_summary(state, env, evaluation, cfg.eval.frames)
    summary["wall_seconds"] = time.perf_counter() - t0
    write_outputs(out, state, summary, arrays)
    return summary
