"""The nonlinear MPC of the paper: real-time iteration on the reduced needle model, generated to C.

The model (device/needle_model.py) is the paper's needle with ``n`` assumed modes per plane, quasi-
static inside the controller, with the measured tip force ``F_w`` as feedforward (the needle's axial
compression, and the rail's force balance ``F_u = m_rr s'' + F_w``), and the generalised lateral
forces ``Q_f`` of the bevel (its direction turning with ``phi``) and of the tissue springs to the cut
path. Its state is ``x = (s, phi, m_x, m_y)``: the rail, the rotation and the cut path's modal moments
per plane. The inputs are the insertion and rotation speeds the drives' own velocity loops follow
(cyclic synchronous velocity: a velocity-controlled drive cannot run away the way a torque command
can); ``F_u`` and ``M_u`` are bounded through the rigid-body equations over the drives' response time.

Cost, eq. (7) of the paper plus the lateral force it minimises, in scaled least squares: the tip's
lateral error against the straight line to the target at every step; at the horizon's end the error
of the tip at rest (the bevel loads the tip only while it cuts: about 0.4 mm of elastic deflection
that springs back when the needle stops), extrapolated along the heading it cuts with to the target
depth (where the needle would come to rest if it went straight from there); the generalised tissue
force ``k_t (G q - m)``, the insertion speed against the shared depth loop's, the input rates
``Delta u`` and the rotation speed (no needless spinning).

Solver: Gauss-Newton real-time iteration. Each MPC tick takes one SQP step from the previous plan
shifted by one step (primal and dual warm start): single-shooting RK4 rollout, its Jacobian by
algorithmic differentiation, the condensed QP (``2 N`` variables, input bounds, rate bounds) solved
by DAQP, then the predicted tip path under the new plan. All of it is one CasADi Function, generated
to C and compiled once with gcc (cached by the hash of the source), and called through
``Function.buffer()`` on preallocated arrays (control.md: about 0.4 ms median for this shape).
The QP's result is checked every tick (finite, KKT residual, bounds); a failed check returns status
"failed" and the loop takes the safe path, never a stale plan.

The depth dependence of the model's maps (the inserted length, the guide point sliding along the
needle) is linear interpolation between the maps at the current depth and at the depth the previous
plan reaches at the horizon's end, computed exactly in numpy each tick.
"""

from __future__ import annotations

import fcntl
import hashlib
import logging
import math
import os
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from device.config import DeviceConfig, MpcConfig, NeedleModelConfig
from device.controller import ControlInputs, ControlOutput, insertion_speed
from device.errors import ControllerError
from device.estimator import ModelState
from device.needle_model import NeedleModel, Statics
from device.rtgate import Job, SolveWorker

logger = logging.getLogger(__name__)

# residual scales: what counts as "one" in the cost
TIP_SCALE_M = 1e-4
FORCE_SCALE_N = 1e-2
SPEED_SCALE_M_S = 1e-3
ROTATION_SCALE_RAD_S = 1.0

_SWITCH_MARGIN = 0.05  # a half-turn plan replaces the shifted one only if it costs this much less


def pack_maps(st: Statics) -> np.ndarray:
    """The per-depth model maps, in the order the generated function reads them."""
    gq_b, gq_m, gq_g = st.gram @ st.q_b, st.gram @ st.q_m, st.gram @ st.q_g
    return np.concatenate([
        [st.tip_b], st.tip_m, [st.tip_g], [st.heading_b], st.heading_m, [st.heading_g],
        st.advect.ravel(), gq_b, gq_m.ravel(), gq_g,
    ])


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
    def n_maps(self) -> int:
        """Length of :func:`pack_maps`' vector."""
        return 4 + 4 * self.n + 2 * self.n * self.n

    # parameter vector: maps at s0, maps at s1, then the scalars below
    SCALARS = ("s0", "s1", "bevel_force", "gx", "gy", "ref_x", "ref_y", "target_depth", "v_ref", "v_prev",
               "w_prev", "lookahead", "damping")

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
    ``stage_jac`` adds ``A = dx+/dx``, ``B = dx+/du``, ``Ex``, ``Eu``, ``Hx``, ``Hu``;
    ``terminal(xN, headN, P) -> t`` is the tip at rest extrapolated to the target depth, and
    ``terminal_jac`` adds ``dt/dxN`` and ``dt/dheadN``. ``u`` is physical (m/s, rad/s).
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
    stage = ca.Function("pin_mpc_stage", [x, u, p], [x1, e, head, tip])
    stage_jac = ca.Function("pin_mpc_stage_jac", [x, u, p], [
        x1, e, head, ca.jacobian(x1, x), ca.jacobian(x1, u), ca.jacobian(e, x), ca.jacobian(e, u),
        ca.jacobian(head, x), ca.jacobian(head, u)])
    # where the tip comes to rest: with the insertion stopped the bevel no longer loads it
    # (the needle keeps cutting along its loaded heading until the target, then springs back)
    xn, hn = ca.SX.sym("xN", lay.nx), ca.SX.sym("headN", 2)
    tip_rest, _head_rest, _f = out(xn, ca.DM.zeros(2), p)
    t = math.sqrt(mpc.weight_terminal) * (tip_rest + scal("lookahead") * hn - ref) / TIP_SCALE_M
    terminal = ca.Function("pin_mpc_terminal", [xn, hn, p], [t])
    terminal_jac = ca.Function("pin_mpc_terminal_jac", [xn, hn, p], [t, ca.jacobian(t, xn), ca.jacobian(t, hn)])
    return stage, stage_jac, terminal, terminal_jac


def _input_residuals(mpc: MpcConfig, big_n: int, uu: ca.MX, v_ref: ca.MX, v_prev: ca.MX,
                     w_prev: ca.MX) -> list[ca.MX]:
    """Per stage, the residuals of the inputs alone (linear in them): speed against the depth loop's,
    the rates of both inputs, the rotation speed."""
    sw = {k: math.sqrt(getattr(mpc, k)) for k in ("weight_speed", "weight_rate_speed", "weight_rate_rotation",
                                                  "weight_rotation")}
    res = []
    for k in range(big_n):
        v, w = uu[2 * k], uu[2 * k + 1]
        res.append(ca.vertcat(sw["weight_speed"] * (v - v_ref) / SPEED_SCALE_M_S,
                              sw["weight_rate_speed"] * (v - v_prev) / SPEED_SCALE_M_S,
                              sw["weight_rate_rotation"] * (w - w_prev) / ROTATION_SCALE_RAD_S,
                              sw["weight_rotation"] * w / ROTATION_SCALE_RAD_S))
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
                            w_max: float) -> tuple[ca.Function, ca.Function, ca.Function]:
    """The residuals ``r`` of a plan and their Jacobian in the scaled inputs, condensed in code.

    ``lsq(x0, us, P) -> (r, J)`` with ``us`` the inputs scaled by their bounds; ``cost(x0, U, P)`` is
    ``|r|^2 / 2`` of a physical plan; ``rollout(x0, U, P) -> (tip path, depth path)``. The Jacobian is
    built stage by stage from the small per-stage Jacobians (multiple-shooting sensitivities
    ``S_{k+1} = A_k S_k + B_k``, condensed), so the generated C holds one copy of the stage and its
    derivatives and a loop's worth of small dense products, instead of an expanded single-shooting
    Jacobian (10 MB of C that took minutes to compile and fell out of the cache between solves).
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
    u_res = _input_residuals(mpc, big_n, uu, scal("v_ref"), scal("v_prev"), scal("w_prev"))
    u_jac = ca.jacobian(ca.vertcat(*u_res), us)  # constant: the input residuals are linear
    n_u_res = u_res[0].size1()
    res, jac = [], []
    col_scale = ca.diag(scale)
    xk, sens = x0, ca.MX(nx, nu)  # sens = dx_k / d(physical U)
    head = head_jac = None
    for k in range(big_n):
        uk = uu[2 * k:2 * k + 2]
        x1, e, head, a, b, ex, eu, hx, hu = stage_jac(xk, uk, p)
        res += [u_res[k], e]
        # u_jac is in the scaled inputs already; the model's rows are in physical ones until col_scale
        jac += [u_jac[k * n_u_res:(k + 1) * n_u_res, :], ca.mtimes(ca.mtimes(ex, sens) + _block(eu, k, nu), col_scale)]
        if k == big_n - 1:
            head_jac = ca.mtimes(hx, sens) + _block(hu, k, nu)
        sens = ca.mtimes(a, sens) + _block(b, k, nu)
        xk = x1
    t, tx, th = terminal_jac(xk, head, p)
    res.append(t)
    jac.append(ca.mtimes(ca.mtimes(tx, sens) + ca.mtimes(th, head_jac), col_scale))
    lsq = ca.Function("pin_mpc_lsq", [x0, us, p], [ca.vertcat(*res), ca.vertcat(*jac)], ["x0", "us", "P"],
                      ["r", "J"])

    plan = ca.MX.sym("U", nu)
    u_res_plan = _input_residuals(mpc, big_n, plan, scal("v_ref"), scal("v_prev"), scal("w_prev"))
    res_plan, tips, depths = [], [], []
    xk = x0
    for k in range(big_n):
        x1, e, head, tip = stage(xk, plan[2 * k:2 * k + 2], p)
        res_plan += [u_res_plan[k], e]
        tips.append(tip)
        depths.append(x1[0])
        xk = x1
    res_plan.append(terminal(xk, head, p))
    cost_fn = ca.Function("pin_mpc_cost", [x0, plan, p], [0.5 * ca.sumsqr(ca.vertcat(*res_plan))],
                          ["x0", "U", "P"], ["cost"])
    rollout = ca.Function("pin_mpc_rollout", [x0, plan, p], [ca.vertcat(*tips), ca.vertcat(*depths)],
                          ["x0", "U", "P"], ["tip_path", "depth_path"])
    return lsq, cost_fn, rollout


def build_function(needle: NeedleModelConfig, mpc: MpcConfig, *, v_max: float,
                   w_max: float) -> tuple[ca.Function, ca.Function]:
    """The RTI step as one CasADi Function, and the cost of a plan (to choose the linearisation point).

    Inputs: x0 (nx), U (2N, physical: v0, w0, v1, w1, ...), P (params), lbu, ubu (2N, physical),
    lba, uba (2N, rate bounds on the scaled inputs), lam_x0, lam_a0 (2N each).
    Outputs: U_new, lam_x, lam_a, cost (at the linearisation point), kkt (max residual), tip_path
    (2N: x, y after each step, under U_new), depth_path (N).
    """
    n, big_n = needle.modes, mpc.horizon_steps
    lay = Layout(n, big_n)
    lsq, cost_fn, rollout = least_squares_functions(needle, mpc, v_max=v_max, w_max=w_max)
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
    r0, j0 = lsq(mx0, us0, mp)
    # Levenberg-Marquardt damping of the step (plus the regularisation DAQP needs, control.md)
    h = ca.mtimes(j0.T, j0) + (1e-6 + mp[lay.scalar("damping")]) * ca.MX.eye(lay.nu)
    g = ca.mtimes(j0.T, r0)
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
    tip_new, depth_new = rollout(mx0, us_new * mscale, mp)  # the predicted path under the new plan
    cost = 0.5 * ca.dot(r0, r0)
    return ca.Function(
        "pin_mpc_rti", [mx0, mu, mp, mlbu, mubu, mlba, muba, mlx, mla],
        [us_new * mscale, sol["lam_x"], sol["lam_a"], cost, kkt, tip_new, depth_new],
        ["x0", "U", "P", "lbu", "ubu", "lba", "uba", "lam_x0", "lam_a0"],
        ["U_new", "lam_x", "lam_a", "cost", "kkt", "tip_path", "depth_path"],
    ), cost_fn


def _cache_dir(mpc: MpcConfig) -> Path:
    if mpc.cache_dir:
        return Path(mpc.cache_dir).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "pin-mpc"


def compile_functions(fns: list[ca.Function], mpc: MpcConfig) -> list[ca.Function]:
    """Generate C for ``fns`` (one file), compile it once (cached by the source's hash), load them.

    Raises:
        ControllerError: If the compiler is missing or fails.
    """
    cas = Path(ca.GlobalOptions.getCasadiPath())
    inc = Path(ca.GlobalOptions.getCasadiIncludePath())
    with tempfile.TemporaryDirectory(prefix="pin-mpc-") as tmp:
        src = Path(tmp) / "pin_mpc_rti.c"
        gen = ca.CodeGenerator(src.name, {"with_header": False})
        for fn in fns:
            gen.add(fn)
        gen.generate(f"{tmp}/")
        flags = ["-O3", "-march=native", "-fPIC", "-shared"]
        digest = hashlib.sha256(src.read_bytes() + " ".join(flags).encode() + ca.__version__.encode()).hexdigest()
        cache = _cache_dir(mpc)
        lib = cache / f"pin_mpc_rti_{digest[:20]}.so"
        cache.mkdir(parents=True, exist_ok=True)
        with open(cache / ".lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # one compile per machine: the others wait, then load it
            if not lib.exists():
                _compile(src, lib, flags, inc, cas)
    return [ca.external(fn.name(), str(lib)) for fn in fns]


def _compile(src: Path, lib: Path, flags: list[str], inc: Path, cas: Path) -> None:
    partial = lib.parent / f".{lib.name}.{os.getpid()}.tmp"
    cmd = ["gcc", *flags, str(src), f"-I{inc}", f"-L{cas}", "-ldaqp", f"-Wl,-rpath,{cas}", "-o", str(partial)]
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


class RtiSolver:
    """One RTI step per call, through ``Function.buffer()`` on preallocated arrays."""

    def __init__(self, fn: ca.Function, layout: Layout, cost_fn: ca.Function) -> None:
        self.fn = fn
        self.layout = layout
        nu, nx = layout.nu, layout.nx
        self.x0 = np.zeros(nx)
        self.U = np.zeros(nu)
        self.P = np.zeros(layout.n_params)
        self.lbu, self.ubu = np.zeros(nu), np.zeros(nu)
        self.lba, self.uba = np.zeros(nu), np.zeros(nu)
        self.lam_x, self.lam_a = np.zeros(nu), np.zeros(nu)
        self.U_new, self.lam_x_new, self.lam_a_new = np.zeros(nu), np.zeros(nu), np.zeros(nu)
        self.cost, self.kkt = np.zeros(1), np.zeros(1)
        self.tip_path, self.depth_path = np.zeros(nu), np.zeros(layout.horizon)
        self._buf, self._run = fn.buffer()
        for i, arr in enumerate((self.x0, self.U, self.P, self.lbu, self.ubu, self.lba, self.uba, self.lam_x,
                                 self.lam_a)):
            self._buf.set_arg(i, memoryview(arr))
        for i, arr in enumerate((self.U_new, self.lam_x_new, self.lam_a_new, self.cost, self.kkt, self.tip_path,
                                 self.depth_path)):
            self._buf.set_res(i, memoryview(arr))
        self.plan = np.zeros(nu)
        self.plan_cost = np.zeros(1)
        self._cost_buf, self._cost_run = cost_fn.buffer()
        for i, arr in enumerate((self.x0, self.plan, self.P)):
            self._cost_buf.set_arg(i, memoryview(arr))
        self._cost_buf.set_res(0, memoryview(self.plan_cost))

    def run(self) -> None:
        self._run()

    def cost_of(self, plan: np.ndarray) -> float:
        """The cost of a plan (physical inputs) from the current x0 and P."""
        self.plan[:] = plan
        self._cost_run()
        return float(self.plan_cost[0])


_BUILT: dict[str, tuple[ca.Function, ca.Function, ca.Function]] = {}


def make_solver(config: DeviceConfig) -> tuple[RtiSolver, ca.Function]:
    """The compiled (or, with ``mpc.codegen = false``, interpreted) RTI step, and its symbolic original.

    Built once per process and configuration (a study builds many controllers); each call returns a
    solver with its own buffers.
    """
    mpc, lim = config.mpc, config.limits
    key = "|".join(m.model_dump_json() for m in (config.needle, mpc, lim))
    if key not in _BUILT:
        fn, cost_fn = build_function(config.needle, mpc, v_max=lim.max_insertion_speed_m_s,
                                     w_max=lim.max_rotation_speed_rad_s)
        compiled = compile_functions([fn, cost_fn], mpc) if mpc.codegen else [fn, cost_fn]
        _BUILT[key] = (compiled[0], compiled[1], fn)
    rti, cost, fn = _BUILT[key]
    return RtiSolver(rti, Layout(config.needle.modes, mpc.horizon_steps), cost), fn


class NonlinearMpc:
    """The controller behind the common interface: one RTI step every ``1 / mpc.rate_hz``.

    A plan solved from the state of period k takes effect at period k + D (``mpc.solve_delay_s``,
    D periods of the loop), whether it was solved inline (the lockstep study, tests) or on a worker
    thread (the device: ``worker``), so both run the same controller. The solve starts from the state
    predicted over that delay under the inputs being applied, and its first rate bound is against
    them. Between plans the first input of the last plan is held (the model's zero-order hold); a
    plan that is not done one MPC period after it was due fails the controller (the loop's safe
    path), and so does a solve whose worker raised. With ``allow_rotation = False`` (controller
    "mpc-no-rotation") the rotation speed is bounded to zero: the paper's M_u = 0 comparison.
    """

    def __init__(self, config: DeviceConfig, *, allow_rotation: bool | None = None,
                 solver: RtiSolver | None = None, worker: SolveWorker | None = None) -> None:
        self._cfg = config
        self._mpc = config.mpc
        rotation = config.mpc.allow_rotation if allow_rotation is None else allow_rotation
        self.name = "mpc" if rotation else "mpc-no-rotation"
        self._rotation = rotation
        try:
            self._solver = solver or make_solver(config)[0]
        except RuntimeError as exc:  # CasADi's errors: report them at start, not at the first solve
            raise ControllerError(f"cannot build the MPC: {exc}") from exc
        self._model = NeedleModel(config.needle)
        self._layout = self._solver.layout
        self._dt = 1.0 / self._mpc.rate_hz
        self._worker = worker
        self._delay_periods = self._mpc.solve_delay_periods(config.loop.period_s)
        self._mpc_periods = max(1, round(self._dt / config.loop.period_s))
        self._since = math.inf
        self._held: ControlOutput | None = None
        self._pending: Job[ControlOutput] | None = None
        self._abandoned: Job[ControlOutput] | None = None  # dropped by reset() while it ran
        self._needs_clear = False
        self._due = 0
        self._period = 0
        self.late_solves = 0  # plans not done when due (held the last plan meanwhile)
        self.reset()

    def reset(self) -> None:
        """Forget the plan (a new insertion). Called on the control thread, so it never waits: a solve still
        running on the worker is dropped, and the solver's buffers are cleared once it has finished."""
        running = self._pending is not None and not self._pending.done
        self._abandoned = self._pending if running else None
        self._pending = None
        if running:
            self._needs_clear = True
        else:
            self._clear()
        self._since = math.inf
        self._held = None
        self._u_prev = (0.0, 0.0)
        self._period = 0
        self.solves = 0

    def _bounds(self, v_ref: float, f_w: float, u_now: tuple[float, float]) -> None:
        s, lim, needle = self._solver, self._cfg.limits, self._cfg.needle
        w_max = lim.max_rotation_speed_rad_s if self._rotation else 0.0
        s.lbu[0::2], s.ubu[0::2] = 0.5 * v_ref, v_ref
        s.lbu[1::2], s.ubu[1::2] = -w_max, w_max
        # F_u = m_rr dv/dt + F_w and M_u = I dw/dt within their bounds, over the drives' response time
        tau = self._mpc.drive_response_s
        dv_lo = (-self._mpc.max_rail_force_n - f_w) * tau / needle.moving_mass_kg / lim.max_insertion_speed_m_s
        dv_hi = (self._mpc.max_rail_force_n - f_w) * tau / needle.moving_mass_kg / lim.max_insertion_speed_m_s
        dw = self._mpc.max_rotation_torque_nm * tau / needle.rotation_inertia_kg_m2 / lim.max_rotation_speed_rad_s
        s.lba[0::2], s.uba[0::2] = dv_lo, dv_hi
        s.lba[1::2], s.uba[1::2] = -dw, dw
        # the first step's rate is against the speeds applied now
        s.lba[0] += u_now[0] / lim.max_insertion_speed_m_s
        s.uba[0] += u_now[0] / lim.max_insertion_speed_m_s
        s.lba[1] += u_now[1] / lim.max_rotation_speed_rad_s
        s.uba[1] += u_now[1] / lim.max_rotation_speed_rad_s

    def _choose_linearisation_point(self) -> None:
        """Start the RTI step from the cheapest of the shifted plan and two half turns of the bevel.

        A Gauss-Newton step cannot leave a bevel pointing straight away from where it should: there
        the cost is at a maximum in phi and its gradient vanishes. Comparing the shifted plan with a
        half turn either way (their costs by rollout, about 20 us each) gets it out.
        """
        s, lim = self._solver, self._cfg.limits
        best, best_cost = None, s.cost_of(s.U) * (1.0 - _SWITCH_MARGIN)
        w_max = lim.max_rotation_speed_rad_s
        turn_steps = max(1, min(self._layout.horizon, math.ceil(math.pi / (w_max * self._dt))))
        for sign in (1.0, -1.0):
            cand = s.U.copy()
            cand[1::2] = 0.0
            cand[1:2 * turn_steps:2] = sign * math.pi / (turn_steps * self._dt)
            c = s.cost_of(cand)
            if c < best_cost:
                best, best_cost = cand, c
        if best is not None:
            s.U[:] = best
            s.lam_x[:] = 0.0
            s.lam_a[:] = 0.0

    def _clear(self) -> None:
        s = self._solver
        s.U[:] = 0.0
        s.lam_x[:] = 0.0
        s.lam_a[:] = 0.0
        self._needs_clear = False

    def step(self, inputs: ControlInputs) -> ControlOutput:
        t0 = time.perf_counter()
        v_ref = insertion_speed(inputs, self._cfg.pid, self._cfg.limits)
        if v_ref <= 0.0:  # at the target (or asked to go back: not this controller's job)
            self._held = None
            return ControlOutput(0.0, 0.0, "ok", time.perf_counter() - t0)
        self._period += 1
        self._since += inputs.dt_s
        if self._abandoned is not None:  # a solve dropped by reset() may still be using the buffers
            if not self._abandoned.done:
                if self._period > self._mpc_periods:
                    return ControlOutput(0.0, 0.0, "failed: a dropped MPC solve was still running "
                                         f"{self._mpc_periods} periods after the reset", 0.0)
                return ControlOutput(0.0, 0.0, "ok", time.perf_counter() - t0)  # at rest until it is out
            self._abandoned = None
        if self._needs_clear:
            self._clear()
        if self._since >= self._dt - 1e-9 and self._pending is None:
            self._since = 0.0
            est = inputs.model
            if est is None:
                return ControlOutput(0.0, 0.0, "failed: no model state from the estimator", 0.0)
            self._submit(inputs, est, v_ref)  # due now + delay: with no delay, applied just below
        if self._pending is not None and self._period >= self._due:
            job = self._pending
            if job.done:
                self._pending = None
                if job.error is not None:
                    return ControlOutput(0.0, 0.0, f"failed: the solver raised {job.error!r}", 0.0)
                out = job.result
                if out is None or out.status != "ok":
                    return out or ControlOutput(0.0, 0.0, "failed: the solver returned nothing", 0.0)
                self._held = out
                self._u_prev = (out.insertion_velocity_m_s, out.rotation_velocity_rad_s)
                return out
            if self._period >= self._due + self._mpc_periods:
                return ControlOutput(0.0, 0.0, f"failed: the MPC solve was not done {self._mpc_periods} periods "
                                     "after it was due", 0.0)
            if self._period == self._due:
                self.late_solves += 1
        if self._held is None:  # the first plan is not in yet: wait at rest
            return ControlOutput(0.0, 0.0, "ok", time.perf_counter() - t0)
        return self._held.held(time.perf_counter() - t0)

    def _submit(self, inputs: ControlInputs, est: ModelState, v_ref: float) -> None:
        """Solve from this period's state, for period + delay: on the worker, or here and now."""
        self._due = self._period + self._delay_periods
        u_now = self._u_prev
        delay_s = self._delay_periods * self._cfg.loop.period_s

        def solve() -> ControlOutput:
            t0 = time.perf_counter()
            out = self._solve(inputs, est, v_ref, u_now, delay_s)
            return out.with_time(time.perf_counter() - t0)

        if self._worker is not None:
            self._pending = self._worker.submit(solve)
        else:
            job: Job[ControlOutput] = Job(solve)
            job.run()
            self._pending = job

    def _solve(self, inputs: ControlInputs, est: ModelState, v_ref: float, u_now: tuple[float, float],
               delay_s: float) -> ControlOutput:
        """One RTI step from ``est`` predicted ``delay_s`` ahead under the inputs ``u_now`` applied meanwhile."""
        s, lay, n, big_n = self._solver, self._layout, self._layout.n, self._layout.horizon
        gate = self._worker.gate.wait if self._worker is not None else (lambda: None)
        gate()  # the Python below runs between the control loop's ticks
        # warm start: the previous plan and its duals shifted by one step
        if self.solves:
            s.U[:-2] = s.U_new[2:]
            s.U[-2:] = s.U_new[-2:]
            s.lam_x[:-2], s.lam_x[-2:] = s.lam_x_new[2:], 0.0
            s.lam_a[:-2], s.lam_a[-2:] = s.lam_a_new[2:], 0.0
        else:
            s.U[0::2], s.U[1::2] = v_ref, 0.0
        s.U[0::2] = np.clip(s.U[0::2], 0.5 * v_ref, v_ref)
        if not self._rotation:
            s.U[1::2] = 0.0
        s0 = est.s_m + u_now[0] * delay_s
        s.x0[0], s.x0[1] = s0, est.phi_rad + u_now[1] * delay_s
        s.x0[2:2 + n], s.x0[2 + n:] = est.m_x, est.m_y
        s_end = s0 + max(float(np.sum(s.U[0::2])) * self._dt, 1e-4)
        p = s.P
        statics = est.statics if est.statics is not None and delay_s == 0.0 else None
        p[:lay.n_maps] = pack_maps(statics or self._model.statics(s0, est.axial_force_n))
        p[lay.n_maps:2 * lay.n_maps] = pack_maps(self._model.statics(s_end, est.axial_force_n))
        sc = lay.scalar
        p[sc("s0")], p[sc("s1")] = s0, s_end
        p[sc("bevel_force")] = est.bevel_force_n
        p[sc("gx")], p[sc("gy")] = est.guide_offset_m
        p[sc("ref_x")], p[sc("ref_y")] = inputs.target_x_m, inputs.target_y_m
        p[sc("target_depth")] = max(inputs.target_depth_m, 1e-3)
        p[sc("v_ref")] = v_ref
        p[sc("v_prev")], p[sc("w_prev")] = u_now
        p[sc("lookahead")] = max(0.0, inputs.target_depth_m - s_end)
        p[sc("damping")] = self._mpc.step_damping
        self._bounds(v_ref, est.axial_force_n, u_now)
        if self._rotation:
            self._choose_linearisation_point()
        s.run()  # compiled: releases the GIL
        gate()
        self.solves += 1
        u_new = s.U_new
        kkt = float(s.kkt[0])
        if not (np.all(np.isfinite(u_new)) and math.isfinite(kkt)) or kkt > self._mpc.kkt_tolerance:
            return ControlOutput(0.0, 0.0, f"failed: QP not solved (KKT residual {kkt:.3g})", 0.0)
        v, w = float(u_new[0]), float(u_new[1]) if self._rotation else 0.0  # (the QP's zero is ~1e-17)
        if not (s.lbu[0] - 1e-9 <= v <= s.ubu[0] + 1e-9 and s.lbu[1] - 1e-9 <= w <= s.ubu[1] + 1e-9):
            return ControlOutput(0.0, 0.0, "failed: QP solution outside the input bounds", 0.0)
        needle, tau = self._cfg.needle, self._mpc.drive_response_s
        force = needle.moving_mass_kg * (v - u_now[0]) / tau + est.axial_force_n
        torque = needle.rotation_inertia_kg_m2 * (w - u_now[1]) / tau
        path = tuple((float(s.tip_path[2 * k]), float(s.tip_path[2 * k + 1]), float(s.depth_path[k]))
                     for k in range(big_n))
        return ControlOutput(v, w, "ok", 0.0, iterations=1, cost=float(s.cost[0]), predicted_tip_path_m=path,
                             planned_force_n=force, planned_torque_nm=torque)
