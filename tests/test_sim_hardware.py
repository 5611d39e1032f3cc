"""The emulated hardware answers on the bus like the CANopen nodes it stands in for."""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest

from protocol import can_frames as cf
from protocol.cia402 import AbortConnectionOption, Controlword, DriveState, Mode, drive_state
from sim.hardware import HardwareConfig
from sim.scenario import load_scenario
from tests.canrig import Rig


@pytest.fixture
def rig() -> Iterator[Rig]:
    scenario = load_scenario(None, {"imaging.rate_hz": 0, "tip.bevel_angle_deg": 0.0})
    r = Rig(HardwareConfig(scenario=scenario))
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
    # the drive's PI velocity loop lags a little behind the growing pre-puncture load
    assert velocity == pytest.approx(0.005, rel=0.08)
    rig.command(cf.RAIL_NODE, Controlword.QUICK_STOP, v)  # quick stop wins over the velocity
    for _ in range(20):
        frames = rig.sync()
    assert _state(frames, cf.RAIL_NODE) is DriveState.QUICK_STOP_ACTIVE
    stopped_at = cf.unpack_drive_tpdo1(frames[cf.tpdo1_id(cf.RAIL_NODE)])[1]
    for _ in range(50):
        frames = rig.sync()
    held = cf.unpack_drive_tpdo1(frames[cf.tpdo1_id(cf.RAIL_NODE)])[1]
    assert abs(cf.rail_counts_to_m(held - stopped_at)) < 2e-5  # stopped and held within 20 um
    assert abs(cf.rail_counts_to_m(cf.unpack_drive_tpdo2(frames[cf.tpdo2_id(cf.RAIL_NODE)])[0])) < 2e-4


def _first_emcy_after_silence(rig: Rig, within_s: float) -> float | None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < within_s:
        msg = rig.bus.recv(0.05)
        if msg is not None and msg.arbitration_id in (cf.emcy_id(1), cf.emcy_id(2)):
            return time.monotonic() - t0
    return None


def _statusword_state(rig: Rig, node: int) -> DriveState:
    """The drive's CiA 402 state read by SDO (served in PRE-OPERATIONAL too, where no TPDO is sent)."""
    return drive_state(rig.sdo(node, cf.pack_sdo_upload(0x6041, 0)).value)


@pytest.mark.parametrize(("option", "reached"), [(AbortConnectionOption.FAULT, DriveState.FAULT),
                                                 (AbortConnectionOption.DISABLE_VOLTAGE, DriveState.SWITCH_ON_DISABLED),
                                                 (AbortConnectionOption.QUICK_STOP, DriveState.QUICK_STOP_ACTIVE)])
def test_drives_configured_to_watch_the_master_react_to_its_silence_as_0x6007_says(
        rig: Rig, option: AbortConnectionOption, reached: DriveState) -> None:
    rig.watch_master(300, option)
    assert rig.sdo(cf.RAIL_NODE, cf.pack_sdo_upload(0x1016, 1)).value == (cf.MASTER_NODE << 16) | 300
    assert rig.sdo(cf.ROTATION_NODE, cf.pack_sdo_upload(0x6007, 0)).value == option
    _enable(rig)
    assert _state(rig.sync(), cf.RAIL_NODE) is DriveState.OPERATION_ENABLED
    emcy = _first_emcy_after_silence(rig, 2.0)  # the master's heartbeat stops with _enable's last
    assert emcy is not None and 0.25 < emcy < 0.6
    assert _statusword_state(rig, cf.RAIL_NODE) is reached and _statusword_state(rig, cf.ROTATION_NODE) is reached
    # and, as 0x1029:1 says as the drive leaves the factory, PRE-OPERATIONAL: no TPDO answers a SYNC and
    # no RPDO is taken (a fault reset changes nothing) until a master starts the drives again
    assert rig.heartbeat_state(cf.RAIL_NODE) is cf.NmtState.PRE_OPERATIONAL
    assert rig.heartbeat_state(cf.FT_NODE) is cf.NmtState.OPERATIONAL  # it watches no master
    assert set(rig.sync()) == {cf.tpdo1_id(cf.FT_NODE), cf.tpdo2_id(cf.FT_NODE)}
    rig.command(cf.RAIL_NODE, Controlword.SHUTDOWN)
    rig.command(cf.RAIL_NODE, Controlword.FAULT_RESET)
    time.sleep(0.02)
    assert _statusword_state(rig, cf.RAIL_NODE) is reached
    rig.send(cf.NMT_ID, cf.pack_nmt(cf.NmtCommand.START, cf.RAIL_NODE))
    time.sleep(0.02)
    assert _state(rig.sync(), cf.RAIL_NODE) is reached
    if reached is DriveState.FAULT:
        rig.command(cf.RAIL_NODE, Controlword.SHUTDOWN)
        rig.command(cf.RAIL_NODE, Controlword.FAULT_RESET)  # rising edge of bit 7
        time.sleep(0.02)
        assert _state(rig.sync(), cf.RAIL_NODE) is DriveState.SWITCH_ON_DISABLED


@pytest.mark.parametrize(("behaviour", "nmt"), [(cf.ErrorBehaviour.NO_CHANGE, cf.NmtState.OPERATIONAL),
                                                (cf.ErrorBehaviour.STOPPED, cf.NmtState.STOPPED)])
def test_a_drives_error_behaviour_names_its_nmt_state_after_its_master_is_lost(
        rig: Rig, behaviour: cf.ErrorBehaviour, nmt: cf.NmtState) -> None:
    rig.watch_master(300, AbortConnectionOption.QUICK_STOP)
    for node in cf.DRIVE_NODES:
        assert rig.sdo(node, cf.pack_sdo_download(cf.ERROR_BEHAVIOUR_INDEX, 1, behaviour, 1)).abort is None
    assert rig.sdo(cf.RAIL_NODE, cf.pack_sdo_upload(cf.ERROR_BEHAVIOUR_INDEX, 1)).value == behaviour
    _enable(rig)
    assert _first_emcy_after_silence(rig, 2.0) is not None
    assert rig.heartbeat_state(cf.RAIL_NODE) is nmt and rig.heartbeat_state(cf.ROTATION_NODE) is nmt
    frames = rig.sync()
    if nmt is cf.NmtState.OPERATIONAL:
        assert _state(frames, cf.RAIL_NODE) is DriveState.QUICK_STOP_ACTIVE
    else:
        assert cf.tpdo1_id(cf.RAIL_NODE) not in frames
        with pytest.raises(TimeoutError, match="no SDO answer from node 1"):  # STOPPED: NMT and heartbeat only
            rig.sdo(cf.RAIL_NODE, cf.pack_sdo_upload(0x6041, 0))


def test_an_error_behaviour_the_drive_does_not_know_is_refused_and_changes_nothing(rig: Rig) -> None:
    assert rig.sdo(cf.RAIL_NODE, cf.pack_sdo_download(cf.ERROR_BEHAVIOUR_INDEX, 1, 3, 1)).abort == 0x06090030
    assert rig.sdo(cf.RAIL_NODE, cf.pack_sdo_upload(cf.ERROR_BEHAVIOUR_INDEX, 1)).value == \
        cf.ErrorBehaviour.PRE_OPERATIONAL
    assert rig.hw.rail.on_comm_error is cf.ErrorBehaviour.PRE_OPERATIONAL


def test_a_reset_restores_the_factory_configuration_of_its_area(rig: Rig) -> None:
    """CiA 301: a communication reset restores 0x1000-0x1FFF (the watch, the error behaviour), a node
    reset the application area too (the abort connection option, the quick stop ramp)."""
    from sim.hardware import FACTORY_RAIL_QUICK_STOP_M_S2

    rail = cf.RAIL_NODE
    rig.watch_master(300, AbortConnectionOption.QUICK_STOP)
    ramp = round(cf.rail_m_to_counts(0.5))
    assert rig.sdo(rail, cf.pack_sdo_download(0x6085, 0, ramp, 4)).abort is None
    assert rig.sdo(rail, cf.pack_sdo_download(cf.ERROR_BEHAVIOUR_INDEX, 1, cf.ErrorBehaviour.STOPPED, 1)).abort is None
    rig.send(cf.NMT_ID, cf.pack_nmt(cf.NmtCommand.RESET_COMMUNICATION, rail))
    time.sleep(0.05)
    assert rig.sdo(rail, cf.pack_sdo_upload(0x1016, 1)).value == 0 and rig.hw.rail.watched_node is None
    assert rig.sdo(rail, cf.pack_sdo_upload(cf.ERROR_BEHAVIOUR_INDEX, 1)).value == cf.ErrorBehaviour.PRE_OPERATIONAL
    assert rig.hw.rail.on_comm_error is cf.ErrorBehaviour.PRE_OPERATIONAL
    assert rig.sdo(rail, cf.pack_sdo_upload(0x6007, 0)).value == AbortConnectionOption.QUICK_STOP  # kept
    assert rig.sdo(rail, cf.pack_sdo_upload(0x6085, 0)).value == ramp
    assert rig.hw.rail_servo.quick_stop_decel == pytest.approx(0.5, rel=1e-6)
    assert rig.hw.rotation.watched_node == cf.MASTER_NODE  # the other drive was not reset
    rig.send(cf.NMT_ID, cf.pack_nmt(cf.NmtCommand.RESET_NODE, rail))
    time.sleep(0.05)
    assert rig.sdo(rail, cf.pack_sdo_upload(0x6007, 0)).value == AbortConnectionOption.FAULT
    assert rig.hw.rail.on_master_lost is AbortConnectionOption.FAULT
    factory_ramp = round(cf.rail_m_to_counts(FACTORY_RAIL_QUICK_STOP_M_S2))
    assert rig.sdo(rail, cf.pack_sdo_upload(0x6085, 0)).value == factory_ramp
    assert rig.hw.rail_servo.quick_stop_decel == FACTORY_RAIL_QUICK_STOP_M_S2


def test_drives_as_they_leave_the_factory_watch_no_master(rig: Rig) -> None:
    # what the device's start-up must change (device.canbus.CanMaster.configure_drives): an unconfigured
    # drive goes on at its last target while its master is dead
    assert rig.sdo(cf.RAIL_NODE, cf.pack_sdo_upload(0x1016, 1)).value == 0
    _enable(rig)
    assert _first_emcy_after_silence(rig, 1.0) is None
    assert _state(rig.sync(), cf.RAIL_NODE) is DriveState.OPERATION_ENABLED


def test_an_abort_connection_option_the_drive_does_not_know_is_refused_and_changes_nothing(rig: Rig) -> None:
    refused = rig.sdo(cf.RAIL_NODE, cf.pack_sdo_download(0x6007, 0, 7, 2))
    assert refused.abort == 0x06090030
    assert rig.sdo(cf.RAIL_NODE, cf.pack_sdo_upload(0x6007, 0)).value == AbortConnectionOption.FAULT
    assert rig.sdo(cf.RAIL_NODE, cf.pack_sdo_download(0x1016, 1, 1, 2)).abort == 0x06070010  # 2 bytes of 4


def _quick_stop_travel_m(rig: Rig) -> tuple[float, float]:
    """The rail's speed when a quick stop comes at 5 mm/s (its velocity loop lags a little), and its
    travel from there to its standstill."""
    _enable(rig)
    v = round(cf.rail_m_to_counts(0.005))
    for _ in range(100):  # 0.2 s to reach the speed
        rig.command(cf.RAIL_NODE, Controlword.ENABLE_OPERATION, v)
        frames = rig.sync()
    at_stop = cf.unpack_drive_tpdo1(frames[cf.tpdo1_id(cf.RAIL_NODE)])[1]
    speed = cf.rail_counts_to_m(cf.unpack_drive_tpdo2(frames[cf.tpdo2_id(cf.RAIL_NODE)])[0])
    rig.command(cf.RAIL_NODE, Controlword.QUICK_STOP, v)
    for _ in range(300):  # 0.6 s
        frames = rig.sync()
    assert abs(cf.rail_counts_to_m(cf.unpack_drive_tpdo2(frames[cf.tpdo2_id(cf.RAIL_NODE)])[0])) < 2e-4
    return speed, cf.rail_counts_to_m(cf.unpack_drive_tpdo1(frames[cf.tpdo1_id(cf.RAIL_NODE)])[1] - at_stop)


#: after a stop the tissue's load pushes the needle back a little (measured 41 um here) before the
#: drive's position hold takes it
RECOIL_M = 6e-5


@pytest.mark.parametrize("decel_m_s2", [None, 0.02])
def test_a_quick_stop_ramps_down_at_the_deceleration_0x6085_holds(rig: Rig, decel_m_s2: float | None) -> None:
    """The factory's ramp (5 m/s^2) stops the rail within micrometres (and the recoil); one the master
    wrote (0.02 m/s^2) takes v^2 / 2a: 0.5 mm from 4.8 mm/s here, the factory's ramp 2 um."""
    if decel_m_s2 is not None:
        counts = round(cf.rail_m_to_counts(decel_m_s2))
        assert rig.sdo(cf.RAIL_NODE, cf.pack_sdo_download(0x6085, 0, counts, 4)).abort is None
        assert rig.sdo(cf.RAIL_NODE, cf.pack_sdo_upload(0x6085, 0)).value == counts
    speed, travel = _quick_stop_travel_m(rig)
    assert speed == pytest.approx(0.005, rel=0.1)
    ramp = speed ** 2 / (2 * (decel_m_s2 or 5.0))
    assert 0.85 * ramp - RECOIL_M < travel < 1.15 * ramp  # the velocity loop follows the ramp within 15 %


def test_a_drive_refuses_a_quick_stop_ramp_of_zero_and_keeps_its_own(rig: Rig) -> None:
    factory = rig.sdo(cf.ROTATION_NODE, cf.pack_sdo_upload(0x6085, 0)).value
    assert factory == round(cf.rotation_rad_to_counts(1000.0))
    assert rig.sdo(cf.ROTATION_NODE, cf.pack_sdo_download(0x6085, 0, 0, 4)).abort == 0x06090032
    assert rig.sdo(cf.ROTATION_NODE, cf.pack_sdo_upload(0x6085, 0)).value == factory


def test_the_emulated_drives_fault_reaction_is_the_quick_stop_ramp_and_it_refuses_another(rig: Rig) -> None:
    """0x605E: the emulated drive models one fault reaction (the quick stop ramp, as the device writes);
    a coasting one (0) or an unknown code is refused, not silently emulated as a ramp."""
    assert rig.sdo(cf.RAIL_NODE, cf.pack_sdo_upload(0x605E, 0)).value == 2
    for code in (0, 1, 7):
        assert rig.sdo(cf.RAIL_NODE, cf.pack_sdo_download(0x605E, 0, code, 2)).abort == 0x06090030
    assert rig.sdo(cf.RAIL_NODE, cf.pack_sdo_download(0x605E, 0, 2, 2)).abort is None
    assert rig.sdo(cf.RAIL_NODE, cf.pack_sdo_upload(0x605E, 0)).value == 2
