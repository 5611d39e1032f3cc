"""The estimator's registration watch: a tracker whose registration creeps, against runs where nothing moved.

    python -m bench.registration_watch [--seeds 1000-1009] [--depths-mm 50,100] [--creeps-mm 0.3,0.5,1,2]
        [--jobs 2]

Lockstep (bench/lockstep.py), the plant's truth known. A registration that creeps (the sim's
``imaging.slip_mm`` reached over ``imaging.slip_over_mm`` of insertion from ``slip_at_depth_mm``)
moves each tracker fix a little; every fix passes the gate and the filter follows it, so the
controller steers the real tip off by the creep. The estimator's watch (``estimator.registration_watch_m``)
holds once the template hole's estimate has moved that far from where it stood at
``estimator.registration_watch_from_depth_m``.

Two sets of runs, on the study's evaluation seeds:

- *nothing moved*: the realistic, paper (with ``device/configs/paper-tracker.toml``, as the study)
  and stress scenarios, the study's three controllers (MPC, PID, MPC without rotation), at
  ``--depths-mm``; the watch only measures (limit 0). Printed:
  the largest movement of the hole's estimate per scenario (p50, p95, max over the runs). The
  shipped limit must lie above every one of them, or the watch would hold a sound insertion.
- *creeping*: realistic, MPC and PID, 100 mm, a creep of ``--creeps-mm`` in x over 30 mm from 30 mm
  of depth; each once with the shipped watch and once without it. Printed: how the runs ended, the
  true tip's error at rest (at the hold, or at the target), and the creep at the hold.

Percentiles: protocol.stats (nearest rank).
"""

from __future__ import annotations

import argparse
import logging
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from bench.lockstep import Run, parse_seeds, run_once
from bench.stack import cpu_model
from device.config import DeviceConfig, load_config
from protocol.stats import percentile
from sim.scenario import Scenario, load_scenario

PAPER_CONFIG = Path(__file__).resolve().parent.parent / "device" / "configs" / "paper-tracker.toml"
CREEP_FROM_MM, CREEP_OVER_MM, CREEP_DEPTH_MM = 30.0, 30.0, 100.0


def _config(scenario: str, watch: bool) -> DeviceConfig:
    cfg = load_config(PAPER_CONFIG) if scenario == "paper" else DeviceConfig()
    if watch:
        return cfg
    return cfg.model_copy(update={"estimator": cfg.estimator.model_copy(update={"registration_watch_m": 0.0})})


def _run(job: tuple[str, str, float, int, float, bool]) -> tuple[tuple[str, str, float, int, float, bool], Run]:
    scenario, controller, depth_mm, seed, creep_mm, watch = job
    logging.getLogger("device").setLevel(logging.ERROR)  # the watch's own warning: the table says it
    run = run_once(_scenario(scenario, creep_mm), controller, depth_mm / 1e3, seed, _config(scenario, watch))
    return job, run


def _scenario(name: str, creep_mm: float) -> Scenario:
    """The shipped scenario, its tracker's registration creeping by ``creep_mm`` (0: it stays put)."""
    if not creep_mm:
        return load_scenario(name)
    return load_scenario(name, {"imaging.slip_mm": creep_mm, "imaging.slip_at_depth_mm": CREEP_FROM_MM,
                                "imaging.slip_over_mm": CREEP_OVER_MM})


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", default="1000-1009")
    p.add_argument("--depths-mm", default="50,100")
    p.add_argument("--creeps-mm", default="0.3,0.5,1,2")
    p.add_argument("--jobs", type=int, default=2)
    ns = p.parse_args(argv)
    seeds = parse_seeds(ns.seeds)
    limit_mm = DeviceConfig().estimator.registration_watch_m * 1e3
    print(f"CPU: {cpu_model()}; seeds {ns.seeds}; the shipped watch holds beyond {limit_mm:.3f} mm "
          "(estimator.registration_watch_m)", flush=True)
    nominal = [(sc, ctrl, float(d), seed, 0.0, False) for sc in ("realistic", "paper", "stress")
               for ctrl in ("mpc", "pid", "mpc-no-rotation") for d in ns.depths_mm.split(",") for seed in seeds]
    creeping = [("realistic", ctrl, CREEP_DEPTH_MM, seed, float(c), watch) for c in ns.creeps_mm.split(",")
                for ctrl in ("mpc", "pid") for watch in (True, False) for seed in seeds]
    with ProcessPoolExecutor(max_workers=ns.jobs) as pool:
        results = list(pool.map(_run, nominal + creeping))
    print("\nnothing moved: the most the template hole's estimate moved after the watch began, per run (mm)")
    for sc in ("realistic", "paper", "stress"):
        runs = [r for (s, _c, _d, _seed, creep, _w), r in results if s == sc and not creep]
        shifts = [r.registration_shift_mm for r in runs]
        held = [r for r in runs if r.state == "HOLD"]
        print(f"  {sc:<10} {len(runs)} runs: p50 {percentile(shifts, 0.5):.3f}, p95 {percentile(shifts, 0.95):.3f}, "
              f"max {max(shifts):.3f} mm (margin to the limit: x{limit_mm / max(max(shifts), 1e-9):.1f}); "
              f"ended HOLD in {len(held)}")
    print(f"\ncreeping: realistic, {CREEP_DEPTH_MM:.0f} mm, a creep in x over {CREEP_OVER_MM:.0f} mm from "
          f"{CREEP_FROM_MM:.0f} mm; the true tip's lateral error at rest (mm)")
    for creep in (float(c) for c in ns.creeps_mm.split(",")):
        for ctrl in ("mpc", "pid"):
            for watch in (True, False):
                runs = [r for (_s, c, _d, _seed, cr, w), r in results if cr == creep and c == ctrl and w == watch]
                err = [r.lateral_mm for r in runs]
                ends = {st: sum(1 for r in runs if r.state == st) for st in sorted({r.state for r in runs})}
                line = (f"  {creep:.1f} mm, {ctrl:<4} {'watch' if watch else 'no watch':<8}: ended {ends}; error "
                        f"p50 {percentile(err, 0.5):.2f}, max {max(err):.2f} mm")
                held = [r for r in runs if r.state == "HOLD"]
                if held:
                    at = [CREEP_DEPTH_MM + r.error_mm[2] for r in held]
                    imaging = _scenario("realistic", creep).imaging
                    crept = [imaging.slip_at_m(d / 1e3) * 1e3 for d in at]
                    line += (f"; held at {min(at):.1f}-{max(at):.1f} mm, the creep then "
                             f"{min(crept):.2f}-{max(crept):.2f} mm")
                print(line)
    worst = max(r.registration_shift_mm for (_s, _c, _d, _seed, creep, _w), r in results if not creep)
    return 0 if worst < limit_mm else 1  # the shipped watch would have held a run where nothing moved

if __name__ == "__main__":
    sys.exit(main())
