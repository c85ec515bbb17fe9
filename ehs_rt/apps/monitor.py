"""``ehs-rt monitor``: a live terminal view of the control cycle's CAN traffic, listen-only.

The screen is a pure function of a state fed frame by frame::

    msg (python-can) -> MonitorState.update(msg) -> render(state) -> str

so the same code shows a live bus (:func:`listen`, on a python-can Bus of its own that never
sends), a recording replayed at its recorded speed or as fast as it reads (:func:`replay`),
and a test's frames without a terminal.

What it shows, decoded with the DBC (drivers/codec.py): both positions, the synchronization
error y1 - y2, the internal force of the load cell, both valve commands and the four chamber
pressures; per message the frames, the rate (Hz, over the last ``window_s``) and frames per
SYNC (over the SYNC intervals of that window), the missing frames (SYNC intervals in which a
sensor or valve message, expected once per SYNC, did not come), counter gaps (frames lost
between two that arrived) and repeats; the faults the bus shows (error frames by class,
bus-off; a heartbeat lost: none for 2.5 of its DBC period); and the bus load, bits per
second of the frames seen (drivers/busload.py's worst-case bits per frame) against the
bitrate of config/hardware.yaml.

Time is the frames' timestamps; ``sync_period_s`` counts it in SYNCs instead (k SYNCs =
k T), for lockstep recordings, whose timestamps are wall-clock and run faster than the
cycle they simulate (``--sync-clock``).
"""

from __future__ import annotations

import argparse
import io
import math
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import can
from can.io.canutils import CanutilsLogReader

from ehs_rt.apps.options import add_set_arg
from ehs_rt.config import Config, ConfigError, load_config
from ehs_rt.drivers.busload import bus_load, frame_bits_worst_case
from ehs_rt.drivers.can_backend import make_bus, open_advice
from ehs_rt.drivers.codec import (
    SENSOR_FRAMES,
    VALVE_FRAMES,
    FrameCodec,
    FrameMap,
    FrameMapError,
    frame_map,
)
from ehs_rt.hal import HardwareError

HEARTBEAT_LOST_PERIODS = 2.5  # a heartbeat is lost after this many of its DBC periods
DEFAULT_WINDOW_S = 1.0
DEFAULT_REFRESH_HZ = 4.0
CAN_ERR_FLAG = 0x20000000  # candump: an error frame's ID carries this flag and the class
# SocketCAN error classes (linux/can/error.h), as candump and python-can's socketcan give them.
ERROR_CLASSES = ((0x001, "tx_timeout"), (0x002, "lost_arbitration"), (0x004, "controller"),
                 (0x008, "protocol"), (0x010, "transceiver"), (0x020, "no_ack"),
                 (0x040, "bus_off"), (0x080, "bus_error"), (0x100, "restarted"))
VALUE_ROWS = (  # (message, signal) of the axis table: position, valve, cap, rod
    (("AXIS1_POSITION", "Position"), ("AXIS1_VALVE", "Command"),
     ("AXIS1_PRESSURE", "PressureCap"), ("AXIS1_PRESSURE", "PressureRod")),
    (("AXIS2_POSITION", "Position"), ("AXIS2_VALVE", "Command"),
     ("AXIS2_PRESSURE", "PressureCap"), ("AXIS2_PRESSURE", "PressureRod")),
)


def error_classes(error_class: int) -> list[str]:
    """The names of the class bits of an error frame's ID (``unknown`` when none is set:
    the .log and .asc writers of python-can do not keep the class)."""
    names = [name for bit, name in ERROR_CLASSES if error_class & bit]
    return names or ["unknown"]


@dataclass
class MessageStats:
    """What was seen of one DBC message."""

    codec: FrameCodec
    per_sync: bool  # expected once per SYNC (sensor and valve frames)
    frames: int = 0
    values: list[float] = field(default_factory=list)  # the last frame's, in signal order
    last_s: float = math.nan  # when the last frame came (the state's clock)
    last_sync: int = -1  # SYNCs seen when it came
    counter: int = -1  # the last frame's Counter
    counter_gaps: int = 0  # frames lost between two that arrived (counter jumps)
    counter_repeats: int = 0  # a frame with the same counter as the one before (stale)
    missing: int = 0  # SYNC intervals without this frame (per_sync messages)
    extra: int = 0  # SYNC intervals with more than one
    bad_dlc: int = 0
    out_of_range: int = 0
    in_interval: int = 0  # frames since the last SYNC

    def value(self, signal_name: str) -> float:
        i = self.codec.index.get(signal_name)
        return self.values[i] if i is not None and self.values else math.nan


class MonitorState:
    """Everything the screen shows, updated one frame at a time (:meth:`update`); ``tick``
    moves the clock on when no frame comes (a live bus gone quiet)."""

    def __init__(self, frame_map: FrameMap, bitrate_bit_s: float, *,
                 window_s: float = DEFAULT_WINDOW_S, sync_period_s: float | None = None,
                 rate_hz: float | None = None, source: str = ""):
        self.frame_map = frame_map
        self.bitrate_bit_s = float(bitrate_bit_s)
        self.window_s = float(window_s)
        self.sync_period_s = sync_period_s
        self.source = source
        expected = set(SENSOR_FRAMES) | set(VALVE_FRAMES)
        order = ["SYNC", *SENSOR_FRAMES, *VALVE_FRAMES, *frame_map.heartbeats]
        order += sorted(n for n in frame_map.by_name if n not in order)
        self.messages = {name: MessageStats(frame_map[name], name in expected)
                         for name in order if name in frame_map.by_name}
        self._by_id = {s.codec.frame_id: s for s in self.messages.values()}
        self._slot = {name: j for j, name in enumerate(self.messages)}
        self.heartbeats = tuple(n for n in frame_map.heartbeats if n in self.messages)
        self._choices = {n: frame_map.database.get_message_by_name(n)
                         .get_signal_by_name("State").choices or {} for n in self.heartbeats}
        self.sync_id = frame_map["SYNC"].frame_id
        self.expected_load = (bus_load(frame_map, rate_hz, bitrate_bit_s)
                              if rate_hz else None)
        self.frames = 0
        self.unknown: dict[int, int] = {}  # frames of IDs the DBC does not have, by ID
        self.syncs = 0
        self.error_frames = 0
        self.bus_off = 0
        self.errors_by_class: dict[str, int] = {}
        self.last_error_s = math.nan
        self.start_s = math.nan  # the first frame's time
        self.now_s = math.nan
        # The rate window: (time, message slot or -1, bits) of each frame, with running sums.
        self._window: deque[tuple[float, int, int]] = deque()
        self._window_frames = [0] * (len(self.messages) + 1)
        self._window_bits = 0
        # The last SYNC intervals inside the window: (start, frames per slot, bits).
        self._intervals: deque[tuple[float, list[int], int]] = deque()
        self._interval_sums = [0] * (len(self.messages) + 1)
        self._interval_bits_sum = 0
        self._open: list[int] = [0] * (len(self.messages) + 1)
        self._open_bits = 0
        self._open_start = math.nan

    # --- feeding ----------------------------------------------------------------------------
    def update(self, msg: can.Message) -> None:
        """One frame off the bus (or a recording)."""
        stats = self._by_id.get(msg.arbitration_id)
        if msg.is_error_frame:
            t = self._clock(msg)
            self.error_frames += 1
            for name in error_classes(msg.arbitration_id):
                self.errors_by_class[name] = self.errors_by_class.get(name, 0) + 1
            if msg.arbitration_id & 0x040:
                self.bus_off += 1
            self.last_error_s = t
            return  # a report of the CAN controller, not a frame on the wire
        if stats is not None and msg.is_extended_id != stats.codec.is_extended:
            stats = None
        if stats is not None and msg.arbitration_id == self.sync_id:
            self._close_interval()
            self.syncs += 1
        t = self._clock(msg)
        self.frames += 1
        bits = frame_bits_worst_case(min(msg.dlc, 8), msg.is_extended_id)
        slot = -1
        if stats is None:
            self.unknown[msg.arbitration_id] = self.unknown.get(msg.arbitration_id, 0) + 1
        else:
            slot = self._slot[stats.codec.name]
            self._receive(stats, msg, t)
        if stats is not None and msg.arbitration_id == self.sync_id:
            self._open_start = t
        self._open[slot] += 1
        self._open_bits += bits
        self._window.append((t, slot, bits))
        self._window_frames[slot] += 1
        self._window_bits += bits
        self._trim()

    def tick(self, now_s: float) -> None:
        """The time is now_s and nothing came (live, recorded clock): heartbeats age."""
        if self.sync_period_s is None and not now_s <= self.now_s:
            self.now_s = now_s
            self._trim()

    def _clock(self, msg: can.Message) -> float:
        if self.sync_period_s is not None:
            t = self.syncs * self.sync_period_s
        else:
            t = float(msg.timestamp)
        if math.isnan(self.start_s):
            self.start_s = t
        if not t <= self.now_s:  # also when now_s is NaN
            self.now_s = t
        return t

    def _receive(self, stats: MessageStats, msg: can.Message, t: float) -> None:
        codec = stats.codec
        stats.frames += 1
        stats.in_interval += 1
        stats.last_s = t
        stats.last_sync = self.syncs
        if msg.is_remote_frame or msg.dlc != codec.dlc or len(msg.data) != codec.dlc:
            stats.bad_dlc += 1
            return
        if not stats.values:
            stats.values = [math.nan] * len(codec.signals)
        if codec.decode(msg.data, stats.values):
            stats.out_of_range += 1
        i = codec.index.get("Counter")
        if i is not None:
            counter = int(stats.values[i])
            if stats.counter >= 0:
                step = (counter - stats.counter) & 0xFF
                if step == 0:
                    stats.counter_repeats += 1
                elif step > 1:
                    stats.counter_gaps += step - 1
            stats.counter = counter

    def _close_interval(self) -> None:
        """A SYNC came: the interval since the one before is complete."""
        first = self.syncs == 0  # what came before the first SYNC is no interval
        for stats in self.messages.values():
            if stats.per_sync and not first:
                if stats.in_interval == 0:
                    stats.missing += 1
                elif stats.in_interval > 1:
                    stats.extra += 1
            stats.in_interval = 0
        if first:
            self._open = [0] * len(self._open)
            self._open_bits = 0
            return
        self._intervals.append((self._open_start, self._open, self._open_bits))
        self._interval_sums = [a + b for a, b in zip(self._interval_sums, self._open,
                                                     strict=True)]
        self._interval_bits_sum += self._open_bits
        self._open = [0] * len(self._open)
        self._open_bits = 0

    def _trim(self) -> None:
        edge = self.now_s - self.window_s
        window = self._window
        while window and window[0][0] <= edge:
            _t, slot, bits = window.popleft()
            self._window_frames[slot] -= 1
            self._window_bits -= bits
        intervals = self._intervals
        while intervals and intervals[0][0] <= edge:
            _t, counts, bits = intervals.popleft()
            self._interval_sums = [a - b for a, b in zip(self._interval_sums, counts,
                                                         strict=True)]
            self._interval_bits_sum -= bits

    # --- what the screen reads ---------------------------------------------------------------
    @property
    def span_s(self) -> float:
        """The length of the rate window so far."""
        return min(self.window_s, self.now_s - self.start_s)

    def rate_hz(self, name: str) -> float:
        span = self.span_s
        if not span > 0:
            return math.nan
        return self._window_frames[self._slot[name]] / span

    def per_sync(self, name: str) -> float:
        """Frames of message ``name`` per SYNC, over the complete SYNC intervals in the
        window (1.0 for a sensor that answers every SYNC)."""
        n = len(self._intervals)
        return self._interval_sums[self._slot[name]] / n if n else math.nan

    @property
    def bits_per_s(self) -> float:
        span = self.span_s
        return self._window_bits / span if span > 0 else math.nan

    @property
    def bits_per_sync(self) -> float:
        n = len(self._intervals)
        return self._interval_bits_sum / n if n else math.nan

    def value(self, message: str, signal_name: str) -> float:
        stats = self.messages.get(message)
        return stats.value(signal_name) if stats is not None else math.nan

    def age_syncs(self, message: str) -> int | None:
        """SYNCs since the message last came (0: after the latest SYNC); None: never."""
        stats = self.messages.get(message)
        if stats is None or stats.last_sync < 0:
            return None
        return self.syncs - stats.last_sync

    def heartbeat_status(self, name: str) -> tuple[bool, str]:
        """(lost, text) for the heartbeat message ``name``."""
        stats = self.messages[name]
        limit_s = HEARTBEAT_LOST_PERIODS * stats.codec.cycle_time_s
        if stats.frames == 0:
            quiet = self.now_s - self.start_s
            return (quiet > limit_s, "never seen")
        quiet = self.now_s - stats.last_s
        state = stats.value("State")
        text = self._choices[name].get(int(state), f"state {state:g}") if state == state \
            else "?"
        return (quiet > limit_s, f"{text}, {quiet:.3f} s ago")


# --- the screen ------------------------------------------------------------------------------

def _num(value: float, fmt: str, width: int) -> str:
    return f"{format(value, fmt) if value == value else '-':>{width}}"


def _stale(state: MonitorState, message: str) -> str:
    age = state.age_syncs(message)
    return "" if age is None or age == 0 else "*"


def render(state: MonitorState) -> str:
    """The screen for ``state``, as plain text lines (no terminal control)."""
    clock = (f"SYNC clock, T = {state.sync_period_s * 1e3:g} ms" if state.sync_period_s
             else "recorded time")
    elapsed = state.now_s - state.start_s
    sync = state.messages.get("SYNC")
    sync_counter = f" (counter {sync.counter})" if sync is not None and sync.counter >= 0 \
        else ""
    lines = [f"ehs-rt monitor  {state.source}",
             f"t = {_num(elapsed, '.3f', 0)} s ({clock}), window {state.window_s:g} s; "
             f"frames {state.frames}, SYNC {state.syncs}{sync_counter}",
             "",
             f"{'':8}{'position / m':>14}{'valve / V':>12}{'P cap / MPa':>14}"
             f"{'P rod / MPa':>14}"]
    scale = (1.0, 1.0, 1e-6, 1e-6)
    fmts = (".6f", ".3f", ".3f", ".3f")
    widths = (14, 12, 14, 14)
    for axis, row in enumerate(VALUE_ROWS, start=1):
        cells = [_num(state.value(m, s) * k, f, w - 1) + (_stale(state, m) or " ")
                 for (m, s), k, f, w in zip(row, scale, fmts, widths, strict=True)]
        lines.append(f"axis {axis:<3}" + "".join(cells))
    y1 = state.value("AXIS1_POSITION", "Position")
    y2 = state.value("AXIS2_POSITION", "Position")
    same = state.age_syncs("AXIS1_POSITION") == state.age_syncs("AXIS2_POSITION")
    force = state.value("LOADCELL_FORCE", "Force")
    lines.append(f"sync error y1 - y2: {_num((y1 - y2) * 1e3, '+.3f', 0)} mm"
                 + ("" if same else " (y1, y2 of different SYNCs)")
                 + f"    internal force (load cell): {_num(force, '+.2f', 0)} N"
                 + _stale(state, "LOADCELL_FORCE"))
    lines.append("(* not in the latest SYNC interval: an older value)")
    lines += ["", f"{'message':<19}{'ID':>5}{'frames':>9}{'Hz':>9}{'/SYNC':>7}{'missing':>9}"
              f"{'gaps':>6}{'repeat':>7}{'age':>6}{'DLC!':>5}{'range!':>7}"]
    for name, s in state.messages.items():
        ident = f"{s.codec.frame_id:0{8 if s.codec.is_extended else 3}X}"
        age = state.age_syncs(name)
        lines.append(
            f"{name:<19}{ident:>5}{s.frames:>9}{_num(state.rate_hz(name), '.1f', 9)}"
            f"{_num(state.per_sync(name), '.3f', 7)}"
            f"{(s.missing if s.per_sync else '-'):>9}{s.counter_gaps:>6}{s.counter_repeats:>7}"
            f"{('-' if age is None else age):>6}{s.bad_dlc:>5}{s.out_of_range:>7}")
    if state.unknown:
        ids = ", ".join(f"{i:X} x{n}" for i, n in sorted(state.unknown.items())[:6])
        lines.append(f"not in the DBC: {sum(state.unknown.values())} frame(s): {ids}")
    lines.append("")
    hb = []
    for name in state.heartbeats:
        lost, text = state.heartbeat_status(name)
        label = name.removesuffix("_HEARTBEAT")
        hb.append(f"{label} LOST ({text})" if lost else f"{label} {text}")
    if state.heartbeats:
        period = state.messages[state.heartbeats[0]].codec.cycle_time_s
        lines.append(f"heartbeats (lost after {HEARTBEAT_LOST_PERIODS:g} x "
                     f"{period * 1e3:g} ms): " + "; ".join(hb))
    if state.error_frames:
        classes = ", ".join(f"{k} {v}" for k, v in sorted(state.errors_by_class.items()))
        lines.append(f"bus errors: {state.error_frames} error frame(s): {classes}; last at "
                     f"t = {state.last_error_s - state.start_s:.3f} s"
                     + ("   BUS-OFF" if state.bus_off else ""))
    else:
        lines.append("bus errors: none")
    load = state.bits_per_s
    percent = 100.0 * load / state.bitrate_bit_s if load == load else math.nan
    expected = (f"; the DBC's cycle at the configured rate: "
                f"{state.expected_load.percent:.1f} %" if state.expected_load else "")
    lines.append(f"bus load: {_num(load, '.0f', 0)} bit/s = {_num(percent, '.1f', 0)} % of "
                 f"{state.bitrate_bit_s / 1e3:g} kbit/s, {_num(state.bits_per_sync, '.0f', 0)}"
                 f" bits per SYNC{expected}")
    return "\n".join(lines)


class Screen:
    """Draws the rendered state: redrawn in place on a terminal (ANSI), appended as plain
    text blocks otherwise; ``once``: only the final screen."""

    def __init__(self, out: TextIO, refresh_hz: float = DEFAULT_REFRESH_HZ,
                 once: bool = False, tty: bool | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.out = out
        self.interval_s = 1.0 / refresh_hz
        self.once = once
        self.tty = out.isatty() if tty is None else tty
        self.clock = clock
        self.next_s = -math.inf
        self.draws = 0

    def due(self) -> bool:
        return not self.once and self.clock() >= self.next_s

    def draw(self, state: MonitorState) -> None:
        self.next_s = self.clock() + self.interval_s
        text = render(state)
        if self.tty:
            body = "".join(f"{line}\x1b[K\n" for line in text.splitlines())
            self.out.write(f"\x1b[?25l\x1b[H{body}\x1b[J")
        else:
            self.out.write(("\n" if self.draws else "") + text + "\n")
        self.out.flush()
        self.draws += 1

    def maybe_draw(self, state: MonitorState) -> None:
        if self.due():
            self.draw(state)

    def close(self, state: MonitorState) -> None:
        """The final screen (always drawn), and the cursor back on a terminal."""
        self.draw(state)
        if self.tty:
            self.out.write("\x1b[?25h")
            self.out.flush()


# --- sources ---------------------------------------------------------------------------------

def read_log(path: str | Path) -> Iterator[can.Message]:
    """The frames of a recording (.log candump, .asc, .blf: python-can's LogReader), except
    that a candump error frame keeps its error class: python-can reads only those with the
    bus-error bit as error frames, without the class, and takes any other (a bus-off,
    ``20000040#...``) for an extended data frame."""
    path = Path(path)
    if path.suffix.lower() != ".log":
        yield from can.LogReader(str(path))
        return
    with path.open() as f:
        for line in f:
            fields = line.split()
            if len(fields) < 3 or "#" not in fields[2]:
                continue
            ident, _, data = fields[2].partition("#")
            if len(ident) == 8 and int(ident, 16) & CAN_ERR_FLAG:
                yield can.Message(timestamp=float(fields[0].strip("()")), is_error_frame=True,
                                  arbitration_id=int(ident, 16) & ~CAN_ERR_FLAG & 0x1FFFFFFF,
                                  data=bytes.fromhex(data[:16]), channel=fields[1])
            else:
                yield from CanutilsLogReader(io.StringIO(line))


def replay(messages: Iterable[can.Message], state: MonitorState, screen: Screen,
           realtime: bool = True, stop: threading.Event | None = None,
           clock: Callable[[], float] = time.monotonic,
           sleep: Callable[[float], None] = time.sleep) -> MonitorState:
    """Feed recorded frames to ``state``: at their recorded pace (``realtime``), redrawing
    ``screen`` as it is due, or as fast as they read; the final screen at the end."""
    origin: tuple[float, float] | None = None
    for msg in messages:
        if stop is not None and stop.is_set():
            break
        if realtime:
            if origin is None:
                origin = (float(msg.timestamp), clock())
            while (wait := origin[1] + (msg.timestamp - origin[0]) - clock()) > 0:
                sleep(min(wait, screen.interval_s))
                screen.maybe_draw(state)
        state.update(msg)
        screen.maybe_draw(state)
    screen.close(state)
    return state


def listen(bus: can.BusABC, state: MonitorState, screen: Screen,
           duration_s: float | None = None, stop: threading.Event | None = None,
           clock: Callable[[], float] = time.monotonic,
           wall: Callable[[], float] = time.time) -> MonitorState:
    """Receive from ``bus`` (never sending) into ``state`` until ``duration_s`` has passed or
    ``stop`` is set; what is queued then is taken too, and the final screen drawn."""
    end_s = math.inf if duration_s is None else clock() + duration_s
    if state.sync_period_s is None and math.isnan(state.start_s):
        state.start_s = state.now_s = wall()  # rates and heartbeats count from here
    try:
        while not (stop is not None and stop.is_set()) and clock() < end_s:
            timeout = max(0.0, min(screen.interval_s, end_s - clock()))
            msg = bus.recv(timeout)
            if msg is not None:
                state.update(msg)
            else:
                state.tick(wall())
            screen.maybe_draw(state)
        while (msg := bus.recv(0.0)) is not None:
            state.update(msg)
    except KeyboardInterrupt:
        pass
    state.tick(wall())
    screen.close(state)
    return state


def open_listen_only(interface: str, channel: str) -> can.BusABC:
    """A python-can Bus of the monitor's own on ``channel``, receiving everything (the
    monitor never sends on it); a HardwareError with advice when it cannot be opened."""
    try:
        return make_bus(interface, channel)
    except OSError as exc:
        raise HardwareError(open_advice(interface, channel, exc,
                                        without_can="watch a recording: --replay FILE")) from exc
    except (can.CanError, ImportError, ValueError, TypeError) as exc:
        raise HardwareError(f"cannot open CAN bus {interface}:{channel}: {exc}") from exc


# --- the command -----------------------------------------------------------------------------

def new_state(args: argparse.Namespace, config: Config, source: str) -> MonitorState:
    """The state for the command line's DBC and clock and the config's bitrate and rate."""
    frames = FrameMap(args.dbc) if args.dbc else frame_map(config)
    return MonitorState(frames, config.hardware.bitrate_bit_s,
                        window_s=args.window,
                        sync_period_s=config.period_s if args.sync_clock else None,
                        rate_hz=config.runtime.rate_hz, source=source)


def cmd_monitor(args: argparse.Namespace) -> int:
    for flag, value in (("--refresh", args.refresh), ("--window", args.window)):
        if not value > 0:
            print(f"ehs-rt monitor: {flag} must be > 0, got {value:g}", file=sys.stderr)
            return 2
    stop = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        config = load_config(args.config, overrides=args.overrides)
        screen = Screen(sys.stdout, args.refresh, once=args.once)
        if args.replay:
            path = Path(args.replay)
            if not path.is_file():
                print(f"ehs-rt monitor: {path}: no such recording", file=sys.stderr)
                return 2
            replay(read_log(path), new_state(args, config, f"replay {path}"), screen,
                   realtime=not args.once, stop=stop)
            return 0
        channel = args.channel or config.hardware.channel
        state = new_state(args, config, f"{args.interface}:{channel} (listen-only)")
        bus = open_listen_only(args.interface, channel)
        try:
            duration = 1.0 if args.once and args.duration is None else args.duration
            listen(bus, state, screen, duration, stop)
        finally:
            bus.shutdown()
        return 0
    except (ConfigError, FrameMapError, HardwareError, OSError, ValueError) as exc:
        lines = exc.problems if isinstance(exc, ConfigError) else [f"ehs-rt monitor: {exc}"]
        print("\n".join(lines), file=sys.stderr)
        return 2
    finally:
        signal.signal(signal.SIGTERM, previous)


def register(subparsers: argparse._SubParsersAction) -> None:
    """``monitor`` on the ``ehs-rt`` subcommands."""
    p = subparsers.add_parser(
        "monitor", help="live view of the CAN bus, listen-only: positions, sync error, force, "
                        "commands, pressures, frame rates, missing frames, faults, bus load",
        description="Decodes the bus with the DBC and redraws a few times a second (plain "
                    "text when stdout is not a terminal). It never sends.")
    p.add_argument("--interface", default="socketcan",
                   help="python-can interface (default: socketcan)")
    p.add_argument("--channel", default=None,
                   help="CAN channel, e.g. can0 (default: config/hardware.yaml)")
    p.add_argument("--config", metavar="DIR", default=None,
                   help="config directory: bitrate, rate, DBC (default: built-in)")
    add_set_arg(p)
    p.add_argument("--dbc", metavar="FILE", default=None,
                   help="frame map (default: the config's dbc_file)")
    p.add_argument("--refresh", type=float, default=DEFAULT_REFRESH_HZ, metavar="HZ",
                   help=f"redraws per second (default: {DEFAULT_REFRESH_HZ:g})")
    p.add_argument("--window", type=float, default=DEFAULT_WINDOW_S, metavar="S",
                   help="rates and bus load over the last S seconds (default: 1)")
    p.add_argument("--replay", metavar="FILE", default=None,
                   help="a recording (.log candump, .asc, .blf; ehs-rt run --record) at its "
                        "recorded speed instead of the bus")
    p.add_argument("--once", action="store_true",
                   help="print one screen at the end: a replay as fast as it reads, a live "
                        "bus after --duration (default 1 s)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="listen this long, then print the final screen and exit")
    p.add_argument("--sync-clock", action="store_true",
                   help="count time in SYNCs x the configured period (lockstep recordings, "
                        "whose timestamps are wall-clock)")
    p.set_defaults(func=cmd_monitor)
