"""Errors of the hardware emulator.

    SimError
     ├── ScenarioError      a scenario or sim option that is out of range
     ├── HubError           the CAN hub could not start (port in use, bad address)
     └── DemoError          a step of ``pin-sim demo`` failed (the message says which, and where its log is)
"""

from __future__ import annotations


class SimError(Exception):
    """Base of every error raised by :mod:`sim`."""


class ScenarioError(SimError):
    """A scenario field or sim option that is invalid; the message names the field."""


class HubError(SimError):
    """The socketcand CAN hub could not be started."""


class DemoError(SimError):
    """A step of the demo failed; the message says which and where its log is."""
