"""Shared fixtures: free ports, an embedded Zenoh router, and the three processes as real commands.

Every Zenoh config here disables multicast scouting and names its endpoints on 127.0.0.1. Every
process a test starts is stopped (SIGINT, then kill) when the test ends, whatever happened.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import zenoh

from protocol import transport


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def command(name: str) -> list[str]:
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
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(interval_s)


@dataclass
class Procs:
    """Processes started by a test, stopped at teardown."""

    tmp: Path
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)

    def start(self, name: str, argv: list[str], **kwargs: object) -> subprocess.Popen[bytes]:
        log = open(self.tmp / f"{name}.log", "wb")  # noqa: SIM115
        proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, **kwargs)
        log.close()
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


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Procs]:
    p = Procs(tmp_path)
    yield p
    p.stop_all()


@pytest.fixture
def router() -> Iterator[tuple[zenoh.Session, str]]:
    """An embedded Zenoh router on a free loopback port: (session, endpoint)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zenoh_config(mode="router", listen=(endpoint,))) as session:
        yield session, endpoint


def liveliness_present(session: zenoh.Session, selector: str) -> bool:
    return any(r.ok is not None for r in session.liveliness().get(selector, timeout=0.5))


@dataclass
class Stack:
    endpoint: str
    can_port: int
    out: Path
    procs: Procs
    session: zenoh.Session


@pytest.fixture
def stack(procs: Procs, router: tuple[zenoh.Session, str], tmp_path: Path) -> Iterator[Stack]:
    """Monitor, sim hardware and device as three processes on the embedded router (robot r1)."""
    session, endpoint = router
    can_port = free_port()
    out = tmp_path / "session"
    connect = ["--connect", endpoint]
    procs.start("monitor", [*command("pin-monitor"), "record", "--robot", "r1", "--out", str(out), *connect])
    wait_for(lambda: liveliness_present(session, "pin/*/alive/monitor/*"), 30, "the monitor")
    procs.start("sim", [*command("pin-sim"), "hardware", "--robot-id", "r1", "--can-port", str(can_port), *connect])

    def hub_up() -> bool:
        try:
            socket.create_connection(("127.0.0.1", can_port), timeout=0.2).close()
            return True
        except OSError:
            return False

    wait_for(hub_up, 30, "the sim's CAN hub")
    procs.start("device", [*command("pin-device"), "--robot-id", "r1", "--can-port", str(can_port), *connect])
    wait_for(lambda: liveliness_present(session, "pin/r1/alive/device"), 30, "the device")
    yield Stack(endpoint, can_port, out, procs, session)
    for name in ("device", "monitor", "sim"):
        procs.stop(name)


def processes_with(text: str) -> list[int]:
    """PIDs of processes whose command line contains ``text`` (to prove none were left behind)."""
    pids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit() or int(entry) == os.getpid():
            continue
        try:
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                cmdline = f.read().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmdline:
            pids.append(int(entry))
    return pids
