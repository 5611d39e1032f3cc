"""``pin-monitor sessions DIR``: a station's recordings, one line each, from their summaries only.

For every ``*.mcap`` under DIR: the robots, the start, the duration, each robot's final state and
final tip error (the device's own estimate, as recorded), the alarms, the gaps, and the file's status:
``ok``, or ``needs recover`` for a file without a readable summary (a killed writer, a full disk).
Each file is read through its footer, summary section and metadata index (seeks, not a scan of its
messages), so the time per file does not grow with the session's length.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.reader import make_reader


@dataclass
class SessionRow:
    path: Path
    status: str  # "ok" or "needs recover"
    robots: str = ""
    started_utc: str = ""
    duration_s: float | None = None
    messages: int | None = None
    final_state: dict[str, str] = field(default_factory=dict)
    final_tip_error_mm: dict[str, list[float]] = field(default_factory=dict)
    alarms: int | None = None
    gaps: int | None = None
    detail: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {**vars(self), "path": str(self.path)}


def read_row(path: Path) -> SessionRow:
    """One session file's row, from its summary and metadata records (never raises for a bad file)."""
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None:
                return SessionRow(path, "needs recover", detail="no summary section")
            meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    except Exception as exc:  # noqa: BLE001 - a killed writer's file has no footer: that is its status
        return SessionRow(path, "needs recover", detail=f"{type(exc).__name__}: {exc}"[:120])
    session, closing = meta.get("session", {}), meta.get("summary", {})
    stats = summary.statistics
    row = SessionRow(path, "ok" if closing else "needs recover", robots=session.get("robots", ""),
                     started_utc=session.get("started_utc", ""))
    if stats is not None:
        row.messages = stats.message_count
        row.duration_s = (stats.message_end_time - stats.message_start_time) / 1e9 if stats.message_count else 0.0
    try:
        row.final_state = json.loads(closing.get("final_state", "{}"))
        row.final_tip_error_mm = json.loads(closing.get("final_tip_error_mm", "{}"))
        row.gaps = sum(int(v.get("gaps", 0)) for v in json.loads(closing.get("keys", "{}")).values())
        row.alarms = int(closing["alarms"]) if "alarms" in closing else None
    except (ValueError, TypeError, AttributeError) as exc:
        row.detail = f"unreadable summary metadata: {exc}"[:120]
    if "recorder_error" in closing:
        row.detail = f"recording failed: {closing['recorder_error']}"[:120]
    return row


def list_sessions(directory: Path) -> list[SessionRow]:
    """Every ``*.mcap`` under ``directory`` (recovered copies included), oldest start first."""
    rows = [read_row(p) for p in sorted(directory.rglob("*.mcap")) if not p.name.startswith(".")]
    return sorted(rows, key=lambda r: (r.started_utc or "~", str(r.path)))


def format_rows(rows: list[SessionRow], directory: Path) -> str:
    lines = [f"{len(rows)} session file(s) under {directory}:",
             f"  {'file':<36} {'robots':<8} {'start (UTC)':<20} {'dur s':>7} {'final state':<22} "
             f"{'tip err mm':>10} {'alarms':>6} {'gaps':>5}  status"]
    for r in rows:
        states = ",".join(f"{k}:{v}" for k, v in sorted(r.final_state.items())) or "-"
        errs = [math.hypot(e[0], e[1]) for e in r.final_tip_error_mm.values() if len(e) >= 2]
        err = f"{max(errs):.3f}" if errs else "-"
        name = str(r.path.relative_to(directory)) if r.path.is_relative_to(directory) else str(r.path)
        dur = f"{r.duration_s:.1f}" if r.duration_s is not None else "-"
        alarms = str(r.alarms) if r.alarms is not None else "-"
        gaps = str(r.gaps) if r.gaps is not None else "-"
        status = r.status + (f" ({r.detail})" if r.detail else "")
        lines.append(f"  {name:<36} {r.robots:<8} {r.started_utc[:19]:<20} {dur:>7} {states:<22} {err:>10} "
                     f"{alarms:>6} {gaps:>5}  {status}")
    return "\n".join(lines)
