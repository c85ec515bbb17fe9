"""The progress line of long work on stderr: the run's time, a sweep's chunks."""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from typing import TextIO


class Progress:
    """One line of progress: redrawn in place on a terminal (at most every ``interval_s``),
    a line per tenth of the work elsewhere (logs, pipes). A bar when the total is known
    (``math.inf``: work that runs until stopped); ``note()``, if given, is appended, called
    only when the line is drawn."""

    def __init__(self, total: float, label: str, unit: str = "samples", *,
                 stream: TextIO | None = None, enabled: bool = True, interval_s: float = 0.0,
                 note: Callable[[], str] | None = None):
        self.total = total if math.isinf(total) else max(1, total)
        self.label = label
        self.unit = unit
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.interval_s = interval_s
        self.note = note
        self.done = 0
        self.start = time.perf_counter()
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._last_tenth = -1
        self._next_s = 0.0
        self._open_line = False  # a line redrawn in place that needs its newline

    def advance(self, n: float) -> None:
        self.update(self.done + n)

    def update(self, done: float, force: bool = False) -> None:
        """The work done so far (in ``unit``); ``force`` draws the line whatever the rate."""
        self.done = done
        if not self.enabled:
            return
        finished = done >= self.total
        if not force and not finished:
            if self._tty:
                now = time.perf_counter()
                if now < self._next_s:
                    return
                self._next_s = now + self.interval_s
            else:
                tenth = 0 if math.isinf(self.total) else int(10 * done // self.total)
                if tenth == self._last_tenth:
                    return
                self._last_tenth = tenth
        self._draw(finished)

    def _draw(self, finished: bool) -> None:
        elapsed = time.perf_counter() - self.start
        rate = self.done / elapsed if elapsed > 0 else 0.0
        done = f"{self.done:g}" if isinstance(self.done, int) else f"{self.done:.2f}"
        if math.isinf(self.total):
            line = f"{self.label}: {done} {self.unit}"
        else:
            filled = int(30 * self.done // self.total)
            total = f"{self.total:g}" if isinstance(self.total, int) else f"{self.total:.2f}"
            line = f"{self.label}: [{'#' * filled}{'.' * (30 - filled)}] {done}/{total} {self.unit}"
        line += f", {elapsed:.1f} s, {rate:.0f} {self.unit}/s"
        if self.note is not None:
            line += f", {self.note()}"
        self._open_line = self._tty and not finished
        end = "" if self._open_line else "\n"
        self.stream.write(("\r" if self._tty else "") + line + end)
        self.stream.flush()

    def close(self) -> None:
        """End a line left open on the terminal."""
        if self.enabled and self._open_line:
            self.stream.write("\n")
            self.stream.flush()
            self._open_line = False
