"""The emulated drives' servo behaviour behind the CiA 402 state machine (``sim.nodes``).

In cyclic synchronous velocity mode (CSV) a PI velocity loop (the drive's own, bandwidth from the
scenario) turns the target velocity into force/torque; in cyclic synchronous torque mode (CST) the
target torque is applied as is (per mille of the rated value). Either is limited to the rated
maximum. A drive that is not OPERATION ENABLED, or is in QUICK STOP, brakes to standstill with its
quick-stop deceleration and holds. These run at the plant's step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from protocol.cia402 import Mode
from sim.nodes import Cia402Drive


@dataclass
class ServoLoop:
    inertia: float  # kg or kg m^2
    max_effort: float  # N or N m
    rated_effort: float  # what 1000 per mille means
    bandwidth_hz: float
    quick_stop_decel: float  # m/s^2 or rad/s^2
    integral: float = 0.0
    ramp_velocity: float = 0.0
    effort: float = 0.0
    branch: str = "hold"

    def effort_for(self, drive: Cia402Drive, target_velocity: float, velocity: float, dt: float) -> float:
        """Force/torque the drive applies this step."""
        wc = 2.0 * math.pi * self.bandwidth_hz
        kp, ki = self.inertia * wc, self.inertia * wc * wc / 4.0
        if drive.enabled and drive.inputs.mode == Mode.CYCLIC_SYNC_TORQUE:
            branch = "torque"
        elif drive.enabled and drive.inputs.mode == Mode.CYCLIC_SYNC_VELOCITY:
            branch = "velocity"
        else:
            branch = "hold"
        if branch != self.branch:  # bumpless: a new loop starts from no stored effort
            self.integral = 0.0
            self.ramp_velocity = velocity
            self.branch = branch
        if branch == "torque":
            effort = drive.inputs.target_torque_permille * self.rated_effort / 1000.0
        else:
            if branch == "velocity":
                reference = target_velocity
            else:  # stop with the quick-stop ramp, then hold (the integral holds the position)
                step = self.quick_stop_decel * dt
                self.ramp_velocity = max(0.0, self.ramp_velocity - step) if self.ramp_velocity > 0 else \
                    min(0.0, self.ramp_velocity + step)
                reference = self.ramp_velocity
            error = reference - velocity
            self.integral += error * dt
            effort = kp * error + ki * self.integral
            # anti-windup: hold the integral where the output saturates
            if abs(effort) > self.max_effort and ki > 0:
                self.integral -= error * dt
        self.effort = max(-self.max_effort, min(self.max_effort, effort))
        return self.effort
