"""The monitoring station's operator paths: a key press aborts, a Zenoh JSON5 config file works."""

from __future__ import annotations

import json
import os
import pty
import subprocess
import time
from pathlib import Path

import pytest

from protocol import codec, keys
from protocol.messages import DeviceState, DeviceStatus
from tests.conftest import STATION_ID, Stack, command, liveliness_present, wait_for

#: a device's FAULT on a missed deadline while the host stole from a test is no verdict (tests/conftest.py, no_verdict)
pytestmark = pytest.mark.host_deadlines


def test_a_key_press_in_the_running_monitor_aborts(stack: Stack, tmp_path: Path) -> None:
    states: list[DeviceStatus] = []
    sub = stack.session.declare_subscriber(keys.topic_key("r1", keys.Topic.STATE),
                                           lambda s: states.append(codec.decode(DeviceStatus, s.payload.to_bytes())))
    master, slave = pty.openpty()
    proc = subprocess.Popen([*command("pin-monitor"), "record", "--robot", "r1", "--out", str(tmp_path / "kbd"),
                             "--no-rrd", "--station", "kbd-station", "--connect", stack.endpoint], stdin=slave,
                            stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT)
    os.close(slave)
    try:
        wait_for(lambda: len([r for r in stack.session.liveliness().get("pin/*/alive/monitor/*", timeout=0.5)
                              if r.ok is not None]) >= 2, 30, "the second monitor")
        time.sleep(0.5)  # its liveliness subscriber has seen the device
        wait_for(lambda: bool(states) and states[-1].state is DeviceState.IDLE, 5, "telemetry")
        os.write(master, b"a")
        wait_for(lambda: states[-1].state is DeviceState.ABORTED, 5, "ABORTED after the key press")
        assert "abort from kbd-station" in states[-1].reason
    finally:
        proc.send_signal(2)
        out, _ = proc.communicate(timeout=20)
        os.close(master)
        sub.undeclare()
    text = out.decode(errors="replace")
    assert "ABORT requested from the keyboard" in text
    assert "abort -> r1: accepted, state ABORTED, drives stopped" in text
    assert proc.returncode == 0


def test_commands_accept_a_zenoh_json5_config_file(stack: Stack, tmp_path: Path) -> None:
    conf = tmp_path / "client.json5"
    conf.write_text("// a monitoring station's Zenoh config\n" + json.dumps({
        "mode": "client", "connect": {"endpoints": [stack.endpoint]},
        "scouting": {"multicast": {"enabled": False}},
    }))
    result = subprocess.run([*command("pin-monitor"), "command", "arm", "--robot", "r1", "--zenoh-config", str(conf),
                             "--station", STATION_ID,
                             "--wait-state", "ARMED", "--wait-timeout-s", "5"], capture_output=True, text=True,
                            timeout=60, check=False)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "arm -> r1: accepted" in result.stdout and "r1: ARMED" in result.stdout
    assert liveliness_present(stack.session, "pin/r1/alive/device")


def test_abort_falls_back_to_a_plain_put_when_no_reply_comes(router) -> None:  # noqa: ANN001
    """A device whose queryable is gone but which still listens on the key gets the abort as a put."""
    import zenoh

    from monitor.operator import Operator
    from protocol.messages import Command, CommandKind
    from tests.conftest import zenoh_config

    session, endpoint = router
    got: list[Command] = []
    with zenoh.open(zenoh_config(mode="client", connect=(endpoint,))) as fake_device:
        sub = fake_device.declare_subscriber(keys.command_selector("r9"),
                                             lambda s: got.append(codec.decode(Command, s.payload.to_bytes())))
        time.sleep(0.3)
        op = Operator(session, issuer=STATION_ID, timeout_s=0.3)
        armed = op.send("r9", CommandKind.ARM)  # no reply: not re-sent, only abort has a fall-back
        result = op.send("r9", CommandKind.ABORT)
        wait_for(lambda: bool(got), 2, "the fallback put")
        time.sleep(0.2)
        op.close()
        sub.undeclare()
    assert armed.ack is None and armed.via == "query" and "not re-sent" in armed.describe()
    assert result.ack is None and result.via == "put" and "NO ACK" in result.describe()
    assert [c.command for c in got] == [CommandKind.ABORT] and got[0].command_id == result.command.command_id
