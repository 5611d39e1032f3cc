"""Issue 10's goals as tests against the real processes: a whole demo while another process burns a
core, and a closed-loop insertion in real time whose late periods and phase times are counted."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import zenoh

from bench.stack import SIM_STACK_PERIOD_MS, STATION_ID, Procs, States, command, free_port, start_stack, wait_for
from monitor.operator import Operator
from protocol.messages import CommandKind, DeviceState

#: At most this share of periods may end late in an insertion (measured: bench.loop_phases).
MAX_LATE_SHARE = 0.01


def test_the_demo_completes_while_another_process_burns_a_core(tmp_path: Path) -> None:
    burner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        out = tmp_path / "session"
        r = subprocess.run([*command("pin-sim"), "demo", "--out", str(out), "--depth-mm", "40",
                            "--endpoint", f"tcp/127.0.0.1:{free_port()}"],
                           capture_output=True, text=True, timeout=240, stdin=subprocess.DEVNULL)
    finally:
        burner.kill()
        burner.wait()
    device_log = (out / "device.log").read_text(errors="replace") if (out / "device.log").exists() else ""
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:] + device_log[-2000:]
    assert "TARGET_REACHED" in r.stdout and "FAULT" not in r.stdout


def test_a_real_time_insertion_keeps_its_periods_and_publishes_where_their_time_went(
        procs: Procs, router: tuple[zenoh.Session, str], tmp_path: Path) -> None:
    session, endpoint = router
    start_stack(procs, session, endpoint, tmp_path / "rec", scenario="realistic")
    states = States(session)
    op = Operator(session, issuer=STATION_ID)
    try:
        assert op.wait_for_device("r1", timeout_s=20)
        assert op.send("r1", CommandKind.ARM).ok
        wait_for(lambda: bool(states.samples) and states.last.state is DeviceState.ARMED, 10, "ARMED")
        start = states.last
        assert op.send("r1", CommandKind.INSERT, target_depth_m=0.05).ok
        wait_for(lambda: states.last.state is not DeviceState.INSERTING and states.last.state is not DeviceState.ARMED,
                 40, "the end of the insertion")
        time.sleep(1.0)  # the timing window refreshes twice a second
        end = states.last
    finally:
        op.close()
        states.close()
    assert end.state is DeviceState.TARGET_REACHED, (end.state, end.reason)
    periods = end.seq - start.seq
    late = end.overruns - start.overruns
    assert periods > 0.9 * (0.05 / 0.01) / (SIM_STACK_PERIOD_MS / 1e3)  # about 5 s of periods went by
    assert late <= MAX_LATE_SHARE * periods, f"{late} of {periods} periods ended late"
    assert end.missed_can_cycles - start.missed_can_cycles <= MAX_LATE_SHARE * periods
    timing = end.timing
    # the published window refreshes twice a second: it covers most of the insertion, or its full 1000
    assert timing is not None and timing.window_periods >= min(1000, periods // 2)
    period_s = SIM_STACK_PERIOD_MS / 1e3
    # issue 10's budget: the device's own work in at most half a period at p99
    assert timing.work_s <= 0.5 * period_s, timing
    assert 0.0 < timing.sync_to_pdos_s < 0.6 * period_s and timing.estimate_s > 0.0, timing
