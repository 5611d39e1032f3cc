"""The emulated hardware answers on the bus like the CANopen nodes it stands in for."""

from __future__ import annotations

import math
import threading
import time
import uuid
from collections.abc import Iterator

import can
import pytest

from protocol import can_frames as cf
from protocol.cia402 import Controlword, DriveState, Mode, drive_state
from sim.hardware import EmulatedHardware, HardwareConfig
from sim.plant import NeedlePlant, PlantParams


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

    def command(self, node: int, cw: int, velocity_counts_s: int = 0) -> None:
        self.send(cf.rpdo1_id(node), cf.pack_drive_rpdo1(cf.DriveCommand(cw, 0, velocity_counts_s)))

    def close(self) -> None:
        self.stop.set()
        self.thread.join()
        self.sim_bus.shutdown()
        self.bus.shutdown()


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig(HardwareConfig(imaging_rate_hz=0, heartbeat_consumer_s=0.3, plant=PlantParams(initial_bevel_rad=0.0)))
    yield r
    r.close()


def _state(frames: dict[int, bytes], node: int) -> DriveState:
    return drive_state(cf.unpack_drive_tpdo1(frames[cf.tpdo1_id(node)])[0])


def test_nodes_boot_and_send_pdos_only_when_operational(rig: Rig) -> None:
    boot = {rig.bus.recv(1.0).arbitration_id for _ in range(3)}
    assert boot == {cf.heartbeat_id(n) for n in (1, 2, 3)}
    assert rig.sync() == {}  # PRE-OPERATIONAL: no process data
    rig.send(cf.NMT_ID, cf.pack_nmt(cf.NmtCommand.START))
    time.sleep(0.05)
    frames = rig.sync()
    assert set(frames) == {cf.tpdo1_id(n) for n in (1, 2, 3)} | {cf.tpdo2_id(n) for n in (1, 2, 3)}
    assert _state(frames, cf.RAIL_NODE) is DriveState.SWITCH_ON_DISABLED


def _enable(rig: Rig) -> None:
    rig.send(cf.NMT_ID, cf.pack_nmt(cf.NmtCommand.START))
    for node in cf.DRIVE_NODES:
        rig.send(cf.rpdo2_id(node), cf.pack_drive_rpdo2(cf.DriveSetpoint(0, Mode.CYCLIC_SYNC_VELOCITY)))
    for cw in (Controlword.SHUTDOWN, Controlword.SWITCH_ON, Controlword.ENABLE_OPERATION):
        for node in cf.DRIVE_NODES:
            rig.command(node, cw)
        rig.send(cf.heartbeat_id(cf.MASTER_NODE), cf.pack_heartbeat(cf.NmtState.OPERATIONAL))
        time.sleep(0.02)


def test_cia402_sequence_motion_and_quick_stop(rig: Rig) -> None:
    _enable(rig)
    frames = rig.sync()
    assert _state(frames, cf.RAIL_NODE) is DriveState.OPERATION_ENABLED
    v = round(cf.rail_m_to_counts(0.005))
    for _ in range(200):  # 0.4 s at 5 mm/s
        rig.command(cf.RAIL_NODE, Controlword.ENABLE_OPERATION, v)
        rig.send(cf.heartbeat_id(cf.MASTER_NODE), cf.pack_heartbeat(cf.NmtState.OPERATIONAL))
        frames = rig.sync()
    depth = cf.rail_counts_to_m(cf.unpack_drive_tpdo1(frames[cf.tpdo1_id(cf.RAIL_NODE)])[1])
    assert depth == pytest.approx(0.005 * 0.4, rel=0.05)
    velocity = cf.rail_counts_to_m(cf.unpack_drive_tpdo2(frames[cf.tpdo2_id(cf.RAIL_NODE)])[0])
    assert velocity == pytest.approx(0.005, rel=1e-3)
    rig.command(cf.RAIL_NODE, Controlword.QUICK_STOP, v)  # quick stop wins over the velocity
    for _ in range(20):
        frames = rig.sync()
    assert _state(frames, cf.RAIL_NODE) is DriveState.QUICK_STOP_ACTIVE
    assert cf.unpack_drive_tpdo2(frames[cf.tpdo2_id(cf.RAIL_NODE)])[0] == 0


def test_drives_fault_when_the_master_heartbeat_stops(rig: Rig) -> None:
    _enable(rig)
    assert _state(rig.sync(), cf.RAIL_NODE) is DriveState.OPERATION_ENABLED
    t0 = time.monotonic()
    emcy = None
    while time.monotonic() - t0 < 2.0 and emcy is None:
        msg = rig.bus.recv(0.05)
        if msg is not None and msg.arbitration_id in (cf.emcy_id(1), cf.emcy_id(2)):
            emcy = time.monotonic() - t0
    assert emcy is not None and 0.25 < emcy < 0.6
    frames = rig.sync()
    assert _state(frames, cf.RAIL_NODE) is DriveState.FAULT and _state(frames, cf.ROTATION_NODE) is DriveState.FAULT
    rig.command(cf.RAIL_NODE, Controlword.SHUTDOWN)
    rig.command(cf.RAIL_NODE, Controlword.FAULT_RESET)  # rising edge of bit 7
    time.sleep(0.02)
    assert _state(rig.sync(), cf.RAIL_NODE) is DriveState.SWITCH_ON_DISABLED


def _insert(phi_schedule, depth_m: float = 0.06, dt: float = 0.002, seed: int = 0) -> NeedlePlant:  # noqa: ANN001
    plant = NeedlePlant(PlantParams(initial_bevel_rad=0.0), seed=seed)
    while plant.state.depth_m < depth_m:
        target_phi = phi_schedule(plant.state.depth_m)
        omega = 50.0 * math.remainder(target_phi - plant.state.phi_rad, 2 * math.pi)
        plant.step(dt, velocity_cmd_m_s=0.01, omega_cmd_rad_s=omega, rail_enabled=True, rotation_enabled=True)
    return plant


def test_plant_bevel_drift_and_a_180_degree_flip() -> None:
    straight = _insert(lambda z: 0.0)
    k = PlantParams().bevel_curvature_per_m
    assert straight.state.tip_x_m == pytest.approx(k * 0.06**2 / 2, rel=0.05)  # constant curvature
    flipped = _insert(lambda z: 0.0 if z < 0.03 else math.pi)
    # Closed form for a flip at half depth L/2: x(L) = k L^2 / 4 (half the drift), heading back to 0.
    assert flipped.state.tip_x_m == pytest.approx(straight.state.tip_x_m / 2, rel=0.15)
    assert flipped.state.slope_x == pytest.approx(0.0, abs=0.1 * straight.state.slope_x)


def test_plant_is_deterministic_for_a_seed() -> None:
    a = NeedlePlant(PlantParams(), seed=7)
    b = NeedlePlant(PlantParams(), seed=7)
    c = NeedlePlant(PlantParams(), seed=8)
    assert a.state.phi_rad == b.state.phi_rad != c.state.phi_rad
