"""The PIN wire contract shared by ``device``, ``monitor`` and ``sim``.

Zenoh keys (:mod:`protocol.keys`), message models (:mod:`protocol.messages`), the codec
(:mod:`protocol.codec`), the CAN frame layout (:mod:`protocol.can_frames`, :mod:`protocol.cia402`)
and the session settings every process uses (:mod:`protocol.transport`). It imports none of the
other three packages.
"""

from importlib.metadata import PackageNotFoundError, version

from protocol.codec import MAX_PAYLOAD_BYTES, Decoder, decode, encode, json_schema
from protocol.errors import CanFrameError, DecodeError, ProtocolError, TransportError, UnknownKeyError
from protocol.keys import Topic
from protocol.messages import (
    Command,
    CommandAck,
    CommandKind,
    ControllerStatus,
    DeviceState,
    DeviceStatus,
    Event,
    EventKind,
    Heading,
    ImagingTip,
    Message,
    TipPose,
    Wrench,
)

try:
    __version__ = version("pin-mpc")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"

__all__ = [
    "MAX_PAYLOAD_BYTES",
    "CanFrameError",
    "Command",
    "CommandAck",
    "CommandKind",
    "ControllerStatus",
    "DecodeError",
    "Decoder",
    "DeviceState",
    "DeviceStatus",
    "Event",
    "EventKind",
    "Heading",
    "ImagingTip",
    "Message",
    "ProtocolError",
    "TipPose",
    "Topic",
    "TransportError",
    "UnknownKeyError",
    "Wrench",
    "__version__",
    "decode",
    "encode",
    "json_schema",
]
