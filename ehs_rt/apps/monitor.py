"""``ehs-rt monitor``: a live terminal view of the control cycle's CAN traffic, listen-only.

The screen is a pure function of a state fed frame by frame::

    msg (python-can) -> MonitorState.update(msg) -> screen_lines(state, width, height)

so the same code shows a live bus (:func:`listen`, on a python-can Bus of its own that never
sends), a recording replayed at its recorded speed (paused, faster, slower) or as fast as it
reads (:func:`replay`), and a test's frames without a terminal. :func:`screen_lines` gives
lines of (text, style name) segments laid out for the terminal's size: a compact layout that
fits 80 x 24 and a wide one when there is room; :func:`render` is their plain text. On a
terminal, ``monitor_screen.TerminalScreen`` (rich, the optional ``monitor`` extra) draws them
in colour and reads the keys; anywhere else :class:`Screen` prints plain text.

What it shows, decoded with the DBC (drivers/codec.py): both positions, the synchronization
error y1 - y2 and the internal force of the load cell, each with a sparkline of the last
``trend_s``, both valve commands and the four chamber pressures; per message the frames, the
rate (Hz, over the last ``window_s``) and frames per SYNC (over the SYNC intervals of that
window), the missing frames (SYNC intervals in which a sensor or valve message, expected once
per SYNC, did not come), counter gaps (frames lost between two that arrived) and repeats, and
each row's status (missing, stale, never seen, lost); the faults the bus shows (error frames
by class, bus-off; a heartbeat lost: none for 2.5 of its DBC period); the controller's own
state and fault cause when the frame map has a status frame of the controller's
(:data:`STATUS_STATE_SIGNALS`, :data:`STATUS_FAULT_SIGNALS`) and its NMT state when it has a
heartbeat of the controller's; and the bus load, bits per second of the frames seen
(drivers/busload.py's worst-case bits per frame) against the bitrate of config/hardware.yaml.

Time is the frames' timestamps; ``sync_period_s`` counts it in SYNCs instead (k SYNCs =
k T), for lockstep recordings, whose timestamps are wall-clock and run faster than the
cycle they simulate: a replay finds them (:func:`recorded_pace`) and plays them on the SYNC
clock unless told otherwise (``--clock``).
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
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path
from typing import Protocol, TextIO

import can
from can.io.canutils import CanutilsLogReader

from ehs_rt.apps.options import add_set_arg
from ehs_rt.config import Config, ConfigError, load_config
from ehs_rt.drivers.busload import bus_load, frame_bits_worst_case
from ehs_rt.drivers.can_backend import make_bus, open_advice
from ehs_rt.drivers.codec import (
    CONTROLLER,
    SENSOR_FRAMES,
    VALVE_FRAMES,
    FrameCodec,
    FrameMap,
    FrameMapError,
    frame_map,
)
from ehs_rt.drivers.recorder import recording_parts
from ehs_rt.hal import HardwareError
from ehs_rt.runtime import STATE_NAMES
from ehs_rt.safety import CAUSE_BY_CODE

HEARTBEAT_LOST_PERIODS = 2.5  # a heartbeat (or status frame) is lost after this many periods
DEFAULT_WINDOW_S = 1.0
DEFAULT_REFRESH_HZ = 4.0
DEFAULT_TREND_S = 10.0  # the sparklines' span
TREND_MAX_SAMPLES = 100_000  # one a SYNC: bounds the memory of a lockstep replay's trend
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
# A status frame of the controller's: a message the CONTROLLER node sends (other than SYNC
# and the valve frames) with one of these signals: its runtime state (RuntimeState codes, or
# the DBC's value table) and its latched fault (the Cause codes of ehs_rt.safety, 0 none).
STATUS_STATE_SIGNALS = ("State",)
STATUS_FAULT_SIGNALS = ("Fault", "FaultCode")
# A recording whose SYNCs came faster than this many times the configured rate, or whose
# frames would load the bus beyond its bitrate, was not recorded in real time (lockstep).
LOCKSTEP_RATE_FACTOR = 1.5
PACE_SYNCS = 256  # SYNCs at the start of a recording that measure its pace
SPEEDS = (1 / 16, 64.0)  # the replay's slowest and fastest speed (+ doubles, - halves)
# Layouts: the wide one from this size on, else the compact one (made to fit 80 x 24).
WIDE_MIN_COLUMNS, WIDE_MIN_LINES = 110, 36
SPARK = "▁▂▃▄▅▆▇█"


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
    repeating: bool = False  # the last frame repeated the counter of the one before
    missing: int = 0  # SYNC intervals without this frame (per_sync messages)
    extra: int = 0  # SYNC intervals with more than one
    bad_dlc: int = 0
    out_of_range: int = 0
    last_bad: str = ""  # what was wrong with the last frame ("DLC", "range"), or ""
    in_interval: int = 0  # frames since the last SYNC

    def value(self, signal_name: str) -> float:
        i = self.codec.index.get(signal_name)
        return self.values[i] if i is not None and self.values else math.nan


@dataclass
class Playback:
    """What the keys change (``key``): a replay's pause and speed; quit, live or replay.
    ``keys``: the keys work (a terminal on stdin), so the screen names them."""

    replay: bool
    speed: float = 1.0
    paused: bool = False
    quit: bool = False
    ended: bool = False  # the recording has been read to its end
    keys: bool = False

    def key(self, ch: str) -> bool:
        """One key; True when it changed something."""
        if len(ch) != 1:
            return False
        if ch in "qQ":
            self.quit = True
        elif not self.replay:
            return False
        elif ch == " ":
            self.paused = not self.paused
        elif ch in "+=":  # '=' is '+' without shift on most keyboards
            self.speed = min(SPEEDS[1], self.speed * 2.0)
        elif ch in "-_":
            self.speed = max(SPEEDS[0], self.speed / 2.0)
        else:
            return False
        return True


class MonitorState:
    """Everything the screen shows, updated one frame at a time (:meth:`update`); ``tick``
    moves the clock on when no frame comes (a live bus gone quiet)."""

    def __init__(self, frame_map: FrameMap, bitrate_bit_s: float, *,
                 window_s: float = DEFAULT_WINDOW_S, sync_period_s: float | None = None,
                 rate_hz: float | None = None, source: str = "",
                 trend_s: float = DEFAULT_TREND_S):
        self.frame_map = frame_map
        self.bitrate_bit_s = float(bitrate_bit_s)
        self.window_s = float(window_s)
        self.sync_period_s = sync_period_s
        self.source = source
        self.trend_s = float(trend_s)
        self.configured_rate_hz = rate_hz
        # A lockstep recording's pace, when a replay plays it on the SYNC clock (a note).
        self.lockstep: RecordedPace | None = None
        self.playback: Playback | None = None  # the keys' state, when they are read
        expected = set(SENSOR_FRAMES) | set(VALVE_FRAMES)
        order = ["SYNC", *SENSOR_FRAMES, *VALVE_FRAMES, *frame_map.heartbeats]
        order += sorted(n for n in frame_map.by_name if n not in order)
        self.messages = {name: MessageStats(frame_map[name], name in expected)
                         for name in order if name in frame_map.by_name}
        self._by_id = {s.codec.frame_id: s for s in self.messages.values()}
        self._slot = {name: j for j, name in enumerate(self.messages)}
        self.heartbeats = tuple(n for n in frame_map.heartbeats if n in self.messages)
        db = frame_map.database
        self._choices = {n: db.get_message_by_name(n).get_signal_by_name("State").choices
                         or {} for n in self.heartbeats}
        # The controller's own: a heartbeat it sends, a status frame (state, fault cause).
        senders = {m.name: m.senders or [] for m in db.messages}
        self.controller_heartbeat = next(
            (n for n in self.heartbeats if CONTROLLER in senders.get(n, [])), None)
        self.controller_status = next(
            (n for n, s in self.messages.items()
             if n != "SYNC" and n not in VALVE_FRAMES and n not in self.heartbeats
             and CONTROLLER in senders.get(n, [])
             and any(x in s.codec.index for x in STATUS_STATE_SIGNALS + STATUS_FAULT_SIGNALS)),
            None)
        self._status_choices: dict[str, dict] = {}
        if self.controller_status:
            message = db.get_message_by_name(self.controller_status)
            self._status_choices = {sig.name: sig.choices or {} for sig in message.signals}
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
        # One sample a SYNC interval: (start, y1 - y2 / m, force / N), NaN where a frame of
        # that interval did not come: the sparklines.
        self.trend: deque[tuple[float, float, float]] = deque(maxlen=TREND_MAX_SAMPLES)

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

    def is_sync(self, msg: can.Message) -> bool:
        return (msg.arbitration_id == self.sync_id and not msg.is_error_frame
                and msg.is_extended_id == self.messages["SYNC"].codec.is_extended)

    def time_of(self, msg: can.Message) -> float:
        """The time the state's clock gives ``msg`` when it comes next (without taking it)."""
        if self.sync_period_s is not None:
            return (self.syncs + self.is_sync(msg)) * self.sync_period_s
        return float(msg.timestamp)

    def _clock(self, msg: can.Message) -> float:
        t = self.syncs * self.sync_period_s if self.sync_period_s is not None \
            else float(msg.timestamp)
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
        stats.last_bad = ""
        if msg.is_remote_frame or msg.dlc != codec.dlc or len(msg.data) != codec.dlc:
            stats.bad_dlc += 1
            stats.last_bad = "DLC"
            return
        if not stats.values:
            stats.values = [math.nan] * len(codec.signals)
        if codec.decode(msg.data, stats.values):
            stats.out_of_range += 1
            stats.last_bad = "range"
        i = codec.index.get("Counter")
        if i is not None:
            counter = int(stats.values[i])
            stats.repeating = False
            if stats.counter >= 0:
                step = (counter - stats.counter) & 0xFF
                if step == 0:
                    stats.counter_repeats += 1
                    stats.repeating = True
                elif step > 1:
                    stats.counter_gaps += step - 1
            stats.counter = counter

    def _close_interval(self) -> None:
        """A SYNC came: the interval since the one before is complete."""
        first = self.syncs == 0  # what came before the first SYNC is no interval
        if not first:
            self._sample_trend()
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

    def _sample_trend(self) -> None:
        """The closing interval's sync error and force (NaN where its frame did not come)."""
        def fresh(name: str, signal_name: str) -> float:
            s = self.messages.get(name)
            return s.value(signal_name) if s is not None and s.in_interval else math.nan

        y1 = fresh("AXIS1_POSITION", "Position")
        y2 = fresh("AXIS2_POSITION", "Position")
        self.trend.append((self._open_start, y1 - y2, fresh("LOADCELL_FORCE", "Force")))
        edge = self.now_s - self.trend_s
        while self.trend and self.trend[0][0] < edge:
            self.trend.popleft()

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

    def is_old(self, message: str) -> bool:
        """The message's value is older than the last complete SYNC interval: it did not
        come in it nor after the latest SYNC (its sender has stopped). A frame not yet in
        after the latest SYNC is not old: the screen may be drawn between SYNC and reply.
        In recorded time, also a sensor or valve value older than 2.5 configured periods:
        when SYNC itself stops, no interval closes to say so."""
        age = self.age_syncs(message)
        if age is None:
            return False
        if age >= 2:
            return True
        stats = self.messages[message]
        rate = self.configured_rate_hz
        return bool(self.sync_period_s is None and rate and stats.per_sync
                    and self.now_s - stats.last_s > HEARTBEAT_LOST_PERIODS / rate)

    def _quiet(self, stats: MessageStats) -> tuple[bool, float]:
        """(lost, seconds since it came): lost after 2.5 of its DBC period (never seen:
        counted from the first frame of all)."""
        limit_s = HEARTBEAT_LOST_PERIODS * stats.codec.cycle_time_s if \
            stats.codec.cycle_time_s else math.inf
        if stats.frames == 0:
            return (self.now_s - self.start_s > limit_s, math.nan)
        quiet = self.now_s - stats.last_s
        return (quiet > limit_s, quiet)

    def heartbeat(self, name: str) -> tuple[bool, str, float]:
        """(lost, NMT state or 'never seen', seconds since) of the heartbeat ``name``."""
        stats = self.messages[name]
        lost, quiet = self._quiet(stats)
        if stats.frames == 0:
            return (lost, "never seen", quiet)
        state = stats.value("State")
        text = self._choices[name].get(int(state), f"state {state:g}") if state == state \
            else "?"
        return (lost, str(text), quiet)

    def heartbeat_status(self, name: str) -> tuple[bool, str]:
        """(lost, text) for the heartbeat message ``name``."""
        lost, text, quiet = self.heartbeat(name)
        return (lost, text if quiet != quiet else f"{text}, {quiet:.3f} s ago")

    def controller(self) -> dict[str, object] | None:
        """The controller's own state from the bus, or None when the frame map carries
        none: ``state`` and ``fault`` (names) of its status frame, ``nmt`` of its heartbeat,
        ``lost`` (the status frame or the heartbeat), ``seen`` (anything of it came)."""
        if self.controller_status is None and self.controller_heartbeat is None:
            return None
        out: dict[str, object] = {"seen": False, "lost": False}
        if self.controller_heartbeat is not None:
            lost, nmt, _quiet = self.heartbeat(self.controller_heartbeat)
            out.update(nmt=nmt, lost=lost,
                       seen=self.messages[self.controller_heartbeat].frames > 0)
        name = self.controller_status
        if name is not None:
            stats = self.messages[name]
            lost, _quiet = self._quiet(stats)
            out["lost"] = bool(out["lost"]) or lost
            out["seen"] = bool(out["seen"]) or stats.frames > 0
            for sig in STATUS_STATE_SIGNALS:
                v = stats.value(sig)
                if v == v:
                    out["state"] = self._status_name(sig, v, STATE_NAMES)
            for sig in STATUS_FAULT_SIGNALS:
                v = stats.value(sig)
                if v == v:
                    out["fault_code"] = int(v)
                    out["fault"] = self._status_name(sig, v, CAUSE_BY_CODE) if int(v) else ""
        return out

    def _status_name(self, sig: str, value: float, names: Sequence[str] | dict) -> str:
        code = int(value)
        choice = self._status_choices.get(sig, {}).get(code)
        if choice is not None:
            return str(choice)
        if isinstance(names, dict):
            return names.get(code, f"code {code}")
        return names[code] if 0 <= code < len(names) else f"state {code}"

    def row_status(self, name: str) -> tuple[str, str]:
        """(text, style) of the message's row now: never seen, missing, lost, stale (a
        repeated counter), a bad last frame, or ok."""
        s = self.messages[name]
        if name in self.heartbeats:
            lost, text, _quiet = self.heartbeat(name)
            return ("LOST" if lost else text, "fault" if lost else
                    ("ok" if text == "operational" else "warn"))
        if s.frames == 0:
            return ("never seen", "missing" if s.per_sync or name == "SYNC" else "dim")
        if s.per_sync and self.is_old(name):
            return ("MISSING", "missing")
        if name == "SYNC" or not s.per_sync:
            lost, _quiet = self._quiet(s) if s.codec.cycle_time_s else (False, 0.0)
            if name == "SYNC" and self.sync_period_s is None and self.configured_rate_hz:
                lost = self.now_s - s.last_s > HEARTBEAT_LOST_PERIODS / self.configured_rate_hz
            if lost:
                return ("LOST" if name != "SYNC" else "MISSING", "missing")
        if s.repeating:
            return ("STALE", "stale")
        if s.last_bad:
            return (f"bad {s.last_bad}", "stale")
        return ("ok", "ok")


# --- the screen: lines of (text, style) segments ---------------------------------------------
# Styles by name (monitor_screen maps them to colours): title, head, ok, warn, stale, missing,
# fault, dim, note, paused.

Segment = tuple[str, str]
Line = list[Segment]


def _num(value: float, fmt: str, width: int) -> str:
    return f"{format(value, fmt) if value == value else '-':>{width}}"


def _width(line: Line) -> int:
    return sum(len(t) for t, _ in line)


def _fit(line: Line, width: int | None) -> Line:
    """The line cut to ``width`` columns, an ellipsis where it was cut."""
    if width is None or _width(line) <= width:
        return line
    out: Line = []
    room = width - 1
    for text, style in line:
        if room <= 0:
            break
        out.append((text[:room], style))
        room -= len(text[:room])
    out.append(("…", "dim"))
    return out


def _spread(left: Line, right: Line, width: int | None) -> Line:
    """``left`` and ``right`` on one line, ``right`` against the right edge (``left`` cut
    when both do not fit)."""
    if not right:
        return left
    if width is None:
        return [*left, ("  ", ""), *right]
    room = width - _width(right) - 2
    left = _fit(left, room) if room > 0 else []
    return [*left, (" " * (width - _width(left) - _width(right)), ""), *right]


def sparkline(samples: Iterable[tuple[float, float]], start_s: float, end_s: float,
              width: int) -> tuple[Line, float, float]:
    """(segments, min, max): ``samples`` (time, value), in ``width`` columns of equal time
    from ``start_s`` to ``end_s``, each the mean of its finite values on eight levels from
    the min to the max of those means; a column whose samples are all NaN is a red dot (the
    frame did not come), one without samples blank."""
    if width <= 0 or not end_s > start_s:
        return [], math.nan, math.nan
    sums = [0.0] * width
    counts = [0] * width
    seen = [False] * width
    scale = width / (end_s - start_s)
    for t, v in samples:
        i = int((t - start_s) * scale)
        if i < 0:
            continue
        i = min(i, width - 1)
        seen[i] = True
        if v == v:
            sums[i] += v
            counts[i] += 1
    means = [s / n if n else math.nan for s, n in zip(sums, counts, strict=True)]
    finite = [m for m in means if m == m]
    lo, hi = (min(finite), max(finite)) if finite else (math.nan, math.nan)
    line: Line = []
    for m, was in zip(means, seen, strict=True):
        if m == m:
            level = 0 if not hi > lo else min(7, int((m - lo) / (hi - lo) * 8))
            text, style = SPARK[level], "trend"
        else:
            text, style = ("·", "missing") if was else (" ", "")
        if line and line[-1][1] == style:
            line[-1] = (line[-1][0] + text, style)
        else:
            line.append((text, style))
    return line, lo, hi


def _trend_line(state: MonitorState, label: Line, value: Line, tail: Line, column: int,
                unit: str, scale: float, fmt: str, spark_w: int) -> Line:
    """``label value``, the sparkline of trend column ``column`` in ``spark_w`` columns
    with its range, then ``tail``."""
    end = state.now_s
    spark, lo, hi = sparkline(((s[0], s[column]) for s in state.trend),
                              end - state.trend_s, end, spark_w)
    if not spark:
        return [*label, *value, *tail]
    rng = (f" {format(lo * scale, fmt)}..{format(hi * scale, fmt)} {unit}" if lo == lo
           else " no values")
    return [*label, *value, ("  ", ""), *spark, (rng, "dim"), *tail]


def _values(state: MonitorState, wide: bool) -> list[Line]:
    """The axis table: position, valve command and both pressures per axis."""
    if wide:
        labels = ("position / m", "valve / V", "P cap / MPa", "P rod / MPa")
        widths, first = (14, 12, 14, 14), 8
    else:
        labels = ("position m", "valve V", "P cap MPa", "P rod MPa")
        widths, first = (12, 10, 11, 11), 7
    lines: list[Line] = [[(f"{'':{first}}" + "".join(f"{label:>{w}}" for label, w in
                                                     zip(labels, widths, strict=True)),
                           "head")]]
    scale = (1.0, 1.0, 1e-6, 1e-6)
    fmts = (".6f", ".3f", ".3f", ".3f")
    for axis, row in enumerate(VALUE_ROWS, start=1):
        line: Line = [(f"{f'axis {axis}':<{first}}", "head")]
        for (m, s), k, f, w in zip(row, scale, fmts, widths, strict=True):
            old = state.is_old(m)
            line.append((_num(state.value(m, s) * k, f, w - 1) + ("*" if old else " "),
                         "missing" if old else ""))
        lines.append(line)
    return lines


def _sync_and_force(state: MonitorState, wide: bool, width: int) -> list[Line]:
    """The sync error and the force, each with its sparkline (the two on one time axis)."""
    y1 = state.value("AXIS1_POSITION", "Position")
    y2 = state.value("AXIS2_POSITION", "Position")
    old = state.is_old("AXIS1_POSITION") or state.is_old("AXIS2_POSITION")
    same = state.age_syncs("AXIS1_POSITION") == state.age_syncs("AXIS2_POSITION")
    value: Line = [(f"{_num((y1 - y2) * 1e3, '+.3f', 9)} mm" + ("*" if old else " "),
                    "missing" if old else "")]
    # The compact layout's '*' says as much; the wide one has room for the words.
    tail: Line = ([(" (y1, y2 of different SYNCs)", "missing")] if wide and old and not same
                  else [])
    force_old = state.is_old("LOADCELL_FORCE")
    force: Line = [(f"{_num(state.value('LOADCELL_FORCE', 'Force'), '+.2f', 9)} N "
                    + ("*" if force_old else " "), "missing" if force_old else "")]
    names = (("sync error y1 - y2:", "internal force (load cell):") if wide
             else ("sync error", "force"))
    label_w = max(len(x) for x in names) + 1
    labels = [[(f"{x:<{label_w}}", "head")] for x in names]
    range_w = 2 * len("-1234.500") + len(" mm") + 3
    spark_w = min(60, width - label_w - _width(value) - range_w - 2
                  - (len(" (y1, y2 of different SYNCs)") if wide else 0))
    return [_trend_line(state, labels[0], value, tail, 1, "mm", 1e3, "+.3f", spark_w),
            _trend_line(state, labels[1], force, [], 2, "N", 1.0, "+.1f", spark_w)]


def _controller(state: MonitorState, wide: bool) -> Line | None:
    info = state.controller()
    label = ("controller: ", "head")
    if info is None:
        return ([label, ("no status frame or heartbeat of the controller's in the frame map",
                         "dim")] if wide else None)
    if not info["seen"]:
        return [label, ("nothing of it seen yet", "missing" if info["lost"] else "dim")]
    line: Line = [label]
    if "state" in info:
        st = str(info["state"])
        line.append((st.upper() if st == "fault" else st,
                     {"active": "ok", "fault": "fault"}.get(st, "warn")))
    if info.get("fault"):
        line.append((f"  fault {info['fault']} (code {info['fault_code']})", "fault"))
    if "nmt" in info:
        line.append((f"  NMT {info['nmt']}", "ok" if info["nmt"] == "operational" else "warn"))
    if info["lost"]:
        line.append(("  LOST (its frames stopped)", "fault"))
    return line


def _table(state: MonitorState, wide: bool) -> tuple[Line, list[Line], list[Line]]:
    """(header, rows that must show, rows that may be left out when short of lines)."""
    if wide:
        head = (f"{'message':<19}{'ID':>5}{'frames':>9}{'Hz':>9}{'/SYNC':>7}{'missing':>9}"
                f"{'extra':>6}{'gaps':>6}{'repeat':>7}{'age':>6}{'DLC!':>5}{'range!':>7}"
                f"  status")
    else:
        head = (f"{'message':<16}{'ID':>4}{'frames':>8}{'Hz':>8}{'/SYNC':>6}{'miss':>6}"
                f"{'gaps':>5}{'rep':>4}{'age':>6}  status")
    must: list[Line] = []
    more: list[Line] = []
    for name, s in state.messages.items():
        if not wide and name in state.heartbeats:
            continue  # the compact layout has them on the heartbeats line
        if not (s.per_sync or s.frames or name == "SYNC" or name in state.heartbeats):
            continue  # an optional frame (a PLC's set-point) gets a row once it comes
        ident = f"{s.codec.frame_id:0{8 if s.codec.is_extended else 3}X}"
        age = state.age_syncs(name)
        miss = s.missing if s.per_sync else "-"
        status, style = state.row_status(name)
        row_style = style if style in ("missing", "fault") else ""
        if wide:
            cells = (f"{name:<19}{ident:>5}{s.frames:>9}{_num(state.rate_hz(name), '.1f', 9)}"
                     f"{_num(state.per_sync(name), '.3f', 7)}{miss:>9}"
                     f"{(s.extra if s.per_sync else '-'):>6}{s.counter_gaps:>6}"
                     f"{s.counter_repeats:>7}{('-' if age is None else age):>6}{s.bad_dlc:>5}"
                     f"{s.out_of_range:>7}  ")
        else:
            short = name if len(name) <= 15 else name[:14] + "…"
            cells = (f"{short:<16}{ident[-4:]:>4}{s.frames:>8}"
                     f"{_num(state.rate_hz(name), '.1f', 8)}"
                     f"{_num(state.per_sync(name), '.3f', 6)}{miss:>6}{s.counter_gaps:>5}"
                     f"{s.counter_repeats:>4}{('-' if age is None else age):>6}  ")
        row: Line = [(cells, row_style), (status, style)]
        (must if s.per_sync or name == "SYNC" or wide else more).append(row)
    return [(head, "head")], must, more


def _heartbeats(state: MonitorState, wide: bool, width: int | None) -> Line | None:
    """The heartbeats on one line: each node's state, the lost ones first in the compact
    layout; when that does not fit, the nodes in the same state together, the operational
    ones only counted."""
    if not state.heartbeats:
        return None
    period = state.messages[state.heartbeats[0]].codec.cycle_time_s
    head: Line = [(f"heartbeats (lost after {HEARTBEAT_LOST_PERIODS:g} x {period * 1e3:g} ms):"
                   if wide else "heartbeats:", "head")]
    infos = [(name.removesuffix("_HEARTBEAT"), *state.heartbeat(name))
             for name in state.heartbeats]
    if not wide:  # the lost ones first: a long list is cut at the right
        infos.sort(key=lambda x: not x[1])
    items: list[Segment] = []
    for label, lost, text, quiet in infos:
        if lost:
            items.append((f"{label} never seen" if text == "never seen" else
                          f"{label} LOST {quiet:.3f} s", "fault"))
        else:
            items.append((f"{label} {text}", "" if text == "operational" else "warn"))

    def joined(parts: list[Segment]) -> Line:
        line = list(head)
        for j, part in enumerate(parts):
            line += [(" · " if j else " ", "dim"), part]
        return line

    line = joined(items)
    if width is None or _width(line) <= width:
        return line
    groups: dict[tuple[bool, str], list[str]] = {}
    for label, lost, text, _quiet in infos:
        groups.setdefault((lost, "LOST" if lost and text != "never seen" else text),
                          []).append(label)
    ordered = sorted(groups.items(), key=lambda g: not g[0][0])
    parts: list[Segment] = []
    for (lost, text), labels in ordered:
        if text == "operational":
            parts.append((f"{len(labels)} operational", ""))
        else:
            parts.append((f"{', '.join(labels)} {text}", "fault" if lost else "warn"))
    line = joined(parts)
    if _width(line) <= width:
        return line
    # Still too long: every group counted, the operational ones first, names cut at the end.
    ordered.sort(key=lambda g: g[0][1] != "operational")
    return joined([(f"{len(labels)} operational", "") if text == "operational" else
                   (f"{len(labels)} {text}: {', '.join(labels)}", "fault" if lost else "warn")
                   for (lost, text), labels in ordered])


def _bus(state: MonitorState, wide: bool) -> list[Line]:
    if state.error_frames:
        classes = ", ".join(f"{k} {v}" for k, v in sorted(state.errors_by_class.items()))
        errors: Line = [("bus errors: ", "head"),
                        (f"{state.error_frames} error frame(s): {classes}; last at t = "
                         f"{state.last_error_s - state.start_s:.3f} s", "warn")]
        if state.bus_off:
            errors.append(("   BUS-OFF", "fault"))
    else:
        errors = [("bus errors: ", "head"), ("none", "ok")]
    load = state.bits_per_s
    percent = 100.0 * load / state.bitrate_bit_s if load == load else math.nan
    expected = (f" (the DBC at {state.configured_rate_hz:g} Hz: "
                f"{state.expected_load.percent:.1f} %)" if state.expected_load else "")
    figures = (f"{_num(load, '.0f', 0)} bit/s = " if wide else "") + (
        f"{_num(percent, '.1f', 0)} % of {state.bitrate_bit_s / 1e3:g} kbit/s, "
        f"{_num(state.bits_per_sync, '.0f', 0)} bit/SYNC")
    loaded = percent == percent and percent > 80.0
    return [errors, [("bus load: ", "head"), (figures, "warn" if loaded else ""),
                     (expected, "dim")]]


def _notes(state: MonitorState, wide: bool) -> list[Line]:
    notes: list[Line] = []
    rate = state.configured_rate_hz
    pace = state.lockstep
    if pace is not None and wide:
        notes.append([("note: ", "note"), (
            f"lockstep recording: SYNC at {pace.sync_hz:.0f} Hz, bus load "
            f"{pace.load_percent:.0f} % in its timestamps: played on the SYNC clock, "
            f"1 SYNC = {(state.sync_period_s or math.nan) * 1e3:g} ms (--clock recorded to "
            "override)", "note")])
    elif pace is not None:
        notes.append([("note: ", "note"), (
            f"lockstep recording (SYNC {pace.sync_hz:.0f} Hz, {pace.load_percent:.0f} % "
            "load as recorded): SYNC clock", "note")])
    sync_hz = state.rate_hz("SYNC")
    if (state.sync_period_s is None and rate and sync_hz == sync_hz
            and sync_hz > LOCKSTEP_RATE_FACTOR * rate):
        notes.append([("note: ", "note"),
                      (f"SYNC at {sync_hz:.0f} Hz, {sync_hz / rate:.1f} x the configured "
                       f"{rate:g} Hz: a lockstep run? Rates and load are in recorded time",
                       "note")])
    return notes


def _keys(state: MonitorState) -> Line | None:
    p = state.playback
    if p is None or not p.keys:
        return None
    if not p.replay:
        return [("q", "head"), (" quit", "dim")]
    return [("q", "head"), (" quit  ", "dim"), ("space", "head"),
            (" pause" if not p.paused else " play", "dim"), ("  + -", "head"),
            (" speed", "dim")]


def _title(state: MonitorState, width: int | None) -> Line:
    p = state.playback
    right: Line = []
    if p is not None and p.replay:
        speed = f"x{p.speed:g}"
        if p.ended:  # the speed it ended at, where keys could change it
            right = [("END of recording", "paused"), *([(f" {speed}", "dim")] if p.keys else [])]
        elif p.paused:
            right = [("PAUSED", "paused"), (f" {speed}", "dim")]
        else:
            right = [(f"playing {speed}", "ok" if p.speed == 1 else "warn")]
    return _spread([("ehs-rt monitor", "title"), (f"  {state.source}", "")], right, width)


def _clock_line(state: MonitorState, wide: bool) -> Line:
    elapsed = state.now_s - state.start_s
    sync = state.messages.get("SYNC")
    counter = f" (counter {sync.counter})" if sync is not None and sync.counter >= 0 else ""
    if state.sync_period_s:
        clock = f"SYNC clock, T = {state.sync_period_s * 1e3:g} ms"
    else:
        clock = "recorded time"
    if wide:
        text = (f"t = {_num(elapsed, '.3f', 0)} s ({clock}), window {state.window_s:g} s; "
                f"frames {state.frames}, SYNC {state.syncs}{counter}")
    else:
        text = (f"t = {_num(elapsed, '.3f', 0)} s ({clock}); frames {state.frames}, "
                f"SYNC {state.syncs}{counter}")
    return [(text, "")]


def screen_lines(state: MonitorState, width: int | None = None,
                 height: int | None = None) -> list[Line]:
    """The screen for ``state`` in ``width`` x ``height`` (None: no limit), as lines of
    (text, style) segments: the wide layout when there is room for it, else the compact
    one, which fits 80 x 24; on a smaller terminal the least needed lines go first and
    every line is cut at the right edge."""
    wide = (width is None or width >= WIDE_MIN_COLUMNS) and (
        height is None or height >= WIDE_MIN_LINES)
    w = width if width is not None else 100
    # (priority, line): when lines are short, the highest priorities go first.
    out: list[tuple[int, Line]] = [(0, _title(state, width)), (0, _clock_line(state, wide))]
    out += [(1, note) for note in _notes(state, wide)]
    if wide:
        out.append((3, []))
    out += [(0, line) for line in _values(state, wide)]
    sync_line, force_line = _sync_and_force(state, wide, w)
    out += [(0, sync_line), (1, force_line)]
    controller = _controller(state, wide)
    if controller is not None:
        out.append((1, controller))
    legend = [((f"(* missed the last complete SYNC interval: an older value; trends over "
                f"the last {state.trend_s:g} s, · where frames were missing)") if wide else
               (f"(* an older value: missed the last SYNC interval; trends: last "
                f"{state.trend_s:g} s)"), "dim")]
    out.append((3, legend))
    if wide:
        out.append((3, []))
    head, must, more = _table(state, wide)
    out += [(0, head), *((0, row) for row in must), *((3, row) for row in more)]
    if state.unknown:
        ids = ", ".join(f"{i:X} x{n}" for i, n in sorted(state.unknown.items())[:6])
        out.append((2, [(f"not in the DBC: {sum(state.unknown.values())} frame(s): {ids}",
                         "warn")]))
    if wide:
        out.append((3, []))
    heartbeats = _heartbeats(state, wide, width)
    if heartbeats is not None:
        out.append((1, heartbeats))
    errors, load = _bus(state, wide)
    out += [(1, errors), (2, load)]
    keys = _keys(state)
    if keys is not None:
        out.append((2, keys))
    if height is not None:
        for level in (3, 2, 1):
            while len(out) > height and any(p == level for p, _ in out):
                last = max(i for i, (p, _) in enumerate(out) if p == level)
                del out[last]
        del out[height:]
    return [_fit(line, width) for _, line in out]


def render(state: MonitorState, width: int | None = None, height: int | None = None) -> str:
    """The screen for ``state``, as plain text lines (no terminal control)."""
    return "\n".join("".join(text for text, _ in line).rstrip()
                     for line in screen_lines(state, width, height))


class Drawing(Protocol):
    """What the sources draw on: :class:`Screen` (plain text), or the terminal's
    (monitor_screen.TerminalScreen)."""

    interval_s: float
    has_keys: bool

    def start(self) -> None: ...
    def restore(self) -> None: ...
    def draw(self, state: MonitorState) -> None: ...
    def maybe_draw(self, state: MonitorState) -> None: ...
    def poll(self) -> str: ...
    def wait(self, timeout_s: float) -> None: ...
    def close(self, state: MonitorState) -> None: ...


class Screen:
    """Draws the rendered state as plain text blocks (stdout not a terminal, or --once);
    ``once``: only the final screen."""

    def __init__(self, out: TextIO, refresh_hz: float = DEFAULT_REFRESH_HZ,
                 once: bool = False, clock: Callable[[], float] = time.monotonic,
                 size: tuple[int, int] | None = None):
        self.out = out
        self.size = size  # (columns, lines) to lay the text out for; None: no limit
        self.interval_s = 1.0 / refresh_hz
        self.once = once
        self.clock = clock
        self.next_s = -math.inf
        self.draws = 0
        self.has_keys = False

    def start(self) -> None:
        """Nothing to set up on a stream (the terminal's screen enters its own)."""

    def restore(self) -> None:
        """Nothing to give back."""

    def due(self) -> bool:
        return not self.once and self.clock() >= self.next_s

    def draw(self, state: MonitorState) -> None:
        self.next_s = self.clock() + self.interval_s
        self.out.write(("\n" if self.draws else "") + render(state, *(self.size or (None, None)))
                       + "\n")
        self.out.flush()
        self.draws += 1

    def maybe_draw(self, state: MonitorState) -> None:
        if self.due():
            self.draw(state)

    def poll(self) -> str:
        """The keys pressed since the last call (none here)."""
        return ""

    def wait(self, timeout_s: float) -> None:
        time.sleep(timeout_s)

    def close(self, state: MonitorState) -> None:
        """The final screen (always drawn)."""
        self.draw(state)


# --- sources ---------------------------------------------------------------------------------

def read_log(path: str | Path) -> Iterator[can.Message]:
    """The frames of a recording (.log candump, .asc, .blf: python-can's LogReader), across
    its rotated parts in order (``path``: the recording, a part of it, or a run directory
    with one recording: drivers.recorder.recording_parts), except that a candump error frame
    keeps its error class: python-can reads only those with the bus-error bit as error
    frames, without the class, and takes any other (a bus-off, ``20000040#...``) for an
    extended data frame."""
    for part in recording_parts(path) or [Path(path)]:
        yield from _read_one_log(part)


def _read_one_log(path: Path) -> Iterator[can.Message]:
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


@dataclass(frozen=True)
class RecordedPace:
    """How fast a recording's first SYNCs came, in its own timestamps."""

    syncs: int  # SYNC intervals measured
    sync_hz: float
    load_percent: float  # the frames' bits per second against the bitrate

    def lockstep(self, rate_hz: float) -> bool:
        """Not recorded in real time: SYNCs much faster than the configured rate, or more
        bits per second than the bus carries."""
        return self.sync_hz > LOCKSTEP_RATE_FACTOR * rate_hz or self.load_percent > 100.0


def recorded_pace(messages: Iterable[can.Message], frames: FrameMap, bitrate_bit_s: float,
                  max_syncs: int = PACE_SYNCS) -> RecordedPace | None:
    """The pace of the first ``max_syncs`` SYNC intervals of ``messages`` (None: fewer
    than two, or no time between them)."""
    sync = frames["SYNC"]
    first = last = math.nan
    n = 0
    bits = bits_at_last = 0
    for msg in messages:
        if msg.is_error_frame:
            continue
        is_sync = msg.arbitration_id == sync.frame_id and msg.is_extended_id == sync.is_extended
        if is_sync and first == first:
            n += 1
            last, bits_at_last = float(msg.timestamp), bits
            if n >= max_syncs:
                break
        if is_sync and first != first:
            first = float(msg.timestamp)
        if first == first:
            bits += frame_bits_worst_case(min(msg.dlc, 8), msg.is_extended_id)
    if n < 2 or not last > first:
        return None
    span = last - first
    return RecordedPace(n, n / span, 100.0 * bits_at_last / span / bitrate_bit_s)


def _handle_keys(screen: Drawing, playback: Playback) -> bool:
    """Apply the keys pressed; True when one changed something (redraw now)."""
    changed = False
    for ch in screen.poll():
        changed = playback.key(ch) or changed
    return changed


def replay(messages: Iterable[can.Message], state: MonitorState, screen: Drawing,
           realtime: bool = True, stop: threading.Event | None = None,
           clock: Callable[[], float] = time.monotonic,
           sleep: Callable[[float], None] | None = None,
           hold: bool = False) -> MonitorState:
    """Feed recorded frames to ``state``: paced on the state's clock (the recorded
    timestamps, or the SYNCs), at ``state.playback``'s speed, paused while it says so
    (``realtime``), redrawing ``screen`` as it is due; or as fast as they read. ``hold``:
    at the end, keep the screen until the keys quit. The final screen at the end."""
    if state.playback is None:
        state.playback = Playback(replay=True, keys=screen.has_keys)
    playback = state.playback
    wait = sleep if sleep is not None else screen.wait

    def stopped() -> bool:
        return playback.quit or (stop is not None and stop.is_set())

    origin: tuple[float, float] | None = None  # (state time, clock) the pace counts from
    last_t = math.nan
    for msg in messages:
        if stopped():
            break
        if realtime:
            t = state.time_of(msg)
            while not stopped():
                speed, paused = playback.speed, playback.paused
                if _handle_keys(screen, playback):
                    if (playback.speed, playback.paused) != (speed, paused):
                        origin = None  # from here on at the new speed
                    screen.draw(state)
                    continue
                if playback.paused:
                    wait(screen.interval_s)
                    screen.maybe_draw(state)
                    continue
                if origin is None:
                    origin = (t if last_t != last_t else last_t, clock())
                ahead = origin[1] + (t - origin[0]) / playback.speed - clock()
                if ahead <= 0:
                    break
                wait(min(ahead, screen.interval_s))
                screen.maybe_draw(state)
            last_t = t
        if stopped():
            break
        state.update(msg)
        screen.maybe_draw(state)
    playback.ended = not stopped()
    if hold and playback.keys:
        screen.draw(state)
        while True:
            if _handle_keys(screen, playback):
                screen.draw(state)
            if stopped():
                break
            wait(screen.interval_s)
            screen.maybe_draw(state)
    screen.close(state)
    return state


def listen(bus: can.BusABC, state: MonitorState, screen: Drawing,
           duration_s: float | None = None, stop: threading.Event | None = None,
           clock: Callable[[], float] = time.monotonic,
           wall: Callable[[], float] = time.time) -> MonitorState:
    """Receive from ``bus`` (never sending) into ``state`` until ``duration_s`` has passed,
    ``stop`` is set or the keys quit; what is queued then is taken too, and the final
    screen drawn."""
    if state.playback is None:
        state.playback = Playback(replay=False, keys=screen.has_keys)
    playback = state.playback
    end_s = math.inf if duration_s is None else clock() + duration_s
    if state.sync_period_s is None and math.isnan(state.start_s):
        state.start_s = state.now_s = wall()  # rates and heartbeats count from here
    try:
        while not (stop is not None and stop.is_set()) and clock() < end_s:
            if _handle_keys(screen, playback) and playback.quit:
                break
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
        raise HardwareError(open_advice(
            interface, channel, exc, without_can="watch a recording instead: ehs-rt monitor "
            "--replay FILE (ehs-rt run --record FILE)")) from exc
    except (can.CanError, ImportError, ValueError, TypeError) as exc:
        raise HardwareError(f"cannot open CAN bus {interface}:{channel}: {exc}") from exc


# --- the command -----------------------------------------------------------------------------

def monitor_frames(args: argparse.Namespace, config: Config) -> FrameMap:
    """The command line's DBC, else the config's frame map."""
    return FrameMap(args.dbc) if args.dbc else frame_map(config)


def new_state(args: argparse.Namespace, config: Config, source: str,
              sync_clock: bool = False, frames: FrameMap | None = None) -> MonitorState:
    """The state for the command line's DBC and clock and the config's bitrate and rate."""
    frames = frames if frames is not None else monitor_frames(args, config)
    return MonitorState(frames, config.hardware.bitrate_bit_s,
                        window_s=args.window,
                        sync_period_s=config.period_s if sync_clock else None,
                        rate_hz=config.runtime.rate_hz, source=source, trend_s=args.trend)


def _replay_clock(args: argparse.Namespace, config: Config, path: Path,
                  frames: FrameMap) -> tuple[bool, RecordedPace | None]:
    """(on the SYNC clock, the lockstep pace that made it so) for the recording at
    ``path``."""
    if args.clock != "auto":
        return args.clock == "sync", None
    pace = recorded_pace(islice(read_log(path), 1_000_000), frames,
                         config.hardware.bitrate_bit_s)
    if pace is None or not pace.lockstep(config.runtime.rate_hz):
        return False, None
    return True, pace


def _terminal_screen(args: argparse.Namespace) -> Drawing:
    """The terminal's screen (rich: the optional 'monitor' extra, imported only for a
    terminal, so that plain text needs none)."""
    from ehs_rt.apps.monitor_screen import TerminalScreen

    return TerminalScreen(args.refresh, screen_lines)


def cmd_monitor(args: argparse.Namespace) -> int:
    for flag, value in (("--refresh", args.refresh), ("--window", args.window),
                        ("--trend", args.trend), ("--speed", args.speed)):
        if not value > 0:
            print(f"ehs-rt monitor: {flag} must be > 0, got {value:g}", file=sys.stderr)
            return 2
    if args.sync_clock:
        args.clock = "sync"
    stop = threading.Event()

    def on_signal(*_: object) -> None:
        # q's way out for Ctrl-C and SIGTERM: the loops end, the terminal is restored, exit 0
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    screen: Drawing | None = None
    try:
        config = load_config(args.config, overrides=args.overrides)
        if sys.stdout.isatty() and not args.once:
            try:
                screen = _terminal_screen(args)
            except ImportError as exc:
                print(f"ehs-rt monitor: the terminal view needs rich ({exc}): pip install "
                      "'ehs-rt[monitor]' (plain text needs nothing: --once, or stdout to a "
                      "pipe or file)", file=sys.stderr)
                return 2
        else:
            screen = Screen(sys.stdout, args.refresh, once=args.once, size=args.size)
        if args.replay:
            path = Path(args.replay)
            if not (path.is_file() or path.is_dir() or recording_parts(path)):
                print(f"ehs-rt monitor: {path}: no such recording", file=sys.stderr)
                return 2
            frames = monitor_frames(args, config)
            sync_clock, pace = _replay_clock(args, config, path, frames)
            state = new_state(args, config, f"replay {path}", sync_clock, frames)
            state.lockstep = pace
            state.playback = Playback(replay=True, speed=args.speed, keys=screen.has_keys)
            screen.start()
            replay(read_log(path), state, screen, realtime=not args.once, stop=stop,
                   hold=True)
            return 0
        channel = args.channel or config.hardware.channel
        state = new_state(args, config, f"{args.interface}:{channel} (listen-only)",
                          args.clock == "sync")
        bus = open_listen_only(args.interface, channel)
        try:
            state.playback = Playback(replay=False, keys=screen.has_keys)
            screen.start()
            duration = 1.0 if args.once and args.duration is None else args.duration
            listen(bus, state, screen, duration, stop)
        finally:
            bus.shutdown()
        return 0
    except (ConfigError, FrameMapError, HardwareError, OSError, ValueError) as exc:
        if screen is not None:
            screen.restore()
        lines = exc.problems if isinstance(exc, ConfigError) else [f"ehs-rt monitor: {exc}"]
        print("\n".join(lines), file=sys.stderr)
        return 2
    finally:
        if screen is not None:
            screen.restore()
        for s, handler in previous.items():
            signal.signal(s, handler)


def _size(text: str) -> tuple[int, int]:
    """--size COLSxLINES."""
    try:
        columns, lines = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected COLSxLINES, e.g. 80x24, got {text!r}"
                                         ) from None
    if columns < 20 or lines < 5:
        raise argparse.ArgumentTypeError(f"at least 20x5, got {text!r}")
    return columns, lines


def register(subparsers: argparse._SubParsersAction) -> None:
    """``monitor`` on the ``ehs-rt`` subcommands."""
    p = subparsers.add_parser(
        "monitor", help="live view of the CAN bus, listen-only: positions, sync error, force, "
                        "commands, pressures, frame rates, missing frames, faults, bus load",
        description="Decodes the bus with the DBC and redraws a few times a second, in colour "
                    "and sized to the terminal (needs rich: pip install 'ehs-rt[monitor]'); "
                    "plain text when stdout is not a terminal. Keys: q quits; in a replay "
                    "space pauses, + and - double and halve the speed. It never sends.")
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
                   help=f"rates and bus load over the last S seconds (default: "
                        f"{DEFAULT_WINDOW_S:g})")
    p.add_argument("--trend", type=float, default=DEFAULT_TREND_S, metavar="S",
                   help=f"the sparklines of the sync error and the force over the last S "
                        f"seconds (default: {DEFAULT_TREND_S:g})")
    p.add_argument("--replay", metavar="FILE", default=None,
                   help="a recording (.log candump, .asc, .blf; ehs-rt run --record) at its "
                        "recorded speed instead of the bus; a rotated one from all its parts "
                        "in order (FILE: the recording, a part, or its run directory)")
    p.add_argument("--speed", type=float, default=1.0, metavar="X",
                   help="replay X times as fast as recorded (default: 1; + and - change it)")
    p.add_argument("--once", action="store_true",
                   help="print one screen at the end: a replay as fast as it reads, a live "
                        "bus after --duration (default 1 s)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="listen this long, then print the final screen and exit "
                        "(default: until q)")
    p.add_argument("--size", type=_size, default=None, metavar="COLSxLINES",
                   help="plain text laid out for a terminal of this size, e.g. 80x24 "
                        "(default: no limit, the wide layout)")
    p.add_argument("--clock", choices=("auto", "sync", "recorded"), default="auto",
                   help="time of the frames: their timestamps (recorded), or SYNCs x the "
                        "configured period (sync); auto (default): sync for a replay whose "
                        "first SYNCs came faster than 1.5 x the configured rate or with more "
                        "bits per second than the bitrate (a lockstep run), with a note, "
                        "else recorded")
    p.add_argument("--sync-clock", action="store_true",
                   help="the same as --clock sync")
    p.set_defaults(func=cmd_monitor)
