"""``pin-monitor info``: what a session file holds, read with the mcap library's own reader."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.reader import make_reader

from monitor.errors import RecordingError
from monitor.records import MONITOR_EVENTS_TOPIC, open_session_file, where_damaged


@dataclass
class TopicInfo:
    count: int = 0
    gaps: int = 0
    first_seq: int | None = None
    last_seq: int | None = None


@dataclass
class SessionInfo:
    path: Path
    duration_s: float
    messages: int
    topics: dict[str, TopicInfo] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    events: list[str] = field(default_factory=list)
    final_state: dict[str, str] = field(default_factory=dict)
    states_visited: dict[str, list[str]] = field(default_factory=dict)
    #: per robot: final tip error (x, y, z) vs the target in m, and the largest lateral error in m
    final_error_m: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    max_lateral_m: dict[str, float] = field(default_factory=dict)
    #: per robot, sim sessions only: the plant's true tip at the end against the true target, (x, y, z) in m
    #: (z against the device's target depth); the device never saw it
    final_true_error_m: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    #: per robot: the station's last link figures (monitor/<robot>/link), as recorded
    link: dict[str, dict[str, Any]] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {
            "path": str(self.path), "duration_s": self.duration_s, "messages": self.messages,
            "topics": {k: vars(v) for k, v in self.topics.items()}, "metadata": self.metadata,
            "events": self.events, "final_state": self.final_state, "states_visited": self.states_visited,
            "final_error_mm": {r: [v * 1e3 for v in e] for r, e in self.final_error_m.items()},
            "max_lateral_mm": {r: v * 1e3 for r, v in self.max_lateral_m.items()},
            "final_true_error_mm": {r: [v * 1e3 for v in e] for r, e in self.final_true_error_m.items()},
            "link": self.link,
        }


def read_session(path: Path, *, validate_crcs: bool = True) -> SessionInfo:
    """Summarise a finished session file, streaming it chunk by chunk (memory bounded by a chunk), each
    chunk's CRC checked unless ``validate_crcs`` is False.

    Raises:
        RecordingError: If the file is missing, not a readable MCAP, or damaged (the byte offset named).
    """
    try:
        with open_session_file(path) as f:
            reader = make_reader(f, validate_crcs=validate_crcs)
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            info = SessionInfo(path=Path(path), duration_s=0.0, messages=0, metadata=metadata)
            t_first = t_last = None
            last_tip: dict[str, dict[str, Any]] = {}
            last_truth: dict[str, dict[str, Any]] = {}
            # in log-time order: the reader then opens one chunk at a time (its insertion order decompresses
            # every chunk before the first message: a 1 GB file took 1.1 GB of memory, bench.info_memory)
            for _schema, channel, message in reader.iter_messages(log_time_order=True):
                info.messages += 1
                t_first = message.log_time if t_first is None else min(t_first, message.log_time)
                t_last = message.log_time if t_last is None else max(t_last, message.log_time)
                topic = channel.topic
                ti = info.topics.setdefault(topic, TopicInfo())
                if ti.last_seq is not None and message.sequence > ti.last_seq + 1:
                    ti.gaps += message.sequence - ti.last_seq - 1
                ti.first_seq = message.sequence if ti.first_seq is None else ti.first_seq
                ti.last_seq = message.sequence
                ti.count += 1
                if topic.endswith("/tip_pose"):
                    body = json.loads(message.data)
                    robot = body["robot_id"]
                    info.max_lateral_m[robot] = max(info.max_lateral_m.get(robot, 0.0), body["lateral_error_m"])
                    if body.get("target_depth_m") is not None:  # the last pose while a target was set
                        last_tip[robot] = body
                elif topic.endswith("/sim_truth"):
                    body = json.loads(message.data)
                    last_truth[body["robot_id"]] = body
                elif topic.endswith("/state"):
                    body = json.loads(message.data)
                    robot, state = body["robot_id"], body["state"]
                    info.final_state[robot] = state
                    visited = info.states_visited.setdefault(robot, [])
                    if not visited or visited[-1] != state:
                        visited.append(state)
                elif topic.startswith("monitor/") and topic.endswith("/link"):
                    body = json.loads(message.data)
                    info.link[body["robot_id"]] = body
                elif topic.endswith("/events") or topic == MONITOR_EVENTS_TOPIC:
                    body = json.loads(message.data)
                    who = body.get("robot_id", "monitor")
                    info.events.append(f"{message.log_time / 1e9:.3f} [{who}] {body.get('kind')}: {body.get('detail')}")
    except FileNotFoundError as exc:
        raise RecordingError(f"no such session file: {path}") from exc
    except Exception as exc:  # McapError, zstd, CRC, struct, JSON: a damaged or foreign file, never a traceback
        raise RecordingError(f"{path} is not a readable PIN session{where_damaged(exc)} ({type(exc).__name__}: "
                             f"{exc}); try pin-monitor recover") from exc
    if t_first is not None and t_last is not None:
        info.duration_s = (t_last - t_first) / 1e9
    for robot, tip in last_tip.items():
        target = tip.get("target_depth_m")
        p = tip["pose"]["position"]
        if target is not None:
            info.final_error_m[robot] = (p["x"], p["y"], p["z"] - target)
    for robot, truth in last_truth.items():
        tip, goal = truth["tip_m"], truth["target_m"]
        depth = last_tip.get(robot, {}).get("target_depth_m")
        info.final_true_error_m[robot] = (tip["x"] - goal["x"], tip["y"] - goal["y"],
                                          tip["z"] - (depth if depth is not None else goal["z"]))
    return info


def format_session(info: SessionInfo, *, max_events: int = 30) -> str:
    lines = [f"session {info.path}: {info.duration_s:.2f} s, {info.messages} messages"]
    session = info.metadata.get("session", {})
    if session:
        lines.append("  " + ", ".join(f"{k}={session[k]}" for k in sorted(session) if k != "argv"))
    lines.append(f"  {'key':<28} {'messages':>9} {'gaps':>6}")
    for topic in sorted(info.topics):
        t = info.topics[topic]
        lines.append(f"  {topic:<28} {t.count:>9} {t.gaps:>6}")
    for robot in sorted(set(info.final_state) | set(info.max_lateral_m)):
        err = info.final_error_m.get(robot)
        parts = [f"  robot {robot}: states {' > '.join(info.states_visited.get(robot, ['?']))}"]
        if err is not None:
            lateral = math.hypot(err[0], err[1])
            parts.append(f"final tip error (device estimate) x {err[0] * 1e3:+.3f} y {err[1] * 1e3:+.3f} "
                         f"z {err[2] * 1e3:+.3f} mm (lateral {lateral * 1e3:.3f} mm)")
        true = info.final_true_error_m.get(robot)
        if true is not None:
            parts.append(f"true tip error (sim truth) x {true[0] * 1e3:+.3f} y {true[1] * 1e3:+.3f} "
                         f"z {true[2] * 1e3:+.3f} mm (lateral {math.hypot(true[0], true[1]) * 1e3:.3f} mm)")
        parts.append(f"largest lateral error {info.max_lateral_m.get(robot, 0.0) * 1e3:.3f} mm")
        lines.append(", ".join(parts))
    for robot in sorted(info.link):
        k = info.link[robot]

        def ms(v: float | None) -> str:
            return "-" if v is None else f"{v:.2f}"

        lines.append(f"  link {robot} (the station's last figures): latency p50 {ms(k['latency_p50_ms'])} p99 "
                     f"{ms(k['latency_p99_ms'])} ms over {k['window_s']:g} s, clock offset {ms(k['clock_offset_ms'])} "
                     f"± {ms(k['clock_uncertainty_ms'])} ms, {k['messages']} messages, {k['gaps']} missing, "
                     f"backlog {k['backlog']}")
    if info.events and max_events > 0:
        lines.append(f"  events ({len(info.events)}):")
        shown = info.events if len(info.events) <= max_events else info.events[:max_events // 2] + ["..."] + \
            info.events[-max_events // 2:]
        lines += [f"    {e}" for e in shown]
    return "\n".join(lines)
