"""The lean in-process CAN bus keeps python-can's semantics."""

from __future__ import annotations

import threading

import can
import pytest

from ehs_rt.drivers.inprocess import InProcessBus


@pytest.fixture
def pair(request):
    a = InProcessBus(channel=request.node.name)
    b = InProcessBus(channel=request.node.name)
    yield a, b
    a.shutdown()
    b.shutdown()


def test_peers_receive_each_frame_as_their_own_copy(pair, request):
    a, b = pair
    c = InProcessBus(channel=request.node.name)
    try:
        msg = can.Message(arbitration_id=0x181, data=bytearray(b"\x01\x02\x03\x04"),
                          is_extended_id=False)
        a.send(msg)
        msg.data[0] = 0xFF  # the sender reuses its message: receivers must not see that
        got_b, got_c = b.recv(0.0), c.recv(0.0)
        assert got_b is not got_c
        for got in (got_b, got_c):
            assert got.arbitration_id == 0x181 and not got.is_extended_id
            assert bytes(got.data) == b"\x01\x02\x03\x04" and got.dlc == 4
            assert got.is_rx and got.channel == request.node.name and got.timestamp > 0
        assert a.recv(0.0) is None  # no own frames by default
        assert b.recv(0.0) is None  # each frame once
    finally:
        c.shutdown()


def test_other_channels_are_separate(pair, request):
    a, _ = pair
    other = InProcessBus(channel=request.node.name + "-other")
    try:
        a.send(can.Message(arbitration_id=1, data=b""))
        assert other.recv(0.0) is None
    finally:
        other.shutdown()


def test_order_is_kept_and_own_frames_on_request(request):
    a = InProcessBus(channel=request.node.name, receive_own_messages=True)
    try:
        for i in range(5):
            a.send(can.Message(arbitration_id=i, data=bytes([i])))
        assert [a.recv(0.0).arbitration_id for _ in range(5)] == list(range(5))
    finally:
        a.shutdown()


def test_filters_apply(request):
    a = InProcessBus(channel=request.node.name)
    b = InProcessBus(channel=request.node.name,
                     can_filters=[{"can_id": 0x181, "can_mask": 0x7FF, "extended": False}])
    try:
        a.send(can.Message(arbitration_id=0x182, data=b"", is_extended_id=False))
        a.send(can.Message(arbitration_id=0x181, data=b"", is_extended_id=False))
        assert b.recv(0.1).arbitration_id == 0x181
        assert b.recv(0.0) is None
    finally:
        a.shutdown()
        b.shutdown()


def test_blocking_receive_from_another_thread(pair):
    a, b = pair
    timer = threading.Timer(0.02, lambda: a.send(can.Message(arbitration_id=7, data=b"x")))
    timer.start()
    got = b.recv(2.0)
    timer.join()
    assert got is not None and got.arbitration_id == 7
    assert b.recv(0.01) is None  # a timeout returns None


def test_a_shut_down_bus_neither_sends_nor_is_sent_to(pair):
    a, b = pair
    b.shutdown()
    a.send(can.Message(arbitration_id=1, data=b""))  # no receiver left: fine
    with pytest.raises(can.CanOperationError):
        b.send(can.Message(arbitration_id=1, data=b""))


def test_a_bounded_bus_counts_exactly_what_it_dropped_while_read_from_another_thread(request):
    """The recorder's case: a full queue read in another thread as it is sent to. Every frame
    is received or counted as dropped, never both (a frame popped between the full-queue
    test and the append was counted as dropped and received: 2001 of 2000)."""
    sent = 20_000
    tx = InProcessBus(channel=request.node.name)
    rx = InProcessBus(channel=request.node.name, max_queue=8)
    received = 0
    done = threading.Event()

    def read() -> None:
        nonlocal received
        while not done.is_set() or rx._queue:
            if rx.recv(0.0) is not None:
                received += 1

    reader = threading.Thread(target=read)
    reader.start()
    msg = can.Message(arbitration_id=0x10, data=b"\x01", is_extended_id=False)
    for _ in range(sent):
        tx.send(msg)
    done.set()
    reader.join()
    assert rx.dropped > 0  # the queue did fill: the test saw the race's ground
    assert received + rx.dropped == sent
    tx.shutdown()
    rx.shutdown()
