"""The watchdogs and limits the control loop checks every period, and the counts they judge.

Each check that trips calls the supervisor's ``fault``, which latches once (repeats are ignored), so a
cause is logged and published once. The checks run only while the drives may be powered
(``ENABLED_STATES``); the CAN streaks count on in every state, so a bus that failed before arming trips at once.
While the drives are off a node whose heartbeat stops trips nothing (the start interlock refuses an arm
meanwhile), but the station is told at once: an alarm when a node falls silent, a note when it beats
again, each once per change.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

from device.canbus import CanMaster, Measurements, node_names
from device.config import DeviceConfig
from device.supervisor import ENABLED_STATES, Supervisor
from protocol.can_frames import FT_NODE, FT_STATUS_FAULT, FT_STATUS_SATURATED
from protocol.cia402 import DriveState
from protocol.messages import EventKind, ReasonCode

R = ReasonCode
_INCOMPLETE_KEPT = 10_000  # more than any interlock window's periods (10 s at 1 kHz)


@dataclass
class LoopCounters:
    """What the loop counts: totals are published on the state key; streaks are what the watchdogs judge."""

    ticks: int = 0
    overruns: int = 0
    overrun_streak: int = 0
    on_time_streak: int = 0  # periods in a row that ended on time (the start-up's warm-up judges it)
    missed_can_cycles: int = 0
    missed_streak: int = 0
    stale_streak: int = 0
    overspeed_streak: int = 0
    # the periods (tick numbers) whose CAN cycle missed a PDO or carried stale data, the latest last
    incomplete_ticks: deque[int] = field(default_factory=lambda: deque(maxlen=_INCOMPLETE_KEPT))


class Watchdogs:
    """The per-period checks of the CAN cycle, the drives, the F/T sensor, the limits and the loop's timing."""

    def __init__(self, config: DeviceConfig, *, supervisor: Supervisor, master: CanMaster,
                 counters: LoopCounters) -> None:
        self._cfg = config
        self._sup = supervisor
        self._master = master
        self.counters = counters
        self._period_s = config.loop.period_s
        self._emcy_seen = 0
        self._silent: frozenset[int] = frozenset()  # the nodes last found silent (told to the station once)

    def check(self, meas: Measurements) -> None:
        """Count this cycle's misses and stale data, then, while the drives may be powered, trip on any cause."""
        cfg, sup, c = self._cfg, self._sup, self.counters
        safety, lim = cfg.safety, cfg.limits
        if meas.complete:
            c.missed_streak = 0
        else:
            c.missed_can_cycles += 1
            c.missed_streak += 1
        c.stale_streak = c.stale_streak + 1 if meas.stale_counter else 0
        if c.missed_streak or c.stale_streak:
            c.incomplete_ticks.append(c.ticks)
        silent = frozenset(self._master.silent_nodes(safety.node_heartbeat_timeout_s))
        if sup.state in ENABLED_STATES:
            fast = abs(meas.rail.velocity) > safety.overspeed_factor * lim.max_insertion_speed_m_s or \
                abs(meas.rotation.velocity) > safety.overspeed_factor * lim.max_rotation_speed_rad_s
            c.overspeed_streak = c.overspeed_streak + 1 if fast else 0
            self._bus(meas, silent)
            self._nodes(meas)
            self._limits(meas)
            if c.overrun_streak >= safety.max_overrun_streak:
                sup.fault(f"{c.overrun_streak} control periods in a row ended late", R.OVERRUN_STREAK)
            self._silent = silent  # a silent node faults the device here: that is the one report of it
        elif silent != self._silent:
            self._tell_silence(silent)
        self._emcy_seen = len(self._master.emergencies)

    def _tell_silence(self, silent: frozenset[int]) -> None:
        """With the drives off, once the silent set changed: an alarm for each node that fell silent, a note
        for each that beats again."""
        lost, back = sorted(silent - self._silent), sorted(self._silent - silent)
        self._silent = silent
        if lost:
            self._sup.note(EventKind.ALARM, f"heartbeat lost while the drives are off: {node_names(lost)} (silent for "
                           f"{self._cfg.safety.node_heartbeat_timeout_s * 1e3:.0f} ms); an arm is refused until "
                           "the bus is whole again", code=R.NODE_HEARTBEAT_LOST)
        if back:
            self._sup.note(EventKind.INFO, f"heartbeat back: {node_names(back)}")

    def _bus(self, meas: Measurements, silent: frozenset[int]) -> None:
        cfg, sup, c = self._cfg, self._sup, self.counters
        if c.stale_streak >= cfg.loop.max_missed_cycles:
            code = R.FT_FROZEN if FT_NODE in meas.stale_counter else R.CAN_TIMEOUT
            sup.fault(f"frozen data from {node_names(meas.stale_counter)}: sample counter not following SYNC", code)
        if c.missed_streak >= cfg.loop.max_missed_cycles:
            ids = ", ".join(f"0x{i:03x}" for i in meas.missing)
            sup.fault(f"CAN: no PDO {ids} for {c.missed_streak} periods", R.CAN_TIMEOUT)
        if silent:
            sup.fault(f"heartbeat lost: {node_names(sorted(silent))}", R.NODE_HEARTBEAT_LOST)

    def _nodes(self, meas: Measurements) -> None:
        sup = self._sup
        if len(self._master.emergencies) > self._emcy_seen:
            node, code = self._master.emergencies[-1]
            sup.fault(f"EMCY 0x{code:04x} from {node_names((node,))}", R.DRIVE_FAULT)
        for name, drive in (("rail", meas.rail), ("rotation", meas.rotation)):
            if drive.state in (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE):
                sup.fault(f"{name} drive reports FAULT (statusword 0x{drive.statusword:04x})", R.DRIVE_FAULT)
        if meas.ft_status & FT_STATUS_FAULT:
            sup.fault("F/T sensor reports a fault", R.FT_FAULT)
        if meas.ft_status & FT_STATUS_SATURATED:
            sup.fault("F/T sensor saturated", R.FT_SATURATED)

    def _limits(self, meas: Measurements) -> None:
        cfg, sup, c = self._cfg, self._sup, self.counters
        safety, lim = cfg.safety, cfg.limits
        if abs(meas.force_n[2]) > lim.max_axial_force_n:
            sup.fault(f"axial force {meas.force_n[2]:.2f} N beyond {lim.max_axial_force_n} N", R.LIMIT_AXIAL_FORCE)
        bending = math.hypot(meas.force_n[0], meas.force_n[1])
        if bending > safety.max_bending_force_n:
            sup.fault(f"lateral force at the base {bending:.2f} N beyond {safety.max_bending_force_n} N",
                      R.LIMIT_BENDING)
        if meas.rail.position > lim.max_depth_m:
            sup.fault(f"depth {meas.rail.position * 1e3:.2f} mm beyond {lim.max_depth_m * 1e3:.1f} mm", R.LIMIT_DEPTH)
        if c.overspeed_streak * self._period_s > safety.overspeed_s:
            sup.fault(f"overspeed for {c.overspeed_streak} periods: rail {meas.rail.velocity * 1e3:.1f} mm/s, "
                      f"rotation {meas.rotation.velocity:.1f} rad/s", R.LIMIT_SPEED)
