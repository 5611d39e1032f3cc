"""Operator commands to a device: a Zenoh query at REAL_TIME priority, answered by an acknowledgement.

A query reaches the device's queryable and returns its :class:`CommandAck` (accepted or refused,
the state after handling it, whether the drives were stopped). If no reply comes within the
timeout, the command is sent once more as a plain put on the same key, which the device also obeys;
the result then says that no acknowledgement was received.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import zenoh

from protocol import keys
from protocol.codec import decode, encode
from protocol.errors import DecodeError
from protocol.messages import Command, CommandAck, CommandKind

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

    def describe(self) -> str:
        c = self.command
        if self.ack is None:
            return (f"{c.command.value} -> {c.robot_id}: NO ACK within timeout ({self.error or 'no reply'}); "
                    f"sent again as a plain put")
        verdict = "accepted" if self.ack.accepted else "REFUSED"
        stopped = ", drives stopped" if self.ack.drives_stopped else ""
        return (f"{c.command.value} -> {c.robot_id}: {verdict}, state {self.ack.state.value}{stopped} "
                f"({self.latency_s * 1e3:.1f} ms): {self.ack.detail}")


class Operator:
    """Sends commands from one Zenoh session; keeps one querier per robot (declared once, so the
    abort path does not wait for a declaration to propagate)."""

    def __init__(self, session: zenoh.Session, *, issuer: str, timeout_s: float = 1.0) -> None:
        self._session = session
        self._issuer = issuer
        self._timeout_s = timeout_s
        self._queriers: dict[str, zenoh.Querier] = {}

    def _querier(self, robot_id: str) -> zenoh.Querier:
        if robot_id not in self._queriers:
            self._queriers[robot_id] = self._session.declare_querier(
                keys.command_key(robot_id), timeout=self._timeout_s, priority=zenoh.Priority.REAL_TIME,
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

    def send(self, robot_id: str, kind: CommandKind, *, target_depth_m: float | None = None) -> CommandResult:
        cmd = Command(robot_id=robot_id, t_ns=time.time_ns(), command=kind, issuer=self._issuer,
                      target_depth_m=target_depth_m)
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
        if error and "rejected" in error:  # the device answered: it refused the payload, do not resend
            return CommandResult(cmd, None, time.perf_counter() - t0, "query", error)
        self._session.put(keys.command_key(robot_id), payload, priority=zenoh.Priority.REAL_TIME,
                          congestion_control=zenoh.CongestionControl.BLOCK)
        logger.error("no acknowledgement for %s to %s; sent as a plain put", kind.value, robot_id)
        return CommandResult(cmd, None, time.perf_counter() - t0, "put", error)

    def close(self) -> None:
        for q in self._queriers.values():
            q.undeclare()
        self._queriers.clear()
