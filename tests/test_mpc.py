"""The nonlinear MPC: its generated code, its optimisation on its own model, its bounds, its failure path."""

from __future__ import annotations

import math
import statistics
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bench.lockstep import LockstepRig
from device.config import DeviceConfig, load_config
from device.controller import ControlInputs
from device.estimator import ModelState
from device.mpc import NonlinearMpc, make_solver, turn_price
from device.mpc_codegen import Layout, model_functions
from device.needle_model import NeedleModel
from protocol.messages import CommandKind, DeviceState, ReasonCode
from sim.scenario import load_scenario

CONFIG = DeviceConfig()
MODEL = NeedleModel(CONFIG.needle)
#: The MPC stepped on its own (once per MPC period, as the tests below drive it): each plan applies in
#: the period that asked for it. In the loop it applies mpc.solve_delay_s later (tests/test_realtime.py).
INLINE = CONFIG.model_copy(update={"mpc": CONFIG.mpc.model_copy(update={"solve_delay_s": 0.0,
                                                                      "solver_thread": False})})


def _offset_state(s_m: float, offset_m: tuple[float, float], phi_rad: float) -> ModelState:
    """A needle that has cut a straight path offset sideways by ``offset_m`` down to ``s_m``."""
    st_ = MODEL.statics(s_m, 0.5)
    return ModelState(s_m=s_m, phi_rad=phi_rad, m_x=offset_m[0] * st_.phi_bar,
                      m_y=offset_m[1] * st_.phi_bar, guide_offset_m=offset_m, bevel_force_n=0.15, axial_force_n=0.5)


def _inputs(est: ModelState, target_m: float = 0.08, dt_s: float = 1.0 / CONFIG.mpc.rate_hz) -> ControlInputs:
    return ControlInputs(depth_m=est.s_m, target_depth_m=target_m, tip_x_m=0.0, tip_y_m=0.0, slope_x=0.0,
                         slope_y=0.0, phi_rad=est.phi_rad, dt_s=dt_s, model=est)


def _rest_tip(est: ModelState) -> np.ndarray:
    st_ = MODEL.statics(est.s_m, est.axial_force_n)
    return np.array([st_.tip_m @ est.m_x + st_.tip_g * est.guide_offset_m[0],
                     st_.tip_m @ est.m_y + st_.tip_g * est.guide_offset_m[1]])


def test_the_generated_code_matches_the_symbolic_function() -> None:
    solver, symbolic = make_solver(CONFIG)
    mpc = NonlinearMpc(CONFIG, solver=solver)
    out = mpc.step(_inputs(_offset_state(0.03, (3e-4, -2e-4), 0.4)))  # fills x0, P and the bounds
    assert out.status == "ok"
    args = [solver.x0, solver.U, solver.P, solver.lbu, solver.ubu, solver.lba, solver.uba, solver.lam_x, solver.lam_a]
    reference = [np.array(v).ravel() for v in symbolic(*[ca.DM(a) for a in args])]
    solver.run()
    compiled = [solver.U_new, solver.lam_x_new, solver.lam_a_new, solver.cost, solver.kkt, solver.tip_path,
                solver.depth_path, solver.cost_new]
    assert solver.fn.name() == "pin_mpc_rti" and isinstance(solver.fn, ca.Function)
    for ref, got in zip(reference, compiled, strict=True):
        np.testing.assert_allclose(got, ref, rtol=1e-7, atol=1e-12)
    assert np.abs(solver.U_new - solver.U).max() > 0  # the step moved: the comparison is not of zeros


def _closed_loop_on_the_model(allow_rotation: bool, offset_m: tuple[float, float] = (4e-4, -3e-4),
                              depth_m: float = 0.07, turn_budget_rev: float | None = 4.0,
                              ) -> tuple[np.ndarray, list[tuple[float, float]]]:
    """The MPC against its own reduced model (RK4 at its rate): the rest tip at the end, the inputs applied."""
    config = INLINE.model_copy(update={"controller": "mpc" if allow_rotation else "mpc-no-rotation",
                                       "mpc": INLINE.mpc.model_copy(update={
                                           "turn_budget": turn_budget_rev is not None,
                                           "turn_budget_rev": turn_budget_rev or 4.0})})
    mpc = NonlinearMpc(config, allow_rotation=allow_rotation)
    _ode, _out, step = model_functions(config.needle, config.mpc)
    est = _offset_state(0.01, offset_m, phi_rad=1.0)
    x = np.concatenate([[est.s_m, est.phi_rad], est.m_x, est.m_y])
    applied = []
    dt = 1.0 / config.mpc.rate_hz
    for _ in range(400):
        est = ModelState(s_m=float(x[0]), phi_rad=float(x[1]), m_x=x[2:2 + MODEL.n], m_y=x[2 + MODEL.n:],
                         guide_offset_m=offset_m, bevel_force_n=0.15, axial_force_n=0.5)
        out = mpc.step(_inputs(est, target_m=depth_m, dt_s=dt))
        assert out.status == "ok", out.status
        if out.insertion_velocity_m_s == 0.0:
            break
        applied.append((out.insertion_velocity_m_s, out.rotation_velocity_rad_s))
        u = np.array(applied[-1])
        x = np.array(step(x, u, mpc._solver.P)).ravel()  # noqa: SLF001 - the maps of the plan just made
    return _rest_tip(est), applied


def test_the_mpc_drives_its_reduced_model_to_the_reference_and_rotation_is_what_does_it() -> None:
    offset = np.hypot(4e-4, -3e-4)
    tip, applied = _closed_loop_on_the_model(allow_rotation=True)
    tip_fixed, applied_fixed = _closed_loop_on_the_model(allow_rotation=False)
    assert np.hypot(*tip) < 0.2 * offset  # 0.5 mm off at the start, on the line at the target
    assert np.hypot(*tip_fixed) > 2 * np.hypot(*tip)  # without rotation it cannot (the paper's Fig. 4b)
    assert max(abs(w) for _v, w in applied) > 1.0 and all(w == 0.0 for _v, w in applied_fixed)


def test_the_turn_budget_stops_the_rotation_where_it_is_used_up() -> None:
    budget_rev = 0.3
    _tip, free = _closed_loop_on_the_model(allow_rotation=True, turn_budget_rev=None)
    _tip, capped = _closed_loop_on_the_model(allow_rotation=True, turn_budget_rev=budget_rev)
    dt = 1.0 / CONFIG.mpc.rate_hz
    turned_free = sum(abs(w) for _v, w in free) * dt
    turned = np.cumsum([abs(w) * dt for _v, w in capped])
    assert turned_free > 2.0 * budget_rev * 2 * math.pi  # without it the MPC turns more
    assert turned[-1] <= budget_rev * 2 * math.pi * (1 + 1e-12)
    assert turned[-1] >= 0.95 * budget_rev * 2 * math.pi  # spent, not refused: the cap is what stopped it
    used_up = int(np.argmax(turned >= 0.999 * budget_rev * 2 * math.pi))
    assert all(abs(w) < 1e-9 for _v, w in capped[used_up + 1:])


def test_a_held_plan_is_clipped_to_the_budget_left_and_the_next_solve_starts_from_the_clipped_speed() -> None:
    """At 500 Hz a plan is held for 25 periods; the budget can run out within them (a plan solved
    before the last turns were counted). The speed is clipped to what is left, then 0, and the next
    solve predicts from what the drive was told, not from the plan."""
    period_s = CONFIG.loop.period_s
    mpc = NonlinearMpc(INLINE, allow_rotation=True)
    est = _offset_state(0.01, (4e-4, -3e-4), phi_rad=1.0)
    first = mpc.step(_inputs(est, dt_s=period_s))  # solves now
    assert abs(first.rotation_velocity_rad_s) > 1.0
    left_rad = 0.3 * abs(first.rotation_velocity_rad_s) * period_s
    mpc.turned_rad = mpc._budget_rad - left_rad  # noqa: SLF001 - the budget nearly spent meanwhile
    clipped = mpc.step(_inputs(est, dt_s=period_s))  # the same plan, held
    assert clipped.rotation_velocity_rad_s == pytest.approx(math.copysign(left_rad / period_s,
                                                                          first.rotation_velocity_rad_s))
    assert mpc._u_prev == (clipped.insertion_velocity_m_s, clipped.rotation_velocity_rad_s)  # noqa: SLF001
    spent = mpc.step(_inputs(est, dt_s=period_s))
    assert spent.rotation_velocity_rad_s == 0.0 and mpc._u_prev[1] == 0.0  # noqa: SLF001
    assert mpc.turned_rad == pytest.approx(mpc._budget_rad)  # noqa: SLF001


def test_the_turn_price_follows_the_schedule_and_releases_the_reserve_for_the_approach() -> None:
    mpc = CONFIG.mpc.model_copy(update={"turn_budget_rev": 4.0, "turn_reserve_rev": 1.0,
                                        "turn_reserve_depth_m": 0.02, "turn_price_doubling_rev": 0.05})
    rev = 2 * math.pi
    # half way to 100 mm the schedule allows (4 - 1) / 2 = 1.5 revolutions: behind it, the tuned price
    assert turn_price(mpc, 1.0 * rev, 0.05, 0.1) == 1.0
    assert turn_price(mpc, 1.5 * rev, 0.05, 0.1) == pytest.approx(1.0)
    # each 0.05 revolution ahead doubles the weight (the residual's factor is its square root)
    assert turn_price(mpc, 1.6 * rev, 0.05, 0.1) == pytest.approx(2.0)
    assert turn_price(mpc, 1.75 * rev, 0.05, 0.1) == pytest.approx(math.sqrt(32.0))
    assert turn_price(mpc, 9.0 * rev, 0.05, 0.1) == pytest.approx(32.0)  # at most 2^10
    # the reserve comes in over the last 20 mm: at 80 mm none of it, at 90 mm half, at the target all
    assert turn_price(mpc, 2.4 * rev, 0.08, 0.1) == pytest.approx(1.0)
    assert turn_price(mpc, 2.45 * rev, 0.08, 0.1) == pytest.approx(2.0 ** 0.5)
    assert turn_price(mpc, 3.2 * rev, 0.09, 0.1) == pytest.approx(1.0)
    assert turn_price(mpc, 4.0 * rev, 0.1, 0.1) == pytest.approx(1.0)
    # a short insertion's schedule is steeper: 1.5 revolutions by 20 of 40 mm cost nothing extra
    assert turn_price(mpc, 1.5 * rev, 0.02, 0.04) == pytest.approx(1.0)


def test_a_reserve_as_large_as_the_budget_is_refused_with_the_field_named() -> None:
    with pytest.raises(ValueError, match="mpc.turn_reserve_rev 4.0 must be below mpc.turn_budget_rev 4.0"):
        CONFIG.mpc.model_validate({**CONFIG.mpc.model_dump(), "turn_reserve_rev": 4.0})


@settings(max_examples=25, deadline=None)
@given(s_mm=st.floats(2.0, 110.0), ox=st.floats(-1.5e-3, 1.5e-3), oy=st.floats(-1.5e-3, 1.5e-3),
       phi=st.floats(-math.pi, math.pi), target_mm=st.floats(5.0, 120.0), v_prev=st.floats(0.0, 0.01),
       w_prev=st.floats(-12.0, 12.0))
def test_the_plan_never_leaves_the_bounds(s_mm: float, ox: float, oy: float, phi: float, target_mm: float,
                                          v_prev: float, w_prev: float) -> None:
    mpc = _BOUNDS_MPC
    mpc.reset()
    mpc._u_prev = (v_prev, w_prev)  # noqa: SLF001 - the speeds applied before this tick
    est = _offset_state(s_mm * 1e-3, (ox, oy), phi)
    out = mpc.step(_inputs(est, target_m=target_mm * 1e-3))
    assert out.status == "ok", out.status
    lim, m = CONFIG.limits, CONFIG.mpc
    s = mpc._solver  # noqa: SLF001
    plan_v, plan_w = s.U_new[0::2], s.U_new[1::2]
    eps = 1e-9
    assert np.all(plan_v >= -eps) and np.all(plan_v <= lim.max_insertion_speed_m_s + eps)
    assert np.all(np.abs(plan_w) <= lim.max_rotation_speed_rad_s + eps)
    if out.insertion_velocity_m_s > 0:
        assert out.planned_force_n is not None and out.planned_torque_nm is not None
        assert abs(out.planned_force_n) <= m.max_rail_force_n + 1e-6
        assert abs(out.planned_torque_nm) <= m.max_rotation_torque_nm + 1e-9
        # every step's change stays within what F_u and M_u can do over the drives' response time
        dw = np.diff(np.concatenate([[w_prev], plan_w]))
        assert np.all(np.abs(dw) * CONFIG.needle.rotation_inertia_kg_m2 / m.drive_response_s
                      <= m.max_rotation_torque_nm + 1e-9)


_BOUNDS_MPC = NonlinearMpc(INLINE)


def test_a_state_it_cannot_solve_for_fails_the_step_instead_of_reusing_the_last_plan() -> None:
    mpc = NonlinearMpc(INLINE)
    good = _offset_state(0.03, (2e-4, 1e-4), 0.3)
    assert mpc.step(_inputs(good)).status == "ok"
    bad = ModelState(**{**good.__dict__, "m_x": np.full(MODEL.n, np.nan)})
    out = mpc.step(_inputs(bad))
    assert out.status.startswith("failed") and out.insertion_velocity_m_s == 0.0 and out.rotation_velocity_rad_s == 0


def _insert_to(rig: LockstepRig, depth_m: float) -> None:
    rig.arm()
    rig.sup.handle_command(CommandKind.INSERT, target_depth_m=rig.depth_m, issuer="test")
    while rig.hw.plant.st.s < depth_m:
        rig.loop.tick()
    assert rig.sup.state is DeviceState.INSERTING


def _ticks_until_not_inserting(rig: LockstepRig) -> int:
    ticks = 0
    while rig.sup.state is DeviceState.INSERTING:
        rig.loop.tick()
        ticks += 1
        assert ticks < 100
    return ticks


def _assert_stopped_and_held(rig: LockstepRig) -> None:
    depth = rig.hw.plant.st.s
    for _ in range(200):  # 0.4 s: the drives quick-stop and hold
        rig.loop.tick()
    assert abs(rig.hw.plant.st.v) < 1e-5 and rig.hw.plant.st.s - depth < 2e-4
    assert abs(rig.hw.plant.st.omega) < 1e-3


def test_a_solver_failure_in_the_loop_takes_the_safe_path() -> None:
    rig = LockstepRig(load_scenario("paper"), "mpc", 0.05, seed=2)
    try:
        _insert_to(rig, 0.02)
        solver = rig.controller._solver  # type: ignore[attr-defined]  # noqa: SLF001
        real_run = solver.run

        def failing_run() -> None:  # the QP comes back unsolved: its optimality residual is not small
            real_run()
            solver.kkt[0] = 1.0

        solver.run = failing_run
        ticks = _ticks_until_not_inserting(rig)
        assert rig.sup.state is DeviceState.FAULT and rig.sup.code is ReasonCode.CONTROLLER_FAILED
        # at its next solve, which applies solve_delay_s later
        assert ticks <= round((1.0 / CONFIG.mpc.rate_hz + CONFIG.mpc.solve_delay_s) / CONFIG.loop.period_s)
        _assert_stopped_and_held(rig)
    finally:
        rig.close()


def test_a_diverged_estimate_faults_the_device_and_publishes_finite_values() -> None:
    rig = LockstepRig(load_scenario("paper"), "mpc", 0.05, seed=2)
    try:
        _insert_to(rig, 0.02)
        rig.estimator.z[0] = np.nan
        assert _ticks_until_not_inserting(rig) == 1
        assert rig.sup.state is DeviceState.FAULT and rig.sup.code is ReasonCode.ESTIMATOR_DIVERGED
        assert rig.estimator.divergences == 1 and np.all(np.isfinite(rig.estimator.z))
        _assert_stopped_and_held(rig)
    finally:
        rig.close()


def test_a_config_naming_a_bad_mpc_field_fails_at_start_naming_it() -> None:
    from device.errors import ConfigError

    with pytest.raises(ConfigError, match="mpc.horizon_steps"):
        load_config(None, {"mpc.horizon_steps": 1})
    assert Layout(4, 20).n_params == 2 * Layout(4, 20).n_maps + len(Layout.SCALARS)


@pytest.mark.parametrize(("below_m_s", "ok"), [(5e-9, True), (5e-8, True), (1e-6, False)])
def test_a_solution_within_the_kkt_tolerance_of_a_bound_is_clipped_and_one_beyond_fails(below_m_s: float,
                                                                                          ok: bool) -> None:
    """The bounds check uses the KKT check's tolerance in physical units (kkt_tolerance x the speed limit,
    1e-7 m/s): a QP answer that far below the speed's lower bound is clipped onto it, further fails."""
    solver, _fn = make_solver(INLINE)
    mpc = NonlinearMpc(INLINE, solver=solver)
    run = solver.run

    def perturbed() -> None:
        run()
        solver.U_new[0] = solver.lbu[0] - below_m_s  # the first insertion speed just under its bound

    solver.run = perturbed  # type: ignore[method-assign]
    out = mpc.step(_inputs(_offset_state(0.03, (1e-4, 0.0), 0.4)))
    if ok:
        assert out.status == "ok" and out.insertion_velocity_m_s == solver.lbu[0]
    else:
        assert out.status.startswith("failed: QP solution outside the input bounds (v ")
        assert out.insertion_velocity_m_s == 0.0 and out.rotation_velocity_rad_s == 0.0


def test_the_bevel_is_turned_when_the_full_gauss_newton_step_would_overshoot() -> None:
    """Paper scenario, seed 1028, 70 mm: the half-turn start won every solve and the QP's full step went
    past it to a dearer plan, so the bevel stayed put for 45 mm and the tip ended 1.91 mm off (truth,
    before the step was backtracked). Now it is turned and the tip ends on the target."""
    from bench.lockstep import run_once

    paper = load_config(Path(__file__).parents[1] / "device" / "configs" / "paper-tracker.toml")
    run = run_once(load_scenario("paper"), "mpc", 0.07, 1028, paper)
    assert run.state == "TARGET_REACHED"
    assert run.lateral_mm < 0.1  # measured 0.017 mm
    assert run.path_max_lateral_mm < 1.5  # it was 2.39 mm on the way


def test_the_tuned_mpc_turns_the_bevel_a_few_times_per_insertion_not_every_few_millimetres() -> None:
    """The MPC's price of turning (``weight_rotation``, bench.tune): with the first search's range it
    flipped the bevel every 5 mm or so, 7-8 revolutions per insertion for the same accuracy at rest.
    Realistic scenario, 80 mm, tuning seeds 0 and 3 (truth): measured 1.84 and 4.28 revolutions,
    0.088 and 0.143 mm at rest. A return to the flipping, or a 2x loss of accuracy, fails."""
    from bench.lockstep import run_once

    runs = [run_once(load_scenario("realistic"), "mpc", 0.08, seed) for seed in (0, 3)]
    assert all(r.state == "TARGET_REACHED" for r in runs), [r.state for r in runs]
    assert statistics.fmean(r.revolutions for r in runs) < 4.5, [r.revolutions for r in runs]
    assert statistics.fmean(r.lateral_mm for r in runs) < 0.23, [r.lateral_mm for r in runs]


def test_the_turn_budget_holds_a_long_insertion_to_four_revolutions_and_on_target() -> None:
    """Realistic scenario, 100 mm, tuning seed 4 (truth): without the budget the MPC turned 7.31
    revolutions (0.005 mm at rest); with it 4.00 (0.025 mm at rest, the reserve spent on the approach)."""
    from bench.lockstep import run_once

    free_cfg = load_config(Path(__file__).parents[1] / "device" / "configs" / "no-turn-budget.toml")
    free = run_once(load_scenario("realistic"), "mpc", 0.1, 4, free_cfg)
    run = run_once(load_scenario("realistic"), "mpc", 0.1, 4, CONFIG)
    assert free.state == run.state == "TARGET_REACHED"
    assert free.revolutions > 6.0, free.revolutions
    assert 3.5 < run.revolutions <= 4.0 + 1e-6, run.revolutions  # the plant's truth, not the count
    assert run.lateral_mm < 0.1, run.lateral_mm


def test_the_generated_maps_equal_the_numpy_statics_at_every_kind_of_depth() -> None:
    from device.mpc_codegen import pack_maps
    solver, _fn = make_solver(CONFIG)
    n_maps = solver.layout.n_maps
    rng = np.random.default_rng(3)
    depths = [0.0, 1e-5, CONFIG.needle.length_m, CONFIG.needle.length_m + 0.01, *rng.uniform(0.0, 0.2, 60)]
    # forces past the model's buckling load too (about 10 N at entry), up to the F/T sensor's range
    for s0, s1, f_w in zip(depths, rng.permutation(depths), rng.uniform(-1.0, 17.0, len(depths)), strict=True):
        solver.set_maps(MODEL.geometry_key(s0), MODEL.geometry_key(s1), float(f_w))
        ref = np.concatenate([pack_maps(MODEL.statics(s0, f_w)), pack_maps(MODEL.statics(s1, f_w))])
        np.testing.assert_allclose(solver.P[:2 * n_maps], ref, rtol=1e-9, atol=1e-12 * np.abs(ref).max())
    assert not np.array_equal(solver.P[:n_maps], solver.P[n_maps:2 * n_maps])  # two depths, not one twice


def _prepared_in_numpy(u_new: np.ndarray, lam_x: np.ndarray, lam_a: np.ndarray, warm: bool, v_ref: float,
                       f_w: float, u_now: tuple[float, float], w_max: float, s0: float) -> dict[str, np.ndarray]:
    """The warm start and bounds as the MPC computed them in numpy before they were generated."""
    lim, mpc, needle = CONFIG.limits, CONFIG.mpc, CONFIG.needle
    nu = len(u_new)
    if warm:
        u = np.concatenate([u_new[2:], u_new[-2:]])
        lx, la = np.concatenate([lam_x[2:], [0.0, 0.0]]), np.concatenate([lam_a[2:], [0.0, 0.0]])
    else:
        u, lx, la = np.tile([v_ref, 0.0], nu // 2), np.zeros(nu), np.zeros(nu)
    u[0::2] = np.clip(u[0::2], 0.5 * v_ref, v_ref)
    u[1::2] = np.clip(u[1::2], -w_max, w_max)
    tau, v_max, w_lim = mpc.drive_response_s, lim.max_insertion_speed_m_s, lim.max_rotation_speed_rad_s
    lbu, ubu = np.tile([0.5 * v_ref, -w_max], nu // 2), np.tile([v_ref, w_max], nu // 2)
    dv_lo = (-mpc.max_rail_force_n - f_w) * tau / needle.moving_mass_kg / v_max
    dv_hi = (mpc.max_rail_force_n - f_w) * tau / needle.moving_mass_kg / v_max
    dw = mpc.max_rotation_torque_nm * tau / needle.rotation_inertia_kg_m2 / w_lim
    lba, uba = np.tile([dv_lo, -dw], nu // 2), np.tile([dv_hi, dw], nu // 2)
    for b in (lba, uba):
        b[0] += u_now[0] / v_max
        b[1] += u_now[1] / w_lim
    s_end = s0 + max(float(np.sum(u[0::2])) / mpc.rate_hz, 1e-4)
    return {"U": u, "lam_x": lx, "lam_a": la, "lbu": lbu, "ubu": ubu, "lba": lba, "uba": uba,
            "s_end": np.array([s_end])}


@pytest.mark.parametrize(("warm", "w_max"), [(True, 3.0), (False, 3.0), (True, 0.0), (False, 0.0), (True, 0.8)])
def test_the_generated_warm_start_and_bounds_equal_the_numpy_ones(warm: bool, w_max: float) -> None:
    solver, _fn = make_solver(CONFIG)
    rng = np.random.default_rng(5)
    nu = solver.layout.nu
    solver.U_new[:] = np.tile([2e-3, 1.0], nu // 2) * rng.uniform(-0.5, 1.5, nu)  # some above v_ref, some below
    solver.lam_x_new[:], solver.lam_a_new[:] = rng.normal(size=nu), rng.normal(size=nu)
    prev = (solver.U_new.copy(), solver.lam_x_new.copy(), solver.lam_a_new.copy())
    args = dict(warm=warm, v_ref=2e-3, f_w=1.3, u_now=(1.5e-3, -0.7), w_max=w_max, s0=0.042)
    s_end = solver.prepare(args["warm"], args["v_ref"], args["f_w"], args["u_now"], args["w_max"], args["s0"])
    ref = _prepared_in_numpy(*prev, **args)
    for name, want in ref.items():
        got = np.array([s_end]) if name == "s_end" else getattr(solver, name)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15, err_msg=name)
    assert 0.5 * 2e-3 <= solver.U[0::2].min() < solver.U[0::2].max() <= 2e-3 or not warm  # the clip bit


def test_the_candidates_are_the_shifted_plan_and_the_two_half_turns_with_their_costs() -> None:
    from device.mpc_codegen import half_turn_steps
    solver, _fn = make_solver(CONFIG)
    mpc = NonlinearMpc(INLINE, solver=solver)
    assert mpc.step(_inputs(_offset_state(0.03, (3e-4, -2e-4), 0.4))).status == "ok"  # fills x0 and P
    solver.U[1::2] = 0.3  # a plan unlike either half turn (the step may have started from one)
    costs = solver.candidates().copy()
    k, dt = half_turn_steps(CONFIG), 1.0 / CONFIG.mpc.rate_hz
    want = [solver.cost_of(solver.U.copy())]
    for row, sign in enumerate((1.0, -1.0)):
        plan = solver.U.copy()
        plan[1::2] = 0.0
        plan[1:2 * k:2] = sign * math.pi / (k * dt)
        np.testing.assert_array_equal(solver.turn_plans[row], plan)  # the plan the MPC copies if it wins
        want.append(solver.cost_of(plan))
    np.testing.assert_allclose(costs, want, rtol=1e-12)
    assert len(set(np.round(costs, 12))) == 3  # three different plans
    solver.run()
    np.testing.assert_allclose(solver.cost_new[0], solver.cost_of(solver.U_new.copy()), rtol=1e-12)


def test_a_compiled_mpc_that_differs_from_its_casadi_original_is_refused_at_build() -> None:
    """gcc 12.2 with AVX-512 built the half-turn candidates wrong (7 rotation steps instead of 6): the build
    is checked against the CasADi originals once, before the first solve, and a difference is refused."""
    from device.errors import ControllerError
    from device.mpc_codegen import build_function, candidates_function, check_compiled, maps_function, prepare_function

    lim = CONFIG.limits
    rti, cost = build_function(CONFIG.needle, CONFIG.mpc, v_max=lim.max_insertion_speed_m_s,
                               w_max=lim.max_rotation_speed_rad_s)
    originals = [rti, cost, maps_function(CONFIG.needle), prepare_function(CONFIG), candidates_function(CONFIG, cost)]
    check_compiled(CONFIG, originals, originals)  # the same functions: accepted
    x0, u, p = (ca.MX.sym(n, originals[4].size1_in(i)) for i, n in enumerate(("x0", "U", "P")))
    costs, turns = originals[4](x0, u, p)
    wrong = ca.Function("pin_mpc_candidates", [x0, u, p], [costs, turns + 1e-6])  # one turn plan off by 1e-6 rad/s
    refused = r"pin_mpc_candidates \(output turns\) differs from its CasADi original by up to 1e-06"
    with pytest.raises(ControllerError, match=refused):
        check_compiled(CONFIG, originals, [*originals[:4], wrong])


@pytest.mark.parametrize(("modes", "horizon_steps"), [(1, 2), (6, 24)])
def test_the_compiled_mpc_is_its_casadi_original_at_other_sizes_of_model_and_horizon(
        tmp_path: Path, modes: int, horizon_steps: int) -> None:
    """The C condensing's loops and stack arrays are sized by the model (modes) and the horizon at compile
    time: at the smallest model and horizon, and at the largest model with a longer horizon, the
    compiled step is checked against its CasADi original on one realistic solve, as at every start
    (check_compiled raises on a difference)."""
    from device.mpc_codegen import compiled_rti

    mpc = CONFIG.mpc.model_copy(update={"horizon_steps": horizon_steps, "cache_dir": str(tmp_path)})
    cfg = CONFIG.model_copy(update={"mpc": mpc, "needle": CONFIG.needle.model_copy(update={"modes": modes})})
    built = compiled_rti(cfg)  # checked against the original inside
    lay = Layout(modes, horizon_steps)
    assert built.rti.size1_in(0) == lay.nx and built.rti.size1_in(1) == lay.nu
    assert len(list(tmp_path.glob("pin_mpc_rti_*.so"))) == 2  # the condensing's own, and the step's
