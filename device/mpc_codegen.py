"""The MPC's code generation: the prediction model, the least-squares problem and the RTI step as CasADi
Functions, generated to C and compiled once (cached by the hash of the source). The compiled step's
condensing is hand-written C (device/mpc_condense.c) around the generated stage functions; its
CasADi original here is what every build is checked against (:func:`check_compiled`).

The runtime that calls them every MPC period is device/mpc.py; the model, cost and solver are
described there. Nothing here runs in the control loop: it builds, once per process and
configuration, what the loop calls.
"""

from __future__ import annotations

import fcntl
import hashlib
import logging
import math
import os
import platform
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from device.config import DeviceConfig, MpcConfig, NeedleModelConfig
from device.errors import ControllerError
from device.needle_model import NeedleModel, Statics

logger = logging.getLogger(__name__)

#: the generated SX functions merge their common subexpressions (CasADi's ``cse``): less code to run and
#: to fetch into a cold cache, the same arithmetic
_CSE = {"cse": True}

#: a symbolic expression: the runtime's functions are SX, the graphs that call them MX
Expr = ca.SX | ca.MX

# residual scales: what counts as "one" in the cost
TIP_SCALE_M = 1e-4
FORCE_SCALE_N = 1e-2
SPEED_SCALE_M_S = 1e-3
ROTATION_SCALE_RAD_S = 1.0


def pack_maps(st: Statics) -> np.ndarray:
    """The per-depth model maps from the numpy model, in the order the generated function reads them: the
    definition of that vector, which :func:`maps_function` computes in C (tests hold the two equal)."""
    gq_b, gq_m, gq_g = st.gram @ st.q_b, st.gram @ st.q_m, st.gram @ st.q_g
    return np.concatenate([
        [st.tip_b], st.tip_m, [st.tip_g], [st.heading_b], st.heading_m, [st.heading_g],
        st.advect.ravel(), gq_b, gq_m.ravel(), gq_g,
    ])


# the table columns the maps are computed from (device/needle_model.py, GeometryTable.stacked)
MAP_COLUMNS = ("k_no_axial", "gram", "advect", "phi_g")


def _inverse_spd(a: ca.SX) -> ca.SX:
    """The inverse of a small symmetric matrix by Gauss-Jordan elimination without pivoting, unrolled into
    the generated code. The needle's stiffness under the axial force is positive definite below its
    buckling load (about 10 N at entry for the default needle), where no pivoting is needed; above it,
    up to the F/T sensor's 17 N, the result still equals numpy's pivoted inverse to 1e-9 (tests)."""
    n = a.size1()
    m = ca.horzcat(a, ca.SX.eye(n))
    rows = [m[i, :] for i in range(n)]
    for i in range(n):
        rows[i] = rows[i] / rows[i][i]
        for j in range(n):
            if j != i:
                rows[j] = rows[j] - rows[j][i] * rows[i]
    return ca.vertcat(*rows)[:, n:]


def maps_function(needle: NeedleModelConfig) -> ca.Function:
    """The per-depth model maps (:func:`pack_maps`' vector) at two depths, from the needle's table rows.

    ``maps(rows) -> P[:2 n_maps]`` with ``rows = (row at s0, row at s1, F_w)``, each row the table's
    :data:`MAP_COLUMNS` flattened row-major. It computes what ``pack_maps(model.statics(s, F_w))`` does
    (the compliance under the axial force and its products) in generated C: in numpy it cost about
    0.1 ms of the MPC step, as small operations. Equal to the numpy original within rounding
    (``tests/test_mpc.py``).
    """
    model = NeedleModel(needle)
    n = model.n
    width = 3 * n * n + n
    rows = ca.SX.sym("rows", 2 * width + 1)
    f_w = ca.fmax(rows[2 * width], 0.0)
    phi_l, dphi_l, geometric = ca.DM(model.phi_l), ca.DM(model.dphi_l), ca.DM(model.geometric)

    def row_major(vec: ca.SX) -> ca.SX:
        return ca.reshape(vec, n, n).T

    packed = []
    for r in (rows[:width], rows[width:2 * width]):
        k_no_axial, gram = row_major(r[:n * n]), row_major(r[n * n:2 * n * n])
        advect, phi_g = r[2 * n * n:3 * n * n], r[3 * n * n:]
        k_inv = _inverse_spd(k_no_axial - f_w * geometric)
        q_b, q_m, q_g = ca.mtimes(k_inv, phi_l), model.k_t * k_inv, model.k_g * ca.mtimes(k_inv, phi_g)
        packed += [ca.dot(phi_l, q_b), ca.mtimes(q_m.T, phi_l), ca.dot(phi_l, q_g),
                   ca.dot(dphi_l, q_b), ca.mtimes(q_m.T, dphi_l), ca.dot(dphi_l, q_g),
                   advect, ca.mtimes(gram, q_b), ca.vec(ca.mtimes(gram, q_m).T), ca.mtimes(gram, q_g)]
    return ca.Function("pin_mpc_maps", [rows], [ca.vertcat(*packed)], ["rows"], ["maps"], _CSE)


@dataclass(frozen=True)
class Layout:
    """Sizes and offsets of the generated function's vectors."""

    n: int
    horizon: int

    @property
    def nx(self) -> int:
        return 2 + 2 * self.n

    @property
    def nu(self) -> int:
        return 2 * self.horizon

    @property
    def ne(self) -> int:
        """Length of one stage's residuals ``e``: the tip's two, the tissue force's two planes of modes."""
        return 2 + 2 * self.n

    @property
    def n_maps(self) -> int:
        """Length of :func:`pack_maps`' vector."""
        return 4 + 4 * self.n + 2 * self.n * self.n

    # parameter vector: maps at s0, maps at s1, then the scalars below
    SCALARS = ("s0", "s1", "bevel_force", "gx", "gy", "ref_x", "ref_y", "target_depth", "v_ref", "v_prev",
               "w_prev", "lookahead", "damping", "rotation_price")

    @property
    def n_params(self) -> int:
        return 2 * self.n_maps + len(self.SCALARS)

    def scalar(self, name: str) -> int:
        return 2 * self.n_maps + self.SCALARS.index(name)


def model_functions(needle: NeedleModelConfig, mpc: MpcConfig) -> tuple[ca.Function, ca.Function, ca.Function]:
    """The MPC's prediction model: ``ode(x, u, P)``, ``out(x, u, P) -> (tip, heading, tissue force)``
    and one RK4 step ``step(x, u, P)`` over 1 / rate (P: the parameter vector of :class:`Layout`)."""
    model = NeedleModel(needle)
    n, big_n = model.n, mpc.horizon_steps
    lay = Layout(n, big_n)
    dt = 1.0 / mpc.rate_hz
    tau = needle.tissue_relaxation_s
    v_c = needle.cutting_speed_m_s
    phi_l = ca.DM(model.phi_l)

    x = ca.SX.sym("x", lay.nx)
    u = ca.SX.sym("u", 2)
    p = ca.SX.sym("p", lay.n_params)

    def unpack(vec: ca.SX) -> dict[str, ca.SX]:
        i = 0
        out = {}
        for name, size in (("tip_b", 1), ("tip_m", n), ("tip_g", 1), ("head_b", 1), ("head_m", n), ("head_g", 1),
                           ("adv", n * n), ("gq_b", n), ("gq_m", n * n), ("gq_g", n)):
            out[name] = vec[i:i + size]
            i += size
        out["adv"] = ca.reshape(out["adv"], n, n).T  # row-major in pack_maps
        out["gq_m"] = ca.reshape(out["gq_m"], n, n).T
        return out

    def scal(name: str) -> ca.SX:
        return p[lay.scalar(name)]

    s0, s1 = scal("s0"), scal("s1")
    theta = (x[0] - s0) / (s1 - s0)
    maps = unpack(p[:lay.n_maps] + theta * (p[lay.n_maps:2 * lay.n_maps] - p[:lay.n_maps]))
    fb = scal("bevel_force") * ca.tanh(ca.fmax(u[0], 0) / v_c)
    planes = ((x[2:2 + n], ca.cos(x[1]), scal("gx")), (x[2 + n:], ca.sin(x[1]), scal("gy")))
    dms, tips, heads, forces = [], [], [], []
    for m, d, g in planes:
        tip = maps["tip_b"] * fb * d + ca.dot(maps["tip_m"], m) + maps["tip_g"] * g
        head = maps["head_b"] * fb * d + ca.dot(maps["head_m"], m) + maps["head_g"] * g
        gq = maps["gq_b"] * fb * d + ca.mtimes(maps["gq_m"], m) + maps["gq_g"] * g
        dms.append(u[0] * (phi_l * tip - ca.mtimes(maps["adv"], m)) + (gq - m) / tau)
        tips.append(tip)
        heads.append(head)
        forces.append(model.k_t * (gq - m))
    ode = ca.Function("ode", [x, u, p], [ca.vertcat(u[0], u[1], *dms)])
    out = ca.Function("out", [x, u, p], [ca.vertcat(*tips), ca.vertcat(*heads), ca.vertcat(*forces)])

    k1 = ode(x, u, p)
    k2 = ode(x + dt / 2 * k1, u, p)
    k3 = ode(x + dt / 2 * k2, u, p)
    k4 = ode(x + dt * k3, u, p)
    step = ca.Function("step", [x, u, p], [x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])
    return ode, out, step


def stage_functions(needle: NeedleModelConfig, mpc: MpcConfig) -> tuple[ca.Function, ca.Function, ca.Function,
                                                                        ca.Function]:
    """The per-stage pieces of the MPC's least-squares problem, in SX (each becomes one small C function).

    ``stage(x, u, P) -> (x+, e, head, tip)``: one RK4 step, the stage's state-dependent residuals
    ``e`` (the tip against the reference at the new state, the tissue force), the heading and the tip;
    ``stage_jac(x, u, P) -> (x+, e, head, D)`` adds ``D``, the dense Jacobian of ``(x+, e, head)`` in
    ``(x, u)``; ``terminal(xN, headN, P) -> t`` is the tip at rest extrapolated to the target depth,
    and ``terminal_jac(xN, headN, P) -> (t, T)`` adds ``T``, the dense Jacobian of ``t`` in ``(xN, headN)``.
    ``u`` is physical (m/s, rad/s). The condensing (device/mpc_condense.c, and its CasADi original
    :func:`least_squares_functions`) reads the blocks of ``D`` and ``T``; :func:`split_stage_jacobian`.
    """
    n, big_n = needle.modes, mpc.horizon_steps
    lay = Layout(n, big_n)
    _ode, out, step = model_functions(needle, mpc)
    x, u, p = ca.SX.sym("x", lay.nx), ca.SX.sym("u", 2), ca.SX.sym("p", lay.n_params)

    def scal(name: str) -> ca.SX:
        return p[lay.scalar(name)]

    w_tip, w_force = math.sqrt(mpc.weight_tip), math.sqrt(mpc.weight_lateral_force)
    ref = ca.vertcat(scal("ref_x"), scal("ref_y"))
    x1 = step(x, u, p)
    tip, head, force = out(x1, u, p)
    ref_k = ref * ca.fmin(1.0, x1[0] / scal("target_depth"))
    e = ca.vertcat(w_tip * (tip - ref_k) / TIP_SCALE_M, w_force * force / FORCE_SCALE_N)
    stage = ca.Function("pin_mpc_stage", [x, u, p], [x1, e, head, tip], _CSE)
    # one Jacobian of all three outputs in (x, u): one forward sweep through the RK4 step, whose
    # sensitivities the residuals and the heading reuse (six Jacobians apart repeated that sweep: 21 000
    # instructions against 8 000 with the common subexpressions merged, in the C every solve runs 15 times)
    jac = ca.densify(ca.jacobian(ca.vertcat(x1, e, head), ca.vertcat(x, u)))
    stage_jac = ca.Function("pin_mpc_stage_jac", [x, u, p], [x1, e, head, jac], _CSE)
    # where the tip comes to rest: with the insertion stopped the bevel no longer loads it
    # (the needle keeps cutting along its loaded heading until the target, then springs back)
    xn, hn = ca.SX.sym("xN", lay.nx), ca.SX.sym("headN", 2)
    tip_rest, _head_rest, _f = out(xn, ca.DM.zeros(2), p)
    t = math.sqrt(mpc.weight_terminal) * (tip_rest + scal("lookahead") * hn - ref) / TIP_SCALE_M
    terminal = ca.Function("pin_mpc_terminal", [xn, hn, p], [t], _CSE)
    terminal_jac = ca.Function("pin_mpc_terminal_jac", [xn, hn, p],
                               [t, ca.densify(ca.jacobian(t, ca.vertcat(xn, hn)))], _CSE)
    return stage, stage_jac, terminal, terminal_jac


def split_stage_jacobian(d: ca.MX, nx: int, ne: int) -> tuple[ca.MX, ...]:
    """``A = dx+/dx``, ``B = dx+/du``, ``Ex``, ``Eu``, ``Hx``, ``Hu``: the blocks of ``stage_jac``'s ``D``."""
    rows = (slice(0, nx), slice(nx, nx + ne), slice(nx + ne, nx + ne + 2))
    return tuple(d[r, c] for r in rows for c in (slice(0, nx), slice(nx, nx + 2)))


def _input_residuals(mpc: MpcConfig, big_n: int, uu: Expr, v_ref: Expr, v_prev: Expr,
                     w_prev: Expr, price: Expr) -> list[Expr]:
    """Per stage, the residuals of the inputs alone (linear in them): speed against the depth loop's,
    the rates of both inputs, the rotation speed (its weight times ``price``, the turn budget's factor:
    device/mpc.py, ``turn_price``)."""
    sw = {k: math.sqrt(getattr(mpc, k)) for k in ("weight_speed", "weight_rate_speed", "weight_rate_rotation",
                                                  "weight_rotation")}
    res = []
    for k in range(big_n):
        v, w = uu[2 * k], uu[2 * k + 1]
        res.append(ca.vertcat(sw["weight_speed"] * (v - v_ref) / SPEED_SCALE_M_S,
                              sw["weight_rate_speed"] * (v - v_prev) / SPEED_SCALE_M_S,
                              sw["weight_rate_rotation"] * (w - w_prev) / ROTATION_SCALE_RAD_S,
                              price * sw["weight_rotation"] * w / ROTATION_SCALE_RAD_S))
        v_prev, w_prev = v, w
    return res


def _block(mat: ca.MX, k: int, nu: int) -> ca.MX:
    """``mat`` (rows x 2) placed at the input columns of stage ``k`` of a rows x nu matrix (zeros elsewhere)."""
    rows = mat.size1()
    parts = [ca.MX(rows, 2 * k)] if k else []
    parts.append(mat)
    if 2 * k + 2 < nu:
        parts.append(ca.MX(rows, nu - 2 * k - 2))
    return ca.horzcat(*parts)


def least_squares_functions(needle: NeedleModelConfig, mpc: MpcConfig, *, v_max: float,
                            w_max: float) -> tuple[ca.Function, ca.DM, ca.DM, ca.Function, ca.Function]:
    """The residuals of a plan and their Jacobian in the scaled inputs, condensed in code.

    ``lsq(x0, us, P) -> (r_u, r_m, J_m)`` with ``us`` the inputs scaled by their bounds: ``r_u`` the
    residuals of the inputs alone (stage by stage), and ``r_m`` those of the model (each stage's, then
    the terminal one) with their Jacobian ``J_m``. The inputs' Jacobian is ``J_u = J_0 + p J_w`` (both
    returned, constant) with ``p`` the scalar ``rotation_price``: ``J_w`` holds the rotation-speed
    rows, ``J_0`` the others, on disjoint rows, so the RTI step adds the constants
    ``J_0^T J_0 + p^2 J_w^T J_w`` instead of multiplying those rows out every solve.
    ``cost(x0, U, P)`` is ``(|r_u|^2 + |r_m|^2) / 2`` of a physical plan;
    ``rollout(x0, U, P) -> (tip path, depth path, cost)``. The Jacobian is
    built stage by stage from the small per-stage Jacobians (multiple-shooting sensitivities
    ``S_{k+1} = A_k S_k + B_k``, condensed), so the C holds one copy of the stage and its derivatives,
    instead of an expanded single-shooting Jacobian (10 MB of C that took minutes to compile and fell
    out of the cache between solves). ``lsq`` is the CasADi original of the compiled step's
    condensing (device/mpc_condense.c: the same sums in loops, without CasADi's sparse products,
    their patterns and work vector); the cost and the rollout are the compiled step's own.
    """
    n, big_n = needle.modes, mpc.horizon_steps
    lay = Layout(n, big_n)
    nx, nu = lay.nx, lay.nu
    stage, stage_jac, terminal, terminal_jac = stage_functions(needle, mpc)
    scale = ca.DM(np.tile([v_max, w_max], big_n))
    x0, us, p = ca.MX.sym("x0", nx), ca.MX.sym("us", nu), ca.MX.sym("P", lay.n_params)

    def scal(name: str) -> ca.MX:
        return p[lay.scalar(name)]

    uu = us * scale
    u_res = _input_residuals(mpc, big_n, uu, scal("v_ref"), scal("v_prev"), scal("w_prev"), scal("rotation_price"))
    u_jac = ca.jacobian(ca.vertcat(*u_res), us)  # linear in rotation_price alone: the residuals are linear
    res, jac = [], []
    col_scale = ca.diag(scale)
    xk, sens = x0, ca.MX(nx, nu)  # sens = dx_k / d(physical U)
    head = head_jac = None
    for k in range(big_n):
        uk = uu[2 * k:2 * k + 2]
        x1, e, head, d = stage_jac(xk, uk, p)
        a, b, ex, eu, hx, hu = split_stage_jacobian(d, nx, lay.ne)
        res.append(e)
        # the model's rows are in physical inputs until col_scale
        jac.append(ca.mtimes(ca.mtimes(ex, sens) + _block(eu, k, nu), col_scale))
        if k == big_n - 1:
            head_jac = ca.mtimes(hx, sens) + _block(hu, k, nu)
        sens = ca.mtimes(a, sens) + _block(b, k, nu)
        xk = x1
    t, tj = terminal_jac(xk, head, p)
    tx, th = tj[:, :nx], tj[:, nx:]
    res.append(t)
    jac.append(ca.mtimes(ca.mtimes(tx, sens) + ca.mtimes(th, head_jac), col_scale))
    lsq = ca.Function("pin_mpc_lsq", [x0, us, p], [ca.vertcat(*u_res), ca.vertcat(*res), ca.vertcat(*jac)],
                      ["x0", "us", "P"], ["r_u", "r_m", "J_m"])
    j_fn = ca.Function("pin_mpc_input_jacobian", [x0, us, p], [u_jac])
    priced = np.zeros(lay.n_params)
    priced[lay.scalar("rotation_price")] = 1.0
    j_0 = ca.DM(j_fn(ca.DM.zeros(nx), ca.DM.zeros(nu), ca.DM.zeros(lay.n_params)))
    j_w = ca.DM(j_fn(ca.DM.zeros(nx), ca.DM.zeros(nu), priced)) - j_0

    plan = ca.MX.sym("U", nu)
    u_res_plan = _input_residuals(mpc, big_n, plan, scal("v_ref"), scal("v_prev"), scal("w_prev"),
                                  scal("rotation_price"))
    res_plan, tips, depths = [], [], []
    xk = x0
    for k in range(big_n):
        x1, e, head, tip = stage(xk, plan[2 * k:2 * k + 2], p)
        res_plan += [u_res_plan[k], e]
        tips.append(tip)
        depths.append(x1[0])
        xk = x1
    res_plan.append(terminal(xk, head, p))
    cost_plan = 0.5 * ca.sumsqr(ca.vertcat(*res_plan))
    cost_fn = ca.Function("pin_mpc_cost", [x0, plan, p], [cost_plan], ["x0", "U", "P"], ["cost"])
    rollout = ca.Function("pin_mpc_rollout", [x0, plan, p], [ca.vertcat(*tips), ca.vertcat(*depths), cost_plan],
                          ["x0", "U", "P"], ["tip_path", "depth_path", "cost"])
    return lsq, j_0, j_w, cost_fn, rollout


def input_residuals_function(mpc: MpcConfig, lay: Layout, *, v_max: float, w_max: float) -> ca.Function:
    """``r_u(us, P)``: the residuals of the inputs alone (:func:`_input_residuals`) of the inputs scaled by
    their bounds, as one SX function (the compiled step's; the original has them inside its ``lsq``)."""
    us, p = ca.SX.sym("us", lay.nu), ca.SX.sym("P", lay.n_params)
    uu = us * ca.DM(np.tile([v_max, w_max], lay.horizon))
    res = _input_residuals(mpc, lay.horizon, uu, *(p[lay.scalar(k)] for k in ("v_ref", "v_prev", "w_prev",
                                                                            "rotation_price")))
    return ca.Function("pin_mpc_input_residuals", [us, p], [ca.vertcat(*res)], _CSE)


def build_function(needle: NeedleModelConfig, mpc: MpcConfig, *, v_max: float, w_max: float,
                   condense: ca.Function | None = None) -> tuple[ca.Function, ca.Function]:
    """The RTI step as one CasADi Function, and the cost of a plan (to choose the linearisation point).

    ``condense``: the compiled condensing (:func:`condense_function`), which the step then calls for the
    model's residuals, ``J_m^T J_m`` and ``J_m^T r_m``; without it (the CasADi original, which the
    compiled step is checked against, and ``mpc.codegen = false``) the step builds them from
    :func:`least_squares_functions`.

    Inputs: x0 (nx), U (2N, physical: v0, w0, v1, w1, ...), P (params), lbu, ubu (2N, physical),
    lba, uba (2N, rate bounds on the scaled inputs), lam_x0, lam_a0 (2N each).
    Outputs: U_new, lam_x, lam_a, cost (at the linearisation point), kkt (max residual), tip_path
    (2N: x, y after each step, under U_new), depth_path (N), cost_new (of U_new).
    """
    n, big_n = needle.modes, mpc.horizon_steps
    lay = Layout(n, big_n)
    lsq, j_0, j_w, cost_fn, rollout = least_squares_functions(needle, mpc, v_max=v_max, w_max=w_max)
    scale = ca.DM(np.tile([v_max, w_max], big_n))

    # the condensed QP in the step of the scaled inputs
    rate = np.zeros((lay.nu, lay.nu))
    for k in range(lay.nu):
        rate[k, k] = 1.0
        if k >= 2:
            rate[k, k - 2] = -1.0
    qp = ca.conic("qp", "daqp", {"h": ca.Sparsity.dense(lay.nu, lay.nu), "a": ca.Sparsity.dense(lay.nu, lay.nu)},
                  {"error_on_fail": False})
    mx0, mu, mp = ca.MX.sym("x0", lay.nx), ca.MX.sym("U", lay.nu), ca.MX.sym("P", lay.n_params)
    mlbu, mubu, mlba, muba = (ca.MX.sym(nm, lay.nu) for nm in ("lbu", "ubu", "lba", "uba"))
    mlx, mla = ca.MX.sym("lam_x0", lay.nu), ca.MX.sym("lam_a0", lay.nu)
    mscale = ca.MX(scale)
    us0 = mu / mscale
    if condense is None:
        r_u, r_m, j_m = lsq(mx0, us0, mp)
        h_m, g_m = ca.mtimes(j_m.T, j_m), ca.mtimes(j_m.T, r_m)
    else:
        r_u = input_residuals_function(mpc, lay, v_max=v_max, w_max=w_max)(us0, mp)
        r_m, h_m, g_m = condense(mx0, us0, mp)
    # Gauss-Newton: the input residuals' part of J^T J is constant but for the rotation's price
    # (J_0 and J_w share no row). Levenberg-Marquardt damping of the step (plus the regularisation
    # DAQP needs, control.md)
    price = mp[lay.scalar("rotation_price")]
    h = (h_m + ca.MX(ca.mtimes(j_0.T, j_0)) + price ** 2 * ca.MX(ca.mtimes(j_w.T, j_w))
         + (1e-6 + mp[lay.scalar("damping")]) * ca.MX.eye(lay.nu))
    g = g_m + ca.mtimes(ca.MX(j_0.T) + price * ca.MX(j_w.T), r_u)
    a = ca.MX(ca.DM(rate))
    a_us0 = ca.mtimes(a, us0)
    lbx, ubx = mlbu / mscale - us0, mubu / mscale - us0
    lba, uba = mlba - a_us0, muba - a_us0
    sol = qp(h=h, g=g, a=a, lbx=lbx, ubx=ubx, lba=lba, uba=uba, lam_x0=mlx, lam_a0=mla)
    dus = sol["x"]
    stationarity = ca.mtimes(h, dus) + g + sol["lam_x"] + ca.mtimes(a.T, sol["lam_a"])
    ax = ca.mtimes(a, dus)
    primal = ca.vertcat(ca.fmax(lbx - dus, 0), ca.fmax(dus - ubx, 0), ca.fmax(lba - ax, 0), ca.fmax(ax - uba, 0))
    kkt = ca.fmax(ca.mmax(ca.fabs(stationarity)) / (1.0 + ca.mmax(ca.fabs(g))), ca.mmax(primal))
    us_new = us0 + dus
    # the predicted path under the new plan, and its cost (the globalisation compares it with the start's)
    tip_new, depth_new, cost_new = rollout(mx0, us_new * mscale, mp)
    cost = 0.5 * (ca.dot(r_u, r_u) + ca.dot(r_m, r_m))
    return ca.Function(
        "pin_mpc_rti", [mx0, mu, mp, mlbu, mubu, mlba, muba, mlx, mla],
        [us_new * mscale, sol["lam_x"], sol["lam_a"], cost, kkt, tip_new, depth_new, cost_new],
        ["x0", "U", "P", "lbu", "ubu", "lba", "uba", "lam_x0", "lam_a0"],
        ["U_new", "lam_x", "lam_a", "cost", "kkt", "tip_path", "depth_path", "cost_new"],
    ), cost_fn


# gcc 12.2's loop vectoriser with AVX-512 (an AMD EPYC that has it, -march=native or x86-64-v4, at -O2 and -O3)
# miscompiles the generated half-turn candidates: 7 steps of rotation instead of 6 (tests/test_mpc.py caught it;
# -fno-tree-loop-vectorize, AVX2 or -mno-avx512f give 6). The RTI step came out the same to the bit either way
# on 300 recorded solves. Without AVX-512 the code is the same on every machine that has AVX2 and FMA.
_NO_AVX512 = ("-mno-avx512f",) if platform.machine() in ("x86_64", "AMD64") else ()


def _cache_dir(mpc: MpcConfig) -> Path:
    if mpc.cache_dir:
        return Path(mpc.cache_dir).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "pin-mpc"


def compile_functions(fns: list[ca.Function], mpc: MpcConfig, *, sources: tuple[Path, ...] = (),
                      defines: tuple[str, ...] = ()) -> list[ca.Function]:
    """Generate C for ``fns`` (one file), compile it with ``sources`` (more C: an external function the
    generated code calls, and what it calls) and ``defines`` (``-D`` flags) once (cached by the
    sources' hash), load them.

    Raises:
        ControllerError: If the compiler is missing or fails.
    """
    with tempfile.TemporaryDirectory(prefix="pin-mpc-") as tmp:
        src = _generate(fns, Path(tmp) / "pin_mpc_rti.c")
        lib = _library([src, *sources], defines, mpc)
    return [ca.external(fn.name(), str(lib)) for fn in fns]


def _generate(fns: list[ca.Function], path: Path) -> Path:
    gen = ca.CodeGenerator(path.name, {"with_header": False})
    for fn in fns:
        gen.add(fn)
    gen.generate(f"{path.parent}/")
    return path


def _library(sources: list[Path], defines: tuple[str, ...], mpc: MpcConfig) -> Path:
    """The shared library of ``sources`` in the cache (built once per machine; the others wait, then load it)."""
    flags = ["-O3", "-march=native", *_NO_AVX512, "-fPIC", "-shared", *(f"-D{d}" for d in defines)]
    text = b"".join(src.read_bytes() for src in sources)
    digest = hashlib.sha256(text + " ".join(flags).encode() + ca.__version__.encode()).hexdigest()
    cache = _cache_dir(mpc)
    lib = cache / f"pin_mpc_rti_{digest[:20]}.so"
    cache.mkdir(parents=True, exist_ok=True)
    with open(cache / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not lib.exists():
            _compile(sources, lib, flags)
    return lib


def _compile(sources: list[Path], lib: Path, flags: list[str]) -> None:
    cas = Path(ca.GlobalOptions.getCasadiPath())
    inc = Path(ca.GlobalOptions.getCasadiIncludePath())
    partial = lib.parent / f".{lib.name}.{os.getpid()}.tmp"
    cmd = ["gcc", *flags, *map(str, sources), f"-I{inc}", f"-L{cas}", "-ldaqp", "-lm", f"-Wl,-rpath,{cas}",
           "-Wl,-z,defs", "-o", str(partial)]  # -z defs: a missing symbol fails the link, not the process
    logger.info("compiling the MPC's generated C once (a few seconds) -> %s", lib)
    t0 = time.perf_counter()
    try:
        subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=900)
    except FileNotFoundError as exc:
        raise ControllerError("mpc.codegen needs gcc on the PATH (or set mpc.codegen = false)") from exc
    except subprocess.CalledProcessError as exc:
        raise ControllerError(f"compiling the MPC failed: {exc.stderr[-2000:]}") from exc
    except subprocess.TimeoutExpired as exc:
        raise ControllerError("compiling the MPC took longer than 900 s") from exc
    os.replace(partial, lib)  # atomic: a reader sees either nothing or the whole library
    logger.info("compiled the MPC in %.1f s", time.perf_counter() - t0)


#: the condensing in C (its header says what it computes and why it is not CasADi's own)
CONDENSE_SOURCE = Path(__file__).with_name("mpc_condense.c")


@dataclass(frozen=True)
class CondenseBuild:
    """The compiled condensing: the function to build the RTI step with, and the C it is made of (the
    step's own library compiles it in again, with the same ``defines``)."""

    fn: ca.Function
    sources: tuple[Path, ...]
    defines: tuple[str, ...]


def condense_function(needle: NeedleModelConfig, mpc: MpcConfig, *, v_max: float, w_max: float,
                      workdir: Path) -> CondenseBuild:
    """``pin_mpc_condense(x0, us, P) -> (r_m, J_m^T J_m, J_m^T r_m)`` compiled from device/mpc_condense.c
    and the generated per-stage functions (:func:`stage_functions`' ``stage_jac`` and ``terminal_jac``),
    whose sources are written to ``workdir``.

    Raises:
        ControllerError: If the compiler is missing or fails.
    """
    _stage, stage_jac, _terminal, terminal_jac = stage_functions(needle, mpc)
    lay = Layout(needle.modes, mpc.horizon_steps)
    stages = _generate([stage_jac, terminal_jac], workdir / "pin_mpc_stages.c")
    called = (stage_jac, terminal_jac)
    defines = (f"PIN_NX={lay.nx}", f"PIN_NE={lay.ne}", f"PIN_N={lay.horizon}",
               f"PIN_NP={lay.n_params}", f"PIN_V_MAX={v_max!r}", f"PIN_W_MAX={w_max!r}",
               f"PIN_KS_ARG={max(fn.sz_arg() for fn in called)}", f"PIN_KS_RES={max(fn.sz_res() for fn in called)}",
               f"PIN_KS_IW={max(fn.sz_iw() for fn in called)}", f"PIN_KS_W={max(fn.sz_w() for fn in called)}")
    sources = (stages, CONDENSE_SOURCE)
    lib = _library(list(sources), defines, mpc)
    return CondenseBuild(ca.external("pin_mpc_condense", str(lib)), sources, defines)


PREPARE_SCALARS = ("warm", "v_ref", "f_w", "v_now", "w_now", "w_max", "s0")


def prepare_function(config: DeviceConfig) -> ca.Function:
    """The RTI step's warm start and bounds, generated too (as numpy, a dozen small operations cost about
    45 us of the MPC step with the caches cold from the rest of the loop).

    ``prepare(prev, q) -> (U, lam_x, lam_a, lbu, ubu, lba, uba, s_end)``: ``prev`` is the last solve's
    ``(U_new, lam_x, lam_a)``; ``q`` is :data:`PREPARE_SCALARS`: ``warm`` (1: shift the last plan and
    its duals by one step; 0: start at the depth loop's speed without rotation), the depth loop's speed,
    the measured axial force, the speeds applied now, the rotation speed allowed (0 for
    "mpc-no-rotation"; less once the turn budget runs out) and the depth the solve starts from. The
    insertion speeds are clipped to ``[v_ref / 2, v_ref]``, the rotation speeds to ``+-w_max``; the
    rate bounds keep ``F_u = m_rr dv/dt + F_w`` and ``M_u = I dw/dt`` within their bounds over the
    drives' response time, the first step's against the speeds applied now. ``s_end``: where the plan
    reaches at the horizon's end (at least 0.1 mm ahead).
    """
    mpc, lim, needle = config.mpc, config.limits, config.needle
    big_n = mpc.horizon_steps
    nu = 2 * big_n
    prev, q = ca.SX.sym("prev", 3 * nu), ca.SX.sym("q", len(PREPARE_SCALARS))
    warm, v_ref, f_w, v_now, w_now, w_max, s0 = (q[i] for i in range(len(PREPARE_SCALARS)))
    u_new, lx_new, la_new = prev[:nu], prev[nu:2 * nu], prev[2 * nu:]
    zeros2 = ca.SX.zeros(2)
    cold = ca.repmat(ca.vertcat(v_ref, 0.0), big_n, 1)
    u = ca.if_else(warm, ca.vertcat(u_new[2:], u_new[-2:]), cold)
    lam_x = ca.if_else(warm, ca.vertcat(lx_new[2:], zeros2), ca.SX.zeros(nu))
    lam_a = ca.if_else(warm, ca.vertcat(la_new[2:], zeros2), ca.SX.zeros(nu))
    v = ca.fmin(ca.fmax(u[0::2], 0.5 * v_ref), v_ref)
    w = ca.fmin(ca.fmax(u[1::2], -w_max), w_max)
    u = ca.vec(ca.horzcat(v, w).T)  # interleaved again: v0, w0, v1, w1, ...
    s_end = s0 + ca.fmax(ca.sum1(v) / mpc.rate_hz, 1e-4)
    v_max, w_lim = lim.max_insertion_speed_m_s, lim.max_rotation_speed_rad_s
    tau = mpc.drive_response_s
    dv_lo = (-mpc.max_rail_force_n - f_w) * tau / needle.moving_mass_kg / v_max
    dv_hi = (mpc.max_rail_force_n - f_w) * tau / needle.moving_mass_kg / v_max
    dw = mpc.max_rotation_torque_nm * tau / needle.rotation_inertia_kg_m2 / w_lim

    def interleave(a: ca.SX, b: ca.SX) -> ca.SX:
        return ca.repmat(ca.vertcat(a, b), big_n, 1)

    first = ca.vertcat(v_now / v_max, w_now / w_lim, ca.SX.zeros(nu - 2))
    outs = [u, lam_x, lam_a, interleave(0.5 * v_ref, -w_max), interleave(v_ref, w_max),
            interleave(dv_lo, -dw) + first, interleave(dv_hi, dw) + first, s_end]
    return ca.Function("pin_mpc_prepare", [prev, q], outs, ["prev", "q"],
                       ["U", "lam_x", "lam_a", "lbu", "ubu", "lba", "uba", "s_end"], _CSE)


def candidates_function(config: DeviceConfig, cost_fn: ca.Function) -> ca.Function:
    """The costs of the three starts the RTI step chooses from: the shifted plan and two half turns of
    the bevel (device/mpc.py, ``NonlinearMpc._choose_linearisation_point``), in one generated call.

    ``candidates(x0, U, P) -> (costs (3), turns (nu x 2))``: the costs of the shifted plan and of the
    two half turns, and the half turns' plans (the MPC copies the winner's). A half turn replaces the
    plan's rotation speeds by ``+-pi / (k dt)`` over its first ``k`` steps (:func:`half_turn_steps`)
    and zero after them.
    """
    mpc = config.mpc
    big_n, dt = mpc.horizon_steps, 1.0 / mpc.rate_hz
    nu = 2 * big_n
    k = half_turn_steps(config)
    x0, u, p = ca.MX.sym("x0", cost_fn.size1_in(0)), ca.MX.sym("U", nu), ca.MX.sym("P", cost_fn.size1_in(2))
    plans = [u]
    for sign in (1.0, -1.0):
        w = ca.vertcat(ca.DM.ones(k) * (sign * math.pi / (k * dt)), ca.DM.zeros(big_n - k))
        plans.append(ca.vec(ca.horzcat(u[0::2], w).T))
    costs = cost_fn.map(3)(x0, ca.horzcat(*plans), p)
    return ca.Function("pin_mpc_candidates", [x0, u, p], [costs.T, ca.horzcat(*plans[1:])], ["x0", "U", "P"],
                       ["costs", "turns"])


def half_turn_steps(config: DeviceConfig) -> int:
    """The steps a half turn of the bevel takes at the rotation speed limit (at least one, at most the horizon)."""
    w_max, dt = config.limits.max_rotation_speed_rad_s, 1.0 / config.mpc.rate_hz
    return max(1, min(config.mpc.horizon_steps, math.ceil(math.pi / (w_max * dt))))


@dataclass(frozen=True)
class Compiled:
    """What the MPC's runtime calls: the RTI step, the cost of a plan, the maps from table rows, the warm
    start and bounds, the candidate starts' costs; and the RTI step's symbolic original (tests
    differentiate it)."""

    rti: ca.Function
    cost: ca.Function
    maps: ca.Function
    prepare: ca.Function
    candidates: ca.Function
    symbolic: ca.Function


_BUILT: dict[str, Compiled] = {}


def compiled_rti(config: DeviceConfig) -> Compiled:
    """The compiled (or, with ``mpc.codegen = false``, interpreted) functions of the MPC; built once per
    process and configuration (a study builds many controllers from them)."""
    mpc, lim = config.mpc, config.limits
    key = "|".join(m.model_dump_json() for m in (config.needle, mpc, lim))
    if key not in _BUILT:
        bounds = {"v_max": lim.max_insertion_speed_m_s, "w_max": lim.max_rotation_speed_rad_s}
        fn, cost_fn = build_function(config.needle, mpc, **bounds)
        fns = [fn, cost_fn, maps_function(config.needle), prepare_function(config),
               candidates_function(config, cost_fn)]
        compiled = fns
        if mpc.codegen:
            # the compiled step condenses in C (device/mpc_condense.c); checked against CasADi's original
            with tempfile.TemporaryDirectory(prefix="pin-mpc-") as tmp:
                condense = condense_function(config.needle, mpc, workdir=Path(tmp), **bounds)
                fast, _cost = build_function(config.needle, mpc, condense=condense.fn, **bounds)
                compiled = compile_functions([fast, *fns[1:]], mpc, sources=condense.sources,
                                             defines=condense.defines)
            check_compiled(config, fns, compiled)
        _BUILT[key] = Compiled(*compiled, symbolic=fn)
    return _BUILT[key]


def check_compiled(config: DeviceConfig, originals: list[ca.Function], compiled: list[ca.Function]) -> None:
    """Evaluate each compiled function and its CasADi original on one realistic set of inputs (a solve at 20
    mm, the target 0.36 mm off the line, the bevel turned a quarter) and refuse a build whose results differ.

    The C compiler is part of the controller: gcc 12.2 with AVX-512 compiled the half-turn candidates
    wrong (7 rotation steps instead of 6) while every other function came out right. And the compiled
    RTI step condenses in hand-written C (device/mpc_condense.c), its original in CasADi. This runs once
    per process and configuration, before the first solve.

    Raises:
        ControllerError: Naming the function and the largest difference.
    """
    by_name = {fn.name(): fn for fn in originals}
    maps, prepare = by_name["pin_mpc_maps"], by_name["pin_mpc_prepare"]
    lay = Layout(config.needle.modes, config.mpc.horizon_steps)
    rows = NeedleModel(config.needle).geometry_table.stacked(MAP_COLUMNS)
    s0 = 0.02
    map_in = np.concatenate([rows[len(rows) // 8], rows[len(rows) // 6], [0.5]])
    params = np.zeros(lay.n_params)
    params[:2 * lay.n_maps] = np.asarray(maps(map_in)).ravel()
    scalars = {"s0": s0, "s1": s0 + 0.01, "bevel_force": config.needle.bevel_force_n, "ref_x": 3e-4, "ref_y": -2e-4,
               "target_depth": 0.06, "v_ref": 2e-3, "v_prev": 2e-3, "lookahead": 0.03,
               "damping": config.mpc.step_damping, "rotation_price": 1.0}
    for name, value in scalars.items():
        params[lay.scalar(name)] = value
    prev = np.concatenate([np.tile([2e-3, 0.5], lay.horizon), np.zeros(2 * lay.nu)])
    q = np.array([1.0, 2e-3, 0.5, 2e-3, 0.5, config.limits.max_rotation_speed_rad_s, s0])
    x0 = np.concatenate([[s0, math.pi / 2], np.full(lay.nx - 2, 1e-6)])
    u, lam_x, lam_a, lbu, ubu, lba, uba, _s_end = (np.asarray(v).ravel() for v in prepare(prev, q))
    inputs = {"pin_mpc_rti": (x0, u, params, lbu, ubu, lba, uba, lam_x, lam_a), "pin_mpc_cost": (x0, u, params),
              "pin_mpc_maps": (map_in,), "pin_mpc_prepare": (prev, q), "pin_mpc_candidates": (x0, u, params)}
    for original, built in zip(originals, compiled, strict=True):
        args = inputs[original.name()]
        want, got = original.call(list(args)), built.call(list(args))
        for i, (a, b) in enumerate(zip(want, got, strict=True)):
            a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
            if not np.allclose(a, b, rtol=1e-9, atol=1e-12, equal_nan=True):
                worst = float(np.max(np.abs(a - b)))
                raise ControllerError(f"the compiled MPC's {original.name()} (output {original.name_out(i)}) differs "
                                      f"from its CasADi original by up to {worst:.3g}: the C compiler (or "
                                      "device/mpc_condense.c) built it wrong; set mpc.codegen = false or use "
                                      "another compiler")
