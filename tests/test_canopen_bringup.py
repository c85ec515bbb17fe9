"""CANopen bring-up (drivers/canopen_bringup.py) against simulated devices
(drivers/canopen_device.py) on the in-process bus, and the controller's per-cycle pieces
(drivers/canopen_protocol.py: its heartbeat, EMCY decoding).

The devices of a bring-up are served by a DeviceSet thread (the client's SDO waits need a
peer that answers meanwhile); the heartbeat consumer is driven by hand in simulated time,
counted in polls. No test asserts a wall-clock duration.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import can
import pytest
import yaml

from ehs_rt import hal
from ehs_rt.apps import cli
from ehs_rt.drivers import canopen_protocol as cp
from ehs_rt.drivers.canopen_bringup import NodeSpec, bring_up, shut_down
from ehs_rt.drivers.canopen_device import CanopenDevice, DeviceSet
from ehs_rt.drivers.inprocess import InProcessBus

DATA = Path(__file__).parent / "data" / "canopen"
VALVE_EDS = str(DATA / "valve408.eds")
ENCODER_EDS = str(DATA / "encoder406.eds")
PRESSURE_EDS = str(DATA / "pressure404.eds")
CONTROLLER_ID = 1
VENDOR = 0x00000EE5
HB_PRODUCER_MS = 50  # the nodes'
HB_CONSUMER_MS = 100
# The controller's heartbeat in the threaded rig: well inside the consumer time, so that a
# loaded machine's scheduling gaps between transfers are no heartbeat error.
CONTROLLER_HB_S = 0.02


def _tpdo_writes(node_id: int, mapping: int) -> tuple[tuple[int, int, int], ...]:
    """TPDO1 per CiA 301's order: disable, clear the mapping, map, count, SYNC-driven,
    enable."""
    cob_id = 0x180 + node_id
    return ((0x1800, 1, 0x80000000 | cob_id), (0x1A00, 0, 0), (0x1A00, 1, mapping),
            (0x1A00, 0, 1), (0x1800, 2, 1), (0x1800, 1, cob_id))


def _rpdo_writes(node_id: int) -> tuple[tuple[int, int, int], ...]:
    cob_id = 0x200 + node_id
    return ((0x1400, 1, 0x80000000 | cob_id), (0x1600, 0, 0), (0x1600, 1, 0x63000110),
            (0x1600, 0, 1), (0x1400, 2, 0xFF), (0x1400, 1, cob_id))


def seven_nodes() -> list[NodeSpec]:
    """Two CiA 408 valves, two CiA 406 encoders, three CiA 404 modules (cap and rod
    pressure, the load cell), as the canopen profile has them."""
    def valve(node_id: int, name: str) -> NodeSpec:
        return NodeSpec(node_id, VALVE_EDS, 0x00000198, name=name, vendor_id=VENDOR,
                        product_code=0x408, writes=_rpdo_writes(node_id),
                        heartbeat_producer_ms=HB_PRODUCER_MS,
                        heartbeat_consumer_ms=HB_CONSUMER_MS, valve=True)

    def sensor(node_id: int, name: str, eds: str, device_type: int, product: int,
               mapping: int) -> NodeSpec:
        return NodeSpec(node_id, eds, device_type, name=name, vendor_id=VENDOR,
                        product_code=product, writes=_tpdo_writes(node_id, mapping),
                        heartbeat_producer_ms=HB_PRODUCER_MS)

    return [valve(10, "valve1"), valve(11, "valve2"),
            sensor(20, "position1", ENCODER_EDS, 0x00020196, 0x406, 0x60040020),
            sensor(21, "position2", ENCODER_EDS, 0x00020196, 0x406, 0x60040020),
            sensor(30, "pressure1", PRESSURE_EDS, 0x00000194, 0x404, 0x71300110),
            sensor(31, "pressure2", PRESSURE_EDS, 0x00000194, 0x404, 0x71300110),
            sensor(32, "loadcell", PRESSURE_EDS, 0x00000194, 0x404, 0x71300110)]


class Rig:
    """Simulated devices served by a thread, and the controller's bus, on one channel."""

    def __init__(self, channel: str, specs: list[NodeSpec]):
        self.channel = channel
        self.specs = specs
        self.device_bus = InProcessBus(channel)
        self.bus = InProcessBus(channel)
        self.devices = DeviceSet(self.device_bus, [
            CanopenDevice(self.device_bus, s.node_id, s.eds_path) for s in specs])
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.heartbeat = cp.HeartbeatProducer(CONTROLLER_ID, CONTROLLER_HB_S)

    def __getitem__(self, node_id: int) -> CanopenDevice:
        return self.devices[node_id]

    def start(self) -> Rig:
        self._thread = threading.Thread(target=self.devices.run, args=(self._stop, 0.005),
                                        daemon=True, name="canopen-devices")
        self._thread.start()
        return self

    def bring_up(self, **kwargs):
        return bring_up(self.bus, self.specs, controller_node_id=CONTROLLER_ID,
                        heartbeat=self.heartbeat, **kwargs)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
        self.bus.shutdown()
        self.device_bus.shutdown()


@pytest.fixture
def rig(request: pytest.FixtureRequest) -> Iterator[Rig]:
    r = Rig(f"canopen-{request.node.name}", seven_nodes())
    try:
        yield r.start()
    finally:
        r.close()


def _valves_never_active(rig: Rig) -> None:
    for spec in rig.specs:
        if spec.valve:
            assert rig[spec.node_id].dsm_state != cp.DSM_ACTIVE
            assert not rig[spec.node_id].applies_setpoint


# --- the whole bring-up ---------------------------------------------------------------------
def test_seven_nodes_come_up_and_the_valves_reach_active(rig):
    report = rig.bring_up()
    for spec in rig.specs:
        device = rig[spec.node_id]
        assert device.operational, spec.label
        assert report.device_type[spec.node_id] == spec.device_type
        assert report.identity[spec.node_id]["vendor_id"] == VENDOR
        if spec.valve:
            assert device.dsm_state == cp.DSM_ACTIVE
            assert report.statusword[spec.node_id] == cp.DSM_ACTIVE
            assert device.applies_setpoint and not device.failsafe
        # What was written last to each object is in the device's dictionary.
        node = device.local_node
        final = {(index, subindex): value for index, subindex, value in spec.writes}
        for (index, subindex), value in final.items():
            assert node.sdo[index][subindex].raw == value
        assert node.sdo[0x1017].raw == HB_PRODUCER_MS
    assert rig[10].local_node.sdo[0x1016][1].raw == cp.consumer_entry(CONTROLLER_ID,
                                                                      HB_CONSUMER_MS)
    # No valve leaves its fail-safe spool before every node is OPERATIONAL, and each gets
    # its safe set-point before the controlword that makes it ACTIVE.
    steps = report.steps
    last_operational = max(i for i, s in enumerate(steps) if s["step"] == "operational")
    first_valve_step = min(i for i, s in enumerate(steps)
                           if s["step"] == "valve_state")
    assert last_operational < first_valve_step
    assert sum(s["step"] == "operational" for s in steps) == 7
    for node_id in (10, 11):
        mine = [s for s in steps if s.get("node") == node_id]
        names = [s.get("name") or s.get("state") for s in mine]
        assert names.index("set-point: safe, before ACTIVE") < names.index("HOLD")
        assert [s["state"] for s in mine if s["step"] == "valve_state"] == [
            "DISABLED", "HOLD", "ACTIVE"]
    assert steps[-1]["step"] == "done" and report.duration_s > 0


def test_shutdown_disables_the_valves_and_stops_the_nodes(rig):
    rig.bring_up()
    assert shut_down(rig.bus, rig.specs, controller_node_id=CONTROLLER_ID,
                     heartbeat=rig.heartbeat) == []
    # The devices handle frames in their thread: wait for the last NMT command.
    deadline = threading.Event()
    for _ in range(400):
        if all(rig[s.node_id].nmt_state == cp.NMT_PRE_OPERATIONAL for s in rig.specs):
            break
        deadline.wait(0.005)
    for spec in rig.specs:
        device = rig[spec.node_id]
        assert device.nmt_state == cp.NMT_PRE_OPERATIONAL and not device.operational
        if spec.valve:
            assert device.dsm_state == cp.DSM_DISABLED and device.failsafe
            assert device.consumer_healthy  # the consumer was switched off, not tripped
            assert device.local_node.sdo[0x1016][1].raw == 0


# --- each bring-up failure, with its message -------------------------------------------------
def test_no_boot_up_names_the_node_and_the_boot_up_frame(rig):
    rig[21].inject("no_boot")
    with pytest.raises(hal.HardwareError,
                       match=r"node 21 \(position2\): no boot-up message \(0x715 with "
                             r"0x00\) within 0\.2 s of NMT reset communication"):
        rig.bring_up(boot_timeout_s=0.2)
    _valves_never_active(rig)


def test_wrong_device_type_names_both_profiles(rig):
    rig[30].inject("wrong_device_type", value=0x00020196)
    with pytest.raises(hal.HardwareError,
                       match=r"node 30 \(pressure1\): object 0x1000 \(device type\) is "
                             r"0x00020196 \(CiA 406 encoder\), expected 0x00000194 \(CiA 404 "
                             r"measuring device\)"):
        rig.bring_up()
    _valves_never_active(rig)


def test_wrong_identity_names_the_field(rig):
    rig.specs[3] = replace(rig.specs[3], product_code=0x999)
    with pytest.raises(hal.HardwareError,
                       match=r"node 21 \(position2\): object 0x1018:02 \(identity "
                             r"product_code\) is 0x00000406, expected 0x00000999"):
        rig.bring_up()


def test_sdo_abort_names_the_object_value_and_abort_code(rig):
    rig[11].inject("sdo_abort", index=0x1600, subindex=1, value=0x06040041)
    with pytest.raises(hal.HardwareError,
                       match=r"node 11 \(valve2\): SDO write of 0x1600:01 \(Mapped object 1\) "
                             r"= 0x63000110 aborted: Code 0x06040041, Object cannot be mapped "
                             r"to the PDO"):
        rig.bring_up()
    _valves_never_active(rig)


def test_pdo_mapping_written_while_the_pdo_is_valid_is_refused(rig):
    # Without the first step (COB-ID bit 31 set), a strict device (CiA 301) refuses it.
    rig.specs[4] = replace(rig.specs[4], writes=((0x1800, 1, 0x19E), *rig.specs[4].writes[1:]))
    with pytest.raises(hal.HardwareError,
                       match=r"node 30 \(pressure1\): SDO write of 0x1A00:00 \(Number of "
                             r"mapped objects\) = 0x0 aborted: Code 0x06010000"):
        rig.bring_up()


def test_a_valid_pdo_cob_id_is_not_changed_without_invalidating_it(rig):
    rig.specs[4] = replace(rig.specs[4], writes=((0x1800, 1, 0x19E), (0x1800, 1, 0x19F)))
    with pytest.raises(hal.HardwareError,
                       match=r"node 30 \(pressure1\): SDO write of 0x1800:01 \(COB-ID\) = "
                             r"0x19F aborted: Code 0x06090030"):
        rig.bring_up()


@pytest.mark.parametrize(("entry", "code"), [
    (0x71300120, "0x06040041"),  # 0x7130:01 is 16 bits, not 32
    (0x71310110, "0x06020000"),  # no such object
    (0x10000020, "0x06040041"),  # 0x1000 is not mappable
])
def test_pdo_mapping_to_what_cannot_be_mapped_is_refused(rig, entry, code):
    cob_id = 0x180 + 30
    rig.specs[4] = replace(rig.specs[4], writes=(
        (0x1800, 1, 0x80000000 | cob_id), (0x1A00, 0, 0), (0x1A00, 1, entry), (0x1A00, 0, 1)))
    with pytest.raises(hal.HardwareError,
                       match=rf"node 30 \(pressure1\): SDO write of 0x1A00:00 .* = 0x1 "
                             rf"aborted: Code {code}"):
        rig.bring_up()


def test_sdo_abort_on_read_of_the_device_type(rig):
    rig[20].inject("sdo_abort", index=0x1000)
    with pytest.raises(hal.HardwareError,
                       match=r"node 20 \(position1\): SDO read of 0x1000:00 \(device type\) "
                             r"aborted: Code 0x08000020"):
        rig.bring_up()


def test_a_write_to_an_object_missing_from_the_eds(rig):
    rig.specs[2] = replace(rig.specs[2], writes=((0x1A01, 1, 0x60040020),))
    with pytest.raises(hal.HardwareError,
                       match=r"node 20 \(position1\): object 0x1A01:01 is not in its EDS "
                             r".*encoder406\.eds"):
        rig.bring_up()


def test_controlword_never_reaching_active(rig):
    rig[10].inject("stuck_disabled")
    with pytest.raises(hal.HardwareError,
                       match=r"node 10 \(valve1\): statusword 0x6041 shows DISABLED "
                             r"\(statusword 0x0009\) 0\.05 s after controlword 0x6040 = "
                             r"0x0003, expected HOLD \(RMHD = 1011\)"):
        rig.bring_up(dsm_timeout_s=0.05)
    _valves_never_active(rig)


def test_a_valve_already_active_goes_back_to_fail_safe_when_a_later_one_fails(rig):
    rig[11].inject("stuck_disabled")
    with pytest.raises(hal.HardwareError, match=r"node 11 \(valve2\): statusword"):
        rig.bring_up(dsm_timeout_s=0.05)
    assert rig[10].dsm_state == cp.DSM_DISABLED and rig[10].failsafe
    assert rig[10].stats.failsafe_engagements == 1  # it was ACTIVE, and left it


def test_a_node_that_drops_out_of_operational_after_start(rig):
    # Pre-operational at once after every command: its heartbeat never shows OPERATIONAL.
    device = rig[31]
    original = device._on_nmt

    def drop(command: int) -> None:
        original(command)
        device.inject("pre_operational")

    device._on_nmt = drop
    with pytest.raises(hal.HardwareError,
                       match=r"node 31 \(pressure2\): heartbeat state PRE-OPERATIONAL within "
                             r"\S+ s of NMT start, expected OPERATIONAL \(0x05\)"):
        rig.bring_up()
    _valves_never_active(rig)


def test_a_valve_with_a_latched_fault_needs_the_reset(rig):
    rig[10].inject("emcy", value=0x5000)
    assert rig[10].dsm_state in (cp.DSM_FAULT_DISABLED, cp.DSM_NOT_READY)
    with pytest.raises(hal.HardwareError,
                       match=r"node 10 \(valve1\): the valve's statusword 0x6041 shows "
                             r"NOT_READY/FAULT_INIT \(statusword 0x0000\): it latched a fault"):
        rig.bring_up()
    report = rig.bring_up(reset_faults=True)
    assert rig[10].dsm_state == cp.DSM_ACTIVE and report.statusword[10] == cp.DSM_ACTIVE
    emcys = rig[10].stats.emcy_sent
    assert emcys[0] == 0x5000 and emcys[-1] == cp.EMCY_ERROR_RESET


# --- the device: heartbeat consumer in simulated time ------------------------------------------
PERIOD_S = 0.005  # the owner's poll period (one control cycle)


@pytest.fixture
def valve(request: pytest.FixtureRequest) -> Iterator[tuple[CanopenDevice, can.BusABC]]:
    """A valve driven by hand (no thread), and a bus that sees what it sends."""
    bus = InProcessBus(f"valve-{request.node.name}")
    listener = InProcessBus(f"valve-{request.node.name}")
    try:
        yield CanopenDevice(bus, 5, VALVE_EDS), listener
    finally:
        bus.shutdown()
        listener.shutdown()


def _received(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (msg := bus.recv(0)) is not None:
        out.append(msg)
    return out


def _activate(device: CanopenDevice, t_s: float) -> None:
    """What a bring-up leaves: consumer on, OPERATIONAL, ACTIVE (through canopen's SDO
    server in the device, as an SDO download would write them)."""
    device.poll(t_s)  # boot
    sdo = device.local_node.sdo
    sdo.download(0x1016, 1, cp.consumer_entry(CONTROLLER_ID, HB_CONSUMER_MS).to_bytes(4,
                                                                                  "little"))
    device.handle(can.Message(arbitration_id=0, data=[cp.NMT_START, 5], is_extended_id=False),
                  t_s)
    for cw in (cp.CONTROLWORD_DISABLED, cp.CONTROLWORD_HOLD, cp.CONTROLWORD_ACTIVE):
        sdo.download(0x6040, 0, cw.to_bytes(2, "little"))


def test_lost_controller_heartbeat_puts_the_valve_fail_safe_within_its_consumer_time(valve):
    device, listener = valve
    heartbeat = cp.HeartbeatProducer(CONTROLLER_ID, HB_PRODUCER_MS / 1000.0,
                                     cp.NMT_OPERATIONAL)
    engaged = []
    device.on_failsafe = lambda dev, reason: engaged.append((k, reason))
    _activate(device, 0.0)
    last_beat_k = None
    stop_k = 100  # the controller dies after cycle 99
    k = 0
    for k in range(400):
        t_s = k * PERIOD_S
        if k < stop_k:
            msg = heartbeat.due(t_s)
            if msg is not None:
                device.handle(msg, t_s)
                last_beat_k = k
        if k == 20:
            assert device.applies_setpoint  # monitoring started with the first heartbeat
        device.poll(t_s)
        if device.failsafe:
            break
    assert engaged, "the valve never went fail-safe"
    # Fail-safe at the first poll more than the consumer time after the last heartbeat.
    polls = math.floor(HB_CONSUMER_MS / 1000.0 / PERIOD_S + 1e-9) + 1
    assert engaged[0][0] == last_beat_k + polls
    assert engaged[0][1] == f"heartbeat of node {CONTROLLER_ID} lost"
    assert device.dsm_state == cp.DSM_FAULT_DISABLED and not device.applies_setpoint
    assert device.nmt_state == cp.NMT_PRE_OPERATIONAL  # 0x1029's default reaction
    emcys = [cp.decode_emcy(m) for m in _received(listener)]
    assert (5, 0x8130, "life guard error or heartbeat error") in emcys


def test_heartbeats_keep_the_valve_active(valve):
    device, _ = valve
    heartbeat = cp.HeartbeatProducer(CONTROLLER_ID, HB_PRODUCER_MS / 1000.0)
    _activate(device, 0.0)
    for k in range(1000):
        t_s = k * PERIOD_S
        msg = heartbeat.due(t_s)
        if msg is not None:
            device.handle(msg, t_s)
        device.poll(t_s)
    assert device.applies_setpoint and device.stats.heartbeat_errors == 0


def test_device_heartbeat_and_nmt_states(valve):
    device, listener = valve
    device.poll(0.0)
    assert [(m.arbitration_id, bytes(m.data)) for m in _received(listener)] == [(0x705, b"\0")]
    device.local_node.sdo.download(0x1017, 0, (20).to_bytes(2, "little"))  # 20 ms
    states = []
    for k in range(1, 41):  # 200 ms in 5 ms polls: a heartbeat every 4 polls
        if k == 20:
            device.handle(can.Message(arbitration_id=0, data=[cp.NMT_START, 0],
                                      is_extended_id=False), k * PERIOD_S)
        device.poll(k * PERIOD_S)
        states += [cp.heartbeat_state(m) for m in _received(listener)]
    assert len(states) == 10
    assert states[:4] == [(5, cp.NMT_PRE_OPERATIONAL)] * 4
    assert states[-5:] == [(5, cp.NMT_OPERATIONAL)] * 5
    # Reset communication: boot-up again, 0x1017 back to its EDS value (no heartbeat).
    device.handle(can.Message(arbitration_id=0, data=[cp.NMT_RESET_COMMUNICATION, 5],
                              is_extended_id=False), 1.0)
    assert [bytes(m.data) for m in _received(listener)] == [b"\0"]
    assert device.nmt_state == cp.NMT_PRE_OPERATIONAL and not device.operational
    for k in range(50):
        device.poll(1.0 + k * PERIOD_S)
    assert _received(listener) == []
    # STOPPED answers no SDO.
    device.handle(can.Message(arbitration_id=0, data=[cp.NMT_STOP, 5], is_extended_id=False),
                  2.0)
    device.handle(can.Message(arbitration_id=0x605, data=[0x40, 0, 0x10, 0, 0, 0, 0, 0],
                              is_extended_id=False), 2.0)
    assert _received(listener) == [] and device.nmt_state == cp.NMT_STOPPED


def test_valve_state_machine_only_lowers_in_a_fault(valve):
    device, _ = valve
    _activate(device, 0.0)
    sdo = device.local_node.sdo
    device.inject("emcy", value=0x2310)
    assert device.dsm_state == cp.DSM_FAULT_DISABLED and device.failsafe
    sdo.download(0x6040, 0, cp.CONTROLWORD_ACTIVE.to_bytes(2, "little"))
    assert device.dsm_state == cp.DSM_FAULT_DISABLED  # no way up without the reset
    sdo.download(0x6040, 0, (cp.CONTROLWORD_ACTIVE | cp.CW_RESET_FAULT).to_bytes(2, "little"))
    assert device.dsm_state == cp.DSM_DISABLED  # a reset never enables further
    sdo.download(0x6040, 0, cp.CONTROLWORD_ACTIVE.to_bytes(2, "little"))
    assert device.dsm_state == cp.DSM_ACTIVE
    sdo.download(0x6040, 0, cp.CONTROLWORD_DISABLED.to_bytes(2, "little"))
    assert device.failsafe and device.stats.failsafe_engagements == 2


# --- the controller's per-cycle pieces -------------------------------------------------------
@pytest.mark.parametrize(("code", "meaning"), [
    (0x0000, "error reset or no error"), (0x1000, "generic error"), (0x2310, "current"),
    (0x3210, "voltage"), (0x4210, "temperature"), (0x5000, "device hardware"),
    (0x6100, "device software"), (0x7300, "additional modules"),
    (0x8110, "CAN overrun (objects lost)"), (0x8120, "CAN in error passive mode"),
    (0x8130, "life guard error or heartbeat error"), (0x8140, "recovered from bus-off"),
    (0x8311, "monitoring"), (0xFF42, "device specific"), (0x0042, "not a CiA 301 error code")])
def test_emcy_decoded_with_its_meaning(code, meaning):
    msg = cp.emcy_frame(12, code, cp.ERROR_REGISTER_GENERIC)
    assert msg.arbitration_id == 0x08C
    assert cp.decode_emcy(msg) == (12, code, meaning)


def test_what_is_not_an_emcy():
    assert cp.decode_emcy(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)) \
        is None  # SYNC
    assert cp.decode_emcy(can.Message(arbitration_id=0x08C, data=b"\x30\x81",
                                      is_extended_id=False)) is None  # short
    assert cp.decode_emcy(can.Message(arbitration_id=0x18C, data=bytes(8),
                                      is_extended_id=False)) is None  # a TPDO


def test_controller_heartbeat_producer_due_each_period_and_skips_after_a_stall():
    producer = cp.HeartbeatProducer(1, 0.1, cp.NMT_OPERATIONAL)
    sent = [k for k in range(100) if producer.due(k * 0.01) is not None]
    assert sent == list(range(0, 100, 10))
    msg = producer.due(5.0)  # after a stall: one frame, not a burst
    assert msg is not None and msg.arbitration_id == 0x701 and bytes(msg.data) == b"\x05"
    assert producer.due(5.05) is None and producer.due(5.1) is not None
    producer.state = cp.NMT_PRE_OPERATIONAL
    assert bytes(producer.due(5.2).data) == b"\x7f"


# --- ehs-rt devices -------------------------------------------------------------------------
def _profile(tmp_path: Path, specs: list[NodeSpec]) -> Path:
    file = tmp_path / "profile.yaml"
    file.write_text(yaml.safe_dump({"nodes": {
        s.name: {"node_id": s.node_id, "eds": s.eds_path} for s in specs}}))
    return file


def _devices(rig: Rig, capsys: pytest.CaptureFixture, *args: str) -> tuple[int, str, str]:
    capsys.readouterr()
    code = cli.main(["devices", "--interface", "inprocess", "--channel", rig.channel,
                     "--timeout", "0.1", "--listen", "0.2", *args])
    out, err = capsys.readouterr()
    return code, out, err


def _table(out: str) -> dict[int, list[str]]:
    rows = {}
    for line in out.splitlines()[1:]:
        cells = [c for c in line.split("  ") if c.strip()]
        if cells and cells[0].strip().isdigit():
            rows[int(cells[0])] = [c.strip() for c in cells[1:]]
    return rows


def test_devices_lists_every_node_with_type_identity_and_nmt_state(rig, capsys):
    rig.bring_up()
    # The nodes' heartbeats go on.
    shut_down(rig.bus, rig.specs, controller_node_id=CONTROLLER_ID, heartbeat=rig.heartbeat)
    code, out, _ = _devices(rig, capsys)
    assert code == 0
    assert out.splitlines()[0].split() == ["node", "device", "type", "profile", "vendor",
                                           "product", "NMT", "state"]
    rows = _table(out)
    assert sorted(rows) == [10, 11, 20, 21, 30, 31, 32]
    assert rows[10] == ["0x00000198", "CiA 408 fluid power", "0x00000EE5", "0x00000408",
                        "PRE-OPERATIONAL"]
    assert rows[21] == ["0x00020196", "CiA 406 encoder", "0x00000EE5", "0x00000406",
                        "PRE-OPERATIONAL"]
    assert rows[32][:2] == ["0x00000194", "CiA 404 measuring device"]


def test_devices_without_heartbeats_and_with_an_aborted_read(rig, capsys):
    rig[20].inject("sdo_abort", index=0x1000)
    code, out, _ = _devices(rig, capsys)  # at power-on: 0x1017 = 0, no heartbeat
    rows = _table(out)
    assert code == 0 and len(rows) == 7
    assert rows[20] == ["-", "SDO aborted", "0x00000EE5", "0x00000406", "no heartbeat"]
    assert rows[30][-1] == "no heartbeat"


def test_devices_check_agrees_with_the_profile(rig, capsys, tmp_path):
    code, out, err = _devices(rig, capsys, "--check", "--nodes",
                              str(_profile(tmp_path, rig.specs)))
    assert code == 0, err
    assert out.splitlines()[-1] == "ok: the 7 nodes of the profile"


def test_devices_check_names_each_difference(rig, capsys, tmp_path):
    rig[21].inject("no_boot")
    rig[30].inject("wrong_device_type", value=0x00000191)
    profile = _profile(tmp_path, rig.specs[:6])  # the load cell, 32, is not in it
    code, _, err = _devices(rig, capsys, "--check", "--nodes", str(profile))
    assert code == 1
    assert err.splitlines() == [
        "node 21 (position2): expected 0x00020196 (CiA 406 encoder), no answer",
        "node 30 (pressure1): device type 0x00000191 (CiA 401 I/O), expected 0x00000194 "
        "(CiA 404 measuring device)",
        "node 32: on the bus but not in the profile (device type 0x00000194)",
        "3 difference(s) from the profile"]


def test_devices_check_on_the_ehs_profile_asks_for_a_canopen_one(capsys):
    code = cli.main(["devices", "--interface", "inprocess", "--channel", "nowhere",
                     "--check"])
    assert code == 2
    err = capsys.readouterr().err
    assert "--check: the ehs profile has no CANopen nodes; give --profile canopen" in err


def test_devices_channel_from_the_config_and_set(rig, capsys):
    # hardware.yaml's channel, overridden as every command's config is: the rig's.
    capsys.readouterr()
    code = cli.main(["devices", "--interface", "inprocess", "--timeout", "0.1", "--listen",
                     "0.1", "--set", f"hardware.channel={rig.channel}"])
    assert code == 0 and len(_table(capsys.readouterr().out)) == 7


def test_devices_profile_with_a_bad_node_is_named(capsys, tmp_path):
    file = tmp_path / "nodes.yaml"
    file.write_text("nodes:\n  valve1: {node_id: 200, eds: valve408.eds}\n")
    code = cli.main(["devices", "--interface", "inprocess", "--channel", "nowhere",
                     "--check", "--nodes", str(file)])
    assert code == 2
    assert f"{file}: nodes.valve1.node_id: expected an integer 1..127" in capsys.readouterr().err
