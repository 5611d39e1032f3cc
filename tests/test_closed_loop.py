"""Closed loop against the real sim process: the realistic scenario, one depth, MPC and PID on the same seeds.

Three processes per run (monitor, emulated hardware, device) on an embedded router, in real time;
the operator arms and inserts over Zenoh; the error is the plant's true tip at rest (the sim writes
it on exit, the device never sees it) against the target.
"""

from __future__ import annotations

import json
import math
import statistics
import time
from pathlib import Path

import zenoh

from bench.stack import STATION_ID, Procs, is_deadline_fault, start_stack, wait_for
from monitor.operator import Operator
from protocol import codec, keys
from protocol.messages import CommandKind, DeviceState, DeviceStatus
from tests.conftest import READY_WAIT_S, accepted, unless_stolen

DEPTH_M = 0.06
SEEDS = (0, 1, 2)
# Measured here (Intel Xeon, KVM, 2 cores; the stack at 100 Hz), with the tuned weights and gains of
# docs/tuning: MPC 0.083 / 0.036 / 0.145 mm, PID 0.095 / 0.097 / 0.026 mm. A 2x regression fails.
# Which controller is better is the study's claim (30 seeds a cell, paired tests), not three seeds'.
MPC_MEAN_MM, MPC_MAX_MM = 0.18, 0.30
# In real time a seed's noise meets the insertion where the device's start puts it: the device's
# warm-up (0.25 s more before a station can arm) moved PID seed 1 from 0.097-0.103 to 0.365-0.399 mm
# (4 and 2 runs, AMD EPYC), inside the PID's spread in the study at 60 mm (30 seeds: mean 0.189, p95
# 0.419, max 0.426 mm; docs/study/realistic.json). The PID's bound is twice that mean: the old 0.15
# sat below the PID's own mean, held by three lucky realisations.
PID_MEAN_MM = 0.38


def _insert(session: zenoh.Session, endpoint: str, out: Path, controller: str, seed: int) -> float:
    """One insertion; the final lateral error at rest in mm. One that faulted on a deadline while the
    host stole from it is run again (tests/conftest.py, unless_stolen): the watchdogs doing their work."""
    def once(k: int) -> DeviceStatus | float:
        return _insert_once(session, endpoint, out / f"{controller}-{seed}-attempt-{k + 1}", controller, seed)

    result, attempts = unless_stolen(once, lambda r: isinstance(r, float), lambda r: isinstance(r, DeviceStatus)
                                     and is_deadline_fault(r.reason_code.value, r.reason))
    seen = "; ".join(f"{a.result:.3f} mm at {a.steal_share:.1%} steal" if isinstance(a.result, float) else
                     f"{a.result.state.value} ({a.result.reason}) at {a.steal_share:.1%} steal"
                     if a.result is not None else str(a) for a in attempts)
    assert isinstance(result, float), f"{controller} seed {seed}: {seen}"
    return result


def _insert_once(session: zenoh.Session, endpoint: str, out: Path, controller: str,
                 seed: int) -> DeviceStatus | float:
    """One insertion on a stack of its own: the final lateral error at rest in mm, or the status it
    ended in short of its target."""
    out.mkdir(parents=True)
    truth = out / f"truth-{controller}-{seed}.json"
    procs = Procs(out)
    try:
        # the station makes no .rrd: this test reads the plant's truth, and the Rerun recording's 17 % of
        # a core (`bench.loop_phases`, with and without --monitor-arg=--no-rrd) is load that the e2e demo
        # and test_realtime_stack carry
        start_stack(procs, session, endpoint, out / "session", scenario="realistic",
                    sim_args=("--seed", str(seed), "--truth-out", str(truth)), device_args=("--controller", controller),
                    monitor_args=("--no-rrd",))
        states: list[DeviceStatus] = []
        sub = session.declare_subscriber(keys.topic_key("r1", keys.Topic.STATE),
                                         lambda s: states.append(codec.decode(DeviceStatus, s.payload.to_bytes())))
        op = Operator(session, issuer=STATION_ID)
        try:
            assert op.wait_for_device("r1", timeout_s=20)
            assert accepted(op.send_ready("r1", CommandKind.ARM, wait_ready_s=READY_WAIT_S))
            wait_for(lambda: bool(states) and states[-1].state is DeviceState.ARMED, 10, "ARMED")
            assert accepted(op.send_ready("r1", CommandKind.INSERT, target_depth_m=DEPTH_M, wait_ready_s=READY_WAIT_S))
            wait_for(lambda: states[-1].state not in (DeviceState.INSERTING, DeviceState.ARMED), 30,
                     "the end of the insertion")
            if states[-1].state is not DeviceState.TARGET_REACHED:
                return states[-1]
            time.sleep(0.5)  # the tip comes to rest
        finally:
            op.close()
            sub.undeclare()
    finally:
        procs.stop_all()  # the sim writes the plant's truth as it exits
    t = json.loads(truth.read_text())
    assert t["seed"] == seed and abs(t["depth_m"] - DEPTH_M) < 1e-4 and abs(t["rail_speed_m_s"]) < 1e-5
    return math.hypot(t["tip_x_m"] - t["target_x_m"], t["tip_y_m"] - t["target_y_m"]) * 1e3


def test_mpc_and_pid_hold_their_measured_accuracy_in_the_real_sim_on_the_same_seeds(
        router: tuple[zenoh.Session, str], tmp_path: Path) -> None:
    session, endpoint = router
    mpc = [_insert(session, endpoint, tmp_path, "mpc", seed) for seed in SEEDS]
    pid = [_insert(session, endpoint, tmp_path, "pid", seed) for seed in SEEDS]
    print(f"final lateral error at rest, mm: mpc {[round(v, 3) for v in mpc]}, pid {[round(v, 3) for v in pid]}")
    assert statistics.fmean(mpc) <= MPC_MEAN_MM and max(mpc) <= MPC_MAX_MM, mpc
    assert statistics.fmean(pid) <= PID_MEAN_MM, pid
