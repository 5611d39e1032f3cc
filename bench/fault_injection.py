"""Fault injection figures: detection and safe-state times, repeated, against the real processes.

    python -m bench.fault_injection [--n 5] [--max-missed-cycles 3]

For each fault, the whole stack (monitor, sim, device on an embedded router) is started, an insertion
begun, the fault injected, and the time (and, for CAN faults, the control periods counted on the
bus) to the device's safe state measured. Prints median and max per fault: the README's safety table.
For the monitor's kill -9 it also prints the device's part: from the station's loss known at the
router to the device's first HOLD period, by the device's clock (before it, the kernel tears the
killed process down).
The CAN watchdog is the robot's (3 periods) unless ``--max-missed-cycles`` says otherwise: the bench
measures what the robot would do; the tests' stack runs with ``SIM_STACK_MISSED_CYCLES``.
"""

from __future__ import annotations

import argparse
import re
import signal
import statistics
import tempfile
import time
from collections.abc import Callable
from datetime import datetime
from pathlib import Path

import zenoh

from bench.stack import (
    READY_WAIT_S,
    SIM_STACK_PERIOD_MS,
    STATION_ID,
    CanAnalyser,
    Procs,
    States,
    TokensGone,
    free_port,
    inject,
    start_stack,
    started,
    wait_for,
    zenoh_config,
)
from monitor.operator import Operator
from protocol import can_frames as cf
from protocol.messages import CommandKind, DeviceState

#: (ms to the safe state; control periods on the bus, the device's part or the drives' fault, or None;
#: for the monitor's kill, ms from the kill to its token gone at the router, else None)
Result = tuple[float, float | None, float | None]


def _insert(session: zenoh.Session, states: States) -> Operator:
    op = Operator(session, issuer=STATION_ID)
    op.wait_for_device("r1", 10)
    started(op.send_ready("r1", CommandKind.ARM, wait_ready_s=READY_WAIT_S))
    wait_for(lambda: bool(states.samples) and states.last.state is DeviceState.ARMED, 5, "ARMED")
    started(op.send_ready("r1", CommandKind.INSERT, target_depth_m=0.09, wait_ready_s=READY_WAIT_S))
    wait_for(lambda: states.last.depth_m > 0.005, 10, "insertion under way")
    return op


def run_once(fault: Callable[[Procs, zenoh.Session, int, States], Result], missed_cycles: int) -> Result:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with tempfile.TemporaryDirectory() as tmp, zenoh.open(zenoh_config(mode="router", listen=(endpoint,))) as router:
        procs = Procs(Path(tmp))
        try:
            can_port = start_stack(procs, router, endpoint, Path(tmp) / "rec", missed_cycles=missed_cycles)
            states = States(router)
            op = _insert(router, states)
            try:
                return fault(procs, router, can_port, states)
            finally:
                op.close()
                states.close()
        finally:
            procs.stop_all()


def can_fault(node: int, kind: str) -> Callable[[Procs, zenoh.Session, int, States], Result]:
    def go(_procs: Procs, session: zenoh.Session, can_port: int, states: States) -> Result:
        analyser = CanAnalyser(can_port)
        try:
            time.sleep(0.1)
            injected = inject(session, node, kind)
            t0 = injected.replied
            wait_for(lambda: states.first(DeviceState.FAULT, t0) is not None, 2, "FAULT")
            time.sleep(0.05)
            t_fault = states.first(DeviceState.FAULT, t0)[0]  # type: ignore[index]
            return (t_fault - t0) * 1e3, analyser.syncs_until_quick_stop(injected.taken_s), None
        finally:
            analyser.close()
    return go


def monitor_fault(sig: signal.Signals) -> Callable[[Procs, zenoh.Session, int, States], Result]:
    """To the HOLD status seen here, and its two parts: the signal to the station's token gone at the
    router (for SIGKILL the kernel's teardown of the killed process, for SIGSTOP the lease), then to the
    first HOLD period, by the device's own timestamp (the same host's clock)."""
    def go(procs: Procs, session: zenoh.Session, _port: int, states: States) -> Result:
        watch = TokensGone(session, "pin/*/alive/monitor/*")
        time.sleep(0.2)
        t0, t0_ns = time.monotonic(), time.time_ns()
        procs.procs["monitor"].send_signal(sig)
        try:
            wait_for(lambda: states.first(DeviceState.HOLD, t0) is not None, 3, "HOLD")
            t_hold, status = states.first(DeviceState.HOLD, t0)  # type: ignore[misc]
            wait_for(lambda: bool(watch.t_ns), 3, "the station's token gone")
            gone_ns = watch.t_ns[0]
            return (t_hold - t0) * 1e3, (status.t_ns - gone_ns) * 1e-6, (gone_ns - t0_ns) * 1e-6
        finally:
            watch.close()
            if sig is signal.SIGSTOP:
                procs.procs["monitor"].send_signal(signal.SIGCONT)
    return go


def device_killed(procs: Procs, session: zenoh.Session, _port: int, _states: States) -> Result:
    lost = TokensGone(session, "pin/r1/alive/device")
    time.sleep(0.2)
    t_wall, t0_ns = time.time(), time.time_ns()
    procs.procs["device"].kill()
    wait_for(lambda: bool(lost.t_ns), 3, "liveliness lost")
    time.sleep(1.0)
    lost.close()
    m = re.search(r"^(\S+ \S+) WARNING sim.hardware: drive \w+: master heartbeat lost", procs.log("sim"), re.M)
    drives_ms = None
    if m:
        t_fault = datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp()
        drives_ms = (t_fault - t_wall) * 1e3
    return (lost.t_ns[0] - t0_ns) * 1e-6, drives_ms, None


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=5)
    p.add_argument("--max-missed-cycles", type=int, default=3, help="the device's CAN watchdog (the robot's: 3)")
    ns = p.parse_args()
    cases: list[tuple[str, Callable[[Procs, zenoh.Session, int, States], Result], str]] = [
        ("F/T node silent", can_fault(cf.FT_NODE, "silent"), "FAULT CAN_TIMEOUT"),
        ("rail drive sends garbage", can_fault(cf.RAIL_NODE, "garbage"), "FAULT CAN_TIMEOUT"),
        ("rotation drive reports a fault", can_fault(cf.ROTATION_NODE, "fault"), "FAULT DRIVE_FAULT"),
        ("F/T data frozen", can_fault(cf.FT_NODE, "frozen"), "FAULT FT_FROZEN"),
        ("monitor killed (kill -9)", monitor_fault(signal.SIGKILL), "HOLD MONITOR_LOST"),
        ("monitor hung (SIGSTOP)", monitor_fault(signal.SIGSTOP), "HOLD MONITOR_LOST"),
        ("device killed (kill -9)", device_killed, "monitor alarm; drives fault on heartbeat"),
    ]
    print(f"fault injection, {ns.n} runs each, device at {1e3 / SIM_STACK_PERIOD_MS:.0f} Hz "
          f"({SIM_STACK_PERIOD_MS:g} ms periods), CAN watchdog {ns.max_missed_cycles} periods:")
    print(f"  {'fault':<32} {'safe state':<42} {'median ms':>9} {'max ms':>8} {'periods (max)':>14}")
    unstarted = 0
    for name, case, outcome in cases:
        runs: list[Result] = []
        for _attempt in range(3 * ns.n):
            if len(runs) == ns.n:
                break
            try:
                runs.append(run_once(case, ns.max_missed_cycles))
            except TimeoutError as exc:  # the stack never got to the fault: counted, not a figure
                unstarted += 1
                print(f"  ({name}: a run did not get to its fault: {exc})")
        if not runs:
            raise SystemExit(f"{name}: no run got to its fault in {3 * ns.n} attempts")
        ms = [r[0] for r in runs]
        extra = [r[1] for r in runs if r[1] is not None]
        if name.startswith("device killed"):
            drives = f"drives {statistics.median(extra):.0f} ms" if extra else "drives ?"
            print(f"  {name:<32} {outcome:<42} {statistics.median(ms):>9.1f} {max(ms):>8.1f} {drives:>14}")
        elif name.startswith("monitor"):  # the device's part, from the station's loss known at the router
            print(f"  {name:<32} {outcome:<42} {statistics.median(ms):>9.1f} {max(ms):>8.1f} {'-':>14}")
            gone = [r[2] for r in runs if r[2] is not None]
            why = "(at the router: the lease)" if "SIGSTOP" in name else "(at the router: the teardown)"
            print(f"  {'  the signal to its token gone':<32} {why:<42} "
                  f"{statistics.median(gone):>9.1f} {max(gone):>8.1f} {'-':>14}")
            print(f"  {'  then to the first HOLD period':<32} {'(the device, its own clock)':<42} "
                  f"{statistics.median(extra):>9.1f} {max(extra):>8.1f} {'-':>14}")
        else:
            periods = f"{max(extra):.0f}" if extra else "-"
            print(f"  {name:<32} {outcome:<42} {statistics.median(ms):>9.1f} {max(ms):>8.1f} {periods:>14}")
    print(f"runs that did not get to their fault (not in the figures): {unstarted}")


if __name__ == "__main__":
    main()
