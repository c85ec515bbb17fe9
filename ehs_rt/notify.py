"""systemd's notify protocol (sd_notify(3)): a datagram per message to ``$NOTIFY_SOCKET``.

Under ``Type=notify`` the runtime sends ``READY=1`` once the loop is active (numba warmed
up, every sensor reported plausibly), ``WATCHDOG=1`` from the loop itself at half of
``$WATCHDOG_USEC`` while cycles run (a stalled loop stops them and systemd kills and
restarts the service), ``STATUS=...`` on each state change and ``STOPPING=1`` on the way
out. Without ``$NOTIFY_SOCKET`` (not under systemd) every call does nothing. Sending never
blocks and never raises: a full or gone socket is counted in ``errors``.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Mapping


class Notifier:
    def __init__(self, environ: Mapping[str, str] | None = None):
        env = os.environ if environ is None else environ
        address = env.get("NOTIFY_SOCKET", "")
        self.errors = 0
        self.sent = 0
        self._sock: socket.socket | None = None
        self._address: str | bytes = ""
        if address.startswith("@"):  # abstract namespace
            self._address = "\0" + address[1:]
        elif address.startswith("/"):
            self._address = address
        if self._address:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.setblocking(False)
        # The watchdog is ours only if WATCHDOG_PID is unset or names this process.
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        mine = not pid or pid == str(os.getpid())
        self.watchdog_interval_s = (int(usec) / 1e6 / 2.0
                                    if usec.isdigit() and int(usec) > 0 and mine else 0.0)
        self._next_ping_s = 0.0

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def send(self, message: str) -> bool:
        if self._sock is None:
            return False
        try:
            self._sock.sendto(message.encode(), self._address)
        except OSError:
            self.errors += 1
            return False
        self.sent += 1
        return True

    def ready(self, status: str = "") -> None:
        self.send("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def status(self, status: str) -> None:
        self.send(f"STATUS={status}")

    def stopping(self, status: str = "") -> None:
        self.send("STOPPING=1" + (f"\nSTATUS={status}" if status else ""))

    def watchdog(self, now_s: float) -> None:
        """Called every cycle with the monotonic time: pings at half the watchdog period."""
        if self.watchdog_interval_s and now_s >= self._next_ping_s:
            self._next_ping_s = now_s + self.watchdog_interval_s
            self.send("WATCHDOG=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
