"""Plain against mutual TLS with access control, side by side in one run: what security costs in time.

    python -m bench.secure_latency [--n-aborts 30] [--telemetry-s 20] [--period-ms 10]

Each transport gets the same stack: a `pin-monitor router` process (TLS: the site's router.json5 from
`pin-monitor pki init`, its ACL on), the sim, the device and a recording station, every process a
client of the router on loopback. This process is a second station client (TLS: ``station.ci-station``,
the recorder's identity). It measures:

- telemetry latency, device to station: arrival here (CLOCK_REALTIME) minus the tip pose's ``t_ns``
  (the device's sampling time, same host clock), over ``--telemetry-s`` of an idle device;
- abort to drives stopped: ``--n-aborts`` rounds of arm, insert, abort after 50-150 ms, command -> ack
  and command -> both drives' quick-stop RPDO on the CAN bus (bench.abort_latency).

Goals (issue 11): TLS adds <= 0.3 ms at p99; abort stays below 5 ms at p99. Figures are p50 and p99.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import zenoh

from bench.abort_latency import abort_rounds
from bench.stack import (
    SIM_STACK_PERIOD_MS,
    STATION_ID,
    Procs,
    command,
    cpu_model,
    free_port,
    percentile,
    start_stack,
    wait_for,
)
from monitor.operator import Operator
from protocol import codec, keys, transport
from protocol.messages import TipPose


def _telemetry_ms(session: zenoh.Session, seconds: float) -> list[float]:
    lat: list[float] = []

    def on_tip(sample: zenoh.Sample) -> None:
        now = time.time_ns()
        lat.append((now - codec.decode(TipPose, sample.payload.to_bytes()).t_ns) / 1e6)

    sub = session.declare_subscriber(keys.topic_key("r1", keys.Topic.TIP_POSE), on_tip)
    time.sleep(seconds)
    sub.undeclare()
    return lat


def _run(secure: bool, tmp: Path, ns: argparse.Namespace) -> dict[str, list[float]]:
    port = free_port()
    procs = Procs(tmp)
    if secure:
        pki_dir = tmp / "pki"
        endpoint = f"tls/127.0.0.1:{port}"
        subprocess.run([*command("pin-monitor"), "pki", "init", str(pki_dir), "--robot", "r1", "--station",
                        STATION_ID, "--imager", "r1", "--endpoint", endpoint], check=True, capture_output=True)
        router_args = ["--zenoh-config", str(pki_dir / "router.json5")]

        def connect_as(identity: str) -> list[str]:
            return ["--zenoh-config", str(pki_dir / f"{identity}.json5")]

        conf = transport.build_config(zenoh.Config, transport.ZenohArgs(
            config_file=str(pki_dir / f"station.{STATION_ID}.json5")))
        device_args: tuple[str, ...] = ("--require-tls",)
    else:
        endpoint = f"tcp/127.0.0.1:{port}"
        router_args = ["--listen", endpoint]
        connect_as = None
        conf = transport.build_config(zenoh.Config, transport.ZenohArgs(mode="client", connect=(endpoint,)))
        device_args = ()
    try:
        procs.start("router", [*command("pin-monitor"), "router", *router_args])
        time.sleep(1.0)
        with zenoh.open(conf) as session:
            can_port = start_stack(procs, session, endpoint, tmp / "rec", period_ms=ns.period_ms,
                                   connect_as=connect_as, device_args=device_args)
            op = Operator(session, issuer=STATION_ID)
            wait_for(lambda: op.wait_for_device("r1", 1), 20, "the device's command queryable")
            telemetry = _telemetry_ms(session, ns.telemetry_s)
            aborts = abort_rounds(session, op, can_port, ns.n_aborts)
            op.close()
    finally:
        procs.stop_all()
    return {"telemetry": telemetry, "ack": aborts.ack_ms, "stop": aborts.stop_ms}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n-aborts", type=int, default=30)
    p.add_argument("--telemetry-s", type=float, default=20.0)
    p.add_argument("--period-ms", type=float, default=SIM_STACK_PERIOD_MS)
    ns = p.parse_args()
    results = {}
    for secure in (False, True):
        with tempfile.TemporaryDirectory() as tmp:
            results["tls" if secure else "plain"] = _run(secure, Path(tmp), ns)
    print(f"plain vs mutual TLS + ACL, loopback, device at {1e3 / ns.period_ms:.0f} Hz, CPU {cpu_model()}:")
    rows = (("telemetry device -> station", "telemetry"), ("abort: command -> ack", "ack"),
            ("abort: command -> drives stopped", "stop"))
    for label, k in rows:
        cells = []
        for mode in ("plain", "tls"):
            v = results[mode][k]
            cells.append(f"{mode} p50 {statistics.median(v):.2f} p99 {percentile(v, 0.99):.2f} ms (n {len(v)})")
        extra = percentile(results["tls"][k], 0.99) - percentile(results["plain"][k], 0.99)
        print(f"  {label:<34} {cells[0]:<34} {cells[1]:<34} TLS adds {extra:+.2f} ms at p99")
    print("  goals: TLS adds <= 0.3 ms at p99; abort -> drives stopped p99 < 5 ms")


if __name__ == "__main__":
    main()
