"""Where a control period's time goes, with sim, device and monitor on the same two cores.

    python -m bench.loop_phases [--seconds 10] [--rate-hz 100] [--burner] [--controller mpc] [--runs 1]
        [--monitor-arg=ARG ...] [--device-arg=ARG ...]

Starts the real processes (an embedded router, ``pin-monitor record``, ``pin-sim hardware``,
``pin-device``), arms, and inserts slowly enough that the insertion lasts the whole measurement. It
prints, from the device's own state key (``DeviceStatus.timing``, the p99 of each phase over its last
1000 periods, sampled through the run and the worst window kept), the phases of a period: SYNC to
the last PDO, checks, estimate, control, command, publish (the hand-off), the device's own work and
the whole tick; the late periods and CAN misses over the run; the sim's SYNC answer time (its log);
each process's CPU share (from /proc, the station's view in its child process counted;
``--monitor-arg=--no-rrd`` for the station without its Rerun recording; ``--device-arg=--config=FILE``
for a device configuration of its own, e.g. ``loop.spin_s``) and the host's steal time
over the run (the time the hypervisor took the vCPUs away, in % of the two: these VMs lose 0-20 %,
and that moves every figure here); and, with the MPC, its whole step in this real closed loop: the
``compute_time_s`` of every solve the device published on its controller key during the run (the
step on the solver's thread, as ``bench.mpc_timing`` times it in lockstep, less its waits at the
real-time gate: its Python runs only between the loop's ticks), the thread's CPU time in it
(``compute_cpu_s``: the rest of the step it was runnable but preempted, or the host had the vCPU),
and those waits (``gate_wait_s``). The controller key's
payloads are kept as bytes while the stack runs and decoded after it, so the bench adds no decoding
to the two cores it measures.
``--burner`` adds a process that burns one core (``python -c 'while True: pass'``), the issue's
loaded case. The CPU model is printed first: figures from one machine do not hold on another.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import zenoh

from bench.stack import (
    READY_WAIT_S,
    SIM_STACK_PERIOD_MS,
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
from protocol import codec, keys
from protocol.messages import CommandKind, ControllerStatus, DeviceState, LoopTiming
from protocol.runtime import host_steal_s, steal_share
from protocol.stats import percentile


def measure(rate_hz: float, seconds: float, *, burner: bool, controller: str,
            monitor_args: tuple[str, ...] = (), device_args: tuple[str, ...] = ()) -> dict[str, object]:
    period_ms = 1e3 / rate_hz
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    burn = None
    with tempfile.TemporaryDirectory() as tmp, zenoh.open(zenoh_config(mode="router", listen=(endpoint,))) as router:
        procs = Procs(Path(tmp))
        try:
            if burner:
                burn = subprocess.Popen([sys.executable, "-c", "while True: pass"])
            start_stack(procs, router, endpoint, Path(tmp) / "rec", period_ms=period_ms,
                        device_args=("--controller", controller, *device_args), monitor_args=monitor_args)
            states = States(router)
            op = Operator(router, issuer=STATION_ID)
            op.wait_for_device("r1", 10)
            # a loop that cannot keep this rate is refused the start (its interlock): measured as it runs
            armed = op.send_ready("r1", CommandKind.ARM, wait_ready_s=READY_WAIT_S)
            wait_for(lambda: bool(states.samples) and (not armed.ok or states.last.state in (DeviceState.ARMED,
                                                                                              DeviceState.FAULT)),
                     10, "ARMED" if armed.ok else "the device's state")
            start_state = states.last
            if armed.ok:
                op.send_ready("r1", CommandKind.INSERT, target_depth_m=0.1, wait_ready_s=READY_WAIT_S)
            raw: list[bytes] = []
            ctrl = router.declare_subscriber(keys.topic_key("r1", keys.Topic.CONTROLLER),
                                             lambda sample: raw.append(sample.payload.to_bytes()))
            pids = {name: p.pid for name, p in procs.procs.items()}
            cpu0 = {name: cpu_seconds(pid, children=True) for name, pid in pids.items()}
            steal0 = host_steal_s()
            t0 = time.monotonic()
            worst: LoopTiming | None = None
            while time.monotonic() - t0 < seconds:
                time.sleep(0.5)
                timing = states.last.timing
                if timing is not None and timing.window_periods >= 500 and (worst is None or
                                                                             timing.work_s > worst.work_s):
                    worst = timing
            elapsed = time.monotonic() - t0
            steal = steal_share(host_steal_s() - steal0, elapsed)
            ctrl.undeclare()
            cpu = {name: (cpu_seconds(pid, children=True) - cpu0[name]) / elapsed for name, pid in pids.items()}
            last = states.last
            op.close()
            states.close()
            procs.stop("device")
            procs.stop("sim")
            sim_answer = next((line.split("SYNC answer: ", 1)[1] for line in procs.log("sim").splitlines()
                               if "SYNC answer: " in line), "not logged")
            solved = [m for m in (codec.decode(ControllerStatus, b) for b in raw) if m.iterations >= 1]
            solves = [m.compute_time_s for m in solved]
            waits = [m.gate_wait_s for m in solved]
            cpus = [m.compute_cpu_s for m in solved if m.compute_cpu_s is not None]
            return {"state": last.state.value, "reason": last.reason, "refused": "" if armed.ok else armed.describe(),
                    "timing": last.timing, "worst": worst,
                    "overruns": last.overruns - start_state.overruns, "periods": last.seq - start_state.seq,
                    "missed": last.missed_can_cycles - start_state.missed_can_cycles,
                    "dropped": last.telemetry_dropped, "cpu": cpu, "sim_answer": sim_answer,
                    "solves": solves, "waits": waits, "cpus": cpus, "steal": steal}
        finally:
            if burn is not None:
                burn.kill()
                burn.wait()
            procs.stop_all()


def _ms(t: LoopTiming | None) -> str:
    if t is None:
        return "no timing published"
    return (f"SYNC->PDOs {t.sync_to_pdos_s * 1e3:.3f}, checks {t.checks_s * 1e3:.3f}, estimate "
            f"{t.estimate_s * 1e3:.3f}, control {t.control_s * 1e3:.3f}, command {t.command_s * 1e3:.3f}, publish "
            f"{t.publish_s * 1e3:.3f}; work {t.work_s * 1e3:.3f}, tick {t.tick_s * 1e3:.3f}, period error "
            f"{t.period_error_s * 1e3:.3f} ms")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--rate-hz", type=float, default=1e3 / SIM_STACK_PERIOD_MS)
    p.add_argument("--burner", action="store_true", help="another process burns one core meanwhile")
    p.add_argument("--controller", default="mpc")
    p.add_argument("--runs", type=int, default=1)
    p.add_argument("--monitor-arg", action="append", default=[], metavar="ARG",
                   help="passed to `pin-monitor record` (repeatable), e.g. --monitor-arg=--no-rrd")
    p.add_argument("--device-arg", action="append", default=[], metavar="ARG",
                   help="passed to `pin-device` (repeatable), e.g. --device-arg=--config=FILE")
    ns = p.parse_args(argv)
    print(f"CPU: {cpu_model()}, {os.cpu_count()} cores; {ns.rate_hz:.0f} Hz, {ns.controller}, "
          f"{'one core burnt by another process' if ns.burner else 'no other load'}"
          f"{'; the station with ' + ' '.join(ns.monitor_arg) if ns.monitor_arg else ''}"
          f"{'; the device with ' + ' '.join(ns.device_arg) if ns.device_arg else ''}")
    for run in range(ns.runs):
        r = measure(ns.rate_hz, ns.seconds, burner=ns.burner, controller=ns.controller,
                    monitor_args=tuple(ns.monitor_arg), device_args=tuple(ns.device_arg))
        print(f"run {run + 1}: final state {r['state']} ({r['reason']}); late periods {r['overruns']} of "
              f"{r['periods']}, incomplete CAN cycles {r['missed']}, telemetry replaced unsent {r['dropped']}")
        if r["refused"]:
            print(f"  no insertion: {r['refused']}")
        print(f"  p99 per phase, last window:  {_ms(r['timing'])}")  # type: ignore[arg-type]
        print(f"  p99 per phase, worst window: {_ms(r['worst'])}")  # type: ignore[arg-type]
        print(f"  sim SYNC answer: {r['sim_answer']}")
        solves = [t * 1e3 for t in r["solves"]]  # type: ignore[attr-defined]
        waits = [t * 1e3 for t in r["waits"]]  # type: ignore[attr-defined]
        cpus = [t * 1e3 for t in r["cpus"]]  # type: ignore[attr-defined]
        if solves:
            print(f"  MPC step (solver's thread, its waits at the gate apart), {len(solves)} solves: p50 "
                  f"{percentile(solves, 0.5):.3f}, p90 {percentile(solves, 0.9):.3f}, p99 "
                  f"{percentile(solves, 0.99):.3f}, max {max(solves):.3f} ms")
            if cpus:
                print(f"  of it on a CPU (the thread's CPU time): p50 {percentile(cpus, 0.5):.3f}, p90 "
                      f"{percentile(cpus, 0.9):.3f}, p99 {percentile(cpus, 0.99):.3f}, max {max(cpus):.3f} ms")
            print(f"  its waits at the gate (the loop's tick to end): p50 {percentile(waits, 0.5):.3f}, p90 "
                  f"{percentile(waits, 0.9):.3f}, p99 {percentile(waits, 0.99):.3f}, max {max(waits):.3f} ms; "
                  f"step and waits, p99 {percentile([a + b for a, b in zip(solves, waits, strict=True)], 0.99):.3f} ms")
        cpu = r["cpu"]
        print("  CPU share of one core: " + ", ".join(f"{k} {v * 100:.0f} %" for k, v in cpu.items())  # type: ignore[union-attr]
              + f"; the host's steal {r['steal'] * 100:.1f} % of the vCPUs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
