"""The station's per-robot link figures (monitor.links): the latency window and the measured clock offset."""

from __future__ import annotations

import time

from monitor.links import LinkMonitor


def _monitor(window_s: float) -> LinkMonitor:
    return LinkMonitor(lambda _robot: None, window_s=window_s)  # not started: no probe thread


def test_latency_is_corrected_by_the_probe_with_the_shortest_round_trip() -> None:
    links = _monitor(5.0)
    for raw_ms in (1.0, 2.0, 3.0):  # arrival minus t_ns on the station's clock against the device's
        links.on_latency("r1", int(raw_ms * 1e6))
    # the device's clock is 10 ms behind the station's: a probe sent at 0 and answered at 2 ms saw it at
    # -9 ms (its midpoint 1 ms); a slower probe's estimate (round trip 10 ms) is off by 4 ms and not used
    links.add_probe("r1", 0, -9_000_000, 2_000_000)
    links.add_probe("r1", 100_000_000, 91_000_000, 110_000_000)
    stats = links.stats("r1", messages=3, gaps=0, backlog=0)
    assert stats.clock_offset_ms == -10.0 and stats.clock_uncertainty_ms == 1.0
    assert stats.samples == 3 and stats.latency_max_ms == 3.0 - 10.0
    assert links.stats("r2", messages=0, gaps=0, backlog=0).latency_p50_ms is None  # no robot, no figure


def test_the_latency_window_keeps_only_its_last_window_s_of_samples() -> None:
    links = _monitor(0.05)
    for _ in range(200):
        links.on_latency("r1", 1_000_000)
    time.sleep(0.1)  # every sample so far is older than the window
    links.on_latency("r1", 2_000_000)
    stats = links.stats("r1", messages=201, gaps=0, backlog=0)
    assert stats.samples == 1 and stats.latency_p50_ms == 2.0
    # and they are gone from memory, not only left out of the figures: a slow robot's window does
    # not fill up to the cap over a session
    assert len(links._lat["r1"]) == 1
