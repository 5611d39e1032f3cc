"""The running monitoring station: subscribe, record, view, watch liveliness, abort on request."""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import zenoh

from monitor.operator import CommandResult, Operator
from monitor.recorder import RecordingSummary, SessionRecorder
from monitor.records import MonitorEventKind
from monitor.viewer import RerunViewer
from protocol import keys
from protocol.messages import CommandKind

logger = logging.getLogger(__name__)


class Station:
    """Record ``robot`` (an id, or ``*`` for every robot) into ``out_dir``.

    Files: ``session.mcap`` (everything) and ``session.rrd`` (the Rerun view), named so a session
    folder is self-describing.
    """

    def __init__(self, session: zenoh.Session, *, robot: str, out_dir: Path, monitor_id: str,
                 metadata: dict[str, str], rrd: bool = True, view_rate_hz: float = 30.0) -> None:
        self._session = session
        self.robot = robot
        self.out_dir = Path(out_dir)
        self.monitor_id = monitor_id
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.viewer = (
            RerunViewer(self.out_dir / "session.rrd", recording_id=metadata.get("session_id", monitor_id),
                        rate_hz=view_rate_hz) if rrd else None
        )
        self.recorder = SessionRecorder(self.out_dir / "session.mcap", metadata=metadata,
                                        sink=self.viewer.submit if self.viewer else None)
        self.operator = Operator(session, issuer=monitor_id)
        self._devices: set[str] = set()
        self._lock = threading.Lock()
        self._entities: list[object] = []
        self._token: zenoh.LivelinessToken | None = None

    def start(self) -> Station:
        self.recorder.start()
        rec = self.recorder
        self._entities.append(self._session.declare_subscriber(
            keys.data_selector(self.robot),
            lambda s: rec.submit_sample(str(s.key_expr), s.payload.to_bytes(), time.time_ns()),
        ))
        self._entities.append(self._session.liveliness().declare_subscriber(
            keys.devices_alive_selector(self.robot), self._on_device_liveliness, history=True,
        ))
        self._token = self._session.liveliness().declare_token(keys.monitor_alive_key(self.robot, self.monitor_id))
        rec.submit_event(MonitorEventKind.SESSION, f"recording {keys.data_selector(self.robot)} as {self.monitor_id}")
        return self

    def _on_device_liveliness(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        robot = key.split("/")[1]
        if sample.kind == zenoh.SampleKind.PUT:
            with self._lock:
                self._devices.add(robot)
            self.recorder.submit_event(MonitorEventKind.DEVICE, f"device {robot} online", key=key)
            logger.info("device %s online", robot)
        else:
            with self._lock:
                self._devices.discard(robot)
            self.recorder.submit_event(MonitorEventKind.ALARM, f"device {robot} LOST (liveliness)", key=key)
            logger.error("device %s lost (liveliness token gone)", robot)

    @property
    def devices(self) -> list[str]:
        with self._lock:
            return sorted(self._devices)

    def command(self, robot_id: str, kind: CommandKind, *, target_depth_m: float | None = None) -> CommandResult:
        result = self.operator.send(robot_id, kind, target_depth_m=target_depth_m)
        self.recorder.submit_event(MonitorEventKind.COMMAND, result.describe(), key=keys.command_key(robot_id),
                                   latency_s=result.latency_s if result.ack else None)
        return result

    def abort_all(self) -> list[CommandResult]:
        """Abort every robot this station watches that is online (the key-press abort)."""
        targets = self.devices if self.robot == "*" else [self.robot]
        return [self.command(r, CommandKind.ABORT) for r in targets]

    def close(self) -> RecordingSummary:
        for entity in self._entities:
            entity.undeclare()  # type: ignore[attr-defined]
        if self._token is not None:
            self._token.undeclare()
        self.operator.close()
        self.recorder.submit_event(MonitorEventKind.SESSION, "recording stopped")
        summary = self.recorder.close(extra_metadata={
            "viewer_dropped": str(self.viewer.dropped if self.viewer else 0),
        })
        if self.viewer is not None:
            self.viewer.close()
        return summary
