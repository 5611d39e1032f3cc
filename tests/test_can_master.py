"""The device's CANopen master at start-up, against the emulated nodes on a python-can virtual bus:
each drive is given its own watch on the master, by SDO, and read back, before any SYNC or RPDO."""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest

from device.canbus import CanMaster
from device.config import CanConfig
from device.errors import NodeConfigError
from protocol import can_frames as cf
from protocol.cia402 import AbortConnectionOption, DriveState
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
    master = _master(rig, drive_master_timeout_s=0.4, drive_on_master_lost=on_lost, drive_quick_stop_rail_m_s2=2.0,
                     drive_quick_stop_rotation_rad_s2=500.0)
    master.start_nodes()
    for drive in (rig.hw.rail, rig.hw.rotation):
        assert (drive.watched_node, drive.master_timeout_s, drive.on_master_lost) == (cf.MASTER_NODE, 0.4, option)
        assert drive.on_comm_error is cf.ErrorBehaviour.PRE_OPERATIONAL
    # and the ramp of the drives' own stops, not the factory's (5 m/s^2, 1000 rad/s^2)
    assert rig.hw.rail_servo.quick_stop_decel == pytest.approx(2.0, rel=1e-6)
    assert rig.hw.rotation_servo.quick_stop_decel == pytest.approx(500.0, rel=1e-6)
    assert all(rig.hw.nmt_state(n) is cf.NmtState.OPERATIONAL for n in (1, 2, 3))
    from sim.hardware import EMULATED_SERIALS

    assert {n: i.serial for n, i in master.identities.items()} == EMULATED_SERIALS
    assert master.identities[cf.RAIL_NODE].product_code == 0x402  # a CiA 402 drive (its EDS's)


def test_a_drive_without_a_consumer_heartbeat_object_stops_the_start_naming_it(rig: Rig) -> None:
    del rig.hw.od[cf.ROTATION_NODE].object_dictionary[0x1016]  # a drive that cannot watch its master
    master = _master(rig)
    with pytest.raises(NodeConfigError, match=r"rotation drive \(node 2\) object 0x1016:1: the drive refused it: "
                                              r"abort 0x06020000 \(object does not exist"):
        master.start_nodes()
    wait_for(lambda: all(rig.hw.nmt_state(n) is cf.NmtState.PRE_OPERATIONAL for n in (1, 2, 3)), 2.0,
             "every node sent back to PRE-OPERATIONAL")


@pytest.mark.parametrize(("index", "name"), [(0x605E, "0x605e:0"), (0x6085, "0x6085:0"), (0x1029, "0x1029:1")])
def test_a_drive_that_cannot_set_how_it_stops_stops_the_start(rig: Rig, index: int, name: str) -> None:
    """The fault reaction (0x605E, the quick stop ramp), the ramp itself (0x6085) and the NMT state after a
    lost master (0x1029:1) are written, not assumed."""
    del rig.hw.od[cf.RAIL_NODE].object_dictionary[index]
    with pytest.raises(NodeConfigError, match=rf"rail drive \(node 1\) object {name}: the drive refused it"):
        _master(rig).start_nodes()


def _enable_then_fall_silent(master: CanMaster) -> None:
    """Enable both drives through the master's commands (its heartbeat with them), then stop commanding:
    the master's heartbeat stops, as a device's does when its process hangs."""
    from device.canbus import DriveOutput
    from protocol.cia402 import Controlword, Mode

    for cw in (Controlword.SHUTDOWN, Controlword.SWITCH_ON, Controlword.ENABLE_OPERATION, Controlword.ENABLE_OPERATION):
        master.command(rail=DriveOutput(cw, 0.0), rotation=DriveOutput(cw, 0.0), mode=Mode.CYCLIC_SYNC_VELOCITY)
        master.cycle()
    assert master.cycle().rail.state is DriveState.OPERATION_ENABLED


def test_the_master_starts_again_the_drives_their_lost_master_sent_to_pre_operational(rig: Rig) -> None:
    """A drive that lost this master's heartbeat faults (0x6007) and leaves OPERATIONAL (0x1029:1); back,
    with the drives off, the master starts it again (CanMaster.restart_fallen, every IDLE period), once
    per retry interval, and its PDOs and its fault reset work again."""
    master = _master(rig, drive_master_timeout_s=0.3, heartbeat_period_s=0.1)
    master.start_nodes()
    _enable_then_fall_silent(master)
    wait_for(lambda: master.cycle() is not None and all(
        master.nmt_states[n] is cf.NmtState.PRE_OPERATIONAL for n in cf.DRIVE_NODES), 3.0,
        "both drives PRE-OPERATIONAL after their master's silence")
    assert not master.cycle().complete  # only the F/T sensor answers
    assert master.restart_fallen() == [cf.RAIL_NODE, cf.ROTATION_NODE]
    assert master.restart_fallen() == []  # their heartbeats have not told yet: not sent again at once
    meas = None
    for _ in range(5):
        meas = master.cycle()
    assert meas is not None and meas.complete and meas.rail.state is DriveState.FAULT
    wait_for(lambda: master.cycle() is not None and master.nmt_states[cf.RAIL_NODE] is cf.NmtState.OPERATIONAL,
             2.0, "the rail's heartbeat OPERATIONAL again")
    assert master.rebooted == set()


def _reboot_rail(rig: Rig, master: CanMaster) -> None:
    """A power cycle of the rail drive, as the master sees it: a boot-up message, then PRE-OPERATIONAL."""
    rig.send(cf.NMT_ID, cf.pack_nmt(cf.NmtCommand.RESET_NODE, cf.RAIL_NODE))
    wait_for(lambda: master.cycle() is not None and master.nmt_states[cf.RAIL_NODE] is cf.NmtState.PRE_OPERATIONAL,
             2.0, "the rail's heartbeat PRE-OPERATIONAL after its boot")
    assert master.rebooted == {cf.RAIL_NODE}
    assert rig.hw.rail.watched_node is None  # the factory's configuration: a start now would run without it


def test_a_drive_that_rebooted_is_configured_again_before_it_is_started(rig: Rig) -> None:
    master = _master(rig, drive_master_timeout_s=0.4, drive_quick_stop_rail_m_s2=2.0)
    master.start_nodes()
    _reboot_rail(rig, master)
    assert master.restart_fallen() == [cf.RAIL_NODE]
    drive = rig.hw.rail
    assert (drive.watched_node, drive.master_timeout_s, drive.on_comm_error) == (
        cf.MASTER_NODE, 0.4, cf.ErrorBehaviour.PRE_OPERATIONAL)
    assert rig.hw.rail_servo.quick_stop_decel == pytest.approx(2.0, rel=1e-6)
    wait_for(lambda: master.cycle().complete, 2.0, "every TPDO again")
    assert master.rebooted == set()


def test_a_drive_that_comes_back_as_another_device_is_left_pre_operational(rig: Rig) -> None:
    """A swapped drive (another serial number at the same node id) is not configured and started: it
    may have other gains, limits or counts per unit than the one the device started with."""
    master = _master(rig)
    master.start_nodes()
    _reboot_rail(rig, master)
    rig.hw.od[cf.RAIL_NODE].sdo[cf.IDENTITY_INDEX][4].raw = 2_612_999  # the drive that came back
    assert master.restart_fallen() == []
    assert rig.hw.rail.watched_node is None and rig.hw.nmt_state(cf.RAIL_NODE) is cf.NmtState.PRE_OPERATIONAL
    rig.hw.od[cf.RAIL_NODE].sdo[cf.IDENTITY_INDEX][4].raw = master.identities[cf.RAIL_NODE].serial  # put back
    time.sleep(0.55)
    assert master.restart_fallen() == [cf.RAIL_NODE]


def test_a_rebooted_drive_that_refuses_its_configuration_is_left_pre_operational(
        rig: Rig, caplog: pytest.LogCaptureFixture) -> None:
    master = _master(rig)
    master.start_nodes()
    del rig.hw.od[cf.RAIL_NODE].object_dictionary[0x1029]  # the drive that came back cannot take it
    _reboot_rail(rig, master)
    assert master.restart_fallen() == []
    time.sleep(0.55)  # past the retry interval: tried again, refused again
    assert master.restart_fallen() == []
    assert rig.hw.nmt_state(cf.RAIL_NODE) is cf.NmtState.PRE_OPERATIONAL
    assert not master.cycle().complete and master.rebooted == {cf.RAIL_NODE}
    told = [r.getMessage() for r in caplog.records if "rebooted and is not started" in r.getMessage()]
    assert len(told) == 1 and "object 0x1029:1: the drive refused it" in told[0], told


def test_a_drive_that_does_not_answer_its_sdo_stops_the_start(rig: Rig) -> None:
    rig.hw.network.unsubscribe(cf.sdo_request_id(cf.RAIL_NODE))  # heartbeats go on; SDO requests go unheard
    master = _master(rig, sdo_timeout_s=0.2)
    with pytest.raises(NodeConfigError, match=r"rail drive \(node 1\) object 0x1018:1: no SDO answer within 200 ms"):
        master.start_nodes()


def test_a_watch_shorter_than_two_of_the_masters_heartbeats_is_a_config_error() -> None:
    with pytest.raises(ValueError, match=r"can.drive_master_timeout_s \(0.15 s\) must be at least twice"):
        CanConfig(drive_master_timeout_s=0.15, heartbeat_period_s=0.1)


def test_a_period_the_robots_bus_cannot_carry_is_refused_at_start() -> None:
    """At 1 Mbit/s a SYNC's answer takes up to 1.01 ms, the busiest period 1.675 ms (bench.bus_load):
    500 Hz fits the PDO window (1.2 ms), 1 kHz does not; a slower bus refuses 500 Hz; the emulated bus
    has no bit time and is not checked; a real bus must say its bit rate."""
    from pathlib import Path

    from device.config import load_config
    from device.errors import ConfigError

    robot = Path(__file__).resolve().parents[1] / "device" / "configs" / "robot.toml"
    assert load_config(robot).loop.period_s == 0.002
    with pytest.raises(ConfigError, match=r"loop.period_s 1 ms at can.bitrate 1000000 bit/s: the SYNC's answer takes "
                                          r"up to 1.010 ms .* beyond the PDO window of 0.600 ms"):
        load_config(robot, {"loop.period_s": 0.001})
    with pytest.raises(ConfigError, match=r"one period's frames take up to 1.675 ms on the bus .* beyond the period"):
        load_config(robot, {"loop.period_s": 0.0015, "can.pdo_deadline_fraction": 0.9})
    with pytest.raises(ConfigError, match=r"loop.period_s 2 ms at can.bitrate 500000 bit/s"):
        load_config(robot, {"can.bitrate": 500_000})
    assert load_config(robot, {"can.bitrate": 500_000, "loop.period_s": 0.004}).loop.period_s == 0.004
    with pytest.raises(ConfigError, match=r"can.bitrate is required with can.interface socketcan"):
        load_config(robot, {"can.bitrate": None})
    assert load_config(None, {"loop.period_s": 0.001}).can.bitrate is None  # the sim's socketcand


def test_every_period_on_the_bus_is_within_the_contracts_frame_budget() -> None:
    """What the bus-time check (device.config, bench.bus_load) counts is what a running device and its
    nodes put on the bus: no frame of a kind, size or number the contract's period leaves out (a new
    PDO must be counted there), and the SYNC's answer complete in the periods of an insertion."""
    from bench.lockstep import LockstepRig
    from protocol.messages import CommandKind

    rig = LockstepRig(load_scenario("paper"), "pid", 0.02, seed=1)
    frames: list[tuple[int, int]] = []
    send, recv = rig.bus.send, rig.bus.recv

    def sent(msg, timeout=None):  # noqa: ANN001, ANN202 - python-can's signature
        frames.append((msg.arbitration_id, msg.dlc))
        send(msg, timeout)

    def received(timeout=None):  # noqa: ANN001, ANN202
        msg = recv(timeout)
        if msg is not None:
            frames.append((msg.arbitration_id, msg.dlc))
        return msg

    rig.bus.send, rig.bus.recv = sent, received  # type: ignore[method-assign]
    try:
        rig.arm()
        rig.sup.handle_command(CommandKind.INSERT, target_depth_m=0.02, issuer="test")
        for _ in range(1500):  # 3 s at 500 Hz: the insertion under way
            rig.loop.tick()
    finally:
        rig.close()
    periods: list[dict[cf.FrameGroup, int]] = []
    for can_id, dlc in frames:
        group = cf.frame_group(can_id)
        assert group is not None, f"frame 0x{can_id:03x} in a period: not in the contract's bus budget"
        assert dlc <= group.data_bytes, f"frame 0x{can_id:03x}: {dlc} B, the budget counts {group.what} smaller"
        if can_id == cf.SYNC_ID:
            periods.append({})
        if periods:
            periods[-1][group] = periods[-1].get(group, 0) + 1
    assert len(periods) > 1500
    for counts in periods:
        for group, n in counts.items():
            assert n <= group.count, f"{n} x {group.what} in one period, the budget counts {group.count}"
    answer = [g for g in cf.SYNC_ANSWER if g.cob_ids != (cf.SYNC_ID,)]
    full = sum(all(c.get(g) == g.count for g in answer) for c in periods)
    assert full > 0.99 * len(periods)
