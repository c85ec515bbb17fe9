"""A python-can bus for peers in one process: the simulation's in-process CAN.

python-can's ``virtual`` interface deep-copies every frame for every receiver and hands it
over through a locked ``queue.Queue``; ``BusABC.recv`` adds clock reads, filter matching
and a logging call per frame. For a controller and a simulated plant serviced by the same
loop that is most of a cycle's bus work (docs/performance.md). This bus keeps python-can's
interface and semantics — every receiver gets its own copy of the frame, stamped with the
send time; a bus does not receive its own frames unless asked; filters apply — but copies
only what a frame is (ID, flags, up to 8 data bytes) and queues it on a ``deque``.

``collections.deque`` appends and pops are atomic in CPython, so a reader in another
thread (the recorder) is safe; a blocking ``recv`` there polls, which is fine for a
recorder and not used on the hot path (the loop receives with timeout 0). A bounded bus
(the recorder's) takes a lock around the full-queue test with its append and around each
pop, so that a frame popped between the two is not counted as dropped; the loop's buses
are unbounded and take none.
"""

from __future__ import annotations

import threading
import time
from collections import deque

import can

_channels: dict[str, list[InProcessBus]] = {}
_channels_lock = threading.Lock()
POLL_S = 0.0005  # a blocking receive looks again this often


def _copy(msg: can.Message, timestamp: float, channel: str) -> can.Message:
    # Message.__init__ validates and converts; a frame we already hold needs neither.
    m = object.__new__(can.Message)
    m.timestamp = timestamp
    m.arbitration_id = msg.arbitration_id
    m.is_extended_id = msg.is_extended_id
    m.is_remote_frame = msg.is_remote_frame
    m.is_error_frame = msg.is_error_frame
    m.channel = channel
    m.dlc = msg.dlc
    m.data = bytearray(msg.data)
    m.is_fd = msg.is_fd
    m.is_rx = True
    m.bitrate_switch = msg.bitrate_switch
    m.error_state_indicator = msg.error_state_indicator
    return m


class InProcessBus(can.BusABC):
    """Buses on the same ``channel`` name in this process see each other's frames."""

    def __init__(self, channel: str = "ehs", receive_own_messages: bool = False,
                 can_filters: can.typechecking.CanFilters | None = None,
                 max_queue: int | None = None, **kwargs: object):
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)
        self.channel_id = str(channel)
        self.channel_info = f"in-process CAN channel {self.channel_id!r}"
        self.receive_own_messages = receive_own_messages
        # Bounded (a recorder's bus): a full queue drops its oldest frame, counted here.
        self._queue: deque[can.Message] = deque(maxlen=max_queue)
        self.max_queue = max_queue
        self.dropped = 0
        self._lock = threading.Lock() if max_queue is not None else None
        self._open = True
        with _channels_lock:
            self._peers = _channels.setdefault(self.channel_id, [])
            self._peers.append(self)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if not self._open:
            raise can.CanOperationError("the bus is shut down")
        now = time.time()
        for bus in self._peers:
            if bus is not self or self.receive_own_messages:
                frame = _copy(msg, now, self.channel_id)
                if bus._lock is None:
                    bus._queue.append(frame)
                    continue
                with bus._lock:
                    if len(bus._queue) == bus.max_queue:
                        bus.dropped += 1
                    bus._queue.append(frame)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        # The loop's case, without BusABC.recv's clock reads and logging: no filters.
        if self._filters is None:
            queue = self._queue
            if queue:
                # The loop's unbounded bus takes no lock: no call beyond the deque's own.
                return queue.popleft() if self._lock is None else self._pop()
            if timeout == 0.0:
                return None
        return super().recv(timeout)

    def _pop(self) -> can.Message | None:
        queue = self._queue
        if self._lock is None:
            return queue.popleft() if queue else None
        with self._lock:
            return queue.popleft() if queue else None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        queue = self._queue
        if queue:
            return self._pop(), False
        if timeout is not None and timeout <= 0.0:
            return None, False
        deadline = None if timeout is None else time.monotonic() + timeout
        while not queue and self._open:
            if deadline is not None and time.monotonic() >= deadline:
                return None, False
            time.sleep(POLL_S)
        return self._pop(), False

    def shutdown(self) -> None:
        if self._open:
            self._open = False
            with _channels_lock:
                self._peers.remove(self)
                if not self._peers:
                    _channels.pop(self.channel_id, None)
        super().shutdown()
