"""The codec: every message round-trips; bad payloads raise DecodeError and are counted."""

from __future__ import annotations

import json
from datetime import UTC, datetime

import jsonschema
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import codec, keys
from protocol.errors import DecodeError, UnknownKeyError
from protocol.messages import (
    ALL_MESSAGES,
    CanNode,
    Command,
    CommandAck,
    CommandKind,
    ControllerStatus,
    DeviceInfo,
    DeviceState,
    DeviceStatus,
    DriveStatus,
    Event,
    EventKind,
    Heading,
    ImagingTip,
    Message,
    Pose,
    Quaternion,
    SimFault,
    SimTruth,
    Time,
    TipPose,
    Vector3,
    Wrench,
)

T = 1_797_000_000_123_456_789


def examples() -> list[Message]:
    base = {"robot_id": "r1", "seq": 7, "t_ns": T}
    return [
        TipPose(**base, timestamp=Time.from_ns(T), pose=Pose(position=Vector3(x=1e-4, y=-2e-4, z=0.05),
                                                              orientation=Quaternion(x=0.0, y=0.0, z=0.38, w=0.92)),
                depth_m=0.05, target_depth_m=0.06, lateral_error_m=2.2e-4, source="imaging"),
        Wrench(**base, force_n=Vector3(x=0.01, y=-0.02, z=-1.5), torque_nm=Vector3(z=-1e-3), saturated=False),
        Heading(**base, heading_x_rad=0.01, heading_y_rad=-0.02, deviation_rad=0.022, bevel_angle_rad=1.0),
        DeviceStatus(**base, state=DeviceState.INSERTING, reason="insert", abort_latched=False, depth_m=0.03,
                     target_depth_m=0.06, drives=(DriveStatus(name="rail", statusword=0x37, enabled=True, fault=False,
                                                              position=0.03, velocity=0.01),),
                     overruns=1, missed_can_cycles=0, rejected_messages=2),
        ControllerStatus(**base, controller="pid", status="ok", compute_time_s=2e-5, period_s=0.002,
                         lateral_error_x_m=1e-4, lateral_error_y_m=0.0, insertion_velocity_cmd_m_s=0.01,
                         rotation_velocity_cmd_rad_s=3.0, predicted_tip_path_m=(Vector3(z=0.05), Vector3(z=0.051))),
        Event(**base, kind=EventKind.STATE_CHANGE, state=DeviceState.ABORTED, detail="INSERTING -> ABORTED"),
        ImagingTip(**base, captured_t_ns=base["t_ns"] - 50_000_000, position_m=Vector3(x=1e-4, z=0.04), quality=0.8),
        Command(**base, command=CommandKind.INSERT, issuer="mon", target_depth_m=0.06),
        CommandAck(**base, command_id="abc", command=CommandKind.ABORT, accepted=True, state=DeviceState.ABORTED,
                   detail="abort", drives_stopped=True),
        DeviceInfo(**base, software_version="0.1.0", controller="pid", period_s=0.002, config_json='{"a": 1}',
                   can_nodes=(CanNode(node_id=1, name="rail drive", vendor_id=0, product_code=0x402, revision=1,
                                      serial=2_612_001),)),
        SimFault(**base, node=3, fault="frozen"),
        SimTruth(**base, sim_time_s=4.2, tip_m=Vector3(x=1e-4, y=-3e-5, z=0.06), heading=(1e-3, -2e-3),
                 target_m=Vector3(z=0.06), rail_m=0.06, rail_speed_m_s=0.0, phi_rad=1.5, seed=1003),
    ]


def test_every_message_type_has_an_example() -> None:
    assert {type(m) for m in examples()} == set(ALL_MESSAGES)


@pytest.mark.parametrize("msg", examples(), ids=lambda m: type(m).__name__)
def test_round_trip_and_schema(msg: Message) -> None:
    data = codec.encode(msg)
    assert codec.decode(type(msg), data) == msg
    schema = json.loads(codec.json_schema(type(msg)))
    jsonschema.validate(json.loads(data), schema)  # what we send matches what we publish as its schema
    assert schema["$id"] == msg.SCHEMA and msg.SCHEMA.startswith("pin.") and "/" in msg.SCHEMA


@pytest.mark.parametrize("msg", examples(), ids=lambda m: type(m).__name__)
def test_truncated_payload_is_a_json_error(msg: Message) -> None:
    data = codec.encode(msg)
    with pytest.raises(DecodeError) as err:
        codec.decode(type(msg), data[: len(data) // 2])
    assert err.value.reason == "json"


def test_wrong_type_is_a_schema_error_naming_the_field() -> None:
    body = json.loads(codec.encode(examples()[1]))
    body["force_n"]["z"] = "a lot"
    with pytest.raises(DecodeError) as err:
        codec.decode(Wrench, json.dumps(body).encode())
    assert err.value.reason == "schema" and "force_n.z" in str(err.value)


def test_extra_fields_missing_fields_and_nan_are_rejected() -> None:
    body = json.loads(codec.encode(examples()[2]))
    for bad in ({**body, "surprise": 1}, {k: v for k, v in body.items() if k != "seq"}, {**body, "seq": -1}):
        with pytest.raises(DecodeError):
            codec.decode(Heading, json.dumps(bad).encode())
    with pytest.raises(DecodeError):
        codec.decode(Heading, codec.encode(examples()[2]).replace(b'"heading_x_rad":0.01', b'"heading_x_rad":NaN'))
    with pytest.raises(ValueError):
        Heading(robot_id="r1", seq=0, t_ns=0, heading_x_rad=float("nan"), heading_y_rad=0, deviation_rad=0,
                bevel_angle_rad=0)


def test_oversized_and_empty_payloads_are_rejected_before_parsing() -> None:
    huge = b'{"robot_id":"' + b"r" * (codec.MAX_PAYLOAD_BYTES + 1) + b'"}'
    with pytest.raises(DecodeError) as err:
        codec.decode(Event, huge)
    assert err.value.reason == "oversized"
    with pytest.raises(DecodeError) as err:
        codec.decode(Event, b"")
    assert err.value.reason == "empty"


def test_insert_needs_a_depth_and_others_take_none() -> None:
    with pytest.raises(ValueError, match="insert needs target_depth_m"):
        Command(robot_id="r1", t_ns=0, command=CommandKind.INSERT, issuer="x")
    with pytest.raises(ValueError, match="abort takes no target"):
        Command(robot_id="r1", t_ns=0, command=CommandKind.ABORT, issuer="x", target_depth_m=0.05)
    with pytest.raises(ValueError, match="differs from target_depth_m"):
        Command(robot_id="r1", t_ns=0, command=CommandKind.INSERT, issuer="x", target_depth_m=0.05,
                target_m=Vector3(x=0.001, z=0.06))
    with pytest.raises(ValueError, match="issuer"):
        Command(robot_id="r1", t_ns=0, command=CommandKind.ARM, issuer="s/1")


def test_decoder_counts_rejects_per_key_and_reason_and_keeps_going() -> None:
    d = codec.Decoder()
    good = codec.encode(examples()[1])
    assert d.decode("pin/r1/wrench", Wrench, good) == examples()[1]
    assert d.decode("pin/r1/wrench", Wrench, good[:10]) is None
    assert d.decode("pin/r1/wrench", Wrench, b"\xff\xfe") is None
    assert d.decode("pin/r1/heading", Heading, good) is None  # a wrench is not a heading
    assert d.rejected == 3
    assert d.rejects() == {("pin/r1/wrench", "json"): 2, ("pin/r1/heading", "schema"): 1}
    assert d.decode("pin/r1/wrench", Wrench, good) is not None


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=2048))
def test_fuzz_arbitrary_bytes_never_crash_the_decoder(data: bytes) -> None:
    d = codec.Decoder()
    for cls in ALL_MESSAGES:
        d.decode("k", cls, data)  # returns None or a valid message; never raises
    assert d.rejected <= len(ALL_MESSAGES)


@settings(max_examples=200, deadline=None)
@given(st.dictionaries(st.sampled_from(["robot_id", "seq", "t_ns", "command", "issuer", "target_depth_m",
                                         "command_id", "extra"]),
                       st.one_of(st.none(), st.integers(), st.floats(), st.text(max_size=80), st.booleans()),
                       max_size=8))
def test_fuzz_command_shaped_json_is_decoded_or_rejected(body: dict) -> None:
    try:
        cmd = codec.decode(Command, json.dumps(body).encode())
    except DecodeError:
        return
    assert cmd.robot_id and cmd.issuer and cmd.command in CommandKind


def test_key_layout() -> None:
    assert keys.topic_key("r1", keys.Topic.TIP_POSE) == "pin/r1/tip_pose"
    assert keys.data_selector() == "pin/*/*" and keys.data_selector("r2") == "pin/r2/*"
    assert keys.command_key("r1", "s1") == "pin/r1/cmd/s1" and keys.command_selector("r1") == "pin/r1/cmd/*"
    assert keys.parse_command_key("pin/r1/cmd/s1") == ("r1", "s1")
    assert keys.parse_monitor_alive_key("pin/*/alive/monitor/s1") == ("*", "s1")
    for bad in ("pin/r1/cmd", "pin/r1/cmd/s1/x", "pin/r1/info/s1", "pin/r1/cmd/s 1"):
        with pytest.raises(UnknownKeyError):
            keys.parse_command_key(bad)
    assert keys.parse_topic_key("pin/r7/wrench") == ("r7", keys.Topic.WRENCH)
    for bad in ("pin/r1/nope", "pin/r1", "other/r1/wrench", "pin/r 1/wrench"):
        with pytest.raises(UnknownKeyError):
            keys.parse_topic_key(bad)
    with pytest.raises(ValueError):
        keys.topic_key("r/1", keys.Topic.STATE)
    assert set(codec_topic for codec_topic in keys.Topic) == {keys.Topic(t) for t in
                                                              ("tip_pose", "wrench", "heading", "state",
                                                               "controller", "events", "imaging",
                                                              "sim_truth")}


def test_tip_pose_reads_as_a_foxglove_pose_in_frame() -> None:
    """The fields Foxglove's PoseInFrame needs are where it looks for them, with its types."""
    body = json.loads(codec.encode(examples()[0]))
    assert set(body["timestamp"]) == {"sec", "nsec"} and isinstance(body["frame_id"], str)
    assert set(body["pose"]["position"]) == {"x", "y", "z"}
    assert set(body["pose"]["orientation"]) == {"x", "y", "z", "w"}
    assert TipPose.FOXGLOVE_SCHEMA == "foxglove.PoseInFrame"
    assert body["timestamp"]["sec"] * 1_000_000_000 + body["timestamp"]["nsec"] == T
    # Foxglove's time is seconds since the Unix epoch (UTC), as the standard library reads it
    assert datetime.fromtimestamp(body["timestamp"]["sec"], tz=UTC) == datetime(2026, 12, 11, 14, 40, tzinfo=UTC)
    assert body["timestamp"]["nsec"] == 123_456_789
