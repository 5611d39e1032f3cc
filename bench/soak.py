"""Endurance: the whole real-time stack inserting, retracting and inserting again for minutes on end.

    python -m bench.soak [--minutes 10] [--rate-hz 100] [--depth-mm 40] [--controller mpc] [--burner]
        [--monitor-arg=ARG ...] [--keep DIR]

Starts the real processes as the benches' stack does (an embedded router, ``pin-monitor record``,
``pin-sim hardware``, ``pin-device``) and runs one needle's clinical cycle again and again until the
time is up: arm, insert to ``--depth-mm``, rest at the target, abort, which this run's device config
makes a withdrawal to the skin (``safety.retract_on = ["OPERATOR_ABORT"]``, at the drives' 5 mm/s), and
reset. Issue 10's goal is no FAULT in 10 minutes. Printed: each cycle (its insertion's time, the true
tip error at rest from the sim's truth, which only the bench reads, and the late periods and
incomplete CAN cycles in it); then the whole run: cycles that reached the target, every safe state
with its reason, late periods of all periods, CAN misses, telemetry replaced unsent, the device's own
timing (``DeviceStatus.timing``: each phase's p99 over a window of periods; of every window that
overlaps no other, the median window's and the worst's period error, work, SYNC to the last PDO and
tick, against issue 10's budgets: work at most half the period, and at 1 kHz the period error under
0.2 ms), the MPC's step over every solve (p50/p99/max, and its thread's CPU time in it), each
process's CPU share and its resident memory at the first and the last cycle (a leak grows it), the
host's steal, and the station's recording read back (messages, and sequence gaps per key). An arm
the device refuses as not ready (its start interlock) is sent again, as an operator would, for up to
``ARM_WAIT_S``, and the refusals are counted. A cycle that does not reach the target, or whose
command is refused otherwise, ends the run, which says where, and the safe state the device took if
it took one; a failed run's logs and recording are kept, and their folder printed.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from bench.stack import (
    SIM_STACK_PERIOD_MS,
    STATION_ID,
    CommandRefused,
    Procs,
    command,
    cpu_model,
    cpu_seconds,
    free_port,
    resident_mb,
    start_stack,
    started,
    wait_for,
    zenoh_config,
)
from monitor.operator import CommandResult, Operator, send_when_ready
from protocol import codec, keys
from protocol.messages import CommandKind, ControllerStatus, DeviceState, DeviceStatus, LoopTiming, SimTruth
from protocol.runtime import host_steal_s, steal_share
from protocol.stats import percentile

#: The device config of the soak: an operator's abort withdraws the needle (the cycle's end), as fast as
#: the safety config allows.
SOAK_RETRACT_SPEED_M_S = 0.005
#: how long an arm waits for a device that says it is not ready (its start interlock judges the last 1 s)
ARM_WAIT_S = 5.0
SOAK_DEVICE_CONFIG = f"""\
[safety]
retract_on = ["OPERATOR_ABORT"]
retract_speed_m_s = {SOAK_RETRACT_SPEED_M_S}
"""
#: The safe states no step of the cycle asks for (its abort ends in ABORTED): any of them ends the run.
_SAFE = (DeviceState.FAULT, DeviceState.HOLD)


class Watch:
    """The device's state key and the sim's truth, kept small: the transitions, the last status and
    the last truth (a soak at 1 kHz publishes 600,000 statuses in 10 minutes); the truth and the
    controller key's payloads as bytes, decoded when read and after the run (decoding each here
    would load the cores being measured)."""

    def __init__(self, session: zenoh.Session, robot: str = "r1") -> None:
        self._lock = threading.Lock()
        self.transitions: list[tuple[float, DeviceStatus]] = []
        self.last: DeviceStatus | None = None
        self._truth: bytes | None = None  # the last one, decoded only when a cycle reads it (once per cycle)
        self.controller: list[bytes] = []
        # the device's timing (DeviceStatus.timing: each phase's p99 over its last window of periods), one
        # per window that overlaps no other; the period (seq and the periods replaced unsent) the last ended at
        self.windows: list[LoopTiming] = []
        self._window_end = -1
        self._subs = [
            session.declare_subscriber(keys.topic_key(robot, keys.Topic.STATE), self._on_state),
            session.declare_subscriber(keys.topic_key(robot, keys.Topic.SIM_TRUTH), self._on_truth),
            session.declare_subscriber(keys.topic_key(robot, keys.Topic.CONTROLLER),
                                       lambda s: self.controller.append(s.payload.to_bytes())),
        ]

    def _on_state(self, sample: zenoh.Sample) -> None:
        msg = codec.decode(DeviceStatus, sample.payload.to_bytes())
        with self._lock:
            if self.last is None or msg.state is not self.last.state:
                self.transitions.append((time.monotonic(), msg))
            self.last = msg
            t, period = msg.timing, msg.seq + msg.telemetry_dropped
            if t is not None and t.window_periods > 0 and period - self._window_end >= t.window_periods:
                self.windows.append(t)
                self._window_end = period

    def windows_from_now(self) -> None:
        """Keep only the timing windows that begin after the last status so far: the device's first
        periods run late (its warm-up), and a window over them is the start's, not the soak's."""
        with self._lock:
            if self.last is not None:
                self._window_end = self.last.seq + self.last.telemetry_dropped
            self.windows.clear()

    def _on_truth(self, sample: zenoh.Sample) -> None:
        self._truth = sample.payload.to_bytes()

    @property
    def truth(self) -> SimTruth | None:
        raw = self._truth
        return codec.decode(SimTruth, raw) if raw is not None else None

    def wait_state(self, wanted: tuple[DeviceState, ...], after: float, timeout_s: float) -> DeviceStatus | None:
        """The first status in one of ``wanted`` since ``after`` (monotonic), or a safe state the cycle did
        not ask for (FAULT, HOLD); None after ``timeout_s``."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            with self._lock:
                for t, msg in self.transitions:
                    if t >= after and (msg.state in wanted or msg.state in _SAFE):
                        return msg
            time.sleep(0.02)
        return None

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()


@dataclass
class Cycle:
    number: int
    outcome: str  # "reached", or where the cycle ended and in which state
    insertion_s: float = math.nan
    true_error_mm: float = math.nan
    withdrawn_to_mm: float = math.nan  # the depth the device reported once the withdrawal ended
    late: int = 0
    missed: int = 0
    steal: float = 0.0  # the share of the vCPUs the host stole over the cycle
    code: str = ""  # the reason code of a state that ended the cycle early
    reason: str = ""
    arms_refused: int = 0  # arms the device's start interlock refused ("not ready") before one was accepted
    refusals: tuple[str, ...] = ()  # the device's answer to each of them


@dataclass
class SoakResult:
    cpu: str
    rate_hz: float
    cycles: list[Cycle] = field(default_factory=list)
    safe_states: list[str] = field(default_factory=list)  # every FAULT or HOLD, with its reason
    periods: int = 0
    late: int = 0
    missed: int = 0
    telemetry_dropped: int = 0
    solves_ms: list[float] = field(default_factory=list)
    solves_cpu_ms: list[float] = field(default_factory=list)  # the CPU time of each step's thread in it
    windows: list[LoopTiming] = field(default_factory=list)  # the device's timing, one per disjoint window
    cpu_share: dict[str, float] = field(default_factory=dict)
    rss_first_mb: dict[str, float] = field(default_factory=dict)
    rss_last_mb: dict[str, float] = field(default_factory=dict)
    steal: float = 0.0
    wall_s: float = 0.0
    recorded: int = 0
    gaps: dict[str, int] = field(default_factory=dict)
    folder: Path | None = None  # where the processes' logs and the recording are, if kept

    @property
    def reached(self) -> int:
        return sum(c.outcome == "reached" for c in self.cycles)

    @property
    def ok(self) -> bool:
        """Every cycle reached its target and came back, and the device never took a safe state."""
        return bool(self.cycles) and self.reached == len(self.cycles) and not self.safe_states


def _send(op: Operator, kind: CommandKind, **kwargs: float) -> None:
    started(op.send("r1", kind, **kwargs))  # a refusal (CommandRefused) ends the cycle


def arm_when_ready(op: Operator, wait_s: float = ARM_WAIT_S) -> tuple[str, ...]:
    """Arm as an operator does (``monitor.operator.send_when_ready``): while the device says it is not
    ready (its start interlock), again, for up to ``wait_s``; any other refusal, or still not ready
    then, is the cycle's end. Returns the device's answer to each arm refused as not ready before one
    was accepted."""
    refusals: list[CommandResult] = []
    started(send_when_ready(lambda: op.send("r1", CommandKind.ARM), wait_s, on_refused=refusals.append))
    return tuple(r.ack.detail if r.ack is not None else r.error for r in refusals)


def _ended(number: int, where: str, got: DeviceStatus | None, timeout_s: float, **done: float) -> Cycle:
    if got is None:
        return Cycle(number, f"{where}: no state change within {timeout_s:.0f} s", **done)
    return Cycle(number, f"{where} ended in {got.state.value} [{got.reason_code.value}] ({got.reason})",
                 code=got.reason_code.value, reason=got.reason, **done)


def _cycle(op: Operator, watch: Watch, number: int, depth_m: float, timeout_s: float) -> Cycle:
    """One needle: arm, insert, rest, withdraw, reset. Ends early, and says where: in a safe state, or
    at a command the device refused."""
    start = watch.last
    try:
        return _steps(op, watch, number, depth_m, timeout_s, start)
    except CommandRefused as exc:
        return Cycle(number, f"a command was refused: {exc}")


def _steps(op: Operator, watch: Watch, number: int, depth_m: float, timeout_s: float,
           start: DeviceStatus | None) -> Cycle:
    t = time.monotonic()
    refused = arm_when_ready(op)
    got = watch.wait_state((DeviceState.ARMED,), t, 10)
    if got is None or got.state is not DeviceState.ARMED:
        return _ended(number, "arming", got, 10)
    t = time.monotonic()
    _send(op, CommandKind.INSERT, target_depth_m=depth_m)
    got = watch.wait_state((DeviceState.TARGET_REACHED,), t, timeout_s)
    insertion_s = time.monotonic() - t
    if got is None or got.state is not DeviceState.TARGET_REACHED:
        return _ended(number, "the insertion", got, timeout_s, insertion_s=insertion_s)
    time.sleep(0.5)  # at rest: the tip springs back to where the error is scored
    truth = watch.truth
    err = math.hypot(truth.tip_m.x - truth.target_m.x, truth.tip_m.y - truth.target_m.y) * 1e3 if truth else math.nan
    t = time.monotonic()
    withdraw_s = depth_m / SOAK_RETRACT_SPEED_M_S * 2.0 + 10.0
    _send(op, CommandKind.ABORT)
    got = watch.wait_state((DeviceState.ABORTED,), t, withdraw_s)
    if got is None or got.state is not DeviceState.ABORTED:
        return _ended(number, "the withdrawal", got, withdraw_s, insertion_s=insertion_s, true_error_mm=err)
    withdrawn_mm = got.depth_m * 1e3
    t = time.monotonic()
    _send(op, CommandKind.RESET)
    got = watch.wait_state((DeviceState.IDLE,), t, 10)
    end = watch.last
    late = end.overruns - start.overruns if end and start else 0
    missed = end.missed_can_cycles - start.missed_can_cycles if end and start else 0
    done = {"insertion_s": insertion_s, "true_error_mm": err, "withdrawn_to_mm": withdrawn_mm,
            "late": late, "missed": missed, "arms_refused": len(refused), "refusals": refused}
    if got is None or got.state is not DeviceState.IDLE:
        return _ended(number, "the reset", got, 10, **done)
    return Cycle(number, "reached", **done)  # type: ignore[arg-type]


def soak(minutes: float, *, rate_hz: float = 1e3 / SIM_STACK_PERIOD_MS, depth_mm: float = 40.0,
         controller: str = "mpc", burner: bool = False, monitor_args: tuple[str, ...] = (),
         max_cycles: int | None = None, keep: Path | None = None,
         on_cycle: Callable[[Cycle], None] | None = None) -> SoakResult:
    """Run the soak for ``minutes`` or ``max_cycles`` cycles, whichever ends first (the last cycle
    started in time is finished); ``on_cycle(cycle)`` is called after each. The processes' logs and
    the recording stay in ``keep`` if given, and in a new temporary folder if the run failed
    (``SoakResult.folder``)."""
    result = SoakResult(cpu_model(), rate_hz)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    tmp = keep or Path(tempfile.mkdtemp(prefix="pin-soak-"))
    tmp.mkdir(parents=True, exist_ok=True)
    config = tmp / "soak-device.toml"
    config.write_text(SOAK_DEVICE_CONFIG)
    rec = tmp / "rec"
    try:
        with contextlib.ExitStack() as stack:  # undone last first: the processes, the router, the burner
            if burner:
                burn = subprocess.Popen([sys.executable, "-c", "while True: pass"])
                stack.callback(burn.wait)
                stack.callback(burn.kill)
            router = stack.enter_context(zenoh.open(zenoh_config(mode="router", listen=(endpoint,))))
            procs = Procs(tmp)
            stack.callback(procs.stop_all)
            start_stack(procs, router, endpoint, rec, period_ms=1e3 / rate_hz,
                        device_args=("--controller", controller, "--config", str(config)), monitor_args=monitor_args)
            watch = Watch(router)
            stack.callback(watch.close)
            op = Operator(router, issuer=STATION_ID)
            stack.callback(op.close)
            if not op.wait_for_device("r1", 10):
                raise TimeoutError("the device's command queryable did not appear within 10 s")
            wait_for(lambda: watch.last is not None, 10, "the device's first status")
            pids = {name: p.pid for name, p in procs.procs.items()}
            cpu0 = {name: cpu_seconds(pid, children=True) for name, pid in pids.items()}
            steal0, t0 = host_steal_s(), time.monotonic()
            first = watch.last
            watch.windows_from_now()
            # the insertion's time at the MPC's speed is ~0.25 s per mm here; give it four times that
            timeout_s = max(60.0, depth_mm * 1.0)
            while time.monotonic() - t0 < minutes * 60.0 and len(result.cycles) < (max_cycles or sys.maxsize):
                steal_c, t_c = host_steal_s(), time.monotonic()
                cycle = _cycle(op, watch, len(result.cycles) + 1, depth_mm / 1e3, timeout_s)
                cycle.steal = steal_share(host_steal_s() - steal_c, time.monotonic() - t_c)
                result.cycles.append(cycle)
                if len(result.cycles) == 1:
                    result.rss_first_mb = {n: resident_mb(pid, children=True) for n, pid in pids.items()}
                if on_cycle is not None:
                    on_cycle(cycle)
                if cycle.outcome != "reached":
                    break
            result.wall_s = time.monotonic() - t0
            result.steal = steal_share(host_steal_s() - steal0, result.wall_s)
            result.cpu_share = {n: (cpu_seconds(pid, children=True) - cpu0[n]) / result.wall_s
                                for n, pid in pids.items()}
            result.rss_last_mb = {n: resident_mb(pid, children=True) for n, pid in pids.items()}
            last = watch.last
            if last is not None and first is not None:
                result.periods = last.seq - first.seq
                result.late = last.overruns - first.overruns
                result.missed = last.missed_can_cycles - first.missed_can_cycles
                result.telemetry_dropped = last.telemetry_dropped - first.telemetry_dropped
            result.safe_states = [f"{m.state.value} [{m.reason_code.value}] ({m.reason})"
                                  for _, m in watch.transitions if m.state in _SAFE]
        result.windows = list(watch.windows)
        solved = [m for m in (codec.decode(ControllerStatus, b) for b in watch.controller) if m.iterations >= 1]
        result.solves_ms = [m.compute_time_s * 1e3 for m in solved]
        result.solves_cpu_ms = [m.compute_cpu_s * 1e3 for m in solved if m.compute_cpu_s is not None]
        for path in sorted(rec.glob("*.mcap")):
            info = subprocess.run([*command("pin-monitor"), "info", str(path), "--json", "--events", "0", "--no-crc"],
                                  capture_output=True, text=True, check=True)
            summary = json.loads(info.stdout)
            result.recorded += summary["messages"]
            for topic, stats in summary["topics"].items():
                result.gaps[topic] = result.gaps.get(topic, 0) + stats["gaps"]
    finally:
        if keep is None and result.ok:  # a failed run's logs and recording stay, for its cause
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            result.folder = tmp
    return result


def _print_cycle(c: Cycle) -> None:
    print(f"cycle {c.number}: {c.outcome}; insertion {c.insertion_s:.1f} s, true tip error at rest "
          f"{c.true_error_mm:.3f} mm; late periods {c.late}, incomplete CAN cycles {c.missed}; steal "
          f"{c.steal * 100:.1f} %" + (f"; {c.arms_refused} arms refused as not ready first" if c.arms_refused else ""),
          flush=True)


def _windows_line(windows: list[LoopTiming], period_s: float) -> str:
    """The device's own p99s over the run, from its windows: the median window's and the worst's."""
    def spread(name: str) -> str:
        values = [getattr(t, name) * 1e3 for t in windows]
        return f"{percentile(values, 0.5):.3f} / {max(values):.3f}"

    return (f"the loop's p99 per window of {windows[-1].window_periods} periods ({len(windows)} windows; the median "
            f"window / the worst, ms): period error {spread('period_error_s')}; work {spread('work_s')} "
            f"(budget: half the period, {period_s * 500:.3f}); SYNC to the last PDO {spread('sync_to_pdos_s')}; "
            f"tick {spread('tick_s')} of {period_s * 1e3:.3f}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--rate-hz", type=float, default=1e3 / SIM_STACK_PERIOD_MS)
    p.add_argument("--depth-mm", type=float, default=40.0)
    p.add_argument("--controller", default="mpc")
    p.add_argument("--burner", action="store_true", help="another process burns one core meanwhile")
    p.add_argument("--monitor-arg", action="append", default=[], metavar="ARG",
                   help="passed to `pin-monitor record` (repeatable)")
    p.add_argument("--keep", type=Path, help="keep the logs and the recording in this folder")
    ns = p.parse_args(argv)
    if ns.minutes <= 0 or ns.rate_hz <= 0 or ns.depth_mm <= 0:
        p.error("--minutes, --rate-hz and --depth-mm must be positive")
    print(f"CPU: {cpu_model()}, {os.cpu_count()} cores; {ns.rate_hz:.0f} Hz, {ns.controller}, cycles to "
          f"{ns.depth_mm:g} mm for {ns.minutes:g} min; "
          f"{'one core burnt by another process' if ns.burner else 'no other load'}", flush=True)
    r = soak(ns.minutes, rate_hz=ns.rate_hz, depth_mm=ns.depth_mm, controller=ns.controller, burner=ns.burner,
             monitor_args=tuple(ns.monitor_arg), keep=ns.keep, on_cycle=_print_cycle)
    errors = [c.true_error_mm for c in r.cycles if not math.isnan(c.true_error_mm)]
    print(f"\n{r.reached} of {len(r.cycles)} cycles reached the target in {r.wall_s / 60:.1f} min; safe states: "
          f"{'; '.join(r.safe_states) or 'none'}; arms refused as not ready (then accepted): "
          f"{sum(c.arms_refused for c in r.cycles)}")
    for reason, count in Counter(x for c in r.cycles for x in c.refusals).most_common():
        print(f"  {count} x {reason}")
    if errors:
        print(f"true tip error at rest: p50 {percentile(errors, 0.5):.3f}, max {max(errors):.3f} mm")
    share = 100.0 * r.late / r.periods if r.periods else math.nan
    print(f"late periods {r.late} of {r.periods} ({share:.3f} %), incomplete CAN cycles {r.missed}, "
          f"telemetry replaced unsent {r.telemetry_dropped}")
    if r.windows:
        print(_windows_line(r.windows, 1.0 / r.rate_hz))
    if r.solves_ms:
        print(f"MPC step, {len(r.solves_ms)} solves: p50 {percentile(r.solves_ms, 0.5):.3f}, p99 "
              f"{percentile(r.solves_ms, 0.99):.3f}, max {max(r.solves_ms):.3f} ms" + (
                  f"; of it on the CPU p50 {percentile(r.solves_cpu_ms, 0.5):.3f}, p99 "
                  f"{percentile(r.solves_cpu_ms, 0.99):.3f} ms (the rest runnable but preempted, or stolen)"
                  if r.solves_cpu_ms else ""))
    print("CPU share of one core: " + ", ".join(f"{k} {v * 100:.0f} %" for k, v in r.cpu_share.items())
          + f"; the host's steal {r.steal * 100:.1f} % of the vCPUs")
    print("resident memory, first cycle -> last (MB): " + ", ".join(
        f"{k} {r.rss_first_mb.get(k, math.nan):.0f} -> {v:.0f}" for k, v in r.rss_last_mb.items()))
    gaps = {k: v for k, v in r.gaps.items() if v}
    print(f"recorded {r.recorded} messages; sequence gaps: {json.dumps(gaps) if gaps else 'none'}")
    if r.folder is not None:
        print(f"logs and recording in {r.folder}")
    return 0 if r.ok else 1


if __name__ == "__main__":
    sys.exit(main())
