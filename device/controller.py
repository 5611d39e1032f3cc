"""Controllers behind one interface: ``step(inputs) -> ControlOutput``.

First fidelity has the PID steering baseline of the paper's comparison: lateral error (plus the tip
heading times a look-ahead, the derivative) chooses the bevel direction, the rotation drive turns the
bevel there, and inside a dead band the needle spins to go straight; insertion speed follows the depth
error. The nonlinear MPC of the paper is issue "controller" and plugs in behind the same interface.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Protocol

from device.config import LimitsConfig, PidConfig


@dataclass(frozen=True)
class ControlInputs:
    depth_m: float
    target_depth_m: float
    tip_x_m: float
    tip_y_m: float
    slope_x: float
    slope_y: float
    phi_rad: float
    dt_s: float


@dataclass(frozen=True)
class ControlOutput:
    insertion_velocity_m_s: float
    rotation_velocity_rad_s: float
    status: str  # "ok" or "failed"
    compute_time_s: float
    iterations: int = 0
    cost: float | None = None


class Controller(Protocol):
    name: str

    def reset(self) -> None: ...

    def step(self, inputs: ControlInputs) -> ControlOutput: ...


def _clamp(value: float, limit: float) -> float:
    return max(-limit, min(limit, value))


class PidSteering:
    """PID baseline: lateral error -> rotation, depth error -> insertion speed."""

    name = "pid"

    def __init__(self, gains: PidConfig, limits: LimitsConfig) -> None:
        self._g = gains
        self._limits = limits
        self._integral = (0.0, 0.0)

    def reset(self) -> None:
        self._integral = (0.0, 0.0)

    def step(self, inputs: ControlInputs) -> ControlOutput:
        t0 = time.perf_counter()
        g, lim = self._g, self._limits
        depth_err = inputs.target_depth_m - inputs.depth_m
        speed = 0.0
        if abs(depth_err) > g.depth_tolerance_m:
            speed = math.copysign(max(g.min_speed_m_s, g.depth_gain_per_s * abs(depth_err)), depth_err)
        speed = _clamp(speed, lim.max_insertion_speed_m_s)
        dz = max(0.0, speed * inputs.dt_s)
        ix = self._integral[0] + inputs.tip_x_m * dz
        iy = self._integral[1] + inputs.tip_y_m * dz
        self._integral = (ix, iy)
        cx = inputs.tip_x_m + g.lookahead_m * inputs.slope_x + g.integral_per_m * ix
        cy = inputs.tip_y_m + g.lookahead_m * inputs.slope_y + g.integral_per_m * iy
        if math.hypot(cx, cy) < g.deadband_m or speed <= 0.0:
            omega = g.spin_rad_s if speed > 0.0 else 0.0
        else:
            phi_wanted = math.atan2(-cy, -cx)  # turn the bevel so the tip curves back to the line
            omega = g.phi_gain_per_s * math.remainder(phi_wanted - inputs.phi_rad, 2.0 * math.pi)
        omega = _clamp(omega, lim.max_rotation_speed_rad_s)
        return ControlOutput(speed, omega, "ok", time.perf_counter() - t0)
