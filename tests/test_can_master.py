"""The device's CANopen master at start-up, against the emulated nodes on a python-can virtual bus:
each drive is given its own watch on the master, by SDO, and read back, before any SYNC or RPDO."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from device.canbus import CanMaster
from device.config import CanConfig
from device.errors import NodeConfigError
from protocol import can_frames as cf
from protocol.cia402 import AbortConnectionOption
from sim.hardware import HardwareConfig
from sim.scenario import load_scenario
from tests.canrig import Rig
from tests.conftest import wait_for


def _master(rig: Rig, **can: object) -> CanMaster:
    return CanMaster(CanConfig(interface="virtual", node_start_timeout_s=2.0, **can), period_s=0.01, bus=rig.bus)


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig(HardwareConfig(scenario=load_scenario(None, {"imaging.rate_hz": 0})))
    yield r
    r.close()


@pytest.mark.parametrize(("on_lost", "option"), [("fault", AbortConnectionOption.FAULT),
                                                 ("quick_stop", AbortConnectionOption.QUICK_STOP)])
def test_start_up_gives_each_drive_its_watch_on_the_master_before_the_first_sync(
        rig: Rig, on_lost: str, option: AbortConnectionOption) -> None:
    master = _master(rig, drive_master_timeout_s=0.4, drive_on_master_lost=on_lost)
    master.start_nodes()
    for drive in (rig.hw.rail, rig.hw.rotation):
        assert (drive.watched_node, drive.master_timeout_s, drive.on_master_lost) == (cf.MASTER_NODE, 0.4, option)
    assert all(rig.hw.nmt_state(n) is cf.NmtState.OPERATIONAL for n in (1, 2, 3))


def test_a_drive_without_a_consumer_heartbeat_object_stops_the_start_naming_it(rig: Rig) -> None:
    del rig.hw.od[cf.ROTATION_NODE].object_dictionary[0x1016]  # a drive that cannot watch its master
    master = _master(rig)
    with pytest.raises(NodeConfigError, match=r"rotation drive \(node 2\) object 0x1016:1: the drive refused it: "
                                              r"abort 0x06020000 \(object does not exist"):
        master.start_nodes()
    wait_for(lambda: all(rig.hw.nmt_state(n) is cf.NmtState.PRE_OPERATIONAL for n in (1, 2, 3)), 2.0,
             "every node sent back to PRE-OPERATIONAL")


def test_a_drive_that_does_not_answer_its_sdo_stops_the_start(rig: Rig) -> None:
    rig.hw.network.unsubscribe(cf.sdo_request_id(cf.RAIL_NODE))  # heartbeats go on; SDO requests go unheard
    master = _master(rig, sdo_timeout_s=0.2)
    with pytest.raises(NodeConfigError, match=r"rail drive \(node 1\) object 0x1016:1: no SDO answer within 200 ms"):
        master.start_nodes()


def test_a_watch_shorter_than_two_of_the_masters_heartbeats_is_a_config_error() -> None:
    with pytest.raises(ValueError, match=r"can.drive_master_timeout_s \(0.15 s\) must be at least twice"):
        CanConfig(drive_master_timeout_s=0.15, heartbeat_period_s=0.1)
