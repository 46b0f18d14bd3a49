"""Build a :class:`Config` from a preset, an optional YAML file and ``section.field=value`` overrides."""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Sequence
from importlib import resources
from pathlib import Path
from typing import Any, TypeVar

import yaml

from po4ao.config.schema import Config, ConfigError

T = TypeVar("T")

PRESET_PACKAGE = "po4ao.config.presets"
MAX_FILE_BYTES = 1 << 20
"""A config file is a few hundred bytes; anything over 1 MiB is refused before it is parsed."""
MAX_LIST = 64
"""The longest list a field may hold."""
MAX_OVERRIDES = 256
"""The most ``--set`` lines one command takes (a config has about 140 fields)."""


class _StrictLoader(yaml.SafeLoader):
    """Safe YAML without aliases (a few hundred bytes of nested aliases expand to gigabytes) and without
    duplicate keys (the later one would silently win)."""

    def compose_node(self, parent, index):  # type: ignore[no-untyped-def]
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            raise yaml.MarkedYAMLError(None, None, "aliases (*name) are not allowed in a config", event.start_mark)
        return super().compose_node(parent, index)

    def construct_mapping(self, node, deep=False):  # type: ignore[no-untyped-def]
        seen: set[Any] = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            if isinstance(key, (str, int, float, bool)) and key in seen:
                raise yaml.MarkedYAMLError(None, None, f"duplicate key {str(key)[:40]!r}", key_node.start_mark)
            seen.add(key) if isinstance(key, (str, int, float, bool)) else None
        return super().construct_mapping(node, deep=deep)


def _load_yaml(text: str) -> Any:
    return yaml.load(text, Loader=_StrictLoader)  # a SafeLoader subclass


def _yaml_problem(exc: yaml.YAMLError) -> str:
    """One line: the problem and where, e.g. ``duplicate key 'wfs' at line 3``."""
    if isinstance(exc, yaml.MarkedYAMLError) and exc.problem:
        mark = exc.problem_mark
        return f"{exc.problem}{f' at line {mark.line + 1}' if mark is not None else ''}"[:200]
    return str(exc).strip().splitlines()[0][:200] if str(exc).strip() else type(exc).__name__


def _short(value: Any, limit: int = 60) -> str:
    """``repr`` cut to ``limit`` characters, so a huge value never floods an error message."""
    try:
        text = repr(value)
    except ValueError:  # an integer of more than sys.get_int_max_str_digits() digits
        return f"an {type(value).__name__} too long to print"
    return text if len(text) <= limit else text[:limit] + "..."


def list_presets() -> dict[str, str]:
    """Preset names and their one-line descriptions."""
    out: dict[str, str] = {}
    for entry in sorted(resources.files(PRESET_PACKAGE).iterdir(), key=lambda p: p.name):
        if entry.name.endswith(".yaml"):
            data = yaml.safe_load(entry.read_text()) or {}
            out[entry.name[:-5]] = str(data.get("description", ""))
    return out


def _read_preset(name: str) -> dict[str, Any]:
    presets = list_presets()
    if name not in presets:
        raise ConfigError(f"preset: unknown preset {name!r}; choose one of {', '.join(presets)}")
    data = yaml.safe_load(resources.files(PRESET_PACKAGE).joinpath(f"{name}.yaml").read_text()) or {}
    data.pop("description", None)
    return data


def read_yaml_file(path: str | Path) -> dict[str, Any]:
    """Read a YAML mapping; any problem is a :class:`ConfigError` naming the file."""
    p = Path(path)
    try:
        if not p.is_file():
            raise ConfigError(f"config file {p}: {'is not a regular file' if p.exists() else 'does not exist'}")
        with open(p, "rb") as f:
            raw = f.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise ConfigError(f"config file {p}: cannot be read ({exc.strerror or exc})") from None
    if len(raw) > MAX_FILE_BYTES:
        raise ConfigError(f"config file {p}: larger than {MAX_FILE_BYTES >> 20} MiB; not a config")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"config file {p}: not UTF-8 text (byte {exc.start})") from None
    if "\x00" in text:
        raise ConfigError(f"config file {p}: holds NUL bytes; not a text file")
    try:
        data = _load_yaml(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {p}: not valid YAML ({_yaml_problem(exc)})") from None
    except ValueError:  # YAML's int() of a number with thousands of digits
        raise ConfigError(f"config file {p}: holds a number too long to read") from None
    except RecursionError:
        raise ConfigError(f"config file {p}: nested too deeply") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"config file {p}: must hold a mapping of sections, got {type(data).__name__}")
    return data


def _current_names(data: dict[str, Any], cls: Any, prefix: str = "") -> dict[str, Any]:
    """``data`` with every earlier field name (a section's ``RENAMED``) replaced by the field it became, so that a
    later source overrides an earlier one whichever name each used."""
    if not isinstance(data, dict) or not dataclasses.is_dataclass(cls):
        return data
    hints = typing.get_type_hints(cls)
    renamed: dict[str, str] = getattr(cls, "RENAMED", {})
    data = _moved(data, getattr(cls, "MOVED", {}))
    out: dict[str, Any] = {}
    for key, value in data.items():
        name = renamed.get(key, key)
        where = f"{prefix}{key}"
        if name != key and name in data:
            raise ConfigError(f"{where}: the earlier name of {prefix}{name}; give one of them")
        out[name] = _current_names(value, hints[name], f"{prefix}{name}.") if name in hints else value
    return out


def _moved(data: dict[str, Any], moves: dict[str, str]) -> dict[str, Any]:
    """``data`` with each field of ``moves`` (``section.field`` -> ``section.field``) taken to its new section."""
    if not moves:
        return data
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in data.items()}
    for old, new in moves.items():
        (s1, f1), (s2, f2) = old.split("."), new.split(".")
        section = out.get(s1)
        if isinstance(section, dict) and f1 in section:
            target = out.setdefault(s2, {})
            if not isinstance(target, dict):
                continue  # a wrong type: named by the section's own check
            if f2 in target:
                raise ConfigError(f"{old}: moved to {new}; give one of them")
            target[f2] = section.pop(f1)
    return out


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def parse_override(text: str) -> dict[str, Any]:
    """``"wfs.magnitude=9"`` -> ``{"wfs": {"magnitude": 9}}`` (the value is read as YAML)."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected section.field=value")
    key, raw = text.split("=", 1)
    parts = [p for p in key.strip().split(".") if p]
    if len(parts) < 2:
        raise ConfigError(f"--set {_short(text)}: expected section.field=value")
    if parts[0] == "preset":
        raise ConfigError("--set preset...: choose the preset with --preset")
    if len(raw) > 10_000:
        raise ConfigError(f"--set {key}: value longer than 10000 characters")
    try:
        value = _load_yaml(raw)
    except (yaml.YAMLError, RecursionError, ValueError):  # ValueError: an integer of thousands of digits
        raise ConfigError(f"--set {key}: cannot read value {_short(raw)}") from None
    node: dict[str, Any] = {parts[-1]: value}
    for part in reversed(parts[:-1]):
        node = {part: node}
    return node


def _coerce(value: Any, tp: Any, name: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{name}: expected a mapping, got {_short(value)}")
        return _build(tp, value, name)
    if origin is tuple:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            value = [value]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{name}: expected a list, got {_short(value)}")
        if len(value) > MAX_LIST:
            raise ConfigError(f"{name}: at most {MAX_LIST} values, got {len(value)}")
        (inner, _ellipsis) = typing.get_args(tp)
        return tuple(_coerce(v, inner, name) for v in value)
    if origin in (typing.Union, types.UnionType):
        raise ConfigError(f"{name}: unsupported type")  # not used by the schema
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{name}: expected true or false, got {_short(value)}")
        return value
    if tp is int:
        # the range first, on the exact integer: a 400-digit one has no float (math.isfinite would overflow)
        if isinstance(value, bool) or not isinstance(value, (int, float)) \
                or isinstance(value, float) and not (math.isfinite(value) and value.is_integer()):
            raise ConfigError(f"{name}: expected an integer, got {_short(value)}")
        if abs(value) > 2**53:
            raise ConfigError(f"{name}: {_short(value, 24)} is out of range")
        return int(value)
    if tp is float:
        if isinstance(value, str):  # YAML 1.1 reads 1e6 (no dot) as a string
            try:
                value = float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{name}: expected a number, got {_short(value)}")
        try:
            number = float(value)
        except OverflowError:  # an integer beyond the float range
            raise ConfigError(f"{name}: {_short(value)} is out of range") from None
        if not math.isfinite(number):
            raise ConfigError(f"{name}: must be a finite number, got {_short(value)}")
        return number
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{name}: expected a string, got {_short(value)}")
        if len(value) > 200:
            raise ConfigError(f"{name}: longer than 200 characters")
        return value
    return value


def _build(cls: Any, data: dict[str, Any], prefix: str) -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():  # earlier names were read as the fields they became (_current_names)
        full = f"{prefix}.{key}" if prefix else str(key)
        if key not in names:
            raise ConfigError(f"{full[:80]}: unknown field; known: {', '.join(sorted(names))}")
        kwargs[key] = _coerce(value, hints[key], full)
    try:
        return cls(**kwargs)
    except TypeError as exc:  # a wrong type slipped through to a comparison
        raise ConfigError(f"{prefix or 'config'}: {exc}") from None
    except ConfigError as exc:  # a section used in two places names itself with a '*': name the one it is
        section = getattr(cls, "NAME", None)
        if section is None or not prefix or not str(exc).startswith(f"{section}."):
            raise
        raise ConfigError(prefix + str(exc)[len(section):]) from None


def _apply(data: dict[str, Any], config_file: str | Path | None, overrides: Sequence[str]) -> dict[str, Any]:
    """``data`` with a YAML file of overrides, then ``--set`` lines, merged in (``preset`` may not be set there); every
    source read with its earlier names as the fields they became."""
    data = _current_names(data, Config)
    if config_file is not None:
        extra = read_yaml_file(config_file)
        if "preset" in extra:
            raise ConfigError(f"config file {config_file}: 'preset' is chosen with --preset, not in the file")
        data = _merge(data, _current_names(extra, Config))
    if len(overrides) > MAX_OVERRIDES:
        raise ConfigError(f"--set: at most {MAX_OVERRIDES} overrides, got {len(overrides)}")
    for text in overrides:
        data = _merge(data, _current_names(parse_override(text), Config))
    return data


def load_config(preset: str = "small", config_file: str | Path | None = None,
                overrides: Sequence[str] = ()) -> Config:
    """Resolve preset, then file, then ``--set`` overrides, into a validated :class:`Config`."""
    data = _apply(_read_preset(preset), config_file, overrides)
    data["preset"] = preset
    return _build(Config, data, "")


def config_from_dict(data: dict[str, Any]) -> Config:
    """Rebuild a config from :meth:`Config.to_dict` output (e.g. a saved ``config.yaml``, earlier names read as the
    fields they became)."""
    return _build(Config, _current_names(data, Config) if isinstance(data, dict) else data, "")


def section_from_dict(cls: type[T], data: Any, prefix: str) -> T:
    """One section (a config dataclass, e.g. :class:`SupervisorConfig`) from a mapping written by ``asdict``, earlier
    names read as the fields they became; a bad field is refused in one :class:`ConfigError` naming ``prefix.field``."""
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix}: expected a mapping, got {type(data).__name__}")
    return _build(cls, _current_names(data, cls), prefix)  # type: ignore[no-any-return]


def dump_config(cfg: Config) -> str:
    return yaml.safe_dump(_plain(cfg.to_dict()), sort_keys=False)


def _plain(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj


CHANGEABLE_ON_CHECKPOINT = ("atmosphere.", "wfs.magnitude", "wfs.photons_per_frame_0mag", "wfs.photon_noise",
                            "wfs.read_noise_e", "loop.bootstrap", "eval.", "supervisor.", "threads.",
                            "runtime.device", "runtime.inference_device")
"""What a trained checkpoint may be evaluated or trained on with other values: the turbulence, the star and the
detector noise, how a run starts (``loop.bootstrap*``), the evaluation, the supervisor and the thread pools. The
grid, the mirror, the sensor's optics, the rest of the loop and the networks' shapes are what was trained."""
TRAINING_RATES = (*(f"po4ao.{k}" for k in ("dynamics_lr", "policy_lr", "dynamics_iterations", "policy_iterations",
                                            "batch_size", "action_penalty", "disagreement_penalty", "grad_clip",
                                            "capacity_episodes", "handover_margin")), "runtime.")
"""Also changeable when training goes on (``train --resume``): optimiser and data-set settings, where the networks
train and run, and whether training runs beside the loop."""


def _leaves(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_leaves(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def flat_fields(cfg: Config) -> dict[str, Any]:
    """Every field of ``cfg`` by its dotted name (``wfs.magnitude``), as ``--set`` names it."""
    return _leaves(cfg.to_dict())


def changed_config(cfg: Config, config_file: str | Path | None, overrides: Sequence[str],
                   allowed: Sequence[str] = CHANGEABLE_ON_CHECKPOINT) -> Config:
    """``cfg`` (a checkpoint's) with a file and ``--set`` lines applied, refusing any change outside ``allowed``
    prefixes with a :class:`ConfigError` that names the field."""
    new = _build(Config, _apply(cfg.to_dict(), config_file, overrides), "")
    before, after = _leaves(cfg.to_dict()), _leaves(new.to_dict())
    for key, value in after.items():
        if before.get(key) != value and not key.startswith(tuple(allowed)):
            raise ConfigError(f"{key}: cannot change on a trained checkpoint (it was trained with "
                              f"{_short(before.get(key), 40)}); only {', '.join(p.rstrip('.') for p in allowed)} may")
    return new
