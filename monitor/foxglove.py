"""Foxglove's well-known messages, derived from PIN's telemetry: a session opens in Foxglove with the
needle in 3D and no setup, and the live server (``--foxglove-port``) serves the very same messages.

Channels, all JSON with a ``jsonschema`` schema under the exact name Foxglove requires
(deployment.md §3):

- ``foxglove/<robot>/scene`` (``foxglove.SceneUpdate``): one entity per robot holding the needle as a
  line strip of its drawn shape (:mod:`monitor.scene`), the tip and the target as spheres, the planned
  line, and where the sim recorded it the true tip (labelled by the entity's metadata);
- ``foxglove/tf`` (``foxglove.FrameTransforms``): the display frame ``world`` (z up) to each robot's
  ``<robot>/template`` frame (z along the planned line, into the patient, so the needle points down);
- ``foxglove/log`` (``foxglove.Log``): the device's events and state changes, and the monitor's own
  events and alarms.

Units are Foxglove's: metres and seconds. The scene is decimated to ``rate_hz`` per robot (the 3D
panel gains nothing from 500 Hz); transforms go out when a robot is first seen and then once a
second, so a seek in the middle of a file finds one; log messages go out every time.

The schemas written here are this module's own pydantic models, titled as Foxglove names them; the
tests validate every message against Foxglove's published schemas (``@foxglove/schemas``), which is
the independent check that Foxglove reads them.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Iterable
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from monitor.errors import ConfigError
from monitor.records import MonitorEvent, MonitorEventKind
from monitor.scene import Point, needle_points_m, status_target_m, target_point_m
from protocol.messages import DeviceState, DeviceStatus, Event, EventKind, Message, SimTruth, Time, TipPose

#: The display frame the 3D panel follows.
DISPLAY_FRAME = "world"
SCENE_TOPIC = "foxglove/{robot}/scene"
TF_TOPIC = "foxglove/tf"
LOG_TOPIC = "foxglove/log"
#: Transforms are repeated this often so that a seek finds one (ns).
TF_PERIOD_NS = 1_000_000_000
#: Half a turn about x: the template's z (into the patient) points down in the display.
_TEMPLATE_IN_WORLD = {"x": 1.0, "y": 0.0, "z": 0.0, "w": 0.0}


class _Fg(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class FgDuration(_Fg):
    model_config = ConfigDict(title="duration")
    sec: int = 0
    nsec: int = Field(0, ge=0, le=999_999_999)


class FgVector3(_Fg):
    model_config = ConfigDict(title="foxglove.Vector3")
    x: float
    y: float
    z: float


class FgQuaternion(_Fg):
    model_config = ConfigDict(title="foxglove.Quaternion")
    x: float
    y: float
    z: float
    w: float


class FgPose(_Fg):
    model_config = ConfigDict(title="foxglove.Pose")
    position: FgVector3
    orientation: FgQuaternion


class FgColor(_Fg):
    model_config = ConfigDict(title="foxglove.Color")
    r: float = Field(ge=0.0, le=1.0)
    g: float = Field(ge=0.0, le=1.0)
    b: float = Field(ge=0.0, le=1.0)
    a: float = Field(ge=0.0, le=1.0)


class FgKeyValuePair(_Fg):
    model_config = ConfigDict(title="foxglove.KeyValuePair")
    key: str
    value: str


class FgSpherePrimitive(_Fg):
    model_config = ConfigDict(title="foxglove.SpherePrimitive")
    pose: FgPose
    size: FgVector3
    color: FgColor


class LineType(IntEnum):
    LINE_STRIP = 0
    LINE_LOOP = 1
    LINE_LIST = 2


class FgLinePrimitive(_Fg):
    model_config = ConfigDict(title="foxglove.LinePrimitive")
    type: LineType
    pose: FgPose
    thickness: float = Field(gt=0.0)
    scale_invariant: bool
    points: list[FgVector3]
    color: FgColor
    colors: list[FgColor] = Field(default_factory=list)
    indices: list[int] = Field(default_factory=list)


class FgSceneEntity(_Fg):
    """Foxglove requires every field, the eight primitive arrays included (empty where unused)."""
    model_config = ConfigDict(title="foxglove.SceneEntity")
    timestamp: Time
    frame_id: str
    id: str
    lifetime: FgDuration = FgDuration()
    frame_locked: bool = True
    metadata: list[FgKeyValuePair] = Field(default_factory=list)
    arrows: list[dict[str, Any]] = Field(default_factory=list, max_length=0)
    cubes: list[dict[str, Any]] = Field(default_factory=list, max_length=0)
    spheres: list[FgSpherePrimitive] = Field(default_factory=list)
    cylinders: list[dict[str, Any]] = Field(default_factory=list, max_length=0)
    lines: list[FgLinePrimitive] = Field(default_factory=list)
    triangles: list[dict[str, Any]] = Field(default_factory=list, max_length=0)
    texts: list[dict[str, Any]] = Field(default_factory=list, max_length=0)
    models: list[dict[str, Any]] = Field(default_factory=list, max_length=0)


class FgSceneUpdate(_Fg):
    model_config = ConfigDict(title="foxglove.SceneUpdate")
    SCHEMA: ClassVar[str] = "foxglove.SceneUpdate"
    deletions: list[dict[str, Any]] = Field(default_factory=list, max_length=0)
    entities: list[FgSceneEntity]


class FgFrameTransform(_Fg):
    model_config = ConfigDict(title="foxglove.FrameTransform")
    timestamp: Time
    parent_frame_id: str
    child_frame_id: str
    translation: FgVector3
    rotation: FgQuaternion


class FgFrameTransforms(_Fg):
    model_config = ConfigDict(title="foxglove.FrameTransforms")
    SCHEMA: ClassVar[str] = "foxglove.FrameTransforms"
    transforms: list[FgFrameTransform]


class LogLevel(IntEnum):
    UNKNOWN = 0
    DEBUG = 1
    INFO = 2
    WARNING = 3
    ERROR = 4
    FATAL = 5


class FgLog(_Fg):
    model_config = ConfigDict(title="foxglove.Log")
    SCHEMA: ClassVar[str] = "foxglove.Log"
    timestamp: Time
    level: LogLevel
    message: str
    name: str
    file: str = ""
    line: int = Field(0, ge=0)


FOXGLOVE_MODELS: tuple[type[_Fg], ...] = (FgSceneUpdate, FgFrameTransforms, FgLog)


@functools.cache
def schema_bytes(model: type[_Fg]) -> bytes:
    """The JSON Schema stored in the MCAP schema record (and advertised by the live server; made once)."""
    schema = model.model_json_schema()
    schema["$id"] = model.SCHEMA  # type: ignore[attr-defined]
    return json.dumps(schema, sort_keys=True).encode()


@dataclass(frozen=True)
class Derived:
    """One Foxglove message: where it goes, under which schema, and its JSON body."""
    topic: str
    model: type[_Fg]
    data: bytes
    t_ns: int  # the source message's device time

    @property
    def schema_name(self) -> str:
        return self.model.SCHEMA  # type: ignore[attr-defined]


_GREY = FgColor(r=0.72, g=0.72, b=0.76, a=1.0)
_RED = FgColor(r=0.9, g=0.31, b=0.24, a=1.0)
_GREEN = FgColor(r=0.24, g=0.78, b=0.35, a=1.0)
_WHITE = FgColor(r=1.0, g=1.0, b=1.0, a=0.8)
_IDENTITY = FgQuaternion(x=0.0, y=0.0, z=0.0, w=1.0)
_ORIGIN = FgPose(position=FgVector3(x=0.0, y=0.0, z=0.0), orientation=_IDENTITY)
_DEVICE_LEVEL = {EventKind.ALARM: LogLevel.ERROR, EventKind.STATE_CHANGE: LogLevel.INFO,
                 EventKind.COMMAND: LogLevel.INFO, EventKind.INFO: LogLevel.DEBUG}
_MONITOR_LEVEL = {MonitorEventKind.ALARM: LogLevel.ERROR, MonitorEventKind.GAP: LogLevel.WARNING,
                  MonitorEventKind.REJECT: LogLevel.WARNING}
_STOPPED = (DeviceState.ABORTED, DeviceState.FAULT)


def _sphere(xyz: Iterable[float], diameter_m: float, color: FgColor) -> FgSpherePrimitive:
    x, y, z = xyz
    return FgSpherePrimitive(pose=FgPose(position=FgVector3(x=x, y=y, z=z), orientation=_IDENTITY),
                             size=FgVector3(x=diameter_m, y=diameter_m, z=diameter_m), color=color)


def _line(points: np.ndarray | Iterable[Iterable[float]], thickness_m: float, color: FgColor) -> FgLinePrimitive:
    rows = points.tolist() if isinstance(points, np.ndarray) else points  # plain floats: validated in one pass
    return FgLinePrimitive(type=LineType.LINE_STRIP, pose=_ORIGIN, thickness=thickness_m, scale_invariant=False,
                           points=[{"x": x, "y": y, "z": z} for x, y, z in rows], color=color)


class FoxgloveScene:
    """Turns PIN's decoded messages into Foxglove messages; one instance per station (not thread-safe:
    the recorder's writer thread is its only caller).

    Example::

        scene = FoxgloveScene(rate_hz=30.0)
        for d in scene.feed(tip_pose):       # zero or more Derived
            writer.write(d.topic, d.schema_name, d.data)
    """

    def __init__(self, *, rate_hz: float = 30.0) -> None:
        if not rate_hz > 0.0:
            raise ConfigError(f"Foxglove scene rate_hz {rate_hz}: must be > 0")
        self._min_dt_ns = int(1e9 / rate_hz)
        self._last_scene_ns: dict[str, int] = {}
        self._last_tf_ns: dict[str, int] = {}
        self._targets: dict[str, Point] = {}
        self._truth: dict[str, tuple[float, float, float]] = {}
        self._states: dict[str, DeviceState] = {}

    @staticmethod
    def frame(robot: str) -> str:
        return f"{robot}/template"

    def feed(self, msg: Message) -> list[Derived]:
        """The Foxglove messages ``msg`` gives rise to now (often none: the scene is decimated)."""
        out: list[Derived] = []
        robot = msg.robot_id
        last_tf = self._last_tf_ns.get(robot)
        if last_tf is None or msg.t_ns - last_tf >= TF_PERIOD_NS or msg.t_ns < last_tf:
            self._last_tf_ns[robot] = msg.t_ns
            out.append(self._transforms(msg.t_ns))
        kind = type(msg)  # exact types: most messages (wrench, heading, controller) derive nothing here
        if kind is TipPose:
            last = self._last_scene_ns.get(robot)
            if last is None or msg.t_ns - last >= self._min_dt_ns or msg.t_ns < last:
                self._last_scene_ns[robot] = msg.t_ns
                out.append(self._scene(msg))
        elif kind is DeviceStatus:
            target = status_target_m(msg)
            if target is not None:
                self._targets[robot] = target
            if self._states.get(robot) is not msg.state:
                self._states[robot] = msg.state
                level = LogLevel.ERROR if msg.state in _STOPPED else LogLevel.INFO
                out.append(self._log(msg.t_ns, level, f"[{robot}] state {msg.state.value}: {msg.reason}",
                                     f"pin.device.{robot}"))
        elif kind is Event:
            out.append(self._log(msg.t_ns, _DEVICE_LEVEL[msg.kind], f"[{robot}] {msg.kind.value}: {msg.detail}",
                                 f"pin.device.{robot}"))
        elif kind is SimTruth:
            self._truth[robot] = (msg.tip_m.x, msg.tip_m.y, msg.tip_m.z)
        return out

    def feed_monitor_event(self, event: MonitorEvent) -> list[Derived]:
        level = _MONITOR_LEVEL.get(event.kind, LogLevel.INFO)
        where = f" ({event.key})" if event.key else ""
        return [self._log(event.t_ns, level, f"[monitor] {event.kind.value}: {event.detail}{where}", "pin.monitor")]

    # --- builders -------------------------------------------------------------------------------

    def _transforms(self, t_ns: int) -> Derived:
        stamp = Time.from_ns(t_ns)
        msg = FgFrameTransforms(transforms=[
            FgFrameTransform(timestamp=stamp, parent_frame_id=DISPLAY_FRAME, child_frame_id=self.frame(robot),
                             translation=FgVector3(x=0.0, y=0.0, z=0.0), rotation=FgQuaternion(**_TEMPLATE_IN_WORLD))
            for robot in sorted(self._last_tf_ns)])
        return Derived(TF_TOPIC, FgFrameTransforms, msg.model_dump_json().encode(), t_ns)

    def _scene(self, tip: TipPose) -> Derived:
        robot = tip.robot_id
        p = tip.pose.position
        spheres = [_sphere((p.x, p.y, p.z), 1.2e-3, _RED)]
        lines = [_line(needle_points_m(tip), 0.8e-3, _GREY)]
        metadata = [FgKeyValuePair(key="depth_mm", value=f"{tip.depth_m * 1e3:.2f}"),
                    FgKeyValuePair(key="lateral_error_mm", value=f"{tip.lateral_error_m * 1e3:.3f}"),
                    FgKeyValuePair(key="tip_source", value=tip.source)]
        target = target_point_m(tip, self._targets.get(robot))
        if target is not None:
            spheres.append(_sphere(target, 1.6e-3, _GREEN))
            lines.append(_line([(0.0, 0.0, 0.0), target], 0.2e-3, _GREEN))
        truth = self._truth.get(robot)
        if truth is not None:  # sim only: the true tip beside the estimate, and said so
            spheres.append(_sphere(truth, 1.0e-3, _WHITE))
            metadata.append(FgKeyValuePair(key="white_sphere", value="true tip (sim truth)"))
        entity = FgSceneEntity(timestamp=Time.from_ns(tip.t_ns), frame_id=self.frame(robot), id=f"{robot}/needle",
                               metadata=metadata, spheres=spheres, lines=lines)
        return Derived(SCENE_TOPIC.format(robot=robot), FgSceneUpdate,
                       FgSceneUpdate(entities=[entity]).model_dump_json().encode(), tip.t_ns)

    @staticmethod
    def _log(t_ns: int, level: LogLevel, text: str, name: str) -> Derived:
        msg = FgLog(timestamp=Time.from_ns(t_ns), level=level, message=text, name=name)
        return Derived(LOG_TOPIC, FgLog, msg.model_dump_json().encode(), t_ns)
