"""Telemetry off the real-time path: the control thread hands a period's values to a latest-wins slot,
and a publisher thread builds the messages and puts them on Zenoh.

Serialisation (pydantic models, JSON) and Zenoh's ``put`` never run on the control thread: its hand-off
is one attribute store and an ``Event.set``. Nor do they run *while* the control thread works: the
GIL is shared fairly, whatever the threads' priorities, so a publisher building messages during a
tick would take half of the GIL from it (measured on this machine kind: the estimate's p99 doubled,
three CAN sends took 0.4 ms). The loop closes a gate for the length of each tick and the publisher
builds one message at a time, only while the gate is open (the control thread asleep until its next
deadline); at most one message's build overlaps a tick. It runs under SCHED_FIFO below the control
thread, so no ordinary process can preempt it while it holds the GIL. When the publisher falls
behind, a newer period replaces the unsent one (counted in ``telemetry_dropped`` on the state key);
events (state changes, commands) are never dropped: the publisher drains the supervisor's queue, in
order, before each period's telemetry, and once more when it stops. The loop's phase timing lives in a
thread writes one row of per period; the publisher turns it into p99s twice a second
(``DeviceStatus.timing``).

``InlineTelemetry`` publishes on the caller's thread: the lockstep study and tests use it, so a run
stays a function of its seed.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from device.canbus import Measurements
from device.controller import ControlOutput
from device.estimator import TipEstimate
from device.rtgate import RealtimeGate
from device.supervisor import LATCHED_STATES, Supervisor
from protocol.can_frames import FT_STATUS_SATURATED
from protocol.cia402 import DriveState
from protocol.keys import Topic
from protocol.messages import (
    ControllerStatus,
    DeviceState,
    DeviceStatus,
    DriveStatus,
    Event,
    Heading,
    LoopTiming,
    Message,
    Pose,
    Quaternion,
    ReasonCode,
    Time,
    TipPose,
    Vector3,
    Wrench,
)
from protocol.runtime import CollectorPacing, set_realtime

logger = logging.getLogger(__name__)

#: Columns of the phase ring buffer, in the order the loop writes them (seconds).
PHASES = ("sync_to_pdos_s", "checks_s", "estimate_s", "control_s", "command_s", "publish_s", "work_s", "tick_s",
          "period_error_s", "late")
TIMING_EVERY_S = 0.5


class Publisher(Protocol):
    """The publishing surface of ``device.node.DeviceNode`` (a study's null node has it too)."""

    robot_id: str

    def next_seq(self, topic: Topic) -> int: ...

    def publish(self, topic: Topic, msg: Message) -> None: ...

    @property
    def rejected(self) -> int: ...


@dataclass(frozen=True, kw_only=True)
class Snapshot:
    """One period's values, as the control thread left them (nothing in it is mutated afterwards)."""

    meas: Measurements
    tip: TipEstimate
    out: ControlOutput
    state: DeviceState
    reason: str
    reason_code: ReasonCode
    target_depth_m: float | None
    overruns: int
    missed_can_cycles: int
    imaging_gated: int = 0
    imaging_reacquired: int = 0
    target_lateral_m: tuple[float, float] = (0.0, 0.0)  # the planned target's (x, y), template frame
    imaging_reacquire_refused: int = 0
    imaging_registration_shift_m: float = 0.0


class PhaseLog:
    """A ring buffer of the last periods' phase times; written by the control thread, read by the publisher."""

    def __init__(self, window: int = 1000) -> None:
        self.rows = np.zeros((window, len(PHASES)))
        self.count = 0

    def add(self, row: tuple[float, ...]) -> None:
        self.rows[self.count % len(self.rows)] = row
        self.count += 1

    def late_in_last(self, periods: int) -> tuple[int, int]:
        """How many of the last ``periods`` periods (at most the window's) ended late, and how many there were."""
        n = min(periods, self.count, len(self.rows))
        end = self.count % len(self.rows)
        late = self.rows[:, -1]
        if n <= end:
            return int(late[end - n:end].sum()), n
        return int(late[:end].sum() + late[len(self.rows) - (n - end):].sum()), n

    def summary(self) -> LoopTiming:
        n = min(self.count, len(self.rows))
        if n == 0:
            return LoopTiming(window_periods=0, **{k: 0.0 for k in PHASES[:-1]}, late_periods=0)
        rows = self.rows[:n].copy()  # a row being written meanwhile only moves a percentile by one sample
        p99 = np.percentile(rows[:, :-1], 99, axis=0, method="inverted_cdf")  # protocol.stats' definition
        return LoopTiming(window_periods=n, **{k: float(v) for k, v in zip(PHASES[:-1], p99, strict=True)},
                          late_periods=int(rows[:, -1].sum()))


def _tip_quaternion(slope_x: float, slope_y: float, phi: float) -> Quaternion:
    """Orientation of the tip: z axis along the tip direction, rolled by the bevel angle phi."""
    dx, dy, dz = slope_x, slope_y, 1.0
    norm = math.sqrt(dx * dx + dy * dy + dz * dz)
    dx, dy, dz = dx / norm, dy / norm, dz / norm
    angle = math.acos(max(-1.0, min(1.0, dz)))
    axis_norm = math.hypot(dx, dy)
    if axis_norm < 1e-12:
        qa = (0.0, 0.0, 0.0, 1.0)
    else:
        s = math.sin(angle / 2) / axis_norm
        qa = (-dy * s, dx * s, 0.0, math.cos(angle / 2))
    qr = (0.0, 0.0, math.sin(phi / 2), math.cos(phi / 2))
    ax, ay, az, aw = qa
    bx, by, bz, bw = qr
    return Quaternion(
        x=aw * bx + ax * bw + ay * bz - az * by,
        y=aw * by - ax * bz + ay * bw + az * bx,
        z=aw * bz + ax * by - ay * bx + az * bw,
        w=aw * bw - ax * bx - ay * by - az * bz,
    )


class TelemetryBuilder:
    """Builds and publishes the messages of one period, and the supervisor's events."""

    def __init__(self, node: Publisher, supervisor: Supervisor, *, controller: str, period_s: float,
                 phases: PhaseLog) -> None:
        self._node = node
        self._sup = supervisor
        self._controller = controller
        self._period_s = period_s
        self.phases = phases
        self.dropped = 0
        self._timing: LoopTiming | None = None
        self._not_ready: str | None = None
        self._timing_at = -math.inf

    def publish_events(self) -> None:
        node = self._node
        for ev in self._sup.drain_events():
            node.publish(Topic.EVENTS, Event(
                robot_id=node.robot_id, seq=node.next_seq(Topic.EVENTS), t_ns=time.time_ns(), kind=ev.kind,
                state=ev.state, detail=ev.detail[:500], reason_code=ev.code, command_id=ev.command_id,
            ))

    def publish_period(self, snap: Snapshot, gate: Callable[[], object] = lambda: None) -> None:
        """Build and publish the period's messages; ``gate()`` is called before each (it waits while the
        control thread is in a tick)."""
        node, rid = self._node, self._node.robot_id
        meas, tip, out, state, target = snap.meas, snap.tip, snap.out, snap.state, snap.target_depth_m
        t_ns = meas.t_ns
        phi = meas.rotation.position
        gate()
        node.publish(Topic.TIP_POSE, TipPose(
            robot_id=rid, seq=node.next_seq(Topic.TIP_POSE), t_ns=t_ns, timestamp=Time.from_ns(t_ns),
            pose=Pose(position=Vector3(x=tip.x_m, y=tip.y_m, z=tip.z_m),
                      orientation=_tip_quaternion(tip.slope_x, tip.slope_y, phi)),
            depth_m=meas.rail.position, target_depth_m=target, lateral_error_m=tip.lateral_error_m, source=tip.source,
        ))
        f, tq = meas.force_n, meas.torque_nm
        gate()
        node.publish(Topic.WRENCH, Wrench(
            robot_id=rid, seq=node.next_seq(Topic.WRENCH), t_ns=t_ns,
            force_n=Vector3(x=f[0], y=f[1], z=f[2]), torque_nm=Vector3(x=tq[0], y=tq[1], z=tq[2]),
            saturated=bool(meas.ft_status & FT_STATUS_SATURATED),
        ))
        gate()
        node.publish(Topic.HEADING, Heading(
            robot_id=rid, seq=node.next_seq(Topic.HEADING), t_ns=t_ns, heading_x_rad=math.atan(tip.slope_x),
            heading_y_rad=math.atan(tip.slope_y), deviation_rad=math.atan(math.hypot(tip.slope_x, tip.slope_y)),
            bevel_angle_rad=math.remainder(phi, 2 * math.pi),
        ))
        now = time.monotonic()
        if now - self._timing_at >= TIMING_EVERY_S:
            self._timing, self._timing_at = self.phases.summary(), now
            not_ready = self._sup.not_ready()
            self._not_ready = not_ready[:200] if not_ready is not None else None
        gate()
        node.publish(Topic.STATE, DeviceStatus(
            robot_id=rid, seq=node.next_seq(Topic.STATE), t_ns=t_ns, state=state, reason=snap.reason[:200],
            reason_code=snap.reason_code, abort_latched=state in LATCHED_STATES, depth_m=meas.rail.position,
            target_depth_m=target,
            target_m=(Vector3(x=snap.target_lateral_m[0], y=snap.target_lateral_m[1], z=target)
                      if target is not None else None),
            drives=tuple(
                DriveStatus(name=name, statusword=d.statusword, enabled=d.state is DriveState.OPERATION_ENABLED,
                            fault=d.state is DriveState.FAULT, position=d.position, velocity=d.velocity,
                            effort=d.effort)
                for name, d in (("rail", meas.rail), ("rotation", meas.rotation))
            ),
            overruns=snap.overruns, missed_can_cycles=snap.missed_can_cycles, rejected_messages=node.rejected,
            telemetry_dropped=self.dropped, imaging_gated=snap.imaging_gated,
            imaging_reacquired=snap.imaging_reacquired, imaging_reacquire_refused=snap.imaging_reacquire_refused,
            imaging_registration_shift_m=snap.imaging_registration_shift_m, timing=self._timing,
            not_ready=self._not_ready,
        ))
        gate()
        node.publish(Topic.CONTROLLER, ControllerStatus(
            robot_id=rid, seq=node.next_seq(Topic.CONTROLLER), t_ns=t_ns, controller=self._controller,
            status=out.status, compute_time_s=out.compute_time_s, gate_wait_s=out.gate_wait_s,
            compute_cpu_s=out.compute_cpu_s, period_s=self._period_s, iterations=out.iterations,
            cost=out.cost, lateral_error_x_m=tip.x_m, lateral_error_y_m=tip.y_m,
            insertion_velocity_cmd_m_s=out.insertion_velocity_m_s,
            rotation_velocity_cmd_rad_s=out.rotation_velocity_rad_s,
            predicted_tip_path_m=tuple(Vector3(x=x, y=y, z=z) for x, y, z in out.predicted_tip_path_m),
            planned_force_n=out.planned_force_n, planned_torque_nm=out.planned_torque_nm,
        ))


class InlineTelemetry:
    """Publishes each period on the control thread itself (lockstep runs and tests: deterministic)."""

    error: BaseException | None = None  # an inline publisher's failure raises on the caller's thread

    def __init__(self, builder: TelemetryBuilder) -> None:
        self.builder = builder

    def offer(self, snap: Snapshot) -> None:
        self.builder.publish_events()
        self.builder.publish_period(snap)

    def flush_events(self) -> None:
        self.builder.publish_events()

    def close(self) -> None:
        self.builder.publish_events()


class ThreadedTelemetry:
    """The device's publisher thread behind a latest-wins slot.

    Example::

        telemetry = ThreadedTelemetry(builder, gate).start()
        telemetry.offer(snapshot)      # control thread: constant time, never blocks
        telemetry.close()              # publishes the events still queued, then stops
    """

    def __init__(self, builder: TelemetryBuilder, gate: RealtimeGate, *,
                 realtime_priority: int | None = None, collector: CollectorPacing | None = None,
                 between_ticks: tuple[Callable[[], object], ...] = ()) -> None:
        """``gate``: open while the control thread is between ticks (``device.rtgate``);
        ``realtime_priority``: SCHED_FIFO priority of the publisher (below the control thread's)."""
        self.builder = builder
        self._gate = gate.wait
        self._collector = collector
        self._between_ticks = between_ticks  # other work that must not run during a tick (prefetching)
        self._priority = realtime_priority
        self._slot: Snapshot | None = None
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="telemetry", daemon=True)
        self.error: BaseException | None = None

    def start(self) -> ThreadedTelemetry:
        self._thread.start()
        return self

    def offer(self, snap: Snapshot) -> None:
        if self._slot is not None:  # the publisher has not taken the last one: it is replaced
            self.builder.dropped += 1
        self._slot = snap
        self._wake.set()

    def flush_events(self) -> None:
        self._wake.set()

    def _run(self) -> None:
        set_realtime(self._priority, "telemetry publisher")
        builder = self.builder
        while not self._stop.is_set():
            self._wake.wait(0.1)
            self._wake.clear()
            snap, self._slot = self._slot, None
            try:
                self._gate()
                builder.publish_events()
                if snap is not None:
                    builder.publish_period(snap, self._gate)
                for work in self._between_ticks:
                    self._gate()
                    work()
                if self._collector is not None:
                    self._gate()
                    self._collector.maybe_collect()  # the process's garbage collection, between ticks
            except Exception as exc:  # noqa: BLE001 - logged once (the thread ends); the loop faults on it
                logger.exception("telemetry publisher failed; the loop faults (TELEMETRY_FAILED)")
                self.error = exc
                return
        builder.publish_events()

    def close(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s)
