"""bench.step_response's figures: the per-run overshoot carries the wander, the seeds' mean does not."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench.lockstep import Run
from bench.step_response import errors_on, mean_response, overshoot_pct

DEPTH_MM, STEP_MM = 100.0, 0.5


def _run(seed: int, response, *, phi_rad: float = 0.0, wander=lambda z: 0.0) -> Run:
    """A 100 mm insertion traced every 0.05 mm: on the old line (x = 0) before half depth; after it the
    new line is the one from the entry to the target moved by 0.5 mm, and the tip is ``response(z)``
    (its error to the new line) plus ``wander(z)``; the bevel held at ``phi_rad``."""
    run = Run("mpc", DEPTH_MM, seed)
    z = np.round(np.arange(2000) * 0.05, 6)  # exact: 50.0 is a sample
    ref = np.where(z >= DEPTH_MM / 2, STEP_MM * z / DEPTH_MM, 0.0)
    x = np.where(z >= DEPTH_MM / 2, ref + [response(v) + wander(v) for v in z], 0.0)
    run.trace = {"depth_mm": list(z), "x_mm": list(x), "ref_x_mm": list(ref), "phi_rad": [phi_rad] * len(z)}
    return run


def _bump(z: float, peak_mm: float) -> float:
    """Starts 0.25 mm short of the new line at half depth, crosses it, peaks ``peak_mm`` beyond it at
    70 mm and is back on it from 80 mm."""
    if z < 60.0:
        return -0.25 * (60.0 - z) / 10.0
    return peak_mm * math.sin(math.pi * min(z - 60.0, 20.0) / 20.0) if z < 80.0 else 0.0


def test_the_seeds_mean_keeps_the_steps_overshoot_and_cancels_a_wander_the_runs_each_carry() -> None:
    wander = lambda z: 0.3 * math.sin(z / 3.0)  # noqa: E731 - in flight, opposite in the two seeds
    runs = [_run(1, lambda z: _bump(z, 0.1), wander=wander),
            _run(2, lambda z: _bump(z, 0.1), wander=lambda z: -wander(z))]
    shares = {1: 0.0, 2: 0.0}
    # each run's overshoot is its wander's: three times the step's own 20 % and more
    assert all(overshoot_pct(r, STEP_MM / 1e3) > 60.0 for r in runs)
    mean = mean_response(runs, shares)
    assert mean.overshoot_pct(STEP_MM / 1e3, rest=False) == pytest.approx(20.0, abs=0.5)
    # within 10 % of the step (0.05 mm) of the line: 2 mm before it is crossed at 60 mm
    assert mean.settled_after_mm(STEP_MM / 1e3) == pytest.approx(8.0, abs=0.15)
    # the two seeds differ by the wander: its standard error is large where the wander is
    assert mean.largest_sem_pct(STEP_MM / 1e3, rest=False) > 50.0


def test_the_tip_at_rest_is_the_loaded_tip_less_the_share_along_the_bevel() -> None:
    shares = {1: 0.3, 2: 0.3}
    along = [_run(s, lambda z: _bump(z, 0.2) + 0.3) for s in (1, 2)]  # the bevel along +x: its share ahead
    across = [_run(s, lambda z: _bump(z, 0.2), phi_rad=math.pi / 2) for s in (1, 2)]  # across: none in x
    for runs in (along, across):
        mean = mean_response(runs, shares)
        assert mean.overshoot_pct(STEP_MM / 1e3, rest=True) == pytest.approx(40.0, abs=0.5)
        assert overshoot_pct(runs[0], STEP_MM / 1e3, shares[1]) == pytest.approx(40.0, abs=0.5)
    assert mean_response(along, shares).overshoot_pct(STEP_MM / 1e3, rest=False) == pytest.approx(100.0, abs=0.5)


def test_the_old_lines_samples_and_a_step_back_are_not_read_as_the_new_lines() -> None:
    run = _run(1, lambda z: -0.25 * (60.0 - z) / 10.0 if z < 60.0 else 0.0)
    t = run.trace
    # a hold that steps the rail back 1 mm and forward again, far off the line: not the insertion's
    i = t["depth_mm"].index(next(z for z in t["depth_mm"] if z >= 80.0))
    for k, v in (("depth_mm", [79.0, 79.5]), ("x_mm", [5.0, 5.0]), ("ref_x_mm", [0.4, 0.4]), ("phi_rad", [0.0, 0.0])):
        t[k][i:i] = v
    loaded, rest = errors_on(run, 0.0, np.array([50.0, 55.0, 79.5]))
    # at half depth: the first sample after the step (0.25 mm short of the new line), not a mix with the
    # one before it, which lies on the old line
    assert loaded[0] == pytest.approx(-0.25, abs=1e-9) and loaded[1] == pytest.approx(-0.125, abs=1e-9)
    assert loaded[2] == pytest.approx(0.0, abs=1e-9) and np.array_equal(loaded, rest)
