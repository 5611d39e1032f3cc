"""Control-loop period jitter, measured on the CAN bus, with sim, device and monitor on the same cores.

    python -m bench.loop_timing [--seconds 10] [--rates-hz 500,1000]

The device sends SYNC at the start of every period (absolute deadlines, SCHED_FIFO where permitted).
The sim's hub stamps every frame as it relays it (socketcand's frame time), and a bus analyser on
the hub collects the SYNC frames' stamps; the period error is |interval - period|.
Runs during an insertion with the monitor recording everything. Goal (issue 4): at 1 kHz, p99 error
< 0.2 ms. The hub adds its own forwarding jitter, so these are upper bounds on the loop's; the
device also logs the period error on its own clock when it stops, printed below each rate.
"""

from __future__ import annotations

import argparse
import logging
import statistics
import tempfile
import time
from pathlib import Path

import zenoh

from bench.stack import (
    READY_WAIT_S,
    STATION_ID,
    CanAnalyser,
    Procs,
    States,
    free_port,
    percentile,
    start_stack,
    started,
    wait_for,
    zenoh_config,
)
from monitor.operator import Operator
from protocol import can_frames as cf
from protocol.messages import CommandKind, DeviceState


def measure(rate_hz: float, seconds: float) -> tuple[list[float], int, int, str]:
    period_ms = 1e3 / rate_hz
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with tempfile.TemporaryDirectory() as tmp, zenoh.open(zenoh_config(mode="router", listen=(endpoint,))) as router:
        procs = Procs(Path(tmp))
        try:
            can_port = start_stack(procs, router, endpoint, Path(tmp) / "rec", period_ms=period_ms)
            states = States(router)
            op = Operator(router, issuer=STATION_ID)
            op.wait_for_device("r1", 10)
            started(op.send_ready("r1", CommandKind.ARM, wait_ready_s=READY_WAIT_S))
            wait_for(lambda: bool(states.samples) and states.last.state is DeviceState.ARMED, 5, "ARMED")
            # slow enough that the insertion lasts the whole measurement
            started(op.send_ready("r1", CommandKind.INSERT, target_depth_m=0.1, wait_ready_s=READY_WAIT_S))
            analyser = CanAnalyser(can_port)
            time.sleep(seconds)
            analyser.close()
            syncs = [t for t, can_id, _d in analyser.frames if can_id == cf.SYNC_ID]
            errors = [abs((b - a) * 1e3 - period_ms) for a, b in zip(syncs, syncs[1:], strict=False)]
            last = states.last
            op.close()
            states.close()
            procs.stop("device")  # it logs its own timing figures on the way out
            own = next((line.split("loop timing: ", 1)[1] for line in procs.log("device").splitlines()
                        if "loop timing: " in line), "not logged")
            return errors, last.overruns, last.seq, own
        finally:
            procs.stop_all()


def main() -> None:
    logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)  # "incomplete message" chatter
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--rates-hz", default="500,1000")
    ns = p.parse_args()
    print("control-loop period error on the CAN bus (sim, device and monitor running, insertion under way):")
    for rate in (float(r) for r in ns.rates_hz.split(",")):
        errors, overruns, periods, own = measure(rate, ns.seconds)
        print(f"  {rate:6.0f} Hz: {len(errors)} periods, |interval - period| median "
              f"{statistics.median(errors):.3f} ms, p99 {percentile(errors, 0.99):.3f} ms, max {max(errors):.3f} ms; "
              f"device overruns {overruns} in {periods} periods")
        print(f"          the loop's own clock (no hub in between): {own}")


if __name__ == "__main__":
    main()
