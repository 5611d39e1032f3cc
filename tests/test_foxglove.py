"""Foxglove's messages derived from PIN's telemetry (monitor.foxglove): the logic, against Foxglove's own
published schemas. The end-to-end check on a real session is in test_e2e_demo."""

from __future__ import annotations

import json

import jsonschema
import pytest

from monitor.errors import ConfigError
from monitor.foxglove import FoxgloveScene, schema_bytes
from monitor.records import MonitorEvent, MonitorEventKind
from protocol.messages import (
    DeviceState,
    DeviceStatus,
    Event,
    EventKind,
    Pose,
    SimTruth,
    Time,
    TipPose,
    Vector3,
)
from tests.peers import foxglove_schemas

T0 = 1_700_000_000_000_000_000


def _tip(robot: str, t_ns: int, x_m: float = 1e-4, z_m: float = 0.05) -> TipPose:
    return TipPose(robot_id=robot, seq=0, t_ns=t_ns, timestamp=Time(sec=t_ns // 10**9, nsec=t_ns % 10**9),
                   pose=Pose(position=Vector3(x=x_m, y=-2e-4, z=z_m)), depth_m=z_m, target_depth_m=None,
                   lateral_error_m=abs(x_m), source="imaging")


def _status(robot: str, t_ns: int, state: DeviceState, target_m: float | None = 0.06) -> DeviceStatus:
    return DeviceStatus(robot_id=robot, seq=0, t_ns=t_ns, state=state, reason="r", abort_latched=False, depth_m=0.0,
                        target_depth_m=target_m, overruns=0, missed_can_cycles=0)


@pytest.fixture(scope="module")
def official() -> dict[str, dict]:
    return foxglove_schemas()


def _check(derived, official) -> dict:  # noqa: ANN001
    body = json.loads(derived.data)
    jsonschema.Draft7Validator(official[derived.schema_name]).validate(body)
    jsonschema.Draft202012Validator(json.loads(schema_bytes(derived.model))).validate(body)  # our own schema too
    return body


def test_scene_is_decimated_per_robot_and_carries_target_and_truth(official) -> None:  # noqa: ANN001
    scene = FoxgloveScene(rate_hz=10.0)
    scene.feed(_status("r1", T0, DeviceState.INSERTING))
    scenes = []
    for i in range(100):  # 1 s at 100 Hz, two robots
        for robot in ("r1", "r2"):
            scenes += [_check(d, official) for d in scene.feed(_tip(robot, T0 + i * 10_000_000))
                       if d.topic == f"foxglove/{robot}/scene" and robot == "r1"]
    assert len(scenes) == 10
    first = scenes[0]["entities"][0]
    assert first["id"] == "r1/needle" and first["frame_id"] == "r1/template"
    assert [s["pose"]["position"]["z"] for s in first["spheres"]] == [0.05, 0.06]  # tip, target from the status
    assert not any(kv["key"] == "white_sphere" for kv in first["metadata"])
    scene.feed(SimTruth(robot_id="r1", seq=0, t_ns=T0 + 2 * 10**9, sim_time_s=1.0, tip_m=Vector3(x=3e-4, z=0.05),
                        heading=(0.0, 0.0), target_m=Vector3(z=0.06), rail_m=0.05, rail_speed_m_s=0.0, phi_rad=0.0,
                        seed=0))
    (update,) = [d for d in scene.feed(_tip("r1", T0 + 2 * 10**9)) if d.topic.endswith("/scene")]
    entity = _check(update, official)["entities"][0]
    assert entity["spheres"][2]["pose"]["position"]["x"] == 3e-4
    assert {"key": "white_sphere", "value": "true tip (sim truth)"} in entity["metadata"]


def test_the_drawn_needle_leaves_the_entry_point_on_the_axis_and_meets_the_tip(official) -> None:  # noqa: ANN001
    scene = FoxgloveScene(rate_hz=10.0)
    (update,) = [d for d in scene.feed(_tip("r1", T0, x_m=4e-4, z_m=0.05)) if d.topic.endswith("/scene")]
    points = _check(update, official)["entities"][0]["lines"][0]["points"]
    xyz = [(p["x"], p["y"], p["z"]) for p in points]
    assert len(xyz) == 20 and xyz[0] == (0.0, 0.0, 0.0) and xyz[-1] == pytest.approx((4e-4, -2e-4, 0.05), abs=1e-12)
    s = 10 / 19  # a parabola laterally (tangent to the axis at the entry), straight in depth
    assert xyz[10] == pytest.approx((4e-4 * s**2, -2e-4 * s**2, 0.05 * s), abs=1e-12)
    (update,) = [d for d in scene.feed(_tip("r1", T0 + 10**9, z_m=-0.002)) if d.topic.endswith("/scene")]
    assert {p["z"] for p in _check(update, official)["entities"][0]["lines"][0]["points"]} == {0.0}  # not out


def test_transforms_name_every_robot_and_repeat_each_second(official) -> None:  # noqa: ANN001
    scene = FoxgloveScene()
    tfs = [_check(d, official) for i in range(300) for robot in ("r1", "r2")
           for d in scene.feed(_tip(robot, T0 + i * 10_000_000)) if d.topic == "foxglove/tf"]
    assert len(tfs) == 2 + 2 * 2  # each robot on first sight, then each robot once a second (3 s)
    assert {t["child_frame_id"] for t in tfs[-1]["transforms"]} == {"r1/template", "r2/template"}
    assert all(t["parent_frame_id"] == "world" for t in tfs[-1]["transforms"])


def test_log_levels_follow_state_events_and_monitor_alarms(official) -> None:  # noqa: ANN001
    scene = FoxgloveScene()

    def logs(items) -> list[dict]:  # noqa: ANN001
        return [_check(d, official) for d in items if d.topic == "foxglove/log"]

    assert [b["level"] for b in logs(scene.feed(_status("r1", T0, DeviceState.INSERTING)))] == [2]
    assert logs(scene.feed(_status("r1", T0 + 1, DeviceState.INSERTING))) == []  # only on a change
    assert [b["level"] for b in logs(scene.feed(_status("r1", T0 + 2, DeviceState.FAULT)))] == [4]
    alarm = Event(robot_id="r1", seq=0, t_ns=T0 + 3, kind=EventKind.ALARM, state=DeviceState.FAULT, detail="F/T")
    (body,) = logs(scene.feed(alarm))
    assert body["level"] == 4 and body["name"] == "pin.device.r1" and "F/T" in body["message"]
    gap = MonitorEvent(t_ns=T0 + 4, kind=MonitorEventKind.GAP, key="pin/r1/wrench", detail="3 missing")
    (body,) = logs(scene.feed_monitor_event(gap))
    assert body["level"] == 3 and body["name"] == "pin.monitor" and "pin/r1/wrench" in body["message"]
    assert body["timestamp"] == {"sec": (T0 + 4) // 10**9, "nsec": (T0 + 4) % 10**9}


def test_a_bad_rate_is_refused() -> None:
    with pytest.raises(ConfigError, match="rate_hz"):
        FoxgloveScene(rate_hz=0.0)
