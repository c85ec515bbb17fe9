"""A simulated CANopen device: its EDS's object dictionary behind an SDO server, NMT, the
heartbeat producer and consumer, EMCY, and for a CiA 408 valve the device state machine.

The object dictionary and the SDO server are ``canopen``'s (a ``LocalNode`` built from the
EDS); the rest is here, driven like :class:`ehs_rt.drivers.simnode.SimNode`: the owner hands
every received frame to :meth:`CanopenDevice.handle` and calls :meth:`CanopenDevice.poll`
with its own time (simulated or monotonic), and the device sends what falls due. No
threads, no timers: canopen's ``NmtSlave`` would produce the heartbeat from a python-can
periodic task on the wall clock; here it follows the owner's time, so a test counts polls.

* **NMT** (CiA 301): INITIALISING at power-on; the first :meth:`poll` sends the boot-up
  message (0x700 + id, one byte 0x00) and enters PRE-OPERATIONAL. Start, stop, enter
  pre-operational, reset node (the whole dictionary back to the EDS, and the device state
  machine to INIT) and reset communication (0x1000..0x1FFF back to the EDS) are obeyed,
  addressed to the node or to all (node 0). STOPPED answers no SDO. Only OPERATIONAL may
  send PDOs (:attr:`operational`, for the simulated plant).
* **Heartbeat producer** (0x1017, ms; 0: none): the NMT state every period of the owner's
  time, the first one a period after the object is written or the communication reset.
* **Heartbeat consumer** (0x1016 sub 1..n: producer node << 16 | ms): monitoring of an
  entry starts with the producer's first heartbeat; a gap longer than its time is a
  heartbeat error: EMCY 0x8130, error register bit 4, NMT to PRE-OPERATIONAL (0x1029's
  default for a communication error) and, for a valve, a fault (FAULT_DISABLED: the
  fail-safe spool) that only a fault reset clears.
* **CiA 408 device state machine** (valves: device type profile 408): the controlword's
  D, H, M bits set the state INIT (none), DISABLED (D), HOLD (D, H) or ACTIVE (D, H, M) at
  once; a fault (an injected EMCY, the lost heartbeat) gives FAULT_DISABLED, from which
  the controlword may only lower the state, until R (a rising edge) resets it.
  The statusword reads the state (RMHD). A set-point is applied only in ACTIVE with the
  consumer healthy (:attr:`applies_setpoint`); otherwise the spool is at its fail-safe
  position (:attr:`failsafe`), or at the hold set-point in HOLD.
* **EMCY** (0x080 + id): sent on an injected fault and on a heartbeat error; error reset
  (0x0000) when a fault reset clears it.
* **RPDOs** the device takes itself (a valve's controlword on its RPDO2), while OPERATIONAL:
  the mapped objects, from the PDO parameters as written, are written as an SDO write
  would, on reception (the set-point RPDO is the simulated plant's, drivers/simnode.py).

:meth:`CanopenDevice.inject` gives the faults a bring-up must name: a node that does not
boot, a wrong device type, an SDO abort on an object, an EMCY, a drop to pre-operational,
and a valve that never leaves DISABLED (its hardware enable input off).
"""

from __future__ import annotations

import math
import struct
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import can
import canopen
from canopen.sdo import SdoAbortedError

from ehs_rt.drivers import canopen_protocol as cp

INJECT_KINDS = ("no_boot", "wrong_device_type", "sdo_abort", "emcy", "pre_operational",
                "stuck_disabled")
SDO_ABORT_DEFAULT = 0x08000020  # "data cannot be transferred or stored to the application"
COMM_OBJECTS = range(0x1000, 0x2000)
# FAULT_REACTION is passed at once (the reaction is the fail-safe spool): never stayed in.
_FAULT_STATES = (cp.DSM_FAULT_DISABLED, cp.DSM_FAULT_HOLD, cp.DSM_NOT_READY)


def _level(controlword: int) -> int:
    """How far the controlword's D, H, M bits enable: 0 none, 1 DISABLED, 2 HOLD, 3 ACTIVE
    (a bit counts only with the ones below it)."""
    if not controlword & cp.CW_DISABLE:
        return 0
    if not controlword & cp.CW_HOLD:
        return 1
    return 3 if controlword & cp.CW_ACTIVE else 2


_STATE_OF_LEVEL = (cp.DSM_INIT, cp.DSM_DISABLED, cp.DSM_HOLD, cp.DSM_ACTIVE)
_FAULT_STATE_OF_LEVEL = (cp.DSM_NOT_READY, cp.DSM_FAULT_DISABLED, cp.DSM_FAULT_HOLD,
                         cp.DSM_FAULT_HOLD)
_LEVEL_OF_STATE = {cp.DSM_INIT: 0, cp.DSM_DISABLED: 1, cp.DSM_HOLD: 2, cp.DSM_ACTIVE: 3,
                   cp.DSM_NOT_READY: 0, cp.DSM_FAULT_DISABLED: 1, cp.DSM_FAULT_HOLD: 2}


class _Consumed:
    """One heartbeat consumer entry: whom it watches, for how long, since when."""

    __slots__ = ("last_s", "lost", "subindex", "timeout_s")

    def __init__(self, timeout_s: float, subindex: int):
        self.timeout_s = timeout_s
        self.subindex = subindex
        self.last_s = math.nan  # monitoring starts with the producer's first heartbeat
        self.lost = False


@dataclass
class DeviceStats:
    """What a simulated device sent and saw, cumulative since construction."""

    frames_sent: int = 0
    send_errors: int = 0
    sdo_requests: int = 0
    nmt_commands: int = 0
    heartbeats_sent: int = 0
    emcy_sent: list[int] = field(default_factory=list)  # error codes, in order
    heartbeat_errors: int = 0  # consumer timeouts
    failsafe_engagements: int = 0  # a valve leaving HOLD/ACTIVE (or faulted in it)
    rpdos_received: int = 0  # RPDOs the device processed itself (a valve's controlword)
    rpdos_ignored: int = 0  # RPDOs shorter than their mapping
    failsafe_reasons: list[str] = field(default_factory=list)  # why, each engagement


class CanopenDevice:
    """One simulated node ``node_id`` with the object dictionary of ``eds_path`` on ``bus``.

    ``valve`` (None: from the EDS's device type, profile 408) runs the CiA 408 device state
    machine. The owner calls :meth:`handle` per received frame and :meth:`poll` with its
    time; both take the same clock (seconds, any origin)."""

    def __init__(self, bus: can.BusABC, node_id: int, eds_path: str | Path, *,
                 valve: bool | None = None):
        if not cp.MIN_NODE_ID <= node_id <= cp.MAX_NODE_ID:
            raise ValueError(f"a node ID is 1..127, got {node_id}")
        self.bus = bus
        self.node_id = node_id
        self.eds_path = str(eds_path)
        self.stats = DeviceStats()
        network = canopen.Network(bus)  # never connected: no notifier thread, we dispatch
        self._node = canopen.LocalNode(node_id, self.eds_path)
        network.add_node(self._node)
        # The heartbeat follows the owner's time (poll); NmtSlave's write hook on 0x1017
        # would start a python-can periodic task on the wall clock instead.
        self._node._write_callbacks.remove(self._node.nmt.on_write)
        self._node.add_read_callback(self._on_read)
        self._node.add_write_callback(self._on_write)
        od = self._node.object_dictionary
        device_type = od[cp.OBJ_DEVICE_TYPE].default or 0
        self.valve = cp.profile_of(device_type) == 408 if valve is None else valve
        if self.valve and (cp.OBJ_CONTROLWORD not in od or cp.OBJ_STATUSWORD not in od):
            raise ValueError(f"{self.eds_path}: a CiA 408 valve needs the controlword 0x6040 "
                             "and the statusword 0x6041")
        self.nmt_state = cp.NMT_BOOTUP
        self._booted = False
        self._now_s = 0.0
        self._hb_period_s = 0.0
        self._hb_next_s = math.inf
        self._consumers: dict[int, _Consumed] = {}  # by producer node
        self._controlword = 0
        self._dsm = cp.DSM_INIT
        self._error_register = 0
        # Injections in force
        self._no_boot = False
        self._device_type_override: int | None = None
        self._aborts: dict[tuple[int, int], int] = {}
        self._stuck_disabled = False
        # An injected SDO abort is for the client's transfers, not the device's own reads
        # of its dictionary (a reset reloading 0x1017 from it).
        self._serving_sdo = False
        self._rpdo_table: dict[int, tuple[tuple[int, int, int], ...]] | None = None
        # Called as on_failsafe(device, reason) when a valve goes to its fail-safe spool.
        self.on_failsafe: Callable[[CanopenDevice, str], None] | None = None
        self._load_comm_params()

    # --- what the simulated plant reads ---------------------------------------------------
    @property
    def local_node(self) -> canopen.LocalNode:
        """canopen's node: its object dictionary values (``local_node.sdo[0x6004].raw``)."""
        return self._node

    @property
    def operational(self) -> bool:
        """NMT OPERATIONAL: the device may send its PDOs and act on received ones."""
        return self.nmt_state == cp.NMT_OPERATIONAL

    @property
    def consumer_healthy(self) -> bool:
        """No consumed heartbeat has timed out (true with none configured)."""
        return not any(entry.lost for entry in self._consumers.values())

    @property
    def dsm_state(self) -> int:
        """The CiA 408 state (canopen_protocol.DSM_*); DSM_INIT for a device that is no
        valve."""
        return self._dsm

    @property
    def statusword(self) -> int:
        return self._dsm

    @property
    def applies_setpoint(self) -> bool:
        """A valve that applies the bus set-point now: ACTIVE, consumer healthy, and
        OPERATIONAL (an RPDO is processed only there)."""
        return (self.valve and self._dsm == cp.DSM_ACTIVE and self.consumer_healthy
                and self.operational)

    @property
    def failsafe(self) -> bool:
        """A valve at its fail-safe spool position: neither ACTIVE nor HOLD (or faulted)."""
        return self.valve and self._dsm not in (cp.DSM_ACTIVE, cp.DSM_HOLD)

    # --- injections -------------------------------------------------------------------------
    def inject(self, kind: str, *, value: int | None = None, index: int | None = None,
               subindex: int = 0) -> None:
        """Inject a fault now:

        ``no_boot``: silent from now on (no boot-up, no heartbeat, no SDO answer);
        ``wrong_device_type``: 0x1000 reads ``value``;
        ``sdo_abort``: an SDO access to ``index``:``subindex`` is aborted with ``value``
        (default 0x08000020);
        ``emcy``: an EMCY with error code ``value`` (a valve faults: FAULT_DISABLED);
        ``pre_operational``: NMT drops to PRE-OPERATIONAL (no PDOs);
        ``stuck_disabled``: a valve's state machine goes no further than DISABLED."""
        if kind == "no_boot":
            self._no_boot = True
        elif kind == "wrong_device_type":
            if value is None:
                raise ValueError("wrong_device_type needs the device type value to report")
            self._device_type_override = value
        elif kind == "sdo_abort":
            if index is None:
                raise ValueError("sdo_abort needs the object index")
            self._aborts[(index, subindex)] = SDO_ABORT_DEFAULT if value is None else value
        elif kind == "emcy":
            if value is None or not 0 < value <= 0xFFFF:
                raise ValueError(f"emcy needs an error code 0x0001..0xFFFF, got {value!r}")
            self._error_register |= cp.ERROR_REGISTER_GENERIC
            self._send_emcy(value)
            if self.valve:
                self._fault(f"EMCY 0x{value:04X}")
        elif kind == "pre_operational":
            self.nmt_state = cp.NMT_PRE_OPERATIONAL
        elif kind == "stuck_disabled":
            if not self.valve:
                raise ValueError("stuck_disabled is for a CiA 408 valve")
            self._stuck_disabled = True
            self._apply_controlword()
        else:
            raise ValueError(f"unknown injection {kind!r}: one of {', '.join(INJECT_KINDS)}")

    # --- frames in --------------------------------------------------------------------------
    def handle(self, msg: can.Message, now_s: float) -> None:
        """Process one received frame at the owner's time ``now_s``."""
        if self._no_boot or msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return
        self._now_s = now_s
        cob_id = msg.arbitration_id
        if cob_id == cp.NMT_COB_ID:
            if len(msg.data) == 2 and msg.data[1] in (0, self.node_id):
                self.stats.nmt_commands += 1
                self._on_nmt(msg.data[0])
        elif cob_id == cp.SDO_RX_BASE + self.node_id:
            if self._booted and self.nmt_state != cp.NMT_STOPPED and len(msg.data) == 8:
                self.stats.sdo_requests += 1
                self._serving_sdo = True
                try:
                    self._node.sdo.on_request(cob_id, msg.data, msg.timestamp)
                finally:
                    self._serving_sdo = False
        elif cp.HEARTBEAT_BASE < cob_id <= cp.HEARTBEAT_BASE + cp.MAX_NODE_ID:
            entry = self._consumers.get(cob_id - cp.HEARTBEAT_BASE)
            if entry is not None and len(msg.data) == 1:
                entry.last_s = now_s
                entry.lost = False
        elif self.nmt_state == cp.NMT_OPERATIONAL:
            mapping = self._rpdos().get(cob_id)
            if mapping is not None:
                self._on_rpdo(mapping, msg.data)

    def poll(self, now_s: float) -> None:
        """Boot, the heartbeat due, the consumer's timeouts, at the owner's time ``now_s``."""
        if self._no_boot:
            return
        self._now_s = now_s
        if not self._booted:
            self._boot(now_s)
        if now_s + cp.TIME_EPS_S >= self._hb_next_s:
            self._send(cp.HEARTBEAT_BASE + self.node_id, bytes([self.nmt_state]))
            self.stats.heartbeats_sent += 1
            nxt = self._hb_next_s + self._hb_period_s
            self._hb_next_s = nxt if nxt > now_s + cp.TIME_EPS_S else now_s + self._hb_period_s
        for producer, entry in self._consumers.items():
            # nan (not started) compares False
            if not entry.lost and now_s - entry.last_s > entry.timeout_s + cp.TIME_EPS_S:
                entry.lost = True
                self._heartbeat_lost(producer)

    # --- RPDOs ------------------------------------------------------------------------------
    def _rpdos(self) -> dict[int, tuple[tuple[int, int, int], ...]]:
        """The valid RPDOs by COB-ID: their mapped (index, subindex, bits), from the
        dictionary as written (rebuilt after a write of PDO parameters or a reset)."""
        if self._rpdo_table is None:
            table = {}
            for comm in [i for i in self._node.object_dictionary if 0x1400 <= i < 0x1600]:
                cob_id = self._read_u(comm, 1)
                if cob_id & cp.PDO_INVALID:
                    continue
                mapping = comm + 0x200
                entries = [self._read_u(mapping, k) for k in range(1, self._read_u(mapping, 0)
                                                                    + 1)]
                table[cob_id & 0x7FF] = tuple((e >> 16, (e >> 8) & 0xFF, e & 0xFF)
                                              for e in entries)
            self._rpdo_table = table
        return self._rpdo_table

    def _on_rpdo(self, mapping: tuple[tuple[int, int, int], ...], data: bytes) -> None:
        """An RPDO's data into its mapped objects, in order (CiA 301: little-endian, packed),
        as an SDO write would (the controlword acts at once: transmission type 255). A
        frame shorter than its mapping is not processed."""
        bits = sum(length for _, _, length in mapping)
        if len(data) * 8 < bits or any(length % 8 for _, _, length in mapping):
            self.stats.rpdos_ignored += 1
            return
        at = 0
        for index, subindex, length in mapping:
            chunk = bytes(data[at:at + length // 8])
            at += length // 8
            if index >= 0x1000:  # below: a dummy entry, padding
                self._node.set_data(index, subindex, chunk)
        self.stats.rpdos_received += 1

    # --- NMT --------------------------------------------------------------------------------
    def _boot(self, now_s: float) -> None:
        self._booted = True
        self._load_comm_params()
        self._send(cp.HEARTBEAT_BASE + self.node_id, bytes([cp.NMT_BOOTUP]))
        self.nmt_state = cp.NMT_PRE_OPERATIONAL

    def _on_nmt(self, command: int) -> None:
        if not self._booted:
            return
        if command == cp.NMT_START:
            self.nmt_state = cp.NMT_OPERATIONAL
        elif command == cp.NMT_STOP:
            self.nmt_state = cp.NMT_STOPPED
        elif command == cp.NMT_ENTER_PRE_OPERATIONAL:
            self.nmt_state = cp.NMT_PRE_OPERATIONAL
        elif command in (cp.NMT_RESET_NODE, cp.NMT_RESET_COMMUNICATION):
            self._rpdo_table = None
            store = self._node.data_store
            for index in [i for i in store if command == cp.NMT_RESET_NODE
                          or i in COMM_OBJECTS]:
                del store[index]
            if command == cp.NMT_RESET_NODE:
                self._controlword = 0
                self._dsm = cp.DSM_INIT
                self._error_register = 0
            self._booted = False
            self.nmt_state = cp.NMT_BOOTUP
            self._boot(self._now_s)

    def _load_comm_params(self) -> None:
        """Heartbeat producer and consumer from the dictionary (after a reset: the EDS)."""
        self._set_producer(self._read_u(cp.OBJ_PRODUCER_HEARTBEAT, 0))
        self._consumers.clear()
        od = self._node.object_dictionary
        if cp.OBJ_CONSUMER_HEARTBEAT in od:
            for sub in od[cp.OBJ_CONSUMER_HEARTBEAT].subindices:
                if sub:
                    self._set_consumer(sub, self._read_u(cp.OBJ_CONSUMER_HEARTBEAT, sub))

    def _read_u(self, index: int, subindex: int) -> int:
        data = self._node.get_data(index, subindex)
        return int.from_bytes(data, "little")

    def _set_producer(self, time_ms: int) -> None:
        self._hb_period_s = time_ms / 1000.0
        self._hb_next_s = self._now_s + self._hb_period_s if time_ms else math.inf

    def _set_consumer(self, sub: int, entry: int) -> None:
        # One entry per subindex: drop whatever this subindex watched before.
        for producer in [p for p, e in self._consumers.items() if e.subindex == sub]:
            del self._consumers[producer]
        producer, time_ms = (entry >> 16) & 0xFF, entry & 0xFFFF
        if producer and time_ms:
            self._consumers[producer] = _Consumed(time_ms / 1000.0, sub)

    def _heartbeat_lost(self, producer: int) -> None:
        self.stats.heartbeat_errors += 1
        self._error_register |= cp.ERROR_REGISTER_COMMUNICATION | cp.ERROR_REGISTER_GENERIC
        self._send_emcy(cp.EMCY_HEARTBEAT, producer.to_bytes(1, "little"))
        if self.nmt_state == cp.NMT_OPERATIONAL:
            self.nmt_state = cp.NMT_PRE_OPERATIONAL
        if self.valve:
            self._fault(f"heartbeat of node {producer} lost")

    # --- CiA 408 device state machine -------------------------------------------------------
    def _fault(self, reason: str) -> None:
        was_driving = self._dsm in (cp.DSM_ACTIVE, cp.DSM_HOLD)
        # FAULT_REACTION is passed at once: the reaction is the fail-safe spool.
        self._dsm = cp.DSM_FAULT_DISABLED if _level(self._controlword) else cp.DSM_NOT_READY
        if was_driving:
            self._engaged(reason)

    def _engaged(self, reason: str) -> None:
        self.stats.failsafe_engagements += 1
        self.stats.failsafe_reasons.append(reason)
        if self.on_failsafe is not None:
            self.on_failsafe(self, reason)

    def _apply_controlword(self, previous: int | None = None) -> None:
        cw = self._controlword
        level = _level(cw)
        if self._stuck_disabled:
            level = min(level, 1)
        was_driving = self._dsm in (cp.DSM_ACTIVE, cp.DSM_HOLD)
        if self._dsm in _FAULT_STATES:
            reset = (previous is not None and cw & cp.CW_RESET_FAULT
                     and not previous & cp.CW_RESET_FAULT and self.consumer_healthy)
            if reset:
                self._error_register = 0
                self._send_emcy(cp.EMCY_ERROR_RESET)
                self._dsm = _STATE_OF_LEVEL[min(level, 1)]  # a reset never enables further
            else:
                # In a fault the controlword may lower the state, never raise it.
                self._dsm = _FAULT_STATE_OF_LEVEL[min(level, _LEVEL_OF_STATE[self._dsm])]
                return
        else:
            self._dsm = _STATE_OF_LEVEL[level]
        if was_driving and self._dsm not in (cp.DSM_ACTIVE, cp.DSM_HOLD):
            self._engaged(f"controlword 0x{cw:04X}")

    # --- object dictionary hooks (called by canopen's SDO server) ---------------------------
    def _check_abort(self, index: int, subindex: int) -> None:
        code = self._aborts.get((index, subindex))
        if code is not None and self._serving_sdo:
            raise SdoAbortedError(code)

    def _on_read(self, index: int, subindex: int, od: object) -> int | None:
        self._check_abort(index, subindex)
        if index == cp.OBJ_DEVICE_TYPE and self._device_type_override is not None:
            return self._device_type_override
        if index == cp.OBJ_ERROR_REGISTER:
            return self._error_register
        if self.valve and index == cp.OBJ_STATUSWORD:
            return self.statusword
        return None

    def _on_write(self, index: int, subindex: int, od: object, data: bytes) -> None:
        self._check_abort(index, subindex)
        if index in cp.PDO_PARAMETERS:
            self._check_pdo_write(index, subindex, data)
            self._rpdo_table = None
        if index == cp.OBJ_PRODUCER_HEARTBEAT:
            self._set_producer(struct.unpack_from("<H", data)[0])
        elif index == cp.OBJ_CONSUMER_HEARTBEAT and subindex:
            self._set_consumer(subindex, struct.unpack_from("<L", data)[0])
        elif self.valve and index == cp.OBJ_CONTROLWORD:
            previous = self._controlword
            self._controlword = struct.unpack_from("<H", data)[0]
            self._apply_controlword(previous)

    def _check_pdo_write(self, index: int, subindex: int, data: bytes) -> None:
        """CiA 301's rules for PDO parameters, as a strict device enforces them: a mapping
        is changed only while its PDO is invalid (COB-ID bit 31) and its count is 0; the
        count only to objects that exist, are mappable and fit 64 bits; a valid PDO's
        COB-ID is not changed (invalidate it first)."""
        mapping = cp.is_pdo_mapping(index)
        comm_index = index - 0x200 if mapping else index
        if not mapping:
            if subindex == 1:
                old = self._read_u(index, 1)
                new = int.from_bytes(data[:4], "little")
                if not (old | new) & cp.PDO_INVALID and new != old:
                    raise SdoAbortedError(0x06090030)  # value range of parameter exceeded
            return
        if not self._read_u(comm_index, 1) & cp.PDO_INVALID:
            raise SdoAbortedError(0x06010000)  # unsupported access: the PDO is valid
        if subindex:
            if self._read_u(index, 0):
                raise SdoAbortedError(0x06010000)  # the mapping count is not 0
            return
        od = self._node.object_dictionary
        bits = 0
        for sub in range(1, data[0] + 1):
            entry = self._read_u(index, sub)
            target, target_sub, length = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
            try:
                obj = od[target]
                var = obj if isinstance(obj, canopen.objectdictionary.ODVariable) \
                    else obj[target_sub]
            except KeyError:
                raise SdoAbortedError(0x06020000) from None  # object does not exist
            if not var.pdo_mappable or len(var) != length:
                raise SdoAbortedError(0x06040041)  # object cannot be mapped to the PDO
            bits += length
        if bits > 64:
            raise SdoAbortedError(0x06040042)  # PDO length exceeded

    # --- frames out -------------------------------------------------------------------------
    def _send_emcy(self, code: int, manufacturer: bytes = b"") -> None:
        self.stats.emcy_sent.append(code)
        msg = cp.emcy_frame(self.node_id, code, self._error_register, manufacturer)
        self._send(msg.arbitration_id, msg.data)

    def _send(self, cob_id: int, data: bytes) -> None:
        try:
            self._node.network.send_message(cob_id, data)
        except can.CanError:
            self.stats.send_errors += 1
            return
        self.stats.frames_sent += 1


class DeviceSet:
    """Simulated devices sharing one bus, driven like the sim node: each received frame to
    every device (each takes what is addressed to it), and their polls, at the owner's
    time. :meth:`run` is a thread body for tests and for a sim-node process."""

    def __init__(self, bus: can.BusABC, devices: Iterable[CanopenDevice],
                 clock: Callable[[], float] = time.monotonic):
        self.bus = bus
        self.devices = {d.node_id: d for d in devices}
        self._clock = clock

    def __getitem__(self, node_id: int) -> CanopenDevice:
        return self.devices[node_id]

    def handle(self, msg: can.Message, now_s: float) -> None:
        for device in self.devices.values():
            device.handle(msg, now_s)

    def poll(self, now_s: float) -> None:
        for device in self.devices.values():
            device.poll(now_s)

    def service(self, timeout_s: float) -> int:
        """Handle the frames that arrive within ``timeout_s`` (0: only those queued), polling
        the devices between them; the number of frames handled."""
        deadline_s = self._clock() + timeout_s
        handled = 0
        while True:
            now_s = self._clock()
            self.poll(now_s)
            msg = self.bus.recv(max(0.0, min(deadline_s - now_s, 0.001)))
            if msg is not None:
                self.handle(msg, self._clock())
                handled += 1
            elif self._clock() >= deadline_s:
                return handled

    def run(self, stop: threading.Event, poll_s: float = 0.02) -> None:
        while not stop.is_set():
            self.service(poll_s)
