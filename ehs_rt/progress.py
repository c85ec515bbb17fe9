"""The progress line of a long run on stderr."""

from __future__ import annotations

import math
import sys
import time


class Progress:
    """A one-line progress display on stderr, at most a few times a second."""

    def __init__(self, enabled: bool, total_s: float):
        self.enabled = enabled
        self.total_s = total_s
        self.next_wall_s = 0.0

    def update(self, t_s: float, sync_max_m: float, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now < self.next_wall_s:
            return
        self.next_wall_s = now + 0.25
        total = "" if math.isinf(self.total_s) else f" / {self.total_s:.2f}"
        print(f"\r  t = {t_s:6.2f}{total} s   max |y1 - y2| so far "
              f"{sync_max_m:.3e} m", end="", file=sys.stderr, flush=True)

    def done(self) -> None:
        if self.enabled:
            print(file=sys.stderr)
