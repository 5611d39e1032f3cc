"""How late this machine wakes a real-time thread: the scheduling stalls no software above it can avoid.

    python -m bench.host_latency [--seconds 20] [--period-ms 1]

A SCHED_FIFO 90 thread sleeps to an absolute deadline every period and records how late it woke
(as cyclictest does), and the host's steal time (/proc/stat) over the run is printed beside it. On a
VM whose host takes the vCPUs away now and then, these stalls reach several milliseconds whatever
the guest's priorities: the emulated drives (``pin-sim hardware``), which on the robot are processors
of their own, then answer a SYNC that late, and the device's CAN watchdog judges them. Every wake-up
over 10 ms late is listed with its wall time (on this project's VMs they come at about the same
second of every minute, steal counted or not). Prints the CPU model first.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from datetime import datetime

from bench.stack import cpu_model, percentile
from protocol.runtime import host_steal_s


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--period-ms", type=float, default=1.0)
    ns = p.parse_args(argv)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(90))
        policy = "SCHED_FIFO 90"
    except OSError as exc:
        policy = f"normal scheduling (SCHED_FIFO not permitted: {exc})"
    period = ns.period_ms / 1e3
    steal0 = host_steal_s()
    late: list[float] = []
    worst: list[tuple[float, float]] = []  # (lateness in ms, wall time) of wake-ups over 10 ms
    next_t = time.monotonic()
    end = next_t + ns.seconds
    while True:
        next_t += period
        slack = next_t - time.monotonic()
        if slack > 0:
            time.sleep(slack)
        now = time.monotonic()
        late.append((now - next_t) * 1e3)
        if late[-1] > 10.0:
            worst.append((late[-1], time.time()))
        if now > end:
            break
    steal_ms = (host_steal_s() - steal0) * 1e3
    print(f"CPU: {cpu_model()}, {os.cpu_count()} cores; {policy}, {ns.period_ms:g} ms period, {ns.seconds:g} s")
    print(f"wake-up lateness: median {percentile(late, 0.5):.3f} ms, p99 {percentile(late, 0.99):.3f} ms, "
          f"p99.9 {percentile(late, 0.999):.3f} ms, max {max(late):.3f} ms; over 2 ms {sum(x > 2 for x in late)}, "
          f"over 4 ms {sum(x > 4 for x in late)}, over 6 ms {sum(x > 6 for x in late)} of {len(late)}")
    print(f"steal time over the run (all CPUs): {steal_ms:.0f} ms")
    if worst:  # when they came: a stall at the same second of every minute is the platform's own schedule
        print("wake-ups over 10 ms late: " + ", ".join(
            f"{ms:.1f} ms at {datetime.fromtimestamp(t).strftime('%H:%M:%S.%f')[:-3]}" for ms, t in worst))
    return 0


if __name__ == "__main__":
    sys.exit(main())
