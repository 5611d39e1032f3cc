"""Errors of the monitoring station.

    MonitorError
     ├── RecordingError     the MCAP or .rrd file cannot be written or read
     └── CommandError       a command could not be sent (no device, no session)
"""

from __future__ import annotations


class MonitorError(Exception):
    """Base of every error raised by :mod:`monitor`."""


class RecordingError(MonitorError):
    """A recording that cannot be written or read."""


class CommandError(MonitorError):
    """A command that could not be delivered."""
