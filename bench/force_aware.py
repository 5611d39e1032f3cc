"""The force-aware insertion speed: a dense gland whose friction grows with the speed, with and without it.

    python -m bench.force_aware [--seeds 1000-1009] [--depths-mm 80,100] [--controllers mpc,pid] [--jobs 2]

Lockstep (bench/lockstep.py), scored from the plant's truth. The ``dense`` scenario (sim/scenarios/
dense.toml) is the realistic world with the shaft friction at the top of physics.md's range and an
assumed viscous share, so that at the device's full speed the axial force passes the device's limit
(``limits.max_axial_force_n``, 10 N: a fault) in the deeper insertions. Each run is done twice on the
same seed: with the shipped force-aware speed (insertion slows from half of the axial limit to a creep
at 85 %, every controller's depth loop and the MPC's speed bound), and with it off
(``limits.force_aware_speed = false``).

Printed per controller, depth and variant: how the runs ended (and the reasons of the faults), then
over the runs that reached the target the true tip's lateral error at rest (mean, p95, max), the cut
path's max over the second half (mean, p95), the peak axial force and the insertion's duration; then
the mean error at rest of both variants over the seeds that both reached (paired).
Percentiles: protocol.stats (nearest rank). Exit 1 if a run with the force-aware speed faulted.
"""

from __future__ import annotations

import argparse
import logging
import statistics
import sys
from collections import Counter
from concurrent.futures import ProcessPoolExecutor

from bench.lockstep import Run, parse_seeds, run_once
from bench.stack import cpu_model
from device.config import DeviceConfig
from protocol.stats import percentile
from sim.scenario import load_scenario

SCENARIO = "dense"


def _config(force_aware: bool) -> DeviceConfig:
    cfg = DeviceConfig()
    return cfg.model_copy(update={"limits": cfg.limits.model_copy(update={"force_aware_speed": force_aware})})


def _run(job: tuple[str, float, int, bool]) -> tuple[tuple[str, float, int, bool], Run]:
    controller, depth_mm, seed, force_aware = job
    logging.getLogger("device").setLevel(logging.ERROR)  # the faults' own messages: the table says them
    return job, run_once(load_scenario(SCENARIO), controller, depth_mm / 1e3, seed, _config(force_aware))


def _row(runs: list[Run]) -> str:
    reached = [r for r in runs if not r.faulted]
    reasons = Counter("axial force at its limit" if r.reason.startswith("axial force") else r.reason
                      for r in runs if r.faulted)
    line = f"reached {len(reached)}/{len(runs)}"
    if reasons:
        line += " (" + "; ".join(f"{n}x {why}" for why, n in reasons.most_common()) + ")"
    if reached:
        err = [r.lateral_mm for r in reached]
        cut = [r.cut_path_max_mm for r in reached]
        line += (f"; at rest mean {statistics.fmean(err):.3f}, p95 {percentile(err, 0.95):.3f}, max {max(err):.3f} mm"
                 f"; cut path max mean {statistics.fmean(cut):.3f}, p95 {percentile(cut, 0.95):.3f} mm")
    peak = [r.peak_sensor_force_n for r in runs]
    line += f"; peak axial p50 {percentile(peak, 0.5):.2f}, max {max(peak):.2f} N"
    if reached:
        line += f"; insertion {statistics.fmean(r.insertion_s for r in reached):.1f} s"
    return line


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", default="1000-1009")
    p.add_argument("--depths-mm", default="80,100")
    p.add_argument("--controllers", default="mpc,pid")
    p.add_argument("--jobs", type=int, default=2)
    ns = p.parse_args(argv)
    seeds, depths = parse_seeds(ns.seeds), [float(d) for d in ns.depths_mm.split(",")]
    controllers = ns.controllers.split(",")
    lim = DeviceConfig().limits
    print(f"CPU: {cpu_model()}; scenario {SCENARIO}, seeds {ns.seeds}; axial limit {lim.max_axial_force_n:g} N, "
          f"slowing from {lim.slow_from_ft_fraction:g} of it, creeping ({lim.creep_speed_m_s * 1e3:g} mm/s) from "
          f"{lim.creep_at_ft_fraction:g}", flush=True)
    jobs = [(c, d, seed, aware) for c in controllers for d in depths for aware in (True, False) for seed in seeds]
    with ProcessPoolExecutor(max_workers=ns.jobs) as pool:
        results = list(pool.map(_run, jobs))
    for c in controllers:
        for d in depths:
            for aware in (True, False):
                runs = [r for (cc, dd, _s, aa), r in results if (cc, dd, aa) == (c, d, aware)]
                print(f"  {c:<4} {d:>5.0f} mm, force-aware {'on ' if aware else 'off'}: {_row(runs)}", flush=True)
            by_seed = {(seed, aa): r for (cc, dd, seed, aa), r in results if (cc, dd) == (c, d)}
            both = [seed for seed in seeds if not by_seed[seed, True].faulted and not by_seed[seed, False].faulted]
            if both:
                on = statistics.fmean(by_seed[seed, True].lateral_mm for seed in both)
                off = statistics.fmean(by_seed[seed, False].lateral_mm for seed in both)
                print(f"  {c:<4} {d:>5.0f} mm, the {len(both)} seeds both reached: at rest mean {on:.3f} mm with "
                      f"the slowdown, {off:.3f} mm without", flush=True)
    return 1 if any(r.faulted for (_c, _d, _s, aware), r in results if aware) else 0


if __name__ == "__main__":
    sys.exit(main())
