"""One station, several robots (issue 15, on one host): the fleet view, each robot's link figures with
its clock offset measured, and aborts that reach one robot or every robot, each confirmed by its own
acknowledgement. Real processes over real Zenoh; the recording read back with the mcap reader and the
view with Rerun's own reader."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader

from bench.fleet import EMULATOR
from monitor.operator import Operator
from monitor.viewer import LOST, OFFLINE, FleetRow, RerunViewer, fleet_markdown
from protocol import codec
from protocol.messages import CommandKind, DeviceState, DeviceStatus
from tests.conftest import (
    FLEET_DEVICE_ARGS,
    READY_WAIT_S,
    STATION_ID,
    Procs,
    accepted,
    command,
    fleet_tables,
    liveliness_present,
    read_rrd,
    start_stack,
    wait_for,
)

#: a device's FAULT on a missed deadline while the host stole from a test is no verdict (tests/conftest.py, no_verdict)
pytestmark = pytest.mark.host_deadlines


def _read(path: Path) -> tuple[dict[str, list[tuple[int, dict]]], dict[str, dict[str, str]]]:
    messages: dict[str, list[tuple[int, dict]]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        for _s, channel, message in reader.iter_messages(log_time_order=True):
            messages.setdefault(channel.topic, []).append((message.sequence, json.loads(message.data)))
    return messages, meta


def test_a_station_shows_and_records_each_robot_of_a_fleet(procs: Procs, router: tuple[zenoh.Session, str],
                                                           tmp_path: Path) -> None:
    session, endpoint = router
    out = tmp_path / "fleet"
    procs.start("monitor", [*command("pin-monitor"), "record", "--robot", "*", "--out", str(out), "--connect",
                            endpoint, "--station", "fleet"])
    procs.ready("monitor", lambda: liveliness_present(session, "pin/*/alive/monitor/*"), 30, "the monitor")
    first = subprocess.Popen([sys.executable, "-c", EMULATOR, endpoint, "e1", "200", "6", "20"],
                             stdout=subprocess.PIPE, text=True)
    time.sleep(3.0)  # a second robot appears mid-session: it joins the view and the recording
    second = subprocess.Popen([sys.executable, "-c", EMULATOR, endpoint, "e2", "200", "3", "20"],
                              stdout=subprocess.PIPE, text=True)
    sent = {}
    for p in (first, second):
        stdout, _ = p.communicate(timeout=60)
        report = json.loads(stdout.strip().splitlines()[-1])
        sent.update({r: report["sent_per_key"] for r in report["robots"]})
    time.sleep(1.5)  # one more round of link figures
    procs.stop("monitor")
    messages, meta = _read(out / "session.mcap")
    for robot, per_key in sent.items():
        for key, n in per_key.items():
            seqs = [s for s, _ in messages[f"pin/{robot}/{key}"]]
            assert seqs == list(range(n)), f"{robot}/{key}: {len(seqs)} of {n}, gaps"
        links = [b for _, b in messages[f"monitor/{robot}/link"]]
        assert len(links) >= 2 and all(b["robot_id"] == robot for b in links)
        last = [b for b in links if b["latency_p50_ms"] is not None][-1]
        assert 0.0 < last["latency_p50_ms"] <= last["latency_p99_ms"] < 100.0
        assert last["clock_offset_ms"] is not None and abs(last["clock_offset_ms"]) < 5.0  # one host: one clock
        assert last["clock_uncertainty_ms"] is not None and last["gaps"] == 0
        assert links[-1]["messages"] == sum(per_key.values())
    assert json.loads(meta["summary"]["keys"])["pin/e2/tip_pose"]["gaps"] == 0
    # the Foxglove 3D scene at the fleet's 3D rate (15 Hz per robot, not the plots' 30): 6 s of e1
    assert 10 * 6 < len(messages["foxglove/e1/scene"]) <= 15 * 6 + 2
    # the fleet table in the Rerun view lists both robots, read back with Rerun's reader
    text = " ".join(fleet_tables(read_rrd(out / "session.rrd")))
    assert "| ready to start |" in text
    # the table as the session ended: the emulated robots had gone, with no announcement of an orderly stop
    assert all(f"| {r} | **LOST** (last INSERTING) | - |" in text for r in ("e1", "e2")), text
    info = subprocess.run([*command("pin-monitor"), "info", str(out / "session.mcap"), "--events", "0"],
                          capture_output=True, text=True, timeout=60, check=True)
    assert "link e1 (the station's last figures): latency p50" in info.stdout and "link e2" in info.stdout


def test_aborting_one_robot_leaves_the_other_inserting_and_abort_all_confirms_each(
        procs: Procs, router: tuple[zenoh.Session, str], tmp_path: Path) -> None:
    session, endpoint = router
    out = tmp_path / "two"
    procs.start("monitor", [*command("pin-monitor"), "record", "--robot", "*", "--out", str(out), "--no-rrd",
                            "--connect", endpoint, "--station", STATION_ID])
    procs.ready("monitor", lambda: liveliness_present(session, "pin/*/alive/monitor/*"), 30, "the fleet station")
    for robot in ("r1", "r2"):
        start_stack(procs, session, endpoint, out, robot=robot, monitor=False, tag=f"-{robot}",
                    device_args=FLEET_DEVICE_ARGS)
    states: dict[str, list[DeviceStatus]] = {"r1": [], "r2": []}
    subs = [session.declare_subscriber(f"pin/{r}/state", lambda s, r=r: states[r].append(
        codec.decode(DeviceStatus, s.payload.to_bytes()))) for r in states]
    op = Operator(session, issuer=STATION_ID)
    try:
        for robot in states:
            assert op.wait_for_device(robot, timeout_s=10)
            assert accepted(op.send_ready(robot, CommandKind.ARM, wait_ready_s=READY_WAIT_S))
        wait_for(lambda: all(s and s[-1].state is DeviceState.ARMED for s in states.values()), 10, "both ARMED")
        for robot in states:
            assert accepted(op.send_ready(robot, CommandKind.INSERT, target_depth_m=0.06, wait_ready_s=READY_WAIT_S))
        wait_for(lambda: all(s[-1].depth_m > 0.005 for s in states.values()), 20, "both inserting")
        one = subprocess.run([*command("pin-monitor"), "abort", "--robot", "r1", "--connect", endpoint, "--station",
                              STATION_ID], capture_output=True, text=True, timeout=60, check=False)
        assert one.returncode == 0 and "abort -> r1: accepted" in one.stdout
        wait_for(lambda: states["r1"][-1].state is DeviceState.ABORTED, 5, "r1 ABORTED")
        depth_r2 = states["r2"][-1].depth_m
        time.sleep(1.0)
        assert states["r2"][-1].state is DeviceState.INSERTING and states["r2"][-1].depth_m > depth_r2 + 1e-3
        every = subprocess.run([*command("pin-monitor"), "abort", "--robot", "*", "--connect", endpoint, "--station",
                                STATION_ID], capture_output=True, text=True, timeout=60, check=False)
        assert every.returncode == 0, every.stdout + every.stderr
        assert "abort -> r1: accepted" in every.stdout and "abort -> r2: accepted" in every.stdout
        assert "aborted 2 of 2 robots" in every.stdout
        wait_for(lambda: states["r2"][-1].state is DeviceState.ABORTED, 5, "r2 ABORTED")
    finally:
        for sub in subs:
            sub.undeclare()
        op.close()


def test_zenoh_namespaces_keep_two_wards_apart_under_pin_key_layout(procs: Procs, router: tuple[zenoh.Session, str],
                                                                   tmp_path: Path) -> None:
    """Zenoh's ``namespace`` prefixes every key of a session on the wire (``ward-a/pin/r1/...``) while the
    application keeps PIN's layout: two wards on one router, each with a robot called r1 and a station
    recording '*', see only their own ward's r1."""
    _session, endpoint = router
    rates = {"ward-a": 200, "ward-b": 100}
    for ward in rates:
        conf = tmp_path / f"{ward}.json5"
        conf.write_text(json.dumps({"mode": "client", "connect": {"endpoints": [endpoint]}, "namespace": ward,
                                    "scouting": {"multicast": {"enabled": False}}}))
        procs.start(f"station-{ward}", [*command("pin-monitor"), "record", "--robot", "*", "--out",
                                        str(tmp_path / ward), "--no-rrd", "--zenoh-config", str(conf), "--station",
                                        f"st-{ward}"])
    for ward in rates:
        wait_for(lambda ward=ward: "recording" in procs.log(f"station-{ward}"), 30, f"the station of {ward}")
    time.sleep(1.0)
    emulators = {ward: subprocess.Popen([sys.executable, "-c", EMULATOR, endpoint, "r1", str(rate), "3", "10", ward],
                                        stdout=subprocess.PIPE, text=True) for ward, rate in rates.items()}
    for p in emulators.values():
        p.communicate(timeout=60)
        assert p.returncode == 0
    time.sleep(1.0)
    for ward, rate in rates.items():
        procs.stop(f"station-{ward}")
        messages, _meta = _read(tmp_path / ward / "session.mcap")
        assert {t for t in messages if t.startswith("pin/")} == {f"pin/r1/{k}" for k in (
            "tip_pose", "wrench", "heading", "state", "controller", "events")}  # PIN's keys, unprefixed
        assert [s for s, _ in messages["pin/r1/tip_pose"]] == list(range(3 * rate))  # its own ward's r1 alone
        assert any("device r1 online" in b["detail"] for _, b in messages["monitor/events"])  # liveliness too
        assert [b for _, b in messages["monitor/r1/link"]][-1]["clock_offset_ms"] is not None  # and queries


def test_the_fleet_table_says_which_robot_may_start_and_why_another_may_not() -> None:
    rows = {"r1": FleetRow(state="IDLE", not_ready="no heartbeat from rail drive | F/T sensor"),
            "r2": FleetRow(state="INSERTING", depth_mm=12.0), "r3": FleetRow()}
    lines = fleet_markdown(rows, focus="r2").splitlines()
    assert lines[2].startswith("| r1 | IDLE | **no**: no heartbeat from rail drive / F/T sensor | - |")  # one cell
    assert lines[3].startswith("| **r2** (focus) | INSERTING | yes | 12.0 |")
    assert lines[4].startswith("| r3 | - | - |")  # nothing heard from it yet: no verdict
    assert all(line.count("|") == lines[0].count("|") for line in lines)


def test_a_robot_whose_token_went_is_shown_offline_or_lost_with_its_last_state_as_history(tmp_path: Path) -> None:
    """A robot whose liveliness token went is not shown as still inserting, nor as ready to start: LOST
    (no announcement: a crash, a hang, a cut link) or offline (an orderly stop with the drives off),
    with the state it was last in; when its token comes back, its row is its status again. One whose
    telemetry stopped while its token is there is STALE."""
    rows = {"r1": FleetRow(state="INSERTING", depth_mm=31.0, presence=LOST),
            "r2": FleetRow(state="IDLE", presence=OFFLINE), "r3": FleetRow(state="INSERTING", stale=True),
            "r4": FleetRow(state="INSERTING", stale=True, presence=LOST)}
    lines = fleet_markdown(rows, focus=None).splitlines()
    assert lines[2].startswith("| r1 | **LOST** (last INSERTING) | - | 31.0 |")
    assert lines[3].startswith("| r2 | offline (last IDLE) | - |")
    assert lines[4].startswith("| r3 | **STALE** (last INSERTING) | - |")  # its token there, its telemetry not
    assert lines[5].startswith("| r4 | **LOST** (last INSERTING) | - |")  # the token's end says more
    viewer = RerunViewer(tmp_path / "v.rrd", recording_id="t")
    for i, (robot, state) in enumerate((("r1", DeviceState.INSERTING), ("r2", DeviceState.IDLE),
                                        ("r3", DeviceState.IDLE))):
        viewer.submit(f"pin/{robot}/state", DeviceStatus(robot_id=robot, seq=i, t_ns=time.time_ns(), state=state,
                                                         reason="x", abort_latched=False, depth_m=0.03, overruns=0,
                                                         missed_can_cycles=0))
    viewer.presence("r1", LOST)
    viewer.presence("r2", OFFLINE)
    viewer.presence("r3", OFFLINE)
    viewer.presence("r3", None)  # it came back
    viewer.stale("r2", True)
    viewer.stale("r2", False)  # its telemetry flowed again: its presence still says it went
    viewer.close()
    last = fleet_tables(read_rrd(tmp_path / "v.rrd"))[-1]
    assert "| r1 | **LOST** (last INSERTING) | - |" in last and "| r2 | offline (last IDLE) | - |" in last, last
    assert "| r3 | IDLE | yes |" in last, last
