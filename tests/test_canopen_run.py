"""The canopen profile wired into the run: the simulated plant serves its nodes as CANopen
devices (drivers/simnode.py with drivers/canopen_device.py), and the CAN backend brings them
up before the loop, sends the controller's heartbeat every cycle and shuts them down after
(drivers/can_backend.py with drivers/canopen_bringup.py). docs/canopen.md.

No test asserts a wall-clock duration; the realtime ones use a generous max_stall_s.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import can
import pytest
import yaml

from ehs_rt import runtime
from ehs_rt.apps import cli, monitor
from ehs_rt.config import load_config
from ehs_rt.config.loader import DEFAULT_CONFIG_DIR
from ehs_rt.drivers import canopen_protocol as cp
from ehs_rt.drivers.canopen_bringup import bring_up, node_specs, shut_down
from ehs_rt.drivers.codec import SENSOR_FRAMES, STATUS_FRAME, VALVE_FRAMES, frame_map
from ehs_rt.drivers.inprocess import InProcessBus
from ehs_rt.drivers.simnode import SimNode
from ehs_rt.safety import CAUSE

CANOPEN = ["hardware.profile=canopen"]
REPO = Path(__file__).resolve().parents[1]
LO_NETNS = REPO / "tools" / "lo-netns"


def _drain(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (msg := bus.recv(0.0)) is not None:
        out.append(msg)
    return out


def _valve_frame(co_map, name: str, command_v: float) -> can.Message:
    codec = co_map[name]
    out = bytearray(codec.dlc)
    codec.encode([command_v], out)
    return can.Message(arbitration_id=codec.frame_id, data=out, is_extended_id=False)


def _sync(co_map) -> can.Message:
    return can.Message(arbitration_id=co_map["SYNC"].frame_id, data=b"\x01",
                       is_extended_id=False)


# --- the simulated plant as CANopen devices -------------------------------------------------
def test_simulated_nodes_boot_pre_operational_and_act_only_once_brought_up(co_config, co_map):
    channel = "co-sim-boot"
    node_bus, ctl = InProcessBus(channel), InProcessBus(channel)
    sim = replace(co_config.hardware.sim_node, timing="lockstep")
    node = SimNode(node_bus, co_map, co_config.plant, sim, co_config.period_s,
                   canopen=co_config.hardware.canopen)
    failsafe_v = sim.failsafe_command_v
    profile = co_config.hardware.canopen
    sensors = {co_map[n].frame_id for n in SENSOR_FRAMES}
    try:
        node.poll(0.0)
        boot = {m.arbitration_id: bytes(m.data) for m in _drain(ctl)}
        assert boot == {cp.HEARTBEAT_BASE + n.node_id: b"\x00" for n in profile.nodes.values()}
        assert not any(node.operational.values())
        # PRE-OPERATIONAL: no PDO on a SYNC, no set-point taken.
        node.handle(_sync(co_map))
        node.handle(_valve_frame(co_map, "AXIS1_VALVE", 2.0))
        assert not {m.arbitration_id for m in _drain(ctl)} & sensors
        assert node.valve_input_v[0] == failsafe_v and node.failsafe_active[0]

        specs = node_specs(profile, co_config.hardware.safe_command_v)
        heartbeat = cp.HeartbeatProducer(profile.controller.node_id, 0.02)
        node.start_thread()
        try:
            report = bring_up(ctl, specs, controller_node_id=profile.controller.node_id,
                              heartbeat=heartbeat)
        finally:
            node.stop()
        assert set(report.statusword.values()) == {cp.DSM_ACTIVE}
        assert all(node.operational.values())
        _drain(ctl)
        node.handle(_sync(co_map))
        assert {m.arbitration_id for m in _drain(ctl)} >= sensors
        node.handle(_valve_frame(co_map, "AXIS1_VALVE", 2.0))
        assert node.valve_input_v[0] == pytest.approx(2.0, abs=1e-3)

        node.start_thread()
        try:
            assert shut_down(ctl, specs, controller_node_id=profile.controller.node_id) == []
        finally:
            node.stop()
        # DISABLED: the fail-safe spool at once, and PRE-OPERATIONAL: no PDO any more.
        assert node.valve_input_v[0] == failsafe_v and node.failsafe_active[0]
        assert node.stats.failsafe_engagements[0] == 1
        _drain(ctl)
        node.handle(_sync(co_map))
        assert not {m.arbitration_id for m in _drain(ctl)} & sensors
    finally:
        node_bus.shutdown()
        ctl.shutdown()


def test_the_ehs_plant_keeps_every_node_operational_from_the_start(config):
    fm = frame_map(config)
    channel = "ehs-sim-nmt"
    node_bus, ctl = InProcessBus(channel), InProcessBus(channel)
    sim = replace(config.hardware.sim_node, timing="lockstep")
    node = SimNode(node_bus, fm, config.plant, sim, config.period_s)
    try:
        assert node.devices is None and all(node.operational.values())
        node.handle(can.Message(arbitration_id=fm["SYNC"].frame_id,
                                data=bytearray(fm["SYNC"].dlc), is_extended_id=False))
        ids = {m.arbitration_id for m in _drain(ctl)}
        assert {fm[n].frame_id for n in SENSOR_FRAMES} <= ids
    finally:
        node_bus.shutdown()
        ctl.shutdown()


def test_the_node_specs_come_from_the_profile(co_config):
    profile = co_config.hardware.canopen
    specs = {s.name: s for s in node_specs(profile, 0.0)}
    assert set(specs) == set(profile.nodes)
    for name, node in profile.nodes.items():
        spec = specs[name]
        assert (spec.node_id, spec.device_type, spec.vendor_id, spec.product_code) == (
            node.node_id, node.device_type, node.vendor_id, node.product_code)
        assert spec.heartbeat_producer_ms == profile.heartbeat_period_ms
    valve = specs["valve1"]
    assert valve.valve and valve.heartbeat_consumer_ms == profile.controller.valve_consumer_ms
    frame = profile.frames["AXIS1_VALVE"]
    assert valve.writes[-6:] == (
        (0x1400, 1, 0x80000000 | frame.cob_id), (0x1600, 0, 0), (0x1600, 1, 0x63000110),
        (0x1600, 0, 1), (0x1400, 2, 255), (0x1400, 1, frame.cob_id))
    assert not specs["position1"].valve and specs["position1"].heartbeat_consumer_ms == 0
    # The safe command in the RPDO's raw unit: 10 V / 16384 per digit.
    assert node_specs(profile, 1.0)[0].safe_setpoint == round(1.0 / 6.103515625e-4)


# --- ehs-rt run with the canopen profile ----------------------------------------------------
def _run(config, channel: str, tmp_path: Path, *, lockstep: bool = True,
         duration_s: float = 2.0, inject: tuple[str, ...] = ()) -> tuple[runtime.RunResult,
                                                                         list[can.Message]]:
    record = tmp_path / f"{channel}.log"
    opts = runtime.RunOptions(case="sine", controller="pid_rise", backend="virtual",
                              channel=channel, lockstep=lockstep, duration_s=duration_s,
                              record_path=str(record), progress=False, announce=False,
                              inject=inject)
    out = runtime.run(config, opts)
    return out, list(can.LogReader(str(record)))


def _sdo_write(msg: can.Message, node_id: int, index: int, value: int) -> bool:
    """An SDO expedited download request of ``value`` to ``index`` sub 0 of ``node_id``."""
    return (msg.arbitration_id == cp.SDO_RX_BASE + node_id and msg.data[0] & 0xE0 == 0x20
            and int.from_bytes(msg.data[1:3], "little") == index and msg.data[3] == 0
            and int.from_bytes(msg.data[4:6], "little") == value)


def _last_active(frames: list[can.Message], valves: list[int]) -> int:
    """The index of the frame that confirmed the last valve's ACTIVE statusword."""
    last = -1
    for node_id in valves:
        answers = [j for j, m in enumerate(frames)
                   if m.arbitration_id == cp.SDO_TX_BASE + node_id and m.data[0] == 0x4B
                   and int.from_bytes(m.data[1:3], "little") == cp.OBJ_STATUSWORD
                   and cp.dsm_state(int.from_bytes(m.data[4:6], "little")) == cp.DSM_ACTIVE]
        assert answers, f"node {node_id}: no statusword reading ACTIVE in the recording"
        last = max(last, answers[0])
    return last


def test_run_brings_the_nodes_up_runs_and_takes_them_down_all_in_the_recording(
        co_config, co_map, tmp_path):
    out, frames = _run(co_config, "co-run", tmp_path)
    assert out.final_state != "fault" and not out.faults
    assert out.cycles == round(2.0 / co_config.period_s)
    profile = co_config.hardware.canopen
    valves = [n.node_id for n in profile.nodes.values() if cp.profile_of(n.device_type) == 408]
    ids = [m.arbitration_id for m in frames]
    # Only the power-on boot-ups before the NMT reset communication; then the boot-ups
    # again, SDO, NMT start, the controlwords.
    first = ids.index(cp.NMT_COB_ID)
    assert {bytes(m.data) for m in frames[:first]} <= {b"\x00"}
    assert frames[first].data[0] == cp.NMT_RESET_COMMUNICATION
    assert any(m.arbitration_id == cp.NMT_COB_ID and m.data[0] == cp.NMT_START
               for m in frames)
    for node_id in valves:
        for cw in (cp.CONTROLWORD_DISABLED, cp.CONTROLWORD_HOLD, cp.CONTROLWORD_ACTIVE):
            assert any(_sdo_write(m, node_id, cp.OBJ_CONTROLWORD, cw) for m in frames)
    # No valve frame before every valve is ACTIVE; SYNC only after.
    active_at = _last_active(frames, valves)
    valve_ids = {co_map[n].frame_id for n in VALVE_FRAMES}
    assert not valve_ids & set(ids[:active_at])
    assert co_map["SYNC"].frame_id not in ids[:active_at]
    # The controller's heartbeat in the loop: every 50 ms of simulated time (lockstep).
    hb_id = cp.HEARTBEAT_BASE + profile.controller.node_id
    loop_hb = [m for m in frames[active_at:] if m.arbitration_id == hb_id]
    period_s = profile.controller.heartbeat_period_ms / 1e3
    assert abs(len(loop_hb) - 2.0 / period_s) <= 2
    assert loop_hb[1].data[0] == cp.NMT_OPERATIONAL
    # Shut down after the loop: each valve DISABLED, every node PRE-OPERATIONAL.
    last_sync = max(j for j, i in enumerate(ids) if i == co_map["SYNC"].frame_id)
    tail = frames[last_sync:]
    for node_id in valves:
        assert any(_sdo_write(m, node_id, cp.OBJ_CONTROLWORD, cp.CONTROLWORD_DISABLED)
                   for m in tail)
    assert any(m.arbitration_id == cp.NMT_COB_ID
               and m.data[0] == cp.NMT_ENTER_PRE_OPERATIONAL for m in tail)
    # The amplifiers applied every set-point of the loop and never went fail-safe in it.
    sim = out.sim_node
    assert sim["valve_accepted"][0] >= out.cycles - 1
    assert sim["failsafe_engagements"] == [1, 1]  # the shutdown's DISABLED, each
    assert min(sim["failsafe_time_s"]) >= (out.cycles - 1) * co_config.period_s


def test_run_realtime_with_the_canopen_profile(tmp_path):
    config = load_config(overrides=[*CANOPEN, "safety.max_stall_s=1.0"])
    out, frames = _run(config, "co-run-rt", tmp_path, lockstep=False, duration_s=1.0)
    assert out.final_state != "fault", out.faults
    assert out.sim_node["valve_accepted"][0] > 0
    hb_id = cp.HEARTBEAT_BASE + config.hardware.canopen.controller.node_id
    assert sum(m.arbitration_id == hb_id for m in frames) >= 1.0 / 0.05 - 2


def _lo_netns_works() -> bool:
    if not os.access(LO_NETNS, os.X_OK):
        return False
    probe = subprocess.run([str(LO_NETNS), "true"], capture_output=True, timeout=30)
    return probe.returncode == 0


def test_two_processes_over_udp_multicast_bring_up_and_run(tmp_path):
    """Controller and sim node as two processes, in lockstep (a loaded machine makes a
    realtime start's first frames late: that is tests/test_two_process.py's subject, this
    one's is the bring-up over a python-can bus and the loop after it)."""
    if not _lo_netns_works():
        pytest.skip("no loopback-only network namespace here (tools/lo-netns)")
    cli = [sys.executable, "-m", "ehs_rt.apps.cli"]
    group = "239.0.0.7"
    script = (f"{' '.join(cli)} sim-node --interface udp_multicast --channel {group} "
              f"--timing lockstep --profile canopen --duration 60 2>{tmp_path}/sim.err & "
              f"sleep 2; {' '.join(cli)} run --backend udp_multicast --channel {group} "
              f"--profile canopen --duration 2 --lockstep --quiet "
              f"--metrics-json {tmp_path}/m.json >{tmp_path}/run.out 2>{tmp_path}/run.err; "
              "rc=$?; kill $! 2>/dev/null; wait; exit $rc")
    env = {**os.environ, "CAN_CONFIG": '{"port": 43219}'}
    t0 = time.monotonic()
    proc = subprocess.run([str(LO_NETNS), "sh", "-c", script], env=env, cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    run_out = (tmp_path / "run.out").read_text()
    assert proc.returncode == 0, (time.monotonic() - t0, run_out[-2000:],
                                  (tmp_path / "run.err").read_text()[-2000:])
    run_err = (tmp_path / "run.err").read_text()
    assert '"canopen_done"' in run_out  # the log events on stdout, the summary on stderr
    assert "FAULT" not in run_err
    assert "400 cycles" in run_err


# --- the devices' injected faults ------------------------------------------------------------
def _cli_run(capsys, tmp_path: Path, channel: str, *extra: str) -> tuple[int, str, str,
                                                                          list[can.Message]]:
    record = tmp_path / f"{channel}.log"
    rc = cli.main(["run", "--backend", "virtual", "--lockstep", "--profile", "canopen",
                   "--duration", "2", "--quiet", "--channel", channel, "--record",
                   str(record), *extra])
    out, err = capsys.readouterr()
    frames = list(can.LogReader(str(record))) if record.exists() else []
    return rc, out, err, frames


def _valve_frames(co_map, frames: list[can.Message]) -> list[can.Message]:
    ids = {co_map[n].frame_id for n in VALVE_FRAMES}
    return [m for m in frames if m.arbitration_id in ids]


@pytest.mark.parametrize(("inject", "message"), [
    ("no_boot:position2@0", "node 4 (position2): no boot-up message (0x704 with 0x00) within "
                            "2 s of NMT reset communication"),
    ("wrong_device_type:pressure1@0:0x00020196",
     "node 5 (pressure1): object 0x1000 (device type) is 0x00020196 (CiA 406 encoder), "
     "expected 0x00020194 (CiA 404 measuring device)"),
    ("sdo_abort:valve2@0:0x1017", "node 2 (valve2): SDO write of 0x1017:00 (producer "
                                  "heartbeat time, ms) = 0x64 aborted: Code 0x08000020"),
    ("sdo_abort:position1@0:0x1A00,sub=1,code=0x06040041",
     "node 3 (position1): SDO write of 0x1A00:01 (Mapped object 1) = 0x60040020 aborted: "
     "Code 0x06040041"),
    ("stuck_disabled:valve2@0", "node 2 (valve2): statusword 0x6041 shows DISABLED "
                                "(statusword 0x0009) 1 s after controlword 0x6040 = 0x0003, "
                                "expected HOLD"),
])
def test_a_failed_bring_up_is_exit_2_naming_the_node_and_no_valve_ever_moves(
        capsys, tmp_path, co_map, inject, message):
    channel = "co-fail-" + inject.split(":")[0]
    rc, _out, err, frames = _cli_run(capsys, tmp_path, channel, "--inject", inject)
    assert rc == 2, err
    assert message in err
    # The loop never started: no SYNC, no valve frame (not even a safe one) was sent.
    assert frames, "the recording holds the bring-up"
    assert co_map["SYNC"].frame_id not in {m.arbitration_id for m in frames}
    assert _valve_frames(co_map, frames) == []
    if inject.startswith("stuck_disabled"):
        # valve1 was ACTIVE before valve2 failed: back to DISABLED before the error.
        assert any(_sdo_write(m, 1, cp.OBJ_CONTROLWORD, cp.CONTROLWORD_DISABLED)
                   for m in frames[_last_active(frames, [1]):])


def _fault_time_s(out: str) -> float:
    line = next(x for x in out.splitlines() if x.startswith("FAULT at t = "))
    return float(line.split("=")[1].split()[0])


def test_an_injected_emcy_is_the_latched_fault_emcy_exit_3(capsys, tmp_path, co_map):
    rc, _stdout, err, frames = _cli_run(capsys, tmp_path, "co-emcy", "--inject",
                                    "emcy:valve1@1.0:0x5000")
    assert rc == 3, err  # the summary and its FAULT line are on stderr
    assert "emcy" in err and "device=valve1" in err and "error_code=0x5000" in err
    assert "meaning=device hardware" in err
    assert _fault_time_s(err) == pytest.approx(1.0, abs=0.006)
    assert any(m.arbitration_id == cp.EMCY_BASE + 1 for m in frames)


@pytest.mark.parametrize("node", ["valve1", "position1"])
def test_a_node_dropping_out_of_operational_mid_run_is_a_latched_fault(capsys, tmp_path,
                                                                       co_config, co_map,
                                                                       node):
    rc, _stdout, err, frames = _cli_run(capsys, tmp_path, f"co-preop-{node}", "--inject",
                                    f"pre_operational:{node}@1.0")
    assert rc == 3, err  # the summary and its FAULT line are on stderr
    period_s = co_config.period_s
    if node == "valve1":
        # Its RPDOs go unused (the valve at its fail-safe spool); its next heartbeat says so.
        assert "node_not_operational" in err and f"device={node}" in err
        assert "state=PRE-OPERATIONAL" in err
        hb_s = co_config.hardware.canopen.heartbeat_period_ms / 1e3
        assert 1.0 <= _fault_time_s(err) <= 1.0 + hb_s + period_s
    else:
        # A sensor's PDOs stop at once: missing frames or its heartbeat, whichever first.
        fault = next(x for x in err.splitlines() if x.startswith("FAULT"))
        assert ("node_not_operational" in fault and f"device={node}" in fault) or (
            "sensor_missing" in fault)
        bound_s = (co_config.safety.max_missing_cycles + 1) * period_s
        assert 1.0 <= _fault_time_s(err) <= 1.0 + bound_s + 1e-9
    # From the fault on, only the safe command goes to the valves (raw 0: 0 V).
    fault_cycle = round(_fault_time_s(err) / period_s)
    syncs = [j for j, m in enumerate(frames) if m.arbitration_id == co_map["SYNC"].frame_id]
    after = frames[syncs[fault_cycle + 1]:]
    assert {bytes(m.data) for m in _valve_frames(co_map, after)} == {b"\x00\x00"}


@pytest.mark.parametrize(("args", "message"), [
    (["--inject", "pre_operational:valve9@1.0"],
     "expected a node of the canopen profile (valve1, valve2, position1"),
    (["--inject", "no_boot:valve1@1.0"], "no_boot acts at the bring-up, before the loop's "
                                         "time 0: give @0, got @1"),
    (["--inject", "stuck_disabled:position1@0"], "stuck_disabled is a CiA 408 valve's fault"),
    (["--inject", "emcy:valve1@1.0"], "emcy needs an argument"),
    (["--inject", "emcy:valve1@1.0:0x10000"], "expected the EMCY error code"),
])
def test_device_faults_that_cannot_act_are_refused_before_the_run(capsys, args, message):
    try:
        rc = cli.main(["run", "--backend", "virtual", "--lockstep", "--profile", "canopen",
                       "--duration", "2", "--quiet", *args])
    except SystemExit as exc:  # argparse refuses what does not parse
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2 and message in err, err


def test_a_device_fault_needs_a_canopen_profile(capsys):
    rc = cli.main(["run", "--backend", "virtual", "--lockstep", "--duration", "2", "--quiet",
                   "--inject", "pre_operational:valve1@1.0"])
    err = capsys.readouterr().err
    assert rc == 2 and "the ehs profile has no CANopen nodes" in err, err


# --- docs/canopen.md's worked examples --------------------------------------------------------
def _doc_examples() -> dict[str, dict]:
    text = (REPO / "docs" / "canopen.md").read_text()
    blocks = re.findall(r"<!-- example: (\w+) -->\n```yaml\n(.*?)```", text, flags=re.DOTALL)
    return {name: yaml.safe_load(body)[name] for name, body in blocks}


def test_the_worked_examples_of_docs_canopen_are_accepted(tmp_path, capsys):
    examples = _doc_examples()
    assert set(examples) == {"AXIS1_POSITION", "AXIS1_PRESSURE", "AXIS1_VALVE"}
    directory = tmp_path / "config"
    shutil.copytree(DEFAULT_CONFIG_DIR, directory)
    profile_file = directory / "canopen" / "profile.yaml"
    profile = yaml.safe_load(profile_file.read_text())
    profile["frames"].update(examples)
    profile_file.write_text(yaml.safe_dump(profile))
    assert cli.main(["check-config", str(directory), "--profile", "canopen"]) == 0
    assert capsys.readouterr().out.strip().endswith("ok")
    fm = frame_map(load_config(directory, overrides=CANOPEN))

    def decode(name: str, *raw: int) -> tuple[int, list[float]]:
        codec = fm[name]
        data = bytearray(codec.dlc)
        at = 0
        for value, signal in zip(raw, codec.signals, strict=True):
            size = signal.length_bits // 8
            data[at:at + size] = value.to_bytes(size, "little", signed=True)
            at += size
        out = [0.0] * len(codec.signals)
        return codec.decode(data, out), out

    # The encoder: 12 500 um is the rod's zero, 1 um per digit.
    assert decode("AXIS1_POSITION", 12500) == (0, [pytest.approx(0.0, abs=1e-12)])
    assert decode("AXIS1_POSITION", 512500)[1] == [pytest.approx(0.5)]
    # The 4-20 mA transducer: 4 mA is 0 bar, 20 mA 400 bar, a broken wire out of range.
    assert decode("AXIS1_PRESSURE", 4000, 20000) == (0, [pytest.approx(0.0),
                                                         pytest.approx(4.0e7)])
    assert decode("AXIS1_PRESSURE", 0, 12000)[0] != 0
    # The valve: +-10 V is +-0x4000.
    codec = fm["AXIS1_VALVE"]
    out = bytearray(codec.dlc)
    codec.encode([10.0], out)
    assert int.from_bytes(out[:2], "little", signed=True) == 0x4000
    codec.encode([-5.0], out)
    assert int.from_bytes(out[:2], "little", signed=True) == -0x2000


# --- the controller's status PDO and the safe state's controlword -----------------------------
def _decoded(co_config, tmp_path: Path, frames: list[can.Message], frame_id: int) -> list[dict]:
    """The frames of ``frame_id`` decoded with the DBC that ``ehs-rt dbc`` writes."""
    import cantools  # the standard decoder of a trace, as docs/canopen.md uses it
    dbc = tmp_path / "canopen.dbc"
    assert cli.main(["dbc", "--profile", "canopen", "--out", str(dbc)]) == 0
    db = cantools.database.load_file(str(dbc))
    return [db.decode_message(m.arbitration_id, m.data, decode_choices=False)
            for m in frames if m.arbitration_id == frame_id]


@pytest.mark.parametrize("inject", ["", "drop:position1@1.0", "emcy:valve1@1.0:0x5000"])
def test_the_status_pdo_carries_state_fault_and_cycle_every_cycle(capsys, tmp_path, co_config,
                                                                  co_map, inject):
    rc, _out, err, frames = _cli_run(capsys, tmp_path, "co-status" + inject.split(":")[0],
                                     *(["--inject", inject] if inject else []))
    status = co_config.hardware.canopen.controller.status
    rows = _decoded(co_config, tmp_path, frames, status.cob_id)
    cycles = round(2.0 / co_config.period_s)
    assert [r["Cycle"] for r in rows] == list(range(cycles))  # one a cycle, in order
    active = runtime.STATE_NAMES.index("active")
    if not inject:
        assert rc == 0, err
        assert {(r["State"], r["FaultCode"]) for r in rows} == {(active, 0)}
    else:
        assert rc == 3, err
        fault = next(x for x in err.splitlines() if x.startswith("FAULT"))
        cause = fault.split(": ")[1].split()[0]
        k = int(re.search(r"cycle=(\d+)", fault)[1])
        assert {(r["State"], r["FaultCode"]) for r in rows[:k]} == {(active, 0)}
        assert {(r["State"], r["FaultCode"]) for r in rows[k:]} == {
            (runtime.STATE_NAMES.index("fault"), CAUSE[cause].code)}
        assert cause == ("sensor_missing" if inject.startswith("drop") else "emcy")
    # ehs-rt monitor shows it: the status frame is the controller's (CONTROLLER sends it,
    # with State and FaultCode), read from the recording.
    state = monitor.MonitorState(co_map, co_config.hardware.bitrate_bit_s, rate_hz=200.0)
    assert state.controller_status == STATUS_FRAME
    for m in frames:
        state.update(m)
    shown = state.controller()
    assert (shown["state"], shown["fault"]) == (("fault", cause) if inject else ("active", ""))
    # Each cycle's status frame comes after its SYNC and its valve frames, before the next.
    sync_id, valve_ids = co_map["SYNC"].frame_id, {co_map[n].frame_id for n in VALVE_FRAMES}
    ids = [m.arbitration_id for m in frames]
    first = ids.index(sync_id)
    cycle = ids[first:ids.index(sync_id, first + 1)]
    assert cycle.index(status.cob_id) > max(cycle.index(v) for v in valve_ids)


@pytest.mark.parametrize("inject", ["drop:position1@1.0", "emcy:valve1@1.0:0x5000"])
def test_the_safe_state_drives_each_valves_controlword_to_disabled(tmp_path, co_config, co_map,
                                                                   inject):
    out, frames = _run(co_config, "co-cw-" + inject.split(":")[0], tmp_path, inject=(inject,))
    assert out.final_state == "fault"
    fault_s = out.faults[0]["cycle"] * co_config.period_s
    ids = [m.arbitration_id for m in frames]
    syncs = [j for j, i in enumerate(ids) if i == co_map["SYNC"].frame_id]
    fault_cycle = out.faults[0]["cycle"]
    # The controlword RPDO of each valve: DISABLED (0x0001), once, in the fault's cycle
    # (after its SYNC, before the next), and none before.
    for name in ("AXIS1_CONTROLWORD", "AXIS2_CONTROLWORD"):
        sent = [(j, bytes(m.data)) for j, m in enumerate(frames)
                if m.arbitration_id == co_map[name].frame_id]
        assert [data for _, data in sent] == [cp.CONTROLWORD_DISABLED.to_bytes(2, "little")]
        assert syncs[fault_cycle] < sent[0][0] < syncs[fault_cycle + 1]
    # The simulated valves went to their fail-safe spool then, by the controlword (valve1's
    # own EMCY faulted it first in the emcy case), long before the shutdown's SDO.
    sim = out.sim_node
    assert sim["failsafe_engagements"] == [1, 1]
    assert sim["failsafe_time_s"] == pytest.approx([fault_s, fault_s], abs=co_config.period_s)
    assert sim["valve_input_v"] == [co_config.hardware.sim_node.failsafe_command_v] * 2
    reasons = {name: v["failsafe_reasons"][0] for name, v in sim["valves"].items()}
    assert reasons["valve2"] == "controlword 0x0001"
    assert reasons["valve1"] == ("EMCY 0x5000" if "emcy" in inject else "controlword 0x0001")
    assert {v["dsm_state"] for v in sim["valves"].values()} <= {"DISABLED", "FAULT_DISABLED"}


# --- the operator's fault reset at bring-up, and the profile's SDO writes ----------------------
def test_reset_faults_flag_is_the_hardware_key():
    from ehs_rt.apps.options import config_from_args
    parser = cli.build_parser()
    args = parser.parse_args(["run", "--profile", "canopen", "--reset-faults"])
    assert "hardware.reset_faults=true" in args.overrides
    assert config_from_args(args).hardware.reset_faults is True
    args = parser.parse_args(["run", "--profile", "canopen"])
    assert config_from_args(args).hardware.reset_faults is False


def test_a_second_bring_up_after_a_killed_controller_needs_the_operators_reset(co_config,
                                                                               co_map):
    """The first controller brings the valves up and dies (no shutdown, its heartbeat
    stops): each valve's consumer latches a fault. The next bring-up refuses them, naming
    the fault, unless hardware.reset_faults (run --reset-faults) says to reset them."""
    from ehs_rt import hal
    from ehs_rt.drivers.can_backend import INPROCESS, CanBackend
    channel = "co-reset-faults"
    sim = replace(co_config.hardware.sim_node, timing="realtime")
    node = SimNode(InProcessBus(channel), co_map, co_config.plant, sim, co_config.period_s,
                   canopen=co_config.hardware.canopen)
    valves = [node.canopen_devices[n] for n in ("valve1", "valve2")]

    def backend(reset: bool) -> CanBackend:
        return CanBackend(replace(co_config.hardware, reset_faults=reset), co_map,
                          co_config.period_s, interface=INPROCESS, channel=channel)

    node.start_thread()
    try:
        first = backend(False)
        first.configure()
        assert {v.dsm_state for v in valves} == {cp.DSM_ACTIVE}
        first.bus.shutdown()  # killed: no shutdown of its nodes, no more heartbeats
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and {v.dsm_state for v in valves} != {
                cp.DSM_FAULT_DISABLED}:
            time.sleep(0.01)
        assert {v.dsm_state for v in valves} == {cp.DSM_FAULT_DISABLED}
        with pytest.raises(hal.HardwareError, match=r"node 1 \(valve1\): the valve's statusword "
                                                    r"0x6041 shows .* it latched a fault"):
            backend(False).configure()
        assert not any(v.applies_setpoint for v in valves)
        again = backend(True)
        again.configure()
        try:
            assert {v.dsm_state for v in valves} == {cp.DSM_ACTIVE}
            resets = [s for s in again.canopen_report.steps
                      if s.get("name") == "controlword: fault reset"]
            assert [s["node"] for s in resets] == [1, 2]
        finally:
            again.shutdown()
    finally:
        node.stop()
        node.bus.shutdown()


def test_the_profiles_sdo_writes_go_first_logged_in_the_recording(capsys, tmp_path, co_config):
    rc, out, err, frames = _cli_run(capsys, tmp_path, "co-sdo-writes", "--duration", "0.1")
    assert rc == 0, err
    for name in ("valve1", "valve2"):
        node = co_config.hardware.canopen.nodes[name]
        assert [(w.index, w.subindex, w.value, w.type) for w in node.sdo_writes] == [
            (0x6042, 0, 1, "INTEGER8")]
        # An expedited download of one byte (0x2F) of 0x6042:00 = 1, before the node's PDO
        # parameters (0x1400..).
        requests = [m for m in frames if m.arbitration_id == cp.SDO_RX_BASE + node.node_id
                    and m.data[0] & 0xE0 == 0x20]
        objects = [int.from_bytes(m.data[1:3], "little") for m in requests]
        at = objects.index(0x6042)
        assert requests[at].data[0] == 0x2F and requests[at].data[3:5] == b"\x00\x01"
        assert at < objects.index(0x1400)
        logged = [e for e in map(json.loads, out.splitlines())
                  if e["event"] == "canopen_sdo_write" and e["node"] == node.node_id]
        assert {k: logged[0][k] for k in ("object", "name", "value")} == {
            "object": "0x6042:00", "name": "Device mode", "value": "0x1"}


def test_a_rejected_sdo_write_of_the_profile_is_exit_2_naming_it(capsys, tmp_path, co_map):
    rc, _out, err, frames = _cli_run(capsys, tmp_path, "co-sdo-rejected", "--inject",
                                     "sdo_abort:valve1@0:0x6042,code=0x06090030")
    assert rc == 2, err
    assert ("node 1 (valve1): SDO write of 0x6042:00 (Device mode) = 0x1 aborted: "
            "Code 0x06090030") in err
    assert _valve_frames(co_map, frames) == []


@pytest.mark.parametrize(("writes", "key", "message"), [
    ("[{index: 0x6042, value: 1, type: UNSIGNED16}]", "nodes.valve1.sdo_writes[0].type",
     "expected INTEGER8, the type of 0x6042 sub-index 0"),
    ("[{index: 0x6042, value: 300}]", "nodes.valve1.sdo_writes[0].value",
     "expected a value of INTEGER8 (-128 to 127), got 300"),
    ("[{index: 0x2100, value: 5}]", "nodes.valve1.sdo_writes[0].type",
     "missing: ", ),
    ("[{index: 0x2100, value: 5, type: FLOAT}]", "nodes.valve1.sdo_writes[0].type",
     "expected one of INTEGER8"),
    ("{index: 0x6042}", "nodes.valve1.sdo_writes", "expected a list"),
])
def test_a_profile_sdo_write_that_cannot_be_encoded_is_a_config_error(tmp_path, writes, key,
                                                                      message):
    from ehs_rt.config import ConfigError
    directory = tmp_path / "config"
    shutil.copytree(DEFAULT_CONFIG_DIR, directory)
    profile = directory / "canopen" / "profile.yaml"
    text = profile.read_text()
    old = "    sdo_writes: [{index: 0x6042, value: 1, type: INTEGER8}]\n"
    assert text.count(old) == 2
    profile.write_text(text.replace(old, f"    sdo_writes: {writes}\n", 1))
    with pytest.raises(ConfigError) as caught:
        load_config(directory, overrides=CANOPEN)
    text = str(caught.value)
    assert key in text and message in text, text


def test_the_controlword_frames_of_the_safe_state_and_of_a_new_activation(co_config, co_map):
    from ehs_rt.drivers.can_backend import CanBackend
    channel = "co-cw-frames"
    bus, listener = InProcessBus(channel), InProcessBus(channel)
    backend = CanBackend(co_config.hardware, co_map, co_config.period_s, bus=bus)
    cw = {co_map[n].frame_id: n for n in ("AXIS1_CONTROLWORD", "AXIS2_CONTROLWORD")}

    def controlwords() -> list[tuple[str, int]]:
        return [(cw[m.arbitration_id], int.from_bytes(m.data, "little"))
                for m in _drain(listener) if m.arbitration_id in cw]

    try:
        backend.configure()
        backend.activate()
        assert controlwords() == []  # the bring-up made them ACTIVE: nothing to send
        backend.error()
        assert controlwords() == [("AXIS1_CONTROLWORD", cp.CONTROLWORD_DISABLED),
                                  ("AXIS2_CONTROLWORD", cp.CONTROLWORD_DISABLED)]
        backend.write_safe()  # the safe command of the cycles after: no controlword again
        assert controlwords() == []
        backend.recover()
        backend.activate()  # after a reset: HOLD, ACTIVE, before any set-point
        assert controlwords() == [(name, value) for name in cw.values()
                                  for value in (cp.CONTROLWORD_HOLD, cp.CONTROLWORD_ACTIVE)]
        backend.deactivate()  # the end of the loop is a safe state too
        assert controlwords() == [("AXIS1_CONTROLWORD", cp.CONTROLWORD_DISABLED),
                                  ("AXIS2_CONTROLWORD", cp.CONTROLWORD_DISABLED)]
    finally:
        backend.shutdown()
        listener.shutdown()
