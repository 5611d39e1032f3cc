"""The needle-state filter's prediction and measurement update, compiled with numba (``device.estimator``).

The numpy formulation built the transition matrix and propagated the covariance with about forty
small numpy calls a period: their overhead, not the arithmetic (a 2n + 11 state), made the estimate
the largest part of the control period's work on this machine kind (0.5-0.9 ms at p99 with the sim
and the monitor on the same two cores; issue 10). This kernel does the same arithmetic in compiled
loops; ``tests/test_realtime.py`` checks it against the numpy formulation.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def predict(z: np.ndarray, p: np.ndarray, n: int, ig: int, ib: int, ibias: int, q_m: np.ndarray, q_g: np.ndarray,
            q_b: np.ndarray, phi_l: np.ndarray, gram: np.ndarray, gram_inv: np.ndarray, advect: np.ndarray,
            phi_bar: np.ndarray, phi_bar1: np.ndarray, length: float, ds: float, dt: float, d_cut: float,
            c: float, sn: float, fb_eff: float, tau: float, path_noise_per_m: float, bias_walk: float) -> tuple[
                np.ndarray, np.ndarray]:
    """One prediction: (z, P) advanced over a period in which the rail moved ``ds`` and the tip cut ``d_cut``.

    Per plane, the cut path's modal moments m (n), its moments m0, m1 slide with the needle and take
    in the path the tip writes (``d_cut > 0``), and relax towards the needle over ``tau``.
    """
    dim = z.shape[0]
    f = np.eye(dim)
    q = np.zeros((n, dim))
    p_new = np.zeros(dim)
    for plane in range(2):
        direction = c if plane == 0 else sn
        base = 0 if plane == 0 else n + 2
        # q: the plane's mode coordinates as rows over the state
        q[:, :] = 0.0
        for i in range(n):
            for j in range(n):
                q[i, base + j] = q_m[i, j]
            q[i, ig + plane] = q_g[i]
            q[i, ib] = q_b[i] * fb_eff * direction
        # where the path at s lies: the tip when it cuts, else the old path
        p_new[:] = 0.0
        if d_cut > 0:
            for i in range(n):
                for k in range(dim):
                    p_new[k] += phi_l[i] * q[i, k]
        else:
            for j in range(n):
                acc = 0.0
                for i in range(n):
                    acc += phi_l[i] * gram_inv[i, j]
                p_new[base + j] = acc
        relax = dt / tau
        for i in range(n):
            for k in range(dim):
                gq = 0.0
                for j in range(n):
                    gq += gram[i, j] * q[j, k]
                m_ik = 1.0 if k == base + i else 0.0
                adv = advect[i, k - base] if base <= k < base + n else 0.0
                f[base + i, k] += ds * (phi_l[i] * p_new[k] - adv) + relax * (gq - m_ik)
        for k in range(dim):
            bq = 0.0
            b1q = 0.0
            for j in range(n):
                bq += phi_bar[j] * q[j, k]
                b1q += phi_bar1[j] * q[j, k]
            m0_k = 1.0 if k == base + n else 0.0
            m1_k = 1.0 if k == base + n + 1 else 0.0
            f[base + n, k] += ds * p_new[k] + relax * (bq - m0_k)
            f[base + n + 1, k] += ds * (length * p_new[k] - m0_k) + relax * (b1q - m1_k)
    z_new = f @ z
    p_new_cov = f @ p @ f.T
    if d_cut > 0:
        w = np.empty(n + 2)
        w[:n] = phi_l
        w[n] = 1.0
        w[n + 1] = length
        scale = path_noise_per_m * d_cut * d_cut
        for base in (0, n + 2):
            for i in range(n + 2):
                for j in range(n + 2):
                    p_new_cov[base + i, base + j] += scale * w[i] * w[j]
    walk = bias_walk * dt
    p_new_cov[ibias, ibias] += walk
    p_new_cov[ibias + 1, ibias + 1] += walk
    p_new_cov[ibias + 2, ibias + 2] += walk * 1e-6
    p_new_cov[ibias + 3, ibias + 3] += walk * 1e-6
    p_new_cov[ib, ib] += 1e-4 * d_cut  # the bevel factor drifts with the tissue it cuts
    return z_new, p_new_cov


@njit(cache=True)
def kalman(z: np.ndarray, p: np.ndarray, h: np.ndarray, innovation: np.ndarray, r: np.ndarray,
           gate: float, r_gate: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool, float]:
    """A measurement update in Joseph form (stays symmetric positive): (z, P, done, d2). ``d2`` is the
    innovation's squared Mahalanobis distance under ``H P H' + r_gate``; the update is skipped (``done``
    False) when that exceeds ``gate`` (an outlier; inf: never) or a covariance is singular (d2 inf).
    ``r_gate`` is the measurement covariance the gate allows for: at least ``r``, more where the model's
    own error exceeds an accurate sensor's noise (else a good fix is refused). A non-finite innovation is
    not gated: its update makes the state non-finite, which the estimator detects (ESTIMATOR_DIVERGED)."""
    ph = p @ h.T
    hph = h @ ph
    s = hph + r
    s_gate = hph + r_gate
    if abs(np.linalg.det(s)) < 1e-300 or abs(np.linalg.det(s_gate)) < 1e-300:
        return z, p, False, np.inf
    s_inv = np.linalg.inv(s)  # s is finite here; the innovation may not be (a diverged state)
    d2 = innovation @ np.linalg.inv(s_gate) @ innovation
    if d2 > gate:
        return z, p, False, d2
    gain = ph @ s_inv
    z_new = z + gain @ innovation
    ikh = np.eye(z.shape[0]) - gain @ h
    p_new = ikh @ p @ ikh.T + gain @ r @ gain.T
    return z_new, 0.5 * (p_new + p_new.T), True, d2


def warm_up() -> None:
    """Compile (first time on a machine) or load the kernel before the loop's first period."""
    n = 2
    dim = 2 * n + 11
    e = np.eye(n)
    v = np.ones(n)
    predict(np.zeros(dim), np.eye(dim), n, 2 * n + 4, 2 * n + 6, 2 * n + 7, e, v, v, v, e, e, e, v, v, 0.2, 1e-5,
            2e-3, 1e-5, 1.0, 0.0, 0.1, 10.0, 2e-5, 1.6e-5)
    kalman(np.zeros(dim), np.eye(dim), np.ones((2, dim)), np.zeros(2), np.eye(2), np.inf, np.eye(2))
