"""The operator's control socket: a local Unix-domain socket on which ``ehs-rt ctl`` asks a
running ``ehs-rt run`` for its status and gives it commands.

Who may talk to it: the socket file is mode 0660 in the runtime directory, owned by the
service's user and the operator group (``runtime.yaml control_socket.group``); there is no
network listener. What it costs the loop: nothing it has to wait for. A thread of its own
(:class:`ControlServer`) accepts the connections and does all their I/O, with a deadline per
client, so a client that connects and never sends, or never reads its answer, holds only
its own connection. A complete request goes into the :class:`Mailbox`, a deque the loop
looks at once per cycle (one truthiness test when empty); the loop answers at the cycle
boundary, and the server thread sends the answer. The loop never blocks on the socket, and
the server never touches the loop's state.

The protocol: one request line of UTF-8 text (``status``, ``hold``, ``move 0.25``,
``gains set pid.kp_v_m=60``, ...), one answer line of JSON: ``{"ok": true, ...}`` or
``{"ok": false, "error": "..."}``.
"""

from __future__ import annotations

import contextlib
import grp
import json
import os
import selectors
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

MAX_REQUEST_BYTES = 4096
CLIENT_DEADLINE_S = 2.0  # a client has this long to send its line and take its answer
LOOP_ANSWER_S = 2.0  # the loop answers at its next cycle boundary: far within this
SOCKET_NAME = "control.sock"
FLUSH_S = 0.2  # at the end, each answer still owed gets this long to go out


class ControlSocketError(OSError):
    """The socket cannot be made: the path, the directory or the group is wrong."""


@dataclass
class Request:
    """One command from a client, answered by the loop."""

    words: list[str]
    answer: dict | None = None
    done: threading.Event = field(default_factory=threading.Event)
    payload: object = None  # what the server thread's ``prepare`` made for the loop

    def reply(self, **answer: object) -> None:
        self.answer = {"ok": True, **answer}
        self.done.set()

    def refuse(self, error: str) -> None:
        self.answer = {"ok": False, "error": error}
        self.done.set()


class Mailbox:
    """Requests waiting for the loop: appended by the server thread, taken by the loop
    (``deque.append`` and ``popleft`` are atomic: no lock for either side)."""

    def __init__(self) -> None:
        self._queue: deque[Request] = deque()

    def __bool__(self) -> bool:
        return bool(self._queue)

    def put(self, request: Request) -> None:
        self._queue.append(request)

    def take(self) -> Request | None:
        try:
            return self._queue.popleft()
        except IndexError:
            return None


def default_path() -> Path | None:
    """The socket in systemd's RuntimeDirectory ($RUNTIME_DIRECTORY), if the unit has one."""
    runtime_dir = os.environ.get("RUNTIME_DIRECTORY")
    return Path(runtime_dir.split(":")[0]) / SOCKET_NAME if runtime_dir else None


@dataclass
class _Client:
    sock: socket.socket
    deadline_s: float  # to send its line; once sent, for the loop's answer and its reading
    inbox: bytearray = field(default_factory=bytearray)
    outbox: bytes = b""
    request: Request | None = None
    asked_s: float = 0.0  # when its request went to the loop
    finished: bool = False  # answered, or gone: closed at the next pass


class ControlServer:
    """The socket at ``path`` (mode 0660, group ``group`` if given), served by a daemon
    thread until :meth:`close`. Each complete request line goes to ``mailbox``."""

    def __init__(self, path: str | os.PathLike[str], mailbox: Mailbox,
                 group: str | None = None,
                 prepare: Callable[[Request], bool] | None = None):
        self.path = Path(path)
        self.mailbox = mailbox
        # In this thread, before the loop sees a request: its slow part (False: answered).
        self.prepare = prepare
        self.clients_served = 0
        self.clients_dropped = 0  # timed out or too long
        gid = -1
        if group:
            try:
                gid = grp.getgrnam(group).gr_gid
            except KeyError:
                raise ControlSocketError(f"control socket group {group!r}: no such group "
                                         "(runtime.yaml control_socket.group)") from None
        if not self.path.parent.is_dir():
            raise ControlSocketError(f"{self.path.parent}: no such directory for the control "
                                     "socket")
        if self.path.exists() or self.path.is_symlink():
            if not self.path.is_socket():
                raise ControlSocketError(f"{self.path}: exists and is not a socket; not "
                                         "replaced")
            if _answers(self.path):
                raise ControlSocketError(f"{self.path}: another run is listening on it")
            self.path.unlink()  # a socket left by a run that was killed
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        try:
            old_umask = os.umask(0o117)  # created 0660: never a moment of wider access
            try:
                self._sock.bind(str(self.path))
            finally:
                os.umask(old_umask)
            if gid >= 0:
                os.chown(self.path, -1, gid)
            self._sock.listen(8)
            self._sock.setblocking(False)
        except OSError as exc:
            self._sock.close()
            raise ControlSocketError(f"{self.path}: cannot make the control socket: "
                                     f"{exc.strerror or exc}") from None
        self._stop_r, self._stop_w = os.pipe()
        self._thread = threading.Thread(target=self._serve, name="control-socket", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Refuse what still waits for the loop, send the answers owed, stop serving,
        remove the socket file."""
        while (request := self.mailbox.take()) is not None:
            request.refuse("the run is ending")
        with contextlib.suppress(OSError):
            os.write(self._stop_w, b"x")
        self._thread.join(timeout=5.0)
        for fd in (self._stop_r, self._stop_w):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._sock.close()
        with contextlib.suppress(OSError):
            self.path.unlink()

    def _serve(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self._sock, selectors.EVENT_READ, None)
        sel.register(self._stop_r, selectors.EVENT_READ, "stop")
        clients: dict[int, _Client] = {}
        try:
            while True:
                now = time.monotonic()
                for fd, client in list(clients.items()):
                    if self._progress(client, now):
                        # Asked for writability only while there is an answer to send: a
                        # socket is nearly always writable, and the thread would spin.
                        events = selectors.EVENT_WRITE if client.outbox else selectors.EVENT_READ
                        if sel.get_key(client.sock).events != events:
                            sel.modify(client.sock, events)
                        continue
                    sel.unregister(client.sock)
                    client.sock.close()
                    del clients[fd]
                timeout = min((c.deadline_s for c in clients.values()), default=now + 1.0)
                # A request waiting for the loop is polled often: the loop answers within a
                # cycle, and the answer should go out soon after.
                if any(c.request is not None and not c.outbox for c in clients.values()):
                    timeout = min(timeout, now + 0.002)
                for key, events in sel.select(max(timeout - now, 0.0)):
                    if key.data == "stop":
                        self._flush(clients.values())
                        return
                    if key.fileobj is self._sock:
                        self._accept(sel, clients)
                        continue
                    client = clients[key.fileobj.fileno()]
                    if events & selectors.EVENT_READ:
                        self._read(client)
                    if events & selectors.EVENT_WRITE:
                        self._write(client)
        finally:
            for client in clients.values():
                client.sock.close()
            sel.close()

    @staticmethod
    def _flush(clients: Iterable[_Client]) -> None:
        """At the end: the answers the loop gave (its last, ``stop``'s, among them) still go
        out, each with a short deadline of its own."""
        for client in clients:
            request = client.request
            if not client.outbox and request is not None and request.done.is_set():
                client.outbox = _line(request.answer or {"ok": False, "error": "no answer"})
            if client.outbox and not client.finished:
                with contextlib.suppress(OSError):
                    client.sock.settimeout(FLUSH_S)
                    client.sock.sendall(client.outbox)

    def _accept(self, sel: selectors.BaseSelector, clients: dict[int, _Client]) -> None:
        try:
            sock, _ = self._sock.accept()
        except (BlockingIOError, InterruptedError):
            return
        sock.setblocking(False)
        clients[sock.fileno()] = _Client(sock, time.monotonic() + CLIENT_DEADLINE_S)
        sel.register(sock, selectors.EVENT_READ, None)

    def _read(self, client: _Client) -> None:
        if client.request is not None or client.outbox:
            return
        try:
            data = client.sock.recv(MAX_REQUEST_BYTES)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            client.finished = True  # gone
            return
        if not data:
            client.finished = True
            return
        client.inbox += data
        if b"\n" not in client.inbox:
            if len(client.inbox) > MAX_REQUEST_BYTES:
                client.outbox = _line({"ok": False, "error": "request too long"})
            return
        line = bytes(client.inbox.split(b"\n", 1)[0])
        try:
            words = line.decode().split()
        except UnicodeDecodeError:
            words = []
        if not words:
            client.outbox = _line({"ok": False, "error": "empty request (try: status)"})
            return
        client.request = request = Request(words)
        client.asked_s = time.monotonic()
        client.deadline_s = client.asked_s + LOOP_ANSWER_S + CLIENT_DEADLINE_S
        if self.prepare is not None:
            try:
                to_loop = self.prepare(request)
            except Exception as exc:  # a bug in a command must not end the socket's thread
                request.refuse(f"internal error: {exc!r}")
                to_loop = False
            if not to_loop:
                return  # answered: the next pass sends it
        self.mailbox.put(request)

    def _write(self, client: _Client) -> None:
        if not client.outbox:
            return
        try:
            sent = client.sock.send(client.outbox)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            client.finished = True
            return
        client.outbox = client.outbox[sent:]
        if not client.outbox:
            self.clients_served += 1
            client.finished = True

    def _progress(self, client: _Client, now_s: float) -> bool:
        """Move an answered request into the outbox; False when the client is finished or out
        of time (a hung client is dropped: it holds nothing but its own connection)."""
        if client.finished:
            return False
        request = client.request
        if request is not None and not client.outbox:
            if request.done.is_set():
                client.outbox = _line(request.answer or {"ok": False, "error": "no answer"})
            elif now_s > client.asked_s + LOOP_ANSWER_S:
                request.refuse(f"the loop did not answer within {LOOP_ANSWER_S:g} s")
                client.outbox = _line(request.answer)
        if now_s <= client.deadline_s:
            return True
        self.clients_dropped += 1  # never sent its line, or never read its answer
        return False


def _line(answer: dict) -> bytes:
    return (json.dumps(answer) + "\n").encode()


def _answers(path: Path) -> bool:
    """Whether something listens on the socket at ``path``."""
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    probe.settimeout(0.5)
    try:
        probe.connect(str(path))
    except OSError:
        return False
    finally:
        probe.close()
    return True


def request(path: str | os.PathLike[str], line: str, timeout_s: float = 5.0) -> dict:
    """Send one request line to the socket at ``path``; its JSON answer. OSError if no run
    listens there."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(timeout_s)
        sock.connect(str(path))
        sock.sendall(line.strip().encode() + b"\n")
        data = b""
        while not data.endswith(b"\n"):
            chunk = sock.recv(65536)
            if not chunk:
                break
            data += chunk
    if not data:
        raise ConnectionError(f"{path}: the run closed the connection without an answer")
    return json.loads(data)
