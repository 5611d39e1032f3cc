"""``pin-monitor igtl``: the station's bridge to 3D Slicer over OpenIGTLink.

Slicer's OpenIGTLinkIF connects to this bridge as a client (default port 18944) and gets, in
Slicer's units (mm) and in the patient's RAS frame:

- TRANSFORM ``NeedleTip``: the tip's pose (position and orientation, the bevel's roll included);
- TRANSFORM ``NeedleBase``: where the needle enters the patient, the template's entry point, oriented
  along the planned axis;
- TRANSFORM ``Target``: the planned target the device reports it steers to (identity rotation);
- STRING ``State``: the device's state and its reason, on every change and once a second (so a
  Slicer that connects late learns it);
- POLYDATA ``NeedleShape`` (``--polydata``): the drawn needle (:mod:`monitor.scene`) as a polyline.

Poses go out at most at ``rate_hz`` (at most 60 Hz). The template frame (z along the planned line,
into the patient) is mapped into RAS by a rigid registration, a 4x4 in mm read from a file
(:func:`load_registration`; identity by default).

**Slicer can propose, never move.** A ``PlannedTarget`` TRANSFORM (its translation) or POINT (its
first point) from Slicer is mapped back into the template frame, checked, and shown to the operator
as a proposal. It becomes the insert target only when the operator confirms it on the bridge's
console, and then only through the station's normal command path (the station's identity, its
access control, the device's own checks: it must be ARMED). A Slicer connection alone sends
nothing to the robot.

Transport: OpenIGTLink has no authentication or encryption, so the bridge listens on 127.0.0.1
only; a Slicer on another host reaches it through an SSH tunnel. Message packing and parsing are
``pyigtl``'s; the TCP loop is the bridge's own (a thread per client, woken the moment a message is
queued: pyigtl's server polls its socket every 10 ms and installs signal handlers), and checks each
incoming message's CRC and size before parsing it.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import select
import socket
import socketserver
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyigtl
from pyigtl.messages import CRC64

from monitor.errors import ConfigError
from monitor.scene import Point, needle_points_m, status_target_m, target_point_m
from protocol.messages import DeviceStatus, Quaternion, TipPose

logger = logging.getLogger(__name__)

DEFAULT_PORT = 18944
MAX_RATE_HZ = 60.0
#: The largest message body the bridge accepts from a client (a POINT list of 1000 points is 140 kB).
MAX_BODY_BYTES = 1 << 20
_HEADER = struct.Struct("> H 12s 20s II Q Q")
STATE_REPEAT_S = 1.0
#: A proposal that changed less than this long before the operator's "y" is not confirmed (the
#: operator must have seen what they confirm).
CONFIRM_SETTLE_S = 1.0


# --- geometry ---------------------------------------------------------------------------------------

def load_registration(path: Path | None) -> np.ndarray:
    """The template-to-RAS transform (4x4, mm): identity for None; else a JSON file with a
    ``template_to_ras`` 4x4, or a text file of four rows of four numbers.

    Raises:
        ConfigError: If the file is unreadable, not 4x4, or not a rigid transform (a rotation and a
            translation: the needle must not be scaled or sheared on its way into Slicer).
    """
    if path is None:
        return np.eye(4)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"--registration {path}: {exc.strerror or exc}") from exc
    try:
        if path.suffix.lower() == ".json":
            matrix = np.asarray(json.loads(text)["template_to_ras"], dtype=float)
        else:
            matrix = np.loadtxt(text.splitlines(), dtype=float, ndmin=2)
    except (ValueError, KeyError, TypeError) as exc:
        raise ConfigError(f"--registration {path}: not a 4x4 matrix ({type(exc).__name__}: {exc})") from exc
    if matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
        raise ConfigError(f"--registration {path}: a 4x4 of finite numbers is needed, got shape {matrix.shape}")
    if not np.allclose(matrix[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise ConfigError(f"--registration {path}: the last row must be 0 0 0 1, got {matrix[3].tolist()}")
    rot = matrix[:3, :3]
    if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-6) or not math.isclose(np.linalg.det(rot), 1.0, abs_tol=1e-6):
        raise ConfigError(f"--registration {path}: the rotation part is not a rotation (det "
                          f"{np.linalg.det(rot):.6f}); a registration here is rigid, in mm")
    return matrix


def _rotation(q: Quaternion) -> np.ndarray:
    x, y, z, w = q.x, q.y, q.z, q.w
    n = math.sqrt(x * x + y * y + z * z + w * w) or 1.0
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def tip_matrix_mm(tip: TipPose) -> np.ndarray:
    """The tip's pose as a 4x4 in the template frame, translation in mm."""
    m = np.eye(4)
    m[:3, :3] = _rotation(tip.pose.orientation)
    p = tip.pose.position
    m[:3, 3] = (p.x * 1e3, p.y * 1e3, p.z * 1e3)
    return m


def point_matrix_mm(point_m: Point) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = np.asarray(point_m) * 1e3
    return m


# --- the TCP side -----------------------------------------------------------------------------------

class _Client:
    def __init__(self, address: tuple[str, int]) -> None:
        self.address = address
        self.queue: collections.deque[bytes] = collections.deque(maxlen=256)  # oldest dropped if it stalls
        self.wake_r, self.wake_w = socket.socketpair()
        self.wake_w.setblocking(False)

    def push(self, data: bytes) -> None:
        self.queue.append(data)
        try:
            self.wake_w.send(b"\0")
        except (BlockingIOError, OSError):
            pass  # already awake (a full pipe), or closing

    def close(self) -> None:
        self.wake_r.close()
        self.wake_w.close()


def _recv_exact(sock: socket.socket, n: int) -> bytes | None:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            return None
        buf += chunk
    return bytes(buf)


class IgtlRejected(Exception):
    """An incoming message the bridge refuses: counted, logged, and the connection closed if unsafe."""


def read_message(sock: socket.socket) -> pyigtl.MessageBase | None:
    """One message from ``sock`` (None when the peer closed), its CRC and size checked.

    Raises:
        IgtlRejected: If the body is too large, the CRC does not match, or the type is unknown.
    """
    header = _recv_exact(sock, _HEADER.size)
    if header is None:
        return None
    fields = pyigtl.MessageBase.parse_header(header)
    crc = _HEADER.unpack(header)[6]
    if fields["body_size"] > MAX_BODY_BYTES:
        raise IgtlRejected(f"{fields['message_type']} body of {fields['body_size']} B (at most {MAX_BODY_BYTES})")
    body = _recv_exact(sock, fields["body_size"])
    if body is None:
        return None
    if CRC64(body) != crc:
        raise IgtlRejected(f"{fields['message_type']} {fields['device_name']!r}: CRC mismatch")
    message = pyigtl.MessageBase.create_message(fields["message_type"])
    if message is None:
        raise IgtlRejected(f"unsupported message type {fields['message_type']!r}")
    try:
        message.unpack(fields, body)
    except (struct.error, ValueError, UnicodeDecodeError) as exc:
        raise IgtlRejected(f"{fields['message_type']} {fields['device_name']!r}: malformed ({exc})") from exc
    return message


class _Handler(socketserver.BaseRequestHandler):
    server: IgtlServer

    def handle(self) -> None:
        sock: socket.socket = self.request
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        client = _Client(self.client_address)
        self.server.attach(client)
        try:
            while not self.server.stopping.is_set():
                readable, _, _ = select.select([sock, client.wake_r], [], [], 0.5)
                if sock in readable:
                    sock.settimeout(5.0)  # a message that started arriving must finish within 5 s
                    try:
                        message = read_message(sock)
                    except IgtlRejected as exc:
                        self.server.rejected += 1
                        logger.warning("OpenIGTLink client %s:%d: %s; disconnected", *client.address, exc)
                        return
                    finally:
                        sock.settimeout(None)
                    if message is None:
                        return
                    self.server.on_message(message)
                if client.wake_r in readable:
                    client.wake_r.recv(4096)
                while client.queue:
                    sock.sendall(client.queue.popleft())
        except OSError as exc:
            logger.info("OpenIGTLink client %s:%d gone: %s", *client.address, exc)
        finally:
            self.server.detach(client)


class IgtlServer(socketserver.ThreadingTCPServer):
    """Clients connect; :meth:`broadcast` queues a message to every one of them."""

    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, port: int, on_message: Callable[[pyigtl.MessageBase], None]) -> None:
        try:
            super().__init__(("127.0.0.1", port), _Handler)
        except OSError as exc:
            raise ConfigError(f"--port {port}: cannot listen on 127.0.0.1:{port} ({exc.strerror or exc})") from exc
        self.on_message = on_message
        self.stopping = threading.Event()
        self.rejected = 0
        self._clients: set[_Client] = set()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self.serve_forever, name="igtl-server", daemon=True)

    @property
    def port(self) -> int:
        return int(self.server_address[1])

    def start(self) -> IgtlServer:
        self._thread.start()
        return self

    def attach(self, client: _Client) -> None:
        with self._lock:
            self._clients.add(client)
        logger.info("OpenIGTLink client %s:%d connected", *client.address)

    def detach(self, client: _Client) -> None:
        with self._lock:
            self._clients.discard(client)
        client.close()

    @property
    def clients(self) -> int:
        with self._lock:
            return len(self._clients)

    def broadcast(self, message: pyigtl.MessageBase) -> None:
        data = message.pack()
        with self._lock:
            for client in self._clients:
                client.push(data)

    def close(self) -> None:
        self.stopping.set()
        self.shutdown()
        self.server_close()


# --- the bridge -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Proposal:
    """A target Slicer proposed, in the template frame (m), waiting for the operator."""
    x_m: float
    y_m: float
    depth_m: float
    source: str  # "TRANSFORM" or "POINT"
    received_at: float  # monotonic

    def describe(self) -> str:
        return (f"x {self.x_m * 1e3:+.2f} mm, y {self.y_m * 1e3:+.2f} mm, depth {self.depth_m * 1e3:.2f} mm "
                f"(template frame, from a Slicer {self.source})")


class IgtlBridge:
    """Telemetry in (decoded PIN messages, from Zenoh callbacks), OpenIGTLink out; proposals in.

    Example::

        bridge = IgtlBridge(robot="r1", port=18944, registration=np.eye(4)).start()
        bridge.on_tip_pose(tip); bridge.on_state(status)      # from the Zenoh callbacks
        proposal = bridge.proposal                            # what Slicer proposed, if anything
        bridge.close()
    """

    def __init__(self, *, robot: str, port: int = DEFAULT_PORT, registration: np.ndarray | None = None,
                 rate_hz: float = 30.0, polydata: bool = False, max_depth_m: float = 0.2,
                 max_lateral_m: float = 0.01, on_proposal: Callable[[Proposal], None] | None = None) -> None:
        if not 0.0 < rate_hz <= MAX_RATE_HZ:
            raise ConfigError(f"--rate-hz {rate_hz}: in (0, {MAX_RATE_HZ:g}]")
        self.robot = robot
        self._reg = np.eye(4) if registration is None else registration
        self._reg_inv = np.linalg.inv(self._reg)
        self._min_dt_s = 1.0 / rate_hz
        self._polydata = polydata
        self._max_depth_m = max_depth_m
        self._max_lateral_m = max_lateral_m
        self._on_proposal = on_proposal
        self.server = IgtlServer(port, self._on_igtl)
        self._cond = threading.Condition()
        self._tip: TipPose | None = None
        self._next_pose_at = 0.0
        self._state: DeviceStatus | None = None
        self._state_dirty = False
        self._target: Point | None = None
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="igtl-sender", daemon=True)
        self.proposal: Proposal | None = None
        self.refused_proposals = 0
        self.ignored = 0  # messages from Slicer that are not a PlannedTarget
        self.sent: collections.Counter[str] = collections.Counter()

    def start(self) -> IgtlBridge:
        self.server.start()
        self._thread.start()
        return self

    def close(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify()
        self._thread.join(timeout=5.0)
        self.server.close()

    # --- telemetry in (Zenoh callbacks: store and notify, never block) ----------------------------

    def pose_wanted(self) -> bool:
        """Whether a tip pose arriving now would be sent: the caller may skip decoding one that would
        not (the telemetry comes at 500 Hz, the bridge sends at most 60)."""
        return time.monotonic() >= self._next_pose_at

    def on_tip_pose(self, tip: TipPose) -> None:
        """Taken when a pose is due (decimated on arrival, so what goes out is never an older sample
        held back for its slot: its age is the bridge's latency alone)."""
        with self._cond:
            if time.monotonic() >= self._next_pose_at:
                self._tip = tip
                self._next_pose_at = math.inf  # until the sender has taken it
                self._cond.notify()

    def on_state(self, status: DeviceStatus) -> None:
        with self._cond:
            if self._state is None or self._state.state is not status.state:
                self._state_dirty = True
                self._cond.notify()
            self._state = status
            target = status_target_m(status)
            if target is not None:
                self._target = target

    # --- out --------------------------------------------------------------------------------------

    def _run(self) -> None:
        """Send a pose as soon as one is taken, the state on a change and once a second."""
        last_state = -math.inf
        while True:
            with self._cond:
                while not self._stop:
                    now = time.monotonic()
                    state_due = self._state is not None and (self._state_dirty or now >= last_state + STATE_REPEAT_S)
                    if self._tip is not None or state_due:
                        break
                    self._cond.wait(timeout=last_state + STATE_REPEAT_S - now if self._state is not None else None)
                if self._stop:
                    return
                tip, self._tip = self._tip, None
                if tip is not None:
                    self._next_pose_at = now + self._min_dt_s
                state = self._state if state_due else None
                if state_due:
                    self._state_dirty = False
                    last_state = now
                target = self._target
            try:
                if state is not None:
                    self._send(pyigtl.StringMessage(f"{state.state.value}: {state.reason}", device_name="State",
                                                    timestamp=state.t_ns * 1e-9))
                if tip is not None:
                    self._send_tip(tip, target)
            except Exception:  # noqa: BLE001 - a bad message must not end the bridge
                logger.exception("OpenIGTLink send failed")

    def _send(self, message: pyigtl.MessageBase) -> None:
        self.server.broadcast(message)
        self.sent[message.device_name] += 1

    def _ras(self, m: np.ndarray) -> np.ndarray:
        return self._reg @ m

    def _send_tip(self, tip: TipPose, target: Point | None) -> None:
        t_s = tip.t_ns * 1e-9
        self._send(pyigtl.TransformMessage(self._ras(tip_matrix_mm(tip)), device_name="NeedleTip", timestamp=t_s))
        self._send(pyigtl.TransformMessage(self._reg, device_name="NeedleBase", timestamp=t_s))
        goal = target_point_m(tip, target)
        if goal is not None:
            self._send(pyigtl.TransformMessage(self._ras(point_matrix_mm(goal)), device_name="Target", timestamp=t_s))
        if self._polydata:
            pts = needle_points_m(tip) * 1e3
            ras = (self._reg[:3, :3] @ pts.T).T + self._reg[:3, 3]
            lines = np.concatenate([[len(ras)], np.arange(len(ras))]).astype(np.uint32)
            self._send(pyigtl.PolyDataMessage(points=ras.astype(np.float32), lines=lines, device_name="NeedleShape",
                                              timestamp=t_s))

    # --- proposals in -----------------------------------------------------------------------------

    def _on_igtl(self, message: pyigtl.MessageBase) -> None:
        """A message from Slicer (a client's thread). Only PlannedTarget means anything; it is a proposal."""
        if message.device_name != "PlannedTarget":
            self.ignored += 1
            logger.debug("ignored OpenIGTLink %s %r", message.message_type, message.device_name)
            return
        if isinstance(message, pyigtl.TransformMessage):
            ras_mm = np.asarray(message.matrix, dtype=float)[:3, 3]
        elif isinstance(message, pyigtl.PointMessage) and message.positions:
            ras_mm = np.asarray(message.positions[0], dtype=float)
        else:
            self.refused_proposals += 1
            logger.warning("PlannedTarget as %s: only TRANSFORM or POINT is read", message.message_type)
            return
        x, y, z = (self._reg_inv @ np.append(ras_mm, 1.0))[:3] * 1e-3
        why = None
        if not all(math.isfinite(v) for v in (x, y, z)):
            why = "not finite"
        elif not 0.0 < z <= self._max_depth_m:
            why = f"depth {z * 1e3:.1f} mm outside (0, {self._max_depth_m * 1e3:.0f}] mm"
        elif math.hypot(x, y) > self._max_lateral_m:
            why = (f"lateral {math.hypot(x, y) * 1e3:.1f} mm beyond {self._max_lateral_m * 1e3:.0f} mm of the "
                   "planned axis")
        if why is not None:
            self.refused_proposals += 1
            logger.warning("Slicer's PlannedTarget refused: %s (RAS %s mm)", why, np.round(ras_mm, 2).tolist())
            return
        proposal = Proposal(float(x), float(y), float(z), message.message_type, time.monotonic())
        with self._cond:
            changed = self.proposal is None or (proposal.x_m, proposal.y_m, proposal.depth_m) != (
                self.proposal.x_m, self.proposal.y_m, self.proposal.depth_m)
            if not changed and self.proposal is not None:
                proposal = self.proposal  # the same target again: its clock keeps running
            self.proposal = proposal
        if changed:
            logger.info("Slicer proposes a target: %s", proposal.describe())
            if self._on_proposal is not None:
                self._on_proposal(proposal)

    def confirmable(self) -> tuple[Proposal | None, str]:
        """The proposal the operator may confirm now, or None and why not."""
        with self._cond:
            proposal = self.proposal
        if proposal is None:
            return None, "Slicer has proposed no target"
        age_s = time.monotonic() - proposal.received_at
        if age_s < CONFIRM_SETTLE_S:
            return None, f"the proposal changed {age_s:.1f} s ago: check it and confirm again"
        return proposal, ""
