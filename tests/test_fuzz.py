"""Property-based fuzzing of every input the device and the monitor accept: zero crashes, every reject counted."""

from __future__ import annotations

import json
import math
import time
import uuid

import can
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from device.canbus import CanMaster, Measurements
from device.config import CanConfig
from protocol import codec, keys
from protocol.errors import CanFrameError
from protocol.messages import DeviceStatus
from sim.hardware import EmulatedHardware, HardwareConfig
from sim.scenario import load_scenario
from tests.conftest import Stack, wait_for

KNOWN_IDS = [0x000, 0x080, 0x181, 0x182, 0x183, 0x281, 0x282, 0x283, 0x201, 0x202, 0x301, 0x302, 0x701, 0x702,
             0x703, 0x77F, 0x081, 0x082, 0x601, 0x602, 0x603]
frames = st.tuples(st.one_of(st.sampled_from(KNOWN_IDS), st.integers(0, 0x7FF)), st.binary(max_size=8))


@settings(max_examples=500, deadline=None)
@given(st.lists(frames, max_size=30))
def test_the_device_survives_any_can_frames_and_counts_the_bad_ones(batch: list[tuple[int, bytes]]) -> None:
    master = CanMaster(CanConfig(interface="virtual"), period_s=0.002)
    meas = Measurements()
    refused = 0
    for can_id, data in batch:
        before = master.bad_frames
        result = master._dispatch(can.Message(arbitration_id=can_id, data=data, is_extended_id=False), meas)  # noqa: SLF001
        if result == -1:
            refused += 1
            assert master.bad_frames == before + 1
        else:
            assert master.bad_frames == before  # a frame it used or ignored is not counted as bad
        if can_id in (0x181, 0x182) and len(data) != 8:
            assert result == -1  # a drive's TPDO1 of the wrong length is refused, never half-read
    assert master.bad_frames == refused
    for value in (*meas.force_n, *meas.torque_nm, meas.rail.position, meas.rail.velocity, meas.rotation.position,
                  meas.rotation.velocity):
        assert math.isfinite(value)  # every decoded number is finite by construction


#: the COB-IDs the emulated nodes answer to: NMT, SYNC, the master's heartbeat, SDO requests, the drives' RPDOs
_NODE_IDS = {0x000, 0x080, 0x77F, *range(0x601, 0x680), 0x201, 0x202, 0x301, 0x302}


@settings(max_examples=300, deadline=None)
@given(st.lists(frames, max_size=20))
def test_the_emulated_nodes_survive_any_can_frames(batch: list[tuple[int, bytes]]) -> None:
    bus = can.Bus(interface="virtual", channel=f"fz-{uuid.uuid4().hex}")
    try:
        hw = EmulatedHardware(bus, HardwareConfig(scenario=load_scenario(None, {"imaging.rate_hz": 0})))
        hw.boot()
        for can_id, data in batch:
            try:
                hw.handle(can_id, data, time.monotonic())
            except CanFrameError:  # what run() counts and drops
                assert can_id in _NODE_IDS, f"0x{can_id:03x} is nobody's frame, yet it was refused"
        # whatever came before, the nodes still answer a valid SYNC and the plant is still a plant
        hw.handle(0x000, bytes([0x01, 0x00]), time.monotonic())  # NMT start, all nodes
        hw.handle(0x080, bytes([1]), time.monotonic())
        st_ = hw.plant.st
        assert math.isfinite(st_.s) and math.isfinite(st_.phi) and abs(st_.s) < 0.2
    finally:
        bus.shutdown()


json_values = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(), st.floats(allow_nan=False),
                                     st.text(max_size=20)),
                           lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=10),
                                                                                              children, max_size=4),
                           max_leaves=10)
payloads = st.one_of(st.binary(max_size=200),
                     json_values.map(lambda v: json.dumps(v).encode()),
                     st.dictionaries(st.sampled_from(["robot_id", "seq", "t_ns", "command", "issuer", "target_depth_m",
                                                      "position_m", "captured_t_ns", "quality"]),
                                     json_values, max_size=8)
                     .map(lambda d: json.dumps(d).encode()))


def test_live_fuzz_of_the_device_and_the_monitor(stack: Stack) -> None:
    session = stack.session
    states: list[DeviceStatus] = []
    sub = session.declare_subscriber(keys.topic_key("r1", keys.Topic.STATE),
                                     lambda s: states.append(codec.decode(DeviceStatus, s.payload.to_bytes())))
    wait_for(lambda: bool(states), 10, "telemetry")
    sent = {"device": 0, "monitor": 0, "accepted": 0}

    @settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(payloads)
    def fuzz(payload: bytes) -> None:
        for reply in session.get(keys.command_key("r1", "fuzzer"), payload=payload, timeout=2.0):
            if reply.ok is not None:
                sent["accepted"] += 1  # a payload that happened to be a valid command for r1
        session.put(keys.topic_key("r1", keys.Topic.IMAGING), payload)
        session.put(keys.topic_key("r1", keys.Topic.WRENCH), payload)  # a rogue publisher, for the monitor
        sent["device"] += 2
        sent["monitor"] += 1

    fuzz()
    time.sleep(0.5)
    sub.undeclare()
    assert stack.procs.procs["device"].poll() is None and stack.procs.procs["monitor"].poll() is None  # alive
    # the device counted every payload it could not use (imaging and command queries)
    assert states[-1].rejected_messages >= sent["device"] - 2 * sent["accepted"] - 5
    assert stack.procs.stop("monitor") == 0
    with open(stack.out / "session.mcap", "rb") as f:
        meta = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
    rejects = json.loads(meta["summary"]["rejects"])
    fuzzed = sum(n for k, n in rejects.items() if k.startswith("pin/r1/wrench|"))
    assert fuzzed >= sent["monitor"] - 5  # a fuzzed payload that is a valid Wrench would be recorded, not counted
