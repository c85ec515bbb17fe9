"""Configuration: YAML files in a config directory, checked into typed, immutable objects."""

from ehs_rt.config.loader import (
    CONFIG_FILES,
    DEFAULT_CONFIG_DIR,
    Override,
    check_directory,
    cylinder2_share,
    load_config,
    load_gains,
    parse_override,
    stability_problems,
)
from ehs_rt.config.schema import (
    CaseConfig,
    Config,
    ConfigError,
    CylinderParams,
    ForceAdjustGains,
    GainSet,
    PidGains,
    PlantConfig,
    TrajectoryConfig,
)

__all__ = [
    "CONFIG_FILES", "DEFAULT_CONFIG_DIR", "CaseConfig", "Config", "ConfigError",
    "CylinderParams", "ForceAdjustGains", "GainSet", "Override", "PidGains", "PlantConfig",
    "TrajectoryConfig", "check_directory", "cylinder2_share", "load_config", "load_gains",
    "parse_override", "stability_problems",
]
