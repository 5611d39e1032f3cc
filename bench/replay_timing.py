"""Replay timing: how closely ``pin-monitor replay`` keeps the recorded timing, and its flat-out rate.

    python -m bench.replay_timing [--file SESSION.mcap] [--seconds 5]

Without ``--file`` it records a synthetic session first: six robots' heading keys at 1 kHz each.
It then runs ``pin-monitor replay`` as its own process at 1x (timing error of every publish against
its recorded deadline: median, p99, max) and flat out (rate 0), to an embedded router in this
process whose subscriber counts what arrives. Goal (issue 5): p99 < 1 ms at 1x.
"""

from __future__ import annotations

import argparse
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import zenoh

from bench.stack import command, free_port, zenoh_config
from monitor.recorder import SessionRecorder
from protocol import codec
from protocol.messages import Heading


def synthetic(path: Path, seconds: float) -> int:
    rec = SessionRecorder(path, metadata={"robots": "r1"}).start()
    t0 = time.time_ns()
    n = int(seconds * 1000)
    for i in range(n):
        t = t0 + i * 1_000_000
        for robot in ("r1", "r2", "r3", "r4", "r5", "r6"):
            body = Heading(robot_id=robot, seq=i, t_ns=t, heading_x_rad=0.0, heading_y_rad=0.0, deviation_rad=0.0,
                           bevel_angle_rad=0.0)
            rec.submit_sample(f"pin/{robot}/heading", codec.encode(body), t)
    rec.close()
    return n


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--file", type=Path)
    p.add_argument("--seconds", type=float, default=5.0)
    ns = p.parse_args()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with tempfile.TemporaryDirectory() as tmp:
        path = ns.file
        if path is None:
            path = Path(tmp) / "s.mcap"
            synthetic(path, ns.seconds)
        with zenoh.open(zenoh_config(mode="router", listen=(endpoint,))) as router:
            got = [0]
            lock = threading.Lock()

            def count(_sample: zenoh.Sample) -> None:
                with lock:
                    got[0] += 1

            sub = router.declare_subscriber("pin/**", count)
            time.sleep(0.5)
            for rate in (1.0, 0.0):
                got[0] = 0
                r = subprocess.run([*command("pin-monitor"), "replay", str(path), "--rate", str(rate),
                                    "--connect", endpoint], capture_output=True, text=True, check=True)
                time.sleep(0.5)
                print(f"rate {'1x' if rate else 'flat out'}: {r.stdout.strip()}; received {got[0]}")
            sub.undeclare()


if __name__ == "__main__":
    main()
