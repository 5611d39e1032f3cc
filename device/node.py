"""The device on Zenoh: telemetry publishers, the command queryable, the imaging subscriber, liveliness.

Callbacks do constant-time work or hand off to the supervisor (which only changes state under a
lock); the one wait is an abort's acknowledgement, which waits at most a few control periods until
the loop has sent the drives their stop, so the ack can say so.

What the device checks itself, beneath the router's access control (an ACL mistake alone must not be
enough to move a needle; README, "Deployment"):

- The issuer of a command is the last chunk of its key, ``pin/<robot>/cmd/<station>``, which the router
  lets only that station use; a payload naming another issuer is refused. (zenoh-python 1.10 gives a
  queryable no certificate identity of the querier: ``Query.source_info`` is what the sender chose to
  state. The ACL on the key is the guarantee; this check keeps the record consistent with it.)
- A ``command_id`` seen before is answered with its first acknowledgement and never run twice; arm,
  insert and reset stamped outside the freshness window are refused (a recorded command replayed). Abort
  is never refused: stopping is always safe.
- Only abort is obeyed as a plain put (the operator's fall-back when no reply came); every other
  command needs the query, whose reply is the acknowledgement.
- The station that armed the robot owns it until reset: only it may insert or reset (any station may
  abort, and reset a latched ABORTED or FAULT). When its liveliness token goes, the device applies
  ``safety.on_monitor_lost`` (HOLD by default), whatever other stations or recorders stay connected.
- Imaging is a measurement: its age comes from its capture stamp, bounded both ways; its noise from the
  calibration; the estimator gates it (device/estimator.py); the target never comes from it.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict, defaultdict
from dataclasses import dataclass, field

import zenoh

from device.config import SecurityConfig
from device.estimator import NeedleEstimator
from device.supervisor import Supervisor
from protocol import keys
from protocol.codec import Decoder, encode
from protocol.errors import UnknownKeyError
from protocol.keys import Topic
from protocol.messages import (
    Command,
    CommandAck,
    CommandKind,
    DeviceInfo,
    DeviceState,
    EventKind,
    ImagingTip,
    Message,
    ReasonCode,
)

logger = logging.getLogger(__name__)

#: States in which a station other than the owner may reset (nothing moves, a stop is latched).
_ANYONE_RESETS = frozenset({DeviceState.IDLE, DeviceState.ABORTED, DeviceState.FAULT})
#: how long the device asks for, and then waits for, the station tokens present when it starts
STATIONS_AT_START_TIMEOUT_S = 1.0


@dataclass
class _Seen:
    """A command id's first handling: its acknowledgement once it is known."""

    done: threading.Event = field(default_factory=threading.Event)
    ack: CommandAck | None = None


class DeviceNode:
    """Zenoh I/O of one device. Publishing is done from the telemetry thread only (device/telemetry.py)."""

    def __init__(self, session: zenoh.Session, *, robot_id: str, supervisor: Supervisor,
                 estimator: NeedleEstimator, abort_ack_timeout_s: float, info: DeviceInfo | None = None,
                 on_monitor_lost: str = "hold", require_monitor: bool = True, imaging_max_age_s: float = 0.5,
                 imaging_max_future_s: float = 0.05, security: SecurityConfig | None = None) -> None:
        self._session = session
        self._imaging_max_age_s = imaging_max_age_s
        self._imaging_max_future_s = imaging_max_future_s
        self._security = security or SecurityConfig()
        self._seen: OrderedDict[str, _Seen] = OrderedDict()
        self._seen_lock = threading.Lock()
        self._owner: str | None = None  # the station that armed the robot, until a reset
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
        self._cmd_key = keys.command_selector(robot_id)
        self._imaging_key = keys.topic_key(robot_id, Topic.IMAGING)
        self._queryable = session.declare_queryable(self._cmd_key, self._on_query)
        self._cmd_sub = session.declare_subscriber(self._cmd_key, self._on_command_put)
        self._imaging_sub = session.declare_subscriber(self._imaging_key, self._on_imaging)
        self._info = info
        self._info_queryable = session.declare_queryable(keys.info_key(robot_id), self._on_info)
        self._on_monitor_lost = on_monitor_lost
        self._require_monitor = require_monitor
        self._monitors: dict[str, str] = {}  # liveliness key -> station id
        self._monitors_lock = threading.Lock()
        self.monitor_lost_at: float | None = None
        # The stations connected now, asked before the subscriber exists (in a session with a liveliness
        # subscriber the same get often came back empty): announce() waits for its history to bring them.
        present = session.liveliness().get(keys.monitors_alive_selector(), timeout=STATIONS_AT_START_TIMEOUT_S)
        tokens = (str(r.ok.key_expr) for r in present if r.ok is not None)
        self._stations_at_start = {key for key in tokens if self._watched_station(key)}
        self._monitor_sub = session.liveliness().declare_subscriber(
            keys.monitors_alive_selector(), self._on_monitor_liveliness, history=True)
        self._token: zenoh.LivelinessToken | None = None

    def announce(self) -> None:
        """Declare the device's liveliness token (once the loop runs), once the liveliness subscriber's
        history has brought the stations that were connected at the start (at most
        ``STATIONS_AT_START_TIMEOUT_S``: one that left meanwhile never comes). That history arrives
        asynchronously, and a station that saw the device's token and armed at once was refused as "not
        connected" (CI, under load). Only the subscriber fills the stations: it also sees them leave."""
        deadline = time.monotonic() + STATIONS_AT_START_TIMEOUT_S
        while time.monotonic() < deadline:
            with self._monitors_lock:
                if self._stations_at_start <= self._monitors.keys():
                    break
            time.sleep(0.005)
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
        if msg.robot_id != self.robot_id:
            self.decoder.count_reject(self._imaging_key, "robot_id", f"fix for {msg.robot_id}")
            return
        age_s = (time.time_ns() - msg.captured_t_ns) / 1e9
        refusal = None
        if age_s > self._imaging_max_age_s:
            refusal = "stale", f"fix captured {age_s:.3f} s ago, more than zenoh.imaging_max_age_s " \
                f"{self._imaging_max_age_s:g}"
        elif age_s < -self._imaging_max_future_s:
            refusal = "future", f"fix stamped {-age_s:.3f} s ahead of this clock"
        if refusal is not None:  # counted and published with the other rejects; the start interlock names it
            self.decoder.count_reject(self._imaging_key, *refusal)
            self._estimator.on_imaging_refused(refusal[1])
            return
        p = msg.position_m
        self._estimator.on_imaging(p.x, p.y, p.z, time.monotonic() - max(0.0, age_s), quality=msg.quality)

    # --- stations -------------------------------------------------------------------------------

    @property
    def monitor_present(self) -> bool:
        with self._monitors_lock:
            return bool(self._monitors)

    def _station_present(self, station: str) -> bool:
        with self._monitors_lock:
            return any(s == station for s in self._monitors.values())

    @property
    def owner(self) -> str | None:
        """The station that armed the robot (None when idle or reset)."""
        return self._owner

    def _watched_station(self, key: str) -> str | None:
        """The station whose liveliness token ``key`` is, if it watches this robot (None: not one)."""
        try:
            watched, station = keys.parse_monitor_alive_key(key)
        except UnknownKeyError:
            return None
        return station if watched in ("*", self.robot_id) else None

    def _on_monitor_liveliness(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        station = self._watched_station(key)
        if station is None:
            return
        with self._monitors_lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._monitors[key] = station
            else:
                self._monitors.pop(key, None)
            remaining = len(self._monitors)
            station_left = any(s == station for s in self._monitors.values())
        if sample.kind == zenoh.SampleKind.PUT:
            self._supervisor.note(EventKind.INFO, f"station {station} connected")
            return
        owner = self._owner
        self._supervisor.note(EventKind.ALARM, f"station {station} lost ({remaining} left)",
                              code=ReasonCode.MONITOR_LOST)
        if remaining == 0:
            why = "no monitoring station connected"
        elif station == owner and not station_left:
            why = f"station {station}, which armed {self.robot_id}, is lost"
        else:
            return
        self.monitor_lost_at = time.monotonic()
        if self._on_monitor_lost == "hold":
            self._supervisor.hold(why, ReasonCode.MONITOR_LOST)
        elif self._on_monitor_lost == "abort":
            self._supervisor.abort(why, ReasonCode.MONITOR_LOST)

    # --- commands -------------------------------------------------------------------------------

    def _refusal(self, station: str, cmd: Command) -> str | None:
        """Why this command may not run (None: it may), before the supervisor's own state rules."""
        if cmd.command is CommandKind.ABORT:
            return None
        age_s = (time.time_ns() - cmd.t_ns) / 1e9
        sec = self._security
        if age_s > sec.command_max_age_s:
            return f"stale: stamped {age_s:.2f} s ago (more than {sec.command_max_age_s:g} s)"
        if age_s < -sec.command_max_future_s:
            return f"stamped {-age_s:.2f} s ahead of the device's clock (more than {sec.command_max_future_s:g} s)"
        owner, state = self._owner, self._supervisor.state
        anyone_resets = cmd.command is CommandKind.RESET and state in _ANYONE_RESETS
        if owner is not None and station != owner and not anyone_resets and state is not DeviceState.IDLE:
            return f"{self.robot_id} is armed by station {owner}; station {station} may only abort"
        if not self._require_monitor:
            return None
        if cmd.command is CommandKind.ARM and not self._station_present(station):
            return f"arm refused: station {station} is not connected (no liveliness token of its own)"
        if cmd.command is CommandKind.INSERT and owner is not None and not self._station_present(owner):
            return f"insert refused: station {owner}, which armed {self.robot_id}, is not connected"
        return None

    def _ack(self, cmd: Command, accepted: bool, detail: str, stopped: bool = False) -> CommandAck:
        with self._ack_lock:
            seq = self._ack_seq
            self._ack_seq += 1
        return CommandAck(robot_id=self.robot_id, seq=seq, t_ns=time.time_ns(), command_id=cmd.command_id,
                          command=cmd.command, accepted=accepted, state=self._supervisor.state, detail=detail[:500],
                          drives_stopped=stopped)

    def _execute(self, station: str, cmd: Command, via: str) -> CommandAck | None:
        """Run a command once: a repeat of its id gets the first acknowledgement (a query waits for it, a
        put, which nobody answers, does not: None)."""
        with self._seen_lock:
            first = self._seen.get(cmd.command_id)
            if first is None:
                mine = self._seen[cmd.command_id] = _Seen()
                while len(self._seen) > self._security.remembered_commands:
                    self._seen.popitem(last=False)
        if first is not None:
            if via == "query":
                first.done.wait(self._abort_ack_timeout_s + 1.0)
            self._supervisor.note(EventKind.COMMAND, f"{cmd.command.value} from {station} via {via}: repeat of "
                                  f"{cmd.command_id}, not run again", command_id=cmd.command_id)
            if via != "query":
                return None
            return first.ack or self._ack(cmd, False, "a repeat of a command still being handled; not run again")
        try:
            mine.ack = ack = self._run(station, cmd, via)
        finally:
            mine.done.set()
        return ack

    def _run(self, station: str, cmd: Command, via: str) -> CommandAck:
        refusal = self._refusal(station, cmd)
        stopped = False
        if refusal is not None:
            accepted, detail = False, refusal
        else:
            decision = self._supervisor.handle_command(
                cmd.command, target_depth_m=cmd.target_depth_m, issuer=station,
                monitor_present=self.monitor_present or not self._require_monitor,
                target_lateral_m=cmd.lateral_target_m)
            accepted, detail = decision.accepted, decision.detail
            if accepted and cmd.command is CommandKind.ARM:
                self._owner = station
            elif accepted and cmd.command is CommandKind.RESET:
                self._owner = None
            if cmd.command is CommandKind.ABORT:
                stopped = self._supervisor.wait_stop_sent(self._abort_ack_timeout_s)
        ack = self._ack(cmd, accepted, detail, stopped)
        verdict = "accepted" if accepted else "refused"
        self._supervisor.note(
            EventKind.COMMAND,
            f"{cmd.command.value} from {station} via {via}: {verdict}; {detail}"
            + ("; drives stopped" if stopped else ""),
            command_id=cmd.command_id,
        )
        return ack

    def _decode_command(self, key: str, payload: bytes) -> tuple[str, Command] | str:
        """The issuing station (from the key) and the command, or why it is rejected (counted)."""
        try:
            robot, station = keys.parse_command_key(key)
        except UnknownKeyError as exc:
            self.decoder.count_reject(self._cmd_key, "key", str(exc))
            return f"rejected: {exc}"
        cmd = self.decoder.decode(self._cmd_key, Command, payload)
        if cmd is None:
            return f"rejected: {self.decoder.last_error}"
        if cmd.robot_id != self.robot_id or robot != self.robot_id:
            self.decoder.count_reject(self._cmd_key, "robot_id", f"command for {cmd.robot_id}")
            return f"rejected: command for robot {cmd.robot_id!r}, this is {self.robot_id!r}"
        if cmd.issuer != station:
            self.decoder.count_reject(self._cmd_key, "issuer", f"issuer {cmd.issuer!r} on the key of {station!r}")
            return f"rejected: issuer {cmd.issuer!r} is not the station of this key ({station!r})"
        return station, cmd

    def _on_query(self, query: zenoh.Query) -> None:
        with query:
            payload = query.payload
            decoded = self._decode_command(str(query.key_expr), payload.to_bytes() if payload is not None else b"")
            if isinstance(decoded, str):
                query.reply_err(decoded)
                return
            ack = self._execute(*decoded, "query")
            if ack is None:  # not reached: a query always gets an acknowledgement
                return
            query.reply(query.key_expr, encode(ack), encoding=zenoh.Encoding.APPLICATION_JSON.with_schema(ack.SCHEMA))

    def _on_info(self, query: zenoh.Query) -> None:
        with query:
            if self._info is None:
                query.reply_err("no device info")
                return
            # stamped now: a station measures its clock's offset from the device's with it
            info = self._info.model_copy(update={"t_ns": time.time_ns()})
            query.reply(query.key_expr, encode(info), encoding=zenoh.Encoding.APPLICATION_JSON.with_schema(info.SCHEMA))

    def _on_command_put(self, sample: zenoh.Sample) -> None:
        decoded = self._decode_command(str(sample.key_expr), sample.payload.to_bytes())
        if isinstance(decoded, str):
            return
        station, cmd = decoded
        if cmd.command is not CommandKind.ABORT:  # only abort has a fall-back without acknowledgement
            self.decoder.count_reject(self._cmd_key, "put", f"{cmd.command.value} as a plain put")
            self._supervisor.note(EventKind.COMMAND, f"{cmd.command.value} from {station} via put: refused; only "
                                  "abort is obeyed without a query", command_id=cmd.command_id)
            return
        self._execute(station, cmd, "put")
