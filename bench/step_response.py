"""The response to a 0.5 mm sideways step of the target at half depth (the paper's Fig. 7b), MPC and PID.

    python -m bench.step_response [--scenario realistic] [--controllers mpc,pid] [--depth-mm 100]
        [--step-mm 0.5] [--seeds 10] [--seed-base 1000] [--jobs 2]

At half depth the station re-plans the target sideways (x) by ``--step-mm`` with a new insert
command. Scored from the plant's truth, after the step: the line is the straight one from the entry
to the new target. Overshoot: the largest error beyond that line after the step, in percent of the
step (the loaded tip, as it cuts: the bevel's elastic share included; the tip's error when the step
comes is too small and too variable to divide by); also the error at rest at the end against the new
target. And the same overshoot of the tip at rest, the shaft's own way: the loaded tip less the seed's
elastic share in the bevel's direction (the share measured in that seed's plant as
``bench.path_bound`` does; the bevel's direction from the plant's rotation), which is where the tip
would spring back to if the insertion stopped, and the part of the overshoot the steering owns. Printed
per controller over the seeds: p50 and p95. Percentiles: protocol.stats.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import sys
from concurrent.futures import ProcessPoolExecutor

from bench.lockstep import Run, run_once
from bench.path_bound import share_task
from bench.study import EVALUATION_SEED_BASE
from protocol.stats import percentile
from sim.scenario import Scenario, load_scenario

_TRACE_EVERY = 5


def overshoot_pct(run: Run, step_m: float, share_mm: float = 0.0) -> float:
    """The largest error beyond the new line after the step, in % of the step: of the loaded tip, or,
    with ``share_mm``, of the tip at rest (the loaded tip less that share in the bevel's direction, the
    plant's rotation ``phi``: the bevel points along (cos phi, sin phi))."""
    t = run.trace
    after = [i for i, r in enumerate(t["ref_x_mm"]) if r > 0.0]
    if not after:
        return math.nan
    beyond = max(t["x_mm"][i] - share_mm * math.cos(t["phi_rad"][i]) - t["ref_x_mm"][i] for i in after)
    return 100.0 * max(0.0, beyond) / (step_m * 1e3)


def _task(args: tuple[Scenario, str, float, int, float]) -> Run:
    scenario, controller, depth_m, seed, step_m = args
    logging.getLogger("device").setLevel(logging.ERROR)
    return run_once(scenario, controller, depth_m, seed, trace_every=_TRACE_EVERY, target_step_m=step_m)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="realistic")
    p.add_argument("--controllers", default="mpc,pid")
    p.add_argument("--depth-mm", type=float, default=100.0)
    p.add_argument("--step-mm", type=float, default=0.5)
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--seed-base", type=int, default=EVALUATION_SEED_BASE)
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ns = p.parse_args(argv)
    scenario = load_scenario(ns.scenario)
    seeds = range(ns.seed_base, ns.seed_base + ns.seeds)
    print(f"step of {ns.step_mm} mm at half depth, scenario {scenario.name}, {ns.depth_mm:.0f} mm, "
          f"seeds {seeds[0]}-{seeds[-1]}")
    with ProcessPoolExecutor(max_workers=ns.jobs) as pool:
        shares = dict(zip(seeds, pool.map(share_task, [(scenario, ns.depth_mm / 1e3, s) for s in seeds]), strict=True))
        for controller in ns.controllers.split(","):
            runs = [r for r in pool.map(_task, [(scenario, controller, ns.depth_mm / 1e3, s, ns.step_mm / 1e3)
                                                for s in seeds]) if not r.faulted]
            over = [v for v in (overshoot_pct(r, ns.step_mm / 1e3) for r in runs) if not math.isnan(v)]
            shaft = [v for v in (overshoot_pct(r, ns.step_mm / 1e3, shares[r.seed]) for r in runs)
                     if not math.isnan(v)]
            rest = [r.lateral_mm for r in runs]
            print(f"  {controller:<6} overshoot p50 {percentile(over, 0.5):.0f} %  p95 {percentile(over, 0.95):.0f} %"
                  f" (of the tip at rest p50 {percentile(shaft, 0.5):.0f} %  p95 {percentile(shaft, 0.95):.0f} %);"
                  f"  error at rest p50 {percentile(rest, 0.5):.3f}  p95 {percentile(rest, 0.95):.3f} mm "
                  f"({len(runs)} runs reached the target)", flush=True)
    print(f"  the seeds' elastic share at {ns.depth_mm:.0f} mm: {min(shares.values()):.3f}-{max(shares.values()):.3f} "
          "mm (bench.path_bound)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
