"""Fault injection against the real processes: every fault ends in its defined safe state, in time."""

from __future__ import annotations

import json
import signal
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader

from bench.stack import (
    SIM_STACK_MISSED_CYCLES,
    SIM_STACK_PERIOD_MS,
    STATION_ID,
    CanAnalyser,
    States,
    TokensGone,
    inject,
    sim_device_args,
)
from monitor.operator import Operator
from protocol import can_frames as cf
from protocol import codec, keys
from protocol.messages import (
    NOT_READY,
    CommandKind,
    DeviceState,
    DeviceStatus,
    DriveStatus,
    Event,
    EventKind,
    ImagingTip,
    ReasonCode,
    TipPose,
    Vector3,
)
from tests.conftest import (
    HOLD_AFTER_STATION_GONE_MS,
    HUNG_STATION_DROPPED_S,
    READY_WAIT_S,
    NotReadyTimeout,
    Procs,
    Stack,
    accepted,
    command,
    free_port,
    no_verdict_if_stolen,
    start_stack,
    timing_refusal,
    wait_for,
)


def _start_inserting(states: States, op: Operator) -> None:
    """Arm r1 and insert toward 90 mm; back once the needle is 8 mm in."""
    assert op.wait_for_device("r1", 10)
    with no_verdict_if_stolen("the stack did not start inserting"):
        assert accepted(op.send_ready("r1", CommandKind.ARM, wait_ready_s=READY_WAIT_S))
        wait_for(lambda: bool(states.samples) and states.last.state is DeviceState.ARMED, 5, "ARMED")
        assert accepted(op.send_ready("r1", CommandKind.INSERT, target_depth_m=0.09, wait_ready_s=READY_WAIT_S))
    wait_for(lambda: states.last.depth_m > 0.008, 10, "insertion under way")


@pytest.fixture
def inserting(stack: Stack) -> Iterator[tuple[Stack, States, Operator]]:
    states = States(stack.session)
    op = Operator(stack.session, issuer=STATION_ID)
    _start_inserting(states, op)
    yield stack, states, op
    op.close()
    states.close()


#: the stack's CAN watchdog judges missing and frozen data; a fault a node reports stops at once
WATCHDOG = SIM_STACK_MISSED_CYCLES


@pytest.mark.parametrize(("node", "fault", "code", "periods"), [
    (cf.FT_NODE, "silent", ReasonCode.CAN_TIMEOUT, WATCHDOG),
    (cf.RAIL_NODE, "garbage", ReasonCode.CAN_TIMEOUT, WATCHDOG),
    (cf.ROTATION_NODE, "fault", ReasonCode.DRIVE_FAULT, 3),
    (cf.FT_NODE, "frozen", ReasonCode.FT_FROZEN, WATCHDOG),
    (cf.FT_NODE, "fault", ReasonCode.FT_FAULT, 3),
])
def test_can_faults_stop_within_their_watchdogs_periods(inserting, node: int, fault: str, code: ReasonCode,
                                                         periods: int) -> None:  # noqa: ANN001
    stack, states, _op = inserting
    analyser = CanAnalyser(stack.can_port)
    try:
        time.sleep(0.1)
        injected = inject(stack.session, node, fault)
        wait_for(lambda: states.first(DeviceState.FAULT, injected.replied) is not None, 2, "FAULT")
        _t, status = states.first(DeviceState.FAULT, injected.replied)
        assert status.reason_code is code, status.reason
        time.sleep(0.05)
        syncs = analyser.syncs_until_quick_stop(injected.taken_s)
        # the sim takes the injection at its next SYNC; from then, at most `periods` periods to the stop.
        # Counted by the hub's stamps from the sim's own: this process reads the frames when it can
        assert syncs is not None and syncs <= periods + 1, f"{syncs} SYNCs before the quick stop"
        depth = states.last.depth_m
        time.sleep(0.5)
        assert abs(states.last.depth_m - depth) < 1e-5 and states.last.state is DeviceState.FAULT
    finally:
        analyser.close()


@pytest.mark.host_deadlines  # its verdict is the interlock's node part: a deadline FAULT under steal is none
def test_a_bus_short_of_a_node_refuses_the_arm_and_the_device_stays_idle(stack: Stack, tmp_path: Path) -> None:
    """The interlock across the real processes: with the F/T sensor silent while the drives are off, an
    arm is refused with the reason, and the device stays IDLE (before, it armed, powered the drives and
    latched a FAULT at once, for a reset). Once the bus is whole for the interlock's window, it arms. The
    station hears of the silent node at once, as an alarm, and of its return, each once."""
    states = States(stack.session)
    op = Operator(stack.session, issuer=STATION_ID)
    events: list[Event] = []
    events_sub = stack.session.declare_subscriber(keys.topic_key("r1", keys.Topic.EVENTS),
                                                  lambda s: events.append(codec.decode(Event, s.payload.to_bytes())))
    try:
        assert op.wait_for_device("r1", 10)
        inject(stack.session, cf.FT_NODE, "silent")
        time.sleep(0.1)
        refused = op.send("r1", CommandKind.ARM)
        assert refused.ack is not None and not refused.ack.accepted, refused.describe()
        assert refused.ack.state is DeviceState.IDLE
        # the node's cause is named; under steal the loop's late periods may come first (CI: 53 of 100)
        assert refused.ack.detail.startswith(f"arm refused: {NOT_READY}: "), refused.describe()
        assert "the last CAN cycle was incomplete" in refused.ack.detail, refused.describe()
        time.sleep(0.6)  # the state key's readiness is refreshed twice a second
        assert states.last.state is DeviceState.IDLE and not any(
            s.state in (DeviceState.ARMING, DeviceState.FAULT) for _t, s in states.samples)
        assert states.last.not_ready is not None and "CAN cycle" in states.last.not_ready  # stations see why
        wait_for(lambda: any(e.kind is EventKind.ALARM for e in events), 5, "the silent node's alarm")
        alarms = [e for e in events if e.kind is EventKind.ALARM]
        assert len(alarms) == 1 and alarms[0].reason_code is ReasonCode.NODE_HEARTBEAT_LOST, events
        assert "heartbeat lost while the drives are off: F/T sensor" in alarms[0].detail
        # the station's command line, as an operator would use it: it sends the arm again while the device
        # says it is not ready, and the bus is mended meanwhile
        with subprocess.Popen([*command("pin-monitor"), "command", "arm", "--robot", "r1", "--connect",
                               stack.endpoint, "--station", STATION_ID, "--wait-ready-s", "15", "--wait-state",
                               "ARMED", "--wait-timeout-s", "5"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) as arm:  # its pipes closed and the process reaped, whatever fails
            try:
                first = ""
                for line in arm.stderr:  # type: ignore[union-attr]  # its log, then the first refusal
                    first += line
                    if "sending it again" in line:
                        break
                # every cause is named: CI once had late periods too, on a host that stole from the stack
                assert "the last CAN cycle was incomplete" in first and first.rstrip().endswith("; sending it again"), \
                    first
                inject(stack.session, cf.FT_NODE, "clear")
                out, err = arm.communicate(timeout=30)
            finally:
                arm.kill()
        assert arm.returncode == 0, out + first + err
        assert "arm -> r1: accepted" in out and "r1: ARMED" in out
        # the window (1 s) still held the silent cycles just after the clear: refused by their share then
        assert "CAN cycles were incomplete (at most 5% may)" in err, err
        wait_for(lambda: states.last.not_ready is None, 2, "the state key saying the device is ready")
        wait_for(lambda: any(e.detail.startswith("heartbeat back") for e in events), 5, "the node's return")
        assert [e.detail for e in events if e.detail.startswith("heartbeat")][1:] == ["heartbeat back: F/T sensor"]
        assert sum(e.kind is EventKind.ALARM for e in events) == 1  # the silence was told once
    finally:
        events_sub.undeclare()
        op.close()
        states.close()


@pytest.mark.host_deadlines  # the interlock's timing part under steal is no verdict on its imaging part
def test_a_silent_tracker_refuses_the_start_until_its_fixes_are_fused(procs: Procs, router: tuple[zenoh.Session, str],
                                                                      tmp_path: Path) -> None:
    """The interlock's imaging part across the real processes. With the sim's tracker off the device still
    comes up (its warm-up judges its timing only), and an arm is refused naming the tracker, on the ack and
    on the state key: the tip would be steered on the model alone. An imager whose clock runs ahead has its
    fixes refused, and the refusal names their stamps, not a silent tracker. Once an imager publishes fixes
    where the tip is, on the robot's time, they are fused and the arm is accepted."""
    session, endpoint = router
    scenario = tmp_path / "no-tracker.toml"
    scenario.write_text("[imaging]\nrate_hz = 0\n")
    start_stack(procs, session, endpoint, tmp_path / "session", scenario=str(scenario), monitor_args=("--no-rrd",))
    states = States(session)
    tips: list[TipPose] = []
    tip_sub = session.declare_subscriber(keys.topic_key("r1", keys.Topic.TIP_POSE),
                                         lambda s: tips.append(codec.decode(TipPose, s.payload.to_bytes())))
    op = Operator(session, issuer=STATION_ID)
    stop = threading.Event()
    imager: threading.Thread | None = None
    silent = "the device is not ready: no tracker fix fused in the last 0.5 s: the tracker is silent"
    try:
        assert op.wait_for_device("r1", 15)
        refused = op.send("r1", CommandKind.ARM)
        deadline = time.monotonic() + READY_WAIT_S
        while refused.not_ready and "tracker" not in refused.ack.detail and time.monotonic() < deadline:  # type: ignore[union-attr]
            time.sleep(0.2)  # a steal burst made the loop's timing the first objection
            refused = op.send("r1", CommandKind.ARM)
        if refused.not_ready and timing_refusal(refused.ack.detail) and "tracker" not in refused.ack.detail:  # type: ignore[union-attr]
            raise NotReadyTimeout(f"the interlock's timing objection outlasted the wait: {refused.describe()}",
                                  timing=True)  # CI at 9 % steal: 42 of 100 periods late for 10 s
        assert refused.ack is not None and refused.ack.detail == f"arm refused: {silent}", refused.describe()
        assert refused.ack.state is DeviceState.IDLE
        wait_for(lambda: bool(states.samples) and states.last.not_ready == silent.split(": ", 1)[1], 2,
                 "the state key naming the silent tracker")

        def image(clock_ahead_ns: int) -> None:  # 20 Hz, where the device's own estimate puts the tip (at the skin)
            pub = session.declare_publisher(keys.topic_key("r1", keys.Topic.IMAGING))
            seq = 0
            while not stop.wait(0.05):
                if tips:
                    tip, now = tips[-1].pose.position, time.time_ns() + clock_ahead_ns
                    pub.put(codec.encode(ImagingTip(robot_id="r1", seq=seq, t_ns=now, captured_t_ns=now - 50_000_000,
                                                    position_m=Vector3(x=tip.x, y=tip.y, z=tip.z))))
                    seq += 1
            pub.undeclare()

        # an imager whose clock runs 1 s ahead of the robot's: its fixes are refused, and the refusal says why
        imager = threading.Thread(target=image, args=(1_000_000_000,), daemon=True)
        imager.start()
        wait_for(lambda: "ahead of this clock" in (states.last.not_ready or ""), 5,
                 "the state key naming the fixes refused on their stamps")
        skewed = op.send("r1", CommandKind.ARM)
        assert skewed.not_ready and skewed.ack is not None, skewed.describe()
        assert "s ahead of this clock (is the imager's clock in step" in skewed.ack.detail, skewed.describe()
        stop.set()
        imager.join()
        stop.clear()
        imager = threading.Thread(target=image, args=(0,), daemon=True)
        imager.start()
        armed = op.send_ready("r1", CommandKind.ARM, wait_ready_s=READY_WAIT_S)
        assert accepted(armed), armed.describe()
        try:
            wait_for(lambda: states.last.state is DeviceState.ARMED and states.last.not_ready is None, 5,
                     "ARMED, and the state key saying the device is ready")
        except TimeoutError as exc:  # CI at 7 % steal: ARMED, and the state key objecting to 20 % late periods
            why = states.last.not_ready
            raise NotReadyTimeout(f"{exc}; the state key: {why}", timing=timing_refusal(why)) from exc
        assert not any(s.state is DeviceState.FAULT for _t, s in states.samples)
    finally:
        stop.set()
        if imager is not None:
            imager.join()
        tip_sub.undeclare()
        op.close()
        states.close()


def _rail(status: DeviceStatus) -> DriveStatus:
    return next(d for d in status.drives if d.name == "rail")


@pytest.mark.host_deadlines  # an injection of no deadline's: a deadline FAULT under steal is no verdict
def test_kill_9_of_the_monitor_makes_the_device_hold_within_50_ms(inserting) -> None:  # noqa: ANN001
    stack, states, op = inserting
    monitor = stack.procs.procs["monitor"]
    gone = TokensGone(stack.session, "pin/*/alive/monitor/*")  # at the router: this test's session is it
    try:
        t_kill, t_kill_ns = time.monotonic(), time.time_ns()
        monitor.kill()
        monitor.wait(5)
        reaped_ns = time.time_ns()
        wait_for(lambda: states.first(DeviceState.HOLD, t_kill) is not None and bool(gone.t_ns), 2, "HOLD")
    finally:
        gone.close()
    _t_seen, status = states.first(DeviceState.HOLD, t_kill)
    assert status.reason_code is ReasonCode.MONITOR_LOST
    # The bound is the device's: from the station's loss being known on the network (the earlier of the
    # router's token deletion and the killed process reaped) to the device's first HOLD period, by its own
    # clock (this host's CLOCK_REALTIME), the period that commanded zero speed. Before that, the kernel
    # tears the monitor down before it closes its sockets (`bench.fault_injection` prints both parts)
    lost_ns = min(gone.t_ns[0], reaped_ns)
    hold_ms, teardown_ms = (status.t_ns - lost_ns) * 1e-6, (lost_ns - t_kill_ns) * 1e-6
    assert hold_ms < 50, f"HOLD {hold_ms:.1f} ms after the station was lost ({teardown_ms:.1f} ms after the kill)"
    # The first HOLD status is the first period that commanded zero speed. From its measurement the
    # rail runs on until that command lands and the drive's 50 Hz velocity loop stops it: 9 µm at
    # 5 mm/s (measured). Three periods at the speed it had bound that, with room for a late period
    # (this platform stalls a process for 4-12 ms at times)
    speed_m_s = abs(_rail(status).velocity)
    wait_for(lambda: abs(_rail(states.last).velocity) < 1e-4, 0.3, "the rail stopped")
    stopped_m = states.last.depth_m
    travel_m = stopped_m - status.depth_m
    assert travel_m < speed_m_s * 3 * SIM_STACK_PERIOD_MS * 1e-3 + 1e-5, (travel_m, speed_m_s)
    time.sleep(0.5)
    assert abs(states.last.depth_m - stopped_m) < 1e-5  # holding
    refused = op.send("r1", CommandKind.INSERT, target_depth_m=0.09)
    assert refused.ack is not None and not refused.ack.accepted and "is not connected" in refused.ack.detail
    r = subprocess.run([*command("pin-monitor"), "recover", str(stack.out / "session.mcap"), "--out",
                        str(stack.out / "fixed.mcap")], capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 0 and "recovered" in r.stdout


@pytest.mark.host_deadlines  # an injection of no deadline's: a deadline FAULT under steal is no verdict
def test_a_hung_monitor_makes_the_device_hold_on_pins_lease(inserting) -> None:  # noqa: ANN001
    stack, states, _op = inserting
    monitor = stack.procs.procs["monitor"]
    gone = TokensGone(stack.session, "pin/*/alive/monitor/*")
    t_stop, t_stop_ns = time.monotonic(), time.time_ns()
    monitor.send_signal(signal.SIGSTOP)
    try:
        wait_for(lambda: states.first(DeviceState.HOLD, t_stop) is not None and bool(gone.t_ns), 12, "HOLD")
    finally:
        monitor.send_signal(signal.SIGCONT)
        gone.close()
    _t_hold, status = states.first(DeviceState.HOLD, t_stop)
    assert status.reason_code is ReasonCode.MONITOR_LOST
    # The router drops the hung station on PIN's lease (0.75 s; Zenoh's default, 10 s, would take ten
    # times that), then the device holds within a few periods. The lease's figure (p50 0.63 s) is
    # `bench.fault_injection`'s; the bound is the mechanism's (CI once took 2.07 s to the HOLD)
    lease_s, device_ms = (gone.t_ns[0] - t_stop_ns) / 1e9, (status.t_ns - gone.t_ns[0]) * 1e-6
    assert lease_s < HUNG_STATION_DROPPED_S, f"the hung station dropped {lease_s:.2f} s after it stopped"
    assert device_ms < HOLD_AFTER_STATION_GONE_MS, f"HOLD {device_ms:.0f} ms after its token went ({lease_s:.2f} s)"


@pytest.mark.host_deadlines  # an injection of no deadline's: a deadline FAULT under steal is no verdict
def test_kill_9_of_the_device_alarms_the_monitor_and_the_drives_stop_by_themselves(inserting) -> None:  # noqa: ANN001
    stack, _states, _op = inserting
    tips: list[tuple[float, float]] = []
    sub = stack.session.declare_subscriber(keys.topic_key("r1", keys.Topic.IMAGING), lambda s: tips.append(
        (time.monotonic(), codec.decode(ImagingTip, s.payload.to_bytes()).position_m.z)))
    t_kill = time.monotonic()
    stack.procs.procs["device"].kill()
    time.sleep(2.0)
    sub.undeclare()
    assert stack.procs.stop("monitor") == 0
    # The sim's plant advances only on SYNC: without the master the rail stops at once; the drives then
    # fault on their heartbeat-consumer timeout (0.5 s), as CiA 402 drives do.
    sim_log = stack.procs.log("sim")
    assert "master heartbeat lost" in sim_log and "FAULT (heartbeat consumer timeout)" in sim_log
    with open(stack.out / "session.mcap", "rb") as f:
        events = [json.loads(m.data) for _s, _c, m in make_reader(f).iter_messages(topics=["monitor/events"])]
    lost = [e for e in events if e["kind"] == "alarm" and "LOST" in e["detail"]]
    assert lost, events
    assert (lost[0]["t_ns"] - time.time_ns()) / 1e9 + (time.monotonic() - t_kill) < 1.0


#: the drives' watch on the device in the hung-device test: shorter than the stack's (0.5 s), so that the
#: hang that trips it (0.45 s) stays well inside PIN's lease (0.75 s), after which the router would drop the
#: device's session
HUNG_DEVICE_WATCH_S, HUNG_DEVICE_FOR_S = 0.25, 0.45


@pytest.mark.host_deadlines  # the resumed device's late periods under steal are no verdict on the drives
def test_a_hung_device_finds_its_drives_stopped_by_themselves_and_a_reset_starts_them_again(
        procs: Procs, router: tuple[zenoh.Session, str], tmp_path: Path) -> None:
    """SIGSTOP the device mid-insertion for longer than the drives' watch on it: each drive faults on its
    own (0x6007) and leaves OPERATIONAL (0x1029:1, written at start), so that the device, running again,
    cannot move it with a stale command; the device faults. A reset, with the drives off, starts them
    again by NMT (they kept their configuration), clears their fault, and a new arm is accepted."""
    session, endpoint = router
    config = tmp_path / "device.toml"
    config.write_text(f"[can]\ndrive_master_timeout_s = {HUNG_DEVICE_WATCH_S}\n")
    start_stack(procs, session, endpoint, tmp_path / "session", device_args=("--config", str(config)),
                monitor_args=("--no-rrd",))
    states = States(session)
    op = Operator(session, issuer=STATION_ID)
    try:
        _start_inserting(states, op)
        device = procs.procs["device"]
        device.send_signal(signal.SIGSTOP)
        try:
            time.sleep(HUNG_DEVICE_FOR_S)
        finally:
            device.send_signal(signal.SIGCONT)
        wait_for(lambda: states.last.state is DeviceState.FAULT, 5, "the resumed device's FAULT")
        sim_log = procs.log("sim")
        assert "FAULT (heartbeat consumer timeout)" in sim_log
        assert sim_log.count("error behaviour PRE_OPERATIONAL: NMT PRE_OPERATIONAL") == 2, sim_log[-2000:]
        reset = op.send("r1", CommandKind.RESET)
        assert reset.ok and reset.ack is not None and reset.ack.state is DeviceState.IDLE
        wait_for(lambda: "(rotation drive) is in PRE_OPERATIONAL: NMT start" in procs.log("device"), 5,
                 "the device starting the drives again")
        with no_verdict_if_stolen("the device did not arm again"):
            assert accepted(op.send_ready("r1", CommandKind.ARM, wait_ready_s=READY_WAIT_S))
            wait_for(lambda: states.last.state is DeviceState.ARMED, 5, "ARMED again after the reset")
    finally:
        op.close()
        states.close()


@pytest.mark.host_deadlines  # the arm's interlock under steal is no verdict on the drive's configuration
def test_a_drive_power_cycled_mid_insertion_is_configured_again_after_the_reset(inserting) -> None:  # noqa: ANN001
    """A drive that reboots (here an NMT reset from another node on the bus, as a power cycle looks to the
    master) comes back with the factory's configuration, watching no one. The device faults on its
    missing PDOs; after the operator's reset it writes the drive's watch and ramps again, then starts it,
    and a new arm is accepted."""
    import can

    stack, states, op = inserting
    bus = can.Bus(interface="socketcand", host="127.0.0.1", port=stack.can_port, channel="pin0", tcp_tune=True)
    try:
        bus.send(can.Message(arbitration_id=cf.NMT_ID, data=cf.pack_nmt(cf.NmtCommand.RESET_NODE, cf.RAIL_NODE),
                             is_extended_id=False))
    finally:
        bus.shutdown()
    wait_for(lambda: states.last.state is DeviceState.FAULT, 5, "the FAULT on the rebooted drive's silence")
    watch = "drive rail (node 1): watches node 127's heartbeat"
    assert stack.procs.log("sim").count(watch) == 1
    assert "drive rail (node 1): watches no heartbeat" in stack.procs.log("sim")  # its reset
    reset = op.send("r1", CommandKind.RESET)
    assert reset.ok and reset.ack is not None and reset.ack.state is DeviceState.IDLE
    wait_for(lambda: "node 1 (rail drive) rebooted since the start: configured again" in stack.procs.log("device"),
             5, "the device configuring the rail again")
    assert stack.procs.log("sim").count(watch) == 2
    with no_verdict_if_stolen("the device did not arm again"):
        assert accepted(op.send_ready("r1", CommandKind.ARM, wait_ready_s=READY_WAIT_S))
        wait_for(lambda: states.last.state is DeviceState.ARMED, 5, "ARMED again after the reset")


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True)


@pytest.fixture
def two_hosts() -> Iterator[tuple[str, str]]:
    """Two network namespaces joined by a veth pair: 10.77.0.1 (robot PC) and 10.77.0.2 (station)."""
    a, b = f"pinA{free_port()}", f"pinB{free_port()}"
    try:
        _ip("netns", "add", a)
        _ip("netns", "add", b)
        _ip("link", "add", f"v{a}", "type", "veth", "peer", "name", f"v{b}")
        _ip("link", "set", f"v{a}", "netns", a)
        _ip("link", "set", f"v{b}", "netns", b)
        for ns, dev, addr in ((a, f"v{a}", "10.77.0.1/24"), (b, f"v{b}", "10.77.0.2/24")):
            _ip("-n", ns, "addr", "add", addr, "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
        yield a, b
    finally:
        for ns in (a, b):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, check=False)


@pytest.mark.host_deadlines  # an injection of no deadline's: a deadline FAULT under steal is no verdict
def test_a_network_cut_between_two_hosts_is_detected_on_both_sides_and_recording_resumes(
        two_hosts: tuple[str, str], tmp_path: Path) -> None:
    a, b = two_hosts
    procs = Procs(tmp_path)
    in_a, in_b = ["ip", "netns", "exec", a], ["ip", "netns", "exec", b]
    can_port = free_port()
    out = tmp_path / "station"
    try:
        # Robot PC: the sim serves Zenoh as a router on the link and on its loopback; the device is its client.
        period = f"{SIM_STACK_PERIOD_MS:g}"  # the real-time simulated stack's rate on these machines
        procs.start("sim", [*in_a, *command("pin-sim"), "hardware", "--mode", "router", "--listen",
                            "tcp/10.77.0.1:7447", "--listen", "tcp/127.0.0.1:7447", "--can-port", str(can_port),
                            "--sync-period-ms", period])
        procs.start("monitor", [*in_b, *command("pin-monitor"), "record", "--robot", "r1", "--no-rrd", "--out",
                                str(out), "--connect", "tcp/10.77.0.1:7447"])
        time.sleep(1.5)
        procs.start("device", [*in_a, *command("pin-device"), "--can-port", str(can_port), *sim_device_args(),
                               "--connect", "tcp/127.0.0.1:7447"])
        cmd = [*in_a, *command("pin-monitor"), "command"]
        connect = ["--connect", "tcp/127.0.0.1:7447"]
        ready = ["--wait-ready-s", f"{READY_WAIT_S:g}"]
        for argv in (["arm", "--robot", "r1", "--wait-state", "ARMED", "--wait-timeout-s", "20",
                      "--device-timeout-s", "30", *ready],
                     ["insert", "--robot", "r1", "--depth-mm", "80", *ready]):
            r = subprocess.run([*cmd, *argv, *connect], capture_output=True, text=True, timeout=60, check=False)
            assert r.returncode == 0, r.stdout + r.stderr
        time.sleep(1.0)
        t_cut = time.time_ns()
        _ip("-n", b, "link", "set", f"v{b}", "down")
        time.sleep(3.0)
        _ip("-n", b, "link", "set", f"v{b}", "up")
        time.sleep(5.0)
        t_end = time.time_ns()  # what the teardown does after this (the device stopped first) is not the test's
    finally:
        procs.stop_all()
    by_topic: dict[str, list[dict]] = {}
    with open(out / "session.mcap", "rb") as f:
        for _s, channel, message in make_reader(f).iter_messages(log_time_order=True):
            by_topic.setdefault(channel.topic, []).append({"log": message.log_time, **json.loads(message.data)})
    events = by_topic["monitor/events"]
    lost = [e for e in events if e["kind"] == "alarm" and "LOST" in e["detail"] and e["log"] > t_cut]
    back = [e for e in events if e["kind"] == "device" and "online" in e["detail"] and e["log"] > t_cut]
    assert lost and (lost[0]["log"] - t_cut) / 1e9 < 1.5  # the station noticed (lease 0.75 s)
    assert back, "the station reconnected"
    after = [s for s in by_topic["pin/r1/state"] if back[0]["log"] < s["log"] < t_end]
    assert after, "recording resumed in the same file"
    assert after[-1]["state"] == "HOLD" and after[-1]["reason_code"] == "MONITOR_LOST"  # the device held
    depths = [s["depth_m"] for s in after]
    assert max(depths) - min(depths) < 2e-5
