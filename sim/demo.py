"""``pin-sim demo``: one simulated insertion with sim, device and monitor as three processes.

The demo itself hosts an embedded Zenoh router on ``--endpoint`` (default tcp/127.0.0.1:7447, no
router binary to install, multicast scouting off) and starts, as commands::

    pin-monitor record --robot r1 --out DIR     records session.mcap and session.rrd
    pin-sim hardware --robot-id r1 ...          drives, F/T sensor and imager on a CAN hub
    pin-device --robot-id r1 --can-port P ...   the controller, over CAN to the sim

then arms the device and inserts to ``--depth-mm`` with ``pin-monitor command``, resets it once the
target is reached, stops the three, prints ``pin-monitor info`` (its JSON into ``session-info.json``)
and writes ``pin-monitor report``'s ``session.html``.

With ``--secure`` the same runs as a site would: ``pin-monitor pki init DIR/pki`` makes a throwaway CA
and the identities ``device.r1``, ``station.demo``, ``observer.demo`` and ``imager.r1`` (the sim is the
robot's imager), the embedded router listens on ``tls/127.0.0.1:PORT`` with the access-control policy
of ``DIR/pki/router.json5``, every process connects with its own ``--zenoh-config`` file, and the
device requires mutual TLS. Ctrl-C at any moment stops all
three (each handles SIGINT itself; the demo forwards it too) and still leaves a readable recording.
The demo exits 0 only when the insertion reached its target, every process ended cleanly and the
recording, read back, shows no fault of the device: one after the target fails the demo too.
Each process's log is in DIR/<name>.log.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from datetime import datetime
from pathlib import Path
from typing import IO

from protocol import keys, transport
from sim.errors import DemoError

ROBOT_ID = "r1"
#: The device's CAN watchdog against these emulated drives, in periods (the robot's: 3,
#: ``loop.max_missed_cycles``). At 100 Hz and 3 periods it tolerated 26 ms of silence, and CI's stop 21
#: failed on a stall of 41 ms: the sim's hub thread (SCHED_FIFO 30, above every other thread on the
#: machine) returned from select 40.5 ms late while the device ran on. The platform holds any thread
#: that long now and then (``python -m bench.host_latency``: a lone SCHED_FIFO thread on an idle
#: machine, up to 48 ms, once a minute). 10 periods trip after about 96 ms, twice that. On the robot the
#: drives are processors of their own. The tests' and the benches' stacks use it too (bench.stack).
DEVICE_MISSED_CYCLES = 10
#: The throwaway site of ``--secure``: its station (which records and commands) and its observer.
SECURE_STATION = "demo"
#: a recorded state change into FAULT, as ``pin-monitor info`` prints the device's events
_INTO_FAULT = re.compile(r"\[(?P<robot>[^\]]+)\] state_change: (?P<change>\w+ -> FAULT: .*)$")


def _command(name: str) -> list[str]:
    """The console script, or ``python -m`` of its module when scripts are not on PATH."""
    script = shutil.which(name)
    if script is not None:
        return [script]
    module = {"pin-sim": "sim.cli", "pin-device": "device.cli", "pin-monitor": "monitor.cli"}[name]
    return [sys.executable, "-m", module]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class _Stack:
    def __init__(self, out: Path, stop: threading.Event) -> None:
        self.out = out
        self.stop = stop
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self._logs: dict[str, IO[bytes]] = {}

    def start(self, name: str, argv: list[str], *, stdin_tty: bool = False) -> None:
        log = open(self.out / f"{name}.log", "wb")  # noqa: SIM115 - closed in stop_all
        self._logs[name] = log
        self.procs[name] = subprocess.Popen(
            argv, stdout=log, stderr=subprocess.STDOUT, stdin=None if stdin_tty else subprocess.DEVNULL,
        )

    def check_alive(self, *names: str) -> None:
        for name in names:
            code = self.procs[name].poll()
            if code is not None:
                raise DemoError(f"{name} exited with code {code}; see {self.out / (name + '.log')}:\n"
                                + self.tail(name))

    def tail(self, name: str, lines: int = 12) -> str:
        try:
            text = (self.out / f"{name}.log").read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join("    " + line for line in text[-lines:])

    def wait_until(self, what: str, predicate, timeout_s: float, *names: str) -> None:  # noqa: ANN001
        deadline = time.monotonic() + timeout_s
        while not predicate():
            if self.stop.is_set():
                raise KeyboardInterrupt
            self.check_alive(*names)
            if time.monotonic() > deadline:
                raise DemoError(f"timed out after {timeout_s:.0f} s waiting for {what}")
            time.sleep(0.05)

    def run(self, name: str, argv: list[str], timeout_s: float) -> str:
        """Run a one-shot command; interruptible by the stop event."""
        with open(self.out / f"{name}.log", "ab") as log:
            proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=log, stdin=subprocess.DEVNULL)
            deadline = time.monotonic() + timeout_s
            while proc.poll() is None:
                if self.stop.is_set() or time.monotonic() > deadline:
                    proc.send_signal(signal.SIGINT)
                    try:
                        proc.wait(timeout=5)
                    except subprocess.TimeoutExpired:
                        proc.kill()
                        proc.wait()
                    if self.stop.is_set():
                        raise KeyboardInterrupt
                    raise DemoError(f"{' '.join(argv[-6:])} timed out after {timeout_s:.0f} s")
                time.sleep(0.02)
            output = proc.stdout.read().decode(errors="replace").strip() if proc.stdout else ""
            if proc.returncode != 0:
                raise DemoError(f"`{name}` failed (exit {proc.returncode}): {output}")
            return output

    def stop_one(self, name: str, timeout_s: float) -> int | None:
        proc = self.procs.get(name)
        if proc is None:
            return None
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                proc.terminate()
                try:
                    proc.wait(timeout=2.0)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
        return proc.returncode

    def stop_all(self) -> dict[str, int | None]:
        codes = {}
        # The monitor last but one: it records the others' final state; the sim last: the device
        # needs its bus to send the drives their stop.
        for name, timeout in (("device", 3.0), ("monitor", 15.0), ("sim", 3.0)):
            codes[name] = self.stop_one(name, timeout)
        for log in self._logs.values():
            log.close()
        return codes


def faults_in(summary: dict[str, object], robot_id: str = ROBOT_ID) -> list[str]:
    """The device's faults in a ``pin-monitor info --json`` summary, from both of what it recorded: its
    events' state changes into FAULT (each ``<time> [<robot>] state_change: <from> -> FAULT: <reason>``),
    as ``<from> -> FAULT: <reason>``, and the states its state key went through (a FAULT there that no
    event names is one too)."""
    events, visited = summary.get("events"), summary.get("states_visited")
    if not isinstance(events, list) or not isinstance(visited, dict):
        raise DemoError("pin-monitor info --json gave no list of events or no states visited")
    faults = [m["change"] for e in events
              if isinstance(e, str) and (m := _INTO_FAULT.search(e)) is not None and m["robot"] == robot_id]
    if not faults and "FAULT" in (visited.get(robot_id) or ()):
        faults = ["FAULT on the device's state key (no event names it)"]
    return faults


def _device_faults(summary_path: Path) -> list[str]:
    """Every fault of the device in the session's summary, as ``pin-monitor info --json-out`` wrote it
    (the demo runs the monitor as a command: the sim does not import it).

    Raises:
        DemoError: If the summary cannot be read.
    """
    try:
        return faults_in(json.loads(summary_path.read_text()))
    except (OSError, ValueError) as exc:
        raise DemoError(f"cannot read the recording's summary {summary_path}: {exc}") from exc


def run_demo(ns: argparse.Namespace, stop: threading.Event) -> int:
    import zenoh

    out = Path(ns.out) if ns.out else Path.cwd() / datetime.now().strftime("pin-session-%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    endpoint = ns.endpoint
    can_port = _free_port()
    if ns.secure:
        endpoint = "tls/" + endpoint.split("/", 1)[-1]
        pki_dir = out / "pki"
        made = subprocess.run([*_command("pin-monitor"), "pki", "init", str(pki_dir), "--robot", ROBOT_ID,
                               "--station", SECURE_STATION, "--observer", SECURE_STATION, "--imager", ROBOT_ID,
                               "--endpoint", endpoint], capture_output=True, text=True, check=False)
        if made.returncode != 0:
            print(f"pin-sim demo: cannot make the demo's PKI in {pki_dir}: {made.stderr.strip()}", file=sys.stderr)
            return 3

        def connect_as(identity: str) -> list[str]:
            return ["--zenoh-config", str(pki_dir / f"{identity}.json5")]

        conf = transport.build_config(zenoh.Config, transport.ZenohArgs(config_file=str(pki_dir / "router.json5")))
        print(f"PIN demo (secure): Zenoh router on {endpoint}, mutual TLS, access control from "
              f"{pki_dir / 'router.json5'}", flush=True)
        print(f"  watch it with the observer's identity: pin-monitor record --robot {ROBOT_ID} --zenoh-config "
              f"{pki_dir / f'observer.{SECURE_STATION}.json5'} --out WATCH_DIR", flush=True)
    else:
        def connect_as(identity: str) -> list[str]:  # the plain demo has no identities, only the station's id
            station_id = ["--station", SECURE_STATION] if identity.startswith("station.") else []
            return ["--connect", endpoint, *station_id]

        print(f"PIN demo: Zenoh router on {endpoint} (connect any peer or client there to watch r1)", flush=True)
        conf = transport.build_config(zenoh.Config, transport.ZenohArgs(mode="router", listen=(endpoint,)))
    station = f"station.{SECURE_STATION}"
    try:
        router = zenoh.open(conf)
    except zenoh.ZError as exc:
        print(f"pin-sim demo: cannot open the Zenoh router on {endpoint}: {exc} (is another demo running? "
              "use --endpoint)", file=sys.stderr)
        return 3
    stack = _Stack(out, stop)
    t0 = time.monotonic()
    code = 0
    interrupted = False
    try:
        def alive(selector: str) -> bool:
            return any(r.ok is not None for r in router.liveliness().get(selector, timeout=0.5))

        if stop.is_set():
            raise KeyboardInterrupt
        print("  building the device's controller (the MPC's C is compiled once per machine: the first run "
              "takes a few seconds)", flush=True)
        stack.run("device-prepare", [*_command("pin-device"), "--robot-id", ROBOT_ID, "--prepare"], 900)
        stack.start("monitor", [*_command("pin-monitor"), "record", "--robot", ROBOT_ID, "--out", str(out),
                                "--note", f"pin-sim demo, insertion to {ns.depth_mm:g} mm", *connect_as(station)],
                    stdin_tty=True)
        stack.wait_until("the monitor", lambda: alive(keys.monitors_alive_selector()), 30, "monitor")
        print(f"  monitor recording into {out}", flush=True)
        scenario_args = ["--scenario", ns.scenario] if ns.scenario else []
        seed_args = ["--seed", str(ns.seed)] if ns.seed is not None else []
        period = ["--sync-period-ms", f"{ns.period_ms:g}"]
        stack.start("sim", [*_command("pin-sim"), "hardware", "--robot-id", ROBOT_ID, "--can-port", str(can_port),
                            *period, *scenario_args, *seed_args, *connect_as(f"imager.{ROBOT_ID}")])

        def hub_up() -> bool:
            try:
                socket.create_connection(("127.0.0.1", can_port), timeout=0.2).close()
                return True
            except OSError:
                return False

        stack.wait_until("the sim's CAN hub", hub_up, 30, "sim")
        print(f"  sim hardware on CAN hub 127.0.0.1:{can_port}", flush=True)
        tls = ["--require-tls"] if ns.secure else []
        stack.start("device", [*_command("pin-device"), "--robot-id", ROBOT_ID, "--can-port", str(can_port),
                               "--period-ms", f"{ns.period_ms:g}", "--max-missed-cycles", str(ns.max_missed_cycles),
                               *tls, *connect_as(f"device.{ROBOT_ID}")])
        stack.wait_until("the device", lambda: alive(keys.device_alive_key(ROBOT_ID)), 30, "device", "sim")
        print(f"  device up: CAN nodes answered, control loop at {1e3 / ns.period_ms:.0f} Hz, CAN watchdog "
              f"{ns.max_missed_cycles} periods", flush=True)
        cmd = [*_command("pin-monitor"), "command"]
        armed = stack.run("operator", [*cmd, "arm", "--robot", ROBOT_ID, "--wait-state", "ARMED",
                                       "--wait-timeout-s", "5", "--wait-ready-s", "5", *connect_as(station)], 20)
        print("  " + armed.replace("\n", "\n  "), flush=True)
        t_insert = time.monotonic()
        print(f"  inserting to {ns.depth_mm:g} mm ...", flush=True)
        # an insert from ARMED passes the start interlock too: a stall of the host between the two (a 100 ms
        # one, with a burner, left 8 of the window's CAN cycles incomplete) is waited out, as for the arm
        inserted = stack.run("operator", [*cmd, "insert", "--robot", ROBOT_ID, "--depth-mm", f"{ns.depth_mm:g}",
                                          "--wait-state", "TARGET_REACHED", "--wait-timeout-s", str(ns.timeout_s),
                                          "--wait-ready-s", "5", *connect_as(station)], ns.timeout_s + 15)
        print("  " + inserted.replace("\n", "\n  "), flush=True)
        print(f"  insertion took {time.monotonic() - t_insert:.1f} s", flush=True)
        stack.run("operator", [*cmd, "reset", "--robot", ROBOT_ID, *connect_as(station)], 20)
        time.sleep(0.3)  # let the monitor receive the last periods
    except KeyboardInterrupt:
        interrupted = True
    except DemoError as exc:
        print(f"pin-sim demo: {exc}", file=sys.stderr)
        code = 1
    finally:
        interrupted = interrupted or stop.is_set()
        if interrupted:
            print("\nPIN demo: interrupted; stopping sim, device and monitor", flush=True)
        codes = stack.stop_all()
        router.close()
    bad = {n: c for n, c in codes.items() if c not in (0, None)}
    if bad:
        print(f"pin-sim demo: process exit codes {json.dumps(bad)}; logs in {out}", file=sys.stderr)
        code = code or 1
    mcap_path = out / "session.mcap"
    where = f"; recording in {out}" if mcap_path.exists() else ""
    print(f"\nPIN demo: {'interrupted after' if interrupted else 'done in'} {time.monotonic() - t0:.1f} s{where}",
          flush=True)
    if not mcap_path.exists():
        print("  nothing was recorded: interrupted before the monitor had started", flush=True)
    else:
        summary_path = out / "session-info.json"
        info = subprocess.run([*_command("pin-monitor"), "info", str(mcap_path), "--events", "0",
                               "--json-out", str(summary_path)], capture_output=True, text=True, check=False)
        print(info.stdout.rstrip() or info.stderr.rstrip(), flush=True)
        faults: list[str] = []
        if info.returncode != 0:
            code = code or 1
        else:  # the summary is written before the text is printed: exit 0 means it is there
            try:
                faults = _device_faults(summary_path)
            except DemoError as exc:
                print(f"pin-sim demo: {exc}", file=sys.stderr)
                code = code or 1
        if faults:  # the insertion may have reached its target first: a device that faulted still fails
            print(f"pin-sim demo: the device faulted during the session: {'; '.join(faults)}; logs in {out}",
                  file=sys.stderr)
            code = code or 1
        report = subprocess.run([*_command("pin-monitor"), "report", str(mcap_path)], capture_output=True, text=True,
                                check=False)
        print(f"  report: {report.stdout.strip()}" if report.returncode == 0 else
              f"  no report: {report.stderr.strip()}", flush=True)
    if interrupted:
        return 130
    return code
