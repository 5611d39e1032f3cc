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
by DAQP, then the predicted tip path under the new plan and its cost. All of it is one CasADi
Function, generated to C and compiled once with gcc (device/mpc_codegen.py), and called through
``Function.buffer()`` on preallocated arrays. So is the work around it: the warm start and the
bounds, the model's maps, the costs of the candidate starts. What stays in Python is a handful of
scalar assignments and the checks: with the caches cold from the rest of the loop, each small numpy
operation cost 5-20 us, and they were half of the step (README, "The controller").
The QP's result is checked every tick (finite, KKT residual, bounds); a failed check returns status
"failed" and the loop takes the safe path, never a stale plan.

The depth dependence of the model's maps (the inserted length, the guide point sliding along the
needle) is linear interpolation between the maps at the current depth and at the depth the previous
plan reaches at the horizon's end. Each tick a third generated function computes both from the
needle's geometry table (device/needle_model.py) and the measured axial force.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time

import casadi as ca
import numpy as np

from device.config import DeviceConfig, MpcConfig
from device.controller import ControlInputs, ControlOutput, insertion_speed
from device.errors import ControllerError
from device.estimator import ModelState
from device.mpc_codegen import MAP_COLUMNS, PREPARE_SCALARS, Compiled, Layout, compiled_rti
from device.needle_model import NeedleModel
from device.rtgate import Job, RealtimeGate, SolveWorker

logger = logging.getLogger(__name__)

_SWITCH_MARGIN = 0.05  # a half-turn plan replaces the shifted one only if it costs this much less
_MAX_PRICE_DOUBLINGS = 10.0  # the turn budget's price at most 2^10 times the tuned one


def turn_price(mpc: MpcConfig, turned_rad: float, depth_m: float, target_depth_m: float) -> float:
    """The factor on the rotation-speed residual that the turn budget asks for (1: the tuned price).

    The budget (``mpc.turn_budget_rev`` revolutions per insertion) less its reserve is scheduled in
    proportion to the depth: at depth s of a target T, ``(budget - reserve) * s / T`` may be used;
    the reserve is released over the last ``turn_reserve_depth_m`` before the target, in proportion
    too (the approach, where a turn sets where the tip comes to rest). Each
    ``turn_price_doubling_rev`` turned beyond the schedule doubles the weight of turning (the factor
    on the residual is its square root), up to 2^10. So a short insertion, well within its schedule,
    turns at the tuned price; a long one pays more as it runs ahead. Turning behind the schedule is
    never cheaper than the tuned price. (Whether the budget applies at all is the MPC's decision:
    ``NonlinearMpc`` calls this only with ``mpc.turn_budget`` on and the bevel turning.)
    """
    target, depth = max(target_depth_m, 1e-3), max(depth_m, 0.0)
    release = min(mpc.turn_reserve_depth_m, target)
    allowed_rev = ((mpc.turn_budget_rev - mpc.turn_reserve_rev) * min(1.0, depth / target)
                   + mpc.turn_reserve_rev * min(max((depth - target + release) / release, 0.0), 1.0))
    ahead_rev = turned_rad / (2.0 * math.pi) - allowed_rev
    doublings = min(max(ahead_rev / mpc.turn_price_doubling_rev, 0.0), _MAX_PRICE_DOUBLINGS)
    return math.sqrt(2.0 ** doublings)


class RtiSolver:
    """One RTI step per call, through ``Function.buffer()`` on preallocated arrays; and the generated
    functions around it (warm start and bounds, maps, the candidate starts' costs) on the same arrays."""

    def __init__(self, built: Compiled, layout: Layout, table_rows: np.ndarray) -> None:
        self.fn = built.rti
        self.layout = layout
        self.table_rows = table_rows  # the needle's geometry table, MAP_COLUMNS per depth key
        nu, nx = layout.nu, layout.nx
        self.x0 = np.zeros(nx)
        self.U = np.zeros(nu)
        self.P = np.zeros(layout.n_params)
        self.lbu, self.ubu = np.zeros(nu), np.zeros(nu)
        self.lba, self.uba = np.zeros(nu), np.zeros(nu)
        self.lam_x, self.lam_a = np.zeros(nu), np.zeros(nu)
        self._prev = np.zeros(3 * nu)  # the last solve's plan and duals, side by side (the warm start reads them)
        self.U_new, self.lam_x_new, self.lam_a_new = self._prev[:nu], self._prev[nu:2 * nu], self._prev[2 * nu:]
        self.cost, self.kkt = np.zeros(1), np.zeros(1)
        self.tip_path, self.depth_path, self.cost_new = np.zeros(nu), np.zeros(layout.horizon), np.zeros(1)
        self._buf, self._run = self.fn.buffer()
        for i, arr in enumerate((self.x0, self.U, self.P, self.lbu, self.ubu, self.lba, self.uba, self.lam_x,
                                 self.lam_a)):
            self._buf.set_arg(i, memoryview(arr))
        for i, arr in enumerate((self.U_new, self.lam_x_new, self.lam_a_new, self.cost, self.kkt, self.tip_path,
                                 self.depth_path, self.cost_new)):
            self._buf.set_res(i, memoryview(arr))
        self.plan = np.zeros(nu)
        self.plan_cost = np.zeros(1)
        self._cost_buf, self._cost_run = built.cost.buffer()
        for i, arr in enumerate((self.x0, self.plan, self.P)):
            self._cost_buf.set_arg(i, memoryview(arr))
        self._cost_buf.set_res(0, memoryview(self.plan_cost))
        width = table_rows.shape[1]
        self.map_rows = np.zeros(2 * width + 1)
        self._rows_at = (self.map_rows[:width], self.map_rows[width:2 * width])
        self._maps_buf, self._maps_run = built.maps.buffer()
        self._maps_buf.set_arg(0, memoryview(self.map_rows))
        self._maps_out = self.P[:2 * layout.n_maps]  # a view: the maps are written into P in place
        self._maps_buf.set_res(0, memoryview(self._maps_out))
        self._q = np.zeros(len(PREPARE_SCALARS))
        self.s_end = np.zeros(1)
        self._prep_buf, self._prep_run = built.prepare.buffer()
        self._prep_buf.set_arg(0, memoryview(self._prev))
        self._prep_buf.set_arg(1, memoryview(self._q))
        for i, arr in enumerate((self.U, self.lam_x, self.lam_a, self.lbu, self.ubu, self.lba, self.uba, self.s_end)):
            self._prep_buf.set_res(i, memoryview(arr))
        self.candidate_costs = np.zeros(3)
        self._cand_buf, self._cand_run = built.candidates.buffer()
        for i, arr in enumerate((self.x0, self.U, self.P)):
            self._cand_buf.set_arg(i, memoryview(arr))
        self._cand_buf.set_res(0, memoryview(self.candidate_costs))
        self.turn_plans = np.zeros((2, nu))  # the two half turns' plans, one per row (column-major nu x 2)
        self._cand_buf.set_res(1, memoryview(self.turn_plans))

    def run(self) -> None:
        self._run()

    def prepare(self, warm: bool, v_ref: float, axial_force_n: float, u_now: tuple[float, float], w_max: float,
                s0: float) -> float:
        """The warm start (the last plan shifted by a step, or a cold start) and the bounds, into the RTI
        step's inputs (compiled: mpc_codegen.prepare_function); returns the depth the plan reaches."""
        self._q[:] = (1.0 if warm else 0.0, v_ref, axial_force_n, u_now[0], u_now[1], w_max, s0)
        self._prep_run()
        return float(self.s_end[0])

    def candidates(self) -> np.ndarray:
        """The costs of the shifted plan and of the two half-turn starts, from the current x0, U and P
        (the half turns' plans into :attr:`turn_plans`)."""
        self._cand_run()
        return self.candidate_costs

    def set_maps(self, key0: int, key1: int, axial_force_n: float) -> None:
        """The model maps at two depths (table keys) under the measured axial force, into P (compiled)."""
        self._rows_at[0][:] = self.table_rows[key0]
        self._rows_at[1][:] = self.table_rows[key1]
        self.map_rows[-1] = axial_force_n
        self._maps_run()

    _INPUTS = ("x0", "U", "P", "lbu", "ubu", "lba", "uba", "lam_x", "lam_a")

    def inputs(self) -> dict[str, np.ndarray]:
        """A copy of everything the next :meth:`run` reads (benches replay real solves with it)."""
        return {k: getattr(self, k).copy() for k in self._INPUTS}

    def load(self, inputs: dict[str, np.ndarray]) -> None:
        """Set the next :meth:`run`'s inputs from :meth:`inputs` of this layout."""
        for k in self._INPUTS:
            getattr(self, k)[:] = inputs[k]

    def cost_of(self, plan: np.ndarray) -> float:
        """The cost of a plan (physical inputs) from the current x0 and P."""
        self.plan[:] = plan
        self._cost_run()
        return float(self.plan_cost[0])


def make_solver(config: DeviceConfig) -> tuple[RtiSolver, ca.Function]:
    """A solver with its own buffers around the compiled RTI step, and the step's symbolic original."""
    built = compiled_rti(config)
    rows = NeedleModel(config.needle).geometry_table.stacked(MAP_COLUMNS)
    return RtiSolver(built, Layout(config.needle.modes, config.mpc.horizon_steps), rows), built.symbolic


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

    The turn budget (``mpc.turn_budget_rev``): the rotation commanded since :meth:`reset` is counted
    (``turned_rad``, the integral of the commanded speed's magnitude: what the drive is told to turn).
    Each solve prices turning by :func:`turn_price` and bounds the rotation speed to what is left
    over the next MPC period; no half-turn start is tried once less than a half turn is left; and
    every command is clipped so that the count never passes the budget.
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
        self._w_max = config.limits.max_rotation_speed_rad_s if rotation else 0.0
        self._budgeted = config.mpc.turn_budget and rotation  # the one place this is decided
        self._budget_rad = 2.0 * math.pi * config.mpc.turn_budget_rev if self._budgeted else math.inf
        self._scalars = slice(self._layout.scalar(Layout.SCALARS[0]), self._layout.n_params)
        self._since = math.inf
        self._held: ControlOutput | None = None
        self._pending: Job[ControlOutput] | None = None
        self._abandoned: Job[ControlOutput] | None = None  # dropped by reset() while it ran
        self._needs_clear = False
        self._due = 0
        self._period = 0
        self.late_solves = 0  # plans not done when due (held the last plan meanwhile)
        self.reset()

    @property
    def solver(self) -> RtiSolver:
        """The RTI solver and its buffers (benches time its calls on the states of real runs)."""
        return self._solver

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
        self.turned_rad = 0.0  # the rotation commanded in this insertion (the turn budget's count)
        self._budget_spent = False

    def _choose_linearisation_point(self) -> float:
        """Start the RTI step from the cheapest of the shifted plan and two half turns of the bevel;
        returns the chosen start's cost (which :meth:`_globalise` compares against).

        A Gauss-Newton step cannot leave a bevel pointing straight away from where it should: there
        the cost is at a maximum in phi and its gradient vanishes. Comparing the shifted plan with a
        half turn either way (their costs by rollout, in one generated call) gets it out. A half turn
        must cost ``_SWITCH_MARGIN`` less than the shifted plan to replace it.
        """
        s = self._solver
        shifted_cost, *turns = s.candidates().tolist()
        best, best_cost = -1, shifted_cost * (1.0 - _SWITCH_MARGIN)
        for i, cost in enumerate(turns):
            if cost < best_cost:
                best, best_cost = i, cost
        if best < 0:
            return shifted_cost
        s.U[:] = s.turn_plans[best]
        s.lam_x[:] = 0.0
        s.lam_a[:] = 0.0
        return best_cost

    def _globalise(self, cost_start: float | None = None) -> float | None:
        """Backtrack the RTI step when the full Gauss-Newton step raises the true cost; the fraction kept
        (None: a cost is not finite, and the step fails rather than apply a plan it cannot rate).

        Real-time iteration takes the QP's full step. Far from the optimum in phi (a bevel to be turned
        half a turn) the linearised bevel direction is poor and the full step can overshoot to a plan
        that costs more than the one it was linearised at: then the half-turn start wins again at the
        next solve, the QP jumps past it again, and the first input stays near zero. The bevel stayed put
        for 45 mm of one paper insertion (seed 1028 at 70 mm ended 1.91 mm off). A plan between the
        linearisation point and the QP's solution meets every bound both meet (the bounds are linear),
        so the step is halved until the rollout cost is no higher than at the start (the full step's
        cost comes with the RTI step; at most three more rollouts), else the start itself is kept.
        ``cost_start``: the start's cost when the caller has it (from the same x0 and P); by default
        the RTI step's cost at its linearisation point.
        """
        s = self._solver
        if cost_start is None:
            cost_start = float(s.cost[0])
        cost_full = float(s.cost_new[0])  # the RTI step's rollout of its plan
        if not (math.isfinite(cost_start) and math.isfinite(cost_full)):
            return None
        if cost_full <= cost_start:
            return 1.0
        start = s.U.copy()
        delta = s.U_new - start
        for fraction in (0.5, 0.25, 0.125):
            plan = start + fraction * delta
            if s.cost_of(plan) <= cost_start:
                s.U_new[:] = plan
                return fraction
        s.U_new[:] = start
        return 0.0

    def _clear(self) -> None:
        s = self._solver
        s.U[:] = 0.0
        s.lam_x[:] = 0.0
        s.lam_a[:] = 0.0
        self._needs_clear = False

    def step(self, inputs: ControlInputs) -> ControlOutput:
        out = self._step(inputs)
        w = out.rotation_velocity_rad_s
        if w:
            left = max(self._budget_rad - self.turned_rad, 0.0) / inputs.dt_s
            if abs(w) > left:  # the plan was solved before the last turns were counted
                out = dataclasses.replace(out, rotation_velocity_rad_s=math.copysign(left, w))
                # what the drive is told: the next solve predicts (and prices changes) from it
                self._u_prev = (out.insertion_velocity_m_s, out.rotation_velocity_rad_s)
            self.turned_rad += abs(out.rotation_velocity_rad_s) * inputs.dt_s
            if self.turned_rad >= self._budget_rad * (1.0 - 1e-9) and not self._budget_spent:
                self._budget_spent = True
                logger.info("turn budget of %.2f revolutions used up at %.1f mm of %.1f: the bevel turns no more "
                            "in this insertion", self._budget_rad / (2.0 * math.pi), inputs.depth_m * 1e3,
                            inputs.target_depth_m * 1e3)
        return out

    def _step(self, inputs: ControlInputs) -> ControlOutput:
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
        # the turn budget, counted to when the plan takes effect (the current command runs until then)
        turned_rad = self.turned_rad + abs(u_now[1]) * delay_s
        left_rad = max(self._budget_rad - turned_rad, 0.0)
        w_max = min(self._w_max, left_rad / self._dt)
        price = turn_price(self._mpc, turned_rad, inputs.depth_m, inputs.target_depth_m) if self._budgeted else 1.0
        half_turns = self._rotation and left_rad >= math.pi

        def solve() -> ControlOutput:
            t0, c0 = time.perf_counter(), time.thread_time()
            gate = _GateWaits(self._worker.gate if self._worker is not None else None)
            out = self._solve(inputs, est, v_ref, u_now, delay_s, w_max, price, half_turns, gate)
            # the step's time is its own: its waits at the gate (for the loop's tick to end) are apart;
            # its thread's CPU time beside it (what is left of the wall time: other threads, the host)
            return out.with_time(time.perf_counter() - t0 - gate.waited_s, gate.waited_s, time.thread_time() - c0)

        if self._worker is not None:
            self._pending = self._worker.submit(solve)
        else:
            job: Job[ControlOutput] = Job(solve)
            job.run()
            self._pending = job

    def _solve(self, inputs: ControlInputs, est: ModelState, v_ref: float, u_now: tuple[float, float],
               delay_s: float, w_max: float, price: float, half_turns: bool, gate: _GateWaits) -> ControlOutput:
        """One RTI step from ``est`` predicted ``delay_s`` ahead under the inputs ``u_now`` applied meanwhile;
        rotation bounded to ``w_max`` and priced by ``price`` (the turn budget's), half-turn starts tried
        if ``half_turns``; its Python waits at ``gate`` for the loop's tick to end."""
        s, n = self._solver, self._layout.n
        gate()  # the Python below runs between the control loop's ticks
        s0 = est.s_m + u_now[0] * delay_s
        s.x0[0], s.x0[1] = s0, est.phi_rad + u_now[1] * delay_s
        s.x0[2:2 + n], s.x0[2 + n:] = est.m_x, est.m_y
        # warm start (the previous plan and its duals shifted by one step) and bounds
        s_end = s.prepare(self.solves > 0, v_ref, est.axial_force_n, u_now, w_max, s0)
        s.set_maps(self._model.geometry_key(s0), self._model.geometry_key(s_end), est.axial_force_n)
        gx, gy = est.guide_offset_m
        s.P[self._scalars] = (  # in the order of Layout.SCALARS
            s0, s_end, est.bevel_force_n, gx, gy, inputs.target_x_m, inputs.target_y_m,
            max(inputs.target_depth_m, 1e-3), v_ref, u_now[0], u_now[1], max(0.0, inputs.target_depth_m - s_end),
            self._mpc.step_damping, price)
        cost_start = self._choose_linearisation_point() if half_turns else None
        s.run()  # compiled: releases the GIL
        gate()
        self.solves += 1
        u_new = s.U_new
        kkt = float(s.kkt[0])
        # every input of the plan enters its cost (the input residuals): a NaN or an infinity in the plan
        # makes cost_new non-finite (the KKT residual's max would pass over a NaN)
        if not (math.isfinite(float(s.cost_new[0])) and math.isfinite(kkt)) or kkt > self._mpc.kkt_tolerance:
            return ControlOutput(0.0, 0.0, f"failed: QP not solved (KKT residual {kkt:.3g})", 0.0)
        step = self._globalise(cost_start)
        if step is None:
            return ControlOutput(0.0, 0.0, "failed: the plan's predicted cost is not finite", 0.0)
        v, w = float(u_new[0]), float(u_new[1]) if self._rotation else 0.0  # (the QP's zero is ~1e-17)
        # The KKT check above admits a primal residual of kkt_tolerance in the scaled inputs: the bounds'
        # tolerance is the same in physical units (a fixed 1e-9 m/s refused solutions the KKT check had
        # passed: one insertion of 210 in the study faulted on it). Within it, the command is clipped.
        lim = self._cfg.limits
        tol_v = self._mpc.kkt_tolerance * lim.max_insertion_speed_m_s
        tol_w = self._mpc.kkt_tolerance * lim.max_rotation_speed_rad_s
        if not (s.lbu[0] - tol_v <= v <= s.ubu[0] + tol_v and s.lbu[1] - tol_w <= w <= s.ubu[1] + tol_w):
            return ControlOutput(0.0, 0.0, f"failed: QP solution outside the input bounds (v {v:.6g} m/s in "
                                 f"[{s.lbu[0]:.6g}, {s.ubu[0]:.6g}], w {w:.6g} rad/s in [{s.lbu[1]:.6g}, "
                                 f"{s.ubu[1]:.6g}])", 0.0)
        v, w = min(max(v, float(s.lbu[0])), float(s.ubu[0])), min(max(w, float(s.lbu[1])), float(s.ubu[1]))
        needle, tau = self._cfg.needle, self._mpc.drive_response_s
        force = needle.moving_mass_kg * (v - u_now[0]) / tau + est.axial_force_n
        torque = needle.rotation_inertia_kg_m2 * (w - u_now[1]) / tau
        # the predicted path is the QP's plan's: shown only when that plan is the one applied
        tips = s.tip_path.tolist()
        path = tuple(zip(tips[0::2], tips[1::2], s.depth_path.tolist(), strict=True)) if step == 1.0 else ()
        return ControlOutput(v, w, "ok", 0.0, iterations=1, cost=float(s.cost[0]), predicted_tip_path_m=path,
                             planned_force_n=force, planned_torque_nm=torque)


class _GateWaits:
    """A solve's passage through the worker's real-time gate (none: a solve in the caller's thread),
    and the seconds it has waited there."""

    __slots__ = ("_gate", "waited_s")

    def __init__(self, gate: RealtimeGate | None) -> None:
        self._gate = gate
        self.waited_s = 0.0

    def __call__(self) -> None:
        if self._gate is not None:
            self.waited_s += self._gate.wait()


def make_mpc(config: DeviceConfig, *, worker: SolveWorker | None = None) -> NonlinearMpc:
    """The registry's "mpc": rotation as the config allows it."""
    return NonlinearMpc(config, allow_rotation=config.mpc.allow_rotation, worker=worker)


def make_mpc_no_rotation(config: DeviceConfig, *, worker: SolveWorker | None = None) -> NonlinearMpc:
    """The registry's "mpc-no-rotation": the paper's M_u = 0 comparison."""
    return NonlinearMpc(config, allow_rotation=False, worker=worker)
