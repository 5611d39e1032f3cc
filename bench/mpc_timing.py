"""MPC step time in closed loop: p50 / p99 / max over at least 10 000 solves, and the RTI call alone.

    python -m bench.mpc_timing [--solves 10000] [--scenario realistic] [--depth-mm 100] [--jobs 1]
        [--replays 1] [--cold [MIB]] [--idle MS] [--parts]

Runs lockstep insertions (bench.lockstep: the device's loop, estimator and MPC against the emulated
hardware) until enough MPC solves were timed. Each figure is the wall time of the controller's step
in a period where it solved (model maps, parameters, candidate warm starts, the compiled RTI step
through ``Function.buffer()``, checks), as the device publishes it in ``compute_time_s``.

Then the compiled RTI call alone, timed again on the inputs of every solve those runs made (their
states, warm starts, bounds and duals, recorded as they ran), each replayed once, in run order.
Run it on an otherwise idle machine with ``--jobs 1`` for the figure; more jobs share the cores.
``--replays N`` replays them N times, for a profile of the call: ``perf record -o mpc.perf python -m
bench.mpc_timing --solves 300 --replays 300``, then ``perf report -i mpc.perf --sort dso,sym``.
``--cold`` replays the call again with the caches emptied before each call (``COLD_EVICT_MIB``
streamed, or the MiB given: 4 empties L1 and L2 only), as the device runs it. ``--parts`` times
parts of that call the same way, each compiled alone: the condensing (device/mpc_condense.c), one
rollout (the rest is the QP).
``--idle MS`` replays the call after the thread slept MS (50: the MPC's period), as the solver thread
does between two solves, on at most ``IDLE_REPLAY_SOLVES`` of the recorded inputs; then the
same with ``IDLE_SPIN_S`` spun after the sleep, which wakes the core without touching the call's
code or data: what the spin takes back is the core's wake-up, what it leaves is the caches.
Percentiles: protocol.stats (nearest rank).
"""

from __future__ import annotations

import argparse
import logging
import statistics
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from bench.lockstep import LockstepRig, run_once
from bench.stack import cpu_model
from device.config import load_config
from device.mpc import NonlinearMpc, make_solver
from device.mpc_codegen import Layout, compile_functions, condense_function, least_squares_functions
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


#: ``--cold`` streams this many MiB before each replayed call by default: more than the last-level cache
#: (16 MiB on the AMD EPYC here), so that the call's code and data come from memory, as in the device,
#: where the sim, the station and the loop run on the same cores in the 50 ms between two solves
COLD_EVICT_MIB = 64


#: ``--idle`` replays this many of the recorded solves at most (evenly spread over them): each waits
#: the idle time first, so 600 take 30 s per line at 50 ms
IDLE_REPLAY_SOLVES = 600

#: ``--idle``'s second line spins this long after each sleep, before the call (a spin of 0.3 ms took
#: back little of the wake-up's cost on the AMD EPYC here, 1 ms most of it)
IDLE_SPIN_S = 1e-3


def _replay(states: list[dict[str, np.ndarray]], passes: int = 1, *, evict_mib: int = 0, idle_s: float = 0.0,
            spin_s: float = 0.0) -> list[float]:
    """The compiled RTI call alone on each recorded input, once each per pass (``evict_mib``: that much
    memory streamed through the caches before each call; ``idle_s``: the thread sleeps that long before
    each call, then spins ``spin_s``)."""
    solver, _fn = make_solver(load_config())
    junk = np.zeros(evict_mib * 2**20 // 8) if evict_mib > 0 else None
    times = []
    for _ in range(passes):
        for inputs in states:
            solver.load(inputs)
            if junk is not None:
                junk += 1.0
            if idle_s > 0.0:
                time.sleep(idle_s)
                awake = time.perf_counter() + spin_s
                while time.perf_counter() < awake:
                    pass
            t0 = time.perf_counter()
            solver.run()
            times.append(time.perf_counter() - t0)
    return times


def _parts(states: list[dict[str, np.ndarray]], passes: int = 1) -> dict[str, list[float]]:
    """Parts of the RTI call, each compiled alone as the step builds it (device/mpc_codegen.py) and
    replayed on the recorded inputs: the condensing (device/mpc_condense.c: the stages with their
    Jacobians, the sensitivities, ``J^T J`` and ``J^T r``), and one rollout of a plan (the step makes
    one for the new plan's cost and path). The rest of the step's call is the QP (DAQP) and the checks
    around it."""
    cfg = load_config()
    lim, lay = cfg.limits, Layout(cfg.needle.modes, cfg.mpc.horizon_steps)
    bounds = {"v_max": lim.max_insertion_speed_m_s, "w_max": lim.max_rotation_speed_rad_s}
    _lsq, _j0, _jw, _cost, rollout = least_squares_functions(cfg.needle, cfg.mpc, **bounds)
    # the condensing takes the inputs scaled by their bounds, the rollout the physical ones
    names = (("condensing (stages, J^T J, J^T r)", True), ("rollout of a plan", False))
    with tempfile.TemporaryDirectory(prefix="pin-bench-") as tmp:
        condense = condense_function(cfg.needle, cfg.mpc, workdir=Path(tmp), **bounds)
        built = [condense.fn, *compile_functions([rollout], cfg.mpc)]
    scale = np.tile([lim.max_insertion_speed_m_s, lim.max_rotation_speed_rad_s], lay.horizon)
    times: dict[str, list[float]] = {}
    for (name, scaled), fn in zip(names, built, strict=True):
        buf, run = fn.buffer()
        x, u, par = np.zeros(lay.nx), np.zeros(lay.nu), np.zeros(lay.n_params)
        for i, arr in enumerate((x, u, par)):
            buf.set_arg(i, memoryview(arr))
        outs = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        for i, out in enumerate(outs):
            buf.set_res(i, memoryview(out))
        times[name] = []
        for _ in range(passes):
            for inputs in states:
                x[:], par[:] = inputs["x0"], inputs["P"]
                u[:] = inputs["U"] / scale if scaled else inputs["U"]
                t0 = time.perf_counter()
                run()
                times[name].append(time.perf_counter() - t0)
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
    p.add_argument("--cold", type=int, nargs="?", const=COLD_EVICT_MIB, default=0, metavar="MIB",
                   help="also replay the RTI call with MIB (default 64) streamed through the caches before "
                        "each call (as in the device)")
    p.add_argument("--idle", type=float, default=0.0, metavar="MS",
                   help="also replay the RTI call with the thread asleep MS before each call (50: the MPC's "
                        "period at its 20 Hz), then with 1 ms spun after the sleep")
    p.add_argument("--parts", action="store_true",
                   help="also time parts of the RTI call (the condensing, a rollout)")
    ns = p.parse_args(argv)
    if ns.cold < 0:
        p.error("--cold takes the MiB to stream, 0 or more")
    if not ns.idle >= 0.0:  # (NaN too)
        p.error(f"--idle takes the milliseconds to sleep, 0 or more, not {ns.idle}")
    idle_s = ns.idle / 1e3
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
    if ns.cold:
        print(f"  the same with {ns.cold} MiB streamed through the caches before each call: "
              f"{_pcts(_replay(states, ns.replays, evict_mib=ns.cold))}")
    if idle_s > 0.0:
        spread = states[::max(1, -(-len(states) // IDLE_REPLAY_SOLVES))]
        asleep = _replay(spread, ns.replays, idle_s=idle_s)
        print(f"  the same with the thread asleep {idle_s * 1e3:g} ms before each call: {_pcts(asleep)}")
        woken = _replay(spread, ns.replays, idle_s=idle_s, spin_s=IDLE_SPIN_S)
        print(f"  the same asleep {idle_s * 1e3:g} ms, then {IDLE_SPIN_S * 1e3:g} ms spun before each call: "
              f"{_pcts(woken)}")
    if ns.parts:
        for name, part in _parts(states, ns.replays).items():
            print(f"  part of it, {name}: {_pcts(part)}")
    print(f"mean MPC step {statistics.fmean(times) * 1e3:.3f} ms; share under 0.5 ms: "
          f"{100 * sum(t < 5e-4 for t in times) / len(times):.1f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
