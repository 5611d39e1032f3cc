"""MPC step time in closed loop: p50 / p99 / max over at least 10 000 solves.

    python -m bench.mpc_timing [--solves 10000] [--scenario realistic] [--depth-mm 100] [--jobs 1]

Runs lockstep insertions (bench.study's rig: the device's loop, estimator and MPC against the
emulated hardware) until enough MPC solves were timed. Each figure is the wall time of the
controller's step in a period where it solved (model maps, parameters, candidate warm starts, the
compiled RTI step through ``Function.buffer()``, checks), as the device publishes it in
``compute_time_s``. Also printed: the compiled RTI call alone, timed on the states of the same runs.
Run it on an otherwise idle machine with ``--jobs 1`` for the figure; more jobs share the cores.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from bench.study import run_once
from device.config import load_config
from device.mpc import make_solver
from sim.scenario import load_scenario


def _runs(args: tuple[str, float, int]) -> list[float]:
    scenario, depth_m, seed = args
    return run_once(load_scenario(scenario), "mpc", depth_m, seed).compute_s


def _rti_call_times(n: int) -> list[float]:
    """The compiled RTI step alone, from one realistic state, warm-started as in the loop."""
    from device.controller import ControlInputs
    from device.estimator import ModelState
    from device.mpc import NonlinearMpc
    from device.needle_model import NeedleModel

    config = load_config()
    solver, _fn = make_solver(config)
    mpc = NonlinearMpc(config, solver=solver)
    model = NeedleModel(config.needle)
    st = model.statics(0.04, 1.0)
    est = ModelState(s_m=0.04, phi_rad=0.5, m_x=3e-4 * st.phi_bar,
                     m_y=-2e-4 * st.phi_bar, guide_offset_m=(3e-4, -2e-4), bevel_force_n=0.15, axial_force_n=1.0,
                     statics=st)
    mpc.step(ControlInputs(depth_m=0.04, target_depth_m=0.08, tip_x_m=0, tip_y_m=0, slope_x=0, slope_y=0,
                           phi_rad=0.5, dt_s=1.0 / config.mpc.rate_hz, model=est))
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        solver.run()
        times.append(time.perf_counter() - t0)
    return times


def _pcts(values: list[float]) -> str:
    v = np.array(values) * 1e3
    return (f"p50 {np.percentile(v, 50):.3f} ms, p90 {np.percentile(v, 90):.3f} ms, p99 {np.percentile(v, 99):.3f} ms, "
            f"max {v.max():.3f} ms (n = {len(v)})")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--solves", type=int, default=10_000)
    p.add_argument("--scenario", default="realistic")
    p.add_argument("--depth-mm", type=float, default=100.0)
    p.add_argument("--jobs", type=int, default=1)
    ns = p.parse_args(argv)
    make_solver(load_config())  # compile (or load) once before timing
    per_run = max(1, int(ns.depth_mm / 10.0 * load_config().mpc.rate_hz))  # ~10 mm/s
    seeds = range((ns.solves + per_run - 1) // per_run + 1)
    times: list[float] = []
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=ns.jobs) as pool:
        for batch in pool.map(_runs, [(ns.scenario, ns.depth_mm / 1e3, s) for s in seeds]):
            times.extend(batch)
    print(f"MPC step in closed loop ({ns.scenario}, {ns.depth_mm:.0f} mm, {len(seeds)} insertions, "
          f"{time.perf_counter() - t0:.0f} s): {_pcts(times)}")
    rti = _rti_call_times(10_000)
    print(f"compiled RTI call alone: {_pcts(rti)}")
    print(f"mean MPC step {statistics.fmean(times) * 1e3:.3f} ms; share under 0.5 ms: "
          f"{100 * np.mean(np.array(times) < 5e-4):.1f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
