"""Fault-injection specs for the simulated plant: ``KIND:TARGET@TIME[:ARGS]``.

Given with ``--inject`` (``ehs-rt run`` with the in-process plant, ``ehs-rt sim-node``) or in
``hardware.yaml`` (``sim_node.inject``). TIME is the sim node's time in seconds (lockstep:
k * period at SYNC k). ARGS are comma-separated: a positional value where the kind takes
one, and ``for=S`` to end the fault after S seconds (default: it lasts). Examples::

    drop:position1@2.0               position 1's frames stop
    drop:heartbeat1@2.0:for=0.5      node 1's heartbeat stops for half a second
    freeze:position2@1.0             value stuck, counter still running
    freeze:position2@1.0:counter=stop   the whole frame repeats (counter stuck too)
    bias:pressure1@3.0:2e5           +0.2 MPa on both chambers of axis 1 (SI units)
    noise:force@3.0:50               Gaussian noise, standard deviation 50 N
    delay:position1@1.0:0.004        frames 4 ms late (lockstep: after the receive window)
    corrupt:pressure2@1.0:dlc        frames one byte short; corrupt:...:range -> value out
                                     of its DBC range
    scale:position1@0:10             the sensor reads 10x the value (a wrong scale; SI units)
    reverse:pressure2@0              the sensor reads minus the value (its sign reversed)
    reverse:valve1@0                 valve 1 does the opposite of its command (polarity)
    silence:all@2.0                  the plant stops answering entirely
    busoff:bus@2.0                   a bus-off error frame (as the CAN controller reports it)
    error_frames:bus@2.0:50          50 error frames a second

A CANopen profile's devices (docs/canopen.md; TARGET a node of the profile, checked against
the config by ehs_rt.runtime.preflight) have faults of their own. Those of the bring-up act
from power-on and take TIME 0; the others act at TIME and last::

    no_boot:position2@0              the node never boots (silent: no boot-up, no SDO answer)
    wrong_device_type:pressure1@0:0x00020196   its 0x1000 reads this device type
    sdo_abort:valve2@0:0x1017        an SDO access to 0x1017 is aborted (,sub=N: the sub-index,
                                     default 0; code=0x...: the abort code, default 0x08000020)
    stuck_disabled:valve1@0          the valve never leaves DISABLED (its enable input off)
    emcy:valve1@1.0:0x5000           an EMCY with this error code at 1 s (a valve faults too)
    pre_operational:valve1@1.0       the node drops to NMT PRE-OPERATIONAL at 1 s

A delay is at most 1 s, an error-frame rate at most what the bus carries (bitrate / 17).
``ehs-rt run`` and ``check-config`` refuse an injection that cannot act (ehs_rt.runtime
.preflight): one given to a backend without a simulated plant in the process, one that
starts at or after the run's end, lasts less than a period, or aims at a heartbeat the
frame map lacks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ehs_rt.config.schema import MAX_BITRATE_BIT_S

SENSOR_TARGETS = {
    "position1": "AXIS1_POSITION",
    "position2": "AXIS2_POSITION",
    "pressure1": "AXIS1_PRESSURE",
    "pressure2": "AXIS2_PRESSURE",
    "force": "LOADCELL_FORCE",
}
# The valves, as a miswired amplifier reverses them (reverse:valve1): the frame they take.
VALVE_TARGETS = {
    "valve1": "AXIS1_VALVE",
    "valve2": "AXIS2_VALVE",
}
HEARTBEAT_TARGETS = {
    "heartbeat1": "AXIS1_HEARTBEAT",
    "heartbeat2": "AXIS2_HEARTBEAT",
    "heartbeat3": "LOADCELL_HEARTBEAT",
}
# kind -> (targets it takes, what its positional argument is: None = no argument)
KINDS: dict[str, tuple[tuple[str, ...], str | None]] = {
    "drop": (tuple(SENSOR_TARGETS) + tuple(HEARTBEAT_TARGETS), None),
    "freeze": (tuple(SENSOR_TARGETS), None),
    "bias": (tuple(SENSOR_TARGETS), "offset in SI units (m, Pa, N)"),
    "noise": (tuple(SENSOR_TARGETS), "standard deviation in SI units (m, Pa, N)"),
    # Miswiring, for ehs-rt commission: a sensor's scale or sign, a valve's polarity.
    "scale": (tuple(SENSOR_TARGETS), "factor the sensor's value is multiplied by"),
    "reverse": (tuple(SENSOR_TARGETS) + tuple(VALVE_TARGETS), None),
    "delay": (tuple(SENSOR_TARGETS), "delay in s"),
    "corrupt": (tuple(SENSOR_TARGETS), "dlc or range"),
    "silence": (("all",), None),
    "busoff": (("bus",), None),
    "error_frames": (("bus",), "error frames per second"),
}
# The CANopen devices' kinds: the target is a node of the profile (not known here: the
# preflight checks it); what the positional argument is (None: none).
NODE_KINDS: dict[str, str | None] = {
    "no_boot": None,
    "wrong_device_type": "the device type (0x1000) the node reports, e.g. 0x00020196",
    "sdo_abort": "the object index whose SDO access is aborted, e.g. 0x1017",
    "stuck_disabled": None,
    "emcy": "the EMCY error code 0x0001..0xFFFF, e.g. 0x5000",
    "pre_operational": None,
}
# Those that act at the bring-up, before the loop's time 0.
BRING_UP_KINDS = ("no_boot", "wrong_device_type", "sdo_abort", "stuck_disabled")
KINDS.update({kind: ((), what) for kind, what in NODE_KINDS.items()})
SDO_ABORT_CODE = 0x08000020  # "data cannot be transferred or stored to the application"
CORRUPT_MODES = ("dlc", "range")
# The shortest error frame is 17 bits (a 6-bit flag, an 8-bit delimiter, 3 bits of
# intermission): no bus carries more than its bit rate / 17 of them a second, 58,823 at
# classical CAN's fastest 1 Mbit/s (the run checks the configured bit rate). The sim node
# sends the due ones at each SYNC: 1e9 a second never ended a cycle.
ERROR_FRAME_BITS = 17
# A frame later than this is a dropped one (drop:); each one delayed waits in memory.
MAX_DELAY_S = 1.0


def max_error_frames_per_s(bitrate_bit_s: float) -> float:
    """The most error frames a second a bus at ``bitrate_bit_s`` can carry."""
    return bitrate_bit_s / ERROR_FRAME_BITS


class InjectionError(ValueError):
    """A fault-injection spec that cannot be parsed; the message says what is expected."""


@dataclass(frozen=True)
class Injection:
    kind: str
    target: str
    time_s: float
    duration_s: float = math.inf
    value: float = math.nan  # bias, noise, delay, error-frame rate
    mode: str = ""  # corrupt: dlc | range; freeze: run | stop (the counter)
    spec: str = ""
    subindex: int = 0  # sdo_abort: the object's sub-index
    code: int = 0  # sdo_abort: the abort code

    @property
    def node_fault(self) -> bool:
        """A CANopen device's fault (the target is a node of the profile)."""
        return self.kind in NODE_KINDS

    @property
    def frame(self) -> str:
        """The frame-map message this injection acts on ('' for all / bus, and for a
        CANopen device's fault: it acts on the device)."""
        if self.kind in NODE_KINDS:
            return ""
        return (SENSOR_TARGETS.get(self.target) or VALVE_TARGETS.get(self.target)
                or HEARTBEAT_TARGETS.get(self.target, ""))

    def active(self, t_s: float) -> bool:
        return self.time_s <= t_s + 1e-9 and t_s < self.time_s + self.duration_s - 1e-9


def _number(text: str, what: str, spec: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise InjectionError(f"{spec!r}: expected {what} as a number, got {text!r}") from None
    if not math.isfinite(value):
        raise InjectionError(f"{spec!r}: expected {what} as a finite number, got {text!r}")
    return value


def _integer(text: str, what: str, spec: str) -> int:
    try:
        return int(text, 0)
    except ValueError:
        raise InjectionError(f"{spec!r}: expected {what} as an integer (0x... for hex), got "
                             f"{text!r}") from None


def _start(rest: str, text: str) -> tuple[float, str]:
    """``TIME[:ARGS]``: the start time (>= 0 s) and the arguments' text."""
    time_text, _, args_text = rest.partition(":")
    time_s = _number(time_text, "the start time in s", text)
    if time_s < 0:
        raise InjectionError(f"{text!r}: the start time must be >= 0 s, got {time_s:g}")
    return time_s, args_text


def _parse_node_fault(text: str, kind: str, target: str, rest: str) -> Injection:
    """``KIND:NODE@TIME[:ARGS]`` of a CANopen device's fault."""
    if not target.isidentifier():
        raise InjectionError(f"{text!r}: {kind} takes a node of the CANopen profile as its "
                             f"target (e.g. valve1), got {target!r}")
    time_s, args_text = _start(rest, text)
    positional = NODE_KINDS[kind]
    given = None
    subindex, code = 0, SDO_ABORT_CODE
    for arg in filter(None, (a.strip() for a in args_text.split(","))):
        key, eq, val = arg.partition("=")
        if eq and kind == "sdo_abort" and key == "sub":
            subindex = _integer(val, "the sub-index", text)
            if not 0 <= subindex <= 0xFF:
                raise InjectionError(f"{text!r}: sub= must be 0..255, got {subindex}")
        elif eq and kind == "sdo_abort" and key == "code":
            code = _integer(val, "the abort code", text)
            if not 0 < code <= 0xFFFFFFFF:
                raise InjectionError(f"{text!r}: code= must be a 32-bit abort code, got "
                                     f"{val!r}")
        elif eq:
            known = "sub, code" if kind == "sdo_abort" else "none: a device's fault lasts"
            raise InjectionError(f"{text!r}: unknown argument {key!r} (known: {known})")
        elif positional is None or given is not None:
            raise InjectionError(f"{text!r}: unexpected argument {arg!r}")
        else:
            given = arg
    if positional is not None and given is None:
        raise InjectionError(f"{text!r}: {kind} needs an argument: {positional}")
    value = math.nan
    if given is not None:
        number = _integer(given, positional or "", text)
        limit = 0xFFFF if kind in ("emcy", "sdo_abort") else 0xFFFFFFFF
        if not 0 < number <= limit:
            raise InjectionError(f"{text!r}: expected {positional}, got {given!r}")
        value = float(number)
    return Injection(kind=kind, target=target, time_s=time_s, value=value, spec=text,
                     subindex=subindex, code=code)


def parse_injection(spec: object) -> Injection:
    """One ``KIND:TARGET@TIME[:ARGS]`` spec; InjectionError says what is wrong."""
    if not isinstance(spec, str) or not spec.strip():
        raise InjectionError(f"expected a string KIND:TARGET@TIME[:ARGS], got {spec!r}")
    text = spec.strip()
    kind, sep, rest = text.partition(":")
    if not sep or "@" not in rest:
        raise InjectionError(f"{text!r}: expected KIND:TARGET@TIME[:ARGS], e.g. "
                             "drop:position1@2.0")
    if kind not in KINDS:
        raise InjectionError(f"{text!r}: unknown kind {kind!r} (known: {', '.join(KINDS)})")
    targets, positional = KINDS[kind]
    target, _, rest = rest.partition("@")
    if kind in NODE_KINDS:
        return _parse_node_fault(text, kind, target, rest)
    if target not in targets:
        raise InjectionError(f"{text!r}: {kind} takes a target among {', '.join(targets)}, "
                             f"got {target!r}")
    time_s, args_text = _start(rest, text)
    duration_s = math.inf
    value = math.nan
    mode = "run" if kind == "freeze" else ""
    given = None
    for arg in filter(None, (a.strip() for a in args_text.split(","))):
        key, eq, val = arg.partition("=")
        if eq and key == "for":
            duration_s = _number(val, "a duration in s", text)
            if duration_s <= 0:
                raise InjectionError(f"{text!r}: for= must be > 0 s, got {duration_s:g}")
        elif eq and key == "counter" and kind == "freeze":
            if val not in ("run", "stop"):
                raise InjectionError(f"{text!r}: counter= must be run or stop, got {val!r}")
            mode = val
        elif eq:
            known = "for" + (", counter" if kind == "freeze" else "")
            raise InjectionError(f"{text!r}: unknown argument {key!r} (known: {known})")
        elif positional is None or given is not None:
            raise InjectionError(f"{text!r}: unexpected argument {arg!r}")
        else:
            given = arg
    if positional is not None and given is None and kind != "error_frames":
        raise InjectionError(f"{text!r}: {kind} needs an argument: {positional}")
    if kind == "corrupt":
        if given not in CORRUPT_MODES:
            raise InjectionError(f"{text!r}: corrupt takes dlc or range, got {given!r}")
        mode = given
    elif given is not None:
        value = _number(given, positional, text)
        if kind == "scale" and value == 0:
            raise InjectionError(f"{text!r}: {positional} must not be 0 (a dead sensor: "
                                 f"freeze:{target} or drop:{target})")
        if kind in ("noise", "delay", "error_frames") and value <= 0:
            raise InjectionError(f"{text!r}: {positional} must be > 0, got {value:g}")
        if kind == "delay" and value > MAX_DELAY_S:
            raise InjectionError(f"{text!r}: {positional} must be <= {MAX_DELAY_S:g} s (a frame "
                                 f"that late is a dropped one: drop:{target}), got {value:g}")
        limit = max_error_frames_per_s(MAX_BITRATE_BIT_S)
        if kind == "error_frames" and value > limit:
            raise InjectionError(f"{text!r}: {positional} must be <= {limit:.0f} (a bus at "
                                 f"{MAX_BITRATE_BIT_S / 1e6:g} Mbit/s carries no more), got "
                                 f"{value:g}")
    if kind == "error_frames" and given is None:
        value = 100.0
    return Injection(kind=kind, target=target, time_s=time_s, duration_s=duration_s,
                     value=value, mode=mode, spec=text)
