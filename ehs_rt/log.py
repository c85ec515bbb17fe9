"""Structured logs: structlog, JSON lines on stdout (journald keeps one event per line), or
readable ``key=value`` lines when stdout is a terminal."""

from __future__ import annotations

import contextlib
import os
import sys
from typing import TextIO

import structlog

_dropped = [0]  # log lines that could not be written, since the process started


class _SafeLogger:
    """structlog's print logger, except that a log line can never end the run: a write that
    fails (a pipe whose reader went away, a full disk) drops the line and counts it. After a
    broken pipe every later line is dropped too, and stdout is pointed at /dev/null so that
    the interpreter's exit does not complain about the unflushed stream."""

    _broken = False

    def __init__(self, stream: TextIO | None):
        self._stream = stream

    def msg(self, message: str) -> None:
        if _SafeLogger._broken:
            _dropped[0] += 1
            return
        stream = self._stream if self._stream is not None else sys.stdout
        try:
            print(message, file=stream, flush=True)
        except BrokenPipeError:
            _SafeLogger._broken = True
            _dropped[0] += 1
            discard(stream)
        except (OSError, ValueError):
            _dropped[0] += 1

    debug = info = warning = warn = error = critical = exception = fatal = failure = msg


def discard(stream: TextIO) -> None:
    """Point a stream whose pipe broke at /dev/null: nothing more reaches its reader, and the
    interpreter's exit then has nothing to complain about (best effort)."""
    with contextlib.suppress(OSError, ValueError):
        os.dup2(os.open(os.devnull, os.O_WRONLY), stream.fileno())


def dropped_lines() -> int:
    """How many log lines could not be written so far (see :class:`_SafeLogger`)."""
    return _dropped[0]


def configure(stream: TextIO | None = None, json: bool | None = None) -> None:
    """Route every ehs-rt log event to ``stream`` (default stdout); JSON unless it is a TTY
    (``json`` forces either)."""
    if json is None:
        json = not (stream or sys.stdout).isatty()
    renderer = (structlog.processors.JSONRenderer() if json
                else structlog.dev.ConsoleRenderer(colors=False))
    structlog.configure(
        processors=[structlog.processors.add_log_level,
                    structlog.processors.TimeStamper(fmt="iso", utc=True),
                    structlog.processors.format_exc_info, renderer],
        # No stream given: whatever sys.stdout is when an event is written (tests swap it).
        logger_factory=lambda *_args: _SafeLogger(stream),
        cache_logger_on_first_use=False)


def get() -> structlog.typing.FilteringBoundLogger:
    return structlog.get_logger("ehs-rt")
