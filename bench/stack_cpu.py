"""Where one robot's CPU goes: each process of a running stack, during an insertion.

    python -m bench.stack_cpu [--runs 3] [--window-s 8] [--controller mpc]

For each run, the whole stack (monitor, sim, device on an embedded router, the realistic scenario) is
started, an 80 mm insertion begun, and each process's CPU (user + system, from /proc, the station's
viewer child counted with it) taken over ``--window-s`` seconds of the insertion, as a share of one
CPU. Each run is made twice: with the monitor's Rerun recording and with ``--no-rrd``. Prints the CPU
model, the median and max share per process, and the host's steal over the windows: issue 10 asks
what each process costs, with the three on the same two cores.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import zenoh

from bench.stack import (
    STATION_ID,
    Procs,
    States,
    cpu_model,
    cpu_seconds,
    free_port,
    start_stack,
    wait_for,
    zenoh_config,
)
from monitor.operator import Operator
from protocol.messages import CommandKind, DeviceState
from protocol.runtime import host_steal_s

DEPTH_M = 0.08


def run_once(controller: str, window_s: float, monitor_args: tuple[str, ...]) -> tuple[dict[str, float], float]:
    """Each process's share of a CPU over the window, and the host's steal share (all CPUs) meanwhile."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with tempfile.TemporaryDirectory() as tmp, zenoh.open(zenoh_config(mode="router", listen=(endpoint,))) as router:
        procs = Procs(Path(tmp))
        try:
            start_stack(procs, router, endpoint, Path(tmp) / "rec", scenario="realistic", monitor_args=monitor_args,
                        device_args=("--controller", controller))
            states = States(router)
            op = Operator(router, issuer=STATION_ID)
            try:
                op.wait_for_device("r1", 10)
                op.send("r1", CommandKind.ARM)
                wait_for(lambda: bool(states.samples) and states.last.state is DeviceState.ARMED, 5, "ARMED")
                op.send("r1", CommandKind.INSERT, target_depth_m=DEPTH_M)
                wait_for(lambda: states.last.depth_m > 0.005, 10, "insertion under way")
                pids = {name: p.pid for name, p in procs.procs.items()}
                cpu0 = {name: cpu_seconds(pid, children=True) for name, pid in pids.items()}
                steal0, t0 = host_steal_s(), time.monotonic()
                time.sleep(window_s)
                if states.last.state is not DeviceState.INSERTING:
                    raise RuntimeError(f"the insertion ended within the window: {states.last.state.value} "
                                       f"({states.last.reason})")
                cpu1 = {name: cpu_seconds(pid, children=True) for name, pid in pids.items()}
                dt = time.monotonic() - t0
                steal = (host_steal_s() - steal0) / (dt * (os.cpu_count() or 1))
                return {name: (cpu1[name] - cpu0[name]) / dt for name in pids}, steal
            finally:
                op.close()
                states.close()
        finally:
            procs.stop_all()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--window-s", type=float, default=8.0)
    p.add_argument("--controller", default="mpc")
    ns = p.parse_args()
    print(f"CPU: {cpu_model()}, {os.cpu_count()} cores; realistic scenario, {ns.controller}, {DEPTH_M * 1e3:.0f} mm, "
          f"{ns.runs} runs each, {ns.window_s:g} s windows in the insertion; share of one CPU:")
    for label, monitor_args in (("monitor records .rrd", ()), ("monitor --no-rrd", ("--no-rrd",))):
        shares: dict[str, list[float]] = {}
        steals: list[float] = []
        for _ in range(ns.runs):
            per, steal = run_once(ns.controller, ns.window_s, monitor_args)
            steals.append(steal)
            for name, share in per.items():
                shares.setdefault(name, []).append(share)
        cells = ", ".join(f"{name} {100 * statistics.median(v):.1f} % (max {100 * max(v):.1f})"
                          for name, v in shares.items())
        print(f"  {label}: {cells}; host steal {100 * min(steals):.1f}-{100 * max(steals):.1f} %")


if __name__ == "__main__":
    main()
