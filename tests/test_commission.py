"""``ehs-rt commission`` (issue 16, item 3) against the simulated plant in lockstep: every
step passes on the plant as configured; a miswired plant (a reversed valve, a reversed
sensor, a scale off by 10x, a stuck sensor, injected with --inject) is stopped at its step,
with the valves safe, before any closed-loop motion; the prompt; the config's checks; the
miswiring kinds of the sim node (the same SimNode serves ``ehs-rt sim-node``)."""

from __future__ import annotations

import io
import json
from dataclasses import replace
from pathlib import Path

import can
import numpy as np
import pytest

from ehs_rt.apps import cli
from ehs_rt.config import load_config
from ehs_rt.config.inject import InjectionError, parse_injection
from ehs_rt.config.schema import ConfigError
from ehs_rt.drivers.codec import FrameMap
from ehs_rt.drivers.simnode import SimNode
from ehs_rt.telemetry import read_telemetry

STEP_NAMES = ["sensors", "valves", "closed_loop", "force_adjust"]
OPEN_LOOP_RUNS = {"sensors", "valve1", "valve2"}


def commission(out: Path, *extra: str) -> tuple[int, dict]:
    status = cli.main(["commission", "--backend", "virtual", "--lockstep", "--yes",
                       "--out", str(out), *extra])
    return status, json.loads((out / "commission.json").read_text())


def run_dirs(out: Path) -> dict[str, Path]:
    """The step runs written, by label (NN-label)."""
    return {d.name.split("-", 1)[1]: d for d in sorted(out.iterdir()) if d.is_dir()}


def test_commission_passes_every_step_on_the_simulated_plant(tmp_path):
    status, report = commission(tmp_path)
    assert status == 0
    assert report["passed"] is True
    steps = {s["name"]: s for s in report["steps"]}
    assert [s["name"] for s in report["steps"]] == STEP_NAMES
    assert all(s["status"] == "pass" for s in steps.values()), steps
    assert all(c["ok"] for s in steps.values() for c in s["checks"])
    # The figures the steps measured: the rods at rest at 0; the plant's zero-lap valves
    # symmetric, null at 0 V (rod 1 moves 0.2 mm from the smallest pulse, 0.02 V; rod 2,
    # with the greater leakage and damping, from 0.05 V); the coupling where plant.yaml has
    # it.
    sensors = steps["sensors"]["figures"]
    assert sensors["position1_m"]["mean"] == 0.0 and sensors["p1_cyl1_pa"]["mean"] == 3.5e6
    for valve, start_v in (("valve1", 0.02), ("valve2", 0.05)):
        fig = steps["valves"]["figures"][valve]
        assert fig["motion_from_v"] == [-start_v, start_v] and fig["null_v"] == 0.0
        assert fig["coupling_stiffness_n_m"] == pytest.approx(1e5, rel=0.05)
        assert all(np.sign(p["moved_m"]) == np.sign(p["command_v"]) for p in fig["pulses"])
    # The force adjustment brings the sync error of the same step far down.
    pid = steps["closed_loop"]["figures"]["both"]["sync_error_peak_m"]
    rise = steps["force_adjust"]["figures"]["both, force adjustment"]["sync_error_peak_m"]
    assert rise < 0.5 * pid
    assert set(run_dirs(tmp_path)) == OPEN_LOOP_RUNS | {"axis1", "axis2", "both",
                                                       "force_adjust"}
    for step in steps.values():
        for ended in step["ended"]:
            assert ended["valve_input_v"] == [0.0, 0.0]  # deactivated: the safe command
    md = (tmp_path / "commission.md").read_text()
    assert md.startswith("# Commissioning report") and "**pass**" in md


def _open_loop_commands(levels: list[float], safe_v: float) -> set[float]:
    return {safe_v} | {round(safe_v + s * v, 3) for v in levels for s in (1, -1)}


@pytest.mark.parametrize(("spec", "step", "says"), [
    ("reverse:valve1@0", "valves", "valve 1's polarity is reversed"),
    ("reverse:valve2@0", "valves", "valve 2's polarity is reversed"),
    ("reverse:position1@0", "valves", "position sensor 1's sign is reversed"),
    ("scale:pressure2@0:10", "sensors", "p1_cyl2_pa 3.5e+07 Pa above the limit"),
    ("scale:position2@0:10", "valves", "a position sensor's scale"),
    ("scale:force@0:10", "valves", "the load cell's sign or scale"),
    ("freeze:position2@0", "valves", "a stuck position sensor"),
    ("freeze:pressure1@0", "valves", "a stuck pressure sensor 1"),
])
def test_a_miswired_plant_stops_at_its_step_before_closed_loop_motion(tmp_path, spec, step,
                                                                      says):
    status, report = commission(tmp_path, "--inject", spec)
    assert status == 1 and report["passed"] is False
    statuses = {s["name"]: s["status"] for s in report["steps"]}
    failed = STEP_NAMES.index(step)
    assert [statuses[n] for n in STEP_NAMES] == (["pass"] * failed + ["fail"]
                                                + ["not run"] * (3 - failed))
    failed_step = report["steps"][failed]
    assert says in failed_step["message"], failed_step["message"]
    # No closed-loop step ran: only the open-loop runs wrote telemetry, and every valve
    # command in them is the safe command or one of the configured pulses (a closed loop's
    # commands are not), ending at the safe command, the plant's valves at rest.
    config = load_config()
    safe_v = config.hardware.safe_command_v
    allowed = _open_loop_commands(list(config.runtime.commission.pulse_levels_v), safe_v)
    dirs = run_dirs(tmp_path)
    assert set(dirs) <= OPEN_LOOP_RUNS and dirs
    for run in dirs.values():
        tel = read_telemetry(run / "telemetry.ehst")
        commands = np.concatenate([tel["command1_v"], tel["command2_v"]])
        assert {round(float(v), 3) for v in commands} <= allowed
        assert tel["command1_v"][-1] == safe_v and tel["command2_v"][-1] == safe_v
    for s in report["steps"]:
        for ended in s["ended"]:
            assert ended["valve_input_v"] == [safe_v, safe_v]
    # A wrong direction is stopped at the pulse that showed it: no larger pulse followed.
    if spec.startswith("reverse:valve1") or spec.startswith("reverse:position1"):
        pulses = failed_step["figures"]["valve1"]["pulses"]
        assert [p["command_v"] for p in pulses] == [0.02]


def test_the_operator_refuses_a_step_and_nothing_of_it_runs(tmp_path, monkeypatch):
    monkeypatch.setattr("sys.stdin", io.StringIO("y\nno\n"))
    status = cli.main(["commission", "--backend", "virtual", "--lockstep", "--out",
                       str(tmp_path)])
    report = json.loads((tmp_path / "commission.json").read_text())
    assert status == 1
    assert [s["status"] for s in report["steps"]] == ["pass", "refused", "not run", "not run"]
    assert set(run_dirs(tmp_path)) == {"sensors"}


def test_no_answer_at_the_prompt_runs_nothing(tmp_path, monkeypatch):
    monkeypatch.setattr("sys.stdin", io.StringIO(""))  # EOF: no operator
    assert cli.main(["commission", "--backend", "virtual", "--lockstep", "--out",
                     str(tmp_path)]) == 1
    report = json.loads((tmp_path / "commission.json").read_text())
    assert report["steps"][0]["status"] == "refused"
    assert run_dirs(tmp_path) == {}


def test_the_commission_limits_are_checked_as_config(capsys, tmp_path):
    with pytest.raises(ConfigError) as exc:
        load_config(overrides=["runtime.commission.pulse_levels_v=[0.1, 5]"])
    assert "commission.pulse_levels_v: expected a list of valve commands" in str(exc.value)
    with pytest.raises(ConfigError) as exc:
        load_config(overrides=["runtime.commission.pulse_s=-1"])
    assert "commission.pulse_s: expected a number > 0" in str(exc.value)
    assert cli.main(["commission", "--yes", "--out", str(tmp_path / "x"), "--set",
                     "runtime.commission.decay_ratio_max=2"]) == 2
    assert "commission.decay_ratio_max: expected a number in (0, 1]" in capsys.readouterr().err
    (tmp_path / "used").mkdir()
    (tmp_path / "used" / "commission.json").write_text("{}")
    assert cli.main(["commission", "--yes", "--out", str(tmp_path / "used")]) == 2
    assert "exists and is not empty" in capsys.readouterr().err
    assert (tmp_path / "used" / "commission.json").read_text() == "{}"  # kept


@pytest.mark.parametrize(("spec", "problem"), [
    ("scale:position1@0:0", "must not be 0"),
    ("scale:position1@0", "needs an argument"),
    ("reverse:heartbeat1@0", "takes a target among"),
    ("scale:valve1@0:2", "takes a target among"),
])
def test_miswiring_kinds_refuse_what_cannot_be(spec, problem):
    with pytest.raises(InjectionError, match=problem):
        parse_injection(spec)


def test_the_sim_node_miswires_valves_and_sensors(config):
    """The same SimNode serves ``ehs-rt sim-node --inject``: a reversed valve drives its
    spool against the command; a scaled and a reversed sensor send their values so."""
    frame_map = FrameMap(config.dbc_path)
    sim = replace(config.hardware.sim_node, timing="lockstep",
                  inject=("reverse:valve1@0", "scale:position2@0:10", "reverse:force@0"))
    node_bus = can.Bus(interface="virtual", channel="commission-simnode")
    ctl = can.Bus(interface="virtual", channel="commission-simnode")
    try:
        node = SimNode(node_bus, frame_map, config.plant, sim, config.period_s)
        codecs = {c.frame_id: (name, c) for name, c in frame_map.by_name.items()}

        def send(name: str, **values: float) -> None:
            codec = frame_map[name]
            raw = [0.0] * len(codec.signals)
            for sig, v in values.items():
                raw[codec.signal(sig)] = v
            data = bytearray(codec.dlc)
            codec.encode(raw, data)
            ctl.send(can.Message(arbitration_id=codec.frame_id, data=data,
                                 is_extended_id=codec.is_extended))

        seen: dict[str, dict[str, float]] = {}
        for k in range(40):
            send("SYNC", Counter=k & 0xFF)
            node.poll(0.0)
            while (msg := ctl.recv(0)) is not None:
                name, codec = codecs[msg.arbitration_id]
                values = [0.0] * len(codec.signals)
                codec.decode(msg.data, values)
                seen[name] = {s.name: values[i] for i, s in enumerate(codec.signals)}
            send("AXIS1_VALVE", Command=0.5, Counter=k & 0xFF)
            send("AXIS2_VALVE", Command=0.0, Counter=k & 0xFF)
            node.poll(0.0)
        assert node.valve_input_v.tolist() == [-0.5, 0.0]
        state = node.state
        y2 = seen["AXIS2_POSITION"]["Position"]
        assert state[4] < -1e-3  # rod 1 pushed down, rod 2 dragged along by the coupling
        assert y2 == pytest.approx(10 * state[4], rel=0.05)
        assert seen["LOADCELL_FORCE"]["Force"] * (state[0] - state[4]) < 0  # sign reversed
        assert node.stats.injected["reverse:valve1@0"] > 0
    finally:
        node_bus.shutdown()
        ctl.shutdown()


NOISE = ["--set", "hardware.sim_node.position_noise_m=2e-6", "--set",
         "hardware.sim_node.pressure_noise_pa=2e4", "--set", "hardware.sim_node.force_noise_n=1"]


@pytest.mark.parametrize(("spec", "step", "says"), [
    (None, None, ""),
    ("reverse:valve1@0", "valves", "Pa) to tell valve 1's polarity from position sensor 1"),
    ("scale:force@0:10", "valves", "the load cell could not be weighed"),
    ("scale:position2@0:10", "valves", "a position sensor's scale"),
])
def test_with_sensor_noise_the_checks_judge_only_what_stands_out_of_it(tmp_path, spec, step,
                                                                      says):
    """The sim node's noise (2 um, 2e4 Pa, 1 N, the sensors of tests/test_identify.py):
    the healthy plant still passes; a pulse whose pressure change is within the noise does
    not decide a polarity, but its wrong motion still stops the pulses; a load cell whose
    noise (10 x) hides the coupling's force is not passed unchecked."""
    status, report = commission(tmp_path, *NOISE, *(("--inject", spec) if spec else ()))
    statuses = [s["status"] for s in report["steps"]]
    if spec is None:
        assert status == 0 and statuses == ["pass"] * 4
        std = report["steps"][0]["figures"]["p1_cyl1_pa"]["std"]
        assert 1.5e4 < std < 2.5e4
        return
    assert status == 1 and statuses == ["pass", "fail", "not run", "not run"]
    assert says in report["steps"][1]["message"], report["steps"][1]["message"]
    assert set(run_dirs(tmp_path)) <= OPEN_LOOP_RUNS


def test_commission_in_real_time_on_the_virtual_backend(tmp_path):
    """The same steps on the monotonic clock (the plant integrating the elapsed time, as a
    rig moves), shortened; a loaded machine may stall a cycle: max_stall_s 1 s. The open-loop
    steps pass and every run leaves the valves at the safe command."""
    short = ["--set", "safety.max_stall_s=1.0", "--set", "runtime.commission.settle_s=0.1",
             "--set", "runtime.commission.sensor_window_s=0.3", "--set",
             "runtime.commission.pulse_levels_v=[0.05, 0.2]", "--set",
             "runtime.commission.axis_loop_s=0.5", "--set",
             "runtime.commission.closed_loop_s=1.0"]
    cli.main(["commission", "--backend", "virtual", "--yes", "--out", str(tmp_path), *short])
    report = json.loads((tmp_path / "commission.json").read_text())
    assert report["mode"] == "realtime"
    steps = report["steps"]
    assert steps[0]["status"] == "pass" and steps[1]["status"] == "pass", steps[:2]
    for valve in ("valve1", "valve2"):
        pulses = steps[1]["figures"][valve]["pulses"]
        assert all(np.sign(p["moved_m"]) == np.sign(p["command_v"]) for p in pulses[-2:])
    for s in steps:
        for ended in s["ended"]:
            assert ended["valve_input_v"] == [0.0, 0.0]


def test_the_steps_count_from_the_activation(tmp_path):
    """A sensor that reports only from 0.3 s on delays the activation by 60 cycles: every
    step's schedule and figures count from it, so the plant (at rest until then) gives
    the same figures as without the delay."""
    _, plain = commission(tmp_path / "plain")
    status, late = commission(tmp_path / "late", "--inject", "drop:position1@0:for=0.3")
    assert status == 0
    for a, b in zip(plain["steps"], late["steps"], strict=True):
        assert b["status"] == "pass"
        assert [e["cycles"] + 60 for e in a["ended"]] == [e["cycles"] for e in b["ended"]]
        if a["name"] != "sensors":  # the window at rest is the same, its rows are too
            assert a["figures"] == b["figures"], a["name"]


def test_a_failed_step_is_logged_at_error_level(tmp_path):
    """stdout's log events: a passed step at info, a failed one at error (under journald
    `journalctl -p err` shows it)."""
    import subprocess
    import sys
    proc = subprocess.run([sys.executable, "-m", "ehs_rt.apps.cli", "commission", "--backend",
                           "virtual", "--lockstep", "--yes", "--out", str(tmp_path / "out"),
                           "--inject", "reverse:valve1@0"], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 1, proc.stderr
    results = [e for e in map(json.loads, proc.stdout.splitlines())
               if e["event"] == "commission_result"]
    assert [(e["step"], e["level"]) for e in results] == [("sensors", "info"),
                                                         ("valves", "error")]
