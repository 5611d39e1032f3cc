"""Records the monitor itself writes into a session: its events channel and the session metadata."""

from __future__ import annotations

from enum import StrEnum
from typing import ClassVar

from pydantic import BaseModel, ConfigDict, Field

#: MCAP topic of the monitor's own events (not a Zenoh key).
MONITOR_EVENTS_TOPIC = "monitor/events"


class MonitorEventKind(StrEnum):
    SESSION = "session"  # recording started / stopped
    DEVICE = "device"  # a device appeared or disappeared (liveliness)
    COMMAND = "command"  # a command this monitor sent, and its answer
    GAP = "gap"  # sequence numbers missing on a key
    REJECT = "reject"  # a payload that failed to decode
    ALARM = "alarm"


class MonitorEvent(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)
    SCHEMA: ClassVar[str] = "pin.MonitorEvent/1"

    t_ns: int = Field(ge=0)
    kind: MonitorEventKind
    key: str = ""
    detail: str = Field(max_length=1000)
    latency_s: float | None = Field(default=None, ge=0.0, description="command -> ack, for commands")
