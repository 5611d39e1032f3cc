"""Secure deployment across hosts (issue 11): mutual TLS, roles and the router's access control.

Three hosts as network namespaces joined by veth pairs:

- ``robot`` runs the site router (`pin-monitor router`, ACL on), the device (`--require-tls`) and the sim
  (as the robot's imager);
- ``station`` runs the station (`pin-monitor record` and `command`, identity ``station.s1``);
- the test's own namespace is the third host: the observer, the intruders and a forged imager.

Real processes, real TLS, and the certificates and configs `pin-monitor pki init` writes.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import os
import signal
import subprocess
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader

from bench.stack import TokensGone, is_deadline_fault, sim_device_args
from monitor import pki
from protocol import codec, keys, transport
from protocol.messages import Command, CommandKind, DeviceState, DeviceStatus, ImagingTip, TipPose, Vector3
from tests.conftest import (
    HOLD_AFTER_STATION_GONE_MS,
    HUNG_STATION_DROPPED_S,
    READY_WAIT_S,
    Attempt,
    Procs,
    command,
    liveliness_present,
    unless_stolen,
    wait_for,
)

pytestmark = pytest.mark.skipif(os.geteuid() != 0, reason="network namespaces need root (CI has it)")

PERIOD_MS = 10.0
DEPTH_MM = 40.0
#: an arm or insert waits out the start interlock as a station would (conftest.READY_WAIT_S)
READY = ("--wait-ready-s", f"{READY_WAIT_S:g}")
ROBOT_STATION = ("10.213.1.1", "10.213.1.2")  # robot <-> station link
ROBOT_THIRD = ("10.213.2.1", "10.213.2.2")  # robot <-> this (third) host


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=10)


@dataclass
class Hosts:
    robot: str
    station: str
    links: list[str] = field(default_factory=list)

    def up(self) -> None:
        for ns in (self.robot, self.station):
            _ip("netns", "add", ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        tag = self.robot[-5:]
        a, b = f"rs{tag}", f"sr{tag}"
        _ip("link", "add", a, "type", "veth", "peer", "name", b)
        _ip("link", "set", a, "netns", self.robot)
        _ip("link", "set", b, "netns", self.station)
        _ip("-n", self.robot, "addr", "add", f"{ROBOT_STATION[0]}/24", "dev", a)
        _ip("-n", self.station, "addr", "add", f"{ROBOT_STATION[1]}/24", "dev", b)
        _ip("-n", self.robot, "link", "set", a, "up")
        _ip("-n", self.station, "link", "set", b, "up")
        c, d = f"rt{tag}", f"tr{tag}"
        _ip("link", "add", c, "type", "veth", "peer", "name", d)
        self.links.append(d)
        _ip("link", "set", c, "netns", self.robot)
        _ip("-n", self.robot, "addr", "add", f"{ROBOT_THIRD[0]}/24", "dev", c)
        _ip("addr", "add", f"{ROBOT_THIRD[1]}/24", "dev", d)
        _ip("-n", self.robot, "link", "set", c, "up")
        _ip("link", "set", d, "up")

    def down(self) -> None:
        for link in self.links:
            subprocess.run(["ip", "link", "del", link], capture_output=True, check=False)
        for ns in (self.robot, self.station):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, check=False)


def in_ns(ns: str, argv: list[str]) -> list[str]:
    return ["ip", "netns", "exec", ns, *argv]


@dataclass
class Site:
    hosts: Hosts
    pki_dir: Path
    out: Path
    procs: Procs
    can_port: int
    observer: zenoh.Session
    states: list[DeviceStatus]
    tips: list[TipPose]

    def station_cmd(self, *args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
        argv = in_ns(self.hosts.station, [*command("pin-monitor"), *args, "--zenoh-config",
                                          str(self.pki_dir / "station.s1.json5"),
                                          "--connect", f"tls/{ROBOT_STATION[0]}:7447"])
        return subprocess.run(argv, capture_output=True, text=True, timeout=timeout, check=False)

    def start_station(self, folder: str) -> None:
        self.procs.start("station", in_ns(self.hosts.station, [
            *command("pin-monitor"), "record", "--robot", "r1", "--out", str(self.out / folder), "--no-rrd",
            "--zenoh-config", str(self.pki_dir / "station.s1.json5"), "--connect", f"tls/{ROBOT_STATION[0]}:7447"]))
        wait_for(lambda: liveliness_present(self.observer, "pin/r1/alive/monitor/s1"), 30, "the station's token")

    @property
    def last(self) -> DeviceStatus:
        return self.states[-1]

    def arm(self) -> subprocess.CompletedProcess[str]:
        return self.station_cmd("command", "arm", "--robot", "r1", *READY, "--wait-state", "ARMED",
                                "--wait-timeout-s", "10")

    def reset(self) -> subprocess.CompletedProcess[str]:
        return self.station_cmd("command", "reset", "--robot", "r1", "--wait-state", "IDLE")

    def on_time(self, motion: Callable[[], Steps]) -> tuple[Attempted, list[Attempt[Attempted]]]:
        """``motion()`` (the station's commands that move r1) run again while it fell short on a deadline
        the host made the device miss (conftest.unless_stolen, as the loopback stacks are): the attempt
        that passed or failed otherwise, and every attempt. CI once saw the imager's test's arm refused
        for its whole 10 s, 9-36 of each 100 periods late with r1 at rest, and a FAULT on late periods
        mid-insertion: the watchdogs doing their work on a host that stopped the VM. Each attempt after
        the first starts from IDLE."""
        def once(k: int) -> Attempted:
            if k and self.last.state is not DeviceState.IDLE:
                self.reset()
            since = len(self.states)
            steps = motion()
            return Attempted(steps, self.states[since:])

        return unless_stolen(once, Attempted.passed, Attempted.missed_a_deadline)


#: The station's commands of one attempt, by name, in the order sent
Steps = dict[str, subprocess.CompletedProcess[str]]


def _outcome(r: subprocess.CompletedProcess[str]) -> str:
    """A command's outcome in a line: ok, or its last answer (or exit code) when it failed."""
    if r.returncode == 0:
        return "ok"
    lines = r.stdout.strip().splitlines()
    return f"failed: {lines[-1]}" if lines else f"failed: exit {r.returncode}"


def _refused_on_timing(r: subprocess.CompletedProcess[str]) -> bool:
    """Whether the device's start interlock refused an arm or insert on its loop's timing for all the
    station's wait (``ControlLoop.timing_readiness``: periods ended late, or CAN cycles were incomplete)."""
    return r.returncode != 0 and ("control periods ended late" in r.stdout or "CAN cycle" in r.stdout)


@dataclass(frozen=True)
class Attempted:
    """One attempt at moving r1 from the station: its commands' answers, and r1's states meanwhile."""

    steps: Steps
    states: list[DeviceStatus]

    def passed(self) -> bool:
        return all(r.returncode == 0 for r in self.steps.values())

    def missed_a_deadline(self) -> bool:
        """A start refused on the loop's timing, or a watchdog's FAULT on a missed deadline."""
        return any(_refused_on_timing(r) for r in self.steps.values()) or any(
            m.state is DeviceState.FAULT and is_deadline_fault(m.reason_code.value, m.reason) for m in self.states)

    def failures(self) -> list[tuple[str, str]]:
        return [(name, r.stdout + r.stderr) for name, r in self.steps.items() if r.returncode != 0]

    def __repr__(self) -> str:  # an attempt in a test's message: each step's outcome, the first FAULT
        said = ", ".join(f"{name} {_outcome(r)}" for name, r in self.steps.items())
        fault = next((m for m in self.states if m.state is DeviceState.FAULT), None)
        return said + (f"; FAULT [{fault.reason_code.value}] ({fault.reason})" if fault is not None else "")


def client(pki_dir: Path, name: str, *, connect: str = f"tls/{ROBOT_THIRD[0]}:7447",
           timeout_ms: int | None = None, config: Path | None = None) -> zenoh.Config:
    """A client config from the PKI's file for ``name``, connecting from this host."""
    conf = transport.build_config(zenoh.Config, transport.ZenohArgs(
        config_file=str(config or pki_dir / f"{name}.json5"), connect=(connect,)))
    if timeout_ms is not None:
        conf.insert_json5("connect/timeout_ms", str(timeout_ms))
    return conf


def _wait_port(ns: str, port: int, timeout_s: float) -> None:
    probe = f"import socket; socket.create_connection(('127.0.0.1', {port}), timeout=0.2).close()"
    wait_for(lambda: subprocess.run(in_ns(ns, ["python", "-c", probe]), capture_output=True,
                                    check=False).returncode == 0, timeout_s, "the sim's CAN hub", interval_s=0.2)


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Site]:
    tag = uuid.uuid4().hex[:5]
    hosts = Hosts(robot=f"pin-robot-{tag}", station=f"pin-station-{tag}")
    tmp = tmp_path_factory.mktemp("secure")
    pki_dir = tmp / "pki"
    r = subprocess.run([*command("pin-monitor"), "pki", "init", str(pki_dir), "--robot", "r1", "--robot", "r2",
                        "--station", "s1", "--station", "s2", "--observer", "o1", "--imager", "r1",
                        "--router-host", ROBOT_STATION[0], "--router-host", ROBOT_THIRD[0]],
                       capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 0, r.stderr
    procs = Procs(tmp)
    hosts.up()
    observer = None
    try:
        listen = [f"tls/{ip}:7447" for ip in ("127.0.0.1", ROBOT_STATION[0], ROBOT_THIRD[0])]
        procs.start("router", in_ns(hosts.robot, [*command("pin-monitor"), "router", "--zenoh-config",
                                                   str(pki_dir / "router.json5"),
                                                   *(a for e in listen for a in ("--listen", e))]))
        time.sleep(1.0)
        observer = zenoh.open(client(pki_dir, "observer.o1"))
        states: list[DeviceStatus] = []
        tips: list[TipPose] = []
        observer.declare_subscriber(keys.topic_key("r1", keys.Topic.STATE),
                                    lambda s: states.append(codec.decode(DeviceStatus, s.payload.to_bytes())))
        observer.declare_subscriber(keys.topic_key("r1", keys.Topic.TIP_POSE),
                                    lambda s: tips.append(codec.decode(TipPose, s.payload.to_bytes())))
        can_port = 29536
        procs.start("sim", in_ns(hosts.robot, [
            *command("pin-sim"), "hardware", "--robot-id", "r1", "--can-port", str(can_port), "--scenario",
            "realistic", "--seed", "3", "--sync-period-ms", f"{PERIOD_MS:g}", "--truth-out", str(tmp / "truth.json"),
            "--zenoh-config", str(pki_dir / "imager.r1.json5")]))
        _wait_port(hosts.robot, can_port, 60)
        procs.start("device", in_ns(hosts.robot, [
            *command("pin-device"), "--robot-id", "r1", "--can-port", str(can_port), *sim_device_args(PERIOD_MS),
            "--require-tls", "--zenoh-config", str(pki_dir / "device.r1.json5")]))
        procs.ready("device", lambda: liveliness_present(observer, "pin/r1/alive/device"), 60,
                    "the device, seen by the observer")
        wait_for(lambda: bool(states), 10, "telemetry at the observer")
        s = Site(hosts, pki_dir, tmp, procs, can_port, observer, states, tips)
        s.start_station("station")
        yield s
    finally:
        procs.stop_all()
        if observer is not None:
            observer.close()
        hosts.down()


def test_the_device_refuses_a_plain_transport_when_tls_is_required(tmp_path: Path) -> None:
    r = subprocess.run([*command("pin-device"), "--require-tls", "--connect", "tcp/127.0.0.1:7447"],
                       capture_output=True, text=True, timeout=120, check=False)
    assert r.returncode == 2
    assert "mutual TLS is required" in r.stderr and "tcp/127.0.0.1:7447" in r.stderr


@dataclass
class Insertion:
    """What one secure insertion left: the CLI's answers, the state it reached, its recording."""

    attempted: Attempted
    attempts: str
    reached: DeviceStatus | None
    station_exit: int | None
    recording: Path


@pytest.fixture(scope="module")
def insertion(site: Site) -> Insertion:
    """Arm, insert and reset r1 from station s1, recorded by the station in ``station/``, which then stops;
    a second recording station takes over (the device holds without one). Module-scoped: the tests
    that read the recording get it whichever runs first, or alone."""
    reached: list[DeviceStatus] = []

    def motion() -> Steps:
        steps = {"arm": site.arm()}
        if steps["arm"].returncode == 0:
            steps["insert"] = site.station_cmd("command", "insert", "--robot", "r1", "--depth-mm", f"{DEPTH_MM:g}",
                                               *READY, "--wait-state", "TARGET_REACHED", "--wait-timeout-s", "60",
                                               timeout=90)
            reached.append(site.last)
            time.sleep(0.3)
        steps["reset"] = site.reset()
        return steps

    attempted, attempts = site.on_time(motion)
    code = site.procs.stop("station")
    site.start_station("station-2")
    return Insertion(attempted, "; ".join(map(str, attempts)), reached[-1] if reached else None, code,
                     site.out / "station" / "session.mcap")


def test_a_secure_insertion_across_two_hosts_reaches_its_target_and_is_recorded_on_the_station(
        insertion: Insertion) -> None:
    assert insertion.attempted.passed(), (insertion.attempted.failures(), insertion.attempts)
    reached = insertion.reached
    assert reached is not None and reached.state is DeviceState.TARGET_REACHED
    assert abs(reached.depth_m - DEPTH_MM / 1e3) < 2e-4
    assert insertion.station_exit == 0
    with open(insertion.recording, "rb") as f:
        reader = make_reader(f)
        topics: dict[str, int] = {}
        events = []
        for _s, channel, message in reader.iter_messages():
            topics[channel.topic] = topics.get(channel.topic, 0) + 1
            if channel.topic == "pin/r1/events":
                events.append(json.loads(message.data)["detail"])
    assert topics["pin/r1/tip_pose"] > 100
    assert any("arm from s1 via query: accepted" in e for e in events)  # the issuer, from the key's ACL
    assert any("-> TARGET_REACHED" in e for e in events)


def _device_unchanged(site: Site, since: int, state: DeviceState) -> None:
    time.sleep(0.5)
    new = site.states[since:]
    assert new and all(m.state is state for m in new), {m.state for m in new}
    assert new[-1].rejected_messages == site.states[since - 1].rejected_messages  # nothing even reached it
    before = site.states[since - 1]
    assert new[-1].target_depth_m == before.target_depth_m
    # the real tracker's fixes pass the gate all but rarely (a few 4-sigma draws); 20 forged 4 mm fixes
    # that reached the filter would all be gated
    assert new[-1].imaging_gated - before.imaging_gated <= 3


@pytest.mark.parametrize("who", ["plain tcp", "another CA", "an expired certificate"])
def test_who_is_not_authenticated_cannot_connect_and_changes_nothing(site: Site, tmp_path: Path, who: str) -> None:
    since = len(site.states)
    if who == "plain tcp":
        conf = transport.build_config(zenoh.Config, transport.ZenohArgs(mode="client",
                                                                        connect=(f"tcp/{ROBOT_THIRD[0]}:7447",)))
        conf.insert_json5("connect/timeout_ms", "2000")
    elif who == "another CA":
        other = pki.init(tmp_path / "rogue", pki.identities_from(stations=["s1"]))
        conf = client(other.directory, "station.s1", timeout_ms=2000)
    else:
        cert = pki.issue(site.pki_dir, pki.Identity("station", "expired"),
                         not_before=dt.datetime.now(dt.UTC) - dt.timedelta(days=30),
                         not_after=dt.datetime.now(dt.UTC) - dt.timedelta(days=1))
        path = tmp_path / "expired.json5"
        path.write_text(json.dumps(pki.client_config(site.pki_dir, pki.Identity("station", "expired"),
                                                     [f"tls/{ROBOT_THIRD[0]}:7447"])))
        assert cert.exists()
        conf = client(site.pki_dir, "", config=path, timeout_ms=2000)
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf)
    _device_unchanged(site, since, DeviceState.IDLE)


def test_an_observer_receives_telemetry_but_every_input_it_sends_is_dropped(site: Site) -> None:
    with zenoh.open(client(site.pki_dir, "observer.o1")) as rogue:
        tips: list[bytes] = []
        sub = rogue.declare_subscriber(keys.topic_key("r1", keys.Topic.TIP_POSE), lambda s: tips.append(b""))
        wait_for(lambda: len(tips) > 10, 10, "telemetry at the observer")
        sub.undeclare()
        since = len(site.states)
        now = time.time_ns()
        for kind, depth in ((CommandKind.ARM, None), (CommandKind.INSERT, 0.05), (CommandKind.RESET, None),
                            (CommandKind.ABORT, None)):
            for station in ("o1", "s1"):  # its own key, and the station's (impersonation)
                cmd = Command(robot_id="r1", t_ns=now, command=kind, issuer=station, target_depth_m=depth)
                replies = list(rogue.get(keys.command_key("r1", station), payload=codec.encode(cmd), timeout=1.0))
                assert replies == []  # the query never reached the device's queryable
                rogue.put(keys.command_key("r1", station), codec.encode(cmd))
        for i in range(20):
            fix = ImagingTip(robot_id="r1", seq=i, t_ns=time.time_ns(), captured_t_ns=time.time_ns(),
                             position_m=Vector3(x=0.004))
            rogue.put(keys.topic_key("r1", keys.Topic.IMAGING), codec.encode(fix))
            time.sleep(0.01)
        tokens = [rogue.liveliness().declare_token(keys.monitor_alive_key("r1", s)) for s in ("o1", "s1")]
        time.sleep(0.5)
        _device_unchanged(site, since, DeviceState.IDLE)  # an abort would have latched ABORTED
        for t in tokens:
            t.undeclare()


def test_another_robots_device_can_neither_publish_nor_answer_for_r1(site: Site) -> None:
    forged_tips: list[TipPose] = []
    sub = site.observer.declare_subscriber(keys.topic_key("r1", keys.Topic.TIP_POSE), lambda s: forged_tips.append(
        m) if (m := codec.decode(TipPose, s.payload.to_bytes())).depth_m == 0.0777 else None)
    answered: list[str] = []
    with zenoh.open(client(site.pki_dir, "device.r2")) as r2:
        queryable = r2.declare_queryable(keys.command_selector("r1"), lambda q: answered.append(str(q.key_expr)))
        pub = r2.declare_publisher(keys.topic_key("r1", keys.Topic.TIP_POSE))
        time.sleep(0.5)
        real = site.tips[-1]
        for i in range(10):
            pub.put(codec.encode(real.model_copy(update={"seq": 10**9 + i, "depth_m": 0.0777})))
        r = site.station_cmd("command", "reset", "--robot", "r1")  # answered by r1's device, never by r2's
        time.sleep(0.5)
        queryable.undeclare()
    sub.undeclare()
    assert r.returncode == 0 and "accepted" in r.stdout, r.stdout + r.stderr
    assert forged_tips == [] and answered == []


def test_a_station_and_an_imager_reach_only_their_own_keys(site: Site) -> None:
    seen_tokens: list[str] = []
    watch = site.observer.liveliness().declare_subscriber("pin/*/alive/monitor/*", lambda s: seen_tokens.append(
        str(s.key_expr)))
    forged_tips: list[TipPose] = []
    sub = site.observer.declare_subscriber(keys.topic_key("r1", keys.Topic.TIP_POSE), lambda s: forged_tips.append(
        m) if (m := codec.decode(TipPose, s.payload.to_bytes())).depth_m == 0.0666 else None)
    since = len(site.states)
    with zenoh.open(client(site.pki_dir, "station.s2")) as s2, zenoh.open(client(site.pki_dir, "imager.r1")) as im:
        # another station's token (s1's would mask its loss; s9's is new, so an allowed one would show)
        tokens = [s2.liveliness().declare_token(keys.monitor_alive_key("r1", s)) for s in ("s1", "s9")]
        cmd = Command(robot_id="r1", t_ns=time.time_ns(), command=CommandKind.ARM, issuer="s1")
        assert list(s2.get(keys.command_key("r1", "s1"), payload=codec.encode(cmd), timeout=1.0)) == []  # s1's key
        real = site.tips[-1]
        im.put(keys.topic_key("r1", keys.Topic.TIP_POSE), codec.encode(real.model_copy(update={"depth_m": 0.0666})))
        time.sleep(0.5)
        for t in tokens:
            t.undeclare()
    watch.undeclare()
    sub.undeclare()
    assert forged_tips == [] and seen_tokens == []
    _device_unchanged(site, since, DeviceState.IDLE)


def test_a_recorded_session_replayed_on_the_live_network_moves_nothing(site: Site, insertion: Insertion) -> None:
    recording = insertion.recording
    since = len(site.states)
    base = [*command("pin-monitor"), "replay", str(recording), "--rate", "0", "--zenoh-config",
            str(site.pki_dir / "observer.o1.json5"), "--connect", f"tls/{ROBOT_THIRD[0]}:7447"]
    refused = subprocess.run(base, capture_output=True, text=True, timeout=60, check=False)
    assert refused.returncode == 3 and "is alive on this network" in refused.stderr
    remapped = subprocess.run([*base, "--robot", "replay-r1"], capture_output=True, text=True, timeout=120, check=False)
    assert remapped.returncode == 0, remapped.stderr
    assert "device inputs (commands, imaging) never sent" in remapped.stdout
    _device_unchanged(site, since, DeviceState.IDLE)


def test_the_station_that_armed_hung_by_sigstop_holds_the_device_on_pins_lease(site: Site) -> None:
    def motion() -> Steps:
        steps = {"arm": site.arm()}
        if steps["arm"].returncode == 0:
            try:
                _hang_the_station_that_armed(site)
            finally:  # the site is shared with the next tests: leave r1 IDLE even when an assertion failed
                wait_for(lambda: liveliness_present(site.observer, "pin/r1/alive/monitor/s1"), 10, "the station back")
                steps["reset"] = site.reset()
        return steps

    attempted, attempts = site.on_time(motion)
    assert attempted.passed(), (attempted.failures(), "; ".join(map(str, attempts)))


def _hang_the_station_that_armed(site: Site) -> None:
    """SIGSTOP the station that armed r1 while another station's token stays: r1 holds, on PIN's lease."""
    station = site.procs.procs["station"]
    gone = TokensGone(site.observer, "pin/r1/alive/monitor/s1")  # at the router: the observer is its client
    try:
        # a second station (this host) holds its token throughout: "some monitor is connected" stays true
        with zenoh.open(client(site.pki_dir, "station.s2")) as s2:
            token = s2.liveliness().declare_token(keys.monitor_alive_key("r1", "s2"))
            time.sleep(0.5)
            t_stop_ns = time.time_ns()
            os.kill(station.pid, signal.SIGSTOP)  # hung: its link stays open, only the lease (0.75 s) can tell
            try:
                wait_for(lambda: site.last.state is DeviceState.HOLD and bool(gone.t_ns), 12, "HOLD")
                held = next(m for m in site.states if m.state is DeviceState.HOLD and m.t_ns > t_stop_ns)
                assert held.reason_code.value == "MONITOR_LOST" and "station s1, which armed r1" in held.reason
                # Both parts on this host's CLOCK_REALTIME: the router drops the hung station on PIN's
                # lease, kept over the config file (Zenoh's default would take 10 s), then the device holds
                lease_s, device_ms = (gone.t_ns[0] - t_stop_ns) / 1e9, (held.t_ns - gone.t_ns[0]) * 1e-6
                assert lease_s < HUNG_STATION_DROPPED_S, f"the hung station dropped {lease_s:.2f} s after it stopped"
                assert device_ms < HOLD_AFTER_STATION_GONE_MS, f"HOLD {device_ms:.0f} ms after its token went"
                assert liveliness_present(site.observer, "pin/r1/alive/monitor/s2")  # the other station stayed
            finally:
                os.kill(station.pid, signal.SIGCONT)
            token.undeclare()
    finally:
        gone.close()


def test_an_authorised_imager_sending_4_mm_outliers_is_gated_and_the_target_is_still_reached(site: Site) -> None:
    stop = threading.Event()
    sent = [0]

    def forge(session: zenoh.Session) -> None:
        pub = session.declare_publisher(keys.topic_key("r1", keys.Topic.IMAGING))
        while not stop.wait(0.05):  # 20 Hz, 4 mm beside where the device itself says the tip is
            if site.tips and site.last.state is DeviceState.INSERTING:
                tip = site.tips[-1].pose.position
                now = time.time_ns()
                pub.put(codec.encode(ImagingTip(robot_id="r1", seq=sent[0], t_ns=now, captured_t_ns=now - 50_000_000,
                                                position_m=Vector3(x=tip.x + 0.004, y=tip.y, z=tip.z))))
                sent[0] += 1

    gated_before = [0]

    def motion() -> Steps:
        steps = {"arm": site.arm()}
        if steps["arm"].returncode != 0:
            return steps
        sent[0], gated_before[0] = 0, site.last.imaging_gated  # this attempt's (a FAULT's reset renews the filter)
        stop.clear()
        with zenoh.open(client(site.pki_dir, "imager.r1")) as imager:
            thread = threading.Thread(target=forge, args=(imager,), daemon=True)
            thread.start()
            try:
                # on from where the first insertion stopped (40 mm), or an attempt faulted, to 80 mm
                steps["insert"] = site.station_cmd("command", "insert", "--robot", "r1", "--depth-mm",
                                                   f"{2 * DEPTH_MM:g}", "--wait-state", "TARGET_REACHED",
                                                   "--wait-timeout-s", "60", timeout=90)
            finally:
                stop.set()
                thread.join()
        return steps

    attempted, attempts = site.on_time(motion)
    assert attempted.passed(), (attempted.failures(), "; ".join(map(str, attempts)))
    gated = site.last.imaging_gated - gated_before[0]
    assert sent[0] > 20 and gated >= 0.9 * sent[0], (sent[0], gated)
    time.sleep(0.5)  # at rest
    assert site.procs.stop("sim") == 0
    truth = json.loads((site.out / "truth.json").read_text())
    error_mm = math.hypot(truth["tip_x_m"] - truth["target_x_m"], truth["tip_y_m"] - truth["target_y_m"]) * 1e3
    assert error_mm <= 1.0, error_mm  # physics.md scenario B: max 1 mm


def test_edge_routers_in_the_pki_hold_their_robots_and_are_revocable(tmp_path: Path) -> None:
    d = tmp_path / "pki"

    def pki_cmd(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([*command("pin-monitor"), "pki", *args], capture_output=True, text=True, timeout=60,
                              check=False)

    assert pki_cmd("init", str(d), "--robot", "r3", "--station", "s1", "--imager", "r1", "--edge", "h1=r1",
                   "--endpoint", "tls/10.0.0.1:7447").returncode == 0

    def conf(name: str) -> zenoh.Config:
        return zenoh.Config.from_file(str(d / f"{name}.json5"))

    def subjects(name: str) -> list[str]:
        return [s["id"] for s in json.loads(conf(name).get_json("access_control"))["subjects"]]

    # r1's processes join their robot PC's edge router, which joins the site router as router.h1
    assert json.loads(conf("device.r1").get_json("connect/endpoints")) == [pki.EDGE_ENDPOINT]
    assert json.loads(conf("imager.r1").get_json("connect/endpoints")) == [pki.EDGE_ENDPOINT]
    assert json.loads(conf("device.r3").get_json("connect/endpoints")) == ["tls/10.0.0.1:7447"]
    edge = conf("router.h1")
    assert json.loads(edge.get_json("connect/endpoints")) == ["tls/10.0.0.1:7447"]
    assert json.loads(edge.get_json("listen/endpoints")) == [pki.EDGE_ENDPOINT]
    assert json.loads(edge.get_json("transport/link/tls/connect_certificate")).endswith("router.h1.pem")
    assert pki.identity_of_certificate(d / "router.h1.pem") == pki.Identity("router", "h1")
    assert sorted(subjects("router.h1")) == ["device.r1", "imager.r1", "router"]
    assert sorted(subjects("router")) == ["device.r3", "router.h1", "station.s1"]  # r1 only through h1
    rules = {r["id"]: r for r in json.loads(conf("router").get_json("access_control"))["rules"]}
    assert rules["router.h1-r1-publish"]["key_exprs"] == [f"pin/r1/{t}" for t in pki._DEVICE_TOPICS]
    # a robot is behind one edge; a malformed --edge is refused, naming itself
    again = pki_cmd("add", str(d), "--edge", "h2=r1")
    assert again.returncode == 2 and "r1 is behind edge router h1" in again.stderr
    bad = pki_cmd("add", str(d), "--edge", "h2")
    assert bad.returncode == 2 and "--edge 'h2'" in bad.stderr
    # revoking the edge: gone from the site's policy, and r1's device joins the site router again
    assert pki_cmd("revoke", str(d), "router.h1").returncode == 0
    assert not (d / "router.h1.json5").exists() and "router.h1" not in subjects("router")
    assert json.loads(conf("device.r1").get_json("connect/endpoints")) == ["tls/10.0.0.1:7447"]
    assert "device.r1" in subjects("router")
