"""The control socket's server on its own (ehs_rt/control_socket.py): a fake loop
answers the mailbox as ControlCycle does at its cycle boundary; hung and slow clients hold
only their own connection; the socket file's mode and the refusals."""

from __future__ import annotations

import os
import socket
import stat
import threading
import time

import pytest

from ehs_rt import control_socket as cs


class FakeLoop:
    """Takes one request per 'cycle' of 5 ms, as the runtime does, and counts its cycles."""

    def __init__(self, mailbox: cs.Mailbox):
        self.mailbox = mailbox
        self.cycles = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(0.005):
            self.cycles += 1
            request = self.mailbox.take()
            if request is not None:
                if request.words[0] == "status":
                    request.reply(cycle=self.cycles)
                else:
                    request.refuse(f"unknown command {request.words[0]!r}")

    def close(self) -> None:
        self._stop.set()
        self._thread.join()


@pytest.fixture
def served(tmp_path):
    mailbox = cs.Mailbox()
    server = cs.ControlServer(tmp_path / cs.SOCKET_NAME, mailbox)
    loop = FakeLoop(mailbox)
    yield server, loop
    loop.close()
    server.close()


def test_a_request_is_answered_by_the_loop(served):
    server, _ = served
    answer = cs.request(server.path, "status")
    assert answer["ok"] and answer["cycle"] >= 1
    assert cs.request(server.path, "fly") == {"ok": False, "error": "unknown command 'fly'"}
    assert cs.request(server.path, "   ") == {"ok": False,
                                              "error": "empty request (try: status)"}


def test_the_socket_is_0660_and_removed_at_close(tmp_path):
    server = cs.ControlServer(tmp_path / "c.sock", cs.Mailbox())
    mode = os.stat(server.path).st_mode
    assert stat.S_ISSOCK(mode) and stat.S_IMODE(mode) == 0o660
    server.close()
    assert not server.path.exists()


def test_hung_clients_hold_only_their_own_connection(served):
    server, _ = served
    mute = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)  # connects, never sends
    mute.connect(str(server.path))
    deaf = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)  # asks, never reads
    deaf.connect(str(server.path))
    deaf.sendall(b"status\n")
    try:
        gaps = []
        for _ in range(20):
            t0 = time.monotonic()
            assert cs.request(server.path, "status")["ok"]
            gaps.append(time.monotonic() - t0)
        # Served while both hang: each answer within a few cycles, not after their deadline.
        assert max(gaps) < cs.CLIENT_DEADLINE_S, gaps
        deadline = time.monotonic() + cs.CLIENT_DEADLINE_S + cs.LOOP_ANSWER_S + 2.0
        while server.clients_dropped < 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert server.clients_dropped >= 1  # the mute one, at its deadline
    finally:
        mute.close()
        deaf.close()
    assert server.clients_served >= 20


def test_a_request_too_long_is_refused(served):
    server, _ = served
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(5.0)
        sock.connect(str(server.path))
        sock.sendall(b"x" * (cs.MAX_REQUEST_BYTES + 10))
        assert b"request too long" in sock.recv(4096)


def test_a_loop_that_does_not_answer_is_reported(tmp_path, monkeypatch):
    monkeypatch.setattr(cs, "LOOP_ANSWER_S", 0.2)
    server = cs.ControlServer(tmp_path / "c.sock", cs.Mailbox())  # no loop at all
    try:
        answer = cs.request(server.path, "status")
        assert answer == {"ok": False, "error": "the loop did not answer within 0.2 s"}
    finally:
        server.close()


def test_a_stale_socket_is_replaced_a_live_one_or_another_file_is_not(tmp_path):
    path = tmp_path / "c.sock"
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(path))
    stale.close()  # the file stays, nobody listens: a killed run's
    server = cs.ControlServer(path, cs.Mailbox())
    try:
        with pytest.raises(cs.ControlSocketError, match="another run is listening on it"):
            cs.ControlServer(path, cs.Mailbox())
    finally:
        server.close()
    other = tmp_path / "notes.txt"
    other.write_text("mine")
    with pytest.raises(cs.ControlSocketError, match="exists and is not a socket"):
        cs.ControlServer(other, cs.Mailbox())
    assert other.read_text() == "mine"
    with pytest.raises(cs.ControlSocketError, match="no such directory"):
        cs.ControlServer(tmp_path / "missing" / "c.sock", cs.Mailbox())
    with pytest.raises(cs.ControlSocketError, match="no such group"):
        cs.ControlServer(tmp_path / "g.sock", cs.Mailbox(), group="no-such-group-ehs")


def test_closing_refuses_what_waits(tmp_path):
    mailbox = cs.Mailbox()
    server = cs.ControlServer(tmp_path / "c.sock", mailbox)
    request = cs.Request(["status"])
    mailbox.put(request)
    server.close()
    assert request.answer == {"ok": False, "error": "the run is ending"}


def test_default_path_is_in_systemds_runtime_directory(monkeypatch, tmp_path):
    monkeypatch.delenv("RUNTIME_DIRECTORY", raising=False)
    assert cs.default_path() is None
    monkeypatch.setenv("RUNTIME_DIRECTORY", f"{tmp_path}:/other")
    assert cs.default_path() == tmp_path / cs.SOCKET_NAME
