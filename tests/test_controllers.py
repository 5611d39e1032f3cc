"""One contract for every registered controller: what the loop may rely on, whatever the controller."""

from __future__ import annotations

import dataclasses
import math
import typing

import pytest

from device.config import DeviceConfig
from device.controller import REGISTRY, ControlInputs, ControlOutput, make_controller
from device.errors import ControllerError
from device.estimator import ModelState
from device.needle_model import NeedleModel

CONFIG = DeviceConfig()
MODEL = NeedleModel(CONFIG.needle)
PERIOD_S = CONFIG.loop.period_s
#: enough periods for the first MPC plan to be solved and to take effect (mpc.solve_delay_s)
WARM_PERIODS = 2 * round(1.0 / CONFIG.mpc.rate_hz / PERIOD_S)


def _state(s_m: float, offset_m: float, phi_rad: float) -> ModelState:
    st = MODEL.statics(s_m, 0.5)
    return ModelState(s_m=s_m, phi_rad=phi_rad, m_x=offset_m * st.phi_bar, m_y=0.0 * st.phi_bar,
                      guide_offset_m=(offset_m, 0.0), bevel_force_n=0.15, axial_force_n=0.5)


def _inputs(depth_m: float, target_m: float, offset_m: float = 3e-4, phi_rad: float = 0.3) -> ControlInputs:
    return ControlInputs(depth_m=depth_m, target_depth_m=target_m, tip_x_m=offset_m, tip_y_m=0.0, slope_x=0.0,
                         slope_y=0.0, phi_rad=phi_rad, dt_s=PERIOD_S, model=_state(depth_m, offset_m, phi_rad),
                         rest_x_m=offset_m * 0.9, rest_y_m=0.0)


def _drive(name: str, inputs: ControlInputs, periods: int = WARM_PERIODS) -> list[ControlOutput]:
    ctl = make_controller(CONFIG.model_copy(update={"controller": name}))
    assert ctl.name == name
    return [ctl.step(inputs) for _ in range(periods)]


def test_the_registry_is_what_the_config_accepts() -> None:
    accepted = typing.get_args(DeviceConfig.model_fields["controller"].annotation)
    assert set(accepted) == set(REGISTRY)


def test_an_unregistered_controller_is_refused_by_name() -> None:
    bad = DeviceConfig.model_construct(**{**dict(CONFIG), "controller": "magic"})
    with pytest.raises(ControllerError, match="'magic' is not registered"):
        make_controller(bad)


@pytest.mark.parametrize("name", sorted(REGISTRY))
def test_inserting_below_the_target_moves_forward_within_the_limits(name: str) -> None:
    outs = _drive(name, _inputs(0.03, 0.06))
    lim = CONFIG.limits
    for out in outs:
        assert out.status == "ok", out.status
        assert math.isfinite(out.insertion_velocity_m_s) and math.isfinite(out.rotation_velocity_rad_s)
        assert 0.0 <= out.insertion_velocity_m_s <= lim.max_insertion_speed_m_s + 1e-12
        assert abs(out.rotation_velocity_rad_s) <= lim.max_rotation_speed_rad_s + 1e-9
        assert out.compute_time_s >= 0.0
    assert outs[-1].insertion_velocity_m_s > 0.0  # it does insert (the MPC once its first plan is in)


@pytest.mark.parametrize("name", sorted(REGISTRY))
def test_at_the_target_every_controller_stops_both_drives(name: str) -> None:
    for out in _drive(name, _inputs(0.06, 0.06)):
        assert out.status == "ok"
        assert out.insertion_velocity_m_s == 0.0 and out.rotation_velocity_rad_s == 0.0


@pytest.mark.parametrize("name", sorted(REGISTRY))
def test_reset_forgets_the_insertion(name: str) -> None:
    ctl = make_controller(CONFIG.model_copy(update={"controller": name}))
    fresh = [ctl.step(_inputs(0.02 + 1e-5 * k, 0.06)) for k in range(WARM_PERIODS)]
    for k in range(WARM_PERIODS):
        ctl.step(_inputs(0.04, 0.06, offset_m=-5e-4, phi_rad=2.0 + 0.01 * k))
    ctl.reset()
    again = [ctl.step(_inputs(0.02 + 1e-5 * k, 0.06)) for k in range(WARM_PERIODS)]
    for a, b in zip(fresh, again, strict=True):
        assert a.insertion_velocity_m_s == pytest.approx(b.insertion_velocity_m_s, abs=1e-9)
        assert a.rotation_velocity_rad_s == pytest.approx(b.rotation_velocity_rad_s, abs=1e-6)


@pytest.mark.parametrize("name", ["pid", "mpc"])
def test_the_steering_controllers_turn_the_bevel_towards_the_line(name: str) -> None:
    """Tip 0.5 mm to +x at rest, bevel pointing +x (phi 0): both turn the bevel away from it, either way."""
    outs = _drive(name, _inputs(0.03, 0.06, offset_m=5e-4, phi_rad=0.0))
    assert abs(outs[-1].rotation_velocity_rad_s) > 1.0


def test_the_depth_loop_slows_as_the_ft_sensor_nears_its_range() -> None:
    from device.controller import force_speed_limit, ft_utilisation, insertion_speed

    lim, g = CONFIG.limits, CONFIG.pid
    assert force_speed_limit(0.0, lim) == lim.max_insertion_speed_m_s
    assert force_speed_limit(lim.slow_from_ft_fraction, lim) == pytest.approx(lim.max_insertion_speed_m_s)
    mid = (lim.slow_from_ft_fraction + lim.creep_at_ft_fraction) / 2
    assert force_speed_limit(mid, lim) == pytest.approx((lim.max_insertion_speed_m_s + lim.creep_speed_m_s) / 2)
    assert force_speed_limit(0.99, lim) == lim.creep_speed_m_s  # never zero: it creeps, the bevel force fades
    # the most loaded channel decides: 60 N mm of 120 is half the moment range
    assert ft_utilisation((1.0, 0.0, -3.0), (0.06, 0.0, 0.0), lim) == pytest.approx(0.5)
    # the axial channel against the axial force limit (10 N, a fault) before the sensor's 17 N: the
    # insertion creeps before the fault, not after it
    assert lim.max_axial_force_n < lim.ft_range_n[2]
    assert ft_utilisation((0.0, 0.0, -0.5 * lim.max_axial_force_n), (0.0, 0.0, 0.0), lim) == pytest.approx(0.5)
    near = 0.9 * lim.max_axial_force_n
    assert force_speed_limit(ft_utilisation((0.0, 0.0, -near), (0.0, 0.0, 0.0), lim), lim) == lim.creep_speed_m_s
    wide = lim.model_copy(update={"max_axial_force_n": 20.0})  # a limit beyond the range: the range decides
    assert ft_utilisation((0.0, 0.0, 8.5), (0.0, 0.0, 0.0), wide) == pytest.approx(0.5)
    far = _inputs(0.02, 0.06)
    loaded = dataclasses.replace(far, ft_utilisation=0.95)
    assert insertion_speed(far, g, lim) == lim.max_insertion_speed_m_s
    assert insertion_speed(loaded, g, lim) == lim.creep_speed_m_s
    back = dataclasses.replace(loaded, depth_m=0.07)  # a retraction is never slowed by the load
    assert insertion_speed(back, g, lim) < -lim.creep_speed_m_s


def test_in_a_dense_gland_the_force_aware_speed_reaches_the_target_where_full_speed_meets_the_axial_limit() -> None:
    """Lockstep, scored from the plant's truth: sim/scenarios/dense.toml, whose friction grows with the
    speed, at 100 mm (bench.force_aware: the PID faulted at full speed in 8 of 10 seeds there)."""
    from bench.lockstep import run_once
    from sim.scenario import load_scenario

    dense, lim = load_scenario("dense"), CONFIG.limits
    off = CONFIG.model_copy(update={"limits": lim.model_copy(update={"force_aware_speed": False})})
    slowed, full = run_once(dense, "pid", 0.1, 1000), run_once(dense, "pid", 0.1, 1000, off)
    assert full.state == "FAULT" and full.reason.startswith("axial force"), full.reason
    assert slowed.state == "TARGET_REACHED", slowed.reason
    # it settled where the load and the speed law meet, short of the creep point (8.5 N; measured 6.9 N)
    assert 0.5 * lim.max_axial_force_n < slowed.peak_sensor_force_n < lim.creep_at_ft_fraction * lim.max_axial_force_n
    assert slowed.lateral_mm < 0.3  # measured 0.15 mm
    assert slowed.insertion_s > 1.2 * 0.1 / lim.max_insertion_speed_m_s  # slower than full speed would take


@pytest.mark.parametrize("name", sorted(REGISTRY))
def test_every_controller_creeps_when_the_ft_sensor_is_nearly_full(name: str) -> None:
    loaded = dataclasses.replace(_inputs(0.03, 0.06), ft_utilisation=0.9)
    outs = _drive(name, loaded)
    assert all(out.insertion_velocity_m_s <= CONFIG.limits.creep_speed_m_s + 1e-9 for out in outs)
    assert outs[-1].insertion_velocity_m_s > 0.0
