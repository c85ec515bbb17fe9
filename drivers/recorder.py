"""Every frame on a CAN channel into a python-can log file (``run --record``), rotated by
size or age for a long run (python-can's rotating logger), and read back in order."""

from __future__ import annotations

import contextlib
import os
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import can

from ehs_rt import log
from ehs_rt.drivers.can_backend import make_bus
from ehs_rt.drivers.codec import VALVE_FRAMES, FrameMap
from ehs_rt.ehst import part_base, part_path, part_paths
from ehs_rt.storage import StorageCaps
from ehs_rt.telemetry import LossReport, describe_error

# Frames the recorder's bus holds while the file is behind (an in-process bus: a socket's
# buffer is the kernel's): ~25 s of the 1 kHz rate's ~2,000 frames a second, some 10 MB.
RECORDER_QUEUE_FRAMES = 50_000
_BATCH_FRAMES = 1000  # frames written between two flushes at most


class RotatingRecording(can.SizedRotatingLogger):
    """python-can's size-rotating logger, also rotating by age (``max_age_s``; 0: never),
    its closed parts named as the telemetry's (``frames.part0000.blf``, ...: the file being
    written keeps the name given). A rotation happens in ``on_message_received``, i.e. in
    the recorder's thread, never in the control loop."""

    def __init__(self, path: str | os.PathLike[str], max_bytes: int = 0,
                 max_age_s: float = 0.0):
        super().__init__(path, max_bytes)
        self.max_age_s = float(max_age_s)
        self._opened_s = time.monotonic()
        self.namer = lambda _default: str(part_path(self.base_filename, self.rollover_count))

    def should_rollover(self, msg: can.Message) -> bool:
        return super().should_rollover(msg) or (
            self.max_age_s > 0 and time.monotonic() - self._opened_s >= self.max_age_s)

    def do_rollover(self) -> None:
        super().do_rollover()
        self._opened_s = time.monotonic()


def open_log(path: str, rotate_bytes: int = 0, rotate_s: float = 0.0) -> can.Listener:
    """The writer of ``path``: rotating (:class:`RotatingRecording`) when asked to and
    ``path`` is a regular file (never a device or a pipe, which a rotation would rename),
    python-can's plain Logger otherwise."""
    target = Path(path)
    if (rotate_bytes > 0 or rotate_s > 0) and (not target.exists() or target.is_file()):
        return RotatingRecording(path, rotate_bytes, rotate_s)
    return can.Logger(path)


def recording_parts(path: str | os.PathLike[str]) -> list[Path]:
    """A rotated recording's files in the order they were written (the closed parts, then
    the file written last); ``path`` is the recording, any of its parts, or a run directory
    with one recording in it (:func:`run_recording`)."""
    path = Path(path)
    if path.is_dir():
        path = run_recording(path)
    return part_paths(path)


# What python-can writes (can.Logger by suffix); the telemetry (.ehst) is none of them.
RECORDING_SUFFIXES = (".log", ".asc", ".blf", ".csv", ".txt", ".mf4", ".db")


def run_recording(run_dir: str | os.PathLike[str]) -> Path:
    """The recording in a run directory (``run --runs-dir DIR --record NAME``): the one file
    there, rotated parts aside, with a recording's suffix. ValueError: none, or several."""
    run_dir = Path(run_dir)
    bases = sorted({part_base(p) for p in run_dir.iterdir()
                    if p.is_file() and p.suffix.lower() in RECORDING_SUFFIXES})
    if len(bases) != 1:
        found = ", ".join(p.name for p in bases) or "none"
        raise ValueError(f"{run_dir}: expected one CAN recording in the run directory "
                         f"(--record), found {found}: name the file")
    return bases[0]


class Recorder:
    """Every frame on the channel into a python-can log file (.log, .asc, .blf by suffix),
    from a bus of its own so that it sees both sides of the traffic. Its thread only moves
    frames from that bus to the file, flushing after each batch; close() drains what is left.

    Nothing it does can grow without bound: the bus holds at most ``max_queue_frames`` (the
    oldest are dropped when the thread falls behind), and a write error (a full disk) stops
    the file but not the thread, which goes on draining the bus. Every frame that does not
    reach the file is counted in ``lost_frames`` and told by ``loss`` (a LossReport: a
    warning with the cause and path at once, then rate-limited, the total at close).

    ``rotate_bytes`` / ``rotate_s`` rotate the file (:class:`RotatingRecording`); after each
    rotation, in this thread, a ``recording_rotated`` event and the storage caps' check."""

    def __init__(self, interface: str, channel: str, path: str,
                 warn: Callable[..., object] | None = None,
                 max_queue_frames: int = RECORDER_QUEUE_FRAMES, rotate_bytes: int = 0,
                 rotate_s: float = 0.0, caps: StorageCaps | None = None):
        self.path = path
        self.bus = make_bus(interface, channel, max_queue=max_queue_frames)
        self.max_queue_frames = max_queue_frames
        try:
            self.logger = open_log(path, rotate_bytes, rotate_s)
        except BaseException:
            self.bus.shutdown()
            raise
        self.caps = caps
        if caps is not None:
            caps.current("recording", path, rotate_bytes)
        self.rotations: list[dict] = []  # each closed part: path, frames
        self._part_frames_start = 0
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
        rotated_before = getattr(self.logger, "rollover_count", 0)
        written = closed = 0  # closed: the batch's frames in a part already closed (on disk)
        try:
            for m in batch:
                self.logger.on_message_received(m)
                if getattr(self.logger, "rollover_count", 0) != rotated_before:
                    rotated_before += 1  # the frames before m are in the part just closed
                    closed = written
                    self._rotated(self.frames_written + written)
                written += 1
            file = getattr(getattr(self.logger, "writer", self.logger), "file", None)
            if file is not None:
                file.flush()  # so a full disk shows here, with this batch's count
        except OSError as exc:
            # A text log cut inside a line cannot be appended to again: the file stops here.
            self.error = exc
            self.frames_written += closed
            self.loss.lost_some(len(batch) - closed, f"{describe_error(exc)} ({self.path})")
            return
        self.frames_written += written

    def _rotated(self, frames_before: int) -> None:
        """A part was closed: ``frames_before`` frames had been written when the message that
        opened the next part came (it is in the new one)."""
        number = len(self.rotations)
        done = {"path": str(part_path(self.logger.base_filename, number)), "part": number,
                "frames": frames_before - self._part_frames_start, "unix_s": time.time()}
        self._part_frames_start = frames_before
        self.rotations.append(done)
        with contextlib.suppress(Exception):
            log.get().info("recording_rotated", **done, next_part=number + 1)
        if self.caps is not None:
            self.caps.enforce("recording rotated")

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
    for msg in read_recording(path):
        name = by_id.get(msg.arbitration_id)
        if name is not None and not msg.is_error_frame:
            codec = frame_map[name]
            values = [0.0] * len(codec.signals)
            codec.decode(bytes(msg.data), values)
            last[name] = values[codec.signal("Command")]
    return last


def read_recording(path: str | os.PathLike[str]) -> Iterator[can.Message]:
    """Every frame of a recording, across its rotated parts in order (python-can's
    LogReader on each)."""
    for part in recording_parts(path) or [Path(path)]:
        yield from can.LogReader(str(part))
