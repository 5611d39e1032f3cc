"""The live Rerun view's resident memory over a long session, with and without Rerun's .rrd footer.

    python -m bench.view_memory [--session SESSION.mcap] [--minutes 5] [--speed 4] [--footer]

Feeds a recorded session's messages (default: a new ``pin-sim demo``'s) to the station's view,
:class:`monitor.viewer.RerunViewer`, in this process, again and again with their times moved on, at
``--speed`` times the recorded rate, until ``--minutes`` of session time have gone in. After each
pass it prints the process's resident memory (VmRSS), Python's own heap (``tracemalloc``) and the
view's logged and dropped counts; at the end, the growth per minute of session time and per
chunk of the .rrd (read back with Rerun's reader). ``--footer`` writes the .rrd with Rerun's
footer, the chunk index that Rerun builds in memory until the file is closed; without it (the
station's default) the memory should level off once the view reaches its working size.
"""

from __future__ import annotations

import argparse
import gc
import os
import subprocess
import tempfile
import time
import tracemalloc
from pathlib import Path

from bench.stack import command, cpu_model, resident_mb
from monitor.replay import session_records
from monitor.viewer import RerunViewer, read_rrd
from monitor.viewproc import TOPIC_TYPES
from protocol.codec import Decoder
from protocol.messages import Message

_BY_SCHEMA = {cls.SCHEMA: cls for cls in TOPIC_TYPES.values()}


def session_messages(path: Path) -> list[tuple[str, Message]]:
    """Every device and sim message of a recording, decoded, in log-time order."""
    decoder, out = Decoder(), []
    for topic, metadata, _log_ns, data in session_records(path, 0.0):
        cls = _BY_SCHEMA.get(metadata.get("pin_schema", ""))
        msg = decoder.decode(topic, cls, data) if cls is not None else None
        if msg is not None:
            out.append((topic, msg))
    return out


def rrd_chunks(path: Path) -> int:
    """The chunks as written (the store ``read_rrd`` makes by default compacts them)."""
    return len(read_rrd(path, as_written=True))  # type: ignore[arg-type]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--session", type=Path, help="a session.mcap (default: record one with pin-sim demo)")
    p.add_argument("--minutes", type=float, default=5.0, help="session time to feed the view")
    p.add_argument("--speed", type=float, default=4.0, help="times the recorded rate")
    p.add_argument("--footer", action="store_true", help="write the .rrd with Rerun's footer (its chunk index)")
    ns = p.parse_args(argv)
    if ns.minutes <= 0 or ns.speed <= 0:
        p.error("--minutes and --speed must be positive")
    with tempfile.TemporaryDirectory(prefix="pin-view-memory-") as tmp:
        source = ns.session
        if source is None:
            print("recording a session with pin-sim demo ...", flush=True)
            subprocess.run([*command("pin-sim"), "demo", "--out", f"{tmp}/demo"], check=True,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            source = Path(tmp) / "demo" / "session.mcap"
        messages = session_messages(source)
        if len(messages) < 2:
            p.error(f"{source} holds no device messages")
        t0_ns, t1_ns = messages[0][1].t_ns, messages[-1][1].t_ns
        span_ns = t1_ns - t0_ns + 10_000_000
        passes = max(3, round(ns.minutes * 60e9 / span_ns))  # two to warm up, one to measure
        rrd = Path(tmp) / "view.rrd"
        print(f"CPU: {cpu_model()}; {len(messages)} messages over {span_ns / 1e9:.1f} s of session, "
              f"{passes} passes at {ns.speed:g}x; .rrd {'with' if ns.footer else 'without'} Rerun's footer",
              flush=True)
        view = RerunViewer(rrd, recording_id="bench-view-memory", footer=ns.footer)
        tracemalloc.start()
        rss: list[float] = []
        started = time.monotonic()
        for k in range(passes):
            shift, began = k * span_ns, time.monotonic()
            for i, (topic, msg) in enumerate(messages):
                view.submit(topic, msg.model_copy(update={"t_ns": msg.t_ns + shift}))
                if i % 100 == 0:  # paced as the recording was, ``speed`` times faster
                    ahead = began + (msg.t_ns - t0_ns) / 1e9 / ns.speed - time.monotonic()
                    if ahead > 0:
                        time.sleep(ahead)
            gc.collect()
            rss.append(resident_mb(os.getpid()))
            print(f"  pass {k + 1:3d}: {(k + 1) * span_ns / 60e9:5.1f} min of session in "
                  f"{time.monotonic() - started:5.0f} s; resident {rss[-1]:6.1f} MB, Python heap "
                  f"{tracemalloc.get_traced_memory()[0] / 1e6:4.1f} MB; logged {view.logged}, dropped {view.dropped}",
                  flush=True)
        view.close()
        chunks = rrd_chunks(rrd)
    warm = 1  # from the end of the second pass: the view's working size reached (passes >= 3)
    minutes = (passes - 1 - warm) * span_ns / 60e9
    chunks_since = chunks * (passes - 1 - warm) / passes  # the passes log alike
    growth = rss[-1] - rss[warm]
    print(f"resident memory after pass {warm + 1}: {rss[warm]:.1f} MB, at the end {rss[-1]:.1f} MB: "
          f"{growth:+.1f} MB, {growth / minutes:+.2f} MB per minute of session")
    print(f"{chunks} chunks in the .rrd: {growth * 1e3 / chunks_since:+.2f} kB per chunk logged since pass {warm + 1}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
