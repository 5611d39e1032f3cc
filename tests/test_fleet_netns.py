"""A fleet across hosts: two robot hosts and a station host as network namespaces, each robot behind a
Zenoh router on its own host, the robot routers joined to the station's router (issue 15's topology).
Real sim and device processes on each robot host, the station recording both; the test itself joins
the station's router over a cable of its own, as a console would.

The same topology runs twice: in plain TCP, and with the site's PKI (``pin-monitor pki init --edge``):
mutual TLS on every link, each robot host's edge router holding its local processes and the site
router to its access control, the site router holding each edge router to its robots' rules."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader

from bench.stack import SIM_STACK_PERIOD_MS, sim_device_args
from monitor.operator import Operator
from protocol import codec, transport
from protocol.messages import CommandKind, DeviceState, DeviceStatus, Pose, Time, TipPose
from tests.conftest import (
    FLEET_DEVICE_ARGS,
    READY_WAIT_S,
    STATION_ID,
    Procs,
    accepted,
    command,
    liveliness_present,
    wait_for,
    zenoh_config,
)
from tests.netns import Hosts

ROBOTS = {"r1": "h1", "r2": "h2"}
PORT = 7447
CAN_PORT = 29536
DEPTH_M = 0.08
FORGED_SEQ = 999_999


#: a device's FAULT on a missed deadline while the host stole from a test is no verdict (tests/conftest.py, no_verdict)
pytestmark = pytest.mark.host_deadlines


def client_config(pki_dir: Path, identity: str, endpoint: str) -> zenoh.Config:
    return transport.build_config(zenoh.Config, transport.ZenohArgs(config_file=str(pki_dir / f"{identity}.json5"),
                                                                     connect=(endpoint,)))


class Site:
    """How each process joins: plain TCP, or the PKI's identity and mutual TLS."""

    def __init__(self, pki_dir: Path | None) -> None:
        self.pki = pki_dir
        self.scheme = "tls" if pki_dir else "tcp"

    def args(self, identity: str, *endpoint: str, flag: str = "--connect") -> list[str]:
        conf = ["--zenoh-config", str(self.pki / f"{identity}.json5")] if self.pki else []
        return [*conf, *(a for e in endpoint for a in (flag, e))]

    def local(self) -> str:
        return f"{self.scheme}/127.0.0.1:{PORT}"


def _start_robot(procs: Procs, net: Hosts, site: Site, robot: str, host: str) -> None:
    procs.start(f"sim-{robot}", [*net.run(host), *command("pin-sim"), "hardware", "--robot-id", robot, "--can-port",
                                 str(CAN_PORT), "--sync-period-ms", f"{SIM_STACK_PERIOD_MS:g}",
                                 *site.args(f"imager.{robot}", site.local())])
    procs.ready(f"sim-{robot}", lambda: "hardware ready" in procs.log(f"sim-{robot}"), 60, f"{robot}'s sim")
    secure = ["--require-tls"] if site.pki else []
    procs.start(f"device-{robot}", [*net.run(host), *command("pin-device"), "--robot-id", robot, "--can-port",
                                    str(CAN_PORT), *sim_device_args(), *FLEET_DEVICE_ARGS, *secure,
                                    *site.args(f"device.{robot}", site.local())])


def _forge_r2_from_h1(net: Hosts, site: Site) -> None:
    """(secure only) As r1's device, on r1's host: tip poses for r2, which no router may let through."""
    if site.pki is None:
        return
    forged = codec.encode(TipPose(robot_id="r2", seq=FORGED_SEQ, t_ns=time.time_ns(), timestamp=Time.from_ns(0),
                                  pose=Pose(), depth_m=0.0, lateral_error_m=0.0, source="imaging"))
    script = ("import sys, time, zenoh\n"
              "with zenoh.open(zenoh.Config.from_file(sys.argv[1])) as s:\n"
              "    time.sleep(1.0)\n"
              "    for _ in range(20):\n"
              "        s.put('pin/r2/tip_pose', sys.argv[2].encode())\n"
              "        time.sleep(0.05)\n")
    done = subprocess.run([*net.run("h1"), sys.executable, "-c", script, str(site.pki / "device.r1.json5"),
                           forged.decode()], capture_output=True, text=True, timeout=60, check=False)
    assert done.returncode == 0, done.stderr


@pytest.mark.parametrize("secure", [False, True], ids=["tcp", "pki-mtls-acl"])
def test_two_robot_hosts_one_station_host_abort_one_and_cut_one(procs: Procs, tmp_path: Path, secure: bool) -> None:
    out = tmp_path / "station"
    with Hosts(("st", "h1", "h2")) as net:
        to_station = {host: net.link("st", host)[0] for host in ROBOTS.values()}
        _, console_st = net.link("root", "st")  # the test is the console, on its own cable to the station
        site = Site(tmp_path / "pki" if secure else None)
        if site.pki is not None:  # the site router is reached by every address the station host has
            edges = [a for robot, host in ROBOTS.items() for a in ("--edge", f"{host}={robot}")]
            hosts = [a for addr in (*to_station.values(), console_st) for a in ("--router-host", addr)]
            made = subprocess.run([*command("pin-monitor"), "pki", "init", str(site.pki), "--station", STATION_ID,
                                   *(a for r in ROBOTS for a in ("--imager", r)), *edges, *hosts],
                                  capture_output=True, text=True, timeout=60, check=False)
            assert made.returncode == 0, made.stderr
        try:
            procs.start("router-st", [*net.run("st"), *command("pin-monitor"), "router", "--mode", "router",
                                      *site.args("router", f"{site.scheme}/0.0.0.0:{PORT}", flag="--listen")])
            for host, station_addr in to_station.items():
                edge = ["--listen", site.local()] if site.pki is None else []  # the edge's config listens
                procs.start(f"router-{host}", [*net.run(host), *command("pin-monitor"), "router", "--mode", "router",
                                               *edge, *site.args(f"router.{host}",
                                                                 f"{site.scheme}/{station_addr}:{PORT}")])
            procs.start("monitor", [*net.run("st"), *command("pin-monitor"), "record", "--robot", "*", "--out",
                                    str(out), "--no-rrd", "--station", STATION_ID,
                                    *site.args(f"station.{STATION_ID}", site.local())])
            console = (client_config(site.pki, f"station.{STATION_ID}", f"tls/{console_st}:{PORT}") if site.pki
                       else zenoh_config(mode="client", connect=(f"tcp/{console_st}:{PORT}",)))
            with zenoh.open(console) as session:
                procs.ready("monitor", lambda: liveliness_present(session, "pin/*/alive/monitor/*"), 60, "the station")
                for robot, host in ROBOTS.items():
                    _start_robot(procs, net, site, robot, host)
                for robot in ROBOTS:
                    procs.ready(f"device-{robot}", lambda robot=robot: liveliness_present(
                        session, f"pin/{robot}/alive/device"), 60, f"{robot}'s device, through two routers")
                states: dict[str, list[DeviceStatus]] = {r: [] for r in ROBOTS}
                subs = [session.declare_subscriber(f"pin/{r}/state", lambda s, r=r: states[r].append(
                    codec.decode(DeviceStatus, s.payload.to_bytes()))) for r in ROBOTS]
                op = Operator(session, issuer=STATION_ID)
                try:
                    for robot in ROBOTS:
                        assert accepted(op.send_ready(robot, CommandKind.ARM, wait_ready_s=READY_WAIT_S))
                    wait_for(lambda: all(s and s[-1].state is DeviceState.ARMED for s in states.values()), 15,
                             "both ARMED")
                    for robot in ROBOTS:
                        assert accepted(op.send_ready(robot, CommandKind.INSERT, target_depth_m=DEPTH_M,
                                                      wait_ready_s=READY_WAIT_S))
                    wait_for(lambda: all(s[-1].depth_m > 0.008 for s in states.values()), 30, "both inserting")
                    _forge_r2_from_h1(net, site)  # (secure) r1's host cannot speak for r2

                    # aborting one robot leaves the other inserting
                    assert op.send("r1", CommandKind.ABORT).ok
                    wait_for(lambda: states["r1"][-1].state is DeviceState.ABORTED, 5, "r1 ABORTED")
                    depth_r2 = states["r2"][-1].depth_m
                    time.sleep(0.5)
                    assert states["r2"][-1].state is DeviceState.INSERTING
                    assert states["r2"][-1].depth_m > depth_r2 + 5e-4

                    # cutting robot host h1's cable raises r1's alarm, and r1's alone
                    net.cut("st", "h1")
                    wait_for(lambda: "device r1 LOST" in procs.log("monitor"), 15, "the station's alarm for r1")
                    wait_for(lambda: states["r2"][-1].state is DeviceState.TARGET_REACHED, 60, "r2 at its target")
                finally:
                    for sub in subs:
                        sub.undeclare()
                    op.close()
            procs.stop("monitor")
        finally:
            procs.stop_all()
    log = procs.log("monitor")
    alarms = [line for line in log.splitlines() if "ALARM" in line]
    assert alarms and all("r1" in line and "r2" not in line for line in alarms), alarms
    with open(out / "session.mcap", "rb") as f:
        reader = make_reader(f)
        seqs: dict[str, list[int]] = {}
        events: list[dict] = []
        r1_states: set[str] = set()
        for _s, channel, message in reader.iter_messages(log_time_order=False):
            if channel.topic.startswith(("pin/r1/", "pin/r2/")):
                seqs.setdefault(channel.topic, []).append(message.sequence)
            if channel.topic == "pin/r1/state":
                r1_states.add(json.loads(message.data)["state"])
            if channel.topic == "monitor/events":
                events.append(json.loads(message.data))
    assert FORGED_SEQ not in seqs["pin/r2/tip_pose"]
    for topic in ("pin/r2/tip_pose", "pin/r2/state", "pin/r2/wrench"):
        s = sorted(seqs[topic])
        assert s == list(range(s[0], s[0] + len(s))), f"a gap on {topic} while r1's host was cut off"
    for topic in ("pin/r1/tip_pose", "pin/r1/state"):  # r1's recording ends at the cut, with no gap before it
        s = sorted(seqs[topic])
        assert s == list(range(s[0], s[0] + len(s))), f"a gap on {topic}"
    assert {"INSERTING", "ABORTED"} <= r1_states  # it holds the insertion and the abort
    assert any(e["kind"] == "alarm" and "r1" in e["detail"] for e in events)
    assert not any(e["kind"] == "alarm" and "r2" in e["detail"] for e in events)
