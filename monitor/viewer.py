"""The live Rerun view of a session, saved as ``.rrd``: what a clinician reads at a glance.

Left, the 3D scene in millimetres: the planned line, the target, the needle (drawn from the tip
pose and heading) and its tip. Right, over device time: lateral tip error (x, y), depth vs target,
the F/T force, tip heading, and the device's events. Logging costs about 0.6 ms per full frame
(middleware.md), so telemetry is decimated to ``rate_hz`` per robot (:class:`ViewGate`); events and
state changes are logged every time, the plots' rows are buffered and sent in columns every
:data:`SERIES_FLUSH_S`, and the target is drawn when it changes. The view runs on its own thread
behind a bounded queue: if it falls behind it drops telemetry (counted), never the recording. The
station runs it in a process of its own (:mod:`monitor.viewproc`).
"""

from __future__ import annotations

import collections
import logging
import math
import os
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from monitor.records import LinkStats, MonitorEvent
from monitor.scene import needle_points_m
from protocol.messages import ControllerStatus, DeviceStatus, Event, Heading, Message, SimTruth, TipPose, Wrench

logger = logging.getLogger(__name__)

#: The plots' rows are sent this often, in columns (the 3D scene and the events at once).
SERIES_FLUSH_S = 0.25
_LEVEL = {"alarm": "ERROR", "state_change": "INFO", "command": "INFO", "info": "DEBUG"}
_STOPPED = ("ABORTED", "FAULT")
#: A robot's presence in the fleet table once its liveliness token is gone: it announced an orderly
#: stop with its drives off (offline), or it did not (LOST: a crash, a hang, a cut link).
OFFLINE, LOST = "offline", "LOST"
#: What a note carries: an alarm's or an event's text, a focus, or a robot's presence or staleness
Note = str | tuple[str, str | bool | None]


def blueprint(focus: str | None = None) -> rrb.Blueprint:
    """The layout: every robot, or only ``focus`` (the fleet table always lists them all)."""
    sub = f"/{focus}" if focus else ""
    who = f" - {focus}" if focus else ""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.TextDocumentView(origin="/fleet", name="Fleet"),
                rrb.Spatial3DView(origin=f"/world{sub}", name=f"Needle (mm){who}"),
                rrb.StateTimelineView(origin=f"/state{sub}", name="Device state"),
                rrb.TextLogView(origin="/events", name="Events and alarms"),
                row_shares=[1, 4, 1, 2],
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin=f"/telemetry/lateral_error_mm{sub}", name=f"Lateral tip error (mm){who}"),
                rrb.TimeSeriesView(origin=f"/telemetry/depth_mm{sub}", name="Depth (mm)"),
                rrb.TimeSeriesView(origin=f"/telemetry/heading_deg{sub}", name="Tip heading (deg)"),
                rrb.TimeSeriesView(origin=f"/telemetry/force_n{sub}", name="Wrench at the needle base (N)"),
                rrb.TimeSeriesView(origin=f"/telemetry/drive_effort{sub}", name="Drives: F_u (N), M_u (N mm)"),
                rrb.TimeSeriesView(origin=f"/telemetry/solve_ms{sub}", name="Controller compute (ms)"),
                rrb.TimeSeriesView(origin=f"/telemetry/latency_ms{sub}", name="Link latency to the station (ms)"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


@dataclass
class FleetRow:
    state: str = "-"
    depth_mm: float | None = None
    lateral_mm: float | None = None
    alarms: int = 0
    latency_p99_ms: float | None = None
    gaps: int = 0
    backlog: int = 0
    not_ready: str | None = None  # what the device's start interlock objects to (DeviceStatus.not_ready)
    presence: str | None = None  # None while its liveliness token is there; else "offline" or "LOST"
    stale: bool = False  # its token is there but its telemetry stopped (the station's STALE alarm)


def fleet_markdown(rows: dict[str, FleetRow], focus: str | None) -> str:
    """The fleet table: one row per robot, the focused one marked."""
    def num(v: float | None, spec: str) -> str:
        return "-" if v is None else format(v, spec)

    lines = ["| robot | state | ready to start | depth (mm) | lateral error (mm) | alarms | link p99 (ms) | gaps "
             "| backlog |",
             "|---|---|---|---|---|---|---|---|---|"]
    for robot in sorted(rows):
        r = rows[robot]
        name = f"**{robot}** (focus)" if robot == focus else robot
        state = f"**{r.state}**" if r.state in _STOPPED else r.state
        ready = "-" if r.state == "-" or r.presence or r.stale else "yes" if r.not_ready is None else \
            "**no**: " + r.not_ready.replace("|", "/")
        if r.presence:  # the token is gone: its last status is history, not the robot's state
            state = f"**{r.presence}** (last {r.state})" if r.presence == LOST else f"{r.presence} (last {r.state})"
        elif r.stale:
            state = f"**STALE** (last {r.state})"
        lines.append(f"| {name} | {state} | {ready} | {num(r.depth_mm, '.1f')} | {num(r.lateral_mm, '.3f')} | "
                     f"{r.alarms} | {num(r.latency_p99_ms, '.2f')} | {r.gaps} | {r.backlog} |")
    return "\n".join(lines)


def needle_points_mm(tip: TipPose, n: int = 20) -> np.ndarray:
    """The drawn needle (:func:`monitor.scene.needle_points_m`) in millimetres, Rerun's unit here."""
    return needle_points_m(tip, n) * 1e3


def _due(book: dict[tuple[str, str], int], min_dt_ns: int, robot: str, kind: str, t_ns: int) -> bool:
    """Whether ``kind`` of ``robot`` is due at ``t_ns``, at most one per ``min_dt_ns`` (noted if so; a
    clock that went back, a restarted device or a looped replay, is due at once)."""
    last = book.get((robot, kind))
    if last is not None and 0 <= t_ns - last < min_dt_ns:
        return False
    book[(robot, kind)] = t_ns
    return True


#: The telemetry the view draws at most ``rate_hz`` per robot and kind.
_DECIMATED = frozenset({TipPose, Wrench, Heading, ControllerStatus, SimTruth})


class ViewGate:
    """Which messages the view shows: telemetry at most ``rate_hz`` per robot and kind, the MPC's plans
    apart from its periods; every state change and every event. Checked by the sender, before any
    queue: the recorder's thread pays one comparison for a message the view would not draw, instead of
    a queue operation (not thread-safe: one caller)."""

    def __init__(self, rate_hz: float) -> None:
        self._min_dt_ns = int(1e9 / rate_hz)
        self._last_ns: dict[tuple[str, str], int] = {}
        self._state: dict[str, str] = {}

    def wanted(self, msg: Message) -> bool:
        robot = msg.robot_id
        kind = type(msg)  # exact types (the station calls this for every message it records)
        if kind is DeviceStatus:
            state = msg.state.value
            if self._state.get(robot) != state:
                self._state[robot] = state
                self._last_ns[(robot, "status")] = msg.t_ns
                return True
            return _due(self._last_ns, self._min_dt_ns, robot, "status", msg.t_ns)
        if kind in _DECIMATED:
            name = "plan" if kind is ControllerStatus and msg.predicted_tip_path_m else kind.__name__
            return _due(self._last_ns, self._min_dt_ns, robot, name, msg.t_ns)
        return True  # events, and anything the view does not know: it decides


def read_rrd(path: Path, *, as_written: bool = False) -> object:
    """An .rrd file read whole with Rerun's own reader, as a chunk store (``.stream()`` for queries);
    ``as_written``: its chunks as written instead, a list (the store compacts them: 4,505 read as 29).

    The live view is written without Rerun's footer (:class:`RerunViewer`), as is a file a crash cut
    short, so the reader's warning that the footer is missing is expected, and the only one ignored."""
    import warnings

    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="RRD file has no footer")
        stream = RrdReader(str(path)).stream()
        return stream.to_chunks() if as_written else stream.collect()


class RerunViewer:
    """Feed decoded messages with :meth:`submit` (non-blocking, from the recorder thread)."""

    def __init__(self, rrd_path: Path, *, recording_id: str, rate_hz: float = 30.0, max_queue: int = 2000,
                 live: str | None = None, gated: bool = True, scene_rate_hz: float | None = None,
                 footer: bool = False) -> None:
        """``live``: None (only the .rrd), ``"spawn"`` (the native viewer too) or a gRPC URL of a viewer
        or of ``rerun --serve-web --bind 127.0.0.1`` to stream to as well; ``gated``: apply the
        :class:`ViewGate` in :meth:`submit` (False: the sender did already); ``scene_rate_hz``: the
        3D scene's rate per robot (default ``rate_hz``; the plots keep every row at ``rate_hz``);
        ``footer``: end the file with Rerun's footer, its index of chunks, which Rerun builds in memory
        from every chunk's metadata until the file closes: it grew the view's memory 1.5-6 MB a minute
        with one robot (``python -m bench.view_memory --footer``, and the soak). Without it (the
        default) the file is a valid .rrd, like one a crash cut short: the viewer and
        ``RrdReader(...).stream()`` read it, and ``rerun rrd optimize`` writes one with the index."""
        self.path = Path(rrd_path)
        self._rec = rr.RecordingStream("pin_monitor", recording_id=recording_id)
        sinks: list[object] = [rr.FileSink(str(self.path), write_footer=footer)]
        if live == "spawn" and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            logger.warning("no display to spawn the Rerun viewer on: saving %s only", self.path)
            live = None
        if live == "spawn":
            self._rec.spawn(connect=False)
            sinks.append(rr.GrpcSink())
        elif live:
            sinks.append(rr.GrpcSink(url=live))
        self._rec.set_sinks(*sinks, default_blueprint=blueprint())
        self._min_dt_ns = int(1e9 / rate_hz)
        self._queue: queue.Queue[tuple[str, Message | LinkStats | str] | None] = queue.Queue(maxsize=max_queue)
        self._last_ns: dict[tuple[str, str], int] = {}  # the view thread's (drive efforts)
        self._last_3d_ns: dict[tuple[str, str], int] = {}
        self._min_dt_3d_ns = int(1e9 / (scene_rate_hz or rate_hz))
        self._series: dict[str, tuple[list[int], list[list[float]]]] = {}  # entity -> times (ns), rows
        self._series_flushed = time.monotonic()
        self._drawn_target: dict[str, float] = {}
        self._gate = ViewGate(rate_hz) if gated else None
        self._last_state: dict[str, str] = {}
        self._targets: dict[str, float] = {}
        self._last_tip: dict[str, list[float]] = {}
        self.dropped = 0
        self.logged = 0
        self._notes: collections.deque[tuple[str, Note]] = collections.deque(maxlen=500)
        self._notes_lock = threading.Lock()
        self.notes_dropped = 0
        self._robots: set[str] = set()
        self.fleet: dict[str, FleetRow] = {}
        self.focus: str | None = None
        self._fleet_drawn = 0.0
        self._thread = threading.Thread(target=self._run, name="rerun-viewer", daemon=True)
        self._thread.start()

    def alarm(self, text: str) -> None:
        """An alarm goes into the view ahead of the telemetry (from any thread, never blocking: a
        stalled view must not stall its caller, the recorder; past 500 waiting, the oldest is dropped
        and counted in ``notes_dropped``)."""
        self._note(("alarm", text))

    def presence(self, robot: str, presence: str | None) -> None:
        """The station saw ``robot``'s liveliness token come (None) or go (:data:`OFFLINE`, :data:`LOST`):
        the fleet table shows it instead of the robot's last state (from any thread, never blocking)."""
        self._note(("presence", (robot, presence)))

    def stale(self, robot: str, stale: bool) -> None:
        """The station's verdict on ``robot``'s telemetry: stopped (True, its STALE alarm) or flowing
        again; the fleet table shows it (from any thread, never blocking)."""
        self._note(("stale", (robot, stale)))

    def monitor_event(self, event: MonitorEvent) -> None:
        """The monitor's own events (gaps, rejects, commands and their acks) go into the view too."""
        if event.kind.value != "alarm":  # alarms arrive through alarm()
            self._note(("monitor", f"{event.kind.value}: {event.detail}"))

    def _note(self, item: tuple[str, Note]) -> None:
        with self._notes_lock:
            if len(self._notes) == self._notes.maxlen:
                self.notes_dropped += 1
            self._notes.append(item)
        try:
            self._queue.put_nowait(("", ""))  # wake the view thread
        except queue.Full:
            pass  # it has work queued already: it drains the notes first

    def link(self, stats: LinkStats) -> None:
        """A robot's link figures (the station's thread, once a second): non-blocking, as submit."""
        try:
            self._queue.put_nowait(("link", stats))
        except queue.Full:
            self.dropped += 1

    def set_focus(self, robot: str | None) -> None:
        """Show only ``robot``'s plots and 3D view (None: every robot); the fleet table stays whole."""
        try:
            self._queue.put_nowait(("focus", robot or ""))
        except queue.Full:
            self.dropped += 1

    def submit(self, key: str, msg: Message) -> None:
        """Queue a message for the view; drops (counted) if the view has fallen behind.

        Telemetry past the view's rate is left out here, before the queue: the caller (the recorder's
        thread) pays one comparison for it instead of a queue operation, and the view's thread never
        sees it. Events, state changes and the MPC's plans always go (each at its own rate)."""
        if self._gate is not None and not self._gate.wanted(msg):
            return
        try:
            self._queue.put_nowait((key, msg))
        except queue.Full:
            self.dropped += 1

    def close(self) -> None:
        try:
            self._queue.put(None, timeout=2.0)
        except queue.Full:
            logger.error("the Rerun view is stalled: %s closes without its last %d queued messages",
                         self.path, self._queue.qsize())
        self._thread.join(timeout=10.0)
        try:
            self._rec.flush()
            self._rec.disconnect()
        except RuntimeError as exc:  # e.g. its file sink died on a full disk: the MCAP is the record
            logger.error("the Rerun view %s could not be finished: %s", self.path, exc)

    # --- the view thread ------------------------------------------------------------------------

    def _scalars(self, entity: str, t_ns: int, values: list[float]) -> None:
        """A row of a time series, sent with the entity's other rows by :meth:`_flush_series`."""
        times, rows = self._series.setdefault(entity, ([], []))
        times.append(t_ns)
        rows.append(values)

    def _flush_series(self) -> None:
        """Every buffered time series in one ``send_columns`` per entity: about 0.4 µs a row against
        36 µs for a ``log`` of one (middleware.md), the difference between a fifth of a core and
        nothing for a fleet."""
        series, self._series = self._series, {}
        self._series_flushed = time.monotonic()
        for entity, (times, rows) in series.items():
            try:
                self._rec.send_columns(entity, indexes=[rr.TimeColumn("device_time", timestamp=np.array(
                    times, dtype="datetime64[ns]"))], columns=rr.Scalars.columns(scalars=np.array(rows, dtype=float)))
            except Exception:  # a view problem must never take the monitor down
                logger.exception("rerun send_columns failed for %s", entity)

    def _run(self) -> None:
        while True:
            if self._series and time.monotonic() - self._series_flushed >= SERIES_FLUSH_S:
                self._flush_series()
            try:
                item = self._queue.get(timeout=SERIES_FLUSH_S)
            except queue.Empty:
                continue
            with self._notes_lock:
                notes = list(self._notes)
                self._notes.clear()
            for note in notes:
                self._safe_log(note)
            if item is None:
                self._flush_series()
                return
            if item[0]:
                self._safe_log(item)

    def _safe_log(self, item: tuple[str, Message | LinkStats | Note]) -> None:
        try:
            self._log(*item)
        except Exception:  # a view problem must never take the monitor down
            logger.exception("rerun logging failed for %s", item[0])

    def _due(self, robot: str, kind: str, t_ns: int) -> bool:
        return _due(self._last_ns, self._min_dt_ns, robot, kind, t_ns)

    def _draw(self, robot: str, kind: str, t_ns: int) -> bool:
        """Whether the 3D scene's ``kind`` of ``robot`` is due at the scene's rate; if so, the 3D logs
        that follow are on ``t_ns``."""
        if not _due(self._last_3d_ns, self._min_dt_3d_ns, robot, kind, t_ns):
            return False
        self._rec.set_time("device_time", timestamp=t_ns * 1e-9)
        return True

    def _draw_fleet(self, *, force: bool = False) -> None:
        """The fleet table, at most twice a second unless something a clinician must see changed."""
        now = time.monotonic()
        if not force and now - self._fleet_drawn < 0.5:
            return
        self._fleet_drawn = now
        table = rr.TextDocument(fleet_markdown(self.fleet, self.focus), media_type=rr.MediaType.MARKDOWN)
        self._rec.log("fleet", table, static=True)

    def _static(self, robot: str) -> None:
        rec = self._rec
        rec.log(f"telemetry/lateral_error_mm/{robot}", rr.SeriesLines(names=["x", "y"]), static=True)
        rec.log(f"telemetry/force_n/{robot}", rr.SeriesLines(names=["Fx", "Fy", "Fz"]), static=True)
        rec.log(f"telemetry/depth_mm/{robot}", rr.SeriesLines(names=["depth", "target"]), static=True)
        rec.log(f"telemetry/heading_deg/{robot}", rr.SeriesLines(names=["deviation", "x", "y"]), static=True)
        rec.log(f"telemetry/drive_effort/{robot}", rr.SeriesLines(names=["F_u rail (N)", "M_u rotation (N mm)"]),
                static=True)
        rec.log(f"telemetry/latency_ms/{robot}", rr.SeriesLines(names=["p50", "p99"]), static=True)
        # the 3D entities' style, once: each frame then logs only where things are (Rerun keeps the
        # components it is not given, and converting colours and radii was a third of the view's cost)
        base = f"world/{robot}"
        rec.log(f"{base}/needle", rr.LineStrips3D.from_fields(radii=0.3, colors=[180, 180, 190]), static=True)
        rec.log(f"{base}/tip", rr.Points3D.from_fields(radii=0.6, colors=[230, 80, 60]), static=True)
        rec.log(f"{base}/force", rr.Arrows3D.from_fields(colors=[240, 200, 40]), static=True)
        rec.log(f"{base}/predicted", rr.LineStrips3D.from_fields(radii=0.15, colors=[80, 160, 255]), static=True)
        rec.log(f"{base}/true_tip", rr.Points3D.from_fields(radii=0.5, colors=[255, 255, 255],
                                                            labels=["true tip (sim)"]), static=True)
        self._robots.add(robot)

    def _log(self, key: str, msg: Message | LinkStats | Note) -> None:
        if key in ("presence", "stale"):  # a fleet row's field, set from the station's verdict
            robot, value = msg
            setattr(self.fleet.setdefault(robot, FleetRow()), key, value)
            self._draw_fleet(force=True)
            return
        if key == "focus":
            self.focus = str(msg) or None
            self._rec.send_blueprint(blueprint(self.focus))
            self._draw_fleet(force=True)
            return
        if isinstance(msg, LinkStats):
            row = self.fleet.setdefault(msg.robot_id, FleetRow())
            row.latency_p99_ms, row.gaps, row.backlog = msg.latency_p99_ms, msg.gaps, msg.backlog
            if msg.robot_id not in self._robots:
                self._static(msg.robot_id)
            if msg.latency_p50_ms is not None and msg.latency_p99_ms is not None:
                self._scalars(f"telemetry/latency_ms/{msg.robot_id}", msg.t_ns,
                              [msg.latency_p50_ms, msg.latency_p99_ms])
            self._draw_fleet()
            return
        if key in ("alarm", "monitor"):
            if key == "alarm":
                for robot, row in self.fleet.items():  # the station's alarms name their robot
                    if robot in str(msg).replace(":", " ").split():
                        row.alarms += 1
                self._draw_fleet(force=True)
            text, level = (f"ALARM {msg}", "ERROR") if key == "alarm" else (f"[monitor] {msg}", "WARN")
            self._rec.set_time("device_time", timestamp=time.time_ns() * 1e-9)  # on the same timeline
            self._rec.log("events", rr.TextLog(text, level=level))
            self.logged += 1
            return
        if isinstance(msg, str):
            return
        rec, robot = self._rec, msg.robot_id
        if robot not in self._robots:
            self._static(robot)
        row = self.fleet.setdefault(robot, FleetRow())
        if isinstance(msg, Event):
            if msg.kind.value == "alarm":
                row.alarms += 1
                self._draw_fleet(force=True)
            rec.set_time("device_time", timestamp=msg.t_ns * 1e-9)
            rec.log("events", rr.TextLog(f"[{robot}] {msg.kind.value}: {msg.detail}",
                                         level=_LEVEL.get(msg.kind.value, "INFO")))
            self.logged += 1
            return
        if isinstance(msg, DeviceStatus):
            if msg.target_depth_m is not None:
                self._targets[robot] = msg.target_depth_m
            readiness_changed = msg.not_ready != row.not_ready
            row.state, row.depth_mm, row.not_ready = msg.state.value, msg.depth_m * 1e3, msg.not_ready
            if self._last_state.get(robot) != msg.state.value:
                self._last_state[robot] = msg.state.value
                self._draw_fleet(force=True)
                rec.set_time("device_time", timestamp=msg.t_ns * 1e-9)
                level = "ERROR" if msg.state.value in _STOPPED else "INFO"
                rec.log("events", rr.TextLog(f"[{robot}] state {msg.state.value}: {msg.reason}", level=level))
                rec.log(f"state/{robot}", rr.StateChange(state=msg.state.value))
                self.logged += 1
            elif readiness_changed:
                self._draw_fleet(force=True)
            if msg.drives and self._due(robot, "drives", msg.t_ns):
                efforts = {d.name: d.effort for d in msg.drives}
                self._scalars(f"telemetry/drive_effort/{robot}", msg.t_ns,
                              [efforts.get("rail", 0.0), efforts.get("rotation", 0.0) * 1e3])
            return
        # telemetry arrives decimated to the view's rate (submit's gate; the MPC's 20 Hz plans apart); the
        # plots take every row, the 3D scene is drawn at most scene_rate_hz per robot
        if isinstance(msg, TipPose):
            row.lateral_mm = msg.lateral_error_m * 1e3
            p = msg.pose.position
            target = msg.target_depth_m if msg.target_depth_m is not None else self._targets.get(robot)
            self._last_tip[robot] = [p.x * 1e3, p.y * 1e3, p.z * 1e3]
            if self._draw(robot, "tip", msg.t_ns):
                base = f"world/{robot}"
                rec.log(f"{base}/needle", rr.LineStrips3D([needle_points_mm(msg)]))  # styled once, static
                rec.log(f"{base}/tip", rr.Points3D([self._last_tip[robot]]))
                if target is not None and self._drawn_target.get(robot) != target:  # drawn again when it moves
                    self._drawn_target[robot] = target
                    rec.log(f"{base}/target", rr.Points3D([[0.0, 0.0, target * 1e3]], radii=0.8,
                                                          colors=[60, 200, 90]))
                    rec.log(f"{base}/planned", rr.LineStrips3D([[[0, 0, 0], [0, 0, target * 1e3]]], radii=0.1,
                                                               colors=[60, 200, 90]))
            self._scalars(f"telemetry/lateral_error_mm/{robot}", msg.t_ns, [p.x * 1e3, p.y * 1e3])
            self._scalars(f"telemetry/depth_mm/{robot}", msg.t_ns, [msg.depth_m * 1e3, (target or 0.0) * 1e3])
        elif isinstance(msg, Wrench):
            f = msg.force_n
            self._scalars(f"telemetry/force_n/{robot}", msg.t_ns, [f.x, f.y, f.z])
            tip = self._last_tip.get(robot)
            if tip is not None and self._draw(robot, "force", msg.t_ns):  # the lateral force at the base,
                # drawn at the tip (10 mm per 0.1 N)
                rec.log(f"world/{robot}/force", rr.Arrows3D(origins=[tip], vectors=[[f.x * 100, f.y * 100, 0.0]]))
        elif isinstance(msg, ControllerStatus):
            self._scalars(f"telemetry/solve_ms/{robot}", msg.t_ns, [msg.compute_time_s * 1e3])
            # the MPC's plan: where it expects the tip over its horizon
            if msg.predicted_tip_path_m and self._draw(robot, "plan", msg.t_ns):
                path = [[p.x * 1e3, p.y * 1e3, p.z * 1e3] for p in msg.predicted_tip_path_m]
                rec.log(f"world/{robot}/predicted", rr.LineStrips3D([path]))
        elif isinstance(msg, Heading):
            self._scalars(f"telemetry/heading_deg/{robot}", msg.t_ns, [math.degrees(msg.deviation_rad),
                                                                        math.degrees(msg.heading_x_rad),
                                                                        math.degrees(msg.heading_y_rad)])
        elif isinstance(msg, SimTruth):  # sim only: the true tip beside the device's estimate, labelled
            t = msg.tip_m
            if self._draw(robot, "true_tip", msg.t_ns):
                rec.log(f"world/{robot}/true_tip", rr.Points3D([[t.x * 1e3, t.y * 1e3, t.z * 1e3]]))
            self._scalars(f"telemetry/true_lateral_error_mm/{robot}", msg.t_ns,
                          [(t.x - msg.target_m.x) * 1e3, (t.y - msg.target_m.y) * 1e3])
        else:
            return
        self.logged += 1
