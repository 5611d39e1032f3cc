"""Abort during insertion, against the three real processes: acknowledged, ABORTED within 50 ms of
the command, the drives sent a quick stop on the CAN bus, and no motion until reset."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest
import zenoh

from monitor.operator import Operator
from protocol import can_frames as cf
from protocol import keys
from protocol.cia402 import Controlword
from protocol.codec import decode
from protocol.messages import CommandKind, DeviceState, DeviceStatus, EventKind
from tests.conftest import READY_WAIT_S, STATION_ID, Procs, Stack, accepted, start_stack, wait_for

#: a device's FAULT on a missed deadline while the host stole from a test is no verdict (tests/conftest.py, no_verdict)
pytestmark = pytest.mark.host_deadlines


class Sniffer:
    """Listens to the sim's CAN bus like a bus analyser: every RPDO1 the device sends the drives."""

    def __init__(self, port: int) -> None:
        self.bus = can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="pin0", tcp_tune=True)
        self.frames: list[tuple[float, int, cf.DriveCommand]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        rpdo1 = {cf.rpdo1_id(n): n for n in cf.DRIVE_NODES}
        while not self._stop.is_set():
            msg = self.bus.recv(0.05)
            if msg is not None and msg.arbitration_id in rpdo1:
                self.frames.append((time.monotonic(), rpdo1[msg.arbitration_id],
                                    cf.unpack_drive_rpdo1(bytes(msg.data))))

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.bus.shutdown()


class StateWatch:
    def __init__(self, stack: Stack) -> None:
        self.samples: list[tuple[float, DeviceStatus]] = []
        key = keys.topic_key("r1", keys.Topic.STATE)
        self._sub = stack.session.declare_subscriber(
            key, lambda s: self.samples.append((time.monotonic(), decode(DeviceStatus, s.payload.to_bytes()))))

    @property
    def last(self) -> DeviceStatus:
        return self.samples[-1][1]

    def first_after(self, t: float, state: DeviceState) -> float | None:
        return next((ts for ts, m in list(self.samples) if ts >= t and m.state is state), None)

    def close(self) -> None:
        self._sub.undeclare()


@pytest.fixture
def operator(stack: Stack) -> Iterator[Operator]:
    op = Operator(stack.session, issuer=STATION_ID)
    assert op.wait_for_device("r1", timeout_s=10)
    yield op
    op.close()


def test_abort_during_insertion_is_acknowledged_latched_and_stops_the_drives(stack: Stack, operator: Operator) -> None:
    sniffer = Sniffer(stack.can_port)
    watch = StateWatch(stack)
    try:
        assert accepted(operator.send_ready("r1", CommandKind.ARM, wait_ready_s=READY_WAIT_S))
        wait_for(lambda: bool(watch.samples) and watch.last.state is DeviceState.ARMED, 5, "ARMED")
        assert accepted(operator.send_ready("r1", CommandKind.INSERT, target_depth_m=0.09, wait_ready_s=READY_WAIT_S))
        wait_for(lambda: watch.last.depth_m > 0.01, 10, "insertion under way")

        t_cmd = time.monotonic()
        result = operator.send("r1", CommandKind.ABORT)
        assert result.ack is not None and result.via == "query"
        assert result.ack.accepted and result.ack.state is DeviceState.ABORTED and result.ack.drives_stopped
        wait_for(lambda: watch.first_after(t_cmd, DeviceState.ABORTED) is not None, 1, "ABORTED on the state key")
        t_aborted = watch.first_after(t_cmd, DeviceState.ABORTED)
        assert t_aborted is not None and t_aborted - t_cmd < 0.050

        # On the bus: both drives got a quick stop with zero velocity, within 50 ms of the command (the
        # sniffer's own thread may still be reading them when ABORTED shows on the state key: wait for them).
        def first_stops() -> dict[int, float | None]:
            return {node: next((t for t, n, c in list(sniffer.frames) if n == node and t >= t_cmd
                                and c.controlword == Controlword.QUICK_STOP and c.target_velocity_counts_s == 0),
                               None) for node in cf.DRIVE_NODES}
        wait_for(lambda: None not in first_stops().values(), 1, "both drives' quick stop on the bus")
        stops = first_stops()
        assert all(t is not None and t - t_cmd < 0.050 for t in stops.values()), stops

        # Latched: commands to move are refused, nothing on the bus enables the drives, nothing moves.
        depth_at_abort = watch.last.depth_m
        time.sleep(0.1)  # the quick-stop ramp (5 m/s^2 from 10 mm/s: 10 um) and the servo settling
        depth_at_stop = watch.last.depth_m
        assert depth_at_stop - depth_at_abort < 2e-4
        refused = operator.send("r1", CommandKind.INSERT, target_depth_m=0.1)
        assert refused.ack is not None and not refused.ack.accepted and refused.ack.state is DeviceState.ABORTED
        assert not operator.send("r1", CommandKind.ARM).ok
        time.sleep(1.0)
        latest = max(stops.values())  # type: ignore[type-var]
        after = [c for t, _n, c in sniffer.frames if t > latest]
        assert after, "the device keeps commanding the drives every period"
        assert all(c.controlword == Controlword.QUICK_STOP and c.target_velocity_counts_s == 0 for c in after)
        assert watch.last.state is DeviceState.ABORTED and watch.last.abort_latched
        assert abs(watch.last.depth_m - depth_at_stop) < 5e-6  # and held still

        # Reset leaves ABORTED; the device can be armed again.
        reset = operator.send("r1", CommandKind.RESET)
        assert reset.ok and reset.ack is not None and reset.ack.state is DeviceState.IDLE
        assert accepted(operator.send_ready("r1", CommandKind.ARM, wait_ready_s=READY_WAIT_S))
        wait_for(lambda: watch.last.state is DeviceState.ARMED, 5, "ARMED again after reset")
    finally:
        watch.close()
        sniffer.close()


def test_abort_by_the_one_shot_cli(stack: Stack) -> None:
    import subprocess

    from tests.conftest import command

    result = subprocess.run([*command("pin-monitor"), "abort", "--robot", "r1", "--connect", stack.endpoint],
                            capture_output=True, text=True, timeout=60, check=False)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "abort -> r1: accepted, state ABORTED, drives stopped" in result.stdout


class EventWatch:
    def __init__(self, stack: Stack) -> None:
        from protocol.messages import Event
        self.events: list[Event] = []
        self._sub = stack.session.declare_subscriber(
            keys.topic_key("r1", keys.Topic.EVENTS), lambda s: self.events.append(decode(Event, s.payload.to_bytes())))

    def close(self) -> None:
        self._sub.undeclare()


def test_a_signal_on_the_device_in_idle_shuts_it_down_without_an_abort_and_its_drives_disabled(
        stack: Stack, operator: Operator) -> None:
    """No abort at the end of a normal session; and on its way out the device turns the drives' voltage
    off (DISABLE VOLTAGE on the bus) and waits until both report SWITCH ON DISABLED. From READY TO
    SWITCH ON, where IDLE leaves them, the drives fault when the master's heartbeat ends (the kill
    test in test_fault_injection); disabled, they wait for the next master's enable sequence."""
    sniffer, watch, events = Sniffer(stack.can_port), StateWatch(stack), EventWatch(stack)
    try:
        wait_for(lambda: bool(watch.samples) and len(sniffer.frames) > 0, 5, "the device's state and its RPDOs")
        assert watch.last.state is DeviceState.IDLE
        assert {c.controlword for _t, _n, c in list(sniffer.frames)} == {Controlword.SHUTDOWN}
        t_signal = time.monotonic()
        assert stack.procs.stop("device") == 0
        wait_for(lambda: {n for t, n, c in list(sniffer.frames) if t >= t_signal
                          and c.controlword == Controlword.DISABLE_VOLTAGE} == set(cf.DRIVE_NODES), 3,
                 "DISABLE VOLTAGE to both drives")
        time.sleep(0.8)  # past the drives' heartbeat consumer time (0.5 s); the last publications are in
        assert all(m.state is DeviceState.IDLE for _t, m in watch.samples)
        assert not [e for e in events.events if e.state is DeviceState.ABORTED], events.events
        device_log, sim_log = stack.procs.log("device"), stack.procs.log("sim")
        assert "in IDLE (drives off): no abort needed" in device_log
        assert "both drives report SWITCH ON DISABLED: left so" in device_log
        assert sim_log.count("READY TO SWITCH ON -> SWITCH ON DISABLED (disable voltage)") == 2, sim_log[-2000:]
        assert "master heartbeat lost" not in sim_log
    finally:
        events.close()
        watch.close()
        sniffer.close()


def test_a_signal_on_the_device_while_armed_quick_stops_the_drives_before_it_exits(stack: Stack,
                                                                                  operator: Operator) -> None:
    from protocol.messages import ReasonCode

    sniffer, watch, events = Sniffer(stack.can_port), StateWatch(stack), EventWatch(stack)

    def stops_seen(since: float) -> set[int]:
        return {n for t, n, c in list(sniffer.frames) if t >= since and c.controlword == Controlword.QUICK_STOP
                and c.target_velocity_counts_s == 0}

    try:
        # the analyser is listening before anything happens (it sees the device's IDLE commands)
        wait_for(lambda: len(sniffer.frames) > 0, 5, "the sniffer's first RPDO")
        assert accepted(operator.send_ready("r1", CommandKind.ARM, wait_ready_s=READY_WAIT_S))
        wait_for(lambda: bool(watch.samples) and watch.last.state is DeviceState.ARMED, 5, "ARMED")
        t_signal = time.monotonic()
        assert stack.procs.stop("device") == 0  # returns once the device has exited
        # the frames were on the bus before the device exited; the sniffer's thread may take its time
        wait_for(lambda: stops_seen(t_signal) == set(cf.DRIVE_NODES), 3, "a quick stop to both drives")
        aborted = [e for e in events.events if e.state is DeviceState.ABORTED and e.kind is EventKind.STATE_CHANGE]
        assert len(aborted) == 1 and aborted[0].reason_code is ReasonCode.LOCAL_SIGNAL, events.events
        assert events.events[-1].reason_code is ReasonCode.DEVICE_SHUTDOWN  # then its shutdown, in ABORTED
    finally:
        events.close()
        watch.close()
        sniffer.close()


def test_a_signal_on_the_device_while_it_retracts_stops_the_retraction_before_it_exits(
        procs: Procs, router: tuple[zenoh.Session, str], tmp_path: Path) -> None:
    """With the operator's abort as a withdrawal (``safety.retract_on``), a signal mid-retraction quick-
    stops both drives and latches ABORTED before the device exits: it does not leave them enabled at
    the retraction's speed, which only its loop would have ended."""
    from bench.soak import SOAK_DEVICE_CONFIG
    from protocol.messages import ReasonCode

    session, endpoint = router
    config = tmp_path / "retract.toml"
    config.write_text(SOAK_DEVICE_CONFIG)
    can_port = start_stack(procs, session, endpoint, tmp_path / "session", monitor_args=("--no-rrd",),
                           device_args=("--controller", "pid", "--config", str(config)))
    stack = Stack(endpoint, can_port, tmp_path / "session", procs, session)
    op = Operator(session, issuer=STATION_ID)
    sniffer, watch, events = Sniffer(can_port), StateWatch(stack), EventWatch(stack)
    try:
        assert op.wait_for_device("r1", timeout_s=10)
        assert accepted(op.send_ready("r1", CommandKind.ARM, wait_ready_s=READY_WAIT_S))
        wait_for(lambda: bool(watch.samples) and watch.last.state is DeviceState.ARMED, 10, "ARMED")
        assert accepted(op.send_ready("r1", CommandKind.INSERT, target_depth_m=0.02, wait_ready_s=READY_WAIT_S))
        wait_for(lambda: watch.last.depth_m > 0.01, 30, "10 mm inserted")
        assert op.send("r1", CommandKind.ABORT).ok
        wait_for(lambda: watch.last.state is DeviceState.RETRACTING and watch.last.depth_m < 0.009, 10,
                 "the retraction under way")
        t_signal = time.monotonic()
        assert stack.procs.stop("device") == 0
        wait_for(lambda: {n for t, n, c in list(sniffer.frames) if t >= t_signal and c.controlword ==
                          Controlword.QUICK_STOP and c.target_velocity_counts_s == 0} == set(cf.DRIVE_NODES), 3,
                 "a quick stop to both drives")
        changes = [e for e in events.events if e.kind is EventKind.STATE_CHANGE]
        assert changes[-1].detail.startswith("RETRACTING -> ABORTED: SIGINT on the device: the retraction stops"), \
            changes
        assert changes[-1].reason_code is ReasonCode.LOCAL_SIGNAL
    finally:
        events.close()
        watch.close()
        sniffer.close()
        op.close()
