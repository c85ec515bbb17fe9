"""Bad input refused before the loop starts, by check-config and run alike, with exit 2 and a
message naming the file and key or the option (issue 14, item 6): a safe command the valves
cannot take or outside its band, a counter that cannot count as the SYNC count does, a DLC
beyond classical CAN, the virtual backend without its simulated plant's section, injections
where nothing acts on them or that can never fire, durations and rates beyond any use,
oversized or alias-bombed YAML, udp_multicast outside a loopback-only namespace."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from ehs_rt.apps.cli import main
from ehs_rt.config import ConfigError, load_config
from ehs_rt.config.loader import DEFAULT_CONFIG_DIR, MAX_YAML_BYTES, MAX_YAML_NODES
from ehs_rt.drivers.can_backend import network_interfaces

RUN = ["run", "--backend", "virtual", "--lockstep", "--duration", "0.1", "--quiet"]


def _refused_by_both(capsys, args: list[str], *fragments: str, channel: str = "refuse") -> str:
    """check-config and run both exit 2 on ``args`` (--set / config options), each printing
    every fragment; their stderr."""
    check = [a for a in args if a != "--config"]
    assert main(["check-config", *check]) == 2
    checked = capsys.readouterr().err
    assert main([*RUN, "--channel", channel, *args]) == 2
    ran = capsys.readouterr().err
    for fragment in fragments:
        assert fragment in checked, checked
        assert fragment in ran, ran
    return ran


def _config_copy(tmp_path: Path) -> Path:
    target = tmp_path / "config"
    shutil.copytree(DEFAULT_CONFIG_DIR, target)
    return target


# --- the safe command -------------------------------------------------------------------------

@pytest.mark.parametrize(("key", "value"), [
    ("hardware.safe_command_v", 50), ("hardware.safe_command_v", -10.5),
    ("hardware.sim_node.failsafe_command_v", 12)])
def test_a_safe_command_beyond_the_valves_range_is_refused(capsys, key, value):
    with pytest.raises(ConfigError) as info:
        load_config(overrides=[f"{key}={value}"])
    [problem] = info.value.problems
    assert f"{key.removeprefix('hardware.')}: expected a valve command within the valves' " \
           f"range ±10 V (plant.yaml valve_limit_v), got {value:g}" in problem
    err = _refused_by_both(capsys, ["--set", f"{key}={value}"],
                           "expected a valve command within the valves' range",
                           channel=f"refuse-{abs(value)}")
    assert err.count("expected a valve command within the valves' range") == 1


def test_a_safe_command_outside_its_band_is_refused_unless_allowed(capsys):
    _refused_by_both(capsys, ["--set", "hardware.safe_command_v=0.6"],
                     "hardware.yaml (--set safe_command_v=0.6): safe_command_v: expected a safe "
                     "command within safe_command_band_v ±0.5 V, got 0.6",
                     "allow_safe_command_outside_band: true")
    assert load_config(overrides=["hardware.safe_command_v=-0.5"]).hardware.safe_command_v == -0.5
    wider = load_config(overrides=["hardware.safe_command_v=0.6",
                                   "hardware.safe_command_band_v=1"])
    assert wider.hardware.safe_command_v == 0.6
    # allowed outside the band, up to the edge of the valves' range, not beyond it
    allowed = ["hardware.allow_safe_command_outside_band=true"]
    assert load_config(overrides=[*allowed, "hardware.safe_command_v=-10"]).hardware \
        .safe_command_v == -10
    with pytest.raises(ConfigError, match="within the valves' range"):
        load_config(overrides=[*allowed, "hardware.safe_command_v=10.5"])


def test_the_virtual_backend_without_its_sim_node_section_is_refused_by_both(capsys):
    _refused_by_both(capsys, ["--set", "hardware.sim_node=null"],
                     "hardware.yaml: sim_node: missing (the virtual backend's simulated plant",
                     channel="refuse-sim-node")


# --- the frame map ----------------------------------------------------------------------------

# (text of config/ehs.dbc, what it becomes, the problem): also tests/test_config_agree.py's
BAD_DBC_EDITS = [
    (" SG_ Counter : 24|8@1+ (1,0) [0|255]", " SG_ Counter : 24|4@1+ (1,0) [0|15]",
     "message AXIS1_POSITION signal Counter: expected a counter that carries 0 to 255 as they "
     "are (scale 1, offset 0, at least 8 bits, its range [0, 255] or wider), got 4 bits, "
     "scale 1, offset 0, range [0, 15]"),
    (" SG_ Counter : 16|8@1+ (1,0) [0|255]", " SG_ Counter : 16|8@1+ (2,0) [0|510]",
     "message AXIS1_VALVE signal Counter: expected a counter that carries 0 to 255 as they "
     "are (scale 1, offset 0, at least 8 bits, its range [0, 255] or wider), got 8 bits, "
     "scale 2, offset 0, range [0, 510]"),
    (" SG_ Counter : 0|8@1+ (1,0) [0|255]", " SG_ Counter : 0|8@1+ (1,1) [1|256]",
     "message SYNC signal Counter: expected a counter"),
    (" SG_ Counter : 32|8@1+ (1,0) [0|255]", " SG_ Counter : 32|8@1+ (1,0) [0|100]",
     "message AXIS1_PRESSURE signal Counter: expected a counter"),
    ("BO_ 641 AXIS1_PRESSURE: 5", "BO_ 641 AXIS1_PRESSURE: 9",
     "message AXIS1_PRESSURE has DLC 9; ehs-rt sends and receives classical CAN frames, at "
     "most 8 bytes"),
]


@pytest.mark.parametrize(("old", "new", "message"), BAD_DBC_EDITS)
def test_a_frame_map_the_backend_cannot_serve_is_refused(tmp_path, capsys, old, new, message):
    cfg = _config_copy(tmp_path)
    dbc = cfg / "ehs.dbc"
    text = dbc.read_text()
    assert old in text
    dbc.write_text(text.replace(old, new, 1))
    _refused_by_both(capsys, ["--config", str(cfg)], f"{dbc}: ", message)


def test_a_16_bit_counter_counts_as_the_sync_count_does(tmp_path, capsys):
    cfg = _config_copy(tmp_path)
    dbc = cfg / "ehs.dbc"
    dbc.write_text(dbc.read_text().replace("BO_ 513 AXIS1_VALVE: 3", "BO_ 513 AXIS1_VALVE: 4")
                   .replace(" SG_ Counter : 16|8@1+ (1,0) [0|255] \"\" AXIS1",
                            " SG_ Counter : 16|16@1+ (1,0) [0|65535] \"\" AXIS1"))
    assert main(["check-config", str(cfg)]) == 0, capsys.readouterr().err


# --- injections -------------------------------------------------------------------------------

@pytest.mark.parametrize("backend", ["socketcan", "udp_multicast"])
def test_inject_is_refused_where_no_simulated_plant_acts_on_it(capsys, backend):
    args = ["run", "--backend", backend, "--duration", "1", "--quiet",
            "--set", "hardware.allow_network=true", "--inject", "drop:position1@0.5"]
    assert main(args) == 2
    assert (f"--inject drop:position1@0.5: the {backend} backend has no simulated plant in "
            "this process to inject it into") in capsys.readouterr().err


@pytest.mark.parametrize(("spec", "message"), [
    ("drop:position1@0.1", "--inject drop:position1@0.1: starts at 0.1 s, at or after the "
                           "end of the run (0.1 s): it never fires"),
    ("drop:position1@0.05:for=0.001", "--inject drop:position1@0.05:for=0.001: for=0.001 s is "
                                      "shorter than a period (5 ms)"),
    ("error_frames:bus@0.05:40000", "--inject error_frames:bus@0.05:40000: 40000 error frames "
                                    "per second is more than a bus at hardware.yaml "
                                    "bitrate_bit_s 500000 carries (29411)"),
])
def test_an_injection_that_cannot_act_in_the_run_is_refused(capsys, spec, message):
    assert main([*RUN, "--channel", "refuse-inject", "--inject", spec]) == 2
    assert message in capsys.readouterr().err


def test_sim_node_refuses_an_injection_that_cannot_act(capsys):
    assert main(["sim-node", "--interface", "udp_multicast", "--duration", "1",
                 "--set", "hardware.allow_network=true",
                 "--inject", "drop:position1@2", "--inject", "bias:force@0.5:10,for=0.002"]) == 2
    err = capsys.readouterr().err
    assert "--inject drop:position1@2: starts at 2 s, at or after the end of the run (1 s)" in err
    assert "--inject bias:force@0.5:10,for=0.002: for=0.002 s is shorter than a period" in err


def test_an_injection_in_hardware_yaml_is_checked_by_both(capsys):
    _refused_by_both(capsys, ["--set", 'hardware.sim_node.inject=["drop:position1@1:for=1e-4"]'],
                     "hardware.yaml: sim_node.inject[0]: for=0.0001 s is shorter than a period")


def test_an_injection_at_a_heartbeat_the_frame_map_lacks_is_refused(tmp_path, capsys):
    cfg = _config_copy(tmp_path)
    dbc = cfg / "ehs.dbc"
    text = dbc.read_text()
    start = text.index("BO_ 1795 LOADCELL_HEARTBEAT")
    end = text.index("\n\n", start)
    text = text[:start] + text[end + 2:]
    dbc.write_text("".join(line for line in text.splitlines(keepends=True)
                           if " 1795 " not in line))
    assert main(["check-config", str(cfg)]) == 0, capsys.readouterr().err
    assert main([*RUN, "--config", str(cfg), "--inject", "drop:heartbeat3@0.05"]) == 2
    assert ("--inject drop:heartbeat3@0.05: the frame map has no message LOADCELL_HEARTBEAT: "
            "it never fires") in capsys.readouterr().err


@pytest.mark.parametrize(("spec", "message"), [
    ("error_frames:bus@1:1e9", "error frames per second must be <= 58824 (a bus at 1 Mbit/s "
                               "carries no more), got 1e+09"),
    ("delay:position1@1:5", "delay in s must be <= 1 s (a frame that late is a dropped one: "
                            "drop:position1), got 5"),
])
def test_injection_parameters_are_bounded(capsys, spec, message):
    with pytest.raises(SystemExit) as info:
        main([*RUN, "--inject", spec])
    assert info.value.code == 2
    assert message in capsys.readouterr().err
    _refused_by_both(capsys, ["--set", f'hardware.sim_node.inject=["{spec}"]'],
                     f"sim_node.inject[0]: '{spec}': {message}")


# --- durations, rates, counts -----------------------------------------------------------------

# (--set, the problem): also tests/test_config_agree.py's
BAD_BOUNDS = [
    ("safety.heartbeat_timeout_s=1e308", "safety.yaml (--set heartbeat_timeout_s=1e308): "
                                         "heartbeat_timeout_s: expected a number <= 3600"),
    ("safety.activation_timeout_s=1e308", "activation_timeout_s: expected a number <= 3600"),
    ("safety.warn_interval_s=1e308", "warn_interval_s: expected a number <= 3600"),
    ("safety.max_missing_cycles=100000000000000000000", "max_missing_cycles: expected an "
                                                        "integer from 0 to 1000000"),
    ("safety.frozen_position_cycles=10000000", "frozen_position_cycles: expected an integer "
                                               "from 1 to 1000000"),
    ("hardware.sim_node.valve_timeout_s=1e308", "sim_node.valve_timeout_s: expected a number "
                                                "<= 3600"),
    ("hardware.sim_node.heartbeat_period_s=1e308", "sim_node.heartbeat_period_s: expected a "
                                                   "number <= 3600"),
    ("hardware.sim_node.latency_s=10", "sim_node.latency_s: expected a number <= 1"),
    ("hardware.bitrate_bit_s=1e9", "bitrate_bit_s: expected a number <= 1e+06"),
    ("hardware.receive_window=0", "receive_window: expected a number in (0, 1]"),
    ("runtime.rate_hz=1e9", "rate_hz: expected a rate from 100 to 1000 Hz"),
    ("runtime.loop.max_consecutive_overruns=0", "loop.max_consecutive_overruns: expected an "
                                                "integer from 1 to 1000000"),
    ("runtime.loop.spin_s=0.005", "runtime.yaml: loop.spin_s (or --spin): expected less than "
                                  "the period 5 ms, got 0.005 s"),
    ("plant.substeps=1000000000", "substeps: expected an integer from 1 to 10000 or auto"),
    ("cases.sine.duration_s=1e308", "sine.duration_s: expected a number <= 604800 (a week)"),
]


@pytest.mark.parametrize(("override", "message"), BAD_BOUNDS)
def test_durations_rates_and_counts_beyond_any_use_are_refused(capsys, override, message):
    _refused_by_both(capsys, ["--set", override], message)


# --- the YAML files ---------------------------------------------------------------------------

def _alias_bomb(levels: int) -> str:
    lines = ["bomb0: &bomb0 [x, x, x, x, x, x, x, x, x]"]
    for i in range(1, levels):
        lines.append(f"bomb{i}: &bomb{i} [" + ", ".join([f"*bomb{i - 1}"] * 9) + "]")
    return "\n".join(lines) + f"\nwarn_interval_s: *bomb{levels - 1}\n"


def test_an_alias_bomb_is_refused_naming_the_file(tmp_path, capsys):
    cfg = _config_copy(tmp_path)
    safety = cfg / "safety.yaml"
    text = safety.read_text().replace("warn_interval_s: 1.0", "")
    # 9**6 = 531441 values when written out, from 400 bytes
    safety.write_text(text + _alias_bomb(6))
    _refused_by_both(capsys, ["--config", str(cfg)],
                     f"{safety}: not valid YAML: its aliases expand to more than "
                     f"{MAX_YAML_NODES} values")
    # two levels less, 6561 values, is within the bound: loaded, and refused for its value
    safety.write_text(text + _alias_bomb(4))
    with pytest.raises(ConfigError) as info:
        load_config(cfg)
    assert any("warn_interval_s: expected a number, got [[[[" in p for p in info.value.problems)


def test_a_recursive_alias_is_refused(tmp_path):
    cfg = _config_copy(tmp_path)
    with open(cfg / "runtime.yaml", "a") as f:
        f.write("loop2: &loop [1, *loop]\n")
    with pytest.raises(ConfigError, match=r"runtime\.yaml: not valid YAML: its aliases expand"):
        load_config(cfg)


def test_an_alias_bomb_in_a_set_value_is_refused(capsys):
    value = "[" + ", ".join(["&a [x, x, x, x, x, x, x, x, x, x]"] + ["*a"] * 10) + "]"
    assert main(["check-config", "--set", f"safety.warn_interval_s={value}"]) == 2
    assert "expected a number" in capsys.readouterr().err  # small: within the bound
    nested = "&a0 [x, x, x, x, x, x, x, x, x, x]"
    for i in range(1, 6):
        nested = f"&a{i} [{nested}, " + ", ".join([f"*a{i - 1}"] * 9) + "]"
    assert main(["check-config", "--set", f"safety.warn_interval_s={nested}"]) == 2
    assert "VALUE is not valid YAML: its aliases expand to more than" in (
        capsys.readouterr().err)


def test_a_config_file_above_the_size_limit_is_refused(tmp_path, capsys):
    cfg = _config_copy(tmp_path)
    cases = cfg / "cases.yaml"
    with open(cases, "a") as f:
        f.write("#" * (MAX_YAML_BYTES + 1) + "\n")
    _refused_by_both(capsys, ["--config", str(cfg)],
                     f"{cases}: {cases.stat().st_size} bytes; a config file may have at most "
                     f"{MAX_YAML_BYTES}")


# --- the network ------------------------------------------------------------------------------

@pytest.mark.skipif(network_interfaces() == ["lo"],
                    reason="this namespace has only lo: udp_multicast is allowed here")
def test_udp_multicast_is_refused_outside_a_loopback_only_namespace(capsys):
    args = ["--set", "hardware.backend=udp_multicast"]
    assert main(["check-config", *args]) == 2
    checked = capsys.readouterr().err
    assert main(["run", "--duration", "1", "--quiet", *args]) == 2
    ran = capsys.readouterr().err
    assert main(["sim-node", "--interface", "udp_multicast", "--duration", "1"]) == 2
    served = capsys.readouterr().err
    for err in (checked, ran, served):
        assert "hardware.yaml: allow_network: the udp_multicast backend in a network " \
               "namespace with interfaces" in err
        assert "run it inside a loopback-only namespace (tools/lo-netns), or set " \
               "allow_network: true (--set hardware.allow_network=true)" in err
    assert main(["check-config", *args, "--set", "hardware.allow_network=true"]) == 0
