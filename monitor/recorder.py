"""The session recorder: every message of every watched key into one MCAP file, from one thread.

Zenoh callbacks only enqueue (a slow callback stalls the whole session: middleware.md); one writer
thread decodes, checks sequence numbers, writes and flushes at least every ``flush_period_s`` so a
killed monitor loses at most that much, and fsyncs at least every ``fsync_period_s`` so a power loss
loses at most that much. Channels are made on first sight: one per Zenoh key, with the JSON Schema of
its message type, so any MCAP reader can validate what it reads. A payload that fails to decode is
counted, reported on the monitor's events channel, and not written.

Bounded: past ``max_queue`` queued samples a sample is dropped, counted per key and recorded as a gap
event once the writer catches up (never silently); past ``high_water`` the backlog callback raises an
alarm. A failure of the writer (a full disk, an I/O error, any exception) calls ``on_failure`` at
once, then finishes the file as far as the disk allows: the station withdraws its liveliness token
on it, so the device holds (recording is a precondition of insertion).
"""

from __future__ import annotations

import functools
import json
import logging
import math
import os
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, TypeVar

from mcap.writer import CompressionType, Writer

from monitor.errors import RecordingError
from monitor.foxglove import Derived, FoxgloveScene, schema_bytes
from monitor.records import MONITOR_EVENTS_TOPIC, LinkStats, MonitorEvent, MonitorEventKind, link_topic
from protocol import keys
from protocol.codec import Decoder, json_schema
from protocol.errors import UnknownKeyError
from protocol.messages import TOPIC_MESSAGES, Command, DeviceStatus, Event, EventKind, Message, TipPose

logger = logging.getLogger(__name__)

_T = TypeVar("_T")

#: Called by the writer thread with every decoded message and its payload as received (the live view);
#: must not block.
MessageSink = Callable[[str, Message, bytes], None]
#: Called by the writer thread with every message it wrote, on any channel (the live Foxglove server):
#: ``(topic, schema_name, schema_data, data, log_time_ns)``; must not block.
ChannelSink = Callable[[str, str, bytes, bytes, int], None]


@dataclass
class KeyStats:
    count: int = 0
    gaps: int = 0  # messages missing by sequence number
    last_seq: int | None = None
    first_t_ns: int = 0
    last_t_ns: int = 0


@dataclass
class RecordingSummary:
    path: Path
    messages: int
    per_key: dict[str, KeyStats] = field(default_factory=dict)
    rejects: dict[tuple[str, str], int] = field(default_factory=dict)
    events: int = 0
    max_backlog: int = 0
    parts: list[Path] = field(default_factory=list)
    dropped: int = 0  # samples dropped at the queue's bound (each recorded as a gap event)
    error: BaseException | None = None  # why the writer failed, if it did
    dropped_at_stop: int = 0  # samples still queued when close's drain time ran out (gap events too)


def _cause(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.strerror:
        return f"{exc.strerror} (errno {exc.errno})"
    return f"{type(exc).__name__}: {exc}"


def _robot_of(key: str) -> str:
    """The robot chunk of a PIN key (``pin/<robot>/...``), or the key itself if it has none."""
    parts = key.split("/", 2)
    return parts[1] if len(parts) > 2 else key


@functools.lru_cache(maxsize=4096)
def _message_type(key: str) -> type[Message]:
    """The message type a key carries (cached: a fleet has a few dozen keys; an unknown key raises
    every time, so a flood of them is counted as such)."""
    parts = key.split("/")
    if len(parts) == 4 and parts[2] == keys.COMMAND:
        keys.parse_command_key(key)
        return Command
    _robot, topic = keys.parse_topic_key(key)
    return TOPIC_MESSAGES[topic.value]


class SessionRecorder:
    """Record a session into ``path``.

    Example::

        rec = SessionRecorder(Path("session.mcap"), metadata={"operator": "dr-x"}).start()
        rec.submit_sample(key, payload, time.time_ns())       # from any thread
        summary = rec.close()
    """

    def __init__(self, path: Path, *, metadata: dict[str, str], flush_period_s: float = 1.0,
                 chunk_size: int = 256 * 1024, sink: MessageSink | None = None,
                 split_bytes: int | None = None, split_s: float | None = None,
                 event_sink: Callable[[MonitorEvent], None] | None = None, max_queue: int = 200_000,
                 high_water: int | None = None, fsync_period_s: float | None = 1.0, max_bytes: int | None = None,
                 on_failure: Callable[[Path, BaseException], None] | None = None,
                 on_backlog: Callable[[int, bool], None] | None = None,
                 foxglove: FoxgloveScene | None = None,
                 on_latency: Callable[[str, int], None] | None = None) -> None:
        """``foxglove``: also write Foxglove's well-known messages derived from what is recorded
        (:mod:`monitor.foxglove`); ``on_latency(robot, arrival - t_ns)``: called by the writer with
        every tip pose's raw latency (ns, the two clocks' offset not removed); ``max_queue``: samples
        queued at most (then dropped and counted); ``high_water``: a backlog above it calls
        ``on_backlog(size, True)``, and below half of it ``on_backlog(size, False)`` (default: half of
        ``max_queue``); ``fsync_period_s``: fsync at least this often (None: never); ``max_bytes``: the
        session's disk budget (all parts), past it the recorder fails."""
        if split_bytes is not None and split_bytes < 100_000:
            raise RecordingError(f"split size {split_bytes} B: at least 0.1 MB")
        if split_s is not None and split_s < 1.0:
            raise RecordingError(f"split period {split_s} s: at least 1 s")
        self.base_path = Path(path)
        self._max_queue = max_queue
        self._high_water = high_water if high_water is not None else max_queue // 2
        self._fsync_period_s = fsync_period_s
        self._max_bytes = max_bytes
        self._on_failure = on_failure
        self._on_backlog = on_backlog
        self._backlog_alarm = False
        self._dropped: dict[str, int] = {}
        self._dropped_total = 0
        self._drop_lock = threading.Lock()
        self._bytes_done = 0  # bytes in the parts already closed
        self.failed = threading.Event()
        self._split_bytes = split_bytes
        self._split_s = split_s
        self._splits = split_bytes is not None or split_s is not None  # the session is cut into parts
        self._part = 0
        self.parts: list[Path] = []
        self.path = self._part_path(0)
        self._metadata = metadata
        self._flush_period_s = flush_period_s
        self._chunk_size = chunk_size
        self._sink = sink
        self._event_sink = event_sink
        # unbounded for events and metadata (rare, never dropped); samples are bounded in submit_samples
        self._queue: queue.SimpleQueue[tuple] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._stream: BinaryIO | None = None
        self._writer: Writer | None = None
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._event_seq = 0
        self.decoder = Decoder()
        self.stats: dict[str, KeyStats] = {}
        self._messages = 0
        self._events = 0
        self._max_backlog = 0
        self._reported: set[tuple[str, str]] = set()
        self.error: BaseException | None = None
        # for the summary `pin-monitor sessions` lists without reading every message
        self._final_state: dict[str, str] = {}
        self._final_tip_mm: dict[str, list[float]] = {}
        self._alarms = 0
        self._foxglove = foxglove
        self._channel_sinks: list[ChannelSink] = []
        self._channel_schema: dict[str, tuple[str, bytes]] = {}  # topic -> its schema's name and data
        self._derived_seq: dict[str, int] = {}
        self._on_latency = on_latency
        self._queued: dict[str, int] = {}  # per robot: samples submitted, not yet handled
        self._pending = 0  # all robots: samples submitted, not yet handled
        self._queued_lock = threading.Lock()
        self.robot_messages: dict[str, int] = {}  # per robot: recorded (written by the writer only)
        self.robot_gaps: dict[str, int] = {}  # per robot: missing by sequence, dropped ones included
        self._drain_deadline = math.inf  # set by close(drain_s=...): past it, queued samples are dropped
        self._cut: dict[str, int] = {}  # per key: samples dropped at the stop (the writer only)
        self._dropped_at_stop = 0

    # --- lifecycle ----------------------------------------------------------------------------

    def _part_path(self, index: int) -> Path:
        if not self._splits:
            return self.base_path
        return self.base_path.with_name(f"{self.base_path.stem}-{index:03d}{self.base_path.suffix}")

    def _open_part(self) -> None:
        self.path = self._part_path(self._part)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:  # never over an earlier file (the very one `recover` may need); not world-readable
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o640)
        except FileExistsError as exc:
            raise RecordingError(f"{self.path} exists: a recording is never overwritten") from exc
        except OSError as exc:
            raise RecordingError(f"cannot create {self.path}: {exc.strerror or exc}") from exc
        self._stream = os.fdopen(fd, "wb")
        self._writer = Writer(self._stream, compression=CompressionType.ZSTD, chunk_size=self._chunk_size)
        self._writer.start(profile="", library="pin-monitor")
        self._writer.add_metadata("session", {**self._metadata, "part": str(self._part)})
        for name, data in self._extra_metadata:
            self._writer.add_metadata(name, data)
        self._writer.flush()  # a file that is readable from the first second
        self._schemas, self._channels = {}, {}
        self._part_started = time.monotonic()
        self.parts.append(self.path)
        logger.info("recording to %s", self.path)

    def start(self) -> SessionRecorder:
        """Create the first file and start the writer.

        Raises:
            RecordingError: If the file exists or cannot be created (the path and cause named).
        """
        self._extra_metadata: list[tuple[str, dict[str, str]]] = []
        self._next_fsync = time.monotonic() + (self._fsync_period_s or 0.0)
        self._open_part()
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()
        return self

    def close(self, *, extra_metadata: dict[str, str] | None = None,
              drain_s: float | None = None) -> RecordingSummary:
        """Write everything queued so far, the summary metadata and the MCAP index, and close.

        ``drain_s``: write queued samples for at most this long (None: all of them). A writer far
        behind (a fleet's backlog of 200,000 samples is seconds of writing on a slow machine) would
        otherwise keep a station that was told to stop from finishing its file; the samples left
        when the time runs out are dropped, counted per key and recorded as gaps, and every event
        and metadata record queued is still written.
        """
        if self._thread is not None:
            if drain_s is not None:
                self._drain_deadline = time.monotonic() + drain_s
            self._queue.put(("stop", extra_metadata or {}))
            self._thread.join()
            self._thread = None
        return RecordingSummary(self.path, self._messages, dict(self.stats), self.decoder.rejects(),
                                self._events, self._max_backlog, list(self.parts), self._dropped_total, self.error,
                                self._dropped_at_stop)

    def set_event_sink(self, sink: Callable[[MonitorEvent], None]) -> None:
        """Where the writer hands each event it wrote (the view); it must not block."""
        self._event_sink = sink

    def add_channel_sink(self, sink: ChannelSink) -> None:
        """Where the writer hands every message it wrote, as written (the live Foxglove server): the
        same channels, schemas and bytes as the file. It must not block; an exception it raises is
        logged once and the sink removed, never the recording's failure."""
        self._channel_sinks.append(sink)

    def _emit(self, topic: str, data: bytes, log_time_ns: int) -> None:
        if not self._channel_sinks:
            return
        name, schema = self._channel_schema[topic]
        for sink in list(self._channel_sinks):
            try:
                sink(topic, name, schema, data, log_time_ns)
            except Exception:  # noqa: BLE001 - a live view must never stop the recording
                logger.exception("a live sink failed on %s: it is removed, the recording goes on", topic)
                self._channel_sinks.remove(sink)

    @property
    def alive(self) -> bool:
        """The writer thread runs (False before start, after close, and once it died)."""
        return self._thread is not None and self._thread.is_alive()

    # --- producers (any thread) -----------------------------------------------------------------

    def submit_sample(self, key: str, payload: bytes, recv_t_ns: int) -> None:
        """Queue a sample; at the bound (or once the writer failed) it is dropped and counted."""
        self.submit_samples([(key, payload, recv_t_ns)])

    def submit_samples(self, samples: list[tuple[str, bytes, int]]) -> None:
        """Queue ``(key, payload, recv_t_ns)`` samples as one item (the station's intake hands them over
        in batches: one queue operation and one lock for many samples). Those past the bound (all of
        them once the writer failed) are dropped and counted per key."""
        if not samples:
            return
        robots: dict[str, int] = {}
        with self._queued_lock:
            room = 0 if self.failed.is_set() else self._max_queue - self._pending
            kept = samples if room >= len(samples) else samples[:max(room, 0)]
            for key, _payload, _t in kept:
                robot = _robot_of(key)
                robots[robot] = robots.get(robot, 0) + 1
                self._queued[robot] = self._queued.get(robot, 0) + 1
            self._pending += len(kept)
        if len(kept) < len(samples):
            with self._drop_lock:
                for key, _payload, _t in samples[len(kept):]:
                    self._dropped[key] = self._dropped.get(key, 0) + 1
                    self._dropped_total += 1
        if kept:
            self._queue.put(("samples", kept, robots))

    def robot_backlog(self, robot: str) -> int:
        """This robot's samples queued for the writer now."""
        with self._queued_lock:
            return self._queued.get(robot, 0)

    def submit_link_stats(self, stats: LinkStats) -> None:
        """A robot's link figures, recorded on ``monitor/<robot>/link``."""
        self._queue.put(("record", link_topic(stats.robot_id), stats))

    def submit_metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record (e.g. a device's configuration); repeated in every split part."""
        self._queue.put(("metadata", name, dict(data)))

    def submit_event(self, kind: MonitorEventKind, detail: str, *, key: str = "",
                     latency_s: float | None = None) -> None:
        self._queue.put(("event", MonitorEvent(t_ns=time.time_ns(), kind=kind, key=key, detail=detail[:1000],
                                               latency_s=latency_s)))

    @property
    def backlog(self) -> int:
        """Samples queued for the writer now."""
        return self._pending

    # --- the writer thread --------------------------------------------------------------------

    def _run(self) -> None:
        next_flush = time.monotonic() + self._flush_period_s
        try:
            while True:
                timeout = max(0.0, next_flush - time.monotonic())
                try:
                    item = self._queue.get(timeout=timeout)
                except queue.Empty:
                    item = None
                if item is not None:
                    if item[0] == "stop":
                        self._record_drops()
                        self._record_cut()
                        self._finish(item[1])
                        return
                    self._watch_backlog()
                    self._handle(item)
                if time.monotonic() >= next_flush:
                    self._record_drops()
                    self._flush()
                    next_flush = time.monotonic() + self._flush_period_s
        except BaseException as exc:  # the recording must end readable whatever went wrong
            self._fail(exc)

    def _fail(self, exc: BaseException) -> None:
        """Tell the station first (it withdraws its token), then salvage what the disk still takes."""
        self.error = exc
        self.failed.set()
        logger.error("recording to %s FAILED: %s", self.path, _cause(exc))
        if self._on_failure is not None:
            try:
                self._on_failure(self.path, exc)
            except Exception:  # noqa: BLE001 - the salvage below must still run
                logger.exception("the recorder's failure callback failed")
        try:
            self._write_event(MonitorEvent(t_ns=time.time_ns(), kind=MonitorEventKind.ALARM,
                                           detail=f"recording failed: {_cause(exc)}"[:1000]))
            self._finish({"recorder_error": repr(exc)[:1000]})
        except BaseException as again:  # noqa: BLE001 - a full disk fails the salvage too: say so, end
            logger.error("could not finish %s (%s): `pin-monitor recover` salvages what was flushed",
                         self.path, _cause(again))
            try:
                if self._stream is not None:
                    self._stream.close()
            except OSError:
                pass

    def _flush(self) -> None:
        self._require_writer().flush()
        if self._stream is None:
            return
        self._stream.flush()
        now = time.monotonic()
        if self._fsync_period_s is not None and now >= self._next_fsync:
            os.fsync(self._stream.fileno())
            self._next_fsync = now + self._fsync_period_s
        if self._max_bytes is not None and self._bytes_done + self._stream.tell() > self._max_bytes:
            raise RecordingError(f"the session's disk budget of {self._max_bytes / 1e6:.1f} MB is used up")

    def _watch_backlog(self) -> None:
        backlog = self._pending
        self._max_backlog = max(self._max_backlog, backlog)
        if not self._backlog_alarm and backlog > self._high_water:
            self._backlog_alarm = True
            self._write_event(MonitorEvent(t_ns=time.time_ns(), kind=MonitorEventKind.ALARM,
                                           detail=f"recorder backlog {backlog} samples (high-water mark "
                                                  f"{self._high_water}): the disk is slower than the data"))
            if self._on_backlog is not None:
                self._on_backlog(backlog, True)
        elif self._backlog_alarm and backlog < self._high_water // 2:
            self._backlog_alarm = False
            self._write_event(MonitorEvent(t_ns=time.time_ns(), kind=MonitorEventKind.SESSION,
                                           detail=f"recorder backlog back to {backlog} samples"))
            if self._on_backlog is not None:
                self._on_backlog(backlog, False)

    def _record_drops(self) -> None:
        with self._drop_lock:
            dropped, self._dropped = self._dropped, {}
        for key, n in dropped.items():
            self._record_gap(key, n, f"{n} sample(s) dropped at the recorder's bound ({self._max_queue} queued)")

    def _record_cut(self) -> None:
        """The samples close's drain time left unwritten: gaps of their keys, one event each, and a warning."""
        cut, self._cut = self._cut, {}
        for key, n in sorted(cut.items()):
            self._record_gap(key, n, f"{n} sample(s) still queued at the stop, not written (the writer was "
                                     f"behind; close's drain time ran out)")
        total = sum(cut.values())
        if total:
            self._dropped_at_stop += total
            with self._drop_lock:
                self._dropped_total += total
            logger.warning("stopped with %d samples still queued on %d keys: not written, recorded as gaps",
                           total, len(cut))

    def _record_gap(self, key: str, n: int, detail: str) -> None:
        """``n`` samples of ``key`` the file will not hold: its gaps, its robot's, and one event."""
        st = self.stats.setdefault(key, KeyStats())
        st.gaps += n
        robot = _robot_of(key)
        self.robot_gaps[robot] = self.robot_gaps.get(robot, 0) + n
        self._write_event(MonitorEvent(t_ns=time.time_ns(), kind=MonitorEventKind.GAP, key=key, detail=detail))

    def _require_writer(self) -> Writer:
        if self._writer is None:
            raise RuntimeError("recorder not started")
        return self._writer

    def _maybe_split(self) -> None:
        if self._stream is None:
            return
        too_big = self._split_bytes is not None and self._stream.tell() >= self._split_bytes
        too_long = self._split_s is not None and time.monotonic() - self._part_started >= self._split_s
        if too_big or too_long:
            self._finish({"next_part": str(self._part_path(self._part + 1).name)})
            self._part += 1
            self._open_part()

    def _handle(self, item: tuple) -> None:
        if item[0] == "event":
            self._write_event(item[1])
            return
        if item[0] == "metadata":
            self._extra_metadata.append((item[1], item[2]))
            self._require_writer().add_metadata(item[1], item[2])
            return
        if item[0] == "record":
            self._write_record(item[1], item[2])
            return
        _kind, samples, robots = item
        try:
            if time.monotonic() > self._drain_deadline:  # stopping, and out of time: count, do not write
                for key, _payload, _t in samples:
                    self._cut[key] = self._cut.get(key, 0) + 1
                return
            for key, payload, recv_t_ns in samples:
                if self._splits:
                    self._maybe_split()
                self._handle_sample(key, payload, recv_t_ns)
        finally:
            with self._queued_lock:
                self._pending -= len(samples)
                for robot, n in robots.items():
                    self._queued[robot] -= n

    def _handle_sample(self, key: str, payload: bytes, recv_t_ns: int) -> None:
        # The writer's hot path (every message of every robot): dictionary lookups and the two
        # libraries' calls, nothing built per message that is not written (bench.station_cost).
        try:
            cls = _message_type(key)
        except UnknownKeyError as exc:
            self.decoder.count_reject(key, "unknown_key", str(exc))
            self._report_reject(key, "unknown_key", str(exc))
            return
        msg = self.decoder.decode(key, cls, payload)
        if msg is None:
            self._report_reject(key, "decode", self.decoder.last_error)
            return
        robot, seq, t_ns = msg.robot_id, msg.seq, msg.t_ns
        st = self.stats.get(key)
        if st is None:
            st = self.stats[key] = KeyStats(first_t_ns=t_ns)
        elif st.last_seq is not None and seq != st.last_seq + 1:
            missing = seq - st.last_seq - 1
            if missing > 0:
                st.gaps += missing
                self.robot_gaps[robot] = self.robot_gaps.get(robot, 0) + missing
                self._write_event(MonitorEvent(t_ns=recv_t_ns, kind=MonitorEventKind.GAP, key=key,
                                               detail=f"{missing} message(s) missing before seq {seq}"))
            else:
                self._write_event(MonitorEvent(t_ns=recv_t_ns, kind=MonitorEventKind.GAP, key=key,
                                               detail=f"sequence restarted at {seq} after {st.last_seq}"))
        st.last_seq = seq
        st.count += 1
        st.last_t_ns = t_ns
        self._require_writer().add_message(self._channel(key, cls, robot), log_time=recv_t_ns, data=payload,
                                           publish_time=t_ns, sequence=seq & 0xFFFFFFFF)
        self._emit(key, payload, recv_t_ns)
        self._messages += 1
        self.robot_messages[robot] = self.robot_messages.get(robot, 0) + 1
        if cls is DeviceStatus:
            self._final_state[robot] = msg.state.value
        elif cls is TipPose:
            if msg.target_depth_m is not None:
                p = msg.pose.position
                self._final_tip_mm[robot] = [p.x * 1e3, p.y * 1e3, (p.z - msg.target_depth_m) * 1e3]
            if self._on_latency is not None:
                self._on_latency(robot, recv_t_ns - t_ns)
        elif cls is Event and msg.kind is EventKind.ALARM:
            self._alarms += 1
        if self._sink is not None:
            self._sink(key, msg, payload)
        if self._foxglove is not None:
            self._derive(self._foxglove.feed, msg, recv_t_ns)

    def _report_reject(self, key: str, reason: str, detail: str) -> None:
        count = sum(n for (k, _r), n in self.decoder.rejects().items() if k == key)
        if (key, reason) not in self._reported or count % 1000 == 0:  # first of its kind, then 1 in 1000
            self._reported.add((key, reason))
            logger.error("rejected payload on %s (%s): %s", key, reason, detail)
            self._write_event(MonitorEvent(t_ns=time.time_ns(), kind=MonitorEventKind.REJECT, key=key,
                                           detail=detail[:1000]))

    def _schema(self, name: str, schema: bytes, topic: str) -> int:
        self._channel_schema[topic] = (name, schema)
        if name not in self._schemas:
            self._schemas[name] = self._require_writer().register_schema(name=name, encoding="jsonschema", data=schema)
        return self._schemas[name]

    def _channel(self, key: str, cls: type[Message], robot_id: str) -> int:
        channel = self._channels.get(key)  # once per message: one lookup when the channel exists
        if channel is None:
            # Foxglove recognises a tip pose by its well-known schema name; the body is ours (a superset).
            name = TipPose.FOXGLOVE_SCHEMA if cls is TipPose else cls.SCHEMA
            sid = self._schema(name, json_schema(cls), key)
            channel = self._channels[key] = self._require_writer().register_channel(
                topic=key, message_encoding="json", schema_id=sid,
                metadata={"zenoh_key": key, "pin_schema": cls.SCHEMA, "robot_id": robot_id},
            )
        return channel

    def _write_event(self, event: MonitorEvent) -> None:
        writer = self._require_writer()
        if MONITOR_EVENTS_TOPIC not in self._channels:
            schema = dict(MonitorEvent.model_json_schema(), **{"$id": MonitorEvent.SCHEMA})
            sid = self._schema(MonitorEvent.SCHEMA, json.dumps(schema, sort_keys=True).encode(), MONITOR_EVENTS_TOPIC)
            self._channels[MONITOR_EVENTS_TOPIC] = writer.register_channel(
                topic=MONITOR_EVENTS_TOPIC, message_encoding="json", schema_id=sid, metadata={})
        data = event.model_dump_json().encode()
        writer.add_message(self._channels[MONITOR_EVENTS_TOPIC], log_time=event.t_ns, publish_time=event.t_ns,
                           data=data, sequence=self._event_seq)
        self._emit(MONITOR_EVENTS_TOPIC, data, event.t_ns)
        self._event_seq += 1
        self._events += 1
        if event.kind is MonitorEventKind.ALARM:
            self._alarms += 1
        if self._event_sink is not None:
            self._event_sink(event)
        if self._foxglove is not None:
            self._derive(self._foxglove.feed_monitor_event, event, event.t_ns)

    def _derive(self, make: Callable[[_T], list[Derived]], source: _T, log_time_ns: int) -> None:
        """Foxglove's messages from one recorded message (``make``: a method of the scene); a failure
        to derive them stops the derivation (logged once), never the recording of PIN's own messages."""
        try:
            derived = make(source)
        except Exception:  # noqa: BLE001 - the derived channels are a convenience; the telemetry is the record
            logger.exception("deriving Foxglove's messages failed: the file keeps PIN's own channels only from now")
            self._foxglove = None
            return
        for d in derived:
            self._write_derived(d, log_time_ns)

    def _write_record(self, topic: str, record: LinkStats) -> None:
        """A monitor record of its own model (one channel per topic, its JSON Schema stored)."""
        writer = self._require_writer()
        if topic not in self._channels:
            schema = dict(type(record).model_json_schema(), **{"$id": record.SCHEMA})
            sid = self._schema(record.SCHEMA, json.dumps(schema, sort_keys=True).encode(), topic)
            self._channels[topic] = writer.register_channel(topic=topic, message_encoding="json", schema_id=sid,
                                                            metadata={"robot_id": record.robot_id})
        seq = self._derived_seq.get(topic, 0)
        self._derived_seq[topic] = seq + 1
        data = record.model_dump_json().encode()
        writer.add_message(self._channels[topic], log_time=record.t_ns, publish_time=record.t_ns, data=data,
                           sequence=seq & 0xFFFFFFFF)
        self._emit(topic, data, record.t_ns)

    def _write_derived(self, derived: Derived, log_time_ns: int) -> None:
        writer = self._require_writer()
        if derived.topic not in self._channels:
            sid = self._schema(derived.schema_name, schema_bytes(derived.model), derived.topic)
            self._channels[derived.topic] = writer.register_channel(
                topic=derived.topic, message_encoding="json", schema_id=sid, metadata={"derived": "foxglove"})
        seq = self._derived_seq.get(derived.topic, 0)
        self._derived_seq[derived.topic] = seq + 1
        writer.add_message(self._channels[derived.topic], log_time=log_time_ns, publish_time=derived.t_ns,
                           data=derived.data, sequence=seq & 0xFFFFFFFF)
        self._emit(derived.topic, derived.data, log_time_ns)

    def _finish(self, extra: dict[str, str]) -> None:
        writer = self._require_writer()
        summary = {
            "messages": str(self._messages),
            "events": str(self._events),
            "max_backlog": str(self._max_backlog),
            "dropped": str(self._dropped_total),
            "dropped_at_stop": str(self._dropped_at_stop),
            "alarms": str(self._alarms),
            "final_state": json.dumps(self._final_state),
            "final_tip_error_mm": json.dumps(self._final_tip_mm),
            "keys": json.dumps({k: {"count": s.count, "gaps": s.gaps} for k, s in self.stats.items()}),
            "rejects": json.dumps({f"{k}|{r}": n for (k, r), n in self.decoder.rejects().items()}),
            **extra,
        }
        writer.add_metadata("summary", summary)
        writer.finish()
        if self._stream is not None:
            self._stream.flush()
            if self._fsync_period_s is not None:
                os.fsync(self._stream.fileno())
            self._bytes_done += self._stream.tell()
            self._stream.close()
        logger.info("recording closed: %s, %d messages, %d events", self.path, self._messages, self._events)
