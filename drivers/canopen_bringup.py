"""The controller's CANopen bring-up and shutdown of its nodes, over SDO and NMT.

:func:`bring_up` takes a python-can bus and the nodes (:class:`NodeSpec`) and does, in
order, each step logged and each failure a :class:`ehs_rt.hal.HardwareError` that names the
node, the object and what was expected (docs/canopen.md):

1. NMT reset communication of every node, and its boot-up message (0x700 + id, 0x00)
   within ``boot_timeout_s``;
2. SDO upload of 0x1000 (device type) and 0x1018 (identity) checked against the spec;
3. SDO download of the spec's device settings (profile.yaml ``sdo_writes``, each by its
   type), then its writes (PDO communication and mapping parameters, and any SYNC-related
   object), in the order given, each encoded by the node's EDS; then the
   heartbeat producer time 0x1017 and the consumer entry for the controller 0x1016;
4. NMT start of every node and, where it produces a heartbeat, its first one in
   OPERATIONAL;
5. only then, for each CiA 408 valve: its safe set-point to 0x6300, and the controlword
   0x6040 stepped through DISABLED, HOLD and ACTIVE, each confirmed on the statusword 0x6041
   within ``dsm_timeout_s``. A valve never leaves its fail-safe spool before every node
   is up and operational.

:func:`shut_down` puts every valve's controlword to DISABLED (the fail-safe spool), switches
its consumer of the controller's heartbeat off, and puts every node to PRE-OPERATIONAL; a
bring-up that fails does the same before it raises, so a valve made ACTIVE before a later
node failed does not stay ACTIVE. Both use ``canopen`` (SDO client, NMT master, the EDS parser)
with a notifier thread on the bus while they run, and only then: none of it is in the
200 Hz path.
"""

from __future__ import annotations

import contextlib
import struct
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import can
import canopen
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from ehs_rt import hal, log
from ehs_rt.config.schema import CanopenProfile, PdoConfig
from ehs_rt.drivers import canopen_protocol as cp

BOOT_TIMEOUT_S = 2.0
DSM_TIMEOUT_S = 1.0
SDO_TIMEOUT_S = 0.3
STATUS_POLL_S = 0.005  # statusword read again this often while waiting for a state
# The notifier thread's receive timeout: stopping it waits for one (canopen's own, 1 s,
# would hold the caller, and the controller's heartbeat, that long at each session's end).
NOTIFIER_TIMEOUT_S = 0.01
_DSM_STEPS = ((cp.CONTROLWORD_DISABLED, cp.DSM_DISABLED), (cp.CONTROLWORD_HOLD, cp.DSM_HOLD),
              (cp.CONTROLWORD_ACTIVE, cp.DSM_ACTIVE))


@dataclass(frozen=True)
class NodeSpec:
    """One node as the controller expects it and configures it.

    ``device_type`` and the identity fields (None: not checked) are compared with 0x1000 and
    0x1018; ``settings`` are the profile's SDO writes of device settings (0x6042, ...),
    written first, each encoded by its given type; ``writes`` are (index, subindex, value)
    downloads in the order given (PDO communication and mapping parameters: disable the
    PDO, clear its mapping count, map, set the count, enable); ``heartbeat_producer_ms``
    goes to 0x1017 and, when ``heartbeat_consumer_ms`` > 0, 0x1016 sub
    ``consumer_subindex`` watches the controller's heartbeat. A ``valve`` (CiA 408) gets
    ``safe_setpoint`` (raw, in the valve's set-point unit) at 0x6300 sub 1 before it is
    made ACTIVE."""

    node_id: int
    eds_path: str
    device_type: int
    name: str = ""
    vendor_id: int | None = None
    product_code: int | None = None
    revision: int | None = None
    serial: int | None = None
    writes: tuple[tuple[int, int, int], ...] = ()
    # Device settings before the PDOs (profile.yaml sdo_writes): (index, subindex, value,
    # struct format of its type, name for the log).
    settings: tuple[tuple[int, int, int, str, str], ...] = ()
    heartbeat_producer_ms: int = 0
    heartbeat_consumer_ms: int = 0
    consumer_subindex: int = 1
    valve: bool = False
    safe_setpoint: int = 0

    @property
    def label(self) -> str:
        """``node 3 (valve1)``: how a message names it."""
        return f"node {self.node_id} ({self.name})" if self.name else f"node {self.node_id}"

    def identity(self) -> dict[str, int | None]:
        return {"vendor_id": self.vendor_id, "product_code": self.product_code,
                "revision": self.revision, "serial": self.serial}


@dataclass
class BringUpReport:
    """What a bring-up did, for the log and the caller (the recording)."""

    duration_s: float = 0.0
    steps: list[dict] = field(default_factory=list)  # every logged step, in order
    identity: dict[int, dict[str, int]] = field(default_factory=dict)  # node -> 0x1018
    device_type: dict[int, int] = field(default_factory=dict)
    statusword: dict[int, int] = field(default_factory=dict)  # valves: the last one read


OBJ_SYNC_COB_ID = 0x1005
OBJ_SYNC_OVERFLOW = 0x1019


def pdo_writes(frame: PdoConfig) -> tuple[tuple[int, int, int], ...]:
    """One PDO's communication and mapping parameters as CiA 301 orders their writes:
    disable it (COB-ID bit 31), clear the mapping count, map the objects, set the count,
    the transmission type, enable it."""
    comm, mapping = frame.communication_index, frame.mapping_index
    writes = [(comm, 1, cp.PDO_INVALID | frame.cob_id), (mapping, 0, 0)]
    writes += [(mapping, k, e.index << 16 | e.subindex << 8 | e.length_bits)
               for k, e in enumerate(frame.entries, 1)]
    writes += [(mapping, 0, len(frame.entries)), (comm, 2, frame.transmission_type),
               (comm, 1, frame.cob_id)]
    return tuple(writes)


def node_specs(profile: CanopenProfile, safe_command_v: float) -> list[NodeSpec]:
    """The bring-up of a profile's nodes (config/NAME/profile.yaml, its EDS files): each
    node checked for the device type and identity its EDS gives, its PDOs written as the
    profile maps them, the SYNC objects its EDS has (0x1005, 0x1019) set to the profile's
    SYNC, the heartbeat producer time, and for a CiA 408 valve the consumer of the
    controller's heartbeat and ``safe_command_v`` as its safe set-point (in the raw unit
    of its RPDO's Command signal)."""
    controller = profile.controller
    ods: dict[str, canopen.ObjectDictionary] = {}
    specs = []
    for name, node in profile.nodes.items():
        od = ods.get(node.eds_path)
        if od is None:
            od = ods[node.eds_path] = canopen.import_od(node.eds_path, node.node_id)
        writes: list[tuple[int, int, int]] = []
        sync = profile.sync
        if sync is not None and OBJ_SYNC_COB_ID in od:
            writes.append((OBJ_SYNC_COB_ID, 0, sync.cob_id))
        if sync is not None and OBJ_SYNC_OVERFLOW in od:
            writes.append((OBJ_SYNC_OVERFLOW, 0, sync.counter_overflow))
        frames = [f for f in profile.frames.values() if f.node == name]
        for frame in frames:
            writes += pdo_writes(frame)
        valve = cp.profile_of(node.device_type) == 408
        safe_raw = 0
        for frame in frames:
            command = frame.signals.get("Command")
            if frame.receive and command is not None:
                safe_raw = round((safe_command_v - command.offset) / command.scale)
        specs.append(NodeSpec(
            node.node_id, node.eds_path, node.device_type, name=name,
            vendor_id=node.vendor_id, product_code=node.product_code,
            settings=tuple((w.index, w.subindex, w.value, w.fmt, w.name)
                           for w in node.sdo_writes),
            writes=tuple(writes), heartbeat_producer_ms=profile.heartbeat_period_ms,
            heartbeat_consumer_ms=(controller.valve_consumer_ms
                                   if valve and controller is not None else 0),
            valve=valve, safe_setpoint=safe_raw))
    return specs


def start_notifier(network: canopen.Network) -> None:
    """Feed ``network`` from its bus in a notifier thread (what ``Network.connect`` does
    with a given bus, but with a short receive timeout)."""
    network.notifier = can.Notifier(network.bus, network.listeners, NOTIFIER_TIMEOUT_S)


def stop_notifier(network: canopen.Network) -> None:
    if network.notifier is not None:
        network.notifier.stop(network.NOTIFIER_SHUTDOWN_TIMEOUT)
        network.notifier = None


@contextlib.contextmanager
def _sdo_errors(transfer: str) -> Iterator[None]:
    """An SDO transfer's failure as a HardwareError; ``transfer`` names the node, the
    object and the value."""
    try:
        yield
    except SdoAbortedError as exc:
        raise hal.HardwareError(f"{transfer} aborted: {exc}") from exc
    except SdoCommunicationError as exc:
        raise hal.HardwareError(f"{transfer}: {exc}") from exc


def _obj(index: int, subindex: int) -> str:
    return f"0x{index:04X}:{subindex:02X}"


class _Session:
    """canopen's network on the caller's bus while a bring-up or shutdown runs: a notifier
    thread feeds it, boot-ups and heartbeats are watched."""

    def __init__(self, bus: can.BusABC, nodes: Sequence[NodeSpec], controller_node_id: int,
                 sdo_timeout_s: float, clock: Callable[[], float],
                 heartbeat: cp.HeartbeatProducer | None = None):
        self.clock = clock
        self.bus = bus
        self.heartbeat_producer = heartbeat
        self.network = canopen.Network(bus)
        self.logger = log.get()
        self.report = BringUpReport()
        self.controller_node_id = controller_node_id
        self._lock = threading.Lock()
        self._booted: dict[int, threading.Event] = {}
        self.heartbeat: dict[int, int] = {}  # node -> the last NMT state its heartbeat gave
        self._heartbeat_event = threading.Condition(self._lock)
        self.remote: dict[int, canopen.RemoteNode] = {}
        # Parsed when a write needs its types, once per file: the objects of the bring-up's
        # own steps have CiA-defined types, so a shutdown parses nothing.
        self._eds: dict[str, canopen.ObjectDictionary] = {}
        for spec in nodes:
            self._booted[spec.node_id] = threading.Event()
            self.network.subscribe(cp.HEARTBEAT_BASE + spec.node_id, self._on_heartbeat)
            node = canopen.RemoteNode(spec.node_id, canopen.ObjectDictionary())
            node.sdo.RESPONSE_TIMEOUT = sdo_timeout_s
            self.network.add_node(node)
            self.remote[spec.node_id] = node

    def __enter__(self) -> _Session:
        start_notifier(self.network)
        return self

    def __exit__(self, *exc: object) -> None:
        stop_notifier(self.network)

    def _on_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) != 1:
            return
        node = can_id - cp.HEARTBEAT_BASE
        with self._lock:
            self.heartbeat[node] = data[0] & 0x7F
            if data[0] == cp.NMT_BOOTUP:
                self._booted[node].set()
            self._heartbeat_event.notify_all()

    def beat(self) -> None:
        """The controller's heartbeat, when one is due (called between transfers)."""
        if self.heartbeat_producer is not None:
            msg = self.heartbeat_producer.due(self.clock())
            if msg is not None:
                try:
                    self.bus.send(msg)
                except can.CanError as exc:
                    raise hal.HardwareError(f"cannot send the controller's heartbeat: "
                                            f"{exc}") from exc

    def step(self, event: str, spec: NodeSpec | None = None, **values: object) -> None:
        entry = {"step": event, **({"node": spec.node_id} if spec else {}), **values}
        self.report.steps.append(entry)
        self.logger.info("canopen_" + event, **{k: v for k, v in entry.items() if k != "step"})

    # --- NMT --------------------------------------------------------------------------------
    def nmt(self, spec: NodeSpec, command: int) -> None:
        try:
            self.remote[spec.node_id].nmt.send_command(command)
        except can.CanError as exc:
            raise hal.HardwareError(f"{spec.label}: cannot send the NMT command "
                                    f"0x{command:02X}: {exc}") from exc

    def wait_bootups(self, nodes: Sequence[NodeSpec], timeout_s: float) -> None:
        deadline_s = self.clock() + timeout_s
        for spec in nodes:
            if not self._booted[spec.node_id].wait(max(0.0, deadline_s - self.clock())):
                raise hal.HardwareError(
                    f"{spec.label}: no boot-up message (0x{cp.HEARTBEAT_BASE + spec.node_id:03X}"
                    f" with 0x00) within {timeout_s:g} s of NMT reset communication: is it "
                    "powered, on this bus, at this node ID and bit rate?")
            self.step("boot_up", spec)

    def forget_heartbeats(self) -> None:
        with self._lock:
            self.heartbeat.clear()

    def wait_state(self, spec: NodeSpec, state: int, timeout_s: float) -> None:
        """Until a heartbeat of ``spec`` gives ``state`` (heartbeats forgotten before the
        NMT command), beating meanwhile."""
        deadline_s = self.clock() + timeout_s
        while True:
            with self._lock:
                seen = self.heartbeat.get(spec.node_id)
                if seen == state:
                    return
                left_s = deadline_s - self.clock()
                if left_s > 0:
                    self._heartbeat_event.wait(min(left_s, self._beat_wait_s()))
            if left_s <= 0:
                seen_text = ("no heartbeat" if seen is None else
                             f"heartbeat state {cp.NMT_STATE_NAMES.get(seen, hex(seen))}")
                raise hal.HardwareError(
                    f"{spec.label}: {seen_text} within {timeout_s:g} s of NMT start, "
                    f"expected {cp.NMT_STATE_NAMES[state]} (0x{state:02X})")
            self.beat()

    def _beat_wait_s(self) -> float:
        producer = self.heartbeat_producer
        return producer.period_s / 2 if producer is not None else 0.1

    # --- SDO --------------------------------------------------------------------------------
    def upload(self, spec: NodeSpec, index: int, subindex: int, what: str) -> int:
        self.beat()
        with _sdo_errors(f"{spec.label}: SDO read of {_obj(index, subindex)} ({what})"):
            data = self.remote[spec.node_id].sdo.upload(index, subindex)
        return int.from_bytes(data[:4], "little")

    def _eds_entry(self, spec: NodeSpec, index: int, subindex: int
                   ) -> canopen.objectdictionary.ODVariable:
        od = self._eds.get(spec.eds_path)
        if od is None:
            try:
                od = canopen.import_od(spec.eds_path, spec.node_id)
            except (OSError, ValueError, KeyError) as exc:
                raise hal.HardwareError(f"{spec.label}: cannot read its EDS "
                                        f"{spec.eds_path}: {exc}") from exc
            self._eds[spec.eds_path] = od
        try:
            obj = od[index]
            return obj if isinstance(obj, canopen.objectdictionary.ODVariable) else \
                obj[subindex]
        except KeyError:
            raise hal.HardwareError(f"{spec.label}: object {_obj(index, subindex)} is not in "
                                    f"its EDS {spec.eds_path}") from None

    def download(self, spec: NodeSpec, index: int, subindex: int, value: int,
                 what: str = "", fmt: str = "") -> None:
        """Write ``value``, encoded by ``fmt`` (struct, for the objects CiA defines) or by
        the node's EDS."""
        entry = None if fmt else self._eds_entry(spec, index, subindex)
        name = what if entry is None else entry.name
        try:
            data = struct.pack(fmt, value) if entry is None else entry.encode_raw(value)
        except (ValueError, OverflowError, TypeError, struct.error) as exc:
            raise hal.HardwareError(f"{spec.label}: {value!r} does not fit object "
                                    f"{_obj(index, subindex)} ({name})") from exc
        label = what or name
        self.beat()
        with _sdo_errors(f"{spec.label}: SDO write of {_obj(index, subindex)} ({label}) "
                         f"= 0x{value:X}"):
            self.remote[spec.node_id].sdo.download(index, subindex, data)
        self.step("sdo_write", spec, object=_obj(index, subindex), name=label,
                  value=f"0x{value:X}")


def _check_device(s: _Session, spec: NodeSpec) -> None:
    device_type = s.upload(spec, cp.OBJ_DEVICE_TYPE, 0, "device type")
    s.report.device_type[spec.node_id] = device_type
    if device_type != spec.device_type:
        raise hal.HardwareError(
            f"{spec.label}: object 0x1000 (device type) is "
            f"{cp.describe_device_type(device_type)}, expected "
            f"{cp.describe_device_type(spec.device_type)}: another device at this node ID?")
    s.step("device_type", spec, value=cp.describe_device_type(device_type))
    identity = {}
    for sub, name in cp.IDENTITY_FIELDS:
        expected = spec.identity()[name]
        if expected is None and name in ("revision", "serial"):
            continue  # optional in 0x1018: read only what is checked
        value = s.upload(spec, cp.OBJ_IDENTITY, sub, name)
        identity[name] = value
        if expected is not None and value != expected:
            raise hal.HardwareError(f"{spec.label}: object {_obj(cp.OBJ_IDENTITY, sub)} "
                                    f"(identity {name}) is 0x{value:08X}, expected "
                                    f"0x{expected:08X}")
    s.report.identity[spec.node_id] = identity
    s.step("identity", spec, **{k: f"0x{v:08X}" for k, v in identity.items()})


def _configure(s: _Session, spec: NodeSpec) -> None:
    for index, subindex, value, fmt, name in spec.settings:
        s.download(spec, index, subindex, value, name, fmt)
    for index, subindex, value in spec.writes:
        s.download(spec, index, subindex, value)
    s.download(spec, cp.OBJ_PRODUCER_HEARTBEAT, 0, spec.heartbeat_producer_ms,
               "producer heartbeat time, ms", cp.FMT_U16)
    if spec.heartbeat_consumer_ms > 0:
        s.download(spec, cp.OBJ_CONSUMER_HEARTBEAT, spec.consumer_subindex,
                   cp.consumer_entry(s.controller_node_id, spec.heartbeat_consumer_ms),
                   f"consumer heartbeat of node {s.controller_node_id}, "
                   f"{spec.heartbeat_consumer_ms} ms", cp.FMT_U32)


def _read_statusword(s: _Session, spec: NodeSpec) -> int:
    status = s.upload(spec, cp.OBJ_STATUSWORD, 0, "statusword") & 0xFFFF
    s.report.statusword[spec.node_id] = status
    return status


def _drive_valve(s: _Session, spec: NodeSpec, timeout_s: float, reset_faults: bool) -> None:
    status = _read_statusword(s, spec)
    if not status & cp.STATUS_READY:
        if not reset_faults:
            raise hal.HardwareError(
                f"{spec.label}: the valve's statusword 0x6041 shows "
                f"{cp.describe_statusword(status)}: it latched a fault (read its EMCY or "
                "0x1003); clear the cause, then bring it up with fault reset")
        # A rising edge of R with D set: back to DISABLED, never further.
        s.download(spec, cp.OBJ_CONTROLWORD, 0, cp.CONTROLWORD_DISABLED, "controlword", cp.FMT_U16)
        s.download(spec, cp.OBJ_CONTROLWORD, 0, cp.CONTROLWORD_DISABLED | cp.CW_RESET_FAULT,
                   "controlword: fault reset", cp.FMT_U16)
    s.download(spec, cp.OBJ_SETPOINT, cp.SETPOINT_SUBINDEX, spec.safe_setpoint,
               "set-point: safe, before ACTIVE", cp.FMT_I16)
    for controlword, state in _DSM_STEPS:
        s.download(spec, cp.OBJ_CONTROLWORD, 0, controlword, "controlword", cp.FMT_U16)
        deadline_s = s.clock() + timeout_s
        while True:
            status = _read_statusword(s, spec)
            if cp.dsm_state(status) == state:
                break
            if s.clock() >= deadline_s:
                raise hal.HardwareError(
                    f"{spec.label}: statusword 0x6041 shows {cp.describe_statusword(status)} "
                    f"{timeout_s:g} s after controlword 0x6040 = 0x{controlword:04X}, expected "
                    f"{cp.DSM_STATE_NAMES[state]} (RMHD = {state:04b}); the valve's enable "
                    "input, its device mode 0x6042 or a fault may hold it")
            time.sleep(STATUS_POLL_S)
        s.step("valve_state", spec, state=cp.DSM_STATE_NAMES[state],
               statusword=f"0x{status:04X}")


def bring_up(bus: can.BusABC, nodes: Sequence[NodeSpec], *, controller_node_id: int,
             boot_timeout_s: float = BOOT_TIMEOUT_S, dsm_timeout_s: float = DSM_TIMEOUT_S,
             sdo_timeout_s: float = SDO_TIMEOUT_S, reset_faults: bool = False,
             heartbeat: cp.HeartbeatProducer | None = None,
             clock: Callable[[], float] = time.monotonic) -> BringUpReport:
    """Bring ``nodes`` up on ``bus`` (the module docstring's steps); the report, or a
    HardwareError naming the node, the object and what was expected. ``reset_faults``
    lets a valve that latched a fault (a lost heartbeat of an earlier run) be reset with
    the controlword's R bit; without it such a valve is an error. ``heartbeat``, the
    controller's producer, is serviced between transfers, so a valve's consumer is
    watching the controller before the valve goes ACTIVE; the caller keeps calling its
    ``due`` every cycle after."""
    _check_specs(nodes, controller_node_id)
    start_s = clock()
    # Frames queued before now (a boot-up at power-on) are not answers to this bring-up.
    while bus.recv(0) is not None:
        pass
    try:
        with _Session(bus, nodes, controller_node_id, sdo_timeout_s, clock, heartbeat) as s:
            _bring_up(s, nodes, boot_timeout_s, dsm_timeout_s, reset_faults)
            s.report.duration_s = clock() - start_s
            s.step("done", duration_s=round(s.report.duration_s, 4))
            return s.report
    except hal.HardwareError:
        # A valve made ACTIVE before another node failed goes back to its fail-safe spool.
        shut_down(bus, nodes, controller_node_id=controller_node_id,
                  sdo_timeout_s=sdo_timeout_s, heartbeat=heartbeat, clock=clock)
        raise


def _bring_up(s: _Session, nodes: Sequence[NodeSpec], boot_timeout_s: float,
              dsm_timeout_s: float, reset_faults: bool) -> None:
    for spec in nodes:
        s.nmt(spec, cp.NMT_RESET_COMMUNICATION)
    s.step("nmt_reset_communication", nodes=[n.node_id for n in nodes])
    s.wait_bootups(nodes, boot_timeout_s)
    for spec in nodes:
        _check_device(s, spec)
        _configure(s, spec)
    s.forget_heartbeats()  # from here on a heartbeat tells the state after the start
    for spec in nodes:
        s.nmt(spec, cp.NMT_START)
    s.step("nmt_start", nodes=[n.node_id for n in nodes])
    for spec in nodes:
        if spec.heartbeat_producer_ms > 0:
            s.wait_state(spec, cp.NMT_OPERATIONAL,
                         max(boot_timeout_s, 3 * spec.heartbeat_producer_ms / 1000.0))
            s.step("operational", spec)
    for spec in nodes:
        if spec.valve:
            _drive_valve(s, spec, dsm_timeout_s, reset_faults)


def shut_down(bus: can.BusABC, nodes: Sequence[NodeSpec], *, controller_node_id: int,
              sdo_timeout_s: float = SDO_TIMEOUT_S, heartbeat: cp.HeartbeatProducer | None = None,
              clock: Callable[[], float] = time.monotonic) -> list[str]:
    """Every valve's controlword to DISABLED (the fail-safe spool) and its consumer of the
    controller's heartbeat cleared (the controller stops producing it: a valve left
    DISABLED on purpose is no heartbeat error), then every node to PRE-OPERATIONAL. Best
    effort: a node that does not answer does not stop the others; the problems, one line
    each (empty: all done)."""
    problems = []
    with _Session(bus, nodes, controller_node_id, sdo_timeout_s, clock, heartbeat) as s:
        for spec in nodes:
            if spec.valve:
                try:
                    s.download(spec, cp.OBJ_CONTROLWORD, 0, cp.CONTROLWORD_DISABLED,
                               "controlword: fail-safe", cp.FMT_U16)
                    if spec.heartbeat_consumer_ms > 0:
                        s.download(spec, cp.OBJ_CONSUMER_HEARTBEAT, spec.consumer_subindex, 0,
                                   "consumer heartbeat: off", cp.FMT_U32)
                except hal.HardwareError as exc:
                    problems.append(str(exc))
        for spec in nodes:
            try:
                s.nmt(spec, cp.NMT_ENTER_PRE_OPERATIONAL)
            except hal.HardwareError as exc:
                problems.append(str(exc))
        s.step("shutdown", nodes=[n.node_id for n in nodes], problems=len(problems))
    return problems


def _check_specs(nodes: Sequence[NodeSpec], controller_node_id: int) -> None:
    if not cp.MIN_NODE_ID <= controller_node_id <= cp.MAX_NODE_ID:
        raise ValueError(f"the controller's node ID is 1..127, got {controller_node_id}")
    seen = set()
    for spec in nodes:
        if not cp.MIN_NODE_ID <= spec.node_id <= cp.MAX_NODE_ID:
            raise ValueError(f"{spec.label}: a node ID is 1..127")
        if spec.node_id in seen or spec.node_id == controller_node_id:
            raise ValueError(f"{spec.label}: node ID {spec.node_id} given twice (or the "
                             "controller's own)")
        seen.add(spec.node_id)
        if not Path(spec.eds_path).is_file():
            raise ValueError(f"{spec.label}: no EDS file {spec.eds_path}")

