"""A training on disk and back: the learner's weights and optimisers, the data set, the record, and the loop model
it was trained on.

``meta.json`` is checked field by field on load (types, ranges, the record's lengths); the weights and the data set
are read as plain tensors and arrays (no pickle runs, :mod:`po4ao.control.po4ao.files`). A checkpoint is bound
to its loop: the actuator grid, the controlled modes' span, the delay and the leak it was trained on are stored, and
a loop model that differs is refused in one line naming the field. The weights are bound to their ``meta.json``:
``weights.pt`` carries its own copy of the config, the loop signature and the scale they were trained with
(``trained_on``), and a ``meta.json`` that says otherwise (edited, or another checkpoint's) is refused naming the
field. The data set (``data/``, one file per episode; ``buffer.npz`` before format 5) must hold the episodes
``meta.json`` records (:func:`check_dataset`).
"""

from __future__ import annotations

import hashlib
import json
import math
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from po4ao.config import Config, ConfigError, config_from_dict
from po4ao.control.po4ao import CheckpointError, PO4AOAgent, PolicySnapshot, load_checkpoint, save_checkpoint
from po4ao.control.po4ao.files import data_name, find_tensor
from po4ao.control.po4ao.state import PER_EPISODE, TrainingLog, TrainingState, Verified, build_learner
from po4ao.infra.io import plain_name, printable
from po4ao.loop import LoopModel


def loop_signature(model: LoopModel) -> dict[str, Any]:
    """What a checkpoint's networks depend on in a loop model: the grid, the controlled modes' span (the squared
    norms of its projection of 8 fixed random commands: unchanged by a sign flip or a rotation of the modes), the
    delay and the leak."""
    g = model.grid
    grid_hash = hashlib.sha256(g.mask.tobytes() + g.index.tobytes()).hexdigest()[:16]
    r = np.random.default_rng(20221).standard_normal((8, model.n_actuators)).astype(np.float32)
    span = np.sum(model.projection.apply(r).astype(np.float64) ** 2, axis=1) / model.n_actuators
    return {"grid": list(g.shape), "n_actuators": model.n_actuators, "grid_hash": grid_hash,
            "n_controlled": model.n_controlled, "projection_signature": [float(x) for x in span],
            "delay_frames": model.delay_frames, "leak": model.leak, "unit": model.unit}


def check_loop(saved: dict[str, Any] | None, model: LoopModel, where: str) -> None:
    """Refuse a loop model that is not the one the checkpoint was trained on (None: an older checkpoint, which
    the weights' shapes still check)."""
    if saved is None:
        return
    if not isinstance(saved, dict):
        raise CheckpointError(f"{where}: loop_model must be a mapping")
    now = loop_signature(model)
    for key in ("grid", "n_actuators", "grid_hash", "n_controlled", "delay_frames", "leak", "unit"):
        if saved.get(key) != now[key]:
            raise CheckpointError(f"{where}: loop_model.{key}: the checkpoint was trained with "
                                  f"{str(saved.get(key))[:40]!r}, this loop has {str(now[key])[:40]!r}")
    sig = saved.get("projection_signature")
    if not (isinstance(sig, list) and len(sig) == 8 and all(_finite_number(x) for x in sig)) \
            or not np.allclose(sig, now["projection_signature"], rtol=1e-3, atol=1e-6):
        raise CheckpointError(f"{where}: loop_model.projection_signature: the controlled modes span another space "
                              "than the checkpoint's")


def write_checkpoint(state: TrainingState, path: Path, model: LoopModel, config: dict[str, Any] | None = None) -> None:
    """Save ``state``; ``config``: the configuration to store (a simulated bench's whole config, so that it can be
    rebuilt; by default the training's own sections)."""
    tensors = {"policy": state.learner.policy.state_dict(), "dynamics": state.learner.dynamics.state_dict(),
               "policy_optimizer": state.learner.pol_opt.state_dict(),
               "dynamics_optimizer": state.learner.dyn_opt.state_dict(),
               "learner_generator": state.learner.generator.get_state()}
    v = state.verified
    if v is not None:
        tensors["verified_policy"] = v.snapshot.weights
    if config is None:
        config = {"po4ao": asdict(state.po4ao), "runtime": asdict(state.runtime),
                  "supervisor": asdict(state.supervisor_cfg)}
    meta = {"config": config, "seed": state.seed, "gain": state.gain,
            "gain_scores": {str(k): v for k, v in state.gain_scores.items()}, "scale_nm": state.learner.scale,
            "episodes_done": state.episodes_done, "segments": state.segments, "log": state.log.to_dict(),
            "policy_version": state.learner.version, "handed_over": state.handed_over,
            "integrator_level_nm2": state.integrator_level,
            "verified": None if v is None else {"version": v.snapshot.version, "episode": v.episode, "score": v.score,
                                                "segment": v.segment},
            "loop_model": loop_signature(model), "generator_device": state.learner.generator.device.type,
            "dataset": {"episodes": len(state.buffer), "windows": state.buffer.n_windows,
                        "episode_ids": list(state.buffer.ids), "next_id": state.buffer.next_id}}
    tensors["trained_on"] = trained_on(meta)
    save_checkpoint(path, tensors, meta, episodes=state.buffer)  # each episode written once (files.py)


BOUND = ("config", "loop_model", "scale_nm", "gain", "seed", "episodes_done")
"""What the weights depend on (the bench's geometry and optics, the loop, the observations' scale, the policy's base
gain) and which training they are (its seed, how far it went): stored in ``weights.pt`` as well as in ``meta.json``
(:func:`check_bound`)."""


def trained_on(meta: dict[str, Any]) -> dict[str, Any]:
    """The weights' own copy of ``meta``'s :data:`BOUND` fields, as ``meta.json`` holds them (JSON types)."""
    return json.loads(json.dumps({key: meta[key] for key in BOUND}))


_MISSING = object()


def _flat(value: Any, prefix: str) -> dict[str, Any]:
    if isinstance(value, dict):
        out: dict[str, Any] = {}
        for k, v in value.items():
            out.update(_flat(v, f"{prefix}.{k}"))
        return out
    return {prefix: value}


def _show(value: Any) -> str:
    return "nothing" if value is _MISSING else repr(str(value)[:40])


def check_bound(bound: Any, meta: dict[str, Any], where: str) -> None:
    """Refuse a ``meta.json`` that is not the one of these weights: each field of :data:`BOUND` must be what
    ``weights.pt`` records (its ``trained_on``). A checkpoint saved before the weights carried it is accepted with a
    warning (nothing binds its ``meta.json``)."""
    if bound is None:
        warnings.warn(f"{where}: weights.pt does not record what it was trained on (saved by an older po4ao); "
                      "meta.json's config is trusted as it is", stacklevel=3)
        return
    if not isinstance(bound, dict):
        raise CheckpointError(f"{where}: weights.pt: trained_on must be a mapping")
    for key in BOUND:
        theirs, ours = _flat(bound.get(key, _MISSING), key), _flat(meta.get(key, _MISSING), key)
        for name in sorted(set(theirs) | set(ours)):
            a, b = theirs.get(name, _MISSING), ours.get(name, _MISSING)
            if a is _MISSING or b is _MISSING or json.dumps(a, sort_keys=True) != json.dumps(b, sort_keys=True):
                raise CheckpointError(f"{where}: {printable(name[:80])}: meta.json says {_show(b)}, the weights "
                                      f"were trained with {_show(a)} (this meta.json is not the one saved with "
                                      "weights.pt)")


@dataclass
class SavedTraining:
    """A checkpoint read from disk, before it is attached to a loop."""

    cfg: Config
    meta: dict[str, Any]
    tensors: dict[str, Any]
    data: dict[str, np.ndarray] | None
    where: str = "meta.json"


def check_dataset(saved: SavedTraining, empty: bool = False) -> None:
    """Refuse to go on training from a checkpoint whose data set is missing while ``meta.json`` records one (the
    data set would silently restart empty), unless ``empty`` says it may."""
    dataset = saved.meta.get("dataset")
    recorded = dataset.get("episodes") if isinstance(dataset, dict) else None
    if recorded is None:  # older checkpoints: every episode done was kept (up to the capacity)
        recorded = saved.meta.get("episodes_done", 0)
    if saved.data is None and recorded and not empty:
        raise CheckpointError(f"{data_name(Path(saved.where).parent)}: missing, and meta.json records a data set "
                              f"of {recorded} episodes; put it back, or resume with --empty-data-set "
                              "(PO4AOController.load: empty_data_set=True) to go on with an empty one")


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
    preset = meta["config"].get("preset", "small")
    if not plain_name(preset):  # it names cache files and run folders, and is printed
        raise bad("config.preset", f"must be a preset name (letters, digits, '_', '-', '.'; 64 at most), got "
                                   f"{str(preset)[:40]!r}")
    dataset = meta.get("dataset")
    if dataset is not None and not (isinstance(dataset, dict) and _is_int(dataset.get("episodes"))
                                    and 0 <= dataset["episodes"] <= 10**7):
        raise bad("dataset.episodes", "must be an integer in [0, 1e7]")
    if not (_is_int(meta["seed"]) and 0 <= meta["seed"] < 2**31):
        raise bad("seed", f"must be an integer in [0, 2^31), got {str(meta['seed'])[:40]!r}")
    if not (_finite_number(meta["gain"]) and 0 < meta["gain"] <= 2):
        raise bad("gain", f"must be a number in (0, 2], got {str(meta['gain'])[:40]!r}")
    unset = meta.get("episodes_done") == 0  # before the first episode the scale is not set yet (0)
    if not (_finite_number(meta["scale_nm"]) and (meta["scale_nm"] > 0 or (unset and meta["scale_nm"] == 0))):
        raise bad("scale_nm", f"must be a finite number > 0, got {str(meta['scale_nm'])[:40]!r}")
    gs = meta["gain_scores"]
    if not isinstance(gs, dict) or not all(_is_number(v) for v in gs.values()):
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
            if not all(isinstance(e, dict) and isinstance(e.get("event"), str) for e in values):
                raise bad("log.events", "must be a list of mappings with an 'event' text")
        elif key == "validation_loss_members":
            if not all(isinstance(v, list) and all(_is_number(x) for x in v) for v in values):
                raise bad(f"log.{key}", "must be a list of lists of numbers")
        elif not all(_is_number(v) for v in values):
            raise bad(f"log.{key}", "must be a list of numbers")
    done = meta["episodes_done"]
    per_episode = [k for k in PER_EPISODE if k in log or k.startswith("po4ao_")]
    if meta.get("format_version") == 2:  # version 2 logged a segment's baseline up front (trimmed on resume)
        per_episode = [k for k in per_episode if not k.startswith("integrator_")]
    for key in per_episode:
        if len(log.get(key, [])) != done:
            raise bad(f"log.{key}", f"has {len(log.get(key, []))} entries for {done} episodes done")


OLD_DEFAULTS = {"po4ao": {"dynamics_input": "state", "rollout_noise": False}}
"""What a checkpoint saved before a field existed was trained with (the field's default has since changed)."""
BEFORE_4 = {"po4ao": {"objective": "euclidean"}}
"""What a checkpoint of format 2 or 3 was trained with: the paper's Euclidean objective."""
EUCLIDEAN_FORMATS = (2, 3)
"""Checkpoint formats whose objective and integrator level are Euclidean (``||o||^2`` over the actuators)."""


def _with_old_defaults(config: Any, format_version: Any = 4) -> Any:
    if not isinstance(config, dict):
        return config
    out = dict(config)
    olds = [OLD_DEFAULTS] + ([BEFORE_4] if format_version in EUCLIDEAN_FORMATS else [])
    for defaults in olds:
        for section, fields in defaults.items():
            if isinstance(out.get(section), dict):
                out[section] = {**fields, **out[section]}
    return out


def read_training(path: str | Path) -> SavedTraining:
    tensors, meta, data = load_checkpoint(path)
    folder = Path(path) / "checkpoint" if (Path(path) / "checkpoint").is_dir() else Path(path)
    where = str(folder / "meta.json") if not str(path).endswith("meta.json") else str(path)
    validate_meta(meta, where)
    try:
        cfg = config_from_dict(_with_old_defaults(meta["config"], meta.get("format_version")))
    except ConfigError as exc:
        raise CheckpointError(f"{where}: config: {exc}") from None
    check_bound(tensors.get("trained_on"), meta, where)
    groups = ["policy", "dynamics", "policy_optimizer", "dynamics_optimizer"]
    for group in groups + (["verified_policy"] if meta.get("verified") is not None else []):
        if group not in tensors:
            raise CheckpointError(f"{path}: weights.pt lacks {group!r}")
    bad = _non_finite(tensors)
    if bad:
        raise CheckpointError(f"{path}: weights.pt: {bad} holds NaN or infinite values")
    return SavedTraining(cfg, meta, tensors, data, where)


def _non_finite(obj: Any) -> str | None:
    """The name of the first tensor in a nested state dict with a NaN or inf, else None."""
    return find_tensor(obj, lambda name, t: name if t.is_floating_point() and not bool(torch.isfinite(t).all())
                       else None)


def resume_state(saved: SavedTraining, model: LoopModel, device: str | None = None) -> TrainingState:
    """Rebuild the networks for ``model`` on ``device`` (None: the configuration's ``po4ao.device``) and load the
    checkpoint's weights, optimisers and data set."""
    cfg, meta, t = saved.cfg, saved.meta, saved.tensors
    check_loop(meta.get("loop_model"), model, saved.where)
    seed = int(meta["seed"])
    segments = int(meta["segments"])
    learner, buffer = build_learner(model, cfg.po4ao, seed, float(meta["gain"]), segments, device or cfg.runtime.device)
    try:
        learner.policy.load_state_dict(t["policy"])
        learner.dynamics.load_state_dict(t["dynamics"])
        learner.pol_opt.load_state_dict(t["policy_optimizer"])
        learner.dyn_opt.load_state_dict(t["dynamics_optimizer"])
    except (KeyError, RuntimeError, ValueError, TypeError) as exc:
        raise CheckpointError(f"weights do not fit this loop ({str(exc).splitlines()[0][:160]})") from None
    policy_gain = float(learner.policy.base_gain)
    if cfg.po4ao.policy_base == "integrator" and not math.isclose(policy_gain, float(meta["gain"]), rel_tol=1e-6):
        raise CheckpointError(f"weights.pt: the policy's base gain {policy_gain:.4g} is not meta.json's gain "
                              f"{float(meta['gain']):.4g}")
    learner.scale = float(meta["scale_nm"])
    learner.version = int(meta.get("policy_version", 0))
    # a generator's state fits a generator of its own device type only (older checkpoints: the CPU's)
    if "learner_generator" in t and meta.get("generator_device", "cpu") == learner.generator.device.type:
        try:
            learner.generator.set_state(t["learner_generator"])
        except (RuntimeError, TypeError, ValueError) as exc:
            raise CheckpointError(f"weights.pt: learner_generator is not a generator state ({str(exc)[:120]})") \
                from None
    learner.mark_good()
    verified = None
    if meta.get("verified") is not None:
        ver = meta["verified"]
        snap = PolicySnapshot(t["verified_policy"], learner.scale, int(ver["version"]))
        try:  # the same network as the policy's: it must fit this loop as the policy does
            PO4AOAgent(learner.policy, learner.scale, model.grid.shape).load(snap)
        except (RuntimeError, ValueError, TypeError) as exc:
            raise CheckpointError(f"weights.pt: verified_policy does not fit this loop "
                                  f"({str(exc).splitlines()[0][:160]})") from None
        verified = Verified(snap, int(ver["episode"]), float(ver["score"]), int(ver["segment"]))
    if saved.data is not None:
        name = data_name(Path(saved.where).parent)
        try:
            buffer.load_arrays(saved.data, model.grid.shape)
        except KeyError as exc:
            raise CheckpointError(f"{name} lacks {exc}") from None
        except ValueError as exc:
            raise CheckpointError(f"{name}: {exc}") from None
        found = meta.get("dataset")
        dataset: dict[str, Any] = found if isinstance(found, dict) else {}
        recorded = dataset.get("episode_ids")
        if recorded is not None and recorded != list(buffer.ids):
            raise CheckpointError(f"{name}: holds {len(buffer)} episodes ({str(list(buffer.ids))[:40]}), "
                                  f"{saved.where} records {str(recorded)[:40]}: not this checkpoint's data set")
    done = int(meta["episodes_done"])
    log = TrainingLog.from_dict(meta["log"], done)
    if len(log.integrator_reward) > done:  # a version-2 checkpoint written inside a segment
        for key in ("integrator_reward", "integrator_rms_nm", "integrator_strehl"):
            setattr(log, key, getattr(log, key)[:done])
        segments += 1  # that segment's turbulence is not replayed
    for key in ("integrator_reward", "integrator_rms_nm", "integrator_strehl"):  # version 2, outside a segment
        if len(getattr(log, key)) < done:
            setattr(log, key, getattr(log, key) + [math.nan] * (done - len(getattr(log, key))))
    level = meta.get("integrator_level_nm2")
    if meta.get("format_version") in EUCLIDEAN_FORMATS:
        level = None  # measured as ||o||^2 over the actuators; the supervisor now watches the loop model's metric
    return TrainingState(cfg.po4ao, cfg.supervisor, seed, float(meta["gain"]), learner, buffer, log,
                         gain_scores={float(k): v for k, v in meta["gain_scores"].items()},
                         episodes_done=done, segments=segments, handed_over=bool(meta.get("handed_over", False)),
                         integrator_level=None if level is None else float(level), verified=verified,
                         runtime=cfg.runtime)
