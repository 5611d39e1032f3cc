"""The clinical cycle again and again on the real stack: withdraw on abort, arm and insert once more.

``bench.soak`` runs sim, device and station as processes and drives one needle's cycle (arm, insert,
rest at the target, abort as a withdrawal to the skin, reset) until its time is up. The default run
holds two cycles; the 10-minute soaks (the simulated stack's 100 Hz, the robot's 500 Hz, the issue's
1 kHz) are marked ``soak`` (``pytest -m soak``).
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from bench.soak import CommandRefused, SoakResult, arm_when_ready, soak
from bench.stack import is_deadline_fault
from device.config import load_config
from monitor.operator import CommandResult
from protocol.messages import Command, CommandAck, CommandKind, DeviceState
from tests.conftest import unless_stolen

#: The tip at rest from the truth (as the e2e demo's bound: the study's largest at 60 mm is 0.143 mm).
MAX_TRUE_ERROR_MM = 0.15
#: At most this share of periods late over a soak (issue 10, at 1 kHz: fewer than 0.5 %).
MAX_LATE_SHARE = 0.005


def _missed_a_deadline(r: SoakResult) -> bool:
    return any(is_deadline_fault(c.code, c.reason) for c in r.cycles) or r.late > MAX_LATE_SHARE * r.periods


def _check(r: SoakResult) -> None:
    cycles = "; ".join(f"{c.number}: {c.outcome}" for c in r.cycles)
    assert r.ok, f"{cycles}; safe states: {r.safe_states}"
    retract_to_mm = load_config().safety.retract_to_m * 1e3
    for c in r.cycles:
        assert c.true_error_mm < MAX_TRUE_ERROR_MM, cycles
        # the abort withdrew the needle to the skin (the supervisor's end of RETRACTING), not merely stopped it
        assert 0.0 <= c.withdrawn_to_mm <= retract_to_mm + 0.1, c
    assert r.late <= MAX_LATE_SHARE * r.periods, (r.late, r.periods)
    assert r.periods > 0 and r.recorded > r.periods  # the station recorded every period's keys and more
    assert not any(r.gaps.values()), r.gaps
    # the device's timing windows: disjoint and inside the run (none over the device's warm-up), so
    # that together they cover the run once at most
    assert r.windows and sum(w.window_periods for w in r.windows) <= r.periods + r.telemetry_dropped, \
        (len(r.windows), r.periods)
    assert all(0.0 < w.work_s < w.tick_s for w in r.windows)


class _Device:
    """The operator's side of a device that answers arms from a script (the soak's retry is logic)."""

    def __init__(self, answers: list[tuple[bool, str]]) -> None:
        self.answers, self.sent = answers, 0

    def send(self, robot_id: str, kind: CommandKind) -> CommandResult:
        accepted, detail = self.answers[min(self.sent, len(self.answers) - 1)]
        self.sent += 1
        cmd = Command(robot_id=robot_id, t_ns=1, command=kind, issuer="t")
        ack = CommandAck(robot_id=robot_id, seq=0, t_ns=1, command_id=cmd.command_id, command=kind,
                         accepted=accepted, state=DeviceState.ARMING if accepted else DeviceState.IDLE,
                         detail=detail, drives_stopped=False)
        return CommandResult(cmd, ack, 0.001, "query")


def test_the_soak_arms_again_while_the_device_says_it_is_not_ready_and_no_longer() -> None:
    not_ready = (False, "arm refused: the device is not ready: the last CAN cycle was incomplete (3 since the start)")
    device = _Device([not_ready, not_ready, (True, "arm from t")])
    assert arm_when_ready(device, wait_s=5.0) == (not_ready[1],) * 2 and device.sent == 3  # type: ignore[arg-type]
    with pytest.raises(CommandRefused, match="no monitoring station"):  # any other refusal: at once
        arm_when_ready(_Device([(False, "arm refused: no monitoring station is connected")]), wait_s=5.0)  # type: ignore[arg-type]
    always = _Device([not_ready])
    with pytest.raises(CommandRefused, match="not ready"):  # still not ready when the wait is over
        arm_when_ready(always, wait_s=0.3)  # type: ignore[arg-type]
    assert 2 <= always.sent <= 4  # one try every 0.2 s


def test_an_aborted_needle_is_withdrawn_and_the_robot_inserts_again(tmp_path: Path) -> None:
    r, _attempts = unless_stolen(
        lambda k: soak(10.0, max_cycles=2, depth_mm=30.0, keep=tmp_path / f"attempt-{k + 1}"),
        lambda r: r.ok and r.late <= MAX_LATE_SHARE * r.periods, _missed_a_deadline)
    assert len(r.cycles) == 2
    _check(r)
    assert all(not math.isnan(c.insertion_s) and c.insertion_s > 1.0 for c in r.cycles)


@pytest.mark.soak
@pytest.mark.timeout(15 * 60)  # ten minutes of cycles, the stack's start and the recording read back
@pytest.mark.parametrize("rate_hz", [100.0, 500.0, 1000.0])
def test_ten_minutes_of_needles_without_a_fault(tmp_path: Path, rate_hz: float) -> None:
    # issue 10's soak (at 1 kHz, the robot's 500 Hz, and the simulated stack's 100 Hz): no retry, a
    # burst of the host that faults the device fails it
    r = soak(10.0, rate_hz=rate_hz, depth_mm=40.0, keep=tmp_path)
    _check(r)
    assert r.wall_s >= 600.0 and len(r.cycles) >= 10
    for name, first in r.rss_first_mb.items():  # no process grows as the cycles go on
        assert r.rss_last_mb[name] - first < 50.0, (name, r.rss_first_mb, r.rss_last_mb)
