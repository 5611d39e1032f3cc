"""The quick start's demo, run again and again: how many whole simulated insertions pass, and why not.

    python -m bench.demo_runs [--runs 10] [--burner] [--demo-arg=ARG ...]

Each run is ``pin-sim demo`` exactly as a new user starts it (sim, device and station as processes
on an embedded loopback router, into a new folder), with ``--demo-arg`` passed on (for example
``--demo-arg=--max-missed-cycles=3`` for the robot's CAN watchdog, ``--demo-arg=--period-ms=4``).
A run passes when the demo exits 0: the insertion reached its target, every process ended
cleanly, and the recording shows no fault of the device (one after the target fails the run too).
Each run's line gives its time, the true tip error the demo printed (the sim's truth), the station's
alarms in the recording (an ordinary session has none) and what the drives did when the device left
(left disabled, or faulted on the master's lost heartbeat), and, for a failure, the device's fault
reason (``FAULT`` with its code, from the demo's output and the device's log) or the demo's own
error. ``--burner`` runs another process that burns one core throughout (``python -c 'while True:
pass'``, issue 10's loaded case). The CPU model, the host's speed before the runs
(``bench.stack.host_speed_ms``) and the steal time over each run come with it.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.stack import command, cpu_model, first_safe_state_in, host_speed_ms
from protocol.runtime import host_steal_s, steal_share

_TRUE_ERROR = re.compile(r"true tip error \(sim truth\)[^(]*\(lateral ([0-9.]+) mm\)")


def _why(output: str, log_dir: Path) -> str:
    """The first safe state the device's log names with its code and reason, else the demo's own error."""
    safe = first_safe_state_in(log_dir / "device.log")
    if safe:
        return f"{safe.state} {safe.code} ({safe.reason})"
    errors = [line for line in output.splitlines() if line.startswith("pin-sim demo:")]
    return errors[0] if errors else "exit code only (see the logs)"


def _ending(out: Path) -> str:
    """How the session ended, once the target was behind it: the station's alarms (from the recording's
    summary, ``session-info.json``) and what the drives did when the device left (the sim's log)."""
    try:
        events = json.loads((out / "session-info.json").read_text())["events"]
    except (OSError, ValueError, KeyError):
        return "no recording summary"
    alarms = [e.split(" ", 1)[1] for e in events if "] alarm: " in e]
    sim_log = (out / "sim.log").read_text(errors="replace") if (out / "sim.log").exists() else ""
    if "master heartbeat lost" in sim_log:
        drives = "the drives faulted on the master's heartbeat"
    elif "SWITCH ON DISABLED (disable voltage)" in sim_log:
        drives = "the drives left disabled"
    else:
        drives = "the drives left as they were"
    return f"{len(alarms)} station alarm(s){': ' + alarms[0] if alarms else ''}; {drives}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--burner", action="store_true", help="another process burns one core meanwhile")
    p.add_argument("--demo-arg", action="append", default=[], metavar="ARG", help="passed to `pin-sim demo`")
    p.add_argument("--timeout-s", type=float, default=300.0, help="a run that takes longer fails")
    ns = p.parse_args(argv)
    if ns.runs < 1:
        p.error("--runs must be at least 1")
    print(f"CPU: {cpu_model()}, {os.cpu_count()} cores; host speed {host_speed_ms():.0f} ms (lower is faster); "
          f"{'one core burnt by another process' if ns.burner else 'no other load'}"
          f"{'; pin-sim demo ' + ' '.join(ns.demo_arg) if ns.demo_arg else ''}", flush=True)
    burn = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if ns.burner else None
    passed, steal_total_s, wall_total_s = 0, 0.0, 0.0
    base = Path(tempfile.mkdtemp(prefix="pin-demo-runs-"))  # a failed run's folder is kept, its logs in it
    try:
        for run in range(1, ns.runs + 1):
            out = base / f"run-{run}"
            steal0, t0 = host_steal_s(), time.monotonic()
            # a session of its own: a run that times out is ended with its sim, device and station
            demo = subprocess.Popen([*command("pin-sim"), "demo", "--out", str(out), *ns.demo_arg],
                                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
            code: int | None
            try:
                output, _ = demo.communicate(timeout=ns.timeout_s)
                code = demo.returncode
            except subprocess.TimeoutExpired:
                os.killpg(demo.pid, signal.SIGKILL)
                output, _ = demo.communicate()
                code = None
            took_s = time.monotonic() - t0
            steal_s = host_steal_s() - steal0
            steal_total_s, wall_total_s = steal_total_s + steal_s, wall_total_s + took_s
            steal_pct = 100.0 * steal_share(steal_s, took_s)
            m = _TRUE_ERROR.search(output)
            error = f"true tip error {m.group(1)} mm" if m else "no true tip error printed"
            error += f"; {_ending(out)}"
            if code == 0:
                passed += 1
                shutil.rmtree(out, ignore_errors=True)
                print(f"run {run}: passed in {took_s:.1f} s, {error}; steal {steal_pct:.1f} %", flush=True)
            else:
                why = f"timed out after {ns.timeout_s:g} s" if code is None else _why(output, out)
                print(f"run {run}: FAILED (exit {code}) in {took_s:.1f} s: {why}; {error}; "
                      f"steal {steal_pct:.1f} %; logs in {out}", flush=True)
    finally:
        if burn is not None:
            burn.kill()
            burn.wait()
        if not any(base.iterdir()):
            base.rmdir()
    steal_pct = 100.0 * steal_share(steal_total_s, wall_total_s)
    print(f"passed {passed} of {ns.runs}; the host's steal over the runs {steal_pct:.1f} % of the vCPUs")
    return 0 if passed == ns.runs else 1


if __name__ == "__main__":
    sys.exit(main())
