"""``pin-monitor``: record and view sessions, send operator commands, inspect recordings.

    pin-monitor [record] --robot r1|'*' --out DIR     record (MCAP) + view (.rrd); 'a' or space aborts
    pin-monitor abort --robot r1                      one-shot abort, prints the acknowledgement
    pin-monitor command arm|insert|reset --robot r1 [--depth-mm 60] [--wait-state TARGET_REACHED]
                       [--wait-ready-s 5]             arm/insert: again while the device is not ready
    pin-monitor info SESSION.mcap [--json] [--json-out F]
                                                      duration, counts per key, gaps, events, tip error
    pin-monitor replay SESSION.mcap [--rate 1] [--loop] [--topics G] [--exclude G] [--start-offset S]
                       [--robot NEW_ID] | --to-rrd OUT.rrd
    pin-monitor recover BROKEN.mcap --out FIXED.mcap  salvage a session whose writer was killed
    pin-monitor sessions DIR [--json]                 a station's recordings: state, error, alarms, status
    pin-monitor report SESSION.mcap|DIR [--out FILE.html] [--tolerance-mm 1]
                                                      one self-contained HTML report (a table for a DIR)
    pin-monitor pki init DIR --robot r1 --station s1 [--observer o1] [--imager r1] [--edge h1=r1]
                                                      a site's identities (and edge routers)
    pin-monitor pki add|renew|revoke DIR ...          enrol, re-issue or remove identities later
    pin-monitor router --zenoh-config DIR/router.json5  the site's Zenoh router with its access control
    pin-monitor igtl --robot r1 [--port 18944] [--registration FILE] [--polydata]
                                                      3D Slicer bridge (OpenIGTLink on 127.0.0.1)

Exit codes: 0 done; 1 command refused or wait ended in ABORTED/FAULT; 2 bad arguments;
3 no acknowledgement / device not reachable / unreadable or damaged file; 4 the recording could not
start or failed (full disk, I/O error, budget), the file and the cause on stderr; 5 `recover` salvaged
a partial file (damaged chunks skipped, each listed).
"""

from __future__ import annotations

import argparse
import faulthandler
import json
import logging
import os
import socket
import sys
import threading
import time
import uuid
from datetime import UTC, datetime
from pathlib import Path

logger = logging.getLogger("monitor")

#: A recording's close that takes longer than this dumps every thread's stack to stderr (its steps are
#: bounded to a few seconds: monitor.station.CLOSE_STEP_S).
_CLOSE_REPORT_S = 8.0

SUBCOMMANDS = ("record", "abort", "command", "info", "replay", "recover", "sessions", "pki", "router", "igtl",
               "report")


_STATION_HELP = ("this station's id (default: the name in its --zenoh-config certificate, else st-<host>); "
                 "the device follows the station that armed it, by the token its recorder holds")


def _parser() -> argparse.ArgumentParser:
    from protocol import transport

    p = argparse.ArgumentParser(prog="pin-monitor", description="PIN monitoring station.")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    sub = p.add_subparsers(dest="command", required=True)

    rec = sub.add_parser("record", help="record and view a session (the default)")
    rec.add_argument("--robot", default="*", help="robot id, or * for every robot (default)")
    rec.add_argument("--out", type=Path, help="session folder (default: ./pin-session-YYYYmmdd-HHMMSS)")
    rec.add_argument("--no-rrd", action="store_true", help="record MCAP only, no Rerun view")
    rec.add_argument("--no-foxglove", action="store_true",
                     help="leave Foxglove's scene, transforms and log out of the MCAP (and the live server)")
    rec.add_argument("--foxglove-port", type=int, metavar="PORT",
                     help="serve the session's channels live to Foxglove (ws://HOST:PORT, read-only)")
    rec.add_argument("--foxglove-host", default="127.0.0.1",
                     help="the live Foxglove server's address (default 127.0.0.1; any other needs TLS)")
    rec.add_argument("--foxglove-tls-cert", type=Path, help="PEM certificate of the live Foxglove server")
    rec.add_argument("--foxglove-tls-key", type=Path, help="PEM key of the live Foxglove server")
    rec.add_argument("--view-rate-hz", type=float, default=30.0, help="the view's plots, rows per robot per second")
    rec.add_argument("--view-3d-rate-hz", type=float,
                     help="the 3D scene (needle, tip, force, plan), frames per robot per second, in the view and "
                          "in the Foxglove channels (default: --view-rate-hz for one robot, at most 15 with --robot "
                          "'*'; the plots keep every row)")
    rec.add_argument("--intake-rt-priority", type=int, default=0, metavar="PRIO",
                     help="SCHED_FIFO priority of the thread that takes the samples off Zenoh and stamps their "
                          "arrival, where permitted (default 0: normal scheduling; a fleet station on its own "
                          "host may want 10, but it preempts every ordinary process on the host, the Slicer "
                          "bridge included)")
    rec.add_argument("--gil-switch-interval-ms", type=float, default=1.0,
                     help="the longest the station's intake waits for the GIL while the recorder writes (Python's "
                          "default is 5 ms; each wait is latency of every sample behind it)")
    rec.add_argument("--note", default="", help="operator note stored in the session metadata")
    rec.add_argument("--station", help=_STATION_HELP)
    rec.add_argument("--duration-s", type=float, help="stop by itself after this long")
    rec.add_argument("--stale-ms", type=float, default=500.0, help="alarm when no tip pose arrives for this long")
    rec.add_argument("--split-mb", type=float, help="start a new session-NNN.mcap at this size")
    rec.add_argument("--split-s", type=float, help="start a new session-NNN.mcap after this long")
    rec.add_argument("--stop-drain-s", type=float, default=5.0,
                     help="on stop, write a backlog for at most this long, then record the rest as gaps and "
                          "finish the file (default 5)")
    rec.add_argument("--fsync-s", type=float, default=1.0,
                     help="fsync the recording at least this often (default 1; 0: leave it to the OS)")
    rec.add_argument("--min-free-mb", type=float, default=200.0,
                     help="refuse to start with less free space in --out (default 200: 30 min of one robot)")
    rec.add_argument("--max-session-mb", type=float, default=4000.0,
                     help="the session's disk budget: past it the recording fails, as on a full disk")
    live = rec.add_mutually_exclusive_group()
    live.add_argument("--spawn", action="store_true", help="also show the session in a native Rerun viewer")
    live.add_argument("--serve-web", type=int, metavar="PORT",
                      help="also serve the web viewer on http://127.0.0.1:PORT (bound to loopback only)")
    transport.add_zenoh_arguments(rec)

    ab = sub.add_parser("abort", help="send abort to one robot (or '*': every live one) and print each ack")
    ab.add_argument("--robot", required=True, help="a robot id, or '*' for every robot whose device is alive")
    ab.add_argument("--timeout-s", type=float, default=1.0, help="wait this long for the acknowledgement")
    ab.add_argument("--station", help=_STATION_HELP)
    ab.add_argument("--device-timeout-s", type=float, default=2.0, help="wait this long for the device to be up")
    transport.add_zenoh_arguments(ab)

    cmd = sub.add_parser("command", help="send arm, insert or reset to one robot")
    cmd.add_argument("kind", choices=("arm", "insert", "reset", "abort"))
    cmd.add_argument("--robot", required=True)
    cmd.add_argument("--depth-mm", type=float, help="target depth for insert")
    cmd.add_argument("--target-mm", type=float, nargs=2, metavar=("X", "Y"),
                     help="insert: the planned target's lateral position in the template frame (default 0 0)")
    cmd.add_argument("--station", help=_STATION_HELP)
    cmd.add_argument("--wait-state", help="after the ack, wait until the device reports this state")
    cmd.add_argument("--wait-timeout-s", type=float, default=60.0)
    cmd.add_argument("--timeout-s", type=float, default=1.0)
    cmd.add_argument("--device-timeout-s", type=float, default=5.0, help="wait this long for the device to be up")
    cmd.add_argument("--wait-ready-s", type=float, default=0.0,
                     help="arm or insert: while the device refuses it as not ready (its start interlock), send it "
                     "again every 0.2 s for up to this long (default 0: once)")
    transport.add_zenoh_arguments(cmd)

    rp = sub.add_parser("replay", help="republish a session on Zenoh with its timing (never commands)")
    rp.add_argument("file", type=Path)
    rp.add_argument("--rate", type=float, default=1.0, help="pace vs recorded (0: as fast as possible)")
    rp.add_argument("--loop", action="store_true")
    rp.add_argument("--topics", action="append", default=[], metavar="GLOB", help="only these keys (repeatable)")
    rp.add_argument("--exclude", action="append", default=[], metavar="GLOB", help="not these keys (repeatable)")
    rp.add_argument("--start-offset", type=float, default=0.0, metavar="S", help="skip the first S seconds")
    rp.add_argument("--robot", help="publish as this robot id (keys and payloads)")
    rp.add_argument("--to-rrd", type=Path, metavar="OUT.rrd", help="convert to a Rerun recording instead")
    rp.add_argument("--no-crc", action="store_true", help="skip the chunks' CRC checks (faster)")
    transport.add_zenoh_arguments(rp)

    rc = sub.add_parser("recover", help="salvage a session file whose writer was killed")
    rc.add_argument("file", type=Path)
    rc.add_argument("--out", type=Path, required=True)

    rp_ = sub.add_parser("report", help="a session (or every session in a folder) as a self-contained HTML report")
    rp_.add_argument("path", type=Path, help="a session .mcap, or a folder of sessions")
    rp_.add_argument("--out", type=Path, help="the report (default: beside the session, .html; DIR/index.html)")
    rp_.add_argument("--tolerance-mm", type=float, default=1.0, help="the lateral tip error the outcome is held to")

    ss = sub.add_parser("sessions", help="list a station's recordings from their summaries")
    ss.add_argument("dir", type=Path)
    ss.add_argument("--json", action="store_true")

    pk = sub.add_parser("pki", help="a site's certificates, Zenoh configs and access-control policy")
    pk_sub = pk.add_subparsers(dest="pki_command", required=True)
    for name, what in (("init", "create a site's PKI in DIR"), ("add", "enrol more identities in DIR")):
        a = pk_sub.add_parser(name, help=what)
        a.add_argument("dir", type=Path)
        a.add_argument("--robot", action="append", default=[], help="a device.R identity (repeatable)")
        a.add_argument("--station", action="append", default=[], help="a station.S identity: it may command")
        a.add_argument("--observer", action="append", default=[], help="an observer.O identity: read-only")
        a.add_argument("--imager", action="append", default=[], help="an imager.R identity: R's tip fixes")
        a.add_argument("--edge", action="append", default=[], metavar="EDGE=ROBOT[,ROBOT...]",
                       help="an edge router router.EDGE on those robots' PC, joined to the site router; their "
                            "devices and imagers connect to it (repeatable)")
        a.add_argument("--days", type=int, default=365, help="certificate validity (default 365)")
        if name == "init":
            a.add_argument("--endpoint", action="append", default=[], metavar="tls/HOST:PORT",
                           help="where the router listens and the clients connect (default tls/127.0.0.1:7447)")
            a.add_argument("--router-host", action="append", default=[], metavar="HOST",
                           help="another IP or name clients reach the router by (into its certificate)")
            a.add_argument("--ca-cert", type=Path, help="use the site's existing CA certificate ...")
            a.add_argument("--ca-key", type=Path, help="... and its key, instead of a new CA")
    for name, what in (("renew", "re-issue an identity's certificate"), ("revoke", "remove an identity")):
        a = pk_sub.add_parser(name, help=what)
        a.add_argument("dir", type=Path)
        a.add_argument("identity", help="e.g. station.s1")
        if name == "renew":
            a.add_argument("--days", type=int, default=365)

    ig = sub.add_parser("igtl", help="bridge one robot's telemetry to 3D Slicer over OpenIGTLink")
    ig.add_argument("--robot", required=True)
    ig.add_argument("--port", type=int, default=18944, help="OpenIGTLink port on 127.0.0.1 (Slicer's default 18944)")
    ig.add_argument("--registration", type=Path, metavar="FILE",
                    help="template-to-RAS 4x4 in mm: JSON {\"template_to_ras\": [[...]...]} or 4 text rows "
                         "(default identity)")
    ig.add_argument("--rate-hz", type=float, default=30.0, help="pose messages per second (at most 60)")
    ig.add_argument("--polydata", action="store_true", help="also send the needle's drawn shape as POLYDATA")
    ig.add_argument("--station", help=_STATION_HELP)
    transport.add_zenoh_arguments(ig)

    rt = sub.add_parser("router", help="run the site's Zenoh router (its access control from the config file)")
    transport.add_zenoh_arguments(rt)

    info = sub.add_parser("info", help="summarise a session file")
    info.add_argument("file", type=Path)
    info.add_argument("--json", action="store_true")
    info.add_argument("--json-out", type=Path, metavar="PATH",
                      help="also write the summary as JSON (what --json prints) to PATH; the text is printed")
    info.add_argument("--events", type=int, default=30, help="how many events to list (0: none)")
    info.add_argument("--no-crc", action="store_true", help="skip the chunks' CRC checks (faster)")
    return p


def _session(ns: argparse.Namespace):  # noqa: ANN202 - zenoh is imported lazily
    import zenoh

    from protocol import transport
    from protocol.errors import TransportError

    zargs = transport.zenoh_args_from(ns)
    try:
        conf = transport.build_config(zenoh.Config, zargs)
    except zenoh.ZError as exc:
        raise TransportError(f"zenoh config {zargs.config_file}: {exc}") from exc
    logger.info("%s", transport.describe(zargs))
    return zenoh.open(conf)


def _station_id(ns: argparse.Namespace) -> str:
    """This station's id: ``--station``, else the name in its certificate (``station.s1`` -> ``s1``, from
    ``--zenoh-config``), else one made from the host name. Its recorder's liveliness token and its
    commands carry it, so ``record`` and ``command`` on one console must agree on it."""
    from protocol import keys

    if ns.station:
        return keys.check_robot_id(ns.station)
    if ns.zenoh_config:
        from monitor.pki import identity_of_config

        identity = identity_of_config(Path(ns.zenoh_config))
        if identity is not None:
            return identity.name
    host = "".join(c if c.isalnum() or c in "-_" else "-" for c in socket.gethostname())[:40]
    return f"st-{host}"


def _versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": sys.version.split()[0]}
    for dist in ("pin-mpc", "eclipse-zenoh", "mcap", "rerun-sdk", "pydantic"):
        try:
            out[dist] = version(dist)
        except PackageNotFoundError:
            out[dist] = "?"
    return out


def _keyboard(station, stop: threading.Event) -> None:  # noqa: ANN001
    """Space aborts every watched robot; 'a' the focused one (every one when none is); Tab or 'f'
    moves the focus to the next robot, then to all. Runs only when stdin is a terminal."""
    import termios
    import tty

    fd = sys.stdin.fileno()
    saved = termios.tcgetattr(fd)
    tty.setcbreak(fd)
    try:
        while not stop.is_set():
            ch = os.read(fd, 1)
            if not ch:
                return
            if ch in (b"\t", b"f", b"F"):
                focus = station.cycle_focus()
                print(f"\nfocus: {focus or 'every robot'}", file=sys.stderr, flush=True)
                continue
            if ch in (b"a", b"A", b" "):
                who = "every robot" if ch == b" " or station.focus is None else station.focus
                print(f"\nABORT requested from the keyboard: {who}", file=sys.stderr, flush=True)
                results = station.abort_all() if ch == b" " else station.abort_focused()
                if not results:
                    print("  no device online to abort", file=sys.stderr, flush=True)
                for r in results:
                    print(f"  {r.describe()}", file=sys.stderr, flush=True)
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)


#: The 3D scene's default rate per robot in a fleet view (``--robot '*'``): at 8 robots its 3D logs were
#: two thirds of the view's work, and the view's process 39 % of a core at 30 Hz (bench.fleet).
FLEET_SCENE_RATE_HZ = 15.0


def _scene_rate_hz(ns: argparse.Namespace) -> float:
    if ns.view_3d_rate_hz is not None:
        return float(ns.view_3d_rate_hz)
    return min(ns.view_rate_hz, FLEET_SCENE_RATE_HZ) if ns.robot == "*" else float(ns.view_rate_hz)


def _record_checks(ns: argparse.Namespace, out: Path) -> str | None:
    """Why this recording may not start (None: it may): its options, and the space left."""
    import shutil

    if ns.split_mb is not None and ns.split_mb < 0.1:
        return f"--split-mb {ns.split_mb}: at least 0.1"
    if ns.split_s is not None and ns.split_s < 1.0:
        return f"--split-s {ns.split_s}: at least 1"
    if ns.fsync_s < 0 or ns.min_free_mb < 0 or (ns.max_session_mb is not None and ns.max_session_mb <= 0):
        return "--fsync-s and --min-free-mb must be >= 0, --max-session-mb > 0"
    if not 0.0 <= ns.stop_drain_s <= 600.0:
        return f"--stop-drain-s {ns.stop_drain_s:g}: from 0 to 600"
    if not (0.0 < ns.view_rate_hz <= 500.0 and 0.0 < _scene_rate_hz(ns) <= 500.0):
        return "--view-rate-hz and --view-3d-rate-hz: above 0, at most 500"
    if not 0 <= ns.intake_rt_priority <= 99:
        return f"--intake-rt-priority {ns.intake_rt_priority}: from 0 to 99"
    if not 0.05 <= ns.gil_switch_interval_ms <= 5.0:
        return f"--gil-switch-interval-ms {ns.gil_switch_interval_ms:g}: from 0.05 to 5"
    try:
        out.mkdir(parents=True, exist_ok=True)
        free_mb = shutil.disk_usage(out).free / 1e6
    except OSError as exc:
        return f"cannot record into {out}: {exc.strerror or exc}"
    if free_mb < ns.min_free_mb:
        return (f"{out}: {free_mb:.1f} MB free, below --min-free-mb {ns.min_free_mb:g} (a session takes about "
                f"0.1 MB/s per robot at 500 Hz: 30 minutes need about 200 MB)")
    return None


def _record(ns: argparse.Namespace, stop: threading.Event) -> int:
    from monitor.errors import MonitorError, RecordingError
    from monitor.station import Station

    out = ns.out or Path.cwd() / datetime.now().strftime("pin-session-%Y%m%d-%H%M%S")
    refusal = _record_checks(ns, out)
    if refusal is not None:
        print(f"pin-monitor record: {refusal}", file=sys.stderr)
        return 4
    monitor_id = _station_id(ns)
    metadata = {
        "session_id": uuid.uuid4().hex, "monitor_id": monitor_id, "robots": ns.robot,
        "started_utc": datetime.now(UTC).isoformat(), "hostname": socket.gethostname(),
        "note": ns.note, "argv": json.dumps(sys.argv), "versions": json.dumps(_versions()),
    }
    web = fox = None
    if ns.foxglove_port is not None:
        from monitor.foxglove_live import FoxgloveLive

        try:
            fox = FoxgloveLive(host=ns.foxglove_host, port=ns.foxglove_port, tls_cert=ns.foxglove_tls_cert,
                               tls_key=ns.foxglove_tls_key)
        except MonitorError as exc:
            print(f"pin-monitor record: {exc}", file=sys.stderr)
            return 2
        print(f"pin-monitor: Foxglove live on {fox.url}", file=sys.stderr, flush=True)
    live = "spawn" if ns.spawn else None
    if ns.serve_web is not None:
        from monitor.webviewer import WebViewer

        web = WebViewer(web_port=ns.serve_web).start()
        live = web.grpc_url
        print(f"pin-monitor: web viewer on {web.url}", file=sys.stderr, flush=True)
    sys.setswitchinterval(ns.gil_switch_interval_ms / 1e3)
    # A full collection of this heap (zenoh, rerun, pydantic, numpy: ~75k objects) holds every thread
    # for ~30 ms, and at a fleet's 20k messages a second CPython starts one every few seconds: the
    # start-up heap is frozen out of its sight and the young generations are collected once a second.
    from protocol.runtime import CollectorPacing

    gc_pacing = CollectorPacing(every_s=1.0)
    with _session(ns) as session:
        try:
            station = Station(session, robot=ns.robot, out_dir=out, monitor_id=monitor_id, metadata=metadata,
                              rrd=not ns.no_rrd, view_rate_hz=ns.view_rate_hz, stale_after_s=ns.stale_ms / 1e3,
                              split_bytes=int(ns.split_mb * 1e6) if ns.split_mb is not None else None,
                              split_s=ns.split_s, live=live, fsync_period_s=ns.fsync_s or None,
                              max_bytes=int(ns.max_session_mb * 1e6) if ns.max_session_mb else None,
                              foxglove=not ns.no_foxglove, channel_sink=fox.submit if fox else None,
                              gc_pacing=gc_pacing, intake_priority=ns.intake_rt_priority or None,
                              view_scene_rate_hz=_scene_rate_hz(ns), stop_drain_s=ns.stop_drain_s).start()
            gc_pacing.freeze()
        except (RecordingError, OSError) as exc:
            print(f"pin-monitor record: cannot record into {out}: {exc}", file=sys.stderr)
            if web is not None:
                web.close()
            if fox is not None:
                fox.close()
            return 4
        hint = (" - space ABORTS every robot, 'a' the focused one, Tab moves the focus" if sys.stdin.isatty() else "")
        print(f"pin-monitor: recording {ns.robot} into {station.recorder.path}{hint}", file=sys.stderr, flush=True)
        if sys.stdin.isatty():
            threading.Thread(target=_keyboard, args=(station, stop), name="keyboard", daemon=True).start()
        deadline = time.monotonic() + ns.duration_s if ns.duration_s else None
        while not stop.wait(0.1):
            if station.failed.is_set() or (deadline is not None and time.monotonic() > deadline):
                break
        # Closing is bounded (Station.close); should it still take this long, every thread's stack goes
        # to the log, so that a hang is a traceback to read, not a process killed in silence.
        faulthandler.dump_traceback_later(_CLOSE_REPORT_S)
        summary = station.close()
    faulthandler.cancel_dump_traceback_later()
    if web is not None:
        web.close()
    if fox is not None:
        fox.close()
    gaps = sum(s.gaps for s in summary.per_key.values())
    rejects = sum(summary.rejects.values())
    viewer = station.viewer
    view = f"; the view dropped {viewer.dropped} messages and {viewer.notes_dropped} notes" if viewer else ""
    at_stop = f", {summary.dropped_at_stop} still queued at the stop" if summary.dropped_at_stop else ""
    print(f"pin-monitor: {summary.messages} messages on {len(summary.per_key)} keys, {gaps} missing by sequence "
          f"({summary.dropped - summary.dropped_at_stop} dropped at the recorder's bound{at_stop}), {rejects} "
          f"rejected -> {summary.path}{view}",
          file=sys.stderr, flush=True)
    if station.failed.is_set():
        print(f"pin-monitor: RECORDING FAILED: {station.failure}; what was flushed is in {summary.path} "
              f"(`pin-monitor recover` salvages it if it has no index)", file=sys.stderr, flush=True)
        return 4
    return 0


def _command(ns: argparse.Namespace, kind_name: str, stop: threading.Event) -> int:
    from monitor.operator import Operator
    from protocol import keys
    from protocol.codec import Decoder
    from protocol.messages import CommandKind, DeviceStatus

    kind = CommandKind(kind_name)
    if getattr(ns, "wait_ready_s", 0.0) < 0.0:
        print("pin-monitor: --wait-ready-s must be 0 or more", file=sys.stderr)
        return 2
    if ns.robot == "*":
        if kind is not CommandKind.ABORT:
            print("pin-monitor: only abort goes to every robot (--robot '*')", file=sys.stderr)
            return 2
        return _abort_every_robot(ns)
    depth_m = ns.depth_mm / 1e3 if getattr(ns, "depth_mm", None) is not None else None
    if kind is CommandKind.INSERT and depth_m is None:
        print("pin-monitor: insert needs --depth-mm", file=sys.stderr)
        return 2
    with _session(ns) as session:
        states: list[DeviceStatus] = []
        decoder = Decoder()
        state_key = keys.topic_key(ns.robot, keys.Topic.STATE)
        wait_state = getattr(ns, "wait_state", None)
        sub = None
        if wait_state:
            def on_state(sample) -> None:  # noqa: ANN001
                msg = decoder.decode(state_key, DeviceStatus, sample.payload.to_bytes())
                if msg is not None:
                    states.append(msg)
            sub = session.declare_subscriber(state_key, on_state)
        op = Operator(session, issuer=_station_id(ns), timeout_s=ns.timeout_s)
        if not op.wait_for_device(ns.robot, timeout_s=ns.device_timeout_s):
            print(f"pin-monitor: device {ns.robot} not reachable (no command queryable)", file=sys.stderr)
            if kind is not CommandKind.ABORT:
                return 3
        lateral = tuple(v / 1e3 for v in ns.target_mm) if getattr(ns, "target_mm", None) else None
        result = op.send_ready(
            ns.robot, kind, wait_ready_s=getattr(ns, "wait_ready_s", 0.0), target_depth_m=depth_m,
            target_lateral_m=lateral, stop=stop,
            on_refused=lambda r: print(f"{r.describe()}; sending it again", file=sys.stderr, flush=True))
        print(result.describe(), flush=True)
        if result.ack is None:
            return 3
        if not result.ack.accepted:
            return 1
        if wait_state:
            deadline = time.monotonic() + ns.wait_timeout_s
            while time.monotonic() < deadline:
                if stop.is_set():
                    print(f"pin-monitor: interrupted while waiting for {wait_state}", file=sys.stderr)
                    return 130
                if states:
                    last = states[-1].state.value
                    if last == wait_state:
                        print(f"{ns.robot}: {last}", flush=True)
                        return 0
                    if last in ("ABORTED", "FAULT"):
                        print(f"{ns.robot}: {last} ({states[-1].reason})", flush=True)
                        return 1
                time.sleep(0.02)
            print(f"pin-monitor: {ns.robot} did not reach {wait_state} within {ns.wait_timeout_s} s", file=sys.stderr)
            return 3
        if sub is not None:
            sub.undeclare()
        op.close()
    return 0


def _abort_every_robot(ns: argparse.Namespace) -> int:
    """Abort every robot whose device is alive, each confirmed by its own acknowledgement (one line
    each); 0 only when every one acknowledged ABORTED."""
    from monitor.operator import Operator
    from protocol import keys
    from protocol.messages import CommandKind

    with _session(ns) as session:
        deadline = time.monotonic() + ns.device_timeout_s
        robots: set[str] = set()
        while not robots and time.monotonic() < deadline:
            robots = {str(r.ok.key_expr).split("/")[1] for r in session.liveliness().get(
                keys.devices_alive_selector("*"), timeout=min(1.0, ns.device_timeout_s)) if r.ok is not None}
        if not robots:
            print("pin-monitor: no device is alive to abort", file=sys.stderr)
            return 3
        op = Operator(session, issuer=_station_id(ns), timeout_s=ns.timeout_s)
        results = [op.send(robot, CommandKind.ABORT) for robot in sorted(robots)]
        op.close()
    for result in results:
        print(result.describe(), flush=True)
    confirmed = sum(1 for r in results if r.ack is not None and r.ack.accepted)
    print(f"aborted {confirmed} of {len(results)} robots (each confirmed by its own acknowledgement)", flush=True)
    return 0 if confirmed == len(results) else 3


def _info(ns: argparse.Namespace) -> int:
    from monitor.errors import RecordingError
    from monitor.info import format_session, read_session

    try:
        info = read_session(ns.file, validate_crcs=not ns.no_crc)
    except RecordingError as exc:
        print(f"pin-monitor: {exc}", file=sys.stderr)
        return 3
    if ns.json_out is not None:
        try:
            ns.json_out.write_text(json.dumps(info.as_dict(), indent=2))
        except OSError as exc:
            print(f"pin-monitor: cannot write the summary to {ns.json_out}: {exc}", file=sys.stderr)
            return 3
    print(json.dumps(info.as_dict(), indent=2) if ns.json else format_session(info, max_events=ns.events))
    return 0


def _replay(ns: argparse.Namespace, stop: threading.Event) -> int:
    from monitor.errors import RecordingError

    try:
        if ns.to_rrd is not None:
            from monitor.convert import mcap_to_rrd

            written = mcap_to_rrd(ns.file, ns.to_rrd)
            print(f"wrote {ns.to_rrd}: " + ", ".join(f"{k} {v}" for k, v in written.items()))
            return 0
        from monitor.replay import replay

        if ns.rate < 0:
            print("pin-monitor: --rate must be >= 0", file=sys.stderr)
            return 2
        with _session(ns) as session:
            report = replay(session, ns.file, rate=ns.rate, loop=ns.loop, topics=ns.topics, exclude=ns.exclude,
                            start_offset_s=ns.start_offset, robot=ns.robot, stop=stop,
                            validate_crcs=not ns.no_crc)
        print(report.describe(), flush=True)
        return 0
    except RecordingError as exc:
        print(f"pin-monitor: {exc}", file=sys.stderr)
        return 3


def _recover(ns: argparse.Namespace) -> int:
    from monitor.errors import RecordingError
    from monitor.recover import recover

    try:
        report = recover(ns.file, ns.out)
    except RecordingError as exc:
        print(f"pin-monitor: {exc}", file=sys.stderr)
        return 3
    print(report.describe())
    return 5 if report.partial else 0


def _report(ns: argparse.Namespace) -> int:
    from monitor.errors import RecordingError
    from monitor.report import write_index, write_report

    if not ns.tolerance_mm > 0:
        print(f"pin-monitor report: --tolerance-mm {ns.tolerance_mm}: must be > 0", file=sys.stderr)
        return 2
    try:
        if ns.path.is_dir():
            out = write_index(ns.path, ns.out, tolerance_mm=ns.tolerance_mm)
        else:
            out = write_report(ns.path, ns.out, tolerance_mm=ns.tolerance_mm)
    except RecordingError as exc:
        print(f"pin-monitor report: {exc}", file=sys.stderr)
        return 3
    print(out)
    return 0


def _sessions(ns: argparse.Namespace) -> int:
    from monitor.sessions import format_rows, list_sessions

    if not ns.dir.is_dir():
        print(f"pin-monitor sessions: {ns.dir} is not a folder", file=sys.stderr)
        return 2
    rows = list_sessions(ns.dir)
    print(json.dumps([r.as_dict() for r in rows], indent=2) if ns.json else format_rows(rows, ns.dir))
    return 0


def _pki(ns: argparse.Namespace) -> int:
    from monitor import pki

    try:
        if ns.pki_command in ("init", "add"):
            ids = pki.identities_from(robots=ns.robot, stations=ns.station, observers=ns.observer, imagers=ns.imager)
            edges = pki.parse_edges(ns.edge)
            if ns.pki_command == "init":
                site = pki.init(ns.dir, ids, endpoints=ns.endpoint or [pki.DEFAULT_ENDPOINT],
                                router_hosts=ns.router_host, ca_cert=ns.ca_cert, ca_key=ns.ca_key, days=ns.days,
                                edges=edges)
                new = sorted(site.identities)
            else:
                site = pki.Site.load(ns.dir)
                new = pki.add(site, ids, days=ns.days, edges=edges)
                if new:
                    print("restart the router to load the new policy (zenoh#2169)")
        else:
            site = pki.Site.load(ns.dir)
            ident = pki.Identity.parse(ns.identity)
            if ns.pki_command == "renew":
                pki.renew(site, ident, days=ns.days)
            else:
                pki.revoke(site, ident)
                print(f"revoked {ident.common_name}: restart the router to apply it (zenoh#2169)")
            new = [ident]
    except (pki.PkiError, OSError) as exc:
        print(f"pin-monitor pki: {exc}", file=sys.stderr)
        return 2
    for ident in new:
        cfg = "router.json5" if ident == pki.Identity("router") else f"{ident.common_name}.json5"
        print(f"{ns.pki_command} {ident.common_name}: {ns.dir / (ident.common_name + '.pem')}, {ns.dir / cfg}")
    return 0


def _igtl(ns: argparse.Namespace, stop: threading.Event) -> int:
    """The Slicer bridge. A PlannedTarget from Slicer is shown; only the operator's "y" on this console
    (a terminal) sends it, as an insert through the station's command path."""
    from monitor.errors import MonitorError
    from monitor.igtl import IgtlBridge, Proposal, load_registration
    from monitor.operator import Operator
    from protocol import keys
    from protocol.codec import Decoder
    from protocol.messages import CommandKind, DeviceStatus, TipPose

    interactive = sys.stdin.isatty()

    def announce(p: Proposal) -> None:
        how = ("type y and Enter to insert to it (the device must be ARMED)" if interactive else
               f"no console here to confirm it: `pin-monitor command insert --robot {ns.robot} --depth-mm "
               f"{p.depth_m * 1e3:.2f} --target-mm {p.x_m * 1e3:.2f} {p.y_m * 1e3:.2f}` sends it")
        print(f"\nSlicer proposes a target: {p.describe()}; {how}", file=sys.stderr, flush=True)

    try:
        keys.check_robot_id(ns.robot)
        bridge = IgtlBridge(robot=ns.robot, port=ns.port, registration=load_registration(ns.registration),
                            rate_hz=ns.rate_hz, polydata=ns.polydata, on_proposal=announce)
    except (MonitorError, ValueError) as exc:
        print(f"pin-monitor igtl: {exc}", file=sys.stderr)
        return 2
    decoder = Decoder()
    tip_key, state_key = keys.topic_key(ns.robot, keys.Topic.TIP_POSE), keys.topic_key(ns.robot, keys.Topic.STATE)

    def on_tip(sample) -> None:  # noqa: ANN001
        if not bridge.pose_wanted():
            return  # decimated before decoding: most of the 500 Hz is not sent
        msg = decoder.decode(tip_key, TipPose, sample.payload.to_bytes())
        if msg is not None:
            bridge.on_tip_pose(msg)

    def on_state(sample) -> None:  # noqa: ANN001
        msg = decoder.decode(state_key, DeviceStatus, sample.payload.to_bytes())
        if msg is not None:
            bridge.on_state(msg)

    with _session(ns) as session:
        subs = [session.declare_subscriber(tip_key, on_tip), session.declare_subscriber(state_key, on_state)]
        bridge.start()
        op = Operator(session, issuer=_station_id(ns)) if interactive else None
        print(f"pin-monitor igtl: OpenIGTLink on 127.0.0.1:{bridge.server.port} for {ns.robot}"
              + (" - Slicer's PlannedTarget is confirmed here with y" if interactive else ""),
              file=sys.stderr, flush=True)

        def console() -> None:
            for line in sys.stdin:
                if line.strip().lower() not in ("y", "yes") or op is None:
                    continue
                proposal, why = bridge.confirmable()
                if proposal is None:
                    print(f"not sent: {why}", file=sys.stderr, flush=True)
                    continue
                result = op.send(ns.robot, CommandKind.INSERT, target_depth_m=proposal.depth_m,
                                 target_lateral_m=(proposal.x_m, proposal.y_m))
                print(result.describe(), file=sys.stderr, flush=True)
                if result.ok:
                    bridge.proposal = None  # sent once; a new proposal needs a new confirmation

        if interactive:
            threading.Thread(target=console, name="igtl-console", daemon=True).start()
        while not stop.wait(0.2):
            pass
        for sub in subs:
            sub.undeclare()
        bridge.close()
        if op is not None:
            op.close()
    rejected = sum(decoder.rejects().values())
    print(f"pin-monitor igtl: sent {dict(bridge.sent)}; {bridge.server.rejected} OpenIGTLink message(s) "
          f"refused, {bridge.ignored} ignored (not a PlannedTarget), {bridge.refused_proposals} proposal(s) refused, "
          f"{rejected} telemetry payload(s) rejected",
          file=sys.stderr, flush=True)
    return 0


def _router(ns: argparse.Namespace, stop: threading.Event) -> int:
    if ns.zenoh_config is None and not ns.listen:
        print("pin-monitor router: needs --zenoh-config FILE (a site's router.json5) or --listen ENDPOINT",
              file=sys.stderr)
        return 2
    ns.mode = ns.mode or "router"
    with _session(ns) as session:
        print(f"pin-monitor router: up ({session.zid()})", file=sys.stderr, flush=True)
        while not stop.wait(0.2):
            pass
    return 0


def main(argv: list[str] | None = None) -> int:
    from protocol.runtime import stop_on_signals

    stop = threading.Event()
    stop_on_signals(stop)
    args = list(sys.argv[1:] if argv is None else argv)
    if not any(a in SUBCOMMANDS for a in args) and "-h" not in args and "--help" not in args:
        args.insert(0, "record")  # `pin-monitor --robot r1` records
    ns = _parser().parse_args(args)
    from protocol.errors import TransportError

    logging.basicConfig(level=ns.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    try:
        if ns.command == "record":
            return _record(ns, stop)
        if ns.command == "abort":
            return _command(ns, "abort", stop)
        if ns.command == "command":
            return _command(ns, ns.kind, stop)
        if ns.command == "replay":
            return _replay(ns, stop)
        if ns.command == "recover":
            return _recover(ns)
        if ns.command == "pki":
            return _pki(ns)
        if ns.command == "sessions":
            return _sessions(ns)
        if ns.command == "router":
            return _router(ns, stop)
        if ns.command == "igtl":
            return _igtl(ns, stop)
        if ns.command == "report":
            return _report(ns)
        return _info(ns)
    except ValueError as exc:  # bad Zenoh flags
        print(f"pin-monitor: {exc}", file=sys.stderr)
        return 2
    except TransportError as exc:  # an unreadable --zenoh-config
        print(f"pin-monitor: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # zenoh.ZError is only importable once zenoh is: match it by name
        if type(exc).__name__ != "ZError":
            raise
        print(f"pin-monitor: cannot reach the Zenoh network: {exc}", file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(main())
