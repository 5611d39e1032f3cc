"""The Kalman filter on the reduced needle model, against the emulated plant (lockstep, true tip known)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np
import pytest

from bench.lockstep import LockstepRig
from device.canbus import Measurements
from device.config import DeviceConfig, EstimatorConfig
from protocol.messages import CommandKind, DeviceState, DeviceStatus, Message, ReasonCode
from sim.scenario import load_scenario
from tests.conftest import insert_with_forged_fixes


def _track(scenario: str, controller: str, depth_m: float, seed: int, overrides: dict | None = None,
           force_bias_n: float = 0.0) -> tuple[np.ndarray, LockstepRig]:
    """Insert; per period (depth, estimated x, y, true x, y). ``force_bias_n``: added to the sensor's x force."""
    rig = LockstepRig(load_scenario(scenario, overrides), controller, depth_m, seed)
    if force_bias_n:
        master = rig.loop._master  # noqa: SLF001 - a sensor whose zero has drifted, on the device's side of the bus
        real_cycle = master.cycle

        def biased() -> Measurements:
            meas = real_cycle()
            f = meas.force_n
            return dataclasses.replace(meas, force_n=(f[0] + force_bias_n, f[1], f[2]))

        master.cycle = biased  # type: ignore[method-assign]
    rows = []
    estimate = rig.estimator.update
    seen = []

    truth = []

    def spy(meas: Measurements, now: float):  # noqa: ANN202
        est = estimate(meas, now)
        seen.append(est)
        # the plant as the SYNC sampled it: it advances over the period only once the commands are in
        truth.append(rig.hw.plant.outputs.tip_m)
        return est

    rig.estimator.update = spy  # type: ignore[method-assign]
    try:
        rig.arm()
        rig.sup.handle_command(CommandKind.INSERT, target_depth_m=depth_m, issuer="test")
        while rig.sup.state is DeviceState.INSERTING:
            rig.loop.tick()
            tip = truth[-1]
            est = seen[-1]
            rows.append((rig.hw.plant.st.s, est.x_m, est.y_m, tip[0], tip[1]))
    finally:
        rig.close()
    return np.array(rows), rig


def _error_mm(rows: np.ndarray, after_m: float = 0.005) -> np.ndarray:
    inside = rows[:, 0] > after_m
    return np.hypot(rows[inside, 1] - rows[inside, 3], rows[inside, 2] - rows[inside, 4]) * 1e3


def test_with_near_ideal_imaging_the_estimate_follows_the_true_tip() -> None:
    rows, rig = _track("paper", "pid", 0.06, seed=1)
    err = _error_mm(rows)
    assert rig.sup.state is DeviceState.TARGET_REACHED
    assert np.sqrt(np.mean(err**2)) < 0.05 and err[-1] < 0.05  # the tracker's own noise is 0.02 mm


def test_with_ultrasound_like_imaging_it_beats_the_tracker_it_reads() -> None:
    rows, _rig = _track("realistic", "pid", 0.06, seed=1)
    err = _error_mm(rows)
    assert np.sqrt(np.mean(err**2)) < 0.2  # the tracker: 0.3 mm per axis (0.42 mm lateral), 20 Hz, 50 ms late
    assert err[-1] < 0.2


def test_without_imaging_the_model_and_the_sensor_still_carry_the_tip() -> None:
    rows, rig = _track("paper", "open-loop", 0.08, seed=1, overrides={"imaging.rate_hz": 0.0})
    err = _error_mm(rows)
    deflection = np.hypot(rows[-1, 3], rows[-1, 4]) * 1e3
    assert deflection > 0.5 and err[-1] < 0.25 * deflection  # the model predicts most of the drift blind
    assert rig.estimator.divergences == 0


def test_a_force_sensor_bias_is_estimated_not_mistaken_for_needle_load() -> None:
    bias = 0.03  # N on x, in the sensor frame: ten times the noise, about the load of 0.2 mm deflection
    rows, rig = _track("paper", "pid", 0.07, seed=3, overrides={"imaging.rate_hz": 0.0}, force_bias_n=bias)
    clean, _ = _track("paper", "pid", 0.07, seed=3, overrides={"imaging.rate_hz": 0.0})
    est = rig.estimator
    assert math.isclose(float(est.z[est._ibias]), bias, abs_tol=0.01)  # noqa: SLF001
    assert _error_mm(rows)[-1] < _error_mm(clean)[-1] + 0.1  # the tip estimate barely notices the bias


def test_an_accurate_tracker_is_not_gated_for_the_models_own_error() -> None:
    """The paper's 0.02 mm tracker with a device calibrated to it: the model's own error (0.1-0.3 mm) is
    many of the tracker's sigmas, and a gate on that sigma alone refused every fix and held every run;
    the gate's floor (estimator.imaging_gate_floor_m) lets the fixes in, and the estimate follows them."""
    from pathlib import Path

    from bench.lockstep import run_once
    from device.config import load_config

    cfg = load_config(Path(__file__).resolve().parents[1] / "device" / "configs" / "paper-tracker.toml")
    run = run_once(load_scenario("paper"), "mpc", 0.04, 1000, cfg)
    assert run.state == "TARGET_REACHED", run.reason
    assert math.hypot(*run.estimate_error_mm) < 0.02  # measured 0.005 mm
    # without the floor, and without the re-acquisition (which would take the refused fixes back in,
    # as they agree with each other: the model's error is steady)
    unfloored = _with_estimator(cfg, imaging_gate_floor_m=0.0, imaging_reacquire_after=0)
    held = run_once(load_scenario("paper"), "mpc", 0.04, 1000, unfloored)
    assert held.state == "HOLD" and "disagree with the model" in held.reason


def _published(field: str, into: list[object]) -> Callable[[LockstepRig], None]:
    """An ``on_rig`` hook that keeps ``field`` of every DeviceStatus the rig's device publishes, in order."""

    def hook(rig: LockstepRig) -> None:
        publish = rig.node.publish

        def spy(topic: object, msg: Message) -> None:
            if isinstance(msg, DeviceStatus):
                into.append(getattr(msg, field))
            publish(topic, msg)

        rig.node.publish = spy  # type: ignore[method-assign]

    return hook


def _with_estimator(cfg: DeviceConfig, **fields: object) -> DeviceConfig:
    """``cfg`` with these estimator fields changed."""
    return cfg.model_copy(update={"estimator": cfg.estimator.model_copy(update=fields)})


def test_a_calcification_that_throws_the_tip_is_re_acquired_instead_of_held() -> None:
    """Stress seed 1015 at 70 mm: the calcification throws the true tip about 2.8 mm sideways at 45-46 mm,
    where the model predicts no such thing. The tracker's fixes agree with each other, and the F/T sensor
    feels the push too, so the filter re-acquires them and the insertion goes on; without the
    re-acquisition it held at 48 mm."""
    from bench.lockstep import run_once
    from protocol.messages import Event

    rigs: list[LockstepRig] = []
    alarms: list[Event] = []

    def watch(rig: LockstepRig) -> None:  # the events the device publishes, as a station would see them
        rigs.append(rig)
        publish = rig.node.publish

        def spy(topic: object, msg: Message) -> None:
            if isinstance(msg, Event) and msg.reason_code is ReasonCode.IMAGING_REACQUIRED:
                alarms.append(msg)
            publish(topic, msg)

        rig.node.publish = spy  # type: ignore[method-assign]

    run = run_once(load_scenario("stress"), "mpc", 0.07, 1015, on_rig=watch)
    assert run.state == "TARGET_REACHED", run.reason
    assert rigs[0].estimator.reacquisitions >= 1  # measured 1
    assert rigs[0].estimator.reacquisitions_refused == 0
    # the sensor's disagreement over the row, against the 4.0 it must exceed: measured 82.1
    assert rigs[0].estimator.last_break_ft_nis > 40.0, rigs[0].estimator.last_break_ft_nis
    assert len(alarms) == rigs[0].estimator.reacquisitions and alarms[0].kind.value == "alarm"  # one alarm each
    assert "re-acquired at depth 4" in alarms[0].detail  # at 45-46 mm
    assert math.hypot(*run.estimate_error_mm) < 0.6  # measured 0.40 mm at rest; 2 mm behind the tip when it held
    without = _with_estimator(DeviceConfig(), imaging_reacquire_after=0)
    held = run_once(load_scenario("stress"), "mpc", 0.07, 1015, without)
    assert held.state == "HOLD" and "disagree with the model" in held.reason


def test_scattered_outliers_are_never_re_acquired_and_a_steady_jump_the_force_sensor_does_not_feel_holds() -> None:
    """Imaging replaced by forged fixes from 10 mm on. Scattered 2 mm either side of the tip hold the
    insertion (they do not agree with each other). A steady 2.5 mm offset agrees with itself, as a
    bumped probe or a slipped registration would: imaging alone cannot tell it from a needle the tissue
    threw, and without the F/T check it is re-acquired and followed. The F/T sensor, which feels no
    push, refuses it, and the insertion holds with the cause named. A 2 mm offset from 30 mm (seed 4)
    is near the gate: while the refused row went on, the filter's covariance grew until its 8th fix
    passed the gate, was fused and the tracker followed (the true tip 1.9 mm off at 60 mm); a fix with
    a refused row now goes on gated. (Scattered by 1.5 mm, about half pass the gate once the filter's
    covariance has grown without true fixes, and the insertion goes on, re-acquiring none.)"""
    outcomes = []
    imaging_alone = _with_estimator(DeviceConfig(), imaging_reacquire_ft_nis=0.0)
    near_the_gate = {"seed": 4, "depth_m": 0.06, "from_depth_m": 0.03}
    for forged, config, where in ((lambda k: 2e-3 if k % 2 else -2e-3, None, {}), (lambda _k: 2.5e-3, None, {}),
                                  (lambda _k: 2.5e-3, imaging_alone, {}), (lambda _k: 2e-3, None, near_the_gate)):
        offsets_mm: list[float] = []
        refused: list[int] = []  # DeviceStatus.imaging_reacquire_refused, as the state key carries it

        def offset(rig, fix: bool, offsets_mm: list[float] = offsets_mm) -> None:  # noqa: ANN001 - a LockstepRig
            if fix:
                offsets_mm.append((rig.estimator._history[-1][1] - rig.hw.plant.outputs.tip_m[0]) * 1e3)

        run = insert_with_forged_fixes(forged, every_ticks=25, overrides={"imaging.rate_hz": 0.0},  # 20 Hz at 500 Hz
                                       observe=offset, device_config=config,
                                       on_rig=_published("imaging_reacquire_refused", refused), **where)
        outcomes.append((run, offsets_mm, refused))
    (scattered, _, _), (steady, steady_offsets, steady_refused), (alone, alone_offsets, _), (near, near_offsets, _) = \
        outcomes
    assert scattered.state is DeviceState.HOLD and scattered.rig.estimator.reacquisitions == 0
    assert not scattered.rig.estimator.tracker_suspect  # its fixes never agreed: no F/T decision was asked for
    assert steady.state is DeviceState.HOLD and steady.code is ReasonCode.IMAGING_INCONSISTENT
    est = steady.rig.estimator
    assert est.reacquisitions == 0 and est.reacquisitions_refused == 1 and est.tracker_suspect
    assert est.last_break_ft_nis < 2.0, est.last_break_ft_nis  # measured 0.1-1.2 over offsets of 1.5-3 mm
    assert "the tracker or its registration moved" in steady.rig.sup.view().reason
    assert steady_refused and steady_refused[0] == 0 and steady_refused[-1] == 1  # and the state key says so
    assert abs(steady_offsets[-1]) < 0.3, steady_offsets[-1]  # the estimate stayed on the true tip
    assert alone.state is DeviceState.TARGET_REACHED and alone.rig.estimator.reacquisitions >= 1  # measured 2
    assert abs(alone_offsets[-1] - 2.5) < 0.3, alone_offsets[-1]  # imaging alone: on the forged track
    assert near.state is DeviceState.HOLD and near.rig.estimator.reacquisitions == 0
    assert max(abs(v) for v in near_offsets) < 1.0, near_offsets  # measured 0.58 (no fix fused); 2.2 followed


def test_a_tracker_whose_registration_slips_holds_instead_of_steering_the_needle_off() -> None:
    """The sim's own tracker (realistic: noise, latency, jitter, outliers) slips its registration by
    2.5 mm at 20 mm, as a bumped probe would. The F/T sensor feels nothing, so the device refuses the
    re-acquisition and holds, its estimate still on the true tip. Imaging alone re-acquired twice and
    steered on: the estimate 2.65 mm from the tip while the device believed it on the line."""
    from bench.lockstep import run_once

    slipped = load_scenario("realistic", {"imaging.slip_mm": 2.5, "imaging.slip_at_depth_mm": 20.0})
    held = run_once(slipped, "mpc", 0.05, 1000)
    assert held.state == "HOLD" and "the tracker or its registration moved" in held.reason, held.reason
    assert held.reacquisitions == 0 and held.reacquisitions_refused == 1
    assert math.hypot(*held.estimate_error_mm) < 0.3, held.estimate_error_mm  # measured 0.09 mm
    followed = run_once(slipped, "mpc", 0.05, 1000, _with_estimator(DeviceConfig(), imaging_reacquire_ft_nis=0.0))
    assert followed.state == "TARGET_REACHED" and followed.reacquisitions >= 1  # measured 2
    assert math.hypot(*followed.estimate_error_mm) > 2.0, followed.estimate_error_mm  # measured 2.65 mm


def test_a_registration_that_creeps_holds_before_the_needle_is_steered_far_off() -> None:
    """A registration that creeps 2 mm over 30-60 mm of insertion moves each fix a little: every one
    passes the gate, and the filter follows it. The template's hole cannot move, and its estimate does
    (about a quarter of the creep): the watch holds, at 57.7 mm with the true tip 0.64 mm off the line
    (realistic, seed 1001, 70 mm). Without the watch the controller steered the real tip to 1.25 mm
    off the target while the device believed it on the line."""
    from bench.lockstep import run_once

    shifts: list[float] = []  # DeviceStatus.imaging_registration_shift_m, as the state key carries it
    creeping = load_scenario("realistic", {"imaging.slip_mm": 2.0, "imaging.slip_at_depth_mm": 30.0,
                                           "imaging.slip_over_mm": 30.0})
    held = run_once(creeping, "mpc", 0.07, 1001, on_rig=_published("imaging_registration_shift_m", shifts))
    limit_mm = DeviceConfig().estimator.registration_watch_m * 1e3
    assert held.state == "HOLD" and "registration is creeping" in held.reason, held.reason
    assert held.registration_shift_mm > limit_mm
    assert shifts[0] == 0.0 and shifts[-1] * 1e3 == pytest.approx(held.registration_shift_mm)
    assert shifts == sorted(shifts)  # the most it moved, never less
    assert held.lateral_mm < 0.9, held.error_mm  # the true tip at the hold: measured 0.64 mm
    followed = run_once(creeping, "mpc", 0.07, 1001, _with_estimator(DeviceConfig(), registration_watch_m=0.0))
    assert followed.state == "TARGET_REACHED" and followed.lateral_mm > 1.0, followed.error_mm  # measured 1.25


def test_a_re_acquisition_that_the_hold_can_never_follow_is_refused_with_the_fields_named() -> None:
    with pytest.raises(ValueError, match="imaging_reacquire_after 10 must be below estimator.imaging_max_rejects 10"):
        EstimatorConfig(imaging_reacquire_after=10)
