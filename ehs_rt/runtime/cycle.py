"""One real-time cycle: read -> check -> control -> check -> write -> record.

The runtime's states and the one place they change (:meth:`ControlCycle.enter`):

``configured``  the bus cycles and the valves get the safe command until every sensor has
                reported plausibly (ehs_rt.safety.SafetyMonitor.implausible); then
``active``      the control law runs; a cycle whose measurements cannot be used holds (no
                step, no valve frame) up to safety.yaml's limits;
``fault``       a check tripped: the safe command in the same cycle and in every cycle after,
                latched until :meth:`ControlCycle.reset`, which goes back to ``configured``;
``stopping``    the run ends: safe command, telemetry flushed.
"""

from __future__ import annotations

import enum
import time
from collections.abc import Callable

import numpy as np
import structlog

from ehs_rt import hal, signals
from ehs_rt import record as rec
from ehs_rt.control import setpoint
from ehs_rt.control.controllers import Controller
from ehs_rt.loop.stats import TimingLog
from ehs_rt.metrics import SyncTracking
from ehs_rt.notify import Notifier
from ehs_rt.runtime import kernel
from ehs_rt.safety import HOLD, SafetyMonitor
from ehs_rt.telemetry import TelemetryRing


class RuntimeState(enum.IntEnum):
    CONFIGURED = 0
    ACTIVE = 1
    FAULT = 2
    STOPPING = 3


STATE_NAMES = tuple(state.name.lower() for state in RuntimeState)
CONFIGURED, ACTIVE, FAULT, STOPPING = RuntimeState
SEND_NOTHING, SEND_CONTROL, SEND_SAFE, SEND_ERROR = range(4)  # what a cycle puts on the bus
# Telemetry rows on disk: the record's columns, the safety columns, the timing columns.
N_RECORD = rec.N_TEL + len(rec.SAFETY_COLUMNS)
FOLD_ROWS = 200  # rows folded into the run's metrics at a time (1 s at 200 Hz: ~0.1 ms)


class CycleRows:
    """Where the cycles are recorded: telemetry, states and timing rows, allocated once (a
    ring of ``capacity`` rows), and every row to ``ring`` (a run directory's file) if given.

    The run's synchronization and tracking figures (``metrics``, over ``windows_s``) are
    folded from the rows every ``fold_rows``, before the ring can overwrite them, so they
    cover the whole run however few rows memory keeps."""

    def __init__(self, capacity: int, ring: TelemetryRing | None = None,
                 windows_s: tuple[tuple[float, float], ...] = ()):
        self.capacity = capacity
        self.tel = np.full((capacity, rec.N_TEL), np.nan)
        self.states = np.zeros((capacity, len(rec.SAFETY_COLUMNS)))
        self.timing = TimingLog(capacity)
        self.ring = ring
        self.disk_row = np.zeros(N_RECORD + self.timing.rows.shape[1])
        self.count = 0  # rows written
        self.metrics = SyncTracking(windows_s)
        self.folded = 0  # rows folded into metrics
        self.fold_rows = max(1, min(capacity, FOLD_ROWS))

    def fold(self) -> None:
        """The rows written since the last fold into ``metrics`` (oldest first)."""
        start, end, cap = self.folded, self.count, self.capacity
        while start < end:
            i = start % cap
            n = min(end - start, cap - i)
            block = self.tel[i:i + n]
            self.metrics.update(block[:, rec.COL_TIME_S], block[:, rec.COL_REFERENCE_M],
                                block[:, rec.COL_POSITION1_M], block[:, rec.COL_POSITION2_M])
            start += n
        self.folded = end

    def in_order(self, rows: np.ndarray) -> np.ndarray:
        """The rows written so far, oldest first (a ring that wrapped keeps its last rows)."""
        if self.count <= self.capacity:
            return rows[: self.count]
        return np.roll(rows, -(self.count % self.capacity), axis=0)


class _NoPeer:
    """A backend without an in-process peer: nothing to subtract from the cycle's work."""

    peer_time_s = 0.0
    peer_cpu_s = 0.0


class ControlCycle:
    """The cycle of ``ehs-rt run`` over one backend: :meth:`step` once per period."""

    def __init__(self, backend: hal.HardwareInterface, controller: Controller,
                 monitor: SafetyMonitor, source: setpoint.Source, period_s: float,
                 rows: CycleRows, notifier: Notifier, logger: structlog.BoundLogger):
        self.backend = backend
        self.controller = controller
        self.monitor = monitor
        self.source = source  # the set-point's (ehs_rt.control.setpoint)
        self.limiter = np.zeros(setpoint.N_LIMIT_STATE)  # its limiter's state
        self.period_s = period_s
        self.rows = rows
        self.notifier = notifier
        self.log = logger
        self.state = CONFIGURED
        self.configured_at = 0  # cycle the runtime entered CONFIGURED
        self.k_active = 0  # cycle of the last activation: the trajectory starts there
        self.k_prev = -1  # cycle of the last control step since activation
        self.held = 0  # cycles without valid measurements that did not (yet) fault
        self.setpoint_missed = 0  # cycles in a row without a fresh PLC set-point (source can)
        self.setpoint_from_bus = source.from_bus
        self.sync_peak_m = np.zeros(1)  # max |y1 - y2| of the cycles that sent a command
        self.ready_sent = False
        self.stop_requested = False  # by an operator's command (ehs-rt ctl stop)
        self.start_m = source.start_m  # where each activation starts (None: anywhere)
        self.safe_v = tuple(float(v) for v in backend.safe_commands())
        self.command_v = np.array(self.safe_v)  # the valve command in force
        self.commands = hal.Commands()
        self.peer = backend if hasattr(backend, "peer_cpu_s") else _NoPeer()
        self.clock: Callable[[], float] = time.monotonic
        self.control_phase = kernel.control_phase  # looked up once: tests may wrap it
        if backend.expected_frames_per_cycle:
            backend.max_frames_per_read = monitor.watch_frame_rate(
                backend.expected_frames_per_cycle)

    def warm_up(self) -> None:
        """Load (or compile) the cycle's kernels now, on scratch arrays, not in cycle 0."""
        c = self.controller
        self.control_phase(self.monitor.limits, self.monitor.value_state.copy(),
                           np.zeros(signals.N_SIGNALS), np.zeros(2), c.params, c.state.copy(),
                           self.source.sp.copy(), 0.0, 0.0, self.period_s, c.output.copy(),
                           np.zeros(2), np.zeros((1, rec.N_TEL)), 0, 0.0, np.zeros(1),
                           self.source.table, self.limiter.copy())
        setpoint.limit_start(self.source.sp.copy(), self.source.table, self.limiter.copy(),
                             0.0, self.period_s)

    # --- states -------------------------------------------------------------------------------
    def enter(self, new_state: RuntimeState, k: int, **why: object) -> None:
        """Every state change: logged, told to systemd, and kept."""
        self.log.info("state", **{"from": STATE_NAMES[self.state]}, to=STATE_NAMES[new_state],
                      cycle=k, time_s=round(k * self.period_s, 6), **why)
        self.state = new_state
        status = STATE_NAMES[new_state] + "".join(f" {k}={v}" for k, v in why.items())
        if new_state == ACTIVE and not self.ready_sent:
            self.notifier.ready(status)  # warmed up and every sensor plausible
            self.ready_sent = True
        elif new_state == STOPPING:
            self.notifier.stopping(status)
        else:
            self.notifier.status(status)

    def fault(self, k: int) -> int:
        """The latched fault (already tripped on the monitor): logged; SEND_ERROR, so that
        the safe command goes out in this cycle (backend.error())."""
        self.log.error("fault", **self.monitor.fault)
        self.enter(FAULT, k, cause=self.monitor.fault["cause"])
        return SEND_ERROR

    def overrun(self, k: int, consecutive: int, work_s: float) -> None:
        """Too many cycles in a row ended past their deadline: a fault, safe command now."""
        if self.state != FAULT:
            self.monitor.trip(k, "loop_overruns", consecutive=consecutive,
                              work_ms=round(work_s * 1e3, 3))
            self._fault_after_write(k)

    def _fault_after_write(self, k: int) -> None:
        """A fault found once the cycle's frames are out: the safe command goes now."""
        self.fault(k)
        self.backend.error()

    def telemetry_lost(self, k: int, **why: object) -> None:
        """With telemetry_required, rows or frames that could not be written: a fault, safe
        command now."""
        if self.state != FAULT:
            self.monitor.trip(k, "telemetry_lost", **why)
            self.fault(k)
            self.backend.error()

    def reset(self, k: int) -> None:
        """An explicit reset: a latched fault is cleared and the runtime is configured again;
        with nothing latched the request is dropped (never kept for a later fault)."""
        if self.state != FAULT:
            self.log.info("reset_ignored", cycle=k, state=STATE_NAMES[self.state])
            return
        cleared = self.monitor.faults[-1]["cause"]
        self.monitor.reset()
        self.backend.recover()
        self.controller.reset()
        self.configured_at = k
        self.enter(CONFIGURED, k, reset=cleared)

    @property
    def state_name(self) -> str:
        return STATE_NAMES[self.state]

    def switch_source(self, k: int, source: setpoint.Source, hold_at_m: float | None = None
                      ) -> float:
        """An operator's new set-point source (ehs-rt ctl), from cycle k: it starts where the
        set-point is now (the limiter goes on from there, so the switch is bumpless), a
        relative source about that point, or about ``hold_at_m`` (move). Before activation
        it is the source the activation starts. Returns where the set-point was."""
        here_m = float(self.limiter[setpoint.LS_REFERENCE_M])
        if source.sp[setpoint.SP_RELATIVE] != 0.0:
            source.sp[setpoint.SP_BASE_M] = here_m if hold_at_m is None else hold_at_m
        self.source = source
        self.setpoint_from_bus = source.from_bus
        if self.state == ACTIVE:
            self.k_active = k  # the source's own time starts now
        else:
            self.start_m = source.start_m
        self.log.info("setpoint", cycle=k, source=source.label, from_m=round(here_m, 9),
                      state=self.state_name)
        return here_m

    def stop(self, k: int) -> None:
        if self.state != FAULT:
            self.enter(STOPPING, k)
        else:
            self.notifier.stopping(f"fault {self.monitor.fault['cause']}")

    # --- the cycle ----------------------------------------------------------------------------
    def step(self, k: int, wake_s: float, latency_s: float, last_wake_s: float) -> float:
        """Cycle k, woken at ``wake_s``: read, check, control, check, write, record. Returns
        the time it ended (``work_s`` is its own CPU time)."""
        peer, backend, rows = self.peer, self.backend, self.rows
        plant_before, plant_cpu_before = peer.peer_time_s, peer.peer_cpu_s
        cpu_wake = time.thread_time()
        t = k * self.period_s
        m = backend.read(k, t)
        t_read = self.clock()
        plant_read = peer.peer_time_s - plant_before
        index = rows.count % rows.capacity
        rows.count += 1
        row = rows.tel[index]
        send = SEND_SAFE
        if self.state == CONFIGURED:
            send = self._try_activation(k, m)
        if self.state == ACTIVE:
            send = self._control(k, t, m, row, index)
        if self.state != ACTIVE:  # the safe command, every cycle: held until reset
            self._record_inputs(row, t, m)  # the sensors are still read and recorded
            row[rec.COL_COMMAND1_V], row[rec.COL_COMMAND2_V] = self.safe_v
            self.command_v[:] = self.safe_v
        t_control = self.clock()
        if send == SEND_CONTROL:
            backend.write(self.commands)
        elif send == SEND_SAFE:
            backend.write_safe()
        elif send == SEND_ERROR:
            backend.error()
        t_end = self.clock()
        # A single cycle ending long after its deadline (a stall: the amplifiers got no frame
        # for that long) is a fault, not only overruns in a row. NaN in lockstep: no deadline.
        if self.state != FAULT and self.monitor.check_stall(k, t_end - wake_s + latency_s):
            self._fault_after_write(k)
        fault = self.monitor.fault
        code = fault["code"] if fault is not None else 0
        rows.states[index] = (self.state, code)
        backend.send_status(self.state, code, k)  # the status frame, if the backend has one
        plant = peer.peer_time_s - plant_before
        # Own work: this thread's CPU time in the cycle, less the in-process plant's. Waiting
        # for frames and time the machine took the CPU away do not count; they show in the
        # wall-clock phases and in the wake-up latency.
        self.work_s = work = (time.thread_time() - cpu_wake
                              - (peer.peer_cpu_s - plant_cpu_before))
        rows.timing.record(latency_s, t_read - wake_s - plant_read, t_control - t_read,
                           t_end - t_control - (plant - plant_read), work,
                           wake_s - last_wake_s, plant)
        if rows.ring is not None:
            disk = rows.disk_row
            disk[:rec.N_TEL] = row
            disk[rec.N_TEL:N_RECORD] = rows.states[index]
            disk[N_RECORD:] = rows.timing.last()
            rows.ring.push(disk)
        return t_end

    def _try_activation(self, k: int, m: hal.Measurements) -> int:
        # The bus first: a bus-off since the bus opened, or a babbling bus, refuses activation.
        if self.monitor.check_bus(k, self.backend.stats):
            return self.fault(k)
        problems = self.monitor.implausible(m, self.start_m)
        if not problems:
            self.backend.activate()
            self.monitor.arm(k, self.backend.stats)
            self._start_setpoint(m)
            self.k_active = k
            self.k_prev = -1
            self.enter(ACTIVE, k)
        elif k - self.configured_at >= self.monitor.activation_timeout_cycles:
            self.monitor.trip(k, "activation_timeout", implausible=problems)
            return self.fault(k)
        return SEND_SAFE

    def _start_setpoint(self, m: hal.Measurements) -> None:
        """At activation: a relative source (hold, chirp, steps) moves about the mean of the
        two positions measured now; the limiter starts there."""
        sp = self.source.sp
        here_m = 0.5 * (m.values[signals.POSITION1_M] + m.values[signals.POSITION2_M])
        sp[setpoint.SP_BASE_M] = here_m
        sp[setpoint.SP_EXTERNAL_M] = np.nan  # a PLC's first value comes with the first step
        self.setpoint_missed = 0
        setpoint.limit_start(sp, self.source.table, self.limiter, here_m, self.period_s)

    def _take_setpoint(self, k: int, m: hal.Measurements) -> bool:
        """Source can: this cycle's PLC set-point to the kernel, or NaN (the limiter holds the
        last one) while it is missing, late, stale or rejected, up to the source's
        hold_cycles; then the fault setpoint_lost (False)."""
        slot = signals.SETPOINT_M
        if m.valid[slot]:
            self.source.sp[setpoint.SP_EXTERNAL_M] = m.values[slot]
            self.setpoint_missed = 0
            return True
        self.source.sp[setpoint.SP_EXTERNAL_M] = np.nan
        self.setpoint_missed += 1
        status = signals.STATUS_NAMES[m.status[slot]]
        if self.setpoint_missed > self.source.hold_cycles:
            self.monitor.trip(k, "setpoint_lost", status=status,
                              consecutive_cycles=self.setpoint_missed,
                              held_m=float(self.limiter[setpoint.LS_REFERENCE_M]))
            return False
        if self.setpoint_missed == 1:
            self.log.warning("warning", kind="setpoint_held", cycle=k, status=status,
                             held_m=float(self.limiter[setpoint.LS_REFERENCE_M]))
        return True

    def _control(self, k: int, t: float, m: hal.Measurements, row: np.ndarray,
                 index: int) -> int:
        """The active state's checks and control law; what goes out (SEND_*)."""
        monitor, controller = self.monitor, self.controller
        code = monitor.check_frames(k, m, self.backend.heartbeat_cycle, self.backend.stats)
        if code == 0 and self.setpoint_from_bus and not self._take_setpoint(k, m):
            return self.fault(k)
        t_ref = (k - self.k_active) * self.period_s
        if code == 0:
            dt = self.period_s * (k - self.k_prev) if self.k_prev >= 0 else self.period_s
            r = self.control_phase(monitor.limits, monitor.value_state, m.values,
                                   self.command_v, controller.params, controller.state,
                                   self.source.sp, t, t_ref, dt, controller.output,
                                   self.commands.valve_v, self.rows.tel, index,
                                   monitor.following_warn_m, self.sync_peak_m,
                                   self.source.table, self.limiter)
            if r:
                code = self._resolve(k, r, m, row)
            if code == 0:  # the kernel, or _resolve, made it the command in force
                self.k_prev = k
                return SEND_CONTROL
        if code == HOLD:
            # No controller step and no valve frame this cycle, so nothing is computed from a
            # value that did not arrive; the amplifiers keep their last set-point (and fail
            # safe themselves if this goes on).
            self.held += 1
            self._record_inputs(row, t, m)
            row[rec.COL_REFERENCE_M] = self.limiter[setpoint.LS_REFERENCE_M]  # held too
            return SEND_NOTHING
        return self.fault(k)

    def _resolve(self, k: int, r: int, m: hal.Measurements, row: np.ndarray) -> int:
        """What the control phase's result stands for, beyond the quick path: warnings, a
        fault of the values (nothing computed), the full output checks. 0 or a fault code."""
        monitor = self.monitor
        code = monitor.resolve_values(k, r & kernel.VALUES_MASK, m.values,
                                      tuple(self.command_v.tolist()))
        if code or not r & kernel.CHECK_OUTPUTS:
            return code
        reference, y1, y2 = row[rec.COL_REFERENCE_M:rec.COL_POSITION2_M + 1].tolist()
        u1, u2 = self.commands.valve_v.tolist()
        code = monitor.check_outputs(k, reference, y1, y2, u1, u2)
        if code == 0:
            self.sync_peak_m[0] = max(self.sync_peak_m[0], abs(y1 - y2))
            self.command_v[:] = self.commands.valve_v
        return code

    @staticmethod
    def _record_inputs(row: np.ndarray, t: float, m: hal.Measurements) -> None:
        """A row without a control step: its time and what the sensors did send (NaN: did
        not)."""
        row[rec.COL_TIME_S] = t
        row[rec.SIGNAL_COLUMNS] = m.values
