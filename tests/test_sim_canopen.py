"""The emulated nodes answer on the bus like their EDS says, and the EDS agrees with the protocol."""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Iterator

import can
import canopen
import pytest

from protocol import can_frames as cf
from protocol.cia402 import STATUSWORD, DriveState, Mode
from sim.hardware import EmulatedHardware, HardwareConfig, eds_path
from sim.scenario import load_scenario


@pytest.fixture
def local() -> Iterator[object]:
    buses: list[can.BusABC] = []

    def make(node_id: int, eds: str) -> canopen.LocalNode:
        bus = can.Bus(interface="virtual", channel=f"eds-{uuid.uuid4().hex}")
        buses.append(bus)
        node = canopen.LocalNode(node_id, eds_path(eds))
        canopen.Network(bus).add_node(node)
        node.tpdo.read(from_od=True)
        node.rpdo.read(from_od=True)
        return node

    yield make
    for bus in buses:
        bus.shutdown()


def _decode(pdo_map: canopen.pdo.PdoMap, frame: bytes) -> list[int]:
    pdo_map.data = bytearray(frame)
    return [var.raw for var in pdo_map.map]


def test_drive_pdo_mapping_in_the_eds_is_the_protocol_layout(local) -> None:  # noqa: ANN001
    node = local(cf.RAIL_NODE, "cia402_drive.eds")
    tpdo1, tpdo2 = node.tpdo.map[1], node.tpdo.map[2]
    rpdo1, rpdo2 = node.rpdo.map[1], node.rpdo.map[2]
    assert (tpdo1.cob_id, tpdo2.cob_id) == (cf.tpdo1_id(1), cf.tpdo2_id(1))
    assert (rpdo1.cob_id, rpdo2.cob_id) == (cf.rpdo1_id(1), cf.rpdo2_id(1))
    assert [(v.index, v.length) for v in tpdo1.map] == [(0x6041, 16), (0x6064, 32), (0x6077, 16)]
    assert [(v.index, v.length) for v in rpdo1.map] == [(0x6040, 16), (0x6071, 16), (0x60FF, 32)]
    assert _decode(tpdo1, cf.pack_drive_tpdo1(0x0237, -123456, -321)) == [0x0237, -123456, -321]
    assert _decode(tpdo2, cf.pack_drive_tpdo2(98765, Mode.CYCLIC_SYNC_VELOCITY, 17))[:3] == [98765, 9, 17]
    frame = cf.pack_drive_rpdo1(cf.DriveCommand(0x000F, -250, 1_000_000))
    assert _decode(rpdo1, frame) == [0x000F, -250, 1_000_000]
    assert _decode(rpdo2, cf.pack_drive_rpdo2(cf.DriveSetpoint(-42, Mode.CYCLIC_SYNC_TORQUE)))[:2] == [-42, 10]
    assert sum(v.length for v in tpdo2.map) == sum(v.length for v in rpdo2.map) == 64


def test_ft_pdo_mapping_in_the_eds_is_the_protocol_layout(local) -> None:  # noqa: ANN001
    node = local(cf.FT_NODE, "ft_sensor.eds")
    t1, t2 = node.tpdo.map[1], node.tpdo.map[2]
    assert (t1.cob_id, t2.cob_id) == (cf.tpdo1_id(cf.FT_NODE), cf.tpdo2_id(cf.FT_NODE))
    raw = _decode(t1, cf.pack_ft_tpdo((0.012, -1.5, 3.0), cf.FT_FORCE_N_PER_COUNT, 0, 9))
    assert raw == [12, -1500, 3000, 0, 9]
    assert [v.index for v in t2.map][:3] == [0x2101] * 3
    assert node.object_dictionary[0x2120].default * 1e-6 == cf.FT_FORCE_N_PER_COUNT  # resolution stated in the EDS
    assert node.object_dictionary[0x2121].default * 1e-9 == pytest.approx(cf.FT_TORQUE_NM_PER_COUNT)


class Bench:
    """The emulated hardware on a virtual bus and a canopen master (RemoteNodes) reading it by SDO."""

    def __init__(self) -> None:
        channel = f"sdo-{uuid.uuid4().hex}"
        self.sim_bus = can.Bus(interface="virtual", channel=channel)
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.hw = EmulatedHardware(self.sim_bus, HardwareConfig(scenario=load_scenario(None, {"imaging.rate_hz": 0})))
        self.stop = threading.Event()
        self.heartbeats: list[tuple[float, int, int]] = []
        self.net = canopen.Network(self.bus)
        self.nodes = {n: canopen.RemoteNode(n, eds_path(e)) for n, e in
                      ((1, "cia402_drive.eds"), (2, "cia402_drive.eds"), (3, "ft_sensor.eds"))}
        for node in self.nodes.values():
            self.net.add_node(node)
        self.threads = [threading.Thread(target=self.hw.run, args=(self.stop,), daemon=True),
                        threading.Thread(target=self._client, daemon=True)]
        for t in self.threads:
            t.start()

    def _client(self) -> None:
        while not self.stop.is_set():
            msg = self.bus.recv(0.02)
            if msg is None:
                continue
            if 0x700 < msg.arbitration_id < 0x780:
                self.heartbeats.append((time.monotonic(), msg.arbitration_id - 0x700, msg.data[0]))
            self.net.notify(msg.arbitration_id, msg.data, msg.timestamp)

    def close(self) -> None:
        self.stop.set()
        for t in self.threads:
            t.join()
        self.sim_bus.shutdown()
        self.bus.shutdown()


@pytest.fixture
def bench() -> Iterator[Bench]:
    b = Bench()
    yield b
    b.close()


def test_identity_and_drive_objects_read_by_sdo(bench: Bench) -> None:
    rail, rot, ft = bench.nodes[1], bench.nodes[2], bench.nodes[3]
    assert rail.sdo[0x1000].raw == 0x00420192  # CiA 402 servo drive
    assert rail.sdo[0x1008].raw == "PIN emulated CiA 402 drive"
    assert ft.sdo[0x1000].raw & 0xFFFF == 404
    modes = rail.sdo[0x6502].raw
    assert modes & (1 << (Mode.CYCLIC_SYNC_VELOCITY - 1)) and modes & (1 << (Mode.CYCLIC_SYNC_TORQUE - 1))
    assert rail.sdo[0x6076].raw == 20_000 and rot.sdo[0x6076].raw == 50  # rated force mN, rated torque mN m
    assert [rail.sdo[0x1A00][i].raw for i in (1, 2, 3)] == [0x60410010, 0x60640020, 0x60770010]
    assert rail.sdo[0x6041].raw == STATUSWORD[DriveState.SWITCH_ON_DISABLED]  # live value, not the EDS default


def test_sdo_writes_act_on_the_drive(bench: Bench) -> None:
    rail = bench.nodes[1]
    bench.net.nmt.send_command(0x01)  # NMT start all
    rail.sdo[0x6060].raw = Mode.CYCLIC_SYNC_TORQUE
    assert rail.sdo[0x6061].raw == Mode.CYCLIC_SYNC_TORQUE
    for cw in (0x06, 0x07, 0x0F):
        rail.sdo[0x6040].raw = cw
    assert rail.sdo[0x6041].raw == STATUSWORD[DriveState.OPERATION_ENABLED]
    assert bench.hw.rail.enabled is False  # enabled in CST: the CSV velocity path is not used
    rail.sdo[0x6040].raw = 0x02
    assert rail.sdo[0x6041].raw == STATUSWORD[DriveState.QUICK_STOP_ACTIVE]


def test_boot_up_nmt_and_the_heartbeat_period_of_0x1017(bench: Bench) -> None:
    time.sleep(0.35)
    states = {node: state for _t, node, state in bench.heartbeats}
    assert states == {1: 0x7F, 2: 0x7F, 3: 0x7F}  # PRE-OPERATIONAL after boot-up
    bench.net.nmt.send_command(0x01)
    time.sleep(0.25)
    assert {node: state for _t, node, state in bench.heartbeats[-3:]} == {1: 5, 2: 5, 3: 5}
    bench.nodes[3].sdo[0x1017].raw = 20  # 20 ms
    time.sleep(0.1)
    t0 = time.monotonic()
    time.sleep(0.5)
    ft_beats = [t for t, node, _s in bench.heartbeats if node == 3 and t >= t0]
    assert 18 <= len(ft_beats) <= 30
