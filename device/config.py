"""The device configuration: typed, validated at start, loaded from TOML.

Every field has a safe default for the simulated robot, so a config file names only what it changes
(see ``device/configs/robot.toml`` for the real robot). An unknown or out-of-range field fails at
start with the field's dotted name.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from device.errors import ConfigError
from protocol import can_frames, settings
from protocol.messages import ReasonCode


class _Section(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class CanConfig(_Section):
    """How the device reaches the drives and the F/T sensor (any python-can interface)."""

    interface: str = Field("socketcand", description="socketcand (sim), socketcan (robot), virtual (tests)")
    channel: str = "pin0"
    host: str | None = Field("127.0.0.1", description="socketcand only")
    port: int | None = Field(29536, ge=1, le=65535, description="socketcand only")
    bitrate: int | None = Field(
        None, ge=10_000, le=1_000_000, description="the bus's bit rate, bit/s: what `ip link` set for socketcan "
        "(required there), passed to interfaces that set it; the device refuses a loop.period_s this bus cannot "
        "carry. None on the emulated bus (socketcand, virtual), which has no bit time")
    node_start_timeout_s: float = Field(5.0, gt=0.0, le=60.0, description="wait for every node's heartbeat")
    pdo_deadline_fraction: float = Field(
        0.6, gt=0.05, lt=1.0, description="wait for TPDOs at most this fraction of a period after SYNC"
    )
    heartbeat_period_s: float = Field(0.1, gt=0.0, le=1.0, description="the device's own heartbeat")
    drive_master_timeout_s: float = Field(
        0.5, ge=0.001, le=65.535, description="written to each drive at start (0x1016, consumer heartbeat time): "
        "the device's heartbeat silent this long, the drive stops by itself (drive_on_master_lost); what stops the "
        "needle when this process dies. At least twice heartbeat_period_s")
    drive_on_master_lost: Literal["fault", "disable_voltage", "quick_stop"] = Field(
        "fault", description="written to each drive at start (0x6007, abort connection option code): fault "
        "(the drive's fault reaction, then latched until a fault reset), disable_voltage, or quick_stop (stop and "
        "hold the position, powered)")
    drive_quick_stop_rail_m_s2: float = Field(
        5.0, gt=0.0, le=100.0, description="written to the rail drive at start (0x6085, quick stop deceleration): "
        "the ramp of every stop the drive makes by itself (its fault reaction, a quick stop, its master lost); at "
        "limits.max_insertion_speed_m_s v the needle then moves v^2 / 2a further (10 um at 10 mm/s and 5 m/s^2)")
    drive_quick_stop_rotation_rad_s2: float = Field(
        1000.0, gt=0.0, le=1e5, description="the same for the rotation drive (0.08 rad at 2 rev/s and 1000 rad/s^2)")
    sdo_timeout_s: float = Field(0.5, gt=0.0, le=10.0, description="each SDO request's answer during start-up")

    @model_validator(mode="after")
    def _drive_watch(self) -> CanConfig:
        if self.interface == "socketcan" and self.bitrate is None:
            raise ValueError("can.bitrate is required with can.interface socketcan: the bus's bit rate (as `ip link` "
                             "set it) decides which loop.period_s the bus can carry")
        if self.drive_master_timeout_s < 2 * self.heartbeat_period_s:
            raise ValueError(f"can.drive_master_timeout_s ({self.drive_master_timeout_s:g} s) must be at least twice "
                             f"can.heartbeat_period_s ({self.heartbeat_period_s:g} s): a drive would stop between "
                             "two of the device's heartbeats")
        return self

    def bus_kwargs(self) -> dict[str, Any]:
        kwargs: dict[str, Any] = {"interface": self.interface, "channel": self.channel}
        if self.interface == "socketcand":
            kwargs.update(host=self.host, port=self.port, tcp_tune=True)
        if self.bitrate is not None:
            kwargs["bitrate"] = self.bitrate
        return kwargs


class LoopConfig(_Section):
    period_s: float = Field(0.002, ge=0.0005, le=0.05, description="control period (SYNC period)")
    max_missed_cycles: int = Field(3, ge=1, le=100, description="consecutive incomplete CAN cycles before FAULT")
    arm_timeout_s: float = Field(1.0, gt=0.0, le=10.0)
    realtime_priority: int | None = Field(
        20, ge=1, le=99, description="SCHED_FIFO priority of the control thread (None: normal scheduling)")
    telemetry_priority: int | None = Field(
        10, ge=1, le=98, description="SCHED_FIFO priority of the telemetry publisher, below realtime_priority")
    helper_priority: int | None = Field(
        5, ge=1, le=98, description="SCHED_FIFO priority of every other thread of the device (Zenoh's, the "
        "main thread): a thread holding the GIL is never preempted by an ordinary process")
    lock_memory: bool = Field(True, description="mlockall: no page of the device's is evicted and re-read from disk "
                              "while the loop runs (protocol.runtime.lock_memory)")
    gil_switch_interval_s: float = Field(
        2e-4, ge=1e-5, le=0.005, description="sys.setswitchinterval: the longest the loop waits for the GIL")
    spin_s: float = Field(0.0, ge=0.0, le=0.002, description="spin this long before each deadline instead of "
                          "sleeping (sleep overshoots about 0.24 ms at p99 here; 1 kHz needs it)")
    warmup_s: float = Field(
        0.25, ge=0.0, le=5.0, description="the device announces itself (its liveliness token: stations may arm it "
        "from then on) once its loop has kept this long of periods in a row on time; 0: at once")
    warmup_timeout_s: float = Field(
        10.0, gt=0.0, le=60.0, description="the longest the start waits for that; then the device announces itself "
        "anyway, with a warning, and its overrun watchdog judges the periods as ever")


class PidConfig(_Section):
    """The PID steering baseline (device/baselines.py): lateral error at rest -> bevel direction; and the
    depth loop every controller shares (depth error -> speed).

    The steering gains are bench.tune's best for "pid" (``python -m bench.tune --controller pid``, the
    realistic scenario, 50/80/100 mm, tuning seeds 0-5, 17 candidates; docs/tuning/pid.json): the same
    procedure, objective and budget as the MPC's weights.
    """

    lookahead_m: float = Field(0.02016, ge=0.0, le=0.1, description="weight of the tip heading (derivative)")
    integral_per_m: float = Field(39.90, ge=0.0, le=1000.0)
    deadband_m: float = Field(2.464e-4, ge=0.0, le=1e-3, description="below it the needle spins to go straight")
    spin_rad_s: float = Field(4.588, ge=0.0, le=100.0, description="spin rate inside the deadband")
    phi_gain_per_s: float = Field(1.511, gt=0.0, le=1000.0)
    depth_gain_per_s: float = Field(5.0, gt=0.0, le=100.0)
    min_speed_m_s: float = Field(5e-4, gt=0.0, le=0.01)
    depth_tolerance_m: float = Field(1e-5, gt=0.0, le=1e-3)


class LimitsConfig(_Section):
    max_depth_m: float = Field(0.12, gt=0.0, le=0.2)
    max_insertion_speed_m_s: float = Field(0.01, gt=0.0, le=0.05, description="robots run 1-10 mm/s")
    max_rotation_speed_rad_s: float = Field(12.566, gt=0.0, le=63.0, description="2 rev/s")
    max_axial_force_n: float = Field(10.0, gt=0.0, le=20.0)
    # Force-aware insertion speed (every controller's depth loop, and the MPC's speed bound): the robot
    # slows down as the F/T sensor's reading approaches its range (the axial channel: or max_axial_force_n,
    # whichever is nearer), instead of saturating it or reaching the limit and faulting.
    ft_range_n: tuple[float, float, float] = Field((12.0, 12.0, 17.0), description="the F/T sensor's rated "
                                                   "force range per axis (Nano17 SI-12-0.12)")
    ft_range_nm: tuple[float, float, float] = Field((0.12, 0.12, 0.12), description="... and moment range")
    slow_from_ft_fraction: float = Field(0.5, gt=0.0, lt=1.0, description="insertion slows once any F/T channel "
                                         "reads more than this fraction of its range ...")
    creep_at_ft_fraction: float = Field(0.85, gt=0.0, lt=1.0, description="... down to creep_speed_m_s here")
    creep_speed_m_s: float = Field(2e-4, gt=0.0, le=0.005, description="the slowest insertion (below the bevel's "
                                   "cutting speed: its lateral force fades too)")
    force_aware_speed: bool = Field(True, description="false only to measure what the slowdown does "
                                    "(bench.force_aware): the axial limit is then met at full speed")

    @model_validator(mode="after")
    def _slowdown(self) -> LimitsConfig:
        if self.slow_from_ft_fraction >= self.creep_at_ft_fraction:
            raise ValueError("limits.slow_from_ft_fraction must be below limits.creep_at_ft_fraction")
        if min(*self.ft_range_n, *self.ft_range_nm) <= 0.0:
            raise ValueError("limits.ft_range_n and limits.ft_range_nm must be positive")
        return self

    @property
    def ft_slowdown_range_n(self) -> tuple[float, float, float]:
        """The force each F/T channel's slowdown is measured against: its range, the axial channel's capped
        by ``max_axial_force_n`` (a fault), so that the insertion slows before that limit, not after it."""
        x, y, z = self.ft_range_n
        return x, y, min(z, self.max_axial_force_n)


class SafetyConfig(_Section):
    """Watchdogs and the safe action per cause (see device/supervisor.py and the README's safety section)."""

    on_monitor_lost: Literal["hold", "abort", "ignore"] = Field(
        "hold", description="when the last monitoring station's liveliness token goes away")
    require_monitor: bool = Field(True, description="refuse arm and insert while no monitor is connected")
    retract_on: tuple[str, ...] = Field(
        (), description="reason codes whose safe action is stop-and-retract instead of stop-and-hold")
    retract_speed_m_s: float = Field(0.001, gt=0.0, le=0.005)
    retract_to_m: float = Field(0.0005, ge=0.0, le=0.01, description="retraction ends at this depth")
    node_heartbeat_timeout_s: float = Field(0.35, gt=0.0, le=5.0, description="a node silent this long: FAULT")
    max_overrun_streak: int = Field(10, ge=1, le=10_000, description="consecutive late periods before FAULT")
    max_lateral_m: float = Field(0.005, gt=0.0, le=0.05, description="tip off the line by more: FAULT")
    max_bending_force_n: float = Field(1.0, gt=0.0, le=20.0, description="lateral force at the needle base")
    overspeed_factor: float = Field(1.5, ge=1.0, le=5.0, description="measured speed over the limit by this ...")
    overspeed_s: float = Field(0.05, ge=0.0, le=1.0, description="... for this long: a runaway (puncture jolts pass)")
    interlock_window_s: float = Field(
        1.0, gt=0.0, le=10.0, description="arm, and an insert that starts the needle moving, are refused unless the "
        "control loop kept its period and its CAN cycle over the last this long (interlock_max_share), the last "
        "cycle complete and every node's heartbeat in")
    interlock_max_share: float = Field(
        0.05, ge=0.0, le=1.0, description="the share of the interlock window's periods that may have ended late, "
        "and the share whose CAN cycle may have been incomplete")
    start_requires_imaging: bool = Field(
        True, description="the interlock also refuses arm, and an insert that starts the needle moving, while no "
        "tracker fix was fused within estimator.max_imaging_gap_s: the tip would be steered on the model, the "
        "encoders and the F/T sensor alone (false: a robot without a tracker)")

    @model_validator(mode="after")
    def _codes(self) -> SafetyConfig:
        unknown = [c for c in self.retract_on if c not in ReasonCode.__members__]
        if unknown:
            raise ValueError(f"safety.retract_on: unknown reason codes {unknown}")
        return self


class NeedleModelConfig(_Section):
    """The nominal (calibrated) needle, tissue and robot the estimator and the MPC assume.

    The device never reads the sim's parameters: these are what a calibration of the robot would give
    (physics.md's nominal values). The plant differs (tissue +-40 %, bevel force +-25 %, layers).
    """

    modes: int = Field(4, ge=1, le=6, description="assumed modes per bending plane (physics.md: 3-4)")
    length_m: float = Field(0.2, gt=0.05, le=0.4)
    bending_stiffness_nm2: float = Field(0.0235, gt=0.0, le=1.0, description="EI, cannula plus stylet")
    tissue_stiffness_n_per_m2: float = Field(1.5e4, gt=0.0, le=1e6, description="k_t, 0.015 N/mm^2: the value "
                                             "that calibrates the deflection (README, the sim's calibration)")
    tissue_relaxation_s: float = Field(20.0, gt=0.0, le=1e6, description="the cut path creeps to the needle")
    bevel_force_n: float = Field(0.15, ge=0.0, le=2.0, description="lateral bevel force while cutting")
    cutting_speed_m_s: float = Field(5e-4, gt=0.0, le=0.01, description="the bevel force builds up over this")
    guide_distance_m: float = Field(0.02, gt=0.0, le=0.1, description="template guide in front of the skin")
    guide_stiffness_n_per_m: float = Field(2.0e4, gt=0.0, le=1e7)
    moving_mass_kg: float = Field(0.252, gt=0.0, le=10.0, description="m1 + m2 + m3 on the rail")
    rotation_inertia_kg_m2: float = Field(2e-6, gt=0.0, le=1.0, description="I2")


class EstimatorConfig(_Section):
    """The Kalman filter on the reduced model (device/estimator.py)."""

    imaging_sigma_m: float = Field(3e-4, gt=0.0, le=0.01, description="the tracker's calibrated 1-sigma per axis: "
                                   "the floor of every fix's noise, whatever a message claims")
    imaging_gate: float = Field(18.4, gt=0.0, le=1e4, description="a fix whose squared Mahalanobis distance from "
                                "the prediction exceeds this is rejected (18.4: chi-square, 2 dof, p = 1e-4)")
    imaging_gate_floor_m: float = Field(3e-4, ge=0.0, le=0.01, description="the gate allows for at least this "
                                        "much noise per axis: the model's own error, which a tracker more accurate "
                                        "than it (0.02 mm) would otherwise have every fix refused for")
    imaging_max_rejects: int = Field(10, ge=1, le=10_000, description="this many gated fixes in a row: the tracker "
                                     "and the model disagree, HOLD (IMAGING_INCONSISTENT)")
    imaging_reacquire_after: int = Field(3, ge=0, le=10_000, description="this many gated fixes in a row that agree "
                                         "with each other (within 3 sigma of their mean): the model broke (a "
                                         "calcification threw the tip), not the tracker; the filter widens its "
                                         "path's covariance until the newest is fused (0: never, HOLD instead)")
    imaging_reacquire_max_m: float = Field(0.003, ge=0.0, le=0.01, description="a tracker that disagrees by more "
                                           "is not re-acquired, however consistent: HOLD")
    imaging_reacquire_ft_nis: float = Field(4.0, ge=0.0, le=1e4, description="the F/T sensor must see the break "
                                            "too: the mean of its normalised innovation (4 dof: 4 on average when "
                                            "it agrees with the model) over the gated row above this, or the "
                                            "tracker (a moved probe, a slipped registration) is not re-acquired: "
                                            "HOLD (0: imaging alone decides)")
    registration_watch_m: float = Field(2.5e-4, ge=0.0, le=0.01, description="the template's hole cannot move: "
                                        "once the tip is past registration_watch_from_depth_m with the tracker fused, "
                                        "an estimate of the hole that moves more than this from where it stood there "
                                        "means the tracker's registration is creeping (each fix inside the gate): "
                                        "HOLD (IMAGING_INCONSISTENT) until the next insertion from the skin "
                                        "(0: off)")
    registration_watch_from_depth_m: float = Field(0.02, ge=0.0, le=0.3, description="where the hole's estimate "
                                                   "has settled and the watch takes its reference (and as far "
                                                   "again past each re-acquisition of the tracker)")
    ft_force_sigma_n: float = Field(0.02, gt=0.0, le=1.0, description="F/T force: noise plus the model's force error")
    ft_torque_sigma_nm: float = Field(0.002, gt=0.0, le=0.1, description="F/T moment: noise plus model error")
    ft_bias_walk_n_per_sqrt_s: float = Field(0.004, ge=0.0, le=1.0, description="bias drift (0.03 N/sqrt(min))")
    ft_bias_prior_n: float = Field(0.02, ge=0.0, le=1.0, description="1-sigma of the bias at the start")
    ft_update_every: int = Field(10, ge=1, le=1000, description="use every k-th F/T sample (they are 1 kHz)")
    guide_offset_prior_m: float = Field(3e-4, gt=0.0, le=0.01, description="template hole offset, 1-sigma")
    bevel_scale_prior: float = Field(0.3, ge=0.0, le=2.0, description="1-sigma of the bevel force factor")
    path_noise_per_m: float = Field(2e-5, ge=0.0, le=1.0, description="path moments' model error per m cut")
    max_imaging_gap_s: float = Field(0.5, gt=0.0, le=10.0, description="no fix for longer: encoders only")
    use_force_torque: bool = Field(True, description="fuse the F/T sensor's lateral forces and moments")

    @model_validator(mode="after")
    def _reacquire(self) -> EstimatorConfig:
        if self.imaging_reacquire_after >= self.imaging_max_rejects:
            raise ValueError(f"estimator.imaging_reacquire_after {self.imaging_reacquire_after} must be below "
                             f"estimator.imaging_max_rejects {self.imaging_max_rejects} (0 turns it off)")
        return self


class MpcConfig(_Section):
    """The nonlinear MPC (device/mpc.py): horizon, rate, weights, bounds, solver."""

    rate_hz: float = Field(20.0, ge=5.0, le=1000.0, description="MPC ticks per second; its prediction step is 1/rate")
    horizon_steps: int = Field(15, ge=2, le=60, description="prediction horizon in steps (15 at 20 Hz: 0.75 s)")
    # Weights of the scaled residuals (device/mpc.py): a tip error of 0.1 mm, a tissue force of 10 mN, a
    # speed of 1 mm/s and a rotation speed of 1 rad/s each count as 1 before weighting. The five searched
    # are bench.tune's best for "mpc" (``python -m bench.tune --controller mpc``, the same procedure,
    # objective and budget as the PID's; docs/tuning/mpc.json); "mpc-no-rotation" uses them too.
    weight_tip: float = Field(1.879, ge=0.0, description="lateral tip error at every step")
    weight_terminal: float = Field(4.176, ge=0.0, description="tip error at rest extrapolated to the target depth")
    weight_lateral_force: float = Field(1.327e-4, ge=0.0, description="generalised tissue force k_t (G q - m)")
    weight_speed: float = Field(0.05, ge=0.0, description="insertion speed below the depth loop's")
    weight_rate_speed: float = Field(0.1, ge=0.0, description="change of insertion speed per step")
    weight_rate_rotation: float = Field(1.121e-3, ge=0.0, description="change of rotation speed per step")
    weight_rotation: float = Field(1.165, ge=0.0, description="rotation speed: the price of turning the bevel")
    step_damping: float = Field(1.0, ge=0.0, le=1e6, description="Levenberg-Marquardt damping of each RTI step")
    # The turn budget (device/mpc.py, turn_price): revolutions of the bevel per insertion, spent on a
    # schedule that keeps a reserve for the end; turning ahead of the schedule raises its price. The
    # budget is the goal (4); reserve, stretch and doubling are the best of six settings tried
    # on the tuning seeds (README, "The study": the turn budget).
    turn_budget: bool = Field(True, description="False: turning has the tuned price alone, with no budget")
    turn_budget_rev: float = Field(4.0, gt=0.0, le=100.0, description="revolutions allowed per insertion: the "
                                   "rotation stops when they are used")
    turn_reserve_rev: float = Field(1.0, ge=0.0, le=100.0, description="of the budget, kept for the last "
                                    "stretch: the rest is scheduled in proportion to the depth")
    turn_reserve_depth_m: float = Field(0.02, gt=0.0, le=0.5, description="the last stretch, over which the "
                                        "reserve is released in proportion to the depth")
    turn_price_doubling_rev: float = Field(0.05, gt=0.0, le=100.0, description="each this many revolutions "
                                           "ahead of the schedule double the weight of turning")
    drive_response_s: float = Field(0.005, gt=0.0, le=0.1, description="the drives reach a new speed in about this")
    max_rail_force_n: float = Field(15.0, gt=0.0, le=200.0, description="F_u bound, with the F_w feedforward")
    max_rotation_torque_nm: float = Field(0.01, gt=0.0, le=10.0, description="M_u bound")
    allow_rotation: bool = Field(True, description="False: the paper's M_u = 0 comparison (Fig. 4b)")
    solve_delay_s: float = Field(0.01, ge=0.0, le=0.05, description="a plan solved from one period's state "
                                 "takes effect this much later (rounded up to whole loop periods), inline or not")
    solver_thread: bool = Field(True, description="the device solves on a worker thread between the loop's "
                                "ticks (needs solve_delay_s of at least one period); lockstep runs solve inline")
    solver_priority: int | None = Field(15, ge=1, le=98, description="SCHED_FIFO priority of the solver thread")
    codegen: bool = Field(True, description="generate C and compile it once (cached); False: CasADi's VM")
    cache_dir: str | None = Field(None, description="compiled solver cache; default ~/.cache/pin-mpc")
    kkt_tolerance: float = Field(1e-5, gt=0.0, le=1.0, description="QP optimality residual above: failed")

    @model_validator(mode="after")
    def _reserve_within_budget(self) -> MpcConfig:
        if self.turn_budget and self.turn_reserve_rev >= self.turn_budget_rev:
            raise ValueError(f"mpc.turn_reserve_rev {self.turn_reserve_rev} must be below mpc.turn_budget_rev "
                             f"{self.turn_budget_rev}")
        return self

    def solve_delay_periods(self, period_s: float) -> int:
        """``solve_delay_s`` in loop periods, rounded up."""
        return math.ceil(self.solve_delay_s / period_s - 1e-9)


class ZenohConfig(_Section):
    imaging_max_age_s: float = Field(0.5, gt=0.0, le=10.0, description="fixes captured longer ago are not used")
    imaging_max_future_s: float = Field(0.05, ge=0.0, le=1.0, description="fixes stamped further ahead of the "
                                        "device's clock are refused (the imager's clock is not in step)")


class SecurityConfig(_Section):
    """What the device checks itself, beneath the router's access control (README, deployment)."""

    require_tls: bool = Field(False, description="refuse to start unless every Zenoh link is mutual TLS "
                              "(true on a robot; false only for the loopback demo)")
    command_max_age_s: float = Field(2.0, gt=0.0, le=60.0, description="arm, insert and reset stamped longer ago "
                                     "are refused (a replayed command); abort is never refused for its age")
    command_max_future_s: float = Field(0.5, ge=0.0, le=60.0, description="... or further ahead of this clock")
    remembered_commands: int = Field(4096, ge=16, le=1_000_000, description="command ids kept to answer a "
                                     "repeat with its first acknowledgement instead of running it twice")


class DeviceConfig(_Section):
    robot_id: str = Field("r1", pattern=r"^[A-Za-z0-9_-]{1,64}$")
    controller: Literal["mpc", "mpc-no-rotation", "pid", "open-loop", "flip", "duty-cycle"] = "mpc"
    can: CanConfig = CanConfig()
    loop: LoopConfig = LoopConfig()
    pid: PidConfig = PidConfig()
    limits: LimitsConfig = LimitsConfig()
    needle: NeedleModelConfig = NeedleModelConfig()
    estimator: EstimatorConfig = EstimatorConfig()
    mpc: MpcConfig = MpcConfig()
    safety: SafetyConfig = SafetyConfig()
    zenoh: ZenohConfig = ZenohConfig()
    security: SecurityConfig = SecurityConfig()

    @model_validator(mode="after")
    def _deadline_fits(self) -> DeviceConfig:
        if self.pid.spin_rad_s > self.limits.max_rotation_speed_rad_s:
            raise ValueError("pid.spin_rad_s exceeds limits.max_rotation_speed_rad_s")
        periods = self.mpc.solve_delay_periods(self.loop.period_s)
        if self.mpc.solver_thread and periods < 1:
            raise ValueError("mpc.solver_thread needs mpc.solve_delay_s of at least one loop period")
        if periods >= round(1.0 / self.mpc.rate_hz / self.loop.period_s):
            raise ValueError(f"mpc.solve_delay_s {self.mpc.solve_delay_s} s must be shorter than one MPC period")
        rt, tp = self.loop.realtime_priority, self.loop.telemetry_priority
        if rt is not None and tp is not None and tp >= rt:
            raise ValueError(f"loop.telemetry_priority {tp} must be below loop.realtime_priority {rt}")
        if self.loop.spin_s >= 0.5 * self.loop.period_s:
            raise ValueError(f"loop.spin_s {self.loop.spin_s} s: at most half of loop.period_s {self.loop.period_s} s")
        self._bus_carries_the_period()
        return self

    def _bus_carries_the_period(self) -> None:
        """A real bus (its bit rate known) must carry a period's frames in the worst case: the SYNC's
        answer within the PDO window, and the whole period within the period (``can_frames.bus_time``).
        Otherwise every cycle would miss PDOs, and the device would fault at ARM or mid-insertion."""
        if self.can.bitrate is None:
            return
        t = can_frames.bus_time(self.can.bitrate)
        period = self.loop.period_s
        window = self.can.pdo_deadline_fraction * period
        where = f"loop.period_s {period * 1e3:g} ms at can.bitrate {self.can.bitrate} bit/s"
        if t.sync_answer_s > window:
            raise ValueError(
                f"{where}: the SYNC's answer takes up to {t.sync_answer_s * 1e3:.3f} ms on the bus (a SYNC and six "
                f"TPDOs, after one frame already on the wire), beyond the PDO window of {window * 1e3:.3f} ms "
                f"(can.pdo_deadline_fraction {self.can.pdo_deadline_fraction:g} of the period): a longer period or a "
                "faster bus")
        if t.period_s > period:
            raise ValueError(
                f"{where}: one period's frames take up to {t.period_s * 1e3:.3f} ms on the bus (the SYNC's answer, "
                "both drives' RPDOs and the heartbeats), beyond the period: a longer period or a faster bus")


def load_config(path: Path | None = None, overrides: dict[str, Any] | None = None) -> DeviceConfig:
    """Load a device config from TOML, apply dotted overrides (``{"can.port": 1234}``), validate.

    Raises:
        ConfigError: If the file is unreadable or any field is unknown or out of range; the message
            names the field.
    """
    try:
        data = settings.read_toml_file(path) if path is not None else {}
        settings.apply_overrides(data, overrides)
        return settings.validate(DeviceConfig, data, what=f"device config{f' {path}' if path else ''}")
    except settings.SettingsError as exc:
        raise ConfigError(str(exc)) from exc
