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

The emulated nodes can sit on the hub itself (:meth:`CanHub.attach`): the hub's thread hands them
every frame of their channel as it arrives and sends what they answer, in the same pass, with one
write per client for the whole burst (a SYNC's six TPDOs leave together). So the nodes' answer to a
SYNC costs no second TCP hop, no text encoding by a second client, and no wait for the GIL between
the hub's thread and theirs (issue 10: that path made PDOs miss their deadline). Everything on the
TCP side is unchanged: the device still reaches the bus with python-can's stock ``socketcand``.
"""

from __future__ import annotations

import logging
import os
import selectors
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import can

from protocol.runtime import host_steal_s, set_realtime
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


class PassTimes:
    """Durations of one repeated piece of work (a pass of the hub's loop, a period's physics, a put):
    how many, how many over 1 ms (a frame that arrived meanwhile waited that long), the longest."""

    def __init__(self) -> None:
        self.longest_s = 0.0
        self.over_1ms = 0
        self.passes = 0

    def record(self, seconds: float) -> None:
        self.passes += 1
        if seconds > 1e-3:
            self.over_1ms += 1
        if seconds > self.longest_s:
            self.longest_s = seconds

    def __str__(self) -> str:
        return f"{self.passes} passes, {self.over_1ms} over 1 ms, longest {self.longest_s * 1e3:.3f} ms"


@dataclass
class Hold:
    """One hold of the hub's thread: ``select`` came back ``late_s`` after its timeout. Over the interval
    since the previous pass ended (select's own wait included): the thread's time on a CPU, runnable
    waiting for one, asleep, its major page faults; and the host's steal over ``window_s`` around it."""

    late_s: float
    wall: float  # time.time() at the end of the pass it ended in
    on_cpu_s: float
    waiting_s: float
    asleep_s: float
    major_faults: int
    steal_s: float = 0.0
    window_s: float = 0.0


class HoldLog:
    """What held the hub's thread, judged two ways; each reading is taken at the end of a pass, after the
    pass's frames are out, so none of it delays an answer to a SYNC.

    Steal near a hold: the hypervisor took the vCPU. Waiting for a CPU: threads above it. Asleep beyond
    select's wait: on a page read from disk if it faulted, else on the GIL or a lock another thread
    holds, which may itself be stalled; ``bench.host_latency`` shows a lone SCHED_FIFO thread held as
    long on these VMs, once a minute, with no steal counted: the platform, not this process. The host's
    steal is sampled every 0.05 s and a hold judged at the first sample 0.03 s after it: the kernel
    accounts a vCPU's steal at that CPU's next tick, so a reading right after a hold misses it.
    """

    def __init__(self) -> None:
        self.longest: list[Hold] = []  # the five longest, judged
        self._pending: list[tuple[Hold, float, float, float]] = []  # (hold, at, t and steal before)
        self._fds: tuple[int, int] | None = None
        self._sched = (0, 0, 0)  # this thread's ns on a CPU, ns runnable and waiting, major faults
        self._t_sched = 0.0
        self._steal0: float | None = None
        self._steal_at = (0.0, 0.0)  # (perf_counter, steal) of the last sample

    def open(self) -> None:
        """On the thread to judge: its /proc files, and the first readings."""
        try:
            self._fds = (os.open("/proc/thread-self/schedstat", os.O_RDONLY),
                         os.open("/proc/thread-self/stat", os.O_RDONLY))
        except OSError:
            self._fds = None
        now = time.perf_counter()
        self._sched, self._t_sched = self._read(), now
        self._steal0 = host_steal_s()
        self._steal_at = (now, self._steal0)

    def close(self) -> None:
        for fd in self._fds or ():
            os.close(fd)
        self._fds = None

    def steal_since_start_s(self) -> float:
        """The host's steal time (all CPUs) since :meth:`open`; 0.0 before."""
        return 0.0 if self._steal0 is None else host_steal_s() - self._steal0

    def _read(self) -> tuple[int, int, int]:
        if self._fds is None:
            return 0, 0, 0
        sched = os.pread(self._fds[0], 128, 0).split()
        stat = os.pread(self._fds[1], 1024, 0).rsplit(b")", 1)[-1].split()
        return int(sched[0]), int(sched[1]), int(stat[9])

    def end_of_pass(self, late_s: float) -> None:
        """A pass ended; its ``select`` came back ``late_s`` after its timeout."""
        now = time.perf_counter()
        sched = self._read()
        if late_s > 2e-3:
            on_cpu, waiting = (sched[0] - self._sched[0]) / 1e9, (sched[1] - self._sched[1]) / 1e9
            hold = Hold(late_s, time.time(), on_cpu, waiting, max(0.0, now - self._t_sched - on_cpu - waiting),
                        sched[2] - self._sched[2])
            self._pending.append((hold, now, *self._steal_at))
        self._sched, self._t_sched = sched, now
        if now - self._steal_at[0] > 0.05:
            self._sample_steal(now)

    def _sample_steal(self, now: float) -> None:
        steal = host_steal_s()
        waiting = []
        for hold, at, t_before, steal_before in self._pending:
            if now - at < 0.03:
                waiting.append((hold, at, t_before, steal_before))
                continue
            hold.steal_s, hold.window_s = steal - steal_before, now - t_before
            self.longest.append(hold)
        self._pending = waiting
        self.longest.sort(key=lambda h: h.late_s, reverse=True)
        del self.longest[5:]
        self._steal_at = (now, steal)


class LocalNodes(Protocol):
    """What sits on the hub itself: the emulated nodes (``sim.hardware.EmulatedHardware``)."""

    def handle(self, can_id: int, data: bytes, now: float) -> None: ...

    def tick_timers(self, now: float) -> None: ...


class LocalPort(can.BusABC):
    """The python-can bus the local nodes send through: frames go straight to the hub's clients.

    Sent from the hub's own thread (the nodes answering a frame), a frame joins the burst the hub
    writes when the handler returns; sent from any other thread (fault injection, a test), it is
    queued and the hub's thread is woken to send it.
    """

    def __init__(self, hub: CanHub, channel: str) -> None:
        self._hub = hub
        self.channel_info = f"local port of the CAN hub, channel {channel}"
        super().__init__(channel=channel)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._hub.send_local(msg.arbitration_id, bytes(msg.data), msg.is_extended_id)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        time.sleep(timeout or 0.0)  # the hub hands frames to the nodes itself; nothing to receive here
        return None, False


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
        #: how long each pass of the hub's loop kept its thread (a frame that arrives meanwhile waits)
        self.pass_times = PassTimes()
        self.local_times = PassTimes()  # the local nodes' handling of one frame (physics included)
        self.wait_times = PassTimes()  # select() returning later than its timeout allows (preempted)
        #: the five slowest passes: (total, frames in, timers, bursts out, in socket calls, events) in s
        self.slow_passes: list[tuple[float, float, float, float, float, int]] = []
        self.holds = HoldLog()  # what held the hub's thread (select late by more than 2 ms)
        self._io_s = 0.0
        self._local: LocalNodes | None = None
        self._local_channel = ""
        self._local_errors: Callable[[int, BaseException], None] | None = None
        self._foreign: deque[tuple[int, bytes, bool]] = deque()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._hub_thread_id: int | None = None
        self._dirty: list[_Client] = []  # clients whose burst is written when the current pass ends

    def attach_later(self, channel: str = "pin0") -> LocalPort:
        """The bus local nodes send through on ``channel``, before they are attached (they need it to be built)."""
        self._local_channel = channel
        return LocalPort(self, channel)

    def attach(self, nodes: LocalNodes, *, on_error: Callable[[int, BaseException], None] | None = None) -> None:
        """Put ``nodes`` on the hub, on the channel of :meth:`attach_later`'s bus (they send through it): from
        now on the hub's thread hands them every frame of that channel and runs their timers.

        ``on_error(can_id, exc)`` is told of a frame whose handling raised (counted and dropped there);
        without it such a frame is logged.
        """
        self._local_errors = on_error
        self._local = nodes

    def send_local(self, can_id: int, data: bytes, extended: bool = False) -> None:
        """A frame from the local nodes to every client on their channel."""
        if threading.get_ident() == self._hub_thread_id:
            self._broadcast(None, self._local_channel, can_id, data, extended)
            return
        self._foreign.append((can_id, data, extended))
        try:
            self._wake_w.send(b"x")
        except (BlockingIOError, OSError):
            pass  # already woken (or closing)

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
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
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
        self._wake_r.close()
        self._wake_w.close()

    def __enter__(self) -> CanHub:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- the loop -----------------------------------------------------------------------------

    def _run(self) -> None:
        set_realtime(self._rt_priority, "CAN hub")
        self._hub_thread_id = threading.get_ident()
        self.holds.open()
        try:
            self._loop()
        finally:
            self.holds.close()

    def _loop(self) -> None:
        while not self._stop.is_set():
            # with local nodes the loop also keeps their timers (heartbeats) running between frames
            t_sel = time.perf_counter()
            timeout = 0.005 if self._local is not None else 0.05
            events = self._sel.select(timeout=timeout)
            t_pass = time.perf_counter()
            late = t_pass - t_sel - timeout
            self.wait_times.record(max(0.0, late))
            self._io_s = 0.0
            for key, mask in events:
                if key.data is None:
                    self._accept()
                    continue
                if key.data == "wake":
                    self._drain_foreign()
                    continue
                client: _Client = key.data
                if mask & selectors.EVENT_READ:
                    self._read(client)
                if mask & selectors.EVENT_WRITE and client.sock.fileno() in self._clients:
                    self._flush(client)
            t_events = time.perf_counter()
            if self._local is not None:
                self._local_call(-1, self._local.tick_timers, time.monotonic())
            t_timers = time.perf_counter()
            self._write_bursts()
            t_end = time.perf_counter()
            busy = t_end - t_pass
            self.pass_times.record(busy)
            if busy > 1e-3:  # where a slow pass went: frames in, timers, bursts out; of it, socket calls
                self.slow_passes.append((busy, t_events - t_pass, t_timers - t_events, t_end - t_timers,
                                         self._io_s, len(events)))
                self.slow_passes.sort(reverse=True)
                del self.slow_passes[5:]
            self.holds.end_of_pass(late)

    def _drain_foreign(self) -> None:
        try:
            while self._wake_r.recv(4096):
                pass
        except (BlockingIOError, OSError):
            pass
        while self._foreign:
            can_id, data, extended = self._foreign.popleft()
            self._broadcast(None, self._local_channel, can_id, data, extended)

    def _local_call(self, can_id: int, fn: Callable[..., Any], *args: Any) -> None:
        t0 = time.perf_counter()
        try:
            fn(*args)
            self.local_times.record(time.perf_counter() - t0)
        except Exception as exc:  # noqa: BLE001 - a node's fault on one frame must not stop the bus
            self.bad_messages += 1
            if self._local_errors is not None:
                self._local_errors(can_id, exc)
            else:
                logger.warning("CAN hub: local nodes failed on frame 0x%03x: %s", can_id, exc)

    def _write_bursts(self) -> None:
        dirty, self._dirty = self._dirty, []
        for client in dirty:
            if client.sock.fileno() in self._clients:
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
        t0 = time.perf_counter()
        try:
            data = client.sock.recv(65536)
            self._io_s += time.perf_counter() - t0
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
        self._broadcast(sender, sender.channel, can_id, payload, len(words[1]) > 3)
        if self._local is not None and sender.channel == self._local_channel:
            # the nodes answer in this pass; their frames join the burst written when it ends
            self._local_call(can_id, self._local.handle, can_id, payload, time.monotonic())

    def _broadcast(self, sender: _Client | None, channel: str, can_id: int, payload: bytes, extended: bool) -> None:
        """A frame to every raw client on ``channel`` but its sender, queued for this pass's burst."""
        id_text = f"{can_id:08X}" if extended else f"{can_id:03X}"
        line = f"< frame {id_text} {time.time():.6f} {payload.hex().upper()} >".encode()
        t = time.monotonic()
        for client in self._clients.values():
            if client is sender or client.state != "raw" or client.channel != channel:
                continue
            if t - client.raw_since < _HANDSHAKE_HOLD_S:
                continue
            self._queue(client, line, defer=True)
        self.frames_forwarded += 1

    def _queue(self, client: _Client, line: bytes, *, force: bool = False, defer: bool = False) -> None:
        if not force and len(client.outbuf) > self._max_buffer:
            client.dropped += 1
            self.frames_dropped += 1
            return
        was_empty = not client.outbuf
        client.outbuf += line
        if defer:
            if was_empty:
                self._dirty.append(client)
        elif was_empty:
            self._flush(client)

    def _flush(self, client: _Client) -> None:
        t0 = time.perf_counter()
        try:
            sent = client.sock.send(client.outbuf)
            self._io_s += time.perf_counter() - t0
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
