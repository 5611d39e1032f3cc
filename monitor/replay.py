"""``pin-monitor replay``: republish a recorded session on Zenoh with its recorded timing.

Messages go out in log-time order at ``rate`` times the recorded pace (0: as fast as possible),
optionally looping, filtered by topic globs, from an offset, and with the robot id remapped (key and
payload). A replay never publishes a device input: no command, no imaging fix, no liveliness token, no
sim fault, so it cannot move a robot. It also refuses to publish under the id of a robot whose device
is alive on the network (it would mix its record into a live robot's telemetry), before it starts and
whenever such a device appears; ``--robot`` remaps the id. Timing is kept against
absolute deadlines (sleep, then a short spin for the last half millisecond), and the error of every
publish against its deadline is measured and reported.

A file with no footer (a session still being recorded, or one whose writer was killed) has no index
to read it by: it is read in the order it was written, up to the first record that is cut short,
and the report says the file is unfinished and where the read stopped. A finished file that is
damaged is an error that names where (``pin-monitor recover`` salvages what is intact).
"""

from __future__ import annotations

import fnmatch
import io
import json
import logging
import statistics
import struct
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import zenoh
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import MAGIC_SIZE, StreamReader
from mcap.writer import MCAP0_MAGIC

from monitor.errors import RecordingError
from monitor.records import open_session_file, where_damaged
from protocol import keys

logger = logging.getLogger(__name__)

_SPIN_S = 0.0005


@dataclass
class ReplayReport:
    published: int = 0
    skipped_inputs: int = 0
    filtered: int = 0
    loops: int = 0
    wall_s: float = 0.0
    errors_s: list[float] = field(default_factory=list)
    #: Not empty when the file has no footer (still being written, or its writer was killed): where and
    #: why the linear read stopped; what came before it was replayed.
    unfinished: str = ""

    def describe(self) -> str:
        rate = self.published / self.wall_s if self.wall_s > 0 else 0.0
        text = (f"replayed {self.published} messages in {self.wall_s:.2f} s ({rate:.0f} msg/s), "
                f"{self.loops} pass(es), {self.filtered} filtered out, {self.skipped_inputs} device inputs "
                f"(commands, imaging) never sent")
        if self.errors_s:
            e = sorted(self.errors_s)
            text += (f"; timing error vs recorded: median {statistics.median(e) * 1e3:.3f} ms, "
                     f"p99 {e[int(0.99 * (len(e) - 1))] * 1e3:.3f} ms, max {e[-1] * 1e3:.3f} ms")
        if self.unfinished:
            text += (f"; the file is UNFINISHED (no footer: still being written, or its writer was killed), read "
                     f"in order of writing up to {self.unfinished}")
        return text


def is_device_input(topic: str) -> bool:
    """A key a device reads (commands, imaging, liveliness, sim faults): never republished."""
    parts = topic.split("/")
    return len(parts) >= 3 and parts[0] == keys.ROOT and (
        parts[2] in (keys.COMMAND, keys.ALIVE, "sim") or parts[2] == keys.Topic.IMAGING.value)


class ReplayRefused(RecordingError):
    """The replay would publish under the id of a robot whose device is alive."""


def _finished(f: BinaryIO) -> bool:
    """The file ends with MCAP's magic: its writer finished it (summary, index, footer)."""
    size = f.seek(0, io.SEEK_END)
    if size < 2 * MAGIC_SIZE:
        return False
    f.seek(-MAGIC_SIZE, io.SEEK_END)
    finished = f.read(MAGIC_SIZE) == MCAP0_MAGIC
    f.seek(0)
    return finished


def _linear(f: BinaryIO, cut: list[str], validate_crcs: bool = True) -> Iterator[tuple[Channel, Message]]:
    """Every message of an unfinished file in the order it was written, up to the first record that is
    incomplete (a live writer's tail, a killed one's last chunk); ``cut[0]`` then says where and why."""
    channels: dict[int, Channel] = {}
    try:
        for record in StreamReader(f, skip_magic=False, validate_crcs=validate_crcs).records:
            if isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message) and record.channel_id in channels:
                yield channels[record.channel_id], record
    except (McapError, EOFError, ValueError, struct.error) as exc:
        cut[0] = f"byte {f.tell()} ({type(exc).__name__}: {exc})"[:300]
        return
    cut[0] = f"byte {f.tell()} (the end of the file)"


def _damaged(path: Path, exc: BaseException) -> RecordingError:
    return RecordingError(f"{path} is not a readable session{where_damaged(exc)} ({type(exc).__name__}: {exc}); "
                          f"try pin-monitor recover")


def _robots_in(path: Path) -> set[str]:
    try:
        with open_session_file(path) as f:
            if _finished(f):
                summary = make_reader(f).get_summary()
                channels = list(summary.channels.values()) if summary is not None else []
            else:
                channels = list({c.id: c for c, _m in _linear(f, [""])}.values())
    except FileNotFoundError as exc:
        raise RecordingError(f"no such session file: {path}") from exc
    except Exception as exc:  # McapError, a damaged summary: an error message, never a traceback
        raise _damaged(path, exc) from exc
    return {c.topic.split("/")[1] for c in channels
            if c.topic.startswith(keys.ROOT + "/") and len(c.topic.split("/")) >= 3 and not is_device_input(c.topic)}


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


def session_records(path: Path, start_offset_s: float, validate_crcs: bool = True,
                    cut: list[str] | None = None) -> Iterator[tuple[str, dict[str, str], int, bytes]]:
    """The session's records ``(topic, channel metadata, log time ns, payload)`` in log-time order from
    ``start_offset_s``; a file with no footer is read in the order it was written, and ``cut[0]`` says
    where that read stopped. What :func:`replay` republishes, for readers that want the raw payloads
    (``bench.view_memory``).

    Raises:
        RecordingError: If the file is missing or damaged (naming the file and the cause).
    """
    try:
        with open_session_file(path) as f:
            if not _finished(f):
                begin: int | None = None
                for channel, message in _linear(f, cut if cut is not None else [""], validate_crcs):
                    begin = message.log_time + int(start_offset_s * 1e9) if begin is None else begin
                    if message.log_time >= begin:
                        yield channel.topic, dict(channel.metadata), message.log_time, message.data
                return
            reader = make_reader(f, validate_crcs=validate_crcs)
            summary = reader.get_summary()
            start = summary.statistics.message_start_time if summary and summary.statistics else 0
            begin = start + int(start_offset_s * 1e9)
            for _schema, channel, message in reader.iter_messages(log_time_order=True, starting_at=begin):
                yield channel.topic, dict(channel.metadata), message.log_time, message.data
    except FileNotFoundError as exc:
        raise RecordingError(f"no such session file: {path}") from exc
    except Exception as exc:  # McapError, zstd, CRC: a damaged file is an error message, never a traceback
        raise _damaged(path, exc) from exc


def replay(session: zenoh.Session, path: Path, *, rate: float = 1.0, loop: bool = False,
           topics: Sequence[str] = (), exclude: Sequence[str] = (), start_offset_s: float = 0.0,
           robot: str | None = None, stop: threading.Event | None = None,
           validate_crcs: bool = True) -> ReplayReport:
    """Publish the session in ``path`` on ``session``; returns what was sent and how well it kept time.

    Raises:
        RecordingError: If the file is not a readable session.
    """
    if robot is not None:
        keys.check_robot_id(robot)
    stop = stop or threading.Event()
    report = ReplayReport()
    publishers: dict[str, zenoh.Publisher] = {}
    ids = {robot} if robot is not None else _robots_in(path)
    live: list[str] = []

    def on_device(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            live.append(str(sample.key_expr).split("/")[1])
            stop.set()

    watchers = [session.liveliness().declare_subscriber(keys.devices_alive_selector(r), on_device, history=True)
                for r in sorted(ids)]
    for r in sorted(ids):  # the history above arrives asynchronously: ask once, synchronously, as well
        if any(rep.ok is not None for rep in session.liveliness().get(keys.device_alive_key(r), timeout=0.5)):
            live.append(r)
    t_wall0 = time.monotonic()
    try:
        while not stop.is_set() and not live:
            t_pass = time.monotonic()
            t_log0: int | None = None
            cut = [""]
            for topic, meta, log_time, data in session_records(path, start_offset_s, validate_crcs, cut):
                if stop.is_set():
                    break
                if live:
                    break
                if is_device_input(topic):
                    report.skipped_inputs += 1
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
            if cut[0] and not report.unfinished:
                report.unfinished = cut[0]
                logger.warning("%s has no footer (still being written, or its writer was killed): replayed in "
                               "order of writing up to %s", path, cut[0])
            if not loop:
                break
    finally:
        report.wall_s = time.monotonic() - t_wall0
        for pub in publishers.values():
            pub.undeclare()
        for w in watchers:
            w.undeclare()
    if live:
        raise ReplayRefused(f"the device of robot {sorted(set(live))[0]} is alive on this network: a replay never "
                            f"publishes under a live robot's id (remap it with --robot, e.g. --robot replay-r1)")
    return report
