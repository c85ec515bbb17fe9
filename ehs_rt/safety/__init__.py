"""Watchdogs, limits and the fault latch, checked every cycle (config/safety.yaml).

The runtime calls :meth:`SafetyMonitor.check_inputs` right after ``read()`` and
:meth:`SafetyMonitor.check_outputs` right after the control law, both before anything is
sent, so a fault found in cycle k puts the safe command on the bus in cycle k. A fault is
latched: the monitor reports it once, with its cause code and the values that triggered it,
and the runtime holds the safe state until :meth:`SafetyMonitor.reset` (an explicit reset).

Each check is a plain comparison on this cycle's values; nothing is allocated on the
fault-free path, and warnings (a value past ``warn_fraction`` of its limit, an isolated
missing frame) go to ``warn`` at most once per ``warn_interval_s`` per kind, with the number
of warnings held back meanwhile.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ehs_rt import hal, signals
from ehs_rt.config.schema import SafetyConfig
from ehs_rt.safety import kernel as sk

HOLD = -1  # check_inputs: no fault, but this cycle's measurements cannot be used


@dataclass(frozen=True)
class Cause:
    code: int
    name: str
    check: str  # what is compared
    detection: str  # when it trips, in cycles (filled in from the config by describe())


CAUSES = (
    Cause(1, "sensor_missing", "a sensor frame did not arrive in the receive window",
          "max_missing_cycles + 1 cycles in a row"),
    Cause(2, "sensor_late", "a sensor frame arrives, but after the receive window closed",
          "max_missing_cycles + 1 cycles in a row"),
    Cause(3, "sensor_frame_invalid", "a sensor frame with the wrong DLC or a counter that "
          "jumped (frames lost)", "max_missing_cycles + 1 cycles in a row"),
    Cause(4, "sensor_stale", "a sensor frame repeats its counter (stuck sensor)",
          "min(max_stale_cycles, max_missing_cycles) + 1 cycles in a row"),
    Cause(5, "sensor_out_of_range", "a value outside its DBC range, or NaN", "the first cycle"),
    Cause(6, "position_frozen", "a position bit-identical while its valve is driven at >= "
          "frozen_min_command_v (frozen sensor, blocked axis)", "frozen_position_cycles cycles"),
    Cause(7, "soft_stroke_limit", "a position outside [soft_stroke_min_m, soft_stroke_max_m]",
          "the first cycle"),
    Cause(8, "pressure_limit", "a chamber pressure above pressure_max_pa", "the first cycle"),
    Cause(9, "following_error", "|r - y| of a cylinder above following_error_max_m",
          "the first cycle"),
    Cause(10, "sync_error", "|y1 - y2| above sync_error_max_m", "the first cycle"),
    Cause(11, "heartbeat_lost", "no heartbeat from a node for heartbeat_timeout_s",
          "ceil(heartbeat_timeout_s / T) cycles after the last one"),
    Cause(12, "bus_off", "the CAN controller reports bus-off", "the cycle it is received"),
    Cause(13, "bus_errors", "error frames, send and receive errors above "
          "max_bus_errors_per_s (leaky bucket)", "max_bus_errors_per_s + 1 errors faster "
          "than the bucket leaks"),
    Cause(14, "controller_output_invalid", "a valve command that is NaN or infinite",
          "the first cycle"),
    Cause(15, "activation_timeout", "the sensors did not all report plausibly after start",
          "activation_timeout_s"),
    Cause(16, "loop_overruns", "cycles ending past the next deadline",
          "max_consecutive_overruns (runtime.yaml) in a row"),
    Cause(17, "internal_error", "an unhandled exception in the loop", "the cycle it happens"),
    Cause(18, "foreign_transmitter", "a frame on an ID the controller transmits (SYNC, valve "
          "set-points) that it did not send", "the cycle it is received (one received while "
          "not active, before activation or in the fault state: the first active cycle)"),
    Cause(19, "duplicate_source", "two frames of one sensor with the counter of one SYNC "
          "(a second sender on its ID)", "the cycle the second one is received, or the next"),
    Cause(20, "heartbeat_invalid", "a heartbeat with the wrong DLC or an NMT state other "
          "than operational (5) once active", "the cycle it is received"),
    Cause(21, "babbling_bus", "frames received (any ID, echoes and error frames included) "
          "faster than babbling_margin times what the frame map expects; a read takes at most "
          "twice that many per cycle", "2 + 2 / (r - 1) cycles at r times the allowed rate"),
    Cause(22, "cycle_stall", "one cycle ending more than max_stall_s after its deadline "
          "(the valves got no frame for that long)", "the cycle it ends"),
    Cause(23, "value_frozen", "a chamber pressure or the coupling force bit-identical over "
          "cycles with its valve (the force: either) driven at >= frozen_min_command_v, "
          "cycles at rest pausing the count (stuck transducer or load cell; at rest a value "
          "may hold, and a slow steady motion holds a pressure within one DBC step for long, "
          "so its window is the longer)", "frozen_pressure_cycles / frozen_force_cycles "
          "driven cycles"),
    Cause(24, "sensor_frames_lost", "a sensor's frames missing, late or rejected in more than "
          "max_frames_lost_fraction of the last frames_lost_window_s, even when never "
          "max_missing_cycles + 1 in a row", "fraction x window + 1 invalid cycles"),
    Cause(25, "telemetry_lost", "with telemetry_required: a telemetry row or recorded frame "
          "could not be written (full disk, the writer a whole ring behind)",
          "the cycle after the writer's pass (flush interval 0.25 s)"),
    Cause(28, "emcy", "an EMCY of a CANopen profile's node (the device found an error of its "
          "own: the fault names it, its error code and the code's CiA 301 meaning)",
          "the cycle it is received"),
    Cause(29, "node_not_operational", "a heartbeat of a CANopen profile's node in another NMT "
          "state than OPERATIONAL once active (it dropped out: it sends no PDO, a valve acts "
          "on none; the fault names the node and its state)",
          "the cycle its heartbeat is received (within its heartbeat period)"),
    Cause(35, "setpoint_lost", "setpoint.source can: the PLC's set-point frame missing, late, "
          "stale or rejected in more than can_hold_cycles cycles in a row (meanwhile the last "
          "set-point is held)", "can_hold_cycles + 1 cycles"),
)
CAUSE = {c.name: c for c in CAUSES}
CAUSE_BY_CODE = {c.code: c.name for c in CAUSES}
# The name of each code, by code ("" for 0, no fault).
CAUSE_NAMES = tuple(CAUSE_BY_CODE.get(code, "") for code in range(max(CAUSE_BY_CODE) + 1))

_POSITIONS = ((signals.POSITION1_M, "position1_m"), (signals.POSITION2_M, "position2_m"))
_PRESSURES = tuple((i, signals.SIGNAL_NAMES[i]) for i in (signals.P1_CYL1_PA, signals.P2_CYL1_PA,
                                                      signals.P1_CYL2_PA, signals.P2_CYL2_PA))
# The status that names the cause when a signal stays invalid too long.
_STATUS_CAUSE = {signals.MISSING: "sensor_missing", signals.LATE: "sensor_late",
                 signals.STALE: "sensor_stale",
                 signals.COUNTER_JUMP: "sensor_frame_invalid",
                 signals.WRONG_DLC: "sensor_frame_invalid"}


class SafetyMonitor:
    """The per-cycle checks of config/safety.yaml, and the fault latch.

    ``heartbeat_names`` are the devices whose heartbeat is watched (the backend's
    ``heartbeat_cycle`` slots, in that order). ``warn(kind, **values)`` receives the
    rate-limited warnings.
    """

    def __init__(self, config: SafetyConfig, period_s: float,
                 heartbeat_names: tuple[str, ...] = (),
                 warn: Callable[..., None] | None = None):
        self.config = config
        self.period_s = float(period_s)
        self.heartbeat_names = tuple(heartbeat_names)
        self.warn = warn or (lambda kind, **values: None)
        c = config
        self.heartbeat_timeout_cycles = (math.ceil(c.heartbeat_timeout_s / period_s - 1e-9)
                                         if c.heartbeat_timeout_s > 0 else 0)
        self.activation_timeout_cycles = max(1, math.ceil(c.activation_timeout_s / period_s
                                                          - 1e-9))
        self._leak = c.max_bus_errors_per_s * period_s  # errors the bucket drains per cycle
        self._warn_cycles = max(1, round(c.warn_interval_s / period_s))
        f = c.warn_fraction
        # Warning levels: the same share of each limit (of the distance from 0 for the
        # stroke, so a stroke limit on the other side of 0 warns inside it too).
        warn_stroke = (c.soft_stroke_min_m * f if c.soft_stroke_min_m < 0
                       else c.soft_stroke_min_m / f,
                       c.soft_stroke_max_m * f if c.soft_stroke_max_m > 0
                       else c.soft_stroke_max_m / f)
        self.following_warn_m = c.following_error_max_m * f
        self.limits = sk.pack_limits(c.soft_stroke_min_m, c.soft_stroke_max_m, *warn_stroke,
                                      c.pressure_max_pa, c.pressure_max_pa * f,
                                      c.sync_error_max_m, c.sync_error_max_m * f,
                                      c.frozen_position_cycles, c.frozen_min_command_v,
                                      c.frozen_pressure_cycles, c.frozen_force_cycles)
        self.value_state = sk.new_state()
        sk.check_values(self.limits, sk.new_state(), np.zeros(signals.N_SIGNALS), 0.0, 0.0)
        self._warned_at: dict[str, int] = {}
        self._held_back: dict[str, int] = {}
        self.fault: dict | None = None  # the latched fault, None when clear
        self.faults: list[dict] = []  # every fault of the run, in order
        self.warnings = 0
        self._invalid_run = [0] * signals.N_CONTROL
        self._stale_run = [0] * signals.N_CONTROL
        self._any_invalid = False
        self._bus_errors_seen = 0
        self._bucket = 0.0
        # A bus-off is remembered from the bus's opening: one before activation refuses it.
        self._bus_off_seen = 0
        self._armed_cycle = 0
        # The babbling-bus check: frames taken off the bus (stats.bus_frames) against what
        # the backend expects per cycle (watch_frame_rate), a leaky bucket in frames.
        self.frames_allowed_per_cycle = 0.0  # 0: not watched
        self._frames_seen = 0
        self._frames_cycle = -1
        self._frames_bucket = 0.0
        self.max_stall_s = c.max_stall_s
        # The share of invalid frames per sensor over a window: a ring of per-cycle bit sets
        # (bit i: control signal i invalid) and the count per signal in it.
        self._lost_cycles = max(1, round(c.frames_lost_window_s / period_s))
        self._lost_limit = c.max_frames_lost_fraction * self._lost_cycles
        self._lost_ring = [0] * self._lost_cycles
        self._lost_at = 0
        self._lost_count = [0] * signals.N_CONTROL
        self._lost_total = 0
        self._lost_mask = 0
        # Not reset by arm(): a foreign transmitter seen while not active (at start-up, or
        # in the fault state before a reset) trips the first active cycle: it is still one.
        self._foreign_seen = 0
        self._heartbeats_invalid_seen = 0
        # Not reset by arm(): an EMCY before activation is a device's error all the same.
        self._emcy_seen = 0
        # Counted by the backend only while active: any new one is a node that dropped out.
        self._nodes_not_operational_seen = 0

    # --- latch ------------------------------------------------------------------------------
    @property
    def latched(self) -> bool:
        return self.fault is not None

    def trip(self, cycle: int, cause: str, **values: object) -> int:
        """Latch a fault (any layer may: the loop for overruns, the runtime for exceptions)."""
        code = CAUSE[cause].code
        if self.fault is None:
            self.fault = {"time_s": round(cycle * self.period_s, 9), "cycle": cycle,
                          "cause": cause, "code": code, **values}
            self.faults.append(self.fault)
        return code

    def reset(self) -> bool:
        """The explicit reset: clears the latch (the checks trip again if the cause is still
        there); False if nothing was latched."""
        if self.fault is None:
            return False
        self.fault = None
        return True

    def arm(self, cycle: int, stats: hal.FrameStats) -> None:
        """Start watching at activation: counters from zero, heartbeats and bus errors from
        now (a device whose heartbeat has not come yet has its timeout from this cycle)."""
        self._invalid_run = [0] * signals.N_CONTROL
        self._stale_run = [0] * signals.N_CONTROL
        self._any_invalid = False
        self.value_state[:] = sk.new_state()
        self._bus_errors_seen = stats.error_frames + stats.send_errors + stats.receive_errors
        # Not the bus-off count: one before activation is never forgotten (check_bus).
        self._bucket = 0.0
        self._armed_cycle = cycle
        self._lost_ring[:] = [0] * self._lost_cycles
        self._lost_count[:] = [0] * signals.N_CONTROL
        self._lost_total = 0
        # Before activation a node may still be pre-operational or booting: counted from now.
        self._heartbeats_invalid_seen = stats.heartbeats_invalid

    def watch_frame_rate(self, expected_per_cycle: float) -> int:
        """Watch the bus for babbling: ``expected_per_cycle`` frames per cycle are what the
        backend's frame map expects. Returns how many frames a read may take per cycle:
        twice the allowance, so that a flood is seen as one (at that bound, babbling_bus
        trips in its 3rd cycle, before a sensor starved of the bus is missing 4 in a row)."""
        self.frames_allowed_per_cycle = self.config.babbling_margin * expected_per_cycle
        return max(1, math.ceil(2 * self.frames_allowed_per_cycle))

    def check_bus(self, cycle: int, stats: hal.FrameStats) -> int:
        """The bus as a whole, in every state but fault: a bus-off not seen before (since
        the bus opened: one before activation is not forgotten), a babbling bus. 0 or a
        fault code."""
        if stats.bus_off != self._bus_off_seen:
            self._bus_off_seen = stats.bus_off
            return self.trip(cycle, "bus_off", error_frames=stats.error_frames)
        allowed = self.frames_allowed_per_cycle
        if allowed:
            # The bucket drains by the allowance for every cycle since the last look (the
            # scheduler skips cycles after an overrun; a fault held the checks back).
            elapsed = cycle - self._frames_cycle if self._frames_cycle >= 0 else 1
            new = stats.bus_frames - self._frames_seen
            self._frames_seen = stats.bus_frames
            self._frames_cycle = cycle
            self._frames_bucket = max(0.0, self._frames_bucket + new - allowed * elapsed)
            if self._frames_bucket > 2 * allowed:
                return self.trip(cycle, "babbling_bus", frames=new,
                                 allowed_per_s=round(allowed / self.period_s, 1),
                                 excess_frames=round(self._frames_bucket, 1))
        return 0

    def check_stall(self, cycle: int, stall_s: float) -> int:
        """A cycle that ended ``stall_s`` after its deadline: longer than max_stall_s is a
        fault (the amplifiers went that long without a frame). 0 or the fault code."""
        if stall_s > self.max_stall_s:
            return self.trip(cycle, "cycle_stall", stall_ms=round(stall_s * 1e3, 3),
                             limit_ms=round(self.max_stall_s * 1e3, 3))
        return 0

    # --- activation ---------------------------------------------------------------------------
    def implausible(self, m: hal.Measurements, start_m: float | None) -> list[str]:
        """Why these measurements cannot start the loop ([] when every sensor reported
        plausibly: valid, in range, inside the soft stroke and the pressure limit, and each
        rod within following_error_max_m of the trajectory's start ``start_m``, so that
        activating never asks for a jump; after a reset, move the rig there first). A
        set-point that starts where the rods are (hold, can, the excitations) has no start:
        None."""
        c = self.config
        out = [f"{signals.SIGNAL_NAMES[i]} {signals.STATUS_NAMES[m.status[i]]}"
               for i in range(signals.N_CONTROL) if m.status[i] != signals.OK]
        if out:
            return out
        v = m.values.tolist()
        for i, name in _POSITIONS:
            if not c.soft_stroke_min_m <= v[i] <= c.soft_stroke_max_m:
                out.append(f"{name} {v[i]:.6g} m outside the soft stroke")
        for i, name in _PRESSURES:
            if not v[i] <= c.pressure_max_pa:
                out.append(f"{name} {v[i]:.6g} Pa above the limit")
        for i, name in _POSITIONS if start_m is not None else ():
            if not abs(v[i] - start_m) <= c.following_error_max_m:
                out.append(f"{name} {v[i]:.6g} m is {abs(v[i] - start_m):.3g} m from the "
                           f"trajectory's start {start_m:.6g} m (following_error_max_m "
                           f"{c.following_error_max_m:g})")
        for i in range(signals.N_CONTROL):
            if not math.isfinite(v[i]):
                out.append(f"{signals.SIGNAL_NAMES[i]} not finite")
        return out

    # --- every cycle ----------------------------------------------------------------------------
    def check_inputs(self, cycle: int, m: hal.Measurements, command_v: tuple[float, float],
                     heartbeat_cycle: list[int], stats: hal.FrameStats) -> int:
        """The checks on what read() brought: 0 (use the measurements), HOLD (do not use
        them, no fault yet) or a fault code (latched; details in ``self.fault``).
        ``command_v`` is the valve command in force (the last one sent)."""
        code = self.check_frames(cycle, m, heartbeat_cycle, stats)
        if code:
            return code
        r = sk.check_values(self.limits, self.value_state, m.values, command_v[0],
                            command_v[1])
        return self.resolve_values(cycle, r, m.values, command_v) if r else 0

    def check_frames(self, cycle: int, m: hal.Measurements, heartbeat_cycle: list[int],
                     stats: hal.FrameStats) -> int:
        """The part of check_inputs before the values: the bus, the heartbeats and each
        frame's status. 0 (go on to the values), HOLD or a fault code."""
        c = self.config
        # Bus: bus-off and babbling at once, other errors through the leaky bucket.
        code = self.check_bus(cycle, stats)
        if code:
            return code
        errors = stats.error_frames + stats.send_errors + stats.receive_errors
        if errors != self._bus_errors_seen:
            self._bucket += errors - self._bus_errors_seen
            self._bus_errors_seen = errors
            if self._bucket > c.max_bus_errors_per_s:
                return self.trip(cycle, "bus_errors", error_frames=stats.error_frames,
                                 send_errors=stats.send_errors,
                                 receive_errors=stats.receive_errors,
                                 limit_per_s=c.max_bus_errors_per_s)
            self._warn(cycle, "bus_errors", error_frames=stats.error_frames,
                       send_errors=stats.send_errors, receive_errors=stats.receive_errors)
        if self._bucket > 0.0:
            self._bucket = max(0.0, self._bucket - self._leak)
        # Another sender on our IDs; heartbeats of the wrong form or state (two compares).
        if stats.foreign_frames != self._foreign_seen:
            frames = stats.foreign_frames - self._foreign_seen
            self._foreign_seen = stats.foreign_frames
            return self.trip(cycle, "foreign_transmitter", frame_id=hex(stats.last_foreign_id),
                             frames=frames)
        if stats.heartbeats_invalid != self._heartbeats_invalid_seen:
            self._heartbeats_invalid_seen = stats.heartbeats_invalid
            return self.trip(cycle, "heartbeat_invalid", **(stats.last_invalid_heartbeat or {}))
        if stats.emcy != self._emcy_seen:
            self._emcy_seen = stats.emcy
            return self.trip(cycle, "emcy", **(stats.last_emcy or {}))
        if stats.nodes_not_operational != self._nodes_not_operational_seen:
            self._nodes_not_operational_seen = stats.nodes_not_operational
            return self.trip(cycle, "node_not_operational",
                             **(stats.last_node_not_operational or {}))
        # Heartbeats: the device's last one, or activation if none came yet. The oldest one
        # first (one call), the device only when it is too old.
        timeout = self.heartbeat_timeout_cycles
        if (timeout and heartbeat_cycle
                and cycle - max(min(heartbeat_cycle), self._armed_cycle) > timeout):
            for j, last in enumerate(heartbeat_cycle):
                age = cycle - max(last, self._armed_cycle)
                if age > timeout:
                    return self.trip(cycle, "heartbeat_lost", device=self.heartbeat_names[j],
                                     age_cycles=age, age_s=round(age * self.period_s, 6),
                                     timeout_s=c.heartbeat_timeout_s,
                                     last_cycle=last)
        # Sensor frames.
        if m.control_ok:
            if self._any_invalid:
                self._any_invalid = False
                for i in range(signals.N_CONTROL):
                    self._invalid_run[i] = 0
                    self._stale_run[i] = 0
            if self._lost_total:  # else the window holds nothing to move on
                return self._count_lost(cycle, 0)
            return 0
        code = self._check_status(cycle, m, m.status)
        if code:
            return code
        return self._count_lost(cycle, self._lost_mask) or HOLD

    def _count_lost(self, cycle: int, mask: int) -> int:
        """This cycle's invalid control signals (bit set) into the window; a signal invalid
        in more than max_frames_lost_fraction of it faults."""
        at = self._lost_at
        ring, count = self._lost_ring, self._lost_count
        old = ring[at]
        ring[at] = mask
        self._lost_at = at + 1 if at + 1 < self._lost_cycles else 0
        if old:
            for i in range(signals.N_CONTROL):
                if old >> i & 1:
                    count[i] -= 1
                    self._lost_total -= 1
        if mask:
            for i in range(signals.N_CONTROL):
                if mask >> i & 1:
                    count[i] += 1
                    self._lost_total += 1
                    if count[i] > self._lost_limit:
                        c = self.config
                        return self.trip(cycle, "sensor_frames_lost",
                                         signal=signals.SIGNAL_NAMES[i], invalid_cycles=count[i],
                                         window_cycles=self._lost_cycles,
                                         limit_fraction=c.max_frames_lost_fraction)
        return 0

    def _check_status(self, cycle: int, m: hal.Measurements, status: np.ndarray) -> int:
        c = self.config
        self._any_invalid = True
        self._lost_mask = 0
        for i in range(signals.N_CONTROL):
            s = int(status[i])
            name = signals.SIGNAL_NAMES[i]
            if s == signals.OK:
                self._invalid_run[i] = 0
                self._stale_run[i] = 0
                continue
            if s == signals.OUT_OF_RANGE:
                return self.trip(cycle, "sensor_out_of_range", signal=name,
                                 value=float(m.rejected_value[i]))
            self._lost_mask |= 1 << i
            if s == signals.DUPLICATE_SOURCE:
                return self.trip(cycle, "duplicate_source", signal=name)
            self._invalid_run[i] += 1
            if s == signals.STALE:
                self._stale_run[i] += 1
                if self._stale_run[i] > c.max_stale_cycles:
                    return self.trip(cycle, "sensor_stale", signal=name,
                                     consecutive_cycles=self._stale_run[i])
            else:
                self._stale_run[i] = 0
            if self._invalid_run[i] > c.max_missing_cycles:
                return self.trip(cycle, _STATUS_CAUSE.get(s, "sensor_missing"), signal=name,
                                 status=signals.STATUS_NAMES[s],
                                 consecutive_cycles=self._invalid_run[i])
            self._warn(cycle, "sensor_frame_" + signals.STATUS_NAMES[s], signal=name,
                       consecutive_cycles=self._invalid_run[i])
        return 0

    def resolve_values(self, cycle: int, r: int, values: np.ndarray,
                        command_v: tuple[float, float]) -> int:
        """The warnings or the fault that check_values' result ``r`` (not 0) stands for."""
        if r < sk.FAULT_SHIFT:  # warnings only
            v = values.tolist()
            if r & sk.WARN_STROKE:
                self._warn(cycle, "soft_stroke_limit", position1_m=v[signals.POSITION1_M],
                           position2_m=v[signals.POSITION2_M])
            if r & sk.WARN_PRESSURE:
                self._warn(cycle, "pressure_limit",
                           pressure_pa=max(v[i] for i, _ in _PRESSURES))
            if r & sk.WARN_SYNC:
                self._warn(cycle, "sync_error",
                           sync_error_m=abs(v[signals.POSITION1_M] - v[signals.POSITION2_M]))
            return 0
        c = self.config
        code, slot = divmod(r, sk.FAULT_SHIFT)
        v = values.tolist()
        if code == sk.SYNC:
            return self.trip(cycle, "sync_error", sync_error_m=abs(v[0] - v[1]),
                             position1_m=v[0], position2_m=v[1], limit_m=c.sync_error_max_m)
        name = signals.SIGNAL_NAMES[slot]
        x = v[slot]
        if code == sk.OUT_OF_RANGE:
            return self.trip(cycle, "sensor_out_of_range", signal=name, value=x)
        if code == sk.STROKE:
            return self.trip(cycle, "soft_stroke_limit", signal=name, position_m=x,
                             limit_m=(c.soft_stroke_min_m if x < c.soft_stroke_min_m
                                      else c.soft_stroke_max_m))
        if code == sk.FROZEN:
            axis = 0 if slot == signals.POSITION1_M else 1
            return self.trip(cycle, "position_frozen", signal=name, position_m=x,
                             command_v=command_v[axis],
                             cycles=int(self.value_state[sk.S_FROZEN_RUN + axis]))
        if code == sk.VALUE_FROZEN:
            driven = (command_v[0] if slot in (signals.P1_CYL1_PA, signals.P2_CYL1_PA)
                      else command_v[1] if slot != signals.FORCE_N
                      else max(command_v, key=abs))
            return self.trip(cycle, "value_frozen", signal=name, value=x, command_v=driven,
                             cycles=int(self.value_state[sk.S_FROZEN_RUN + slot]))
        return self.trip(cycle, "pressure_limit", signal=name, pressure_pa=x,
                         limit_pa=c.pressure_max_pa)

    def check_outputs(self, cycle: int, reference_m: float, position1_m: float,
                      position2_m: float, command1_v: float, command2_v: float) -> int:
        """The checks on the control step: the following error against the reference it
        used, and valve commands that are numbers. 0 or a fault code."""
        warn = self.following_warn_m
        # The common case in as few operations as possible (x - x is 0.0 only for a finite
        # x; a NaN error fails the comparison): the cycle runs this with cold caches.
        if (abs(reference_m - position1_m) <= warn and abs(reference_m - position2_m) <= warn
                and command1_v - command1_v == 0.0 and command2_v - command2_v == 0.0):
            return 0
        c = self.config
        for name, y in (("position1_m", position1_m), ("position2_m", position2_m)):
            error = abs(reference_m - y)
            if error > self.following_warn_m:
                if error > c.following_error_max_m:
                    return self.trip(cycle, "following_error", signal=name,
                                     reference_m=float(reference_m), position_m=float(y),
                                     error_m=float(error), limit_m=c.following_error_max_m)
                self._warn(cycle, "following_error", signal=name, error_m=error)
        for name, u in (("command1_v", command1_v), ("command2_v", command2_v)):
            if not math.isfinite(u):
                return self.trip(cycle, "controller_output_invalid", signal=name, value=u)
        return 0

    # --- warnings -------------------------------------------------------------------------------
    def _warn(self, cycle: int, kind: str, **values: object) -> None:
        self.warnings += 1
        last = self._warned_at.get(kind)
        if last is not None and cycle - last < self._warn_cycles:
            self._held_back[kind] = self._held_back.get(kind, 0) + 1
            return
        self._warned_at[kind] = cycle
        held = self._held_back.pop(kind, 0)
        self.warn(kind, cycle=cycle, time_s=round(cycle * self.period_s, 6),
                  **values, **({"held_back": held} if held else {}))


def describe(config: SafetyConfig, period_s: float) -> list[dict]:
    """The fault table: cause, what is checked, detection time in cycles at this config and
    period, reaction (docs/safety.md is made from it by ``ehs-rt safety-table``)."""
    c = config
    monitor = SafetyMonitor(config, period_s)  # the cycle counts the checks use
    cycles = {
        "sensor_missing": c.max_missing_cycles + 1,
        "sensor_late": c.max_missing_cycles + 1,
        "sensor_frame_invalid": c.max_missing_cycles + 1,
        "sensor_stale": min(c.max_stale_cycles, c.max_missing_cycles) + 1,
        "sensor_out_of_range": 1, "position_frozen": c.frozen_position_cycles,
        "soft_stroke_limit": 1, "pressure_limit": 1, "following_error": 1, "sync_error": 1,
        "heartbeat_lost": (monitor.heartbeat_timeout_cycles + 1
                           if monitor.heartbeat_timeout_cycles else None),
        "bus_off": 1, "bus_errors": None, "controller_output_invalid": 1,
        "activation_timeout": monitor.activation_timeout_cycles + 1,
        "loop_overruns": None, "internal_error": 1, "telemetry_lost": None,
        "babbling_bus": 3,  # at a flood, the read bound: twice the allowed rate
        "cycle_stall": 1,
        "value_frozen": min(c.frozen_pressure_cycles, c.frozen_force_cycles),
        "sensor_frames_lost": math.floor(c.max_frames_lost_fraction
                                         * monitor._lost_cycles) + 1,
        "foreign_transmitter": 1, "duplicate_source": 2, "heartbeat_invalid": 1, "emcy": 1,
        "node_not_operational": 1,
        "setpoint_lost": None,  # runtime.yaml setpoint.can_hold_cycles + 1
    }
    return [{"code": cause.code, "cause": cause.name, "check": cause.check,
             "detection": cause.detection, "detection_cycles": cycles[cause.name]}
            for cause in CAUSES]
