"""``pin-monitor recover``: salvage every complete record of a session whose writer was killed.

A killed writer leaves no summary, index or footer, and the MCAP reader refuses the file. Its
records are still there up to the last flushed chunk: this streams them until the file ends (or a
record is cut short), and writes every complete schema, channel, message and metadata record into a
new, finished and indexed file.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from monitor.errors import RecordingError

logger = logging.getLogger(__name__)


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

    def describe(self) -> str:
        span = ""
        if self.first_log_time_ns is not None and self.last_log_time_ns is not None:
            span = f", {(self.last_log_time_ns - self.first_log_time_ns) / 1e9:.2f} s"
        return (f"recovered {self.messages} messages on {self.channels} channels{span} and {self.metadata} "
                f"metadata records from {self.source} into {self.target} (reading stopped at: {self.stopped_by})")


def recover(source: Path, target: Path) -> RecoveryReport:
    """Copy every complete record of ``source`` into a valid MCAP file ``target``.

    Raises:
        RecordingError: If ``source`` cannot be opened or is not an MCAP stream at all.
    """
    source, target = Path(source), Path(target)
    if source.resolve() == target.resolve():
        raise RecordingError("recover writes a new file: --out must differ from the input")
    try:
        stream = open(source, "rb")  # noqa: SIM115 - closed below
    except OSError as exc:
        raise RecordingError(f"cannot open {source}: {exc}") from exc
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    messages = metadata = 0
    first = last = None
    stopped_by = "end of file"
    with stream, open(target, "wb") as out:
        writer = Writer(out, compression=CompressionType.ZSTD)
        writer.start(profile="", library="pin-monitor recover")
        try:
            for record in StreamReader(stream, skip_magic=False).records:
                if isinstance(record, Schema):
                    if record.id not in schemas:
                        schemas[record.id] = writer.register_schema(record.name, record.encoding, record.data)
                elif isinstance(record, Channel):
                    if record.id not in channels:
                        channels[record.id] = writer.register_channel(
                            record.topic, record.message_encoding, schemas.get(record.schema_id, 0),
                            dict(record.metadata))
                elif isinstance(record, Message):
                    if record.channel_id not in channels:
                        continue
                    writer.add_message(channels[record.channel_id], log_time=record.log_time, data=record.data,
                                       publish_time=record.publish_time, sequence=record.sequence)
                    messages += 1
                    first = record.log_time if first is None else min(first, record.log_time)
                    last = record.log_time if last is None else max(last, record.log_time)
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, dict(record.metadata))
                    metadata += 1
        except (McapError, EOFError, ValueError, OSError) as exc:  # the cut: everything before it is kept
            stopped_by = f"{type(exc).__name__}: {exc}"[:200]
            if messages == 0 and not channels and isinstance(exc, McapError) and "magic" in str(exc).lower():
                writer.finish()
                raise RecordingError(f"{source} is not an MCAP file: {exc}") from exc
        writer.add_metadata("recovery", {"source": str(source), "messages": str(messages), "stopped_by": stopped_by})
        writer.finish()
    report = RecoveryReport(source, target, messages, len(channels), metadata, first, last, stopped_by)
    logger.debug("%s", report.describe())
    return report
