"""The control loop: one thread, absolute deadlines, SYNC -> measure -> check -> estimate -> control -> command.

Each period ``tick(now)`` sends SYNC and collects the nodes' PDOs (the CAN master), runs the
watchdogs (``device/watchdogs.py``), the estimator, the controller when INSERTING, commands the
drives (enabled states: the controller's velocities; ABORTED and FAULT: quick stop, every period),
and hands the period's values to the telemetry publisher (``device/telemetry.py``), which
serialises and publishes them on its own thread: nothing on this thread waits on Zenoh. Every phase
is timed and its p99 published on the state key.

Deadlines are absolute (``next += period``) on the injected clock; a period that ends late counts as an
overrun. The wait sleeps until ``loop.spin_s`` before the deadline and spins the rest (this machine's
``sleep`` overshoots by about 0.24 ms at p99 under SCHED_FIFO: at 1 kHz the grid needs the spin).
"""

from __future__ import annotations

import bisect
import logging
import math
import sys
import threading
import time
from collections.abc import Callable
from typing import Protocol

from device.canbus import CanMaster, DriveOutput, DriveReading, Measurements, node_names
from device.config import DeviceConfig
from device.controller import ControlInputs, Controller, ControlOutput, ft_utilisation
from device.errors import BusError
from device.estimator import NeedleEstimator, TipEstimate
from device.rtgate import RealtimeGate
from device.supervisor import ENABLED_STATES, LATCHED_STATES, STOPPED_STATES, Supervisor, View
from device.telemetry import PhaseLog, Snapshot
from device.watchdogs import LoopCounters, Watchdogs
from protocol.cia402 import Controlword, DriveState, Mode
from protocol.messages import DeviceState, EventKind, ReasonCode
from protocol.runtime import CollectorPacing, set_realtime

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

#: Drive states an orderly shutdown leaves a drive in: its voltage off (a faulted drive stays so until
#: a master resets it).
_PARKED_DRIVE_STATES = frozenset({DriveState.SWITCH_ON_DISABLED, DriveState.NOT_READY_TO_SWITCH_ON, DriveState.FAULT})


class Telemetry(Protocol):
    """Where a period's values go (``device.telemetry.ThreadedTelemetry`` or ``InlineTelemetry``)."""

    error: BaseException | None

    def offer(self, snap: Snapshot) -> None: ...

    def flush_events(self) -> None: ...


class ControlLoop:
    def __init__(self, config: DeviceConfig, *, master: CanMaster, supervisor: Supervisor,
                 controller: Controller, estimator: NeedleEstimator, telemetry: Telemetry, phases: PhaseLog,
                 gate: RealtimeGate | None = None, collector: CollectorPacing | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        """``clock``: monotonic seconds, used for every time the loop takes (a lockstep study passes the
        plant's time, a test a fake clock); ``phases``: where each period's phase times go; ``gate``:
        closed for the length of each tick, so the helper threads (telemetry, the MPC's solver) run
        their Python between ticks (``device.rtgate``); ``collector``: frozen when the loop starts, and
        run by the telemetry publisher between ticks (``protocol.runtime.CollectorPacing``)."""
        self._gate = gate or RealtimeGate()
        self._collector = collector
        self._clock = clock
        self._cfg = config
        self._period_s = config.loop.period_s
        # the start interlock's imaging gap (estimator.max_imaging_gap_s) in periods, as the estimator counts
        self._imaging_gap_periods = round(config.estimator.max_imaging_gap_s / self._period_s)
        self._master = master
        self._sup = supervisor
        self._controller = controller
        self._estimator = estimator
        self._telemetry = telemetry
        self.phases = phases
        self.counters = LoopCounters()
        self.last_tip: TipEstimate | None = None  # this period's estimate (the lockstep harness scores it)
        self.watchdogs = Watchdogs(config, supervisor=supervisor, master=master, counters=self.counters)
        self._arming_since: float | None = None
        self._fault_reset_ticks = 0
        self._last_state = supervisor.state
        self._last_start: float | None = None
        self._late = False
        self._reacquisitions = estimator.reacquisitions  # alarmed up to here
        self.ended = threading.Event()  # run() returned (a stop, or a bus failure)
        self.parked = threading.Event()  # shutting down in IDLE, both drives report their voltage off

    # --- run ----------------------------------------------------------------------------------

    def run(self, stop: threading.Event) -> None:
        """Run periods until ``stop`` is set; a bus failure latches FAULT and ends the loop."""
        cfg = self._cfg.loop
        set_realtime(cfg.realtime_priority, "control loop")
        # A thread waiting for the GIL gets it after at most this long (Python's default is 5 ms, more
        # than two periods): the telemetry thread and Zenoh's callbacks then cannot hold the loop back.
        sys.setswitchinterval(cfg.gil_switch_interval_s)
        if self._collector is not None:
            self._collector.freeze()  # start-up's heap out of sight; the publisher collects between ticks
        period, clock = self._period_s, self._clock
        next_t = clock()
        try:
            while not stop.is_set():
                self._gate.close()
                try:
                    self.tick(clock())
                except BusError as exc:
                    self._gate.open()
                    self._sup.fault(f"CAN bus failed: {exc}", R.CAN_BUS_ERROR)
                    self._telemetry.flush_events()
                    logger.error("control loop stopped: %s", exc)
                    return
                self._gate.open()
                next_t = self._wait_next(next_t, period)
        finally:
            self.ended.set()
            logger.info("loop timing: %s", self.timing_summary())

    def wait_warm(self, stop: threading.Event, clock: Callable[[], float] = time.monotonic) -> bool:
        """Wait until the running loop has kept ``loop.warmup_s`` of periods in a row on time and its
        :meth:`timing_readiness` has no objection (True), or ``loop.warmup_timeout_s`` went by, or ``stop`` was
        set, or the loop ended (False). A loop's first periods run late: at 1 kHz 144 of its first 255
        did (its memory touched for the first time, the compiled kernels loaded, the process's other
        threads starting), and a station that armed the device at once saw it FAULT on its overrun
        watchdog 5 ms into ARMED (the interlock refuses such an arm now; this keeps a station from
        seeing the device before its timing would let an arm through; the tracker may still be starting,
        and the state key's ``not_ready`` then says so)."""
        cfg = self._cfg.loop
        needed = math.ceil(cfg.warmup_s / cfg.period_s - 1e-9)
        deadline = clock() + cfg.warmup_timeout_s
        while self.counters.on_time_streak < needed or self.timing_readiness() is not None:
            if stop.is_set() or self.ended.is_set() or clock() >= deadline:
                return False
            stop.wait(0.005)
        return True

    def readiness(self) -> str | None:
        """Why the device cannot be trusted to start the needle moving now, or None: it can.

        The supervisor's interlock (:meth:`Supervisor.set_interlock`) asks this before an arm and before an
        insert that starts a motion: the loop's timing and its bus (:meth:`timing_readiness`), then, with
        ``safety.start_requires_imaging``, the tracker (:meth:`imaging_readiness`). Safe from any thread,
        never waits for the loop.
        """
        return self.timing_readiness() or self.imaging_readiness()

    def imaging_readiness(self) -> str | None:
        """Why the tip would be steered blind, or None (or ``safety.start_requires_imaging`` is off): the
        last period's estimate fused no tracker fix within ``estimator.max_imaging_gap_s``. The tracker is
        silent, or every fix it sent disagreed with the model and was gated (a moved registration holds the
        device too; it is not a start either), or was refused on its time stamp (an imager's clock out of
        step looks like a silent tracker otherwise), or the filter was reset for a new needle (at the skin, back
        in IDLE) a moment ago and the tracker's next fix is not in yet. Reads the last estimate and the
        estimator's counters: safe from any thread."""
        if not self._cfg.safety.start_requires_imaging:
            return None
        tip, gap_s = self.last_tip, self._cfg.estimator.max_imaging_gap_s
        if tip is None or not tip.valid:
            return "the needle-state estimate is not valid yet"
        if tip.source == "imaging":
            return None
        est = self._estimator
        gated = est.gated_in_row
        if gated:
            return (f"no tracker fix fused in the last {gap_s:g} s: {gated} in a row disagreed with the model "
                    "and were gated")
        refused = est.refused_within(self._imaging_gap_periods)
        if refused is not None:
            return (f"no tracker fix fused in the last {gap_s:g} s: its fixes are refused on their time stamps, "
                    f"the last {refused} (is the imager's clock in step with the robot's?)")
        if not est.fused_since_reset and est.periods_since_reset <= self._imaging_gap_periods:
            return "waiting for the tracker's first fix since the needle-state filter's reset (a new needle)"
        return f"no tracker fix fused in the last {gap_s:g} s: the tracker is silent"

    def timing_readiness(self) -> str | None:
        """Why the loop cannot be trusted to keep its deadlines if the needle started moving now (every
        cause, joined by "; ": a silent node and the late periods of a host that stalls are two), or None.

        Over the last ``safety.interlock_window_s`` at most
        ``safety.interlock_max_share`` of the periods may have ended late, and as many may have had an
        incomplete CAN cycle; the last cycle must be complete and fresh, and every node's heartbeat in.
        Otherwise the watchdogs would stop the drives moments after they were enabled (a loop 10
        periods late in a row, a bus 3 cycles short), and the operator would have to reset a FAULT
        that an honest "not ready" avoids. A late period or a missed PDO now and then (a few in ten
        minutes at 100 Hz, ``bench.soak``) does not refuse a start. The warm-up (:meth:`wait_warm`) waits
        for this, not for the tracker: a station sees the device while its imaging is still starting.
        Reads the loop's counters and the master's heartbeat times only: safe from any thread, never
        waits for the loop.
        """
        safety = self._cfg.safety
        if self.ended.is_set():
            return "the control loop has stopped"
        window = max(1, round(safety.interlock_window_s / self._period_s))
        c = self.counters
        if c.ticks < window:
            return f"the control loop has run {c.ticks} periods, {window} are needed to judge its timing"
        share = safety.interlock_max_share
        causes: list[str] = []
        late, judged = self.phases.late_in_last(window)  # judged: at most the phase log's 1000 periods
        if late > share * judged:
            causes.append(f"{late} of the last {judged} control periods ended late (at most {share:.0%} may)")
        if c.missed_streak or c.stale_streak:
            causes.append(f"the last CAN cycle was incomplete ({c.missed_can_cycles} since the start)")
        else:
            ticks = tuple(c.incomplete_ticks)  # copied in one C call: the loop appends meanwhile (ascending)
            incomplete = len(ticks) - bisect.bisect_right(ticks, c.ticks - window)
            if incomplete > share * window:
                causes.append(f"{incomplete} of the last {window} CAN cycles were incomplete "
                              f"(at most {share:.0%} may)")
        silent = self._master.silent_nodes(safety.node_heartbeat_timeout_s)
        if silent:
            causes.append("no heartbeat from " + node_names(silent))
        return "; ".join(causes) or None

    def timing_summary(self) -> str:
        t = self.phases.summary()
        return (f"{t.window_periods} periods: p99 SYNC->PDOs {t.sync_to_pdos_s * 1e3:.3f} ms, work "
                f"{t.work_s * 1e3:.3f} ms (checks {t.checks_s * 1e3:.3f}, estimate {t.estimate_s * 1e3:.3f}, "
                f"control {t.control_s * 1e3:.3f}, command {t.command_s * 1e3:.3f}, publish "
                f"{t.publish_s * 1e3:.3f}), tick {t.tick_s * 1e3:.3f} ms, |interval - period| "
                f"{t.period_error_s * 1e3:.3f} ms; late in window {t.late_periods}; overruns in all "
                f"{self.counters.overruns} of {self.counters.ticks}")

    def _wait_next(self, next_t: float, period: float) -> float:
        """Wait for the next absolute deadline; count a period that ended late as an overrun."""
        clock, spin = self._clock, self._cfg.loop.spin_s
        next_t += period
        slack = next_t - clock()
        c = self.counters
        if slack < 0:
            c.overruns += 1
            c.overrun_streak += 1
            c.on_time_streak = 0
            self._late = True
            if slack < -period:  # more than a whole period late: re-phase instead of bursting
                next_t = clock()
            return next_t
        c.overrun_streak = 0
        c.on_time_streak += 1
        self._late = False
        if slack > spin:
            time.sleep(slack - spin)
        while clock() < next_t:  # the last spin_s: sleep(0) lets other threads have the GIL meanwhile
            time.sleep(0)
        return next_t

    def tick(self, now: float | None = None) -> None:
        """One period at ``now`` (the injected clock's reading if not given)."""
        clock = self._clock
        t0 = clock() if now is None else now
        interval_error = abs(t0 - self._last_start - self._period_s) if self._last_start is not None else 0.0
        self._last_start = t0
        meas = self._master.cycle()
        t1 = clock()
        self.counters.ticks += 1
        self.watchdogs.check(meas)
        self._sequence(meas, t1)
        if self._telemetry.error is not None:
            self._sup.fault(f"telemetry publisher failed: {self._telemetry.error}", R.TELEMETRY_FAILED)
        t2 = clock()
        tip = self._estimator.update(meas, t1)
        self.last_tip = tip
        if not tip.valid and self._sup.state in ENABLED_STATES:
            self._sup.fault("the needle-state estimate diverged", R.ESTIMATOR_DIVERGED)
        if self._estimator.reacquisitions != self._reacquisitions:
            self._reacquisitions = self._estimator.reacquisitions
            self._sup.note(EventKind.ALARM, f"the tracker was re-acquired at depth {meas.rail.position * 1e3:.1f} mm: "
                           f"the tip is where the model did not predict it ({self._reacquisitions} since the start)",
                           code=R.IMAGING_REACQUIRED)
        if self._estimator.gated_in_row >= self._cfg.estimator.imaging_max_rejects:
            suspect = "; they agree with each other, the F/T sensor with the model: the tracker or its registration " \
                "moved" if self._estimator.tracker_suspect else ""
            self._sup.hold(f"{self._estimator.gated_in_row} tracker fixes in a row disagree with the model{suspect}",
                           R.IMAGING_INCONSISTENT)
        if self._estimator.registration_moved_m:
            self._sup.hold(f"the template hole's estimate moved {self._estimator.registration_moved_m * 1e3:.2f} mm "
                           "while the tracker was fused: its registration is creeping (or the template moved); "
                           "re-register before a new insertion", R.IMAGING_INCONSISTENT)
        t3 = clock()
        out = self._control(self._sup.view(), meas, tip)
        t4 = clock()
        # the state this period commands the drives in is the state its status reports: a transition
        # another thread makes from here on (a command, the monitor's token) is the next period's
        view = self._sup.view()
        state = view.state
        self._command(state, meas, out)
        if state in LATCHED_STATES:
            self._sup.stop_sent()
        t5 = clock()
        c = self.counters
        est = self._estimator
        self._telemetry.offer(Snapshot(
            meas=meas, tip=tip, out=out, state=state, reason=view.reason, reason_code=view.code,
            target_depth_m=view.target_depth_m, overruns=c.overruns, missed_can_cycles=c.missed_can_cycles,
            imaging_gated=est.fixes_gated, imaging_reacquired=est.reacquisitions,
            target_lateral_m=view.target_lateral_m, imaging_reacquire_refused=est.reacquisitions_refused,
            imaging_registration_shift_m=est.registration_shift_m))
        t6 = clock()
        self.phases.add((t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4, t6 - t5, t6 - t1, t6 - t0, interval_error,
                         1.0 if self._late else 0.0))

    # --- decisions ----------------------------------------------------------------------------

    def _control(self, view: View, meas: Measurements, tip: TipEstimate) -> ControlOutput:
        """The controller's command while INSERTING; TARGET_REACHED once the measured depth is there."""
        target = view.target_depth_m
        if view.state is not DeviceState.INSERTING or target is None:
            return _IDLE_OUTPUT
        depth = meas.rail.position
        if depth >= target - self._cfg.pid.depth_tolerance_m:  # the shared depth loop stops there too
            self._sup.advance(DeviceState.TARGET_REACHED, f"depth {depth * 1e3:.3f} mm (encoder)", R.TARGET_REACHED)
            return _IDLE_OUTPUT
        if tip.lateral_error_m > self._cfg.safety.max_lateral_m:
            self._sup.fault(f"tip {tip.lateral_error_m * 1e3:.2f} mm off the line", R.LIMIT_LATERAL)
            return _IDLE_OUTPUT
        lateral = view.target_lateral_m
        out = self._controller.step(ControlInputs(
            depth_m=depth, target_depth_m=target, tip_x_m=tip.x_m, tip_y_m=tip.y_m,
            slope_x=tip.slope_x, slope_y=tip.slope_y, phi_rad=meas.rotation.position, dt_s=self._period_s,
            target_x_m=lateral[0], target_y_m=lateral[1], model=tip.model, rest_x_m=tip.rest_x_m,
            rest_y_m=tip.rest_y_m, ft_utilisation=ft_utilisation(meas.force_n, meas.torque_nm, self._cfg.limits),
        ))
        if out.status != "ok":
            self._sup.fault(f"controller {self._controller.name} failed: {out.status}", R.CONTROLLER_FAILED)
            return _IDLE_OUTPUT
        return out

    def _sequence(self, meas: Measurements, now: float) -> None:
        """The transitions the drives' feedback decides: ARMING -> ARMED, RETRACTING -> retracted."""
        sup, cfg = self._sup, self._cfg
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
        if state is DeviceState.RETRACTING and meas.rail.position <= cfg.safety.retract_to_m:
            sup.retracted(f"retracted to {meas.rail.position * 1e3:.2f} mm")

    # --- outputs ------------------------------------------------------------------------------

    def _controlword(self, state: DeviceState, drive: DriveReading) -> int:
        if state in STOPPED_STATES:
            return Controlword.QUICK_STOP
        if state is DeviceState.ARMING:
            return _ENABLE_STEP.get(drive.state, Controlword.SHUTDOWN)
        if state in ENABLED_STATES:
            return Controlword.ENABLE_OPERATION
        # IDLE: power off. Shutting down, the voltage too: the drives are left in SWITCH ON DISABLED,
        # where only a master's enable sequence moves them, and where their heartbeat consumer has
        # nothing to stop when this master falls silent (they fault on it from READY TO SWITCH ON).
        if self._sup.closing:
            return Controlword.DISABLE_VOLTAGE
        # After a reset, pulse fault reset for a few periods to clear drive faults.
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
        if state is DeviceState.IDLE and not self._sup.closing:
            self._master.restart_fallen()  # a drive that lost this master went PRE-OPERATIONAL (0x1029)
        if state is DeviceState.IDLE and self._sup.closing and meas.rail.state in _PARKED_DRIVE_STATES \
                and meas.rotation.state in _PARKED_DRIVE_STATES:
            self.parked.set()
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
