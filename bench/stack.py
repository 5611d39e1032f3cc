"""Starting the three processes as real commands, for benchmarks and tests (both may compose them)."""

from __future__ import annotations

import os
import platform
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import can
import zenoh

from monitor.operator import CommandResult
from protocol import can_frames as cf
from protocol import codec, keys, transport
from protocol.cia402 import Controlword
from protocol.messages import DeviceState, DeviceStatus, SimFault
from protocol.stats import percentile  # noqa: F401 (the benches' one definition, re-exported)
from sim.demo import DEVICE_MISSED_CYCLES


def cpu_model() -> str:
    """The CPU that gives a timing figure, as a bench prints it beside the figure.

    The model name alone does not say it on these VMs: every AMD host reads "AMD EPYC", whatever its
    generation (the last VMs had L2 512 KiB and L3 16 MiB, another 1 MiB and 32 MiB). So the name comes
    with the CPU's family, model and stepping and its cache sizes (from ``/proc/cpuinfo`` and ``/sys``),
    e.g. "AMD EPYC (family 26 model 2 stepping 1; L2 1 MiB, L3 32 MiB)". The hour matters too (the
    same VM ran the MPC's compiled call in 0.12 ms at one hour and 0.23 ms later), which the benches
    print beside it as the host's speed and steal.
    """
    try:
        cpuinfo = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor() or "unknown CPU"
    return describe_cpu(cpuinfo, cache_sizes(Path("/sys/devices/system/cpu/cpu0/cache")))


def describe_cpu(cpuinfo: str, caches: dict[str, str]) -> str:
    """:func:`cpu_model`'s text from the first processor's block of ``/proc/cpuinfo`` and the cache sizes
    by level ("L2": "1 MiB"); fields that are missing are left out."""
    fields: dict[str, str] = {}
    for line in cpuinfo.splitlines():
        if not line.strip():
            if fields:
                break  # the first processor's block is enough: the others are the same CPU
            continue
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    name = fields.get("model name") or "unknown CPU"
    ident = " ".join(f"{label} {fields[key]}" for key, label in (("cpu family", "family"), ("model", "model"),
                                                                   ("stepping", "stepping")) if fields.get(key))
    cache = ", ".join(f"{level} {size}" for level, size in sorted(caches.items()) if level in ("L2", "L3"))
    details = "; ".join(part for part in (ident, cache) if part)
    return f"{name} ({details})" if details else name


def cache_sizes(folder: Path) -> dict[str, str]:
    """The unified and data caches' sizes by level ("L2": "1 MiB"), from ``/sys``'s cache folders."""
    sizes: dict[str, str] = {}
    for index in sorted(folder.glob("index*")):
        try:
            level = (index / "level").read_text().strip()
            kind = (index / "type").read_text().strip()
            size = (index / "size").read_text().strip()
        except OSError:
            continue
        if kind == "Instruction":
            continue
        if size.endswith("K") and size[:-1].isdigit():
            kib = int(size[:-1])
            size = f"{kib // 1024} MiB" if kib >= 1024 and kib % 1024 == 0 else f"{kib} KiB"
        sizes[f"L{level}"] = size
    return sizes


def host_speed_ms() -> float:
    """How fast this host runs Python now: the median of three runs of a fixed loop (a million
    additions), in ms. These VMs' speed drifts by half within an hour without any steal time being
    reported, so a bench prints this beside figures that depend on it (lower is faster)."""
    runs = []
    for _ in range(3):
        t0 = time.perf_counter()
        total = 0
        for i in range(1_000_000):
            total += i
        runs.append((time.perf_counter() - t0) * 1e3)
    return sorted(runs)[1]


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
    return transport.build_config(zenoh.Config, transport.ZenohArgs(mode=mode, listen=listen, connect=connect))


def wait_for(predicate: Callable[[], bool], timeout_s: float, what: str, interval_s: float = 0.02) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(interval_s)


def liveliness_present(session: zenoh.Session, selector: str) -> bool:
    return any(r.ok is not None for r in session.liveliness().get(selector, timeout=0.5))


def process_tree(pid: int) -> list[int]:
    """``pid`` and its live descendants (the station's view runs in a child process), from /proc."""
    pids = [pid]
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:  # the process just ended
        return pids
    for task in tasks:
        try:
            with open(f"/proc/{pid}/task/{task}/children") as f:
                kids = [int(c) for c in f.read().split()]
        except OSError:
            continue
        for kid in kids:
            pids += process_tree(kid)
    return pids


def cpu_seconds(pid: int, *, children: bool = False) -> float:
    """A process's user + system CPU time so far (from /proc), in seconds; with ``children``, its live
    child processes' too."""
    total = 0.0
    for p in process_tree(pid) if children else [pid]:
        try:
            with open(f"/proc/{p}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:  # a child that just ended (the process itself is read below, and must exist)
            if p == pid:
                raise
            continue
        total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return total


def resident_mb(pid: int, *, children: bool = False) -> float:
    """A process's resident memory (VmRSS) in MB; with ``children``, its live child processes' too;
    0 for a process that has ended."""
    total = 0.0
    for p in process_tree(pid) if children else [pid]:
        try:
            with open(f"/proc/{p}/status") as f:
                total += next((int(line.split()[1]) for line in f if line.startswith("VmRSS:")), 0) / 1024.0
        except OSError:
            continue
    return total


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

    def ready(self, name: str, predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
        """:func:`wait_for` ``predicate``, failing at once, with the end of its log, if process ``name``
        exits first (a command that cannot start says why, instead of timing out on what it never did)."""
        proc = self.procs[name]

        def done() -> bool:
            if proc.poll() is not None:
                raise RuntimeError(f"{name} exited with {proc.returncode} before {what}: {self.log(name)[-1500:]}")
            return predicate()

        wait_for(done, timeout_s, what)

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
        """Stop every process, the last started first: a station before the routers it records through
        (else it records each robot LOST at the end), a device before the emulated drives it steers."""
        for name in reversed(list(self.procs)):
            self.stop(name)


#: The period of the real-time simulated stack in tests and benches: 100 Hz. This project's machines
#: are VMs whose host takes a vCPU away now and then (``python -m bench.host_latency``: a SCHED_FIFO 90
#: thread on an idle machine woken up to 12 ms late; the hub's longest pass seen 15 ms). The emulated
#: drives then answer a SYNC that late, and the device's CAN watchdog (3 periods, about 2.6 periods of
#: silence) trips: at 500 Hz (5.2 ms) 1 of 5 demos passed; at 250 Hz (10.4 ms) 8 of 10, and CI failed
#: twice in three clean runs. The robot runs at 500 Hz (device/configs/robot.toml, the device's default)
#: and so does the lockstep study.
SIM_STACK_PERIOD_MS = 10.0
#: How long a bench's arm or insert is sent again while the device's start interlock refuses it
#: (``Operator.send_ready``), as a station does with ``pin-monitor command --wait-ready-s``.
READY_WAIT_S = 5.0


class CommandRefused(RuntimeError):
    """The device did not accept a bench's command (its answer, or no answer, in the message)."""


def started(result: CommandResult) -> CommandResult:
    """``result`` if the device accepted the command (a bench's arm or insert); otherwise
    :class:`CommandRefused` with the device's answer, rather than a wait for a state that will not come."""
    if not result.ok:
        raise CommandRefused(result.describe())
    return result


#: The CAN watchdog of the simulated stack, in periods: the demo's (``sim.demo`` says why it is not the
#: robot's 3).
SIM_STACK_MISSED_CYCLES = DEVICE_MISSED_CYCLES
#: The station id of the stack's recorder: the device follows the station that armed it by that
#: station's liveliness token, so whoever commands the stack's robot uses this id.
STATION_ID = "ci-station"


def sim_device_args(period_ms: float = SIM_STACK_PERIOD_MS, missed_cycles: int = SIM_STACK_MISSED_CYCLES) -> list[str]:
    """``pin-device``'s timing flags against the emulated drives: the period and the CAN watchdog."""
    return ["--period-ms", f"{period_ms:g}", "--max-missed-cycles", str(missed_cycles)]


def start_stack(procs: Procs, session: zenoh.Session, endpoint: str, out: Path, *, robot: str = "r1",
                period_ms: float = SIM_STACK_PERIOD_MS, monitor: bool = True, scenario: str | None = None,
                sim_args: tuple[str, ...] = (), device_args: tuple[str, ...] = (), monitor_args: tuple[str, ...] = (),
                connect_as: Callable[[str], list[str]] | None = None, tag: str = "",
                missed_cycles: int = SIM_STACK_MISSED_CYCLES) -> int:
    """Monitor (optional), sim hardware and device on ``endpoint``; returns the CAN hub port.

    ``connect_as(identity)``: the Zenoh flags of each process by its identity (``station.<id>``,
    ``imager.<robot>``, ``device.<robot>``), e.g. its ``--zenoh-config`` from a PKI; default
    ``--connect endpoint``, and the station id ``STATION_ID``. ``tag``: appended to the processes'
    names in ``procs`` (``sim-r2``), so that several stacks share one ``Procs``. ``missed_cycles``: the
    device's CAN watchdog in periods (``SIM_STACK_MISSED_CYCLES``; 3 measures the robot's).
    """
    def plain(identity: str) -> list[str]:
        return ["--connect", endpoint, *(["--station", STATION_ID] if identity.startswith("station.") else [])]

    flags = connect_as or plain
    can_port = free_port()
    if monitor:
        procs.start(f"monitor{tag}", [*command("pin-monitor"), "record", "--robot", robot, "--out", str(out),
                                *monitor_args, *flags(f"station.{STATION_ID}")])
        procs.ready(f"monitor{tag}", lambda: liveliness_present(session, "pin/*/alive/monitor/*"), 30, "the monitor")
    scenario_args = ["--scenario", scenario] if scenario else []
    procs.start(f"sim{tag}", [*command("pin-sim"), "hardware", "--robot-id", robot, "--can-port", str(can_port),
                        "--sync-period-ms", f"{period_ms:g}", *scenario_args, *sim_args, *flags(f"imager.{robot}")])
    procs.ready(f"sim{tag}", lambda: port_open(can_port), 30, "the sim's CAN hub")
    procs.start(f"device{tag}", [*command("pin-device"), "--robot-id", robot, "--can-port", str(can_port),
                           *sim_device_args(period_ms, missed_cycles), *device_args, *flags(f"device.{robot}")])
    procs.ready(f"device{tag}", lambda: liveliness_present(session, f"pin/{robot}/alive/device"), 30, "the device")
    return can_port


class CanAnalyser:
    """A bus analyser on the sim's hub: SYNC frames and the drives' RPDO1 with times."""

    def __init__(self, port: int) -> None:
        self.bus = can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="pin0", tcp_tune=True)
        self.frames: list[tuple[float, int, bytes]] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            m = self.bus.recv(0.05)
            if m is not None and (m.arbitration_id == cf.SYNC_ID or m.arbitration_id in (0x201, 0x202)):
                # the hub's time of the frame (time.time() as it relayed it), as a bus analyser stamps
                # frames at its interface: this thread may read them late, behind the GIL
                self.frames.append((m.timestamp, m.arbitration_id, bytes(m.data)))

    def syncs_until_quick_stop(self, after: float) -> int | None:
        """SYNC frames the hub relayed after ``after`` (``time.time()``) up to the first quick-stop RPDO,
        or None if none came."""
        syncs = 0
        for t, can_id, data in list(self.frames):
            if t < after:
                continue
            if can_id == cf.SYNC_ID:
                syncs += 1
            elif cf.unpack_drive_rpdo1(data).controlword == Controlword.QUICK_STOP:
                return syncs
        return None

    def close(self) -> None:
        self._stop.set()
        self._t.join()
        self.bus.shutdown()


class States:
    def __init__(self, session: zenoh.Session, robot: str = "r1") -> None:
        self.samples: list[tuple[float, DeviceStatus]] = []
        self._sub = session.declare_subscriber(keys.topic_key(robot, keys.Topic.STATE), lambda s: self.samples.append(
            (time.monotonic(), codec.decode(DeviceStatus, s.payload.to_bytes()))))

    @property
    def last(self) -> DeviceStatus:
        return self.samples[-1][1]

    def first(self, state: DeviceState, after: float) -> tuple[float, DeviceStatus] | None:
        return next(((t, m) for t, m in list(self.samples) if t >= after and m.state is state), None)

    def close(self) -> None:
        self._sub.undeclare()


class TokensGone:
    """When liveliness tokens matching ``selector`` were seen to go (``time.time_ns()``, the host's
    CLOCK_REALTIME, as the device stamps its telemetry): a killed process's end as the router knows it."""

    def __init__(self, session: zenoh.Session, selector: str) -> None:
        self.t_ns: list[int] = []
        self._sub = session.liveliness().declare_subscriber(selector, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            self.t_ns.append(time.time_ns())

    def close(self) -> None:
        self._sub.undeclare()


#: The supervisor's log line of a safe state: "state INSERTING -> FAULT [OVERRUN_STREAK] (why)".
SAFE_STATE_LINE = re.compile(r"-> (FAULT|ABORTED|HOLD|RETRACTING) \[([A-Z_]+)\] \(([^\n]*)\)$", re.M)


class SafeState(NamedTuple):
    """A safe state as the device's log names it."""

    state: str
    code: str
    reason: str


def first_safe_state(device_log: str) -> SafeState | None:
    """The first safe state a device's log names, or None."""
    m = SAFE_STATE_LINE.search(device_log)
    return SafeState(m.group(1), m.group(2), m.group(3)) if m else None


def first_safe_state_in(device_log_path: Path) -> SafeState | None:
    """:func:`first_safe_state` of a device's log file; None if there is no such file (it never started)."""
    return first_safe_state(device_log_path.read_text(errors="replace")) if device_log_path.exists() else None


def is_deadline_fault(code: str, reason: str) -> bool:
    """A fault of the kind a host that stops the VM causes: a deadline the device's watchdogs saw
    missed (its periods, the drives' PDOs, the F/T sensor's counter, the MPC's solve), as opposed to a
    fault of what the device computed or was told."""
    return code in ("OVERRUN_STREAK", "CAN_TIMEOUT", "FT_FROZEN") or (
        code == "CONTROLLER_FAILED" and "after it was due" in reason)


def deadline_fault_in(device_log_path: Path) -> SafeState | None:
    """The first safe state in a device's log file if it is a FAULT on a missed deadline, else None."""
    safe = first_safe_state_in(device_log_path)
    return safe if safe is not None and safe.state == "FAULT" and is_deadline_fault(safe.code, safe.reason) else None


def faulted_on_a_deadline(device_log_path: Path) -> bool:
    """Whether the first safe state in a device's log file is a FAULT on a missed deadline."""
    return deadline_fault_in(device_log_path) is not None


@dataclass(frozen=True)
class Injected:
    """When a fault injection was taken: ``replied`` this process's monotonic time at the sim's
    answer (what telemetry received here is timed by), ``taken_s`` the sim's ``time.time()`` when it
    set the fault (what the hub stamps CAN frames by: the fault shows from the next SYNC after it)."""

    replied: float
    taken_s: float


def inject(session: zenoh.Session, node: int, fault: str, robot: str = "r1") -> Injected:
    """Ask the emulated hardware to misbehave; returns when it took the injection."""
    payload = codec.encode(SimFault(robot_id=robot, t_ns=time.time_ns(), node=node, fault=fault))
    replies = list(session.get(keys.sim_inject_key(robot), timeout=2.0, payload=payload))
    if not replies or replies[0].ok is None:
        raise RuntimeError("the sim did not take the injection")
    taken = codec.decode(SimFault, replies[0].ok.payload.to_bytes())
    return Injected(time.monotonic(), taken.t_ns / 1e9)
