"""One tuning procedure for every controller: a seeded random search on the tuning seeds.

    python -m bench.tune --controller pid|mpc [--candidates 16] [--seeds 6] [--depths-mm 50,80,100]
        [--scenario realistic] [--jobs 2] [--json OUT.json]

Candidate 0 is the controller's current defaults; candidates 1..N are drawn (``numpy`` generator
seeded 0, the same for every controller) from the ranges in ``SPACES``, log-uniform where a range
spans decades. Each candidate runs every (depth, seed) of the tuning seeds 0..S-1, which the study
never uses (its evaluation seeds start at ``bench.study.EVALUATION_SEED_BASE``), in the lockstep
harness. The objective is the same for every controller:

    J = mean over runs of (error at rest + max cut-path deviation over the second half, mm)
        + 0.1 x mean revolutions over 4 + 5 x the share of runs that faulted

Printed: every candidate's J and its parts, best first, and the best as the config fields to set.
"mpc-no-rotation" is the MPC with M_u = 0: it takes the MPC's weights, not a search of its own.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from bench.lockstep import Run
from bench.stack import cpu_model
from bench.study import run_cells
from device.config import DeviceConfig, load_config
from sim.scenario import load_scenario

#: controller -> config field -> (low, high, log scale). The first searches' ranges were widened where
#: their best sat at or near an edge, and both searches run again with the same budget (docs/tuning):
#: the MPC's rotation weight first ended at 0.1, below where the price of turning competes with the
#: tip's cost (that MPC flipped the bevel every 5 mm or so, 7-8 revolutions per insertion); the PID's
#: bevel gain started at 5 (its best was 5.6). A third search of the PID's, the gain from 0.1, found no
#: better (its best J 1.099 at 0.81/s against 0.945 here): the ranges below are the ones that produced
#: the shipped defaults, so this command reproduces them. Still at an edge, not searched past it yet:
#: the MPC's rotation-rate weight (best 1.1e-3, its range starts at 1e-3).
SPACES: dict[str, dict[str, tuple[float, float, bool]]] = {
    "pid": {
        "pid.lookahead_m": (0.0, 0.03, False),
        "pid.integral_per_m": (0.0, 200.0, False),
        "pid.deadband_m": (1e-5, 3e-4, True),
        "pid.spin_rad_s": (0.0, 12.566, False),
        "pid.phi_gain_per_s": (1.0, 50.0, True),
    },
    "mpc": {
        "mpc.weight_tip": (0.1, 10.0, True),
        "mpc.weight_terminal": (1.0, 200.0, True),
        "mpc.weight_lateral_force": (1e-4, 1e-1, True),
        "mpc.weight_rate_rotation": (1e-3, 1.0, True),
        "mpc.weight_rotation": (1e-4, 10.0, True),
    },
}
TUNING_SEEDS_NOTE = "tuning seeds 0..S-1; the study evaluates on 1000 and up"


def objective(runs: list[Run]) -> dict[str, float]:
    """J and its parts over one candidate's runs."""
    ok = [r for r in runs if not r.faulted]
    rest = statistics.fmean(r.lateral_mm for r in ok) if ok else math.inf
    path = statistics.fmean(r.cut_path_max_mm for r in ok) if ok else math.inf
    revs = statistics.fmean(r.revolutions for r in ok) if ok else math.inf
    fault_share = 1.0 - len(ok) / len(runs)
    return {"J": rest + path + 0.1 * max(0.0, revs - 4.0) + 5.0 * fault_share, "rest_mm": rest, "path_max_mm": path,
            "revolutions": revs, "fault_share": fault_share}


def candidates(controller: str, n: int, base: DeviceConfig) -> list[dict[str, float]]:
    """Candidate 0: the current defaults; then ``n`` seeded random draws from the controller's space."""
    space = SPACES[controller]
    current = {}
    for field in space:
        section, name = field.split(".")
        current[field] = float(getattr(getattr(base, section), name))
    rng = np.random.default_rng(0)
    out = [current]
    for _ in range(n):
        draw = {}
        for field, (lo, hi, log) in space.items():
            u = rng.uniform()
            value = math.exp(math.log(lo) + u * (math.log(hi) - math.log(lo))) if log else lo + u * (hi - lo)
            draw[field] = float(value)
        out.append(draw)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--controller", required=True, choices=sorted(SPACES))
    p.add_argument("--candidates", type=int, default=16)
    p.add_argument("--seeds", type=int, default=6, help=TUNING_SEEDS_NOTE)
    p.add_argument("--depths-mm", default="50,80,100")
    p.add_argument("--scenario", default="realistic")
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--json", type=Path)
    ns = p.parse_args(argv)
    scenario = load_scenario(ns.scenario)
    depths = [float(d) / 1e3 for d in ns.depths_mm.split(",")]
    cands = candidates(ns.controller, ns.candidates, load_config())
    t0 = time.perf_counter()
    results = []
    for i, params in enumerate(cands):
        config = load_config(None, params)  # a bad draw fails here, naming the field
        cells = run_cells(scenario, [ns.controller], [d * 1e3 for d in depths], range(ns.seeds), config, ns.jobs)
        score = objective([r for cell in cells.values() for r in cell])
        results.append({"candidate": i, "params": params, **score})
        print(f"candidate {i:2d}: J {score['J']:.3f}  rest {score['rest_mm']:.3f}  path max "
              f"{score['path_max_mm']:.3f} mm  revs {score['revolutions']:.1f}  faults {score['fault_share']:.2f}  "
              + "  ".join(f"{k.split('.')[1]}={v:.4g}" for k, v in params.items()), flush=True)
    results.sort(key=lambda r: r["J"])
    best = results[0]
    print(f"\n{ns.controller} on {ns.scenario}, {len(depths)} depths x seeds 0-{ns.seeds - 1}, {len(cands)} "
          f"candidates, {time.perf_counter() - t0:.0f} s on {cpu_model()}")
    default_j = next(r["J"] for r in results if r["candidate"] == 0)
    print(f"best: candidate {best['candidate']} J {best['J']:.3f} (defaults: J {default_j:.3f})")
    for k, v in best["params"].items():
        print(f"  {k} = {v:.4g}")
    if ns.json:
        ns.json.parent.mkdir(parents=True, exist_ok=True)
        ns.json.write_text(json.dumps({"controller": ns.controller, "scenario": ns.scenario, "seeds": ns.seeds,
                                       "depths_mm": [d * 1e3 for d in depths], "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
