"""The needle state from what the robot measures: a Kalman filter on the reduced needle model.

Inputs, each period: the encoders (rail ``s``, rotation ``phi`` and their speeds), the 6-axis F/T
sensor at the needle base, and, when present, the image-based tip tracker (delayed, noisy, slow).
The device never reads the sim's state.

The filter's state, per bending plane x and y: the cut path's modal moments ``m`` and its first
moments ``m0``, ``m1`` (device/needle_model.py); shared: the template hole's offset ``g`` (x, y),
the bevel force factor (the calibrated force times it; it absorbs most of the tissue's stiffness
mismatch), and the F/T sensor's lateral force and moment biases (its sensor frame, random walks:
the bias is estimated, not tared away, because the guide already loads the needle at rest). The
axial force is tared while the needle is at rest at the skin.

Given ``s``, ``phi`` and the speed from the encoders the model is linear in this state, so the
filter is an exact linear time-varying Kalman filter:

- predict every period: the tip writes the path it cuts (``dm/ds = phi(L) w_tip - H G^-1 m``), the
  path creeps towards the needle, the biases walk; the newly cut path carries the model's error;
- update with the F/T sensor (every ``ft_update_every`` periods): lateral forces and moments in the
  turning sensor frame, which the bevel, the tissue springs and the guide explain;
- update with each tracker fix when it arrives: its latency is handled by comparing it with the tip
  the filter predicted at the time it was imaged (kept for the last second), then correcting the
  current state (a first-order delayed-measurement update).

``update`` returns the tip pose and heading, and the model state the MPC starts its prediction from.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import deque
from dataclasses import dataclass

import numpy as np

from device import filter_kernels
from device.canbus import Measurements
from device.config import EstimatorConfig, NeedleModelConfig
from device.needle_model import NeedleModel, Statics

logger = logging.getLogger(__name__)

_STATICS_STEP_M = 5e-5  # recompute the model's maps when the depth moved this much
_STATICS_FORCE_N = 0.05  # ... or the axial force changed this much
_BIAS_ARM_M = 0.02  # the moment biases' prior: the force bias at 20 mm
_REACQUIRE_SPREAD_SIGMA = 3.0  # gated fixes agree: each within this many gate sigmas of their mean
_REACQUIRE_GATE_SHARE = 0.25  # a re-acquired fix passes at this share of the gate (18.4 -> 4.6)
_REACQUIRE_MAX_DOUBLINGS = 20  # the covariance is widened by at most 4^20


@dataclass(frozen=True)
class ModelState:
    """What the MPC needs to predict from: the reduced model's state and its estimated parameters."""

    s_m: float
    phi_rad: float
    m_x: np.ndarray
    m_y: np.ndarray
    guide_offset_m: tuple[float, float]
    bevel_force_n: float  # calibrated force times the estimated factor
    axial_force_n: float  # F_w, the measured feedforward (compressive > 0)


@dataclass(frozen=True)
class TipEstimate:
    x_m: float
    y_m: float
    z_m: float
    slope_x: float
    slope_y: float
    source: str  # "imaging" (recent fixes) or "encoders" (model, encoders and F/T only)
    model: ModelState | None = None
    valid: bool = True  # False: the filter diverged this period and was reset (the loop faults)
    # the tip at rest: where it springs back to once the insertion stops and the bevel no longer loads it
    # (None: as x_m, y_m). Every controller aims with it (device/controller.py).
    rest_x_m: float | None = None
    rest_y_m: float | None = None

    @property
    def lateral_error_m(self) -> float:
        return math.hypot(self.x_m, self.y_m)


@dataclass(frozen=True)
class _Fix:
    x_m: float
    y_m: float
    imaged_at_s: float
    sigma_m: float


class NeedleEstimator:
    """Thread-safe: ``on_imaging`` is called from the Zenoh thread, ``update`` from the control loop."""

    def __init__(self, needle: NeedleModelConfig, cfg: EstimatorConfig) -> None:
        self.model = NeedleModel(needle)
        self._needle = needle
        self._cfg = cfg
        n = self.model.n
        self.n = n
        # state layout: m_x, m0_x, m1_x | m_y, m0_y, m1_y | g_x, g_y | bevel factor | F/T biases
        self._ig = 2 * n + 4  # g_x, g_y
        self._ib = 2 * n + 6  # bevel factor
        self._ibias = 2 * n + 7  # F/T bias: fx, fy, mx, my (sensor frame)
        self.dim = 2 * n + 11
        # per plane, the rows that pick its path moments m, m0, m1 and its guide offset out of the state
        self._select = []
        for plane in (0, 1):
            base = plane * (n + 2)
            eye = np.eye(self.dim)
            self._select.append((eye[base:base + n], eye[base + n], eye[base + n + 1], eye[self._ig + plane]))
        r = [cfg.ft_force_sigma_n**2] * 2 + [cfg.ft_torque_sigma_nm**2] * 2
        self._ft_noise = np.diag(r)
        self._lock = threading.Lock()
        self._fixes: deque[_Fix] = deque(maxlen=64)
        self._history: deque[tuple[float, float, float]] = deque(maxlen=1200)  # (t, tip x, tip y) predicted
        self.divergences = 0
        self.fixes_gated = 0  # fixes the outlier gate rejected, ever (published on the state key)
        self.reacquisitions = 0  # model breaks the tracker was re-acquired after, ever (published too)
        self.reacquisitions_refused = 0  # rows of agreeing fixes the F/T sensor did not corroborate, ever
        self.last_break_ft_nis = math.nan  # the F/T's mean normalised innovation the last decision on a row saw
        self._path = np.r_[0:2 * n + 4, self._ib]  # the path moments (both planes) and the bevel factor
        self._gated: deque[tuple[np.ndarray, float]] = deque(maxlen=max(cfg.imaging_reacquire_after, 1))
        filter_kernels.warm_up()  # compiled (or loaded from the cache) now, not in the first period
        self.reset()

    def reset(self) -> None:
        """Back to the prior: a fresh needle at the skin (a new insertion)."""
        cfg, n = self._cfg, self.n
        self.z = np.zeros(self.dim)
        self.z[self._ib] = 1.0
        p = np.zeros(self.dim)
        p[self._ig:self._ig + 2] = cfg.guide_offset_prior_m**2
        p[self._ib] = cfg.bevel_scale_prior**2
        p[self._ibias:self._ibias + 2] = cfg.ft_bias_prior_n**2
        p[self._ibias + 2:self._ibias + 4] = (cfg.ft_bias_prior_n * _BIAS_ARM_M) ** 2
        p[: 2 * n + 4] = 1e-16
        self.P = np.diag(p)
        self._s_prev: float | None = None
        self._s_cut = 0.0
        self._t_prev: float | None = None
        self._tick = 0
        self._last_fix_s = -math.inf
        self._refused: tuple[int, str] | None = None  # (period, why) of the last fix refused on its stamp
        self._start_watch(cfg.registration_watch_from_depth_m)
        self.registration_moved_m = 0.0  # how far the hole's estimate had moved when the watch tripped (0: not)
        self._end_row()
        self._axial_bias = 0.0
        self._axial_tared = False
        self._statics: Statics | None = None
        self._statics_force = 0.0
        self._ahead: tuple[Statics, float] | None = None  # prefetch(): maps one step ahead, and their force
        self._v_last = 0.0
        self._history.clear()
        with self._lock:
            self._fixes.clear()

    @property
    def periods_since_reset(self) -> int:
        """The periods (:meth:`update` calls) since the last :meth:`reset`: a new needle's track's age."""
        return self._tick

    @property
    def fused_since_reset(self) -> bool:
        """Whether a tracker fix has been fused since the last :meth:`reset` (the start interlock reads
        both from another thread: each is one attribute read)."""
        return self._last_fix_s > -math.inf

    def refused_within(self, periods: int) -> str | None:
        """Why the last tracker fix refused on its time stamp (:meth:`on_imaging_refused`) was, if that
        was at most ``periods`` periods ago in this track; else None. Safe from another thread."""
        refused, tick = self._refused, self._tick
        if refused is None or not 0 <= tick - refused[0] <= periods:
            return None
        return refused[1]

    # --- inputs ---------------------------------------------------------------------------------

    def on_imaging_refused(self, why: str) -> None:
        """A tracker fix refused before the filter on its time stamp (captured too long ago, or stamped
        ahead of this clock), ``why`` naming which: the start interlock reports it, not a silent tracker.
        Called from a Zenoh thread: one attribute written."""
        self._refused = (self._tick, why)

    def on_imaging(self, x_m: float, y_m: float, z_m: float, imaged_at_s: float, *,
                   quality: float | None = None) -> None:
        """A tracker fix imaged at ``imaged_at_s`` (the loop's clock, from its capture timestamp).

        Its noise is the calibrated ``imaging_sigma_m``, divided by the tracker's ``quality`` (0, 1] if it
        reports one: a message can widen the noise, never narrow it. The fix is gated in :meth:`update`.
        """
        sigma_m = self._cfg.imaging_sigma_m / quality if quality is not None and 0.0 < quality <= 1.0 \
            else self._cfg.imaging_sigma_m
        with self._lock:
            self._fixes.append(_Fix(x_m, y_m, imaged_at_s, sigma_m))

    # --- the filter ---------------------------------------------------------------------------

    def _maps(self, s: float, f_w: float) -> Statics:
        st = self._statics
        if st is None or abs(st.s_m - s) > _STATICS_STEP_M or abs(self._statics_force - f_w) > _STATICS_FORCE_N:
            ahead = self._ahead  # computed between ticks by prefetch(), if it fits
            if ahead is not None and abs(ahead[0].s_m - s) <= _STATICS_STEP_M and \
                    abs(ahead[1] - f_w) <= _STATICS_FORCE_N:
                st, force = ahead
            else:
                st, force = self.model.statics(s, f_w), f_w
            self._statics, self._statics_force = st, force
        return st

    def prefetch(self) -> None:
        """Compute the model's maps one step ahead of the rail, so the loop finds them ready (a helper
        thread calls this between ticks; the maps cost about a third of an update otherwise)."""
        st, v = self._statics, self._v_last
        if st is None or v == 0.0:
            return
        s_next = max(st.s_m + math.copysign(_STATICS_STEP_M, v), 0.0)
        ahead = self._ahead
        if ahead is not None and abs(ahead[0].s_m - s_next) < 0.5 * _STATICS_STEP_M and \
                abs(ahead[1] - self._statics_force) <= 0.5 * _STATICS_FORCE_N:
            return
        force = self._statics_force
        self._ahead = (self.model.statics(s_next, force), force)

    def _tip_rows(self, st: Statics, cos_phi: float, sin_phi: float, fb_eff: float) -> tuple[np.ndarray, np.ndarray]:
        """Rows mapping the state to the tip x and y (the filter is linear given the encoders)."""
        n = self.n
        hx, hy = np.zeros(self.dim), np.zeros(self.dim)
        hx[0:n] = st.tip_m
        hy[n + 2:2 * n + 2] = st.tip_m
        hx[self._ig] = st.tip_g
        hy[self._ig + 1] = st.tip_g
        hx[self._ib] = st.tip_b * fb_eff * cos_phi
        hy[self._ib] = st.tip_b * fb_eff * sin_phi
        return hx, hy

    def _q_rows(self, st: Statics, plane: int, direction: float, fb_eff: float) -> np.ndarray:
        """(n, dim): the mode coordinates of one plane as a linear function of the state."""
        n = self.n
        rows = np.zeros((n, self.dim))
        base = 0 if plane == 0 else n + 2
        rows[:, base:base + n] = st.q_m
        rows[:, self._ig + plane] = st.q_g
        rows[:, self._ib] = st.q_b * fb_eff * direction
        return rows

    def update(self, meas: Measurements, now_s: float) -> TipEstimate:
        """One period: predict with the encoders, fuse the F/T sensor and any tracker fixes that arrived."""
        cfg, needle = self._cfg, self._needle
        s, phi = meas.rail.position, meas.rotation.position
        v = meas.rail.velocity
        self._v_last = v
        dt = 0.0 if self._t_prev is None else max(0.0, now_s - self._t_prev)
        self._t_prev = now_s
        # axial force: tared at rest at the skin (the rail's zero), then the feedforward F_w
        if abs(v) < 1e-4 and s < 5e-4:
            self._axial_bias = meas.force_n[2] if not self._axial_tared else \
                0.9 * self._axial_bias + 0.1 * meas.force_n[2]
            self._axial_tared = True
        f_w = max(0.0, -(meas.force_n[2] - self._axial_bias))
        st = self._maps(max(s, 0.0), f_w)
        c, sn = math.cos(phi), math.sin(phi)
        cutting = s > self._s_cut and v > 0.0
        fb_eff = needle.bevel_force_n * math.tanh(max(v, 0.0) / needle.cutting_speed_m_s) if cutting else 0.0
        self._predict(st, s, dt, c, sn, fb_eff, cutting)
        self._tick += 1
        if cfg.use_force_torque and self._tick % cfg.ft_update_every == 0 and s > 0.0:
            self._update_ft(st, meas, c, sn, fb_eff)
        hx, hy = self._tip_rows(st, c, sn, fb_eff)
        self._history.append((now_s, float(hx @ self.z), float(hy @ self.z)))
        with self._lock:
            fixes = list(self._fixes)
            self._fixes.clear()
        for fix in fixes:
            if self._update_fix(fix, hx, hy):
                self._last_fix_s = max(self._last_fix_s, fix.imaged_at_s)
        if fixes:
            self._watch_registration(s)
        if not (np.all(np.isfinite(self.z)) and np.all(np.isfinite(self.P))):
            self.divergences += 1
            logger.error("the needle-state filter diverged at depth %.2f mm: reset to its prior", s * 1e3)
            self.reset()
            return TipEstimate(0.0, 0.0, max(s, 0.0), 0.0, 0.0, "encoders", valid=False)
        return self._estimate(st, meas, hx, hy, c, sn, fb_eff, f_w, now_s)

    def _start_watch(self, from_depth_m: float) -> None:
        """The registration watch takes a new reference once the tip passes ``from_depth_m`` (with fixes fused)."""
        self._watch_from_m = from_depth_m
        self._guide_ref: np.ndarray | None = None  # the hole's estimate there
        self.registration_shift_m = 0.0  # the most the hole's estimate has moved from it

    def _watch_registration(self, s: float) -> None:
        """Trip :attr:`registration_moved_m` if the template hole's estimate moved since the watch began.

        A tracker whose registration creeps (a probe pressed aside, a frame that slides) moves each fix
        a little: every one passes the gate, and the filter follows it as any Kalman filter follows its
        measurement, so the controller steers the real tip off by the creep. The encoders and the F/T
        sensor do not follow it, and the state the filter reconciles them with is the template's hole:
        fixed on the robot, so its estimate moves little once the first centimetres are cut (at most
        0.17 mm after 20 mm where nothing moved, ``python -m bench.registration_watch``), but under a
        creeping tracker it moves with a share of the creep (about a quarter). The watch takes the
        hole's estimate as its reference once the tip passes ``registration_watch_from_depth_m`` with
        fixes fused, and trips when it has moved more than ``registration_watch_m`` from there (0:
        measured in :attr:`registration_shift_m`, never tripped); it stays tripped until :meth:`reset`.
        A re-acquisition (the F/T sensor corroborated a break of the model, which a creeping tracker
        never gives) starts the watch again ``registration_watch_from_depth_m`` further on: the tissue
        that threw the needle goes on pushing it, unmodelled, and the filter explains part of that
        with the hole (0.17-0.18 mm after the re-acquisition in one stress run). Called after periods
        that brought tracker fixes. It cannot tell which moved, the tracker or the template, and either
        way the tracker's frame no longer matches the robot's.
        """
        cfg = self._cfg
        if s < self._watch_from_m or self._last_fix_s == -math.inf:
            return
        guide = self.z[self._ig:self._ig + 2]
        if self._guide_ref is None:
            self._guide_ref = guide.copy()
            return
        moved = math.hypot(*(guide - self._guide_ref))
        self.registration_shift_m = max(self.registration_shift_m, moved)
        if cfg.registration_watch_m > 0.0 and moved > cfg.registration_watch_m and not self.registration_moved_m:
            self.registration_moved_m = moved
            logger.warning("the template hole's estimate moved %.3f mm since %.1f mm of depth (at most %.3f): the "
                           "tracker's registration is creeping, or the template moved", moved * 1e3,
                           self._watch_from_m * 1e3, cfg.registration_watch_m * 1e3)

    def _predict(self, st: Statics, s: float, dt: float, c: float, sn: float, fb_eff: float, cutting: bool) -> None:
        n, cfg, length = self.n, self._cfg, self.model.length_m
        ds = 0.0 if self._s_prev is None else s - self._s_prev
        self._s_prev = s
        d_cut = max(0.0, s - self._s_cut) if cutting else 0.0
        self._s_cut = max(self._s_cut, s)
        if ds == 0.0 and dt == 0.0:
            return
        self.z, self.P = filter_kernels.predict(
            self.z, self.P, n, self._ig, self._ib, self._ibias, st.q_m, st.q_g, st.q_b, st.phi_l, st.gram,
            st.gram_inv, st.advect, st.phi_bar, st.phi_bar1, length, ds, dt, d_cut, c, sn, fb_eff,
            self._needle.tissue_relaxation_s, cfg.path_noise_per_m, cfg.ft_bias_walk_n_per_sqrt_s**2)

    def _ft_rows(self, st: Statics, c: float, sn: float, fb_eff: float) -> np.ndarray:
        """(4, dim) rows: the sensor-frame lateral forces and moments (fx, fy, mx, my) plus their biases."""
        planes = []
        for plane, direction in ((0, c), (1, sn)):
            _m, m0, m1, g = self._select[plane]
            q = self._q_rows(st, plane, direction, fb_eff)
            bevel = np.zeros(self.dim)
            bevel[self._ib] = fb_eff * direction
            guide = -st.k_g * (st.phi_g @ q - g) if st.x_g_m > 0 else np.zeros(self.dim)
            force = -st.k_t * (st.phi_bar @ q - m0) + guide + bevel
            moment = -st.k_t * (st.phi_bar1 @ q - m1) + st.x_g_m * guide + st.length_m * bevel
            planes.append((force, moment))
        (fx, mx_), (fy, my_) = planes
        # inertial planes -> the turning sensor frame; sensor moments: (mx, my) = (-M_b, M_a)
        fa, fb = c * fx + sn * fy, -sn * fx + c * fy
        ma, mb = c * mx_ + sn * my_, -sn * mx_ + c * my_
        rows = np.vstack([fa, fb, -mb, ma])
        ib = self._ibias
        for i in range(4):
            rows[i, ib + i] += 1.0
        return rows

    def _update_ft(self, st: Statics, meas: Measurements, c: float, sn: float, fb_eff: float) -> None:
        h = self._ft_rows(st, c, sn, fb_eff)
        y = np.array([meas.force_n[0], meas.force_n[1], meas.torque_nm[0], meas.torque_nm[1]])
        d2 = self._kalman(h, y - h @ self.z, self._ft_noise)
        if self.gated_in_row and math.isfinite(d2):  # while the tracker disagrees: does the sensor too?
            total, count = self._row_ft_nis
            self._row_ft_nis = (total + d2, count + 1)

    def _update_fix(self, fix: _Fix, hx: np.ndarray, hy: np.ndarray) -> bool:
        """Fuse one fix unless the gate rejects it; True if it was fused."""
        # the tip the filter predicted when the frame was imaged (the nearest kept period)
        pred = None
        for t, px, py in reversed(self._history):
            pred = (px, py)
            if t <= fix.imaged_at_s:
                break
        if pred is None:
            return False
        innovation = np.array([fix.x_m - pred[0], fix.y_m - pred[1]])
        h = np.vstack([hx, hy])
        # the outlier gate: the innovation's squared Mahalanobis distance, in the update itself
        r = np.eye(2) * fix.sigma_m**2
        r_gate = np.eye(2) * max(fix.sigma_m, self._cfg.imaging_gate_floor_m) ** 2
        gate = self._cfg.imaging_gate
        if self.tracker_suspect and self._with_the_row(innovation):
            # the row the F/T sensor refused goes on: the covariance grew while no fix was fused, and a fix
            # with the moved tracker that now passes the gate would be fused and the tracker followed
            gate = 0.0
        d2 = self._kalman(h, innovation, r, gate, r_gate)
        if d2 > gate:  # as the kernel decides (a singular covariance: d2 inf)
            self.fixes_gated += 1
            self.gated_in_row += 1
            self._gated.append((innovation, math.sqrt(r_gate[0, 0])))
            if self.gated_in_row == 1 or self.gated_in_row % 10 == 0:
                logger.warning("tracker fix (%.2f, %.2f) mm gated: %.2f mm from the prediction, d^2 %.1f > %.1f%s "
                               "(%d in a row)", fix.x_m * 1e3, fix.y_m * 1e3, math.hypot(*innovation) * 1e3, d2,
                               self._cfg.imaging_gate, " or with the tracker the F/T sensor refused" if gate == 0.0
                               else "", self.gated_in_row)
            if not self._reacquire(h, innovation, r, r_gate):
                return False
        self._end_row()
        return True

    def _end_row(self) -> None:
        """A fix was fused (or the filter reset): no row of gated fixes is open."""
        self.gated_in_row = 0  # fixes the gate rejected since the last it accepted
        self._gated.clear()  # their innovations and gate sigmas, for the re-acquisition
        self._row_ft_nis = (0.0, 0)  # the F/T updates' normalised innovations since the row's first: sum, count
        self.tracker_suspect = False  # this row's fixes agree, but the F/T sensor sees no break: the tracker moved

    def _row_mean(self) -> np.ndarray:
        """The mean innovation of the row's last gated fixes (``_gated`` keeps ``imaging_reacquire_after``)."""
        return np.mean([nu for nu, _sigma in self._gated], axis=0)

    def _reacquire(self, h: np.ndarray, innovation: np.ndarray, r: np.ndarray, r_gate: np.ndarray) -> bool:
        """After ``imaging_reacquire_after`` gated fixes in a row that agree with each other, fuse the
        newest with the path's covariance widened just enough for it to pass well inside the gate.

        Scattered outliers do not agree with each other; a tracker whose fixes agree is seeing a tip
        the model did not predict: tissue it does not know (a calcification's push) threw the needle.
        Refusing those fixes left the estimate behind the tip until the loop held. A disagreement
        beyond ``imaging_reacquire_max_m`` is not re-acquired (the loop holds), nor is one that
        widening the covariance cannot explain. True if the fix was fused.

        Imaging alone cannot tell a needle the tissue threw from a tracker that moved (a bumped probe, a
        registration that slipped): both give fixes that agree with each other. The F/T sensor can. Tissue
        that throws the needle pushes on it, and the base's lateral load leaves the model's prediction;
        a tracker that moved leaves the load where the model has it. So the row is re-acquired only if the
        F/T updates since its first fix disagree with the model too: their normalised innovation (4 dof)
        above ``imaging_reacquire_ft_nis`` on average. Measured (lockstep, the README's estimator section):
        0.1-1.2 with a tracker offset by 1.5-3 mm, 7.6-100 where the stress case's calcification threw the
        tip. Without F/T updates in the row (``use_force_torque`` off) nothing corroborates: not re-acquired.
        A refused row goes on to the hold: a later fix with it is gated even when it passes the gate (the
        covariance grows while nothing is fused, and a 2 mm offset then got in and was followed).
        """
        cfg = self._cfg
        k = cfg.imaging_reacquire_after
        if k == 0 or self.gated_in_row < k or math.hypot(*innovation) > cfg.imaging_reacquire_max_m:
            return False
        mean = self._row_mean()
        if any(math.hypot(*(nu - mean)) > _REACQUIRE_SPREAD_SIGMA * sigma for nu, sigma in self._gated):
            return False
        if cfg.imaging_reacquire_ft_nis > 0.0 and not self._ft_sees_a_break():
            return False
        # P -> D P D, D = sqrt(lam) on the path moments and the bevel factor: the states the unknown
        # tissue changed (the template's hole and the F/T biases are the same as before)
        scale = np.ones(self.dim)
        lam = 1.0
        target = cfg.imaging_gate * _REACQUIRE_GATE_SHARE
        for _ in range(_REACQUIRE_MAX_DOUBLINGS):
            lam *= 4.0
            scale[self._path] = math.sqrt(lam)
            hd = h * scale
            s_cov = hd @ self.P @ hd.T + r_gate
            d2 = float(innovation @ np.linalg.solve(s_cov, innovation))
            if d2 <= target:
                break
        else:
            return False
        before = (float(h[0] @ self.z), float(h[1] @ self.z))  # the tip (h's rows: x, y)
        p_saved = self.P
        self.P = self.P * np.outer(scale, scale)
        if self._kalman(h, innovation, r, cfg.imaging_gate, r_gate) > cfg.imaging_gate:
            self.P = p_saved  # the kernel refused it after all (a singular covariance)
            return False
        dx, dy = float(h[0] @ self.z) - before[0], float(h[1] @ self.z) - before[1]
        # the fixes still in flight were imaged along the old track: compare them with the corrected one
        self._history = deque(((t, px + dx, py + dy) for t, px, py in self._history), maxlen=self._history.maxlen)
        self.reacquisitions += 1
        # the model broke (the F/T sensor corroborated it), and the correction and what follows it move the hole's
        # estimate too: the registration watch starts again further on (a tracker that creeps is never re-acquired)
        self._start_watch((self._s_prev or 0.0) + cfg.registration_watch_from_depth_m)
        logger.warning("tracker re-acquired after %d gated fixes that agree: the estimate moved (%+.2f, %+.2f) mm "
                       "(path covariance x %.0f; the F/T sensor's mean normalised innovation %.1f)", self.gated_in_row,
                       dx * 1e3, dy * 1e3, lam, self.last_break_ft_nis)
        return True

    def _with_the_row(self, innovation: np.ndarray) -> bool:
        """True if ``innovation`` lies with this row's gated fixes (within the spread they agree by)."""
        return math.hypot(*(innovation - self._row_mean())) <= \
            _REACQUIRE_SPREAD_SIGMA * max(sigma for _nu, sigma in self._gated)

    def _ft_sees_a_break(self) -> bool:
        """True if the F/T sensor corroborates this row's break (see :meth:`_reacquire`); logs a refusal once."""
        (total, count), limit = self._row_ft_nis, self._cfg.imaging_reacquire_ft_nis
        mean_nis = total / count if count else 0.0
        self.last_break_ft_nis = mean_nis
        if mean_nis > limit:
            return True
        if not self.tracker_suspect:
            self.tracker_suspect = True
            self.reacquisitions_refused += 1
            logger.warning("%d tracker fixes agree with each other but the F/T sensor agrees with the model (mean "
                           "normalised innovation %.1f over %d readings, at most %.1f): the tracker or its "
                           "registration moved, not the needle; not re-acquired", self.gated_in_row, mean_nis,
                           count, limit)
        return False

    def _kalman(self, h: np.ndarray, innovation: np.ndarray, r: np.ndarray, gate: float = math.inf,
                r_gate: np.ndarray | None = None) -> float:
        # Joseph form, compiled (device/filter_kernels.py); a singular innovation covariance skips the update
        z, p, done, d2 = filter_kernels.kalman(self.z, self.P, np.ascontiguousarray(h), innovation, r, gate,
                                               r if r_gate is None else r_gate)
        if done:
            self.z, self.P = z, p
        return float(d2)

    def _estimate(self, st: Statics, meas: Measurements, hx: np.ndarray, hy: np.ndarray, c: float, sn: float,
                  fb_eff: float, f_w: float, now_s: float) -> TipEstimate:
        n = self.n
        qx = self._q_rows(st, 0, c, fb_eff) @ self.z
        qy = self._q_rows(st, 1, sn, fb_eff) @ self.z
        s = meas.rail.position
        source = "imaging" if now_s - self._last_fix_s <= self._cfg.max_imaging_gap_s else "encoders"
        model = ModelState(
            s_m=s, phi_rad=meas.rotation.position, m_x=self.z[0:n].copy(), m_y=self.z[n + 2:2 * n + 2].copy(),
            guide_offset_m=(float(self.z[self._ig]), float(self.z[self._ig + 1])),
            bevel_force_n=self._needle.bevel_force_n * float(self.z[self._ib]), axial_force_n=f_w,
        )
        x, y = float(hx @ self.z), float(hy @ self.z)
        bevel = st.tip_b * fb_eff * float(self.z[self._ib])  # the bevel's share of the tip deflection
        return TipEstimate(
            x_m=x, y_m=y, z_m=max(s, 0.0), slope_x=float(st.dphi_l @ qx), slope_y=float(st.dphi_l @ qy),
            source=source, model=model, rest_x_m=x - bevel * c, rest_y_m=y - bevel * sn,
        )
