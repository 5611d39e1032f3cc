"""Issue 10's pieces: the condensed MPC, the compiled plant, the loop's phase timing, the telemetry
publisher off the control thread, the gate, delayed MPC plans, TARGET_REACHED from the encoder."""

from __future__ import annotations

import math
import subprocess
import sys
import threading
import time
import types
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import can
import casadi as ca
import numpy as np
import pytest

from device.config import DeviceConfig
from device.controller import ControlInputs, ControlOutput
from device.errors import ControllerError
from device.estimator import ModelState, NeedleEstimator
from device.mpc import NonlinearMpc, RtiSolver, make_solver
from device.mpc_codegen import (
    FORCE_SCALE_N,
    ROTATION_SCALE_RAD_S,
    SPEED_SCALE_M_S,
    TIP_SCALE_M,
    Layout,
    compile_functions,
    condense_function,
    least_squares_functions,
    model_functions,
)
from device.needle_model import NeedleModel
from device.rtgate import RealtimeGate, SolveWorker
from device.telemetry import PHASES, PhaseLog, Snapshot, TelemetryBuilder, ThreadedTelemetry
from protocol import can_frames as cf
from protocol.keys import Topic
from protocol.messages import CommandKind, DeviceState, EventKind, ReasonCode
from sim.needle import NeedleTissue
from sim.scenario import load_scenario
from tests import conftest

if TYPE_CHECKING:
    from bench.lockstep import LockstepRig

CONFIG = DeviceConfig()


def _single_shooting_lsq(cfg: DeviceConfig) -> ca.Function:
    """An independent oracle: the residuals unrolled in SX and differentiated whole (the old build)."""
    needle, mpc, lim = cfg.needle, cfg.mpc, cfg.limits
    lay = Layout(needle.modes, mpc.horizon_steps)
    _ode, out, step = model_functions(needle, mpc)
    p = ca.SX.sym("p", lay.n_params)
    x0, us = ca.SX.sym("x0", lay.nx), ca.SX.sym("us", lay.nu)
    uu = us * ca.DM(np.tile([lim.max_insertion_speed_m_s, lim.max_rotation_speed_rad_s], mpc.horizon_steps))
    w = {k: math.sqrt(getattr(mpc, k)) for k in ("weight_tip", "weight_terminal", "weight_lateral_force",
                                                 "weight_speed", "weight_rate_speed", "weight_rate_rotation",
                                                 "weight_rotation")}

    def sc(name: str) -> ca.SX:
        return p[lay.scalar(name)]

    ref = ca.vertcat(sc("ref_x"), sc("ref_y"))
    res, xk, v_prev, w_prev = [], x0, sc("v_prev"), sc("w_prev")
    for k in range(mpc.horizon_steps):
        uk = uu[2 * k:2 * k + 2]
        res += [w["weight_speed"] * (uk[0] - sc("v_ref")) / SPEED_SCALE_M_S,
                w["weight_rate_speed"] * (uk[0] - v_prev) / SPEED_SCALE_M_S,
                w["weight_rate_rotation"] * (uk[1] - w_prev) / ROTATION_SCALE_RAD_S,
                sc("rotation_price") * w["weight_rotation"] * uk[1] / ROTATION_SCALE_RAD_S]
        v_prev, w_prev = uk[0], uk[1]
        xk = step(xk, uk, p)
        tip, head, force = out(xk, uk, p)
        res.append(w["weight_tip"] * (tip - ref * ca.fmin(1.0, xk[0] / sc("target_depth"))) / TIP_SCALE_M)
        res.append(w["weight_lateral_force"] * force / FORCE_SCALE_N)
    tip_rest, _h, _f = out(xk, ca.DM.zeros(2), p)
    res.append(w["weight_terminal"] * (tip_rest + sc("lookahead") * head - ref) / TIP_SCALE_M)
    r = ca.vertcat(*res)
    return ca.Function("oracle", [x0, us, p], [r, ca.jacobian(r, us)])


def _oracle_rows(lay: Layout) -> tuple[np.ndarray, np.ndarray]:
    """The single-shooting oracle's rows of the input residuals and of the model's (its order: each stage's
    input residuals, tip, tissue force; then the terminal one)."""
    per_stage = 4 + 2 + 2 * lay.n
    rows_u = np.array([k * per_stage + i for k in range(lay.horizon) for i in range(4)])
    return rows_u, np.setdiff1d(np.arange(lay.horizon * per_stage + 2), rows_u)


def _linearised(rng: np.random.Generator, axial_forces_n: tuple[float, ...]) -> Iterator[RtiSolver]:
    """The MPC's solver after one step from a random state at each axial force: states the MPC really
    linearises at (it fills x0 and P itself)."""
    solver, _fn = make_solver(CONFIG)
    mpc = NonlinearMpc(CONFIG.model_copy(update={"mpc": CONFIG.mpc.model_copy(update={"solve_delay_s": 0.0,
                                                                                      "solver_thread": False})}),
                       solver=solver)
    model = NeedleModel(CONFIG.needle)
    for axial_force_n in axial_forces_n:
        s = float(rng.uniform(0.01, 0.09))
        st = model.statics(s, axial_force_n)
        off = rng.normal(0.0, 3e-4, 2)
        est = ModelState(s_m=s, phi_rad=float(rng.uniform(-3, 3)), m_x=off[0] * st.phi_bar, m_y=off[1] * st.phi_bar,
                         guide_offset_m=(float(off[0]), float(off[1])), bevel_force_n=0.15,
                         axial_force_n=axial_force_n)
        mpc.reset()
        out = mpc.step(ControlInputs(depth_m=s, target_depth_m=0.1, tip_x_m=0, tip_y_m=0, slope_x=0, slope_y=0,
                                     phi_rad=est.phi_rad, dt_s=0.05, model=est))
        assert out.status == "ok"
        yield solver


def test_the_condensed_jacobian_equals_the_single_shooting_one() -> None:
    lim = CONFIG.limits
    lsq, j_0, j_w, _cost, _rollout = least_squares_functions(CONFIG.needle, CONFIG.mpc,
                                                             v_max=lim.max_insertion_speed_m_s,
                                                             w_max=lim.max_rotation_speed_rad_s)
    lay = Layout(CONFIG.needle.modes, CONFIG.mpc.horizon_steps)
    rows_u, rows_m = _oracle_rows(lay)
    oracle = _single_shooting_lsq(CONFIG)
    rng = np.random.default_rng(7)
    for solver in _linearised(rng, (1.0,) * 4):
        us = rng.uniform(-1, 1, lay.nu)
        solver.P[lay.scalar("rotation_price")] = float(rng.uniform(1.0, 4.0))  # the turn budget's factor
        r_u, r_m, j_m = (np.array(v) for v in lsq(solver.x0, us, solver.P))
        r_ref, j_ref = (np.array(v) for v in oracle(solver.x0, us, solver.P))
        assert len(r_ref) == len(rows_u) + len(rows_m)
        np.testing.assert_allclose(r_u, r_ref[rows_u], rtol=1e-10, atol=1e-9)
        np.testing.assert_allclose(r_m, r_ref[rows_m], rtol=1e-10, atol=1e-9)
        np.testing.assert_allclose(j_m, j_ref[rows_m], rtol=1e-9, atol=1e-7 * np.abs(j_ref).max())
        price = float(solver.P[lay.scalar("rotation_price")])
        np.testing.assert_allclose(np.array(j_0 + price * j_w), j_ref[rows_u], rtol=1e-12, atol=1e-12)
        assert np.abs(np.array(j_w)).max() > 0.0 and not np.any(np.array(j_0)[np.abs(np.array(j_w)) > 0])
        assert np.abs(j_ref[rows_m]).max() > 1.0  # the comparison is not of zeros


def test_the_compiled_c_condensing_equals_the_gauss_newton_products_of_the_single_shooting_jacobian(
        tmp_path: Path) -> None:
    """device/mpc_condense.c, which the compiled RTI step calls, against the oracle's J^T J and J^T r on
    states the MPC linearises at: its own loops, not CasADi's, so a wrong index or stage fails here."""
    lim = CONFIG.limits
    lay = Layout(CONFIG.needle.modes, CONFIG.mpc.horizon_steps)
    cfg = CONFIG.model_copy(update={"mpc": CONFIG.mpc.model_copy(update={"cache_dir": str(tmp_path / "cache")})})
    condense = condense_function(cfg.needle, cfg.mpc, v_max=lim.max_insertion_speed_m_s,
                                 w_max=lim.max_rotation_speed_rad_s, workdir=tmp_path).fn
    _rows_u, rows_m = _oracle_rows(lay)
    oracle = _single_shooting_lsq(CONFIG)
    rng = np.random.default_rng(11)
    for solver in _linearised(rng, (0.2, 1.0, 6.0)):  # up to where the needle's axial compliance matters
        us = rng.uniform(-1, 1, lay.nu)
        r_m, h_m, g_m = (np.array(v) for v in condense(solver.x0, us, solver.P))
        r_ref, j_ref = (np.array(v) for v in oracle(solver.x0, us, solver.P))
        r_ref, j_ref = r_ref[rows_m].ravel(), j_ref[rows_m]
        np.testing.assert_allclose(r_m.ravel(), r_ref, rtol=1e-10, atol=1e-9)
        h_ref, g_ref = j_ref.T @ j_ref, j_ref.T @ r_ref
        np.testing.assert_allclose(h_m, h_ref, rtol=1e-8, atol=1e-9 * np.abs(h_ref).max())
        np.testing.assert_allclose(g_m.ravel(), g_ref, rtol=1e-8, atol=1e-9 * np.abs(g_ref).max())
        assert np.array_equal(h_m, h_m.T)
        assert np.abs(h_ref).max() > 1.0 and np.abs(g_ref).max() > 1e-3  # not a comparison of zeros


def test_a_compiled_library_with_a_missing_symbol_fails_its_build_not_the_process(tmp_path: Path) -> None:
    """A library that links with a symbol left undefined would kill the process at its first call (the
    dynamic linker's "symbol lookup error"): the build refuses it with the compiler's message instead."""
    broken = tmp_path / "broken.c"
    broken.write_text("int pin_nowhere(void);\nint pin_uses_nowhere(void) { return pin_nowhere(); }\n")
    x = ca.SX.sym("x")
    mpc = CONFIG.mpc.model_copy(update={"cache_dir": str(tmp_path / "cache")})
    with pytest.raises(ControllerError, match=r"(?s)compiling the MPC failed.*undefined reference to .pin_nowhere"):
        compile_functions([ca.Function("pin_test_square", [x], [x * x])], mpc, sources=(broken,))
    assert not list((tmp_path / "cache").glob("*.so"))


def _numpy_modes_step(plant: NeedleTissue, f_w: float, idx: slice) -> None:
    """The plant's modal step as it was in numpy (the reference the compiled kernel must reproduce)."""
    st, n, dt, m3 = plant.st, plant.n, plant.dt, plant.m3
    c, s = math.cos(st.phi), math.sin(st.phi)
    rot_t = np.array([[c, s], [-s, c]])
    eye = np.eye(n)
    k_diag = np.diag(plant.k_modal) - f_w * plant.modes.geometric - (m3 * st.omega**2) * eye
    c_diag = np.diag(plant.c_modal)
    rhs = np.zeros((n, 2))
    x_g = plant.guide_z - st.s + plant.L
    if 0.0 < x_g < plant.L:
        p_g, _ = plant.modes.at(x_g)
        k_diag = k_diag + plant.k_guide * np.outer(p_g, p_g)
        rhs += plant.k_guide * np.outer(p_g, rot_t @ plant.guide_offset)
    c_tis = np.zeros((n, n))
    if idx.stop > 0:
        z = plant.z[idx]
        u = np.clip((z - st.s + plant.L) / 2.5e-4, 0.0, len(plant.modes.x) - 1 - 1e-6)
        i = u.astype(int)
        f = (u - i)[:, None]
        rows = (1 - f) * plant.modes.phi[i] + f * plant.modes.phi[i + 1]
        weighted = (plant.k_factor[idx] * 2.5e-4)[:, None] * rows
        gram = rows.T @ weighted
        k_diag = k_diag + plant.k_t * gram
        c_tis = plant.c_t * gram
        c_diag = c_diag + c_tis
        rhs += plant.k_t * (weighted.T @ (plant.path[idx] @ rot_t.T))
    rhs += np.outer(plant.modes.phi[-1], plant._tip_force_body)  # noqa: SLF001 - the same load as the kernel
    k_off = (m3 * st.alpha) * eye + st.omega * c_tis
    k_full = np.block([[k_diag, -k_off], [k_off, k_diag]])
    gyro = (2 * m3 * st.omega) * eye
    c_full = np.block([[c_diag, -gyro], [gyro, c_diag]])
    a0, a1 = 4.0 / dt**2, 2.0 / dt
    q, dq, ddq = plant.q.copy(), plant.dq.copy(), plant.ddq.copy()
    q_new = np.linalg.solve(k_full + a1 * c_full + m3 * a0 * np.eye(2 * n),
                            rhs.T.reshape(-1) + m3 * (a0 * q + 2 * a1 * dq + ddq) + c_full @ (a1 * q + dq))
    ddq_new = a0 * (q_new - q) - 2 * a1 * dq - ddq
    plant.q[:], plant.ddq[:], plant.dq[:] = q_new, ddq_new, dq + dt / 2 * (ddq + ddq_new)


def test_the_compiled_plant_step_reproduces_the_numpy_formulation() -> None:
    sc = load_scenario("realistic", {"tissue.relaxation_s": 1e6}).randomized()  # no creep: the path is the cut's
    kw = {"bevel_angle_rad": 0.3, "initial_phi_rad": 1.0, "guide_offset_m": (2e-4, -1e-4)}
    plant, ref = NeedleTissue(sc, **kw), NeedleTissue(sc, **kw)
    ref._modes_step = lambda f_w, idx: _reference(ref, f_w, idx)  # noqa: SLF001 - the numpy step instead
    worst = 0.0
    for k in range(6000):  # 3 s: through the guide into the tissue, turning
        force = 3.0 if plant.st.v < 0.01 else 0.5
        plant.step(force_u_n=force, torque_u_nm=0.002)
        ref.step(force_u_n=force, torque_u_nm=0.002)
        if k % 500 == 499:
            a, b = np.array(plant.outputs.tip_m[:2]), np.array(ref.outputs.tip_m[:2])
            worst = max(worst, float(np.abs(a - b).max()))
    assert plant.st.s > 0.02 and np.abs(plant.q).max() > 1e-6  # it went in and bent
    assert worst < 1e-12  # metres: the same arithmetic, up to the order of summation


def _reference(plant: NeedleTissue, f_w: float, idx: slice) -> None:
    """The plant's own bookkeeping (the bevel's load) with the numpy step instead of the kernel."""
    st = plant.st
    if st.punctured and st.v > 0 and st.s >= st.cut_depth - 1e-6:
        fb = plant.scenario.tip.bevel_force_n * plant._inclusion_factor_at(st.s) * math.tanh(st.v / 5e-4)  # noqa: SLF001
        plant._tip_force_body = np.array((fb * plant.bevel_body[0], fb * plant.bevel_body[1]))  # noqa: SLF001
    else:
        plant._tip_force_body = np.zeros(2)  # noqa: SLF001
    _numpy_modes_step(plant, f_w, idx)
    plant._idx = idx  # noqa: SLF001


def test_phase_log_gives_the_p99_of_each_phase_and_counts_late_periods() -> None:
    log = PhaseLog(window=1000)
    for i in range(1500):  # the first 500 rows are overwritten by the window
        row = [1e-3 * (i % 100) / 100] * (len(PHASES) - 1) + [1.0 if i % 50 == 0 else 0.0]
        log.add(tuple(row))
    t = log.summary()
    assert t.window_periods == 1000
    # 0.00 .. 0.99 ms, each value 10 times: 99 % of the samples are at most 0.98 ms (inverted CDF)
    assert t.work_s == pytest.approx(0.98e-3, abs=1e-9)
    assert t.late_periods == 20


class _Node:
    robot_id = "r1"
    rejected = 0

    def __init__(self) -> None:
        self.published: list[tuple[Topic, object]] = []
        self._seq: dict[Topic, int] = {}

    def next_seq(self, topic: Topic) -> int:
        self._seq[topic] = self._seq.get(topic, -1) + 1
        return self._seq[topic]

    def publish(self, topic: Topic, msg: object) -> None:
        self.published.append((topic, msg))


def _snapshot(depth: float) -> Snapshot:
    from device.canbus import Measurements
    from device.estimator import TipEstimate

    meas = Measurements()
    meas.rail.position = depth
    meas.t_ns = time.time_ns()
    return Snapshot(meas=meas, tip=TipEstimate(0.0, 0.0, depth, 0.0, 0.0, "encoders"),
                    out=ControlOutput(0.0, 0.0, "idle", 0.0), state=DeviceState.IDLE, reason="",
                    reason_code=ReasonCode.NONE, target_depth_m=None, overruns=0, missed_can_cycles=0)


def test_telemetry_is_latest_wins_never_drops_events_and_waits_for_the_gate() -> None:
    from device.supervisor import Supervisor

    sup = Supervisor(max_depth_m=0.1)
    node, gate = _Node(), RealtimeGate()
    telemetry = ThreadedTelemetry(TelemetryBuilder(node, sup, controller="pid", period_s=0.002, phases=PhaseLog()),
                                  gate)
    gate.close()  # the control thread is in a tick: nothing is published meanwhile
    telemetry.start()
    for k in range(5):
        sup.note(EventKind.INFO, f"event {k}")
        telemetry.offer(_snapshot(0.001 * k))
    time.sleep(0.02)
    assert node.published == []
    gate.open()
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline and not any(t is Topic.STATE for t, _m in node.published):
        time.sleep(0.005)
    telemetry.close()
    events = [m.detail for t, m in node.published if t is Topic.EVENTS]
    states = [m for t, m in node.published if t is Topic.STATE]
    assert events == [f"event {k}" for k in range(5)]  # every event, in order
    assert len(states) == 1 and states[0].depth_m == pytest.approx(0.004)  # only the newest period
    assert states[0].telemetry_dropped == 4 and telemetry.builder.dropped == 4


def _one_period_inputs(cfg: DeviceConfig) -> ControlInputs:
    """A needle 30 mm in, its path 0.36 mm off the line: the inputs of one loop period."""
    st = NeedleModel(cfg.needle).statics(0.03, 0.5)
    est = ModelState(s_m=0.03, phi_rad=0.4, m_x=3e-4 * st.phi_bar, m_y=-2e-4 * st.phi_bar,
                     guide_offset_m=(3e-4, -2e-4), bevel_force_n=0.15, axial_force_n=0.5)
    return ControlInputs(depth_m=0.03, target_depth_m=0.08, tip_x_m=0, tip_y_m=0, slope_x=0, slope_y=0,
                         phi_rad=0.4, dt_s=cfg.loop.period_s, model=est)


def test_a_delayed_plan_takes_effect_exactly_delay_periods_after_its_state() -> None:
    cfg = CONFIG.model_copy(update={"mpc": CONFIG.mpc.model_copy(update={"solve_delay_s": 0.01})})
    inline = NonlinearMpc(cfg)
    gate = RealtimeGate()
    worker = SolveWorker(gate).start()
    try:
        threaded = NonlinearMpc(cfg, worker=worker)
        inputs = _one_period_inputs(cfg)
        outs_inline, outs_threaded = [], []
        for _ in range(8):
            outs_inline.append(inline.step(inputs))
            time.sleep(0.01)  # the worker has long finished by the time the plan is due
            outs_threaded.append(threaded.step(inputs))
    finally:
        worker.close()
    for outs in (outs_inline, outs_threaded):
        assert [o.iterations for o in outs] == [0, 0, 0, 0, 0, 1, 0, 0]  # due at period 1 + 5
        assert all(o.insertion_velocity_m_s == 0.0 for o in outs[:5])  # at rest until the first plan
        assert outs[5].insertion_velocity_m_s > 0.0
    assert outs_threaded[5].insertion_velocity_m_s == outs_inline[5].insertion_velocity_m_s
    assert outs_threaded[5].rotation_velocity_rad_s == outs_inline[5].rotation_velocity_rad_s


def test_a_solve_that_is_not_done_an_mpc_period_after_it_was_due_fails_the_controller() -> None:
    cfg = CONFIG.model_copy(update={"mpc": CONFIG.mpc.model_copy(update={"solve_delay_s": 0.01})})
    gate = RealtimeGate()
    worker = SolveWorker(gate)  # never started: the solve never runs
    mpc = NonlinearMpc(cfg, worker=worker)
    inputs = _one_period_inputs(cfg)
    statuses = [mpc.step(inputs).status for _ in range(40)]
    first_fail = next(i for i, s in enumerate(statuses) if s != "ok")
    assert first_fail == 5 + 25  # due at period 6, failed one MPC period (25 periods) later
    assert "not done" in statuses[first_fail] and mpc.late_solves == 1


def test_the_gate_holds_a_helper_back_only_while_closed() -> None:
    gate, ran = RealtimeGate(), threading.Event()
    gate.close()
    t = threading.Thread(target=lambda: (gate.wait(), ran.set()))
    t.start()
    assert not ran.wait(0.02)
    gate.open()
    assert ran.wait(1.0)
    t.join()


def test_target_reached_is_decided_from_the_encoder_depth() -> None:
    from bench.lockstep import LockstepRig

    rig = LockstepRig(load_scenario("paper"), "pid", 0.02, seed=0)
    try:
        rig.arm()
        rig.sup.handle_command(CommandKind.INSERT, target_depth_m=0.02, issuer="test")
        while rig.sup.state is DeviceState.INSERTING:
            rig.loop.tick()
        assert rig.sup.state is DeviceState.TARGET_REACHED
        assert "(encoder)" in rig.sup.view().reason
        assert rig.hw.plant.st.s >= 0.02 - CONFIG.pid.depth_tolerance_m - 1e-6  # the rail is really there
    finally:
        rig.close()


def test_a_period_reports_the_state_it_commanded_in_not_one_another_thread_set_after() -> None:
    """A HOLD another thread sets while a period is commanding (the monitor's token gone) is the next
    period's: the period that commanded the insertion reports INSERTING, the next reports HOLD and
    commands zero speed. (A status that said HOLD while its period still drove the rail showed the
    rail moving a period after HOLD.)"""
    from bench.lockstep import LockstepRig

    rig = LockstepRig(load_scenario("paper"), "pid", 0.02, seed=0)
    try:
        rig.arm()
        rig.sup.handle_command(CommandKind.INSERT, target_depth_m=0.02, issuer="test")
        while rig.hw.plant.st.s < 0.005:
            rig.loop.tick()
        master, loop = rig.loop._master, rig.loop  # noqa: SLF001
        commanded_m_s: list[float] = []  # the rail's speed each period commanded
        offered: list[DeviceState] = []
        command, offer = master.command, loop._telemetry.offer  # noqa: SLF001

        def commanding(**kw: object) -> None:
            if not commanded_m_s:  # the first period: the monitor is lost as its command goes out
                rig.sup.hold("no monitoring station", ReasonCode.MONITOR_LOST)
            commanded_m_s.append(kw["rail"].velocity)  # type: ignore[attr-defined]
            command(**kw)

        def offering(snap: Snapshot) -> None:
            offered.append(snap.state)
            offer(snap)

        master.command = commanding
        loop._telemetry.offer = offering  # noqa: SLF001
        loop.tick()
        loop.tick()
        assert commanded_m_s[0] > 1e-3 and commanded_m_s[1] == 0.0  # the first drove the rail, the second not
        assert offered == [DeviceState.INSERTING, DeviceState.HOLD]
    finally:
        rig.close()


def test_the_loops_readiness_names_what_would_make_an_arm_fail() -> None:
    """The interlock's judge (``ControlLoop.readiness``): a loop that has not run its window yet, late
    periods or incomplete CAN cycles beyond the allowed share of it, the last cycle incomplete, a silent
    node; and a late period or a missed PDO now and then is no objection."""
    from bench.lockstep import LockstepRig

    rig = LockstepRig(load_scenario("paper"), "pid", 0.02, seed=0)
    try:
        loop, c, safety = rig.loop, rig.loop.counters, rig.config.safety
        window = round(safety.interlock_window_s / rig.config.loop.period_s)
        allowed = math.floor(safety.interlock_max_share * window)
        share = f"(at most {safety.interlock_max_share:.0%} may)"
        assert loop.readiness() == f"the control loop has run 0 periods, {window} are needed to judge its timing"
        for _ in range(window):
            loop.tick()
        assert loop.readiness() is None
        rows = loop.phases.rows
        end = loop.phases.count % len(rows)
        rows[end - allowed:end, -1] = 1.0  # as many late periods as the window allows: still ready
        assert loop.readiness() is None
        rows[end - allowed - 1, -1] = 1.0
        assert loop.readiness() == f"{allowed + 1} of the last {window} control periods ended late {share}"
        for _ in range(window):  # the late periods slide out of the window
            loop.tick()
        assert loop.readiness() is None
        c.missed_streak = 1  # the last cycle short of a PDO: refused however clean the rest
        assert loop.readiness() == "the last CAN cycle was incomplete (0 since the start)"
        c.missed_streak = 0
        c.incomplete_ticks.extend(range(c.ticks - window + 1, c.ticks - window + 1 + allowed))  # allowed: ready
        assert loop.readiness() is None
        c.incomplete_ticks.append(c.ticks - 1)
        assert loop.readiness() == f"{allowed + 1} of the last {window} CAN cycles were incomplete {share}"
        loop.tick()  # the oldest of them leaves the window
        assert loop.readiness() is None
        rig.loop._master.heartbeat_at[cf.RAIL_NODE] -= 2 * safety.node_heartbeat_timeout_s  # noqa: SLF001
        assert loop.readiness() == "no heartbeat from rail drive"
        loop.ended.set()
        assert loop.readiness() == "the control loop has stopped"
    finally:
        rig.close()


def _tick_the_interlock_window(rig: LockstepRig) -> None:
    """As many periods as the start interlock judges (``safety.interlock_window_s``) on a lockstep rig."""
    for _ in range(round(rig.config.safety.interlock_window_s / rig.config.loop.period_s)):
        rig.loop.tick()


def test_the_interlock_refuses_a_start_with_the_tracker_silent_or_gated_and_the_warm_up_does_not_wait_for_it() -> None:
    """Without a fused tracker fix in ``estimator.max_imaging_gap_s`` the tip would be steered on the model
    alone: readiness names a silent tracker, one whose fixes all disagree (gated), one whose fixes were
    refused on their time stamps (a clock out of step), and a filter just reset for a new needle that
    waits for its first fix; the warm-up judges the loop's timing only (a station
    may see the device while its imaging starts); a robot without a tracker turns the check off
    (``safety.start_requires_imaging``)."""
    from bench.lockstep import LockstepRig
    from device.config import load_config

    gap_s = load_config().estimator.max_imaging_gap_s
    with_tracker = LockstepRig(load_scenario("paper"), "pid", 0.02, seed=0)
    try:
        _tick_the_interlock_window(with_tracker)
        assert with_tracker.loop.last_tip is not None and with_tracker.loop.last_tip.source == "imaging"
        assert with_tracker.loop.readiness() is None
        with_tracker.estimator.reset()  # a new needle at the skin: the old track's fixes are forgotten
        with_tracker.loop.tick()
        assert with_tracker.loop.imaging_readiness() == ("waiting for the tracker's first fix since the "
                                                         "needle-state filter's reset (a new needle)")
        for _ in range(round(0.1 / with_tracker.config.loop.period_s)):  # the tracker's next fix (50 Hz)
            with_tracker.loop.tick()
        assert with_tracker.loop.readiness() is None
    finally:
        with_tracker.close()
    blind = LockstepRig(load_scenario("paper", {"imaging.rate_hz": 0.0}), "pid", 0.02, seed=0)
    try:
        loop = blind.loop
        first = loop.readiness()  # the window is judged first
        assert first is not None and first == loop.timing_readiness()
        _tick_the_interlock_window(blind)
        assert loop.timing_readiness() is None
        silent = f"no tracker fix fused in the last {gap_s:g} s: the tracker is silent"
        assert loop.readiness() == silent
        blind.estimator.on_imaging_refused("fix stamped 1.000 s ahead of this clock")  # as the node refuses one
        loop.tick()
        assert loop.readiness() == (f"no tracker fix fused in the last {gap_s:g} s: its fixes are refused on their "
                                    "time stamps, the last fix stamped 1.000 s ahead of this clock (is the "
                                    "imager's clock in step with the robot's?)")
        for _ in range(round(gap_s / blind.config.loop.period_s) + 1):  # no refusal in the gap: silent again
            loop.tick()
        assert loop.readiness() == silent
        blind.estimator.on_imaging_refused("fix captured 0.700 s ago")
        blind.estimator.reset()  # a new needle: the old track's refusals are not this one's
        loop.tick()
        assert "refused" not in (loop.readiness() or "")
        _tick_the_interlock_window(blind)
        needed = math.ceil(blind.config.loop.warmup_s / blind.config.loop.period_s)
        loop.counters.on_time_streak = needed
        assert loop.wait_warm(threading.Event())  # warm: the loop keeps time, whatever the tracker
        for _ in range(2):  # two fixes 4 mm beside the needle at the skin: gated
            blind.estimator.on_imaging(0.004, 0.0, 0.0, blind.hw.plant.st.time_s)
            loop.tick()
        assert blind.estimator.gated_in_row == 2
        assert loop.readiness() == (f"no tracker fix fused in the last {gap_s:g} s: 2 in a row disagreed with "
                                    "the model and were gated")
    finally:
        blind.close()
    config = load_config(overrides={"safety.start_requires_imaging": False})
    without = LockstepRig(load_scenario("paper", {"imaging.rate_hz": 0.0}), "pid", 0.02, seed=0, device_config=config)
    try:
        _tick_the_interlock_window(without)
        assert without.loop.last_tip is not None and without.loop.last_tip.source == "encoders"
        assert without.loop.readiness() is None
    finally:
        without.close()


def test_a_window_longer_than_the_phase_log_judges_late_periods_by_their_share_of_what_it_holds() -> None:
    """The phase log keeps the last 1000 periods: a 4 s window at 500 Hz (2000 periods) judges the late
    ones over those 1000, not as a share of 2000 (which would let twice as many through)."""
    from bench.lockstep import LockstepRig
    from device.config import load_config

    config = load_config(overrides={"safety.interlock_window_s": 4.0})
    rig = LockstepRig(load_scenario("paper"), "pid", 0.02, seed=0, device_config=config)
    try:
        loop, safety = rig.loop, rig.config.safety
        window = round(safety.interlock_window_s / rig.config.loop.period_s)
        rows = loop.phases.rows
        assert window > len(rows)
        for _ in range(window):
            loop.tick()
        assert loop.readiness() is None
        late = math.floor(safety.interlock_max_share * len(rows)) + 1  # over the share of the 1000 held
        rows[:late, -1] = 1.0
        assert loop.readiness() == (f"{late} of the last {len(rows)} control periods ended late (at most "
                                    f"{safety.interlock_max_share:.0%} may)")
    finally:
        rig.close()


def test_the_device_is_warm_once_its_loop_kept_warmup_s_of_periods_on_time() -> None:
    """The start announces the device (stations may arm it) only once its loop keeps its period: at 1
    kHz 144 of the first 255 periods ran late, and a station that armed at once saw it FAULT."""
    from bench.lockstep import LockstepRig

    rig = LockstepRig(load_scenario("paper"), "pid", 0.02, seed=0)
    try:
        loop, c, cfg = rig.loop, rig.loop.counters, rig.config.loop
        period = cfg.period_s
        for _ in range(round(rig.config.safety.interlock_window_s / period)):  # the interlock's window: ready
            loop.tick()
        assert loop.readiness() is None
        loop._clock = time.monotonic  # noqa: SLF001 - the host's clock here: the rig's stands still
        loop._wait_next(time.monotonic() - 2 * period, period)  # noqa: SLF001 - a deadline already past: late
        assert (c.on_time_streak, c.overrun_streak) == (0, 1)
        for _ in range(3):
            loop._wait_next(time.monotonic() - period + 1e-4, period)  # noqa: SLF001 - 0.1 ms of slack: on time
        assert (c.on_time_streak, c.overrun_streak) == (3, 0)
        needed = math.ceil(cfg.warmup_s / period)
        stop = threading.Event()
        c.on_time_streak = needed - 1
        assert not loop.wait_warm(stop, clock=iter([0.0, 0.0, cfg.warmup_timeout_s]).__next__)  # timed out
        c.on_time_streak, c.missed_streak = needed, 1  # on time, but the interlock objects: not warm either
        assert not loop.wait_warm(stop, clock=iter([0.0, 0.0, cfg.warmup_timeout_s]).__next__)
        c.on_time_streak, c.missed_streak = needed - 1, 0
        threading.Timer(0.05, lambda: setattr(c, "on_time_streak", needed)).start()
        t0 = time.monotonic()
        assert loop.wait_warm(stop)
        assert 0.04 <= time.monotonic() - t0 < 1.0
        c.on_time_streak = 0
        loop.ended.set()
        assert not loop.wait_warm(stop)  # a loop that ended (a bus failure) is never warm: the start goes on
        loop.ended.clear()
        stop.set()
        assert not loop.wait_warm(stop)  # a stop during the warm-up ends it
    finally:
        rig.close()


def _numpy_predict(est: NeedleEstimator, st: object, s: float, dt: float, c: float, sn: float, fb_eff: float,
                   cutting: bool) -> None:
    """The filter's prediction as it was in numpy (the reference the compiled kernel must reproduce)."""
    n, cfg, length = est.n, est._cfg, est.model.length_m  # noqa: SLF001
    ds = 0.0 if est._s_prev is None else s - est._s_prev  # noqa: SLF001
    est._s_prev = s  # noqa: SLF001
    d_cut = max(0.0, s - est._s_cut) if cutting else 0.0  # noqa: SLF001
    est._s_cut = max(est._s_cut, s)  # noqa: SLF001
    if ds == 0.0 and dt == 0.0:
        return
    f = np.eye(est.dim)
    tau = est._needle.tissue_relaxation_s  # noqa: SLF001
    for plane, direction in ((0, c), (1, sn)):
        base = 0 if plane == 0 else n + 2
        m_rows, m0, m1, _g = est._select[plane]  # noqa: SLF001
        q = est._q_rows(st, plane, direction, fb_eff)  # noqa: SLF001
        p_new = st.phi_l @ q if d_cut > 0 else st.phi_l @ st.gram_inv @ m_rows
        f[base:base + n] += ds * (np.outer(st.phi_l, p_new) - st.advect @ m_rows) + (dt / tau) * (st.gram @ q - m_rows)
        f[base + n] += ds * p_new + (dt / tau) * (st.phi_bar @ q - m0)
        f[base + n + 1] += ds * (length * p_new - m0) + (dt / tau) * (st.phi_bar1 @ q - m1)
    est.z = f @ est.z
    q_noise = np.zeros((est.dim, est.dim))
    if d_cut > 0:
        w = np.concatenate([st.phi_l, [1.0, length]])
        for base in (0, n + 2):
            sl = slice(base, base + n + 2)
            q_noise[sl, sl] += (cfg.path_noise_per_m * d_cut) * np.outer(w, w) * d_cut
    ib, walk = est._ibias, cfg.ft_bias_walk_n_per_sqrt_s**2 * dt  # noqa: SLF001
    for i, scale in enumerate((1.0, 1.0, 1e-6, 1e-6)):
        q_noise[ib + i, ib + i] += walk * scale
    q_noise[est._ib, est._ib] += 1e-4 * d_cut  # noqa: SLF001
    est.P = f @ est.P @ f.T + q_noise


def test_the_compiled_filter_prediction_reproduces_the_numpy_formulation() -> None:
    from bench.lockstep import LockstepRig

    runs = []
    for compiled in (True, False):
        rig = LockstepRig(load_scenario("realistic"), "pid", 0.05, seed=3)
        if not compiled:
            rig.estimator._predict = lambda *a, est=rig.estimator: _numpy_predict(est, *a)  # noqa: SLF001
        trace = []
        try:
            rig.arm()
            rig.sup.handle_command(CommandKind.INSERT, target_depth_m=0.05, issuer="test")
            while rig.sup.state is DeviceState.INSERTING:
                rig.loop.tick()
                trace.append(np.concatenate([rig.estimator.z, np.diag(rig.estimator.P)]))
        finally:
            rig.close()
        runs.append(np.array(trace))
    compiled_run, numpy_run = runs
    assert compiled_run.shape == numpy_run.shape and len(compiled_run) > 2000
    scale = np.abs(numpy_run).max(axis=0) + 1e-30
    assert np.max(np.abs(compiled_run - numpy_run) / scale) < 1e-9  # the same filter, to rounding


def test_a_reset_never_waits_for_a_running_solve_and_its_buffers_are_cleared_only_after_it() -> None:
    cfg = CONFIG.model_copy(update={"mpc": CONFIG.mpc.model_copy(update={"solve_delay_s": 0.01})})
    gate = RealtimeGate()
    gate.close()  # the loop is in a tick: the worker holds its solve at the gate
    worker = SolveWorker(gate).start()
    try:
        mpc = NonlinearMpc(cfg, worker=worker)
        inputs = _one_period_inputs(cfg)
        assert mpc.step(inputs).status == "ok"  # submitted; the worker waits at the closed gate
        t0 = time.perf_counter()
        mpc.reset()
        assert time.perf_counter() - t0 < 0.005  # the control thread is not held
        assert mpc.step(inputs).status == "ok"  # at rest while the dropped solve is out
        gate.open()
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline and mpc._abandoned is not None and not mpc._abandoned.done:  # noqa: SLF001
            time.sleep(0.005)
        outs = []
        for _ in range(8):
            outs.append(mpc.step(inputs))
            time.sleep(0.01)  # a period's worth of time for the worker
        assert all(o.status == "ok" for o in outs) and any(o.iterations == 1 for o in outs)  # a fresh plan came
    finally:
        worker.close()


def test_a_solves_waits_at_the_gate_are_reported_apart_from_its_time_and_its_cpu_time() -> None:
    cfg = CONFIG.model_copy(update={"mpc": CONFIG.mpc.model_copy(update={"solve_delay_s": 0.01})})
    gate = RealtimeGate()
    worker = SolveWorker(gate).start()
    try:
        mpc = NonlinearMpc(cfg, worker=worker)
        solver, call = mpc.solver, mpc.solver.run

        def a_tick_begins_meanwhile() -> None:  # the loop closes the gate for 30 ms while the C runs
            gate.close()
            threading.Timer(0.03, gate.open).start()
            call()

        solver.run = a_tick_begins_meanwhile  # type: ignore[method-assign]
        inputs = _one_period_inputs(cfg)
        solved = []
        for _ in range(20):
            out = mpc.step(inputs)
            if out.iterations == 1:
                solved.append(out)
                break
            time.sleep(0.01)
        assert solved, "no solve came back"
        out = solved[0]
        assert out.status == "ok" and 0.025 < out.gate_wait_s < 0.5
        assert out.compute_time_s < out.gate_wait_s  # the step's own time leaves the wait out
        assert out.compute_cpu_s is not None and 0.0 < out.compute_cpu_s <= out.compute_time_s + 1e-3
    finally:
        worker.close()


def test_a_solve_dropped_by_reset_that_never_ends_fails_the_controller() -> None:
    cfg = CONFIG.model_copy(update={"mpc": CONFIG.mpc.model_copy(update={"solve_delay_s": 0.01})})
    worker = SolveWorker(RealtimeGate())  # never started: the submitted solve never runs
    mpc = NonlinearMpc(cfg, worker=worker)
    inputs = _one_period_inputs(cfg)
    mpc.step(inputs)
    mpc.reset()
    statuses = [mpc.step(inputs).status for _ in range(30)]
    assert statuses[:25] == ["ok"] * 25 and statuses[25].startswith("failed: a dropped MPC solve")


class _HeldBus(can.BusABC):
    """A bus whose frames are already waiting when the master reads: as after its thread was held."""

    def __init__(self, frames: list[can.Message]) -> None:
        self._frames = list(frames)
        self.channel_info = "held"
        super().__init__(channel="held")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        pass

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return (self._frames.pop(0) if self._frames else None), False


def _tpdo_burst(stamp: float, counter: int) -> list[can.Message]:
    from protocol import can_frames as cf

    frames = []
    for node in cf.DRIVE_NODES:
        frames.append(can.Message(arbitration_id=cf.tpdo1_id(node), data=cf.pack_drive_tpdo1(0x27, 0, 0.0),
                                  timestamp=stamp, is_extended_id=False))
        frames.append(can.Message(arbitration_id=cf.tpdo2_id(node), data=cf.pack_drive_tpdo2(0, 9, counter),
                                  timestamp=stamp, is_extended_id=False))
    for make in (cf.tpdo1_id, cf.tpdo2_id):
        frames.append(can.Message(arbitration_id=make(cf.FT_NODE), data=cf.pack_ft_tpdo(
            (0.0, 0.0, 0.0), cf.FT_FORCE_N_PER_COUNT, 0, counter), timestamp=stamp, is_extended_id=False))
    return frames


@pytest.mark.parametrize(("late_by_s", "complete"), [(-0.001, True), (0.002, False)])
def test_a_master_held_past_the_deadline_counts_the_pdos_the_bus_stamped_in_time(late_by_s: float,
                                                                                complete: bool) -> None:
    from device.canbus import CanMaster
    from device.config import CanConfig

    period = 0.01
    t_sync_wall = time.time()
    deadline_wall = t_sync_wall + 0.6 * period
    clock = iter([0.0, 1.0, 1.0, 1.0])  # SYNC at 0; then the thread resumes long past the deadline
    bus = _HeldBus(_tpdo_burst(deadline_wall + late_by_s, counter=1))
    master = CanMaster(CanConfig(interface="virtual"), period_s=period, bus=bus, wait_clock=lambda: next(clock))
    meas = master.cycle()
    assert meas.complete is complete  # in time on the bus: the nodes were fine; after it: they were late
    assert meas.rail.statusword == 0x27  # the frames were applied either way (they are the newest values)


_KERNEL_TYPES_PROBE = """
import logging
logging.getLogger("device").setLevel(logging.ERROR)
from device import filter_kernels as fk
from bench.lockstep import run_once
from sim.scenario import load_scenario
fk.warm_up()
warm = {k: set(getattr(fk, k).signatures) for k in ("predict", "kalman")}
run_once(load_scenario("realistic"), "mpc", 0.02, 0)
for k in warm:
    for sig in set(getattr(fk, k).signatures) - warm[k]:
        print(k, [str(t) for t in sig])
"""


def test_the_loop_calls_the_filter_kernels_only_with_the_types_they_were_warmed_up_with() -> None:
    """numba compiles a kernel anew for every new set of argument types (a read-only array is one). In
    the loop that is a compile in the first period with the GIL held: about a second on a checkout
    without numba's cache. CI's first test once stalled the device that long after ARM, the drives'
    heartbeat timed out and they faulted; the model's shared maps had been made read-only. Checked in
    a fresh process, as the device starts: warm-up, then a real insertion, and no new signature."""
    done = subprocess.run([sys.executable, "-c", _KERNEL_TYPES_PROBE], capture_output=True, text=True, timeout=300,
                          check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout == "", done.stdout


@pytest.mark.parametrize(("stolen_s", "results", "runs"), [
    (0.0, [False, True], 1),  # failed with nothing stolen: not run again
    (10.0, [False, True, False], 2),  # stolen from, then passed: stops there
    (10.0, [True], 1),
])
def test_a_stack_run_is_repeated_only_while_the_host_steals_from_it(monkeypatch: pytest.MonkeyPatch, stolen_s: float,
                                                                     results: list[bool], runs: int) -> None:
    steal = [0.0]

    def run(k: int) -> bool:
        steal[0] += stolen_s  # seconds of the vCPUs taken during the run (a run lasts milliseconds)
        return results[k]

    monkeypatch.setattr(conftest, "host_steal_s", lambda: steal[0])
    monkeypatch.setattr(conftest, "QUIET_WAIT_S", 0.0)
    last, attempts = conftest.unless_stolen(run, lambda ok: ok, lambda ok: True)  # every failure a deadline's
    assert len(attempts) == runs and last is results[runs - 1]
    assert all(a.steal_share > conftest.STEAL_RETRY_SHARE for a in attempts) == (stolen_s > 0)


@pytest.mark.parametrize(("burst_s", "runs"), [(0.06, 2), (0.03, 1)])
def test_a_burst_of_steal_makes_a_run_that_missed_a_deadline_run_again_however_small_its_share(
        monkeypatch: pytest.MonkeyPatch, burst_s: float, runs: int) -> None:
    """A burst the stack's 96 ms CAN watchdog cannot ride out is stolen from the run, even when the run's
    average share is far below ``STEAL_RETRY_SHARE``: run again. A smaller one is not."""
    steal = [0.0]

    def run(k: int) -> bool:
        time.sleep(1.0)
        if k == 0:
            steal[0] += burst_s  # at once: within one sampling of the window
        time.sleep(1.0)
        return k > 0

    monkeypatch.setattr(conftest, "host_steal_s", lambda: steal[0])
    monkeypatch.setattr(conftest, "QUIET_WAIT_S", 0.0)
    last, attempts = conftest.unless_stolen(run, lambda ok: ok, lambda ok: True)
    assert len(attempts) == runs and last is (runs > 1)
    first = attempts[0]
    assert first.steal_share < conftest.STEAL_RETRY_SHARE and first.steal_burst_s == pytest.approx(burst_s)
    assert first.stolen == (burst_s >= conftest.STEAL_BURST_S)


@pytest.mark.parametrize("raises", [False, True])
def test_a_stack_stolen_from_in_every_attempt_has_no_verdict_and_says_so(monkeypatch: pytest.MonkeyPatch,
                                                                          raises: bool) -> None:
    steal, ran = [0.0], []

    def run(k: int) -> bool:
        steal[0] += 10.0
        ran.append(k)
        if raises:
            raise TimeoutError(f"timed out waiting for ARMED ({k})")
        return False

    monkeypatch.setattr(conftest, "host_steal_s", lambda: steal[0])
    monkeypatch.setattr(conftest, "QUIET_WAIT_S", 0.0)
    with pytest.raises(pytest.xfail.Exception, match="no verdict") as info:
        conftest.unless_stolen(run, lambda ok: ok, lambda ok: True)
    assert ran == list(range(conftest.STEAL_ATTEMPTS)) and str(info.value).count("% steal") == conftest.STEAL_ATTEMPTS


def test_a_stack_run_that_raised_with_nothing_stolen_fails_at_once_naming_the_attempt(
        monkeypatch: pytest.MonkeyPatch) -> None:
    ran = []

    def run(k: int) -> bool:
        ran.append(k)
        raise TimeoutError("timed out waiting for ARMED")

    monkeypatch.setattr(conftest, "host_steal_s", lambda: 0.0)
    with pytest.raises(TimeoutError, match=r"ARMED \(attempts: raised .* at 0.0% steal, at most 0 ms in 0.25 s\)"):
        conftest.unless_stolen(run, lambda ok: ok, lambda ok: True)
    assert ran == [0]


def test_a_stack_run_that_failed_otherwise_than_on_a_deadline_fails_at_once_however_much_was_stolen(
        monkeypatch: pytest.MonkeyPatch) -> None:
    steal, ran = [0.0], []

    def wrong(k: int) -> str:
        steal[0] += 10.0
        ran.append(k)
        return "reached the target 2 mm off"

    def asserts(k: int) -> str:
        steal[0] += 10.0
        ran.append(k)
        raise AssertionError("a key missing from the recording")

    monkeypatch.setattr(conftest, "host_steal_s", lambda: steal[0])
    monkeypatch.setattr(conftest, "QUIET_WAIT_S", 0.0)
    last, attempts = conftest.unless_stolen(wrong, lambda r: r == "ok", lambda r: "late" in r)
    assert last == "reached the target 2 mm off" and len(attempts) == 1
    with pytest.raises(AssertionError, match="a key missing"):
        conftest.unless_stolen(asserts, lambda r: r == "ok", lambda r: True)
    assert ran == [0, 0]


def test_an_attempt_names_a_long_result_by_its_start_and_length_only() -> None:
    """A soak's result holds every solve time; an xfail naming three attempts printed kilobytes each."""
    solve_times = [0.000271] * 2000
    long = conftest.Attempt(result=solve_times, steal_share=0.031, steal_burst_s=0.06)
    text = str(long)
    assert len(text) < conftest.ATTEMPT_RESULT_CHARS + 120
    assert text.startswith("[0.000271, 0.000271") and f"({len(repr(solve_times))} characters)" in text
    assert text.endswith("at 3.1% steal, at most 60 ms in 0.25 s")
    assert str(conftest.Attempt(result="late 12 of 100", steal_share=0.0)) == (
        "'late 12 of 100' at 0.0% steal, at most 0 ms in 0.25 s")


def test_a_start_the_interlock_still_refuses_when_the_wait_ends_is_a_wait_that_timed_out(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """conftest.accepted: an arm still refused as not ready is a TimeoutError (unless_stolen may retry
    it), one refused otherwise is not accepted (the test's assertion fails at once)."""
    from monitor.operator import CommandResult
    from protocol.messages import NOT_READY, Command, CommandAck, CommandKind, DeviceState

    cmd = Command(robot_id="r1", seq=0, t_ns=1, command=CommandKind.ARM, command_id="c1", issuer="s1")

    def result(accepted: bool, detail: str) -> CommandResult:
        ack = CommandAck(robot_id="r1", seq=0, t_ns=2, command_id="c1", command=CommandKind.ARM, accepted=accepted,
                         state=DeviceState.IDLE, detail=detail, drives_stopped=False)
        return CommandResult(cmd, ack, 0.001, "query")

    assert conftest.accepted(result(True, "armed"))
    assert not conftest.accepted(result(False, "refused: the target is beyond limits.max_depth_m"))
    late = f"arm refused: {NOT_READY}: 662 of the last 1000 control periods ended late (at most 5% may)"
    with pytest.raises(TimeoutError, match=r"still refused after 10 s: arm -> r1: REFUSED.*periods ended late") as e:
        conftest.accepted(result(False, late))
    assert e.value.timing
    with pytest.raises(conftest.NotReadyTimeout) as e:
        conftest.accepted(result(False, f"arm refused: {NOT_READY}: no heartbeat from F/T sensor"))
    assert not e.value.timing  # a silent node is no verdict on the host
    assert conftest.timing_refusal("9 of the last 100 CAN cycles were incomplete (at most 5% may)")
    assert not conftest.timing_refusal(None) and not conftest.timing_refusal("no tracker fix fused in the last 0.5 s")
    # unless_stolen raises the last attempt's error again, with the attempts named and what it carries
    monkeypatch.setattr(conftest, "host_steal_s", lambda: 0.0)  # a quiet host: one attempt
    with pytest.raises(conftest.NotReadyTimeout, match=r"\(attempts: raised") as e:
        conftest.unless_stolen(lambda _k: conftest.accepted(result(False, late)), lambda _r: True, lambda _r: False)
    assert e.value.timing


def test_a_stack_start_refused_for_its_timing_is_no_verdict_only_while_stolen_from(
        monkeypatch: pytest.MonkeyPatch) -> None:
    late = conftest.NotReadyTimeout("still refused after 10 s: ... control periods ended late", timing=True)
    clock = iter(range(0, 10**6, 5))  # 5 s of steal per call: the host stole everything
    monkeypatch.setattr(conftest, "host_steal_s", lambda: float(next(clock)))
    with pytest.raises(pytest.xfail.Exception, match="no verdict: the start: still refused"):
        with conftest.no_verdict_if_stolen("the start"):
            raise late
    with pytest.raises(conftest.NotReadyTimeout):  # a silent node: no verdict on the host
        with conftest.no_verdict_if_stolen("the start"):
            raise conftest.NotReadyTimeout("no heartbeat from F/T sensor", timing=False)
    monkeypatch.setattr(conftest, "host_steal_s", lambda: 0.0)  # a quiet host: the refusal fails the test
    with pytest.raises(conftest.NotReadyTimeout):
        with conftest.no_verdict_if_stolen("the start"):
            raise late


def test_a_host_deadlines_test_refused_for_its_timing_while_stolen_from_has_no_verdict(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    late = conftest.NotReadyTimeout("still refused after 10 s: ... control periods ended late", timing=True)
    node = conftest.NotReadyTimeout("still refused after 10 s: ... no heartbeat from F/T sensor", timing=False)
    item = types.SimpleNamespace(stash=pytest.Stash(), funcargs={"tmp_path": tmp_path})
    item.stash[conftest._HOST_WATCH] = conftest.StealWatch(steal0_s=0.0, t0=time.monotonic() - 60.0)
    monkeypatch.setattr(conftest, "host_steal_s", lambda: 10.0)  # 8 % of two vCPUs over the minute
    why = conftest.no_verdict(item, late)  # type: ignore[arg-type]
    assert why is not None and "the start interlock refused for the device's timing" in why
    assert conftest.no_verdict(item, node) is None  # type: ignore[arg-type]
    assert conftest.no_verdict(item, AssertionError("wrong tip")) is None  # type: ignore[arg-type]
    monkeypatch.setattr(conftest, "host_steal_s", lambda: 0.0)  # no steal: the refusal is a failure
    assert conftest.no_verdict(item, late) is None  # type: ignore[arg-type]


@pytest.mark.parametrize(("steal_s", "burst_s", "line", "verdict"), [
    (10.0, 0.0, "state INSERTING -> FAULT [OVERRUN_STREAK] (10 control periods in a row ended late)", False),
    (0.0, 0.06, "state ARMED -> FAULT [CAN_TIMEOUT] (no PDO 0x181 for 10 periods)", False),  # a burst
    (0.0, 0.0, "state INSERTING -> FAULT [OVERRUN_STREAK] (10 control periods in a row ended late)", True),
    (10.0, 0.06, "state INSERTING -> FAULT [LIMIT_LATERAL] (tip 5.2 mm off the line)", True),  # not a deadline
    (10.0, 0.06, "state INSERTING -> HOLD [MONITOR_LOST] (no monitor)", True),  # the first safe state is no FAULT
])
def test_a_host_deadlines_test_has_no_verdict_only_when_a_device_faulted_on_a_deadline_while_stolen_from(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path, steal_s: float, burst_s: float, line: str,
        verdict: bool) -> None:
    (tmp_path / "attempt").mkdir()
    (tmp_path / "attempt" / "device-r2.log").write_text(
        "2026-12-25 02:46:25,824 INFO device.supervisor: state ARMED -> INSERTING [OPERATOR] (insert to 50 mm)\n"
        f"2026-12-25 02:46:26,773 WARNING device.supervisor: {line}\n"
        "2026-12-25 02:46:27,000 WARNING device.supervisor: state FAULT -> FAULT [OVERRUN_STREAK] (late)\n")
    monkeypatch.setattr(conftest, "host_steal_s", lambda: steal_s)
    item = types.SimpleNamespace(stash=pytest.Stash(), funcargs={"tmp_path": tmp_path})
    item.stash[conftest._HOST_WATCH] = watch = conftest.StealWatch(steal0_s=0.0, t0=time.monotonic() - 60.0)
    watch.burst_s = burst_s
    why = conftest.no_verdict(item)  # type: ignore[arg-type]
    assert (why is None) == verdict, why
    if why is not None:
        assert "attempt/device-r2.log went to FAULT on a missed deadline first" in why and line.split("[")[1][:8] in why
    unmarked = types.SimpleNamespace(stash=pytest.Stash(), funcargs={"tmp_path": tmp_path})
    assert conftest.no_verdict(unmarked) is None  # type: ignore[arg-type]


_CPUINFO_TWO_PROCESSORS = """processor\t: 0
vendor_id\t: AuthenticAMD
cpu family\t: 26
model\t\t: 2
model name\t: AMD EPYC
stepping\t: 1
cpu MHz\t\t: 2596.098

processor\t: 1
vendor_id\t: AuthenticAMD
cpu family\t: 25
model\t\t: 1
model name\t: another CPU
stepping\t: 0
"""


def test_the_cpu_a_timing_figure_names_tells_apart_hosts_that_share_a_model_name(tmp_path: Path) -> None:
    from bench.stack import cache_sizes, describe_cpu

    for index, (level, kind, size) in enumerate((("1", "Data", "48K"), ("1", "Instruction", "32K"),
                                                 ("2", "Unified", "1024K"), ("3", "Unified", "32768K"))):
        folder = tmp_path / f"index{index}"
        folder.mkdir()
        for name, value in (("level", level), ("type", kind), ("size", size)):
            (folder / name).write_text(value + "\n")
    caches = cache_sizes(tmp_path)
    assert caches == {"L1": "48 KiB", "L2": "1 MiB", "L3": "32 MiB"}  # the instruction cache is not counted
    # the first processor's block; two EPYC generations both named "AMD EPYC" differ in family and caches
    assert describe_cpu(_CPUINFO_TWO_PROCESSORS, caches) == \
        "AMD EPYC (family 26 model 2 stepping 1; L2 1 MiB, L3 32 MiB)"
    assert describe_cpu("model name\t: Intel Xeon Processor\n", {}) == "Intel Xeon Processor"
    assert describe_cpu("cpu family\t: 6\n", {"L2": "4 MiB"}) == "unknown CPU (family 6; L2 4 MiB)"
