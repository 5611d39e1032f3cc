"""Errors of the device.

    DeviceError
     ├── ConfigError        the configuration is invalid; the message names the field
     ├── BusError           the CAN bus could not be opened or written (wraps can.CanError)
     │    └── NodeMissingError   a node did not answer with its heartbeat during start-up
     └── ControllerError    the controller cannot be built (e.g. its solver does not compile)
"""

from __future__ import annotations


class DeviceError(Exception):
    """Base of every error raised by :mod:`device`."""


class ConfigError(DeviceError):
    """Invalid device configuration."""


class BusError(DeviceError):
    """The CAN bus failed."""


class NodeMissingError(BusError):
    """A CANopen node was not heard from in time."""



class ControllerError(DeviceError):
    """The controller could not be built."""
