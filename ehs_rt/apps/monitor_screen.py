"""The monitor on a terminal: ``monitor.screen_lines`` drawn with rich, keys read from stdin.

rich (the optional ``monitor`` extra) draws on the terminal's alternate screen, so leaving
gives back the terminal as it was, cursor shown; the layout is chosen again at every draw
from the terminal's size, and a resize (SIGWINCH) redraws at once. The keys come from stdin
in cbreak mode (no echo, no line buffering; Ctrl-C still a signal), restored on the way out.
Colours are by style name, so that the layout stays a pure function of the state.
"""

from __future__ import annotations

import math
import os
import select
import signal
import sys
import termios
import threading
import time
import tty
from collections.abc import Callable
from typing import Any, TextIO

from rich.console import Console
from rich.live import Live
from rich.text import Text

# The monitor's style names (monitor.py) and their look: a fault inverse, a missing frame
# bold red, a stale one yellow, so that a dead row never looks like a healthy one.
STYLES = {
    "title": "bold",
    "head": "bold",
    "ok": "green",
    "warn": "yellow",
    "stale": "bold yellow",
    "missing": "bold red",
    "fault": "bold white on red",
    "dim": "dim",
    "note": "bold yellow",
    "paused": "bold reverse",
    "trend": "cyan",
}


def to_text(lines: list[list[tuple[str, str]]]) -> Text:
    """The monitor's lines as one rich Text, styled by name."""
    text = Text(no_wrap=True, overflow="crop", end="")
    for j, line in enumerate(lines):
        if j:
            text.append("\n")
        for segment, style in line:
            text.append(segment, style=STYLES.get(style, ""))
    return text


class Keys:
    """Keys pressed on ``stream`` (a terminal), read without waiting; nothing otherwise."""

    def __init__(self, stream: TextIO):
        try:
            self.fd: int | None = stream.fileno() if stream.isatty() else None
        except (AttributeError, OSError, ValueError):  # pytest's captured stdin has no fd
            self.fd = None
        self._saved: list[Any] | None = None

    @property
    def available(self) -> bool:
        return self.fd is not None

    def start(self) -> None:
        if self.fd is not None and self._saved is None:
            self._saved = termios.tcgetattr(self.fd)
            tty.setcbreak(self.fd)

    def stop(self) -> None:
        if self.fd is not None and self._saved is not None:
            termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)
            self._saved = None

    def read(self) -> str:
        if self.fd is None or self._saved is None:
            return ""
        out = ""
        while select.select([self.fd], [], [], 0)[0]:
            chunk = os.read(self.fd, 64)
            if not chunk:
                break
            out += chunk.decode(errors="ignore")
        return out

    def wait(self, timeout_s: float) -> None:
        """Sleep ``timeout_s``, or less when a key comes."""
        if self.fd is None or self._saved is None:
            time.sleep(timeout_s)
        else:
            select.select([self.fd], [], [], max(0.0, timeout_s))


class TerminalScreen:
    """Draws ``layout(state, width, height)`` on the terminal, redrawn in place; ``start``
    enters the alternate screen and cbreak mode, ``restore`` (also from ``close``, and safe to
    call twice) gives the terminal back."""

    def __init__(self, refresh_hz: float,
                 layout: Callable[[Any, int | None, int | None], list[list[tuple[str, str]]]],
                 console: Console | None = None, stdin: TextIO | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.layout = layout
        self.console = console if console is not None else Console(highlight=False)
        self.interval_s = 1.0 / refresh_hz
        self.clock = clock
        self.keys = Keys(stdin if stdin is not None else sys.stdin)
        self.live = Live(console=self.console, screen=True, auto_refresh=False,
                         redirect_stdout=False, redirect_stderr=False)
        self.next_s = -math.inf
        self.draws = 0
        self.resized = False
        self._previous_winch: Any = None
        self._started = False

    @property
    def has_keys(self) -> bool:
        return self.keys.available

    def start(self) -> None:
        if self._started:
            return
        self._started = True
        self.keys.start()
        if threading.current_thread() is threading.main_thread():
            self._previous_winch = signal.signal(signal.SIGWINCH, self._on_resize)
        self.live.start()

    def _on_resize(self, *_: object) -> None:
        self.resized = True  # drawn at the next look (the handler only sets a flag)

    def restore(self) -> None:
        if not self._started:
            return
        self._started = False
        try:
            self.live.stop()
        finally:
            self.keys.stop()
            if self._previous_winch is not None:
                signal.signal(signal.SIGWINCH, self._previous_winch)
                self._previous_winch = None

    def due(self) -> bool:
        return self.resized or self.clock() >= self.next_s

    def draw(self, state: Any) -> None:
        self.start()
        self.resized = False
        self.next_s = self.clock() + self.interval_s
        width, height = self.console.size
        self.live.update(to_text(self.layout(state, width, height)), refresh=True)
        self.draws += 1

    def maybe_draw(self, state: Any) -> None:
        if self.due():
            self.draw(state)

    def poll(self) -> str:
        return self.keys.read()

    def wait(self, timeout_s: float) -> None:
        self.keys.wait(timeout_s)

    def close(self, state: Any) -> None:
        """The final screen, then the terminal back as it was."""
        self.draw(state)
        self.restore()
