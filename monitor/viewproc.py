"""The Rerun view in a process of its own, so that its Python never holds the recorder's GIL.

Rerun's Python side (building Arrow arrays for every logged entity) costs about a fifth of a core for
an 8-robot fleet at 30 Hz per robot; in the station's process it shared one GIL with the recorder and
the Zenoh intake, and every millisecond it held the GIL was latency of the samples behind it
(``python -m bench.fleet --station-arg=--no-rrd`` shows the difference). :class:`ViewProcess` has
:class:`~monitor.viewer.RerunViewer`'s interface; the sender applies the view's gate
(:class:`~monitor.viewer.ViewGate`) and hands what passes, as the bytes it arrived in, to a spawned
child (``fork`` after ``zenoh.open`` hangs the child: middleware.md) through two bounded queues:

- telemetry: dropped and counted when the view falls behind, never blocking the recorder;
- notes (alarms, the monitor's events, link figures, focus, each robot's presence and staleness):
  drained first by the child, so an alarm is never behind telemetry; past their bound they are
  dropped and counted too.

The child ends when it is told to (:meth:`ViewProcess.close`, which finishes the .rrd), and also when
the station dies however it dies: the kernel sends it SIGTERM (``PR_SET_PDEATHSIG``), on which it
finishes the .rrd with what it has. If the child itself dies, the station raises one alarm (the live
view is frozen) and records on.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import multiprocessing
import os
import queue
import signal
import sys
from pathlib import Path
from typing import Any

from monitor.records import LinkStats, MonitorEvent
from monitor.viewer import ViewGate
from protocol.codec import Decoder, encode
from protocol.messages import TOPIC_MESSAGES, Message, TipPose

#: Every message type the view is sent, by class name (the child decodes the payload again).
TOPIC_TYPES: dict[str, type[Message]] = {cls.__name__: cls for cls in (*TOPIC_MESSAGES.values(), TipPose)}

logger = logging.getLogger(__name__)

_PR_SET_PDEATHSIG = 1
#: Longest wait for the child to finish the .rrd on close.
CLOSE_TIMEOUT_S = 15.0


def _die_with_parent() -> None:
    """SIGTERM when the station's process ends, even by SIGKILL (Linux; elsewhere a no-op)."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


def _serve(rrd_path: str, recording_id: str, rate_hz: float, scene_rate_hz: float | None, live: str | None,
           max_queue: int, telemetry: Any, notes: Any, result: Any, log_level: int, parent_pid: int) -> None:
    """The child: forward from the two queues to a RerunViewer until told to close or terminated."""
    _die_with_parent()
    if os.getppid() != parent_pid:  # the station died before the line above: nobody to serve
        return
    logging.basicConfig(level=log_level, format="%(asctime)s %(levelname)s pin-view %(name)s: %(message)s")

    def on_term(_signum: int, _frame: object) -> None:
        raise SystemExit(0)

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the station's Ctrl-C is the station's to handle
    from monitor.viewer import RerunViewer

    viewer = RerunViewer(Path(rrd_path), recording_id=recording_id, rate_hz=rate_hz, live=live,
                         max_queue=max_queue, gated=False, scene_rate_hz=scene_rate_hz)
    decoder = Decoder()
    try:
        while True:
            while True:  # notes first: an alarm is never behind telemetry
                try:
                    note = notes.get_nowait()
                except queue.Empty:
                    break
                _dispatch(viewer, note)
            try:
                item = telemetry.get(timeout=0.05)
            except queue.Empty:
                continue
            if item is None:
                break
            key, type_name, payload = item
            msg = decoder.decode(key, TOPIC_TYPES[type_name], payload)  # validated by the recorder already
            if msg is not None:
                viewer.submit(key, msg)
        while True:  # the notes sent before close
            try:
                _dispatch(viewer, notes.get_nowait())
            except queue.Empty:
                break
    finally:
        viewer.close()
        with contextlib.suppress(Exception):
            result.put({"dropped": viewer.dropped, "notes_dropped": viewer.notes_dropped, "logged": viewer.logged})


def _dispatch(viewer: Any, note: tuple[str, Any]) -> None:
    kind, body = note
    if kind == "alarm":
        viewer.alarm(body)
    elif kind == "event":
        viewer.monitor_event(body)
    elif kind == "link":
        viewer.link(body)
    elif kind == "focus":
        viewer.set_focus(body)
    elif kind == "presence":
        viewer.presence(*body)
    elif kind == "stale":
        viewer.stale(*body)


class ViewProcess:
    """:class:`~monitor.viewer.RerunViewer`'s interface, the view running in a child process.

    Example::

        view = ViewProcess(Path("session.rrd"), recording_id=session_id)
        view.submit(key, msg)          # non-blocking; gated, then dropped (counted) if the view lags
        view.alarm("device r1 LOST")
        view.close()                   # the .rrd finished; view.dropped counts both sides' drops
    """

    def __init__(self, rrd_path: Path, *, recording_id: str, rate_hz: float = 30.0, max_queue: int = 2000,
                 live: str | None = None, scene_rate_hz: float | None = None) -> None:
        """As :class:`~monitor.viewer.RerunViewer`'s (``scene_rate_hz``: the 3D scene's rate per robot)."""
        self.path = Path(rrd_path)
        ctx = multiprocessing.get_context("spawn")
        self._telemetry = ctx.Queue(maxsize=max_queue)
        self._notes = ctx.Queue(maxsize=500)
        self._result = ctx.Queue()
        for q in (self._telemetry, self._notes):
            q.cancel_join_thread()  # a stalled child must never hold the station's exit
        self._gate = ViewGate(rate_hz)
        self.dropped = 0
        self.notes_dropped = 0
        self.logged = 0
        self._closed = False
        self._proc = ctx.Process(target=_serve, name="pin-view", daemon=True,
                                 args=(str(self.path), recording_id, rate_hz, scene_rate_hz, live, max_queue,
                                       self._telemetry, self._notes, self._result,
                                       logging.getLogger().getEffectiveLevel(), os.getpid()))
        self._proc.start()

    @property
    def pid(self) -> int | None:
        return self._proc.pid

    @property
    def alive(self) -> bool:
        return self._proc.is_alive()

    @property
    def exitcode(self) -> int | None:
        return self._proc.exitcode

    def submit(self, key: str, msg: Message, payload: bytes | None = None) -> None:
        """``payload``: ``msg`` as received (sent as it is: pickling the model costs 20 times more)."""
        if not self._gate.wanted(msg):
            return
        try:
            self._telemetry.put_nowait((key, type(msg).__name__, payload if payload is not None else encode(msg)))
        except queue.Full:
            self.dropped += 1

    def _note(self, kind: str, body: object) -> None:
        try:
            self._notes.put_nowait((kind, body))
        except queue.Full:
            self.notes_dropped += 1

    def alarm(self, text: str) -> None:
        self._note("alarm", text)

    def monitor_event(self, event: MonitorEvent) -> None:
        self._note("event", event)

    def presence(self, robot: str, presence: str | None) -> None:
        self._note("presence", (robot, presence))

    def stale(self, robot: str, stale: bool) -> None:
        self._note("stale", (robot, stale))

    def link(self, stats: LinkStats) -> None:
        self._note("link", stats)

    def set_focus(self, robot: str | None) -> None:
        self._note("focus", robot)

    def close(self) -> None:
        """Tell the child to finish the .rrd and wait for it (at most :data:`CLOSE_TIMEOUT_S`)."""
        if self._closed:
            return
        self._closed = True
        if not self._proc.is_alive():
            logger.error("the Rerun view's process had ended (exit code %s): %s is as it left it",
                         self._proc.exitcode, self.path)
            return
        try:
            self._telemetry.put(None, timeout=2.0)
        except queue.Full:
            logger.error("the Rerun view is stalled: %s is closed without its last queued messages", self.path)
            self._proc.terminate()  # SIGTERM: the child still finishes the file with what it has
        try:
            counts = self._result.get(timeout=CLOSE_TIMEOUT_S)  # before join: the child's put must drain
        except queue.Empty:
            counts = {}
            logger.error("the Rerun view %s did not finish in %.0f s: it is stopped", self.path, CLOSE_TIMEOUT_S)
            self._proc.kill()
        self._proc.join(timeout=5.0)
        self.dropped += int(counts.get("dropped", 0))
        self.notes_dropped += int(counts.get("notes_dropped", 0))
        self.logged = int(counts.get("logged", 0))
