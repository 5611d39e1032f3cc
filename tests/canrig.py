"""The emulated hardware serving its end of a python-can virtual bus in a thread, and a master's end
of it: for the tests of the nodes (test_sim_hardware) and of the device's master against them
(test_can_master)."""

from __future__ import annotations

import threading
import time
import uuid

import can

from protocol import can_frames as cf
from protocol.cia402 import ABORT_CONNECTION_OPTION_INDEX, AbortConnectionOption
from sim.hardware import EmulatedHardware, HardwareConfig


class Rig:
    def __init__(self, config: HardwareConfig) -> None:
        channel = f"t-{uuid.uuid4().hex}"
        self.sim_bus = can.Bus(interface="virtual", channel=channel)
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.hw = EmulatedHardware(self.sim_bus, config)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.hw.run, args=(self.stop,), daemon=True)
        self.thread.start()
        self.counter = 0

    def send(self, can_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def sync(self) -> dict[int, bytes]:
        """One SYNC; returns the TPDOs by COB-ID."""
        self.counter = cf.next_sync_counter(self.counter)
        self.send(cf.SYNC_ID, cf.pack_sync(self.counter))
        got: dict[int, bytes] = {}
        deadline = time.monotonic() + 1.0
        while len(got) < 6 and time.monotonic() < deadline:
            msg = self.bus.recv(0.1)
            if msg is not None and (cf.TPDO1_BASE < msg.arbitration_id < cf.TPDO1_BASE + 0x80
                                    or cf.TPDO2_BASE < msg.arbitration_id < cf.TPDO2_BASE + 0x80):
                got[msg.arbitration_id] = bytes(msg.data)
        return got

    def next_frame(self, can_id: int, what: str) -> bytes:
        """The data of the next frame with ``can_id`` within 1 s (the others are read past)."""
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            msg = self.bus.recv(0.05)
            if msg is not None and msg.arbitration_id == can_id:
                return bytes(msg.data)
        raise TimeoutError(f"no {what} within 1 s")

    def sdo(self, node: int, request: bytes) -> cf.SdoResponse:
        """One expedited SDO request, as a master sends it, and the node's answer."""
        self.send(cf.sdo_request_id(node), request)
        return cf.unpack_sdo_response(self.next_frame(cf.sdo_response_id(node), f"SDO answer from node {node}"))

    def heartbeat_state(self, node: int) -> cf.NmtState:
        """The NMT state in ``node``'s next heartbeat."""
        return cf.unpack_heartbeat(self.next_frame(cf.heartbeat_id(node), f"heartbeat from node {node}"))

    def watch_master(self, timeout_ms: int, option: AbortConnectionOption) -> None:
        """Configure both drives' watch on the master (0x1016:1, 0x6007), as the device does at start."""
        for node in cf.DRIVE_NODES:
            watch = cf.pack_consumer_heartbeat(cf.MASTER_NODE, timeout_ms)
            assert self.sdo(node, cf.pack_sdo_download(cf.CONSUMER_HEARTBEAT_INDEX, 1, watch, 4)).abort is None
            assert self.sdo(node, cf.pack_sdo_download(ABORT_CONNECTION_OPTION_INDEX, 0, option, 2)).abort is None

    def command(self, node: int, cw: int, velocity_counts_s: int = 0) -> None:
        self.send(cf.rpdo1_id(node), cf.pack_drive_rpdo1(cf.DriveCommand(cw, 0, velocity_counts_s)))

    def close(self) -> None:
        self.stop.set()
        self.thread.join()
        self.sim_bus.shutdown()
        self.bus.shutdown()
