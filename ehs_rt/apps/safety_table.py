"""``ehs-rt safety-table``: every fault injected through the simulated plant, the detection
time measured, and the reaction checked; writes docs/safety.md.

Each scenario runs the controller against the in-process plant over the CAN bus in lockstep
(deterministic: cycle k is simulated time k T), injects its fault at ``t_inject_s`` with the
sim node's ``--inject`` machinery, and holds the fault state to the end of the run. The
detection time is counted in cycles from the first cycle the fault affects to the cycle the
fault is latched (1 = in the same cycle). The reaction is checked on what went out: every
valve command from the fault cycle on is the safe command, the runtime stays in the fault
state although the injection may have ended, and the plant's valve inputs end at the safe
command.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path

import can
import numpy as np
import structlog

from ehs_rt import runtime
from ehs_rt.apps.options import add_config_args, config_from_args, set_args_text
from ehs_rt.config.inject import parse_injection
from ehs_rt.config.schema import Config
from ehs_rt.drivers.codec import FrameMap, frame_map
from ehs_rt.drivers.inprocess import InProcessBus
from ehs_rt.progress import Progress
from ehs_rt.record import TEL
from ehs_rt.safety import describe


@dataclass(frozen=True)
class Scenario:
    title: str  # the fault as a user would name it
    inject: tuple[str, ...]
    cause: str  # the cause the safety layer must report
    t_inject_s: float = 1.0
    case: str = "sine"
    duration_s: float = 2.0
    safety: dict = field(default_factory=dict)  # overrides of safety.yaml
    note: str = ""
    # When the fault shows first: "inject" (the injection's cycle), "next" (the cycle after:
    # a frozen frame repeats the one sampled at the injection), "command" (from "next", the
    # first cycle whose valve command reaches frozen_min_command_v: the frozen check's start).
    start: str = "inject"
    bounded: bool = True  # False: found by another check, whose bound counts from elsewhere
    intruder: str = ""  # a third node on the bus from t_inject_s on (Intruder.KINDS)


class Intruder:
    """A third node on the bus: the bus abuse of the threat model (docs/safety.md). It
    answers the frames it sees (:meth:`answer`), from the ``start``-th SYNC on and for
    ``frames`` frames:

    ``valve``      after each AXIS1_VALVE of the controller's, one at +3 V with its counter
                   + 1 (the hijacker: the amplifier takes it, and rejects the controller's
                   next frame, whose counter it repeats)
    ``sync``       on each SYNC, a SYNC with the counter the controller's next one will have
    ``sensor``     on each SYNC, AXIS1_POSITION 3 mm above the sensor's last, with the counter
                   the sensor will send (a second source with the right counter)
    ``heartbeat``  on each SYNC, AXIS1_HEARTBEAT in NMT state 4 (stopped)

    In the safety table it is on the run's in-process channel and acts at the start of each
    cycle, on the frames of the cycle before (:meth:`is_set`, riding on
    ``RunOptions.reset``'s once-per-cycle question; it never asks for a reset); the
    two-process tests run it as a process of its own on any python-can bus (``main``).
    """

    KINDS = ("valve", "sync", "sensor", "heartbeat")

    def __init__(self, kind: str, frame_map: FrameMap, start: int, frames: int = 1,
                 bus: can.BusABC | None = None):
        if kind not in self.KINDS:
            raise ValueError(f"intruder kind {kind!r}: one of {', '.join(self.KINDS)}")
        self.kind = kind
        self.start = start
        self.frames = frames
        self.bus = bus
        self.sent = 0
        self.syncs = 0  # SYNCs seen
        self.first_sync: int | None = None  # the SYNC counter before its first frame
        self._sync = frame_map["SYNC"]
        self._sensor = frame_map["AXIS1_POSITION"]
        self._codec = {"valve": frame_map["AXIS1_VALVE"], "sync": self._sync,
                       "sensor": self._sensor,
                       "heartbeat": frame_map["AXIS1_HEARTBEAT"]}[kind]
        self._last_sync = -1
        self._last_position: tuple[float, int] | None = None  # the sensor's, and its counter
        self._own: set[tuple[int, bytes]] = set()  # what it sent: its echoes are not others'

    def _decode(self, codec, data: bytes) -> dict[str, float]:
        values = [0.0] * len(codec.signals)
        codec.decode(data, values)
        return {sig.name: values[i] for i, sig in enumerate(codec.signals)}

    def answer(self, msg: can.Message) -> can.Message | None:
        """What it sends after ``msg`` (None: nothing)."""
        data = bytes(msg.data)
        if msg.is_error_frame or (msg.arbitration_id, data) in self._own:
            return None
        values: dict[str, float] = {}
        if msg.arbitration_id == self._sync.frame_id:
            self.syncs += 1
            self._last_sync = int(self._decode(self._sync, data).get("Counter", -1))
            if self.kind == "sync":
                values = {"Counter": (self._last_sync + 1) & 0xFF}
            elif self.kind == "heartbeat":
                values = {"State": 4}
            elif self.kind == "sensor" and self._last_position is not None:
                position_m, counter = self._last_position
                values = {"Position": position_m + 0.003, "Counter": (counter + 1) & 0xFF}
        elif msg.arbitration_id == self._sensor.frame_id:
            d = self._decode(self._sensor, data)
            self._last_position = (d["Position"], int(d["Counter"]))
        elif self.kind == "valve" and msg.arbitration_id == self._codec.frame_id:
            counter = int(self._decode(self._codec, data)["Counter"])
            values = {"Command": 3.0, "Counter": (counter + 1) & 0xFF}
        if not values or self.syncs < self.start or self.sent >= self.frames:
            return None
        codec = self._codec
        out = [0.0] * len(codec.signals)
        for name, x in values.items():
            out[codec.signal(name)] = x
        payload = bytearray(codec.dlc)
        codec.encode(out, payload)
        self._own.add((codec.frame_id, bytes(payload)))
        if self.first_sync is None:
            self.first_sync = self._last_sync
        self.sent += 1
        return can.Message(arbitration_id=codec.frame_id, is_extended_id=codec.is_extended,
                           data=payload)

    def _answer_queued(self) -> None:
        while (msg := self.bus.recv(0.0)) is not None:
            reply = self.answer(msg)
            if reply is not None:
                self.bus.send(reply)

    def is_set(self) -> bool:
        self._answer_queued()
        return False

    def clear(self) -> None:
        """Never asked for (is_set() is always False)."""

    def done(self) -> bool:
        return self.sent >= self.frames


SCENARIOS = (
    Scenario("position frames stop", ("drop:position1@1.0",), "sensor_missing"),
    Scenario("plant stops answering", ("silence:all@1.0",), "sensor_missing"),
    Scenario("position frames 4 ms late", ("delay:position1@1.0:0.004",), "sensor_late"),
    Scenario("pressure frames one byte short", ("corrupt:pressure2@1.0:dlc",),
             "sensor_frame_invalid"),
    Scenario("sensor stuck, counter stuck", ("freeze:position2@1.0:counter=stop",),
             "sensor_stale", start="next"),
    Scenario("force value outside its DBC range", ("corrupt:force@1.0:range",),
             "sensor_out_of_range"),
    Scenario("both positions stuck, counters running",
             ("freeze:position1@1.0", "freeze:position2@1.0"), "position_frozen",
             start="command", note="counted from the first cycle the valve is driven at "
                                   ">= frozen_min_command_v"),
    Scenario("load cell stuck, counter running", ("freeze:force@1.0",), "value_frozen",
             start="command", bounded=False,
             note="counted from the first cycle a valve is driven at >= frozen_min_command_v; "
                  "the bound, frozen_force_cycles, counts driven cycles only"),
    Scenario("one position stuck, counter running", ("freeze:position2@1.0",), "sync_error",
             start="next", bounded=False,
             note="the synchronization check trips before the frozen-value check"),
    Scenario("position reads 0.5 m high", ("bias:position1@1.0:0.5",), "soft_stroke_limit"),
    Scenario("chamber pressure reads 4 MPa high", ("bias:pressure1@1.0:4e6",),
             "pressure_limit"),
    Scenario("both positions read 0.35 m high",
             ("bias:position1@1.0:0.35", "bias:position2@1.0:0.35"), "following_error"),
    Scenario("one position reads 10 mm high", ("bias:position1@1.0:0.01",), "sync_error"),
    Scenario("pressure noise 3 MPa", ("noise:pressure1@1.0:3e6",), "pressure_limit",
             bounded=False, note="trips on the first sample past the limit"),
    Scenario("valve amplifier 1 heartbeat stops", ("drop:heartbeat1@1.0",), "heartbeat_lost",
             note="counted from the injection; the bound counts from the last heartbeat"),
    Scenario("bus-off", ("busoff:bus@1.0",), "bus_off"),
    Scenario("50 error frames a second", ("error_frames:bus@1.0:50",), "bus_errors"),
    Scenario("no sensor ever answers", ("silence:all@0.0",), "activation_timeout",
             t_inject_s=0.0, duration_s=1.5),
    Scenario("a third node drives valve 1 (+3 V, the controller's counter + 1, 20 cycles)",
             (), "foreign_transmitter", intruder="valve"),
    Scenario("a third node sends SYNC", (), "foreign_transmitter", intruder="sync"),
    Scenario("a second sender on position 1 (3 mm high, the right counter)", (),
             "duplicate_source", intruder="sensor"),
    Scenario("a heartbeat in NMT state stopped (4)", (), "heartbeat_invalid",
             intruder="heartbeat"),
)
INTRUDER_FRAMES = {"valve": 20}  # frames each intruder sends (default 1)
# Faults that the bus cannot cause; each has its own test.
NOT_INJECTED = {
    "controller_output_invalid": "tests/test_safety.py::test_nan_controller_output_faults",
    "loop_overruns": "tests/test_loop.py::test_slow_controller_faults_with_own_work_overruns_"
                     "and_safe_state",
    "internal_error": "tests/test_safety.py::test_exception_in_the_loop_sends_the_safe_command",
    "telemetry_lost": "tests/test_telemetry_loss.py::test_telemetry_required_makes_a_full_"
                      "disk_a_fault_and_exit_3",
    "babbling_bus": "tests/test_flood_and_stalls.py::test_a_flood_is_babbling_bus_within_100_"
                    "ms_and_no_cycle_works_over_2_periods",
    "cycle_stall": "tests/test_flood_and_stalls.py::test_a_single_200_ms_stall_is_cycle_stall",
    "sensor_frames_lost": "tests/test_safety_units.py::test_frames_lost_often_but_never_4_in_a_"
                          "row_fault_as_sensor_frames_lost",
    "emcy": "tests/test_canopen_profile.py::test_an_emcy_of_a_profile_node_is_a_latched_fault_"
            "naming_it",
    "node_not_operational": "tests/test_canopen_run.py::test_a_node_dropping_out_of_"
                            "operational_mid_run_is_a_latched_fault",
    "setpoint_lost": "tests/test_setpoint.py::test_a_plc_setpoint_lost_is_held_then_a_latched_"
                     "fault",
}


@dataclass
class ScenarioResult:
    scenario: Scenario
    outcome: runtime.RunResult
    inject_cycle: int
    fault: dict | None
    detection_cycles: int | None
    bound_cycles: int | None
    safe_from_fault: bool  # every command from the fault cycle on was the safe command
    latched: bool  # the fault state held to the end

    @property
    def ok(self) -> bool:
        return (self.fault is not None and self.fault["cause"] == self.scenario.cause
                and self.safe_from_fault and self.latched
                and (self.bound_cycles is None or self.detection_cycles <= self.bound_cycles))


def run_scenario(config: Config, scenario: Scenario, reset: object | None = None,
                 channel: str | None = None) -> ScenarioResult:
    """``reset`` is the run's reset request; a scenario with an intruder uses that slot for
    it (the two do not go together)."""
    if scenario.safety:
        config = replace(config, safety=replace(config.safety, **scenario.safety))
    period = config.period_s
    inject_cycle = round(scenario.t_inject_s / period)
    channel = channel or f"safety-{'-'.join(scenario.inject) or scenario.intruder}"
    intruder = None
    if scenario.intruder:
        if reset is not None:
            raise ValueError("a scenario with an intruder takes no reset request")
        reset = intruder = Intruder(scenario.intruder, frame_map(config), inject_cycle,
                                    INTRUDER_FRAMES.get(scenario.intruder, 1),
                                    bus=InProcessBus(channel=channel))
    options = runtime.RunOptions(
        case=scenario.case, controller="pid_rise", backend="virtual", lockstep=True,
        duration_s=scenario.duration_s, progress=False, announce=False, on_fault="hold",
        inject=scenario.inject, reset=reset, channel=channel)
    try:
        outcome = runtime.run(config, options)
    finally:
        if intruder is not None:
            intruder.bus.shutdown()
    fault = outcome.faults[0] if outcome.faults else None
    bounds = {row["cause"]: row["detection_cycles"] for row in describe(config.safety, period)}
    bound = bounds.get(scenario.cause) if scenario.bounded else None
    if scenario.cause == "bus_errors":
        bound = bus_error_bound(config, scenario)
    tel = outcome.result.telemetry
    start = inject_cycle + (scenario.start != "inject")
    if scenario.start == "command":
        # The command in force while sample k was taken is the one of cycle k - 1.
        driven = np.flatnonzero(np.max(np.abs(
            tel[start - 1:-1, [TEL["command1_v"], TEL["command2_v"]]]), axis=1)
            >= config.safety.frozen_min_command_v)
        start += int(driven[0]) if driven.size else 0
    detection = safe = latched = None
    if fault is not None:
        k = fault["cycle"]
        detection = k - start + 1
        safe_v = config.hardware.safe_command_v
        commands = tel[k:, [TEL["command1_v"], TEL["command2_v"]]]
        safe = bool(np.all(commands == safe_v))
        if outcome.sim_node is not None:
            safe = safe and all(v == safe_v for v in outcome.sim_node["valve_input_v"])
        latched = bool(np.all(outcome.states[k:, 0] == runtime.FAULT))
    return ScenarioResult(scenario=scenario, outcome=outcome, inject_cycle=inject_cycle,
                          fault=fault, detection_cycles=detection, bound_cycles=bound,
                          safe_from_fault=bool(safe), latched=bool(latched))


def bus_error_bound(config: Config, scenario: Scenario) -> int:
    """Cycles an ``error_frames`` injection of rate r needs to overflow the leaky bucket (limit
    B, leak L per s): more than B errors in the bucket, which grows by r - L per second, plus
    one cycle for the frame to be received."""
    rate = max(parse_injection(s).value for s in scenario.inject)
    limit = config.safety.max_bus_errors_per_s
    net = rate - limit
    if net <= 0:
        return 0  # never: the bucket leaks faster than it fills
    return math.ceil((math.floor(limit) + 1) / net / config.period_s) + 1


def _config_line(config: Config) -> str:
    c = config.safety
    return (f"max_missing_cycles {c.max_missing_cycles}, max_stale_cycles "
            f"{c.max_stale_cycles}, frozen_position_cycles {c.frozen_position_cycles}, "
            f"frozen_pressure_cycles {c.frozen_pressure_cycles}, frozen_force_cycles "
            f"{c.frozen_force_cycles}, max_frames_lost_fraction {c.max_frames_lost_fraction:g} "
            f"of frames_lost_window_s {c.frames_lost_window_s:g}, "
            f"heartbeat_timeout_s {c.heartbeat_timeout_s:g}, max_bus_errors_per_s "
            f"{c.max_bus_errors_per_s:g}, babbling_margin {c.babbling_margin:g}, max_stall_s "
            f"{c.max_stall_s:g}, activation_timeout_s {c.activation_timeout_s:g}, "
            f"{config.runtime.rate_hz:g} Hz")


def markdown(config: Config, results: list[ScenarioResult]) -> str:
    period_ms = config.period_s * 1e3
    safe_v = config.hardware.safe_command_v
    lines = [
        "# Safety: faults, detection, reaction",
        "",
        "Generated by `ehs-rt safety-table --out docs/safety.md` (ehs_rt/apps/safety_table.py); "
        "`tests/test_safety.py` checks that this file is what the code gives. Every row "
        "injects its fault through the simulated plant on the CAN bus (`--inject`), or "
        "through a third node on it (`Intruder`, see \"Threat model\") (lockstep, "
        "case sine, controller pid_rise, fault at t = 1 s), with config/safety.yaml "
        f"({_config_line(config)})"
        + (f" and `{set_args_text(config.overrides).strip()}`." if config.overrides else "."),
        "",
        "**Detected in** counts cycles from the first cycle the fault affects to the cycle "
        "the fault is latched (1 = the same cycle); **bound** is what the config "
        "guarantees (ehs_rt.safety.describe; `-` where another check finds the fault "
        "first, or where it trips on a random sample). **Reaction** is checked on what went out: "
        f"from the fault cycle on every valve command is the safe command ({safe_v:g} V, "
        "`safe_command_v`), the plant's valves end there, and the runtime stays in the "
        "`fault` state to the end of the run (2 s), after the injection has ended too.",
        "",
        "| fault injected | `--inject` | cause | detected in / cycles | bound / cycles | "
        "detected after / ms | reaction |",
        "|---|---|---|---:|---:|---:|---|",
    ]
    for r in results:
        s = r.scenario
        got = r.fault["cause"] if r.fault else "none"
        reaction = ("safe command, held, latched" if r.safe_from_fault and r.latched
                    else "NOT SAFE")
        bound = "-" if r.bound_cycles is None else str(r.bound_cycles)
        detected = "-" if r.detection_cycles is None else str(r.detection_cycles)
        after = ("-" if r.detection_cycles is None
                 else f"{(r.detection_cycles - 1) * period_ms:g}")
        title = s.title + (f" ({s.note})" if s.note else "")
        how = f"`{' '.join(s.inject)}`" if s.inject else f"third node: {s.intruder}"
        lines.append(f"| {title} | {how} | `{got}` | {detected} | {bound} | "
                     f"{after} | {reaction} |")
    lines += [
        "",
        "Not injectable through the bus, each with its own test:",
        "",
        "| cause | check | bound / cycles | test |",
        "|---|---|---:|---|",
    ]
    for row in describe(config.safety, config.period_s):
        if row["cause"] in NOT_INJECTED:
            bound = row["detection_cycles"] if row["detection_cycles"] is not None else (
                row["detection"])
            lines.append(f"| `{row['cause']}` | {row['check']} | {bound} | "
                         f"`{NOT_INJECTED[row['cause']]}` |")
    lines += [
        "",
        "## Every check",
        "",
        "| code | cause | check | trips after |",
        "|---:|---|---|---|",
    ]
    for row in describe(config.safety, config.period_s):
        lines.append(f"| {row['code']} | `{row['cause']}` | {row['check']} | "
                     f"{row['detection']} |")
    lines += ["", *_PROSE]
    return "\n".join(lines) + "\n"


_PROSE = """## Reaction and reset

- **Same cycle.** The checks run on what `read()` brought and on the control step's output,
  before anything is sent; a fault found in cycle k puts `safe_command_v` on both valves in
  cycle k (`HardwareInterface.error()`).
- **Held.** With `on_fault: hold` (default) the loop goes on cycling in the `fault` state:
  it reads the sensors and writes telemetry, and sends the safe command every cycle. With
  `on_fault: exit` (`--on-fault exit`) the run ends at once. Either way `ehs-rt run` exits
  with status 3 when it ends in the fault state.
- **Latched until reset.** SIGUSR1 to `ehs-rt run` (`RunOptions.reset`) clears the latch:
  the runtime goes to `configured`, sends the safe command until every sensor reports
  plausibly again and each rod is within `following_error_max_m` of the trajectory's start,
  then activates with a fresh controller and the trajectory from its start. A cause still
  present trips again in the first active cycle; a rig that is not at the start faults with
  `activation_timeout` (move it there first).
- **Below the limits** a value past `warn_fraction` of its limit, and each cycle held on a
  missing frame, is logged as a `warning` event, at most once per `warn_interval_s` per
  kind, with the number held back.
- **Hold, not fault, for a short gap.** A sensor frame missing, late or rejected for up to
  `max_missing_cycles` cycles in a row holds the loop: no controller step and no valve frame,
  so the amplifiers keep their last set-point (and go fail-safe by themselves after their
  communication timeout, `sim_node.valve_timeout_s`).
- **Devices without counters** (standard CANopen devices, the `canopen` profile,
  docs/canopen.md): a frame counts for the SYNC it follows, inside the receive window; one
  drained from an earlier window is late, two in one window are both withheld (late). Missing
  and late frames keep their faults and bounds above; a device stuck on its values, which a
  counter shows as `sensor_stale`, is found by the frozen-value checks within theirs
  (tests/test_canopen_profile.py runs these scenarios against the counterless devices).

## States

`configured` -> `active` -> `fault` -> (reset) `configured`, and `stopping` at the end; in the
`state` log events and in the telemetry's `state` column (0 configured, 1 active, 2 fault,
3 stopping; `fault_code` is the code above). SIGTERM, SIGINT, SIGHUP and SIGQUIT end the run:
safe command, telemetry flushed, exit 0 (3 if it was in the fault state). An unhandled
exception in the loop sends the safe command before the process ends, logs `internal_error`
and exits 4. The exit status is fixed from the final state before anything is written: a
run that ended in a fault exits 3 even if its summary, `--metrics-json` or `--out` cannot be
written (each failure is said on stderr); a run that ended well but could not write them
exits 1. At the end the safe command goes out first, before anything is logged or closed,
and each later step (progress line, stop state, recording, telemetry, bus) runs even if one
before it raised. Logging can neither raise into the loop nor block it: the command renders
each event in the loop's thread and puts it on a bounded queue (4096 lines) to one writer
thread, the progress and setup lines too; a line that cannot be written (stdout's reader
gone, `| head`; a reader that does not read; a full disk) is dropped and counted, a
`log_lines_dropped` event follows once the stream takes lines again, and the count is printed
on stderr at the end (`tests/test_run_exit.py`: the valves' last frames are 0 V behind
`| head`, and a run whose stdout pipe is full from the start runs its whole duration).
SIGUSR1 never kills: the package ignores it from its first line (30-40 ms after exec, before
numba loads) until `run` installs its reset handler. The paths a run writes
(`--metrics-json`, `--out`, `--record`, `--run-dir`) and `--duration` (0, or up to a week)
are checked before the bus opens: a bad one is exit 2 naming it (`tests/test_run_exit.py`).

Telemetry and recording losses are never silent: a telemetry row (`--run-dir`) or a recorded
frame (`--record`) that cannot be written (ENOSPC, EIO; or the writer a whole ring behind) is
a `telemetry_lost` / `recording_lost` warning at once, with the cause and the path, then at
most one every 10 s while losses go on, and the total at the end; the metrics count them
(`telemetry_lost` rows, `recording_lost` frames). The loop and the valves never wait on the
disk: the telemetry file is cut back to its last complete chunk and writing resumes when
space comes back; the recording stops at its first write error but its thread goes on
draining the bus, whose queue is bounded (dropped frames counted). With `telemetry_required:
true` (safety.yaml) a loss is the latched fault `telemetry_lost`. A run never overwrites a
previous one: an existing `--run-dir DIR/telemetry.ehst` is refused (exit 2), and an existing
`--record FILE` makes the run record to a fresh name beside it (`frames.1.log`,
`frames.2.log`, ...; said on stderr), so a unit restarted with the same `--record` keeps the
crashed run's frames.

## Threat model: who else is on the bus

**What CAN cannot authenticate.** A classic CAN frame carries an ID, a DLC and up to 8 bytes;
nothing in it says who sent it, and the bus arbitrates on the ID alone. Any node on the wire,
and on Linux any local process (opening a CAN_RAW socket needs no capability), can send
SYNC, the valve set-points or any sensor's frames, with counters that follow. The counters
protect against loss, repetition and delay, not against a sender who reads them off the
bus. ehs-rt therefore cannot *prevent* spoofing; it detects a second sender wherever one
shows on the bus, and the deployment keeps other senders off it.

**What ehs-rt detects, and how fast** (the rows "third node" above, measured on the
in-process bus in lockstep; tests/test_two_process.py over udp_multicast and
tests/test_socketcan_vm.py over vcan0 check the same within 10 cycles of the first foreign
frame, with `tools/bus_intruder.py KIND --interface I --channel C` as the third node, which
also checks a bench's own bus — never a machine in use):

- *A frame on an ID the controller transmits* (SYNC, AXIS1/2_VALVE) that it did not send:
  `foreign_transmitter`, naming the ID, in the cycle the frame is received (1 cycle: before
  the next valve frame). The controller receives its own IDs too and matches each echo
  against a short FIFO of the payloads it sent (`drivers/can_backend.py`; on socketcan
  `receive_own_messages` and kernel filters for its own IDs; socketcan's `is_rx` cannot
  tell a local user's frame from ours). A foreign frame seen before activation trips in the
  first active cycle.
- *A second sender on a sensor's ID* with the right counter: two frames with the counter of
  one SYNC, in one window or the second queued from the window before, are
  `duplicate_source` (1 cycle, at most 2 when the second frame comes after the window);
  neither frame is used.
- *A heartbeat that is not the device's normal one*: wrong DLC, or an NMT state other than
  operational (5) once active (pre-operational, 127, is allowed before activation):
  `heartbeat_invalid`, naming the device, the state and what was expected, in the cycle it
  arrives.
- *The amplifier's side*: the simulated amplifier takes only counter = last + 1, so a
  hijacker that sends c + 1 right after each controller frame c has the controller's
  frames rejected; `ehs-rt sim-node --stats-json` (and a virtual run's `sim_node` metrics)
  count them per axis (`counter_rejected`) and the frames that repeat an accepted counter
  with another payload (`foreign_writer`). Until the controller's fault stops it, a hijacker
  of a valve ID does drive that valve: a real amplifier has no way to know better.
- *Error frames and garbage on udp_multicast*: that bus has no CAN controller, so an error
  frame on it was sent by some process and reports no bus state. It counts with the bus
  errors (`bus_errors` when they come faster than `max_bus_errors_per_s`) and never as
  `bus_off`, whatever its class bits; `sim-node` refuses a `busoff` injection there. A
  datagram python-can cannot unpack is one receive error, and the read goes on, so the
  sensor frames behind it are taken in their cycle (the controller's and the sim node's).
  One of each latches nothing (`tests/test_two_process.py`); on socketcan an error frame
  comes from the kernel's CAN controller and a bus-off is `bus_off` at once.

What stays undetectable: a sender that replaces a device completely (the device silent or
cut off, the impostor sending its frames with plausible values and counters) looks like the
device; only the plausibility checks above (limits, following error, synchronization,
frozen values) bound what it can make the controller do. Likewise a heartbeat ID carries no
proof of its sender.

**Deployment: keep other senders off the bus.**

- *A bus of its own*: controller, amplifiers and sensors on one CAN segment with no gateway
  or other node on it.
- *The CAN interface in a network namespace only the service enters*: a process sees only
  the network interfaces of its own namespace, and entering another (setns) needs
  CAP_SYS_ADMIN, so no local user can open a socket on it. `systemd/can-netns/` has the
  optional setup unit `ehs-can-netns.service` (creates `/run/netns/ehs-can`, moves the
  interface there, sets its bitrate inside) and the drop-in `ehs-rt-can-netns.conf` for
  `ehs-rt.service` (and `ehs-sim.service`): `NetworkNamespacePath=/run/netns/ehs-can`,
  `Requires=`/`After=` the setup unit. `PrivateNetwork=yes` is no substitute: it gives the
  service a namespace with loopback only, without the CAN interface. Root can still enter
  the namespace; systemd-networkd no longer manages the interface (the setup unit does).
- *udp_multicast* (tests, benches) runs only in a namespace whose one interface is loopback
  (`tools/lo-netns`), which likewise no other process on the machine shares.

## The adversarial harness: the process abused from outside

`python tools/adversarial.py --runs 10 --seed 1` starts the real command (`ehs-rt run
--backend virtual`, with `--record` and `--run-dir`) and abuses it: each terminating signal
at a random moment from 0.05 s to 5 s after exec and once more in the loop, a SIGUSR1 every
5 ms from the package's first line to the end, stdout's reader leaving after 0-6 lines or a
stdout pipe full from the start and never read until the run's last row is in its telemetry,
a run that ends in a fault with its `--metrics-json` on a full disk. After every run it
checks the exit status, the valves' last frames in the recording (0 V, the safe command)
and that the telemetry holds every cycle the run counted; `--quick` (one run a scenario) is
`tests/test_adversarial.py` in the test suite. The full run of 2026-12-21 (84 runs, on the
2-core machine with a qemu VM and other test runs beside it, so that start-up took several
seconds and most random signals came before the bus opened; "before the bus opened": ended
by the signal's default action, no valve frame sent; "0 V": the valves' last frames; on a
quieter machine SIGUSR1 is ignored from 30-43 ms after exec):

| scenario | runs | as required | exit statuses | what the runs showed |
|---|---|---|---|---|
| SIGTERM | 11 | 11 | -15, 0 | 9 before the bus opened; 2 in the loop: 0 V, no row lost |
| SIGINT | 11 | 11 | -2, 1, 0 | 9 before the bus opened (1: KeyboardInterrupt); 2 in the loop |
| SIGHUP | 11 | 11 | -1, 0 | 9 before the bus opened; 2 in the loop: 0 V, no row lost |
| SIGQUIT | 11 | 11 | -3, 0 | 8 before the bus opened; 3 in the loop: 0 V, no row lost |
| SIGUSR1 storm | 10 | 10 | 0 | 13,589 sent, none killed; ignored 142-394 ms after exec |
| stdout's reader leaves | 10 | 10 | 0 | 0 V in 10 of 10, no row lost |
| stdout never read | 10 | 10 | 0 | all reached their last cycle unread; 0 V, no row lost |
| fault, metrics on a full disk | 10 | 10 | 3 | 0 V in 10 of 10 |

The harness found one defect, fixed before this run: the signal handlers set a
`threading.Event`, whose `set()` takes a lock; a handler that interrupted the loop inside
`Event.clear()` waited on that lock, the next SIGUSR1 ran the handler again inside the wait,
and a storm nested them until RecursionError (6 of 10 storm runs exited 4, internal error).
They now set a lock-free flag (`runtime.Flag`). Bus abuse (a third node, a flood, a wall-clock
step) is tested where a test holds the bus: `tests/test_bus_integrity.py`,
`tests/test_two_process.py` (udp_multicast in a loopback-only namespace),
`tests/test_socketcan_vm.py` (vcan0 in the VM) and `tests/test_flood_and_stalls.py`.

## Fault injection

`--inject KIND:TARGET@TIME[:ARGS]` on `ehs-rt run` (in-process plant) and `ehs-rt sim-node`,
or `sim_node.inject` in hardware.yaml; TIME is the sim node's time in s, `for=S` ends it
after S seconds. Kinds: `drop`, `freeze` (`counter=run|stop`), `bias`, `noise`, `delay`,
`corrupt` (`dlc|range`), `silence`, `busoff`, `error_frames`; targets `position1`,
`position2`, `pressure1`, `pressure2`, `force`, `heartbeat1..3`, `all`, `bus` (see
ehs_rt/config/inject.py). Miswiring, which no check of a cycle can tell from a real motion
and which `ehs-rt commission` is there to find before the loop closes
(docs/commissioning.md): `scale` (a sensor's value times a factor), `reverse` (a sensor's
sign, or `valve1`, `valve2`: a valve driven against its command). On socketcan the sim
node's `busoff` and `error_frames` are error frames it sends; a real bus-off comes from the
CAN controller's driver.

A CANopen profile's simulated devices (`--profile canopen`, docs/canopen.md) take a node of
the profile as TARGET: `no_boot`, `wrong_device_type` (the 0x1000 it reports), `sdo_abort`
(an object index; `sub=N`, `code=0x...`) and `stuck_disabled` (a valve that never leaves
DISABLED) act at the bring-up, at `@0`, and fail it: exit 2 naming the node, the object and
what was expected, before any SYNC or valve frame; `emcy` (an error code) and
`pre_operational` act at TIME: the latched faults `emcy` and `node_not_operational`, exit 3
(tests/test_canopen_run.py).
""".splitlines()


def run_all(config: Config, progress: bool = True) -> list[ScenarioResult]:
    results = []
    title = [""]
    # On stderr: redrawn in place on a terminal, a line per tenth in a pipe or a file.
    bar = Progress(len(SCENARIOS), "safety-table", "scenarios", enabled=progress,
                   note=lambda: title[0])
    for j, scenario in enumerate(SCENARIOS):
        title[0] = scenario.title
        bar.update(j)
        results.append(run_scenario(config, scenario))
    bar.update(len(SCENARIOS))
    bar.close()
    return results


def safety_table(config: Config, out: Path | None) -> int:
    """Run every scenario, print the table (and write it to ``out``); 1 if any scenario
    was not as specified."""
    # The scenarios log every fault on purpose: keep those events out of the table's output.
    structlog.configure(logger_factory=structlog.ReturnLoggerFactory())
    results = run_all(config)
    text = markdown(config, results)
    print(text)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text)
        print(f"written to {out}", file=sys.stderr)
    failed = [r.scenario.title for r in results if not r.ok]
    if failed:
        print(f"{len(failed)} scenario(s) not as specified: {', '.join(failed)}",
              file=sys.stderr)
        return 1
    return 0


def cmd_safety_table(args: argparse.Namespace) -> int:
    return safety_table(config_from_args(args), Path(args.out) if args.out else None)


def register(subparsers: argparse._SubParsersAction) -> None:
    """``safety-table`` on the ``ehs-rt`` subcommands."""
    p = subparsers.add_parser("safety-table",
                              help="inject every fault through the simulated plant, measure "
                                   "its detection and check the reaction; the table of "
                                   "docs/safety.md")
    add_config_args(p)
    p.add_argument("--out", metavar="FILE.md", default=None, help="write the table here")
    p.set_defaults(func=cmd_safety_table)
