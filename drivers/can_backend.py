"""The hardware interface over any python-can bus: ``virtual`` (in-process) or ``socketcan``.

One cycle (DESIGN.md): send SYNC, collect the sensor frames until they have all arrived or
the receive window closes, hand the measurements to the loop; then send the valve
set-points. Every frame is checked: unknown ID, wrong DLC, a value outside its DBC range, a
repeated counter (a stale sensor) or a counter that jumped (frames lost) are counted and
rejected, never used. A signal whose frame is missing or rejected is NaN and invalid for
that cycle: nothing is carried over from an earlier one.
"""

from __future__ import annotations

import errno
import time
from collections.abc import Callable

import can
import numpy as np

from drivers.codec import HEARTBEATS, SENSOR_FRAMES, VALVE_FRAMES, FrameMap
from ehs_rt import hal
from ehs_rt.config.schema import HardwareConfig

# Which Measurements slot each sensor signal fills.
SENSOR_SLOTS = {
    "AXIS1_POSITION": (("Position", hal.POSITION1_M), ("Velocity", hal.VELOCITY1_M_S)),
    "AXIS2_POSITION": (("Position", hal.POSITION2_M), ("Velocity", hal.VELOCITY2_M_S)),
    "AXIS1_PRESSURE": (("PressureCap", hal.P1_CYL1_PA), ("PressureRod", hal.P2_CYL1_PA)),
    "AXIS2_PRESSURE": (("PressureCap", hal.P1_CYL2_PA), ("PressureRod", hal.P2_CYL2_PA)),
    "LOADCELL_FORCE": (("Force", hal.FORCE_N),),
}
CAN_ERR_BUSOFF = 0x00000040  # error class bit of a SocketCAN error frame (linux/can/error.h)
LOCKSTEP_TIMEOUT_S = 1.0  # lockstep waits this long for a peer in another process
_NAN_ROW = (float("nan"),) * hal.N_SIGNALS
_NO_COUNTER_ROW = (-1,) * hal.N_SIGNALS
_INVALID_ROW = (False,) * hal.N_SIGNALS
_MISSING_ROW = (hal.MISSING,) * hal.N_SIGNALS


def open_bus(interface: str, channel: str, frames: list[tuple[int, bool]]) -> can.BusABC:
    """Open a python-can bus that receives exactly ``frames`` ((ID, extended) pairs; kernel
    filters on socketcan); on failure, a HardwareError that says what to do."""
    filters = [{"can_id": i, "can_mask": 0x1FFFFFFF if ext else 0x7FF, "extended": ext}
               for i, ext in frames]
    if interface == INPROCESS:
        return make_bus(interface, channel)  # the backend checks every frame itself
    try:
        if interface == "socketcan":
            return can.Bus(interface="socketcan", channel=channel, can_filters=filters,
                           receive_own_messages=False)
        return can.Bus(interface=interface, channel=channel, receive_own_messages=False)
    except OSError as exc:
        raise hal.HardwareError(_advice(interface, channel, exc)) from exc
    except (can.CanError, ImportError, ValueError) as exc:
        raise hal.HardwareError(f"cannot open CAN bus {interface}:{channel}: {exc}") from exc


INPROCESS = "inprocess"  # drivers/inprocess.py: the simulation's lean in-process bus


def make_bus(interface: str, channel: str) -> can.BusABC:
    """A bus that receives everything on ``channel`` (a recorder, a simulated plant)."""
    if interface == INPROCESS:
        from drivers.inprocess import InProcessBus

        return InProcessBus(channel=channel, receive_own_messages=False)
    return can.Bus(interface=interface, channel=channel, receive_own_messages=False)


def _advice(interface: str, channel: str, exc: OSError) -> str:
    what = f"cannot open {interface} channel {channel!r}: {exc.strerror or exc}"
    if exc.errno == errno.EAFNOSUPPORT:
        return (f"{what}. This kernel has no SocketCAN support (AF_CAN). Load it with "
                "'modprobe can-raw' (and 'modprobe vcan' for a virtual interface), or run "
                "without CAN hardware: --backend virtual.")
    if exc.errno in (errno.ENODEV, errno.ENXIO):
        return (f"{what}. No such interface. For a virtual one: 'ip link add dev {channel} "
                f"type vcan && ip link set up {channel}'; for a real one: 'ip link set "
                f"{channel} type can bitrate 500000 && ip link set up {channel}' "
                "(or tools/setup-can.sh).")
    if exc.errno == errno.ENETDOWN:
        return f"{what}. The interface is down: 'ip link set up {channel}'."
    if exc.errno in (errno.EPERM, errno.EACCES):
        return f"{what}. Not permitted: run with CAP_NET_RAW or as a member of the CAN group."
    return what


class CanBackend(hal.HardwareInterface):
    """:class:`ehs_rt.hal.HardwareInterface` over a python-can bus and the DBC frame map.

    ``peer`` is called after each SYNC and after the valve frames: the in-process simulated
    plant in lockstep mode services its bus there, so a lockstep run is deterministic and
    needs no threads. ``bus`` may be given ready-made (tests, a recorder chain); otherwise
    it is opened on configure() from ``interface`` and ``channel``.
    """

    def __init__(self, hardware: HardwareConfig, frame_map: FrameMap, period_s: float,
                 interface: str | None = None, channel: str | None = None,
                 bus: can.BusABC | None = None, peer: Callable[[], object] | None = None,
                 lockstep: bool = False, clock: Callable[[], float] = time.monotonic):
        super().__init__()
        self.hardware = hardware
        self.frame_map = frame_map
        self.period_s = period_s
        self.interface = interface or hardware.backend
        self.channel = channel or hardware.channel
        self.bus = bus
        self._own_bus = bus is None
        self.peer = peer
        self.lockstep = lockstep
        self.clock = clock
        self.window_s = hardware.receive_window * period_s
        self._safe = np.full(2, hardware.safe_command_v)
        self._faults: list[dict] = []
        # Per sensor frame: codec, value buffer, slots, counter index, last counter received,
        # arrived this cycle, a frame came late this cycle, counter offset. A sensor sends
        # one frame per SYNC, so its counter is the SYNC count plus a constant offset (learnt
        # from its first frame, again after a jump): a frame one behind is a late one, from
        # the SYNC before, and is never taken for this cycle's.
        self._sensors = []
        for name in SENSOR_FRAMES:
            codec = frame_map[name]
            slots = tuple((codec.index[sig], slot) for sig, slot in SENSOR_SLOTS[name]
                          if sig in codec.index)
            self._sensors.append([codec, [0.0] * len(codec.signals), slots,
                                  codec.signal("Counter"), -1, False, False, -1])
        self._by_id = {entry[0].frame_id: entry for entry in self._sensors}
        present = [n for n in HEARTBEATS if n in frame_map.by_name]
        self._heartbeat_ids = {frame_map[n].frame_id: j for j, n in enumerate(present)}
        self.heartbeat_names = tuple(present)
        self.heartbeat_cycle = [-1] * len(present)
        self._sync = frame_map["SYNC"]
        self._sync_values = [0.0] * len(self._sync.signals)
        # The DBC decides: SYNC with DLC 1 carries the counter, with DLC 0 nothing.
        self._sync_counter = self._sync.index.get("Counter")
        self._sync_msg = can.Message(
            arbitration_id=self._sync.frame_id, is_extended_id=self._sync.is_extended,
            data=bytearray(self._sync.dlc))
        self._valves = []
        for name in VALVE_FRAMES:
            codec = frame_map[name]
            msg = can.Message(arbitration_id=codec.frame_id, is_extended_id=codec.is_extended,
                              data=bytearray(codec.dlc))
            self._valves.append((codec, [0.0] * len(codec.signals), codec.signal("Command"),
                                 codec.signal("Counter"), msg))
        self._valve_counter = 0
        self._tx_keys = frozenset([(self._sync.frame_id, self._sync.is_extended)]
                                  + [(v[0].frame_id, v[0].is_extended) for v in self._valves])
        self.sent_saturated = 0
        self._vals = list(_NAN_ROW)
        self._rx = list(_NAN_ROW)
        self._cnt = list(_NO_COUNTER_ROW)
        self._ok = list(_INVALID_ROW)
        self._st = list(_MISSING_ROW)
        self._syncs = 0  # SYNCs sent

    # --- lifecycle hooks ------------------------------------------------------------------
    def on_configure(self) -> None:
        if self.bus is None:
            frames = [(e[0].frame_id, e[0].is_extended) for e in self._sensors]
            frames += [(i, self.frame_map.by_id[i].is_extended) for i in self._heartbeat_ids]
            self.bus = open_bus(self.interface, self.channel, frames)

    def on_shutdown(self) -> None:
        if self.bus is not None and self._own_bus:
            self.bus.shutdown()
        self.bus = None

    def safe_commands(self) -> np.ndarray:
        return self._safe

    def faults(self) -> list[dict]:
        return self._faults

    # --- the cycle --------------------------------------------------------------------------
    def read(self, cycle: int, now_s: float) -> hal.Measurements:
        m = self.measurements
        m.cycle = cycle
        # Collected in plain lists and handed to the numpy arrays once at the end: a numpy
        # element write costs more than the list's, and there are up to 36 per cycle.
        self._vals[:] = _NAN_ROW
        self._rx[:] = _NAN_ROW
        self._cnt[:] = _NO_COUNTER_ROW
        self._ok[:] = _INVALID_ROW
        self._st[:] = _MISSING_ROW
        for entry in self._sensors:
            entry[5] = False
            entry[6] = False
        if self._sync_counter is not None:
            self._sync_values[self._sync_counter] = cycle & 0xFF
            self._sync.encode(self._sync_values, self._sync_msg.data)
        self._drain_late()
        m.sync_time_s = self.clock()
        self._syncs += 1
        self._send(self._sync_msg)
        if self.peer is not None:
            self._call_peer()
        pending = len(self._sensors)
        deadline = m.sync_time_s + (LOCKSTEP_TIMEOUT_S if self.lockstep else self.window_s)
        while pending:
            timeout = 0.0 if self.peer is not None else max(0.0, deadline - self.clock())
            try:
                msg = self.bus.recv(timeout)
            except (can.CanError, OSError) as exc:
                self.stats.receive_errors += 1
                self._fault("receive_error", detail=str(exc))
                break
            if msg is None:
                break
            if self._accept(msg):
                pending -= 1
        if pending:
            self.stats.missing += pending
            for entry in self._sensors:
                if not entry[5] and entry[6]:
                    for _, slot in entry[2]:
                        if self._st[slot] == hal.MISSING:
                            self._st[slot] = hal.LATE
        m.publish(self._vals, self._rx, self._cnt, self._ok, self._st)
        return m

    def _drain_late(self) -> None:
        """Frames still queued from an earlier cycle answered after its window closed: they
        are late, counted as such, and never taken for this cycle's measurements."""
        while True:
            try:
                msg = self.bus.recv(0.0)
            except (can.CanError, OSError) as exc:
                self.stats.receive_errors += 1
                self._fault("receive_error", detail=str(exc))
                return
            if msg is None:
                return
            if msg.is_error_frame or msg.arbitration_id not in self._by_id:
                self._accept(msg)  # heartbeats, error frames: as usual
                continue
            self.stats.received += 1
            self.stats.reject("late")
            entry = self._by_id[msg.arbitration_id]
            entry[6] = True
            if msg.dlc == entry[0].dlc and len(msg.data) == entry[0].dlc:
                # The last counter received: a frame repeating it is a stale one.
                entry[0].decode(msg.data, entry[1])
                entry[4] = int(entry[1][entry[3]])

    def _accept(self, msg: can.Message) -> bool:
        """Decode one received frame into this cycle's values; True if it was an expected
        sensor frame."""
        if msg.is_error_frame:
            self.stats.error_frames += 1
            if msg.arbitration_id & CAN_ERR_BUSOFF:
                self.stats.bus_off += 1
                cause = "bus_off"
            else:
                cause = "error_frame"
            self._fault(cause, error_class=hex(msg.arbitration_id))
            return False
        if (msg.arbitration_id, msg.is_extended_id) in self._tx_keys:
            return False  # our own SYNC or valve frame, echoed by the bus (udp_multicast)
        self.stats.received += 1
        entry = self._by_id.get(msg.arbitration_id)
        if entry is not None and msg.is_extended_id != entry[0].is_extended:
            entry = None
            self.stats.reject("unknown_id")
            return False
        if entry is None:
            known = self.frame_map.by_id.get(msg.arbitration_id)
            if known is None or known.is_extended != msg.is_extended_id:
                self.stats.reject("unknown_id")
                return False
            node = self._heartbeat_ids.get(msg.arbitration_id)
            # A remote frame on a heartbeat ID is a node-guarding request, not a heartbeat.
            if node is not None and not msg.is_remote_frame and msg.dlc >= 1:
                self.heartbeat_cycle[node] = self.measurements.cycle
            return False
        codec, values, slots, counter_index, last_counter, arrived = entry[:6]
        if msg.dlc != codec.dlc or len(msg.data) != codec.dlc:
            self.stats.reject("wrong_dlc")
            self._set_status(slots, hal.WRONG_DLC)
            return False
        if arrived:
            self.stats.reject("duplicate")
            return False
        flags = codec.decode(msg.data, values)
        counter = int(values[counter_index])
        entry[4] = counter
        expected = (self._syncs + entry[7]) & 0xFF
        if entry[7] < 0:
            entry[7] = (counter - self._syncs) & 0xFF  # the first frame: learn the offset
        elif counter == expected:
            pass
        elif counter == last_counter:
            self.stats.reject("counter_repeat")
            self._set_status(slots, hal.STALE)
            return False
        elif self.state is not hal.LifecycleState.ACTIVE:
            # Not cycling yet (or after a fault): learn the sensor's offset from this frame.
            entry[7] = (counter - self._syncs) & 0xFF
        elif 0 < (expected - counter) & 0xFF < 128:
            # Behind: sampled on an earlier SYNC. Never taken, and the offset stays, so a
            # sensor that stays behind stays rejected (a fault after max_missing_cycles).
            self.stats.reject("late")
            entry[6] = True
            self._set_status(slots, hal.LATE)
            return False
        else:
            # Ahead: frames were lost, this one is new; it is taken from the next cycle on.
            self.stats.reject("counter_jump")
            entry[7] = (counter - self._syncs) & 0xFF
            self._set_status(slots, hal.COUNTER_JUMP)
            return False
        if flags:
            self.stats.reject("out_of_range")
            self._set_status(slots, hal.OUT_OF_RANGE)
            for index, slot in slots:
                self.measurements.rejected_value[slot] = values[index]
            return False
        entry[5] = True
        rx_time_s = self.clock()  # the backend's clock, as sync_time_s (not the bus's stamp)
        for index, slot in slots:
            self._vals[slot] = values[index]
            self._rx[slot] = rx_time_s
            self._cnt[slot] = counter
            self._ok[slot] = True
            self._st[slot] = hal.OK
        return True

    def _set_status(self, slots: tuple[tuple[int, int], ...], status: int) -> None:
        for _, slot in slots:
            if self._st[slot] != hal.OK:  # a frame already taken this cycle stays taken
                self._st[slot] = status

    def send_commands(self, commands: hal.Commands) -> None:
        self._valve_counter = (self._valve_counter + 1) & 0xFF
        for i, (codec, values, command_index, counter_index, msg) in enumerate(self._valves):
            values[command_index] = commands.valve_v[i]
            values[counter_index] = self._valve_counter
            if codec.encode(values, msg.data):
                self.sent_saturated += 1
            self._send(msg)
        if self.peer is not None:
            self._call_peer()

    def _call_peer(self) -> None:
        # The in-process simulated plant works inside our calls: timed apart, so that the
        # controller's own work can be told from the simulated hardware's.
        t0 = time.perf_counter()
        c0 = time.thread_time()
        self.peer()
        self.peer_time_s += time.perf_counter() - t0
        self.peer_cpu_s += time.thread_time() - c0

    def _send(self, msg: can.Message) -> None:
        if self.bus is None:
            return
        try:
            # socketcan: timeout None means do not wait; a full queue must not stall the loop.
            self.bus.send(msg, timeout=None if self.interface == "socketcan" else 0.0)
            self.stats.sent += 1
        except (can.CanError, OSError) as exc:
            self.stats.send_errors += 1
            self._fault("send_error", frame=hex(msg.arbitration_id), detail=str(exc))

    def _fault(self, cause: str, **values: object) -> None:
        if len(self._faults) < 1000:  # a flooding bus must not grow memory without bound
            self._faults.append({"time_s": self.clock(), "cause": cause, **values})
