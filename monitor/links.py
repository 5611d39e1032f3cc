"""Each robot's link as a station sees it: latency with the clock offset measured, not assumed.

A tip pose's raw latency is its arrival (the station's clock) minus its ``t_ns`` (the device's
clock). On one host the two clocks are one; across hosts they differ by whatever the site's NTP or
PTP leaves, which can be more than the latency itself. So the station measures the offset: every
``probe_period_s`` it queries the device's ``info`` (answered with the device's clock at the moment of
the reply, :class:`protocol.messages.DeviceInfo`) and takes, NTP-style, offset = device time minus the
midpoint of the query's send and receive times, with half the round trip as its bound; of the last
``probes_kept`` probes the one with the shortest round trip is used. Latency = raw + offset.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from monitor.records import LinkStats
from protocol.stats import percentile

logger = logging.getLogger(__name__)

#: ``probe(robot) -> (t_send_ns, device_t_ns, t_receive_ns)`` or None: one clock probe.
Probe = Callable[[str], tuple[int, int, int] | None]


@dataclass(frozen=True)
class ClockSample:
    offset_ns: int  # device clock minus station clock
    rtt_ns: int


class LinkMonitor:
    """Collects raw latencies (the recorder's writer thread) and clock probes (its own thread);
    :meth:`stats` gives a robot's :class:`LinkStats` (any thread)."""

    def __init__(self, probe: Probe, *, probe_period_s: float = 2.0, probes_kept: int = 8,
                 window_s: float = 5.0, max_samples: int = 20_000) -> None:
        self._probe = probe
        self._probe_period_s = probe_period_s
        self._window_ns = int(window_s * 1e9)
        self.window_s = window_s
        self._lat: dict[str, collections.deque[tuple[int, int]]] = {}
        self._clock: dict[str, collections.deque[ClockSample]] = {}
        self._probes_kept = probes_kept
        self._max_samples = max_samples
        self._lock = threading.Lock()
        self._robots: set[str] = set()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="clock-probe", daemon=True)

    def start(self) -> LinkMonitor:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)

    def watch(self, robot: str) -> None:
        """Probe this robot's clock from now on (a device came online)."""
        with self._lock:
            self._robots.add(robot)

    def forget(self, robot: str) -> None:
        with self._lock:
            self._robots.discard(robot)

    def on_latency(self, robot: str, raw_ns: int) -> None:
        """A tip pose's arrival minus its ``t_ns`` (recorder thread: an append, and the samples older
        than the window dropped, so that a robot's window holds its last ``window_s``, not its last
        ``max_samples``, and the station's memory does not fill it at a slow rate)."""
        q = self._lat.get(robot)
        if q is None:
            q = self._lat.setdefault(robot, collections.deque(maxlen=self._max_samples))
        now = time.monotonic_ns()
        q.append((now, raw_ns))
        while now - q[0][0] > self._window_ns:
            q.popleft()

    def add_probe(self, robot: str, t_send_ns: int, device_ns: int, t_receive_ns: int) -> ClockSample:
        sample = ClockSample(device_ns - (t_send_ns + t_receive_ns) // 2, t_receive_ns - t_send_ns)
        with self._lock:
            self._clock.setdefault(robot, collections.deque(maxlen=self._probes_kept)).append(sample)
        return sample

    def clock(self, robot: str) -> ClockSample | None:
        """The best recent probe (shortest round trip), or None before the first."""
        with self._lock:
            probes = list(self._clock.get(robot, ()))
        return min(probes, key=lambda p: p.rtt_ns) if probes else None

    def _run(self) -> None:
        while not self._stop.wait(self._probe_period_s):
            with self._lock:
                robots = sorted(self._robots)
            for robot in robots:
                try:
                    got = self._probe(robot)
                except Exception:  # noqa: BLE001 - a failed probe is a missing figure, never a dead thread
                    logger.exception("clock probe of %s failed", robot)
                    continue
                if got is not None:
                    self.add_probe(robot, *got)

    def stats(self, robot: str, *, messages: int, gaps: int, backlog: int) -> LinkStats:
        now = time.monotonic_ns()
        q = self._lat.get(robot)
        raw = [r for t, r in list(q) if now - t <= self._window_ns] if q is not None else []
        clock = self.clock(robot)
        offset = clock.offset_ns if clock is not None else 0
        lat_ms = [(r + offset) / 1e6 for r in raw]
        return LinkStats(
            t_ns=time.time_ns(), robot_id=robot, window_s=self.window_s, samples=len(lat_ms),
            latency_p50_ms=percentile(lat_ms, 0.5) if lat_ms else None,
            latency_p99_ms=percentile(lat_ms, 0.99) if lat_ms else None,
            latency_max_ms=max(lat_ms) if lat_ms else None,
            clock_offset_ms=clock.offset_ns / 1e6 if clock is not None else None,
            clock_uncertainty_ms=clock.rtt_ns / 2e6 if clock is not None else None,
            messages=messages, gaps=gaps, backlog=backlog)
