"""Peak memory of `pin-monitor info` (and `sessions`) on a large recording: bounded by a chunk, not the file.

    python -m bench.info_memory [--gb 1.0] [--dir /tmp]

Writes a session of about ``--gb`` GB with the mcap writer (zstd chunks of 256 kB, as the recorder
writes them; incompressible 4 kB payloads on a wrench channel, so the file reaches its size quickly,
plus a state and a tip pose every 100 messages, which `info` parses), then runs `pin-monitor info` and
`pin-monitor sessions` on it as child processes and reports each one's wall time and peak resident
memory (ru_maxrss of the child).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import tempfile
import time
from pathlib import Path

from mcap.writer import CompressionType, Writer

from bench.stack import command, cpu_model
from protocol import codec
from protocol.messages import DeviceState, DeviceStatus, Pose, Time, TipPose


def write(path: Path, gigabytes: float) -> int:
    n = int(gigabytes * 1e9 / 4096)
    t0 = time.time_ns()
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD, chunk_size=256 * 1024)
        w.start(profile="", library="bench.info_memory")
        w.add_metadata("session", {"robots": "r1", "started_utc": "2026-12-16T00:00:00"})
        schema = w.register_schema("pin.Blob/1", "jsonschema", b"{}")
        wrench = w.register_channel("pin/r1/wrench", "json", schema)
        state = w.register_channel("pin/r1/state", "json", schema)
        tip = w.register_channel("pin/r1/tip_pose", "json", schema)
        for i in range(n):
            t = t0 + i * 1_000_000
            w.add_message(wrench, log_time=t, publish_time=t, sequence=i, data=os.urandom(4096))
            if i % 100 == 0:
                k = i // 100
                w.add_message(state, log_time=t, publish_time=t, sequence=k, data=codec.encode(DeviceStatus(
                    robot_id="r1", seq=k, t_ns=t, state=DeviceState.INSERTING, reason="bench", abort_latched=False,
                    depth_m=0.05, overruns=0, missed_can_cycles=0)))
                w.add_message(tip, log_time=t, publish_time=t, sequence=k, data=codec.encode(TipPose(
                    robot_id="r1", seq=k, t_ns=t, timestamp=Time.from_ns(t), pose=Pose(), depth_m=0.05,
                    target_depth_m=0.06, lateral_error_m=0.0, source="imaging")))
        w.add_metadata("summary", {"messages": str(n), "keys": json.dumps({}), "alarms": "0"})
        w.finish()
    return n


def measure(argv: list[str]) -> tuple[float, float, int]:
    """Wall time (s), peak RSS (MB) and exit code of one child process (its own rusage, os.wait4)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _pid, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    return time.perf_counter() - t0, usage.ru_maxrss / 1024, proc.returncode


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--gb", type=float, default=1.0)
    p.add_argument("--dir", type=Path, default=Path(tempfile.gettempdir()))
    ns = p.parse_args()
    with tempfile.TemporaryDirectory(dir=ns.dir) as tmp:
        path = Path(tmp) / "big.mcap"
        t0 = time.perf_counter()
        n = write(path, ns.gb)
        size = path.stat().st_size
        print(f"wrote {size / 1e9:.2f} GB, {n} messages in {time.perf_counter() - t0:.1f} s; CPU {cpu_model()}")
        baseline = measure([*command("pin-monitor"), "--help"])
        sessions = measure([*command("pin-monitor"), "sessions", tmp])
        info = measure([*command("pin-monitor"), "info", str(path), "--events", "0"])
    print(f"  pin-monitor --help (the interpreter and imports alone): peak RSS {baseline[1]:.0f} MB")
    print(f"  pin-monitor sessions DIR: {sessions[0]:.2f} s, peak RSS {sessions[1]:.0f} MB, exit {sessions[2]}")
    print(f"  pin-monitor info FILE (CRCs checked): {info[0]:.1f} s, peak RSS {info[1]:.0f} MB, exit {info[2]}")


if __name__ == "__main__":
    main()
