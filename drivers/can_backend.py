"""The hardware interface over any python-can bus (socketcan, udp_multicast, in-process, ...).

One cycle (docs/architecture.md): send SYNC, collect the sensor frames until they have all
arrived or the receive window closes, hand the measurements to the loop; then send the valve
set-points. Every frame is checked: unknown ID, wrong DLC, a value outside its DBC range, a
repeated counter (a stale sensor) or a counter that jumped (frames lost) are counted and
rejected, never used. A signal whose frame is missing or rejected is NaN and invalid for
that cycle: nothing is carried over from an earlier one.

Bus integrity (docs/safety.md, threat model). The backend receives the IDs it transmits
(SYNC, the valve set-points) too. On a bus that echoes what it sends (udp_multicast always;
socketcan, opened with ``receive_own_messages``) each frame sent waits, per ID, in a short
FIFO for its echo; a frame on one of those IDs that is not the next echo expected (or a
later one: an echo may be lost) was sent by someone else, and is counted in
``stats.foreign_frames`` (the monitor latches ``foreign_transmitter``). On a bus that does not
echo (the in-process bus, python-can's virtual one) every frame on those IDs is foreign.
socketcan's ``Message.is_rx`` cannot tell ours apart: python-can derives it from
MSG_DONTROUTE, which the kernel sets for every frame sent on this host, a local user's too.
Heartbeats are checked for their DLC and NMT state: operational (5) once active,
operational or pre-operational (127) before; any other is ``stats.heartbeats_invalid``.
"""

from __future__ import annotations

import array
import contextlib
import errno
import math
import socket
import time
from collections import deque
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import numpy as np

from ehs_rt import hal, log
from ehs_rt.config.schema import Config, ConfigError, HardwareConfig
from ehs_rt.drivers import frame_kernel as fk
from ehs_rt.drivers.canopen_protocol import (
    CONTROLWORD_ACTIVE,
    CONTROLWORD_DISABLED,
    CONTROLWORD_HOLD,
    EMCY_BASE,
    HEARTBEAT_BASE,
    NMT_STATE_NAMES,
    HeartbeatProducer,
    decode_emcy,
)
from ehs_rt.drivers.codec import (
    CAN_ERR_BUSOFF,
    CONTROLWORD_FRAMES,
    FRAME_SLOTS,
    SENSOR_FRAMES,
    SETPOINT_FRAME,
    STATUS_FRAME,
    VALVE_FRAMES,
    FrameMap,
    FrameMapError,
    frame_map,
)
from ehs_rt.drivers.inprocess import InProcessBus

LOCKSTEP_TIMEOUT_S = 1.0  # lockstep waits this long for a peer in another process
# Frames sent per ID whose echo may be outstanding: a late echo must still match. On
# socketcan an echo comes only once the frame is on the wire (txqueuelen 10 by default), and
# it waits in the socket's receive queue behind everything else until a read takes it: a
# loop that has fallen behind (a loaded machine, the frame bound of a read) can owe a few
# hundred. At a depth of 8 such a backlog pushed our own frames out of the FIFO, and their
# late echoes counted as a foreign transmitter (seen over vcan0 in a slow VM: 883 "foreign"
# frames on 0x202). 256 is a full turn of the 8-bit counters, so every payload in it is
# distinct; an echo lost on the way ages out.
ECHO_DEPTH = 256
NMT_OPERATIONAL = 0x05
NMT_PRE_OPERATIONAL = 0x7F


def sensor_table(codecs: list) -> np.ndarray:
    """The frame kernel's table of the sensor frames (SENSOR_FRAMES order), each signal
    mapped to its Measurements slot."""
    slots = [{codec.index[sig]: slot for sig, slot in FRAME_SLOTS[codec.name]
              if sig in codec.index} for codec in codecs]
    return fk.frame_table(codecs, slots)


def open_bus(interface: str, channel: str, frames: list[tuple[int, bool]], *,
             bitrate_bit_s: float | None = None) -> can.BusABC:
    """Open a python-can bus that receives exactly ``frames`` ((ID, extended) pairs; kernel
    filters on socketcan, where its own frames on them come back too: the echoes CanBackend
    matches); on failure, a HardwareError that says what to do (with the configured
    ``bitrate_bit_s`` in the command that brings an interface up)."""
    filters = [{"can_id": i, "can_mask": 0x1FFFFFFF if ext else 0x7FF, "extended": ext}
               for i, ext in frames]
    if interface == INPROCESS:
        return make_bus(interface, channel)  # the backend checks every frame itself
    try:
        if interface == "socketcan":
            # Our own frames back, so that a foreign one on our IDs can be told from them.
            return can.Bus(interface="socketcan", channel=channel, can_filters=filters,
                           receive_own_messages=True)
        return can.Bus(interface=interface, channel=channel, receive_own_messages=False)
    except OSError as exc:
        raise hal.HardwareError(open_advice(interface, channel, exc,
                                            bitrate_bit_s=bitrate_bit_s)) from exc
    except (can.CanError, ImportError, ValueError) as exc:
        raise hal.HardwareError(f"cannot open CAN bus {interface}:{channel}: {exc}") from exc


INPROCESS = "inprocess"  # drivers/inprocess.py: the simulation's lean in-process bus


def make_bus(interface: str, channel: str, max_queue: int | None = None) -> can.BusABC:
    """A bus that receives everything on ``channel`` (a recorder, a simulated plant). An
    in-process bus holds at most ``max_queue`` frames (None: unbounded); a socket's receive
    buffer is bounded by the kernel."""
    if interface == INPROCESS:
        return InProcessBus(channel=channel, receive_own_messages=False, max_queue=max_queue)
    return can.Bus(interface=interface, channel=channel, receive_own_messages=False)


def receives_own(bus: can.BusABC) -> bool:
    """Whether ``bus`` hands back the frames sent on it (the echoes CanBackend expects)."""
    if isinstance(bus, InProcessBus):
        return bus.receive_own_messages
    module = type(bus).__module__
    if module.startswith("can.interfaces.udp_multicast"):
        return True  # multicast loopback: python-can cannot turn it off
    if module.startswith("can.interfaces.socketcan"):
        from can.interfaces.socketcan import constants  # Linux only: imported where used
        return bool(bus.socket.getsockopt(constants.SOL_CAN_RAW,
                                          constants.CAN_RAW_RECV_OWN_MSGS))
    return bool(getattr(bus, "receive_own_messages", False))  # python-can's virtual bus


# python-can interfaces without a CAN controller: any process on udp_multicast's group can
# send an error frame, and it says nothing about a bus state.
CONTROLLERLESS_INTERFACES = ("udp_multicast",)


def has_can_controller(bus: can.BusABC) -> bool:
    """Whether the error frames on ``bus`` come from a CAN controller (hardware, or the
    simulated plant's on an in-process or virtual bus)."""
    module = type(bus).__module__
    return not any(module.startswith(f"can.interfaces.{name}")
                   for name in CONTROLLERLESS_INTERFACES)


def open_advice(interface: str, channel: str, exc: OSError, *,
                bitrate_bit_s: float | None = None,
                without_can: str = "run without CAN hardware: --backend virtual") -> str:
    """What to do about a bus that did not open: ``bitrate_bit_s`` is the configured one
    (hardware.yaml), ``without_can`` the command's own way to go on without a CAN bus."""
    what = f"cannot open {interface} channel {channel!r}: {exc.strerror or exc}"
    if exc.errno == errno.EAFNOSUPPORT:
        return (f"{what}. This kernel has no SocketCAN support (AF_CAN). Load it with "
                f"'modprobe can-raw' (and 'modprobe vcan' for a virtual interface), or "
                f"{without_can}.")
    if exc.errno in (errno.ENODEV, errno.ENXIO):
        bitrate = (f"{bitrate_bit_s:.0f}" if bitrate_bit_s is not None
                   else "BITRATE (hardware.yaml's bitrate_bit_s)")
        return (f"{what}. No such interface. For a virtual one: 'ip link add dev {channel} "
                f"type vcan && ip link set up {channel}'; for a real one: 'ip link set "
                f"{channel} type can bitrate {bitrate} && ip link set up {channel}' "
                "(or tools/setup-can.sh).")
    if exc.errno == errno.ENETDOWN:
        return f"{what}. The interface is down: 'ip link set up {channel}'."
    if exc.errno in (errno.EPERM, errno.EACCES):
        # A CAN_RAW socket needs no capability (net/can/af_can.c): a refusal comes from a
        # sandbox or a security module, not from a missing CAP_NET_RAW.
        return (f"{what}. Not permitted, although a CAN_RAW socket needs no capability: "
                "something denies it, e.g. a sandbox (systemd RestrictAddressFamilies= "
                "without AF_CAN, a SystemCallFilter=, a container's seccomp profile) or a "
                "security module (SELinux, AppArmor).")
    return what


# python-can interfaces that reach beyond this machine through the network stack: their
# frames follow the default route unless the network namespace has nothing but lo.
NETWORK_INTERFACES = ("udp_multicast",)


def network_interfaces() -> list[str]:
    """The network interfaces of this process's network namespace, by name."""
    try:
        return sorted(name for _, name in socket.if_nameindex())
    except OSError:
        return []


def network_problem(config: Config, interface: str) -> str:
    """Why ``interface`` may not run here, or '': a network bus runs only in a namespace
    whose one interface is lo (tools/lo-netns), unless hardware.yaml allows it."""
    if interface not in NETWORK_INTERFACES or config.hardware.allow_network:
        return ""
    names = network_interfaces()
    if names == ["lo"]:
        return ""
    file = Path(config.directory) / "hardware.yaml"
    return (f"{file}: allow_network: the {interface} backend in a network namespace with "
            f"interfaces {', '.join(names) or 'unknown'}, not only lo: its frames would follow "
            "the default route off this machine; run it inside a loopback-only namespace "
            "(tools/lo-netns), or set allow_network: true (--set hardware.allow_network=true) "
            "to send them onto this network")


Receive = Callable[[float, float], "can.Message | None"]


def receiver(bus: can.BusABC, clock: Callable[[], float] = time.monotonic) -> Receive:
    """``receive(wait_s, deadline_s)``: one frame from ``bus`` (its filters applied), waiting
    at most ``wait_s`` (0: only a frame already queued) and never past ``deadline_s`` on
    ``clock`` (monotonic); None if none came.

    python-can's ``BusABC.recv`` measures its timeout on the wall clock (``time.time()``): a
    step back of the wall clock while it waits makes it wait that much longer (a 3 s step
    blocked a read for 3 s), and any frame its filters drop restarts the wait with the
    wall-clock remainder. The interface's ``_recv_internal`` waits on a relative timeout
    (select, a poll): it is called with what is left on ``clock``. An interface that
    overrides only ``recv`` (python-can's older ones) keeps its own.
    """
    if type(bus)._recv_internal is can.BusABC._recv_internal:
        return lambda wait_s, deadline_s: bus.recv(wait_s)
    internal, matches = bus._recv_internal, bus._matches_filters

    def receive(wait_s: float, deadline_s: float) -> can.Message | None:
        # The caller has just read the clock for wait_s: the clock is read again only when
        # a frame was filtered out or the wait ended early.
        while True:
            msg, filtered = internal(timeout=wait_s)
            if msg is not None:
                if filtered or matches(msg):
                    return msg
            elif wait_s <= 0.0:
                return None
            left = deadline_s - clock()
            if left < 0.0:
                return None
            wait_s = min(wait_s, left)

    return receive


def wants_setpoint_frame(config: Config) -> bool:
    """Whether the run takes its set-point from a PLC's frame (runtime.yaml setpoint.source
    can): then the backend receives it as one more sensor frame."""
    return config.runtime.setpoint.source == "can"


class CanBackend(hal.HardwareInterface):
    """:class:`ehs_rt.hal.HardwareInterface` over a python-can bus and the DBC frame map.

    ``peer`` is called after each SYNC and after the valve frames: the in-process simulated
    plant in lockstep mode services its bus there, so a lockstep run is deterministic and
    needs no threads. ``before_sync``, if given, is called before each SYNC goes out: the
    plant sends there what comes between two SYNCs (a frame delayed past the window).
    ``bus`` may be given ready-made (tests, a recorder chain); otherwise
    it is opened on configure() from ``interface`` and ``channel``.

    With a CANopen profile (``hardware.canopen``) and a bus of its own, configure() first
    brings the profile's nodes up (:func:`ehs_rt.drivers.canopen_bringup.bring_up`, on a
    socket of its own without filters, closed after; docs/canopen.md): NMT, SDO checks and
    writes, NMT start, each valve's controlword to ACTIVE. The controller's heartbeat then
    goes out from every read() when due (one preallocated frame); deactivate() or
    shutdown() puts the valves back to DISABLED and the nodes to PRE-OPERATIONAL.
    """

    def __init__(self, hardware: HardwareConfig, frame_map: FrameMap, period_s: float,
                 interface: str | None = None, channel: str | None = None,
                 bus: can.BusABC | None = None, peer: Callable[[], object] | None = None,
                 lockstep: bool = False, clock: Callable[[], float] = time.monotonic,
                 before_sync: Callable[[], object] | None = None, setpoint_frame: bool = False):
        super().__init__()
        self.hardware = hardware
        self.frame_map = frame_map
        self.period_s = period_s
        self.interface = interface or hardware.backend
        self.channel = channel or hardware.channel
        self.bus = bus
        self._own_bus = bus is None
        self.peer = peer
        self.before_sync = before_sync
        self.lockstep = lockstep
        self.clock = clock
        # socketcan: timeout None means do not wait; a full queue must not stall the loop.
        self._send_timeout = None if self.interface == "socketcan" else 0.0
        # Time the peer (an in-process simulated plant) spent answering inside read() and
        # write(), cumulative (wall clock, and this thread's CPU time): the loop keeps it
        # apart from its own work. Stays 0 without a peer.
        self.peer_time_s = 0.0
        self.peer_cpu_s = 0.0
        self.window_s = hardware.receive_window * period_s
        self._safe = np.full(2, hardware.safe_command_v)
        self._faults: list[dict] = []
        # The sensor frames, decoded and checked by one numba call per cycle
        # (drivers/frame_kernel.py): the receive loop only copies each frame into the batch.
        # A sensor sends one frame per SYNC, so its counter is the SYNC count plus a constant
        # offset (learnt from its first frame, again after a jump): a frame one behind is a
        # late one, from the SYNC before, and is never taken for this cycle's.
        # With a set-point from a PLC, its frame is one more sensor (the last).
        sensors = [frame_map[name] for name in SENSOR_FRAMES
                   + ((SETPOINT_FRAME,) if setpoint_frame else ())]
        self._sensor_table = sensor_table(sensors)
        self._sensor_state = fk.new_state(len(sensors))
        self._sensor_of = {codec.frame_id: j for j, codec in enumerate(sensors)}
        self._sensor_ext = tuple(codec.is_extended for codec in sensors)
        self._sensor_dlc = tuple(codec.dlc for codec in sensors)
        self._all_sensors = (1 << len(sensors)) - 1
        self._batch = bytearray(fk.BATCH_FRAMES * fk.FRAME_BYTES)
        self._batch_view = np.frombuffer(self._batch, dtype=np.uint8).reshape(
            fk.BATCH_FRAMES, fk.FRAME_BYTES)
        self._batch_times = array.array("d", bytes(8 * fk.BATCH_FRAMES))
        self._batch_times_view = np.frombuffer(self._batch_times, dtype=np.float64)
        self._batch_n = 0
        self._first_call = True  # the cycle's first accept_frames call clears the arrays
        self._taken = 0  # accept_frames' last result
        self._rejects = np.zeros(len(fk.REJECT_CAUSES), dtype=np.int64)
        self._rejects_seen = [0] * len(fk.REJECT_CAUSES)
        present = list(frame_map.heartbeats)
        self._heartbeat_ids = {frame_map[n].frame_id: j for j, n in enumerate(present)}
        # A CANopen profile's nodes send EMCY (0x080 + node ID) when they detect an error of
        # their own: the device's name by COB-ID, each one a fault (SafetyMonitor).
        canopen = hardware.canopen
        self._emcy_ids = ({EMCY_BASE + node.node_id: name for name, node in canopen.nodes.items()}
                          if canopen is not None else {})
        # The bring-up of the profile's nodes (a given bus is a test's or a recorder chain's:
        # whoever gave it brings the nodes up), and the controller's own heartbeat.
        self.canopen_profile = canopen is not None
        controller = canopen.controller if canopen is not None else None
        self.canopen_nodes = canopen is not None and controller is not None and bus is None
        self.canopen_report = None  # canopen_bringup.BringUpReport, once brought up
        self._canopen_specs: list = []
        self._canopen_down = True  # nothing to shut down before a bring-up
        self.controller_node_id = controller.node_id if controller is not None else 0
        self.controller_heartbeat = (HeartbeatProducer(controller.node_id,
                                                       controller.heartbeat_period_ms / 1e3)
                                     if controller is not None else None)
        self._hb_origin_s = 0.0  # lockstep: the heartbeat's time at cycle 0
        self.heartbeat_names = tuple(present)
        self.heartbeat_cycle = [-1] * len(present)
        self._heartbeat_codecs = tuple(frame_map[n] for n in present)
        self._heartbeat_values = tuple([0.0] * len(c.signals) for c in self._heartbeat_codecs)
        self._sync = frame_map["SYNC"]
        self._sync_msg = can.Message(
            arbitration_id=self._sync.frame_id, is_extended_id=self._sync.is_extended,
            data=bytearray(self._sync.dlc))
        # The frame map decides: a SYNC with data carries the counter (0..255, or CiA 301's
        # 1..N of object 0x1019), with DLC 0 nothing. Its payloads are encoded once.
        self._sync_payloads = None
        if frame_map.sync_counts:
            values = [0.0] * len(self._sync.signals)
            self._sync_payloads = []
            for count in frame_map.sync_counts:
                values[self._sync.index["Counter"]] = count
                payload = bytearray(self._sync.dlc)
                self._sync.encode(values, payload)
                self._sync_payloads.append(bytes(payload))
        valves = [frame_map[name] for name in VALVE_FRAMES]
        self._valve_table = fk.frame_table(valves)
        self._valve_values = np.zeros((len(valves), self._valve_table.shape[1] - 1))
        self._valve_msgs = [can.Message(arbitration_id=c.frame_id, is_extended_id=c.is_extended,
                                        data=bytearray(c.dlc)) for c in valves]
        # The kernel writes the payloads into the messages' own bytes.
        self._valve_views = [np.frombuffer(msg.data, dtype=np.uint8) for msg in self._valve_msgs]
        self._valve_counter = 0
        # The controller's status frame (STATUS_FRAME: runtime state, fault cause, cycle),
        # one preallocated message encoded by the frame kernel at the end of every cycle.
        status = frame_map.by_name.get(STATUS_FRAME)
        self._status_msg = None
        if status is not None:
            self._status_table = fk.frame_table([status])
            self._status_values = np.zeros(len(status.signals))
            # State, FaultCode (or a DBC's Fault), Cycle (optional: -1, encoded as 0).
            cycle_slot = status.index.get("Cycle", -1)
            self._status_slots = (status.index["State"], status.index.get(
                "FaultCode", status.index.get("Fault")), cycle_slot)
            self._status_cycles = (1 << status.signals[cycle_slot].length_bits
                                   if cycle_slot >= 0 else 1)
            self._status_msg = can.Message(arbitration_id=status.frame_id,
                                           is_extended_id=status.is_extended,
                                           data=bytearray(status.dlc))
            self._status_view = np.frombuffer(self._status_msg.data, dtype=np.uint8)
        # Each CiA 408 valve's controlword RPDO (CONTROLWORD_FRAMES), encoded once: DISABLED
        # (the fail-safe spool) on entering the safe state; HOLD, ACTIVE when the loop is
        # activated again after it (docs/canopen.md, "The safe state").
        self._failsafe_msgs: list[can.Message] = []
        self._enable_msgs: list[can.Message] = []
        self._failsafe_sent = False
        controlwords = [frame_map.by_name.get(name) for name in CONTROLWORD_FRAMES]
        if all(controlwords):
            def controlword(codec: object, value: int) -> can.Message:
                values = [0.0] * len(codec.signals)
                values[codec.index["Controlword"]] = value
                data = bytearray(codec.dlc)
                codec.encode(values, data)
                return can.Message(arbitration_id=codec.frame_id,
                                   is_extended_id=codec.is_extended, data=data)
            self._failsafe_msgs = [controlword(c, CONTROLWORD_DISABLED) for c in controlwords]
            self._enable_msgs = [controlword(c, value) for c in controlwords
                                 for value in (CONTROLWORD_HOLD, CONTROLWORD_ACTIVE)]
        # Per ID we transmit: its ID length, and the payloads sent whose echo has not come.
        self._tx_ext = {c.frame_id: c.is_extended for c in (self._sync, *valves)}
        self._echo_queues = {i: deque(maxlen=ECHO_DEPTH) for i in self._tx_ext}
        self._echoes = False  # the bus hands back what we send (set on configure)
        self._controller = True  # error frames report a CAN controller's state (configure)
        self.sent_saturated = 0
        self._syncs = 0  # SYNCs sent
        # What a healthy bus brings per cycle: one frame per sensor, the echoes of our own
        # SYNC and valve frames (udp_multicast delivers them; counted everywhere, so the
        # allowance errs high), the heartbeats at their DBC period.
        self.expected_frames_per_cycle = (
            len(sensors) + len(self._tx_ext) + (self._status_msg is not None)
            + sum(period_s / c.cycle_time_s if c.cycle_time_s else 1.0
                  for c in (frame_map[n] for n in present)))
        # The most frames one read() takes; a safety monitor sets it from its allowance
        # (ControlCycle); until then four times what is expected (the default margin's).
        self.max_frames_per_read = math.ceil(4 * self.expected_frames_per_cycle)
        self._frames_left = 0  # of this read's bound
        self._recv: Receive | None = None
        self._warm_up()

    @classmethod
    def from_config(cls, config: Config, name: str, channel: str, *, lockstep: bool = False,
                    inject: tuple[str, ...] = ()) -> CanBackend:
        """Over python-can interface ``name`` (hardware, or a plant in another process)."""
        problems = cls.config_problems(config, name, inject)
        if problems:
            raise ConfigError(problems)
        return cls(config.hardware, frame_map(config), config.period_s,
                   interface=name, channel=channel, lockstep=lockstep,
                   setpoint_frame=wants_setpoint_frame(config))

    @classmethod
    def config_problems(cls, config: Config, name: str,
                        inject: tuple[str, ...] = ()) -> list[str]:
        """The frame map's problems (FrameMapError: layout, counters, DLC), a network bus
        outside a loopback-only namespace, and the base class's (injections)."""
        problems = super().config_problems(config, name, inject)
        try:
            frames = frame_map(config)
        except FrameMapError as exc:
            problems.append(str(exc))
        else:
            if wants_setpoint_frame(config) and SETPOINT_FRAME not in frames.by_name:
                problems.append(f"{Path(config.directory) / 'runtime.yaml'}: setpoint.source: "
                                f"can needs the message {SETPOINT_FRAME} in the frame map "
                                f"({frames.path}; docs/commissioning.md)")
        network = network_problem(config, name)
        if network:
            problems.append(network)
        return problems

    def _warm_up(self) -> None:
        """Load (or compile) the frame kernels now, not in the first cycle."""
        self._process()
        outs = [np.zeros(len(view), dtype=np.uint8) for view in self._valve_views]
        fk.encode_valves(self._valve_table, self._valve_values.copy(), np.zeros(2), 0, outs[0],
                         outs[1])
        if self._status_msg is not None:
            fk.encode(self._status_table, 0, self._status_values.copy(),
                      np.zeros(len(self._status_view), dtype=np.uint8))

    # --- lifecycle hooks ------------------------------------------------------------------
    @contextlib.contextmanager
    def peer_served(self) -> Iterator[None]:
        """While a bring-up or shutdown waits for the nodes' answers (a backend with an
        in-process plant serves it meanwhile)."""
        yield

    def _canopen_bus(self) -> can.BusABC:
        """A socket of the bring-up's own on the channel: every ID, no filters."""
        try:
            return make_bus(self.interface, self.channel)
        except OSError as exc:
            raise hal.HardwareError(open_advice(self.interface, self.channel, exc)) from exc
        except (can.CanError, ImportError, ValueError) as exc:
            raise hal.HardwareError(f"cannot open CAN bus {self.interface}:{self.channel}: "
                                    f"{exc}") from exc

    def _bring_up(self) -> None:
        # Imported here: the canopen package takes 0.2 s to import, and only a CANopen
        # profile's run needs it.
        from ehs_rt.drivers.canopen_bringup import bring_up, node_specs
        self._canopen_specs = node_specs(self.hardware.canopen, self.hardware.safe_command_v)
        timeouts = self.hardware.canopen.bring_up
        bus = self._canopen_bus()
        try:
            with self.peer_served():
                self._canopen_down = False  # a failed bring-up shut its nodes down itself
                self.canopen_report = bring_up(
                    bus, self._canopen_specs, controller_node_id=self.controller_node_id,
                    heartbeat=self.controller_heartbeat, clock=self.clock,
                    reset_faults=self.hardware.reset_faults,
                    boot_timeout_s=timeouts.boot_timeout_s,
                    sdo_timeout_s=timeouts.sdo_timeout_s, dsm_timeout_s=timeouts.dsm_timeout_s)
        except hal.HardwareError:
            self._canopen_down = True
            raise
        finally:
            bus.shutdown()
        self._hb_origin_s = self.clock()

    def _shut_down_nodes(self) -> None:
        """Valves DISABLED, nodes PRE-OPERATIONAL (once, best effort: a problem is logged)."""
        if self._canopen_down or not self.canopen_nodes:
            return
        self._canopen_down = True
        from ehs_rt.drivers.canopen_bringup import shut_down  # as in _bring_up
        if self.controller_heartbeat is not None:
            self.controller_heartbeat.state = NMT_PRE_OPERATIONAL
        try:
            bus = self._canopen_bus()
        except hal.HardwareError as exc:
            log.get().warning("canopen_shutdown_failed", error=str(exc))
            return
        try:
            with self.peer_served():
                problems = shut_down(bus, self._canopen_specs,
                                     controller_node_id=self.controller_node_id,
                                     sdo_timeout_s=self.hardware.canopen.bring_up.sdo_timeout_s,
                                     heartbeat=self.controller_heartbeat, clock=self.clock)
        finally:
            bus.shutdown()
        for problem in problems:
            log.get().warning("canopen_shutdown_problem", problem=problem)

    def on_activate(self) -> None:
        if self.controller_heartbeat is not None:
            self.controller_heartbeat.state = NMT_OPERATIONAL
        if self._failsafe_sent:
            # Activated again after a safe state (a reset): the valves were put DISABLED,
            # and ACTIVE applies the safe set-point they hold now, then the loop's.
            for msg in self._enable_msgs:
                self._send_untracked(msg)
            self._failsafe_sent = False

    def on_safe_state(self) -> None:
        """Each valve's controlword to DISABLED (the fail-safe spool), one preallocated RPDO
        each, sent without waiting for anything (no SDO round trip in the cycle)."""
        if self._failsafe_msgs and self.bus is not None:
            for msg in self._failsafe_msgs:
                self._send_untracked(msg)
            self._failsafe_sent = True

    def send_status(self, state: int, fault_code: int, cycle: int) -> None:
        """The status frame, when the frame map has one (the canopen profile's)."""
        msg = self._status_msg
        if msg is None or self.bus is None:
            return
        values = self._status_values
        i_state, i_fault, i_cycle = self._status_slots
        values[i_state] = state
        values[i_fault] = fault_code
        if i_cycle >= 0:
            values[i_cycle] = cycle % self._status_cycles
        fk.encode(self._status_table, 0, values, self._status_view)
        self._send_untracked(msg)

    def on_deactivate(self) -> None:
        self._shut_down_nodes()

    def on_configure(self) -> None:
        if self.canopen_nodes:
            # Before the loop's socket opens: nothing of the bring-up waits in its queue.
            self._bring_up()
        if self.bus is None:
            frames = [(i, self._sensor_ext[j]) for i, j in self._sensor_of.items()]
            frames += [(i, self.frame_map.by_id[i].is_extended) for i in self._heartbeat_ids]
            frames += list(self._tx_ext.items())  # ours, to see a foreign sender on them
            frames += [(i, False) for i in self._emcy_ids]
            self.bus = open_bus(self.interface, self.channel, frames,
                                bitrate_bit_s=self.hardware.bitrate_bit_s)
        self._recv = None  # bound to the bus on the first read
        self._echoes = receives_own(self.bus)
        self._controller = has_can_controller(self.bus)

    def on_shutdown(self) -> None:
        self._shut_down_nodes()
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
        if self._sync_payloads is not None:
            self._sync_msg.data[:] = self._sync_payloads[cycle % len(self._sync_payloads)]
        self._first_call = True
        self._batch_n = 0
        if self._recv is None:
            self._recv = receiver(self.bus, self.clock)
        # However many frames arrive, one read takes at most this many: a flood costs a
        # bounded time per cycle, and shows as one (the babbling-bus check).
        self._frames_left = self.max_frames_per_read
        clock = self.clock
        if self.before_sync is not None:
            # Queued now, a frame the plant sends between two SYNCs is drained as late.
            self._call_peer(self.before_sync)
        self._drain_late(clock() + self.window_s)
        heartbeat = self.controller_heartbeat
        if heartbeat is not None:
            # Lockstep: in simulated time, as the simulated devices' consumers count it.
            msg = heartbeat.due(self._hb_origin_s + cycle * self.period_s if self.lockstep
                                else clock())
            if msg is not None:
                self._send_untracked(msg)
        m.sync_time_s = clock()
        self._syncs += 1
        self._send(self._sync_msg)
        no_wait = self.peer is not None
        if no_wait:
            self._call_peer()
        pending = self._all_sensors  # sensors without a frame taken
        candidates = 0  # pending sensors with a frame in the batch
        # Locals: the loop runs with cold caches every cycle, each lookup a cost.
        sensor_of, sensor_ext, put, recv = (self._sensor_of, self._sensor_ext, self._put,
                                            self._recv)
        deadline = m.sync_time_s + (LOCKSTEP_TIMEOUT_S if self.lockstep else self.window_s)
        received = 0
        failed = False  # a receive error in this read
        left = self._frames_left
        while pending and left:
            if no_wait:
                # An in-process peer answered inside our call: its frames are queued, and
                # came in time however long taking them takes (the bound of frames holds).
                wait = 0.0
            else:
                # The clock on every frame: frames that keep arriving never hold it open.
                wait = deadline - clock()
                if wait < 0.0:
                    break
            try:
                msg = recv(wait, deadline)
            except (can.CanError, OSError) as exc:
                # One datagram python-can cannot unpack (udp_multicast), one failed read:
                # counted with the bus errors, and the read goes on, so the sensor frames
                # behind it are still taken this cycle. A second in one read (a socket
                # that keeps failing) ends it.
                self.stats.receive_errors += 1
                self._fault("receive_error", detail=str(exc))
                if failed:
                    break
                failed = True
                left -= 1
                continue
            if msg is None:
                break
            left -= 1
            j = sensor_of.get(msg.arbitration_id)
            if j is None or msg.is_error_frame or msg.is_extended_id != sensor_ext[j]:
                self._accept(msg)
                continue
            received += 1
            put(j, msg, 0)
            candidates |= 1 << j
            # Decoded once every sensor still pending has a frame in the batch: if one was
            # rejected (stale, late, ...) the loop waits on for it, as long as the window.
            if candidates & pending == pending:
                pending &= ~self._process()
                candidates = 0
        self.stats.received += received
        self.stats.bus_frames += self._frames_left - left
        self._frames_left = left
        if self._batch_n or self._first_call:
            pending &= ~self._process()
        if pending:
            self.stats.missing += bin(pending).count("1")
        m.control_ok = bool(self._taken & fk.CONTROL_OK)
        return m

    def _put(self, j: int, msg: can.Message, flags: int) -> None:
        """Sensor frame j into the batch (a full batch is decoded first)."""
        if self._batch_n == fk.BATCH_FRAMES:
            self._process()
        n = self._batch_n
        data = msg.data
        dlc = len(data)
        at = n * fk.FRAME_BYTES
        batch = self._batch
        batch[at] = j | flags
        if dlc == msg.dlc == self._sensor_dlc[j]:
            batch[at + 1] = 1
            batch[at + 8:at + 8 + dlc] = data
        else:
            batch[at + 1] = 0
        self._batch_times[n] = self.clock()  # the backend's clock, as sync_time_s
        self._batch_n = n + 1

    def _process(self) -> int:
        """Decode and check the batch into the measurements; the sensors with a frame taken
        this cycle (bit j: sensor j)."""
        m = self.measurements
        result = fk.accept_frames(self._sensor_table, self._sensor_state, self._rejects,
                                  self._batch_view, self._batch_times_view, self._batch_n,
                                  self._first_call, self._syncs,
                                  self.state is hal.LifecycleState.ACTIVE, m.float_rows,
                                  m.int_rows, m.valid)
        self._batch_n = 0
        self._first_call = False
        self._taken = result
        if result & fk.REJECTED:
            for i, cause in enumerate(fk.REJECT_CAUSES):
                count = int(self._rejects[i])
                if count != self._rejects_seen[i]:
                    self.stats.reject(cause, count - self._rejects_seen[i])
                    self._rejects_seen[i] = count
        return result & self._all_sensors

    def _drain_late(self, deadline_s: float) -> None:
        """Frames still queued from an earlier cycle answered after its window closed: they
        are late, counted as such, and never taken for this cycle's measurements. They
        count against the read's bound of frames, and take at most a window's time."""
        recv, stats, clock = self._recv, self.stats, self.clock
        failed = False
        while self._frames_left and clock() <= deadline_s:
            try:
                msg = recv(0.0, deadline_s)
            except (can.CanError, OSError) as exc:
                stats.receive_errors += 1
                self._fault("receive_error", detail=str(exc))
                if failed:
                    return
                failed = True  # as in read(): the drain goes on after one
                self._frames_left -= 1
                continue
            if msg is None:
                return
            self._frames_left -= 1
            stats.bus_frames += 1
            j = self._sensor_of.get(msg.arbitration_id)
            if j is None or msg.is_error_frame or msg.is_extended_id != self._sensor_ext[j]:
                self._accept(msg)  # heartbeats, error frames: as usual
                continue
            stats.received += 1
            self._put(j, msg, fk.DRAINED)  # its counter only: a repeat of it is stale

    def _accept(self, msg: can.Message) -> None:
        """Any frame but a sensor frame of the right ID and ID length: error frames, our own
        echoed frames, heartbeats, unknown IDs."""
        if msg.is_error_frame:
            self.stats.error_frames += 1
            if not self._controller:
                # Sent by a process, not a controller: counted with the bus errors (a flood
                # of them is the fault bus_errors), never a bus-off whatever its class bits.
                self._fault("error_frame", error_class=hex(msg.arbitration_id),
                            detail=f"sent by a process: {self.interface} has no CAN "
                                   "controller, so it is no bus state")
                return
            if msg.arbitration_id & CAN_ERR_BUSOFF:
                self.stats.bus_off += 1
                cause = "bus_off"
            else:
                cause = "error_frame"
            self._fault(cause, error_class=hex(msg.arbitration_id))
            return
        echoes = self._echo_queues.get(msg.arbitration_id)
        if echoes is not None and msg.is_extended_id == self._tx_ext[msg.arbitration_id]:
            if not self._own_echo(echoes, msg):
                self._foreign(msg)
            return
        self.stats.received += 1
        device = self._emcy_ids.get(msg.arbitration_id)
        if device is not None and not msg.is_extended_id:
            self._emcy(device, msg)
            return
        known = self.frame_map.by_id.get(msg.arbitration_id)
        if known is None or known.is_extended != msg.is_extended_id:
            self.stats.reject("unknown_id")
            return
        node = self._heartbeat_ids.get(msg.arbitration_id)
        # A remote frame on a heartbeat ID is a node-guarding request, not a heartbeat.
        if node is not None and not msg.is_remote_frame:
            self._heartbeat(node, msg)

    def _emcy(self, device: str, msg: can.Message) -> None:
        """An EMCY of one of the profile's nodes: counted, and the last one kept for the
        fault it is (an 8-byte frame; anything else on the ID is rejected)."""
        decoded = decode_emcy(msg)
        if decoded is None:
            self.stats.reject("emcy_invalid")
            return
        node, code, meaning = decoded
        self.stats.emcy += 1
        self.stats.last_emcy = {"device": device, "node_id": node,
                                "error_code": f"0x{code:04X}", "meaning": meaning,
                                "error_register": f"0x{msg.data[2]:02X}"}

    @staticmethod
    def _own_echo(echoes: deque, msg: can.Message) -> bool:
        """Whether msg is the echo of a frame we sent on its ID (taken off ``echoes``, with
        any sent before it whose echo was lost). The next one expected first: one compare."""
        if not echoes or msg.is_remote_frame:
            return False
        data = msg.data
        if echoes[0] == data:
            echoes.popleft()
            return True
        for i in range(1, len(echoes)):
            if echoes[i] == data:
                for _ in range(i + 1):
                    echoes.popleft()
                return True
        return False

    def _foreign(self, msg: can.Message) -> None:
        """A frame on an ID we transmit that we did not send: another transmitter."""
        self.stats.foreign_frames += 1
        self.stats.last_foreign_id = msg.arbitration_id
        self._fault("foreign_transmitter", frame=hex(msg.arbitration_id),
                    data=bytes(msg.data).hex(), remote=msg.is_remote_frame)

    def _heartbeat(self, node: int, msg: can.Message) -> None:
        """A heartbeat counts as alive only with its DLC and an NMT state allowed now."""
        codec = self._heartbeat_codecs[node]
        active = self.state is hal.LifecycleState.ACTIVE
        state = None
        if msg.dlc == codec.dlc and len(msg.data) == codec.dlc:
            values = self._heartbeat_values[node]
            if not codec.decode(msg.data, values):  # a state outside the DBC range: none
                state = int(values[codec.index["State"]])
        if state == NMT_OPERATIONAL or (state == NMT_PRE_OPERATIONAL and not active):
            self.heartbeat_cycle[node] = self.measurements.cycle
            return
        if self.canopen_profile and active and state in NMT_STATE_NAMES:
            # A CANopen node that left OPERATIONAL (sends no PDO, a valve acts on none).
            self.heartbeat_cycle[node] = self.measurements.cycle
            self.stats.nodes_not_operational += 1
            name = self.heartbeat_names[node]
            self.stats.last_node_not_operational = {
                "device": self.frame_map.node_of.get(name, name),
                "node_id": msg.arbitration_id - HEARTBEAT_BASE,
                "state": NMT_STATE_NAMES[state], "expected": "OPERATIONAL (0x05)"}
            return
        self.stats.heartbeats_invalid += 1
        self.stats.last_invalid_heartbeat = {
            "device": self.heartbeat_names[node], "state": state,
            "data": bytes(msg.data).hex(), "dlc": msg.dlc, "expected_dlc": codec.dlc,
            "expected": ("operational (5)" if active
                         else "operational (5) or pre-operational (127)")}

    def send_commands(self, commands: hal.Commands) -> None:
        self._valve_counter = (self._valve_counter + 1) & 0xFF
        views = self._valve_views
        self.sent_saturated += fk.encode_valves(self._valve_table, self._valve_values,
                                                commands.valve_v, self._valve_counter,
                                                views[0], views[1])
        for msg in self._valve_msgs:
            self._send(msg)
        if self.peer is not None:
            self._call_peer()

    def _call_peer(self, hook: Callable[[], object] | None = None) -> None:
        # The in-process simulated plant works inside our calls: timed apart, so that the
        # controller's own work can be told from the simulated hardware's.
        t0 = time.perf_counter()
        c0 = time.thread_time()
        (hook or self.peer)()
        self.peer_time_s += time.perf_counter() - t0
        self.peer_cpu_s += time.thread_time() - c0

    def _send(self, msg: can.Message) -> None:
        if self.bus is None:
            return
        try:
            self.bus.send(msg, timeout=self._send_timeout)
            self.stats.sent += 1
            if self._echoes:  # the payload as sent: msg.data is rewritten next cycle
                self._echo_queues[msg.arbitration_id].append(bytes(msg.data))
        except (can.CanError, OSError) as exc:
            self.stats.send_errors += 1
            self._fault("send_error", frame=hex(msg.arbitration_id), detail=str(exc))

    def _send_untracked(self, msg: can.Message) -> None:
        """A frame whose echo nobody matches (the controller's heartbeat, its status frame,
        the valves' controlwords: not on our filters; sent rarely or, the status, not
        needed to tell a foreign sender from us)."""
        try:
            self.bus.send(msg, timeout=self._send_timeout)
            self.stats.sent += 1
        except (can.CanError, OSError) as exc:
            self.stats.send_errors += 1
            self._fault("send_error", frame=hex(msg.arbitration_id), detail=str(exc))

    def _fault(self, cause: str, **values: object) -> None:
        if len(self._faults) < 1000:  # a flooding bus must not grow memory without bound
            self._faults.append({"time_s": self.clock(), "cause": cause, **values})
