"""The accuracy study: the device's own controllers against the sim, in lockstep, faster than real time.

    python -m bench.study --scenario paper|realistic|stress|FILE [--depths-mm 40,50,...,100]
        [--controllers mpc,mpc-no-rotation,pid,open-loop,flip,duty-cycle] [--seeds 30]
        [--seed-base 1000] [--jobs J] [--device-config FILE] --json OUT.json [--plots DIR]

Each run is ``bench.lockstep.run_once``: the device's loop, estimator and controller against the
emulated hardware, scored from the plant's truth, which the device never sees. Every controller sees
the same seeds (the plant randomisation of physics.md's protocol), drawn from the evaluation seeds
(``EVALUATION_SEED_BASE`` on); the controllers' parameters were tuned by bench/tune.py on the tuning
seeds below it, so no figure here comes from the seeds the parameters were chosen on.

A run that did not end at the target (a fault, a hold, out of time) is reported apart: its count,
its reasons and the success rate. The accuracy statistics are over the runs that succeeded.

OUT.json holds one record per (controller, depth):
- controller, depth_mm, seeds, faults, fault_reasons, success_rate;
- the error at rest (the true tip ``SETTLE_S`` after the insertion ends, minus the target):
  mean_mm and sd_mm (x, y, z), mean_abs_lateral_mm with mean_abs_lateral_ci95_mm (bootstrap),
  rms_lateral_mm, p95_lateral_mm, max_lateral_mm;
- the path the tip cut over the second half of the insertion (its distance from the straight line to
  the target): cut_path_rms_lateral_mm and cut_path_max_lateral_mm (each the mean over seeds of the
  per-seed figure), cut_path_max_ci95_mm, cut_path_max_p95_mm (95th percentile over seeds of the
  per-seed max), path_max_lateral_mm (the largest over the whole insertion and every seed);
- revolutions (mean over seeds; revolutions_max; flips: the mean half turns), final_heading_deg,
  peak_force_n, peak_torque_nm (the drives' efforts), peak_sensor_force_n (the F/T sensor's axial
  reading), lateral_force_energy_mj;
- estimate_rest_error_mm (the device's estimate at rest against the true tip, mean);
- mpc_solve_p50_ms / mpc_solve_p99_ms (the controller's compute time in the periods it solved);
- for every controller but the MPC: p_value_final_vs_mpc and p_value_path_vs_mpc, the one-sided paired
  Wilcoxon signed-rank test that the controller's error at rest (its cut-path max) is larger than the
  MPC's on the same seeds, Holm-corrected across the depths of that controller and metric.
Percentiles: protocol.stats (nearest rank). Next to it, OUT.md holds the table and the plots
directory figures like the paper's Figs 4-7.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import statistics
import sys
import time
from collections import Counter, defaultdict
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from scipy import stats as sps

from bench.lockstep import SETTLE_S, Run, run_once
from device.config import DeviceConfig, load_config
from device.controller import make_controller
from protocol.stats import percentile
from sim.scenario import Scenario, load_scenario

PAPER_MM = {"x": -0.09, "y": 0.19, "z": 0.12, "sd": 0.13}
EVALUATION_SEED_BASE = 1000  # evaluation seeds are this and up; tuning seeds (bench/tune.py) are below
REFERENCE = "mpc"
BOOTSTRAP_RESAMPLES = 4000


def bootstrap_ci(values: Sequence[float], *, seed: int = 0) -> tuple[float, float]:
    """The 95 % confidence interval of the mean of ``values`` (percentile bootstrap); NaN for under 2 values."""
    if len(values) < 2 or len(set(values)) < 2:
        m = statistics.fmean(values) if values else math.nan
        return (m, m)
    res = sps.bootstrap((np.asarray(values),), np.mean, n_resamples=BOOTSTRAP_RESAMPLES, confidence_level=0.95,
                        method="percentile", rng=np.random.default_rng(seed))
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def paired_p_value(baseline: Sequence[float], reference: Sequence[float]) -> float:
    """One-sided paired Wilcoxon signed-rank test that ``baseline`` exceeds ``reference`` (same seeds)."""
    diff = np.asarray(baseline) - np.asarray(reference)
    if len(diff) == 0 or not np.any(diff != 0.0):
        return 1.0
    return float(sps.wilcoxon(diff, alternative="greater").pvalue)


def holm(p_values: Sequence[float]) -> list[float]:
    """Holm's step-down adjustment of a family of p-values (scipy has Benjamini-Hochberg, not Holm)."""
    order = sorted(range(len(p_values)), key=lambda i: p_values[i])
    adjusted = [1.0] * len(p_values)
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (len(p_values) - rank) * p_values[i]))
        adjusted[i] = running
    return adjusted


def aggregate(runs: list[Run]) -> dict[str, object]:
    """One record per (controller, depth): faults apart, the accuracy statistics over the runs that succeeded."""
    ok = [r for r in runs if not r.faulted]
    reasons = Counter(r.reason or r.state for r in runs if r.faulted)
    record: dict[str, object] = {
        "controller": runs[0].controller, "depth_mm": runs[0].depth_mm, "seeds": len(runs),
        "seed_list": [r.seed for r in runs],
        "faults": len(runs) - len(ok), "fault_reasons": dict(sorted(reasons.items())),
        "faulted_seeds": [r.seed for r in runs if r.faulted],
        "success_rate": len(ok) / len(runs),
        # the estimator's re-acquisitions of the tracker, and the rows it refused them (all runs)
        "reacquisitions": sum(r.reacquisitions for r in runs),
        "reacquisitions_refused": sum(r.reacquisitions_refused for r in runs),
    }
    compute = [c for r in runs for c in r.compute_s]
    record["mpc_solve_p50_ms"] = percentile(compute, 0.5) * 1e3 if compute else None
    record["mpc_solve_p99_ms"] = percentile(compute, 0.99) * 1e3 if compute else None
    if not ok:
        return record
    lateral = [r.lateral_mm for r in ok]
    path_rms = [r.cut_path_rms_mm for r in ok]
    path_max = [r.cut_path_max_mm for r in ok]

    def axis(i: int) -> list[float]:
        return [r.error_mm[i] for r in ok]

    record.update({
        "mean_mm": {k: statistics.fmean(axis(i)) for i, k in enumerate("xyz")},
        "sd_mm": {k: statistics.stdev(axis(i)) if len(ok) > 1 else 0.0 for i, k in enumerate("xyz")},
        "mean_abs_lateral_mm": statistics.fmean(lateral), "mean_abs_lateral_ci95_mm": bootstrap_ci(lateral),
        "rms_lateral_mm": math.sqrt(statistics.fmean(v * v for v in lateral)),
        "p95_lateral_mm": percentile(lateral, 0.95), "max_lateral_mm": max(lateral),
        "cut_path_rms_lateral_mm": statistics.fmean(path_rms), "cut_path_max_lateral_mm": statistics.fmean(path_max),
        "cut_path_max_ci95_mm": bootstrap_ci(path_max), "cut_path_max_p95_mm": percentile(path_max, 0.95),
        "path_max_lateral_mm": max(r.path_max_lateral_mm for r in ok),
        "revolutions": statistics.fmean(r.revolutions for r in ok), "revolutions_max": max(r.revolutions for r in ok),
        "flips": statistics.fmean(2.0 * r.revolutions for r in ok),  # half turns, as the field was before
        "final_heading_deg": statistics.fmean(r.final_heading_deg for r in ok),
        "peak_force_n": max(r.peak_force_n for r in ok), "peak_torque_nm": max(r.peak_torque_nm for r in ok),
        "peak_sensor_force_n": max(r.peak_sensor_force_n for r in runs),
        "lateral_force_energy_mj": statistics.fmean(r.lateral_energy_mj for r in ok),
        "estimate_rest_error_mm": statistics.fmean(math.hypot(*r.estimate_error_mm) for r in ok),
    })
    return record


def compare(records: list[dict[str, object]], cells: dict[tuple[str, float], list[Run]]) -> None:
    """Add each baseline's Holm-corrected p-values against the MPC, paired on the seeds both finished."""
    metrics: dict[str, Callable[[Run], float]] = {
        "p_value_final_vs_mpc": lambda r: r.lateral_mm, "p_value_path_vs_mpc": lambda r: r.cut_path_max_mm}
    by_controller: dict[str, list[dict[str, object]]] = defaultdict(list)
    for rec in records:
        if rec["controller"] != REFERENCE and (REFERENCE, rec["depth_mm"]) in cells:
            by_controller[str(rec["controller"])].append(rec)
    for controller, recs in by_controller.items():
        for field, metric in metrics.items():
            raw, paired_n = [], []
            for rec in recs:
                ref = {r.seed: r for r in cells[(REFERENCE, float(rec["depth_mm"]))] if not r.faulted}  # type: ignore[arg-type]
                mine = {r.seed: r for r in cells[(controller, float(rec["depth_mm"]))] if not r.faulted}  # type: ignore[arg-type]
                common = sorted(ref.keys() & mine.keys())
                raw.append(paired_p_value([metric(mine[s]) for s in common], [metric(ref[s]) for s in common]))
                paired_n.append(len(common))
            for rec, p, n in zip(recs, holm(raw), paired_n, strict=True):
                rec[field] = p
                rec["paired_seeds_vs_mpc"] = n


def _fmt(v: object, spec: str = ".3f") -> str:
    return "-" if v is None else format(v, spec)  # type: ignore[arg-type]


def table(records: list[dict[str, object]], scenario: str, seeds: Sequence[int]) -> str:
    """The study as a Markdown table."""
    lines = [
        f"# Accuracy study: scenario {scenario}, {len(seeds)} seeds per cell ({seeds[0]}-{seeds[-1]}, the same "
        "for every controller)",
        "",
        f"Paper (MPC, 4-10 cm, text of Sec. 4): mean x {PAPER_MM['x']:+.2f}, y {PAPER_MM['y']:+.2f}, "
        f"z {PAPER_MM['z']:+.2f} mm, SD {PAPER_MM['sd']:.2f} mm. Errors in mm, over the runs that succeeded; "
        "[a, b]: bootstrap 95 % CI of the mean; p: one-sided paired Wilcoxon against the MPC, Holm-corrected "
        "across depths.",
        "",
        "| controller | depth mm | ok | at rest: mean x ± SD | mean y ± SD | mean abs lat [95 % CI] | p95 | max "
        "| cut path RMS | cut path max [95 % CI] | p95 of max | revs (max) | peak F_u N | peak M_u N mm "
        "| solve p50/p99 ms | p rest | p path | tracker re-acquired (refused) | faults |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in records:
        solve = (f"{r['mpc_solve_p50_ms']:.2f} / {r['mpc_solve_p99_ms']:.2f}"
                 if r["mpc_solve_p99_ms"] is not None else "-")
        faults = ", ".join(f"{n}x {why}" for why, n in r["fault_reasons"].items()) or "-"  # type: ignore[attr-defined]
        head = f"| {r['controller']} | {r['depth_mm']:.0f} | {r['seeds'] - r['faults']}/{r['seeds']} |"  # type: ignore[operator]
        reacq = f"{r.get('reacquisitions', '-')} ({r.get('reacquisitions_refused', '-')})"
        if "mean_mm" not in r:
            lines.append(head + " - |" * 11 + f" {solve} | - | - | {reacq} | {faults} |")  # the 11 accuracy columns
            continue
        m, sd = r["mean_mm"], r["sd_mm"]
        ci, pci = r["mean_abs_lateral_ci95_mm"], r["cut_path_max_ci95_mm"]
        lines.append(
            head + f" {m['x']:+.3f} ± {sd['x']:.3f} | {m['y']:+.3f} ± {sd['y']:.3f} | "  # type: ignore[index]
            f"{r['mean_abs_lateral_mm']:.3f} [{ci[0]:.3f}, {ci[1]:.3f}] | {r['p95_lateral_mm']:.3f} | "  # type: ignore[index]
            f"{r['max_lateral_mm']:.3f} | {r['cut_path_rms_lateral_mm']:.3f} | "
            f"{r['cut_path_max_lateral_mm']:.3f} [{pci[0]:.3f}, {pci[1]:.3f}] | {r['cut_path_max_p95_mm']:.3f} | "  # type: ignore[index]
            f"{r['revolutions']:.1f} ({r['revolutions_max']:.1f}) | {r['peak_force_n']:.2f} | "
            f"{r['peak_torque_nm'] * 1e3:.1f} | {solve} | "  # type: ignore[operator]
            f"{_fmt(r.get('p_value_final_vs_mpc'), '.2g')} | {_fmt(r.get('p_value_path_vs_mpc'), '.2g')} | {reacq} | "
            f"{faults} |")
    return "\n".join(lines) + "\n"


def summary_line(scenario: str, r: dict[str, object]) -> str:
    """One printed line per cell."""
    head = f"{scenario:<10} {r['controller']:<15} {r['depth_mm']:5.0f} mm  ok {r['seeds'] - r['faults']}/{r['seeds']}"  # type: ignore[operator]
    if "mean_mm" not in r:
        return head + f"  faults {r['fault_reasons']}"
    p = "".join(f"  {k.split('_')[2]} p {r[k]:.2g}" for k in ("p_value_final_vs_mpc", "p_value_path_vs_mpc") if k in r)
    return (head + f"  rest |lat| mean {r['mean_abs_lateral_mm']:.3f} p95 {r['p95_lateral_mm']:.3f} max "
            f"{r['max_lateral_mm']:.3f}  cut path rms {r['cut_path_rms_lateral_mm']:.3f} max "
            f"{r['cut_path_max_lateral_mm']:.3f} (p95 {r['cut_path_max_p95_mm']:.3f}) mm  "
            f"revs {r['revolutions']:.1f} (max {r['revolutions_max']:.1f})  "
            f"F_u {r['peak_force_n']:.2f} N  M_u {r['peak_torque_nm'] * 1e3:.1f} N mm{p}  faults {r['faults']}")  # type: ignore[operator]


def _run_task(task: tuple[Scenario, str, float, int, DeviceConfig | None]) -> Run:
    return run_once(*task)


def run_cells(scenario: Scenario, controllers: Sequence[str], depths_mm: Sequence[float], seeds: Sequence[int],
              config: DeviceConfig, jobs: int) -> dict[tuple[str, float], list[Run]]:
    """Every (controller, depth, seed) run, in parallel worker processes (the device's warnings, e.g. each
    gated tracker fix, counted in the runs instead of printed)."""
    logging.getLogger("device").setLevel(logging.ERROR)
    tasks = [(scenario, c, d / 1e3, seed, config) for c in controllers for d in depths_mm for seed in seeds]
    cells: dict[tuple[str, float], list[Run]] = defaultdict(list)
    with ProcessPoolExecutor(max_workers=max(1, jobs)) as pool:
        for run in pool.map(_run_task, tasks, chunksize=1):
            cells[(run.controller, run.depth_mm)].append(run)
    return cells


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", required=True, help="paper, realistic, stress or a TOML file")
    p.add_argument("--depths-mm", default="40,50,60,70,80,90,100")
    p.add_argument("--controllers", default="mpc,mpc-no-rotation,pid,open-loop,flip,duty-cycle")
    p.add_argument("--seeds", type=int, default=30, help="seeds per cell")
    p.add_argument("--seed-base", type=int, default=EVALUATION_SEED_BASE,
                   help=f"first seed (evaluation seeds: {EVALUATION_SEED_BASE} and up, disjoint from the tuning seeds)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="parallel worker processes")
    p.add_argument("--device-config", type=Path, help="device config TOML (default: the shipped defaults)")
    p.add_argument("--json", type=Path, required=True)
    p.add_argument("--plots", type=Path, help="directory for the figures (default: next to the JSON; 'none': skip)")
    ns = p.parse_args(argv)
    scenario = load_scenario(ns.scenario)
    depths = [float(d) for d in ns.depths_mm.split(",")]
    controllers = ns.controllers.split(",")
    config = load_config(ns.device_config)
    for c in controllers:
        load_config(ns.device_config, {"controller": c})  # an unknown controller fails here, naming it
    if any(c.startswith("mpc") for c in controllers):
        make_controller(config.model_copy(update={"controller": "mpc"}))  # compile once before the workers start
    if ns.seed_base < EVALUATION_SEED_BASE:
        print(f"note: seeds from {ns.seed_base} overlap the tuning seeds (below {EVALUATION_SEED_BASE})",
              file=sys.stderr)
    seeds = list(range(ns.seed_base, ns.seed_base + ns.seeds))
    t0 = time.perf_counter()
    cells = run_cells(scenario, controllers, depths, seeds, config, ns.jobs)
    records = [aggregate(cells[(c, d)]) for c in controllers for d in depths]
    compare(records, cells)
    for r in records:
        print(summary_line(scenario.name, r), flush=True)
    ns.json.parent.mkdir(parents=True, exist_ok=True)
    ns.json.write_text(json.dumps({"scenario": scenario.name, "seeds": len(seeds), "seed_base": ns.seed_base,
                                   "paper_mm": PAPER_MM, "settle_s": SETTLE_S, "wall_s": time.perf_counter() - t0,
                                   "records": records}, indent=2))
    ns.json.with_suffix(".md").write_text(table(records, scenario.name, seeds))
    if str(ns.plots) != "none":
        from bench.study_plots import plot_study

        plots = ns.plots or ns.json.parent / f"{ns.json.stem}-plots"
        written = plot_study(scenario, records, config, plots, depth_m=max(depths) / 1e3, controllers=controllers,
                             seed=seeds[0])
        print(f"{len(written)} figures in {plots}", file=sys.stderr)
    print(f"{len(records)} records, seeds {seeds[0]}-{seeds[-1]}, in {time.perf_counter() - t0:.0f} s -> {ns.json}, "
          f"{ns.json.with_suffix('.md')}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
