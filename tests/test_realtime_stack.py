"""Issue 10's goals as tests against the real processes: a whole demo while another process burns a
core, and a closed-loop insertion in real time whose late periods and phase times are counted."""

from __future__ import annotations

import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

from bench.stack import (
    SIM_STACK_PERIOD_MS,
    STATION_ID,
    Procs,
    States,
    command,
    faulted_on_a_deadline,
    free_port,
    is_deadline_fault,
    start_stack,
    wait_for,
)
from monitor.operator import Operator
from protocol.messages import CommandKind, DeviceState, DeviceStatus
from tests.conftest import READY_WAIT_S, accepted, demo_passed, unless_stolen

#: At most this share of periods may end late in an insertion (measured: bench.loop_phases).
MAX_LATE_SHARE = 0.01


def _demo_under_a_burner(out: Path) -> tuple[subprocess.CompletedProcess[str], Path]:
    """The demo's result and its folder."""
    burner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        r = subprocess.run([*command("pin-sim"), "demo", "--out", str(out), "--depth-mm", "40",
                            "--endpoint", f"tcp/127.0.0.1:{free_port()}"],
                           capture_output=True, text=True, timeout=240, stdin=subprocess.DEVNULL)
    finally:
        burner.kill()
        burner.wait()
    return r, out


def test_the_demo_completes_while_another_process_burns_a_core(tmp_path: Path) -> None:
    # a demo that faulted on a deadline while the host stole from it is run again (tests/conftest.py);
    # the pass rate is bench.demo_runs'
    (r, out), attempts = unless_stolen(lambda k: _demo_under_a_burner(tmp_path / f"attempt-{k + 1}"),
                                       lambda ro: demo_passed(ro[0]),
                                       lambda ro: faulted_on_a_deadline(ro[1] / "device.log"))
    device_log = (out / "device.log").read_text(errors="replace") if (out / "device.log").exists() else ""
    seen = "; ".join(f"exit {a.result[0].returncode} at {a.steal_share:.1%} steal" if a.result is not None else str(a)
                     for a in attempts)
    assert r.returncode == 0, seen + "\n" + r.stdout[-2000:] + r.stderr[-2000:] + device_log[-2000:]
    assert "TARGET_REACHED" in r.stdout and "FAULT" not in r.stdout


@dataclass(frozen=True)
class _Insertion:
    start: DeviceStatus
    end: DeviceStatus

    @property
    def periods(self) -> int:
        return self.end.seq - self.start.seq

    @property
    def late(self) -> int:
        return self.end.overruns - self.start.overruns

    @property
    def missed(self) -> int:
        return self.end.missed_can_cycles - self.start.missed_can_cycles

    @property
    def over_the_bound(self) -> bool:
        """More late periods or incomplete CAN cycles than MAX_LATE_SHARE of the periods."""
        return max(self.late, self.missed) > MAX_LATE_SHARE * self.periods

    @property
    def over_the_budget(self) -> bool:
        """The published timing window's p99 over issue 10's budget: the work over half the period, or
        SYNC to the last PDO over the PDO window (can.pdo_deadline_fraction, 0.6). A p99 is a deadline
        too: CI once had 7 late periods of 858 in the window, within the bound, and SYNC to the last
        PDO at 6.2 ms of the 6 ms window while the host stole 27-54 % from the tests around it."""
        t, period_s = self.end.timing, SIM_STACK_PERIOD_MS / 1e3
        return t is not None and (t.work_s > 0.5 * period_s or t.sync_to_pdos_s >= 0.6 * period_s)

    def kept_its_periods(self) -> bool:
        return self.end.state is DeviceState.TARGET_REACHED and not self.over_the_bound and not self.over_the_budget

    def missed_deadlines(self) -> bool:
        """Late periods or incomplete CAN cycles over the bound, the timing's p99 over the budget, or a
        watchdog's FAULT on a deadline."""
        if self.end.state is DeviceState.FAULT:
            return is_deadline_fault(self.end.reason_code.value, self.end.reason)
        return self.over_the_bound or self.over_the_budget


def _insert_50_mm(session: zenoh.Session, endpoint: str, out: Path) -> _Insertion:
    out.mkdir(parents=True)
    procs = Procs(out)
    try:
        start_stack(procs, session, endpoint, out / "rec", scenario="realistic")
        states = States(session)
        op = Operator(session, issuer=STATION_ID)
        try:
            assert op.wait_for_device("r1", timeout_s=20)
            assert accepted(op.send_ready("r1", CommandKind.ARM, wait_ready_s=READY_WAIT_S))
            wait_for(lambda: bool(states.samples) and states.last.state is DeviceState.ARMED, 10, "ARMED")
            start = states.last
            assert accepted(op.send_ready("r1", CommandKind.INSERT, target_depth_m=0.05, wait_ready_s=READY_WAIT_S))
            wait_for(lambda: states.last.state not in (DeviceState.INSERTING, DeviceState.ARMED), 40,
                     "the end of the insertion")
            time.sleep(1.0)  # the timing window refreshes twice a second
            return _Insertion(start, states.last)
        finally:
            op.close()
            states.close()
    finally:
        procs.stop_all()


def test_a_real_time_insertion_keeps_its_periods_and_publishes_where_their_time_went(
        router: tuple[zenoh.Session, str], tmp_path: Path) -> None:
    session, endpoint = router
    # The bound is the device's, on a host that gives it its CPUs: CI saw 108 of 718 periods late in
    # one insertion, and here one faulted on an MPC solve 5 periods late at 39 % steal. An insertion
    # the host stole from is run again on a fresh stack (tests/conftest.py, unless_stolen)
    run, attempts = unless_stolen(lambda k: _insert_50_mm(session, endpoint, tmp_path / f"attempt-{k + 1}"),
                                  _Insertion.kept_its_periods, _Insertion.missed_deadlines)
    seen = "; ".join(f"{a.result.end.state.value} ({a.result.end.reason}), {a.result.late} late and "
                     f"{a.result.missed} incomplete CAN cycles of {a.result.periods} periods at "
                     f"{a.steal_share:.1%} steal" if a.result is not None else str(a) for a in attempts)
    assert run.end.state is DeviceState.TARGET_REACHED, seen
    assert run.periods > 0.9 * (0.05 / 0.01) / (SIM_STACK_PERIOD_MS / 1e3)  # about 5 s of periods went by
    assert run.late <= MAX_LATE_SHARE * run.periods, seen
    assert run.missed <= MAX_LATE_SHARE * run.periods, seen
    timing = run.end.timing
    # the published window refreshes twice a second: it covers most of the insertion, or its full 1000
    assert timing is not None and timing.window_periods >= min(1000, run.periods // 2)
    period_s = SIM_STACK_PERIOD_MS / 1e3
    # issue 10's budget: the device's own work in at most half a period at p99
    assert timing.work_s <= 0.5 * period_s, timing
    assert 0.0 < timing.sync_to_pdos_s < 0.6 * period_s and timing.estimate_s > 0.0, timing
