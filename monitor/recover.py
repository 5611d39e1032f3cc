"""``pin-monitor recover``: salvage every intact record of a session whose writer was killed or whose
file was damaged.

A killed writer leaves no summary, index or footer, and the MCAP reader refuses the file. Its
records are still there up to the last flushed chunk: this streams them until the file ends (or a
record is cut short), and writes every intact schema, channel, message and metadata record into a
new, finished and indexed file. A chunk whose CRC or compression is damaged is skipped, counted
with the messages its index says it held and their time span, and reading goes on with the next
chunk; the result is then *partial* (the CLI's exit status 5). The output is written under a
temporary name and renamed only when complete: no tool leaves a half-written file behind.
"""

from __future__ import annotations

import logging
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, Message, MessageIndex, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from monitor.errors import RecordingError

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class LostChunk:
    """A damaged chunk: where it starts in the file, what it held, why it could not be read."""

    offset: int
    messages: int
    start_ns: int
    end_ns: int
    cause: str


@dataclass(frozen=True)
class RecoveryReport:
    source: Path
    target: Path
    messages: int
    channels: int
    metadata: int
    first_log_time_ns: int | None
    last_log_time_ns: int | None
    stopped_by: str  # why reading stopped: "end of file" or the error at the cut
    lost: tuple[LostChunk, ...] = field(default=())

    @property
    def partial(self) -> bool:
        """Damaged chunks were skipped (a cut at the end, a killed writer's, is not partial)."""
        return bool(self.lost)

    def describe(self) -> str:
        span = ""
        if self.first_log_time_ns is not None and self.last_log_time_ns is not None:
            span = f", {(self.last_log_time_ns - self.first_log_time_ns) / 1e9:.2f} s"
        lost = ""
        for c in self.lost:
            lost += (f"\n  LOST a damaged chunk at byte {c.offset}: {c.messages} messages, log time "
                     f"{c.start_ns / 1e9:.3f}-{c.end_ns / 1e9:.3f} s ({c.cause})")
        return (f"recovered {self.messages} messages on {self.channels} channels{span} and {self.metadata} "
                f"metadata records from {self.source} into {self.target} (reading stopped at: {self.stopped_by})"
                + (f"; PARTIAL: {sum(c.messages for c in self.lost)} messages in {len(self.lost)} damaged "
                   f"chunk(s) lost" if self.lost else "") + lost)


def recover(source: Path, target: Path) -> RecoveryReport:
    """Copy every intact record of ``source`` into a valid MCAP file ``target``.

    Raises:
        RecordingError: If ``source`` cannot be opened or is not an MCAP stream at all, or ``target``
            cannot be written (nothing is left at ``target`` then).
    """
    source, target = Path(source), Path(target)
    if source.resolve() == target.resolve():
        raise RecordingError("recover writes a new file: --out must differ from the input")
    try:
        stream = open(source, "rb")  # noqa: SIM115 - closed below
    except OSError as exc:
        raise RecordingError(f"cannot open {source}: {exc}") from exc
    tmp = target.with_name(f".{target.name}.partial")
    try:
        with stream:
            out_fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o640)
            with os.fdopen(out_fd, "wb") as out:
                report = _copy(stream, out, source, target)
        os.replace(tmp, target)
    except OSError as exc:
        _discard(tmp)
        raise RecordingError(f"cannot write {target}: {exc.strerror or exc}") from exc
    except BaseException:
        _discard(tmp)
        raise
    logger.debug("%s", report.describe())
    return report


def _discard(path: Path) -> None:
    try:
        path.unlink(missing_ok=True)
    except OSError:  # its folder is not there, or not a folder: nothing was written
        pass


def _copy(stream, out, source: Path, target: Path) -> RecoveryReport:  # noqa: ANN001 - binary files
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    messages = metadata = 0
    first = last = None
    stopped_by = "end of file"
    lost: list[LostChunk] = []
    pending: LostChunk | None = None  # a damaged chunk whose message indexes are still being counted
    writer = Writer(out, compression=CompressionType.ZSTD)
    writer.start(profile="", library="pin-monitor recover")

    def take(record: object) -> None:
        nonlocal messages, metadata, first, last
        if isinstance(record, Schema):
            if record.id not in schemas:
                schemas[record.id] = writer.register_schema(record.name, record.encoding, record.data)
        elif isinstance(record, Channel):
            if record.id not in channels:
                channels[record.id] = writer.register_channel(
                    record.topic, record.message_encoding, schemas.get(record.schema_id, 0), dict(record.metadata))
        elif isinstance(record, Message):
            if record.channel_id not in channels:
                return
            writer.add_message(channels[record.channel_id], log_time=record.log_time, data=record.data,
                               publish_time=record.publish_time, sequence=record.sequence)
            messages += 1
            first = record.log_time if first is None else min(first, record.log_time)
            last = record.log_time if last is None else max(last, record.log_time)
        elif isinstance(record, Metadata):
            writer.add_metadata(record.name, dict(record.metadata))
            metadata += 1

    reader = StreamReader(stream, skip_magic=False, emit_chunks=True)
    try:
        offset = stream.tell()
        for record in reader.records:
            if isinstance(record, MessageIndex):
                if pending is not None:
                    pending = LostChunk(pending.offset, pending.messages + len(record.records), pending.start_ns,
                                        pending.end_ns, pending.cause)
                offset = stream.tell()
                continue
            if pending is not None:
                lost.append(pending)
                pending = None
            if isinstance(record, Chunk):
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except Exception as exc:  # noqa: BLE001 - zstd, lz4, CRC or framing: this chunk is lost
                    pending = LostChunk(offset, 0, record.message_start_time, record.message_end_time,
                                        f"{type(exc).__name__}: {exc}"[:200])
                    offset = stream.tell()
                    continue
                for r in inner:
                    take(r)
            else:
                take(record)
            offset = stream.tell()
    except (McapError, EOFError, ValueError, OSError, struct.error) as exc:  # the cut: all before it is kept
        stopped_by = f"{type(exc).__name__}: {exc}"[:200]
        if messages == 0 and not channels and isinstance(exc, McapError) and "magic" in str(exc).lower():
            writer.finish()
            raise RecordingError(f"{source} is not an MCAP file: {exc}") from exc
    if pending is not None:
        lost.append(pending)
    writer.add_metadata("recovery", {"source": str(source), "messages": str(messages), "stopped_by": stopped_by,
                                     "lost_chunks": str(len(lost)),
                                     "lost_messages": str(sum(c.messages for c in lost))})
    writer.finish()
    return RecoveryReport(source, target, messages, len(channels), metadata, first, last, stopped_by, tuple(lost))
