"""MPC step time in closed loop: p50 / p99 / max over at least 10 000 solves, and the RTI call alone.

    python -m bench.mpc_timing [--solves 10000] [--scenario realistic] [--depth-mm 100] [--jobs 1]
        [--replays 1]

Runs lockstep insertions (bench.lockstep: the device's loop, estimator and MPC against the emulated
hardware) until enough MPC solves were timed. Each figure is the wall time of the controller's step
in a period where it solved (model maps, parameters, candidate warm starts, the compiled RTI step
through ``Function.buffer()``, checks), as the device publishes it in ``compute_time_s``.

Then the compiled RTI call alone, timed again on the inputs of every solve those runs made (their
states, warm starts, bounds and duals, recorded as they ran), each replayed once, in run order.
Run it on an otherwise idle machine with ``--jobs 1`` for the figure; more jobs share the cores.
``--replays N`` replays them N times, for a profile of the call: ``perf record -o mpc.perf python -m
bench.mpc_timing --solves 300 --replays 300``, then ``perf report -i mpc.perf --sort dso,sym``.
Percentiles: protocol.stats (nearest rank).
"""

from __future__ import annotations

import argparse
import logging
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from bench.lockstep import LockstepRig, run_once
from bench.stack import cpu_model
from device.config import load_config
from device.mpc import NonlinearMpc, make_solver
from protocol.stats import percentile
from sim.scenario import load_scenario


def _run(args: tuple[str, float, int]) -> tuple[list[float], list[dict[str, np.ndarray]]]:
    """One insertion: the MPC step times, and the RTI call's inputs of every solve it made."""
    scenario, depth_m, seed = args
    logging.getLogger("device").setLevel(logging.ERROR)  # the gated tracker fixes: counted, not printed
    recorded: list[dict[str, np.ndarray]] = []

    def instrument(rig: LockstepRig) -> None:
        if not isinstance(rig.controller, NonlinearMpc):
            raise TypeError(f"expected the MPC, got {rig.controller.name}")
        solver = rig.controller.solver
        call = solver.run

        def recording() -> None:
            recorded.append(solver.inputs())
            call()

        solver.run = recording  # type: ignore[method-assign]

    run = run_once(load_scenario(scenario), "mpc", depth_m, seed, on_rig=instrument)
    return run.compute_s, recorded


def _replay(states: list[dict[str, np.ndarray]], passes: int = 1) -> list[float]:
    """The compiled RTI call alone on each recorded input, once each per pass."""
    solver, _fn = make_solver(load_config())
    times = []
    for _ in range(passes):
        for inputs in states:
            solver.load(inputs)
            t0 = time.perf_counter()
            solver.run()
            times.append(time.perf_counter() - t0)
    return times


def _pcts(values: list[float]) -> str:
    v = [x * 1e3 for x in values]
    return (f"p50 {percentile(v, 0.5):.3f} ms, p90 {percentile(v, 0.9):.3f} ms, p99 {percentile(v, 0.99):.3f} ms, "
            f"max {max(v):.3f} ms (n = {len(v)})")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--solves", type=int, default=10_000)
    p.add_argument("--scenario", default="realistic")
    p.add_argument("--depth-mm", type=float, default=100.0)
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--replays", type=int, default=1,
                   help="passes of the replay over the recorded solves (many, for a profiler: perf record)")
    ns = p.parse_args(argv)
    make_solver(load_config())  # compile (or load) once before timing
    times: list[float] = []
    states: list[dict[str, np.ndarray]] = []
    t0 = time.perf_counter()
    seed = 0
    with ProcessPoolExecutor(max_workers=ns.jobs) as pool:
        while len(times) < ns.solves:
            batch = range(seed, seed + max(1, ns.jobs))
            seed += len(batch)
            for step_times, recorded in pool.map(_run, [(ns.scenario, ns.depth_mm / 1e3, s) for s in batch]):
                times.extend(step_times)
                states.extend(recorded)
    print(f"CPU: {cpu_model()}")
    print(f"MPC step in closed loop ({ns.scenario}, {ns.depth_mm:.0f} mm, {seed} insertions, seeds 0-{seed - 1}, "
          f"{time.perf_counter() - t0:.0f} s): {_pcts(times)}")
    rti = _replay(states, ns.replays)
    passes = f", {ns.replays} passes" if ns.replays > 1 else ""
    print(f"compiled RTI call alone, replayed on those runs' {len(states)} recorded solves{passes}: {_pcts(rti)}")
    print(f"mean MPC step {statistics.fmean(times) * 1e3:.3f} ms; share under 0.5 ms: "
          f"{100 * sum(t < 5e-4 for t in times) / len(times):.1f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
