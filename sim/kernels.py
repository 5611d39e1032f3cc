"""The plant's per-step numerics, compiled with numba: the modal step and the base loads.

``sim.needle.NeedleTissue`` used to assemble and solve each 0.5 ms step with about sixty small numpy
calls; their call overhead, not their arithmetic, made the physics cost 0.48 ms per 2 ms SYNC on this
machine kind and 2-3 times that with the device and monitor on the same two cores (issue 10). These
kernels do the same arithmetic, in the same order, in compiled loops: the stiffness with axial
compression and centrifugal softening, the guide spring, the tissue springs and damping to the cut
path over the inserted length, the tip loads, the rotating frame's coupling, then Newmark's average
acceleration on the 2n system, and the slow creep of the cut path. ``tests/test_sim_physics.py``
checks them against the numpy formulation they replace.

Compiled once per machine (``cache=True`` keeps the machine code next to this file);
:func:`warm_up` compiles or loads them before a process starts serving the bus.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def mode_rows(phi: np.ndarray, z: np.ndarray, stop: int, s: float, length: float, grid: float,
              out: np.ndarray) -> None:
    """Mode values at the world grid points ``z[:stop]`` (needle coordinate x = z - s + L) into ``out[:stop]``."""
    if stop == 0:
        return
    last = phi.shape[0] - 1
    n = phi.shape[1]
    u0 = (z[0] - s + length) / grid
    if u0 < 0.0 or u0 + stop > last:  # off the table (never for a needle inside its own length)
        for j in range(stop):
            u = (z[j] - s + length) / grid
            u = min(max(u, 0.0), last - 1e-6)
            i = int(u)
            f = u - i
            for m in range(n):
                out[j, m] = (1 - f) * phi[i, m] + f * phi[i + 1, m]
        return
    i0 = int(u0)
    f = u0 - i0
    for j in range(stop):
        for m in range(n):
            lo = phi[i0 + j, m]
            out[j, m] = lo + f * (phi[i0 + 1 + j, m] - lo)


@njit(cache=True)
def _deflection(rows: np.ndarray, q: np.ndarray, p: int, n: int) -> tuple[float, float]:
    """The needle's deflection in both planes (turning frame) at tissue point ``p``."""
    wa = 0.0
    wb = 0.0
    for i in range(n):
        wa += rows[p, i] * q[i]
        wb += rows[p, i] * q[n + i]
    return wa, wb


@njit(cache=True)
def modes_step(q: np.ndarray, dq: np.ndarray, ddq: np.ndarray, path: np.ndarray, rows: np.ndarray,
               phi_table: np.ndarray, z: np.ndarray, k_factor: np.ndarray, k_modal: np.ndarray,
               c_modal: np.ndarray, geometric: np.ndarray, guide_offset: np.ndarray, tip_force_body: np.ndarray,
               tip_load: np.ndarray, stop: int, s: float, phi: float, omega: float, alpha: float, f_w: float,
               m3: float, dt: float, length: float, grid: float, guide_z: float, k_guide: float, k_t: float,
               c_t: float, tau_r: float, relax: bool) -> None:
    """One Newmark step of the 2n bending modes in the turning frame; updates q, dq, ddq (and the path) in place.

    ``rows`` receives the mode values at the tissue points ``z[:stop]`` (the outputs reuse them);
    ``tip_force_body``: the bevel's (and an inclusion's) force on the tip, turning frame.
    """
    n = k_modal.shape[0]
    c, sn = math.cos(phi), math.sin(phi)
    k = np.zeros((n, n))
    cd = np.zeros((n, n))
    c_tis = np.zeros((n, n))
    rhs = np.zeros((n, 2))
    for i in range(n):
        for j in range(n):
            k[i, j] = -f_w * geometric[i, j]
        k[i, i] += k_modal[i] - m3 * omega * omega
        cd[i, i] = c_modal[i]
    # Guide spring at the needle point inside the template.
    x_g = guide_z - s + length
    if 0.0 < x_g < length:
        u = min(max(x_g / grid, 0.0), phi_table.shape[0] - 1.000001)
        ig = int(u)
        fg = u - ig
        p_g = (1 - fg) * phi_table[ig] + fg * phi_table[ig + 1]
        off_a = c * guide_offset[0] + sn * guide_offset[1]
        off_b = -sn * guide_offset[0] + c * guide_offset[1]
        for i in range(n):
            for j in range(n):
                k[i, j] += k_guide * p_g[i] * p_g[j]
            rhs[i, 0] += k_guide * p_g[i] * off_a
            rhs[i, 1] += k_guide * p_g[i] * off_b
    # Tissue springs to the cut path, and damping, along the inserted length.
    inside = stop > 0
    if inside:
        mode_rows(phi_table, z, stop, s, length, grid, rows)
        gram = np.zeros((n, n))
        for p in range(stop):
            w = k_factor[p] * grid
            pa = c * path[p, 0] + sn * path[p, 1]  # the path in the turning frame
            pb = -sn * path[p, 0] + c * path[p, 1]
            for i in range(n):
                wi = w * rows[p, i]
                rhs[i, 0] += k_t * wi * pa
                rhs[i, 1] += k_t * wi * pb
                for j in range(n):
                    gram[i, j] += rows[p, j] * wi
        for i in range(n):
            for j in range(n):
                k[i, j] += k_t * gram[i, j]
                c_tis[i, j] = c_t * gram[i, j]
                cd[i, j] += c_tis[i, j]
    # Loads at the tip: the bevel (turning frame) and an external load (inertial).
    load_a = tip_force_body[0] + c * tip_load[0] + sn * tip_load[1]
    load_b = tip_force_body[1] - sn * tip_load[0] + c * tip_load[1]
    tip_row = phi_table[phi_table.shape[0] - 1]
    for i in range(n):
        rhs[i, 0] += tip_row[i] * load_a
        rhs[i, 1] += tip_row[i] * load_b
    # The 2n system on q = [a; b]: frame (Euler) terms and tissue damping of the turning frame couple
    # the planes in stiffness, gyroscopic terms in damping. Newmark, average acceleration.
    two = 2 * n
    a0, a1 = 4.0 / (dt * dt), 2.0 / dt
    k_eff = np.zeros((two, two))
    c_full = np.zeros((two, two))
    for i in range(n):
        for j in range(n):
            k_off = omega * c_tis[i, j]
            if i == j:
                k_off += m3 * alpha
                gyro = 2 * m3 * omega
            else:
                gyro = 0.0
            k_eff[i, j] = k[i, j]
            k_eff[n + i, n + j] = k[i, j]
            k_eff[i, n + j] = -k_off
            k_eff[n + i, j] = k_off
            c_full[i, j] = cd[i, j]
            c_full[n + i, n + j] = cd[i, j]
            c_full[i, n + j] = -gyro
            c_full[n + i, j] = gyro
    f_eff = np.empty(two)
    for i in range(two):
        acc = 0.0
        for j in range(two):
            k_eff[i, j] += a1 * c_full[i, j]
            acc += c_full[i, j] * (a1 * q[j] + dq[j])
        k_eff[i, i] += m3 * a0
        plane, mode = (0, i) if i < n else (1, i - n)
        f_eff[i] = rhs[mode, plane] + m3 * (a0 * q[i] + (2 * a1) * dq[i] + ddq[i]) + acc
    q_new = np.linalg.solve(k_eff, f_eff)
    for i in range(two):
        ddq_new = a0 * (q_new[i] - q[i]) - (2 * a1) * dq[i] - ddq[i]
        dq[i] = dq[i] + (dt / 2) * (ddq[i] + ddq_new)
        ddq[i] = ddq_new
        q[i] = q_new[i]
    # The cut path relaxes towards the needle (tissue creep, tau_r >> dt: every 4th step).
    if inside and relax:
        gain = 4 * dt / tau_r
        for p in range(stop):
            wa, wb = _deflection(rows, q, p, n)
            path[p, 0] += (c * wa - sn * wb - path[p, 0]) * gain
            path[p, 1] += (sn * wa + c * wb - path[p, 1]) * gain


@njit(cache=True)
def tissue_loads(q: np.ndarray, path: np.ndarray, rows: np.ndarray, z: np.ndarray, k_factor: np.ndarray,
                 stop: int, s: float, phi: float, length: float, grid: float, k_t: float) -> tuple[float, float,
                                                                                                   float, float,
                                                                                                   float]:
    """The tissue springs' force and moment on the needle at its base (turning frame) and their energy:
    (fx, fy, mx, my, energy)."""
    n = rows.shape[1]
    c, sn = math.cos(phi), math.sin(phi)
    fx = fy = mx = my = energy = 0.0
    for p in range(stop):
        wa, wb = _deflection(rows, q, p, n)
        pa = c * path[p, 0] + sn * path[p, 1]
        pb = -sn * path[p, 0] + c * path[p, 1]
        kk = k_t * k_factor[p] * grid
        ga, gb = -kk * (wa - pa), -kk * (wb - pb)
        x_local = z[p] - s + length
        fx += ga
        fy += gb
        mx -= x_local * gb
        my += x_local * ga
        energy += 0.5 * kk * ((wa - pa) ** 2 + (wb - pb) ** 2)
    return fx, fy, mx, my, energy


@njit(cache=True)
def modal_sums(q: np.ndarray, dq: np.ndarray, ddq: np.ndarray, tip_row: np.ndarray) -> tuple[float, float, float,
                                                                                               float, float]:
    """The rotor's coupling sums and the tip's modal deflection, in one call:
    (a.a + b.b, a.da + b.db, a.ddb - b.dda, tip_row.a, tip_row.b)."""
    n = tip_row.shape[0]
    aa = ada = cross = wa = wb = 0.0
    for i in range(n):
        a, b = q[i], q[n + i]
        aa += a * a + b * b
        ada += a * dq[i] + b * dq[n + i]
        cross += a * ddq[n + i] - b * ddq[i]
        wa += tip_row[i] * a
        wb += tip_row[i] * b
    return aa, ada, cross, wa, wb


def warm_up() -> None:
    """Compile (first time on a machine) or load the kernels, so the first SYNC does not pay for it."""
    n, g = 2, 8
    phi = np.ones((g, n))
    z = np.arange(g) * 1e-3
    rows = np.zeros((g, n))
    q, dq, ddq = np.zeros(2 * n), np.zeros(2 * n), np.zeros(2 * n)
    path = np.zeros((g, 2))
    ones = np.ones(n)
    modes_step(q, dq, ddq, path, rows, phi, z, np.ones(g), ones, ones, np.zeros((n, n)), np.zeros(2), np.zeros(2),
               np.zeros(2), 2, 1e-3, 0.1, 0.0, 0.0, 0.0, 1e-3, 5e-4, 5e-3, 1e-3, -2e-3, 1.0, 1.0, 0.0, 10.0, True)
    tissue_loads(q, path, rows, z, np.ones(g), 2, 1e-3, 0.1, 5e-3, 1e-3, 1.0)
    modal_sums(q, dq, ddq, ones)
