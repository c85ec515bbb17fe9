"""Configuration: YAML files in a config directory, checked into typed, immutable objects."""

from ehs_rt.config.loader import (
    DEFAULT_CONFIG_DIR,
    check_directory,
    load_config,
    load_gains,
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
    "DEFAULT_CONFIG_DIR", "CaseConfig", "Config", "ConfigError", "CylinderParams",
    "ForceAdjustGains", "GainSet", "PidGains", "PlantConfig", "TrajectoryConfig",
    "check_directory", "load_config", "load_gains", "stability_problems",
]
