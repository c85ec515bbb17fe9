"""Structured logs: structlog, JSON lines on stdout (journald keeps one event per line), or
readable ``key=value`` lines when stdout is a terminal."""

from __future__ import annotations

import sys
from typing import TextIO

import structlog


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
        logger_factory=structlog.PrintLoggerFactory(stream),
        cache_logger_on_first_use=False)


def get() -> structlog.typing.FilteringBoundLogger:
    return structlog.get_logger("ehs-rt")
