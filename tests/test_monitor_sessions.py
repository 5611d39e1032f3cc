"""The monitoring station's recordings: crash-safe, replayable, convertible, with alarms and metadata."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader

from bench.stack import SIM_STACK_PERIOD_MS, STATION_ID, States
from monitor.operator import Operator
from monitor.recorder import SessionRecorder
from protocol import codec
from protocol.messages import Command, CommandKind, DeviceState, DeviceStatus, Heading, ImagingTip, Vector3
from tests.conftest import (
    READY_WAIT_S,
    Procs,
    Stack,
    accepted,
    command,
    fleet_tables,
    free_port,
    liveliness_present,
    read_rrd,
    rrd_table,
    wait_for,
)

#: a device's FAULT on a missed deadline while the host stole from a test is no verdict (tests/conftest.py, no_verdict)
pytestmark = pytest.mark.host_deadlines


def _read(path: Path) -> tuple[dict[str, list[tuple[int, int, dict]]], dict[str, dict[str, str]]]:
    by_topic: dict[str, list[tuple[int, int, dict]]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        for _s, channel, message in reader.iter_messages(log_time_order=True):
            row = (message.log_time, message.sequence, json.loads(message.data))
            by_topic.setdefault(channel.topic, []).append(row)
    return by_topic, meta


def _drive_insertion(stack: Stack, depth_m: float | None = 0.04) -> None:
    """Arm the device, then (unless ``depth_m`` is None: armed, waiting) insert to ``depth_m``."""
    op = Operator(stack.session, issuer=STATION_ID)
    states = States(stack.session)
    try:
        assert op.wait_for_device("r1", 10)
        # the device's first states go out before Zenoh's routes to the station are up: arm once the
        # idle device is being seen through the router (so the recording starts in IDLE)
        wait_for(lambda: any(m.state is DeviceState.IDLE for _t, m in states.samples), 10, "an IDLE state")
        assert accepted(op.send_ready("r1", CommandKind.ARM, wait_ready_s=READY_WAIT_S))
        if depth_m is None:
            wait_for(lambda: any(m.state is DeviceState.ARMED for _t, m in states.samples), 10, "ARMED")
            return
        time.sleep(0.2)
        assert accepted(op.send_ready("r1", CommandKind.INSERT, target_depth_m=depth_m, wait_ready_s=READY_WAIT_S))
    finally:
        states.close()
        op.close()


def _children(pid: int) -> list[int]:
    kids: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        kids += [int(c) for c in (task / "children").read_text().split()]
    return kids


@pytest.mark.rerun_view
def test_kill_9_of_the_monitor_loses_at_most_the_last_second(stack: Stack, tmp_path: Path) -> None:
    _drive_insertion(stack)
    time.sleep(3.0)
    monitor = stack.procs.procs["monitor"]
    views = [c for c in _children(monitor.pid) if "spawn_main" in Path(f"/proc/{c}/cmdline").read_text()]
    assert len(views) == 1  # the Rerun view's own process
    monitor.kill()  # SIGKILL: no chance to finish the file
    monitor.wait()
    t_kill = time.time_ns()
    # the view's process does not outlive the station: it finishes its .rrd and ends
    wait_for(lambda: not Path(f"/proc/{views[0]}").exists() or "Z" in Path(f"/proc/{views[0]}/stat").read_text()
             .rsplit(")", 1)[1].split()[0], 10, "the view's process to end")
    tips_in_view = rrd_table(read_rrd(stack.out / "session.rrd"), "/world/r1/tip")
    assert tips_in_view.num_rows > 2.0 * 10  # seconds of the view's 30 Hz, read back with Rerun's reader
    broken = stack.out / "session.mcap"
    with open(broken, "rb") as f, pytest.raises(Exception):  # noqa: B017 - no footer: the reader refuses it
        make_reader(f).get_summary()
    fixed = tmp_path / "fixed.mcap"
    r = subprocess.run([*command("pin-monitor"), "recover", str(broken), "--out", str(fixed)],
                       capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 0, r.stderr
    assert "recovered" in r.stdout
    by_topic, meta = _read(fixed)
    assert "session" in meta and "recovery" in meta
    last = max(m[0] for msgs in by_topic.values() for m in msgs)
    assert (t_kill - last) / 1e9 < 1.2  # flushed every second
    tips = by_topic["pin/r1/tip_pose"]
    # 3 s of insertion, one tip pose a period, less at most the last second that was never flushed
    assert len(tips) > 2.0 / (SIM_STACK_PERIOD_MS / 1e3)
    seqs = [s for _t, s, _b in tips]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))


def test_replay_reproduces_the_session_in_order_with_its_timing_and_never_sends_commands(
        procs: Procs, router: tuple[zenoh.Session, str], tmp_path: Path) -> None:
    session, endpoint = router
    # A session with telemetry and, on purpose, a recorded command put.
    source = tmp_path / "source.mcap"
    rec = SessionRecorder(source, metadata={"robots": "r1"}).start()
    t0 = time.time_ns()
    for i in range(400):  # 2 s at 200 Hz
        m = Heading(robot_id="r1", seq=i, t_ns=t0 + i * 5_000_000, heading_x_rad=i * 1e-4, heading_y_rad=0.0,
                    deviation_rad=i * 1e-4, bevel_angle_rad=0.0)
        rec.submit_sample("pin/r1/heading", codec.encode(m), t0 + i * 5_000_000)
    abort = codec.encode(Command(robot_id="r1", t_ns=t0, command=CommandKind.ABORT, issuer="recorded"))
    rec.submit_sample("pin/r1/cmd/recorded", abort, t0 + 1_000_000_000)
    fix = codec.encode(ImagingTip(robot_id="r1", seq=0, t_ns=t0, captured_t_ns=t0, position_m=Vector3(z=0.01)))
    rec.submit_sample("pin/r1/imaging", fix, t0 + 1_100_000_000)
    rec.close()

    # A second monitor records the replay, remapped to robot r7.
    out = tmp_path / "second"
    procs.start("monitor2", [*command("pin-monitor"), "record", "--robot", "*", "--out", str(out), "--no-rrd",
                             "--connect", endpoint])
    procs.ready("monitor2", lambda: liveliness_present(session, "pin/*/alive/monitor/*"), 30, "the second monitor")
    commands: list[bytes] = []
    sub = session.declare_subscriber("pin/**", lambda s: commands.append(s.payload.to_bytes())
                                     if "/cmd/" in str(s.key_expr) or str(s.key_expr).endswith("/imaging") else None)
    received: list[tuple[float, dict]] = []
    sub2 = session.declare_subscriber("pin/r7/heading",
                                      lambda s: received.append((time.monotonic(), json.loads(s.payload.to_bytes()))))
    time.sleep(0.5)
    r = subprocess.run([*command("pin-monitor"), "replay", str(source), "--robot", "r7", "--connect", endpoint],
                       capture_output=True, text=True, timeout=60, check=False)
    time.sleep(0.5)
    sub.undeclare()
    sub2.undeclare()
    assert r.returncode == 0, r.stderr
    assert "replayed 400 messages" in r.stdout and "2 device inputs (commands, imaging) never sent" in r.stdout
    assert commands == []  # the recorded abort and tip fix were not sent
    assert [b["seq"] for _t, b in received] == list(range(400))  # every message, in order
    assert all(b["robot_id"] == "r7" for _t, b in received)
    span = received[-1][0] - received[0][0]
    assert span == pytest.approx(399 * 0.005, abs=0.05)  # the recorded 1.995 s
    assert procs.stop("monitor2") == 0
    by_topic, _meta = _read(out / "session.mcap")
    assert [b["seq"] for _t, _s, b in by_topic["pin/r7/heading"]] == list(range(400))
    assert not [t for t in by_topic if "/cmd" in t or t.endswith("/imaging")]


def test_replay_of_a_session_still_being_recorded_sends_what_is_on_disk_and_says_the_file_is_unfinished(
        router: tuple[zenoh.Session, str], tmp_path: Path) -> None:
    session, endpoint = router
    source = tmp_path / "live.mcap"
    rec = SessionRecorder(source, metadata={"robots": "r1"}, flush_period_s=0.2).start()
    t0 = time.time_ns()
    try:
        for i in range(300):
            m = Heading(robot_id="r1", seq=i, t_ns=t0 + i * 2_000_000, heading_x_rad=0.0, heading_y_rad=0.0,
                        deviation_rad=0.0, bevel_angle_rad=0.0)
            rec.submit_sample("pin/r1/heading", codec.encode(m), t0 + i * 2_000_000)
        time.sleep(1.0)  # flushed: on disk, with no footer yet
        with open(source, "rb") as f, pytest.raises(Exception):  # noqa: B017 - the reader alone refuses it
            make_reader(f).get_summary()
        got: list[int] = []
        sub = session.declare_subscriber("pin/r8/heading",
                                         lambda s: got.append(json.loads(s.payload.to_bytes())["seq"]))
        time.sleep(0.3)
        # the half-written tail of a live file: a record cut short, as a reader racing the writer sees it
        with open(source, "ab") as f:
            f.write(b"\x05" + (10_000).to_bytes(8, "little") + b"\x00" * 40)
        r = subprocess.run([*command("pin-monitor"), "replay", str(source), "--robot", "r8", "--rate", "0",
                            "--connect", endpoint], capture_output=True, text=True, timeout=60, check=False)
        time.sleep(0.3)
        sub.undeclare()
    finally:
        rec.close()
    assert r.returncode == 0, r.stderr
    assert "replayed 300 messages" in r.stdout and "UNFINISHED" in r.stdout, r.stdout
    assert got == list(range(300))


def test_replay_filters_and_rate(router: tuple[zenoh.Session, str], tmp_path: Path) -> None:
    session, endpoint = router
    source = tmp_path / "s.mcap"
    rec = SessionRecorder(source, metadata={}).start()
    t0 = time.time_ns()
    for i in range(100):
        for topic in ("heading", "state"):
            cls_body = Heading(robot_id="r1", seq=i, t_ns=t0, heading_x_rad=0.0, heading_y_rad=0.0,
                               deviation_rad=0.0, bevel_angle_rad=0.0)
            if topic == "heading":
                rec.submit_sample("pin/r1/heading", codec.encode(cls_body), t0 + i * 10_000_000)
            else:
                st = DeviceStatus(robot_id="r1", seq=i, t_ns=t0, state=DeviceState.IDLE, reason="x",
                                  abort_latched=False, depth_m=0.0, overruns=0, missed_can_cycles=0)
                rec.submit_sample("pin/r1/state", codec.encode(st), t0 + i * 10_000_000)
    rec.close()
    got: list[str] = []
    sub = session.declare_subscriber("pin/r1/*", lambda s: got.append(str(s.key_expr)))
    time.sleep(0.3)
    t = time.monotonic()
    r = subprocess.run([*command("pin-monitor"), "replay", str(source), "--rate", "0", "--exclude", "*/state",
                        "--start-offset", "0.5", "--connect", endpoint], capture_output=True, text=True, timeout=60,
                       check=False)
    elapsed = time.monotonic() - t
    time.sleep(0.3)
    sub.undeclare()
    assert r.returncode == 0, r.stderr
    assert set(got) == {"pin/r1/heading"} and len(got) == 50  # the second half, without the state key
    assert elapsed < 10  # flat out, not the recorded 1 s pace plus start-up ... (start-up dominates)


def test_converted_rrd_matches_the_mcap(tmp_path: Path, stack: Stack) -> None:
    _drive_insertion(stack, 0.02)
    time.sleep(2.5)
    assert stack.procs.stop("monitor") == 0
    rrd = tmp_path / "conv.rrd"
    r = subprocess.run([*command("pin-monitor"), "replay", str(stack.out / "session.mcap"), "--to-rrd", str(rrd)],
                       capture_output=True, text=True, timeout=120, check=False)
    assert r.returncode == 0, r.stderr
    by_topic, _ = _read(stack.out / "session.mcap")
    store = read_rrd(rrd)
    tips = rrd_table(store, "/world/r1/tip")
    assert tips.num_rows == len(by_topic["pin/r1/tip_pose"])
    z_mm = sorted(p[0][2] for p in tips.column("Points3D:positions").to_pylist())
    expected = sorted(b["pose"]["position"]["z"] * 1e3 for _t, _s, b in by_topic["pin/r1/tip_pose"])
    assert z_mm == pytest.approx(expected, abs=1e-3)
    states = rrd_table(store, "/state/r1")
    seen = [s[0] for s in states.column("StateChange:state").to_pylist()]
    assert seen[:4] == ["IDLE", "ARMING", "ARMED", "INSERTING"]


def test_device_info_goes_into_the_session_metadata(stack: Stack) -> None:
    time.sleep(0.5)
    assert stack.procs.stop("monitor") == 0
    _by_topic, meta = _read(stack.out / "session.mcap")
    info = meta["device/r1"]
    config = json.loads(info["config"])
    assert info["controller"] == "mpc" and config["robot_id"] == "r1"
    assert config["loop"]["period_s"] == SIM_STACK_PERIOD_MS / 1e3
    # which drives and which sensor moved and measured the needle: their identity objects, read by the device
    from sim.hardware import EMULATED_SERIALS

    nodes = {n["name"]: n for n in json.loads(info["can_nodes"])}
    assert {name: n["serial"] for name, n in nodes.items()} == {
        "rail drive": EMULATED_SERIALS[1], "rotation drive": EMULATED_SERIALS[2], "F/T sensor": EMULATED_SERIALS[3]}
    assert nodes["rail drive"]["product_code"] == 0x402 and nodes["rail drive"]["node_id"] == 1


@pytest.mark.rerun_view
def test_stale_telemetry_and_a_lost_device_raise_alarms(stack: Stack) -> None:
    time.sleep(0.5)
    device = stack.procs.procs["device"]
    device.send_signal(signal.SIGSTOP)  # hung: telemetry stops, liveliness ends after the lease (0.75 s)
    try:
        time.sleep(2.0)
    finally:
        device.send_signal(signal.SIGCONT)
    time.sleep(0.5)
    stack.procs.procs["device"].kill()
    time.sleep(0.5)
    assert stack.procs.stop("monitor") == 0
    by_topic, _ = _read(stack.out / "session.mcap")
    alarms = [b["detail"] for _t, _s, b in by_topic["monitor/events"] if b["kind"] == "alarm"]
    assert any("telemetry STALE" in a for a in alarms)
    assert any("LOST" in a for a in alarms)
    store = read_rrd(stack.out / "session.rrd")
    texts = rrd_table(store, "/events")
    assert any("ALARM" in t[0] and "STALE" in t[0] for t in texts.column("TextLog:text").to_pylist())
    last = fleet_tables(store)[-1]
    assert "| r1 | **LOST** (last " in last, last  # the killed device's row, not its last state


def _stop_device_and_read(stack: Stack) -> tuple[list[dict], list[dict]]:
    """SIGINT the device (an orderly stop), then stop the station: the device's events and the station's."""
    assert stack.procs.stop("device") == 0
    wait_for(lambda: any(f"device r1 {end}" in stack.procs.log("monitor") for end in ("offline", "LOST")), 10,
             "the station's verdict on the device's end")
    assert stack.procs.stop("monitor") == 0
    by_topic, _ = _read(stack.out / "session.mcap")
    return [b for _t, _s, b in by_topic["pin/r1/events"]], [b for _t, _s, b in by_topic["monitor/events"]]


def test_a_device_stopped_with_its_drives_off_is_recorded_offline_not_lost(stack: Stack) -> None:
    """An orderly stop in IDLE: the device's last event announces it (DEVICE_SHUTDOWN, the drives off),
    so the end of its liveliness token that follows is recorded as the device going offline, with no
    alarm. (Killed or hung, a device is LOST: the kill and SIGSTOP tests.)"""
    op = Operator(stack.session, issuer=STATION_ID)
    try:
        assert op.wait_for_device("r1", 10)
    finally:
        op.close()
    device_events, station_events = _stop_device_and_read(stack)
    last = device_events[-1]
    assert (last["kind"], last["reason_code"], last["state"]) == ("info", "DEVICE_SHUTDOWN", "IDLE"), device_events
    assert last["detail"].startswith("shutting down (SIGINT on the device) in IDLE: the drives are off")
    offline = [e for e in station_events if e["kind"] == "device" and "offline" in e["detail"]]
    assert [e["detail"] for e in offline] == [f"device r1 offline, as it announced: {last['detail']}"]
    assert [e["detail"] for e in station_events if e["kind"] == "alarm"] == []


def test_a_device_stopped_while_armed_is_still_an_alarm_that_quotes_its_announcement(stack: Stack) -> None:
    """An orderly stop with the drives enabled: the device aborts (the drives stopped), announces its
    stop in ABORTED, and its end stays an alarm for the station, one that says what the device said."""
    _drive_insertion(stack, depth_m=None)
    device_events, station_events = _stop_device_and_read(stack)
    last = device_events[-1]
    assert (last["kind"], last["reason_code"], last["state"]) == ("info", "DEVICE_SHUTDOWN", "ABORTED"), device_events
    assert "the drives were sent a stop" in last["detail"]
    alarms = [e["detail"] for e in station_events if e["kind"] == "alarm"]
    assert alarms == [f"device r1 LOST (liveliness token gone) after its announcement: {last['detail']}"]
    assert not any(e["kind"] == "device" and "offline" in e["detail"] for e in station_events)


def test_split_by_size_keeps_every_message(procs: Procs, router: tuple[zenoh.Session, str], tmp_path: Path) -> None:
    session, endpoint = router
    out = tmp_path / "split"
    procs.start("m", [*command("pin-monitor"), "record", "--robot", "r1", "--out", str(out), "--no-rrd",
                      "--split-mb", "0.2", "--connect", endpoint])
    procs.ready("m", lambda: liveliness_present(session, "pin/*/alive/monitor/*"), 30, "the monitor")
    pub = session.declare_publisher("pin/r1/heading", congestion_control=zenoh.CongestionControl.BLOCK)
    n = 6000
    for i in range(n):
        pub.put(codec.encode(Heading(robot_id="r1", seq=i, t_ns=time.time_ns(), heading_x_rad=i * 1e-6,
                                     heading_y_rad=0.0, deviation_rad=0.0, bevel_angle_rad=0.0)))
        if i % 500 == 0:
            time.sleep(0.01)
    time.sleep(1.0)
    assert procs.stop("m") == 0
    parts = sorted(out.glob("session-*.mcap"))
    assert len(parts) >= 2
    seqs = []
    for part in parts:
        by_topic, meta = _read(part)
        assert "session" in meta and "summary" in meta
        seqs += [s for _t, s, _b in by_topic.get("pin/r1/heading", [])]
    assert seqs == list(range(n))


def test_web_viewer_listens_on_loopback_only(procs: Procs, router: tuple[zenoh.Session, str], tmp_path: Path) -> None:
    session, endpoint = router
    web_port = free_port()
    procs.start("m", [*command("pin-monitor"), "record", "--robot", "r1", "--out", str(tmp_path / "w"),
                      "--serve-web", str(web_port), "--connect", endpoint])
    procs.ready("m", lambda: liveliness_present(session, "pin/*/alive/monitor/*"), 60, "the monitor")

    def listeners() -> dict[int, str]:
        found = {}
        for table in ("/proc/net/tcp", "/proc/net/tcp6"):
            if not os.path.exists(table):
                continue
            for line in Path(table).read_text().splitlines()[1:]:
                local, state = line.split()[1], line.split()[3]
                if state == "0A":  # LISTEN
                    addr, port = local.split(":")
                    found[int(port, 16)] = addr
        return found

    wait_for(lambda: web_port in listeners(), 30, "the web viewer port")
    addr = listeners()[web_port]
    assert addr in ("0100007F", "00000000000000000000000001000000"), f"bound to {addr}, not 127.0.0.1"
    assert procs.stop("m") == 0
    assert "web viewer on http://127.0.0.1" in procs.log("m")
