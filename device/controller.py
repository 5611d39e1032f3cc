"""Controllers behind one interface: ``step(inputs) -> ControlOutput``.

The nonlinear MPC of the paper lives in device/mpc.py (controllers "mpc" and "mpc-no-rotation").
Here are the baselines of its comparison: the PID steering controller (lateral error plus the tip
heading times a look-ahead, the derivative, chooses the bevel direction, the rotation drive turns
the bevel there, and inside a dead band the needle spins to go straight), open-loop straight
insertion, one 180 degree flip at half depth and duty-cycled spinning. Insertion speed follows the
depth error in the depth loop every controller shares.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

from device.config import DeviceConfig, LimitsConfig, PidConfig

if TYPE_CHECKING:
    from device.estimator import ModelState
    from device.rtgate import SolveWorker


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
    target_x_m: float = 0.0  # the target's lateral position, as imaged (0: on the planned line)
    target_y_m: float = 0.0
    model: ModelState | None = None  # the estimator's reduced-model state (the MPC's initial state)


@dataclass(frozen=True)
class ControlOutput:
    insertion_velocity_m_s: float
    rotation_velocity_rad_s: float
    status: str  # "ok", or "failed: why"
    compute_time_s: float
    iterations: int = 0
    cost: float | None = None
    predicted_tip_path_m: tuple[tuple[float, float, float], ...] = ()
    planned_force_n: float | None = None  # F_u the MPC planned (drives in velocity mode deliver it)
    planned_torque_nm: float | None = None

    def with_time(self, compute_time_s: float) -> ControlOutput:
        return dataclasses.replace(self, compute_time_s=compute_time_s)

    def held(self, compute_time_s: float) -> ControlOutput:
        """The same command again, in a period where the controller did not compute (iterations 0; the
        predicted path is published with the solve that made it, not again every period)."""
        return dataclasses.replace(self, compute_time_s=compute_time_s, iterations=0, predicted_tip_path_m=())


class Controller(Protocol):
    name: str

    def reset(self) -> None: ...

    def step(self, inputs: ControlInputs) -> ControlOutput: ...


def _clamp(value: float, limit: float) -> float:
    return max(-limit, min(limit, value))


def insertion_speed(inputs: ControlInputs, g: PidConfig, lim: LimitsConfig) -> float:
    """The depth loop every controller here shares: proportional with a floor, zero within tolerance."""
    depth_err = inputs.target_depth_m - inputs.depth_m
    if abs(depth_err) <= g.depth_tolerance_m:
        return 0.0
    speed = math.copysign(max(g.min_speed_m_s, g.depth_gain_per_s * abs(depth_err)), depth_err)
    return _clamp(speed, lim.max_insertion_speed_m_s)


def _turn_to(phi_wanted: float, phi: float, g: PidConfig, lim: LimitsConfig, last_sign: float = 0.0) -> float:
    """Rotation speed that turns the bevel to ``phi_wanted`` the short way round.

    Near half a turn away both ways are as short; the way already taken is kept (``last_sign``),
    otherwise the command would flip sign every period and the drive would not turn at all.
    """
    error = math.remainder(phi_wanted - phi, 2.0 * math.pi)
    if last_sign and abs(error) > 0.9 * math.pi and error * last_sign < 0:
        error += math.copysign(2.0 * math.pi, last_sign)
    return _clamp(g.phi_gain_per_s * error, lim.max_rotation_speed_rad_s)


class PidSteering:
    """PID baseline: lateral error -> rotation, depth error -> insertion speed."""

    name = "pid"

    def __init__(self, gains: PidConfig, limits: LimitsConfig) -> None:
        self._g = gains
        self._limits = limits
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
        ix = self._integral[0] + (inputs.tip_x_m - inputs.target_x_m) * dz
        iy = self._integral[1] + (inputs.tip_y_m - inputs.target_y_m) * dz
        self._integral = (ix, iy)
        cx = inputs.tip_x_m - inputs.target_x_m + g.lookahead_m * inputs.slope_x + g.integral_per_m * ix
        cy = inputs.tip_y_m - inputs.target_y_m + g.lookahead_m * inputs.slope_y + g.integral_per_m * iy
        if math.hypot(cx, cy) < g.deadband_m or speed <= 0.0:
            omega = g.spin_rad_s if speed > 0.0 else 0.0
        else:
            # turn the bevel so the tip curves back to the line
            omega = _turn_to(math.atan2(-cy, -cx), inputs.phi_rad, g, lim, self._last_sign)
        omega = _clamp(omega, lim.max_rotation_speed_rad_s)
        self._last_sign = math.copysign(1.0, omega) if omega else 0.0
        return ControlOutput(speed, omega, "ok", time.perf_counter() - t0)


class _Baseline:
    """The fixed strategies of the paper's comparison: the shared depth loop, a rotation rule."""

    name = "baseline"

    def __init__(self, gains: PidConfig, limits: LimitsConfig) -> None:
        self._g, self._limits = gains, limits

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

    def __init__(self, gains: PidConfig, limits: LimitsConfig) -> None:
        super().__init__(gains, limits)
        self._phi0: float | None = None

    def reset(self) -> None:
        self._phi0 = None

    def step(self, inputs: ControlInputs) -> ControlOutput:
        t0 = time.perf_counter()
        if self._phi0 is None:
            self._phi0 = inputs.phi_rad
        wanted = self._phi0 + (math.pi if inputs.depth_m >= inputs.target_depth_m / 2 else 0.0)
        omega = _turn_to(wanted, inputs.phi_rad, self._g, self._limits)
        return ControlOutput(insertion_speed(inputs, self._g, self._limits), omega, "ok", time.perf_counter() - t0)


class DutyCycle(_Baseline):
    """Spin continuously while inserting (duty cycle 1: the bevel's drift averages out, Minhas 2007)."""

    name = "duty-cycle"

    def step(self, inputs: ControlInputs) -> ControlOutput:
        t0 = time.perf_counter()
        speed = insertion_speed(inputs, self._g, self._limits)
        omega = _clamp(self._g.spin_rad_s, self._limits.max_rotation_speed_rad_s) if speed > 0 else 0.0
        return ControlOutput(speed, omega, "ok", time.perf_counter() - t0)


BASELINES: dict[str, type[PidSteering] | type[_Baseline]] = {
    "pid": PidSteering, "open-loop": OpenLoop, "flip": FlipAtHalf, "duty-cycle": DutyCycle,
}


def make_controller(config: DeviceConfig, *, worker: SolveWorker | None = None) -> Controller:
    """The controller the config names; ``worker``: the thread the MPC solves on (None: inline).

    Raises:
        ControllerError: If the MPC's solver cannot be built (e.g. no C compiler for its code).
    """
    if config.controller in ("mpc", "mpc-no-rotation"):
        from device.mpc import NonlinearMpc  # casadi only when the MPC is used

        return NonlinearMpc(config, allow_rotation=config.controller == "mpc" and config.mpc.allow_rotation,
                            worker=worker)
    return BASELINES[config.controller](config.pid, config.limits)
