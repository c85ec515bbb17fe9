"""Bus integrity (issue 14, item 3; docs/safety.md, "Threat model"): the backend's own echoes
told from a foreign transmitter on its IDs, heartbeats checked for DLC and NMT state, the
monitor's latch for both, the simulated amplifier's strict counter, and the optional
network-namespace deployment files.

The third-node scenarios of the safety table (tests/test_safety.py runs them) cover the
same faults end to end in one process; tests/test_two_process.py has them over
udp_multicast, tests/test_socketcan_vm.py over vcan0.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from dataclasses import replace
from pathlib import Path

import can
import pytest
import structlog

from ehs_rt import hal
from ehs_rt.apps.safety_table import SCENARIOS, run_scenario
from ehs_rt.drivers.can_backend import ECHO_DEPTH, CanBackend, receives_own
from ehs_rt.drivers.codec import FrameMap
from ehs_rt.drivers.faults import new_message
from ehs_rt.drivers.inprocess import InProcessBus
from ehs_rt.drivers.simnode import SimNode
from ehs_rt.safety import SafetyMonitor

ROOT = Path(__file__).resolve().parents[1]
NETNS = ROOT / "systemd" / "can-netns"


@pytest.fixture
def frame_map(config) -> FrameMap:
    return FrameMap(config.dbc_path)


def frame(frame_map: FrameMap, name: str, **values: float) -> can.Message:
    codec = frame_map[name]
    msg = new_message(codec)
    signals = [values.get(sig.name, 0.0) for sig in codec.signals]
    assert codec.encode(signals, msg.data) == 0
    return msg


class Rig:
    """The backend on an in-process channel (echoing or not), the simulated plant in lockstep
    as its peer, and a third bus for the frames a test puts on the wire."""

    def __init__(self, config, frame_map: FrameMap, channel: str, echo: bool):
        self.node_bus = InProcessBus(channel=channel)
        sim = replace(config.hardware.sim_node, timing="lockstep")
        self.node = SimNode(self.node_bus, frame_map, config.plant, sim, config.period_s)
        self.bus = InProcessBus(channel=channel, receive_own_messages=echo)
        self.third = InProcessBus(channel=channel)
        self.backend = CanBackend(config.hardware, frame_map, config.period_s, bus=self.bus,
                                  peer=lambda: self.node.poll(0.0), lockstep=True)
        self.k = 0

    def cycle(self) -> hal.Measurements:
        m = self.backend.read(self.k, self.k * self.backend.period_s)
        self.backend.write(self.backend.commands)
        self.k += 1
        return m

    def close(self) -> None:
        self.backend.shutdown()
        for bus in (self.bus, self.node_bus, self.third):
            bus.shutdown()


@pytest.fixture
def rig(config, frame_map, request):
    made = []

    def make(echo: bool, active: bool = True) -> Rig:
        """configured, and activated unless ``active`` is False."""
        r = Rig(config, frame_map, f"bus-integrity-{request.node.name}-{len(made)}", echo)
        made.append(r)
        r.backend.configure()
        if active:
            r.backend.activate()
        return r

    yield make
    for r in made:
        r.close()


def test_receives_own_says_which_buses_echo():
    buses = [InProcessBus(channel="echo-probe", receive_own_messages=own) for own in (True, False)]
    virtual = can.Bus(interface="virtual", channel="echo-probe-v", receive_own_messages=True)
    try:
        assert [receives_own(b) for b in buses] == [True, False]
        assert receives_own(virtual)
    finally:
        for b in (*buses, virtual):
            b.shutdown()


@pytest.mark.parametrize("echo", [True, False])
def test_own_frames_are_not_foreign_on_either_kind_of_bus(rig, echo):
    r = rig(echo)
    for _ in range(20):
        r.cycle()
    assert r.backend.stats.foreign_frames == 0
    assert r.backend.faults() == []
    # Echoes come back and are matched: at most the last cycle's are still outstanding.
    assert sum(len(q) for q in r.backend._echo_queues.values()) <= (3 if echo else 0)


@pytest.mark.parametrize("echo", [True, False])
@pytest.mark.parametrize("name", ["SYNC", "AXIS1_VALVE", "AXIS2_VALVE"])
def test_a_frame_on_our_id_that_we_did_not_send_is_foreign(rig, frame_map, echo, name):
    r = rig(echo)
    for _ in range(5):
        r.cycle()
    values = {"Counter": 77} if name == "SYNC" else {"Command": 3.0, "Counter": 9}
    r.third.send(frame(frame_map, name, **values))
    r.cycle()
    stats = r.backend.stats
    assert stats.foreign_frames == 1
    assert stats.last_foreign_id == frame_map[name].frame_id
    assert [f["cause"] for f in r.backend.faults()] == ["foreign_transmitter"]
    assert r.backend.faults()[0]["frame"] == hex(frame_map[name].frame_id)


@pytest.mark.parametrize("age", [0, 2])
def test_a_replay_of_our_own_frame_is_foreign(rig, age):
    """A copy of the valve frame just sent (its echo came first) or of one two cycles old:
    its payload is no longer awaited, so it is not ours."""
    r = rig(True)
    r.cycle()
    sent = r.backend._valve_msgs[0]
    copy = can.Message(arbitration_id=sent.arbitration_id, is_extended_id=sent.is_extended_id,
                       data=bytes(sent.data))
    for _ in range(age):
        r.cycle()
    r.third.send(copy)
    r.cycle()
    assert r.backend.stats.foreign_frames == 1


def test_a_lost_echo_does_not_make_the_next_one_foreign(rig):
    r = rig(True)
    r.cycle()
    r.cycle()
    # The bus loses the echoes of this cycle's valve frames (a full socket buffer).
    r.backend.read(r.k, 0.0)
    r.backend.write(r.backend.commands)
    r.k += 1
    queue = r.bus._queue
    valve_ids = {msg.arbitration_id for msg in r.backend._valve_msgs}
    kept = [msg for msg in queue if msg.arbitration_id not in valve_ids]
    assert len(kept) < len(queue)
    queue.clear()
    queue.extend(kept)
    for _ in range(2 * ECHO_DEPTH):
        r.cycle()
    assert r.backend.stats.foreign_frames == 0


def test_a_backlog_of_late_echoes_is_still_ours(rig):
    """A loop that fell behind: the echoes of 100 cycles' frames wait in the receive queue
    and come all at once (seen over vcan0 in a slow VM, where a FIFO of 8 called them a
    foreign transmitter)."""
    r = rig(True)
    r.cycle()
    own_ids = set(r.backend._echo_queues)
    held = []
    for _ in range(100):
        r.cycle()
        queue = r.bus._queue
        held += [msg for msg in queue if msg.arbitration_id in own_ids]
        kept = [msg for msg in queue if msg.arbitration_id not in own_ids]
        queue.clear()
        queue.extend(kept)
    assert len(held) >= 200
    r.bus._queue.extend(held)
    for _ in range(50):  # a read takes a bounded number of frames: the backlog takes cycles
        r.cycle()
    assert r.backend.stats.foreign_frames == 0


def test_echo_depth_bounds_the_payloads_kept(rig):
    r = rig(True)
    r.bus.receive_own_messages = False  # the echoes stop coming: nothing grows
    for _ in range(3 * ECHO_DEPTH):
        r.cycle()
    assert all(len(q) == ECHO_DEPTH for q in r.backend._echo_queues.values())


def test_on_socketcan_the_backend_receives_its_own_ids_and_its_own_frames(
        monkeypatch, config, frame_map, request):
    """The kernel filters pass SYNC and the valve IDs too, and the socket is opened with
    receive_own_messages (python-can's virtual bus stands in: the same filter semantics)."""
    opened = []
    real_bus = can.Bus
    channel = f"bus-integrity-{request.node.name}"

    def fake_bus(**kw):
        opened.append(dict(kw))
        bus = real_bus(**{**kw, "interface": "virtual", "channel": channel})
        opened.append(bus)
        return bus

    monkeypatch.setattr(can, "Bus", fake_bus)
    backend = CanBackend(config.hardware, frame_map, config.period_s, interface="socketcan",
                         channel="can0")
    sender = real_bus(interface="virtual", channel=channel)
    try:
        backend.configure()
        kw = opened[0]
        assert kw["interface"] == "socketcan" and kw["receive_own_messages"] is True
        ids = {f["can_id"] for f in kw["can_filters"]}
        assert {frame_map[n].frame_id for n in ("SYNC", "AXIS1_VALVE", "AXIS2_VALVE")} <= ids
        assert backend._echoes  # the bus hands back what the backend sends
        backend.activate()
        sender.send(frame(frame_map, "AXIS2_VALVE", Command=1.0, Counter=3))
        backend.read(0, 0.0)
        # Its own SYNC and safe commands came back as echoes; the sender's frame did not.
        assert backend.stats.foreign_frames == 1
        assert backend.stats.last_foreign_id == frame_map["AXIS2_VALVE"].frame_id
    finally:
        backend.shutdown()
        sender.shutdown()
        for bus in opened[1::2]:
            bus.shutdown()


def _heartbeat(frame_map: FrameMap, name: str, data: bytes) -> can.Message:
    return can.Message(arbitration_id=frame_map[name].frame_id, is_extended_id=False,
                       data=data)


def test_pre_operational_is_alive_only_before_activation(rig, frame_map):
    r = rig(False, active=False)
    r.third.send(_heartbeat(frame_map, "AXIS2_HEARTBEAT", b"\x7f"))
    r.cycle()
    names = r.backend.heartbeat_names
    assert r.backend.heartbeat_cycle[names.index("AXIS2_HEARTBEAT")] == 0
    assert r.backend.stats.heartbeats_invalid == 0
    r.backend.activate()
    r.third.send(_heartbeat(frame_map, "AXIS2_HEARTBEAT", b"\x7f"))
    r.cycle()
    assert r.backend.heartbeat_cycle[names.index("AXIS2_HEARTBEAT")] == 0  # not refreshed
    assert r.backend.stats.heartbeats_invalid == 1
    assert r.backend.stats.last_invalid_heartbeat == {
        "device": "AXIS2_HEARTBEAT", "state": 127, "data": "7f", "dlc": 1, "expected_dlc": 1,
        "expected": "operational (5)"}


@pytest.mark.parametrize(("data", "state"), [(b"\x04", 4), (b"\x00", 0), (b"", None),
                                             (b"\x05\x00", None), (b"\x85", None)])
def test_a_heartbeat_of_the_wrong_form_or_state_is_invalid(rig, frame_map, data, state):
    r = rig(False)
    r.third.send(_heartbeat(frame_map, "LOADCELL_HEARTBEAT", data))
    r.cycle()
    invalid = r.backend.stats.last_invalid_heartbeat
    assert r.backend.stats.heartbeats_invalid == 1
    assert (invalid["device"], invalid["state"], invalid["dlc"]) == (
        "LOADCELL_HEARTBEAT", state, len(data))
    # A node-guarding request (remote frame) on the ID is no heartbeat at all.
    r.third.send(can.Message(arbitration_id=frame_map["LOADCELL_HEARTBEAT"].frame_id,
                             is_extended_id=False, is_remote_frame=True, dlc=1))
    r.cycle()
    assert r.backend.stats.heartbeats_invalid == 1


def test_the_monitor_latches_foreign_frames_from_before_activation(config):
    stats = hal.FrameStats()
    monitor = SafetyMonitor(config.safety, config.period_s)
    m = hal.Measurements()
    m.control_ok = True
    stats.foreign_frames, stats.last_foreign_id = 2, 0x201  # seen while configured
    stats.heartbeats_invalid = 3  # a node still booting: forgotten at activation
    stats.last_invalid_heartbeat = {"device": "AXIS1_HEARTBEAT", "state": 0}
    monitor.arm(10, stats)
    assert monitor.check_frames(10, m, [], stats) == 18
    assert (monitor.fault["cause"], monitor.fault["frame_id"], monitor.fault["frames"]) == (
        "foreign_transmitter", "0x201", 2)
    monitor.reset()
    monitor.arm(20, stats)
    assert monitor.check_frames(20, m, [], stats) == 0  # the same frames do not trip again
    stats.heartbeats_invalid += 1
    assert monitor.check_frames(21, m, [], stats) == 20
    assert monitor.fault["device"] == "AXIS1_HEARTBEAT"


def test_the_hijackers_counter_trick_shows_in_the_sim_nodes_stats(config):
    structlog.configure(logger_factory=structlog.ReturnLoggerFactory())
    scenario = next(s for s in SCENARIOS if s.intruder == "valve")
    r = run_scenario(config, scenario, channel="bus-integrity-hijack")
    assert r.ok and r.fault["frame_id"] == "0x201"
    sim = r.outcome.sim_node
    # Each intruder frame (c + 1 after the controller's c) was taken, and the controller's
    # own next frame rejected as a repeat with another payload: 20 of them, on axis 1 only.
    assert sim["counter_rejected"] == [20, 0]
    assert sim["foreign_writer"] == [20, 0]
    assert r.outcome.stats.foreign_frames == 20
    assert sim["valve_input_v"] == [config.hardware.safe_command_v] * 2  # recovered after


def test_the_amplifier_takes_only_the_next_counter(config, frame_map):
    ctl, node_bus = InProcessBus(channel="strict-counter"), InProcessBus(channel="strict-counter")
    try:
        sim = replace(config.hardware.sim_node, timing="lockstep")
        node = SimNode(node_bus, frame_map, config.plant, sim, config.period_s)
        ctl.send(frame(frame_map, "SYNC", Counter=0))
        for counter, command_v in ((10, 1.0), (11, 1.5), (13, 2.0), (11, -3.0), (12, 2.5)):
            ctl.send(frame(frame_map, "AXIS1_VALVE", Command=command_v, Counter=counter))
        node.poll(0.0)
        assert node.valve_input_v[0] == pytest.approx(2.5)  # 10, 11, 12 taken
        assert node.stats.valve_accepted == [3, 0]
        assert node.stats.counter_rejected == [2, 0]  # 13 skips one; 11 repeats
        assert node.stats.foreign_writer == [1, 0]  # 11 again, with another command
    finally:
        ctl.shutdown()
        node_bus.shutdown()


# --- the network-namespace deployment (systemd/can-netns) ---------------------------------------

ANALYZE = shutil.which("systemd-analyze")


def _verify(units: Path, names: list[str]) -> str:
    result = subprocess.run([ANALYZE, "verify", *names], capture_output=True, text=True,
                            cwd=units, timeout=60,
                            env=dict(os.environ, SYSTEMD_UNIT_PATH=f"{units}:",
                                     SYSTEMD_COLORS="0"))
    # The programs of the installed prefix are not on this machine; anything else counts.
    return "\n".join(line for line in (result.stdout + result.stderr).splitlines()
                     if line.strip() and "/opt/ehs-rt/" not in line)


@pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze is not installed")
def test_the_namespace_unit_and_drop_in_pass_systemd_analyze_verify(tmp_path):
    drop_in = tmp_path / "ehs-rt.service.d" / "can-netns.conf"
    drop_in.parent.mkdir()
    shutil.copy(ROOT / "systemd" / "ehs-rt.service", tmp_path)
    shutil.copy(NETNS / "ehs-can-netns.service", tmp_path)
    shutil.copy(NETNS / "ehs-rt-can-netns.conf", drop_in)
    names = ["ehs-can-netns.service", "ehs-rt.service"]
    assert _verify(tmp_path, names) == ""
    # The drop-in is read: a misspelt key in it is reported.
    drop_in.write_text(drop_in.read_text().replace("NetworkNamespacePath=",
                                                   "NetworkNamespacePat="))
    assert "NetworkNamespacePat" in _verify(tmp_path, names)


def test_the_drop_in_joins_the_namespace_the_setup_unit_makes():
    unit = (NETNS / "ehs-can-netns.service").read_text()
    conf = (NETNS / "ehs-rt-can-netns.conf").read_text()
    assert "NetworkNamespacePath=/run/netns/ehs-can" in conf.splitlines()
    assert {"Requires=ehs-can-netns.service", "After=ehs-can-netns.service"} <= set(
        conf.splitlines())
    assert "ip netns add ehs-can" in unit and "netns ehs-can" in unit
    # The drop-in clears the unit's wait for the interface and puts nothing back: old runs
    # are the runtime's storage cap's (ehs_rt/storage.py), not a line of the unit.
    pre = [line for line in conf.splitlines() if line.startswith("ExecStartPre=")]
    assert pre == ["ExecStartPre="]
    unit_pre = [line for line in (ROOT / "systemd" / "ehs-rt.service").read_text().splitlines()
                if line.startswith("ExecStartPre=")]
    assert len(unit_pre) == 1 and "setup-can.sh --wait" in unit_pre[0]


class _FailsOnce(InProcessBus):
    """An in-process bus whose ``fail_in``-th read from now raises, once, as python-can's
    udp_multicast does for a datagram it cannot unpack."""

    fail_in = 0

    def _recv_internal(self, timeout):
        if self.fail_in:
            self.fail_in -= 1
            if not self.fail_in:
                raise can.CanOperationError("could not unpack received message")
        return super()._recv_internal(timeout)


def test_one_receive_error_costs_no_sensor_frame(config, frame_map):
    channel = "bus-integrity-fails-once"
    node_bus = InProcessBus(channel=channel)
    sim = replace(config.hardware.sim_node, timing="lockstep")
    node = SimNode(node_bus, frame_map, config.plant, sim, config.period_s)
    bus = _FailsOnce(channel=channel)
    backend = CanBackend(config.hardware, frame_map, config.period_s, bus=bus,
                         peer=lambda: node.poll(0.0), lockstep=True)
    try:
        backend.configure()
        backend.activate()
        valid = []
        for k in range(20):
            if k == 10:
                # The 1st read drains the queue before the SYNC (empty); the 2nd is the
                # first of the cycle's sensor frames.
                bus.fail_in = 2
            m = backend.read(k, k * config.period_s)
            backend.write(backend.commands)
            valid.append(list(m.valid))
        # The cycle with the error takes every sensor frame, as the cycles around it.
        assert valid[10] == valid[9] == valid[11] and sum(valid[10]) >= 7, valid[9:12]
        assert backend.stats.receive_errors == 1
        assert backend.stats.missing == 0
        assert [e["cause"] for e in backend.faults()] == ["receive_error"]
    finally:
        backend.shutdown()
        node_bus.shutdown()
        bus.shutdown()
