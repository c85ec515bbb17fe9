"""The sim node's fault injector: the faults of ``--inject`` applied to the frames it sends.

:class:`FaultInjector` is built from the parsed injections (:mod:`ehs_rt.config.inject`)
and owned by a :class:`ehs_rt.drivers.simnode.SimNode`, which calls it at three points:

* :meth:`FaultInjector.on_sync` when a SYNC has sampled the plant: while an injection is
  active it sends (or withholds) that SYNC's sensor frames itself, with the sensor faults
  applied (drop, freeze, bias, noise, corrupt, delay, silence), and the bus faults (bus-off,
  error frames) sent along;
* :meth:`FaultInjector.heartbeat_blocked` before each heartbeat (drop, silence);
* :meth:`FaultInjector.valve_polarity` when a valve takes a set-point (reverse: a valve
  wired the wrong way round);
* :meth:`FaultInjector.send_due` to send the delayed frames that are due
  (:attr:`FaultInjector.next_due_s` says when the next one is).

Injection times count from the first SYNC (the controller's first cycle), in both timing
modes. The node owns no injector when no injection is configured, so its hot path pays
one ``is None`` test per hook and nothing else; everything here is the slow path, run only
while a fault is configured.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Sequence
from typing import Protocol

import can
import numpy as np

from ehs_rt.config.inject import Injection
from ehs_rt.drivers.codec import (
    CAN_ERR_BUSOFF,
    CAN_ERR_PROT,
    FrameCodec,
    FrameMap,
    SignalCodec,
)

# Float slack when comparing times built from different products (as the node's).
_TIME_EPS_S = 1e-9
# One sensor frame as the node fills it: (codec, its value list, the (signal index, sample
# slot) pairs it carries, the index of its Counter signal).
SensorFrame = tuple[FrameCodec, list[float], tuple[tuple[int, int], ...], int]


class InjectorStats(Protocol):
    """The counters of the node's stats the injector adds to (SimNodeStats has them)."""

    injected: dict[str, int]  # frames affected, by injection spec
    sensor_saturations: int


def new_message(codec: FrameCodec) -> can.Message:
    """A message of ``codec``'s frame whose bytearray is the codec's output buffer:
    ``codec.encode(values, msg.data)`` overwrites it in place."""
    return can.Message(arbitration_id=codec.frame_id, is_extended_id=codec.is_extended,
                       data=bytearray(codec.dlc), dlc=codec.dlc, is_rx=False)


def out_of_range_raw(sig: SignalCodec) -> int | None:
    """A raw value of ``sig`` outside its DBC range, None if its bits allow none."""
    top = (1 << (sig.length_bits - 1)) - 1 if sig.signed else (1 << sig.length_bits) - 1
    return top if top > sig.raw_max else None


def _error_frame(class_bits: int) -> can.Message:
    """An error frame as a SocketCAN controller reports it: the class in the ID."""
    return can.Message(arbitration_id=class_bits, is_error_frame=True, is_extended_id=False,
                       dlc=8, data=bytes(8))


class FaultInjector:
    """The active faults of ``injections`` applied to the node's frames.

    ``frames`` and ``counters`` are the node's own sensor frames and their 8-bit counters
    (shared, not copied: a faulted SYNC advances the same counters as a clean one);
    ``stats`` is the node's :class:`~ehs_rt.drivers.simnode.SimNodeStats` (``injected``
    and ``sensor_saturations`` are counted in it); ``send`` sends one frame (False: the bus
    refused it); ``rng`` is the node's generator, so the injected noise draws from the same
    seeded stream as the sensor noise; ``clock`` times realtime delays. Raises ValueError
    for a ``corrupt:...:range`` on a frame whose every raw value is inside its DBC range.
    """

    def __init__(self, injections: Sequence[Injection], frame_map: FrameMap,
                 frames: Sequence[SensorFrame], counters: list[int], stats: InjectorStats,
                 send: Callable[[can.Message], bool], rng: np.random.Generator,
                 clock: Callable[[], float], lockstep: bool, period_s: float = 0.0):
        self.injections = tuple(injections)
        self._frames = tuple(frames)
        self._counters = counters
        self._stats = stats
        self._send = send
        self._rng = rng
        self._clock = clock
        self._lockstep = lockstep
        self._heartbeat_names = {frame_map.heartbeat(n).frame_id: n
                                 for n in frame_map.heartbeats}
        codecs = {codec.name: codec for codec, _, _, _ in self._frames}
        for inj in self.injections:
            if inj.kind == "corrupt" and inj.mode == "range":
                codec = codecs[inj.frame]
                if not any(out_of_range_raw(sig) is not None for sig in codec.signals):
                    raise ValueError(f"{inj.spec}: every raw value of {codec.name} is inside "
                                     "its DBC range, so no out-of-range frame can be made")
        self._frozen: dict[tuple[int, int], tuple[list[float], int]] = {}  # (inj, frame)
        self._delayed: deque[tuple[float, can.Message]] = deque()  # (due, frame); lockstep: 0
        # Lockstep: frames delayed by less than ``period_s``, sent before the next SYNC (after
        # the receive window: the controller drains them as late); longer delays come with
        # the next SYNC. A frame without a counter is told late only by when it comes.
        self._period_s = period_s
        self._before_sync: deque[can.Message] = deque()
        self._error_frames_sent: dict[int, int] = {}
        # Node time at the first SYNC (lockstep: 0; realtime: set by start()). Until then
        # no injection is active.
        self._first_sync_s = 0.0 if lockstep else math.inf

    def start(self, node_time_s: float) -> None:
        """The first SYNC came at ``node_time_s``: injection times count from it."""
        self._first_sync_s = node_time_s

    @property
    def next_due_s(self) -> float:
        """Clock time the next delayed frame is due at (inf: none waiting)."""
        return self._delayed[0][0] if self._delayed else math.inf

    def _count(self, inj: Injection) -> None:
        self._stats.injected[inj.spec] = self._stats.injected.get(inj.spec, 0) + 1

    # --- hooks ----------------------------------------------------------------------------
    def on_sync(self, sample: np.ndarray, node_time_s: float) -> bool:
        """This SYNC's faults, for the plant ``sample`` taken at ``node_time_s``. True: an
        injection was active and the sensor frames were sent (or withheld) here; False: the
        node sends them as usual."""
        t_s = node_time_s - self._first_sync_s
        active = [(j, inj) for j, inj in enumerate(self.injections) if inj.active(t_s)]
        if not active:
            return False
        # Read once per faulted SYNC, silence or not, so a test's scripted clock sees the
        # same calls whatever the faults.
        now_s = self._clock() if not self._lockstep else 0.0
        if any(inj.kind == "silence" for _, inj in active):
            self._silence(active)
        else:
            self._bus_faults(active, t_s)
            self._sensor_faults(sample, active, now_s)
        return True

    def valve_polarity(self, axis_frame: str, node_time_s: float) -> float:
        """-1.0 while a ``reverse`` of the valve taking ``axis_frame`` is active (the
        amplifier drives the spool against its command), else 1.0."""
        t_s = node_time_s - self._first_sync_s
        for inj in self.injections:
            if inj.kind == "reverse" and inj.frame == axis_frame and inj.active(t_s):
                self._count(inj)
                return -1.0
        return 1.0

    def heartbeat_blocked(self, frame_id: int, node_time_s: float) -> bool:
        """Whether an active injection withholds the heartbeat ``frame_id`` now."""
        name = self._heartbeat_names.get(frame_id)
        t_s = node_time_s - self._first_sync_s
        for inj in self.injections:
            if inj.active(t_s) and (inj.kind == "silence"
                                    or (inj.kind == "drop" and inj.frame == name)):
                self._count(inj)
                return True
        return False

    def send_before_sync(self) -> None:
        """Lockstep: the frames due before the next SYNC (a delay shorter than a period)."""
        while self._before_sync:
            self._send(self._before_sync.popleft())

    def send_due(self, now_s: float | None) -> None:
        """Delayed frames due by clock time ``now_s`` (None, lockstep: all of them, at the
        next SYNC)."""
        if now_s is None:
            self.send_before_sync()  # the SYNC came before anyone asked for them
        delayed = self._delayed
        while delayed and (now_s is None or delayed[0][0] <= now_s + _TIME_EPS_S):
            self._send(delayed.popleft()[1])

    # --- the faults ---------------------------------------------------------------------------
    def _silence(self, active: list[tuple[int, Injection]]) -> None:
        # The frames are not produced, but their counters run on: a device that went quiet
        # still counts, so the controller sees a jump when it speaks again.
        for j in range(len(self._frames)):
            self._counters[j] = (self._counters[j] + 1) & 0xFF
        for _, inj in active:
            if inj.kind == "silence":
                self._count(inj)

    def _bus_faults(self, active: list[tuple[int, Injection]], t_s: float) -> None:
        """Error frames as the controller's CAN controller would report them."""
        sent = self._error_frames_sent
        for i, inj in active:
            if inj.kind == "busoff":
                if not sent.get(i):
                    sent[i] = 1
                    self._send(_error_frame(CAN_ERR_BUSOFF))
                    self._count(inj)
            elif inj.kind == "error_frames":
                # As many as the rate gives since the start, the first at the start itself.
                due = math.floor((t_s - inj.time_s) * inj.value + 1 + _TIME_EPS_S)
                while sent.get(i, 0) < due:
                    sent[i] = sent.get(i, 0) + 1
                    self._send(_error_frame(CAN_ERR_PROT))
                    self._count(inj)

    def _sensor_faults(self, s: np.ndarray, active: list[tuple[int, Injection]],
                       now_s: float) -> None:
        """The sensor frames of one SYNC with the active injections applied; ``now_s`` is
        the clock time delays count from (lockstep: unused, 0)."""
        counters = self._counters
        for j, (codec, values, slots, counter_idx) in enumerate(self._frames):
            mine = [(i, inj) for i, inj in active if inj.frame == codec.name]
            for signal_idx, slot in slots:
                values[signal_idx] = float(s[slot])
            for i, inj in mine:
                if inj.kind == "freeze":
                    key = (i, j)
                    if key not in self._frozen:
                        self._frozen[key] = (list(values), counters[j])
                    frozen_values, _ = self._frozen[key]
                    for signal_idx, _slot in slots:
                        values[signal_idx] = frozen_values[signal_idx]
                elif inj.kind == "bias":
                    for signal_idx, _slot in slots:
                        values[signal_idx] += inj.value
                elif inj.kind == "noise":
                    for signal_idx, _slot in slots:
                        values[signal_idx] += inj.value * float(self._rng.standard_normal())
                elif inj.kind in ("scale", "reverse"):
                    factor = -1.0 if inj.kind == "reverse" else inj.value
                    for signal_idx, _slot in slots:
                        values[signal_idx] *= factor
            stuck = [(i, inj) for i, inj in mine if inj.kind == "freeze" and inj.mode == "stop"]
            if counter_idx >= 0:  # -1: a PDO without a counter
                values[counter_idx] = self._frozen[(stuck[0][0], j)][1] if stuck else counters[j]
            counters[j] = (counters[j] + 1) & 0xFF
            msg = new_message(codec)
            if codec.encode(values, msg.data):
                self._stats.sensor_saturations += 1
            send = True
            delay_s = 0.0
            for _, inj in mine:
                if inj.kind == "drop":
                    send = False
                elif inj.kind == "corrupt" and inj.mode == "dlc":
                    msg = can.Message(arbitration_id=msg.arbitration_id,
                                      is_extended_id=msg.is_extended_id,
                                      data=msg.data[:-1], dlc=codec.dlc - 1, is_rx=False)
                elif inj.kind == "corrupt":
                    _corrupt_range(codec, msg)
                elif inj.kind == "delay":
                    delay_s = max(delay_s, inj.value)
            for _, inj in mine:
                self._count(inj)
            if not send:
                continue
            if delay_s > 0.0 and self._lockstep and delay_s < self._period_s:
                self._before_sync.append(msg)  # after the receive window, before the next SYNC
            elif delay_s > 0.0:
                # Lockstep: a period or more: with the next SYNC.
                self._delayed.append((now_s + delay_s if not self._lockstep else 0.0, msg))
            else:
                self._send(msg)


def _corrupt_range(codec: FrameCodec, msg: can.Message) -> None:
    """Put the first signal (other than Counter) that can be out of its DBC range there."""
    order = "big" if codec.big_endian else "little"
    v = int.from_bytes(msg.data, order)
    for sig in codec.signals:
        raw = out_of_range_raw(sig)
        if raw is not None and sig.name != "Counter":
            v = (v & ~(sig.mask << sig.shift)) | ((raw & sig.mask) << sig.shift)
            break
    msg.data[:] = v.to_bytes(codec.dlc, order)
