"""The device's state machine: allowed transitions, latching, refusals."""

from __future__ import annotations

import threading

import pytest

from device.supervisor import TRANSITIONS, Supervisor
from protocol.messages import CommandKind, DeviceState, EventKind, ReasonCode

S = DeviceState
R = ReasonCode


def _armed() -> Supervisor:
    sup = Supervisor(max_depth_m=0.12)
    assert sup.handle_command(CommandKind.ARM, target_depth_m=None, issuer="t").accepted
    sup.advance(S.ARMED, "drives enabled")
    return sup


def test_every_state_has_a_row_and_stopped_states_leave_only_by_reset() -> None:
    assert set(TRANSITIONS) == set(DeviceState)
    assert TRANSITIONS[S.ABORTED] <= {S.IDLE, S.FAULT, S.RETRACTING}
    assert TRANSITIONS[S.RETRACTING] <= {S.IDLE, S.FAULT, S.ABORTED}
    assert TRANSITIONS[S.FAULT] == {S.IDLE}
    for state, targets in TRANSITIONS.items():
        if state is not S.FAULT:
            assert S.FAULT in targets, f"{state} must be able to fault"


def test_normal_insertion_sequence() -> None:
    sup = _armed()
    d = sup.handle_command(CommandKind.INSERT, target_depth_m=0.06, issuer="t")
    assert d.accepted and d.state is S.INSERTING
    sup.advance(S.TARGET_REACHED, "depth reached")
    view = sup.view()
    assert (view.state, view.reason, view.target_depth_m) == (S.TARGET_REACHED, "depth reached", 0.06)
    kinds = [e.kind for e in sup.drain_events()]
    assert kinds == [EventKind.STATE_CHANGE] * 4 and sup.drain_events() == []


def test_abort_is_latched_until_reset() -> None:
    sup = _armed()
    sup.handle_command(CommandKind.INSERT, target_depth_m=0.06, issuer="t")
    assert sup.abort("operator").state is S.ABORTED
    for kind, depth in ((CommandKind.ARM, None), (CommandKind.INSERT, 0.05)):
        d = sup.handle_command(kind, target_depth_m=depth, issuer="t")
        assert not d.accepted and d.state is S.ABORTED
    sup.advance(S.ARMED, "loop must not leave ABORTED")
    assert sup.state is S.ABORTED
    assert sup.abort("again").detail == "already ABORTED"
    assert sup.handle_command(CommandKind.RESET, target_depth_m=None, issuer="t").state is S.IDLE
    assert sup.view().target_depth_m is None


def test_refusals_leave_the_state_unchanged() -> None:
    sup = Supervisor(max_depth_m=0.12)
    assert not sup.handle_command(CommandKind.INSERT, target_depth_m=0.05, issuer="t").accepted  # not armed
    sup = _armed()
    for depth in (0.0, -0.01, 0.13):
        d = sup.handle_command(CommandKind.INSERT, target_depth_m=depth, issuer="t")
        assert not d.accepted and "outside" in d.detail and sup.state is S.ARMED
    sup.handle_command(CommandKind.INSERT, target_depth_m=0.05, issuer="t")
    d = sup.handle_command(CommandKind.RESET, target_depth_m=None, issuer="t")
    assert not d.accepted and sup.state is S.INSERTING and "abort first" in d.detail


def test_fault_overrides_abort_and_is_latched() -> None:
    sup = _armed()
    sup.abort("x")
    sup.fault("drive fault", R.DRIVE_FAULT)
    assert sup.state is S.FAULT
    sup.abort("y")
    assert sup.state is S.FAULT


def test_illegal_internal_transition_is_a_bug_not_a_silent_change() -> None:
    sup = Supervisor(max_depth_m=0.1)
    with pytest.raises(RuntimeError, match="not allowed"):
        sup._transition(S.TARGET_REACHED, "bug", R.NONE)  # noqa: SLF001


def test_wait_stop_sent_waits_for_the_loop() -> None:
    sup = _armed()
    assert not sup.wait_stop_sent(0.01)  # not stopped at all
    sup.abort("t")
    assert not sup.wait_stop_sent(0.01)  # stopped, but the loop has not sent the stop yet
    threading.Timer(0.02, sup.stop_sent).start()
    assert sup.wait_stop_sent(1.0)


def test_hold_is_resumable_and_refuses_nothing_it_should_not() -> None:
    sup = _armed()
    sup.handle_command(CommandKind.INSERT, target_depth_m=0.06, issuer="t")
    sup.hold("monitor lost", R.MONITOR_LOST)
    assert sup.state is S.HOLD and sup.code is R.MONITOR_LOST
    assert not sup.handle_command(CommandKind.INSERT, target_depth_m=0.07, issuer="t", monitor_present=False).accepted
    assert sup.handle_command(CommandKind.INSERT, target_depth_m=0.07, issuer="t").state is S.INSERTING
    sup.hold("again", R.MONITOR_LOST)
    assert sup.abort("operator").state is S.ABORTED
    sup.hold("late", R.MONITOR_LOST)  # a latched state is not softened to HOLD
    assert sup.state is S.ABORTED


def test_retract_is_the_safe_action_only_where_configured() -> None:
    sup = Supervisor(max_depth_m=0.12, retract_on=[R.LIMIT_LATERAL])
    sup.handle_command(CommandKind.ARM, target_depth_m=None, issuer="t")
    sup.advance(S.ARMED, "enabled")
    sup.handle_command(CommandKind.INSERT, target_depth_m=0.06, issuer="t")
    sup.fault("tip 6 mm off the line", R.LIMIT_LATERAL)
    assert sup.state is S.RETRACTING
    assert not sup.handle_command(CommandKind.ARM, target_depth_m=None, issuer="t").accepted  # latched
    # reset would power the drives off with the needle moving in tissue: refused until it has settled
    refused = sup.handle_command(CommandKind.RESET, target_depth_m=None, issuer="t")
    assert not refused.accepted and "RETRACTING" in refused.detail and sup.state is S.RETRACTING
    sup.retracted("at the skin")
    assert sup.state is S.FAULT and sup.code is R.RETRACTED
    other = _armed()
    other.fault("drive", R.DRIVE_FAULT)
    assert other.state is S.FAULT  # hold in place: the default


def test_arm_needs_a_monitor_when_required() -> None:
    sup = Supervisor(max_depth_m=0.1)
    d = sup.handle_command(CommandKind.ARM, target_depth_m=None, issuer="t", monitor_present=False)
    assert not d.accepted and "monitoring station" in d.detail and sup.state is S.IDLE


def test_an_insert_target_beyond_half_the_lateral_limit_is_refused() -> None:
    sup = Supervisor(max_depth_m=0.1, max_target_offset_m=0.0025)
    sup.handle_command(CommandKind.ARM, target_depth_m=None, issuer="s1")
    sup.advance(S.ARMED, "test")
    far = sup.handle_command(CommandKind.INSERT, target_depth_m=0.05, issuer="s1", target_lateral_m=(0.002, 0.002))
    assert not far.accepted and "off the planned line" in far.detail and sup.state is S.ARMED
    ok = sup.handle_command(CommandKind.INSERT, target_depth_m=0.05, issuer="s1", target_lateral_m=(0.001, 0.0))
    assert ok.accepted and sup.state is S.INSERTING
    replan = sup.handle_command(CommandKind.INSERT, target_depth_m=0.06, issuer="s1", target_lateral_m=(-0.001, 0.0))
    assert replan.accepted and sup.state is S.INSERTING and sup.view().target_depth_m == 0.06
    assert sup.view().target_lateral_m == (-0.001, 0.0)


def test_the_interlock_refuses_arm_and_the_start_of_a_motion_but_never_a_replan_or_a_stop() -> None:
    not_ready: list[str | None] = ["3 of the last 100 control periods ended late"]
    sup = Supervisor(max_depth_m=0.1)
    sup.set_interlock(lambda: not_ready[0])
    arm = sup.handle_command(CommandKind.ARM, target_depth_m=None, issuer="t")
    assert not arm.accepted and sup.state is S.IDLE
    assert arm.detail == "arm refused: the device is not ready: 3 of the last 100 control periods ended late"
    assert sup.drain_events() == []  # a refusal changes nothing (the node notes the command and its answer)
    not_ready[0] = None
    assert sup.handle_command(CommandKind.ARM, target_depth_m=None, issuer="t").accepted
    sup.advance(S.ARMED, "drives enabled")
    not_ready[0] = "a CAN cycle was incomplete 4 periods ago (1 since the start)"
    start = sup.handle_command(CommandKind.INSERT, target_depth_m=0.05, issuer="t")
    assert not start.accepted and sup.state is S.ARMED and "incomplete 4 periods ago" in start.detail
    not_ready[0] = None
    assert sup.handle_command(CommandKind.INSERT, target_depth_m=0.05, issuer="t").accepted
    not_ready[0] = "no heartbeat from rail"
    replan = sup.handle_command(CommandKind.INSERT, target_depth_m=0.06, issuer="t")
    assert replan.accepted and sup.view().target_depth_m == 0.06  # the watchdogs judge a motion under way
    sup.hold("monitor lost", R.MONITOR_LOST)
    resume = sup.handle_command(CommandKind.INSERT, target_depth_m=0.06, issuer="t")
    assert not resume.accepted and sup.state is S.HOLD  # a resume starts a motion
    assert sup.handle_command(CommandKind.ABORT, target_depth_m=None, issuer="t").state is S.ABORTED
    assert sup.handle_command(CommandKind.RESET, target_depth_m=None, issuer="t").state is S.IDLE


class _Heartbeats:
    """What the watchdogs ask of the CAN master: no emergencies, and the nodes a test makes silent (none
    by default: every heartbeat in time)."""

    emergencies: list[tuple[int, int]] = []

    def __init__(self) -> None:
        self.silent: list[int] = []

    def silent_nodes(self, _timeout_s: float) -> list[int]:
        return list(self.silent)


@pytest.mark.parametrize("limit", [3, 10])
def test_the_can_watchdog_trips_on_exactly_its_count_of_incomplete_cycles_in_a_row(limit: int) -> None:
    """The robot's watchdog (3) and the simulated stack's (10): a complete cycle restarts the count, and
    the FAULT comes with the cycle that makes the streak, not one before."""
    from device.canbus import Measurements
    from device.config import load_config
    from device.watchdogs import LoopCounters, Watchdogs

    sup = _armed()
    sup.handle_command(CommandKind.INSERT, target_depth_m=0.06, issuer="t")
    dogs = Watchdogs(load_config(overrides={"loop.max_missed_cycles": limit}), supervisor=sup,
                     master=_Heartbeats(), counters=LoopCounters())  # type: ignore[arg-type]
    missing = Measurements(complete=False, missing=(0x181,))
    for _ in range(limit - 1):
        dogs.check(missing)
    dogs.check(Measurements(complete=True))
    for _ in range(limit - 1):
        dogs.check(missing)
    assert sup.state is S.INSERTING and dogs.counters.missed_can_cycles == 2 * (limit - 1)
    dogs.check(missing)
    assert sup.state is S.FAULT and sup.code is R.CAN_TIMEOUT
    assert f"CAN: no PDO 0x181 for {limit} periods" in sup.view().reason


def test_the_robots_can_watchdog_is_three_periods() -> None:
    """The robot's configuration keeps the strict default; only the simulated stack widens it."""
    from pathlib import Path

    from device.config import load_config

    robot = Path(__file__).resolve().parents[1] / "device" / "configs" / "robot.toml"
    assert load_config(robot).loop.max_missed_cycles == 3 == load_config().loop.max_missed_cycles


def test_closing_in_idle_changes_nothing_and_refuses_every_command_but_abort() -> None:
    sup = Supervisor(max_depth_m=0.12)
    sup.drain_events()
    assert sup.close("SIGTERM on the device") is False
    assert sup.state is S.IDLE and sup.drain_events() == []  # no ABORTED at the end of a normal session
    refused = sup.handle_command(CommandKind.ARM, target_depth_m=None, issuer="t")
    assert not refused.accepted and refused.state is S.IDLE and "shutting down" in refused.detail
    assert sup.handle_command(CommandKind.ABORT, target_depth_m=None, issuer="t").state is S.ABORTED


@pytest.mark.parametrize("moving", [S.ARMED, S.INSERTING, S.TARGET_REACHED])
def test_closing_while_the_drives_are_on_aborts_with_the_local_signal(moving: DeviceState) -> None:
    sup = _armed()
    if moving is not S.ARMED:
        sup.handle_command(CommandKind.INSERT, target_depth_m=0.06, issuer="t")
    if moving is S.TARGET_REACHED:
        sup.advance(S.TARGET_REACHED, "depth reached")
    assert sup.state is moving
    sup.drain_events()
    assert sup.close("SIGTERM on the device") is True
    assert sup.state is S.ABORTED and sup.code is R.LOCAL_SIGNAL
    (event,) = sup.drain_events()
    assert event.kind is EventKind.STATE_CHANGE and event.code is R.LOCAL_SIGNAL
    assert not sup.handle_command(CommandKind.RESET, target_depth_m=None, issuer="t").accepted


def test_closing_while_retracting_stops_the_retraction_instead_of_leaving_the_drives_moving() -> None:
    """A retraction needs the device's loop: one that exits during it would leave both drives enabled
    at the retraction's speed, for whatever the drives do when their master falls silent. Closing
    latches ABORTED instead (a quick stop, which the exit waits for), naming the cause."""
    sup = Supervisor(max_depth_m=0.12, retract_on=[R.OPERATOR_ABORT])
    sup.handle_command(CommandKind.ARM, target_depth_m=None, issuer="t")
    sup.advance(S.ARMED, "enabled")
    sup.handle_command(CommandKind.INSERT, target_depth_m=0.06, issuer="t")
    sup.abort("abort from the station")
    assert sup.state is S.RETRACTING
    sup.stop_sent()  # the loop commanded the retraction
    sup.drain_events()
    assert sup.close("SIGTERM on the device") is True
    assert sup.state is S.ABORTED and sup.code is R.LOCAL_SIGNAL
    (event,) = sup.drain_events()
    assert event.kind is EventKind.STATE_CHANGE and "RETRACTING -> ABORTED: SIGTERM on the device" in event.detail
    assert not sup.wait_stop_sent(0.01)  # the exit waits for the quick stop to go out
    sup.stop_sent()
    assert sup.wait_stop_sent(0.01)


def test_the_shutdown_announcement_names_the_state_it_ends_in_and_the_drives() -> None:
    idle = Supervisor(max_depth_m=0.12)
    idle.drain_events()
    idle.close("SIGTERM on the device")
    idle.announce_shutdown("SIGTERM on the device")
    (event,) = idle.drain_events()
    assert (event.kind, event.code, event.state) == (EventKind.INFO, R.DEVICE_SHUTDOWN, S.IDLE)
    assert event.detail.startswith("shutting down (SIGTERM on the device) in IDLE: the drives are off")
    armed = _armed()
    armed.close("SIGINT on the device")
    armed.drain_events()
    armed.announce_shutdown("SIGINT on the device")
    (event,) = armed.drain_events()
    assert (event.code, event.state) == (R.DEVICE_SHUTDOWN, S.ABORTED) and "the drives were sent a stop" in event.detail
    assert armed.state is S.ABORTED  # an announcement, not a transition


def test_a_node_silent_while_the_drives_are_off_is_told_once_and_so_is_its_return() -> None:
    """In IDLE a silent node trips nothing (the interlock refuses an arm), but the station hears of it at
    once: one alarm per node that falls silent, one note when nodes beat again; in an enabled state the
    FAULT is the one report, and the alarm does not follow it."""
    from device.canbus import Measurements
    from device.config import load_config
    from device.watchdogs import LoopCounters, Watchdogs
    from protocol import can_frames as cf

    sup, master = Supervisor(max_depth_m=0.12), _Heartbeats()
    dogs = Watchdogs(load_config(), supervisor=sup, master=master, counters=LoopCounters())  # type: ignore[arg-type]
    short = Measurements(complete=False, missing=(0x183,))
    dogs.check(Measurements(complete=True))
    assert sup.drain_events() == []
    master.silent = [cf.FT_NODE]
    for _ in range(20):
        dogs.check(short)
    alarms = sup.drain_events()
    assert [(e.kind, e.code, e.state) for e in alarms] == [(EventKind.ALARM, R.NODE_HEARTBEAT_LOST, S.IDLE)]
    assert alarms[0].detail.startswith("heartbeat lost while the drives are off: F/T sensor (silent for 350 ms)")
    assert sup.state is S.IDLE
    master.silent = [cf.RAIL_NODE, cf.FT_NODE]
    dogs.check(short)
    dogs.check(short)
    (second,) = sup.drain_events()
    assert "off: rail drive (" in second.detail  # only the node that fell silent now
    master.silent = []
    dogs.check(Measurements(complete=True))
    dogs.check(Measurements(complete=True))
    (back,) = sup.drain_events()
    assert back.kind is EventKind.INFO and back.detail == "heartbeat back: rail drive, F/T sensor"
    # armed, a node falls silent: the FAULT says so, and no alarm repeats it once the drives are off
    assert sup.handle_command(CommandKind.ARM, target_depth_m=None, issuer="t").accepted
    sup.drain_events()
    master.silent = [cf.ROTATION_NODE]
    dogs.check(Measurements(complete=True))
    assert sup.state is S.FAULT and sup.code is R.NODE_HEARTBEAT_LOST
    dogs.check(Measurements(complete=True))
    assert [e.kind for e in sup.drain_events()] == [EventKind.STATE_CHANGE]
    master.silent = []
    dogs.check(Measurements(complete=True))
    assert [e.detail for e in sup.drain_events()] == ["heartbeat back: rotation drive"]
