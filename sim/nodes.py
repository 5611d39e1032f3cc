"""The CiA 402 device-control state machine of an emulated drive.

Shutdown, switch on, enable operation, quick stop, disable voltage, fault and fault reset (rising
edge of bit 7), as tabulated in CiA 402 part 2. The NMT slave and the object dictionary are the
canopen library's (``sim.hardware``); a drive whose master falls silent faults and stops there.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from protocol.cia402 import STATUSWORD, Controlword, DriveState, Mode

logger = logging.getLogger(__name__)

HEARTBEAT_ERROR = 0x8130  # CiA 301 EMCY: life guard or heartbeat error


@dataclass
class DriveInputs:
    """What a drive's RPDOs last set."""

    controlword: int = 0
    target_velocity_counts_s: int = 0
    target_torque_permille: int = 0
    target_position_counts: int = 0
    mode: int = int(Mode.NONE)


class Cia402Drive:
    """The CiA 402 device-control state machine of one emulated drive."""

    def __init__(self, node_id: int, name: str, *, heartbeat_consumer_s: float) -> None:
        self.node_id = node_id
        self.name = name
        self.heartbeat_consumer_s = heartbeat_consumer_s
        self.state = DriveState.SWITCH_ON_DISABLED
        self.inputs = DriveInputs()
        self.error_code = 0
        self._last_cw = 0

    @property
    def statusword(self) -> int:
        return STATUSWORD[self.state]

    @property
    def enabled(self) -> bool:
        """True when the drive follows its target (OPERATION ENABLED in a cyclic mode)."""
        return self.state is DriveState.OPERATION_ENABLED and self.inputs.mode == Mode.CYCLIC_SYNC_VELOCITY

    def apply_controlword(self, cw: int) -> None:
        rising_reset = bool(cw & Controlword.FAULT_RESET) and not (self._last_cw & Controlword.FAULT_RESET)
        self._last_cw = cw
        st = self.state
        if st is DriveState.FAULT:
            if rising_reset:
                self._set(DriveState.SWITCH_ON_DISABLED, "fault reset")
                self.error_code = 0
            return
        if cw & 0x82 == 0x00:  # disable voltage
            self._set(DriveState.SWITCH_ON_DISABLED, "disable voltage")
        elif cw & 0x86 == 0x02:  # quick stop
            if st is DriveState.OPERATION_ENABLED:
                self._set(DriveState.QUICK_STOP_ACTIVE, "quick stop")
            elif st in (DriveState.READY_TO_SWITCH_ON, DriveState.SWITCHED_ON):
                self._set(DriveState.SWITCH_ON_DISABLED, "quick stop")
        elif cw & 0x87 == 0x06:  # shutdown
            if st in (DriveState.SWITCH_ON_DISABLED, DriveState.SWITCHED_ON, DriveState.OPERATION_ENABLED):
                self._set(DriveState.READY_TO_SWITCH_ON, "shutdown")
        elif cw & 0x8F == 0x07:  # switch on / disable operation
            if st in (DriveState.READY_TO_SWITCH_ON, DriveState.OPERATION_ENABLED):
                self._set(DriveState.SWITCHED_ON, "switch on")
        elif cw & 0x8F == 0x0F:  # enable operation
            if st in (DriveState.SWITCHED_ON, DriveState.READY_TO_SWITCH_ON):
                self._set(DriveState.OPERATION_ENABLED, "enable operation")
            elif st is DriveState.QUICK_STOP_ACTIVE:
                self._set(DriveState.OPERATION_ENABLED, "quick stop released")

    def fault(self, error_code: int, why: str) -> None:
        if self.state is not DriveState.FAULT:
            self.error_code = error_code
            self._set(DriveState.FAULT, why)

    def _set(self, new: DriveState, why: str) -> None:
        if new is not self.state:
            logger.info("drive %s (node %d): %s -> %s (%s)", self.name, self.node_id, self.state, new, why)
            self.state = new
