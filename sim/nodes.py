"""The CiA 402 device-control state machine of an emulated drive.

Shutdown, switch on, enable operation, quick stop, disable voltage, fault and fault reset (rising
edge of bit 7), as tabulated in CiA 402 part 2. The NMT slave and the object dictionary are the
canopen library's (``sim.hardware``). A drive watches its master only as the master configured it
(0x1016, consumer heartbeat time: off as a drive leaves the factory) and reacts to its silence as 0x6007
(abort connection option code) says, in CiA 402, and as 0x1029:1 (error behaviour) says, in NMT
(``sim.hardware``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from protocol import can_frames as cf
from protocol.cia402 import STATUSWORD, AbortConnectionOption, Controlword, DriveState, Mode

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

    def __init__(self, node_id: int, name: str) -> None:
        self.node_id = node_id
        self.name = name
        #: 0x1016:1 as the master set it: whose heartbeat this drive watches (None: no one) and how long
        #: it may be silent; 0x6007: what then
        self.watched_node: int | None = None
        self.master_timeout_s = 0.0
        self.on_master_lost = AbortConnectionOption.FAULT
        #: 0x1029:1: the NMT state this drive enters then (CiA 301's default: PRE-OPERATIONAL)
        self.on_comm_error = cf.ErrorBehaviour.PRE_OPERATIONAL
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

    def watch(self, consumer_heartbeat: int) -> None:
        """0x1016:1 written: node id in bits 16-23, time in ms in bits 0-15 (either 0: no watch)."""
        node, ms = cf.unpack_consumer_heartbeat(consumer_heartbeat)
        self.watched_node, self.master_timeout_s = (node, ms / 1e3) if node and ms else (None, 0.0)
        logger.info("drive %s (node %d): watches %s", self.name, self.node_id,
                    f"node {node}'s heartbeat, {ms} ms" if self.watched_node else "no heartbeat")

    def master_lost(self, why: str) -> None:
        """The watched heartbeat stopped: the reaction 0x6007 names."""
        option = self.on_master_lost
        if option is AbortConnectionOption.FAULT:
            self.fault(HEARTBEAT_ERROR, why)
        elif option is AbortConnectionOption.DISABLE_VOLTAGE:
            self._set(DriveState.SWITCH_ON_DISABLED, f"{why}: disable voltage")
        elif option is AbortConnectionOption.QUICK_STOP and self.state is DriveState.OPERATION_ENABLED:
            self._set(DriveState.QUICK_STOP_ACTIVE, f"{why}: quick stop")

    def fault(self, error_code: int, why: str) -> None:
        if self.state is not DriveState.FAULT:
            self.error_code = error_code
            self._set(DriveState.FAULT, why)

    def _set(self, new: DriveState, why: str) -> None:
        if new is not self.state:
            logger.info("drive %s (node %d): %s -> %s (%s)", self.name, self.node_id, self.state, new, why)
            self.state = new
