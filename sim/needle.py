"""The needle-tissue plant: the paper's (n+2)-DOF model, an assumed-modes needle in layered tissue.

Generalised coordinates, as in the paper's eq. (2): the rail ``s``, the rotation ``phi``, and ``n``
assumed modes of the elastic needle in each of two bending planes, expressed in the frame that turns
with the holder (the paper's moving frame O1 xi eta zeta). The kinetic energy of the bent, turning
needle then gives the paper's terms: the rotational inertia ``I2 + m3 sum(q^2)``, the Coriolis
coupling ``2 m3 phi' sum(q q')``, the centrifugal softening ``-m3 phi'^2 q``, plus the gyroscopic
coupling between the planes. Modes are those of a cantilever clamped in the holder (physics.md),
normalised so that ``int phi_i^2 = L`` (hence ``M_ff = m3 I`` and ``K_ii = EI beta_i^4 L``).

Forces on the needle, in the inertial frame and then projected on the modes:
- the template guide ``guide_distance`` in front of the skin: a stiff spring at the needle point
  that sits in it, pulling towards the guide hole (offset by the template error);
- tissue along the inserted length: springs to the *cut path* (where the tip passed each depth,
  relaxing slowly towards the needle: path memory), layered stiffness, inclusions, and damping;
- the bevel at the tip: a lateral force along the bevel direction, which turns with ``phi``
  (a 180 degree rotation flips it), while the tip cuts;
- the axial resistance ``F_w`` (Okamura 2004: pre-puncture stiffness, puncture, cutting, shaft
  friction growing with depth, and with the speed where the scenario gives it a viscous share) on the
  rail, and as axial compression of the needle (geometric stiffness); the resistant torque ``M_w``
  from shaft friction on the rotation.

Integration: the modes by Newmark's average-acceleration rule (implicit, unconditionally stable for
the stiff supported modes, no numerical damping), the rail and the rotation by implicit Euler on
their velocity with exact stick-slip (Karnopp) friction, at a fixed step. No randomness
here: a run is a function of its scenario.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim import kernels
from sim.scenario import Scenario

_GRID_M = 2.5e-4  # spatial grid of the mode tables and of the cut path


def _beta_l(n: int) -> np.ndarray:
    """Roots of cos(x) cosh(x) = -1 (clamped-free beam): 1.8751, 4.6941, 7.8548, ..."""
    roots = []
    for i in range(1, n + 1):
        x = (2 * i - 1) * math.pi / 2
        for _ in range(50):
            f = math.cos(x) * math.cosh(x) + 1.0
            df = -math.sin(x) * math.cosh(x) + math.cos(x) * math.sinh(x)
            x -= f / df
        roots.append(x)
    return np.array(roots)


@dataclass(frozen=True)
class Modes:
    """Cantilever mode shapes tabulated on a grid over the needle, x = 0 at the holder."""

    length_m: float
    beta_l: np.ndarray  # (n,)
    x: np.ndarray  # (g,)
    phi: np.ndarray  # (g, n)
    dphi: np.ndarray  # (g, n) d/dx
    geometric: np.ndarray  # (n, n) int phi_i' phi_j' dx

    @classmethod
    def cantilever(cls, length_m: float, n: int) -> Modes:
        bl = _beta_l(n)
        x = np.linspace(0.0, length_m, int(round(length_m / _GRID_M)) + 1)
        b = bl / length_m
        bx = np.outer(x, b)
        sigma = (np.cosh(bl) + np.cos(bl)) / (np.sinh(bl) + np.sin(bl))
        phi = np.cosh(bx) - np.cos(bx) - sigma * (np.sinh(bx) - np.sin(bx))
        dphi = b * (np.sinh(bx) + np.sin(bx) - sigma * (np.cosh(bx) - np.cos(bx)))
        norm = np.sqrt(np.trapezoid(phi**2, x, axis=0) / length_m)  # int phi^2 = L
        phi, dphi = phi / norm, dphi / norm
        geometric = np.trapezoid(dphi[:, :, None] * dphi[:, None, :], x, axis=0)
        return cls(length_m, bl, x, phi, dphi, geometric)

    def at(self, xi: float) -> tuple[np.ndarray, np.ndarray]:
        """Mode values and slopes at one point (linear interpolation in the table)."""
        u = min(max(xi / _GRID_M, 0.0), len(self.x) - 1.000001)
        i = int(u)
        f = u - i
        return (1 - f) * self.phi[i] + f * self.phi[i + 1], (1 - f) * self.dphi[i] + f * self.dphi[i + 1]


@dataclass
class NeedleState:
    """Everything that evolves, in SI units. ``a``/``b``: modal coordinates in the turning frame."""

    s: float = 0.0
    v: float = 0.0
    phi: float = 0.0
    omega: float = 0.0
    a: np.ndarray | None = None
    b: np.ndarray | None = None
    da: np.ndarray | None = None
    db: np.ndarray | None = None
    dda: np.ndarray | None = None
    ddb: np.ndarray | None = None
    alpha: float = 0.0
    accel: float = 0.0
    cut_depth: float = 0.0  # deepest point the tip has cut
    punctured: bool = False
    time_s: float = 0.0


@dataclass(frozen=True)
class Outputs:
    """What the world would measure, in the inertial frame unless said otherwise."""

    tip_m: tuple[float, float, float]
    heading: tuple[float, float]  # tip slope dx/dz, dy/dz
    axial_resistance_n: float  # F_w, pushing the needle back
    resist_torque_nm: float  # M_w, opposing the rotation
    base_force_body_n: tuple[float, float, float]  # on the F/T sensor, in the turning sensor frame
    base_torque_body_nm: tuple[float, float, float]
    lateral_force_energy_j: float  # 1/2 int k_t (w - w_path)^2: tissue trauma proxy
    insertion_depth_m: float


class NeedleTissue:
    """The plant. Drive forces in, one fixed step at a time.

    Example::

        plant = NeedleTissue(load_scenario("paper"), bevel_angle_rad=0.3, guide_offset_m=(1e-4, 0.0))
        plant.step(force_u_n=..., torque_u_nm=...)
    """

    def __init__(self, scenario: Scenario, *, bevel_angle_rad: float = 0.0, initial_phi_rad: float = 0.0,
                 guide_offset_m: tuple[float, float] = (0.0, 0.0), target_drift_dir: float = 0.0,
                 forces_by_depth: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> None:
        sc = scenario
        self.scenario = sc
        self.dt = sc.integration.dt_ms * 1e-3
        self.L = sc.needle.length_m
        self.n = sc.needle.modes
        self.modes = Modes.cantilever(self.L, self.n)
        self.EI = sc.needle.bending_stiffness_nm2
        self.mu = sc.needle.mass_per_length_kg_m
        self.m3 = self.mu * self.L
        n = self.n
        beta = self.modes.beta_l / self.L
        self.k_modal = self.EI * beta**4 * self.L  # K_ii
        self.omega_free = np.sqrt(self.k_modal / self.m3)
        self.c_modal = 2.0 * sc.needle.damping_ratio * self.omega_free * self.m3
        self.bevel_body = (math.cos(bevel_angle_rad), math.sin(bevel_angle_rad))
        self.guide_offset = np.array(guide_offset_m, dtype=float)
        self.guide_z = -sc.template.guide_distance_mm * 1e-3
        self.k_guide = sc.template.stiffness_n_per_mm * 1e3
        self.k_t = sc.tissue.stiffness_n_per_mm2 * 1e6
        self.c_t = sc.tissue.damping_n_s_per_mm2 * 1e6
        self.tau_r = sc.tissue.relaxation_s
        self.m_rail = sc.drives.rail_mass_kg + self.m3
        self.i2 = sc.drives.rotation_inertia_kg_m2
        self.forces_by_depth = forces_by_depth
        # the viscous share of the shaft friction per metre inside, N per m/s (a replayed profile has its own)
        self._viscous_n_s_per_m2 = 0.0 if forces_by_depth is not None else sc.friction.viscous_n_s_per_mm2 * 1e6
        self.target_drift_dir = target_drift_dir
        #: An external lateral load at the tip (inertial x, y; N), for verification against closed forms.
        self.tip_load_n = np.zeros(2)
        # The cut path and tissue properties on a world grid z = 0 .. max depth.
        self.z = np.arange(0.0, 0.16 + _GRID_M / 2, _GRID_M)
        self.path = np.zeros((len(self.z), 2))
        self.k_factor, self._layer_factor = self._stiffness_profile()
        self.st = NeedleState(phi=initial_phi_rad)  # the per-plane arrays become views of q below
        self._forces = (0.0, 0.0)
        self._tip_force_body = np.zeros(2)  # bevel (and inclusion) force on the tip, turning frame
        self._idx = slice(0, 0)
        self._out: Outputs | None = None
        two = 2 * n
        self._k0 = np.diag(self.k_modal)
        self._rows_buf = np.zeros((len(self.z), n))  # mode values at the tissue points (kernels fill it)
        self._zero2 = np.zeros(2)
        self._tip_row = np.ascontiguousarray(self.modes.phi[-1])
        self._steps = 0
        self.q = np.zeros(two)
        self.dq = np.zeros(two)
        self.ddq = np.zeros(two)
        # the state's per-plane arrays are views of q, dq, ddq
        st = self.st
        st.a, st.b, st.da, st.db, st.dda, st.ddb = self.q[:n], self.q[n:], self.dq[:n], self.dq[n:], \
            self.ddq[:n], self.ddq[n:]
        self._settle_in_guide()

    def _settle_in_guide(self) -> None:
        """Start at rest in static equilibrium: the needle already passes through the (offset) guide hole,
        as it does once the physician has fitted it, instead of being snapped into it at t = 0."""
        x_g = self.guide_z - self.st.s + self.L
        if not 0.0 < x_g < self.L or not self.guide_offset.any():
            return
        p_g, _ = self.modes.at(x_g)
        k = self._k0 + self.k_guide * np.outer(p_g, p_g)
        n = self.n
        c, s = math.cos(self.st.phi), math.sin(self.st.phi)
        offset_body = np.array([[c, s], [-s, c]]) @ self.guide_offset
        for plane in range(2):
            self.q[plane * n:(plane + 1) * n] = np.linalg.solve(k, self.k_guide * offset_body[plane] * p_g)

    # --- tissue profile -------------------------------------------------------------------------

    def _stiffness_profile(self) -> tuple[np.ndarray, np.ndarray]:
        """Tissue stiffness factor on the grid (layers times inclusions: the support along the shaft),
        and the layers' alone."""
        z_mm = self.z * 1e3
        factor = np.ones_like(z_mm)
        for layer in self.scenario.tissue.layers:
            factor[z_mm >= layer.depth_mm] = layer.stiffness_factor
        inclusion = np.ones_like(z_mm)
        for inc in self.scenario.tissue.inclusions:
            weight = np.array([inc.weight(z) for z in z_mm])
            inclusion *= 1.0 + (inc.stiffness_factor - 1.0) * weight
        return factor * inclusion, factor

    def _inclusion_factor_at(self, depth_m: float) -> float:
        """The inclusions' stiffness factor at the tip's exact depth, not at a grid point: on the 0.25 mm
        grid a 1 mm edge rose in four steps of up to 42 % within one 0.5 ms step, which stalled the
        rail and released the bevel force at once (the F/T sensor then rang past its range)."""
        factor = 1.0
        for inc in self.scenario.tissue.inclusions:
            factor *= 1.0 + (inc.stiffness_factor - 1.0) * inc.weight(depth_m * 1e3)
        return factor

    def _inclusion_push(self, tip_depth: float, tip_x: float) -> float:
        """Lateral force (x) an inclusion off the line puts on the tip passing it: away from its centre."""
        push = 0.0
        for inc in self.scenario.tissue.inclusions:
            weight = inc.weight(tip_depth * 1e3)
            if weight > 0.0:
                dx = tip_x - inc.offset_mm * 1e-3
                push += weight * (inc.stiffness_factor - 1.0) * self.scenario.tip.bevel_force_n * math.copysign(
                    math.exp(-((dx / 2e-3) ** 2)), dx if dx != 0 else -inc.offset_mm or 1.0)
        return push

    def target_m(self, target_depth_m: float) -> tuple[float, float, float]:
        """Where the target is now: it drifts laterally with the insertion (needle drag)."""
        motion = self.scenario.target.motion_mm * 1e-3 * min(1.0, max(0.0, self.st.cut_depth / target_depth_m))
        return (motion * math.cos(self.target_drift_dir), motion * math.sin(self.target_drift_dir), target_depth_m)

    # --- axial loads ----------------------------------------------------------------------------

    def _axial_loads(self, moving_forward: bool) -> tuple[float, float]:
        """(Coulomb limit of the axial resistance, elastic force) on the rail, in N.

        Before the skin is punctured the tissue surface is pushed in (pre-puncture stiffness,
        Okamura 2004); after, shaft friction grows with the inserted length and the tip cuts while
        it advances (more in stiffer layers and inclusions)."""
        sc, st = self.scenario, self.st
        if self.forces_by_depth is not None:
            depths, f_w, _m = self.forces_by_depth
            return (float(np.interp(st.s, depths, f_w)) if st.s > 0 else 0.0), 0.0
        if not st.punctured:
            if st.s <= 0:
                return 0.0, 0.0
            k = sc.tip.prepuncture_stiffness_n_per_mm * 1e3
            return 0.0, k * st.s * (1.0 + st.s / 0.01)
        inside = max(st.s, 0.0)
        limit = sc.friction.n_per_mm * 1e3 * inside
        if moving_forward and st.s >= st.cut_depth - 1e-6:
            i = min(int(inside / _GRID_M), len(self.z) - 1)
            limit += sc.tip.cutting_force_n * self._layer_factor[i] * self._inclusion_factor_at(inside)
        return limit, 0.0

    def _torque_limit(self) -> float:
        """Coulomb limit of the resistant torque M_w: shaft friction times the needle radius."""
        if self.forces_by_depth is not None:
            depths, _f, m_w = self.forces_by_depth
            return float(np.interp(self.st.s, depths, m_w)) if self.st.s > 0 else 0.0
        inside = max(self.st.s, 0.0) if self.st.punctured else 0.0
        return self.scenario.friction.n_per_mm * 1e3 * inside * self.scenario.needle.outer_diameter_mm * 5e-4

    @staticmethod
    def _coulomb_step(v: float, drive: float, limit: float, inertia: float, dt: float) -> tuple[float, float]:
        """Implicit stick-slip (Karnopp) update: (new velocity, friction force acting, opposing motion)."""
        v_free = v + dt * drive / inertia
        stop = inertia * abs(v_free) / dt
        if stop <= limit:  # friction can hold it this step: stick
            return 0.0, inertia * v_free / dt
        sign = 1.0 if v_free > 0 else -1.0
        return v_free - sign * limit * dt / inertia, sign * limit

    # --- the step -------------------------------------------------------------------------------

    def step(self, *, force_u_n: float, torque_u_nm: float) -> None:
        """Advance one fixed step under the drives' force and torque."""
        st, dt = self.st, self.dt
        # Rail: the drive's force against the elastic pre-puncture load and Coulomb resistance.
        limit, elastic = self._axial_loads(moving_forward=st.v + dt * (force_u_n / self.m_rail) > 0)
        v, friction = self._coulomb_step(st.v, force_u_n - elastic, limit, self.m_rail, dt)
        if self._viscous_n_s_per_m2 and st.punctured and st.s > 0.0:
            # the viscous share grows with the inserted length; implicit: it cannot reverse the motion
            damping = self._viscous_n_s_per_m2 * st.s
            v /= 1.0 + dt * damping / self.m_rail
            friction += damping * v
        f_w = friction + elastic
        st.accel = (v - st.v) / dt
        st.v = v
        st.s += v * dt
        if not st.punctured and st.s > 0:
            if elastic >= self.scenario.tip.puncture_force_n or self.forces_by_depth is not None:
                st.punctured = True
        # Rotation: the paper's coupling terms (from the last step) and Coulomb shaft friction.
        aa, ada, cross, _wa, _wb = kernels.modal_sums(self.q, self.dq, self.ddq, self._tip_row)
        i_eff = self.i2 + self.m3 * aa
        coupling = 2 * self.m3 * ada * st.omega + self.m3 * cross
        w, m_w = self._coulomb_step(st.omega, torque_u_nm - coupling, self._torque_limit(), i_eff, dt)
        st.alpha = (w - st.omega) / dt
        st.omega = w
        st.phi += w * dt
        self._forces = (f_w, m_w)
        idx = self._advance_cut()
        self._modes_step(f_w, idx)
        st.time_s += dt
        self._out = None

    @property
    def outputs(self) -> Outputs:
        """What the world would measure now (computed on demand: sensors sample it once per SYNC)."""
        if self._out is None:
            self._out = self._compute_outputs(self._idx, self._forces[0])
        return self._out

    def _tissue_points(self) -> slice:
        """The world grid points inside the tissue the needle occupies now (a slice: no copies)."""
        st = self.st
        depth = st.cut_depth if st.punctured else 0.0
        tip = min(st.s, depth)
        return slice(0, min(int(max(tip, 0.0) / _GRID_M), len(self.z)))

    def _advance_cut(self) -> slice:
        st = self.st
        if st.punctured and st.s > st.cut_depth:
            # The tip cuts new tissue: the path there is where the tip is now.
            tip_x, tip_y = self._tip_inertial()
            k0 = min(int(st.cut_depth / _GRID_M) + 1, len(self.z))
            k1 = min(int(st.s / _GRID_M) + 1, len(self.z))
            self.path[k0:k1] = (tip_x, tip_y)
            st.cut_depth = st.s
        return self._tissue_points()

    def _tip_inertial(self) -> tuple[float, float]:
        st = self.st
        _aa, _ada, _cross, wa, wb = kernels.modal_sums(self.q, self.dq, self.ddq, self._tip_row)
        c, s = math.cos(st.phi), math.sin(st.phi)
        return c * wa - s * wb, s * wa + c * wb

    def _modes_step(self, f_w: float, idx: slice) -> None:
        """One Newmark step of the bending modes (compiled: ``sim.kernels.modes_step``)."""
        st = self.st
        # Bevel force at the tip while it cuts, fixed in the turning frame; an inclusion's push.
        if st.punctured and st.v > 0 and st.s >= st.cut_depth - 1e-6:
            cutting = math.tanh(st.v / (self.scenario.tip.cutting_speed_mm_s * 1e-3))  # builds up with the speed
            fb = self.scenario.tip.bevel_force_n * self._inclusion_factor_at(st.s) * cutting
            fa, fb_ = fb * self.bevel_body[0], fb * self.bevel_body[1]
            if self.scenario.tissue.inclusions:  # the tip deflected as it cuts into the hard tissue
                push = self._inclusion_push(st.s, self._tip_inertial()[0]) * cutting
                fa, fb_ = fa + math.cos(st.phi) * push, fb_ - math.sin(st.phi) * push
            self._tip_force_body = np.array((fa, fb_))
        else:
            self._tip_force_body = self._zero2
        self._steps += 1
        stop = idx.stop
        kernels.modes_step(self.q, self.dq, self.ddq, self.path, self._rows_buf, self.modes.phi, self.z,
                           self.k_factor, self.k_modal, self.c_modal, self.modes.geometric, self.guide_offset,
                           self._tip_force_body, self.tip_load_n, stop, st.s, st.phi, st.omega, st.alpha, f_w,
                           self.m3, self.dt, self.L, _GRID_M, self.guide_z, self.k_guide, self.k_t, self.c_t,
                           self.tau_r, stop > 0 and self.tau_r < 1e5 and self._steps % 4 == 0)
        self._idx = idx

    def _compute_outputs(self, idx: slice, f_w: float) -> Outputs:
        st, modes = self.st, self.modes
        c, s = math.cos(st.phi), math.sin(st.phi)
        tip_x, tip_y = self._tip_inertial()
        d_tip = modes.dphi[-1]
        ha, hb = float(d_tip @ st.a), float(d_tip @ st.b)
        heading = (c * ha - s * hb, s * ha + c * hb)
        # Forces on the needle (body frame) -> what the F/T sensor at the base carries.
        fx = fy = mx = my = 0.0
        energy = 0.0
        if idx.stop > 0:
            fx, fy, mx, my, energy = kernels.tissue_loads(self.q, self.path, self._rows_buf, self.z, self.k_factor,
                                                          idx.stop, st.s, st.phi, self.L, _GRID_M, self.k_t)
        x_g = self.guide_z - st.s + self.L
        if 0.0 < x_g < self.L:
            p_g, _ = modes.at(x_g)
            g_body = np.array([[c, s], [-s, c]]) @ self.guide_offset
            gx = -self.k_guide * (float(p_g @ st.a) - g_body[0])
            gy = -self.k_guide * (float(p_g @ st.b) - g_body[1])
            fx, fy = fx + gx, fy + gy
            mx, my = mx - x_g * gy, my + x_g * gx
        # The bevel's force acts at the tip (x = L): the holder carries it too.
        bx, by = float(self._tip_force_body[0]), float(self._tip_force_body[1])
        fx, fy = fx + bx, fy + by
        mx, my = mx - self.L * by, my + self.L * bx
        depth = st.s if st.punctured else 0.0
        return Outputs(
            tip_m=(tip_x, tip_y, max(depth, 0.0)), heading=heading, axial_resistance_n=f_w,
            resist_torque_nm=self._forces[1], base_force_body_n=(fx, fy, -f_w),
            base_torque_body_nm=(mx, my, -self._forces[1]), lateral_force_energy_j=energy,
            insertion_depth_m=max(depth, 0.0),
        )

    # --- diagnostics for tests and benches ---------------------------------------------------------

    def modal_energy(self) -> float:
        """Kinetic + strain energy of the bending modes (the turning frame at rest)."""
        st = self.st
        q = np.concatenate([st.a, st.b])
        dq = np.concatenate([st.da, st.db])
        k = np.diag(np.concatenate([self.k_modal, self.k_modal]))
        return 0.5 * self.m3 * float(dq @ dq) + 0.5 * float(q @ k @ q)
