"""Starting the three processes as real commands, for benchmarks and tests (both may compose them)."""

from __future__ import annotations

import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from protocol import transport


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def command(name: str) -> list[str]:
    """The console script, or ``python -m`` of its module when scripts are not on PATH."""
    script = shutil.which(name)
    if script is not None:
        return [script]
    module = {"pin-sim": "sim.cli", "pin-device": "device.cli", "pin-monitor": "monitor.cli"}[name]
    return [sys.executable, "-m", module]


def zenoh_config(*, mode: str, listen: tuple[str, ...] = (), connect: tuple[str, ...] = ()) -> zenoh.Config:
    conf = zenoh.Config()
    for path, value in transport.session_settings(transport.ZenohArgs(mode=mode, listen=listen, connect=connect)):
        conf.insert_json5(path, value)
    return conf


def wait_for(predicate: Callable[[], bool], timeout_s: float, what: str, interval_s: float = 0.02) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(interval_s)


def liveliness_present(session: zenoh.Session, selector: str) -> bool:
    return any(r.ok is not None for r in session.liveliness().get(selector, timeout=0.5))


def port_open(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
        return True
    except OSError:
        return False


@dataclass
class Procs:
    """Processes started from one place, each logging to ``<tmp>/<name>.log``; stopped by SIGINT, then kill."""

    tmp: Path
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)

    def start(self, name: str, argv: list[str], **kwargs: object) -> subprocess.Popen[bytes]:
        with open(self.tmp / f"{name}.log", "wb") as log:
            proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, **kwargs)
        self.procs[name] = proc
        return proc

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text(errors="replace")

    def stop(self, name: str, timeout_s: float = 10.0) -> int:
        proc = self.procs[name]
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        return proc.returncode

    def stop_all(self) -> None:
        for name in list(self.procs):
            self.stop(name)


def start_stack(procs: Procs, session: zenoh.Session, endpoint: str, out: Path, *, robot: str = "r1",
                period_ms: float = 2.0, monitor: bool = True, scenario: str | None = None) -> int:
    """Monitor (optional), sim hardware and device on ``endpoint``; returns the CAN hub port."""
    can_port = free_port()
    connect = ["--connect", endpoint]
    if monitor:
        procs.start("monitor", [*command("pin-monitor"), "record", "--robot", robot, "--out", str(out), *connect])
        wait_for(lambda: liveliness_present(session, "pin/*/alive/monitor/*"), 30, "the monitor")
    scenario_args = ["--scenario", scenario] if scenario else []
    procs.start("sim", [*command("pin-sim"), "hardware", "--robot-id", robot, "--can-port", str(can_port),
                        "--sync-period-ms", f"{period_ms:g}", *scenario_args, *connect])
    wait_for(lambda: port_open(can_port), 30, "the sim's CAN hub")
    procs.start("device", [*command("pin-device"), "--robot-id", robot, "--can-port", str(can_port),
                           "--period-ms", f"{period_ms:g}", *connect])
    wait_for(lambda: liveliness_present(session, f"pin/{robot}/alive/device"), 30, "the device")
    return can_port
