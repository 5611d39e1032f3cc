"""The lockstep study harness: the device's own loop against the emulated hardware, deterministic per seed."""

from __future__ import annotations

import json
from pathlib import Path

from bench.study import aggregate, main, run_once
from sim.scenario import load_scenario

FIELDS = {"controller", "depth_mm", "seeds", "mean_mm", "sd_mm", "mean_abs_lateral_mm", "p95_lateral_mm",
          "max_lateral_mm", "final_heading_deg", "flips", "peak_force_n", "peak_torque_nm", "mpc_solve_p99_ms"}


def test_a_lockstep_run_is_a_function_of_its_seed_and_reaches_the_depth() -> None:
    sc = load_scenario("paper")
    a, b = run_once(sc, "pid", 0.03, seed=3), run_once(sc, "pid", 0.03, seed=3)
    assert a.error_mm == b.error_mm and a.half_turns == b.half_turns  # deterministic, whatever the scheduling
    assert a.state == "TARGET_REACHED" and abs(a.error_mm[2]) < 0.05
    c = run_once(sc, "pid", 0.03, seed=4)
    assert c.error_mm != a.error_mm


def test_controllers_differ_as_designed() -> None:
    sc = load_scenario("paper", {"tip.bevel_angle_deg": 0.0, "template.offset_mm": 0.0})
    open_loop = run_once(sc, "open-loop", 0.05, seed=1)
    flip = run_once(sc, "flip", 0.05, seed=1)
    spin = run_once(sc, "duty-cycle", 0.05, seed=1)
    assert open_loop.half_turns == 0 and 0.9 < flip.half_turns < 1.2 and spin.half_turns > 20
    assert abs(flip.error_mm[0]) < abs(open_loop.error_mm[0])  # one flip at half depth halves the drift
    assert spin.lateral_mm < open_loop.lateral_mm  # spinning averages the bevel out


def test_the_study_writes_the_record_fields(tmp_path: Path) -> None:
    out = tmp_path / "study.json"
    assert main(["--scenario", "paper", "--depths-mm", "30", "--controllers", "pid", "--seeds", "2",
                 "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    record = data["records"][0]
    assert FIELDS <= set(record) and record["seeds"] == 2 and set(record["mean_mm"]) == {"x", "y", "z"}
    assert data["paper_mm"]["sd"] == 0.13
    assert aggregate([run_once(load_scenario("paper"), "pid", 0.03, seed=0)])["faults"] == 0
