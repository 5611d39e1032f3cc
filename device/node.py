"""The device on Zenoh: telemetry publishers, the command queryable, the imaging subscriber, liveliness.

Callbacks do constant-time work or hand off to the supervisor (which only changes state under a
lock); the one wait is an abort's acknowledgement, which waits at most a few control periods until
the loop has sent the drives their stop, so the ack can say so.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import defaultdict

import zenoh

from device.estimator import NeedleEstimator
from device.supervisor import Supervisor
from protocol import keys
from protocol.codec import Decoder, encode
from protocol.keys import Topic
from protocol.messages import (
    Command,
    CommandAck,
    CommandKind,
    DeviceInfo,
    EventKind,
    ImagingTip,
    Message,
    ReasonCode,
)

logger = logging.getLogger(__name__)


class DeviceNode:
    """Zenoh I/O of one device. Publishing is done from the telemetry thread only (device/telemetry.py)."""

    def __init__(self, session: zenoh.Session, *, robot_id: str, supervisor: Supervisor,
                 estimator: NeedleEstimator, abort_ack_timeout_s: float, info: DeviceInfo | None = None,
                 on_monitor_lost: str = "hold", require_monitor: bool = True, imaging_max_age_s: float = 0.5) -> None:
        self._session = session
        self._imaging_max_age_s = imaging_max_age_s
        self.robot_id = robot_id
        self._supervisor = supervisor
        self._estimator = estimator
        self._abort_ack_timeout_s = abort_ack_timeout_s
        self.decoder = Decoder()
        self._seq: dict[str, int] = defaultdict(int)
        self._ack_seq = 0
        self._ack_lock = threading.Lock()
        self._publishers: dict[Topic, zenoh.Publisher] = {}
        for topic in (*keys.PERIODIC_TOPICS, Topic.EVENTS):
            events = topic is Topic.EVENTS
            self._publishers[topic] = session.declare_publisher(
                keys.topic_key(robot_id, topic),
                encoding=zenoh.Encoding.APPLICATION_JSON,
                congestion_control=zenoh.CongestionControl.BLOCK if events else zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.INTERACTIVE_HIGH if events else zenoh.Priority.DATA_HIGH,
                # No express: under CPU starvation batching packs the backlog into few batches
                # instead of dropping it; latency is the same within noise (middleware.md).
                express=False,
            )
        self._cmd_key = keys.command_key(robot_id)
        self._imaging_key = keys.topic_key(robot_id, Topic.IMAGING)
        self._queryable = session.declare_queryable(self._cmd_key, self._on_query)
        self._cmd_sub = session.declare_subscriber(self._cmd_key, self._on_command_put)
        self._imaging_sub = session.declare_subscriber(self._imaging_key, self._on_imaging)
        self._info = info
        self._info_queryable = session.declare_queryable(keys.info_key(robot_id), self._on_info)
        self._on_monitor_lost = on_monitor_lost
        self._require_monitor = require_monitor
        self._monitors: set[str] = set()
        self._monitors_lock = threading.Lock()
        self.monitor_lost_at: float | None = None
        self._monitor_sub = session.liveliness().declare_subscriber(
            keys.monitors_alive_selector(), self._on_monitor_liveliness, history=True)
        self._token: zenoh.LivelinessToken | None = None

    def announce(self) -> None:
        """Declare the device's liveliness token (once the loop runs)."""
        self._token = self._session.liveliness().declare_token(keys.device_alive_key(self.robot_id))

    def close(self) -> None:
        if self._token is not None:
            self._token.undeclare()
        for entity in (self._queryable, self._info_queryable, self._cmd_sub, self._imaging_sub, self._monitor_sub,
                       *self._publishers.values()):
            entity.undeclare()

    # --- publishing (control thread) ----------------------------------------------------------

    def next_seq(self, topic: Topic) -> int:
        seq = self._seq[topic]
        self._seq[topic] = seq + 1
        return seq

    @property
    def rejected(self) -> int:
        """Malformed or refused payloads counted and dropped so far (published on the state key)."""
        return self.decoder.rejected

    def publish(self, topic: Topic, msg: Message) -> None:
        self._publishers[topic].put(encode(msg), encoding=zenoh.Encoding.APPLICATION_JSON.with_schema(msg.SCHEMA))

    # --- inputs (Zenoh threads) -----------------------------------------------------------------

    def _on_imaging(self, sample: zenoh.Sample) -> None:
        msg = self.decoder.decode(self._imaging_key, ImagingTip, sample.payload.to_bytes())
        if msg is None:
            return
        if msg.latency_s > self._imaging_max_age_s:  # counted and published with the other rejects
            self.decoder.count_reject(self._imaging_key, "stale", f"fix {msg.latency_s:.3f} s old")
            return
        p, t = msg.position_m, msg.target_m
        self._estimator.on_imaging(p.x, p.y, p.z, time.monotonic() - msg.latency_s, sigma_m=msg.sigma_m or None,
                                   target_m=(t.x, t.y) if t is not None else None)

    @property
    def monitor_present(self) -> bool:
        with self._monitors_lock:
            return bool(self._monitors)

    def _on_monitor_liveliness(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        watched = key.split("/")[1]
        if watched not in ("*", self.robot_id):
            return
        with self._monitors_lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._monitors.add(key)
                remaining = len(self._monitors)
            else:
                self._monitors.discard(key)
                remaining = len(self._monitors)
        if sample.kind == zenoh.SampleKind.PUT:
            self._supervisor.note(EventKind.INFO, f"monitor {key.rsplit('/', 1)[-1]} connected")
            return
        self._supervisor.note(EventKind.ALARM, f"monitor {key.rsplit('/', 1)[-1]} lost ({remaining} left)",
                              code=ReasonCode.MONITOR_LOST)
        if remaining == 0:
            self.monitor_lost_at = time.monotonic()
            if self._on_monitor_lost == "hold":
                self._supervisor.hold("no monitoring station connected", ReasonCode.MONITOR_LOST)
            elif self._on_monitor_lost == "abort":
                self._supervisor.abort("no monitoring station connected", ReasonCode.MONITOR_LOST)

    def _execute(self, cmd: Command, via: str) -> CommandAck:
        decision = self._supervisor.handle_command(
            cmd.command, target_depth_m=cmd.target_depth_m, issuer=cmd.issuer,
            monitor_present=self.monitor_present or not self._require_monitor)
        stopped = False
        if cmd.command is CommandKind.ABORT:
            stopped = self._supervisor.wait_stop_sent(self._abort_ack_timeout_s)
        with self._ack_lock:
            seq = self._ack_seq
            self._ack_seq += 1
        ack = CommandAck(
            robot_id=self.robot_id, seq=seq, t_ns=time.time_ns(), command_id=cmd.command_id, command=cmd.command,
            accepted=decision.accepted, state=self._supervisor.state, detail=decision.detail, drives_stopped=stopped,
        )
        verdict = "accepted" if decision.accepted else "refused"
        self._supervisor.note(
            EventKind.COMMAND,
            f"{cmd.command.value} from {cmd.issuer} via {via}: {verdict}; {decision.detail}"
            + ("; drives stopped" if stopped else ""),
            command_id=cmd.command_id,
        )
        return ack

    def _on_query(self, query: zenoh.Query) -> None:
        with query:
            payload = query.payload
            cmd = self.decoder.decode(self._cmd_key, Command, payload.to_bytes() if payload is not None else b"")
            if cmd is None:
                query.reply_err(f"rejected: {self.decoder.last_error}")
                return
            if cmd.robot_id != self.robot_id:
                self.decoder.count_reject(self._cmd_key, "robot_id", f"command for {cmd.robot_id}")
                query.reply_err(f"rejected: command for robot {cmd.robot_id!r}, this is {self.robot_id!r}")
                return
            ack = self._execute(cmd, "query")
            query.reply(query.key_expr, encode(ack), encoding=zenoh.Encoding.APPLICATION_JSON.with_schema(ack.SCHEMA))

    def _on_info(self, query: zenoh.Query) -> None:
        with query:
            if self._info is None:
                query.reply_err("no device info")
                return
            query.reply(query.key_expr, encode(self._info),
                        encoding=zenoh.Encoding.APPLICATION_JSON.with_schema(self._info.SCHEMA))

    def _on_command_put(self, sample: zenoh.Sample) -> None:
        cmd = self.decoder.decode(self._cmd_key, Command, sample.payload.to_bytes())
        if cmd is None or cmd.robot_id != self.robot_id:
            return
        self._execute(cmd, "put")
