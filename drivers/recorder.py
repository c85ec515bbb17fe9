"""Every frame on a CAN channel into a python-can log file (``run --record``)."""

from __future__ import annotations

import threading

import can

from ehs_rt.drivers.can_backend import make_bus


class Recorder:
    """Every frame on the channel into a python-can log file (.log, .asc, .blf by suffix),
    from a bus of its own so that it sees both sides of the traffic. Its thread only moves
    frames from that bus to the file; close() drains what is left, so nothing is lost."""

    def __init__(self, interface: str, channel: str, path: str):
        self.bus = make_bus(interface, channel)
        self.logger = can.Logger(path)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._pump, name="recorder", daemon=True)
        self._thread.start()

    def _pump(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.05)
            if msg is not None:
                self.logger.on_message_received(msg)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        while (msg := self.bus.recv(0.0)) is not None:
            self.logger.on_message_received(msg)
        self.logger.stop()
        self.bus.shutdown()
