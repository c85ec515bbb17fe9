"""sd_notify against a real datagram socket standing in for systemd: READY once, WATCHDOG only
while the loop runs, STOPPING on the way out."""

from __future__ import annotations

import os
import socket
import threading
import time

import numpy as np
import pytest

from ehs_rt import runtime
from ehs_rt.notify import Notifier
from ehs_rt.runtime import kernel as cycle_kernel


class FakeSystemd:
    """The receiving end of $NOTIFY_SOCKET: a thread records each datagram with its arrival
    time, as systemd would see them."""

    def __init__(self, path: str):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(path)
        self.sock.settimeout(0.05)
        self.messages: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._receive, daemon=True)
        self._thread.start()

    def _receive(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            self.messages.append((time.monotonic(), data.decode()))

    def drain(self) -> list[str]:
        time.sleep(0.1)  # what was sent has arrived
        return [m for _, m in self.messages]

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.sock.close()


@pytest.fixture
def systemd(tmp_path, monkeypatch):
    path = str(tmp_path / "notify.sock")
    fake = FakeSystemd(path)
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    yield fake
    fake.close()


def _opts(name: str, **kw) -> runtime.RunOptions:
    base = {"case": "sine", "controller": "pid_rise", "backend": "virtual", "progress": False,
            "announce": False, "channel": f"notify-{name}", "lockstep": True,
            "duration_s": 1.0}
    base.update(kw)
    return runtime.RunOptions(**base)


def _lines(messages: list[str]) -> list[str]:
    return [line for m in messages for line in m.splitlines()]


def test_ready_once_then_stopping_last(config, systemd, monkeypatch):
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    runtime.run(config, _opts("ready"))
    lines = _lines(systemd.drain())
    assert lines.count("READY=1") == 1
    assert "WATCHDOG=1" not in lines  # no WATCHDOG_USEC: no watchdog asked for
    assert lines[-2:] == ["STOPPING=1", "STATUS=stopping"]
    assert lines[lines.index("READY=1") + 1] == "STATUS=active"


def test_a_fault_is_a_status_and_ready_comes_only_when_active(config, systemd, monkeypatch):
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    runtime.run(config, _opts("fault", inject=("drop:position1@0.5",)))
    lines = _lines(systemd.drain())
    assert lines.count("READY=1") == 1
    assert lines.count("STATUS=fault cause=sensor_missing") == 1
    assert lines.index("READY=1") < lines.index("STATUS=fault cause=sensor_missing")
    assert lines[-2:] == ["STOPPING=1", "STATUS=fault sensor_missing"]


def test_no_ready_while_the_sensors_never_report(config, systemd, monkeypatch):
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    runtime.run(config, _opts("never", inject=("silence:all@0.0",), duration_s=1.2))
    lines = _lines(systemd.drain())
    assert "READY=1" not in lines
    assert "STATUS=fault cause=activation_timeout" in lines


def test_watchdog_pings_while_cycles_run_and_stop_with_a_stalled_loop(config, systemd,
                                                                    monkeypatch):
    monkeypatch.setenv("WATCHDOG_USEC", "40000")  # ping every 20 ms
    original = cycle_kernel.control_phase

    def stall_at_100(*args):
        if args[12].shape[0] > 1 and args[13] == 100:
            time.sleep(0.6)  # the loop hangs: no cycle, so no ping, for 0.6 s
        return original(*args)

    monkeypatch.setattr(cycle_kernel, "control_phase", stall_at_100)
    runtime.run(config, _opts("watchdog", lockstep=False, duration_s=1.5,
                              on_fault="hold"))
    systemd.drain()
    pings = [t for t, m in systemd.messages if m == "WATCHDOG=1"]
    assert len(pings) >= 10
    gaps = np.diff(pings)
    # The stall shows as one gap far longer than the usual one (a ratio, not a time bound).
    assert gaps.max() > 8 * np.median(gaps), (gaps.max(), np.median(gaps))
    stopping = next(t for t, m in systemd.messages if m.startswith("STOPPING=1"))
    assert max(pings) <= stopping  # none after the loop ended
    ready = next(t for t, m in systemd.messages if m.startswith("READY=1"))
    assert sum(p > ready for p in pings) >= 5


def test_watchdog_pid_of_another_process_is_not_ours(monkeypatch):
    env = {"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": "1000000",
           "WATCHDOG_PID": str(os.getpid() + 1)}
    assert Notifier(env).watchdog_interval_s == 0.0
    env["WATCHDOG_PID"] = str(os.getpid())
    assert Notifier(env).watchdog_interval_s == 0.5


def test_abstract_socket_and_no_socket(monkeypatch):
    name = f"ehs-rt-test-{os.getpid()}"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind("\0" + name)
    try:
        n = Notifier({"NOTIFY_SOCKET": "@" + name})
        assert n.enabled
        n.ready()
        assert server.recv(100) == b"READY=1"
    finally:
        server.close()
    n.ready()  # the socket is gone: counted, never raised
    assert n.errors == 1
    off = Notifier({})
    assert not off.enabled and off.send("READY=1") is False
