"""The estimator's accuracy against the plant's truth, in closed loop: what the device believes vs where the tip is.

    python -m bench.estimator_accuracy [--scenario realistic] [--controller mpc] [--depths-mm 50,80,100]
        [--seeds 10] [--seed-base 1000] [--device-config FILE] [--jobs 2]

Each run is a lockstep insertion (bench.lockstep); the device's tip estimate is compared with the
plant's true tip every 10 periods while inserting, and once at rest at the end. Printed, over every
run and sample: |estimate - truth| lateral p50 / p95 / RMS / max in flight, and at rest; each run's
own RMS in flight, p50 and max over the runs. Percentiles: protocol.stats (nearest rank).
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
from pathlib import Path

from bench.study import EVALUATION_SEED_BASE, run_cells
from device.config import load_config
from protocol.stats import percentile
from sim.scenario import load_scenario


def _line(label: str, values: list[float]) -> str:
    rms = math.sqrt(statistics.fmean(v * v for v in values))
    return (f"{label}: p50 {percentile(values, 0.5):.3f}  p95 {percentile(values, 0.95):.3f}  RMS {rms:.3f}  "
            f"max {max(values):.3f} mm (n = {len(values)})")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="realistic")
    p.add_argument("--controller", default="mpc")
    p.add_argument("--depths-mm", default="50,80,100")
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--seed-base", type=int, default=EVALUATION_SEED_BASE)
    p.add_argument("--device-config", type=Path)
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ns = p.parse_args(argv)
    scenario, config = load_scenario(ns.scenario), load_config(ns.device_config)
    seeds = range(ns.seed_base, ns.seed_base + ns.seeds)
    cells = run_cells(scenario, [ns.controller], [float(d) for d in ns.depths_mm.split(",")], seeds, config, ns.jobs)
    runs = [r for cell in cells.values() for r in cell]
    ok = [r for r in runs if not r.faulted]
    flight = [v for r in ok for v in r.estimate_track_mm]
    rest = [math.hypot(*r.estimate_error_mm) for r in ok]
    per_run = [math.sqrt(statistics.fmean(v * v for v in r.estimate_track_mm)) for r in ok]
    print(f"estimator vs the plant's truth: scenario {scenario.name}, controller {ns.controller}, depths "
          f"{ns.depths_mm} mm, seeds {seeds[0]}-{seeds[-1]}, {len(ok)}/{len(runs)} runs reached the target, "
          f"tracker calibrated at {config.estimator.imaging_sigma_m * 1e3:.2f} mm")
    print("  " + _line("in flight, every 10th period", flight))
    print("  " + _line("at rest, the end of each run", rest))
    print(f"  per-run RMS in flight: p50 {percentile(per_run, 0.5):.3f}  max {max(per_run):.3f} mm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
