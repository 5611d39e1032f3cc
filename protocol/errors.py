"""Errors of the wire contract.

    ProtocolError
     ├── DecodeError          a payload that is not a valid message (bad JSON, wrong type, too large)
     ├── UnknownKeyError      a Zenoh key that is not part of the PIN key layout
     ├── CanFrameError        a CAN frame of the wrong length or outside its value range
     ├── SettingsError        a settings file or field that is invalid (protocol.settings)
     └── TransportError       a Zenoh config that cannot be read, or falls short of what is required
"""

from __future__ import annotations


class ProtocolError(Exception):
    """Base of every error raised by :mod:`protocol`."""


class DecodeError(ProtocolError):
    """A payload could not be turned into a message.

    Attributes:
        reason: A short machine-readable reason: ``oversized``, ``json``, ``schema`` or ``empty``.
    """

    def __init__(self, message: str, *, reason: str) -> None:
        super().__init__(message)
        self.reason = reason


class UnknownKeyError(ProtocolError):
    """A Zenoh key expression that does not belong to the PIN layout."""


class CanFrameError(ProtocolError):
    """A CAN frame that does not match the shared layout."""


class TransportError(ProtocolError):
    """A Zenoh session config that cannot be read, or is not what the process requires (e.g. mutual TLS)."""
