"""Scenario files: everything a study varies, in TOML, with a default for every field.

A scenario names only what it changes::

    [tissue]
    stiffness_n_per_mm2 = 0.015
    layers = [{ depth_mm = 0, stiffness_factor = 2.0 }, { depth_mm = 10, stiffness_factor = 1.0 }]

    [imaging]
    rate_hz = 20
    latency_ms = 50

``load_scenario`` takes a shipped name (``paper``, ``realistic``, ``stress``, ``dense``) or a path. An unknown or
out-of-range field fails at start with its dotted name. Units are in the field names (as a study
writes them); the physics reads the SI properties.
"""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from protocol import settings
from sim.errors import ScenarioError

SHIPPED = ("paper", "realistic", "stress", "dense")


class _Section(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class Needle(_Section):
    """18 G stainless cannula with its stylet (physics.md parameter table)."""

    modes: int = Field(6, ge=1, le=10, description="assumed modes per bending plane")
    length_mm: float = Field(200.0, gt=50.0, le=400.0)
    outer_diameter_mm: float = Field(1.27, gt=0.2, le=3.0)
    inner_diameter_mm: float = Field(0.965, ge=0.0, le=3.0)
    stylet_diameter_mm: float = Field(0.90, ge=0.0, le=3.0, description="0: cannula only")
    youngs_modulus_gpa: float = Field(200.0, gt=1.0, le=400.0)
    density_kg_per_m3: float = Field(8000.0, gt=100.0, le=25000.0)
    damping_ratio: float = Field(0.05, ge=0.0, le=1.0, description="structural, per free mode")

    @model_validator(mode="after")
    def _walls(self) -> Needle:
        if self.inner_diameter_mm >= self.outer_diameter_mm:
            raise ValueError("needle.inner_diameter_mm must be below needle.outer_diameter_mm")
        if self.stylet_diameter_mm > self.inner_diameter_mm:
            raise ValueError("needle.stylet_diameter_mm must fit in needle.inner_diameter_mm")
        return self

    @property
    def length_m(self) -> float:
        return self.length_mm * 1e-3

    @property
    def bending_stiffness_nm2(self) -> float:
        d_o, d_i, d_s = (v * 1e-3 for v in (self.outer_diameter_mm, self.inner_diameter_mm, self.stylet_diameter_mm))
        second_moment = math.pi / 64.0 * (d_o**4 - d_i**4 + d_s**4)
        return self.youngs_modulus_gpa * 1e9 * second_moment

    @property
    def mass_per_length_kg_m(self) -> float:
        d_o, d_i, d_s = (v * 1e-3 for v in (self.outer_diameter_mm, self.inner_diameter_mm, self.stylet_diameter_mm))
        return self.density_kg_per_m3 * math.pi / 4.0 * (d_o**2 - d_i**2 + d_s**2)


class Layer(_Section):
    depth_mm: float = Field(ge=0.0, le=300.0, description="the layer starts here and lasts until the next")
    stiffness_factor: float = Field(gt=0.0, le=100.0)


class Inclusion(_Section):
    """A stiffer segment (a calcification) the tip passes: stiffer support, larger cutting and bevel forces,
    and, while the tip cuts into it, a lateral push away from its centre when it sits off the planned line.
    Its boundary is not a step: the stiffness rises (and falls) over ``edge_mm`` (raised cosine)."""

    depth_mm: float = Field(ge=0.0, le=300.0, description="where its edge begins")
    length_mm: float = Field(gt=0.0, le=100.0)
    offset_mm: float = Field(0.0, ge=-20.0, le=20.0, description="lateral (x) offset of its centre from the line")
    stiffness_factor: float = Field(gt=0.0, le=100.0)
    edge_mm: float = Field(1.0, ge=0.0, le=10.0, description="the boundary's width (0: a step)")

    def weight(self, depth_mm: float) -> float:
        """0 outside, 1 inside, a raised cosine over the edges (each within the inclusion's length)."""
        start, end = self.depth_mm, self.depth_mm + self.length_mm
        if depth_mm < start or depth_mm >= end:
            return 0.0
        edge = min(self.edge_mm, self.length_mm / 2)
        if edge <= 0.0:
            return 1.0
        into = min(depth_mm - start, end - depth_mm)
        return 1.0 if into >= edge else 0.5 - 0.5 * math.cos(math.pi * into / edge)


class Tissue(_Section):
    stiffness_n_per_mm2: float = Field(0.015, gt=0.0, le=1.0, description="k_t, physics.md 0.0026-0.015; the "
                                       "default calibrates the deflection (README, the sim's calibration)")
    damping_n_s_per_mm2: float = Field(1e-5, ge=0.0, le=1.0)
    relaxation_s: float = Field(20.0, gt=0.0, le=1e6, description="the cut path relaxes towards the needle "
                                "(physics.md 5-30 s)")
    layers: tuple[Layer, ...] = (Layer(depth_mm=0.0, stiffness_factor=2.0), Layer(depth_mm=10.0, stiffness_factor=1.0))
    inclusions: tuple[Inclusion, ...] = ()

    @model_validator(mode="after")
    def _ordered(self) -> Tissue:
        depths = [layer.depth_mm for layer in self.layers]
        if depths != sorted(depths):
            raise ValueError("tissue.layers must be sorted by depth_mm")
        return self


class Tip(_Section):
    bevel_force_n: float = Field(0.15, ge=0.0, le=2.0, description="physics.md 0.1-0.3 N")
    bevel_angle_deg: float | None = Field(None, ge=-180.0, le=180.0, description="None: drawn from the seed")
    puncture_force_n: float = Field(1.5, ge=0.0, le=20.0, description="Okamura 2004: 1-3 N")
    prepuncture_stiffness_n_per_mm: float = Field(0.25, gt=0.0, le=100.0)
    cutting_force_n: float = Field(0.6, ge=0.0, le=10.0, description="0.3-1 N")
    cutting_speed_mm_s: float = Field(0.5, gt=0.0, le=10.0, description="the bevel force builds up over this "
                                      "insertion speed (F_b tanh(v / v_c))")


class Friction(_Section):
    """Shaft friction: Coulomb per inserted mm (physics.md 0.01-0.03 N/mm), plus a viscous share that grows
    with the insertion speed (Kim & Lee's Dahl-plus-viscous fit; the friction coefficient rises with the
    speed in ex-vivo tissue). The viscous coefficient is assumed, not from a source: 0 (paper, realistic
    and stress) keeps the axial force speed-independent; ``dense`` gives it one."""

    n_per_mm: float = Field(0.02, ge=0.0, le=1.0, description="shaft friction per inserted mm, 0.01-0.03")
    viscous_n_s_per_mm2: float = Field(0.0, ge=0.0, le=0.1, description="viscous shaft friction per inserted mm "
                                       "per mm/s of insertion speed (assumed)")


class Target(_Section):
    depth_mm: float = Field(60.0, gt=0.0, le=150.0)
    motion_mm: float = Field(0.0, ge=0.0, le=30.0, description="lateral target drift over the insertion (ramp)")


class Noise(_Section):
    ft_sigma_n: float = Field(0.004, ge=0.0, le=1.0, description="F/T force noise per sample (torque: x mm)")
    ft_drift_n: float = Field(0.02, ge=0.0, le=1.0, description="F/T bias random walk, per minute")
    imaging_sigma_mm: float = Field(0.02, ge=0.0, le=5.0)
    imaging_outlier_rate: float = Field(0.0, ge=0.0, le=0.5, description="share of frames the tracker misdetects")
    imaging_outlier_mm: float = Field(2.0, ge=0.0, le=20.0, description="1-sigma lateral error of a misdetection")
    seed: int = Field(0, ge=0)


class Imaging(_Section):
    rate_hz: float = Field(50.0, ge=0.0, le=1000.0, description="0 turns the tip tracker off")
    latency_ms: float = Field(0.0, ge=0.0, le=1000.0, description="the tracker's latency, as its stamps assume it")
    latency_jitter_ms: float = Field(0.0, ge=0.0, le=1000.0, description="each frame is later by U(0, this) than "
                                     "its stamp says (the stamp's error the device cannot see)")
    slip_mm: float = Field(0.0, ge=-10.0, le=10.0, description="the tracker's registration slips (a bumped probe): "
                           "once the tip passes slip_at_depth_mm, every fix lies this far beside it in x")
    slip_at_depth_mm: float = Field(0.0, ge=0.0, le=300.0)
    slip_over_mm: float = Field(0.0, ge=0.0, le=300.0, description="the slip grows in proportion to the depth over "
                                "this much insertion from slip_at_depth_mm (a registration that creeps: each fix "
                                "moves a little); 0: all at once")

    def slip_at_m(self, depth_m: float) -> float:
        """The registration's slip (x, m) once the tip is at ``depth_m``."""
        into_mm = depth_m * 1e3 - self.slip_at_depth_mm
        if into_mm < 0.0:
            return 0.0
        share = min(into_mm / self.slip_over_mm, 1.0) if self.slip_over_mm > 0.0 else 1.0
        return self.slip_mm * 1e-3 * share


class Template(_Section):
    offset_mm: float = Field(0.0, ge=0.0, le=5.0, description="1-sigma lateral offset of the guide hole")
    guide_distance_mm: float = Field(20.0, ge=1.0, le=100.0, description="guide in front of the skin")
    stiffness_n_per_mm: float = Field(20.0, gt=0.0, le=1e4)


class Randomize(_Section):
    """Per-run plant randomisation of physics.md's evaluation protocol, drawn from ``noise.seed``."""

    enabled: bool = False
    stiffness_pct: float = Field(40.0, ge=0.0, le=90.0)
    bevel_force_pct: float = Field(25.0, ge=0.0, le=90.0)
    friction_pct: float = Field(30.0, ge=0.0, le=90.0)


class Integration(_Section):
    dt_ms: float = Field(0.5, gt=0.01, le=5.0)


class Drives(_Section):
    rail_mass_kg: float = Field(0.25, gt=0.0, le=10.0, description="m1 + m2: holder and carriage")
    rotation_inertia_kg_m2: float = Field(2e-6, gt=0.0, le=1.0, description="I2")
    rail_max_force_n: float = Field(20.0, gt=0.0, le=200.0)
    rotation_max_torque_nm: float = Field(0.05, gt=0.0, le=10.0)
    velocity_bandwidth_hz: float = Field(50.0, gt=1.0, le=1000.0, description="the drives' velocity loop")


class Scenario(_Section):
    name: str = "default"
    needle: Needle = Needle()
    tissue: Tissue = Tissue()
    tip: Tip = Tip()
    friction: Friction = Friction()
    target: Target = Target()
    noise: Noise = Noise()
    imaging: Imaging = Imaging()
    template: Template = Template()
    randomize: Randomize = Randomize()
    integration: Integration = Integration()
    drives: Drives = Drives()

    def randomized(self) -> Scenario:
        """This scenario with the plant drawn for its seed (identity when randomize.enabled is false)."""
        if not self.randomize.enabled:
            return self
        rng = np.random.default_rng([self.noise.seed, 0x5EED])
        r = self.randomize

        def factor(pct: float) -> float:
            return float(rng.uniform(1.0 - pct / 100.0, 1.0 + pct / 100.0))

        stiffness, bevel, friction = factor(r.stiffness_pct), factor(r.bevel_force_pct), factor(r.friction_pct)
        return self.model_copy(update={
            "tissue": self.tissue.model_copy(
                update={"stiffness_n_per_mm2": self.tissue.stiffness_n_per_mm2 * stiffness}),
            "tip": self.tip.model_copy(update={"bevel_force_n": self.tip.bevel_force_n * bevel}),
            "friction": self.friction.model_copy(update={"n_per_mm": self.friction.n_per_mm * friction,
                                                         "viscous_n_s_per_mm2": self.friction.viscous_n_s_per_mm2
                                                         * friction}),
        })


def parse_scenario(data: dict[str, Any], *, source: str = "<dict>") -> Scenario:
    """Validate scenario data.

    Raises:
        ScenarioError: Naming every unknown or out-of-range field.
    """
    try:
        return settings.validate(Scenario, data, what=f"scenario {source}")
    except settings.SettingsError as exc:
        raise ScenarioError(str(exc)) from exc


def load_scenario(name_or_path: str | Path | None, overrides: dict[str, Any] | None = None) -> Scenario:
    """Load a shipped scenario by name, or a TOML file by path; ``None`` is the default scenario.

    ``overrides`` are dotted fields applied on top, e.g. ``{"noise.seed": 3}``.

    Raises:
        ScenarioError: If the file cannot be read or a field is invalid.
    """
    data: dict[str, Any] = {}
    source = "default"
    if name_or_path is not None:
        text: str
        if str(name_or_path) in SHIPPED:
            source = str(name_or_path)
            text = resources.files("sim.scenarios").joinpath(f"{name_or_path}.toml").read_text()
        else:
            source = str(name_or_path)
            try:
                text = Path(name_or_path).read_text()
            except OSError as exc:
                raise ScenarioError(f"cannot read scenario {name_or_path} (shipped: {', '.join(SHIPPED)}): {exc}") \
                    from exc
        try:
            data = settings.read_toml(text, source=f"scenario {source}")
        except settings.SettingsError as exc:
            raise ScenarioError(str(exc)) from exc
        data.setdefault("name", Path(str(name_or_path)).stem)
    settings.apply_overrides(data, overrides)
    return parse_scenario(data, source=source)
