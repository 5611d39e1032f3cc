"""Records the monitor itself writes into a session: its events channel and the session metadata."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from enum import StrEnum
from pathlib import Path
from typing import BinaryIO, ClassVar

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


@contextmanager
def open_session_file(path: Path) -> Iterator[BinaryIO]:
    """Open a session file to read; an exception raised while reading it carries the byte offset the
    reader had reached (``damage_offset``), so a damaged file is reported with where."""
    with open(path, "rb") as f:
        try:
            yield f
        except Exception as exc:
            exc.damage_offset = f.tell()  # type: ignore[attr-defined]
            raise


def where_damaged(exc: BaseException) -> str:
    """`` near byte N`` for an exception raised while reading a file of :func:`open_session_file`."""
    offset = getattr(exc, "damage_offset", None)
    return f" near byte {offset}" if offset is not None else ""


def link_topic(robot: str) -> str:
    """MCAP topic of one robot's link figures (a monitor record, not a Zenoh key)."""
    return f"monitor/{robot}/link"


class LinkStats(BaseModel):
    """One robot's link as the station sees it, once a second: what reached the station, how late."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)
    SCHEMA: ClassVar[str] = "pin.LinkStats/1"

    t_ns: int = Field(ge=0, description="the station's clock")
    robot_id: str
    window_s: float = Field(gt=0.0, description="the latency figures are over this last stretch")
    samples: int = Field(ge=0, description="tip poses in the window")
    latency_p50_ms: float | None = Field(None, description="device t_ns to arrival, corrected for the clock offset")
    latency_p99_ms: float | None = None
    latency_max_ms: float | None = None
    clock_offset_ms: float | None = Field(None, description="device clock minus station clock (None: not measured)")
    clock_uncertainty_ms: float | None = Field(None, ge=0.0, description="half the round trip of the best probe")
    messages: int = Field(ge=0, description="messages recorded from this robot so far")
    gaps: int = Field(ge=0, description="messages missing by sequence number so far (dropped ones included)")
    backlog: int = Field(ge=0, description="this robot's samples queued for the writer now")
