"""The needle plant the emulated hardware moves: first fidelity.

A kinematic bevel-tip model (Webster et al. 2006): while the needle advances in tissue, its tip
turns with constant curvature towards the bevel direction (cos phi, sin phi); rotating the needle
turns the bevel. Retraction follows the cut path back. The rail and the rotation follow their drive's
velocity command within acceleration limits. Axial resistance F_w = cutting force + shaft friction
growing with depth (Okamura 2004), resistant torque M_w from shaft friction.

This is deliberately simple; issue "needle-tissue simulator" replaces it with the modal needle in
tissue. The device never sees this state: only encoders, the F/T sensor and the imaging key.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class PlantParams(BaseModel):
    """Physical parameters of the first-fidelity plant (SI units)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    bevel_curvature_per_m: float = Field(0.8, ge=0.0, le=10.0, description="physics.md: 0.4-1 /m")
    bevel_force_n: float = Field(0.15, ge=0.0, le=2.0)
    cutting_force_n: float = Field(0.6, ge=0.0, le=5.0)
    friction_n_per_m: float = Field(20.0, ge=0.0, le=200.0, description="0.02 N/mm")
    friction_torque_nm_per_m: float = Field(0.01, ge=0.0, le=1.0, description="1 N mm at 100 mm")
    rail_mass_kg: float = Field(0.25, gt=0.0)
    rotation_inertia_kg_m2: float = Field(2e-6, gt=0.0)
    max_accel_m_s2: float = Field(2.0, gt=0.0)
    max_rot_accel_rad_s2: float = Field(400.0, gt=0.0)
    quick_stop_decel_m_s2: float = Field(5.0, gt=0.0)
    quick_stop_decel_rad_s2: float = Field(1000.0, gt=0.0)
    free_length_m: float = Field(0.02, ge=0.0, description="guide to skin: lever arm of lateral forces")
    initial_bevel_rad: float | None = Field(None, description="None: drawn from the seed")


@dataclass
class PlantState:
    depth_m: float = 0.0
    velocity_m_s: float = 0.0
    phi_rad: float = 0.0
    omega_rad_s: float = 0.0
    tip_x_m: float = 0.0
    tip_y_m: float = 0.0
    slope_x: float = 0.0
    slope_y: float = 0.0
    accel_m_s2: float = 0.0
    alpha_rad_s2: float = 0.0
    time_s: float = 0.0


@dataclass(frozen=True)
class Loads:
    """Forces on the needle and what the drives must deliver (SI)."""

    axial_resistance_n: float
    resist_torque_nm: float
    lateral_force_n: tuple[float, float]
    rail_force_n: float
    rotation_torque_nm: float


def _approach(value: float, target: float, max_step: float) -> float:
    return value + max(-max_step, min(max_step, target - value))


@dataclass
class _Path:
    """Where the tip has been, by depth: retraction follows it back."""

    depth: list[float] = field(default_factory=lambda: [0.0])
    points: list[tuple[float, float, float, float]] = field(default_factory=lambda: [(0.0, 0.0, 0.0, 0.0)])

    def record(self, depth: float, point: tuple[float, float, float, float]) -> None:
        if depth > self.depth[-1] + 1e-5:
            self.depth.append(depth)
            self.points.append(point)

    def at(self, depth: float) -> tuple[float, float, float, float]:
        i = max(0, bisect_right(self.depth, depth) - 1)
        del self.depth[i + 1 :]
        del self.points[i + 1 :]
        return self.points[i]


class NeedlePlant:
    """The first-fidelity needle plant, stepped at a fixed dt by the drives' SYNC."""

    def __init__(self, params: PlantParams, *, seed: int = 0) -> None:
        self.params = params
        rng = np.random.default_rng(seed)
        phi0 = params.initial_bevel_rad
        if phi0 is None:
            phi0 = float(rng.uniform(-math.pi, math.pi))
        self.state = PlantState(phi_rad=phi0)
        self._path = _Path()

    def step(self, dt_s: float, *, velocity_cmd_m_s: float, omega_cmd_rad_s: float, rail_enabled: bool,
             rotation_enabled: bool) -> Loads:
        """Advance by ``dt_s`` with the drives' velocity commands; a disabled drive stops at once
        with its quick-stop deceleration (self-locking lead screw / holding brake)."""
        p, s = self.params, self.state
        v_target = velocity_cmd_m_s if rail_enabled else 0.0
        a_max = p.max_accel_m_s2 if rail_enabled else p.quick_stop_decel_m_s2
        w_target = omega_cmd_rad_s if rotation_enabled else 0.0
        al_max = p.max_rot_accel_rad_s2 if rotation_enabled else p.quick_stop_decel_rad_s2
        v_new = _approach(s.velocity_m_s, v_target, a_max * dt_s)
        w_new = _approach(s.omega_rad_s, w_target, al_max * dt_s)
        s.accel_m_s2 = (v_new - s.velocity_m_s) / dt_s
        s.alpha_rad_s2 = (w_new - s.omega_rad_s) / dt_s
        s.velocity_m_s, s.omega_rad_s = v_new, w_new
        s.phi_rad += w_new * dt_s
        dz = v_new * dt_s
        new_depth = s.depth_m + dz
        if dz > 0.0 and new_depth > 0.0:
            ds = new_depth - max(s.depth_m, 0.0)
            k = p.bevel_curvature_per_m
            s.slope_x += k * math.cos(s.phi_rad) * ds
            s.slope_y += k * math.sin(s.phi_rad) * ds
            s.tip_x_m += s.slope_x * ds
            s.tip_y_m += s.slope_y * ds
            s.depth_m = new_depth
            self._path.record(new_depth, (s.tip_x_m, s.tip_y_m, s.slope_x, s.slope_y))
        elif dz < 0.0:
            s.depth_m = new_depth
            s.tip_x_m, s.tip_y_m, s.slope_x, s.slope_y = self._path.at(max(new_depth, 0.0))
        s.time_s += dt_s
        return self._loads()

    def _loads(self) -> Loads:
        p, s = self.params, self.state
        inside = max(s.depth_m, 0.0)
        if inside > 0.0 and abs(s.velocity_m_s) > 1e-6:
            cutting = p.cutting_force_n if s.velocity_m_s > 0 else 0.0
            f_w = math.copysign(cutting + p.friction_n_per_m * inside, s.velocity_m_s)
        else:
            f_w = 0.0
        m_w = math.copysign(p.friction_torque_nm_per_m * inside, s.omega_rad_s) if abs(s.omega_rad_s) > 1e-6 else 0.0
        fb = p.bevel_force_n if inside > 0.0 else 0.0
        lateral = (-fb * math.cos(s.phi_rad), -fb * math.sin(s.phi_rad))
        return Loads(
            axial_resistance_n=f_w,
            resist_torque_nm=m_w,
            lateral_force_n=lateral,
            rail_force_n=f_w + p.rail_mass_kg * s.accel_m_s2,
            rotation_torque_nm=m_w + p.rotation_inertia_kg_m2 * s.alpha_rad_s2,
        )

    @property
    def lever_arm_m(self) -> float:
        return self.params.free_length_m + max(self.state.depth_m, 0.0)
