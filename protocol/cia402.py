"""CiA 402 (CANopen drive profile) definitions shared by the device and the emulated drives.

Only the definitions live here (controlword commands, statusword decoding, modes); the state machine
that obeys them is the drive's (``sim`` emulates one, a real robot has EPOS-class drives).
"""

from __future__ import annotations

from enum import IntEnum, StrEnum


class Controlword(IntEnum):
    """Controlword (0x6040) values of the CiA 402 device-control commands."""

    DISABLE_VOLTAGE = 0x0000
    QUICK_STOP = 0x0002
    SHUTDOWN = 0x0006
    SWITCH_ON = 0x0007  # also "disable operation" from OPERATION ENABLED
    ENABLE_OPERATION = 0x000F
    FAULT_RESET = 0x0080  # acts on the rising edge of bit 7


class Mode(IntEnum):
    """Modes of operation (0x6060)."""

    NONE = 0
    PROFILE_POSITION = 1
    CYCLIC_SYNC_POSITION = 8
    CYCLIC_SYNC_VELOCITY = 9
    CYCLIC_SYNC_TORQUE = 10


#: Object index of the abort connection option code (the reaction to a lost master's heartbeat)
ABORT_CONNECTION_OPTION_INDEX = 0x6007
#: Object index of the quick stop deceleration (UNSIGNED32): the ramp of every stop a drive makes by
#: itself (a quick stop, its fault reaction, its master lost), in the drive's position counts per s^2
#: (protocol.can_frames: RAIL_COUNTS_PER_M, ROTATION_COUNTS_PER_RAD)
QUICK_STOP_DECELERATION_INDEX = 0x6085
#: Object index of the fault reaction option code (INTEGER16): how a drive stops when it faults
FAULT_REACTION_OPTION_INDEX = 0x605E


class FaultReactionOption(IntEnum):
    """0x605E: the ramp of a drive's fault reaction (CiA 402). The device writes QUICK_STOP_RAMP, so
    that a fault stops the needle on the ramp it wrote in 0x6085; the emulated drive has that one only."""

    DISABLE_DRIVE = 0  # the motor coasts
    SLOW_DOWN_RAMP = 1  # 0x6084
    QUICK_STOP_RAMP = 2  # 0x6085
    CURRENT_LIMIT = 3
    VOLTAGE_LIMIT = 4


class AbortConnectionOption(IntEnum):
    """0x6007: what a drive does when its master's heartbeat stops (in a state that powers motion; the
    factory's value is FAULT). Manufacturer codes (below 0) the emulated drive has none of."""

    NO_ACTION = 0
    FAULT = 1
    DISABLE_VOLTAGE = 2
    QUICK_STOP = 3


class DriveState(StrEnum):
    NOT_READY_TO_SWITCH_ON = "NOT READY TO SWITCH ON"
    SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
    READY_TO_SWITCH_ON = "READY TO SWITCH ON"
    SWITCHED_ON = "SWITCHED ON"
    OPERATION_ENABLED = "OPERATION ENABLED"
    QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
    FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"
    FAULT = "FAULT"


#: (mask, value, state), tried in order, as tabulated in CiA 402 part 2.
_STATUS_PATTERNS: tuple[tuple[int, int, DriveState], ...] = (
    (0x4F, 0x00, DriveState.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, DriveState.SWITCH_ON_DISABLED),
    (0x6F, 0x21, DriveState.READY_TO_SWITCH_ON),
    (0x6F, 0x23, DriveState.SWITCHED_ON),
    (0x6F, 0x27, DriveState.OPERATION_ENABLED),
    (0x6F, 0x07, DriveState.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, DriveState.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, DriveState.FAULT),
)

#: The statusword (0x6041) each state reports (bit 4 "voltage enabled" set where it applies).
STATUSWORD: dict[DriveState, int] = {
    DriveState.NOT_READY_TO_SWITCH_ON: 0x0000,
    DriveState.SWITCH_ON_DISABLED: 0x0040,
    DriveState.READY_TO_SWITCH_ON: 0x0021,
    DriveState.SWITCHED_ON: 0x0033,
    DriveState.OPERATION_ENABLED: 0x0037,
    DriveState.QUICK_STOP_ACTIVE: 0x0017,
    DriveState.FAULT_REACTION_ACTIVE: 0x001F,
    DriveState.FAULT: 0x0008,
}

STATUS_TARGET_REACHED = 0x0400  # bit 10
STATUS_WARNING = 0x0080  # bit 7


def drive_state(statusword: int) -> DriveState:
    """Decode the CiA 402 state from a statusword."""
    for mask, value, state in _STATUS_PATTERNS:
        if statusword & mask == value:
            return state
    return DriveState.NOT_READY_TO_SWITCH_ON
