"""Abort latency against the three real processes while telemetry streams at 1 kHz.

    python -m bench.abort_latency [--n 40] [--period-ms 10]

Each round arms the device, starts an insertion, and after a random 50-150 ms sends abort from this
process (the monitor's Operator: a REAL_TIME query with BLOCK congestion). It measures
command -> acknowledgement, and command -> both drives' quick-stop RPDO seen on the CAN bus by a
bus analyser (a python-can client of the sim's hub). The recording monitor runs meanwhile, so the
device publishes its 5 telemetry keys every period. Goal (issue 5): p99 < 5 ms.
"""

from __future__ import annotations

import argparse
import random
import statistics
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import can
import zenoh

from bench.stack import (
    READY_WAIT_S,
    SIM_STACK_PERIOD_MS,
    STATION_ID,
    Procs,
    cpu_model,
    free_port,
    percentile,
    start_stack,
    started,
    wait_for,
    zenoh_config,
)
from monitor.operator import Operator
from protocol import can_frames as cf
from protocol import codec, keys
from protocol.cia402 import Controlword
from protocol.messages import CommandKind, DeviceState, DeviceStatus


@dataclass
class AbortFigures:
    ack_ms: list[float]
    stop_ms: list[float]
    overruns: int
    periods: int


def abort_rounds(session: zenoh.Session, op: Operator, can_port: int, n: int, seed: int = 1) -> AbortFigures:
    """``n`` rounds of arm, insert, abort after 50-150 ms: command -> ack, and -> both quick stops on CAN."""
    ack_ms: list[float] = []
    stop_ms: list[float] = []
    bus = can.Bus(interface="socketcand", host="127.0.0.1", port=can_port, channel="pin0", tcp_tune=True)
    stops: list[tuple[float, int]] = []
    done = threading.Event()

    def sniff() -> None:
        quick = {cf.rpdo1_id(n): n for n in cf.DRIVE_NODES}
        while not done.is_set():
            msg = bus.recv(0.05)
            if msg is not None and msg.arbitration_id in quick:
                if cf.unpack_drive_rpdo1(bytes(msg.data)).controlword == Controlword.QUICK_STOP:
                    stops.append((time.monotonic(), quick[msg.arbitration_id]))

    sniffer = threading.Thread(target=sniff, daemon=True)
    sniffer.start()
    last: list[DeviceStatus] = []
    state_key = keys.topic_key("r1", keys.Topic.STATE)
    sub = session.declare_subscriber(state_key, lambda s: last.append(codec.decode(DeviceStatus, s.payload.to_bytes())))
    try:
        op.wait_for_device("r1", 10)
        rng = random.Random(seed)
        for _ in range(n):
            op.send("r1", CommandKind.RESET)
            started(op.send_ready("r1", CommandKind.ARM, wait_ready_s=READY_WAIT_S))
            wait_for(lambda: bool(last) and last[-1].state is DeviceState.ARMED, 5, "ARMED")
            target = min(0.11, last[-1].depth_m + 0.004)
            started(op.send_ready("r1", CommandKind.INSERT, target_depth_m=target, wait_ready_s=READY_WAIT_S))
            time.sleep(rng.uniform(0.05, 0.15))
            stops.clear()
            t0 = time.monotonic()
            result = op.send("r1", CommandKind.ABORT)
            if result.ack is None or not result.ack.accepted:
                raise RuntimeError(f"abort not acknowledged: {result.describe()}")
            ack_ms.append(result.latency_s * 1e3)
            wait_for(lambda: {n for _t, n in stops} >= set(cf.DRIVE_NODES), 1, "both quick stops")
            t_stop = max(min(t for t, n in stops if n == node) for node in cf.DRIVE_NODES)
            stop_ms.append((t_stop - t0) * 1e3)
        return AbortFigures(ack_ms, stop_ms, last[-1].overruns, last[-1].seq)
    finally:
        sub.undeclare()
        done.set()
        sniffer.join()  # before the bus closes under it
        bus.shutdown()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=40)
    p.add_argument("--period-ms", type=float, default=SIM_STACK_PERIOD_MS)
    ns = p.parse_args()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with tempfile.TemporaryDirectory() as tmp, zenoh.open(zenoh_config(mode="router", listen=(endpoint,))) as router:
        procs = Procs(Path(tmp))
        try:
            can_port = start_stack(procs, router, endpoint, Path(tmp) / "rec", period_ms=ns.period_ms)
            op = Operator(router, issuer=STATION_ID)
            fig = abort_rounds(router, op, can_port, ns.n)
            op.close()
        finally:
            procs.stop_all()
    print(f"abort latency, {ns.n} aborts during insertion, device at {1e3 / ns.period_ms:.0f} Hz publishing 5 keys "
          f"per period, monitor recording ({fig.overruns} overruns in {fig.periods} periods), CPU {cpu_model()}:")
    for name, v in (("command -> ack", fig.ack_ms), ("command -> drives' quick stop on CAN", fig.stop_ms)):
        print(f"  {name:<38} median {statistics.median(v):.2f} ms, p99 {percentile(v, 0.99):.2f} ms, "
              f"max {max(v):.2f} ms (goal p99 < 5 ms)")


if __name__ == "__main__":
    main()
