"""The station's hot path: samples handed over in batches, bounded per sample, and the view's gate.

Real parts: the recorder writes a real MCAP file read back with the mcap reader; the view writes a
real .rrd read back with Rerun's reader; the intake test goes through a real Zenoh session.
"""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import zenoh
from mcap.reader import make_reader

from bench.stack import zenoh_config
from monitor.foxglove import FoxgloveScene
from monitor.recorder import SessionRecorder
from monitor.station import Station
from monitor.viewer import RerunViewer
from protocol import codec, keys
from protocol.messages import (
    DeviceState,
    DeviceStatus,
    Event,
    EventKind,
    Heading,
    Pose,
    ReasonCode,
    Time,
    TipPose,
    Vector3,
)
from tests.conftest import liveliness_present, read_rrd, rrd_table, wait_for


def _heading(robot: str, seq: int, t_ns: int) -> bytes:
    return codec.encode(Heading(robot_id=robot, seq=seq, t_ns=t_ns, heading_x_rad=0.0, heading_y_rad=0.0,
                                deviation_rad=0.0, bevel_angle_rad=0.0))


def _started(client: zenoh.Session, session: zenoh.Session, out: Path, *, robot: str, rrd: bool) -> Station:
    """A station on ``client`` (no Foxglove channels), once ``session`` sees its token and its
    subscription had time to reach the router."""
    station = Station(client, robot=robot, out_dir=out, monitor_id="s1", metadata={}, rrd=rrd, foxglove=False).start()
    wait_for(lambda: liveliness_present(session, f"pin/{robot}/alive/monitor/s1"), 10, "the station's token")
    time.sleep(0.5)
    return station


def test_a_close_far_behind_writes_for_its_drain_time_then_records_the_rest_as_gaps(tmp_path: Path) -> None:
    rec = SessionRecorder(tmp_path / "s.mcap", metadata={})
    t0 = time.time_ns()
    n = 200_000  # the queue's bound: seconds of writing on this machine kind
    for k in range(0, n, 1000):  # in the intake's batches
        rec.submit_samples([("pin/r1/heading", _heading("r1", i, t0 + i), t0 + i) for i in range(k, k + 1000)])
    rec.start()
    t_close = time.monotonic()
    summary = rec.close(drain_s=0.1)
    took_s = time.monotonic() - t_close
    written = summary.per_key["pin/r1/heading"].count
    assert summary.dropped_at_stop > 0 and written + summary.dropped_at_stop == n  # nothing unaccounted
    assert summary.per_key["pin/r1/heading"].gaps == summary.dropped_at_stop
    assert took_s < 0.1 + 2.0, took_s  # the drain, one batch past it and the file's end
    with open(summary.path, "rb") as f:  # finished: indexed, every written sample and the gap there
        reader = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        count = sum(1 for _ in reader.iter_messages(topics=["pin/r1/heading"]))
        gaps = [json.loads(m.data) for _s, _c, m in reader.iter_messages(topics=["monitor/events"])
                if json.loads(m.data)["kind"] == "gap"]
    assert count == written and meta["summary"]["dropped_at_stop"] == str(summary.dropped_at_stop)
    assert [g["detail"].split()[0] for g in gaps] == [str(summary.dropped_at_stop)]
    assert "still queued at the stop" in gaps[0]["detail"]


def test_a_failing_foxglove_derivation_stops_alone_and_every_message_is_still_recorded(tmp_path: Path,
                                                                                       caplog) -> None:  # noqa: ANN001
    class Broken(FoxgloveScene):
        calls = 0  # this scene's, counted on the instance

        def feed(self, msg):  # noqa: ANN001, ANN201
            self.calls += 1
            if self.calls > 3:
                raise ValueError("a scene bug")
            return super().feed(msg)

    scene = Broken(rate_hz=30.0)
    rec = SessionRecorder(tmp_path / "s.mcap", metadata={}, foxglove=scene).start()
    t0 = time.time_ns()
    rec.submit_samples([("pin/r1/heading", _heading("r1", i, t0 + i * 2_000_000), t0 + i * 2_000_000)
                        for i in range(50)])
    summary = rec.close()
    assert summary.messages == 50 and summary.per_key["pin/r1/heading"].gaps == 0
    assert scene.calls == 4  # derivation stopped at its first failure, the writer did not
    assert caplog.text.count("deriving Foxglove's messages failed") == 1
    with open(summary.path, "rb") as f:
        topics = [c.topic for _s, c, _m in make_reader(f).iter_messages()]
    assert topics.count("pin/r1/heading") == 50 and topics.count("foxglove/tf") == 1  # derived before the bug


def test_a_batch_past_the_bound_keeps_what_fits_and_counts_the_rest_per_key(tmp_path: Path) -> None:
    rec = SessionRecorder(tmp_path / "s.mcap", metadata={}, max_queue=100)
    t0 = time.time_ns()
    # not started: nothing drains, so the bound is exact
    rec.submit_samples([("pin/r1/heading", _heading("r1", i, t0 + i), t0) for i in range(60)])
    rec.submit_samples([("pin/r2/heading", _heading("r2", i, t0 + i), t0) for i in range(60)])
    assert rec.backlog == 100 and rec.robot_backlog("r1") == 60 and rec.robot_backlog("r2") == 40
    rec.start()
    summary = rec.close()
    assert summary.per_key["pin/r1/heading"].count == 60
    assert summary.per_key["pin/r2/heading"].count == 40 and summary.dropped == 20
    assert summary.per_key["pin/r2/heading"].gaps == 20  # the dropped ones are gaps of their key
    assert rec.backlog == 0 and rec.robot_backlog("r1") == 0 and rec.robot_backlog("r2") == 0
    with open(summary.path, "rb") as f:
        gaps = [json.loads(m.data) for _s, _c, m in make_reader(f).iter_messages(topics=["monitor/events"])
                if json.loads(m.data)["kind"] == "gap"]
    assert [(g["key"], g["detail"].split()[0]) for g in gaps] == [("pin/r2/heading", "20")]


def test_the_view_leaves_out_telemetry_past_its_rate_but_never_a_state_change_or_an_event(tmp_path: Path) -> None:
    viewer = RerunViewer(tmp_path / "v.rrd", recording_id="t", rate_hz=10.0)  # one every 100 ms per robot
    t0 = time.time_ns()
    for i in range(500):  # 1 s of 500 Hz headings: 10 are due
        t = t0 + i * 2_000_000
        viewer.submit("pin/r1/heading", Heading(robot_id="r1", seq=i, t_ns=t, heading_x_rad=0.0, heading_y_rad=0.0,
                                                deviation_rad=0.01 * i, bevel_angle_rad=0.0))
    for i in range(500):
        t = t0 + i * 2_000_000
        state = DeviceState.INSERTING if i < 250 else DeviceState.ABORTED  # one change, at 0.5 s
        viewer.submit("pin/r1/state", DeviceStatus(robot_id="r1", seq=i, t_ns=t, state=state, reason="x",
                                                   abort_latched=state is DeviceState.ABORTED, depth_m=0.05,
                                                   overruns=0, missed_can_cycles=0))
    for i in range(3):  # events a few ms apart: each one shown
        viewer.submit("pin/r1/events", Event(robot_id="r1", seq=i, t_ns=t0 + i * 1_000_000, kind=EventKind.INFO,
                                             state=DeviceState.INSERTING, detail=f"event {i}"))
    viewer.close()
    assert viewer.dropped == 0
    store = read_rrd(tmp_path / "v.rrd")
    headings = rrd_table(store, "/telemetry/heading_deg/r1")
    assert headings.num_rows == 10
    states = rrd_table(store, "/state/r1").column("StateChange:state").to_pylist()
    assert [s for s in states if s] == [["INSERTING"], ["ABORTED"]]
    texts = " ".join(str(t) for t in rrd_table(store, "/events").column("TextLog:text").to_pylist())
    assert all(f"event {i}" in texts for i in range(3))


def test_the_plots_take_every_row_at_the_views_rate_and_the_3d_scene_its_own(tmp_path: Path) -> None:
    viewer = RerunViewer(tmp_path / "v.rrd", recording_id="t", rate_hz=30.0, scene_rate_hz=10.0)
    t0 = time.time_ns()
    for i in range(1000):  # 2 s of 500 Hz tip poses: 60 rows for the plots, 20 frames of the 3D scene
        viewer.submit("pin/r1/tip_pose", TipPose(robot_id="r1", seq=i, t_ns=t0 + i * 2_000_000,
                                                 timestamp=Time.from_ns(t0), pose=Pose(position=Vector3(z=0.01)),
                                                 depth_m=0.01, lateral_error_m=0.0, source="encoders"))
    viewer.close()
    store = read_rrd(tmp_path / "v.rrd")
    assert 59 <= rrd_table(store, "/telemetry/lateral_error_mm/r1").num_rows <= 61
    assert 19 <= rrd_table(store, "/world/r1/needle").num_rows <= 21
    assert 19 <= rrd_table(store, "/world/r1/tip").num_rows <= 21


def test_the_intake_records_a_burst_in_order_and_its_arrival_after_its_sending(router: tuple[zenoh.Session, str],
                                                                                tmp_path: Path) -> None:
    session, endpoint = router
    with zenoh.open(zenoh_config(mode="client", connect=(endpoint,))) as client:
        station = _started(client, session, tmp_path, robot="*", rrd=False)
        pubs = {r: session.declare_publisher(f"pin/{r}/heading") for r in ("a", "b")}
        n = 3000
        for i in range(n):  # as fast as Zenoh takes them: the intake gets them in batches
            for r, pub in pubs.items():
                pub.put(_heading(r, i, time.time_ns()))
        wait_for(lambda: all(station.recorder.stats.get(f"pin/{r}/heading") is not None
                             and station.recorder.stats[f"pin/{r}/heading"].count == n for r in pubs),
                 30, "every sample recorded")
        summary = station.close()
    assert all(summary.per_key[f"pin/{r}/heading"].gaps == 0 for r in ("a", "b"))
    with open(summary.path, "rb") as f:
        for _s, channel, m in make_reader(f).iter_messages(topics=["pin/a/heading", "pin/b/heading"],
                                                           log_time_order=False):
            assert m.log_time >= m.publish_time, channel.topic  # stamped on arrival, after its t_ns
    assert station.recorder.backlog == 0


def test_a_view_process_that_dies_raises_one_alarm_and_the_recording_goes_on(router: tuple[zenoh.Session, str],
                                                                             tmp_path: Path) -> None:
    session, endpoint = router
    with zenoh.open(zenoh_config(mode="client", connect=(endpoint,))) as client:
        station = _started(client, session, tmp_path, robot="r1", rrd=True)
        pub = session.declare_publisher("pin/r1/heading")
        assert station.viewer is not None and station.viewer.pid is not None
        os.kill(station.viewer.pid, signal.SIGKILL)
        for i in range(200):
            pub.put(_heading("r1", i, time.time_ns()))
            time.sleep(0.005)
        wait_for(lambda: station.recorder.stats.get("pin/r1/heading") is not None
                 and station.recorder.stats["pin/r1/heading"].count == 200, 10, "every sample recorded")
        time.sleep(0.3)  # the watchdog's round
        t0 = time.monotonic()
        summary = station.close()
        assert time.monotonic() - t0 < 5.0  # no wait for a view that is gone
    assert summary.per_key["pin/r1/heading"].count == 200 and summary.per_key["pin/r1/heading"].gaps == 0
    with open(summary.path, "rb") as f:
        alarms = [json.loads(m.data)["detail"] for _s, _c, m in make_reader(f).iter_messages(topics=["monitor/events"])
                  if json.loads(m.data)["kind"] == "alarm"]
    assert len(alarms) == 1 and "Rerun view's process ended" in alarms[0] and "-9" in alarms[0]


def test_a_device_that_announced_its_stop_is_not_stale_while_it_winds_down(router: tuple[zenoh.Session, str],
                                                                           tmp_path: Path) -> None:
    """After a device's shutdown announcement its telemetry is meant to end: no STALE alarm while it
    winds down (here 1 s, twice the station's 0.5 s), and its token's end is the device going offline.
    The test's session plays the device: its token, its tip poses, its last event."""
    session, endpoint = router
    with zenoh.open(zenoh_config(mode="client", connect=(endpoint,))) as client:
        station = _started(client, session, tmp_path, robot="r1", rrd=False)
        token = session.liveliness().declare_token(keys.device_alive_key("r1"))
        wait_for(lambda: "r1" in station.devices, 10, "the station seeing the device")
        t0 = time.time_ns()
        for i in range(50):  # 0.5 s of tip poses
            session.put(keys.topic_key("r1", keys.Topic.TIP_POSE), codec.encode(TipPose(
                robot_id="r1", seq=i, t_ns=time.time_ns(), timestamp=Time.from_ns(t0),
                pose=Pose(position=Vector3(z=0.01)), depth_m=0.0, lateral_error_m=0.0, source="encoders")))
            time.sleep(0.01)
        session.put(keys.topic_key("r1", keys.Topic.EVENTS), codec.encode(Event(
            robot_id="r1", seq=0, t_ns=time.time_ns(), kind=EventKind.INFO, state=DeviceState.IDLE,
            detail="shutting down (SIGTERM on the device) in IDLE: the drives are off",
            reason_code=ReasonCode.DEVICE_SHUTDOWN)))
        time.sleep(1.0)  # no tip pose: stale by the station's 0.5 s, but announced
        token.undeclare()
        wait_for(lambda: "r1" not in station.devices, 10, "the token's end")
        summary = station.close()
    with open(summary.path, "rb") as f:
        events = [json.loads(m.data) for _s, _c, m in make_reader(f).iter_messages(topics=["monitor/events"])]
    assert [e["detail"] for e in events if e["kind"] == "alarm"] == [], events
    assert any(e["detail"].startswith("device r1 offline, as it announced: shutting down") for e in events), events
