"""The needle-tissue plant against closed forms, a finite-difference reference, and physics.md."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from sim.hardware import draw_run
from sim.needle import Modes, NeedleTissue
from sim.scenario import load_scenario
from sim.sensors import ForceTorqueSensor, TipTracker

#: Thomson, Theory of Vibration, App. D: beta_i L of a clamped-free beam.
BETA_L = (1.8751, 4.6941, 7.8548, 10.9955)


def _free_needle(**overrides: object) -> NeedleTissue:
    """The needle in air, its holder far back: no tissue, no guide, no rotation."""
    plant = NeedleTissue(load_scenario(None, dict(overrides)))
    plant.st.s = -1.0
    return plant


def _settle(plant: NeedleTissue, steps: int) -> None:
    for _ in range(steps):
        plant.step(force_u_n=0.0, torque_u_nm=0.0)
        plant.st.v = 0.0
        plant.st.s = -1.0


def test_mode_shapes_match_the_cantilever_tables() -> None:
    modes = Modes.cantilever(0.2, 6)
    assert modes.beta_l[:4] == pytest.approx(BETA_L, abs=1e-4)
    assert np.abs(modes.phi[-1]) == pytest.approx(2.0, abs=1e-4)  # phi_i(L) = 2 (-1)^(i+1)
    gram = np.trapezoid(modes.phi[:, :, None] * modes.phi[:, None, :], modes.x, axis=0)
    assert gram == pytest.approx(0.2 * np.eye(6), abs=1e-5)  # int phi_i phi_j = L delta_ij
    assert modes.geometric[0, 0] * 0.2 == pytest.approx(4.648, abs=2e-3)  # physics.md G11, G12, G22
    assert modes.geometric[0, 1] * 0.2 == pytest.approx(-7.380, abs=2e-3)
    assert modes.geometric[1, 1] * 0.2 == pytest.approx(32.42, abs=2e-2)


def test_static_tip_deflection_matches_3EI_over_L_cubed() -> None:
    plant = _free_needle(**{"needle.damping_ratio": 0.9})
    load = 0.01
    plant.tip_load_n[:] = (load, 0.0)
    _settle(plant, 4000)
    expected = load * plant.L**3 / (3 * plant.EI)  # 0.01 N -> 1.14 mm; tip stiffness 8.8 N/m
    assert plant.EI == pytest.approx(0.0235, rel=2e-3)
    assert plant.outputs.tip_m[0] == pytest.approx(expected, rel=2e-3)
    assert 3 * plant.EI / plant.L**3 == pytest.approx(8.8, rel=0.01)


def _finite_difference_tip(ei: float, length: float, k_guide: float, x_guide: float, load: float) -> float:
    """Tip deflection of a clamped-free Euler-Bernoulli beam on a point spring, by central differences:
    w'''' = -k w_g / h at the guide node, clamped (w = w' = 0) at the holder, free at the tip with the
    load in the shear condition (EI w''' = -F); ghost nodes eliminated."""
    n = 800
    h = length / n
    a = np.zeros((n, n))
    f = np.zeros(n)

    def add(row: int, k: int, c: float) -> None:
        if k == 0:
            return
        if k == -1:  # w_-1 = w_1
            add(row, 1, c)
        elif k == n + 1:  # w'' = 0: w_n+1 = 2 w_n - w_n-1
            add(row, n, 2 * c)
            add(row, n - 1, -c)
        elif k == n + 2:  # w''' = -F/EI: w_n+2 = 2 w_n+1 - 2 w_n-1 + w_n-2 - 2 h^3 F / EI
            add(row, n + 1, 2 * c)
            add(row, n - 1, -2 * c)
            add(row, n - 2, c)
            f[row] += c * 2 * h**3 * load / ei
        else:
            a[row, k - 1] += c

    for i in range(1, n + 1):
        for k, c in zip(range(i - 2, i + 3), (1.0, -4.0, 6.0, -4.0, 1.0), strict=True):
            add(i - 1, k, c)
    j = round(x_guide / h)
    a[j - 1, j - 1] += k_guide * h**3 / ei
    return float(np.linalg.solve(a, f)[-1])


def test_the_finite_difference_reference_itself_matches_the_closed_form() -> None:
    ei, length = 0.0235, 0.2
    assert _finite_difference_tip(ei, length, 0.0, 0.1, 0.01) == pytest.approx(0.01 * length**3 / (3 * ei), rel=5e-3)


def test_tip_deflection_with_the_guide_converges_to_a_finite_difference_beam() -> None:
    """Assumed modes are a Ritz approximation: too stiff with few modes, converging from below. The stiff
    point spring of the guide is the hardest case (physics.md's 1.5 % at n = 6 is with tissue)."""
    errors = {}
    for n in (3, 6, 10):
        plant = NeedleTissue(load_scenario(None, {"needle.damping_ratio": 0.9, "needle.modes": n}))
        plant.st.s = 0.0  # tip at the skin, the guide 20 mm behind it, nothing inserted
        plant.tip_load_n[:] = (0.0, 0.05)
        for _ in range(4000):
            plant.step(force_u_n=0.0, torque_u_nm=0.0)
        fd = _finite_difference_tip(plant.EI, plant.L, plant.k_guide, plant.L - 0.02, 0.05)
        assert fd < 0.2 * 0.05 * plant.L**3 / (3 * plant.EI)  # the guide matters: that is why it is modelled
        errors[n] = plant.outputs.tip_m[1] / fd - 1.0
    assert errors[3] < errors[6] < errors[10] < 0.0  # from below, monotonically
    assert errors[6] > -0.08 and errors[10] > -0.015


def test_free_vibration_frequencies_match_beta_l() -> None:
    plant = _free_needle(**{"needle.damping_ratio": 0.0})
    expected = (np.array(BETA_L) ** 2) * math.sqrt(plant.EI / (plant.mu * plant.L**4)) / (2 * math.pi)
    assert plant.omega_free[:4] / (2 * math.pi) == pytest.approx(expected, rel=1e-3)
    assert expected[:2] == pytest.approx((22.1, 138.7), abs=0.2)  # physics.md: 22, 139 Hz
    plant.q[0] = 1e-3  # release mode 1, count zero crossings of the tip
    tips = []
    for _ in range(4000):  # 2 s
        plant.step(force_u_n=0.0, torque_u_nm=0.0)
        plant.st.s = -1.0
        tips.append(float(plant.modes.phi[-1] @ plant.st.a))
    crossings = np.sum(np.diff(np.sign(tips)) != 0)
    assert crossings / 2 / 2.0 == pytest.approx(expected[0], rel=0.02)


def test_energy_does_not_drift_without_damping() -> None:
    # the rotation held by a heavy holder: the modes then exchange no energy with it
    plant = _free_needle(**{"needle.damping_ratio": 0.0, "drives.rotation_inertia_kg_m2": 1.0})
    plant.q[:] = np.random.default_rng(1).normal(0, 1e-4, len(plant.q))
    plant.ddq[:] = -np.concatenate([plant.k_modal, plant.k_modal]) * plant.q / plant.m3  # consistent start
    e0 = plant.modal_energy()
    for _ in range(10_000):  # 5 s
        plant.step(force_u_n=0.0, torque_u_nm=0.0)
        plant.st.s = -1.0
    assert plant.modal_energy() == pytest.approx(e0, rel=1e-9)


def _insert(plant: NeedleTissue, depth_m: float, *, phi_at: object = None, speed: float = 0.01,
            after_step: Callable[[], None] | None = None) -> None:
    """Drive the rail at ``speed`` (a stiff velocity loop) and hold phi to ``phi_at(depth)``; call
    ``after_step`` after every plant step."""
    kp = plant.m_rail * 2 * math.pi * 50
    ki = kp * 2 * math.pi * 10
    integ = 0.0
    while plant.st.s < depth_m:
        err = speed - plant.st.v
        integ += err * plant.dt
        target_phi = phi_at(plant.st.s) if callable(phi_at) else 0.0
        torque = 0.02 * math.remainder(target_phi - plant.st.phi, 2 * math.pi) - 5e-4 * plant.st.omega
        plant.step(force_u_n=max(-20.0, min(20.0, kp * err + ki * integ)), torque_u_nm=max(-0.05, min(0.05, torque)))
        if after_step is not None:
            after_step()


def _scenario(bevel_force: float, **more: object):  # noqa: ANN202
    return load_scenario(None, {"tip.bevel_force_n": bevel_force, "tip.bevel_angle_deg": 0.0, **more})


def test_a_180_degree_rotation_flips_the_lateral_drift() -> None:
    straight = NeedleTissue(_scenario(0.15))
    _insert(straight, 0.06)
    flipped = NeedleTissue(_scenario(0.15))
    _insert(flipped, 0.03)
    x_half, slope_half = flipped.outputs.tip_m[0], flipped.outputs.heading[0]
    _insert(flipped, 0.06, phi_at=lambda z: math.pi)
    assert slope_half > 0 and flipped.outputs.heading[0] < slope_half / 2  # the heading turned back
    assert flipped.outputs.tip_m[0] < straight.outputs.tip_m[0] - 0.5e-3  # less drift than straight on
    assert flipped.outputs.tip_m[0] - x_half < 0.5 * (straight.outputs.tip_m[0] - x_half)


def test_deflection_grows_with_bevel_force_and_depth_as_physics_md_calibrates() -> None:
    tips = {}
    for fb in (0.1, 0.3):
        plant = NeedleTissue(_scenario(fb))
        _insert(plant, 0.05)
        half = plant.outputs.tip_m[0]
        _insert(plant, 0.10)
        tips[fb] = (half, plant.outputs.tip_m[0])
    # physics.md [D]: 0.1 N -> 2.0-2.6 mm at 100 mm, 0.3 N -> 6-7.8 mm (guide at 20 mm). This plant is
    # about 30 % softer than that calibration (reported, not tuned): allow that much.
    assert 2.0e-3 * 0.7 < tips[0.1][1] < 2.6e-3 * 1.35
    assert 6.0e-3 * 0.7 < tips[0.3][1] < 7.8e-3 * 1.35
    assert tips[0.3][1] / tips[0.1][1] == pytest.approx(3.0, rel=0.1)  # linear in the bevel force
    assert tips[0.1][1] > 2.2 * tips[0.1][0]  # and growing faster than depth


def test_the_viscous_share_of_the_shaft_friction_grows_with_speed_and_inserted_length() -> None:
    """F_w = Coulomb (friction per mm inside, the cutting force) + viscous (per mm inside per mm/s)."""
    def axial_n(viscous: float, speed: float, depth_m: float) -> float:
        plant = NeedleTissue(_scenario(0.15, **{"friction.viscous_n_s_per_mm2": viscous}))
        _insert(plant, depth_m, speed=speed)
        return plant.outputs.axial_resistance_n

    b = 0.004  # N s / mm^2
    for speed, depth in ((0.01, 0.05), (0.01, 0.08), (0.002, 0.08)):
        coulomb = axial_n(0.0, speed, depth)
        assert axial_n(0.0, speed / 2, depth) == pytest.approx(coulomb, rel=0.02)  # the shipped law: no speed in it
        expected = b * (depth * 1e3) * (speed * 1e3)
        assert axial_n(b, speed, depth) - coulomb == pytest.approx(expected, rel=0.05)


def test_paper_coupling_terms_are_present() -> None:
    plant = _free_needle()
    plant.q[0] = 2e-3
    plant.st.omega = 30.0
    i_eff = plant.i2 + plant.m3 * float(plant.st.a @ plant.st.a + plant.st.b @ plant.st.b)
    assert i_eff > plant.i2  # I2 + m3 sum q^2
    plant.step(force_u_n=0.0, torque_u_nm=0.0)
    # spinning couples the planes (Coriolis) and softens the modes (centrifugal): b moves from rest
    assert abs(plant.st.db[0]) > 0


def test_same_seed_same_run_other_seed_other_run() -> None:
    sc = load_scenario("paper", {"noise.seed": 4})
    a, b = draw_run(sc), draw_run(sc)
    c = draw_run(load_scenario("paper", {"noise.seed": 5}))
    assert a == b and a != c
    runs = []
    for scenario, draw in (a, b):
        plant = NeedleTissue(scenario, bevel_angle_rad=draw.bevel_angle_rad, guide_offset_m=draw.guide_offset_m)
        _insert(plant, 0.03)
        runs.append((plant.outputs.tip_m, plant.q.copy()))
    assert runs[0][0] == runs[1][0] and np.array_equal(runs[0][1], runs[1][1])


def test_ft_sensor_noise_drift_and_saturation() -> None:
    ft = ForceTorqueSensor(sigma_n=0.004, drift_n_per_min=0.0, seed=1)
    samples = np.array([ft.measure((0.0, 0.0, -1.0), (0.0, 0.0, 0.0), 0.001)[0] for _ in range(5000)])
    assert samples.std(axis=0) == pytest.approx(0.004, rel=0.05)
    assert samples[:, 2].mean() == pytest.approx(-1.0, abs=3e-4)
    drifting = ForceTorqueSensor(sigma_n=0.0, drift_n_per_min=0.03, seed=2)
    for _ in range(60_000):  # one minute at 1 kHz
        drifting.measure((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.001)
    assert 0.001 < np.abs(drifting.bias[:3]).max() < 0.15
    force, _torque, status = ft.measure((0.0, 0.0, -30.0), (0.0, 0.0, 0.0), 0.001)
    assert force[2] == -17.0 and status == 1


def test_tip_tracker_rate_latency_and_noise() -> None:
    tracker = TipTracker(rate_hz=20.0, latency_s=0.05, sigma_m=3e-4, seed=3)
    published = []
    t = 0.0
    while t < 10.0:
        tracker.sample(t, (1e-3, 0.0, 0.05), (0.0, 0.0, 0.06))
        published += [(t, fix) for fix in tracker.due(t)]
        t = round(t + 0.002, 6)
    assert len(published) == pytest.approx(200, abs=2)
    assert all(abs(pub_t - fix.imaged_at_s - 0.05) < 0.0021 for pub_t, fix in published)
    xs = np.array([fix.tip_m[0] for _, fix in published])
    assert xs.mean() == pytest.approx(1e-3, abs=1e-4) and xs.std() == pytest.approx(3e-4, rel=0.15)


def test_tip_tracker_jitter_and_misdetections() -> None:
    """Each frame is later than the nominal latency by U(0, jitter), in order; about the outlier share is
    misdetected."""
    tracker = TipTracker(rate_hz=20.0, latency_s=0.05, sigma_m=1e-5, seed=4, jitter_s=0.02, outlier_rate=0.05,
                         outlier_sigma_m=1.5e-3)
    published = []
    t = 0.0
    while t < 60.0:
        tracker.sample(t, (0.0, 0.0, 0.05), (0.0, 0.0, 0.06))
        published += [(t, fix) for fix in tracker.due(t)]
        t = round(t + 0.002, 6)
    delays = np.array([pub_t - fix.imaged_at_s for pub_t, fix in published])
    assert delays.min() >= 0.05 - 1e-9 and delays.max() <= 0.07 + 0.0021
    assert np.median(delays) == pytest.approx(0.06, abs=0.003)  # uniform over 0-20 ms on top of 50 ms
    imaged = [fix.imaged_at_s for _, fix in published]
    assert imaged == sorted(imaged)  # frames leave in the order they were imaged
    far = sum(math.hypot(fix.tip_m[0], fix.tip_m[1]) > 2e-4 for _, fix in published)
    # (a misdetection can land near the tip by chance, and the last few frames are still in flight)
    assert 0.9 * tracker.outliers <= far <= tracker.outliers and 0.03 * len(published) < far < 0.07 * len(published)


def test_an_inclusion_has_an_edge_not_a_step() -> None:
    from sim.scenario import Inclusion

    inc = Inclusion(depth_mm=45, length_mm=5, stiffness_factor=4.0, edge_mm=1.0)
    assert inc.weight(44.99) == 0.0 and inc.weight(45.5) == pytest.approx(0.5) and inc.weight(47.0) == 1.0
    assert inc.weight(49.5) == pytest.approx(0.5) and inc.weight(50.0) == 0.0
    step = Inclusion(depth_mm=45, length_mm=5, stiffness_factor=4.0, edge_mm=0.0)
    assert step.weight(45.0) == 1.0


def test_the_tip_load_rises_smoothly_through_an_inclusions_edge() -> None:
    """The cutting and bevel forces follow the edge at the tip's exact depth. Sampled on the 0.25 mm
    grid, a 1 mm edge rose in four steps of up to 42 % within one 0.5 ms step: the rail stalled, the
    bevel force vanished with the cutting, and the needle's spring-back rang the F/T sensor past its
    moment range (6 of the stress study's 60 MPC runs that crossed the calcification)."""
    sc = load_scenario("stress", {"tissue.inclusions": [{"depth_mm": 45, "length_mm": 5, "offset_mm": 1.5,
                                                          "stiffness_factor": 4.0}]})
    plant = NeedleTissue(sc)
    loads, limits = [], []

    def record() -> None:  # over the edge
        if plant.st.s > 0.0445:
            loads.append(float(np.hypot(*plant._tip_force_body)))  # noqa: SLF001
            limits.append(plant._axial_loads(moving_forward=True)[0])  # noqa: SLF001

    _insert(plant, 0.047, speed=0.005, after_step=record)
    rel = [abs(b - a) / a for a, b in zip(loads, loads[1:], strict=False) if a > 0.05 and b > 0.05]
    rel_limit = [abs(b - a) / a for a, b in zip(limits, limits[1:], strict=False)]
    assert max(loads) > 2.5 * min(loads)  # the edge was crossed: the load rose with the stiffness
    assert max(rel) < 0.05 and max(rel_limit) < 0.05
