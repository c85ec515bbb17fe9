"""Shared fixtures of the test suite (keep generic: module-specific helpers live in the modules)."""

from __future__ import annotations

import pytest

from ehs_rt.config import Config, load_config


@pytest.fixture(scope="session")
def config() -> Config:
    """The default config directory (config/) with gains/default.yaml, loaded once."""
    return load_config()
