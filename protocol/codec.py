"""The one codec of PIN: message model <-> bytes (UTF-8 JSON), and JSON Schemas for MCAP.

Receivers use :class:`Decoder`, which counts what it rejects per key and reason, so a malformed
message is counted and dropped, never a crash of the subscriber.
"""

from __future__ import annotations

import functools
import json
import threading
from collections import Counter
from typing import TypeVar

from pydantic import ValidationError

from protocol.errors import DecodeError
from protocol.messages import Message

#: The largest payload any PIN message may have. Larger payloads are rejected before parsing.
MAX_PAYLOAD_BYTES = 64 * 1024

M = TypeVar("M", bound=Message)


def encode(msg: Message) -> bytes:
    """Serialise a message to UTF-8 JSON bytes."""
    return msg.model_dump_json().encode()


def decode(cls: type[M], data: bytes | bytearray | memoryview) -> M:
    """Parse and validate ``data`` as a ``cls``.

    Raises:
        DecodeError: If the payload is empty, larger than :data:`MAX_PAYLOAD_BYTES`, not JSON, or does
            not match the schema of ``cls``. ``reason`` tells which.
    """
    size = len(data)
    if size == 0:
        raise DecodeError(f"{cls.SCHEMA}: empty payload", reason="empty")
    if size > MAX_PAYLOAD_BYTES:
        raise DecodeError(f"{cls.SCHEMA}: payload of {size} B exceeds {MAX_PAYLOAD_BYTES} B", reason="oversized")
    try:  # the validator itself: model_validate_json's wrapper is a tenth of the call on small messages
        return cls.__pydantic_validator__.validate_json(bytes(data))  # bytes of bytes: the same object
    except ValidationError as exc:
        json_error = any(err.get("type") == "json_invalid" for err in exc.errors())
        reason = "json" if json_error else "schema"
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ())) or "<root>"
        raise DecodeError(f"{cls.SCHEMA}: {where}: {first.get('msg')}", reason=reason) from exc


@functools.cache
def json_schema(cls: type[Message]) -> bytes:
    """The JSON Schema (draft 2020-12) of a message, as stored in the MCAP schema record (made once per
    class: pydantic takes milliseconds to make one, and a station registers one per channel)."""
    schema = cls.model_json_schema()
    schema["$id"] = cls.SCHEMA
    return json.dumps(schema, sort_keys=True).encode()


class Decoder:
    """Decodes payloads and counts rejects per key and reason; thread-safe.

    Example::

        decoder = Decoder()
        msg = decoder.decode(key, TipPose, payload)   # None if rejected (and counted)
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._rejects: Counter[tuple[str, str]] = Counter()
        self._last_error: str = ""

    def decode(self, key: str, cls: type[M], data: bytes | bytearray | memoryview) -> M | None:
        try:
            return decode(cls, data)
        except DecodeError as exc:
            with self._lock:
                self._rejects[(key, exc.reason)] += 1
                self._last_error = f"{key}: {exc}"
            return None

    def count_reject(self, key: str, reason: str, detail: str) -> None:
        """Count a payload rejected before decoding (e.g. an unknown key)."""
        with self._lock:
            self._rejects[(key, reason)] += 1
            self._last_error = f"{key}: {detail}"

    @property
    def rejected(self) -> int:
        with self._lock:
            return sum(self._rejects.values())

    def rejects(self) -> dict[tuple[str, str], int]:
        """A snapshot of the reject counts by (key, reason)."""
        with self._lock:
            return dict(self._rejects)

    @property
    def last_error(self) -> str:
        with self._lock:
            return self._last_error
