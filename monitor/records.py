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
