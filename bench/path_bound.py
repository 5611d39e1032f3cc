"""The floor under the cut path, seed by seed: each evaluation plant's elastic share against the path
each controller cut in it.

    python -m bench.path_bound [--scenario realistic] [--depth-mm 100] [--controllers mpc,pid]
        [--seeds 30] [--seed-base 1000] [--jobs 2]

While the bevel cuts, the loaded tip sits a distance from the needle's shaft in the bevel's
direction, whichever way the bevel points: the *elastic share* of the deflection, which springs back
when the needle stops (``bench.calibration``: 2.7 mm per newton of bevel force at the calibration's
tissue). The tissue holds the shaft to the channel the tip has cut and the guide to the line, so the
tip cuts at the shaft's place plus that share; a controller steers by where it points the share, not
by shrinking it. The share is the floor under the path's largest distance from the line over the
second half, for any controller that cuts with the bevel loaded.

For each seed the share is measured in that seed's own plant (its drawn tissue stiffness and bevel
force; the bevel held at one angle, no template offset, the depth loop alone, the lateral safety
limit lifted): a straight insertion stopped at half depth and one stopped at the depth, each the
tip's distance from the line while it cut its last bin minus its distance at rest. The bound of the
seed is the smaller of the two. Then each controller inserts into the same seed as the study runs
it (``bench.lockstep.run_once``), scored from the plant's truth: the cut path's largest distance from
the line over the second half. Printed per seed, and per controller over the seeds that reached the
target: p50 and p95 of the cut path's max and of the bound (nearest rank, ``protocol.stats``), and
the seeds whose path stayed under their bound. The plant's draws are read here, by the bench, for
the analysis; the device is told none of them.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import sys
from concurrent.futures import ProcessPoolExecutor

from bench.calibration import straight_insertion_mm
from bench.lockstep import Run, run_once
from bench.study import EVALUATION_SEED_BASE
from protocol.stats import percentile
from sim.scenario import Scenario, load_scenario


def elastic_share_mm(scenario: Scenario, depth_m: float, seed: int) -> float:
    """The loaded tip's distance from the line minus the same at rest, for a straight insertion to
    ``depth_m`` in ``scenario``'s plant drawn for ``seed`` (``bench.calibration.straight_insertion_mm``)."""
    cutting, rest = straight_insertion_mm(scenario, depth_m, seed)
    return cutting - rest


def share_task(args: tuple[Scenario, float, int]) -> float:
    """:func:`elastic_share_mm` in a worker process (the device's logging quiet)."""
    logging.getLogger("device").setLevel(logging.ERROR)
    return elastic_share_mm(*args)


def _insert(args: tuple[Scenario, str, float, int]) -> Run:
    logging.getLogger("device").setLevel(logging.ERROR)
    return run_once(*args)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="realistic")
    p.add_argument("--depth-mm", type=float, default=100.0)
    p.add_argument("--controllers", default="mpc,pid")
    p.add_argument("--seeds", type=int, default=30)
    p.add_argument("--seed-base", type=int, default=EVALUATION_SEED_BASE)
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ns = p.parse_args(argv)
    scenario = load_scenario(ns.scenario)
    depth_m = ns.depth_mm / 1e3
    seeds = list(range(ns.seed_base, ns.seed_base + ns.seeds))
    controllers = ns.controllers.split(",")
    with ProcessPoolExecutor(max_workers=ns.jobs) as pool:
        mid = list(pool.map(share_task, [(scenario, depth_m / 2, s) for s in seeds]))
        end = list(pool.map(share_task, [(scenario, depth_m, s) for s in seeds]))
        runs = {c: list(pool.map(_insert, [(scenario, c, depth_m, s) for s in seeds])) for c in controllers}
    bound = [min(a, b) for a, b in zip(mid, end, strict=True)]

    print(f"the cut path against its floor, scenario {scenario.name}, {ns.depth_mm:.0f} mm, seeds "
          f"{seeds[0]}-{seeds[-1]}: the elastic share measured in each seed's plant at {ns.depth_mm / 2:.0f} and "
          f"{ns.depth_mm:.0f} mm (the bound: the smaller); the cut path's max over the second half (mm)")
    head = "  seed  F_b (N)  k_t (N/mm2)  share mid   end  bound " + "".join(f" {c:>9}" for c in controllers)
    print(head)
    for i, seed in enumerate(seeds):
        plant = scenario.model_copy(update={"noise": scenario.noise.model_copy(update={"seed": seed})}).randomized()
        cells = "".join(f" {r[i].cut_path_max_mm:9.3f}" if not r[i].faulted else f" {'fault':>9}"
                        for r in runs.values())
        print(f"  {seed:4d}  {plant.tip.bevel_force_n:7.3f}  {plant.tissue.stiffness_n_per_mm2:11.4f}  "
              f"{mid[i]:9.3f} {end[i]:5.3f} {bound[i]:6.3f}{cells}")
    print(f"  bound over the seeds: p50 {percentile(bound, 0.5):.3f}, p95 {percentile(bound, 0.95):.3f}, "
          f"min {min(bound):.3f}, max {max(bound):.3f} mm")
    for c, rs in runs.items():
        ok = [(r.cut_path_max_mm, b) for r, b in zip(rs, bound, strict=True) if not r.faulted]
        if not ok:
            print(f"  {c:<9} no run reached the target")
            continue
        cut = [v for v, _b in ok]
        over = [v - b for v, b in ok]
        under = sum(1 for v in over if v < 0.0)
        print(f"  {c:<9} cut path max p50 {percentile(cut, 0.5):.3f}, p95 {percentile(cut, 0.95):.3f} mm; "
              f"above its seed's bound by p50 {percentile(over, 0.5):+.3f}, min {min(over):+.3f} mm; "
              f"under the bound in {under} of {len(ok)} seeds ({len(rs) - len(ok)} faulted)")
    return 0 if all(math.isfinite(b) for b in bound) else 1


if __name__ == "__main__":
    sys.exit(main())
