"""Bad input refused before the loop starts, by check-config and run alike (issue 14 item 6,
the part done so far): a safe command the valves cannot take, the virtual backend without
its simulated plant's section."""

from __future__ import annotations

import pytest

from ehs_rt.apps.cli import main
from ehs_rt.config import ConfigError, load_config

RUN = ["run", "--backend", "virtual", "--lockstep", "--duration", "0.1", "--quiet"]


@pytest.mark.parametrize(("key", "value"), [
    ("hardware.safe_command_v", 50), ("hardware.safe_command_v", -10.5),
    ("hardware.sim_node.failsafe_command_v", 12)])
def test_a_safe_command_beyond_the_valves_range_is_refused(capsys, key, value):
    with pytest.raises(ConfigError) as info:
        load_config(overrides=[f"{key}={value}"])
    [problem] = info.value.problems
    assert f"{key.removeprefix('hardware.')}: expected a valve command within the valves' " \
           f"range ±10 V (plant.yaml valve_limit_v), got {value:g}" in problem
    assert main(["check-config", "--set", f"{key}={value}"]) == 1
    assert main([*RUN, "--channel", f"refuse-{abs(value)}", "--set", f"{key}={value}"]) == 2
    err = capsys.readouterr().err
    assert err.count("expected a valve command within the valves' range") == 2


def test_the_edge_of_the_range_is_accepted():
    assert load_config(overrides=["hardware.safe_command_v=-10"]).hardware.safe_command_v == -10


def test_the_virtual_backend_without_its_sim_node_section_is_a_config_error(capsys):
    assert main([*RUN, "--channel", "refuse-sim-node", "--set", "hardware.sim_node=null"]) == 2
    assert "hardware.yaml: sim_node: missing (the virtual backend's simulated plant" in (
        capsys.readouterr().err)
