"""check-config and run agree (issue 14, item 6): a config check-config passes, run takes up
to the point where it opens the bus, and one check-config refuses (exit 2), run refuses too
(ConfigError, ValueError or HardwareError: exit 2), never with another exception (which run
reports as an internal error).

The configs: every bad case of tests/test_config_refusals.py, and random values set at
random keys of the files run reads (plant, gains in use, cases, runtime, hardware, safety;
not gains/*.yaml besides default.yaml, which check-config checks and run does not read).
Run's side is what ``ehs-rt run`` does before the bus opens: load the config, plan the run
(runtime's pre-flight) and build the cycle (controller, backend, safety monitor); a
backend built from config opens nothing (its bus opens on configure())."""

from __future__ import annotations

import contextlib
import io
import itertools
import shutil
import tempfile
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_config_refusals import BAD_BOUNDS, BAD_DBC_EDITS

from ehs_rt import runtime
from ehs_rt.apps.cli import main
from ehs_rt.config import ConfigError, load_config
from ehs_rt.config.loader import DEFAULT_CONFIG_DIR
from ehs_rt.drivers.can_backend import network_interfaces
from ehs_rt.hal import HardwareError

FILES = {"plant": "plant.yaml", "gains": "gains/default.yaml", "cases": "cases.yaml",
         "runtime": "runtime.yaml", "hardware": "hardware.yaml", "safety": "safety.yaml"}
_channels = itertools.count()


def _key_paths(node: object, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """Every key path of a parsed YAML document, mappings and leaves alike."""
    if not isinstance(node, dict):
        return [prefix] if prefix else []
    paths = [prefix] if prefix else []
    for key, value in node.items():
        paths += _key_paths(value, (*prefix, str(key)))
    return paths


KEYS = sorted(f"{name}.{'.'.join(path)}" for name, file in FILES.items()
              for path in _key_paths(yaml.safe_load((DEFAULT_CONFIG_DIR / file).read_text())))
# What a user might write by mistake, and the edges of the rules: YAML text, as --set takes it.
VALUES = ["0", "-1", "1", "0.5", "2.5", "1000", "1e-300", "1e308", "-1e308", ".inf", ".nan",
          "100000000000000000000", "true", "false", "null", "x", "auto", "[]", "{}", "[1, 2]",
          "0.001", "10.5", "0.6", "3601", "'drop:position1@0.01'",
          "['drop:heartbeat1@1:for=0.001']", "['error_frames:bus@0.01:50000']"]
BAD_OVERRIDES = [[override] for override, _ in BAD_BOUNDS] + [
    ["hardware.safe_command_v=50"], ["hardware.safe_command_v=0.6"], ["hardware.sim_node=null"],
    ['hardware.sim_node.inject=["drop:position1@1:for=1e-4"]']]
# Near those, and taken by both: the edge of the valves' range when allowed outside the band,
# a backend whose bus is not there yet (its open fails after the config stage).
GOOD_OVERRIDES = [
    ["hardware.safe_command_v=-10", "hardware.allow_safe_command_outside_band=true"],
    ["hardware.backend=socketcan"], ["hardware.safe_command_v=0.5"]]
# udp_multicast: refused unless this namespace has only lo
(BAD_OVERRIDES if network_interfaces() != ["lo"] else GOOD_OVERRIDES).append(
    ["hardware.backend=udp_multicast"])


def _check_config_refuses(directory: Path, overrides: list[str]) -> bool:
    sets = [arg for o in overrides for arg in ("--set", o)]
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        status = main(["check-config", str(directory), *sets])
    assert status in (0, 2)
    return status == 2


def _run_refuses(directory: Path, overrides: list[str]) -> bool:
    """Whether run refuses the config before it opens the bus (what it does up to there)."""
    try:
        config = load_config(directory, overrides=overrides)
        # run's --case default, or the first case when the config has no sine: a choice of
        # the command line, not of the config
        case = "sine" if "sine" in config.cases else next(iter(config.cases))
        options = runtime.RunOptions(case=case, controller="pid_rise", lockstep=True,
                                     channel=f"agree-{next(_channels)}", progress=False,
                                     announce=False)
        plan = runtime._plan(config, options)
        cycle = runtime._build_cycle(config, options, plan)
    except (ConfigError, ValueError, HardwareError):
        return True
    cycle.backend.shutdown()  # the in-process buses a virtual backend made
    return False


def _agree(directory: Path, overrides: list[str]) -> None:
    checked = _check_config_refuses(directory, overrides)
    ran = _run_refuses(directory, overrides)
    assert checked == ran, (f"check-config {'refuses' if checked else 'passes'}, run "
                            f"{'refuses' if ran else 'takes'}: {overrides}")


@contextlib.contextmanager
def _edited_dbc(edit: tuple[str, str] | None):
    if edit is None:
        yield DEFAULT_CONFIG_DIR
        return
    with tempfile.TemporaryDirectory() as tmp:
        target = Path(tmp) / "config"
        shutil.copytree(DEFAULT_CONFIG_DIR, target)
        dbc = target / "ehs.dbc"
        dbc.write_text(dbc.read_text().replace(*edit, 1))
        yield target


_dbc_edits = st.one_of(st.none(), st.sampled_from([(old, new) for old, new, _ in BAD_DBC_EDITS]))
_random_overrides = st.lists(st.tuples(st.sampled_from(KEYS), st.sampled_from(VALUES)).map(
    lambda kv: f"{kv[0]}={kv[1]}"), min_size=1, max_size=3)


def test_the_default_config_passes_both():
    _agree(DEFAULT_CONFIG_DIR, [])
    assert not _check_config_refuses(DEFAULT_CONFIG_DIR, [])


@pytest.mark.parametrize(("edit", "overrides", "refused"),
                         [(None, o, True) for o in BAD_OVERRIDES]
                         + [(None, o, False) for o in GOOD_OVERRIDES]
                         + [((old, new), [], True) for old, new, _ in BAD_DBC_EDITS])
def test_check_config_and_run_agree_on_the_refusal_tests_configs(edit, overrides, refused):
    with _edited_dbc(edit) as directory:
        _agree(directory, overrides)
        assert _check_config_refuses(directory, overrides) == refused


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_dbc_edits, _random_overrides)
def test_check_config_and_run_agree_on_random_perturbations(edit, overrides):
    with _edited_dbc(edit) as directory:
        _agree(directory, overrides)
