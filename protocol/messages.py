"""Message models carried on the PIN Zenoh keys.

Every message is a frozen pydantic model with SI units in its field names (``_m``, ``_n``, ``_nm``,
``_rad``, ``_s``), a device timestamp ``t_ns`` (CLOCK_REALTIME of the sender, nanoseconds), a per-key
sequence number ``seq`` that the sender increments by one on every publish, and a versioned schema
name in the class variable ``SCHEMA`` (sent as the Zenoh encoding's schema and stored as the MCAP
schema name). Non-finite numbers are rejected: a NaN never reaches the wire.

``TipPose`` is a superset of Foxglove's well-known ``foxglove.PoseInFrame`` (``timestamp``,
``frame_id``, ``pose``), so Foxglove reads a recorded tip pose as a pose without a plugin.
"""

from __future__ import annotations

import uuid
from enum import StrEnum
from typing import ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

#: Frame of the tip pose: origin at the skin entry point on the planned line, z along the planned
#: insertion direction, x and y lateral. Target at (0, 0, target_depth_m).
TEMPLATE_FRAME = "template"


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class Vector3(_Model):
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0


class Quaternion(_Model):
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    w: float = 1.0


class Pose(_Model):
    position: Vector3 = Vector3()
    orientation: Quaternion = Quaternion()


class Time(_Model):
    """Foxglove ``time``: seconds and nanoseconds since the Unix epoch."""

    sec: int = Field(ge=0)
    nsec: int = Field(ge=0, lt=1_000_000_000)

    @classmethod
    def from_ns(cls, t_ns: int) -> Time:
        return cls(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000)


class Message(_Model):
    """Fields every message carries."""

    SCHEMA: ClassVar[str] = "pin.Message/1"
    robot_id: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")
    seq: int = Field(ge=0, description="per-key sequence number, +1 on every publish")
    t_ns: int = Field(ge=0, description="sender's CLOCK_REALTIME when the data was sampled, ns")


class DeviceState(StrEnum):
    """States of the device's supervisor. ABORTED, FAULT and RETRACTING are latched until RESET;
    HOLD (motion stopped, drives holding) is left by a new insert, an abort or a reset."""

    IDLE = "IDLE"
    ARMING = "ARMING"
    ARMED = "ARMED"
    INSERTING = "INSERTING"
    HOLD = "HOLD"
    TARGET_REACHED = "TARGET_REACHED"
    RETRACTING = "RETRACTING"
    ABORTED = "ABORTED"
    FAULT = "FAULT"


class ReasonCode(StrEnum):
    """Why the device is in its state: one code per cause, for the risk file's traceability."""

    NONE = "NONE"
    STARTED = "STARTED"
    OPERATOR = "OPERATOR"  # a command: arm, insert, reset
    OPERATOR_ABORT = "OPERATOR_ABORT"
    LOCAL_SIGNAL = "LOCAL_SIGNAL"  # SIGINT/SIGTERM on the device
    MONITOR_LOST = "MONITOR_LOST"
    CAN_TIMEOUT = "CAN_TIMEOUT"  # a node's PDOs missing
    CAN_BUS_ERROR = "CAN_BUS_ERROR"
    NODE_HEARTBEAT_LOST = "NODE_HEARTBEAT_LOST"
    DRIVE_FAULT = "DRIVE_FAULT"  # statusword fault bit or EMCY
    DRIVES_NOT_ENABLED = "DRIVES_NOT_ENABLED"
    FT_SATURATED = "FT_SATURATED"
    FT_FAULT = "FT_FAULT"  # the sensor's own fault bit
    FT_FROZEN = "FT_FROZEN"  # the sensor's sample counter stopped following SYNC
    OVERRUN_STREAK = "OVERRUN_STREAK"
    CONTROLLER_FAILED = "CONTROLLER_FAILED"
    ESTIMATOR_DIVERGED = "ESTIMATOR_DIVERGED"  # the needle-state filter produced a non-finite state
    IMAGING_INCONSISTENT = "IMAGING_INCONSISTENT"  # the tracker's fixes failed the filter's gate many times running
    IMAGING_REACQUIRED = "IMAGING_REACQUIRED"  # an alarm, no state change: the filter followed agreeing fixes
    TELEMETRY_FAILED = "TELEMETRY_FAILED"  # the device's telemetry publisher stopped: nobody can watch
    LIMIT_DEPTH = "LIMIT_DEPTH"
    LIMIT_AXIAL_FORCE = "LIMIT_AXIAL_FORCE"
    LIMIT_LATERAL = "LIMIT_LATERAL"
    LIMIT_SPEED = "LIMIT_SPEED"
    LIMIT_BENDING = "LIMIT_BENDING"
    TARGET_REACHED = "TARGET_REACHED"
    RETRACTED = "RETRACTED"
    #: An info event, no state change: the device stops in order (a local signal) and its liveliness
    #: token goes next, so a station tells an orderly stop from a lost device (the event's state says
    #: whether the drives were off)
    DEVICE_SHUTDOWN = "DEVICE_SHUTDOWN"


class CommandKind(StrEnum):
    ARM = "arm"
    INSERT = "insert"
    ABORT = "abort"
    RESET = "reset"


class TipPose(Message):
    """Estimated needle-tip pose in the template frame (Foxglove PoseInFrame-compatible)."""

    SCHEMA: ClassVar[str] = "pin.TipPose/1"
    #: Foxglove recognises the channel by this schema name.
    FOXGLOVE_SCHEMA: ClassVar[str] = "foxglove.PoseInFrame"
    timestamp: Time
    frame_id: Literal["template"] = TEMPLATE_FRAME
    pose: Pose
    depth_m: float = Field(description="insertion depth along the planned line")
    target_depth_m: float | None = Field(default=None, description="commanded target depth, if any")
    lateral_error_m: float = Field(ge=0.0, description="distance of the tip from the planned line")
    source: Literal["imaging", "encoders"] = Field(
        description="imaging: lateral position from the tip tracker; encoders: no tip measurement yet"
    )


class Wrench(Message):
    """Force and torque measured at the needle base by the 6-axis F/T sensor (sensor frame)."""

    SCHEMA: ClassVar[str] = "pin.Wrench/1"
    frame_id: Literal["ft_sensor"] = "ft_sensor"
    force_n: Vector3
    torque_nm: Vector3
    saturated: bool = False


class Heading(Message):
    """Direction of the needle tip relative to the planned insertion axis."""

    SCHEMA: ClassVar[str] = "pin.Heading/1"
    heading_x_rad: float = Field(description="tip direction angle in the x-z plane")
    heading_y_rad: float = Field(description="tip direction angle in the y-z plane")
    deviation_rad: float = Field(ge=0.0, description="angle between tip direction and planned axis")
    bevel_angle_rad: float = Field(description="needle rotation phi, from the rotation encoder")


class DriveStatus(_Model):
    name: Literal["rail", "rotation"]
    statusword: int = Field(ge=0, le=0xFFFF)
    enabled: bool
    fault: bool
    position: float = Field(description="rail: m; rotation: rad")
    velocity: float = Field(description="rail: m/s; rotation: rad/s")
    effort: float = Field(0.0, description="the drive's actual force (rail, N: F_u) or torque (rotation, N m: M_u)")


class LoopTiming(_Model):
    """Where the control periods' time went: the p99 of each phase over the last ``window_periods``.

    ``sync_to_pdos_s`` is from sending SYNC to the last PDO of its answer (mostly waiting on the bus);
    ``work_s`` is the device's own work after it (checks, estimate, control, command, hand-off to the
    telemetry thread); ``tick_s`` both; ``period_error_s`` is |start interval - period| on the loop's
    clock. Issue 10's budget: ``work_s`` at most half the period at p99.
    """

    window_periods: int = Field(ge=0)
    sync_to_pdos_s: float = Field(ge=0.0)
    checks_s: float = Field(ge=0.0)
    estimate_s: float = Field(ge=0.0)
    control_s: float = Field(ge=0.0)
    command_s: float = Field(ge=0.0)
    publish_s: float = Field(ge=0.0)
    work_s: float = Field(ge=0.0)
    tick_s: float = Field(ge=0.0)
    period_error_s: float = Field(ge=0.0)
    late_periods: int = Field(ge=0, description="periods in the window that ended after their deadline")


class DeviceStatus(Message):
    """The supervisor's state and why it is in it."""

    SCHEMA: ClassVar[str] = "pin.DeviceStatus/3"
    state: DeviceState
    reason: str = Field(max_length=200)
    reason_code: ReasonCode = ReasonCode.NONE
    abort_latched: bool
    depth_m: float
    target_depth_m: float | None = None
    target_m: Vector3 | None = Field(None, description="the planned target the device steers to, template frame")
    drives: tuple[DriveStatus, ...] = ()
    overruns: int = Field(ge=0, description="control periods that ended after their deadline")
    missed_can_cycles: int = Field(ge=0, description="cycles in which a node's PDO did not arrive")
    rejected_messages: int = Field(0, ge=0, description="malformed payloads the device counted and dropped")
    telemetry_dropped: int = Field(0, ge=0, description="periods whose telemetry a newer period replaced unsent")
    imaging_gated: int = Field(0, ge=0, description="tracker fixes the filter's outlier gate rejected")
    imaging_reacquired: int = Field(0, ge=0, description="times the filter re-acquired a tracker whose gated fixes "
                                    "agreed with each other (the tip went where the model did not predict)")
    imaging_reacquire_refused: int = Field(0, ge=0, description="rows of such fixes it refused because the F/T "
                                           "sensor agreed with the model (the tracker or its registration moved)")
    imaging_registration_shift_m: float = Field(0.0, ge=0.0, description="the most the template hole's estimate "
                                                "moved while the tracker was fused in this insertion (since the "
                                                "last re-acquisition): the device holds beyond its "
                                                "estimator.registration_watch_m (a creeping registration)")
    timing: LoopTiming | None = Field(None, description="phase p99s, refreshed about twice a second")
    not_ready: str | None = Field(None, max_length=200, description="why the start interlock would refuse an arm, "
                                  "or an insert that starts a motion, now (None: it would let it through); "
                                  "refreshed with timing")


class ControllerStatus(Message):
    """What the controller computed this period."""

    SCHEMA: ClassVar[str] = "pin.ControllerStatus/1"
    controller: str = Field(max_length=32)
    status: Literal["ok", "idle", "failed"]
    compute_time_s: float = Field(ge=0.0, description="the step's own time (an MPC solve: on the solver's thread, "
                                  "from its start to its result, less gate_wait_s)")
    gate_wait_s: float = Field(0.0, ge=0.0, description="an MPC solve's waits for the control loop's tick to end "
                               "(its Python runs only between ticks)")
    compute_cpu_s: float | None = Field(None, ge=0.0, description="the CPU time the step's thread spent on it "
                                        "(an MPC solve); the rest of compute_time_s it was runnable or preempted")
    period_s: float = Field(gt=0.0)
    iterations: int = Field(ge=0, default=0)
    cost: float | None = None
    lateral_error_x_m: float
    lateral_error_y_m: float
    insertion_velocity_cmd_m_s: float
    rotation_velocity_cmd_rad_s: float
    predicted_tip_path_m: tuple[Vector3, ...] = Field(default=(), max_length=200)
    planned_force_n: float | None = Field(default=None, description="F_u the MPC planned for this step")
    planned_torque_nm: float | None = Field(default=None, description="M_u the MPC planned for this step")


class EventKind(StrEnum):
    STATE_CHANGE = "state_change"
    COMMAND = "command"
    ALARM = "alarm"
    INFO = "info"


class Event(Message):
    """Something that happened once: a state change, a command and its answer, an alarm."""

    SCHEMA: ClassVar[str] = "pin.Event/1"
    kind: EventKind
    state: DeviceState
    detail: str = Field(max_length=500)
    reason_code: ReasonCode = ReasonCode.NONE
    command_id: str | None = None


class ImagingTip(Message):
    """A tip position measured by the image-based tracker (ultrasound-like), in the template frame.

    A measurement, never a command: it carries what a tracker knows (when its frame was captured, where
    it saw the tip, and optionally its own quality score), not its true noise, its latency or the target.
    The device takes the noise from its calibration (``estimator.imaging_sigma_m``, which a quality below
    1 only inflates), the age from ``captured_t_ns`` against its own clock (both CLOCK_REALTIME, kept in
    step by the site's time service), and gates every fix against its own prediction.
    """

    SCHEMA: ClassVar[str] = "pin.ImagingTip/2"
    captured_t_ns: int = Field(ge=0, description="the imager's CLOCK_REALTIME when the frame was captured, ns")
    position_m: Vector3
    quality: float | None = Field(default=None, gt=0.0, le=1.0,
                                  description="the tracker's own score (1: nominal); the device divides its "
                                              "calibrated sigma by it, so a claim can only widen the noise")


class SimTruth(Message):
    """The emulated plant's ground truth, published by the sim for recording and tests (never on a robot).

    What no robot knows: the true tip, heading and target. The device never subscribes to it (the
    contract tests check that); the monitor records it beside the device's estimate, and the demo and
    the end-to-end test score the true tip error with it.
    """

    SCHEMA: ClassVar[str] = "pin.SimTruth/1"
    sim_time_s: float = Field(ge=0.0, description="the plant's time")
    tip_m: Vector3 = Field(description="the true tip (x, y lateral, z depth along the rail)")
    heading: tuple[float, float] = Field(description="the true tip slope dx/dz, dy/dz")
    target_m: Vector3 = Field(description="the true target (it moves in a scenario with target motion)")
    rail_m: float
    rail_speed_m_s: float
    phi_rad: float
    seed: int = Field(ge=0, description="the scenario's seed")


class SimFault(Message):
    """A fault the emulated hardware should show from its next SYNC (test and bench tooling only;
    sent as a query to ``pin/<robot_id>/sim/inject``, never read by the device). The sim answers
    with the same fault as it took it, ``t_ns`` its own clock when it did: the fault shows from the
    first SYNC on the bus after that."""

    SCHEMA: ClassVar[str] = "pin.SimFault/1"
    seq: int = Field(ge=0, default=0)
    node: int = Field(ge=1, le=127)
    fault: Literal["silent", "garbage", "fault", "frozen", "clear"]


class CanNode(_Model):
    """One CAN node of the robot as the device found it at start: its identity object (0x1018)."""

    node_id: int = Field(ge=1, le=127)
    name: str = Field(max_length=32)
    vendor_id: int = Field(ge=0, le=0xFFFF_FFFF)
    product_code: int = Field(ge=0, le=0xFFFF_FFFF)
    revision: int = Field(ge=0, le=0xFFFF_FFFF)
    serial: int = Field(ge=0, le=0xFFFF_FFFF)


class DeviceInfo(Message):
    """What a device is: answered by its ``info`` queryable, stored in every session's metadata (with
    the serial numbers of the drives and the sensor that moved and measured the needle). Its ``t_ns``
    is the device's clock when it answered: a station measures the two clocks' offset with it (half
    the round trip is the bound)."""

    SCHEMA: ClassVar[str] = "pin.DeviceInfo/2"
    software_version: str = Field(max_length=64)
    controller: str = Field(max_length=32)
    period_s: float = Field(gt=0.0)
    config_json: str = Field(max_length=32_000, description="the validated device configuration")
    can_nodes: tuple[CanNode, ...] = Field(default=(), max_length=16)


def _new_command_id() -> str:
    return uuid.uuid4().hex


class Command(Message):
    """An operator command, sent as a Zenoh query to ``pin/<robot_id>/cmd/<issuer>``.

    ``issuer`` must equal the key's last chunk: the router's access control lets each station use only
    its own chunk, so the device knows the issuer from the key, not from what the payload claims. An
    insert carries the planned target: its depth and, in ``target_m``, its position in the template
    frame (``z`` equal to the depth; x and y the plan's lateral offset, 0 on the planned line).
    """

    SCHEMA: ClassVar[str] = "pin.Command/2"
    seq: int = Field(ge=0, default=0)
    command: CommandKind
    command_id: str = Field(default_factory=_new_command_id, min_length=1, max_length=64)
    issuer: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")
    target_depth_m: float | None = Field(default=None, gt=0.0, le=0.2)
    target_m: Vector3 | None = Field(default=None, description="insert: the planned target, template frame")

    @model_validator(mode="after")
    def _insert_needs_depth(self) -> Command:
        if self.command is CommandKind.INSERT and self.target_depth_m is None:
            raise ValueError("insert needs target_depth_m")
        if self.command is not CommandKind.INSERT and (self.target_depth_m is not None or self.target_m is not None):
            raise ValueError(f"{self.command.value} takes no target")
        if self.target_m is not None and self.target_depth_m is not None \
                and abs(self.target_m.z - self.target_depth_m) > 1e-9:
            raise ValueError(f"target_m.z {self.target_m.z} differs from target_depth_m {self.target_depth_m}")
        return self

    @property
    def lateral_target_m(self) -> tuple[float, float]:
        """The planned target's (x, y) in the template frame (0, 0 when the command names none)."""
        return (self.target_m.x, self.target_m.y) if self.target_m is not None else (0.0, 0.0)


#: In a refused arm's or insert's ``CommandAck.detail``: the device's start interlock objected (its loop
#: or bus is not keeping time, or no tracker fix is fused; ``DeviceStatus.not_ready`` says why). Such a
#: command may be sent again.
NOT_READY = "the device is not ready"


class CommandAck(Message):
    """The device's answer to a command: accepted or refused, and the state after handling it."""

    SCHEMA: ClassVar[str] = "pin.CommandAck/1"
    command_id: str = Field(min_length=1, max_length=64)
    command: CommandKind
    accepted: bool
    state: DeviceState
    detail: str = Field(max_length=500)
    drives_stopped: bool = Field(description="true when the drives have been sent a stop this period")


#: The message type carried on each data topic (see :mod:`protocol.keys`).
TOPIC_MESSAGES: dict[str, type[Message]] = {
    "tip_pose": TipPose,
    "wrench": Wrench,
    "heading": Heading,
    "state": DeviceStatus,
    "controller": ControllerStatus,
    "events": Event,
    "imaging": ImagingTip,
    "sim_truth": SimTruth,
}

ALL_MESSAGES: tuple[type[Message], ...] = (
    TipPose,
    Wrench,
    Heading,
    DeviceStatus,
    ControllerStatus,
    Event,
    ImagingTip,
    Command,
    CommandAck,
    DeviceInfo,
    SimFault,
    SimTruth,
)
