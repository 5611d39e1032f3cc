"""Recorder throughput: live rate with zero loss from a separate publisher process, and offline rate.

    python -m bench.recorder_rate [--rates 5000,10000,20000,30000,40000] [--seconds 3] [--fsync 1,0]

Live: a real ``pin-monitor record`` process records what a separate publisher process sends at each
paced aggregate rate (6 keys, the device's QoS), each rate under its own robot id; the MCAP is then
read back and every key's sequence numbers are checked. Each ``--fsync`` period (s; 0: never, the
OS's page cache only) gets its own recorder run. Offline: the recorder alone, fed in process in the
batches the station's intake hands it.
Goal (issues 5 and 12): >= 20k msg/s live with zero loss, with fsync on.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import zenoh
from mcap.reader import make_reader

from bench.stack import Procs, command, cpu_model, free_port, liveliness_present, zenoh_config
from monitor.recorder import SessionRecorder
from monitor.station import INTAKE_BATCH
from protocol import codec
from protocol.messages import Heading

TOPICS = ("tip_pose", "wrench", "heading", "state", "controller", "events")

PUBLISHER = r"""
import sys, time, zenoh
from protocol import codec, transport
from protocol.messages import *
endpoint, robot, rate, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4])
T = time.time_ns()
base = dict(robot_id=robot, seq=0, t_ns=T)
examples = [
    TipPose(**base, timestamp=Time.from_ns(T), pose=Pose(), depth_m=0.05, lateral_error_m=1e-4, source="imaging"),
    Wrench(**base, force_n=Vector3(z=-1.5), torque_nm=Vector3()),
    Heading(**base, heading_x_rad=0.01, heading_y_rad=0.0, deviation_rad=0.01, bevel_angle_rad=1.0),
    DeviceStatus(**base, state=DeviceState.INSERTING, reason="insert", abort_latched=False, depth_m=0.05,
                 overruns=0, missed_can_cycles=0),
    ControllerStatus(**base, controller="pid", status="ok", compute_time_s=1e-5, period_s=0.001,
                     lateral_error_x_m=0.0, lateral_error_y_m=0.0, insertion_velocity_cmd_m_s=0.01,
                     rotation_velocity_cmd_rad_s=0.0),
    Event(**base, kind=EventKind.INFO, state=DeviceState.INSERTING, detail="bench"),
]
conf = transport.build_config(zenoh.Config, transport.ZenohArgs(mode="client", connect=(endpoint,)))
topics = ("tip_pose", "wrench", "heading", "state", "controller", "events")
with zenoh.open(conf) as s:
    pubs = [s.declare_publisher(f"pin/{robot}/{t}", congestion_control=zenoh.CongestionControl.DROP,
                                priority=zenoh.Priority.DATA_HIGH) for t in topics]
    time.sleep(1.0)
    n = int(rate * seconds) // len(topics)
    batch = max(1, int(rate / 1000))  # publish in 1 ms slots
    t0 = time.monotonic()
    sent = 0
    for i in range(n):
        now = time.time_ns()
        for p, ex in zip(pubs, examples):
            p.put(codec.encode(ex.model_copy(update={"seq": i, "t_ns": now})))
        sent += len(pubs)
        if sent % batch < len(pubs):
            delay = t0 + sent / rate - time.monotonic()
            if delay > 0:
                time.sleep(delay)
    print(sent, time.monotonic() - t0, flush=True)
    time.sleep(0.5)
"""


def live(rates: list[int], seconds: float, fsync_s: str) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with tempfile.TemporaryDirectory() as tmp, zenoh.open(zenoh_config(mode="router", listen=(endpoint,))) as router:
        procs = Procs(Path(tmp))
        out = Path(tmp) / "rec"
        procs.start("monitor", [*command("pin-monitor"), "record", "--robot", "*", "--no-rrd", "--out", str(out),
                                "--fsync-s", fsync_s, "--connect", endpoint])
        try:
            procs.ready("monitor", lambda: liveliness_present(router, "pin/*/alive/monitor/*"), 30, "the monitor")
            results = []
            for rate in rates:
                r = subprocess.run([sys.executable, "-c", PUBLISHER, endpoint, f"b{rate}", str(rate), str(seconds)],
                                   capture_output=True, text=True, check=True)
                sent, took = r.stdout.split()
                results.append((rate, int(sent), float(took)))
            time.sleep(1.0)
        finally:
            procs.stop("monitor", timeout_s=60)
        counts: dict[str, list[int]] = {}
        with open(out / "session.mcap", "rb") as f:
            for _s, channel, message in make_reader(f).iter_messages(log_time_order=False):
                counts.setdefault(channel.topic, []).append(message.sequence)
    fsync = f"fsync every {fsync_s} s" if float(fsync_s) > 0 else "no fsync"
    print(f"live recording (pin-monitor record, {fsync}, publisher in its own process, 6 keys), CPU {cpu_model()}:")
    print(f"  {'target msg/s':>12} {'sent msg/s':>11} {'received':>9} {'lost':>6} {'gaps':>5}")
    for rate, sent, took in results:
        keys = [k for k in counts if k.startswith(f"pin/b{rate}/")]
        got = sum(len(counts[k]) for k in keys)
        gaps = sum(max(0, s[-1] - s[0] + 1 - len(s)) for s in (sorted(counts[k]) for k in keys))
        print(f"  {rate:>12} {sent / took:>11.0f} {got:>9} {sent - got:>6} {gaps:>5}")


def offline(n: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        payloads = [codec.encode(Heading(robot_id="r1", seq=i, t_ns=time.time_ns(), heading_x_rad=i * 1e-6,
                                         heading_y_rad=0.0, deviation_rad=0.0, bevel_angle_rad=0.0)) for i in range(n)]
        rec = SessionRecorder(Path(tmp) / "s.mcap", metadata={}).start()
        t0 = time.perf_counter()
        for k in range(0, n, INTAKE_BATCH):  # in the station intake's batches
            now = time.time_ns()
            rec.submit_samples([("pin/r1/heading", p, now) for p in payloads[k:k + INTAKE_BATCH]])
        summary = rec.close()
        took = time.perf_counter() - t0
        size = (Path(tmp) / "s.mcap").stat().st_size
    print(f"offline recorder (decode + validate + sequence check + zstd MCAP, batches of {INTAKE_BATCH}): "
          f"{summary.messages} messages in "
          f"{took:.2f} s = {summary.messages / took:.0f} msg/s, {size / summary.messages:.0f} B/message on disk")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rates", default="5000,10000,20000,30000,40000")
    p.add_argument("--seconds", type=float, default=3.0)
    p.add_argument("--offline-messages", type=int, default=100_000)
    p.add_argument("--fsync", default="1,0", help="fsync periods to run the live series with (s; 0: none)")
    ns = p.parse_args()
    offline(ns.offline_messages)
    for fsync_s in ns.fsync.split(","):
        live([int(r) for r in ns.rates.split(",")], ns.seconds, fsync_s)
    print(json.dumps({"note": "lost = sent - received; gaps = missing sequence numbers per key"}))


if __name__ == "__main__":
    main()
