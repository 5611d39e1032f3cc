"""The lockstep study harness and the study's statistics: deterministic per seed, faults apart, paired tests."""

from __future__ import annotations

import json
import math
import random
from pathlib import Path

import pytest

from bench.lockstep import OUT_OF_TIME, Run, run_once
from bench.study import EVALUATION_SEED_BASE, aggregate, bootstrap_ci, holm, main, paired_p_value, table
from protocol.stats import percentile
from sim.scenario import load_scenario

FIELDS = {"controller", "depth_mm", "seeds", "seed_list", "mean_mm", "sd_mm", "mean_abs_lateral_mm",
          "mean_abs_lateral_ci95_mm", "p95_lateral_mm", "max_lateral_mm", "cut_path_rms_lateral_mm",
          "cut_path_max_lateral_mm", "cut_path_max_ci95_mm", "cut_path_max_p95_mm", "revolutions", "faults",
          "fault_reasons", "success_rate", "flips", "final_heading_deg", "peak_force_n", "peak_torque_nm",
          "mpc_solve_p99_ms", "estimate_rest_error_mm", "reacquisitions", "reacquisitions_refused"}


def test_a_lockstep_run_is_a_function_of_its_seed_and_reaches_the_depth() -> None:
    sc = load_scenario("paper")
    a, b = run_once(sc, "pid", 0.03, seed=3), run_once(sc, "pid", 0.03, seed=3)
    assert a.error_mm == b.error_mm and a.turned_rad == b.turned_rad  # deterministic, whatever the scheduling
    assert a.cut_path_mm == b.cut_path_mm
    assert a.state == "TARGET_REACHED" and abs(a.error_mm[2]) < 0.05
    # the cut path: one sample per 0.5 mm over the second half (15 mm), each the tip's distance from the line
    assert 28 <= len(a.cut_path_mm) <= 31 and a.cut_path_max_mm >= a.cut_path_rms_mm > 0
    assert a.cut_path_max_mm <= a.path_max_lateral_mm
    c = run_once(sc, "pid", 0.03, seed=4)
    assert c.error_mm != a.error_mm


def test_a_run_still_inserting_at_its_time_limit_is_out_of_time_not_a_success() -> None:
    from device.config import DeviceConfig

    cfg = DeviceConfig()
    creeping = cfg.model_copy(update={"limits": cfg.limits.model_copy(  # creeps (0.2 mm/s) from 0.2 N axial
        update={"slow_from_ft_fraction": 0.01, "creep_at_ft_fraction": 0.02})})
    run = run_once(load_scenario("paper"), "pid", 0.03, seed=3, device_config=creeping)
    limit_s = 0.03 / cfg.limits.max_insertion_speed_m_s * 4 + 5
    assert run.state == OUT_OF_TIME and run.faulted and run.reason == f"still inserting after {limit_s:.0f} s"
    assert run.insertion_s == pytest.approx(limit_s, abs=0.01)
    assert run.error_mm[2] < -20.0  # scored where it was: far short of the target


def test_controllers_differ_as_designed() -> None:
    sc = load_scenario("paper", {"tip.bevel_angle_deg": 0.0, "template.offset_mm": 0.0})
    open_loop = run_once(sc, "open-loop", 0.05, seed=1)
    flip = run_once(sc, "flip", 0.05, seed=1)
    spin = run_once(sc, "duty-cycle", 0.05, seed=1)
    assert open_loop.revolutions == 0 and 0.45 < flip.revolutions < 0.6 and spin.revolutions > 10
    assert abs(flip.error_mm[0]) < abs(open_loop.error_mm[0])  # one flip at half depth halves the drift
    assert spin.lateral_mm < open_loop.lateral_mm  # spinning averages the bevel out


def _run(seed: int, lateral: float, *, state: str = "TARGET_REACHED", reason: str = "") -> Run:
    r = Run("pid", 50.0, seed, error_mm=(lateral, 0.0, 0.0), cut_path_mm=[lateral, 2 * lateral], state=state,
            reason=reason, estimate_error_mm=(0.01, 0.0))
    return r


def test_faulted_runs_are_counted_apart_and_left_out_of_the_accuracy_statistics() -> None:
    runs = [_run(s, 0.1 * (s + 1)) for s in range(4)] + [_run(9, 7.0, state="FAULT", reason="tip off the line")]
    runs[1].reacquisitions = 2
    runs[4].reacquisitions_refused = 1  # the tracker refused where the run then faulted: counted all the same
    rec = aggregate(runs)
    assert rec["reacquisitions"] == 2 and rec["reacquisitions_refused"] == 1
    assert rec["seeds"] == 5 and rec["faults"] == 1 and rec["success_rate"] == pytest.approx(0.8)
    assert rec["fault_reasons"] == {"tip off the line": 1}
    assert rec["max_lateral_mm"] == pytest.approx(0.4)  # the faulted run's 7 mm is not in it
    assert rec["mean_abs_lateral_mm"] == pytest.approx(0.25)
    assert rec["cut_path_max_lateral_mm"] == pytest.approx(0.5)  # mean of the per-seed max 0.2 .. 0.8
    lo, hi = rec["mean_abs_lateral_ci95_mm"]  # type: ignore[misc]
    assert 0.1 <= lo < 0.25 < hi <= 0.4
    only_faults = aggregate([_run(1, 3.0, state="HOLD", reason="x")])
    assert only_faults["success_rate"] == 0.0 and "mean_abs_lateral_mm" not in only_faults
    header, rule, *rows = [line for line in table([rec, only_faults], "x", [1]).splitlines() if line.startswith("|")]
    assert len(rows) == 2 and {row.count("|") for row in rows} == {header.count("|")} == {rule.count("|")}


def test_the_paired_test_sees_a_consistent_difference_and_not_noise() -> None:
    rng = random.Random(5)
    ref = [rng.uniform(0.02, 0.1) for _ in range(30)]
    worse = [r + 0.05 + rng.gauss(0, 0.01) for r in ref]
    same = [r + rng.gauss(0, 0.02) for r in ref]
    assert paired_p_value(worse, ref) < 1e-6
    assert paired_p_value(same, ref) > 0.01
    assert paired_p_value(ref, worse) > 0.99  # one-sided: better is not "worse"
    assert paired_p_value(ref, ref) == 1.0


def test_holm_adjusts_step_down_and_keeps_the_order() -> None:
    assert holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    assert holm([0.5, 0.001]) == pytest.approx([0.5, 0.002])
    assert holm([0.3, 0.2]) == pytest.approx([0.4, 0.4])  # monotone: never below a smaller p's adjustment
    assert holm([0.9, 0.8]) == [1.0, 1.0]  # capped at 1


def test_bootstrap_interval_covers_the_mean_and_shrinks_with_more_seeds() -> None:
    rng = random.Random(1)
    few = [rng.gauss(1.0, 0.3) for _ in range(10)]
    many = [rng.gauss(1.0, 0.3) for _ in range(200)]
    lo_f, hi_f = bootstrap_ci(few)
    lo_m, hi_m = bootstrap_ci(many)
    assert lo_f < sum(few) / 10 < hi_f and lo_m < sum(many) / 200 < hi_m
    assert hi_m - lo_m < (hi_f - lo_f) * 0.5


def test_percentile_is_nearest_rank() -> None:
    values = list(range(1, 101))
    assert percentile(values, 0.99) == 99 and percentile(values, 0.5) == 50 and percentile(values, 1.0) == 100
    assert percentile([3.0], 0.95) == 3.0 and percentile(values, 0.0) == 1


def test_the_study_writes_the_records_the_table_and_the_figures(tmp_path: Path) -> None:
    out = tmp_path / "study.json"
    assert main(["--scenario", "paper", "--depths-mm", "25", "--controllers", "mpc,mpc-no-rotation,pid",
                 "--seeds", "2", "--jobs", "2", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["seed_base"] == EVALUATION_SEED_BASE and data["seeds"] == 2
    assert [r["controller"] for r in data["records"]] == ["mpc", "mpc-no-rotation", "pid"]
    for record in data["records"]:
        assert FIELDS <= set(record) and record["seeds"] == 2 and set(record["mean_mm"]) == {"x", "y", "z"}
        assert record["seed_list"] == [EVALUATION_SEED_BASE, EVALUATION_SEED_BASE + 1]
        assert record["faults"] == 0 and record["max_lateral_mm"] >= record["mean_abs_lateral_mm"] > 0
        assert record["success_rate"] == 1.0
    mpc, fixed, pid = data["records"]
    assert mpc["mpc_solve_p99_ms"] > 0 and pid["mpc_solve_p99_ms"] is None  # the MPC's solves are timed
    assert fixed["revolutions"] == 0 and mpc["revolutions"] > 0
    for baseline in (fixed, pid):
        assert 0.0 < baseline["p_value_final_vs_mpc"] <= 1.0 and 0.0 < baseline["p_value_path_vs_mpc"] <= 1.0
    assert "p_value_final_vs_mpc" not in mpc
    table = out.with_suffix(".md").read_text()
    assert "| mpc-no-rotation | 25 | 2/2 |" in table
    assert "| tracker re-acquired (refused) | faults |" in table and "| 0 (0) | - |" in table
    figures = sorted(p.name for p in (tmp_path / "study-plots").iterdir())
    assert figures == ["accuracy_by_depth.png", "fig4_deflection.png", "fig5_heading.png", "fig6_wrench.png",
                       "fig7_mpc_vs_pid.png", "fig8_swing.png"]
    import matplotlib.image

    image = matplotlib.image.imread(tmp_path / "study-plots" / "fig4_deflection.png")
    assert image.shape[0] > 300 and image.shape[1] > 600 and image.std() > 0.01  # a picture, not a blank
    assert not math.isnan(mpc["estimate_rest_error_mm"])


def test_the_tuning_objective_prices_a_stress_fault_and_only_its_share() -> None:
    """The guarded search (``bench.tune --stress-scenario``): a stress run that faulted adds 5 x its
    share to J, its accuracy nothing (the target's drift is the same for every controller)."""
    from bench.tune import objective

    runs = [_run(s, 0.1) for s in range(4)]
    plain = objective(runs)
    calm = objective(runs, [_run(s, 2.0) for s in range(4)])
    held = objective(runs, [_run(s, 2.0) for s in range(3)] + [_run(3, 2.0, state="HOLD", reason="x")])
    assert calm["J"] == pytest.approx(plain["J"]) and calm["stress_fault_share"] == 0.0
    assert held["J"] == pytest.approx(plain["J"] + 5.0 * 0.25) and held["stress_fault_share"] == 0.25


def test_the_tuning_objective_charges_each_insertion_for_its_turns_beyond_the_cap_when_asked() -> None:
    """The goal is at most 4 revolutions per insertion. The shipped objective prices the mean beyond 4,
    which a 1-revolution run hides a 7-revolution one behind; ``cap_price_mm`` charges each run."""
    from bench.tune import MEAN_REVOLUTION_PRICE_MM, REVOLUTIONS_CAP, objective

    def turning(seed: int, revs: float) -> Run:
        r = _run(seed, 0.1)
        r.turned_rad = revs * 2.0 * math.pi
        return r

    even, spread, many = [turning(0, 4.0), turning(1, 4.0)], [turning(0, 1.0), turning(1, 7.0)], [turning(0, 6.0)]
    assert objective(even)["revolutions"] == pytest.approx(objective(spread)["revolutions"]) == REVOLUTIONS_CAP
    assert objective(spread)["J"] == pytest.approx(objective(even)["J"])  # the mean: the same J
    assert objective(many)["J"] - objective([turning(0, 4.0)])["J"] == pytest.approx(2.0 * MEAN_REVOLUTION_PRICE_MM)
    capped = {name: objective(runs, cap_price_mm=0.5) for name, runs in (("even", even), ("spread", spread))}
    assert capped["even"]["revolutions_over_cap"] == 0.0 and capped["spread"]["revolutions_over_cap"] == 1.5
    assert capped["spread"]["J"] - capped["even"]["J"] == pytest.approx(1.5 * 0.5)


def test_the_elastic_share_is_measured_in_the_seeds_plant_and_the_cut_path_stays_above_it() -> None:
    """bench.path_bound's floor: the loaded tip's lead over the tip at rest grows with the seed's bevel
    force and falls with its tissue's stiffness, and a steered insertion in that plant cuts a path
    whose max over the second half is above it (realistic, 50 mm: seeds 1009, the stiffest tissue
    and the weakest bevel of the first ten, and 1004, the softest and the strongest)."""
    from bench.path_bound import elastic_share_mm

    sc = load_scenario("realistic")
    stiff, soft = elastic_share_mm(sc, 0.05, 1009), elastic_share_mm(sc, 0.05, 1004)
    # measured 0.29 and 0.89 mm at 100 mm; the calibration's 2.7 mm per N at 0.13 and 0.20 N bounds neither
    assert 0.2 < stiff < 0.4 and 0.7 < soft < 1.0
    run = run_once(sc, "mpc", 0.05, 1009)
    assert run.state == "TARGET_REACHED"
    assert stiff < run.cut_path_max_mm < stiff + 0.4
