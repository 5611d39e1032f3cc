"""The running monitoring station: subscribe, record, view, watch liveliness, abort on request."""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path

import zenoh

from monitor.foxglove import FoxgloveScene
from monitor.links import LinkMonitor
from monitor.operator import CommandResult, Operator
from monitor.recorder import ChannelSink, RecordingSummary, SessionRecorder
from monitor.records import MonitorEventKind
from monitor.viewer import LOST, OFFLINE
from monitor.viewproc import ViewProcess
from protocol import keys
from protocol.codec import decode
from protocol.errors import DecodeError, UnknownKeyError
from protocol.messages import CommandKind, DeviceInfo, DeviceState, Event, Message, ReasonCode
from protocol.runtime import CollectorPacing, set_realtime

logger = logging.getLogger(__name__)

#: Samples the subscriber's ring holds for the intake (about 3 s of a 8-robot fleet); past it Zenoh
#: drops the oldest, which the recorder sees and records as a gap in that key's sequence numbers.
INTAKE_RING = 65_536
#: Samples the intake hands the recorder at most in one batch.
INTAKE_BATCH = 2_048
#: How long :meth:`Station.close` waits for each step that is not the file's own (a Zenoh call, a
#: thread's end). Each returns in milliseconds when all is well; the file is finished regardless.
CLOSE_STEP_S = 2.0
#: A device's shutdown event older than this when its liveliness token ends does not explain that end
#: (the device sends it 0.1 s before: ``device.cli.SHUTDOWN_NOTICE_LEAD_S``).
SHUTDOWN_NOTICE_MAX_AGE_S = 5.0


def free_stem(out_dir: Path, stem: str = "session") -> str:
    """``session``, or ``session.2``, ``session.3``, ... : the first name no file in ``out_dir`` uses
    (a recording is never overwritten, and a session's .mcap, its parts and its .rrd share the name)."""
    def used(name: str) -> bool:
        return ((out_dir / f"{name}.mcap").exists() or (out_dir / f"{name}.rrd").exists()
                or any(out_dir.glob(f"{name}-[0-9][0-9][0-9].mcap")))

    if not used(stem):
        return stem
    n = 2
    while used(f"{stem}.{n}"):
        n += 1
    return f"{stem}.{n}"


class Station:
    """Record ``robot`` (an id, or ``*`` for every robot) into ``out_dir``.

    Files: ``session.mcap`` (everything, and Foxglove's well-known messages derived from it unless
    ``foxglove`` is False: :mod:`monitor.foxglove`) and ``session.rrd`` (the Rerun view), named so a
    session folder is self-describing; a folder that holds a session already gets ``session.2.*`` and so on.

    Recording is a precondition of insertion: if the recorder fails (a full disk, an I/O error, its
    thread dying), the station says so at once (an alarm in the log and the view), withdraws its
    liveliness token (the device HOLDs and refuses arm) and sets :attr:`failed`; the CLI exits
    non-zero naming the file and the cause.
    """

    def __init__(self, session: zenoh.Session, *, robot: str, out_dir: Path, monitor_id: str,
                 metadata: dict[str, str], rrd: bool = True, view_rate_hz: float = 30.0,
                 stale_after_s: float = 0.5, split_bytes: int | None = None, split_s: float | None = None,
                 live: str | None = None, fsync_period_s: float | None = 1.0, max_bytes: int | None = None,
                 max_queue: int = 200_000, foxglove: bool = True,
                 channel_sink: ChannelSink | None = None, gc_pacing: CollectorPacing | None = None,
                 intake_priority: int | None = None, view_scene_rate_hz: float | None = None,
                 stop_drain_s: float | None = 5.0) -> None:
        """``channel_sink``: also handed every message as written (the live Foxglove server);
        ``gc_pacing``: the process's garbage collection, frozen by the caller, collected from the
        station's watchdog (``protocol.runtime.CollectorPacing``); ``intake_priority``: SCHED_FIFO
        priority of the intake thread where permitted (it stamps each sample's arrival: a thread
        waiting for a core behind other processes is latency of every sample; None: normal);
        ``view_scene_rate_hz``: the 3D scene per robot, the view's and the Foxglove channels' (default
        ``view_rate_hz``);
        ``stop_drain_s``: on :meth:`close`, write the recorder's backlog for at most this long (the
        rest is recorded as gaps: ``SessionRecorder.close``; None: all of it, however long)."""
        self._session = session
        self.robot = robot
        self.out_dir = Path(out_dir)
        self.monitor_id = monitor_id
        self.out_dir.mkdir(parents=True, exist_ok=True)
        stem = free_stem(self.out_dir)
        self.failed = threading.Event()
        self.failure = ""  # the file and the cause, once failed
        self.links = LinkMonitor(self._probe_clock)
        self.link_period_s = 1.0
        self.recorder = SessionRecorder(self.out_dir / f"{stem}.mcap", metadata=metadata, sink=self._on_message,
                                        split_bytes=split_bytes, split_s=split_s, fsync_period_s=fsync_period_s,
                                        max_bytes=max_bytes, max_queue=max_queue,
                                        on_failure=self._on_recorder_failure, on_backlog=self._on_backlog,
                                        foxglove=(FoxgloveScene(rate_hz=view_scene_rate_hz or view_rate_hz)
                                                  if foxglove else None),
                                        on_latency=self.links.on_latency)
        if channel_sink is not None:
            self.recorder.add_channel_sink(channel_sink)
        self.viewer = (
            ViewProcess(self.out_dir / f"{stem}.rrd", recording_id=metadata.get("session_id", monitor_id),
                        rate_hz=view_rate_hz, live=live, scene_rate_hz=view_scene_rate_hz) if rrd else None
        )
        if self.viewer is not None:
            self.recorder.set_event_sink(self.viewer.monitor_event)
        self.stale_after_s = stale_after_s
        self._last_tip: dict[str, float] = {}
        self._stale: set[str] = set()
        self._stop = threading.Event()
        self._watchdog = threading.Thread(target=self._watch, name="stale-watchdog", daemon=True)
        self.operator = Operator(session, issuer=monitor_id)
        self._devices: set[str] = set()
        self._online_since: dict[str, float] = {}
        self._farewells: dict[str, tuple[float, Event]] = {}  # robot -> its shutdown event, when it came
        self._lock = threading.Lock()
        self._entities: list[object] = []
        self.focus: str | None = None  # the robot the view and the 'a' key are on (None: every robot)
        self._token: zenoh.LivelinessToken | None = None
        self._intake_thread: threading.Thread | None = None
        self._gc_pacing = gc_pacing
        self._view_lost = False
        self._intake_priority = intake_priority
        self._stop_drain_s = stop_drain_s

    def start(self) -> Station:
        self.recorder.start()
        rec = self.recorder
        sub = self._session.declare_subscriber(keys.data_selector(self.robot), zenoh.handlers.RingChannel(INTAKE_RING))
        self._entities.append(sub)
        self._intake_thread = threading.Thread(target=self._intake, args=(sub.handler,), name="zenoh-intake",
                                               daemon=True)
        self._intake_thread.start()
        self._entities.append(self._session.declare_subscriber(
            keys.topic_selector(self.robot, keys.Topic.EVENTS), self._on_device_event))
        self._entities.append(self._session.liveliness().declare_subscriber(
            keys.devices_alive_selector(self.robot), self._on_device_liveliness, history=True,
        ))
        self._token = self._session.liveliness().declare_token(keys.monitor_alive_key(self.robot, self.monitor_id))
        rec.submit_event(MonitorEventKind.SESSION, f"recording {keys.data_selector(self.robot)} as {self.monitor_id}")
        self._watchdog.start()
        self.links.start()
        return self

    def _intake(self, ring: zenoh.Handler) -> None:
        """Drain the subscriber's ring into the recorder, in batches. Zenoh's receive path fills the
        ring without Python (a callback subscriber takes the GIL for every sample, and behind a busy
        writer it gets it once per switch interval: samples then queue up in Zenoh's own receive path
        and everything on the session is late). This thread waits with the GIL released and takes
        what has arrived since in one go; each sample is stamped when it is taken (its arrival at the
        station, the ring's wait included). It ends when the subscriber is undeclared."""
        rec = self.recorder
        set_realtime(self._intake_priority, "station intake")
        try:
            while True:
                s = ring.recv()
                batch = [(str(s.key_expr), s.payload.to_bytes(), time.time_ns())]
                while len(batch) < INTAKE_BATCH and (s := ring.try_recv()) is not None:
                    batch.append((str(s.key_expr), s.payload.to_bytes(), time.time_ns()))
                rec.submit_samples(batch)
        except zenoh.ZError as exc:
            if self._stop.is_set():
                return  # closed: the undeclared subscriber's channel ends
            error: BaseException = exc
        except Exception as exc:  # noqa: BLE001 - whatever stops the intake stops the recording: say so
            error = exc
        logger.error("the station's intake failed: %s", error)
        self._on_recorder_failure(self.recorder.path, error)

    # --- alarms ---------------------------------------------------------------------------------

    def _on_message(self, key: str, msg: Message, payload: bytes) -> None:
        """Every decoded message (recorder thread): feed the view, note when the tip pose was seen."""
        if key.endswith("/tip_pose"):
            self._last_tip[msg.robot_id] = time.monotonic()
        if self.viewer is not None:
            self.viewer.submit(key, msg, payload)

    def _on_recorder_failure(self, path: Path, exc: BaseException) -> None:
        """The recorder's writer failed (its thread, at once): nobody may insert unrecorded."""
        cause = exc.strerror if isinstance(exc, OSError) and exc.strerror else f"{type(exc).__name__}: {exc}"
        self.failure = f"{path}: {cause}"
        self._withdraw_token()
        logger.error("ALARM: RECORDING FAILED, %s; liveliness withdrawn: the device holds and refuses arm",
                     self.failure)
        if self.viewer is not None:
            self.viewer.alarm(f"RECORDING FAILED: {self.failure}")
        self.failed.set()

    def _on_backlog(self, backlog: int, high: bool) -> None:
        if high:
            logger.error("ALARM: recorder backlog %d samples: the disk is slower than the data", backlog)
            if self.viewer is not None:
                self.viewer.alarm(f"recorder backlog {backlog} samples")

    def _withdraw_token(self) -> None:
        token, self._token = self._token, None
        if token is not None:
            try:
                token.undeclare()
            except zenoh.ZError as exc:
                logger.error("could not withdraw the liveliness token: %s", exc)

    def alarm(self, detail: str, *, key: str = "") -> None:
        logger.error("ALARM: %s", detail)
        self.recorder.submit_event(MonitorEventKind.ALARM, detail, key=key)
        if self.viewer is not None:
            self.viewer.alarm(detail)

    def _query_info(self, robot: str, timeout_s: float) -> tuple[int, DeviceInfo, int] | None:
        """The device's ``info`` with the station's clock before the query and at the reply."""
        t_send = time.time_ns()
        try:
            for reply in self._session.get(keys.info_key(robot), timeout=timeout_s):
                if reply.ok is not None:
                    t_receive = time.time_ns()
                    return t_send, decode(DeviceInfo, reply.ok.payload.to_bytes()), t_receive
        except (zenoh.ZError, DecodeError) as exc:
            logger.warning("no device info from %s: %s", robot, exc)
        return None

    def _probe_clock(self, robot: str) -> tuple[int, int, int] | None:
        """One clock probe: the device's ``info``, stamped by the device when it answered."""
        got = self._query_info(robot, 1.0)
        return None if got is None else (got[0], got[1].t_ns, got[2])

    def _publish_links(self) -> None:
        """Each robot's link figures: into the recording and the view."""
        rec = self.recorder
        for robot in sorted(set(rec.robot_messages) | set(self.devices)):
            stats = self.links.stats(robot, messages=rec.robot_messages.get(robot, 0),
                                     gaps=rec.robot_gaps.get(robot, 0), backlog=rec.robot_backlog(robot))
            rec.submit_link_stats(stats)
            if self.viewer is not None:
                self.viewer.link(stats)

    def _watch(self) -> None:
        next_links = time.monotonic() + self.link_period_s
        while not self._stop.wait(0.05):
            if self._gc_pacing is not None:
                self._gc_pacing.maybe_collect()
            if time.monotonic() >= next_links:
                next_links += self.link_period_s
                try:
                    self._publish_links()
                except Exception:  # noqa: BLE001 - the figures must never stop the stale and recorder alarms
                    logger.exception("the link figures failed; the watchdog goes on")
            if self.viewer is not None and not self.viewer.alive and not self._view_lost and not self._stop.is_set():
                self._view_lost = True  # the MCAP is the record: say so once, and go on recording
                self.alarm(f"the Rerun view's process ended (exit code {self.viewer.exitcode}): the live view "
                           f"is frozen, the recording goes on")
            if not self.recorder.alive and not self.failed.is_set() and not self._stop.is_set():
                # the writer died without reaching its own failure path (not expected: it catches all)
                self._on_recorder_failure(self.recorder.path, self.recorder.error or RuntimeError(
                    "the recorder's writer thread ended"))
            now = time.monotonic()
            for robot in self.devices:
                if self._farewell(robot) is not None:  # it announced its stop: its telemetry is meant to end
                    continue
                seen = self._last_tip.get(robot)
                stale = seen is None or now - seen > self.stale_after_s
                if stale and robot not in self._stale and (seen is not None or robot in self._online_since and
                                                           now - self._online_since[robot] > self.stale_after_s):
                    self._mark_stale(robot, True)
                    age = "never" if seen is None else f"{(now - seen) * 1e3:.0f} ms ago"
                    self.alarm(f"{robot}: telemetry STALE (last tip pose {age})",
                               key=keys.topic_key(robot, keys.Topic.TIP_POSE))
                elif not stale and robot in self._stale:
                    self._mark_stale(robot, False)
                    self.recorder.submit_event(MonitorEventKind.DEVICE, f"{robot}: telemetry resumed")

    def _fetch_info(self, robot: str) -> None:
        got = self._query_info(robot, 2.0)
        if got is not None:
            t_send, info, t_receive = got
            self.links.add_probe(robot, t_send, info.t_ns, t_receive)  # the first clock probe, too
            self.recorder.submit_metadata(f"device/{robot}", {
                "software_version": info.software_version, "controller": info.controller,
                "period_s": repr(info.period_s), "config": info.config_json,
                "can_nodes": json.dumps([n.model_dump() for n in info.can_nodes])})

    def _on_device_event(self, sample: zenoh.Sample) -> None:
        """The devices' events, for their shutdown notices (a handful per session; the recorder records
        every event, and counts the malformed ones it drops)."""
        try:
            robot, _topic = keys.parse_topic_key(str(sample.key_expr))
            event = decode(Event, sample.payload.to_bytes())
        except (DecodeError, UnknownKeyError):
            return
        if event.reason_code is ReasonCode.DEVICE_SHUTDOWN and event.robot_id == robot:
            with self._lock:
                self._farewells[robot] = (time.monotonic(), event)

    def _on_device_liveliness(self, sample: zenoh.Sample) -> None:
        """A device's token came (online) or went. It goes on an orderly stop too: that is no alarm when
        the device announced it with the drives off (an event that came first,
        :data:`SHUTDOWN_NOTICE_MAX_AGE_S` at most before). Any other end is: a crash, a hang (the
        lease), a cut link, or a stop with the drives enabled, whose event the alarm then quotes."""
        key = str(sample.key_expr)
        robot = key.split("/")[1]
        if sample.kind == zenoh.SampleKind.PUT:
            with self._lock:
                self._devices.add(robot)
                self._online_since[robot] = time.monotonic()
                self._farewells.pop(robot, None)  # a new life: an old notice explains none of its ends
            self.recorder.submit_event(MonitorEventKind.DEVICE, f"device {robot} online", key=key)
            logger.info("device %s online", robot)
            if self.viewer is not None:
                self.viewer.presence(robot, None)
            self.links.watch(robot)
            threading.Thread(target=self._fetch_info, args=(robot,), daemon=True).start()
        else:
            with self._lock:
                self._devices.discard(robot)
            farewell = self._farewell(robot, take=True)
            offline = farewell is not None and farewell.state is DeviceState.IDLE
            if self.viewer is not None:  # before the alarm: the fleet table is redrawn on it
                self.viewer.presence(robot, OFFLINE if offline else LOST)
            self._mark_stale(robot, False)  # the watchdog forgets it too: its return starts afresh
            if offline:
                detail = f"device {robot} offline, as it announced: {farewell.detail}"
                logger.info("%s", detail)
                self.recorder.submit_event(MonitorEventKind.DEVICE, detail, key=key)
            else:
                announced = f" after its announcement: {farewell.detail}" if farewell is not None else ""
                self.alarm(f"device {robot} LOST (liveliness token gone){announced}", key=key)

    def _mark_stale(self, robot: str, stale: bool) -> None:
        """The watchdog's verdict on ``robot``'s telemetry, kept here and in the fleet table."""
        (self._stale.add if stale else self._stale.discard)(robot)
        if self.viewer is not None:
            self.viewer.stale(robot, stale)

    def _farewell(self, robot: str, *, take: bool = False) -> Event | None:
        """``robot``'s shutdown announcement if it came at most :data:`SHUTDOWN_NOTICE_MAX_AGE_S` ago
        (``take``: and forget it)."""
        with self._lock:
            at, event = (self._farewells.pop if take else self._farewells.get)(robot, (-math.inf, None))
        return event if time.monotonic() - at <= SHUTDOWN_NOTICE_MAX_AGE_S else None

    @property
    def devices(self) -> list[str]:
        with self._lock:
            return sorted(self._devices)

    def command(self, robot_id: str, kind: CommandKind, *, target_depth_m: float | None = None) -> CommandResult:
        result = self.operator.send(robot_id, kind, target_depth_m=target_depth_m)
        self.recorder.submit_event(MonitorEventKind.COMMAND, result.describe(),
                                   key=keys.command_key(robot_id, self.monitor_id),
                                   latency_s=result.latency_s if result.ack else None)
        return result

    def abort_all(self) -> list[CommandResult]:
        """Abort every robot this station watches that is online, each confirmed by its own ack (the
        space bar)."""
        targets = self.devices if self.robot == "*" else [self.robot]
        return [self.command(r, CommandKind.ABORT) for r in targets]

    def abort_focused(self) -> list[CommandResult]:
        """Abort the focused robot (the 'a' key); with no focus, every robot, as :meth:`abort_all`."""
        return [self.command(self.focus, CommandKind.ABORT)] if self.focus else self.abort_all()

    def cycle_focus(self) -> str | None:
        """Focus the next online robot in order, then none (every robot), and round again."""
        order: list[str | None] = [*self.devices, None]
        self.focus = order[(order.index(self.focus) + 1) % len(order)] if self.focus in order else order[0]
        if self.viewer is not None:
            self.viewer.set_focus(self.focus)
        return self.focus

    def close(self) -> RecordingSummary:
        """Stop: the device told first (the token withdrawn), then the recording finished, then the rest.

        The file comes before every wait on the network or on another thread that does not write it,
        and those waits are bounded: the steps before the file get :data:`CLOSE_STEP_S` together,
        each after it as much again; the recorder's backlog gets ``stop_drain_s``. A step that
        overruns is named in the log and closing goes on without it, so a station asked to stop
        leaves a finished, indexed file even when a Zenoh call or a thread hangs (its router gone, a
        starved host) or its writer is far behind (a fleet's backlog).
        """
        self._stop.set()

        def before_the_file(at: list[str]) -> None:
            at[0] = "the stale watchdog's end"
            if self._watchdog.is_alive():
                self._watchdog.join()
            at[0] = "withdrawing the liveliness token"
            self._withdraw_token()  # the device holds: nothing moves unrecorded
            at[0] = "undeclaring the subscribers"
            for entity in self._entities:
                entity.undeclare()  # type: ignore[attr-defined]
            if self._intake_thread is not None:
                at[0] = "the intake's end"
                self._intake_thread.join()  # its ring ends with its subscriber

        _bounded("stopping the intake", before_the_file)
        self.recorder.submit_event(MonitorEventKind.SESSION, "recording stopped")
        summary = self.recorder.close(extra_metadata={
            "viewer_dropped": str(self.viewer.dropped if self.viewer else 0),
            "viewer_notes_dropped": str(self.viewer.notes_dropped if self.viewer else 0),
        }, drain_s=self._stop_drain_s)
        _bounded("the clock probe's end", lambda _at: self.links.close())
        _bounded("undeclaring the operator's queriers", lambda _at: self.operator.close())
        if self.viewer is not None:
            self.viewer.close()  # bounded by its own timeouts; the .rrd is the view's, the .mcap is the record
        return summary


def _bounded(what: str, steps: Callable[[list[str]], object], timeout_s: float | None = None) -> None:
    """Run ``steps`` on a thread of its own and wait at most ``timeout_s`` (:data:`CLOSE_STEP_S`) for
    it. ``steps`` may name the step it is in by setting ``at[0]`` (first ``what``): an overrun or an
    error is logged with that name."""
    timeout_s = CLOSE_STEP_S if timeout_s is None else timeout_s
    at = [what]
    errors: list[BaseException] = []

    def run() -> None:
        try:
            steps(at)
        except Exception as exc:  # noqa: BLE001 - a failed step is logged; closing goes on
            errors.append(exc)

    thread = threading.Thread(target=run, name="station close", daemon=True)
    thread.start()
    thread.join(timeout_s)
    if thread.is_alive():
        logger.error("closing: %s did not finish in %.1f s; the station closes without it", at[0], timeout_s)
    elif errors:
        logger.error("closing: %s failed: %s", at[0], errors[0])
