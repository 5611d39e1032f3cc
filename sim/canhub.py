"""A minimal socketcand hub: a CAN bus shared by processes over TCP on loopback.

This machine has no SocketCAN (no vcan), so processes share a bus the way ``socketcand`` shares a
real one: each connects with python-can's stock ``socketcand`` interface, and every frame one client
sends is delivered to every other client on the same channel (no echo to the sender, as on a real
bus). Only the handful of socketcand messages python-can uses are implemented:

    server: < hi >          client: < open CHANNEL >     server: < ok >
    client: < rawmode >     server: < ok >
    client: < send ID DLC B0 B1 ... >    server (to the others): < frame ID SECONDS.USECONDS HEX >

A client that stops reading (a hung process) gets its frames dropped once its output buffer holds
more than ``max_buffer_bytes``, so it can never stall the bus for the others; drops are counted.
On the robot the device opens ``socketcan`` on ``can0`` instead and this hub is not used.
"""

from __future__ import annotations

import logging
import selectors
import socket
import threading
import time
from dataclasses import dataclass, field

from protocol.runtime import set_realtime
from sim.errors import HubError

logger = logging.getLogger(__name__)

#: python-can reads the handshake with one recv and an exact compare, so frames must not be sent
#: into the same TCP segment as the last "< ok >".
_HANDSHAKE_HOLD_S = 0.05


@dataclass
class _Client:
    sock: socket.socket
    address: str
    state: str = "hello"  # hello -> open -> raw
    channel: str = ""
    raw_since: float = 0.0
    inbuf: bytearray = field(default_factory=bytearray)
    outbuf: bytearray = field(default_factory=bytearray)
    dropped: int = 0


class CanHub:
    """socketcand-compatible frame hub, run in its own thread.

    Example::

        with CanHub(host="127.0.0.1", port=0) as hub:
            bus = can.Bus(interface="socketcand", host="127.0.0.1", port=hub.port, channel="pin0")
    """

    def __init__(self, *, host: str = "127.0.0.1", port: int = 29536, max_buffer_bytes: int = 256 * 1024,
                 rt_priority: int | None = None) -> None:
        self._rt_priority = rt_priority
        self._host = host
        self._requested_port = port
        self._max_buffer = max_buffer_bytes
        self._sel = selectors.DefaultSelector()
        self._clients: dict[int, _Client] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._listener: socket.socket | None = None
        self.frames_forwarded = 0
        self.frames_dropped = 0
        self.bad_messages = 0

    @property
    def port(self) -> int:
        if self._listener is None:
            raise HubError("hub not started")
        return int(self._listener.getsockname()[1])

    def start(self) -> CanHub:
        try:
            listener = socket.create_server((self._host, self._requested_port), reuse_port=False)
        except OSError as exc:
            raise HubError(f"cannot listen on {self._host}:{self._requested_port}: {exc}") from exc
        listener.setblocking(False)
        self._listener = listener
        self._sel.register(listener, selectors.EVENT_READ, None)
        self._thread = threading.Thread(target=self._run, name="can-hub", daemon=True)
        self._thread.start()
        logger.info("CAN hub (socketcand) listening on %s:%d", self._host, self.port)
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for client in list(self._clients.values()):
            self._drop(client)
        if self._listener is not None:
            self._sel.unregister(self._listener)
            self._listener.close()
        self._sel.close()

    def __enter__(self) -> CanHub:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- the loop -----------------------------------------------------------------------------

    def _run(self) -> None:
        set_realtime(self._rt_priority, "CAN hub")
        while not self._stop.is_set():
            for key, mask in self._sel.select(timeout=0.05):
                if key.data is None:
                    self._accept()
                    continue
                client: _Client = key.data
                if mask & selectors.EVENT_READ:
                    self._read(client)
                if mask & selectors.EVENT_WRITE and client.sock.fileno() in self._clients:
                    self._flush(client)

    def _accept(self) -> None:
        if self._listener is None:
            return
        try:
            sock, addr = self._listener.accept()
        except BlockingIOError:
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        client = _Client(sock=sock, address=f"{addr[0]}:{addr[1]}")
        self._clients[sock.fileno()] = client
        self._sel.register(sock, selectors.EVENT_READ, client)
        self._queue(client, b"< hi >", force=True)
        logger.debug("CAN hub: client %s connected", client.address)

    def _drop(self, client: _Client) -> None:
        fd = client.sock.fileno()
        if fd in self._clients:
            del self._clients[fd]
            try:
                self._sel.unregister(client.sock)
            except (KeyError, ValueError):
                pass
        client.sock.close()
        logger.debug("CAN hub: client %s left (%d frames dropped for it)", client.address, client.dropped)

    def _read(self, client: _Client) -> None:
        try:
            data = client.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._drop(client)
            return
        if not data:
            self._drop(client)
            return
        client.inbuf += data
        while True:
            start = client.inbuf.find(b"<")
            end = client.inbuf.find(b">", start + 1)
            if start < 0 or end < 0:
                if start < 0:
                    client.inbuf.clear()
                elif len(client.inbuf) > 4096:
                    self.bad_messages += 1
                    client.inbuf.clear()
                break
            message = client.inbuf[start + 1 : end].decode("ascii", errors="replace").split()
            del client.inbuf[: end + 1]
            self._handle(client, message)

    def _handle(self, client: _Client, words: list[str]) -> None:
        if client.state == "hello" and len(words) == 2 and words[0] == "open":
            client.channel = words[1]
            client.state = "open"
            self._queue(client, b"< ok >", force=True)
        elif client.state == "open" and words == ["rawmode"]:
            client.state = "raw"
            client.raw_since = time.monotonic()
            self._queue(client, b"< ok >", force=True)
        elif client.state == "raw" and len(words) >= 3 and words[0] == "send":
            self._forward(client, words)
        else:
            self.bad_messages += 1
            logger.debug("CAN hub: unexpected %r from %s in state %s", words, client.address, client.state)

    def _forward(self, sender: _Client, words: list[str]) -> None:
        try:
            can_id = int(words[1], 16)
            dlc = int(words[2], 16)
            payload = bytes(int(b, 16) for b in words[3 : 3 + dlc])
        except ValueError:
            self.bad_messages += 1
            return
        if len(payload) != dlc or dlc > 8:
            self.bad_messages += 1
            return
        id_text = f"{can_id:08X}" if len(words[1]) > 3 else f"{can_id:03X}"
        now = time.time()
        line = f"< frame {id_text} {now:.6f} {payload.hex().upper()} >".encode()
        t = time.monotonic()
        for client in list(self._clients.values()):
            if client is sender or client.state != "raw" or client.channel != sender.channel:
                continue
            if t - client.raw_since < _HANDSHAKE_HOLD_S:
                continue
            self._queue(client, line)
        self.frames_forwarded += 1

    def _queue(self, client: _Client, line: bytes, *, force: bool = False) -> None:
        if not force and len(client.outbuf) > self._max_buffer:
            client.dropped += 1
            self.frames_dropped += 1
            return
        was_empty = not client.outbuf
        client.outbuf += line
        if was_empty:
            self._flush(client)

    def _flush(self, client: _Client) -> None:
        try:
            sent = client.sock.send(client.outbuf)
        except (BlockingIOError, InterruptedError):
            sent = 0
        except OSError:
            self._drop(client)
            return
        del client.outbuf[:sent]
        events = selectors.EVENT_READ | (selectors.EVENT_WRITE if client.outbuf else 0)
        try:
            self._sel.modify(client.sock, events, client)
        except (KeyError, ValueError):
            pass
