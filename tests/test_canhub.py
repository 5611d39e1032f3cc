"""The sim's socketcand hub, through python-can's stock socketcand interface."""

from __future__ import annotations

import socket
import time
from collections.abc import Iterator

import can
import pytest

from sim.canhub import CanHub


@pytest.fixture
def hub() -> Iterator[CanHub]:
    with CanHub(port=0) as h:
        yield h


def _bus(hub: CanHub, channel: str = "pin0") -> can.BusABC:
    bus = can.Bus(interface="socketcand", host="127.0.0.1", port=hub.port, channel=channel, tcp_tune=True)
    time.sleep(0.07)  # the hub holds frames back from a new client for 50 ms (handshake)
    return bus


def test_frames_reach_every_other_client_on_the_channel_but_not_the_sender(hub: CanHub) -> None:
    a, b, c, other = _bus(hub), _bus(hub), _bus(hub), _bus(hub, "elsewhere")
    try:
        frames = [
            can.Message(arbitration_id=0x080, data=b"", is_extended_id=False),
            can.Message(arbitration_id=0x181, data=bytes([0, 1, 0x0A, 0xFF, 0x10, 0, 7, 8]), is_extended_id=False),
            can.Message(arbitration_id=0x1ABCDE, data=b"\x05", is_extended_id=True),
        ]
        for f in frames:
            a.send(f)
        for rx in (b, c):
            got = [rx.recv(1.0) for _ in frames]
            assert [(m.arbitration_id, bytes(m.data), m.is_extended_id) for m in got] == \
                [(f.arbitration_id, bytes(f.data), f.is_extended_id) for f in frames]
        assert a.recv(0.1) is None
        assert other.recv(0.1) is None
    finally:
        for bus in (a, b, c, other):
            bus.shutdown()


def test_order_is_kept_under_load(hub: CanHub) -> None:
    a, b = _bus(hub), _bus(hub)
    try:
        for i in range(2000):
            a.send(can.Message(arbitration_id=0x200 + (i % 8), data=i.to_bytes(2, "little"), is_extended_id=False))
        got = [int.from_bytes(bytes(b.recv(2.0).data), "little") for _ in range(2000)]
        assert got == list(range(2000))
    finally:
        a.shutdown()
        b.shutdown()


def test_a_client_that_stops_reading_never_stalls_the_others(hub: CanHub) -> None:
    stalled = socket.socket()
    stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    stalled.connect(("127.0.0.1", hub.port))
    stalled.recv(64)
    stalled.sendall(b"< open pin0 >")
    stalled.recv(64)
    stalled.sendall(b"< rawmode >")
    stalled.recv(64)
    time.sleep(0.07)
    a, b = _bus(hub), _bus(hub)
    try:
        t0 = time.monotonic()
        received = 0
        for batch in range(1500):  # ~6 MB of frames: more than the kernel buffers for the stalled client
            for i in range(100):
                a.send(can.Message(arbitration_id=0x181, data=(batch * 100 + i).to_bytes(4, "little") * 2,
                                   is_extended_id=False))
            for _ in range(100):
                assert b.recv(2.0) is not None
                received += 1
        assert received == 150_000 and time.monotonic() - t0 < 120
        assert hub.frames_dropped > 0  # the stalled client lost frames, and only it
    finally:
        stalled.close()
        a.shutdown()
        b.shutdown()


def test_garbage_is_counted_and_the_hub_keeps_serving(hub: CanHub) -> None:
    a, b = _bus(hub), _bus(hub)
    raw = socket.create_connection(("127.0.0.1", hub.port))
    try:
        raw.recv(64)
        raw.sendall(b"< open pin0 >")
        raw.recv(64)
        raw.sendall(b"< rawmode >")
        raw.recv(64)
        raw.sendall(b"< send zz 8 1 2 > < send 181 9 1 2 3 4 5 6 7 8 9 > < bogus >")
        time.sleep(0.1)
        assert hub.bad_messages >= 3
        a.send(can.Message(arbitration_id=0x181, data=b"\x01", is_extended_id=False))
        assert b.recv(1.0) is not None
    finally:
        raw.close()
        a.shutdown()
        b.shutdown()
