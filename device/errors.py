"""Errors of the device.

    DeviceError
     ├── ConfigError        the configuration is invalid; the message names the field
     ├── BusError           the CAN bus could not be opened or written (wraps can.CanError)
     │    ├── NodeMissingError   a node did not answer with its heartbeat during start-up
     │    └── NodeConfigError    a drive refused, or did not confirm, its watch on the master (SDO)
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


class NodeConfigError(BusError):
    """A CANopen node did not take its configuration: an SDO abort, no answer, or a different read-back."""


class ControllerError(DeviceError):
    """The controller could not be built."""
