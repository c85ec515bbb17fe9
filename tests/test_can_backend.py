"""CanBackend (drivers/can_backend.py) over python-can virtual buses, devices played by hand.

Each test opens the backend on a virtual channel of its own and a second bus on that channel
for the devices. The devices are a peer function written here (not drivers/simnode.py): on
each SYNC it sends the sensor frames, encoded by hand from the default DBC's layout, so the
backend's decoding is checked against an independent encoder. The backend calls the peer
after each SYNC and after the valve frames (lockstep), so nothing here needs a thread.
"""

from __future__ import annotations

import errno
import itertools
import math
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import can
import numpy as np
import pytest

from ehs_rt import signals
from ehs_rt.drivers import backend_class
from ehs_rt.drivers.can_backend import CanBackend, open_advice, open_bus
from ehs_rt.drivers.codec import FrameMap, FrameMapError
from ehs_rt.hal import Commands, HardwareError, LifecycleError, LifecycleState

PERIOD_S = 0.005
SYNC_ID = 0x080
VALVE_IDS = (0x201, 0x202)
# The default map's sensor frames: ID, DLC.
POS1, POS2, PRES1, PRES2, FORCE = "AXIS1_POSITION", "AXIS2_POSITION", "AXIS1_PRESSURE", \
    "AXIS2_PRESSURE", "LOADCELL_FORCE"
IDS = {POS1: 0x181, POS2: 0x182, PRES1: 0x281, PRES2: 0x282, FORCE: 0x183}
SENSORS = (POS1, POS2, PRES1, PRES2, FORCE)

# Physical values the devices report, and the slots they fill.
VALUES = {POS1: (0.012345,), POS2: (-0.020101,), PRES1: (5.0e6, 3.2e6),
          PRES2: (4.1e6, 2.0e6), FORCE: (1234.56,)}
SLOTS = {POS1: (signals.POSITION1_M,), POS2: (signals.POSITION2_M,),
         PRES1: (signals.P1_CYL1_PA, signals.P2_CYL1_PA),
         PRES2: (signals.P1_CYL2_PA, signals.P2_CYL2_PA),
         FORCE: (signals.FORCE_N,)}


def encode_by_hand(name: str, values: tuple[float, ...], counter: int) -> bytes:
    """The default DBC's layout, written out: little-endian fields, counter last."""
    if name in (POS1, POS2):
        raw = round(values[0] / 1e-6)
        return raw.to_bytes(3, "little", signed=True) + bytes([counter & 0xFF])
    if name in (PRES1, PRES2):
        cap, rod = (round(v / 1000) for v in values)
        return cap.to_bytes(2, "little") + rod.to_bytes(2, "little") + bytes([counter & 0xFF])
    raw = round(values[0] / 0.01)
    return raw.to_bytes(3, "little", signed=True) + bytes([counter & 0xFF])


def expected(name: str) -> tuple[float, ...]:
    """The values as the frame's scaling quantizes them."""
    scale = {POS1: 1e-6, POS2: 1e-6, PRES1: 1000, PRES2: 1000, FORCE: 0.01}[name]
    return tuple(round(v / scale) * scale for v in VALUES[name])


class Devices:
    """The two axes and the load cell, on their own virtual bus.

    On every SYNC it calls ``script(sync_counter)`` for the list of frames to send (default:
    all five sensor frames with counters that increment per frame); it records the SYNCs and
    the valve frames it sees.
    """

    def __init__(self, channel: str):
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.counters = dict.fromkeys(SENSORS, 0)
        self.syncs: list[can.Message] = []
        self.valves: list[tuple[int, float, int]] = []  # (frame id, volts, counter)
        self.script: Callable[[int], list[can.Message]] = self.all_frames
        self.calls = 0

    def frame(self, name: str, counter: int | None = None, values: tuple[float, ...] | None = None,
              data: bytes | None = None) -> can.Message:
        """The next frame of ``name`` (its counter advances unless ``counter`` is given)."""
        if counter is None:
            counter = self.counters[name]
            self.counters[name] = (counter + 1) & 0xFF
        if data is None:
            data = encode_by_hand(name, values or VALUES[name], counter)
        return can.Message(arbitration_id=IDS[name], is_extended_id=False, data=data)

    def all_frames(self, _sync: int) -> list[can.Message]:
        return [self.frame(name) for name in SENSORS]

    def __call__(self) -> None:
        self.calls += 1
        while (msg := self.bus.recv(0)) is not None:
            if msg.arbitration_id == SYNC_ID:
                self.syncs.append(msg)
                for frame in self.script(msg.data[0] if msg.dlc else -1):
                    self.bus.send(frame)
            elif msg.arbitration_id in VALVE_IDS:
                assert msg.dlc == 3
                volts = int.from_bytes(msg.data[0:2], "little", signed=True) * 0.001
                self.valves.append((msg.arbitration_id, round(volts, 6), msg.data[2]))

    def last_valve_volts(self) -> tuple[float, float]:
        by_id = {}
        for frame_id, volts, _ in self.valves:
            by_id[frame_id] = volts
        return by_id[VALVE_IDS[0]], by_id[VALVE_IDS[1]]


@pytest.fixture
def channel(request) -> str:
    return f"test-can-backend-{request.node.name}"


@pytest.fixture
def frame_map(config) -> FrameMap:
    return FrameMap(config.dbc_path)


@pytest.fixture
def rig(config, frame_map, channel):
    """Factory: (backend, devices) on this test's channel; every bus shut down after."""
    made = []

    def make(hardware=None, frames=None, **kw):
        devices = Devices(channel)
        backend = backend_class("virtual")(
            hardware or config.hardware, frames or frame_map, PERIOD_S, interface="virtual",
            channel=channel, lockstep=True, peer=devices, **kw)
        made.append((backend, devices))
        return backend, devices

    yield make
    for backend, devices in made:
        backend.shutdown()
        devices.bus.shutdown()


def active(rig, **kw):
    backend, devices = rig(**kw)
    backend.configure()
    backend.activate()
    return backend, devices


# --- lifecycle and the safe command ------------------------------------------------------------

def test_lifecycle_sends_the_safe_command_on_every_transition(config, rig):
    hardware = replace(config.hardware, safe_command_v=1.5)  # tell it apart from 0 V
    backend, devices = rig(hardware=hardware)
    assert backend.state is LifecycleState.UNCONFIGURED
    assert backend.bus is None
    assert np.array_equal(backend.safe_commands(), [1.5, 1.5])

    backend.configure()
    assert backend.state is LifecycleState.INACTIVE
    assert devices.last_valve_volts() == (1.5, 1.5)
    n = len(devices.valves)

    backend.write(Commands(np.array([3.0, -3.0])))  # not active: the safe command goes instead
    assert devices.valves[n:] == [(0x201, 1.5, devices.valves[n][2]),
                                  (0x202, 1.5, devices.valves[n][2])]

    backend.activate()
    assert backend.state is LifecycleState.ACTIVE
    m = backend.read(0, 0.0)
    assert m.control_valid()
    backend.write(Commands(np.array([3.0, -3.0])))
    assert devices.last_valve_volts() == (3.0, -3.0)

    backend.deactivate()
    assert backend.state is LifecycleState.INACTIVE
    assert devices.last_valve_volts() == (1.5, 1.5)
    backend.activate()
    backend.write(Commands(np.array([2.0, 2.0])))
    assert devices.last_valve_volts() == (2.0, 2.0)

    n = len(devices.valves)
    backend.shutdown()
    assert backend.state is LifecycleState.FINALIZED
    assert [v for _, v, _ in devices.valves[n:]] == [1.5, 1.5]
    assert backend.bus is None
    backend.shutdown()  # idempotent


def test_error_state_sends_the_safe_command_and_keeps_sending_it(config, rig):
    backend, devices = active(rig, hardware=replace(config.hardware, safe_command_v=-0.5))
    backend.write(Commands(np.array([4.0, 4.0])))
    assert devices.last_valve_volts() == (4.0, 4.0)
    backend.error()
    assert backend.state is LifecycleState.ERROR
    assert devices.last_valve_volts() == (-0.5, -0.5)
    backend.write(Commands(np.array([4.0, 4.0])))
    assert devices.last_valve_volts() == (-0.5, -0.5)
    with pytest.raises(LifecycleError):
        backend.activate()
    backend.shutdown()
    assert backend.state is LifecycleState.FINALIZED


@pytest.mark.parametrize("steps", [
    ["activate"],
    ["configure", "configure"],
    ["configure", "activate", "activate"],
    ["configure", "activate", "configure"],
    ["configure", "shutdown", "configure"],
    ["configure", "shutdown", "activate"],
])
def test_wrong_order_transitions_raise_lifecycle_error(rig, steps):
    backend, _ = rig()
    for step in steps[:-1]:
        getattr(backend, step)()
    state = backend.state
    with pytest.raises(LifecycleError, match=f"{steps[-1]}\\(\\) needs state"):
        getattr(backend, steps[-1])()
    assert backend.state is state


def test_shutdown_before_configure_sends_nothing(rig):
    backend, devices = rig()
    backend.shutdown()
    assert backend.state is LifecycleState.FINALIZED
    devices()
    assert devices.valves == []


# --- read(): SYNC and measurements ------------------------------------------------------------

def test_read_sends_sync_with_the_cycle_counter_wrapping_at_256(rig):
    backend, devices = active(rig)
    cycles = [0, 1, 2, 254, 255, 256, 257, 511, 512]
    for k in cycles:
        backend.read(k, k * PERIOD_S)
    assert [(m.arbitration_id, m.dlc, bytes(m.data)) for m in devices.syncs] == [
        (SYNC_ID, 1, bytes([k % 256])) for k in cycles]


def test_sync_without_counter_has_dlc_0(config, rig, tmp_path):
    # The DBC decides: a SYNC of DLC 0 carries no counter.
    dbc = tmp_path / "no-counter.dbc"
    dbc.write_text(Path(config.dbc_path).read_text().replace(
        'BO_ 128 SYNC: 1 CONTROLLER\n SG_ Counter : 0|8@1+ (1,0) [0|255] "" AXIS1,AXIS2,LOADCELL\n',
        "BO_ 128 SYNC: 0 CONTROLLER\n").replace(
        'CM_ SG_ 128 Counter "Increments by one per SYNC, wrapping 255 -> 0.";\n', ""))
    backend, devices = active(rig, frames=FrameMap(dbc))
    m = backend.read(7, 0.0)
    assert [(s.arbitration_id, s.dlc) for s in devices.syncs] == [(SYNC_ID, 0)]
    assert m.control_valid()


@pytest.mark.parametrize("bits, refused", [(53, False), (54, True)])
def test_a_cycle_frame_signal_longer_than_53_bits_is_refused_at_start(config, tmp_path, bits,
                                                                      refused):
    # The cycle's frames are decoded in numba (drivers/frame_kernel.py), where a raw value
    # must be exact in a float64.
    dbc = tmp_path / "long.dbc"
    dbc.write_text(Path(config.dbc_path).read_text().replace(
        "BO_ 385 AXIS1_POSITION: 4 AXIS1\n SG_ Position : 0|24@1- (1E-006,0) [-2|2]",
        f"BO_ 385 AXIS1_POSITION: 8 AXIS1\n SG_ Position : 0|{bits}@1- (1E-006,0) [-2|2]").replace(
        " SG_ Counter : 24|8@1+ (1,0) [0|255] \"\" CONTROLLER\n\nBO_ 386",
        " SG_ Counter : 56|8@1+ (1,0) [0|255] \"\" CONTROLLER\n\nBO_ 386"))
    frame_map = FrameMap(dbc)  # the DBC itself is fine
    assert frame_map["AXIS1_POSITION"].signals[0].length_bits == bits
    build = lambda: CanBackend(config.hardware, frame_map, config.period_s,  # noqa: E731
                               interface="inprocess", channel=f"long-{bits}")
    if refused:
        with pytest.raises(FrameMapError, match=r"Position of AXIS1_POSITION has 54 bits"):
            build()
    else:
        build()


def test_read_fills_all_seven_control_signals(rig):
    backend, _ = active(rig)
    for k in range(3):
        before = time.monotonic()
        m = backend.read(k, k * PERIOD_S)
        assert m.cycle == k
        assert m.control_valid()
        assert m.missing() == []
        for name in SENSORS:
            for slot, value in zip(SLOTS[name], expected(name), strict=True):
                assert m.values[slot] == pytest.approx(value, rel=1e-12, abs=1e-12)
                assert m.valid[slot]
                assert m.counter[slot] == k
                # The backend's monotonic clock, the same as sync_time_s.
                assert before <= m.sync_time_s <= m.rx_time_s[slot] <= time.monotonic()
        assert m.valid[:signals.N_CONTROL].all()
        # No sensor sends velocity in the default map.
        assert not m.valid[signals.VELOCITY1_M_S] and math.isnan(m.values[signals.VELOCITY1_M_S])
        assert not m.valid[signals.VELOCITY2_M_S] and math.isnan(m.values[signals.VELOCITY2_M_S])
    assert backend.stats.received == 15
    assert backend.stats.missing == 0
    assert backend.stats.rejected == 0
    assert backend.faults() == []


def test_sensor_counters_wrap_255_to_0_without_rejection(rig):
    backend, devices = active(rig)
    devices.counters = dict.fromkeys(SENSORS, 253)
    seen = []
    for k in range(5):
        m = backend.read(k, 0.0)
        assert m.control_valid()
        seen.append(int(m.counter[signals.POSITION1_M]))
    assert seen == [253, 254, 255, 0, 1]
    assert backend.stats.rejected == 0


def test_values_are_not_carried_over_from_an_earlier_cycle(rig):
    backend, devices = active(rig)
    assert backend.read(0, 0.0).control_valid()
    devices.script = lambda _sync: [devices.frame(n) for n in SENSORS if n != POS2]
    m = backend.read(1, 0.0)
    assert math.isnan(m.values[signals.POSITION2_M])
    assert math.isnan(m.rx_time_s[signals.POSITION2_M])


@pytest.mark.parametrize("missing", [[FORCE], [PRES1], [POS1, PRES2], list(SENSORS)])
def test_a_missing_frame_leaves_its_signals_nan_and_invalid(rig, missing):
    backend, devices = active(rig)
    devices.script = lambda _sync: [devices.frame(n) for n in SENSORS if n not in missing]
    m = backend.read(0, 0.0)
    gone = [slot for name in missing for slot in SLOTS[name]]
    for slot in range(signals.N_CONTROL):
        if slot in gone:
            assert not m.valid[slot]
            assert math.isnan(m.values[slot])
        else:
            assert m.valid[slot]
    assert not m.control_valid()
    assert m.missing() == [signals.SIGNAL_NAMES[s] for s in sorted(gone)]
    assert backend.stats.missing == len(missing)
    assert backend.stats.rejected == 0


# --- bad frames ---------------------------------------------------------------------------------

def _bad_wrong_dlc(d):
    return [can.Message(arbitration_id=IDS[POS1], is_extended_id=False,
                        data=encode_by_hand(POS1, VALUES[POS1], d.counters[POS1])[:3])]


def _bad_long_dlc(d):
    return [can.Message(arbitration_id=IDS[POS1], is_extended_id=False,
                        data=encode_by_hand(POS1, VALUES[POS1], d.counters[POS1]) + b"\0")]


def _bad_repeat(d):
    return [d.frame(POS1, counter=(d.counters[POS1] - 1) & 0xFF)]  # the previous counter again


def _bad_jump(d):
    d.counters[POS1] = (d.counters[POS1] + 2) & 0xFF  # two frames lost
    return [d.frame(POS1)]


def _bad_out_of_range(d):
    raw = 2_000_001  # 2.000001 m: one LSB beyond the DBC's [-2, 2] m, fits the 24-bit field
    data = raw.to_bytes(3, "little", signed=True) + bytes([d.counters[POS1]])
    return [d.frame(POS1, data=data)]


def _bad_unknown_id(d):
    return [can.Message(arbitration_id=0x555, is_extended_id=False, data=b"\1\2\3\4"),
            d.frame(POS1)]


def _bad_duplicate_source(d):
    first = d.frame(POS1)
    return [first, can.Message(arbitration_id=first.arbitration_id, is_extended_id=False,
                               data=first.data)]


def _bad_duplicate(d):
    # After this SYNC's frame, one with the last SYNC's counter (late): not a second source.
    first = d.frame(POS1)
    return [first, d.frame(POS1, counter=(d.counters[POS1] - 2) & 0xFF)]


BAD = {  # cause: (the AXIS1_POSITION frames of the bad cycle, position 1 still valid?)
    "wrong_dlc": (_bad_wrong_dlc, False),
    "wrong_dlc_long": (_bad_long_dlc, False),
    "counter_repeat": (_bad_repeat, False),
    "counter_jump": (_bad_jump, False),
    "out_of_range": (_bad_out_of_range, False),
    "unknown_id": (_bad_unknown_id, True),  # no signal of its own; the real frame still counts
    "duplicate": (_bad_duplicate, True),  # the first one is used, the late one rejected
    # The same counter twice: two senders, neither frame is used (the monitor faults).
    "duplicate_source": (_bad_duplicate_source, False),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_a_bad_frame_is_counted_under_its_cause_and_rejected(rig, case):
    make_bad, position_valid = BAD[case]
    cause = case.removesuffix("_long")
    backend, devices = active(rig)
    assert backend.read(0, 0.0).control_valid()

    def script(_sync):  # the bad frame(s) first, then the other sensors
        return make_bad(devices) + [devices.frame(n) for n in SENSORS if n != POS1]

    devices.script = script
    m = backend.read(1, 0.0)  # never raises
    assert backend.stats.rejected_by_cause == {cause: 1}
    assert backend.stats.rejected == 1
    assert m.valid[signals.POSITION1_M] == position_valid
    if not position_valid:
        assert math.isnan(m.values[signals.POSITION1_M])
        # A second source is no missing frame: both came.
        assert backend.stats.missing == (0 if cause == "duplicate_source" else 1)
    else:
        assert m.values[signals.POSITION1_M] == pytest.approx(expected(POS1)[0])
    for slot in range(1, signals.N_CONTROL):
        assert m.valid[slot]
    assert backend.faults() == []


def test_after_a_counter_jump_the_next_consecutive_frame_is_accepted(rig):
    backend, devices = active(rig)
    assert backend.read(0, 0.0).control_valid()
    devices.counters[POS1] = 40  # jumps from 1 to 40
    assert not backend.read(1, 0.0).valid[signals.POSITION1_M]
    m = backend.read(2, 0.0)  # 41 follows 40
    assert m.control_valid()
    assert m.counter[signals.POSITION1_M] == 41
    assert backend.stats.rejected_by_cause == {"counter_jump": 1}


def test_a_stale_sensor_is_rejected_every_cycle_it_repeats(rig):
    backend, devices = active(rig)
    assert backend.read(0, 0.0).control_valid()

    def stuck(_sync):
        return [devices.frame(POS1, counter=0)] + [devices.frame(n) for n in SENSORS[1:]]

    devices.script = stuck
    for k in range(1, 4):
        assert not backend.read(k, 0.0).valid[signals.POSITION1_M]
    assert backend.stats.rejected_by_cause == {"counter_repeat": 3}


def test_heartbeats_are_recorded_not_rejected(rig):
    backend, devices = active(rig)

    def script(_sync):
        beat = can.Message(arbitration_id=0x702, is_extended_id=False, data=b"\x05")
        return [beat, *devices.all_frames(_sync)]

    devices.script = script
    assert backend.read(0, 0.0).control_valid()
    names = backend.heartbeat_names
    assert backend.heartbeat_cycle[names.index("AXIS2_HEARTBEAT")] == 0
    assert backend.heartbeat_cycle[names.index("AXIS1_HEARTBEAT")] == -1
    assert backend.stats.rejected == 0


def test_a_frame_that_arrives_after_the_window_is_not_used_in_the_next_cycle(rig):
    backend, devices = active(rig)
    assert backend.read(0, 0.0).control_valid()  # counters 0
    devices.script = lambda _sync: [devices.frame(n) for n in SENSORS if n != POS1]
    assert not backend.read(1, 0.0).valid[signals.POSITION1_M]  # position 1 late...
    late = 0.5  # ... it arrives after read() returned, with the value sampled at SYNC 1
    devices.bus.send(devices.frame(POS1, values=(late,)))  # counter 1
    devices.script = devices.all_frames  # SYNC 2: every sensor answers in time (counter 2)
    m = backend.read(2, 0.0)
    assert m.values[signals.POSITION1_M] != pytest.approx(late)


# --- bus errors ------------------------------------------------------------------------------

@pytest.mark.parametrize(("error_class", "cause"), [(0x40, "bus_off"), (0x04, "error_frame"),
                                                    (0x08 | 0x80, "error_frame"),
                                                    (0x40 | 0x04, "bus_off")])
def test_error_frames_are_counted_and_reported(rig, error_class, cause):
    backend, devices = active(rig)

    def script(_sync):
        err = can.Message(is_error_frame=True, arbitration_id=error_class, dlc=8,
                          data=bytes(8))
        return [err, *devices.all_frames(_sync)]

    devices.script = script
    m = backend.read(0, 0.0)  # never raises
    assert m.control_valid()
    assert backend.stats.error_frames == 1
    assert backend.stats.received == 5  # an error frame is not a received frame
    assert [(f["cause"], f["error_class"]) for f in backend.faults()] == [
        (cause, hex(error_class))]


def test_send_errors_are_counted_and_reported_never_raised(rig, monkeypatch):
    backend, _ = active(rig)

    def broken_send(msg, timeout=None):
        raise can.CanOperationError("Transmit buffer full")

    monkeypatch.setattr(backend.bus, "send", broken_send)
    sent = backend.stats.sent
    m = backend.read(0, 0.0)  # the SYNC fails: nothing answers
    backend.write(Commands(np.array([1.0, 1.0])))  # both valve frames fail
    backend.error()  # and the safe command
    assert backend.stats.send_errors == 1 + 2 + 2
    assert backend.stats.sent == sent
    assert not m.control_valid()
    faults = backend.faults()
    assert [f["cause"] for f in faults] == ["send_error"] * 5
    assert [f["frame"] for f in faults] == ["0x80", "0x201", "0x202", "0x201", "0x202"]
    assert all("Transmit buffer full" in f["detail"] for f in faults)
    assert all(math.isfinite(f["time_s"]) for f in faults)


def test_fault_list_is_bounded(rig, monkeypatch):
    backend, _ = active(rig)

    def broken_send(msg, timeout=None):
        raise can.CanOperationError("down")

    monkeypatch.setattr(backend.bus, "send", broken_send)
    for _ in range(600):
        backend.write(Commands(np.array([0.0, 0.0])))
    assert backend.stats.send_errors == 1200
    assert len(backend.faults()) == 1000


# --- valve frames --------------------------------------------------------------------------------

def test_valve_frames_carry_the_commands_quantized_to_1_mv_with_a_counter(rig):
    backend, devices = active(rig)
    start = len(devices.valves)
    first_counter = devices.valves[-1][2] + 1  # configure() sent the safe command
    commands = [(1.23456, -3.2109), (9.9994, -9.9996), (0.0004, -0.0006), (-0.0, 7.0)]
    for u in commands:
        backend.write(Commands(np.array(u)))
    got = devices.valves[start:]
    assert len(got) == 2 * len(commands)
    for k, u in enumerate(commands):
        assert got[2 * k][0] == 0x201 and got[2 * k + 1][0] == 0x202
        for i in range(2):
            assert got[2 * k + i][1] == pytest.approx(round(u[i] * 1000) / 1000, abs=1e-9)
            # Both valves of one period share the counter; it increments per period.
            assert got[2 * k + i][2] == (first_counter + k) & 0xFF
    assert backend.sent_saturated == 0


def test_valve_counter_wraps_255_to_0(rig):
    backend, devices = active(rig)
    for _ in range(300):
        backend.write(Commands(np.array([0.1, 0.1])))
    counters = [c for frame_id, _, c in devices.valves if frame_id == 0x201]
    steps = {(b - a) & 0xFF for a, b in itertools.pairwise(counters)}
    assert steps == {1}
    assert 255 in counters and counters[counters.index(255) + 1] == 0


def test_commands_beyond_10_v_are_saturated_and_counted(rig):
    backend, devices = active(rig)
    backend.write(Commands(np.array([12.0, -15.0])))
    assert devices.last_valve_volts() == (10.0, -10.0)
    assert backend.sent_saturated == 2
    backend.write(Commands(np.array([10.0, 1e9])))
    assert devices.last_valve_volts() == (10.0, 10.0)
    assert backend.sent_saturated == 3
    backend.write(Commands(np.array([np.nan, 2.0])))  # NaN: saturated to 0 V, counted
    assert devices.last_valve_volts() == (0.0, 2.0)
    assert backend.sent_saturated == 4


def test_an_infinite_command_is_saturated_not_raised(rig):
    backend, devices = active(rig)
    backend.write(Commands(np.array([np.inf, -np.inf])))
    assert devices.last_valve_volts() == (10.0, -10.0)
    assert backend.sent_saturated == 2


def test_receive_times_are_on_the_same_clock_as_the_sync_time(rig):
    backend, _ = active(rig)
    m = backend.read(0, 0.0)
    after = backend.clock()
    assert m.control_valid()
    for slot in range(signals.N_CONTROL):
        assert m.sync_time_s <= m.rx_time_s[slot] <= after


# --- opening the bus: errors that say what to do --------------------------------------------

def test_socketcan_without_kernel_support_says_what_to_do():
    with pytest.raises(HardwareError) as info:
        open_bus("socketcan", "vcan_does_not_exist", [(0x181, False), (0x182, False)])
    message = str(info.value)
    assert "vcan_does_not_exist" in message
    assert any(hint in message for hint in ("modprobe", "type vcan", "--backend virtual"))
    assert isinstance(info.value.__cause__, OSError)


def test_a_socketcan_backend_fails_on_configure_with_the_advice(config, frame_map):
    hardware = replace(config.hardware, backend="socketcan", channel="vcan_does_not_exist")
    backend = backend_class("socketcan")(hardware, frame_map, PERIOD_S)
    assert backend.interface == "socketcan"
    with pytest.raises(HardwareError, match=r"modprobe|type vcan|--backend virtual"):
        backend.configure()
    assert backend.state is LifecycleState.UNCONFIGURED
    backend.shutdown()


@pytest.mark.parametrize(("code", "hints"), [
    (errno.EAFNOSUPPORT, ("no SocketCAN support", "modprobe can-raw", "modprobe vcan",
                          "--backend virtual")),
    (errno.ENODEV, ("No such interface", "ip link add dev can7 type vcan",
                    "ip link set up can7", "type can bitrate 250000 &&")),
    (errno.ENXIO, ("No such interface", "ip link add dev can7 type vcan", "bitrate 250000")),
    (errno.ENETDOWN, ("interface is down", "ip link set up can7")),
    (errno.EPERM, ("Not permitted", "needs no capability", "RestrictAddressFamilies")),
    (errno.EACCES, ("Not permitted", "needs no capability", "seccomp")),
])
def test_advice_for_each_errno(code, hints):
    message = open_advice("socketcan", "can7", OSError(code, "some strerror"),
                          bitrate_bit_s=250000)
    assert message.startswith("cannot open socketcan channel 'can7': some strerror")
    for hint in hints:
        assert hint in message
    # A CAN_RAW socket needs no capability (docs/deploy.md): the advice must not send the
    # operator after one; the bitrate is the configured one, never a constant.
    assert "CAP_NET_RAW" not in message and "500000" not in message


def test_advice_without_a_configured_bitrate_names_the_setting():
    message = open_advice("socketcan", "can7", OSError(errno.ENODEV, "No such device"))
    assert "bitrate BITRATE (hardware.yaml's bitrate_bit_s)" in message


def test_open_bus_advice_carries_the_configured_bitrate(monkeypatch, config, frame_map):
    def no_device(**kw):
        raise OSError(errno.ENODEV, "No such device")

    monkeypatch.setattr(can, "Bus", no_device)
    with pytest.raises(HardwareError, match="type can bitrate 125000 &&"):
        open_bus("socketcan", "can7", [], bitrate_bit_s=125000)
    hardware = replace(config.hardware, backend="socketcan", bitrate_bit_s=250000)
    backend = backend_class("socketcan")(hardware, frame_map, PERIOD_S)
    with pytest.raises(HardwareError, match="type can bitrate 250000 &&"):
        backend.configure()
    backend.shutdown()


def test_the_monitor_advice_names_its_own_options(capsys):
    """The monitor takes no --backend: without CAN its way on is a recording (this kernel has
    no AF_CAN, where one has it can0 is absent or down: the advice is the monitor's either
    way)."""
    from ehs_rt.apps.cli import main

    assert main(["monitor", "--interface", "socketcan", "--channel", "ehs-absent0",
                 "--once"]) == 2
    err = capsys.readouterr().err
    assert "cannot open socketcan channel 'ehs-absent0'" in err
    assert "--backend" not in err


def test_socketcan_filters_pass_29_bit_sensor_ids(monkeypatch, channel):
    opened = []
    real_bus = can.Bus

    def fake_bus(**kw):  # python-can's virtual bus applies the same filter semantics
        kw = {**kw, "interface": "virtual", "channel": channel}
        bus = real_bus(**kw)
        opened.append(bus)
        return bus

    monkeypatch.setattr(can, "Bus", fake_bus)
    bus = open_bus("socketcan", "can0", [(0x10000181, True)])
    sender = real_bus(interface="virtual", channel=channel)
    try:
        sender.send(can.Message(arbitration_id=0x10000181, is_extended_id=True, data=b"\0" * 4))
        assert bus.recv(0) is not None
        sender.send(can.Message(arbitration_id=0x181, is_extended_id=False, data=b"\0" * 4))
        assert bus.recv(0) is None  # and the 11-bit frame 0x181 is not ours
    finally:
        sender.shutdown()
        for b in opened:
            b.shutdown()


def test_advice_for_other_errors_is_the_plain_error():
    assert open_advice("socketcan", "can0", OSError(errno.EIO, "I/O error")) == \
        "cannot open socketcan channel 'can0': I/O error"


def test_an_unknown_python_can_interface_is_a_hardware_error():
    with pytest.raises(HardwareError, match="cannot open CAN bus nope_interface:x"):
        open_bus("nope_interface", "x", [])


def test_unknown_backend_names_the_known_ones():
    with pytest.raises(HardwareError, match="unknown hardware backend 'nope'") as info:
        backend_class("nope")
    assert "known: socketcan, udp_multicast, virtual" in str(info.value)


def test_known_backends_are_the_can_backend():
    from ehs_rt.drivers.can_backend import CanBackend

    assert issubclass(backend_class("virtual"), CanBackend)
    assert backend_class("socketcan") is CanBackend
