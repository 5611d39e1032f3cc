"""The README's main job, end to end: ``pin-sim demo`` runs sim, device and monitor as three real
processes over real Zenoh and real CAN frames; the recording is read back with the mcap library's
reader and Rerun's own reader, never with the project's code."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import time
from pathlib import Path

import jsonschema
import pyarrow as pa
import pytest
import zenoh
from mcap.reader import make_reader

from bench.stack import (
    SIM_STACK_PERIOD_MS,  # the demo's default period too (sim/cli.py)
    States,
    faulted_on_a_deadline,
    inject,
    wait_for,
)
from protocol import can_frames as cf
from protocol.messages import DeviceState
from sim.demo import faults_in
from tests.conftest import (
    command,
    demo_passed,
    fleet_tables,
    free_port,
    processes_with,
    read_rrd,
    rrd_table,
    unless_stolen,
    zenoh_config,
)
from tests.peers import CHROMIUM_ARGS, chromium, foxglove_schemas

KEYS = {f"pin/r1/{t}" for t in ("tip_pose", "wrench", "heading", "state", "controller", "events", "imaging",
                                 "sim_truth")}
DEPTH_MM = 60.0


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> tuple[subprocess.CompletedProcess[str], Path, str]:
    """One demo, as the quick start runs it. A demo whose device faulted on a deadline while the host
    stole from it is run again (tests/conftest.py, unless_stolen); its pass rate on this machine is
    `bench.demo_runs`'."""
    base = tmp_path_factory.mktemp("demo")

    def once(k: int) -> tuple[subprocess.CompletedProcess[str], Path, str]:
        out = base / ("session" if k == 0 else f"session-{k + 1}")
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        result = subprocess.run([*command("pin-sim"), "demo", "--out", str(out), "--endpoint", endpoint,
                                 "--depth-mm", f"{DEPTH_MM:g}"], capture_output=True, text=True, timeout=180,
                                stdin=subprocess.DEVNULL, check=False)
        return result, out, endpoint

    ran, attempts = unless_stolen(once, lambda r: demo_passed(r[0]),
                                  lambda r: faulted_on_a_deadline(r[1] / "device.log"))
    # shown with a failing test's report (its captured set-up output)
    print("demo attempts: " + "; ".join(f"exit {a.result[0].returncode} at {a.steal_share:.1%} steal"
                                        if a.result is not None else str(a) for a in attempts))
    return ran


def test_demo_exits_zero_and_prints_the_summary(demo) -> None:  # noqa: ANN001
    result, out, endpoint = demo
    assert result.returncode == 0, result.stdout + result.stderr
    assert f"Zenoh router on {endpoint}" in result.stdout
    assert "TARGET_REACHED" in result.stdout
    assert "final tip error (device estimate)" in result.stdout and "largest lateral error" in result.stdout
    assert "true tip error (sim truth)" in result.stdout
    for key in KEYS:
        assert key in result.stdout
    assert str(out) in result.stdout
    assert f"report: {out / 'session.html'}" in result.stdout and (out / "session.html").stat().st_size > 50_000
    assert processes_with(endpoint) == [], "a demo process was left running"


def test_the_demo_judges_its_device_by_the_faults_in_the_recording(demo) -> None:  # noqa: ANN001
    """The demo reads its own recording back (``pin-monitor info``, whose JSON it keeps in
    ``session-info.json``: the same as ``--json`` prints) and fails on any fault of the device, also one
    after the target: this run's has none. A state change into FAULT added to its events in the format the
    station records is found, and so is a FAULT on the state key that no event names; an alarm that names
    FAULT is not one, nor is another robot's fault."""
    _result, out, _ = demo
    info = subprocess.run([*command("pin-monitor"), "info", str(out / "session.mcap"), "--json"],
                          capture_output=True, text=True, timeout=60, check=True)
    summary = json.loads((out / "session-info.json").read_text())
    assert summary == json.loads(info.stdout)
    assert any("state_change: INSERTING -> TARGET_REACHED" in e for e in summary["events"])
    assert "FAULT" not in summary["states_visited"]["r1"]
    assert faults_in(summary) == []
    last = float(summary["events"][-1].split(" ", 1)[0])
    noise = [f"{last + 0.5:.3f} [r1] alarm: device r1 LOST (a FAULT may follow)",
             f"{last + 0.55:.3f} [r2] state_change: INSERTING -> FAULT: tip 2.10 mm off the line"]
    assert faults_in(dict(summary, events=summary["events"] + noise)) == []
    fault = f"{last + 0.6:.3f} [r1] state_change: TARGET_REACHED -> FAULT: no PDO 0x181 for 10 periods"
    assert faults_in(dict(summary, events=summary["events"] + noise + [fault])) == [
        "TARGET_REACHED -> FAULT: no PDO 0x181 for 10 periods"]
    on_state_key = dict(summary, states_visited={"r1": [*summary["states_visited"]["r1"], "FAULT"]})
    assert faults_in(on_state_key) == ["FAULT on the device's state key (no event names it)"]


def test_the_demo_records_its_device_going_offline_as_announced_not_as_lost(demo) -> None:  # noqa: ANN001
    """The demo stops its device in IDLE (SIGINT) before the station: the device announces the stop as
    its last event, and the station records the end of its token as that, not as a lost device, and
    shows it so in the view's fleet table."""
    _result, out, _ = demo
    events = json.loads((out / "session-info.json").read_text())["events"]
    assert not [e for e in events if "device r1 LOST" in e], events
    offline = [e for e in events if "[monitor] device: device r1 offline, as it announced: shutting down" in e]
    assert len(offline) == 1 and "in IDLE: the drives are off" in offline[0], events
    device_last = [e for e in events if "[r1]" in e][-1]
    assert "info: shutting down (SIGINT on the device) in IDLE" in device_last, events
    # and the view's fleet table (through the view's own process) shows it so, read with Rerun's reader
    last = fleet_tables(read_rrd(out / "session.rrd"))[-1]
    assert "| r1 | offline (last IDLE) | - |" in last, last


def _read(path: Path) -> tuple[dict, dict[str, list], dict[str, dict[str, str]]]:
    channels: dict[str, dict] = {}
    messages: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None  # finished, indexed file
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.topic not in channels:
                assert schema is not None and schema.encoding == "jsonschema"
                assert channel.message_encoding == "json"
                channels[channel.topic] = {"schema": json.loads(schema.data), "name": schema.name}
            messages.setdefault(channel.topic, []).append((message.sequence, json.loads(message.data)))
    return channels, messages, metadata


def test_recording_has_every_key_without_gaps_and_valid_messages(demo) -> None:  # noqa: ANN001
    _result, out, _ = demo
    channels, messages, metadata = _read(out / "session.mcap")
    assert KEYS <= set(channels)
    assert channels["pin/r1/tip_pose"]["name"] == "foxglove.PoseInFrame"
    for topic, msgs in messages.items():
        seqs = [s for s, _ in msgs]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), f"gap or reorder on {topic}"
        validator = jsonschema.Draft202012Validator(channels[topic]["schema"])
        for _seq, body in msgs:
            validator.validate(body)
        if topic in KEYS:
            assert all(body["seq"] == seq for seq, body in msgs)
    periodic = [len(messages[f"pin/r1/{t}"]) for t in ("tip_pose", "wrench", "heading", "state", "controller")]
    # every key every period, over at least 3 s of the session
    assert min(periodic) > 3.0 / (SIM_STACK_PERIOD_MS / 1e3) and max(periodic) - min(periodic) <= 5
    assert metadata["session"]["robots"] == "r1" and "versions" in metadata["session"]
    assert all(v["gaps"] == 0 for v in json.loads(metadata["summary"]["keys"]).values())


def test_the_tip_reached_the_target(demo) -> None:  # noqa: ANN001
    _result, out, _ = demo
    _channels, messages, _ = _read(out / "session.mcap")
    states = [b["state"] for _, b in messages["pin/r1/state"]]
    assert "TARGET_REACHED" in states and "FAULT" not in states
    at_target = [b for _, b in messages["pin/r1/tip_pose"] if b["target_depth_m"] is not None]
    last = at_target[-1]
    assert last["target_depth_m"] == pytest.approx(DEPTH_MM / 1e3)
    assert last["pose"]["position"]["z"] == pytest.approx(DEPTH_MM / 1e3, abs=5e-5)
    assert last["source"] == "imaging"
    # Scored against the plant's truth, which the sim records and the device never sees. One run is one
    # draw: the same seed in real time gave 0.022-0.056 mm at rest in 20 runs of `bench.demo_runs` and
    # 0.110 mm in one CI run with no late period (AMD EPYC), and the realistic study puts the MPC at
    # 60 mm at mean 0.069, p95 0.122, max 0.143 mm over 30 seeds (docs/study/realistic.json). The bound
    # is that max: a regression of the mean is the study's to find, a broken loop this test's.
    truth = [b for _, b in messages["pin/r1/sim_truth"]]
    assert truth[-1]["rail_speed_m_s"] == 0.0 and truth[-1]["tip_m"]["z"] == pytest.approx(DEPTH_MM / 1e3, abs=5e-5)

    def lateral_mm(t: dict) -> float:
        return math.hypot(t["tip_m"]["x"] - t["target_m"]["x"], t["tip_m"]["y"] - t["target_m"]["y"]) * 1e3

    assert lateral_mm(truth[-1]) < 0.15
    assert max(lateral_mm(t) for t in truth) < 0.9
    # the device's estimate at rest agrees with the truth: `bench.estimator_accuracy` (realistic, MPC)
    # puts it at p50 0.050, p95 0.096, max 0.114 mm at rest; the CI run above, 0.031 mm
    p = last["pose"]["position"]
    assert math.hypot(p["x"] - truth[-1]["tip_m"]["x"], p["y"] - truth[-1]["tip_m"]["y"]) * 1e3 < 0.12
    events = [b["detail"] for _, b in messages["pin/r1/events"]]
    assert any("INSERTING -> TARGET_REACHED" in e for e in events)


def test_foxglove_channels_match_foxglove_schemas_and_the_recording(demo) -> None:  # noqa: ANN001
    """Foxglove opens the session with the needle in 3D: its well-known messages are in the file under
    Foxglove's names, valid against Foxglove's own published schemas, and say what the telemetry says."""
    _result, out, _ = demo
    channels, messages, _ = _read(out / "session.mcap")
    official = foxglove_schemas()
    expected = {"foxglove/r1/scene": "foxglove.SceneUpdate", "foxglove/tf": "foxglove.FrameTransforms",
                "foxglove/log": "foxglove.Log"}
    assert {t: channels[t]["name"] for t in expected} == expected
    for topic, name in expected.items():
        validator = jsonschema.Draft7Validator(official[name])
        for _seq, body in messages[topic]:
            validator.validate(body)
    tips = [b for _, b in messages["pin/r1/tip_pose"]]
    scenes = [b["entities"][0] for _, b in messages["foxglove/r1/scene"]]
    duration_s = (tips[-1]["t_ns"] - tips[0]["t_ns"]) / 1e9
    assert 20 * duration_s < len(scenes) < 31 * duration_s + 2  # decimated to the view rate (30 Hz)
    by_time = {b["t_ns"]: b for b in tips}
    for entity in scenes[:: max(1, len(scenes) // 20)]:  # the tip sphere is the tip pose of that instant
        stamp = entity["timestamp"]["sec"] * 1_000_000_000 + entity["timestamp"]["nsec"]
        tip = by_time[stamp]["pose"]["position"]
        sphere = entity["spheres"][0]["pose"]["position"]
        assert (sphere["x"], sphere["y"], sphere["z"]) == (tip["x"], tip["y"], tip["z"])
        assert entity["lines"][0]["points"][-1] == {"x": tip["x"], "y": tip["y"], "z": max(tip["z"], 0.0)}
        assert entity["frame_id"] == "r1/template"
    last = scenes[-1]
    assert last["spheres"][1]["pose"]["position"]["z"] == pytest.approx(DEPTH_MM / 1e3)  # the target
    assert {"key": "white_sphere", "value": "true tip (sim truth)"} in last["metadata"]
    transforms = [t for _, b in messages["foxglove/tf"] for t in b["transforms"]]
    assert {(t["parent_frame_id"], t["child_frame_id"]) for t in transforms} == {("world", "r1/template")}
    assert len(transforms) >= duration_s  # repeated every second, so a seek finds one
    logs = [b for _, b in messages["foxglove/log"]]
    assert any("state TARGET_REACHED" in b["message"] and b["level"] == 2 for b in logs)
    assert any(b["name"] == "pin.monitor" and "recording" in b["message"] for b in logs)


def test_the_session_report_opens_in_chromium_and_states_what_the_mcap_holds(demo, tmp_path: Path) -> None:  # noqa: ANN001
    """``pin-monitor report``: one self-contained HTML file, opened in a real headless Chromium with no
    network; no console errors, a screenshot, and the headline figures equal to what the mcap reader
    finds in the file (computed here, not by the report's code)."""
    from playwright.sync_api import sync_playwright

    _result, out, _ = demo
    html_path = tmp_path / "report.html"
    done = subprocess.run([*command("pin-monitor"), "report", str(out / "session.mcap"), "--out", str(html_path)],
                          capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    page_html = html_path.read_text()
    assert not any(ref in page_html for ref in ('src="http', "src='http", 'href="http', "url(http", "@import"))
    _channels, messages, _ = _read(out / "session.mcap")
    tips = [b for _, b in messages["pin/r1/tip_pose"] if b["target_depth_m"] is not None]
    status = [b for _, b in messages["pin/r1/state"] if b.get("target_m")][-1]
    goal = status["target_m"]
    last = tips[-1]["pose"]["position"]
    final_mm = math.hypot(last["x"] - goal["x"], last["y"] - goal["y"]) * 1e3
    truth = messages["pin/r1/sim_truth"][-1][1]
    true_mm = math.hypot(truth["tip_m"]["x"] - truth["target_m"]["x"],
                         truth["tip_m"]["y"] - truth["target_m"]["y"]) * 1e3
    solves = sorted(b["compute_time_s"] * 1e3 for _, b in messages["pin/r1/controller"] if b["status"] == "ok")
    p99 = solves[math.ceil(0.99 * len(solves)) - 1]
    events = len(messages["pin/r1/events"]) + len(messages["monitor/events"])
    alarms = sum(1 for _, b in messages["pin/r1/events"] if b["kind"] == "alarm") + sum(
        1 for _, b in messages["monitor/events"] if b["kind"] in ("alarm", "gap", "reject"))
    problems: list[str] = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=chromium(), args=list(CHROMIUM_ARGS))
        try:
            page = browser.new_page(viewport={"width": 1200, "height": 900})
            page.on("console", lambda m: problems.append(f"console {m.type}: {m.text}") if m.type in (
                "error", "warning") else None)
            page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
            page.on("request", lambda r: None if r.url.startswith("file:") else problems.append(f"request: {r.url}"))
            page.goto(html_path.as_uri())
            shot = tmp_path / "report.png"
            page.screenshot(path=str(shot), full_page=True)

            def text(element_id: str) -> str:
                return page.inner_text(f"#{element_id}")

            assert float(text("final-lateral-mm-r1")) == pytest.approx(final_mm, abs=0.0006)
            assert float(text("true-final-lateral-mm-r1")) == pytest.approx(true_mm, abs=0.0006)
            assert "within tolerance" in text("outcome-r1")
            assert float(text("solve-p99-ms-r1")) == pytest.approx(p99, abs=0.0006)
            assert text("states-visited-r1").startswith("IDLE > ARMING > ARMED > INSERTING > TARGET_REACHED")
            assert int(text("events-count")) == events and int(text("alarms-count")) == alarms
            assert int(text("messages")) == sum(len(v) for k, v in messages.items() if not k.startswith("foxglove/"))
            for fig in ("lateral", "path", "heading", "wrench", "effort", "solve", "states"):
                box = page.locator(f"#fig-{fig}-r1 svg").bounding_box()
                assert box is not None and box["width"] > 200 and box["height"] > 50, fig
            assert page.locator("#events tr").count() == events + 1
        finally:
            browser.close()
    assert problems == []
    assert shot.stat().st_size > 50_000  # a full page of figures, not a blank one

    # A folder of sessions: one table, a link to each session's own report.
    folder = tmp_path / "station"
    folder.mkdir()
    (folder / "a.mcap").write_bytes((out / "session.mcap").read_bytes())
    (folder / "broken.mcap").write_bytes((out / "session.mcap").read_bytes()[:5000])
    done = subprocess.run([*command("pin-monitor"), "report", str(folder)], capture_output=True, text=True,
                          timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    index = (folder / "index.html").read_text()
    assert 'href="a.html"' in index and (folder / "a.html").exists() and "needs recover" in index
    assert '<span id="session-count">2</span>' in index


def test_rrd_matches_the_recording(demo) -> None:  # noqa: ANN001
    _result, out, _ = demo
    _channels, messages, _ = _read(out / "session.mcap")
    store = read_rrd(out / "session.rrd")
    tips = rrd_table(store, "/world/r1/tip")
    assert tips.num_rows > 50  # decimated to 30 Hz over several seconds
    times = tips.column("device_time").cast(pa.int64()).to_pylist()
    positions = tips.column("Points3D:positions").to_pylist()
    last_i = max(range(len(times)), key=lambda i: times[i])
    z_mm = positions[last_i][0][2]
    final_depth_mm = messages["pin/r1/tip_pose"][-1][1]["pose"]["position"]["z"] * 1e3
    assert z_mm == pytest.approx(final_depth_mm, abs=0.5)
    texts = rrd_table(store, "/events")
    joined = " ".join(t[0] for t in texts.column("TextLog:text").to_pylist())
    assert "TARGET_REACHED" in joined


def _start_demo(out: Path, depth_mm: float, *, stderr: int) -> tuple[subprocess.Popen[str], str]:
    """A demo on an endpoint of its own, in a process group of its own (a failed test kills it whole)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen([*command("pin-sim"), "demo", "--out", str(out), "--endpoint", endpoint,
                             "--depth-mm", f"{depth_mm:g}"], stdout=subprocess.PIPE, stderr=stderr, text=True,
                            stdin=subprocess.DEVNULL, start_new_session=True)
    return proc, endpoint


def test_ctrl_c_mid_insertion_stops_all_three_and_leaves_a_readable_recording(tmp_path: Path) -> None:
    out = tmp_path / "interrupted"
    proc, endpoint = _start_demo(out, 90, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 60
        assert proc.stdout is not None
        for line in proc.stdout:
            if "inserting to 90 mm" in line:
                break
            assert time.monotonic() < deadline, "insertion did not start"
        # Any other Zenoh peer that connects to the demo's endpoint sees the session's keys.
        seen: dict[str, int] = {}
        depth_seen = [0.0]

        def on_sample(s: zenoh.Sample) -> None:
            seen[str(s.key_expr)] = 1
            if str(s.key_expr) == "pin/r1/tip_pose":
                depth_seen[0] = json.loads(s.payload.to_bytes())["depth_m"]

        with zenoh.open(zenoh_config(mode="peer", connect=(endpoint,))) as peer:
            sub = peer.declare_subscriber("pin/r1/*", on_sample)
            time.sleep(1.0)
            # interrupt part-way, once the needle is in (not after a fixed time: a slower machine is slower)
            until = time.monotonic() + 30
            while depth_seen[0] < 0.006 and time.monotonic() < until:
                time.sleep(0.02)
            sub.undeclare()
        assert {"pin/r1/tip_pose", "pin/r1/wrench", "pin/r1/state", "pin/r1/imaging"} <= set(seen)
        # What a terminal does on Ctrl-C: SIGINT to the whole foreground process group.
        os.killpg(proc.pid, signal.SIGINT)
        rest, _ = proc.communicate(timeout=40)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, rest
    assert "interrupted" in rest
    assert processes_with(endpoint) == []
    _channels, messages, metadata = _read(out / "session.mcap")
    assert "summary" in metadata
    states = [b["state"] for _, b in messages["pin/r1/state"]]
    assert "INSERTING" in states and "TARGET_REACHED" not in states
    depth = messages["pin/r1/tip_pose"][-1][1]["depth_m"]
    assert 0.005 < depth < 0.09  # stopped part-way
    assert math.isfinite(depth)


def test_a_demo_whose_device_faults_after_its_target_exits_one(tmp_path: Path) -> None:
    """The insertion reaches its target, then the rail drive falls silent (the sim's fault injection, from
    a peer on the demo's router) before the demo resets the device: the device faults on its CAN watchdog,
    and the demo, which read its recording back, exits 1 and names that fault (it exited 0 before)."""
    out = tmp_path / "late-fault"
    proc, endpoint = _start_demo(out, 30, stderr=subprocess.PIPE)
    try:
        with zenoh.open(zenoh_config(mode="peer", connect=(endpoint,))) as peer:
            states = States(peer)
            wait_for(lambda: states.first(DeviceState.TARGET_REACHED, 0.0) is not None, 120,
                     "the insertion reaching its target")
            # the demo's reset comes as a new command process, half a second or more after this
            inject(peer, cf.RAIL_NODE, "silent")
            states.close()
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 1, stdout + stderr
    assert "r1: TARGET_REACHED" in stdout  # the insertion's own command had succeeded
    assert "the device faulted during the session: TARGET_REACHED -> FAULT: CAN: no PDO 0x181" in stderr
    _channels, messages, _metadata = _read(out / "session.mcap")
    states = [b["state"] for _, b in messages["pin/r1/state"]]
    assert states.index("FAULT") > states.index("TARGET_REACHED")
    assert processes_with(endpoint) == []
