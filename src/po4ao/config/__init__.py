"""Configuration: frozen dataclasses per part, YAML presets, validation with field-named errors."""

from .loader import config_from_dict, dump_config, list_presets, load_config, parse_override, read_yaml_file
from .schema import (
    AtmosphereConfig,
    Config,
    ConfigError,
    DMConfig,
    EvalConfig,
    LoopConfig,
    MisregistrationConfig,
    PO4AOConfig,
    ScienceConfig,
    SupervisorConfig,
    TelescopeConfig,
    ThreadsConfig,
    WFSConfig,
)

__all__ = [
    "AtmosphereConfig", "Config", "ConfigError", "DMConfig", "EvalConfig", "LoopConfig", "MisregistrationConfig",
    "PO4AOConfig", "ScienceConfig", "SupervisorConfig", "TelescopeConfig", "ThreadsConfig", "WFSConfig", "config_from_dict", "dump_config",
    "list_presets", "load_config", "parse_override", "read_yaml_file",
]
