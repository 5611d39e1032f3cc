"""One tuning procedure for every controller: a seeded random search on the tuning seeds.

    python -m bench.tune --controller pid|mpc [--candidates 16] [--seeds 6] [--depths-mm 50,80,100]
        [--scenario realistic] [--stress-scenario none|stress] [--stress-seeds 6] [--stress-depths-mm 70,100]
        [--refine] [--revolution-cap-price-mm P] [--device-config FILE] [--jobs 2] [--json OUT.json]

Candidate 0 is the controller's current defaults; candidates 1..N are drawn (``numpy`` generator
seeded 0, the same for every controller) from the ranges in ``SPACES``, log-uniform where a range
spans decades. Each candidate runs every (depth, seed) of the tuning seeds 0..S-1, which the study
never uses (its evaluation seeds start at ``bench.study.EVALUATION_SEED_BASE``), in the lockstep
harness. The objective is the same for every controller:

    J = mean over the realistic runs of (error at rest + max cut-path deviation over the second half, mm)
        + 0.1 x their mean revolutions beyond 4 + 5 x the share of them that faulted
        + 5 x the share of the stress runs that faulted

The shipped defaults are this search's winners (``docs/tuning/{mpc,pid}.json``; the command reproduces
them; the MPC's searches ran before its turn budget, so for it add ``--device-config
device/configs/no-turn-budget.toml``). Options for the studies of the search itself, not shipped:

- ``--stress-scenario stress``: each candidate also runs the stress scenario at the depths that cross
  its calcification (70 and 100 mm, the stress seeds 0..T-1), scored only for faults: its error is the
  2 mm drift of a target nobody told the device about, the same for every controller, and what the
  tuning must not buy is a needle that faults there (saturates the F/T sensor, leaves the lateral
  limit, holds on tracker fixes the model disagrees with). ``docs/tuning/*-stress-guard.json``.
- ``--revolution-cap-price-mm P``: the revolutions' term becomes P x the mean over the runs of each
  run's revolutions beyond 4 (the goal is a cap per insertion, which the mean hides).
- ``--refine``: then a refinement, one field at a time in ``SPACES`` order: the best so far with that
  field doubled, else halved (a linear field: moved by a quarter of its range up, else down), kept if
  its J is lower by 0.01 or more (at most two candidates per field).
  ``docs/tuning/mpc-revolution-cap.json`` is ``--controller mpc --revolution-cap-price-mm 0.5 --refine``.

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
#: The issue's goal: at most 4 revolutions per insertion. The shipped objective prices the mean over the
#: runs beyond it (the 50 mm runs' 2 revolutions pay for the 100 mm runs' 5-7); what pricing each run
#: did is in the README's tuning section.
REVOLUTIONS_CAP = 4.0
MEAN_REVOLUTION_PRICE_MM = 0.1
#: The refinement's steps: a log-scaled field is multiplied by these, a linear one moved by these shares of its range.
REFINE_FACTORS = (2.0, 0.5)
REFINE_SHARES = (0.25, -0.25)
#: A refinement step is kept only if it lowers J by this much: less is within the tuning seeds' noise.
REFINE_MIN_GAIN_MM = 0.01


def objective(runs: list[Run], stress: list[Run] | None = None, *,
              cap_price_mm: float = 0.0) -> dict[str, float]:
    """J and its parts over one candidate's realistic runs and, if given, its stress runs (faults only).

    ``cap_price_mm`` > 0: each run's revolutions beyond the cap cost that much, instead of the mean's.
    """
    ok = [r for r in runs if not r.faulted]
    rest = statistics.fmean(r.lateral_mm for r in ok) if ok else math.inf
    path = statistics.fmean(r.cut_path_max_mm for r in ok) if ok else math.inf
    revs = statistics.fmean(r.revolutions for r in ok) if ok else math.inf
    over = statistics.fmean(max(0.0, r.revolutions - REVOLUTIONS_CAP) for r in ok) if ok else math.inf
    turning = cap_price_mm * over if cap_price_mm > 0.0 else MEAN_REVOLUTION_PRICE_MM * max(0.0, revs - REVOLUTIONS_CAP)
    fault_share = 1.0 - len(ok) / len(runs)
    stress_share = sum(r.faulted for r in stress) / len(stress) if stress else 0.0
    return {"J": rest + path + turning + 5.0 * fault_share + 5.0 * stress_share,
            "rest_mm": rest, "path_max_mm": path, "revolutions": revs, "revolutions_over_cap": over,
            "fault_share": fault_share, "stress_fault_share": stress_share}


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
    p.add_argument("--stress-scenario", default="none", help="also run this scenario, scored for faults only")
    p.add_argument("--stress-seeds", type=int, default=6, help="tuning seeds 0..T-1 of the stress scenario")
    p.add_argument("--stress-depths-mm", default="70,100", help="depths beyond the stress scenario's calcification")
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--device-config", type=Path, help="the base config the candidates override (default: the "
                   "shipped one); device/configs/no-turn-budget.toml reproduces the searches in docs/tuning")
    p.add_argument("--json", type=Path)
    p.add_argument("--refine", action="store_true", help="refine the random stage's best, a field at a time")
    p.add_argument("--revolution-cap-price-mm", type=float, default=0.0,
                   help="charge each run this much per revolution beyond the cap (0: the mean's 0.1 mm)")
    ns = p.parse_args(argv)
    scenario = load_scenario(ns.scenario)
    stress = None if ns.stress_scenario == "none" else load_scenario(ns.stress_scenario)
    depths = [float(d) / 1e3 for d in ns.depths_mm.split(",")]
    stress_depths_mm = [float(d) for d in ns.stress_depths_mm.split(",")]
    cands = candidates(ns.controller, ns.candidates, load_config(ns.device_config))
    t0 = time.perf_counter()
    results: list[dict] = []

    def evaluate(params: dict[str, float], stage: str) -> dict:
        config = load_config(ns.device_config, params)  # a bad draw fails here, naming the field
        cells = run_cells(scenario, [ns.controller], [d * 1e3 for d in depths], range(ns.seeds), config, ns.jobs)
        stress_runs = None
        if stress is not None:
            stress_cells = run_cells(stress, [ns.controller], stress_depths_mm, range(ns.stress_seeds), config, ns.jobs)
            stress_runs = [r for cell in stress_cells.values() for r in cell]
        score = objective([r for cell in cells.values() for r in cell], stress_runs,
                          cap_price_mm=ns.revolution_cap_price_mm)
        why = [f"{r.depth_mm:g} mm seed {r.seed}: {r.reason or r.state}" for r in stress_runs or [] if r.faulted]
        result = {"candidate": len(results), "stage": stage, "params": params, **score, "stress_faults": why}
        results.append(result)
        print(f"candidate {result['candidate']:2d} ({stage}): J {score['J']:.3f}  rest {score['rest_mm']:.3f}  "
              f"path max {score['path_max_mm']:.3f} mm  revs {score['revolutions']:.1f} (over the cap "
              f"{score['revolutions_over_cap']:.2f})  faults {score['fault_share']:.2f}  stress faults {len(why)}  "
              + "  ".join(f"{k.split('.')[1]}={v:.4g}" for k, v in params.items()), flush=True)
        return result

    for params in cands:
        evaluate(params, "random")
    best = min(results, key=lambda r: r["J"])
    space = SPACES[ns.controller] if ns.refine else {}
    for field, (lo, hi, log) in space.items():
        value = best["params"][field]
        steps = [value * f for f in REFINE_FACTORS] if log else [value + f * (hi - lo) for f in REFINE_SHARES]
        for step in (min(max(x, lo), hi) for x in steps):
            if step == value:
                continue  # at the range's edge already
            trial = evaluate({**best["params"], field: step}, f"refine {field.split('.')[1]}")
            if trial["J"] < best["J"] - REFINE_MIN_GAIN_MM:
                best = trial
                break  # this field moved: on to the next
    results.sort(key=lambda r: r["J"])  # best stays the refinement's: a trial within its noise is not it
    stressed = f" + {ns.stress_scenario} at {ns.stress_depths_mm} mm x seeds 0-{ns.stress_seeds - 1} (faults)" \
        if stress is not None else ""
    print(f"\n{ns.controller} on {ns.scenario}, {len(depths)} depths x seeds 0-{ns.seeds - 1}{stressed}, "
          f"{len(results)} candidates, {time.perf_counter() - t0:.0f} s on {cpu_model()}")
    default_j = next(r["J"] for r in results if r["candidate"] == 0)
    print(f"best: candidate {best['candidate']} J {best['J']:.3f} (defaults: J {default_j:.3f})")
    for k, v in best["params"].items():
        print(f"  {k} = {v:.4g}")
    if ns.json:
        ns.json.parent.mkdir(parents=True, exist_ok=True)
        ns.json.write_text(json.dumps({"controller": ns.controller, "scenario": ns.scenario, "seeds": ns.seeds,
                                       "depths_mm": [d * 1e3 for d in depths],
                                       "stress": None if stress is None else {
                                           "scenario": ns.stress_scenario, "seeds": ns.stress_seeds,
                                           "depths_mm": stress_depths_mm},
                                       "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
