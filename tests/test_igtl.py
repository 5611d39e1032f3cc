"""``pin-monitor igtl``, the 3D Slicer bridge, against implementations that are not PIN's: a peer on the
reference OpenIGTLink C++ library (tests/igtl_peer.cxx, compiled here) and pyigtl's client; during a
real insertion (sim, device and monitor as processes over Zenoh) and during ``pin-monitor replay``."""

from __future__ import annotations

import json
import math
import os
import pty
import re
import socket
import struct
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pyigtl
import pytest
import zenoh
from mcap.reader import make_reader

from bench.stack import port_open
from monitor.errors import ConfigError
from monitor.igtl import load_registration
from monitor.operator import Operator
from protocol import codec
from protocol.messages import CommandKind, DeviceState, DeviceStatus
from tests.conftest import READY_WAIT_S, STATION_ID, Procs, accepted, command, free_port, start_stack, wait_for
from tests.peers import igtl_example, igtl_peer

DEPTH_M = 0.05
#: A registration with a rotation (90 degrees about z) and a translation, so that a transposed or
#: inverted matrix anywhere shows.
REGISTRATION = np.array([[0.0, -1.0, 0.0, 10.0], [1.0, 0.0, 0.0, -20.0], [0.0, 0.0, 1.0, 30.0], [0, 0, 0, 1]])


#: a device's FAULT on a missed deadline while the host stole from a test is no verdict (tests/conftest.py, no_verdict)
pytestmark = pytest.mark.host_deadlines


@pytest.fixture(scope="module")
def peer() -> Path:
    return igtl_peer()


def _registration_file(tmp_path: Path) -> Path:
    path = tmp_path / "registration.json"
    path.write_text(json.dumps({"template_to_ras": REGISTRATION.tolist()}))
    return path


def _bridge(procs: Procs, endpoint: str, port: int, tmp_path: Path, *extra: str) -> None:
    procs.start("igtl", [*command("pin-monitor"), "igtl", "--robot", "r1", "--port", str(port), "--connect", endpoint,
                         "--registration", str(_registration_file(tmp_path)), "--station", STATION_ID, *extra])
    wait_for(lambda: "OpenIGTLink on 127.0.0.1" in procs.log("igtl"), 30, "the bridge")


def _recorded_tips(path: Path) -> dict[int, dict]:
    with open(path, "rb") as f:
        return {json.loads(m.data)["t_ns"]: json.loads(m.data)
                for _s, _c, m in make_reader(f).iter_messages(topics=["pin/r1/tip_pose"])}


def _expected_ras(tip: dict) -> np.ndarray:
    p = tip["pose"]["position"]
    return (REGISTRATION @ np.array([p["x"] * 1e3, p["y"] * 1e3, p["z"] * 1e3, 1.0]))[:3]


def _match(stamp_s: float, tips: dict[int, dict]) -> dict:
    """The recorded tip pose whose t_ns the message's timestamp carries (OpenIGTLink's stamp is 32.32
    fixed point, pyigtl's a float: equal within a microsecond)."""
    t_ns = min(tips, key=lambda t: abs(t - stamp_s * 1e9))
    assert abs(t_ns - stamp_s * 1e9) < 1e3, "no recorded tip pose has this message's timestamp"
    return tips[t_ns]


def test_slicer_peers_receive_the_recorded_tip_live_and_in_replay(procs: Procs, router: tuple[zenoh.Session, str],
                                                                 tmp_path: Path, peer: Path) -> None:
    session, endpoint = router
    port = free_port()
    start_stack(procs, session, endpoint, tmp_path / "session", monitor_args=("--no-rrd",))
    _bridge(procs, endpoint, port, tmp_path, "--polydata")
    live_out = tmp_path / "reference-live.jsonl"
    with open(live_out, "w") as out:
        receiver = subprocess.Popen([str(peer), "receive", "127.0.0.1", str(port), "60"], stdout=out)
    example_out = tmp_path / "example-receive-client.txt"
    with open(example_out, "w") as out:  # the library's own example client, unmodified
        example = subprocess.Popen([str(igtl_example("Receiver/ReceiveClient")), "127.0.0.1", str(port)], stdout=out,
                                   stderr=subprocess.STDOUT)
    op = Operator(session, issuer=STATION_ID)
    states: list[DeviceStatus] = []
    sub = session.declare_subscriber("pin/r1/state", lambda s: states.append(codec.decode(DeviceStatus,
                                                                                          s.payload.to_bytes())))
    try:
        assert op.wait_for_device("r1", timeout_s=10)
        assert accepted(op.send_ready("r1", CommandKind.ARM, wait_ready_s=READY_WAIT_S))
        wait_for(lambda: states and states[-1].state is DeviceState.ARMED, 10, "ARMED")
        assert accepted(op.send_ready("r1", CommandKind.INSERT, target_depth_m=DEPTH_M, wait_ready_s=READY_WAIT_S))
        wait_for(lambda: states[-1].state is DeviceState.TARGET_REACHED, 60, "TARGET_REACHED")
        time.sleep(1.5)  # the State string repeats once a second: the last one is out
    finally:
        sub.undeclare()
        op.close()
        for p in (receiver, example):
            p.terminate()
            p.wait(timeout=10)
    procs.stop("device")
    procs.stop("sim")
    procs.stop("monitor")
    recording = tmp_path / "session" / "session.mcap"
    tips = _recorded_tips(recording)
    got = [json.loads(line) for line in live_out.read_text().splitlines()]
    assert got and all(m["crc_ok"] for m in got)
    by_device: dict[str, list[dict]] = {}
    for m in got:
        by_device.setdefault(m["device"], []).append(m)
    assert {"NeedleTip", "NeedleBase", "Target", "State", "NeedleShape"} <= set(by_device)
    needle = by_device["NeedleTip"]
    span_s = (needle[-1]["sec"] + needle[-1]["nsec"] * 1e-9) - (needle[0]["sec"] + needle[0]["nsec"] * 1e-9)
    assert len(needle) <= 31 * span_s + 2  # decimated to 30 Hz
    for m in needle:  # the reference library's reading of each pose is the recorded tip, registered into RAS
        tip = _match(m["sec"] + m["nsec"] * 1e-9, tips)
        matrix = np.array(m["matrix"]).reshape(4, 4)
        assert np.allclose(matrix[:3, 3], _expected_ras(tip), atol=1e-3)
        assert np.allclose(matrix[:3, :3] @ matrix[:3, :3].T, np.eye(3), atol=1e-5)
        q = tip["pose"]["orientation"]  # the needle's axis: the rotated template z, registered
        axis = np.array([2 * (q["x"] * q["z"] + q["y"] * q["w"]), 2 * (q["y"] * q["z"] - q["x"] * q["w"]),
                         1 - 2 * (q["x"] ** 2 + q["y"] ** 2)])
        assert np.allclose(matrix[:3, 2], REGISTRATION[:3, :3] @ axis, atol=1e-5)
    assert np.allclose(np.array(by_device["NeedleBase"][-1]["matrix"]).reshape(4, 4), REGISTRATION, atol=1e-5)
    target = np.array(by_device["Target"][-1]["matrix"]).reshape(4, 4)
    assert np.allclose(target[:3, 3], (REGISTRATION @ [0.0, 0.0, DEPTH_M * 1e3, 1.0])[:3], atol=1e-3)
    strings = [m["string"] for m in by_device["State"]]
    assert any(s.startswith("INSERTING") for s in strings) and strings[-1].startswith("TARGET_REACHED")
    shape = by_device["NeedleShape"][-1]
    tip = _match(shape["sec"] + shape["nsec"] * 1e-9, tips)
    assert shape["lines"] == 1 and np.allclose(shape["points"][-1], _expected_ras(tip), atol=1e-3)
    assert np.allclose(shape["points"][0], REGISTRATION[:3, 3], atol=1e-3)  # from the entry point

    # The example ReceiveClient prints each message's stamp and, for a TRANSFORM whose CRC held, its
    # matrix (6 significant digits): every stamp carrying a tip pose shows that pose, registered.
    by_stamp = _example_transforms(example_out.read_text())
    assert len(by_stamp) > 20
    for stamp, matrices in by_stamp.items():
        expected = _expected_ras(_match(stamp, tips))
        assert any(np.allclose(m[:3, 3], expected, atol=2e-3) for m in matrices), stamp
    assert "String: TARGET_REACHED" in example_out.read_text()

    # The same bridge during `pin-monitor replay` of that recording, read by pyigtl's client.
    client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=port)
    try:
        wait_for(client.is_connected, 10, "pyigtl connected")
        replay = subprocess.run([*command("pin-monitor"), "replay", str(recording), "--rate", "1", "--connect",
                                 endpoint], capture_output=True, text=True, timeout=120, check=False)
        assert replay.returncode == 0, replay.stderr
        seen: list[pyigtl.TransformMessage] = []
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and len(seen) < 20:
            msg = client.wait_for_message("NeedleTip", timeout=0.5)
            if msg is not None:
                seen.append(msg)
    finally:
        client.stop()
    # replay ran before this loop read them: the newest pose of the session is what pyigtl holds
    assert seen, "no NeedleTip from the replay"
    for msg in seen:
        assert np.allclose(msg.matrix[:3, 3], _expected_ras(_match(msg.timestamp, tips)), atol=1e-3)


def test_a_slicer_target_moves_nothing_until_the_operator_confirms_it(
        procs: Procs, router: tuple[zenoh.Session, str], tmp_path: Path, peer: Path) -> None:
    session, endpoint = router
    start_stack(procs, session, endpoint, tmp_path / "session", monitor_args=("--no-rrd",))
    states: list[DeviceStatus] = []
    sub = session.declare_subscriber("pin/r1/state", lambda s: states.append(codec.decode(DeviceStatus,
                                                                                          s.payload.to_bytes())))
    op = Operator(session, issuer=STATION_ID)
    # a RAS point whose template-frame coordinates are x +1.5 mm, y -0.5 mm, depth 45 mm
    template_mm = np.array([1.5, -0.5, 45.0])
    ras = (REGISTRATION @ np.append(template_mm, 1.0))[:3]
    try:
        assert op.wait_for_device("r1", timeout_s=10)
        assert accepted(op.send_ready("r1", CommandKind.ARM, wait_ready_s=READY_WAIT_S))
        wait_for(lambda: states and states[-1].state is DeviceState.ARMED, 10, "ARMED")

        # 1. A bridge with no console: Slicer's target is shown, and nothing is sent.
        port = free_port()
        _bridge(procs, endpoint, port, tmp_path)
        sent = subprocess.run([str(peer), "target", "127.0.0.1", str(port), *map(str, ras), "transform"],
                              capture_output=True, text=True, timeout=30, check=False)
        assert sent.returncode == 0, sent.stderr
        wait_for(lambda: "Slicer proposes a target" in procs.log("igtl"), 5, "the proposal shown")
        log = procs.log("igtl")
        assert "x +1.50 mm, y -0.50 mm, depth 45.00 mm" in log and "no console here" in log
        time.sleep(1.5)
        assert states[-1].state is DeviceState.ARMED and states[-1].target_depth_m is None
        # The library's example tracker client streams its own TRANSFORM ("Tracker") at 20 Hz: not a
        # target, so nothing is proposed, let alone sent.
        proposals = procs.log("igtl").count("Slicer proposes a target")
        tracker = subprocess.Popen([str(igtl_example("Tracker/TrackerClient")), "127.0.0.1", str(port), "20"],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(2.0)
        tracker.kill()
        tracker.wait(timeout=10)
        assert procs.log("igtl").count("Slicer proposes a target") == proposals
        assert states[-1].state is DeviceState.ARMED and states[-1].target_depth_m is None
        procs.stop("igtl")
        ignored = re.search(r"(\d+) ignored \(not a PlannedTarget\)", procs.log("igtl"))
        assert ignored is not None and int(ignored.group(1)) >= 20  # the tracker's stream did arrive

        # 2. A bridge on a terminal: "y" too soon after the proposal is refused; "y" later inserts.
        master, slave = pty.openpty()
        port = free_port()
        bridge = subprocess.Popen([*command("pin-monitor"), "igtl", "--robot", "r1", "--port", str(port), "--connect",
                                   endpoint, "--registration", str(_registration_file(tmp_path)), "--station",
                                   STATION_ID], stdin=slave, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        os.close(slave)
        lines: list[str] = []
        reader = threading.Thread(target=lambda: lines.extend(iter(bridge.stdout.readline, b"")), daemon=True)
        reader.start()

        def said(text: str) -> bool:
            return any(text in line.decode(errors="replace") for line in list(lines))

        try:
            wait_for(lambda: port_open(port), 30, "the console bridge")
            sender = subprocess.Popen([str(peer), "target", "127.0.0.1", str(port), *map(str, ras), "point"])
            wait_for(lambda: said("Slicer proposes a target"), 10, "the proposal shown")
            os.write(master, b"y\n")  # within CONFIRM_SETTLE_S of the proposal: refused
            wait_for(lambda: said("not sent: the proposal changed"), 5, "the early confirmation refused")
            assert states[-1].state is DeviceState.ARMED
            assert sender.wait(timeout=30) == 0
            time.sleep(1.0)
            os.write(master, b"y\n")
            wait_for(lambda: states[-1].state in (DeviceState.INSERTING, DeviceState.TARGET_REACHED), 10,
                     "the confirmed insert")
            wait_for(lambda: said("insert -> r1: accepted"), 5, "the insert's acknowledgement")
        finally:
            bridge.send_signal(2)
            bridge.wait(timeout=20)
            reader.join(timeout=5)
            bridge.stdout.close()
            os.close(master)
        target = states[-1].target_m
        assert target is not None
        assert (target.x * 1e3, target.y * 1e3, target.z * 1e3) == pytest.approx(tuple(template_mm), abs=1e-3)
    finally:
        sub.undeclare()
        op.close()


def _example_transforms(text: str) -> dict[float, list[np.ndarray]]:
    """The TRANSFORM matrices the example ReceiveClient printed, by the stamp printed before each."""
    out: dict[float, list[np.ndarray]] = {}
    lines = text.splitlines()
    for i, line in enumerate(lines):
        if line.startswith("Time stamp: ") and i + 6 < len(lines) and lines[i + 1] == "Receiving TRANSFORM data type.":
            rows = [[float(v) for v in lines[i + 3 + k].split(",")] for k in range(4)]
            out.setdefault(float(line.split(": ")[1]), []).append(np.array(rows))
    return out


def test_a_corrupt_message_is_refused_and_the_bridge_serves_on(procs: Procs, router: tuple[zenoh.Session, str],
                                                              tmp_path: Path) -> None:
    _session, endpoint = router
    port = free_port()
    _bridge(procs, endpoint, port, tmp_path)
    good = pyigtl.TransformMessage(np.eye(4), device_name="PlannedTarget").pack()
    bad_crc = good[:50] + bytes(8) + good[58:]  # the header's CRC field zeroed
    huge = struct.pack("> H 12s 20s II Q Q", 1, b"TRANSFORM", b"PlannedTarget", 0, 0, 1 << 40, 0)
    for payload in (bad_crc, huge):
        with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
            s.sendall(payload)
            s.settimeout(5)
            assert s.recv(1) == b""  # the bridge hung up on it
    client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=port)  # and still serves the next client
    try:
        wait_for(client.is_connected, 10, "pyigtl connected after the bad ones")
    finally:
        client.stop()
    procs.stop("igtl")
    log = procs.log("igtl")
    assert "CRC mismatch; disconnected" in log and "at most 1048576" in log
    assert "2 OpenIGTLink message(s) refused" in log


@pytest.mark.parametrize(("matrix", "message"), [
    ([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]], "4x4"),
    ([[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "not a rotation"),
    ([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, -1, 0], [0, 0, 0, 1]], "not a rotation"),
    ([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]], "last row"),
])
def test_a_registration_that_is_not_rigid_is_refused_by_name(tmp_path: Path, matrix: list, message: str) -> None:
    path = tmp_path / "reg.json"
    path.write_text(json.dumps({"template_to_ras": matrix}))
    with pytest.raises(ConfigError, match=message) as err:
        load_registration(path)
    assert str(path) in str(err.value)


def test_a_text_registration_loads_and_a_bad_file_fails_the_cli_at_start(tmp_path: Path) -> None:
    text = tmp_path / "reg.txt"
    text.write_text("\n".join(" ".join(f"{v:g}" for v in row) for row in REGISTRATION))
    assert np.allclose(load_registration(text), REGISTRATION)
    assert math.isclose(np.linalg.det(load_registration(None)), 1.0)
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    result = subprocess.run([*command("pin-monitor"), "igtl", "--robot", "r1", "--registration", str(bad),
                             "--connect", "tcp/127.0.0.1:9"], capture_output=True, text=True, timeout=60, check=False)
    assert result.returncode == 2 and f"--registration {bad}: not a 4x4 matrix" in result.stderr
    result = subprocess.run([*command("pin-monitor"), "igtl", "--robot", "r1", "--rate-hz", "200",
                             "--connect", "tcp/127.0.0.1:9"], capture_output=True, text=True, timeout=60, check=False)
    assert result.returncode == 2 and "--rate-hz 200" in result.stderr
