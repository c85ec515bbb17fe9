"""Frame codecs compiled from the DBC: fast encode/decode of the control cycle's frames.

The DBC (``config/ehs.dbc``) is parsed once with cantools; each message becomes a
:class:`FrameCodec` holding, per signal, the shift, mask, sign and scaling needed to move
between the frame's bytes and physical values with one integer conversion per frame. That
is several times faster than cantools' general encoder and keeps the DBC the single source
of the layout: change the file and the codec follows.

Both byte orders are supported (Intel/little-endian and Motorola/big-endian, as DBC files
number them). Physical values outside the DBC's [minimum, maximum] are never wrapped:
encoding saturates them and flags the signal, decoding flags them for rejection.
"""

from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass
from pathlib import Path

import cantools
from cantools.database.can import Database, Message, Node, Signal
from cantools.database.conversion import BaseConversion

from ehs_rt import signals
from ehs_rt.config.schema import (
    EHS_PROFILE,
    SYNC_OVERFLOW_MAX,
    SYNC_OVERFLOW_MIN,
    CanopenProfile,
    CanopenStatusConfig,
    Config,
    PdoConfig,
)
from ehs_rt.safety import CAUSE_BY_CODE

# cantools warns through the logging module ("Overwriting message ... identical masked frame
# ids") while it parses a DBC, and with no handler configured Python prints that on stderr
# (twice, in check-config). The frame map reports the same defect as a problem of its own
# ("messages A and B share the number ..."): this handler keeps the library's line out of
# the commands' output; a program that configures logging still gets it through its own.
logging.getLogger("cantools").addHandler(logging.NullHandler())


class FrameMapError(ValueError):
    """The DBC cannot serve as ehs-rt's frame map (missing message or signal, bad layout)."""


@dataclass(frozen=True)
class SignalCodec:
    name: str
    unit: str
    shift: int  # position of the signal's least significant bit in the frame integer
    length_bits: int
    signed: bool
    scale: float
    offset: float
    minimum: float  # physical range from the DBC
    maximum: float
    raw_min: int  # integer range that the physical range and the bit length both allow
    raw_max: int

    @property
    def mask(self) -> int:
        return (1 << self.length_bits) - 1


def _signal_codec(sig: cantools.database.can.Signal, frame_bytes: int) -> SignalCodec:
    if sig.is_float:
        raise FrameMapError(f"signal {sig.name} is a float (SIG_VALTYPE_); ehs-rt's codec "
                            "reads integer signals with scale and offset only")
    if sig.is_multiplexer or sig.multiplexer_ids:
        raise FrameMapError(f"signal {sig.name} is multiplexed; ehs-rt's frames are not")
    length = sig.length
    if sig.byte_order == "little_endian":
        shift = sig.start
    else:
        # Motorola: sig.start is the MSB in DBC "sawtooth" numbering (byte * 8 + bit in
        # byte). Reading the frame as one big-endian integer makes the bits contiguous.
        byte, bit = divmod(sig.start, 8)
        shift = (frame_bytes - 1 - byte) * 8 + bit - length + 1
    if shift < 0 or shift + length > 8 * frame_bytes:
        raise FrameMapError(f"signal {sig.name} does not fit in its {frame_bytes}-byte frame")
    scale = float(sig.scale)
    offset = float(sig.offset)
    if scale == 0 or not (math.isfinite(scale) and math.isfinite(offset)):
        raise FrameMapError(f"signal {sig.name}: scale {sig.scale} and offset {sig.offset} "
                            "must be finite, the scale not 0")
    if sig.is_signed:
        type_min, type_max = -(1 << (length - 1)), (1 << (length - 1)) - 1
    else:
        type_min, type_max = 0, (1 << length) - 1
    minimum = float(sig.minimum) if sig.minimum is not None else type_min * scale + offset
    maximum = float(sig.maximum) if sig.maximum is not None else type_max * scale + offset
    if minimum > maximum:
        raise FrameMapError(f"signal {sig.name}: its minimum {minimum} is above its maximum "
                            f"{maximum}")
    lo, hi = sorted(((minimum - offset) / scale, (maximum - offset) / scale))
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise FrameMapError(f"signal {sig.name}: its range [{minimum}, {maximum}] with scale "
                            f"{scale} is not a finite range of raw values")
    raw_min = max(type_min, _ceil_near(lo))
    raw_max = min(type_max, _floor_near(hi))
    if raw_min > raw_max:
        raise FrameMapError(f"signal {sig.name}: its range [{minimum}, {maximum}] holds no "
                            f"value its {length} bits can carry")
    return SignalCodec(name=sig.name, unit=sig.unit or "", shift=shift, length_bits=length,
                       signed=bool(sig.is_signed), scale=scale, offset=offset,
                       minimum=minimum, maximum=maximum, raw_min=raw_min, raw_max=raw_max)


def _near_integer(x: float) -> int | None:
    """The integer x is, up to float rounding of a decimal scale and range (range - offset
    cancels digits: [-40|-39.999999] at scale 1e-6 gives 0.9999999975), or None."""
    n = round(x)
    return n if abs(x - n) <= 1e-6 + 1e-12 * abs(x) else None


def _ceil_near(x: float) -> int:
    n = _near_integer(x)
    return n if n is not None else math.ceil(x)


def _floor_near(x: float) -> int:
    n = _near_integer(x)
    return n if n is not None else math.floor(x)


def _raw(s: SignalCodec, value: float) -> tuple[int, bool]:
    """The raw integer for a physical value, saturated to the signal's range, and whether it
    had to be: comparing before rounding keeps inf and huge values from overflowing."""
    if value != value:  # NaN: the in-range value closest to 0
        return min(max(round(-s.offset / s.scale), s.raw_min), s.raw_max), True
    r = (value - s.offset) / s.scale
    if r < s.raw_min - 0.5:
        return s.raw_min, True
    if r > s.raw_max + 0.5:
        return s.raw_max, True
    raw = round(r)
    if raw < s.raw_min:
        return s.raw_min, True
    if raw > s.raw_max:
        return s.raw_max, True
    return raw, False


class FrameCodec:
    """Encode and decode one message of the frame map.

    ``decode(data, out)`` writes the physical values into ``out[0:n]`` in signal order
    and returns a bit set of the signals that were out of their DBC range (bit i = signal i);
    ``encode(values, out)`` writes the frame into the bytearray ``out`` and returns the bit
    set of the signals it had to saturate (NaN counts as saturated and encodes as the
    in-range value closest to 0).
    """

    def __init__(self, message: cantools.database.can.Message):
        self.name = message.name
        self.frame_id = message.frame_id
        self.is_extended = bool(message.is_extended_frame)
        self.dlc = message.length
        self.big_endian = False
        orders = {s.byte_order for s in message.signals}
        if len(orders) > 1:
            raise FrameMapError(f"message {self.name} mixes byte orders; ehs-rt's codec "
                                "needs one order per frame")
        self.big_endian = orders == {"big_endian"}
        self.signals = tuple(_signal_codec(s, self.dlc) for s in message.signals)
        self.index = {s.name: i for i, s in enumerate(self.signals)}
        self._byteorder = "big" if self.big_endian else "little"
        # Plain tuples for the hot path: attribute lookups cost more than the arithmetic.
        self._dec = tuple((s.shift, s.mask, s.signed, 1 << (s.length_bits - 1), 1 << s.length_bits,
                           s.scale, s.offset, s.raw_min, s.raw_max) for s in self.signals)
        self._enc = tuple((s.shift, s.mask, s) for s in self.signals)
        # GenMsgCycleTime, ms: a number only where the DBC defines the attribute as one, and
        # a plausible one (compared before dividing: an int of 1E999 has no float).
        cycle_time = message.cycle_time
        self.cycle_time_s = (cycle_time / 1000.0 if isinstance(cycle_time, int | float)
                             and 0 < cycle_time <= MAX_CYCLE_TIME_MS else None)

    def __repr__(self) -> str:
        return f"FrameCodec({self.name}, 0x{self.frame_id:03X}, dlc={self.dlc})"

    def signal(self, name: str) -> int:
        try:
            return self.index[name]
        except KeyError:
            raise FrameMapError(f"message {self.name} has no signal {name!r} "
                                f"(has: {', '.join(self.index)})") from None

    def decode(self, data: bytes | bytearray | memoryview, out: list[float]) -> int:
        v = int.from_bytes(data, self._byteorder)
        flags = 0
        for i, (shift, mask, signed, sign_bit, span, scale, offset, rmin, rmax) in enumerate(
                self._dec):
            raw = (v >> shift) & mask
            if signed and raw & sign_bit:
                raw -= span
            if raw < rmin or raw > rmax:
                flags |= 1 << i
            out[i] = raw * scale + offset
        return flags

    def encode(self, values: list[float] | tuple[float, ...], out: bytearray) -> int:
        v = 0
        flags = 0
        for i, (shift, mask, sig) in enumerate(self._enc):
            x = values[i]
            r = (x - sig.offset) / sig.scale
            if sig.raw_min <= r <= sig.raw_max:  # the common case: in range, finite
                raw = round(r)
            else:
                raw, saturated = _raw(sig, x)
                if saturated:
                    flags |= 1 << i
            v |= (raw & mask) << shift
        out[:] = v.to_bytes(self.dlc, self._byteorder)
        return flags

    def quantize(self, index: int, value: float) -> float:
        """The physical value that encoding then decoding ``value`` gives (saturated)."""
        s = self.signals[index]
        return _raw(s, value)[0] * s.scale + s.offset


# The messages ehs-rt needs, by role, with the signals each must carry (in any order). A
# Counter signal is optional in each (a standard CANopen device sends none): with one, a
# sensor's counter is locked to the SYNC count; without, a frame counts for the SYNC it
# follows, inside the receive window (drivers/frame_kernel.py).
REQUIRED = {
    "SYNC": (),  # DLC 0, or with a Counter signal
    "AXIS1_POSITION": ("Position",),
    "AXIS2_POSITION": ("Position",),
    "AXIS1_PRESSURE": ("PressureCap", "PressureRod"),
    "AXIS2_PRESSURE": ("PressureCap", "PressureRod"),
    "LOADCELL_FORCE": ("Force",),
    "AXIS1_VALVE": ("Command",),
    "AXIS2_VALVE": ("Command",),
}
# The ehs profile's heartbeats; any message named *_HEARTBEAT is one (FrameMap.heartbeats).
HEARTBEATS = ("AXIS1_HEARTBEAT", "AXIS2_HEARTBEAT", "LOADCELL_HEARTBEAT")
HEARTBEAT_SUFFIX = "_HEARTBEAT"
CONTROLLER = "CONTROLLER"  # the node that sends SYNC and the valve frames
SENSOR_FRAMES = ("AXIS1_POSITION", "AXIS2_POSITION", "AXIS1_PRESSURE", "AXIS2_PRESSURE",
                 "LOADCELL_FORCE")
# Which Measurements slot (ehs_rt.signals) each signal of each sensor frame carries, in
# SENSOR_FRAMES order. Velocity is optional: a frame map without it leaves its slot NaN.
SENSOR_SLOTS = {
    "AXIS1_POSITION": (("Position", signals.POSITION1_M), ("Velocity", signals.VELOCITY1_M_S)),
    "AXIS2_POSITION": (("Position", signals.POSITION2_M), ("Velocity", signals.VELOCITY2_M_S)),
    "AXIS1_PRESSURE": (("PressureCap", signals.P1_CYL1_PA), ("PressureRod", signals.P2_CYL1_PA)),
    "AXIS2_PRESSURE": (("PressureCap", signals.P1_CYL2_PA), ("PressureRod", signals.P2_CYL2_PA)),
    "LOADCELL_FORCE": (("Force", signals.FORCE_N),),
}
# A PLC's set-point frame (runtime.yaml setpoint.source: can), taken and checked as a sensor's
# (one per SYNC, its counter locked to the SYNC count, DBC range, one source); optional in
# the frame map, received only when the source is can.
SETPOINT_FRAME = "PLC_SETPOINT"
FRAME_SLOTS = {**SENSOR_SLOTS, SETPOINT_FRAME: (("Position", signals.SETPOINT_M),)}
VALVE_FRAMES = ("AXIS1_VALVE", "AXIS2_VALVE")
# Optional: the controller's status frame, sent every cycle (runtime state, the latched
# fault's cause code, the cycle counter), and each valve's controlword frame (a CiA 408
# RPDO of 0x6040), sent when the runtime enters its safe state (docs/canopen.md).
STATUS_FRAME = "CONTROLLER_STATUS"
CONTROLWORD_FRAMES = ("AXIS1_CONTROLWORD", "AXIS2_CONTROLWORD")
DEFAULT_DBC = Path(__file__).resolve().parents[1] / "config" / "ehs.dbc"
# SocketCAN error classes (linux/can/error.h): the class bits an error frame's ID carries.
CAN_ERR_PROT = 0x00000008  # protocol violation (an error frame on the bus)
CAN_ERR_BUSOFF = 0x00000040  # the controller went bus-off


MAX_FRAME_BYTES = 64  # CAN FD's largest frame: what the DBC parser is given at most
CLASSICAL_FRAME_BYTES = 8  # what the backends send and receive (no CAN FD)
COUNTER_MODULUS = 256  # the SYNC count and every frame counter run 0..255, then 0
MAX_CYCLE_TIME_MS = 3_600_000  # a GenMsgCycleTime above an hour is taken for none
_BO_LINE = re.compile(rb"^[ \t]*BO_[ \t]+\d+[ \t]+(\w+)[ \t]*:[ \t]*(\d+)", re.M)
_SG_LINE = re.compile(rb"^[ \t]*SG_[ \t]+(\w+)[^:\n]*:[ \t]*(\d+)[ \t]*\|[ \t]*(\d+)", re.M)


def _check_sizes(path: Path, text: bytes) -> None:
    """Refuse a message longer than a CAN frame, or a signal beyond one, before cantools
    reads the file: its checks build per-bit tables, and a DLC or bit length in the
    billions takes minutes and tens of GB (found by tests/test_fuzz.py)."""
    bits = 8 * MAX_FRAME_BYTES
    for m in _BO_LINE.finditer(text):
        if int(m[2]) > MAX_FRAME_BYTES:
            raise FrameMapError(f"{path}: message {m[1].decode(errors='replace')} has DLC "
                                f"{int(m[2])}; a CAN frame carries at most "
                                f"{MAX_FRAME_BYTES} bytes")
    for m in _SG_LINE.finditer(text):
        if int(m[2]) >= bits or int(m[3]) > bits:
            raise FrameMapError(f"{path}: signal {m[1].decode(errors='replace')} at bit "
                                f"{int(m[2])}, {int(m[3])} bits long, lies beyond a "
                                f"{MAX_FRAME_BYTES}-byte frame")


def _sync_counts(codec: FrameCodec) -> tuple[int, ...]:
    """The values a SYNC's Counter takes in turn: 1..N for a CiA 301 counter (object 0x1019,
    its range [1|N] with N from 2 to 240), else 0..255; () for a SYNC without one."""
    if "Counter" not in codec.index:
        return ()
    sig = codec.signals[codec.index["Counter"]]
    if (sig.scale == 1.0 and sig.offset == 0.0 and sig.raw_min == 1
            and SYNC_OVERFLOW_MIN <= sig.raw_max <= SYNC_OVERFLOW_MAX):
        return tuple(range(1, sig.raw_max + 1))
    return tuple(range(COUNTER_MODULUS))


def _counter_problem(codec: FrameCodec | None) -> str:
    """What keeps a message's Counter from counting as the SYNC count does, or ''. The
    backend locks each sensor's counter to the SYNC count modulo 256 and sends the valve
    counter 0..255 (drivers/frame_kernel.py): the signal must carry each of 0..255 as
    itself. A 4-bit counter saturates at 15 and a scale-2 one rounds odd counts, and the
    amplifier then rejects half its frames."""
    if codec is None or "Counter" not in codec.index:
        return ""
    sig = codec.signals[codec.index["Counter"]]
    if (sig.scale == 1.0 and sig.offset == 0.0 and sig.raw_min <= 0
            and sig.raw_max >= COUNTER_MODULUS - 1):
        return ""
    if codec.name == "SYNC" and _sync_counts(codec)[0] == 1:
        return ""
    cia = (f", or a CiA 301 SYNC counter 1 to N (range [1, N], N from {SYNC_OVERFLOW_MIN} "
           f"to {SYNC_OVERFLOW_MAX})" if codec.name == "SYNC" else "")
    return (f"message {codec.name} signal Counter: expected a counter that carries 0 to "
            f"{COUNTER_MODULUS - 1} as they are (scale 1, offset 0, at least 8 bits, its "
            f"range [0, {COUNTER_MODULUS - 1}] or wider){cia}, got {sig.length_bits} bits"
            f"{', signed' if sig.signed else ''}, scale {sig.scale:g}, offset {sig.offset:g}, "
            f"range [{sig.minimum:g}, {sig.maximum:g}]")


class FrameMap:
    """The whole frame map: every message of the DBC as a codec, by name and by ID.

    From a DBC file (the ehs profile), or from ``database`` (a profile's PDO mappings,
    :func:`profile_database`; ``dbc_path`` then names its source in messages). ``synchronous``:
    the valve frames an amplifier actuates at the next SYNC (CiA 301 RPDO types 0..240), not
    on reception.
    """

    def __init__(self, dbc_path: str | Path = DEFAULT_DBC, *,
                 database: cantools.database.can.Database | None = None,
                 synchronous: frozenset[str] = frozenset()):
        self.path = Path(dbc_path)
        self.synchronous = frozenset(synchronous)
        if database is not None:
            db = database
        else:
            try:
                _check_sizes(self.path, self.path.read_bytes())
                db = cantools.database.load_file(str(self.path), strict=True)
            except FileNotFoundError:
                raise FrameMapError(f"{self.path}: DBC file not found") from None
            except FrameMapError:
                raise
            except Exception as exc:  # cantools raises several parser error types
                raise FrameMapError(f"{self.path}: not a valid DBC file: {exc}") from None
        self.database = db
        # Which device sends (sensor frames, heartbeats) or receives (valve frames) each
        # message: the seam where a simulated node's NMT state decides what it sends.
        self.node_of: dict[str, str] = {}
        for message in db.messages:
            senders = [n for n in message.senders if n != CONTROLLER]
            receivers = [r for sig in message.signals for r in sig.receivers]
            if senders:
                self.node_of[message.name] = senders[0]
            elif message.senders == [CONTROLLER] and message.name != "SYNC" and receivers:
                self.node_of[message.name] = receivers[0]
        self.by_name: dict[str, FrameCodec] = {}
        self.by_id: dict[int, FrameCodec] = {}
        problems = []
        for message in db.messages:
            try:
                codec = FrameCodec(message)
            except FrameMapError as exc:
                problems.append(str(exc))
                continue
            if codec.frame_id in self.by_id:
                # 11- and 29-bit IDs of the same number would be told apart only by a flag
                # that every lookup would have to carry; one map keeps them distinct.
                problems.append(f"messages {self.by_id[codec.frame_id].name} and {codec.name} "
                                f"share the number 0x{codec.frame_id:X}")
                continue
            self.by_name[codec.name] = codec
            self.by_id[codec.frame_id] = codec
        for name, required in REQUIRED.items():
            codec = self.by_name.get(name)
            if codec is None:
                problems.append(f"message {name} is missing")
                continue
            for sig in required:
                if sig not in codec.index:
                    problems.append(f"message {name} has no signal {sig} "
                                    f"(has: {', '.join(codec.index) or 'none'})")
        for codec in self.by_name.values():
            if codec.dlc > CLASSICAL_FRAME_BYTES:
                problems.append(f"message {codec.name} has DLC {codec.dlc}; ehs-rt sends and "
                                f"receives classical CAN frames, at most "
                                f"{CLASSICAL_FRAME_BYTES} bytes")
        for name in REQUIRED:
            problem = _counter_problem(self.by_name.get(name))
            if problem:
                problems.append(problem)
        sync = self.by_name.get("SYNC")
        if sync is not None and sync.dlc and "Counter" not in sync.index:
            problems.append("message SYNC with data must carry a Counter signal")
        # The SYNC counter's values in turn (() without one): the backend sends them in order.
        self.sync_counts = _sync_counts(sync) if sync is not None else ()
        # HEARTBEATS first, in their order (the ehs profile's), then the others as defined.
        named = [n for n in self.by_name if n.endswith(HEARTBEAT_SUFFIX)]
        self.heartbeats = tuple(sorted(named, key=lambda n: (
            HEARTBEATS.index(n) if n in HEARTBEATS else len(HEARTBEATS))))
        for name in self.heartbeats:
            codec = self.by_name.get(name)
            if codec is not None and "State" not in codec.index:
                problems.append(f"message {name} has no signal State")
            elif codec is not None and not codec.cycle_time_s:
                problems.append(f"message {name} needs its period as the GenMsgCycleTime "
                                "attribute (ms)")
        status = self.by_name.get(STATUS_FRAME)
        if status is not None and not ("State" in status.index and (
                "FaultCode" in status.index or "Fault" in status.index)):
            problems.append(f"message {STATUS_FRAME} needs the signals State and FaultCode (or "
                            f"Fault), and may carry Cycle (has: "
                            f"{', '.join(status.index) or 'none'})")
        for name in CONTROLWORD_FRAMES:
            codec = self.by_name.get(name)
            if codec is not None and "Controlword" not in codec.index:
                problems.append(f"message {name} has no signal Controlword")
        if problems:
            raise FrameMapError(f"{self.path}: " + "; ".join(problems))

    def __getitem__(self, name: str) -> FrameCodec:
        return self.by_name[name]

    def heartbeat(self, name: str) -> FrameCodec | None:
        return self.by_name.get(name)

    def ids(self) -> list[int]:
        return sorted(self.by_id)


# --- a CANopen profile's frame map (hardware.yaml profile: NAME, config/NAME/profile.yaml) --

NMT_STATES = {0: "boot_up", 4: "stopped", 5: "operational", 127: "pre_operational"}


def _pdo_message(frame: PdoConfig, node: str) -> Message:
    """One of ehs-rt's frames as its PDO: each mapped object a little-endian signal in
    mapping order (CiA 301), scaled as the profile says; objects it names no signal for
    keep their raw value under the object's own name."""
    by_object = {(s.index, s.subindex): (name, s) for name, s in frame.signals.items()}
    counter = (frame.counter_index, frame.counter_subindex) if frame.counter_index else None
    receivers = [node] if frame.receive else [CONTROLLER]
    sigs = []
    start = 0
    for entry in frame.entries:
        key = (entry.index, entry.subindex)
        if entry.name == "dummy":
            start += entry.length_bits
            continue
        if key == counter:
            name, scale, offset, lo, hi, unit = "Counter", 1.0, 0.0, 0, COUNTER_MODULUS - 1, ""
        elif key in by_object:
            name, cfg = by_object[key]
            scale, offset, lo, hi, unit = (cfg.scale, cfg.offset, cfg.minimum, cfg.maximum,
                                           cfg.unit)
        else:
            name, scale, offset, unit = f"Object{entry.index:04X}_{entry.subindex}", 1.0, 0.0, ""
            lo = -(1 << (entry.length_bits - 1)) if entry.signed else 0
            hi = (1 << (entry.length_bits - (1 if entry.signed else 0))) - 1
        sigs.append(Signal(
            name, start, entry.length_bits, "little_endian", entry.signed,
            conversion=BaseConversion.factory(scale=scale, offset=offset),
            minimum=lo, maximum=hi, unit=unit, receivers=receivers,
            comment=f"0x{entry.index:04X} sub-index {entry.subindex}: {entry.name}"))
        start += entry.length_bits
    kind = "RPDO" if frame.receive else "TPDO"
    actuation = ("actuated at the next SYNC" if frame.synchronous else "actuated on reception"
                 ) if frame.receive else "sent on every SYNC"
    return Message(frame.cob_id, frame.name, (start + 7) // 8, sigs,
                   senders=[CONTROLLER if frame.receive else node],
                   is_extended_frame=frame.cob_id > 0x7FF,
                   comment=f"{kind}{frame.number} of node {frame.node_id} ({node}), "
                           f"transmission type {frame.transmission_type}: {actuation}.")


_STATUS_COMMENTS = {
    "State": "the runtime's state (ehs_rt.runtime.RuntimeState): 0 configured, 1 active, "
             "2 fault, 3 stopping",
    "FaultCode": "the latched fault's cause code (docs/safety.md), 0: none",
    "Cycle": "the control cycle, counting from 0 at the loop's start, modulo its bits",
}


def _status_message(status: CanopenStatusConfig, node_id: int, period_s: float) -> Message:
    """The controller's status PDO (profile.yaml controller.status): its signals by role,
    little-endian in the order given; FaultCode with the Cause names as its value table."""
    sigs = []
    start = 0
    for role, bits in status.signals.items():
        choices = ({code: name for code, name in CAUSE_BY_CODE.items()} | {0: "none"}
                   if role == "FaultCode" else None)
        sigs.append(Signal(role, start, bits, "little_endian", False,
                           conversion=BaseConversion.factory(scale=1, offset=0, choices=choices),
                           minimum=0, maximum=(1 << bits) - 1,
                           comment=_STATUS_COMMENTS[role]))
        start += bits
    cycle_ms = max(1, round(period_s * 1e3)) if period_s > 0 else None
    return Message(status.cob_id, STATUS_FRAME, (start + 7) // 8, sigs, senders=[CONTROLLER],
                   is_extended_frame=False, cycle_time=cycle_ms,
                   comment=f"The controller's status (node {node_id}), sent every cycle after "
                           "the valve set-points.")


def profile_database(profile: CanopenProfile, period_s: float = 0.0) -> Database:
    """The frame map of a CANopen profile as a cantools database: SYNC (with the CiA 301
    counter of 0x1019, or DLC 0), ehs-rt's frames as the nodes' PDOs, each node's heartbeat
    (0x700 + node ID) at its producer time, the controller's status frame (if the profile
    has one) every ``period_s`` (its GenMsgCycleTime, from which a monitor tells it lost).
    ``ehs-rt dbc`` writes it as a DBC."""
    overflow = profile.sync.counter_overflow
    sync_signals = [Signal("Counter", 0, 8, "little_endian", False,
                           conversion=BaseConversion.factory(scale=1, offset=0),
                           minimum=1, maximum=overflow,
                           receivers=list(profile.nodes),
                           comment="CiA 301 SYNC counter: 1 .. 0x1019's overflow value, then 1")
                    ] if overflow else []
    messages = [Message(profile.sync.cob_id, "SYNC", 1 if overflow else 0, sync_signals,
                        senders=[CONTROLLER],
                        comment="SYNC, sent by the controller at the start of every period.")]
    for frame in profile.frames.values():
        messages.append(_pdo_message(frame, frame.node))
    status = profile.controller.status if profile.controller is not None else None
    if status is not None:
        messages.append(_status_message(status, profile.controller.node_id, period_s))
    for name, node in profile.nodes.items():
        state = Signal("State", 0, 8, "little_endian", False,
                       conversion=BaseConversion.factory(scale=1, offset=0, choices=NMT_STATES),
                       minimum=0, maximum=127, receivers=[CONTROLLER])
        messages.append(Message(0x700 + node.node_id, f"{name.upper()}{HEARTBEAT_SUFFIX}", 1,
                                [state], senders=[name], cycle_time=profile.heartbeat_period_ms,
                                comment=f"NMT heartbeat of node {node.node_id} ({name}, "
                                        f"{Path(node.eds_path).name})."))
    nodes = [Node(CONTROLLER, comment="The ehs-rt controller: SYNC and the valve set-points.")]
    nodes += [Node(name, comment=f"Node {node.node_id}: {Path(node.eds_path).name}")
              for name, node in profile.nodes.items()]
    return Database(messages=messages, nodes=nodes, version="ehs-rt 1", strict=True)


def frame_map(config: Config) -> FrameMap:
    """The frame map of the config's profile: the DBC of ``dbc_file`` (ehs), or the PDO
    mappings of the profile's EDS files; the one way every command builds it."""
    hardware = config.hardware
    if hardware.profile == EHS_PROFILE or hardware.canopen is None:
        return FrameMap(config.dbc_path)
    profile = hardware.canopen
    try:
        database = profile_database(profile, config.period_s)
    except Exception as exc:  # cantools checks the layout as it builds (overlapping signals)
        raise FrameMapError(f"{profile.file}: cannot build the frame map: {exc}") from None
    synchronous = frozenset(f.name for f in profile.frames.values()
                            if f.receive and f.synchronous)
    return FrameMap(profile.file, database=database, synchronous=synchronous)
