"""Every frame on a CAN channel into a python-can log file (``run --record``)."""

from __future__ import annotations

import threading
from collections.abc import Callable

import can

from ehs_rt.drivers.can_backend import make_bus
from ehs_rt.drivers.codec import VALVE_FRAMES, FrameMap
from ehs_rt.telemetry import LossReport, describe_error

# Frames the recorder's bus holds while the file is behind (an in-process bus: a socket's
# buffer is the kernel's): ~25 s of the 1 kHz rate's ~2,000 frames a second, some 10 MB.
RECORDER_QUEUE_FRAMES = 50_000
_BATCH_FRAMES = 1000  # frames written between two flushes at most


class Recorder:
    """Every frame on the channel into a python-can log file (.log, .asc, .blf by suffix),
    from a bus of its own so that it sees both sides of the traffic. Its thread only moves
    frames from that bus to the file, flushing after each batch; close() drains what is left.

    Nothing it does can grow without bound: the bus holds at most ``max_queue_frames`` (the
    oldest are dropped when the thread falls behind), and a write error (a full disk) stops
    the file but not the thread, which goes on draining the bus. Every frame that does not
    reach the file is counted in ``lost_frames`` and told by ``loss`` (a LossReport: a
    warning with the cause and path at once, then rate-limited, the total at close)."""

    def __init__(self, interface: str, channel: str, path: str,
                 warn: Callable[..., object] | None = None,
                 max_queue_frames: int = RECORDER_QUEUE_FRAMES):
        self.path = path
        self.bus = make_bus(interface, channel, max_queue=max_queue_frames)
        self.max_queue_frames = max_queue_frames
        self.logger = can.Logger(path)
        self.loss = LossReport("recording", path, "frames", warn)
        self.frames_written = 0
        self.error: BaseException | None = None
        self._bus_dropped_seen = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._pump, name="recorder", daemon=True)
        self._thread.start()

    @property
    def lost_frames(self) -> int:
        """Frames not in the file: dropped from the full queue, or after a write error."""
        return self.loss.lost + getattr(self.bus, "dropped", 0) - self._bus_dropped_seen

    def _pump(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.05)
            if msg is not None:
                self._write_batch(msg)

    def _write_batch(self, msg: can.Message | None) -> None:
        batch: list[can.Message] = []
        while msg is not None:
            batch.append(msg)
            if len(batch) >= _BATCH_FRAMES:
                break
            msg = self.bus.recv(0.0)
        dropped = getattr(self.bus, "dropped", 0)
        if dropped > self._bus_dropped_seen:
            self.loss.lost_some(dropped - self._bus_dropped_seen,
                                f"the recorder fell behind: its queue of "
                                f"{self.max_queue_frames} frames was full")
            self._bus_dropped_seen = dropped
        if not batch:
            return
        if self.error is not None:  # the file stopped: drain, count
            self.loss.lost_some(len(batch), self.loss.cause or describe_error(self.error))
            return
        try:
            for m in batch:
                self.logger.on_message_received(m)
            file = getattr(self.logger, "file", None)
            if file is not None:
                file.flush()  # so a full disk shows here, with this batch's count
        except OSError as exc:
            # A text log cut inside a line cannot be appended to again: the file stops here.
            self.error = exc
            self.loss.lost_some(len(batch), f"{describe_error(exc)} ({self.path})")
            return
        self.frames_written += len(batch)

    def close(self) -> None:
        """Stop the thread, write what is left, close the file and the bus. Write errors are
        counted and reported, never raised: the run's end must not depend on the disk."""
        self._stop.set()
        self._thread.join()
        while (msg := self.bus.recv(0.0)) is not None:
            self._write_batch(msg)
        try:
            self.logger.stop()
        except OSError as exc:
            if self.error is None:
                self.error = exc
                self.loss.lost_some(1, f"{describe_error(exc)} ({self.path}), at close")
        self.loss.final()
        self.bus.shutdown()


def last_valve_commands(path: str, frame_map: FrameMap) -> dict[str, float]:
    """The command of each valve's last frame in a recording, decoded with the frame map
    (what the amplifiers were left with when the recording ended)."""
    by_id = {frame_map[name].frame_id: name for name in VALVE_FRAMES}
    last: dict[str, float] = {}
    for msg in can.LogReader(path):
        name = by_id.get(msg.arbitration_id)
        if name is not None and not msg.is_error_frame:
            codec = frame_map[name]
            values = [0.0] * len(codec.signals)
            codec.decode(bytes(msg.data), values)
            last[name] = values[codec.signal("Command")]
    return last
