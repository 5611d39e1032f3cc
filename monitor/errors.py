"""Errors of the monitoring station.

    MonitorError
     ├── RecordingError     the MCAP or .rrd file cannot be written or read
     └── ConfigError        an option of the station that cannot work (named)
"""

from __future__ import annotations


class MonitorError(Exception):
    """Base of every error raised by :mod:`monitor`."""


class RecordingError(MonitorError):
    """A recording that cannot be written or read."""



class ConfigError(MonitorError):
    """An option of the station that cannot work; the message names it."""
