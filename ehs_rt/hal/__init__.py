"""The hardware interface the loop talks to: Measurements in, Commands out, a lifecycle.

Like python-can's ``BusABC`` with its interfaces chosen by name, there is one abstract
:class:`HardwareInterface` here; its implementations and their registry live in
:mod:`ehs_rt.drivers`, chosen by the name in ``config/hardware.yaml`` (or ``--backend``). The
cycle is ros2_control's:
``read()`` -> controller update -> ``write()``; the lifecycle is configure -> activate ->
deactivate -> shutdown, with a defined safe state: whenever the interface is not active, or
has failed, the valves get :meth:`HardwareInterface.safe_commands`.
"""

from __future__ import annotations

import enum
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

from ehs_rt import signals
from ehs_rt.config.schema import Config

# Measurements.float_rows and .int_rows
ROW_VALUES, ROW_RX_TIME_S, ROW_REJECTED_VALUE = 0, 1, 2
N_FLOAT_ROWS = 3
ROW_COUNTER, ROW_STATUS = 0, 1
N_INT_ROWS = 2


class Measurements:
    """One cycle's sensor values with, per signal, its receive time, counter and validity.

    Preallocated once; ``read()`` overwrites it every cycle. A signal whose frame did not
    arrive in time, or was rejected, has ``valid[i] = False`` and ``values[i] = NaN``: an old
    value is never carried over.
    """

    def __init__(self) -> None:
        # Rows of two blocks, so that a backend's kernel takes all of them in two arguments
        # (drivers/frame_kernel.py); the named arrays below are views of them.
        self.float_rows = np.full((N_FLOAT_ROWS, signals.N_SIGNALS), np.nan)
        self.int_rows = np.zeros((N_INT_ROWS, signals.N_SIGNALS), dtype=np.int64)
        self.values = self.float_rows[ROW_VALUES]
        self.rx_time_s = self.float_rows[ROW_RX_TIME_S]
        # The value an OUT_OF_RANGE frame carried (meaningful only where status says so).
        self.rejected_value = self.float_rows[ROW_REJECTED_VALUE]
        self.counter = self.int_rows[ROW_COUNTER]
        self.counter[:] = -1
        self.status = self.int_rows[ROW_STATUS]
        self.status[:] = signals.MISSING
        self.valid = np.zeros(signals.N_SIGNALS, dtype=bool)
        self.cycle = -1
        self.sync_time_s = float("nan")
        # Every signal the controller needs is valid: set by publish() or by the backend.
        self.control_ok = False

    def publish(self, values: list[float], rx_time_s: list[float], counter: list[int],
                valid: list[bool], status: list[int]) -> None:
        """A backend written in Python hands over one cycle's measurements (plain lists, one
        numpy call each). The CAN backend does not call it: its frame kernel writes
        float_rows, int_rows and valid directly and sets control_ok."""
        self.values[:] = values
        self.rx_time_s[:] = rx_time_s
        self.counter[:] = counter
        self.valid[:] = valid
        self.status[:] = status
        self.control_ok = all(valid[:signals.N_CONTROL])

    def control_valid(self) -> bool:
        """All signals the controller needs arrived and were plausible."""
        return self.control_ok

    def missing(self) -> list[str]:
        return [signals.SIGNAL_NAMES[i] for i in range(signals.N_CONTROL) if not self.valid[i]]


@dataclass
class Commands:
    """Valve commands in V, one per cylinder."""

    valve_v: np.ndarray = field(default_factory=lambda: np.zeros(2))


class LifecycleState(enum.Enum):
    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"  # configured: bus open, valves at their safe command
    ACTIVE = "active"  # cycling: read / write
    FINALIZED = "finalized"
    ERROR = "error"  # valves at their safe command until shutdown


class LifecycleError(RuntimeError):
    """A transition was asked for in a state that does not allow it."""


class HardwareError(RuntimeError):
    """The hardware cannot be used (bus cannot be opened, ...): the message says what to do."""


@dataclass
class FrameStats:
    """Frame counters of a backend, cumulative over the run."""

    sent: int = 0
    received: int = 0
    missing: int = 0
    rejected: int = 0
    send_errors: int = 0
    receive_errors: int = 0
    error_frames: int = 0
    bus_off: int = 0  # bus-off error frames among error_frames
    # Every frame taken off the bus, echoes and error frames included: what a babbling
    # bus is measured by (ehs_rt.safety.SafetyMonitor.check_bus).
    bus_frames: int = 0
    rejected_by_cause: dict[str, int] = field(default_factory=dict)
    # Frames on an ID this backend transmits that it did not send (another transmitter),
    # and the ID of the last one.
    foreign_frames: int = 0
    last_foreign_id: int = -1
    # Heartbeats with the wrong DLC or an NMT state the backend's lifecycle state does not
    # allow (see CanBackend), and what the last one was: device, state, dlc, expected.
    heartbeats_invalid: int = 0
    last_invalid_heartbeat: dict | None = None
    # EMCY frames of a CANopen profile's nodes, and the last one: device, node, error code
    # and its CiA 301 meaning.
    emcy: int = 0
    last_emcy: dict | None = None
    # A CANopen node whose heartbeat shows it left OPERATIONAL while the loop is active.
    nodes_not_operational: int = 0
    last_node_not_operational: dict | None = None

    def reject(self, cause: str, count: int = 1) -> None:
        self.rejected += count
        self.rejected_by_cause[cause] = self.rejected_by_cause.get(cause, 0) + count

    def as_dict(self) -> dict:
        return {"sent": self.sent, "received": self.received, "missing": self.missing,
                "rejected": self.rejected, "send_errors": self.send_errors,
                "receive_errors": self.receive_errors, "error_frames": self.error_frames,
                "bus_off": self.bus_off, "bus_frames": self.bus_frames,
                "rejected_by_cause": dict(sorted(self.rejected_by_cause.items())),
                "foreign_frames": self.foreign_frames,
                "last_foreign_id": (hex(self.last_foreign_id) if self.last_foreign_id >= 0
                                    else None),
                "heartbeats_invalid": self.heartbeats_invalid,
                "last_invalid_heartbeat": self.last_invalid_heartbeat,
                "emcy": self.emcy, "last_emcy": self.last_emcy,
                "nodes_not_operational": self.nodes_not_operational,
                "last_node_not_operational": self.last_node_not_operational}


class HardwareInterface(ABC):
    """What the loop needs from the hardware, whatever carries it."""

    def __init__(self) -> None:
        self.state = LifecycleState.UNCONFIGURED
        self.stats = FrameStats()
        self.measurements = Measurements()
        self.commands = Commands()
        # Per device heartbeat (the frame map's heartbeats, in order): the cycle of the last one
        # received, -1 before the first. Empty when the frame map has no heartbeats.
        self.heartbeat_cycle: list[int] = []
        # Frames a backend with a bus expects to take off it per cycle (0: none to watch), and
        # the most one read() takes, whatever arrives (the babbling-bus check sets it:
        # ehs_rt.safety.SafetyMonitor.watch_frame_rate).
        self.expected_frames_per_cycle = 0.0
        self.max_frames_per_read = 0

    @classmethod
    @abstractmethod
    def from_config(cls, config: Config, name: str, channel: str, *, lockstep: bool = False,
                    inject: tuple[str, ...] = ()) -> HardwareInterface:
        """The backend registered as ``name`` on ``channel``, from the config directory
        (``lockstep`` and ``inject`` only mean something to a simulated plant)."""

    @classmethod
    def config_problems(cls, config: Config, name: str,
                        inject: tuple[str, ...] = ()) -> list[str]:
        """What keeps this backend from running ``config`` with faults ``inject`` (--inject),
        each naming its file and key or option; run refuses them before anything opens and
        check-config reports them (ehs_rt.runtime.preflight). Here: any injection, which only
        a simulated plant in this process acts on (a backend that has one says so)."""
        return [f"--inject {spec}: the {name} backend has no simulated plant in this process "
                "to inject it into (--backend virtual, or ehs-rt sim-node --inject for a "
                "plant in its own process)" for spec in inject]

    # --- lifecycle ------------------------------------------------------------------------
    def configure(self) -> None:
        self._expect(LifecycleState.UNCONFIGURED, "configure")
        self.on_configure()
        self.state = LifecycleState.INACTIVE
        self.write_safe()

    def activate(self) -> None:
        self._expect(LifecycleState.INACTIVE, "activate")
        self.on_activate()
        self.state = LifecycleState.ACTIVE

    def deactivate(self) -> None:
        if self.state is LifecycleState.ACTIVE:
            self.state = LifecycleState.INACTIVE
            self.write_safe()
            self.on_safe_state()
            self.on_deactivate()

    def error(self) -> None:
        """Enter the error state: safe command now, and for as long as the bus takes it."""
        if self.state in (LifecycleState.ACTIVE, LifecycleState.INACTIVE):
            self.state = LifecycleState.ERROR
            self.write_safe()
            self.on_safe_state()

    def recover(self) -> None:
        """Leave the error state after a reset: back to inactive (safe command), from where
        activate() may follow."""
        self._expect(LifecycleState.ERROR, "recover")
        self.state = LifecycleState.INACTIVE
        self.write_safe()

    def shutdown(self) -> None:
        if self.state is LifecycleState.FINALIZED:
            return
        if self.state is not LifecycleState.UNCONFIGURED:
            self.write_safe()
        self.on_shutdown()
        self.state = LifecycleState.FINALIZED

    def __enter__(self) -> HardwareInterface:
        """configure(): the bus opens and the valves get the safe command."""
        self.configure()
        return self

    def __exit__(self, *exc_info: object) -> None:
        """Whatever ended the block, the safe command first, then the bus closes."""
        try:
            self.deactivate()
        finally:
            self.shutdown()

    def _expect(self, state: LifecycleState, transition: str) -> None:
        if self.state is not state:
            raise LifecycleError(f"{transition}() needs state {state.value}, "
                                 f"the interface is {self.state.value}")

    # --- the cycle --------------------------------------------------------------------------
    def write_safe(self) -> None:
        """Send the safe command, whatever the state (never raises for a bus problem)."""
        self.commands.valve_v[:] = self.safe_commands()
        self.send_commands(self.commands)

    def write(self, commands: Commands) -> None:
        """Send valve commands; outside the active state the safe command goes instead."""
        if self.state is LifecycleState.ACTIVE:
            self.send_commands(commands)
        else:
            self.write_safe()

    @abstractmethod
    def read(self, cycle: int, now_s: float) -> Measurements:
        """Start cycle ``cycle`` (e.g. send SYNC) and collect its measurements."""

    @abstractmethod
    def send_commands(self, commands: Commands) -> None:
        """Put the valve commands on the hardware (no state checks: see write())."""

    @abstractmethod
    def safe_commands(self) -> np.ndarray:
        """The valve commands of the safe state, V."""

    def on_configure(self) -> None:  # noqa: B027 - optional hooks
        pass

    def on_activate(self) -> None:  # noqa: B027
        pass

    def on_deactivate(self) -> None:  # noqa: B027
        pass

    def on_shutdown(self) -> None:  # noqa: B027
        pass

    def on_safe_state(self) -> None:  # noqa: B027
        """Entering the safe state (error, deactivate), right after the safe command: what
        else the devices need for it (a CiA 408 valve's fail-safe controlword). In the
        cycle: it must not block."""

    def send_status(self, state: int, fault_code: int, cycle: int) -> None:  # noqa: B027
        """The runtime's state, the latched fault's cause code (0: none) and the cycle, at
        the end of every cycle: a backend with a status frame sends it (it must not
        block)."""

    def faults(self) -> list[dict]:
        """Faults the backend itself detected (bus-off, error frames, ...), oldest first."""
        return []
