"""The physical bound at shallow targets: the template's entry offset against what the bevel can take back.

    python -m bench.entry_bound [--scenario paper] [--depths-mm 40,50,60,80,100] [--seeds 30]
        [--seed-base 1000]

For each seed of the study (the same draw as the study's runs): the tip's lateral offset where it
enters the skin (the plant settled in the template's hole, drawn sigma 0.25 mm per axis), and the
largest sideways correction a bevel of that seed's force can make over the tissue before the target,
with one ideal flip (bang-bang from the entry heading to a straight tip at the target):
``kappa (D - d0)^2 / 4``, with ``kappa = 2 delta / L^2`` from bench.calibration's deflection at rest
(``delta`` over ``L`` = 100 mm per newton of bevel force) and ``d0`` the puncture depth. Printed per
depth, over the seeds: the mean of max(0, entry offset - correction).

It was meant as a lower bound on any bevel-steered controller's mean error at rest, and it is not one:
since the MPC's real-time iteration backtracks its step (issue 13) the MPC's mean at 40 mm in the
paper scenario (0.089 mm) is below this figure (0.14 mm). The curvature here comes from the
deflection at rest, while the path is cut under the bevel's full load, and the elastic share that
springs back when the needle stops (which the MPC's terminal cost aims with) is left out; so are the
entry heading and the tissue's spread. Kept as what it computes, a rough estimate.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys

from bench.calibration import deflection_mm
from bench.study import EVALUATION_SEED_BASE
from protocol.stats import percentile
from sim.hardware import draw_run
from sim.needle import NeedleTissue
from sim.scenario import load_scenario

PUNCTURE_DEPTH_M = 0.005  # the membrane gives at about 4-6 mm (the sim's pre-puncture stiffness)
CALIBRATION_FORCE_N = 0.1


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="paper")
    p.add_argument("--depths-mm", default="40,50,60,80,100")
    p.add_argument("--seeds", type=int, default=30)
    p.add_argument("--seed-base", type=int, default=EVALUATION_SEED_BASE)
    ns = p.parse_args(argv)
    _cutting, rest_mm = deflection_mm(CALIBRATION_FORCE_N)
    kappa_per_n = 2.0 * rest_mm * 1e-3 / 0.1**2 / CALIBRATION_FORCE_N
    entries, forces = [], []
    for seed in range(ns.seed_base, ns.seed_base + ns.seeds):
        sc, draw = draw_run(load_scenario(ns.scenario, {"noise.seed": seed}))
        plant = NeedleTissue(sc, initial_phi_rad=draw.bevel_angle_rad, guide_offset_m=draw.guide_offset_m)
        tip = plant.outputs.tip_m
        entries.append(math.hypot(tip[0], tip[1]) * 1e3)
        forces.append(sc.tip.bevel_force_n)
    print(f"scenario {ns.scenario}, seeds {ns.seed_base}-{ns.seed_base + ns.seeds - 1}: entry offset mean "
          f"{statistics.fmean(entries):.3f} mm, p95 {percentile(entries, 0.95):.3f} mm; bevel curvature "
          f"{kappa_per_n:.2f} 1/m per N (bench.calibration: {rest_mm:.2f} mm at rest over 100 mm at "
          f"{CALIBRATION_FORCE_N} N), this scenario's bevel {min(forces):.3f}-{max(forces):.3f} N")
    for depth_mm in (float(d) for d in ns.depths_mm.split(",")):
        reach = [kappa_per_n * f * max(0.0, depth_mm * 1e-3 - PUNCTURE_DEPTH_M) ** 2 / 4 * 1e3 for f in forces]
        left = [max(0.0, e - r) for e, r in zip(entries, reach, strict=True)]
        print(f"  {depth_mm:5.0f} mm: the bevel takes back at most {statistics.fmean(reach):.3f} mm (mean); "
              f"offset it cannot take back: mean {statistics.fmean(left):.3f} mm, p95 {percentile(left, 0.95):.3f} mm, "
              f"{sum(v > 0 for v in left)} of {len(left)} seeds")
    return 0


if __name__ == "__main__":
    sys.exit(main())
