"""Structured logs: structlog, JSON lines on stdout (journald keeps one event per line), or
readable ``key=value`` lines when stdout is a terminal.

A log line must never end or stall the control loop. Written directly, a stdout whose reader
went away raises, and one whose reader does not read blocks the writer as soon as the pipe is
full (64 KiB). So the command's process logs through a queue (``configure(queued=True)``):
the event is rendered in the caller's thread and put on a bounded queue without waiting; one
writer thread writes the lines out. A full queue drops the line, and every line that could
not be written (queue full, broken pipe, full disk) is counted: ``dropped_lines()``, and a
``log_lines_dropped`` event once the stream takes lines again. ``write_text`` puts other text
(the progress line, the run's setup on stderr) on the same queue, in order with the log.

Under systemd, stdout and stderr are the journal's stream socket, whose device and inode
``JOURNAL_STREAM`` names (systemd.exec(5)). Written there, every line starts with its
sd-daemon(3) priority, ``<3>`` for an error (a fault) to ``<7>`` for debug, which journald
strips and stores as the line's PRIORITY: ``journalctl -p err`` shows the faults, and
``journalctl -o cat`` gives the JSON lines as they were. A stream that is not the journal (a
terminal, a pipe, a file, also with JOURNAL_STREAM inherited) gets no prefix.
"""

from __future__ import annotations

import contextlib
import datetime
import json as json_module
import os
import queue
import sys
import threading
import time
from collections.abc import Callable
from typing import TextIO

import structlog

MAX_QUEUED_LINES = 4096  # about 1 MB of JSON lines: minutes of a warning a second
DRAIN_TIMEOUT_S = 2.0  # a command's last wait for its lines; a reader that never reads loses them

# sd-daemon(3) priorities, by structlog's method names (syslog levels: 3 err ... 7 debug).
ERR, WARNING, NOTICE, INFO, DEBUG = 3, 4, 5, 6, 7
PRIORITIES = {"critical": 2, "fatal": 2, "error": ERR, "exception": ERR, "failure": ERR,
              "warning": WARNING, "warn": WARNING, "info": INFO, "msg": INFO, "debug": DEBUG}

_dropped = [0]  # log lines (and text chunks) that could not be written, since the start
_broken: set[int] = set()  # fileno of streams whose pipe broke: written no more


def discard(stream: TextIO) -> None:
    """Point a stream whose pipe broke at /dev/null: nothing more reaches its reader, and the
    interpreter's exit then has nothing to complain about (best effort)."""
    with contextlib.suppress(OSError, ValueError):
        os.dup2(os.open(os.devnull, os.O_WRONLY), stream.fileno())


def _key(stream: TextIO) -> int:
    try:
        return stream.fileno()
    except (OSError, ValueError, AttributeError):  # in-memory streams (tests): by identity
        return id(stream)


_journal: dict[int, bool] = {}  # fileno -> is the journal's stream (asked once per stream)


def is_journal(stream: TextIO) -> bool:
    """Whether ``stream`` is journald's stream socket: ``JOURNAL_STREAM`` ("DEV:INODE") names
    exactly it (a pipe or a file the service's process was redirected to does not match)."""
    try:
        key = stream.fileno()
    except (OSError, ValueError, AttributeError):
        return False  # an in-memory stream
    known = _journal.get(key)
    if known is None:
        known = False
        with contextlib.suppress(OSError, ValueError):
            dev, ino = (int(part) for part in os.environ.get("JOURNAL_STREAM", "").split(":"))
            st = os.fstat(key)
            known = (st.st_dev, st.st_ino) == (dev, ino)
        _journal[key] = known
    return known


def reset_journal() -> None:
    """Forget which streams are the journal (after JOURNAL_STREAM or a file descriptor was
    changed: tests)."""
    _journal.clear()


def with_priority(stream: TextIO, text: str, priority: int) -> str:
    """``text`` with ``<priority>`` before each of its lines when ``stream`` is the journal;
    as it is otherwise."""
    if not text or not is_journal(stream):
        return text
    prefix = f"<{priority}>"
    return "\n".join(prefix + line if line else line for line in text.split("\n"))


def say(text: str, priority: int = INFO, stream: TextIO | None = None) -> None:
    """``print(text, file=stream)`` (default: sys.stderr as it is now), with the priority of
    every line when the stream is the journal. Raises as print does: for output whose
    failure the caller counts (a command's summary)."""
    stream = stream if stream is not None else sys.stderr
    stream.write(with_priority(stream, text + "\n", priority))
    stream.flush()


def _write(stream: TextIO, text: str) -> bool:
    """Write and flush; False (counted) if the line is lost. After a broken pipe the stream
    takes nothing more."""
    key = _key(stream)
    if key in _broken:
        _dropped[0] += 1
        return False
    try:
        stream.write(text)
        stream.flush()
        return True
    except BrokenPipeError:
        _broken.add(key)
        discard(stream)
    except (OSError, ValueError):
        pass
    _dropped[0] += 1
    return False


class _Writer:
    """The queue and its one writer thread (started with the first queued line)."""

    def __init__(self, max_lines: int):
        self.queue: queue.Queue[tuple[TextIO, str, bool]] = queue.Queue(max_lines)
        self.thread: threading.Thread | None = None
        self.reported = 0  # dropped lines already reported by a log_lines_dropped event

    def put(self, stream: TextIO, text: str, is_log: bool) -> None:
        if self.thread is None:
            self.thread = threading.Thread(target=self._drain_forever, name="ehs-rt-log",
                                           daemon=True)
            self.thread.start()
        try:
            self.queue.put_nowait((stream, text, is_log))
        except queue.Full:
            _dropped[0] += 1

    def _drain_forever(self) -> None:
        q = self.queue
        while True:
            stream, text, is_log = q.get()
            try:
                ok = _write(stream, text)
                if ok and is_log and _dropped[0] > self.reported and q.empty():
                    self._report(stream)
            finally:
                q.task_done()

    def _report(self, stream: TextIO) -> None:
        lost, self.reported = _dropped[0] - self.reported, _dropped[0]
        now = datetime.datetime.now(datetime.UTC).isoformat()
        line = json_module.dumps({"lost": lost, "lost_total": _dropped[0],
                                  "event": "log_lines_dropped", "level": "warning",
                                  "timestamp": now}) + "\n"
        _write(stream, with_priority(stream, line, WARNING))

    def drain(self, timeout_s: float) -> bool:
        """Wait until every queued line is written (True) or ``timeout_s`` has passed."""
        give_up = time.monotonic() + timeout_s
        with self.queue.all_tasks_done:
            while self.queue.unfinished_tasks:
                left = give_up - time.monotonic()
                if left <= 0:
                    return False
                self.queue.all_tasks_done.wait(left)
        return True


_writer = _Writer(MAX_QUEUED_LINES)  # one queue and thread for the process
_queued = [False]  # configure(queued=True): log through it


class _SafeLogger:
    """structlog's print logger, except that a log line can never end or block the run:
    through the queue when there is one, else written here (a failure drops and counts it)."""

    def __init__(self, stream: TextIO | None):
        self._stream = stream

    def _line(self, message: str, priority: int) -> None:
        stream = self._stream if self._stream is not None else sys.stdout
        if is_journal(stream):
            message = f"<{priority}>{message}"
        if _queued[0]:
            _writer.put(stream, message + "\n", True)
        else:
            _write(stream, message + "\n")

    def msg(self, message: str) -> None:
        self._line(message, INFO)

    def __getattr__(self, name: str) -> Callable[[str], None]:
        # structlog calls the method of the event's level: debug, info, warning, error, ...
        priority = PRIORITIES.get(name)
        if priority is None:
            raise AttributeError(name)
        return lambda message: self._line(message, priority)


def write_text(stream: TextIO, text: str, priority: int = INFO) -> None:
    """Text that is not a log event (the progress line, the setup line), in order with the
    log: queued when the log is, never raising; each line with ``priority`` in the journal."""
    text = with_priority(stream, text, priority)
    if _queued[0]:
        _writer.put(stream, text, False)
    else:
        _write(stream, text)


def is_tty(stream: object) -> bool:
    """Whether ``stream`` is a terminal (False for anything that cannot say)."""
    try:
        return bool(stream.isatty())
    except (AttributeError, OSError, ValueError):
        return False


class QueuedText:
    """A write-only stream for :class:`ehs_rt.progress.Progress` that goes through
    ``write_text`` (a tty stays a tty, for the redrawn line)."""

    def __init__(self, stream: TextIO):
        self.stream = stream

    def write(self, text: str) -> int:
        write_text(self.stream, text)
        return len(text)

    def flush(self) -> None:
        pass  # the writer flushes every chunk

    def isatty(self) -> bool:
        return is_tty(self.stream)


def drain(timeout_s: float = DRAIN_TIMEOUT_S) -> bool:
    """Wait for the queued lines (a command's end, before it prints its result); False if
    the stream did not take them in ``timeout_s``."""
    return _writer.drain(timeout_s)


def dropped_lines() -> int:
    """How many log lines could not be written so far (see the module's docstring)."""
    return _dropped[0]


def configure(stream: TextIO | None = None, json: bool | None = None, *,
              queued: bool = False) -> None:
    """Route every ehs-rt log event to ``stream`` (default: whatever sys.stdout is when the
    event is written); JSON unless it is a TTY (``json`` forces either). ``queued``: through
    the bounded queue and its writer thread (the ehs-rt command); otherwise written in the
    caller's thread (a library's use, tests), after what is still queued."""
    if json is None:
        with contextlib.suppress(OSError, ValueError):
            json = not (stream or sys.stdout).isatty()
        json = True if json is None else json
    renderer = (structlog.processors.JSONRenderer() if json
                else structlog.dev.ConsoleRenderer(colors=False))
    if not queued:
        drain()
    _queued[0] = queued
    structlog.configure(
        processors=[structlog.processors.add_log_level,
                    structlog.processors.TimeStamper(fmt="iso", utc=True),
                    structlog.processors.format_exc_info, renderer],
        logger_factory=lambda *_args: _SafeLogger(stream),
        cache_logger_on_first_use=False)


def get() -> structlog.typing.FilteringBoundLogger:
    return structlog.get_logger("ehs-rt")
