"""Every fault kind injected through the simulated plant, the latch and its reset, and the
faults the bus cannot cause; docs/safety.md is what the code gives."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from ehs_rt import hal, runtime, signals
from ehs_rt.apps.comparison import PAPER_CASES
from ehs_rt.apps.safety_table import (
    NOT_INJECTED,
    SCENARIOS,
    markdown,
    run_scenario,
)
from ehs_rt.config import load_config
from ehs_rt.drivers.can_backend import CanBackend
from ehs_rt.record import TEL
from ehs_rt.runtime import kernel as cycle_kernel
from ehs_rt.safety import CAUSE, CAUSES

ROOT = Path(__file__).resolve().parents[1]
COMMANDS = [TEL["command1_v"], TEL["command2_v"]]


@pytest.fixture(scope="module")
def results(config):
    return [run_scenario(config, s, channel=f"ts-{j}") for j, s in enumerate(SCENARIOS)]


def test_every_cause_is_injected_or_has_its_own_test():
    injected = {s.cause for s in SCENARIOS}
    assert injected | set(NOT_INJECTED) == {c.name for c in CAUSES}
    for test in NOT_INJECTED.values():
        file, name = test.split("::")
        assert f"def {name}(" in (ROOT / file).read_text(), test


@pytest.mark.parametrize("j", range(len(SCENARIOS)),
                         ids=["+".join(s.inject) or s.intruder for s in SCENARIOS])
def test_injected_fault_is_caught_and_the_valves_go_safe(results, config, j):
    scenario = SCENARIOS[j]
    r = results[j]
    assert r.fault is not None, f"no fault for {scenario.inject}"
    assert r.fault["cause"] == scenario.cause
    assert r.fault["code"] == CAUSE[scenario.cause].code
    if r.bound_cycles is not None:
        assert 1 <= r.detection_cycles <= r.bound_cycles
    k = r.fault["cycle"]
    tel = r.outcome.result.telemetry
    assert np.all(tel[k:, COMMANDS] == config.hardware.safe_command_v)  # from that cycle on
    assert r.outcome.sim_node["valve_input_v"] == [config.hardware.safe_command_v] * 2
    states = r.outcome.states
    assert np.all(states[k:, 0] == runtime.FAULT)  # latched to the end, no reset asked
    assert np.all(states[k:, 1] == CAUSE[scenario.cause].code)
    if scenario.cause != "activation_timeout":
        assert np.all(states[:k, 0] == runtime.ACTIVE)  # and no fault before the injection
        assert k >= r.inject_cycle
    assert r.outcome.final_state == "fault"
    assert r.outcome.cycles == round(scenario.duration_s / config.period_s)  # no crash: ran on
    assert len(r.outcome.faults) == 1
    assert r.ok


def test_the_fault_carries_the_values_that_triggered_it(results):
    by_cause = {r.scenario.cause: r.fault for r in results}
    assert by_cause["soft_stroke_limit"]["position_m"] > by_cause["soft_stroke_limit"]["limit_m"]
    assert by_cause["pressure_limit"]["pressure_pa"] > by_cause["pressure_limit"]["limit_pa"]
    assert by_cause["sync_error"]["sync_error_m"] > by_cause["sync_error"]["limit_m"]
    follow = by_cause["following_error"]
    assert follow["error_m"] == pytest.approx(abs(follow["reference_m"] - follow["position_m"]))
    assert by_cause["sensor_out_of_range"]["signal"] == "force_n"
    assert by_cause["heartbeat_lost"]["device"] == "AXIS1_HEARTBEAT"
    assert by_cause["activation_timeout"]["implausible"]


def test_a_transient_fault_stays_latched_until_reset_then_the_loop_runs_again(config):
    # Position 1 drops out for 50 ms early in the sine (rods near the trajectory's start, so
    # re-activation is allowed); the fault must hold far beyond that, until the reset.
    scenario = replace(SCENARIOS[0], inject=("drop:position1@0.2:for=0.05",), t_inject_s=0.2)
    reset = runtime.AtCycle(150)
    r = run_scenario(config, scenario, reset=reset, channel="ts-reset")
    assert r.fault["cause"] == "sensor_missing"
    k = r.fault["cycle"]
    states = r.outcome.states[:, 0]
    injection_end = round(0.25 / config.period_s)
    assert k < injection_end < 150 - 90
    assert np.all(states[k:150] == runtime.FAULT)  # long after the frames came back
    assert reset.cleared == 1
    after = states[150:]
    assert after[0] in (runtime.CONFIGURED, runtime.ACTIVE)
    assert np.all(after[np.argmax(after == runtime.ACTIVE):] == runtime.ACTIVE)
    assert r.outcome.final_state == "stopping"
    assert len(r.outcome.faults) == 1
    tel = r.outcome.result.telemetry
    active = np.flatnonzero(r.outcome.states[:, 0] == runtime.ACTIVE)
    resumed = active[active > k]
    assert resumed.size > 100
    assert np.any(tel[resumed][:, COMMANDS] != 0.0)  # the controller drives again
    # The trajectory starts anew at re-activation, from where the rods are (the set-point's
    # limiter, runtime.yaml setpoint: no jump back to r(0)), then rejoins the sine.
    first = resumed[0]
    here = 0.5 * (tel[first, TEL["position1_m"]] + tel[first, TEL["position2_m"]])
    assert abs(here) > 0.01  # the rods had moved: a jump to r(0) = 0 was possible
    step = config.runtime.setpoint.acceleration_max_m_s2 * config.period_s**2
    assert abs(tel[first, TEL["reference_m"]] - here) <= step + 1e-12
    t_source = (resumed[-1] - first) * config.period_s
    assert tel[resumed[-1], TEL["reference_m"]] == pytest.approx(math.sin(t_source), abs=1e-9)


def test_a_reset_while_the_cause_persists_does_not_drive_the_valves(config):
    scenario = replace(SCENARIOS[0], inject=("drop:position1@0.2",), t_inject_s=0.2,
                       duration_s=2.0)
    r = run_scenario(config, scenario, reset=runtime.AtCycle(60), channel="ts-persist")
    first, second = r.outcome.faults
    assert first["cause"] == "sensor_missing"
    assert second["cause"] == "activation_timeout"
    assert "position1_m missing" in second["implausible"]
    tel = r.outcome.result.telemetry
    assert np.all(tel[first["cycle"]:, COMMANDS] == 0.0)
    states = r.outcome.states[first["cycle"]:, 0]
    assert runtime.ACTIVE not in states


def test_a_reset_away_from_the_trajectory_start_is_refused(config):
    # At t = 1 s of the sine the rods are near 0.84 m; the trajectory starts at 0.
    scenario = replace(SCENARIOS[0], inject=("drop:position1@1.0:for=0.05",), duration_s=3.0)
    r = run_scenario(config, scenario, reset=runtime.AtCycle(230), channel="ts-away")
    first, second = r.outcome.faults
    assert second["cause"] == "activation_timeout"
    assert any("from the trajectory's start" in p for p in second["implausible"])
    assert runtime.ACTIVE not in r.outcome.states[first["cycle"]:, 0]


def _options(name: str, **kw) -> runtime.RunOptions:
    defaults = {"case": "sine", "controller": "pid_rise", "backend": "virtual",
                "lockstep": True, "duration_s": 1.0, "progress": False, "announce": False,
                "channel": f"ts-{name}"}
    defaults.update(kw)
    return runtime.RunOptions(**defaults)


def test_nan_controller_output_faults(config, monkeypatch):
    original = cycle_kernel.control_phase

    def nan_from_cycle_50(*args):
        result = original(*args)
        tel, index = args[12], args[13]
        if tel.shape[0] > 1 and index >= 50:  # not the warm-up call
            args[11][0] = float("nan")  # valve_v
            # What the kernel's own quick test answers for a NaN command (that answer is
            # checked in tests/test_architecture.py): look closer.
            result |= cycle_kernel.CHECK_OUTPUTS
        return result

    monkeypatch.setattr(cycle_kernel, "control_phase", nan_from_cycle_50)
    outcome = runtime.run(config, _options("nan"))
    (fault,) = outcome.faults
    assert fault["cause"] == "controller_output_invalid"
    assert fault["cycle"] == 50
    assert fault["signal"] == "command1_v"
    tel = outcome.result.telemetry
    assert np.all(tel[50:, COMMANDS] == 0.0)
    assert outcome.sim_node["valve_input_v"] == [0.0, 0.0]


def test_exception_in_the_loop_sends_the_safe_command(config, monkeypatch):
    original = cycle_kernel.control_phase

    def boom_at_30(*args):
        if args[12].shape[0] > 1 and args[13] == 30:
            raise ZeroDivisionError("injected")
        return original(*args)

    sent_in_error: list[np.ndarray] = []
    original_error = CanBackend.error

    def recording_error(self) -> None:
        original_error(self)
        sent_in_error.append(self.commands.valve_v.copy())

    monkeypatch.setattr(cycle_kernel, "control_phase", boom_at_30)
    monkeypatch.setattr(CanBackend, "error", recording_error)
    with pytest.raises(ZeroDivisionError):
        runtime.run(config, _options("boom"))
    assert len(sent_in_error) == 1
    assert np.all(sent_in_error[0] == config.hardware.safe_command_v)


def test_cli_exits_4_on_an_internal_error_after_the_safe_command(tmp_path):
    script = (
        "import sys\n"
        "from ehs_rt.apps import cli\n"
        "from ehs_rt.runtime import kernel as cycle_kernel\n"
        "original = cycle_kernel.control_phase\n"
        "def boom(*a):\n"
        "    if a[12].shape[0] > 1 and a[13] == 20:\n"
        "        raise RuntimeError('injected')\n"
        "    return original(*a)\n"
        "cycle_kernel.control_phase = boom\n"
        "sys.exit(cli.main(['run', '--backend', 'virtual', '--lockstep', '--quiet',\n"
        "                   '--duration', '0.5', '--channel', 'ts-cli-boom']))\n")
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == runtime.EXIT_INTERNAL, proc.stderr
    assert "internal error" in proc.stderr and "injected" in proc.stderr
    events = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    (fault,) = [e for e in events if e["event"] == "fault"]
    assert fault["cause"] == "internal_error" and fault["cycle"] == 20
    assert "injected" in fault["error"]


@pytest.mark.parametrize("gains", [None, "paper"])
def test_healthy_runs_raise_no_fault_and_no_warning(config, gains):
    """The paper's cases with every controller, full length: the limits of safety.yaml leave
    room for them (no fault, not even a warning)."""
    if gains is not None:
        config = load_config(config.directory, Path(config.directory) / "gains" / f"{gains}.yaml")
    for case in PAPER_CASES:
        for controller in ("pid", "pid_prop", "pid_rise"):
            outcome = runtime.run(config, _options(f"healthy-{gains}-{case}-{controller}",
                                                   case=case, controller=controller,
                                                   duration_s=None))
            assert outcome.faults == [], (case, controller)
            assert outcome.warnings == 0, (case, controller)
            assert outcome.final_state == "stopping"
            assert np.all(outcome.states[:, 0] == runtime.ACTIVE)


def test_docs_safety_md_is_what_the_code_gives(config, results):
    text = markdown(config, results)
    assert (ROOT / "docs" / "safety.md").read_text() == text, (
        "docs/safety.md is stale: run ehs-rt safety-table --out docs/safety.md")


def test_safety_table_command_fails_when_a_scenario_is_not_as_specified(config, tmp_path,
                                                                         monkeypatch, capsys):
    from ehs_rt.apps import safety_table

    # A limit so loose that the sync-error scenario finds nothing: the command must say so.
    loose = replace(config, safety=replace(config.safety, sync_error_max_m=1.0))
    monkeypatch.setattr(safety_table, "SCENARIOS", tuple(
        s for s in SCENARIOS if s.inject == ("bias:position1@1.0:0.01",)))
    assert safety_table.safety_table(loose, tmp_path / "s.md") == 1
    assert "| `none` |" in (tmp_path / "s.md").read_text()
    assert safety_table.safety_table(config, tmp_path / "s.md") == 0
    # Its progress off a terminal: whole lines, no carriage return (ehs_rt/progress.py).
    err = capsys.readouterr().err
    assert "safety-table: [" in err and "\r" not in err


def test_hal_recover_leaves_the_error_state_with_the_safe_command(config):
    from ehs_rt.drivers.codec import FrameMap

    backend = CanBackend(config.hardware, FrameMap(config.dbc_path), config.period_s,
                         interface="inprocess", channel="ts-recover")
    backend.configure()
    backend.activate()
    backend.error()
    assert backend.state is hal.LifecycleState.ERROR
    backend.commands.valve_v[:] = 5.0
    backend.recover()
    assert backend.state is hal.LifecycleState.INACTIVE
    assert np.all(backend.commands.valve_v == config.hardware.safe_command_v)
    with pytest.raises(hal.LifecycleError):
        backend.recover()
    backend.shutdown()


def test_the_value_kernel_uses_the_cause_codes():
    from ehs_rt.safety import kernel as sk

    names = ("sensor_out_of_range", "position_frozen", "soft_stroke_limit", "pressure_limit",
             "sync_error")
    kernel_codes = (sk.OUT_OF_RANGE, sk.FROZEN, sk.STROKE, sk.PRESSURE, sk.SYNC)
    assert tuple(CAUSE[n].code for n in names) == kernel_codes
    assert signals.N_SIGNALS < sk.SYNC_SLOT < sk.FAULT_SHIFT


def test_a_reset_while_nothing_is_latched_is_not_kept_for_a_later_fault(config):
    r = run_scenario(config, SCENARIOS[0], reset=runtime.AtCycle(10), channel="ts-early-reset")
    assert r.fault["cause"] == "sensor_missing" and r.latched
    assert r.outcome.final_state == "fault"
