"""The Zenoh key layout of PIN.

Every key of one robot lives under ``pin/<robot_id>/``, so a monitor can watch one robot with
``pin/r1/**`` or every robot with ``pin/*/**``::

    pin/<robot_id>/tip_pose      TipPose        device -> all   every control period
    pin/<robot_id>/wrench        Wrench         device -> all   every control period
    pin/<robot_id>/heading       Heading        device -> all   every control period
    pin/<robot_id>/state         DeviceStatus   device -> all   every control period
    pin/<robot_id>/controller    ControllerStatus device -> all every control period
    pin/<robot_id>/events        Event          device -> all   on every state change and command
    pin/<robot_id>/imaging       ImagingTip     imager -> device  at the imaging rate
    pin/<robot_id>/sim_truth     SimTruth       sim -> monitor    the plant's truth (sim only; the device
                                                never subscribes to it)
    pin/<robot_id>/cmd/<station> Command        queryable on the device; reply is CommandAck. The last
                                                chunk names the issuing station: the router lets each
                                                station use only its own (the issuer, authenticated)
    pin/<robot_id>/info          DeviceInfo     queryable on the device: its configuration and versions
    pin/<robot_id>/sim/inject    SimFault       queryable on the emulated hardware (tests and benches only)
    pin/<robot_id>/alive/device  liveliness token of the device
    pin/<robot_id>/alive/monitor/<station>  liveliness token of each station (or recorder) watching

A device HOLDs when the token of the station that armed it goes, whatever other tokens remain.
"""

from __future__ import annotations

import re
from enum import StrEnum

from protocol.errors import UnknownKeyError

ROOT = "pin"
_ROBOT_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


class Topic(StrEnum):
    """The data keys below ``pin/<robot_id>/``."""

    TIP_POSE = "tip_pose"
    WRENCH = "wrench"
    HEADING = "heading"
    STATE = "state"
    CONTROLLER = "controller"
    EVENTS = "events"
    IMAGING = "imaging"
    SIM_TRUTH = "sim_truth"


#: The topics the device publishes every control period.
PERIODIC_TOPICS: tuple[Topic, ...] = (
    Topic.TIP_POSE,
    Topic.WRENCH,
    Topic.HEADING,
    Topic.STATE,
    Topic.CONTROLLER,
)

COMMAND = "cmd"
INFO = "info"
ALIVE = "alive"


def check_robot_id(robot_id: str) -> str:
    """Return ``robot_id`` if it is a valid key chunk, else raise ``ValueError``.

    A robot id is 1-64 characters of letters, digits, ``_`` or ``-``; ``*`` is allowed only where a
    function says so (subscriptions).
    """
    if not _ROBOT_ID.match(robot_id):
        raise ValueError(f"robot id {robot_id!r} must be 1-64 characters of [A-Za-z0-9_-]")
    return robot_id


def _robot_chunk(robot_id: str, *, wildcard: bool) -> str:
    if wildcard and robot_id == "*":
        return "*"
    return check_robot_id(robot_id)


def topic_key(robot_id: str, topic: Topic) -> str:
    """Key of one data topic of one robot, e.g. ``pin/r1/tip_pose``."""
    return f"{ROOT}/{check_robot_id(robot_id)}/{topic.value}"


def command_key(robot_id: str, station_id: str) -> str:
    """Key on which ``station_id`` sends commands to the device of ``robot_id``."""
    return f"{ROOT}/{check_robot_id(robot_id)}/{COMMAND}/{check_robot_id(station_id)}"


def command_selector(robot_id: str) -> str:
    """Selector of the device's command queryable: every station's command key of ``robot_id``."""
    return f"{ROOT}/{check_robot_id(robot_id)}/{COMMAND}/*"


def parse_command_key(key: str) -> tuple[str, str]:
    """Split ``pin/<robot_id>/cmd/<station>`` into robot id and station id.

    Raises:
        UnknownKeyError: If ``key`` is not a command key of the PIN layout.
    """
    parts = key.split("/")
    if len(parts) != 4 or parts[0] != ROOT or parts[2] != COMMAND or not all(
            _ROBOT_ID.match(p) for p in (parts[1], parts[3])):
        raise UnknownKeyError(f"not a PIN command key: {key!r}")
    return parts[1], parts[3]


def parse_monitor_alive_key(key: str) -> tuple[str, str]:
    """Split ``pin/<robot_id|*>/alive/monitor/<station>`` into the watched robot (or ``*``) and station id.

    Raises:
        UnknownKeyError: If ``key`` is not a monitor liveliness key.
    """
    parts = key.split("/")
    if (len(parts) != 5 or parts[0] != ROOT or parts[2:4] != [ALIVE, "monitor"]
            or not (parts[1] == "*" or _ROBOT_ID.match(parts[1])) or not _ROBOT_ID.match(parts[4])):
        raise UnknownKeyError(f"not a PIN monitor liveliness key: {key!r}")
    return parts[1], parts[4]


def info_key(robot_id: str) -> str:
    """Key of the device's info queryable (configuration, software version)."""
    return f"{ROOT}/{check_robot_id(robot_id)}/{INFO}"


def sim_inject_key(robot_id: str) -> str:
    """Key of the emulated hardware's fault-injection queryable (never on a robot)."""
    return f"{ROOT}/{check_robot_id(robot_id)}/sim/inject"


def device_alive_key(robot_id: str) -> str:
    """Liveliness token key of the device of ``robot_id``."""
    return f"{ROOT}/{check_robot_id(robot_id)}/{ALIVE}/device"


def monitor_alive_key(robot_id: str, monitor_id: str) -> str:
    """Liveliness token key of one monitor watching ``robot_id`` (``*`` for all robots)."""
    return f"{ROOT}/{_robot_chunk(robot_id, wildcard=True)}/{ALIVE}/monitor/{check_robot_id(monitor_id)}"


def monitors_alive_selector() -> str:
    """Liveliness selector of every monitor; the robot chunk of each key says which robot it watches
    (``*`` for all), so a device keeps those for its own id or ``*``."""
    return f"{ROOT}/*/{ALIVE}/monitor/*"


def devices_alive_selector(robot_id: str = "*") -> str:
    """Liveliness selector matching the device of one robot or of every robot (``*``)."""
    return f"{ROOT}/{_robot_chunk(robot_id, wildcard=True)}/{ALIVE}/device"


def data_selector(robot_id: str = "*") -> str:
    """Selector of every data topic of one robot or of all robots (``*``); commands excluded."""
    return f"{ROOT}/{_robot_chunk(robot_id, wildcard=True)}/*"


def topic_selector(robot_id: str, topic: Topic) -> str:
    """Selector of one data topic of one robot or of all robots (``*``), e.g. ``pin/*/events``."""
    return f"{ROOT}/{_robot_chunk(robot_id, wildcard=True)}/{topic.value}"


def parse_topic_key(key: str) -> tuple[str, Topic]:
    """Split ``pin/<robot_id>/<topic>`` into its robot id and topic.

    Raises:
        UnknownKeyError: If ``key`` is not a data key of the PIN layout.
    """
    parts = key.split("/")
    if len(parts) != 3 or parts[0] != ROOT or not _ROBOT_ID.match(parts[1]):
        raise UnknownKeyError(f"not a PIN data key: {key!r}")
    try:
        return parts[1], Topic(parts[2])
    except ValueError:
        raise UnknownKeyError(f"unknown topic in key {key!r}") from None
