"""``pin-monitor replay``: republish a recorded session on Zenoh with its recorded timing.

Messages go out in log-time order at ``rate`` times the recorded pace (0: as fast as possible),
optionally looping, filtered by topic globs, from an offset, and with the robot id remapped (key and
payload). Command keys are never published: a replay cannot move a robot. Timing is kept against
absolute deadlines (sleep, then a short spin for the last half millisecond), and the error of every
publish against its deadline is measured and reported.
"""

from __future__ import annotations

import fnmatch
import json
import logging
import statistics
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import zenoh
from mcap.exceptions import McapError
from mcap.reader import make_reader

from monitor.errors import RecordingError
from protocol import keys

logger = logging.getLogger(__name__)

_SPIN_S = 0.0005


@dataclass
class ReplayReport:
    published: int = 0
    skipped_commands: int = 0
    filtered: int = 0
    loops: int = 0
    wall_s: float = 0.0
    errors_s: list[float] = field(default_factory=list)

    def describe(self) -> str:
        rate = self.published / self.wall_s if self.wall_s > 0 else 0.0
        text = (f"replayed {self.published} messages in {self.wall_s:.2f} s ({rate:.0f} msg/s), "
                f"{self.loops} pass(es), {self.filtered} filtered out, {self.skipped_commands} command messages "
                f"never sent")
        if self.errors_s:
            e = sorted(self.errors_s)
            text += (f"; timing error vs recorded: median {statistics.median(e) * 1e3:.3f} ms, "
                     f"p99 {e[int(0.99 * (len(e) - 1))] * 1e3:.3f} ms, max {e[-1] * 1e3:.3f} ms")
        return text


def is_command_topic(topic: str) -> bool:
    parts = topic.split("/")
    return len(parts) >= 3 and parts[0] == keys.ROOT and parts[2] == keys.COMMAND


def _selected(topic: str, topics: Sequence[str], exclude: Sequence[str]) -> bool:
    if not topic.startswith(keys.ROOT + "/"):  # the monitor's own channels are not Zenoh keys
        return False
    if topics and not any(fnmatch.fnmatch(topic, g) for g in topics):
        return False
    return not any(fnmatch.fnmatch(topic, g) for g in exclude)


def _remap(topic: str, data: bytes, robot: str | None) -> tuple[str, bytes]:
    if robot is None:
        return topic, data
    parts = topic.split("/")
    parts[1] = robot
    body = json.loads(data)
    body["robot_id"] = robot
    return "/".join(parts), json.dumps(body, separators=(",", ":")).encode()


def _messages(path: Path, start_offset_s: float) -> Iterator[tuple[str, dict[str, str], int, bytes]]:
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            start = summary.statistics.message_start_time if summary and summary.statistics else 0
            begin = start + int(start_offset_s * 1e9)
            for _schema, channel, message in reader.iter_messages(log_time_order=True, starting_at=begin):
                yield channel.topic, dict(channel.metadata), message.log_time, message.data
    except FileNotFoundError as exc:
        raise RecordingError(f"no such session file: {path}") from exc
    except McapError as exc:
        raise RecordingError(f"{path} is not a readable session ({exc}); try pin-monitor recover") from exc


def replay(session: zenoh.Session, path: Path, *, rate: float = 1.0, loop: bool = False,
           topics: Sequence[str] = (), exclude: Sequence[str] = (), start_offset_s: float = 0.0,
           robot: str | None = None, stop: threading.Event | None = None) -> ReplayReport:
    """Publish the session in ``path`` on ``session``; returns what was sent and how well it kept time.

    Raises:
        RecordingError: If the file is not a readable session.
    """
    if robot is not None:
        keys.check_robot_id(robot)
    stop = stop or threading.Event()
    report = ReplayReport()
    publishers: dict[str, zenoh.Publisher] = {}
    t_wall0 = time.monotonic()
    try:
        while not stop.is_set():
            t_pass = time.monotonic()
            t_log0: int | None = None
            for topic, meta, log_time, data in _messages(path, start_offset_s):
                if stop.is_set():
                    break
                if is_command_topic(topic):
                    report.skipped_commands += 1
                    continue
                if not _selected(topic, topics, exclude):
                    report.filtered += 1
                    continue
                key, payload = _remap(topic, data, robot)
                if t_log0 is None:
                    t_log0 = log_time
                if rate > 0:
                    deadline = t_pass + (log_time - t_log0) / 1e9 / rate
                    remaining = deadline - time.monotonic()
                    if remaining > _SPIN_S:
                        stop.wait(remaining - _SPIN_S)
                    while time.monotonic() < deadline:
                        pass
                pub = publishers.get(key)
                if pub is None:
                    schema = meta.get("pin_schema", "")
                    encoding = zenoh.Encoding.APPLICATION_JSON.with_schema(schema) if schema else \
                        zenoh.Encoding.APPLICATION_JSON
                    pub = publishers[key] = session.declare_publisher(
                        key, encoding=encoding, congestion_control=zenoh.CongestionControl.BLOCK)
                pub.put(payload)
                if rate > 0:
                    report.errors_s.append(time.monotonic() - deadline)
                report.published += 1
            report.loops += 1
            if not loop:
                break
    finally:
        report.wall_s = time.monotonic() - t_wall0
        for pub in publishers.values():
            pub.undeclare()
    return report
