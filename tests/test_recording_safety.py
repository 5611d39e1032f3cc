"""The station never loses a session silently (issue 12): a failed recording stops the insertion.

Real files on real, small file systems (a tmpfs mounted for the test), real Zenoh sessions and, for
the full disk, the three real processes.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import signal
import subprocess
import threading
import time
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader

from bench.stack import (
    STATION_ID,
    Procs,
    States,
    command,
    free_port,
    liveliness_present,
    start_stack,
    wait_for,
    zenoh_config,
)
from monitor.operator import Operator
from monitor.station import CLOSE_STEP_S, Station
from protocol import codec
from protocol.messages import CommandKind, DeviceState, Heading
from tests.conftest import READY_WAIT_S, accepted

#: a device's FAULT on a missed deadline while the host stole from a test is no verdict (tests/conftest.py, no_verdict)
pytestmark = pytest.mark.host_deadlines


@pytest.fixture()
def tiny_disk(tmp_path: Path) -> Iterator[Path]:
    """A 4 MB tmpfs, filled to leave about 192 kB: a recording fills it within seconds."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root (CI has it)")
    mount = tmp_path / "disk"
    mount.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(mount)], check=True, timeout=10)
    try:
        (mount / "filler").write_bytes(b"\0" * (4 * 1024 * 1024 - 192 * 1024))
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False, timeout=10)


def _log_time(line: str) -> float:
    stamp = line[:23]  # logging's asctime: 2026-12-16 05:06:03,228
    return datetime.strptime(stamp, "%Y-%m-%d %H:%M:%S,%f").timestamp()


def test_a_full_disk_alarms_holds_the_device_refuses_arm_and_exits_non_zero(tiny_disk: Path, tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zenoh_config(mode="router", listen=(endpoint,))) as router:
        procs = Procs(tmp_path)
        states = States(router)
        try:
            # the stack's own monitor records onto the tiny disk (no preflight: it is meant to fill up)
            start_stack(procs, router, endpoint, tiny_disk / "session", monitor=False)
            procs.start("monitor", [*command("pin-monitor"), "record", "--robot", "r1", "--out",
                                    str(tiny_disk / "session"), "--station", STATION_ID, "--min-free-mb", "0",
                                    "--no-rrd", "--connect", endpoint])
            procs.ready("monitor", lambda: liveliness_present(router, f"pin/r1/alive/monitor/{STATION_ID}"), 30,
                        "the monitor")
            op = Operator(router, issuer=STATION_ID)
            assert op.wait_for_device("r1", 10)
            assert accepted(op.send_ready("r1", CommandKind.ARM, wait_ready_s=READY_WAIT_S))
            wait_for(lambda: bool(states.samples) and states.last.state is DeviceState.ARMED, 10, "ARMED")
            monitor = procs.procs["monitor"]
            monitor.wait(timeout=120)  # it fills the disk and stops by itself
            log = procs.log("monitor")
            assert monitor.returncode == 4, log
            failed = next(line for line in log.splitlines() if "RECORDING FAILED" in line and "ALARM" in line)
            assert "No space left on device" in failed and str(tiny_disk / "session" / "session.mcap") in failed
            held = next(m for _t, m in states.samples if m.state is DeviceState.HOLD)
            assert held.reason_code.value == "MONITOR_LOST"
            assert held.t_ns / 1e9 - _log_time(failed) < 1.0  # the device held within 1 s of the alarm
            final = [line for line in log.splitlines() if line.startswith("pin-monitor: RECORDING FAILED")]
            assert final and "No space left on device" in final[0] and "session.mcap" in final[0]  # the exit says so
            assert op.send("r1", CommandKind.RESET).ok
            refused = op.send("r1", CommandKind.ARM)
            assert refused.ack is not None and not refused.ack.accepted and "not connected" in refused.ack.detail
            op.close()
        finally:
            states.close()
            procs.stop_all()
    fixed = tmp_path / "fixed.mcap"
    r = subprocess.run([*command("pin-monitor"), "recover", str(tiny_disk / "session" / "session.mcap"), "--out",
                        str(fixed)], capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 0, r.stdout + r.stderr
    with open(fixed, "rb") as f:
        count = sum(1 for _ in make_reader(f).iter_messages(topics=["pin/r1/state"]))
    assert count > 10, r.stdout  # what was flushed before the disk filled is there


@pytest.fixture()
def router() -> Iterator[tuple[zenoh.Session, str]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zenoh_config(mode="router", listen=(endpoint,))) as session:
        yield session, endpoint


def _heading(seq: int, t0: int, step_ns: int = 1_000_000) -> bytes:
    return codec.encode(Heading(robot_id="r1", seq=seq, t_ns=t0 + seq * step_ns, heading_x_rad=0.0,
                                heading_y_rad=0.0, deviation_rad=0.0, bevel_angle_rad=0.0))


def test_a_writer_killed_by_an_injected_exception_withdraws_the_token_and_leaves_a_readable_file(
        router: tuple[zenoh.Session, str], tmp_path: Path) -> None:
    session, endpoint = router
    with zenoh.open(zenoh_config(mode="client", connect=(endpoint,))) as client:
        station = Station(client, robot="r1", out_dir=tmp_path, monitor_id="s1", metadata={}, rrd=False)
        real = station.recorder._handle
        seen = [0]

        def failing(item: tuple) -> None:
            seen[0] += 1
            if seen[0] == 200:
                raise RuntimeError("injected writer fault")
            real(item)

        station.recorder._handle = failing  # type: ignore[method-assign]
        station.start()
        wait_for(lambda: liveliness_present(session, "pin/r1/alive/monitor/s1"), 10, "the station's token")
        pub = session.declare_publisher("pin/r1/heading")
        t0 = time.time_ns()
        for i in range(400):
            pub.put(_heading(i, t0))
            time.sleep(0.001)
        wait_for(station.failed.is_set, 5, "the station to notice")
        t_failed = time.monotonic()
        wait_for(lambda: not liveliness_present(session, "pin/r1/alive/monitor/s1"), 5, "the token withdrawn")
        assert time.monotonic() - t_failed < 1.0
        assert "injected writer fault" in station.failure
        summary = station.close()
    assert summary.error is not None and summary.dropped > 0  # what came after the failure is counted
    with open(summary.path, "rb") as f:  # finished on the failure: indexed and readable as it is
        reader = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        events = [json.loads(m.data)["detail"] for _s, _c, m in reader.iter_messages(topics=["monitor/events"])]
    assert "injected writer fault" in meta["summary"]["recorder_error"]
    assert any("recording failed" in e for e in events)


def test_a_close_whose_zenoh_step_hangs_still_finishes_the_file_in_bounded_time_and_names_the_step(
        router: tuple[zenoh.Session, str], tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    session, endpoint = router
    release = threading.Event()
    with zenoh.open(zenoh_config(mode="client", connect=(endpoint,))) as client:
        station = Station(client, robot="r1", out_dir=tmp_path, monitor_id="s1", metadata={}, rrd=False).start()
        wait_for(lambda: liveliness_present(session, "pin/r1/alive/monitor/s1"), 10, "the station's token")
        pub = session.declare_publisher("pin/r1/heading")
        t0 = time.time_ns()
        for i in range(200):
            pub.put(_heading(i, t0))
        wait_for(lambda: station.recorder.stats.get("pin/r1/heading") is not None
                 and station.recorder.stats["pin/r1/heading"].count == 200, 10, "every sample recorded")
        real = station._token

        class Hung:
            """A token whose undeclare never returns until released (a Zenoh call stuck on a dead link)."""

            def undeclare(self) -> None:
                release.wait(30.0)

        station._token = Hung()  # type: ignore[assignment]
        t_close = time.monotonic()
        with caplog.at_level(logging.ERROR, logger="monitor.station"):
            summary = station.close()
        took_s = time.monotonic() - t_close
        release.set()
        real.undeclare()
    assert took_s < CLOSE_STEP_S + 2.0, took_s  # without the bound: 30 s, the hang's length
    assert any("withdrawing the liveliness token did not finish" in r.getMessage() for r in caplog.records)
    with open(summary.path, "rb") as f:  # finished and indexed
        reader = make_reader(f)
        assert reader.get_summary() is not None
        count = sum(1 for _ in reader.iter_messages(topics=["pin/r1/heading"]))
        events = [json.loads(m.data)["detail"] for _s, _c, m in reader.iter_messages(topics=["monitor/events"])]
    assert count == 200 and "recording stopped" in events


def test_a_viewer_that_never_reads_costs_the_recording_nothing(router: tuple[zenoh.Session, str],
                                                              tmp_path: Path) -> None:
    session, endpoint = router
    with zenoh.open(zenoh_config(mode="client", connect=(endpoint,))) as client:
        station = Station(client, robot="r1", out_dir=tmp_path, monitor_id="s1", metadata={}, rrd=True)
        assert station.viewer is not None and station.viewer.pid is not None
        os.kill(station.viewer.pid, signal.SIGSTOP)  # the view's process stalled for good
        station.start()
        wait_for(lambda: liveliness_present(session, "pin/r1/alive/monitor/s1"), 10, "the station's token")
        pub = session.declare_publisher("pin/r1/heading")
        t0 = time.time_ns()
        n = 5000
        for i in range(n):
            pub.put(_heading(i, t0, step_ns=40_000_000))  # each one due at the view's 30 Hz: none left out
            if i % 50 == 0:
                station.alarm(f"alarm {i}")  # alarms and events, too, reach a stalled view without blocking
                time.sleep(0.002)
        wait_for(lambda: station.recorder.stats.get("pin/r1/heading") is not None
                 and station.recorder.stats["pin/r1/heading"].count == n, 20, "every sample recorded")
        os.kill(station.viewer.pid, signal.SIGCONT)
        summary = station.close()
    assert summary.per_key["pin/r1/heading"].count == n and summary.per_key["pin/r1/heading"].gaps == 0
    assert summary.dropped == 0 and station.viewer.dropped > 0  # the view dropped (counted), the record did not


def test_recording_twice_into_one_folder_never_touches_the_first_file(router: tuple[zenoh.Session, str],
                                                                     tmp_path: Path) -> None:
    _session, endpoint = router
    out = tmp_path / "same"
    argv = [*command("pin-monitor"), "record", "--robot", "r1", "--out", str(out), "--no-rrd", "--duration-s", "1",
            "--min-free-mb", "0", "--connect", endpoint]
    assert subprocess.run(argv, capture_output=True, timeout=60, check=False).returncode == 0
    first = (out / "session.mcap").read_bytes()
    assert oct((out / "session.mcap").stat().st_mode & 0o777) in ("0o640", "0o600")  # not world-readable
    r = subprocess.run(argv, capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 0, r.stderr
    assert hashlib.sha256((out / "session.mcap").read_bytes()).digest() == hashlib.sha256(first).digest()
    assert (out / "session.2.mcap").exists() and "session.2.mcap" in r.stderr


@pytest.mark.parametrize(("flags", "message"), [
    (["--split-s", "0"], "--split-s 0.0: at least 1"),
    (["--split-mb", "-1"], "--split-mb -1.0: at least 0.1"),
    (["--min-free-mb", "1e12"], "below --min-free-mb"),
    (["--intake-rt-priority", "120"], "--intake-rt-priority 120: from 0 to 99"),
    (["--gil-switch-interval-ms", "50"], "--gil-switch-interval-ms 50: from 0.05 to 5"),
    (["--view-3d-rate-hz", "0"], "--view-rate-hz and --view-3d-rate-hz: above 0, at most 500"),
    (["--stop-drain-s", "-1"], "--stop-drain-s -1: from 0 to 600"),
])
def test_bad_recording_options_fail_at_start_with_the_option_named(tmp_path: Path, flags: list[str],
                                                                   message: str) -> None:
    r = subprocess.run([*command("pin-monitor"), "record", "--robot", "r1", "--out", str(tmp_path / "x"), *flags,
                        "--connect", "tcp/127.0.0.1:1"], capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 4 and message in r.stderr, r.stderr
    assert not (tmp_path / "x").exists() or not any((tmp_path / "x").iterdir())


def test_an_unwritable_out_is_a_clear_error(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    r = subprocess.run([*command("pin-monitor"), "record", "--robot", "r1", "--out", str(blocker / "sub"),
                        "--min-free-mb", "0", "--connect", f"tcp/127.0.0.1:{free_port()}", "--duration-s", "1"],
                       capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 4 and "cannot record into" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert re.search(r"Not a directory|File exists", r.stderr)



def _session_with_chunks(path: Path, n: int = 3000) -> None:
    from monitor.recorder import SessionRecorder

    rec = SessionRecorder(path, metadata={"robots": "r1"}, chunk_size=4096, fsync_period_s=None).start()
    t0 = time.time_ns()
    for i in range(n):
        rec.submit_sample("pin/r1/heading", _heading(i, t0), t0 + i * 1_000_000)
    rec.close()


def _middle_chunk(path: Path) -> tuple[int, int]:
    """(offset, messages) of the middle chunk of an MCAP file, by its framing and message indexes."""
    from mcap.records import Chunk, MessageIndex
    from mcap.stream_reader import StreamReader

    found: list[list[int]] = []
    with open(path, "rb") as f:
        offset = f.tell()
        for record in StreamReader(f, emit_chunks=True).records:
            if isinstance(record, Chunk):
                found.append([offset, 0])
            elif isinstance(record, MessageIndex) and found:
                found[-1][1] += len(record.records)
            offset = f.tell()
    chunk_offset, count = found[len(found) // 2]
    return chunk_offset, count


def test_a_corrupt_chunk_is_a_clear_error_for_info_and_replay_and_recover_keeps_every_other_chunk(
        tmp_path: Path) -> None:
    path = tmp_path / "session.mcap"
    _session_with_chunks(path)
    offset, in_chunk = _middle_chunk(path)
    data = bytearray(path.read_bytes())
    inside = offset + 1 + 8 + 8 + 8 + 8 + 4 + 4 + len("zstd") + 8 + 40  # into the chunk's compressed records
    for i in range(inside, inside + 16):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))
    r = subprocess.run([*command("pin-monitor"), "info", str(path)], capture_output=True, text=True, timeout=60,
                       check=False)
    assert r.returncode == 3 and "not a readable PIN session near byte" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr
    r = subprocess.run([*command("pin-monitor"), "replay", str(path), "--to-rrd", str(tmp_path / "x.rrd")],
                       capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode != 0 and "Traceback" not in r.stderr, r.stderr
    from monitor.errors import RecordingError
    from monitor.replay import session_records

    with pytest.raises(RecordingError, match="not a readable session near byte"):  # what replay reads with
        list(session_records(path, 0.0))
    fixed = tmp_path / "fixed.mcap"
    r = subprocess.run([*command("pin-monitor"), "recover", str(path), "--out", str(fixed)], capture_output=True,
                       text=True, timeout=60, check=False)
    assert r.returncode == 5, r.stdout + r.stderr  # the documented status for "partial"
    assert f"LOST a damaged chunk at byte {offset}: {in_chunk} messages" in r.stdout
    with open(fixed, "rb") as f:
        seqs = [json.loads(m.data)["seq"] for _s, _c, m in make_reader(f, validate_crcs=True).iter_messages(
            topics=["pin/r1/heading"])]
    assert len(seqs) == 3000 - in_chunk and len(set(seqs)) == len(seqs)  # every other chunk, whole
    assert not list(tmp_path.glob(".*.partial"))  # no half-written output left behind


def test_recover_into_an_unwritable_place_leaves_nothing(tmp_path: Path) -> None:
    path = tmp_path / "session.mcap"
    _session_with_chunks(path, n=100)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    r = subprocess.run([*command("pin-monitor"), "recover", str(path), "--out", str(blocker / "fixed.mcap")],
                       capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 3 and "cannot write" in r.stderr and "Traceback" not in r.stderr, r.stderr


def _finished_session(path: Path, *, state: str, x_mm: float, alarm: bool) -> None:
    from monitor.recorder import SessionRecorder
    from protocol.messages import DeviceStatus, Pose, Time, TipPose, Vector3

    rec = SessionRecorder(path, metadata={"robots": "r1", "started_utc": f"2026-12-16T0{path.stem[-1]}:00:00"},
                          fsync_period_s=None).start()
    t0 = time.time_ns()
    for i in range(50):
        t = t0 + i * 10_000_000
        rec.submit_sample("pin/r1/state", codec.encode(DeviceStatus(
            robot_id="r1", seq=i, t_ns=t, state=DeviceState.INSERTING if i < 49 else DeviceState(state),
            reason="x", abort_latched=False, depth_m=0.05, overruns=0, missed_can_cycles=0)), t)
        rec.submit_sample("pin/r1/tip_pose", codec.encode(TipPose(
            robot_id="r1", seq=i, t_ns=t, timestamp=Time.from_ns(t), pose=Pose(position=Vector3(x=x_mm * 1e-3,
                                                                                                z=0.05)),
            depth_m=0.05, target_depth_m=0.05, lateral_error_m=abs(x_mm) * 1e-3, source="imaging")), t)
    if alarm:
        from monitor.records import MonitorEventKind

        rec.submit_event(MonitorEventKind.ALARM, "r1: telemetry STALE")
    rec.close()


def test_sessions_lists_every_recording_from_its_summary_and_flags_the_ones_to_recover(tmp_path: Path) -> None:
    _finished_session(tmp_path / "a" / "session1.mcap", state="TARGET_REACHED", x_mm=0.12, alarm=False)
    _finished_session(tmp_path / "b" / "session2.mcap", state="ABORTED", x_mm=-0.5, alarm=True)
    whole = (tmp_path / "b" / "session2.mcap").read_bytes()
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "session3.mcap").write_bytes(whole[: len(whole) * 2 // 3])  # a killed writer's file
    r = subprocess.run([*command("pin-monitor"), "sessions", str(tmp_path), "--json"], capture_output=True, text=True,
                       timeout=60, check=False)
    assert r.returncode == 0, r.stderr
    rows = {Path(row["path"]).name: row for row in json.loads(r.stdout)}
    assert rows["session1.mcap"]["status"] == "ok" and rows["session1.mcap"]["final_state"] == {"r1": "TARGET_REACHED"}
    assert rows["session1.mcap"]["final_tip_error_mm"]["r1"][0] == pytest.approx(0.12)
    assert rows["session1.mcap"]["alarms"] == 0 and rows["session1.mcap"]["gaps"] == 0
    assert rows["session1.mcap"]["messages"] == 100 and rows["session1.mcap"]["duration_s"] == pytest.approx(0.49)
    assert rows["session2.mcap"]["final_state"] == {"r1": "ABORTED"} and rows["session2.mcap"]["alarms"] == 1
    assert rows["session3.mcap"]["status"] == "needs recover"
    text = subprocess.run([*command("pin-monitor"), "sessions", str(tmp_path)], capture_output=True, text=True,
                          timeout=60, check=False).stdout
    assert "3 session file(s)" in text and "needs recover" in text and "r1:TARGET_REACHED" in text


def test_info_reads_a_large_session_in_bounded_memory(tmp_path: Path) -> None:
    """300 MB of incompressible messages: info's peak memory stays within a few chunks of the interpreter's
    own (unbounded, it grew by the file's size: bench.info_memory)."""
    from bench.info_memory import measure, write

    path = tmp_path / "big.mcap"
    write(path, 0.3)
    _took, base_mb, _ = measure([*command("pin-monitor"), "--help"])
    _took, info_mb, code = measure([*command("pin-monitor"), "info", str(path), "--events", "0"])
    assert code == 0
    assert path.stat().st_size > 250e6 and info_mb - base_mb < 60, (base_mb, info_mb)  # a few chunks, not the file
