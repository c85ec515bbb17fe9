"""Shared fixtures of the test suite (keep generic: module-specific helpers live in the modules)."""

from __future__ import annotations

import pytest

from ehs_rt.config import Config, load_config
from ehs_rt.drivers.codec import FrameMap, frame_map


@pytest.fixture(scope="session")
def config() -> Config:
    """The default config directory (config/) with gains/default.yaml, loaded once."""
    return load_config()


@pytest.fixture(scope="session")
def co_config() -> Config:
    """The default config with the canopen profile (config/canopen/profile.yaml), loaded once."""
    return load_config(overrides=["hardware.profile=canopen"])


@pytest.fixture(scope="session")
def co_map(co_config: Config) -> FrameMap:
    """The canopen profile's frame map."""
    return frame_map(co_config)
