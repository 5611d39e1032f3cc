"""The device's reduced needle model: the paper's assumed-modes needle, quasi-static, in numbers.

What the estimator and the MPC share. The needle is the paper's elastic beam with ``n`` assumed
modes per bending plane (clamped in the holder, free at the tip; ``M_ff = m3 I``, ``K_ii = EI
beta_i^4 L``, physics.md). Inside the controller it is quasi-static (physics.md: the supported
first mode is at 120-240 Hz, far above the steering dynamics), so for each plane

    K_tot(s, F_w) q = F_b d(phi) phi(L) + k_t m + k_g phi(x_g) g

with ``K_tot = K - F_w K_G + k_t G(s) + k_g phi(x_g) phi(x_g)^T``: the bending stiffness, the axial
compression by the measured tip force ``F_w`` (geometric stiffness, the feedforward), the tissue
support along the inserted length ``G(s) = int phi phi^T``, and the template guide at ``x_g``. The
right-hand side holds the generalised lateral forces ``Q_f``: the bevel force along the bevel
direction ``d(phi) = (cos phi, sin phi)`` (the holder is keyed, so the encoder angle is the bevel
angle), the tissue springs to the cut path through its modal moments ``m = int phi p dz``, and the
guide hole's offset ``g``.

The cut path is what makes deflection accumulate and rotation matter: the tip writes it as it cuts,
so with ``r = G^-1 m`` the path's coordinates in the modes, ``dm/ds = phi(L) w_tip - H(s) r`` with
``H = int phi' phi^T`` (the needle slides along the path it cut), and it relaxes towards the needle
with the tissue's time constant. The first moments ``m0 = int p dz`` and ``m1 = int x p dz`` give
the force and moment the F/T sensor at the base sees, and follow exactly: ``dm0/ds = w_tip``,
``dm1/ds = L w_tip - m0``.

Units: SI throughout. ``s`` is the inserted length (rail position), ``x`` the coordinate along the
needle from the holder (``x = z - s + L`` for the world depth ``z``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from device.config import NeedleModelConfig

_GAUSS = np.polynomial.legendre.leggauss(10)
_GEOMETRY_GRID_M = 1e-5
_GRAM_REGULARISATION = 1e-4  # times the length, added to G before inverting it
_TABLES_KEPT = 4  # needles whose geometry tables are kept (the estimator and the MPC share one)


def beta_l(n: int) -> np.ndarray:
    """Roots of cos(x) cosh(x) = -1 (the clamped-free beam): 1.8751, 4.6941, 7.8548, 10.9955, ..."""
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
class Statics:
    """The quasi-static needle at one depth: the linear maps from the loads to what is measured.

    Per plane: ``tip = tip_b * F_b d + tip_m . m + tip_g * g`` (and the same for the heading), the
    mode coordinates ``q = q_b F_b d + q_m m + q_g g``. Both planes share them.
    """

    s_m: float
    q_b: np.ndarray  # (n,)
    q_m: np.ndarray  # (n, n)
    q_g: np.ndarray  # (n,)
    phi_l: np.ndarray  # (n,) mode values at the tip
    dphi_l: np.ndarray  # (n,) mode slopes at the tip
    gram: np.ndarray  # (n, n) G(s) = int phi phi^T over the inserted length
    gram_inv: np.ndarray  # (n, n) G(s)^-1, regularised: the path's modal coordinates from its moments
    advect: np.ndarray  # (n, n) H(s) G(s)^-1: how the path's moments slide as the needle advances
    phi_bar: np.ndarray  # (n,) int phi dz (for the force on the sensor)
    phi_bar1: np.ndarray  # (n,) int x phi dz (for its moment)
    phi_g: np.ndarray  # (n,) mode values at the guide point
    x_g_m: float  # the guide point along the needle (m from the holder); 0 when outside the needle
    k_t: float
    k_g: float
    length_m: float

    @property
    def tip_b(self) -> float:
        return float(self.phi_l @ self.q_b)

    @property
    def tip_m(self) -> np.ndarray:
        return self.phi_l @ self.q_m

    @property
    def tip_g(self) -> float:
        return float(self.phi_l @ self.q_g)

    @property
    def heading_b(self) -> float:
        return float(self.dphi_l @ self.q_b)

    @property
    def heading_m(self) -> np.ndarray:
        return self.dphi_l @ self.q_m

    @property
    def heading_g(self) -> float:
        return float(self.dphi_l @ self.q_g)


class NeedleModel:
    """The reduced model of one needle, from the device config's nominal (calibrated) parameters.

    Example::

        model = NeedleModel(NeedleModelConfig())
        st = model.statics(s_m=0.05, axial_force_n=1.2)
        tip_x = st.tip_b * 0.15 * math.cos(phi) + st.tip_m @ m_x + st.tip_g * g_x
    """

    def __init__(self, cfg: NeedleModelConfig) -> None:
        self.n = cfg.modes
        self.length_m = cfg.length_m
        bl = beta_l(self.n)
        self.beta = bl / self.length_m
        self.sigma = (np.cosh(bl) + np.cos(bl)) / (np.sinh(bl) + np.sin(bl))
        self.k_modal = cfg.bending_stiffness_nm2 * self.beta**4 * self.length_m
        self.k_t = cfg.tissue_stiffness_n_per_m2
        self.k_g = cfg.guide_stiffness_n_per_m
        self.guide_distance_m = cfg.guide_distance_m
        xs = np.linspace(0.0, self.length_m, 801)
        phi, dphi = self.modes(xs)
        self.phi_l, self.dphi_l = self.modes(np.array([self.length_m]))
        self.phi_l, self.dphi_l = self.phi_l[0], self.dphi_l[0]
        self.geometric = np.trapezoid(dphi[:, :, None] * dphi[:, None, :], xs, axis=0)
        self._table = _geometry_table(self)

    def modes(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mode values and slopes at needle coordinates ``x`` (m from the holder): (len(x), n) each."""
        bx = np.outer(x, self.beta)
        phi = np.cosh(bx) - np.cos(bx) - self.sigma * (np.sinh(bx) - np.sin(bx))
        dphi = self.beta * (np.sinh(bx) + np.sin(bx) - self.sigma * (np.cosh(bx) - np.cos(bx)))
        return phi, dphi

    def _inserted(self, s_m: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Gauss points over the inserted length: needle coordinates, weights, mode values, slopes.

        ``s_m`` may be an array of depths (the table): then each output has their shape in front.
        """
        s = np.minimum(np.maximum(s_m, 1e-6), self.length_m)[..., None]
        nodes, weights = _GAUSS
        x = self.length_m - s + (nodes + 1.0) * (s / 2.0)
        phi, dphi = (v.reshape(*x.shape, self.n) for v in self.modes(x.ravel()))
        return x, weights * (s / 2.0), phi, dphi

    def _geometry(self, s_m: float) -> tuple[np.ndarray, ...]:
        """The parts of the maps that depend on the depth only, at ``s_m`` rounded to a 10 um grid.

        Read from the needle's table (:func:`_geometry_table`, built once per needle: a lookup instead of
        about 70 us of small numpy operations per new depth, which was a third of an MPC solve). Every
        key up to 0 has the maps of 0 (nothing inserted), every key past the needle's length those of
        its length (the whole needle inserted, the guide off it).
        """
        return self._table.row(self.geometry_key(s_m))

    def geometry_key(self, s_m: float) -> int:
        """The table row that holds the depth-only maps at ``s_m`` (rounded to the 10 um grid, clamped)."""
        return min(max(round(s_m / _GEOMETRY_GRID_M), 0), self._table.keys - 1)

    @property
    def geometry_table(self) -> GeometryTable:
        """The needle's shared table (rows by :meth:`geometry_key`)."""
        return self._table

    def geometry_at(self, key: int) -> tuple[np.ndarray, ...]:
        """The depth-only maps at ``key`` grid steps, computed for this one depth (the table's reference)."""
        n, length = self.n, self.length_m
        s_q = key * _GEOMETRY_GRID_M
        x, w, phi, dphi = self._inserted(s_q)
        inside = s_q > 0.0
        gram = (phi.T * w) @ phi if inside else np.zeros((n, n))
        h = (dphi.T * w) @ phi if inside else np.zeros((n, n))
        phi_bar = phi.T @ w if inside else np.zeros(n)
        phi_bar1 = phi.T @ (w * x) if inside else np.zeros(n)
        x_g = length - max(s_q, 0.0) - self.guide_distance_m
        if 0.0 < x_g < length:
            phi_g = self.modes(np.array([x_g]))[0][0]
        else:
            phi_g, x_g = np.zeros(n), 0.0
        # G^-1 regularised: with a few millimetres inserted G is nearly singular (and its moments tiny).
        gram_inv = np.linalg.inv(gram + _GRAM_REGULARISATION * length * np.eye(n))
        advect = h @ gram_inv
        k_no_axial = np.diag(self.k_modal) + self.k_t * gram + self.k_g * np.outer(phi_g, phi_g)
        return gram, gram_inv, advect, phi_bar, phi_bar1, phi_g, np.array(x_g), k_no_axial

    def statics(self, s_m: float, axial_force_n: float) -> Statics:
        """The quasi-static maps at inserted length ``s_m`` under the measured axial force (compressive > 0)."""
        gram, gram_inv, advect, phi_bar, phi_bar1, phi_g, x_g, k_no_axial = self._geometry(s_m)
        k_inv = np.linalg.inv(k_no_axial - max(axial_force_n, 0.0) * self.geometric)
        return Statics(
            s_m=s_m, q_b=k_inv @ self.phi_l, q_m=self.k_t * k_inv, q_g=self.k_g * (k_inv @ phi_g),
            phi_l=self.phi_l, dphi_l=self.dphi_l, gram=gram, gram_inv=gram_inv, advect=advect, phi_bar=phi_bar,
            phi_bar1=phi_bar1,
            phi_g=phi_g, x_g_m=float(x_g), k_t=self.k_t, k_g=self.k_g, length_m=self.length_m,
        )


class GeometryTable:
    """The depth-only maps of one needle at every 10 um grid step from 0 to its length, as arrays.

    Each row is bit-identical to :meth:`NeedleModel.geometry_at` (``tests/test_needle_model.py``
    compares them all): the same operations, stacked. About 12 MB for the default needle. The rows
    are shared by every model of the needle, and not to be written. They are not made read-only:
    numba compiles a kernel anew for a read-only argument, and the filter's would then compile in
    the loop's first period, about a second with the GIL held on a fresh checkout
    (``tests/test_realtime.py``).
    """

    COLUMNS = ("gram", "gram_inv", "advect", "phi_bar", "phi_bar1", "phi_g", "x_g", "k_no_axial")

    def __init__(self, gram: np.ndarray, gram_inv: np.ndarray, advect: np.ndarray, phi_bar: np.ndarray,
                 phi_bar1: np.ndarray, phi_g: np.ndarray, x_g: np.ndarray, k_no_axial: np.ndarray) -> None:
        self._cols = (gram, gram_inv, advect, phi_bar, phi_bar1, phi_g, x_g, k_no_axial)
        self.keys = len(gram)
        self._stacked: dict[tuple[str, ...], np.ndarray] = {}

    def row(self, key: int) -> tuple[np.ndarray, ...]:
        return tuple(col[key] for col in self._cols)

    def stacked(self, names: tuple[str, ...]) -> np.ndarray:
        """The named columns side by side, each row's matrices flattened row-major: one ``(keys, width)``
        array, built once per needle and selection (the MPC copies one row of it per depth)."""
        arr = self._stacked.get(names)
        if arr is None:
            cols = [self._cols[self.COLUMNS.index(nm)] for nm in names]
            arr = np.ascontiguousarray(np.concatenate([c.reshape(self.keys, -1) for c in cols], axis=1))
            self._stacked[names] = arr
        return arr


_TABLES: dict[tuple[float, ...], GeometryTable] = {}


def _geometry_table(model: NeedleModel) -> GeometryTable:
    """The model's geometry table, built once per needle (vectorised: about 0.15 s) and shared."""
    ident = (model.n, model.length_m, model.guide_distance_m, model.k_t, model.k_g, *model.k_modal)
    table = _TABLES.get(ident)
    if table is not None:
        return table
    n, length = model.n, model.length_m
    s_q = np.arange(round(length / _GEOMETRY_GRID_M) + 1) * _GEOMETRY_GRID_M
    x, w, phi, dphi = model._inserted(s_q)  # (keys, Gauss points) and (keys, Gauss points, modes)
    phi_t, dphi_t = np.swapaxes(phi, 1, 2), np.swapaxes(dphi, 1, 2)
    gram = (phi_t * w[:, None, :]) @ phi
    h = (dphi_t * w[:, None, :]) @ phi
    phi_bar = (phi_t @ w[:, :, None])[..., 0]
    phi_bar1 = (phi_t @ (w * x)[:, :, None])[..., 0]
    gram[0], h[0], phi_bar[0], phi_bar1[0] = 0.0, 0.0, 0.0, 0.0  # key 0: nothing inserted
    x_g = length - s_q - model.guide_distance_m
    on = (x_g > 0.0) & (x_g < length)
    phi_g = np.zeros((len(s_q), n))
    phi_g[on] = model.modes(x_g[on])[0]
    x_g = np.where(on, x_g, 0.0)
    gram_inv = np.linalg.inv(gram + _GRAM_REGULARISATION * length * np.eye(n))
    advect = h @ gram_inv
    k_no_axial = np.diag(model.k_modal) + model.k_t * gram + model.k_g * (phi_g[:, :, None] * phi_g[:, None, :])
    table = GeometryTable(gram, gram_inv, advect, phi_bar, phi_bar1, phi_g, x_g, k_no_axial)
    if len(_TABLES) >= _TABLES_KEPT:
        _TABLES.pop(next(iter(_TABLES)))
    _TABLES[ident] = table
    return table
