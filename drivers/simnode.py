"""The simulated plant as CAN devices: two servo axes and a load cell on any python-can bus.

Node 1 and node 2 are servo axes (a valve amplifier with a position sensor and cap/rod
pressure transducers), node 3 is the load cell on the coupling. They answer exactly as the
frame map (``config/ehs.dbc``) says the hardware does, through the :mod:`drivers.codec`
codecs, so the controller cannot tell them from the real devices:

* **SYNC**: the sensors sample the plant and send AXIS1/2_POSITION, AXIS1/2_PRESSURE and
  LOADCELL_FORCE, each with its own 8-bit counter (one increment per frame, 255 -> 0),
  quantized exactly as the frame scaling allows, plus optional Gaussian noise.
* **AXISn_VALVE**: the amplifier takes the command only with the right DLC, values in their
  DBC range and the counter that follows the last accepted one (last + 1, 255 -> 0); in
  fail-safe (power-up, or after its timeout) any counter but a repeat of the last starts
  the sequence again. So a second writer on the ID is visible: a hijacker that sends c + 1
  right after the controller's c has the controller's c + 1 rejected; a frame that repeats
  the last accepted counter with another payload counts in ``stats.foreign_writer`` (two
  writers on one counter), every rejected counter in ``rejected_by_cause["counter"]``.
  (A lost valve frame costs the same: rejects until the timeout, then fail-safe and a new
  sequence, as an amplifier with a strict sequence check does.)
* **Heartbeat**: each node sends its NMT heartbeat (state 5, operational) at node time
  j * ``heartbeat_period_s`` (j = 0, 1, ...: the first on the first poll or SYNC), on the
  first event at or after it; after a stall the missed ones are skipped, not sent in a burst.
  Operational from the first one: the node behaves as a CANopen device set to start on its
  own (ehs-rt sends no NMT start command; the controller accepts pre-operational, 127, only
  before activation).
* **Valve communication timeout**: without a valid valve frame for ``valve_timeout_s`` the
  amplifier drives its valve to ``failsafe_command_v`` until a valid frame arrives again.
  Before its first valid frame an amplifier is in that fail-safe state too (not counted as
  an engagement), as a real one is after power-up.

Timing modes (``SimNodeConfig.timing``):

``lockstep``
    Simulated time is ``k * period_s`` at the k-th SYNC (k = 0, 1, ...). SYNC k > 0 first
    integrates [t_{k-1}, t_k] with the valve input held since SYNC k-1, then samples, so
    sample k is the state at t_k, as in :func:`ehs_rt.sim.kernel.run_closed_loop`. A closed
    loop over the bus therefore reproduces the offline simulation to the last bit of the
    state; only the frames' quantization separates what the controller sees. Latency is
    ignored; heartbeats follow simulated time.

    Valve timeout: a valve frame received after SYNC j (and before SYNC j+1) sets the input
    of period j, [t_j, t_{j+1}], and, held, of the periods after it. SYNC k integrates period
    k-1 and decides its input just before: if the last valid frame came after SYNC j and
    ``k - 1 - j >= N``, with ``N = max(1, ceil(valve_timeout_s / period_s))`` (the ratio
    rounded up after a 1e-9 tolerance, so 0.05 s / 0.005 s is 10, not 11), the axis goes
    fail-safe first. A command is thus applied for at most N periods (N * period_s >=
    valve_timeout_s, the realtime amplifier's hold time rounded up to whole periods): after
    the last valve frame, SYNCs j+1 .. j+N still integrate with it, and SYNC j+N+1 engages
    the fail-safe (``failsafe_active`` shows it from then on) and integrates
    [t_{j+N}, t_{j+N+1}] with ``failsafe_command_v``. Deciding at integration rather than
    on the SYNC that opens a period keeps the flag from flickering when N = 1: the frame of
    period k always comes after SYNC k.

``realtime``
    The plant integrates the elapsed time of ``clock`` (monotonic) up to every event (SYNC,
    valve frame, and each :meth:`SimNode.poll`), in RK4 steps no longer than
    ``period_s / substeps`` (``ehs_rt.plant.stability.substeps_for``). Sensor frames go out
    ``latency_s`` after the SYNC they sampled on, from a due-time queue serviced by
    :meth:`SimNode.poll` (nothing blocks).
    Valve timeout: an axis goes fail-safe once ``clock() - t_rx > valve_timeout_s``; the
    integration is split at ``t_rx + valve_timeout_s`` so the plant sees the switch at
    that instant, however late the next event comes. The receive time is taken from
    ``clock`` when the frame is handled (python-can's timestamps are wall-clock time).

Nothing is allocated per cycle beyond python-can's own work (the virtual bus deep-copies
every frame it delivers): the RK4 scratch, value lists, sample and noise vectors and the
outgoing ``can.Message`` objects with their bytearrays are created once and reused.
The node does not own its bus: the caller shuts it down.

The faults of ``sim.inject`` (``--inject KIND:TARGET@TIME[:ARGS]``) are applied by a
:class:`ehs_rt.drivers.faults.FaultInjector` the node owns and calls at its hook points
(SYNC, heartbeat, due delayed frames); without injections the node has none.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import can
import numpy as np

from ehs_rt import signals
from ehs_rt.config.inject import BRING_UP_KINDS, Injection, parse_injection
from ehs_rt.config.schema import CanopenProfile, PlantConfig, SimNodeConfig
from ehs_rt.drivers.canopen_protocol import DSM_STATE_NAMES
from ehs_rt.drivers.codec import (
    SENSOR_FRAMES,
    SENSOR_SLOTS,
    VALVE_FRAMES,
    FrameCodec,
    FrameMap,
    FrameMapError,
)
from ehs_rt.drivers.faults import FaultInjector, new_message
from ehs_rt.plant import model as pm
from ehs_rt.plant.params import initial_state, plant_vector
from ehs_rt.plant.stability import substeps_for

LOCKSTEP = "lockstep"
REALTIME = "realtime"
NMT_OPERATIONAL = 5
# Why an amplifier rejects a valve frame (not the controller's reasons to reject a sensor
# frame: those are frame_kernel.REJECT_CAUSES).
VALVE_REJECT_CAUSES = ("dlc", "range", "counter")
# Lockstep: the devices of a CANopen profile follow the clock once no SYNC came for this long
# (a bring-up); a lockstep loop's SYNCs come far faster, and a gap this long is a stall.
DEVICE_IDLE_S = 0.5
# Float slack when comparing times built from different products (k * T vs j * heartbeat).
_TIME_EPS_S = 1e-9

# Which signal of which sensor frame carries which sample slot: the frame map's table
# (codec.SENSOR_SLOTS) cut to the N_CONTROL slots ehs_rt.plant.model.sample_sensors fills.
# The sample vector has no velocity slots: a Velocity signal in a user's frame map encodes
# as 0, like any signal the node does not know.
_SENSOR_LAYOUT = tuple(
    (name, tuple((sig, slot) for sig, slot in SENSOR_SLOTS[name] if slot < signals.N_CONTROL))
    for name in SENSOR_FRAMES)
_SYNC_AXIS = -1  # receive-table marker: the frame is SYNC, not a valve axis
# SYNCs whose frames may wait for their latency at once; beyond that the oldest waiting
# batch is dropped (a stalled clock or a latency of many periods must not grow memory).
_MAX_PENDING = 64


@dataclass
class SimNodeStats:
    """Frame and fault counters of the sim node, cumulative since construction."""

    syncs: int = 0
    frames_received: int = 0  # every frame handed to handle(), ours or not
    frames_sent: int = 0  # sensor frames and heartbeats the bus accepted
    heartbeats_sent: int = 0
    send_errors: int = 0  # bus.send raised (queue full, bus-off, ...): the frame is lost
    receive_errors: int = 0  # bus.recv raised (the interface went down, ...)
    valve_accepted: list[int] = field(default_factory=lambda: [0, 0])
    # Per axis: valve frames with the last accepted counter but another payload (a second
    # writer on the ID), and rejected for their counter.
    foreign_writer: list[int] = field(default_factory=lambda: [0, 0])
    counter_rejected: list[int] = field(default_factory=lambda: [0, 0])
    rejected: int = 0
    rejected_by_cause: dict[str, int] = field(
        default_factory=lambda: dict.fromkeys(VALVE_REJECT_CAUSES, 0))
    ignored: int = 0  # frames of other IDs, remote frames
    error_frames: int = 0
    sensor_saturations: int = 0  # sensor frames with a value clipped to its DBC range
    latency_dropped: int = 0  # sensor frames dropped unsent: too many SYNCs awaiting latency
    failsafe_engagements: list[int] = field(default_factory=lambda: [0, 0])
    # Per axis, node time of the last fail-safe engagement and of the valve frame before it.
    failsafe_time_s: list[float] = field(default_factory=lambda: [math.nan, math.nan])
    failsafe_last_frame_s: list[float] = field(default_factory=lambda: [math.nan, math.nan])
    last_valve_frame_s: list[float] = field(default_factory=lambda: [math.nan, math.nan])
    injected: dict[str, int] = field(default_factory=dict)  # frames affected, by injection

    def reject(self, cause: str) -> None:
        self.rejected += 1
        self.rejected_by_cause[cause] += 1

    def as_dict(self) -> dict:
        return {"syncs": self.syncs, "frames_received": self.frames_received,
                "frames_sent": self.frames_sent, "heartbeats_sent": self.heartbeats_sent,
                "send_errors": self.send_errors, "receive_errors": self.receive_errors,
                "valve_accepted": list(self.valve_accepted),
                "foreign_writer": list(self.foreign_writer),
                "counter_rejected": list(self.counter_rejected),
                "rejected": self.rejected, "rejected_by_cause": dict(self.rejected_by_cause),
                "ignored": self.ignored, "error_frames": self.error_frames,
                "sensor_saturations": self.sensor_saturations,
                "latency_dropped": self.latency_dropped,
                "failsafe_engagements": list(self.failsafe_engagements),
                "failsafe_time_s": list(self.failsafe_time_s),
                "failsafe_last_frame_s": list(self.failsafe_last_frame_s),
                "last_valve_frame_s": list(self.last_valve_frame_s),
                "injected": dict(self.injected)}


class _Batch:
    """The sensor frames of one SYNC, waiting for their due time (realtime latency)."""

    __slots__ = ("due_s", "messages", "silent")

    def __init__(self, codecs: tuple[FrameCodec, ...]):
        self.due_s = 0.0
        self.messages = tuple(new_message(c) for c in codecs)
        self.silent = [False] * len(codecs)  # its node is not OPERATIONAL: not sent


class SimNode:
    """The simulated plant behind two servo axes and a load cell, on ``bus``.

    ``plant_vec`` overrides the parameter vector packed from ``plant`` (a perturbed plant);
    ``plant`` still gives the initial state and ``substeps`` (resolved for ``plant_vec`` with
    ``ehs_rt.plant.stability.substeps_for``: ConfigError if too few). ``clock`` is the
    monotonic time source of the realtime mode and of realtime heartbeats (inject a fake one
    in tests). ``send_timeout_s`` is passed to ``bus.send``: 0 never blocks (a full queue
    counts a send error instead).

    ``canopen`` (a CANopen profile's nodes) serves each node as a CANopen device
    (:class:`ehs_rt.drivers.canopen_device.CanopenDevice`, its EDS's object dictionary):
    NMT, SDO, boot-up, heartbeats and the CiA 408 state machine. The nodes then boot
    PRE-OPERATIONAL (valves DISABLED) as real ones do: a node sends its PDOs only once
    NMT OPERATIONAL, a valve applies set-points only while ACTIVE (else its fail-safe
    spool, ``failsafe_command_v``); the devices' heartbeats replace the node's own.
    Without it every node is operational from the start, as before.

    Frames are handled by one thread at a time (``poll``/``run``, or ``handle`` by hand);
    the accessors may be read from any thread and give consistent copies.
    """

    def __init__(self, bus: can.BusABC, frame_map: FrameMap, plant: PlantConfig,
                 sim: SimNodeConfig, period_s: float, clock: Callable[[], float] = time.monotonic,
                 plant_vec: np.ndarray | None = None, *, send_timeout_s: float = 0.0,
                 canopen: CanopenProfile | None = None):
        if not (period_s > 0 and math.isfinite(period_s)):
            raise ValueError(f"period_s must be a finite number > 0, got {period_s!r}")
        if sim.timing not in (LOCKSTEP, REALTIME):
            raise ValueError(f"sim.timing must be {LOCKSTEP} or {REALTIME}, got {sim.timing!r}")
        self.bus = bus
        self.frame_map = frame_map
        self.sim = sim
        self.period_s = float(period_s)
        self.lockstep = sim.timing == LOCKSTEP
        self.stats = SimNodeStats()
        self._clock = clock
        self._send_timeout_s = send_timeout_s
        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._thread_stop: threading.Event | None = None
        self.thread_error: BaseException | None = None
        self.last_bus_error = ""
        # Called as on_failsafe(axis, node_time_s, last_valve_frame_s) on each engagement.
        self.on_failsafe: Callable[[int, float, float], None] | None = None

        # --- plant ---------------------------------------------------------------------
        if plant_vec is None:
            self._p = plant_vector(plant)
        else:
            self._p = np.array(plant_vec, dtype=np.float64)
            if self._p.shape != (pm.N_PARAMS,):
                raise ValueError(f"plant_vec must have shape ({pm.N_PARAMS},), "
                                 f"got {self._p.shape}")
        self._x = initial_state(plant)
        # The same resolution as the offline loop: ConfigError if plant.yaml's count is too
        # few for this plant at this period (ehs_rt.plant.stability).
        self._substeps = substeps_for(plant, self.period_s, self._p)
        self._max_step_s = self.period_s / self._substeps
        self._work = pm.new_work()
        self._sample = np.zeros(signals.N_CONTROL)
        self._noise = np.zeros(signals.N_CONTROL)
        sigma = np.zeros(signals.N_CONTROL)
        sigma[[signals.POSITION1_M, signals.POSITION2_M]] = sim.position_noise_m
        sigma[list(signals.PRESSURES)] = sim.pressure_noise_pa
        sigma[signals.FORCE_N] = sim.force_noise_n
        self._sigma = sigma
        self._noisy = bool(np.any(sigma > 0))
        self._rng = np.random.default_rng(sim.seed)
        self._warm_up()

        # --- valves ----------------------------------------------------------------------
        self._u_v = np.full(2, float(sim.failsafe_command_v))  # the input the plant sees
        self._failsafe = [True, True]  # no command yet: the amplifier's power-up state
        self._last_counter = [-1, -1]
        self._last_payload = [bytearray(), bytearray()]  # of the last accepted valve frame
        self._rx_sync = [-1, -1]  # lockstep: index of the last SYNC before the valve frame
        self._rx_time_s = [math.nan, math.nan]  # lockstep: simulated time; realtime: clock
        self._timeout_periods = max(1, math.ceil(sim.valve_timeout_s / self.period_s
                                                 - _TIME_EPS_S))
        self._valve_codecs = tuple(frame_map[name] for name in VALVE_FRAMES)
        self._valve_cmd_idx = tuple(c.signal("Command") for c in self._valve_codecs)
        # -1: a set-point without a counter (a CiA 408 RPDO): any valid frame is taken.
        self._valve_cnt_idx = tuple(c.index.get("Counter", -1) for c in self._valve_codecs)
        self._valve_values = tuple([0.0] * len(c.signals) for c in self._valve_codecs)
        # A synchronous RPDO (CiA 301 transmission type 0..240) is actuated at the next SYNC,
        # not on reception: the set-point waits here until then (NaN: none waiting).
        self._sync_actuated = tuple(name in frame_map.synchronous for name in VALVE_FRAMES)
        self._pending_v = [math.nan, math.nan]

        # --- NMT seam: the devices behind each frame, and whether each is OPERATIONAL ------
        # A node that is not sends no PDO and applies no set-point. All start operational
        # here; an NMT / CiA 408 layer on top of the node switches them.
        self.operational: dict[str, bool] = dict.fromkeys(frame_map.node_of.values(), True)
        self._sensor_nodes = tuple(frame_map.node_of.get(name, "") for name in SENSOR_FRAMES)
        self._valve_nodes = tuple(frame_map.node_of.get(name, "") for name in VALVE_FRAMES)
        self.operational.update(dict.fromkeys(self._sensor_nodes + self._valve_nodes, True))
        # The CANopen devices, when the nodes are a profile's (their NMT and CiA 408 states
        # set ``operational`` and whether a valve applies its set-point).
        self.devices = None  # canopen_device.DeviceSet
        self._device_of: dict = {}  # node name -> canopen_device.CanopenDevice
        self._valve_applies = [True, True]
        # Lockstep: the clock at the last SYNC (as if one came DEVICE_IDLE_S before now), and
        # the clock time the devices saw pass while no SYNC came.
        self._last_sync_clock_s = self._clock() - DEVICE_IDLE_S
        self._device_base_s = 0.0
        if canopen is not None:
            # Imported here: the canopen package takes 0.2 s to import, and only a CANopen
            # profile's plant needs it (every other run and test simulates the ehs one).
            from ehs_rt.drivers.canopen_device import CanopenDevice, DeviceSet
            self._device_of = {name: CanopenDevice(bus, node.node_id, node.eds_path)
                               for name, node in canopen.nodes.items()}
            self.devices = DeviceSet(bus, self._device_of.values(), clock=self._device_now)
            self._refresh_devices()

        # --- receive table: frame ID -> (extended?, axis or _SYNC_AXIS) ------------------------
        sync = frame_map["SYNC"]
        self._rx_table: dict[int, tuple[bool, int]] = {sync.frame_id: (sync.is_extended,
                                                                       _SYNC_AXIS)}
        for axis, codec in enumerate(self._valve_codecs):
            self._rx_table[codec.frame_id] = (codec.is_extended, axis)

        # --- sensor frames -------------------------------------------------------------------
        codecs = []
        frames = []
        for name, slots in _SENSOR_LAYOUT:
            codec = frame_map[name]
            codecs.append(codec)
            # Signals the sim node does not know (a user's extra status bits) encode as 0.
            values = [0.0] * len(codec.signals)
            frames.append((codec, values,
                           tuple((codec.signal(sig), slot) for sig, slot in slots),
                           codec.index.get("Counter", -1)))  # -1: the PDO has none
        self._sensor_codecs = tuple(codecs)
        self._sensor_frames = tuple(frames)
        self._sensor_counters = [0] * len(frames)
        # One batch serves lockstep and zero latency; realtime latency takes batches from
        # the free list and returns them once sent, so steady state allocates nothing.
        self._immediate = _Batch(self._sensor_codecs)
        self._free: list[_Batch] = []
        self._pending: deque[_Batch] = deque()

        # --- heartbeats ----------------------------------------------------------------------
        heartbeats = []
        for name in frame_map.heartbeats:
            codec = frame_map.heartbeat(name)
            if codec is None:
                continue  # a frame map without this node's heartbeat: the node stays silent
            try:
                state_idx = codec.signal("State")
            except FrameMapError as exc:
                raise FrameMapError(f"{frame_map.path}: {exc}") from None
            msg = new_message(codec)
            values = [0.0] * len(codec.signals)
            values[state_idx] = NMT_OPERATIONAL
            codec.encode(values, msg.data)
            heartbeats.append(msg)
        # A profile's devices send their own heartbeats, with their NMT state.
        self._heartbeats = tuple(heartbeats) if self.devices is None else ()
        # The DBC's GenMsgCycleTime is the devices' heartbeat period; the sim config may
        # override it (tests, a faster simulation).
        dbc_periods = [frame_map.heartbeat(n).cycle_time_s for n in frame_map.heartbeats]
        period_s_hb = sim.heartbeat_period_s or (min(dbc_periods) if dbc_periods else None)
        self._hb_period_s = float(period_s_hb) if period_s_hb else float("inf")
        self._hb_next = 0  # index k of the next heartbeat, due at k * heartbeat_period_s

        # --- fault injection (ehs_rt.config.inject) -------------------------------------------
        # None without injections: each hook on the hot path is then one `is None` test.
        injections = tuple(parse_injection(spec) for spec in sim.inject)
        # A CANopen device's faults are the device's own (the bring-up's now, at power-on;
        # the others when their time comes, at a SYNC); the rest are the frames'.
        node_faults = sorted((i for i in injections if i.node_fault), key=lambda i: i.time_s)
        injections = tuple(i for i in injections if not i.node_fault)
        if node_faults and self.devices is None:
            raise ValueError(f"--inject {node_faults[0].spec}: a CANopen device's fault, and "
                             "this plant's nodes are no CANopen devices (--profile canopen)")
        for fault in [f for f in node_faults if f.kind in BRING_UP_KINDS]:
            self._inject_device(fault)
        self._node_faults = [f for f in node_faults if f.kind not in BRING_UP_KINDS]
        self._faults = (FaultInjector(injections, frame_map, self._sensor_frames,
                                      self._sensor_counters, self.stats, self._send,
                                      self._rng, clock, self.lockstep, self.period_s)
                        if injections else None)

        # --- time --------------------------------------------------------------------------
        self._sync_count = 0
        self._time_s = 0.0
        # Realtime: the clock reading that simulated time 0 corresponds to, and the one up
        # to which the plant has been integrated.
        self._t0_s = self._clock() if not self.lockstep else 0.0
        self._integrated_to_s = self._t0_s

    def _device_now(self) -> float:
        """The devices' time: the clock in realtime. In lockstep, simulated time while SYNCs
        come (the heartbeats and the consumer of the controller's follow them), and the
        clock while none has come for DEVICE_IDLE_S (a bring-up, before the first SYNC or
        between two controllers' runs, waits on the wall clock)."""
        if not self.lockstep:
            return self._clock()
        idle_s = self._clock() - self._last_sync_clock_s - DEVICE_IDLE_S
        return self._device_base_s + self._time_s + (idle_s if idle_s > 0.0 else 0.0)

    def _refresh_devices(self) -> None:
        """The devices' NMT and CiA 408 states into ``operational`` and the valves' inputs:
        a valve that stopped applying set-points goes to its fail-safe spool now."""
        operational = self.operational
        for name, device in self._device_of.items():
            operational[name] = device.operational
        for axis in (0, 1):
            device = self._device_of.get(self._valve_nodes[axis])
            applies = device is None or device.applies_setpoint
            if self._valve_applies[axis] and not applies:
                self._pending_v[axis] = math.nan
                if not self._failsafe[axis]:
                    self._engage_failsafe(axis)
            self._valve_applies[axis] = applies

    def _inject_device(self, fault: Injection) -> None:
        device = self._device_of.get(fault.target)
        if device is None:
            raise ValueError(f"--inject {fault.spec}: no node {fault.target!r} in the profile "
                             f"({', '.join(self._device_of)})")
        value = None if fault.value != fault.value else int(fault.value)
        if fault.kind == "sdo_abort":
            device.inject("sdo_abort", index=value, subindex=fault.subindex, value=fault.code)
        else:
            device.inject(fault.kind, value=value)
        self.stats.injected[fault.spec] = self.stats.injected.get(fault.spec, 0) + 1

    def _device_faults_due(self) -> None:
        """At a SYNC: the devices' timed faults (emcy, pre_operational) whose time came."""
        faults = self._node_faults
        while faults and faults[0].time_s <= self._time_s + _TIME_EPS_S:
            self._inject_device(faults.pop(0))
            self._refresh_devices()

    def _poll_devices(self) -> None:
        if self.devices is not None:
            self.devices.poll(self._device_now())
            self._refresh_devices()

    def _warm_up(self) -> None:
        # Load (or compile) the numba kernels now rather than on the first SYNC.
        x = self._x.copy()
        pm.rk4_advance(self._p, x, np.zeros(2), 0.0, self.period_s, 1, self._work)
        pm.sample_sensors(self._p, x, self._sample)
        self._work.fill(0.0)

    # --- accessors ------------------------------------------------------------------------
    @property
    def state(self) -> np.ndarray:
        """The plant state now: y1, v1, P1a, P2a, y2, v2, P1b, P2b (a copy)."""
        with self._lock:
            return self._x.copy()

    @property
    def valve_input_v(self) -> np.ndarray:
        """The valve inputs the plant integrates with now, V (a copy; before saturation)."""
        with self._lock:
            return self._u_v.copy()

    @property
    def time_s(self) -> float:
        """Simulated time: (k - 1) * period_s once k SYNCs have been handled (lockstep; 0
        before the first), the integrated clock time since construction (realtime)."""
        return self._time_s

    @property
    def canopen_devices(self) -> dict:
        """The CANopen devices by node name (empty unless a profile's nodes are served)."""
        return dict(self._device_of)

    def valve_devices(self) -> dict[str, dict]:
        """Each CiA 408 valve device by node name: its device state and why it went to its
        fail-safe spool each time (for the stats; empty without a profile's nodes)."""
        with self._lock:
            return {name: {"dsm_state": DSM_STATE_NAMES.get(d.dsm_state, hex(d.dsm_state)),
                           "failsafe_reasons": list(d.stats.failsafe_reasons),
                           "heartbeat_errors": d.stats.heartbeat_errors}
                    for name, d in self._device_of.items() if d.valve}

    @property
    def failsafe_active(self) -> tuple[bool, bool]:
        """Per axis: the valve is at failsafe_command_v (timeout, or no command yet)."""
        with self._lock:
            return (self._failsafe[0], self._failsafe[1])

    @property
    def timeout_periods(self) -> int:
        """Lockstep: the number of SYNCs without a valve frame that engages the fail-safe."""
        return self._timeout_periods

    @property
    def substeps(self) -> int:
        """RK4 steps per period (realtime: the longest step is period_s / substeps)."""
        return self._substeps

    @property
    def plant_vec(self) -> np.ndarray:
        """The plant parameter vector in use (do not modify)."""
        return self._p

    # --- events -----------------------------------------------------------------------------
    def handle(self, msg: can.Message) -> None:
        """Process one received frame (SYNC, a valve set-point, or anything else: ignored)."""
        with self._lock:
            self.stats.frames_received += 1
            if msg.is_error_frame:
                self.stats.error_frames += 1
                return
            entry = self._rx_table.get(msg.arbitration_id)
            if entry is None or msg.is_remote_frame or msg.is_extended_id != entry[0]:
                if self.devices is not None and not msg.is_extended_id:
                    # NMT, SDO, the controller's heartbeat: each device takes its own.
                    self.devices.handle(msg, self._device_now())
                    self._refresh_devices()
                    return
                self.stats.ignored += 1
                return
            if entry[1] == _SYNC_AXIS:
                self._on_sync()
            else:
                self._on_valve(entry[1], msg)

    def _on_sync(self) -> None:
        self.stats.syncs += 1
        if self.lockstep and self.devices is not None:
            now_s = self._clock()
            idle_s = now_s - self._last_sync_clock_s - DEVICE_IDLE_S
            if idle_s > 0.0:
                self._device_base_s += idle_s  # the devices' time stays monotonic
            self._last_sync_clock_s = now_s
        faults = self._faults
        if faults is not None and self.lockstep:
            faults.send_due(None)  # lockstep: a delayed frame comes with the next SYNC
        if self.lockstep:
            k = self._sync_count
            if k > 0:
                # Period k-1's input is decided now, when it is integrated, so a valve frame
                # arriving any time in the period counts (see the module docstring).
                for axis in (0, 1):
                    if (not self._failsafe[axis]
                            and k - 1 - self._rx_sync[axis] >= self._timeout_periods):
                        self._engage_failsafe(axis)
                # The same call, with the same t and dt, as the offline loop for period k-1.
                pm.rk4_advance(self._p, self._x, self._u_v, (k - 1) * self.period_s,
                               self.period_s, self._substeps, self._work)
            self._actuate_pending()
            self._time_s = k * self.period_s
            self._sync_count = k + 1
            if self._node_faults:
                self._device_faults_due()
            self._sample_and_send(None)
            self._service_heartbeats(self._time_s)
            self._poll_devices()
        else:
            now_s = self._clock()
            self._advance_realtime(now_s)
            if self._node_faults:
                self._device_faults_due()
            self._actuate_pending()
            if self._sync_count == 0 and faults is not None:
                faults.start(self._time_s)
            self._sync_count += 1
            latency_s = self.sim.latency_s
            self._sample_and_send(now_s + latency_s if latency_s > 0 else None)

    def _actuate_pending(self) -> None:
        """At a SYNC: the set-points of synchronous RPDOs received since the last one."""
        for axis in (0, 1):
            value = self._pending_v[axis]
            if value == value:
                self._u_v[axis] = value
                self._failsafe[axis] = False
                self._pending_v[axis] = math.nan

    def _on_valve(self, axis: int, msg: can.Message) -> None:
        if not (self.operational[self._valve_nodes[axis]] and self._valve_applies[axis]):
            # Not OPERATIONAL: a node processes no PDO; not ACTIVE: a CiA 408 valve holds
            # its fail-safe spool whatever the set-point.
            self.stats.ignored += 1
            return
        codec = self._valve_codecs[axis]
        if msg.dlc != codec.dlc or len(msg.data) != codec.dlc:
            self.stats.reject("dlc")
            return
        values = self._valve_values[axis]
        if codec.decode(msg.data, values):
            self.stats.reject("range")
            return
        counter_idx = self._valve_cnt_idx[axis]
        counter = int(values[counter_idx]) if counter_idx >= 0 else -2
        last = self._last_counter[axis]
        if counter_idx >= 0 and (counter == last or (not self._failsafe[axis]
                                                      and counter != (last + 1) & 0xFF)):
            self.stats.reject("counter")
            self.stats.counter_rejected[axis] += 1
            if counter == last and msg.data != self._last_payload[axis]:
                self.stats.foreign_writer[axis] += 1
            return
        if self.lockstep:
            self._rx_sync[axis] = self._sync_count - 1
            self._rx_time_s[axis] = self._time_s
        else:
            now_s = self._clock()
            # The old input holds up to now: integrate before switching.
            self._advance_realtime(now_s)
            self._rx_time_s[axis] = now_s
        self._last_counter[axis] = counter
        self._last_payload[axis][:] = msg.data
        command_v = values[self._valve_cmd_idx[axis]]
        if self._faults is not None:  # reverse:valveN, a valve wired the wrong way round
            command_v *= self._faults.valve_polarity(VALVE_FRAMES[axis], self._time_s)
        if self._sync_actuated[axis]:
            self._pending_v[axis] = command_v
        else:
            self._u_v[axis] = command_v
            self._failsafe[axis] = False
        self.stats.valve_accepted[axis] += 1
        self.stats.last_valve_frame_s[axis] = (self._rx_time_s[axis] if self.lockstep
                                               else self._rx_time_s[axis] - self._t0_s)

    def _engage_failsafe(self, axis: int, at_s: float | None = None) -> None:
        self._failsafe[axis] = True
        self._u_v[axis] = self.sim.failsafe_command_v
        self.stats.failsafe_engagements[axis] += 1
        self.stats.failsafe_time_s[axis] = self._time_s if at_s is None else at_s
        last = self._rx_time_s[axis]
        self.stats.failsafe_last_frame_s[axis] = (last if self.lockstep or math.isnan(last)
                                                  else last - self._t0_s)
        if self.on_failsafe is not None:
            self.on_failsafe(axis, self.stats.failsafe_time_s[axis],
                             self.stats.failsafe_last_frame_s[axis])

    def _advance_realtime(self, now_s: float) -> None:
        while True:
            # Split the interval at the earliest valve timeout inside it, so the plant
            # switches to the fail-safe input at the right instant.
            target_s = now_s
            expiring = -1
            for axis in (0, 1):
                if not self._failsafe[axis]:
                    deadline_s = self._rx_time_s[axis] + self.sim.valve_timeout_s
                    if deadline_s < target_s:
                        target_s = deadline_s
                        expiring = axis
            dt_s = target_s - self._integrated_to_s
            if dt_s > 0.0:
                steps = max(1, math.ceil(dt_s / self._max_step_s - _TIME_EPS_S))
                pm.rk4_advance(self._p, self._x, self._u_v, self._time_s, dt_s, steps,
                               self._work)
                self._integrated_to_s = target_s
                self._time_s = target_s - self._t0_s
            if expiring < 0:
                return
            self._engage_failsafe(expiring, target_s - self._t0_s)

    def _sample_and_send(self, due_s: float | None) -> None:
        s = self._sample
        pm.sample_sensors(self._p, self._x, s)
        if self._noisy:
            self._rng.standard_normal(out=self._noise)
            self._noise *= self._sigma
            s += self._noise
        faults = self._faults
        if faults is not None and faults.on_sync(s, self._time_s):
            return  # an injection is active: the injector sent this SYNC's frames
        if due_s is None:
            batch = self._immediate
        elif self._free:
            batch = self._free.pop()
        elif len(self._pending) >= _MAX_PENDING:
            batch = self._pending.popleft()
            self.stats.latency_dropped += len(batch.messages)
        else:
            batch = _Batch(self._sensor_codecs)
        counters = self._sensor_counters
        operational, nodes = self.operational, self._sensor_nodes
        for j, (codec, values, slots, counter_idx) in enumerate(self._sensor_frames):
            batch.silent[j] = not operational[nodes[j]]
            if batch.silent[j]:
                continue
            for signal_idx, slot in slots:
                values[signal_idx] = float(s[slot])
            if counter_idx >= 0:
                values[counter_idx] = counters[j]
            # Counted per frame produced, so a frame the bus refused shows as a gap.
            counters[j] = (counters[j] + 1) & 0xFF
            if codec.encode(values, batch.messages[j].data):
                self.stats.sensor_saturations += 1
        if due_s is None:
            self._send_batch(batch)
        else:
            batch.due_s = due_s
            self._pending.append(batch)

    def _send_batch(self, batch: _Batch) -> None:
        for msg, silent in zip(batch.messages, batch.silent, strict=True):
            if not silent:
                self._send(msg)

    def _send(self, msg: can.Message) -> bool:
        try:
            self.bus.send(msg, timeout=self._send_timeout_s)
        except can.CanError:
            self.stats.send_errors += 1
            return False
        self.stats.frames_sent += 1
        return True

    def _service_heartbeats(self, t_s: float) -> float:
        """Send the heartbeats due at node time t_s; return the time of the next one."""
        due_s = self._hb_next * self._hb_period_s
        if t_s + _TIME_EPS_S >= due_s:
            faults = self._faults
            for msg in self._heartbeats:
                if faults is not None and faults.heartbeat_blocked(msg.arbitration_id, t_s):
                    continue
                if self._send(msg):
                    self.stats.heartbeats_sent += 1
            # After a stall (or a heartbeat period shorter than the SYNC period) skip the
            # missed ones rather than sending a burst.
            self._hb_next = max(self._hb_next + 1,
                                math.floor((t_s + _TIME_EPS_S) / self._hb_period_s) + 1)
            due_s = self._hb_next * self._hb_period_s
        return due_s

    def _service(self) -> float:
        """Due latency sends, heartbeats, realtime integration; the clock seconds until
        something is due next (inf: nothing until a frame arrives)."""
        with self._lock:
            self._poll_devices()
            if self.lockstep:
                self._service_heartbeats(self._time_s)
                # Devices with a heartbeat to produce are polled again within its period.
                return math.inf if self.devices is None else 0.01
            now_s = self._clock()
            self._advance_realtime(now_s)
            pending = self._pending
            while pending and pending[0].due_s <= now_s + _TIME_EPS_S:
                batch = pending.popleft()
                self._send_batch(batch)
                self._free.append(batch)
            faults = self._faults
            if faults is not None:
                faults.send_due(now_s)
            next_hb_s = self._t0_s + self._service_heartbeats(now_s - self._t0_s)
            wake_s = next_hb_s - now_s
            if pending:
                wake_s = min(wake_s, pending[0].due_s - now_s)
            if faults is not None:
                wake_s = min(wake_s, faults.next_due_s - now_s)
            return wake_s

    def before_sync(self) -> None:
        """Lockstep: what is due between the last receive window and the next SYNC (an
        injected delay shorter than a period), for a caller that knows when that is (the
        in-process backend); without the call it comes with the next SYNC."""
        if self.lockstep and self._faults is not None:
            with self._lock:
                self._faults.send_before_sync()

    # --- loops ------------------------------------------------------------------------------
    def poll(self, timeout_s: float) -> int:
        """Handle every frame that arrives within timeout_s (0: only those already queued),
        sending whatever falls due meanwhile; the number of frames handled."""
        deadline_s = time.monotonic() + max(0.0, timeout_s)
        handled = 0
        while True:
            wake_s = self._service()
            remaining_s = deadline_s - time.monotonic()
            wait_s = min(max(remaining_s, 0.0), max(wake_s, 0.0))
            msg = self.bus.recv(wait_s)
            if msg is not None:
                self.handle(msg)
                handled += 1
            elif remaining_s <= 0.0:
                break
        self._service()
        return handled

    def run(self, stop_event: threading.Event, poll_s: float = 0.02) -> None:
        """Poll until stop_event is set (the body of a thread or of a sim-node process).
        A bus that fails under it (the interface set down: ENETDOWN) is counted in
        ``stats.receive_errors`` and ridden out, as a device on a real bus would."""
        failing = False  # the last poll raised too
        while not stop_event.is_set():
            try:
                self.poll(poll_s)
                failing = False
            except (can.CanOperationError, OSError) as exc:
                if stop_event.is_set():
                    return  # the bus was shut down under us as part of stopping
                self.stats.receive_errors += 1
                self.last_bus_error = str(exc)
                # One bad datagram (udp_multicast) costs no time: the next SYNC is answered
                # as usual. An interface that keeps failing is not polled in a busy loop.
                if failing:
                    stop_event.wait(poll_s)
                failing = True

    def start_thread(self) -> threading.Thread:
        """Run the node in a daemon thread (in-process realtime mode); stop() ends it."""
        if self._thread is not None and self._thread.is_alive():
            raise RuntimeError("the sim node thread is already running")
        stop = threading.Event()

        def main() -> None:
            try:
                self.run(stop)
            except BaseException as exc:  # kept for the owner: a thread has no caller
                self.thread_error = exc
                raise

        self._thread_stop = stop
        self._thread = threading.Thread(target=main, name="ehs-sim-node", daemon=True)
        self._thread.start()
        return self._thread

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the thread of start_thread() and wait for it (the bus stays open)."""
        if self._thread_stop is not None:
            self._thread_stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                raise RuntimeError(f"the sim node thread did not stop within {timeout_s} s")
            self._thread = None
