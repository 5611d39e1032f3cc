"""A fleet into one station: N robots at 500 Hz through one Zenoh router and through a chain of two.

    python -m bench.fleet [--robots N] [--seconds 10] [--rate-hz 500] [--events-hz 2] [--hops 1,2]
        [--station-arg=ARG ...] [--bare-station]

Without ``--robots`` the whole series, N = 1, 2, 4, 8, 10, 16, each through one router and through two.

The robots are emulated devices (``EMULATOR`` below, at most four robots a process). Each publishes
what ``device.telemetry`` publishes: the five period keys (tip pose, wrench, heading, state,
controller) at ``--rate-hz``, and events as they happen, which is a handful per insertion (state
changes, commands, alarms); the emulator sends one every 1/``--events-hz`` s (default 2 Hz, above
any real insertion's). All go with the device's QoS, stamped with ``t_ns`` when published. Each
emulated robot holds the device's liveliness token and answers its ``info`` queryable (which the
station's clock probe uses). They are not the control loop: their CPU is theirs and is left out of
the station's figure, which counts the station's view process too. The routers are ``pin-monitor
router`` processes (a Python session in router mode: zenohd is not installable here); the emulators
connect to the first, the station (``pin-monitor record --robot '*'``, MCAP, .rrd and the Foxglove
channels, as by default) to the last. Everything shares the two cores.

For each N: loss (messages sent that the recording lacks, from each key's sequence numbers),
device-to-station latency p50/p99 (each recorded message's arrival minus its ``t_ns``: one host, one
clock; the station's own clock probe is printed beside it), the station's CPU per robot (the monitor
process, user + system, over the publishing window), and the recorder's largest backlog. Beside
them: the host's speed just before the run (a fixed Python loop, ``bench.stack.host_speed_ms``, in
ms: these VMs' speed drifts by half within an hour) and the steal time during it. Goals (issue 15):
8 robots with 0 lost and p99 < 5 ms; the point where it breaks named. The issue counted
8 robots as about 24k msg/s (six keys at 500 Hz); the device publishes five, so 8 robots are 20k msg/s
here and the series has 10 robots (25k msg/s) for the issue's rate. ``--bare-station`` puts a bare
subscriber (``BARE_STATION``) where the station was: the same figures for the network and the routers
alone, which is the floor under the station's.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from mcap.reader import make_reader

from bench.stack import Procs, command, cpu_model, cpu_seconds, free_port, host_speed_ms, port_open
from protocol.runtime import host_steal_s
from protocol.stats import percentile

KEYS = ("tip_pose", "wrench", "heading", "state", "controller", "events")
ROBOTS_PER_EMULATOR = 4

EMULATOR = r"""
import json, sys, time, zenoh
from protocol import codec, keys, transport
from protocol.messages import *
endpoint, robots, rate, seconds = sys.argv[1], sys.argv[2].split(","), float(sys.argv[3]), float(sys.argv[4])
events_every = max(1, round(rate / float(sys.argv[5])))  # periods between two events
namespace = sys.argv[6] if len(sys.argv) > 6 else ""  # Zenoh's namespace: every key prefixed on the wire
T = time.time_ns()
def examples(robot):
    base = dict(robot_id=robot, seq=0, t_ns=T)
    return [
        TipPose(**base, timestamp=Time.from_ns(T), pose=Pose(), depth_m=0.05, lateral_error_m=1e-4, source="imaging"),
        Wrench(**base, force_n=Vector3(z=-1.5), torque_nm=Vector3()),
        Heading(**base, heading_x_rad=0.01, heading_y_rad=0.0, deviation_rad=0.01, bevel_angle_rad=1.0),
        DeviceStatus(**base, state=DeviceState.INSERTING, reason="insert", abort_latched=False, depth_m=0.05,
                     overruns=0, missed_can_cycles=0),
        ControllerStatus(**base, controller="mpc", status="ok", compute_time_s=1e-4, period_s=1 / rate,
                         lateral_error_x_m=0.0, lateral_error_y_m=0.0, insertion_velocity_cmd_m_s=0.01,
                         rotation_velocity_cmd_rad_s=0.0),
        Event(**base, kind=EventKind.INFO, state=DeviceState.INSERTING, detail="fleet bench"),
    ]
conf = transport.build_config(zenoh.Config, transport.ZenohArgs(mode="client", connect=(endpoint,)))
if namespace:
    conf.insert_json5("namespace", json.dumps(namespace))
with zenoh.open(conf) as s:
    pubs, infos, tokens, queryables = {}, {}, [], []
    for r in robots:
        pubs[r] = [s.declare_publisher(f"pin/{r}/{t}", congestion_control=zenoh.CongestionControl.DROP,
                                       priority=zenoh.Priority.DATA_HIGH) for t in
                   ("tip_pose", "wrench", "heading", "state", "controller", "events")]
        infos[r] = DeviceInfo(robot_id=r, seq=0, t_ns=T, software_version="emulated", controller="mpc",
                              period_s=1 / rate, config_json="{}")
        def on_info(q, r=r):
            with q:
                q.reply(q.key_expr, codec.encode(infos[r].model_copy(update={"t_ns": time.time_ns()})))
        queryables.append(s.declare_queryable(keys.info_key(r), on_info))
        tokens.append(s.liveliness().declare_token(f"pin/{r}/alive/device"))
    # each message encoded once, its seq and t_ns then written into the bytes: the emulator's own CPU
    # stays small beside the station's, on the same two cores
    SEQ, T_NS = 987654321987, 123456789123456789
    def template(e):
        body = codec.encode(e.model_copy(update={"seq": SEQ, "t_ns": T_NS})).decode()
        if body.count(str(SEQ)) != 1 or body.count(str(T_NS)) != 1:
            raise SystemExit("an emulated message's template is ambiguous")
        return body
    def fill(body, seq, t_ns):
        return body.replace(str(SEQ), str(seq), 1).replace(str(T_NS), str(t_ns), 1).encode()
    ex = {r: [template(e) for e in examples(r)] for r in robots}
    time.sleep(1.5)  # the station sees the tokens and its subscriptions are in place
    n = int(rate * seconds)
    t0 = time.monotonic()
    for i in range(n):
        for r in robots:
            now = time.time_ns()
            for p, e in zip(pubs[r][:5], ex[r][:5]):
                p.put(fill(e, i, now))
            if i % events_every == 0:
                pubs[r][5].put(fill(ex[r][5], i // events_every, now))
        delay = t0 + (i + 1) / rate - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    took = time.monotonic() - t0
    sent = {k: n for k in ("tip_pose", "wrench", "heading", "state", "controller")}
    sent["events"] = len(range(0, n, events_every))
    print(json.dumps({"sent_per_key": sent, "robots": robots, "took_s": took}), flush=True)
    time.sleep(1.0)
"""

#: ``--bare-station``: the network's share of the latency. One subscriber on ``pin/**`` that does what
#: the station's intake does and nothing else (a ring channel drained by one thread, each sample stamped
#: when taken), then reads each sample's ``t_ns`` after the window: no validation, recording or view.
BARE_STATION = r"""
import collections, json, re, sys, threading, time, zenoh
from protocol import transport
endpoint, seconds = sys.argv[1], float(sys.argv[2])
conf = transport.build_config(zenoh.Config, transport.ZenohArgs(mode="client", connect=(endpoint,)))
taken = []
def drain(ring):
    try:
        while True:
            s = ring.recv()
            taken.append((str(s.key_expr), s.payload.to_bytes(), time.time_ns()))
    except zenoh.ZError:
        return  # undeclared: the window is over
with zenoh.open(conf) as z:
    sub = z.declare_subscriber("pin/**", zenoh.handlers.RingChannel(65536))
    t = threading.Thread(target=drain, args=(sub.handler,))
    t.start()
    print("recording", flush=True)
    time.sleep(seconds)
    sub.undeclare()
    t.join()
t_ns = re.compile(rb'"t_ns":\s*(\d+)')
received, latencies = collections.Counter(key for key, _p, _at in taken), []
for _key, payload, at in taken:
    m = t_ns.search(payload)
    if m:
        latencies.append((at - int(m.group(1))) / 1e6)
print(json.dumps({"received": received, "latencies_ms": latencies}), flush=True)
"""


def _read_recording(path: Path) -> tuple[dict[str, int], list[float], dict[str, float], dict[str, dict[str, str]]]:
    """Messages per key, latencies (arrival minus ``t_ns``), clock offsets and metadata of a station's MCAP."""
    received: dict[str, int] = {}
    latencies_ms: list[float] = []
    offsets: dict[str, float] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        for _s, channel, message in reader.iter_messages(log_time_order=False):
            topic = channel.topic
            if topic.startswith("pin/") and topic.rsplit("/", 1)[-1] in KEYS:
                received[topic] = received.get(topic, 0) + 1
                latencies_ms.append((message.log_time - message.publish_time) / 1e6)
            elif topic.endswith("/link"):
                body = json.loads(message.data)
                if body["clock_offset_ms"] is not None:
                    offsets[body["robot_id"]] = body["clock_offset_ms"]
    return received, latencies_ms, offsets, meta


def run(n_robots: int, hops: int, seconds: float, rate_hz: float, events_hz: float,
        station_args: tuple[str, ...] = (), bare: bool = False) -> dict[str, object]:
    robots = [f"f{i:02d}" for i in range(n_robots)]
    speed_ms = host_speed_ms()  # before anything starts: the host's own state
    with tempfile.TemporaryDirectory() as tmp:
        procs = Procs(Path(tmp))
        ports = [free_port() for _ in range(hops)]
        try:
            for i, port in enumerate(ports):  # router i listens; each after the first joins the previous
                join = ["--connect", f"tcp/127.0.0.1:{ports[i - 1]}"] if i else []
                procs.start(f"router{i}", [*command("pin-monitor"), "router", "--mode", "router", "--listen",
                                           f"tcp/127.0.0.1:{port}", *join])
                procs.ready(f"router{i}", lambda port=port: port_open(port), 30, f"router {i}")
            out = Path(tmp) / "rec"
            station_argv = ([sys.executable, "-c", BARE_STATION, f"tcp/127.0.0.1:{ports[-1]}", str(seconds + 6.0)]
                            if bare else
                            [*command("pin-monitor"), "record", "--robot", "*", "--out", str(out),
                             "--connect", f"tcp/127.0.0.1:{ports[-1]}", "--station", "fleet", *station_args])
            procs.start("monitor", station_argv)
            procs.ready("monitor", lambda: "recording" in procs.log("monitor"), 60, "the station")
            time.sleep(1.0)
            emulators = []
            for k in range(0, n_robots, ROBOTS_PER_EMULATOR):
                group = robots[k:k + ROBOTS_PER_EMULATOR]
                emulators.append(subprocess.Popen(
                    [sys.executable, "-c", EMULATOR, f"tcp/127.0.0.1:{ports[0]}", ",".join(group), str(rate_hz),
                     str(seconds), str(events_hz)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
            time.sleep(2.0)  # the emulators' own start (1.5 s) and the first messages
            station = procs.procs["monitor"].pid
            routers = [procs.procs[f"router{i}"].pid for i in range(hops)]
            c0, r0, t0 = cpu_seconds(station, children=True), sum(cpu_seconds(p) for p in routers), time.monotonic()
            v0 = c0 - cpu_seconds(station)  # the station's child processes: its view
            e0 = sum(cpu_seconds(e.pid) for e in emulators)
            s0 = host_steal_s()
            time.sleep(max(1.0, seconds - 1.5))
            c1, r1, t1 = cpu_seconds(station, children=True), sum(cpu_seconds(p) for p in routers), time.monotonic()
            v1 = c1 - cpu_seconds(station)
            e1 = sum(cpu_seconds(e.pid) for e in emulators)
            steal = (host_steal_s() - s0) / (t1 - t0)
            sent: dict[str, int] = {}  # per robot, all keys
            for e in emulators:
                stdout, stderr = e.communicate(timeout=seconds + 120)
                if e.returncode != 0:
                    raise RuntimeError(f"an emulator failed: {stderr[-800:]}")
                report = json.loads(stdout.strip().splitlines()[-1])
                sent.update({r: sum(report["sent_per_key"].values()) for r in report["robots"]})
            time.sleep(1.0)
            if bare:  # it ends by itself after its window, and then prints what it took
                procs.procs["monitor"].wait(timeout=seconds + 60)
        finally:
            procs.stop_all()
        if bare:
            taken = json.loads(procs.log("monitor").strip().splitlines()[-1])
            received = {k: v for k, v in taken["received"].items() if k.rsplit("/", 1)[-1] in KEYS}
            latencies_ms, offsets, meta = taken["latencies_ms"], {}, {}
        else:
            received, latencies_ms, offsets, meta = _read_recording(out / "session.mcap")
    expected = sum(sent.values())
    got = sum(received.values())
    return {
        "robots": n_robots, "hops": hops, "msg_per_s": expected / seconds, "sent": expected,
        "received": got, "lost": expected - got,
        "latency_p50_ms": percentile(latencies_ms, 0.5) if latencies_ms else None,
        "latency_p99_ms": percentile(latencies_ms, 0.99) if latencies_ms else None,
        "station_cpu_per_robot": (c1 - c0) / (t1 - t0) / n_robots,
        "station_cpu": (c1 - c0) / (t1 - t0), "view_cpu": (v1 - v0) / (t1 - t0),  # the bare one has none
        "routers_cpu": (r1 - r0) / (t1 - t0),
        "emulators_cpu": (e1 - e0) / (t1 - t0),
        "max_backlog": int(meta.get("summary", {}).get("max_backlog", "-1")),
        "clock_offset_ms_max_abs": max((abs(v) for v in offsets.values()), default=None),
        "host_speed_ms": speed_ms, "steal": steal,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", type=int, help="one fleet size (default: 1, 2, 4, 8, 10, 16)")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rate-hz", type=float, default=500.0)
    ap.add_argument("--events-hz", type=float, default=2.0, help="events per robot per second (the device's are rarer)")
    ap.add_argument("--hops", default="1,2", help="routers between the robots and the station, e.g. 1,2")
    ap.add_argument("--bare-station", action="store_true",
                    help="a bare subscriber instead of the station: the network's and the routers' share alone")
    ap.add_argument("--station-arg", action="append", default=[], metavar="ARG",
                    help="passed to `pin-monitor record` (repeatable), e.g. --station-arg=--no-rrd")
    ns = ap.parse_args()
    sizes = [ns.robots] if ns.robots else [1, 2, 4, 8, 10, 16]
    into = "a bare subscriber (--bare-station)" if ns.bare_station else "one station"
    print(f"fleet into {into}, 5 keys at {ns.rate_hz:g} Hz and events at {ns.events_hz:g} Hz per robot, "
          f"{ns.seconds:g} s, CPU {cpu_model()} "
          f"({os.cpu_count()} cores shared by everything):")
    print(f"  {'robots':>6} {'routers':>7} {'msg/s':>7} {'sent':>8} {'lost':>7} {'p50 ms':>7} {'p99 ms':>8} "
          f"{'station CPU/robot':>17} {'station':>8} {'its view':>8} {'routers':>8} {'robots':>7} {'max backlog':>11} "
          f"{'|clock offset| ms':>17} {'host loop ms':>12} {'steal':>6}")
    for n in sizes:
        for hops in (int(h) for h in ns.hops.split(",")):
            r = run(n, hops, ns.seconds, ns.rate_hz, ns.events_hz, tuple(ns.station_arg), ns.bare_station)

            def f(v: object, spec: str) -> str:
                return "-" if v is None else format(v, spec)

            print(f"  {n:>6} {hops:>7} {r['msg_per_s']:>7.0f} {r['sent']:>8} {r['lost']:>7} "
                  f"{f(r['latency_p50_ms'], '.2f'):>7} {f(r['latency_p99_ms'], '.2f'):>8} "
                  f"{r['station_cpu_per_robot'] * 100:>16.1f}% {r['station_cpu'] * 100:>7.0f}% "
                  f"{r['view_cpu'] * 100:>7.0f}% "
                  f"{r['routers_cpu'] * 100:>7.0f}% {r['emulators_cpu'] * 100:>6.0f}% {r['max_backlog']:>11} "
                  f"{f(r['clock_offset_ms_max_abs'], '.3f'):>17} {r['host_speed_ms']:>12.0f} "
                  f"{r['steal'] * 100:>5.1f}%", flush=True)


if __name__ == "__main__":
    main()
