"""The baselines of the MPC's comparison, behind the interface of device/controller.py.

- "pid": the PID steering controller. The lateral error of the estimator's tip at rest (the aim every
  controller gets), plus the tip heading times a look-ahead (the derivative) and an integral, chooses
  the bevel direction; the rotation drive turns the bevel there; inside a dead band the needle spins
  to go straight.
- "open-loop": straight insertion, the bevel left where it is.
- "flip": one 180 degree flip of the bevel at half depth.
- "duty-cycle": spinning all the way.

Insertion speed follows the depth error in the depth loop every controller shares.
"""

from __future__ import annotations

import math
import time

from device.config import DeviceConfig, LimitsConfig
from device.controller import ControlInputs, ControlOutput, clamp, insertion_speed
from device.rtgate import SolveWorker

#: The flip baseline's bevel gain, its own: a fixed strategy does not change when the PID is tuned (this
#: is the PID's gain of the first tuning, with which the flip's earlier figures were measured).
FLIP_GAIN_PER_S = 5.636


def _turn_to(phi_wanted: float, phi: float, gain_per_s: float, lim: LimitsConfig, last_sign: float = 0.0) -> float:
    """Rotation speed that turns the bevel to ``phi_wanted`` the short way round.

    Near half a turn away both ways are as short; the way already taken is kept (``last_sign``),
    otherwise the command would flip sign every period and the drive would not turn at all.
    """
    error = math.remainder(phi_wanted - phi, 2.0 * math.pi)
    if last_sign and abs(error) > 0.9 * math.pi and error * last_sign < 0:
        error += math.copysign(2.0 * math.pi, last_sign)
    return clamp(gain_per_s * error, lim.max_rotation_speed_rad_s)



class PidSteering:
    """PID baseline: lateral error -> rotation, depth error -> insertion speed."""

    name = "pid"

    def __init__(self, config: DeviceConfig, *, worker: SolveWorker | None = None) -> None:
        self._g = config.pid
        self._limits = config.limits
        self._integral = (0.0, 0.0)
        self._last_sign = 0.0

    def reset(self) -> None:
        self._integral = (0.0, 0.0)
        self._last_sign = 0.0

    def step(self, inputs: ControlInputs) -> ControlOutput:
        t0 = time.perf_counter()
        g, lim = self._g, self._limits
        speed = insertion_speed(inputs, g, lim)
        dz = max(0.0, speed * inputs.dt_s)
        # the aim every controller gets: the tip at rest (the bevel's elastic share springs back at the end)
        ex, ey = inputs.rest_error_m
        ix = self._integral[0] + ex * dz
        iy = self._integral[1] + ey * dz
        self._integral = (ix, iy)
        cx = ex + g.lookahead_m * inputs.slope_x + g.integral_per_m * ix
        cy = ey + g.lookahead_m * inputs.slope_y + g.integral_per_m * iy
        if math.hypot(cx, cy) < g.deadband_m or speed <= 0.0:
            omega = g.spin_rad_s if speed > 0.0 else 0.0
        else:
            # turn the bevel so the tip curves back to the line
            omega = _turn_to(math.atan2(-cy, -cx), inputs.phi_rad, g.phi_gain_per_s, lim, self._last_sign)
        omega = clamp(omega, lim.max_rotation_speed_rad_s)
        self._last_sign = math.copysign(1.0, omega) if omega else 0.0
        return ControlOutput(speed, omega, "ok", time.perf_counter() - t0)


class _Baseline:
    """The fixed strategies of the paper's comparison: the shared depth loop, a rotation rule."""

    name = "baseline"

    def __init__(self, config: DeviceConfig, *, worker: SolveWorker | None = None) -> None:
        self._g, self._limits = config.pid, config.limits

    def reset(self) -> None:
        pass


class OpenLoop(_Baseline):
    """Straight insertion: the depth loop only, the bevel left where it is (the paper's worst case)."""

    name = "open-loop"

    def step(self, inputs: ControlInputs) -> ControlOutput:
        t0 = time.perf_counter()
        return ControlOutput(insertion_speed(inputs, self._g, self._limits), 0.0, "ok", time.perf_counter() - t0)


class FlipAtHalf(_Baseline):
    """One 180 degree flip of the bevel at half the target depth (physics.md's calibration case)."""

    name = "flip"

    def __init__(self, config: DeviceConfig, *, worker: SolveWorker | None = None) -> None:
        super().__init__(config)
        self._phi0: float | None = None

    def reset(self) -> None:
        self._phi0 = None

    def step(self, inputs: ControlInputs) -> ControlOutput:
        t0 = time.perf_counter()
        if self._phi0 is None:
            self._phi0 = inputs.phi_rad
        wanted = self._phi0 + (math.pi if inputs.depth_m >= inputs.target_depth_m / 2 else 0.0)
        speed = insertion_speed(inputs, self._g, self._limits)
        # at rest: still
        omega = _turn_to(wanted, inputs.phi_rad, FLIP_GAIN_PER_S, self._limits) if speed > 0.0 else 0.0
        return ControlOutput(speed, omega, "ok", time.perf_counter() - t0)


class DutyCycle(_Baseline):
    """Spin continuously while inserting, at the rotation drive's limit (2 rev/s by default: duty cycle 1, the
    bevel's drift averages out, Minhas 2007)."""

    name = "duty-cycle"

    def step(self, inputs: ControlInputs) -> ControlOutput:
        t0 = time.perf_counter()
        speed = insertion_speed(inputs, self._g, self._limits)
        omega = self._limits.max_rotation_speed_rad_s if speed > 0 else 0.0  # not the PID's tuned spin
        return ControlOutput(speed, omega, "ok", time.perf_counter() - t0)
