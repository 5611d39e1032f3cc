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


def test_the_study_writes_the_records_the_table_and_the_figures(tmp_path: Path) -> None:
    out = tmp_path / "study.json"
    assert main(["--scenario", "paper", "--depths-mm", "25", "--controllers", "mpc,mpc-no-rotation,pid",
                 "--seeds", "2", "--jobs", "2", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert [r["controller"] for r in data["records"]] == ["mpc", "mpc-no-rotation", "pid"]
    for record in data["records"]:
        assert FIELDS <= set(record) and record["seeds"] == 2 and set(record["mean_mm"]) == {"x", "y", "z"}
        assert record["faults"] == 0 and record["max_lateral_mm"] >= record["mean_abs_lateral_mm"] > 0
    mpc, fixed, pid = data["records"]
    assert mpc["mpc_solve_p99_ms"] > 0 and pid["mpc_solve_p99_ms"] is None  # the MPC's solves are timed
    assert fixed["flips"] == 0 and mpc["flips"] > 0
    assert data["paper_mm"]["sd"] == 0.13
    table = out.with_suffix(".md").read_text()
    assert "| mpc-no-rotation | 25 |" in table and "MPC / PID:" in table
    figures = sorted(p.name for p in (tmp_path / "study-plots").iterdir())
    assert figures == ["accuracy_by_depth.png", "fig4_deflection.png", "fig5_heading.png", "fig6_wrench.png",
                       "fig7_mpc_vs_pid.png"]
    import matplotlib.image

    image = matplotlib.image.imread(tmp_path / "study-plots" / "fig4_deflection.png")
    assert image.shape[0] > 300 and image.shape[1] > 600 and image.std() > 0.01  # a picture, not a blank
    assert aggregate([run_once(load_scenario("paper"), "pid", 0.03, seed=0)])["faults"] == 0
