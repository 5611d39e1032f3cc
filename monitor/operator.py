"""Operator commands to a device: a Zenoh query at REAL_TIME priority, answered by an acknowledgement.

A query on ``pin/<robot>/cmd/<station>`` (this station's own key: the router lets no other station use
it) reaches the device's queryable and returns its :class:`CommandAck` (accepted or refused, the state
after handling it, whether the drives were stopped). If no reply comes to an abort within the timeout,
the abort is sent once more as a plain put on the same key with the same ``command_id``, which the
device obeys for abort only (a repeat of an id it has seen is never run twice); the result then says
that no acknowledgement was received. Arm, insert and reset are never re-sent: without an
acknowledgement the operator looks at the device's state before trying again.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from protocol import keys
from protocol.codec import decode, encode
from protocol.errors import DecodeError
from protocol.messages import NOT_READY, Command, CommandAck, CommandKind, Vector3

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class CommandResult:
    command: Command
    ack: CommandAck | None
    latency_s: float  # command sent -> ack received (or -> fallback put sent)
    via: str  # "query" or "put"
    error: str = ""

    @property
    def ok(self) -> bool:
        return self.ack is not None and self.ack.accepted

    @property
    def not_ready(self) -> bool:
        """Refused by the device's start interlock (``protocol.messages.NOT_READY``): it may be sent again."""
        return self.ack is not None and not self.ack.accepted and NOT_READY in self.ack.detail

    def describe(self) -> str:
        c = self.command
        if self.ack is None:
            again = "; sent again as a plain put" if self.via == "put" else "; not re-sent, check the device's state"
            return f"{c.command.value} -> {c.robot_id}: NO ACK within timeout ({self.error or 'no reply'}){again}"
        verdict = "accepted" if self.ack.accepted else "REFUSED"
        stopped = ", drives stopped" if self.ack.drives_stopped else ""
        return (f"{c.command.value} -> {c.robot_id}: {verdict}, state {self.ack.state.value}{stopped} "
                f"({self.latency_s * 1e3:.1f} ms): {self.ack.detail}")


#: how often a command refused as not ready is sent again (:func:`send_when_ready`)
READY_RETRY_S = 0.2


def send_when_ready(send: Callable[[], CommandResult], wait_s: float, *,
                    on_refused: Callable[[CommandResult], None] | None = None,
                    stop: threading.Event | None = None) -> CommandResult:
    """``send()`` a command, and again every :data:`READY_RETRY_S` while the device refuses it as not
    ready (:attr:`CommandResult.not_ready`, its start interlock), for up to ``wait_s`` or until
    ``stop`` is set; the last result. ``on_refused`` sees each refusal that is sent again. Any other
    answer (accepted, refused otherwise, no answer) ends it at once: only the interlock's verdict is
    one that a moment may change."""
    end = time.monotonic() + wait_s
    result = send()
    while result.not_ready and time.monotonic() < end and not (stop is not None and stop.is_set()):
        if on_refused is not None:
            on_refused(result)
        time.sleep(READY_RETRY_S)
        result = send()
    return result


class Operator:
    """Sends commands from one Zenoh session; keeps one querier per robot (declared once, so the
    abort path does not wait for a declaration to propagate)."""

    def __init__(self, session: zenoh.Session, *, issuer: str, timeout_s: float = 1.0) -> None:
        """``issuer``: this station's id, the last chunk of its command key and of its liveliness token."""
        self._session = session
        self._issuer = issuer
        self._timeout_s = timeout_s
        self._queriers: dict[str, zenoh.Querier] = {}

    def _querier(self, robot_id: str) -> zenoh.Querier:
        if robot_id not in self._queriers:
            self._queriers[robot_id] = self._session.declare_querier(
                keys.command_key(robot_id, self._issuer), timeout=self._timeout_s, priority=zenoh.Priority.REAL_TIME,
                congestion_control=zenoh.CongestionControl.BLOCK, consolidation=zenoh.ConsolidationMode.NONE,
            )
        return self._queriers[robot_id]

    def wait_for_device(self, robot_id: str, timeout_s: float) -> bool:
        """Wait until the device is alive (its liveliness token) and its command queryable is reachable
        (declarations propagate asynchronously: a query sent before that is answered by nobody)."""
        querier = self._querier(robot_id)
        deadline = time.monotonic() + timeout_s
        alive = keys.device_alive_key(robot_id)
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            present = any(r.ok is not None for r in self._session.liveliness().get(alive, timeout=min(0.5, remaining)))
            if present and querier.matching_status:
                return True
            time.sleep(0.02)

    def send(self, robot_id: str, kind: CommandKind, *, target_depth_m: float | None = None,
             target_lateral_m: tuple[float, float] | None = None) -> CommandResult:
        """Send one command and wait for its acknowledgement. An insert's planned target is its depth and,
        if given, its lateral (x, y) in the template frame (default: on the planned line)."""
        target = None
        if kind is CommandKind.INSERT and target_depth_m is not None and target_lateral_m is not None:
            target = Vector3(x=target_lateral_m[0], y=target_lateral_m[1], z=target_depth_m)
        cmd = Command(robot_id=robot_id, t_ns=time.time_ns(), command=kind, issuer=self._issuer,
                      target_depth_m=target_depth_m, target_m=target)
        payload = encode(cmd)
        querier = self._querier(robot_id)
        t0 = time.perf_counter()
        error = ""
        for reply in querier.get(payload=payload, encoding=zenoh.Encoding.APPLICATION_JSON.with_schema(cmd.SCHEMA)):
            if reply.ok is None:
                error = reply.err.payload.to_string() if reply.err is not None else "error reply"
                continue
            try:
                ack = decode(CommandAck, reply.ok.payload.to_bytes())
            except DecodeError as exc:
                error = f"unreadable ack: {exc}"
                continue
            if ack.command_id == cmd.command_id:
                return CommandResult(cmd, ack, time.perf_counter() - t0, "query")
        if (error and "rejected" in error) or kind is not CommandKind.ABORT:  # only abort is sent again
            if kind is not CommandKind.ABORT:
                logger.error("no acknowledgement for %s to %s (%s); not re-sent", kind.value, robot_id,
                             error or "no reply")
            return CommandResult(cmd, None, time.perf_counter() - t0, "query", error)
        self._session.put(keys.command_key(robot_id, self._issuer), payload, priority=zenoh.Priority.REAL_TIME,
                          congestion_control=zenoh.CongestionControl.BLOCK)
        logger.error("no acknowledgement for abort to %s; sent again as a plain put", robot_id)
        return CommandResult(cmd, None, time.perf_counter() - t0, "put", error)

    def send_ready(self, robot_id: str, kind: CommandKind, *, wait_ready_s: float,
                   target_depth_m: float | None = None, target_lateral_m: tuple[float, float] | None = None,
                   on_refused: Callable[[CommandResult], None] | None = None,
                   stop: threading.Event | None = None) -> CommandResult:
        """:meth:`send`, and again while the device refuses it as not ready (its start interlock), for up
        to ``wait_ready_s`` (:func:`send_when_ready`, with its ``on_refused`` and ``stop``): what a station
        does before an arm or an insert, as ``pin-monitor command --wait-ready-s`` does."""
        return send_when_ready(lambda: self.send(robot_id, kind, target_depth_m=target_depth_m,
                                                 target_lateral_m=target_lateral_m), wait_ready_s,
                               on_refused=on_refused, stop=stop)

    def close(self) -> None:
        for q in self._queriers.values():
            q.undeclare()
        self._queriers.clear()
