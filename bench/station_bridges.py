"""The station's bridges: OpenIGTLink latency, and the station's CPU with the bridges on against off.

    python -m bench.station_bridges [--seconds 20] [--rate-hz 500] [--repeats 3]

The load is an emulated device (``bench.recorder_rate``'s publisher, its own process): the six
telemetry keys at ``--rate-hz`` each (3000 msg/s at 500 Hz), real PIN messages stamped when they are
published. The simulated stack itself runs at 100 Hz on these machines (bench/stack.py), so the
robot's 500 Hz is emulated here; the emulator's CPU is not counted.

1. Bridge latency: ``pin-monitor igtl --rate-hz 60`` forwards the tip pose; a peer on the reference
   OpenIGTLink C++ library (tests/igtl_peer.cxx) stamps each NeedleTip when its header arrives. The
   latency is that stamp minus the pose's own time (the device's publish), so it covers Zenoh, the
   bridge and the TCP hop. Goal (issue 14): p99 < 5 ms.
2. Station CPU, three ways: ``pin-monitor record --no-foxglove`` (MCAP and .rrd: Foxglove off);
   ``pin-monitor record`` as by default (the derived Foxglove channels in the file too); and that
   with ``--foxglove-port`` and a WebSocket client subscribed to every channel, plus ``pin-monitor
   igtl`` with the C++ peer connected. CPU is user + system time of each station process and its
   children (the view's process) over the publishing window, from /proc, as a share of one core.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import zenoh

from bench.recorder_rate import PUBLISHER
from bench.stack import (
    Procs,
    command,
    cpu_model,
    cpu_seconds,
    free_port,
    liveliness_present,
    port_open,
    zenoh_config,
)
from protocol.stats import percentile
from tests.peers import igtl_peer

ROBOT = "b1"
KEYS = 6


def _publish(endpoint: str, rate_hz: float, seconds: float) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-c", PUBLISHER, endpoint, ROBOT, str(rate_hz * KEYS), str(seconds)],
                            stdout=subprocess.PIPE, text=True)


def _bridge(procs: Procs, endpoint: str, port: int) -> None:
    procs.start("igtl", [*command("pin-monitor"), "igtl", "--robot", ROBOT, "--port", str(port), "--rate-hz", "60",
                         "--connect", endpoint])
    procs.ready("igtl", lambda: port_open(port), 30, "the OpenIGTLink bridge")


def latency(seconds: float, rate_hz: float) -> None:
    peer = igtl_peer()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with tempfile.TemporaryDirectory() as tmp, zenoh.open(zenoh_config(mode="router", listen=(endpoint,))):
        procs = Procs(Path(tmp))
        port = free_port()
        try:
            _bridge(procs, endpoint, port)
            out_path = Path(tmp) / "peer.jsonl"
            with open(out_path, "w") as out:
                receiver = subprocess.Popen([str(peer), "receive", "127.0.0.1", str(port), str(seconds + 3)],
                                            stdout=out)
            time.sleep(0.5)
            _publish(endpoint, rate_hz, seconds).communicate(timeout=seconds + 60)
            receiver.wait(timeout=30)
        finally:
            procs.stop_all()
        rows = [json.loads(line) for line in out_path.read_text().splitlines()]
    lat = [(r["recv_ns"] - (r["sec"] * 1_000_000_000 + r["nsec"])) / 1e6 for r in rows if r["device"] == "NeedleTip"]
    lat = lat[5:]  # the first poses include the connection's start
    print(f"OpenIGTLink bridge latency (device publish -> reference-library peer has the NeedleTip header), "
          f"telemetry at {rate_hz:g} Hz, bridge at 60 Hz, {len(lat)} poses, CPU {cpu_model()}:")
    print(f"  p50 {percentile(lat, 0.5):.3f} ms  p99 {percentile(lat, 0.99):.3f} ms  max {max(lat):.3f} ms  "
          f"(goal p99 < 5 ms)")


def _foxglove_client(port: int, stop: threading.Event, counts: dict[str, int]) -> None:
    from websockets.sync.client import connect

    with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], open_timeout=10) as ws:
        subscribed: set[int] = set()
        while not stop.is_set():
            try:
                frame = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "advertise":
                    new = [c["id"] for c in msg["channels"] if c["id"] not in subscribed]
                    subscribed.update(new)
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": c, "channelId": c} for c in new]}))
            else:
                counts["messages"] = counts.get("messages", 0) + 1


LABELS = {"off": "record --no-foxglove (MCAP + .rrd)", "file": "record (+ Foxglove channels in the MCAP)",
          "live": "record --foxglove-port (1 client) + igtl (1 peer)"}


def _cpu_run(config: str, seconds: float, rate_hz: float, peer: Path) -> tuple[dict[str, float], str]:
    """One station configuration under the load: each station process's share of one core."""
    bridges = config == "live"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with tempfile.TemporaryDirectory() as tmp, zenoh.open(zenoh_config(mode="router", listen=(endpoint,))) as r:
        procs = Procs(Path(tmp))
        fox_port, igtl_port = free_port(), free_port()
        extra = {"off": ["--no-foxglove"], "file": [], "live": ["--foxglove-port", str(fox_port)]}[config]
        procs.start("monitor", [*command("pin-monitor"), "record", "--robot", ROBOT, "--out", str(Path(tmp) / "s"),
                                "--connect", endpoint, "--station", "bench", *extra])
        stop = threading.Event()
        counts: dict[str, int] = {}
        receiver = None
        try:
            procs.ready("monitor", lambda: liveliness_present(r, "pin/*/alive/monitor/*"), 30, "the monitor")
            if bridges:
                _bridge(procs, endpoint, igtl_port)
                with open(Path(tmp) / "peer.jsonl", "w") as out:
                    receiver = subprocess.Popen([str(peer), "receive", "127.0.0.1", str(igtl_port),
                                                 str(seconds + 10)], stdout=out)
                threading.Thread(target=_foxglove_client, args=(fox_port, stop, counts), daemon=True).start()
            pub = _publish(endpoint, rate_hz, seconds)
            time.sleep(1.5)  # the publisher's own start (1 s) and the first messages
            pids = {name: p.pid for name, p in procs.procs.items()}
            cpu0, t0 = {n: cpu_seconds(p, children=True) for n, p in pids.items()}, time.monotonic()
            time.sleep(max(1.0, seconds - 1.0))
            cpu1, t1 = {n: cpu_seconds(p, children=True) for n, p in pids.items()}, time.monotonic()
            pub.communicate(timeout=60)
        finally:
            stop.set()
            if receiver is not None:
                receiver.terminate()
                receiver.wait(timeout=10)
            procs.stop_all()
        igtl_lines = (Path(tmp) / "peer.jsonl").read_text().count("\n") if bridges else 0
    detail = f"Foxglove client got {counts.get('messages', 0)} msgs, IGTL peer {igtl_lines}" if bridges else ""
    return {n: (cpu1[n] - cpu0[n]) / (t1 - t0) for n in pids}, detail


def station_cpu(seconds: float, rate_hz: float, repeats: int) -> None:
    """The three configurations, interleaved ``repeats`` times (the machine's own noise is of the size of
    the differences), then each one's median."""
    peer = igtl_peer()
    totals: dict[str, list[float]] = {c: [] for c in LABELS}
    print(f"station CPU during a {rate_hz:g} Hz emulated insertion ({rate_hz * KEYS:.0f} msg/s), CPU {cpu_model()}, "
          f"% of one core over {seconds - 1:.0f} s windows:")
    for run in range(repeats):
        for config in LABELS:
            shares, detail = _cpu_run(config, seconds, rate_hz, peer)
            totals[config].append(sum(shares.values()))
            parts = ", ".join(f"{n} {v * 100:.1f}" for n, v in shares.items())
            print(f"  run {run + 1} {LABELS[config]:<52} total {sum(shares.values()) * 100:5.1f} ({parts})  {detail}",
                  flush=True)
    med = {c: statistics.median(v) for c, v in totals.items()}
    for config, label in LABELS.items():
        v = totals[config]
        print(f"  median {label:<52} {med[config] * 100:5.1f}  (min {min(v) * 100:.1f}, max {max(v) * 100:.1f})")
    print(f"  medians: Foxglove channels in the file {100 * (med['file'] - med['off']):+.1f}; live server and bridge "
          f"{100 * (med['live'] - med['file']):+.1f}; all on against off {100 * (med['live'] - med['off']):+.1f} "
          "% of one core")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rate-hz", type=float, default=500.0)
    ap.add_argument("--repeats", type=int, default=3, help="runs of each station configuration")
    ns = ap.parse_args()
    latency(ns.seconds, ns.rate_hz)
    station_cpu(ns.seconds, ns.rate_hz, ns.repeats)


if __name__ == "__main__":
    main()
