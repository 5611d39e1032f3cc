"""The controllers' one interface: ``step(inputs) -> ControlOutput``, and the registry that builds them.

Implementations live apart from the interface: the nonlinear MPC of the paper in device/mpc.py
("mpc", "mpc-no-rotation"; its code generation in device/mpc_codegen.py), the baselines of its
comparison in device/baselines.py ("pid", "open-loop", "flip", "duty-cycle"). The registry names
each factory by module, imported only when that controller is built: the interface imports no
implementation (no import cycle), and casadi is loaded only when an MPC is used.

Every controller shares the depth loop here (:func:`insertion_speed`) and gets the same aim: the
estimator's tip, and its predicted tip at rest (:attr:`ControlInputs.rest_x_m`), the point the bevel
springs back to once the needle stops.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

from device.config import DeviceConfig, LimitsConfig, PidConfig
from device.errors import ControllerError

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
    target_x_m: float = 0.0  # the target's lateral position, from the station's insert (0: on the line)
    target_y_m: float = 0.0
    model: ModelState | None = None  # the estimator's reduced-model state (the MPC's initial state)
    rest_x_m: float | None = None  # the estimated tip at rest (None: tip_x_m): the aim of every controller
    rest_y_m: float | None = None
    ft_utilisation: float = 0.0  # the F/T sensor's most loaded channel, as a fraction of its range or limit

    @property
    def rest_error_m(self) -> tuple[float, float]:
        """The tip at rest against the target: where the tip would stop if the insertion stopped now."""
        rx = self.tip_x_m if self.rest_x_m is None else self.rest_x_m
        ry = self.tip_y_m if self.rest_y_m is None else self.rest_y_m
        return rx - self.target_x_m, ry - self.target_y_m


@dataclass(frozen=True)
class ControlOutput:
    insertion_velocity_m_s: float
    rotation_velocity_rad_s: float
    status: str  # "ok", or "failed: why"
    compute_time_s: float  # the step's own time: for a solve on a worker, less its waits at the gate
    iterations: int = 0
    cost: float | None = None
    predicted_tip_path_m: tuple[tuple[float, float, float], ...] = ()
    planned_force_n: float | None = None  # F_u the MPC planned (drives in velocity mode deliver it)
    planned_torque_nm: float | None = None
    gate_wait_s: float = 0.0  # a worker's solve: its waits at the real-time gate (yielding to the loop)
    compute_cpu_s: float | None = None  # the CPU time the step's thread spent on it (None: not measured)

    def with_time(self, compute_time_s: float, gate_wait_s: float = 0.0,
                  compute_cpu_s: float | None = None) -> ControlOutput:
        return dataclasses.replace(self, compute_time_s=compute_time_s, gate_wait_s=gate_wait_s,
                                   compute_cpu_s=compute_cpu_s)

    def held(self, compute_time_s: float) -> ControlOutput:
        """The same command again, in a period where the controller did not compute (iterations 0; the
        predicted path is published with the solve that made it, not again every period)."""
        return dataclasses.replace(self, compute_time_s=compute_time_s, iterations=0, predicted_tip_path_m=(),
                                   gate_wait_s=0.0, compute_cpu_s=None)


class Controller(Protocol):
    name: str

    def reset(self) -> None: ...

    def step(self, inputs: ControlInputs) -> ControlOutput: ...


def clamp(value: float, limit: float) -> float:
    return max(-limit, min(limit, value))


def force_speed_limit(ft_utilisation: float, lim: LimitsConfig) -> float:
    """The fastest insertion the F/T sensor's load allows: full speed below ``slow_from_ft_fraction`` of its
    range (:func:`ft_utilisation`), then linearly down to ``creep_speed_m_s`` at ``creep_at_ft_fraction``
    and beyond."""
    lo, hi = lim.slow_from_ft_fraction, lim.creep_at_ft_fraction
    share = min(1.0, max(0.0, (hi - ft_utilisation) / (hi - lo)))
    return lim.creep_speed_m_s + share * (lim.max_insertion_speed_m_s - lim.creep_speed_m_s)


def ft_utilisation(force_n: tuple[float, float, float], torque_nm: tuple[float, float, float],
                   lim: LimitsConfig) -> float:
    """The most loaded F/T channel as a fraction of its range (:attr:`LimitsConfig.ft_slowdown_range_n`: the
    axial channel's is the nearer of its range and the 10 N axial force limit; against the sensor's 17 N
    alone the insertion slowed from 8.5 N and was still at three quarters of full speed at the fault)."""
    return max(max(abs(v) / r for v, r in zip(force_n, lim.ft_slowdown_range_n, strict=True)),
               max(abs(v) / r for v, r in zip(torque_nm, lim.ft_range_nm, strict=True)))


def insertion_speed(inputs: ControlInputs, g: PidConfig, lim: LimitsConfig) -> float:
    """The depth loop every controller here shares: proportional with a floor, zero within tolerance, and
    forward no faster than the F/T sensor's load allows (:func:`force_speed_limit`)."""
    depth_err = inputs.target_depth_m - inputs.depth_m
    if abs(depth_err) <= g.depth_tolerance_m:
        return 0.0
    speed = math.copysign(max(g.min_speed_m_s, g.depth_gain_per_s * abs(depth_err)), depth_err)
    if speed > 0.0 and lim.force_aware_speed:
        speed = min(speed, force_speed_limit(inputs.ft_utilisation, lim))
    return clamp(speed, lim.max_insertion_speed_m_s)


#: controller name -> "module:factory"; a factory is called as ``factory(config, worker=worker)``
REGISTRY: dict[str, str] = {
    "mpc": "device.mpc:make_mpc",
    "mpc-no-rotation": "device.mpc:make_mpc_no_rotation",
    "pid": "device.baselines:PidSteering",
    "open-loop": "device.baselines:OpenLoop",
    "flip": "device.baselines:FlipAtHalf",
    "duty-cycle": "device.baselines:DutyCycle",
}


def make_controller(config: DeviceConfig, *, worker: SolveWorker | None = None) -> Controller:
    """The controller the config names; ``worker``: the thread the MPC solves on (None: inline).

    Raises:
        ControllerError: If the name is not registered, or the controller cannot be built (e.g. the MPC
            without a C compiler for its code).
    """
    try:
        module, factory = REGISTRY[config.controller].split(":")
    except KeyError:
        raise ControllerError(f"controller {config.controller!r} is not registered "
                              f"(known: {', '.join(REGISTRY)})") from None
    built: Controller = getattr(importlib.import_module(module), factory)(config, worker=worker)
    return built
