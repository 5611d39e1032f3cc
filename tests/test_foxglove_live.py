"""``pin-monitor record --foxglove-port``: a real insertion (sim, device and monitor as processes over
Zenoh) watched by a WebSocket client that speaks Foxglove's ``foxglove.sdk.v1`` subprotocol, written
here from the protocol's description (the ``websockets`` library, not Foxglove's SDK)."""

from __future__ import annotations

import json
import struct
import subprocess
import time
from collections import defaultdict
from pathlib import Path

import jsonschema
import pytest
import zenoh
from websockets.sync.client import ClientConnection, connect

from bench.stack import SIM_STACK_PERIOD_MS
from monitor.operator import Operator
from protocol.messages import CommandKind
from tests.conftest import READY_WAIT_S, STATION_ID, Procs, accepted, command, free_port, start_stack, wait_for
from tests.peers import foxglove_schemas

SUBPROTOCOL = "foxglove.sdk.v1"
DEPTH_M = 0.05
WANTED = ("pin/r1/tip_pose", "pin/r1/state", "foxglove/r1/scene", "foxglove/tf", "foxglove/log")


#: a device's FAULT on a missed deadline while the host stole from a test is no verdict (tests/conftest.py, no_verdict)
pytestmark = pytest.mark.host_deadlines


def _advertised(ws: ClientConnection, wanted: tuple[str, ...], timeout_s: float) -> tuple[dict, dict[str, dict]]:
    """serverInfo, then channels advertised until every wanted topic is there."""
    info: dict = {}
    channels: dict[str, dict] = {}
    deadline = time.monotonic() + timeout_s
    while not set(wanted) <= set(channels):
        if time.monotonic() > deadline:
            raise AssertionError(f"advertised only {sorted(channels)} in {timeout_s} s")
        frame = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
        if isinstance(frame, str):
            msg = json.loads(frame)
            if msg["op"] == "serverInfo":
                info = msg
            elif msg["op"] == "advertise":
                channels.update({c["topic"]: c for c in msg["channels"]})
    return info, channels


def test_a_live_foxglove_client_sees_the_insertion(procs: Procs, router: tuple[zenoh.Session, str],
                                                  tmp_path: Path) -> None:
    session, endpoint = router
    port = free_port()
    start_stack(procs, session, endpoint, tmp_path / "session", monitor_args=("--no-rrd", "--foxglove-port", str(port)))
    with connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], open_timeout=10) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        op = Operator(session, issuer=STATION_ID)
        states: list[str] = []
        state_sub = session.declare_subscriber(
            "pin/r1/state", lambda sample: states.append(json.loads(sample.payload.to_bytes())["state"]))
        try:
            assert op.wait_for_device("r1", timeout_s=10)
            info, channels = _advertised(ws, WANTED, 10.0)  # the device publishes from the start
            assert info["capabilities"] == []  # read-only: no client publish, services or parameters
            assert accepted(op.send_ready("r1", CommandKind.ARM, wait_ready_s=READY_WAIT_S))
            wait_for(lambda: states and states[-1] == "ARMED", 10, "ARMED")
            assert accepted(op.send_ready("r1", CommandKind.INSERT, target_depth_m=DEPTH_M, wait_ready_s=READY_WAIT_S))
            subs = {i: channels[t] for i, t in enumerate(WANTED, start=1)}
            ws.send(json.dumps({"op": "subscribe",
                                "subscriptions": [{"id": i, "channelId": c["id"]} for i, c in subs.items()]}))
            received: dict[str, list[tuple[int, dict]]] = defaultdict(list)
            deadline = time.monotonic() + 60.0
            while time.monotonic() < deadline:
                frame = ws.recv(timeout=5.0)
                if isinstance(frame, bytes) and frame[0] == 0x01:  # a message data frame
                    sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
                    received[subs[sub_id]["topic"]].append((log_time, json.loads(frame[13:])))
                    if any(b["state"] == "TARGET_REACHED" for _, b in received["pin/r1/state"]):
                        break
        finally:
            state_sub.undeclare()
            op.close()
    assert any(b["state"] == "TARGET_REACHED" for _, b in received["pin/r1/state"]), "no TARGET_REACHED live"
    official = foxglove_schemas()
    for topic in ("foxglove/r1/scene", "foxglove/tf", "foxglove/log"):
        assert channels[topic]["schemaName"] in official and channels[topic]["encoding"] == "json"
        validator = jsonschema.Draft7Validator(official[channels[topic]["schemaName"]])
        assert received[topic], f"nothing live on {topic}"
        for _t, body in received[topic]:
            validator.validate(body)
    # the live scene follows the needle in: its tip sphere moves to the target depth
    tip_z = [b["entities"][0]["spheres"][0]["pose"]["position"]["z"] for _, b in received["foxglove/r1/scene"]]
    assert tip_z[0] < 0.5 * DEPTH_M and tip_z[-1] == pytest.approx(DEPTH_M, abs=1e-3)
    rate_ratio = (1e3 / SIM_STACK_PERIOD_MS) / 30.0  # the telemetry's full rate against the scene's 30 Hz
    assert 0.8 * rate_ratio < len(received["pin/r1/tip_pose"]) / len(received["foxglove/r1/scene"]) < 1.25 * rate_ratio
    assert any("TARGET_REACHED" in b["message"] for _, b in received["foxglove/log"])
    procs.stop("monitor")
    # the recorded file has the same channels the live server advertised, under the same schema names
    from mcap.reader import make_reader

    with open(tmp_path / "session" / "session.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    recorded = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert {t: recorded[t] for t in WANTED} == {t: channels[t]["schemaName"] for t in WANTED}


def test_the_live_server_refuses_a_plain_non_loopback_address(tmp_path: Path) -> None:
    result = subprocess.run([*command("pin-monitor"), "record", "--out", str(tmp_path / "s"), "--no-rrd",
                             "--foxglove-port", str(free_port()), "--foxglove-host", "0.0.0.0"],
                            capture_output=True, text=True, timeout=60, check=False)
    assert result.returncode == 2
    assert "--foxglove-host 0.0.0.0 is not loopback" in result.stderr and "--foxglove-tls-cert" in result.stderr
    assert not (tmp_path / "s" / "session.mcap").exists()
