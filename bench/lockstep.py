"""The lockstep harness: the device's own loop against the emulated hardware, faster than real time.

The same code as the live loop (``device.loop.ControlLoop`` with its CAN master, supervisor,
estimator and controller) runs against the emulated hardware (``sim.hardware.EmulatedHardware``: the
plant, the CANopen nodes, the sensors) over python-can's in-process ``virtual`` bus, so frame
encoding and quantisation are part of it. Lockstep: every SYNC the device sends is handled by the
nodes before the device reads the bus, and both sides' clocks are the plant's time.

The device side learns only what it would on the robot: the CAN frames and the tracker's fixes
(capture stamp, position, the tracker's own quality figure). The plant's truth is read here, on the
harness side, for scoring only. Used by the accuracy study, the benches and the tests.
"""

from __future__ import annotations

import math
import time
import uuid
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field

import can

from device.canbus import CanMaster
from device.config import DeviceConfig, load_config
from device.controller import make_controller
from device.estimator import NeedleEstimator
from device.loop import ControlLoop
from device.supervisor import Supervisor
from device.telemetry import InlineTelemetry, PhaseLog, TelemetryBuilder
from protocol.codec import Decoder
from protocol.messages import CommandKind, ControllerStatus, DeviceState, ImagingTip, Message, ReasonCode
from sim.hardware import EmulatedHardware, HardwareConfig
from sim.scenario import Scenario, load_scenario

SETTLE_S = 0.3  # after the insertion ends, before the tip error is taken


class NullNode:
    """The publishing surface of ``device.node.DeviceNode`` without Zenoh: keeps compute times only."""

    robot_id = "r1"

    def __init__(self) -> None:
        self.decoder = Decoder()
        self._seq: dict[str, int] = defaultdict(int)
        self.compute_s: list[float] = []

    def next_seq(self, topic: str) -> int:
        self._seq[topic] += 1
        return self._seq[topic] - 1

    @property
    def rejected(self) -> int:
        return self.decoder.rejected

    def publish(self, _topic: object, msg: Message) -> None:
        if isinstance(msg, ControllerStatus) and msg.status == "ok" and msg.iterations > 0:
            self.compute_s.append(msg.compute_time_s)  # the MPC's solves (the held periods cost nothing)


class Lockstep:
    """The device's bus: each frame it sends is handled by the emulated nodes before it reads again."""

    def __init__(self, hw: EmulatedHardware, sim_bus: can.BusABC, dev_bus: can.BusABC) -> None:
        self.hw, self._sim, self._dev = hw, sim_bus, dev_bus
        self.channel_info = "lockstep virtual bus"

    def time(self) -> float:
        return self.hw.plant.st.time_s

    def pump(self) -> None:
        while (msg := self._sim.recv(0)) is not None:
            self.hw.handle(msg.arbitration_id, bytes(msg.data), self.time())

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._dev.send(msg)
        self.pump()
        self.hw.tick_timers(self.time())  # the nodes' heartbeats on the plant's clock

    def recv(self, timeout: float | None = None) -> can.Message | None:
        self.pump()
        return self._dev.recv(0)

    def shutdown(self) -> None:
        self._sim.shutdown()
        self._dev.shutdown()


@dataclass
class Run:
    """One insertion, scored against the plant's truth (the device never sees any of it)."""

    controller: str
    depth_mm: float
    seed: int
    error_mm: tuple[float, float, float] = (math.nan, math.nan, math.nan)  # true tip at rest - target
    estimate_error_mm: tuple[float, float] = (math.nan, math.nan)  # the device's estimate at rest - true tip
    path_max_lateral_mm: float = 0.0  # the tip's largest distance from the line, over the whole insertion
    cut_path_mm: list[float] = field(default_factory=list)  # second half: the tip's distance from the line
    estimate_track_mm: list[float] = field(default_factory=list)  # |estimate - true tip| while inserting
    final_heading_deg: float = 0.0
    turned_rad: float = 0.0
    peak_force_n: float = 0.0
    peak_torque_nm: float = 0.0
    peak_sensor_force_n: float = 0.0  # the F/T sensor's largest axial reading (its range: the stress case)
    lateral_energy_mj: float = 0.0
    insertion_s: float = 0.0  # from the insert command to the end of the insertion (the target, a fault, a hold)
    compute_s: list[float] = field(default_factory=list)
    reacquisitions: int = 0  # the estimator re-acquired the tracker (a break the F/T sensor corroborated)
    reacquisitions_refused: int = 0  # rows of agreeing fixes it refused, the F/T sensor agreeing with the model
    registration_shift_mm: float = 0.0  # the most the template hole's estimate moved once the watch began
    state: str = ""
    reason: str = ""
    wall_s: float = 0.0
    trace: dict[str, list[float]] = field(default_factory=dict)

    @property
    def lateral_mm(self) -> float:
        return math.hypot(self.error_mm[0], self.error_mm[1])

    @property
    def faulted(self) -> bool:
        """The insertion did not end at the target (a fault, a hold, or out of time)."""
        return self.state != "TARGET_REACHED"

    @property
    def revolutions(self) -> float:
        return self.turned_rad / (2.0 * math.pi)

    @property
    def cut_path_rms_mm(self) -> float:
        v = self.cut_path_mm
        return math.sqrt(sum(x * x for x in v) / len(v)) if v else math.nan

    @property
    def cut_path_max_mm(self) -> float:
        return max(self.cut_path_mm) if self.cut_path_mm else math.nan


class LockstepRig:
    """The device's loop (CAN master, supervisor, estimator, controller) and the emulated hardware on
    one in-process virtual bus, stepped together: what a study run, and a test, drives."""

    def __init__(self, scenario: Scenario, controller: str, depth_m: float, seed: int,
                 device_config: DeviceConfig | None = None) -> None:
        sc = scenario.model_copy(update={
            "noise": scenario.noise.model_copy(update={"seed": seed}),
            "target": scenario.target.model_copy(update={"depth_mm": depth_m * 1e3}),
        })
        base = device_config or load_config()
        self.config = config = base.model_copy(update={
            "controller": controller, "loop": base.loop.model_copy(update={"realtime_priority": None})})
        self.depth_m = depth_m
        channel = f"study-{uuid.uuid4().hex}"
        sim_bus = can.Bus(interface="virtual", channel=channel)
        dev_bus = can.Bus(interface="virtual", channel=channel)
        self.estimator = NeedleEstimator(config.needle, config.estimator)

        def imaging(msg: ImagingTip) -> None:  # as the device's node does: the age from the capture stamp
            p = msg.position_m
            age_s = max(0.0, (msg.t_ns - msg.captured_t_ns) / 1e9)
            self.estimator.on_imaging(p.x, p.y, p.z, self.hw.plant.st.time_s - age_s, quality=msg.quality)

        self.hw = EmulatedHardware(sim_bus, HardwareConfig(sync_period_s=config.loop.period_s, scenario=sc),
                                   publish_imaging=imaging)
        self.bus = Lockstep(self.hw, sim_bus, dev_bus)
        try:
            self.hw.boot()
            master = CanMaster(config.can, period_s=config.loop.period_s, bus=self.bus,  # type: ignore[arg-type]
                               clock=self.bus.time, wait_clock=lambda: 0.0)  # all PDOs are in when SYNC returns
            master.start_nodes()
            self.sup = Supervisor(max_depth_m=config.limits.max_depth_m,
                                  max_target_offset_m=config.safety.max_lateral_m / 2)
            self.node = NullNode()
            self.controller = make_controller(config)
            phases = PhaseLog()
            telemetry = InlineTelemetry(TelemetryBuilder(self.node, self.sup, controller=self.controller.name,
                                                         period_s=config.loop.period_s, phases=phases))
            self.loop = ControlLoop(config, master=master, supervisor=self.sup, controller=self.controller,
                                    estimator=self.estimator, telemetry=telemetry, phases=phases,
                                    clock=self.bus.time)
        except BaseException:
            self.bus.shutdown()
            raise

    def arm(self) -> None:
        self.sup.handle_command(CommandKind.ARM, target_depth_m=None, issuer="study")
        for _ in range(500):
            self.loop.tick()
            if self.sup.state is DeviceState.ARMED:
                return

    def close(self) -> None:
        self.bus.shutdown()


TRACE_FIELDS = ("depth_mm", "x_mm", "y_mm", "heading_x_deg", "heading_y_deg", "phi_rad", "fx_n", "fy_n", "fz_n",
                "mx_nmm", "my_nmm", "mz_nmm", "ref_x_mm", "ref_y_mm", "est_x_mm", "est_y_mm")
CUT_PATH_BIN_M = 5e-4  # the cut path is sampled once per this much depth
OUT_OF_TIME = "OUT_OF_TIME"  # a run's state when it was still inserting at its time limit (not a device state)


def parse_seeds(text: str) -> list[int]:
    """Seeds from a bench's command line: a range ``1000-1015`` (both ends included) or a list ``2,3,4``."""
    if "-" in text:
        first, last = (int(v) for v in text.split("-"))
        return list(range(first, last + 1))
    return [int(v) for v in text.split(",")]


def run_once(scenario: Scenario, controller: str, depth_m: float, seed: int,
             device_config: DeviceConfig | None = None, *, trace_every: int = 0,
             target_step_m: float = 0.0, on_rig: Callable[[LockstepRig], None] | None = None) -> Run:
    """One insertion of ``controller`` to ``depth_m`` in ``scenario`` drawn for ``seed``.

    The line is the straight one from the entry to the (current) target. Scored from the plant's
    truth: the tip's error at rest ``SETTLE_S`` after the insertion ends; the path the tip cut, as its
    distance from the line once per ``CUT_PATH_BIN_M`` of depth over the second half of the insertion
    (the first half belongs to the template's entry offset, which the bevel needs depth to take back);
    the revolutions turned; the drives' peak efforts; the estimator's error against the true tip.

    ``trace_every``: keep the true tip, heading, base wrench and estimate every that many periods (0: none).
    ``target_step_m``: at half depth the station re-plans the target sideways (x) by this much, with a
    new insert command (the only way a target reaches the device): the step response of Fig. 7b.
    ``on_rig``: called with the rig before the insertion starts (a bench instruments it).
    """
    t_wall = time.perf_counter()
    rig = LockstepRig(scenario, controller, depth_m, seed, device_config)
    if on_rig is not None:
        on_rig(rig)
    hw, loop, sup, config = rig.hw, rig.loop, rig.sup, rig.config
    step = 0.0
    run = Run(controller, depth_m * 1e3, seed)
    try:
        rig.arm()
        sup.handle_command(CommandKind.INSERT, target_depth_m=depth_m, issuer="study")
        t_insert = hw.plant.st.time_s
        # out of time: four times the insertion at full speed (the MPC inserts at about half of it, and
        # slower where the force-aware speed slows it), and a run still inserting then is not a success
        limit_s = t_insert + depth_m / config.limits.max_insertion_speed_m_s * 4 + 5
        phi_prev = hw.plant.st.phi
        ticks = 0
        next_bin = depth_m / 2
        trace: dict[str, list[float]] = {k: [] for k in TRACE_FIELDS} if trace_every else {}
        while sup.state is DeviceState.INSERTING and hw.plant.st.time_s < limit_s:
            loop.tick()
            out, st = hw.plant.outputs, hw.plant.st
            if target_step_m and st.s >= depth_m / 2 and not step:
                step = target_step_m
                sup.handle_command(CommandKind.INSERT, target_depth_m=depth_m, issuer="study",
                                   target_lateral_m=(target_step_m, 0.0))
            tx, ty, _tz = hw.plant.target_m(depth_m)
            tx += step
            along = min(1.0, max(0.0, out.tip_m[2] / depth_m))  # the line from the entry to the target
            off = math.hypot(out.tip_m[0] - tx * along, out.tip_m[1] - ty * along) * 1e3
            run.path_max_lateral_mm = max(run.path_max_lateral_mm, off)
            if out.tip_m[2] >= next_bin:
                run.cut_path_mm.append(off)
                next_bin += CUT_PATH_BIN_M
            est = loop.last_tip
            if est is not None and ticks % 10 == 0:
                run.estimate_track_mm.append(math.hypot(est.x_m - out.tip_m[0], est.y_m - out.tip_m[1]) * 1e3)
            ticks += 1
            if trace_every and ticks % trace_every == 0:
                f, m = out.base_force_body_n, out.base_torque_body_nm
                c, sn = math.cos(st.phi), math.sin(st.phi)  # the sensor turns with the needle: world axes
                ex, ey = (est.x_m * 1e3, est.y_m * 1e3) if est is not None else (math.nan, math.nan)
                for k, v in zip(TRACE_FIELDS, (
                        st.s * 1e3, out.tip_m[0] * 1e3, out.tip_m[1] * 1e3, math.degrees(math.atan(out.heading[0])),
                        math.degrees(math.atan(out.heading[1])), st.phi, c * f[0] - sn * f[1], sn * f[0] + c * f[1],
                        f[2], (c * m[0] - sn * m[1]) * 1e3, (sn * m[0] + c * m[1]) * 1e3, m[2] * 1e3,
                        tx * along * 1e3, ty * along * 1e3, ex, ey), strict=True):
                    trace[k].append(v)
            run.peak_force_n = max(run.peak_force_n, abs(hw.rail_servo.effort))
            run.peak_torque_nm = max(run.peak_torque_nm, abs(hw.rotation_servo.effort))
            run.peak_sensor_force_n = max(run.peak_sensor_force_n, abs(out.base_force_body_n[2]))
            run.lateral_energy_mj = max(run.lateral_energy_mj, out.lateral_force_energy_j * 1e3)
            run.turned_rad += abs(st.phi - phi_prev)
            phi_prev = st.phi
        run.insertion_s = hw.plant.st.time_s - t_insert
        out_of_time = sup.state is DeviceState.INSERTING
        # the seed is placed where the tip comes to rest: hold for a while after the insertion ends
        t_end = hw.plant.st.time_s + SETTLE_S
        while hw.plant.st.time_s < t_end:
            loop.tick()
        out = hw.plant.outputs
        tx, ty, tz = hw.plant.target_m(depth_m)
        tx += step
        run.trace = trace
        run.error_mm = ((out.tip_m[0] - tx) * 1e3, (out.tip_m[1] - ty) * 1e3, (out.tip_m[2] - tz) * 1e3)
        if loop.last_tip is not None:
            run.estimate_error_mm = ((loop.last_tip.x_m - out.tip_m[0]) * 1e3, (loop.last_tip.y_m - out.tip_m[1]) * 1e3)
        run.final_heading_deg = math.degrees(math.atan(math.hypot(*out.heading)))
        run.compute_s = rig.node.compute_s
        run.reacquisitions = rig.estimator.reacquisitions
        run.reacquisitions_refused = rig.estimator.reacquisitions_refused
        run.registration_shift_mm = rig.estimator.registration_shift_m * 1e3
        run.state = OUT_OF_TIME if out_of_time else sup.state.value
        run.reason = f"still inserting after {run.insertion_s:.0f} s" if out_of_time else sup.view().reason
    finally:
        rig.close()
    run.wall_s = time.perf_counter() - t_wall
    return run


@dataclass
class ForgedRun:
    """How an insertion with forged tracker fixes ended (:func:`insert_with_forged_fixes`)."""

    state: DeviceState
    code: ReasonCode | None
    forged: int  # fixes forged into the estimator
    rig: LockstepRig  # closed: its estimator's counters and its supervisor stay readable


def insert_with_forged_fixes(offset_x_m: Callable[[int], float], *, every_ticks: int, overrides: dict | None = None,
                             observe: Callable[[LockstepRig, bool], None] | None = None, depth_m: float = 0.04,
                             seed: int = 2, from_depth_m: float = 0.01, device_config: DeviceConfig | None = None,
                             on_rig: Callable[[LockstepRig], None] | None = None) -> ForgedRun:
    """A lockstep MPC insertion (the realistic scenario with ``overrides``) to ``depth_m``, into whose
    estimator, from ``from_depth_m`` on, every ``every_ticks``-th period a tracker fix goes that lies
    ``offset_x_m(k)`` beside the true tip in x (k: the forged fix's number), as if imaging had sent
    it. ``observe(rig, forged)`` is called in every period from ``from_depth_m`` on, after the fix;
    ``on_rig(rig)`` once, before the insertion starts (a bench instruments it)."""
    rig = LockstepRig(load_scenario("realistic", overrides), "mpc", depth_m, seed=seed, device_config=device_config)
    if on_rig is not None:
        on_rig(rig)
    forged = ticks = 0
    try:
        rig.arm()
        rig.sup.handle_command(CommandKind.INSERT, target_depth_m=depth_m, issuer="forged")
        while rig.sup.state is DeviceState.INSERTING:
            rig.loop.tick()
            ticks += 1
            if rig.hw.plant.st.s <= from_depth_m:
                continue
            fix = ticks % every_ticks == 0
            if fix:
                tip = rig.hw.plant.outputs.tip_m
                rig.estimator.on_imaging(tip[0] + offset_x_m(forged), tip[1], tip[2], rig.hw.plant.st.time_s)
                forged += 1
            if observe is not None:
                observe(rig, fix)
        return ForgedRun(rig.sup.state, rig.sup.code, forged, rig)
    finally:
        rig.close()
