"""The control loop: one thread, absolute deadlines, SYNC -> measure -> decide -> command -> publish.

Each period the loop sends SYNC and collects the nodes' PDOs (the CAN master), runs the supervisor's
checks, runs the controller when INSERTING, commands the drives (enabled states: the controller's
velocities; ABORTED and FAULT: quick stop, every period), and publishes telemetry. Deadlines are
absolute (``next += period``) on the monotonic clock; a period that ends late counts as an overrun.
"""

from __future__ import annotations

import gc
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from device.canbus import NODE_NAMES, CanMaster, DriveOutput, DriveReading, Measurements
from device.config import DeviceConfig
from device.controller import ControlInputs, Controller, ControlOutput
from device.errors import BusError
from device.estimator import NeedleEstimator, TipEstimate
from device.node import DeviceNode
from device.supervisor import ENABLED_STATES, LATCHED_STATES, STOPPED_STATES, Supervisor
from protocol.can_frames import FT_NODE, FT_STATUS_FAULT, FT_STATUS_SATURATED
from protocol.cia402 import Controlword, DriveState, Mode
from protocol.keys import Topic
from protocol.messages import (
    ControllerStatus,
    DeviceState,
    DeviceStatus,
    DriveStatus,
    Event,
    Heading,
    Pose,
    Quaternion,
    ReasonCode,
    Time,
    TipPose,
    Vector3,
    Wrench,
)
from protocol.runtime import set_realtime

logger = logging.getLogger(__name__)

_IDLE_OUTPUT = ControlOutput(0.0, 0.0, "idle", 0.0)
_OUT_OF_TISSUE_M = 1e-3  # below this rail position a reset starts a new track (the estimator forgets)
R = ReasonCode

#: Controlword that moves a drive one step towards OPERATION ENABLED.
_ENABLE_STEP = {
    DriveState.SWITCH_ON_DISABLED: Controlword.SHUTDOWN,
    DriveState.READY_TO_SWITCH_ON: Controlword.SWITCH_ON,
    DriveState.SWITCHED_ON: Controlword.ENABLE_OPERATION,
    DriveState.OPERATION_ENABLED: Controlword.ENABLE_OPERATION,
    DriveState.QUICK_STOP_ACTIVE: Controlword.DISABLE_VOLTAGE,
}


@dataclass
class LoopCounters:
    ticks: int = 0
    overruns: int = 0
    overrun_streak: int = 0
    missed_can_cycles: int = 0
    missed_streak: int = 0
    stale_streak: int = 0
    overspeed_streak: int = 0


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


class ControlLoop:
    def __init__(self, config: DeviceConfig, *, master: CanMaster, supervisor: Supervisor,
                 controller: Controller, estimator: NeedleEstimator, node: DeviceNode,
                 clock: Callable[[], float] = time.monotonic) -> None:
        """``clock``: monotonic seconds; a lockstep study passes the plant's time."""
        self._clock = clock
        self._cfg = config
        self._period_s = config.loop.period_s
        self._master = master
        self._sup = supervisor
        self._controller = controller
        self._estimator = estimator
        self._node = node
        self.counters = LoopCounters()
        #: start times of the last periods (monotonic), for the loop's own timing figures
        self.period_starts: deque[float] = deque(maxlen=200_000)
        self._arming_since: float | None = None
        self._fault_reset_ticks = 0
        self._emcy_seen = 0
        self._last_state = supervisor.state

    # --- run ----------------------------------------------------------------------------------

    def run(self, stop: threading.Event) -> None:
        """Run periods until ``stop`` is set; a bus failure latches FAULT and ends the loop."""
        set_realtime(self._cfg.loop.realtime_priority, "control loop")
        gc.freeze()  # everything allocated so far is never scanned again: shorter collector pauses
        period = self._period_s
        next_t = time.monotonic()
        starts = self.period_starts
        try:
            while not stop.is_set():
                starts.append(time.monotonic())
                try:
                    self.tick()
                except BusError as exc:
                    self._sup.fault(f"CAN bus failed: {exc}", R.CAN_BUS_ERROR)
                    self._publish_events()
                    logger.error("control loop stopped: %s", exc)
                    return
                next_t = self._wait_next(next_t, period)
        finally:
            logger.info("loop timing: %s", self.timing_summary())

    def timing_summary(self) -> str:
        """The period error |start interval - period| over the last periods (the loop's own clock)."""
        starts = list(self.period_starts)
        errors = sorted(abs(b - a - self._period_s) for a, b in zip(starts, starts[1:], strict=False))
        if not errors:
            return "no periods"

        def pct(q: float) -> float:
            return errors[min(len(errors) - 1, int(q * (len(errors) - 1)))] * 1e3
        return (f"{len(errors)} periods, |interval - period| median {pct(0.5):.3f} ms, p99 {pct(0.99):.3f} ms, "
                f"max {errors[-1] * 1e3:.3f} ms; overruns {self.counters.overruns}")

    def _wait_next(self, next_t: float, period: float) -> float:
        """Sleep until the next absolute deadline; count a period that ended late as an overrun."""
        next_t += period
        slack = next_t - time.monotonic()
        if slack < 0:
            self.counters.overruns += 1
            self.counters.overrun_streak += 1
            if slack < -period:  # more than a whole period late: re-phase instead of bursting
                next_t = time.monotonic()
        else:
            self.counters.overrun_streak = 0
            time.sleep(slack)
        return next_t

    def tick(self) -> None:
        meas = self._master.cycle()
        now = self._clock()
        self.counters.ticks += 1
        self._check(meas, now)
        tip = self._estimator.update(meas, now)
        if not tip.valid and self._sup.state in ENABLED_STATES:
            self._sup.fault("the needle-state estimate diverged", R.ESTIMATOR_DIVERGED)
        state, _reason, target = self._sup.snapshot()
        out = _IDLE_OUTPUT
        if state is DeviceState.INSERTING and target is not None:
            out = self._controller.step(ControlInputs(
                depth_m=meas.rail.position, target_depth_m=target, tip_x_m=tip.x_m, tip_y_m=tip.y_m,
                slope_x=tip.slope_x, slope_y=tip.slope_y, phi_rad=meas.rotation.position, dt_s=self._period_s,
                target_x_m=tip.target_x_m, target_y_m=tip.target_y_m, model=tip.model,
            ))
            if out.status != "ok":
                self._sup.fault(f"controller {self._controller.name} failed: {out.status}", R.CONTROLLER_FAILED)
                out = _IDLE_OUTPUT
            elif out.insertion_velocity_m_s == 0.0:
                self._sup.advance(DeviceState.TARGET_REACHED, f"depth {meas.rail.position * 1e3:.3f} mm",
                                  R.TARGET_REACHED)
                out = _IDLE_OUTPUT
            elif tip.lateral_error_m > self._cfg.safety.max_lateral_m:
                self._sup.fault(f"tip {tip.lateral_error_m * 1e3:.2f} mm off the line", R.LIMIT_LATERAL)
                out = _IDLE_OUTPUT
        state = self._sup.state
        self._command(state, meas, out)
        if state in LATCHED_STATES:
            self._sup.stop_sent()
        self._publish(meas, tip, out, state, target)

    # --- checks -------------------------------------------------------------------------------

    def _check(self, meas: Measurements, now: float) -> None:
        """The watchdogs and limits of one period. Each fault latches once (the supervisor ignores repeats)."""
        cfg, sup, c = self._cfg, self._sup, self.counters
        safety = cfg.safety
        state = sup.state
        if meas.complete:
            c.missed_streak = 0
        else:
            c.missed_can_cycles += 1
            c.missed_streak += 1
        c.stale_streak = c.stale_streak + 1 if meas.stale_counter else 0
        active = state in ENABLED_STATES
        if active:
            if c.stale_streak >= cfg.loop.max_missed_cycles:
                nodes = ", ".join(NODE_NAMES.get(n, str(n)) for n in meas.stale_counter)
                code = R.FT_FROZEN if FT_NODE in meas.stale_counter else R.CAN_TIMEOUT
                sup.fault(f"frozen data from {nodes}: sample counter not following SYNC", code)
            if c.missed_streak >= cfg.loop.max_missed_cycles:
                ids = ", ".join(f"0x{i:03x}" for i in meas.missing)
                sup.fault(f"CAN: no PDO {ids} for {c.missed_streak} periods", R.CAN_TIMEOUT)
            silent = self._master.silent_nodes(safety.node_heartbeat_timeout_s)
            if silent:
                names = ", ".join(NODE_NAMES[n] for n in silent)
                sup.fault(f"heartbeat lost: {names}", R.NODE_HEARTBEAT_LOST)
            if len(self._master.emergencies) > self._emcy_seen:
                node, code = self._master.emergencies[-1]
                sup.fault(f"EMCY 0x{code:04x} from {NODE_NAMES.get(node, node)}", R.DRIVE_FAULT)
            for name, drive in (("rail", meas.rail), ("rotation", meas.rotation)):
                if drive.state in (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE):
                    sup.fault(f"{name} drive reports FAULT (statusword 0x{drive.statusword:04x})", R.DRIVE_FAULT)
            if meas.ft_status & FT_STATUS_FAULT:
                sup.fault("F/T sensor reports a fault", R.FT_FAULT)
            if meas.ft_status & FT_STATUS_SATURATED:
                sup.fault("F/T sensor saturated", R.FT_SATURATED)
            lim = cfg.limits
            if abs(meas.force_n[2]) > lim.max_axial_force_n:
                sup.fault(f"axial force {meas.force_n[2]:.2f} N beyond {lim.max_axial_force_n} N", R.LIMIT_AXIAL_FORCE)
            bending = math.hypot(meas.force_n[0], meas.force_n[1])
            if bending > safety.max_bending_force_n:
                sup.fault(f"lateral force at the base {bending:.2f} N beyond {safety.max_bending_force_n} N",
                          R.LIMIT_BENDING)
            if meas.rail.position > lim.max_depth_m:
                sup.fault(f"depth {meas.rail.position * 1e3:.2f} mm beyond {lim.max_depth_m * 1e3:.1f} mm",
                          R.LIMIT_DEPTH)
            fast = abs(meas.rail.velocity) > safety.overspeed_factor * lim.max_insertion_speed_m_s or \
                abs(meas.rotation.velocity) > safety.overspeed_factor * lim.max_rotation_speed_rad_s
            c.overspeed_streak = c.overspeed_streak + 1 if fast else 0
            if c.overspeed_streak * self._period_s > safety.overspeed_s:
                sup.fault(f"overspeed for {c.overspeed_streak} periods: rail {meas.rail.velocity * 1e3:.1f} mm/s, "
                          f"rotation {meas.rotation.velocity:.1f} rad/s", R.LIMIT_SPEED)
            if c.overrun_streak >= safety.max_overrun_streak:
                sup.fault(f"{c.overrun_streak} control periods in a row ended late", R.OVERRUN_STREAK)
        self._emcy_seen = len(self._master.emergencies)
        state = sup.state
        if state is DeviceState.ARMING:
            if self._arming_since is None:
                self._arming_since = now
                self._master.resend_mode()
            if all(d.state is DriveState.OPERATION_ENABLED and d.mode == Mode.CYCLIC_SYNC_VELOCITY
                   for d in (meas.rail, meas.rotation)):
                sup.advance(DeviceState.ARMED, "both drives OPERATION ENABLED", R.OPERATOR)
            elif now - self._arming_since > cfg.loop.arm_timeout_s:
                sup.fault(
                    f"drives not enabled within {cfg.loop.arm_timeout_s} s "
                    f"(rail {meas.rail.state.value}, rotation {meas.rotation.state.value})", R.DRIVES_NOT_ENABLED,
                )
        else:
            self._arming_since = None
        if state is DeviceState.RETRACTING and meas.rail.position <= safety.retract_to_m:
            sup.retracted(f"retracted to {meas.rail.position * 1e3:.2f} mm")

    # --- outputs ------------------------------------------------------------------------------

    def _controlword(self, state: DeviceState, drive: DriveReading) -> int:
        if state in STOPPED_STATES:
            return Controlword.QUICK_STOP
        if state is DeviceState.ARMING:
            return _ENABLE_STEP.get(drive.state, Controlword.SHUTDOWN)
        if state in ENABLED_STATES:
            return Controlword.ENABLE_OPERATION
        # IDLE: power off; after a reset, pulse fault reset for a few periods to clear drive faults.
        if self._fault_reset_ticks > 0 and drive.state is DriveState.FAULT:
            return Controlword.FAULT_RESET if self._fault_reset_ticks % 2 == 0 else Controlword.SHUTDOWN
        return Controlword.SHUTDOWN

    def _command(self, state: DeviceState, meas: Measurements, out: ControlOutput) -> None:
        if state is DeviceState.IDLE and self._last_state is not DeviceState.IDLE:
            self._fault_reset_ticks = 20
            self._controller.reset()
            if meas.rail.position < _OUT_OF_TISSUE_M:  # a new needle track: forget the old path
                self._estimator.reset()
        self._last_state = state
        if self._fault_reset_ticks > 0:
            self._fault_reset_ticks -= 1
        moving = state is DeviceState.INSERTING
        v_rail = out.insertion_velocity_m_s if moving else 0.0
        v_rot = out.rotation_velocity_rad_s if moving else 0.0
        if state is DeviceState.RETRACTING:  # withdraw slowly along the axis, no rotation
            v_rail, v_rot = -self._cfg.safety.retract_speed_m_s, 0.0
        self._master.command(
            rail=DriveOutput(self._controlword(state, meas.rail), v_rail),
            rotation=DriveOutput(self._controlword(state, meas.rotation), v_rot),
            mode=Mode.CYCLIC_SYNC_VELOCITY,
        )

    def _publish_events(self) -> None:
        node = self._node
        for ev in self._sup.drain_events():
            node.publish(Topic.EVENTS, Event(
                robot_id=node.robot_id, seq=node.next_seq(Topic.EVENTS), t_ns=time.time_ns(), kind=ev.kind,
                state=ev.state, detail=ev.detail[:500], reason_code=ev.code, command_id=ev.command_id,
            ))

    def _publish(self, meas: Measurements, tip: TipEstimate, out: ControlOutput, state: DeviceState,
                 target: float | None) -> None:
        node, rid, t_ns = self._node, self._node.robot_id, meas.t_ns
        self._publish_events()
        phi = meas.rotation.position
        node.publish(Topic.TIP_POSE, TipPose(
            robot_id=rid, seq=node.next_seq(Topic.TIP_POSE), t_ns=t_ns, timestamp=Time.from_ns(t_ns),
            pose=Pose(position=Vector3(x=tip.x_m, y=tip.y_m, z=tip.z_m),
                      orientation=_tip_quaternion(tip.slope_x, tip.slope_y, phi)),
            depth_m=meas.rail.position, target_depth_m=target, lateral_error_m=tip.lateral_error_m, source=tip.source,
        ))
        f, tq = meas.force_n, meas.torque_nm
        node.publish(Topic.WRENCH, Wrench(
            robot_id=rid, seq=node.next_seq(Topic.WRENCH), t_ns=t_ns,
            force_n=Vector3(x=f[0], y=f[1], z=f[2]), torque_nm=Vector3(x=tq[0], y=tq[1], z=tq[2]),
            saturated=bool(meas.ft_status & FT_STATUS_SATURATED),
        ))
        hx, hy = math.atan(tip.slope_x), math.atan(tip.slope_y)
        node.publish(Topic.HEADING, Heading(
            robot_id=rid, seq=node.next_seq(Topic.HEADING), t_ns=t_ns, heading_x_rad=hx, heading_y_rad=hy,
            deviation_rad=math.atan(math.hypot(tip.slope_x, tip.slope_y)),
            bevel_angle_rad=math.remainder(phi, 2 * math.pi),
        ))
        _state, reason, _target = self._sup.snapshot()
        c = self.counters
        node.publish(Topic.STATE, DeviceStatus(
            robot_id=rid, seq=node.next_seq(Topic.STATE), t_ns=t_ns, state=state, reason=reason[:200],
            reason_code=self._sup.code, abort_latched=state in LATCHED_STATES, depth_m=meas.rail.position,
            target_depth_m=target,
            drives=tuple(
                DriveStatus(name=name, statusword=d.statusword, enabled=d.state is DriveState.OPERATION_ENABLED,
                            fault=d.state is DriveState.FAULT, position=d.position, velocity=d.velocity,
                            effort=d.effort)
                for name, d in (("rail", meas.rail), ("rotation", meas.rotation))
            ),
            overruns=c.overruns, missed_can_cycles=c.missed_can_cycles, rejected_messages=node.decoder.rejected,
        ))
        node.publish(Topic.CONTROLLER, ControllerStatus(
            robot_id=rid, seq=node.next_seq(Topic.CONTROLLER), t_ns=t_ns, controller=self._controller.name,
            status=out.status, compute_time_s=out.compute_time_s, period_s=self._period_s, iterations=out.iterations,
            cost=out.cost, lateral_error_x_m=tip.x_m, lateral_error_y_m=tip.y_m,
            insertion_velocity_cmd_m_s=out.insertion_velocity_m_s,
            rotation_velocity_cmd_rad_s=out.rotation_velocity_rad_s,
            predicted_tip_path_m=tuple(Vector3(x=x, y=y, z=z) for x, y, z in out.predicted_tip_path_m),
            planned_force_n=out.planned_force_n, planned_torque_nm=out.planned_torque_nm,
        ))
