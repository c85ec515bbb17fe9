"""Crash-tolerant telemetry: a preallocated ring filled by the loop, drained to disk by a thread.

The control loop calls ``TelemetryRing.push(row)`` once per cycle; that copies the row into a
buffer allocated once and bumps two counters, so the hot path allocates nothing that survives
the call and never blocks or waits on I/O. A ``TelemetryWriter`` thread takes the rows pushed
since its last pass every ``flush_interval_s`` and appends them to an append-only file as one
self-describing chunk, then fsyncs. ``close()`` writes the rest (call it on SIGTERM and on normal
exit); after a SIGKILL or power loss at most about one flush interval of rows is missing.

A write that fails (a full disk: ENOSPC) loses that pass's rows, never the loop: the file is cut
back to its last complete chunk and the next pass tries again, so writing resumes when space
comes back. Every lost row is counted (``TelemetryWriter.lost_rows``, with the rows the ring
dropped) and told by a :class:`LossReport`: a warning with the cause and the path at once, then
at most one per ``LOSS_REPORT_INTERVAL_S`` while rows go on being lost, and the total at close.

A long run's file rotates (``rotate_bytes``, ``rotate_s``: runtime.yaml's ``storage``): in
the writer's thread, between two chunks, the file is renamed to its part's name
(``telemetry.part0000.ehst``, ...) and a new one begins with the same header plus the
part's number and first row (:mod:`ehs_rt.ehst`); then the storage caps are checked
(:class:`ehs_rt.storage.StorageCaps`). The loop's ``push`` is untouched by it.

The file's format and its reader are :mod:`ehs_rt.ehst` (numpy only, no numba: for
analysis and export); ``read_telemetry`` and ``TelemetryData`` are the same here.
"""

from __future__ import annotations

import contextlib
import errno
import math
import os
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ehs_rt import log
from ehs_rt.ehst import (  # the format, and the reader under its old names here
    CHUNK_HEADER,
    CHUNK_HEADER_BYTES,
    CHUNK_MAGIC,
    DTYPE,
    FILE_MAGIC,
    FORMAT_VERSION,
    TelemetryData,
    chunk_header,
    file_header,
    part_path,
    read_telemetry,
)
from ehs_rt.storage import StorageCaps

__all__ = ["CHUNK_HEADER", "CHUNK_HEADER_BYTES", "CHUNK_MAGIC", "FILE_MAGIC", "FORMAT_VERSION",
           "LossReport", "TelemetryData", "TelemetryRing", "TelemetryWriter", "describe_error",
           "read_telemetry"]

DEFAULT_CAPACITY_ROWS = 8192  # > 8 s at 1 kHz: the writer (4 passes a second) never laps
MAX_FLUSH_INTERVAL_S = 1.0  # the requirement: at most 1 s of rows lost on SIGKILL
LOSS_REPORT_INTERVAL_S = 10.0  # while losses go on, one warning per this interval
CAP_CHECK_S = 5.0  # the writer checks the storage caps this often (and at each rotation)
ROTATE_RETRY_S = 10.0  # after a rotation failed (the directory not writable): try again


class TelemetryRing:
    """Rows of ``len(columns)`` float64 values in a buffer allocated once.

    One producer (the loop) calls ``push``; one consumer (the writer) calls ``drain_into``.
    No lock: the producer publishes a row by advancing ``_pushed`` after copying it, and
    announces the slot it is about to overwrite by advancing ``_started`` before; the consumer
    copies first and checks ``_started`` afterwards, so a row the producer may have
    overwritten during the copy is counted as dropped rather than written torn. Under the GIL
    these attribute stores are seen in program order by the other thread.
    """

    def __init__(self, columns: tuple[str, ...], capacity_rows: int = DEFAULT_CAPACITY_ROWS):
        if not columns:
            raise ValueError("at least one column")
        if len(set(columns)) != len(columns):
            raise ValueError(f"duplicate column names in {columns!r}")
        if capacity_rows < 1:
            raise ValueError("capacity_rows must be >= 1")
        self.columns: tuple[str, ...] = tuple(columns)
        self.capacity_rows = int(capacity_rows)
        self._buf = np.zeros((self.capacity_rows, len(self.columns)), dtype=DTYPE)
        self._started = 0  # rows whose copy into the buffer has begun
        self._pushed = 0  # rows fully copied in (published to the consumer)
        self._consumed = 0  # next row the consumer will take
        self._dropped_counted = 0  # rows the consumer found overwritten

    @property
    def n_cols(self) -> int:
        return len(self.columns)

    @property
    def pushed(self) -> int:
        """Rows pushed since creation (the next row's sequence number)."""
        return self._pushed

    @property
    def dropped(self) -> int:
        """Rows lost because the consumer fell more than ``capacity_rows`` behind: those it
        already skipped plus those overwritten and not yet taken."""
        lapped = self._pushed - self._consumed - self.capacity_rows
        return self._dropped_counted + max(lapped, 0)

    def push(self, row: np.ndarray) -> None:
        """Copy one row in. Hot path: no allocation that outlives the call, no lock, no I/O;
        when the consumer is behind, the oldest unwritten row is overwritten (never blocks)."""
        i = self._pushed
        self._started = i + 1
        self._buf[i % self.capacity_rows] = row
        self._pushed = i + 1

    def drain_into(self, out: np.ndarray) -> tuple[int, int]:
        """Move the rows pushed since the last drain into ``out[:n]`` (consumer side).

        Returns ``(first_row, n)``: the sequence number of ``out[0]`` and the row count.
        ``out`` must have ``capacity_rows`` rows. Rows overwritten before or during the copy
        are skipped and added to ``dropped``.
        """
        cap = self.capacity_rows
        end = self._pushed
        start = max(self._consumed, end - cap)  # older rows are gone already
        n = end - start
        if n > 0:
            s = start % cap
            first = min(n, cap - s)
            out[:first] = self._buf[s:s + first]
            out[first:n] = self._buf[:n - first]
            # Slot of row j is reused by row j + cap; rows started so far are < _started.
            # A producer more than a ring ahead by now has overwritten all n: none is kept,
            # and rows from ``end`` on are the next drain's to count, not this one's.
            safe_start = min(end, max(start, self._started - cap))
            if safe_start > start:
                skip = safe_start - start
                out[:n - skip] = out[skip:n].copy()
                start, n = safe_start, n - skip
        self._dropped_counted += start - self._consumed
        self._consumed = end
        return start, n


def _write_all(fd: int, data: memoryview | bytes) -> None:
    view = memoryview(data).cast("B")
    while view:
        written = os.write(fd, view)
        view = view[written:]


def _fsync_dir(path: Path) -> None:
    # So that the new file's directory entry survives a power loss, not only its data.
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


_datasync = getattr(os, "fdatasync", os.fsync)


def describe_error(exc: BaseException) -> str:
    """'ENOSPC: No space left on device' for an OSError, the repr otherwise."""
    if isinstance(exc, OSError) and exc.errno is not None:
        return f"{errno.errorcode.get(exc.errno, exc.errno)}: {exc.strerror}"
    return repr(exc)


class LossReport:
    """Losses of one recording (telemetry rows, recorded frames) told loudly, not endlessly.

    The first loss is a warning at once, with its cause and the path; while losses go on, at
    most one warning per ``interval_s`` with the count so far; a recovery is told once; and
    ``final()`` tells the total. ``lost`` is the count (a plain int: the loop may read it every
    cycle). ``warn(event, **values)`` defaults to the run's log.
    """

    def __init__(self, source: str, path: str | os.PathLike[str], unit: str,
                 warn: Callable[..., object] | None = None,
                 interval_s: float = LOSS_REPORT_INTERVAL_S,
                 clock: Callable[[], float] = time.monotonic):
        self.source = source
        self.path = str(path)
        self.unit = unit  # "rows", "frames"
        self.lost = 0
        self.cause: str | None = None  # the first cause
        self.failing = False  # the last attempt lost
        self._warn = warn
        self._interval_s = interval_s
        self._clock = clock
        self._next_s = -math.inf
        self._told = 0  # lost as of the last warning

    def _say(self, event: str, **values: object) -> None:
        warn = self._warn if self._warn is not None else log.get().warning
        # A report that fails (its stream gone) must not end the recording.
        with contextlib.suppress(Exception):
            warn(event, source=self.source, path=self.path, **values)

    def lost_some(self, n: int, cause: str) -> None:
        """``n`` more lost because of ``cause``."""
        if n <= 0:
            return
        self.lost += n
        self.failing = True
        now = self._clock()
        first = self.cause is None
        if first:
            self.cause = cause
        if first or now >= self._next_s:
            self._next_s = now + self._interval_s
            self._told = self.lost
            self._say(f"{self.source}_lost", cause=cause, first=first,
                      **{f"{self.unit}_lost": self.lost})

    def recovered(self) -> None:
        """A write succeeded after losses."""
        if self.failing:
            self.failing = False
            self._say(f"{self.source}_resumed", **{f"{self.unit}_lost": self.lost})

    def final(self) -> None:
        """The total, if anything was lost (at close)."""
        if self.lost:
            self._say(f"{self.source}_lost", cause=self.cause, final=True,
                      **{f"{self.unit}_lost": self.lost})


class TelemetryWriter:
    """Appends the ring's rows to ``path`` (created; an existing file is an error, so a run
    never clobbers another) as one chunk per pass, every ``flush_interval_s``, fsynced.

    ``start=False`` runs no thread: the caller drives ``write_pending()`` itself (tests, or an
    integration that drains from a thread of its own). A failed write (OSError) loses that
    pass's rows, cuts the file back to its last complete chunk and is tried again next pass;
    losses are counted in ``lost_rows`` and told by ``loss`` (a :class:`LossReport`; ``warn``
    is its sink). ``error`` keeps the first failure. The loop's ``push`` is never affected.
    """

    def __init__(self, ring: TelemetryRing, path: str | os.PathLike[str],
                 flush_interval_s: float = 0.25, meta: dict[str, Any] | None = None,
                 start: bool = True, warn: Callable[..., object] | None = None,
                 rotate_bytes: int = 0, rotate_s: float = 0.0,
                 caps: StorageCaps | None = None):
        if not 0.0 < flush_interval_s <= MAX_FLUSH_INTERVAL_S:
            raise ValueError(f"flush_interval_s must be in (0, {MAX_FLUSH_INTERVAL_S}] s")
        self.ring = ring
        self.path = Path(path)
        self.flush_interval_s = float(flush_interval_s)
        self.chunks_written = 0
        self.rows_written = 0
        self.error: BaseException | None = None
        self.loss = LossReport("telemetry", self.path, "rows", warn)
        # Rotation (0: never): a part is closed before a chunk would take it past
        # rotate_bytes, or once it is rotate_s old; the caps are checked then.
        self.rotate_bytes = int(rotate_bytes)
        self.rotate_s = float(rotate_s)
        self.caps = caps
        self.part = 0  # the number of the part being written
        self.rotations: list[dict] = []  # each closed part: path, rows, bytes
        self._meta = dict(meta or {})
        self._run_id = uuid.uuid4().hex  # ties the parts of this run together
        self._renamed = False  # the current part has its closed name, the next is not open
        self._next_rotate_try_s = -math.inf
        self._part_chunks = 0
        self._part_rows = 0
        self._scratch = np.zeros_like(ring._buf)  # allocated once, like the ring
        self._lock = threading.Lock()  # the thread and close() / write_pending() callers
        self._stop = threading.Event()
        self._closed = False
        self._cannot_cut = False  # the file could not be cut back: nothing more is appended
        self._dropped_seen = 0  # ring.dropped as of the last pass
        self._fd, self._good_bytes = self._open_part(0, ring.pushed)
        if caps is not None:
            caps.current("telemetry", self.path, self.rotate_bytes)
        self._thread: threading.Thread | None = None
        if start:
            self._thread = threading.Thread(target=self._run, name="telemetry-writer",
                                            daemon=True)
            self._thread.start()

    def _open_part(self, number: int, first_row: int) -> tuple[int, int]:
        """Create ``path`` (never over an existing file) with the header of part ``number``,
        whose first row is ``first_row``; (fd, bytes written)."""
        meta = dict(self._meta)
        if self.rotate_bytes > 0 or self.rotate_s > 0:  # a writer that never rotates: as before
            meta["part"] = {"number": number, "first_row": int(first_row),
                            "run_id": self._run_id}
        header = file_header(self.ring.columns, meta)
        flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND | getattr(os, "O_CLOEXEC", 0)
        fd = os.open(self.path, flags, 0o644)
        try:
            _write_all(fd, header)
            os.fsync(fd)
        except BaseException:
            os.close(fd)
            raise
        _fsync_dir(self.path.parent)
        self._part_started_s = time.monotonic()
        self._part_chunks = self._part_rows = 0
        return fd, len(header)

    @property
    def lost_rows(self) -> int:
        """Rows pushed that are not in the file: failed writes and the ring's overflow."""
        return self.loss.lost + self.ring.dropped - self._dropped_seen

    def _run(self) -> None:
        # Absolute deadlines, so the time spent writing does not stretch the interval.
        next_s = time.monotonic() + self.flush_interval_s
        next_cap_s = next_s + CAP_CHECK_S
        while not self._stop.wait(max(next_s - time.monotonic(), 0.0)):
            next_s = max(next_s + self.flush_interval_s, time.monotonic())
            self.write_pending()
            if self.caps is not None and next_s >= next_cap_s:
                next_cap_s = next_s + CAP_CHECK_S
                self.caps.enforce("periodic check")

    def write_pending(self) -> int:
        """Append everything pushed since the last pass as one chunk and fsync it; returns the
        number of rows written (0: nothing to do, or the write failed and was counted)."""
        with self._lock:
            if self._closed:
                return 0
            first_row, n = self.ring.drain_into(self._scratch)
            dropped = self.ring.dropped
            if dropped > self._dropped_seen:
                self.loss.lost_some(dropped - self._dropped_seen,
                                    "the writer fell a whole ring behind")
                self._dropped_seen = dropped
            if n == 0:
                return 0
            if self._cannot_cut:
                self.loss.lost_some(n, self.loss.cause or "the file cannot be appended to")
                return 0
            # One chunk, or (rotating by size) as many as it takes for no part to pass
            # rotate_bytes: the rows go on in the next part from the row where one ends.
            done = 0
            while done < n:
                m = self._rows_that_fit(n - done)
                if m == 0 or self._rotation_due():
                    self._rotate(first_row + done)
                    m = self._rows_that_fit(n - done) or n - done  # a failed rotation: here
                rows = self._scratch[done:done + m]
                payload = memoryview(rows).cast("B")
                header = chunk_header(m, first_row + done, self.ring.n_cols, payload)
                try:
                    _write_all(self._fd, header)
                    _write_all(self._fd, payload)
                    _datasync(self._fd)
                except OSError as exc:
                    self._lost_chunk(n - done, exc)
                    return done
                self._good_bytes += len(header) + len(payload)
                self.chunks_written += 1
                self.rows_written += m
                self._part_chunks += 1
                self._part_rows += m
                done += m
            self.loss.recovered()
            return n

    def _rows_that_fit(self, n: int) -> int:
        """How many of ``n`` rows the part being written takes as one chunk before it would
        pass rotate_bytes (all when not rotating by size; at least one in an empty part)."""
        if self.rotate_bytes <= 0:
            return n
        row_bytes = self.ring.n_cols * DTYPE.itemsize
        room = (self.rotate_bytes - self._good_bytes - CHUNK_HEADER_BYTES) // row_bytes
        if self._part_chunks == 0:
            room = max(room, 1)
        return int(min(max(room, 0), n))

    def _rotation_due(self) -> bool:
        """The part is old enough to rotate (rotate_s); by size: _rows_that_fit."""
        return (self._part_chunks > 0 and self.rotate_s > 0
                and time.monotonic() - self._part_started_s >= self.rotate_s)

    def _rotate(self, first_row: int) -> None:
        """Close the part being written under its part's name and begin the next with row
        ``first_row``. The rename comes first, with the part still open: if it fails, the
        part goes on as it was; if the new file cannot be made, rows go on into the renamed
        part (its name and header agree) until it can. Nothing is lost either way."""
        if time.monotonic() < self._next_rotate_try_s:
            return  # it failed a moment ago: the rows go on into this part meanwhile
        closed = part_path(self.path, self.part)
        done = {"path": str(closed), "part": self.part, "rows": self._part_rows,
                "bytes": self._good_bytes, "unix_s": time.time()}
        try:
            if not self._renamed:
                os.rename(self.path, closed)
                self._renamed = True
            fd, size = self._open_part(self.part + 1, first_row)
        except OSError as exc:
            self._next_rotate_try_s = time.monotonic() + ROTATE_RETRY_S
            with contextlib.suppress(Exception):
                log.get().warning("telemetry_rotation_failed", path=str(self.path),
                                  error=describe_error(exc), retry_in_s=ROTATE_RETRY_S)
            return
        old_fd, self._fd = self._fd, fd
        with contextlib.suppress(OSError):
            os.close(old_fd)  # every chunk in it was fdatasync'ed
        self._good_bytes, self._renamed = size, False
        self._cannot_cut = False
        self.part += 1
        self.rotations.append(done)
        with contextlib.suppress(Exception):
            log.get().info("telemetry_rotated", **done, next_part=self.part,
                           next_first_row=int(first_row))
        if self.caps is not None:
            self.caps.current("telemetry", self.path, self.rotate_bytes)
            self.caps.enforce("telemetry rotated")

    def _lost_chunk(self, n: int, exc: OSError) -> None:
        if self.error is None:
            self.error = exc
        # A partial chunk would end what a reader can read: cut it off, so that the chunks
        # written once space comes back are readable (the gap in first_row shows the loss).
        try:
            os.ftruncate(self._fd, self._good_bytes)
        except OSError:
            self._cannot_cut = True
        self.loss.lost_some(n, f"{describe_error(exc)} ({self.path})")

    def close(self) -> None:
        """Stop the thread, write every row pushed so far, fsync, close; tell the total of any
        losses. Idempotent; safe from a SIGTERM handler (nothing here waits on the loop).
        Write errors are counted and reported, never raised: the run's end (its safe command,
        its exit status) must not depend on the disk."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join()
        try:
            self.write_pending()
        finally:
            with self._lock:
                if not self._closed:
                    self._closed = True
                    with contextlib.suppress(OSError):
                        os.close(self._fd)
                    self.loss.final()

    def __enter__(self) -> TelemetryWriter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
