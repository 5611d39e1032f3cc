"""Malformed input to the running processes is counted and dropped; nothing crashes or stops."""

from __future__ import annotations

import json
import time

import pytest
from mcap.reader import make_reader

from bench.stack import SIM_STACK_PERIOD_MS, STATION_ID
from monitor.operator import Operator
from protocol import codec, keys
from protocol.messages import Command, CommandKind, DeviceState, DeviceStatus
from tests.conftest import READY_WAIT_S, Stack, accepted, wait_for

GARBAGE = [b"", b"\xff\xfe\x00", b"{", b'{"robot_id": "r1"}', b"[1, 2, 3]", b'{"robot_id":"r1","seq":"x"}',
           b"x" * (codec.MAX_PAYLOAD_BYTES + 10)]


#: a device's FAULT on a missed deadline while the host stole from a test is no verdict (tests/conftest.py, no_verdict)
pytestmark = pytest.mark.host_deadlines


def test_garbage_on_every_input_is_counted_and_the_session_goes_on(stack: Stack) -> None:
    session = stack.session
    states: list[DeviceStatus] = []
    sub = session.declare_subscriber(keys.topic_key("r1", keys.Topic.STATE),
                                     lambda s: states.append(codec.decode(DeviceStatus, s.payload.to_bytes())))
    op = Operator(session, issuer=STATION_ID)
    try:
        assert op.wait_for_device("r1", 10)
        wait_for(lambda: bool(states), 5, "telemetry")
        errors = []
        for payload in GARBAGE:
            # as a query to the command queryable: answered with an error reply, not a crash
            for reply in session.get(keys.command_key("r1", STATION_ID), payload=payload, timeout=2.0):
                if reply.err is not None:
                    errors.append(reply.err.payload.to_string())
            session.put(keys.command_key("r1", STATION_ID), payload)  # as a plain put
            session.put(keys.topic_key("r1", keys.Topic.IMAGING), payload)  # as a tip measurement
            session.put(keys.topic_key("r1", keys.Topic.TIP_POSE), payload)  # a rogue publisher, for the monitor
        # A well-formed command for another robot is refused too.
        wrong = codec.encode(Command(robot_id="r9", t_ns=time.time_ns(), command=CommandKind.ARM, issuer=STATION_ID))
        replies = list(session.get(keys.command_key("r1", STATION_ID), payload=wrong, timeout=2.0))
        assert replies and replies[0].err is not None and "r9" in replies[0].err.payload.to_string()
        # ... and so is one whose issuer is not the station of the key it came on (a forged issuer).
        forged = codec.encode(Command(robot_id="r1", t_ns=time.time_ns(), command=CommandKind.ARM, issuer="other"))
        replies = list(session.get(keys.command_key("r1", STATION_ID), payload=forged, timeout=2.0))
        assert replies and replies[0].err is not None and "issuer" in replies[0].err.payload.to_string()
        assert len(errors) == len(GARBAGE) and all(e.startswith("rejected") for e in errors)
        expected = 3 * len(GARBAGE) + 2
        wait_for(lambda: states[-1].rejected_messages >= expected, 5, "the device to count every reject")
        assert states[-1].state is DeviceState.IDLE  # no garbage changed the state
        # The device still obeys real commands.
        assert accepted(op.send_ready("r1", CommandKind.ARM, wait_ready_s=READY_WAIT_S))
        wait_for(lambda: states[-1].state is DeviceState.ARMED, 5, "ARMED")
        time.sleep(0.3)
    finally:
        op.close()
        sub.undeclare()
    assert stack.procs.stop("monitor") == 0
    with open(stack.out / "session.mcap", "rb") as f:
        reader = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        rejects = json.loads(meta["summary"]["rejects"])
        monitor_events = [json.loads(m.data) for _s, _c, m in reader.iter_messages(topics=["monitor/events"])]
        tip_count = sum(1 for _ in reader.iter_messages(topics=["pin/r1/tip_pose"]))
    rogue = sum(n for k, n in rejects.items() if k.startswith("pin/r1/tip_pose|"))
    assert rogue == len(GARBAGE)
    assert any(e["kind"] == "reject" and e["key"] == "pin/r1/tip_pose" for e in monitor_events)
    assert tip_count > 0.2 / (SIM_STACK_PERIOD_MS / 1e3)  # the good messages around the garbage were recorded
