"""The response to a 0.5 mm sideways step of the target at half depth (the paper's Fig. 7b), MPC and PID.

    python -m bench.step_response [--scenario realistic] [--controllers mpc,pid] [--depth-mm 100]
        [--step-mm 0.5] [--seeds 30] [--seed-base 1000] [--jobs 2] [--plot FILE.png]

At half depth the station re-plans the target sideways (x) by ``--step-mm`` with a new insert
command. Scored from the plant's truth, after the step: the line is the straight one from the entry
to the new target. Two tips: the *loaded* tip, as it cuts (the bevel's elastic share included), and
the tip *at rest*, the shaft's own (the loaded tip less the seed's elastic share in the bevel's
direction, the share measured in that seed's plant as ``bench.path_bound`` does, the direction from
the plant's rotation): where the tip would spring back to if the insertion stopped, the part the
steering owns.

Each seed is also inserted without the step (the same plant and noise). Printed per controller:
- per run: the overshoot, the largest error beyond the new line after the step in % of the step
  (the tip's error when the step comes is too small and too variable to divide by), p50 and p95 over
  the seeds; the same figure of the runs without the step, beyond the old line in the step's
  direction from the same depth on: the wander in flight, which any step run carries too;
- the mean response: the seeds' mean error to the new line, depth by depth (the wander, which
  differs from seed to seed, averages out; the no-step runs' mean shows what is left of it), its
  overshoot in % of the step and the largest standard error of that mean; and the depth after the
  step at which the mean tip at rest first comes within 10 % of the step of the new line;
- the error at rest at the end against the new target.
Percentiles: protocol.stats.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bench.lockstep import Run, run_once
from bench.path_bound import share_task
from bench.study import EVALUATION_SEED_BASE
from protocol.stats import percentile
from sim.scenario import Scenario, load_scenario

_TRACE_EVERY = 5


#: the mean response is read once per this much depth after the step
GRID_STEP_MM = 0.1
#: the mean tip at rest has come to the new line when it is within this share of the step
SETTLED_SHARE = 0.1


def overshoot_pct(run: Run, step_m: float, share_mm: float = 0.0) -> float:
    """The largest error beyond the line from half depth on (where the step comes), in % of the step:
    of the loaded tip, or, with ``share_mm``, of the tip at rest (the loaded tip less that share in the
    bevel's direction, the plant's rotation ``phi``: the bevel points along (cos phi, sin phi)). Of a
    run without the step, the same beyond the old line in the step's direction (+x)."""
    t = run.trace
    after = [i for i, s in enumerate(t["depth_mm"]) if s >= run.depth_mm / 2]
    if not after:
        return math.nan
    beyond = max(t["x_mm"][i] - share_mm * math.cos(t["phi_rad"][i]) - t["ref_x_mm"][i] for i in after)
    return 100.0 * max(0.0, beyond) / (step_m * 1e3)


def errors_on(run: Run, share_mm: float, depths_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The loaded tip's and the tip at rest's error to the line in x (mm) at ``depths_mm`` (the rail's,
    from half depth on), interpolated in the run's trace from half depth on: a sample before the step
    is measured against the old line, and is not mixed into the new line's errors."""
    t = run.trace
    s = np.asarray(t["depth_mm"])
    # np.interp needs rising depths: a pause repeats one, a step back (a hold's) goes over old ones
    keep = (s >= run.depth_mm / 2) & np.r_[True, s[1:] > np.maximum.accumulate(s)[:-1]]
    loaded = (np.asarray(t["x_mm"]) - np.asarray(t["ref_x_mm"]))[keep]
    rest = loaded - share_mm * np.cos(np.asarray(t["phi_rad"])[keep])
    return np.interp(depths_mm, s[keep], loaded), np.interp(depths_mm, s[keep], rest)


@dataclass(frozen=True)
class MeanResponse:
    """The seeds' errors to the new line after the step, depth by depth (one row per seed), of the
    loaded tip and of the tip at rest, and their means."""

    depths_mm: np.ndarray
    loaded_runs_mm: np.ndarray
    rest_runs_mm: np.ndarray

    def mean_mm(self, *, rest: bool) -> np.ndarray:
        return (self.rest_runs_mm if rest else self.loaded_runs_mm).mean(axis=0)

    def sem_mm(self, *, rest: bool) -> np.ndarray:
        """The standard error of each depth's mean."""
        runs = self.rest_runs_mm if rest else self.loaded_runs_mm
        return runs.std(axis=0, ddof=1) / math.sqrt(len(runs))

    def overshoot_pct(self, step_m: float, *, rest: bool) -> float:
        """The mean's largest error beyond the line, in % of the step."""
        return 100.0 * max(0.0, float(self.mean_mm(rest=rest).max())) / (step_m * 1e3)

    def largest_sem_pct(self, step_m: float, *, rest: bool) -> float:
        return 100.0 * float(self.sem_mm(rest=rest).max()) / (step_m * 1e3)

    def settled_after_mm(self, step_m: float) -> float:
        """Depth after the step at which the mean tip at rest first comes within ``SETTLED_SHARE`` of
        the step of the new line (NaN: never)."""
        near = np.nonzero(self.mean_mm(rest=True) >= -SETTLED_SHARE * step_m * 1e3)[0]
        return float(self.depths_mm[near[0]] - self.depths_mm[0]) if len(near) else math.nan


def mean_response(runs: list[Run], shares_mm: dict[int, float]) -> MeanResponse:
    """``runs`` (one per seed, each with its seed's elastic share, at least two) from half depth to just
    short of the depth (the last trace sample is a period before it)."""
    depth_mm = runs[0].depth_mm
    depths = np.arange(depth_mm / 2, depth_mm - 2 * GRID_STEP_MM, GRID_STEP_MM)
    loaded, rest = zip(*(errors_on(r, shares_mm[r.seed], depths) for r in runs), strict=True)
    return MeanResponse(depths, np.array(loaded), np.array(rest))


def plot(responses: dict[str, MeanResponse], step_m: float, title: str, out: Path) -> None:
    """One panel per controller: each seed's tip at rest (thin), the mean tip at rest with two standard
    errors, the mean loaded tip, and the goal's bound (30 % of the step beyond the new line)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(responses), figsize=(6 * len(responses), 4.2), sharey=True, squeeze=False)
    for ax, (name, resp) in zip(axes[0], responses.items(), strict=True):
        z = resp.depths_mm
        for row in resp.rest_runs_mm:
            ax.plot(z, row, color="0.75", lw=0.5)
        rest, sem = resp.mean_mm(rest=True), resp.sem_mm(rest=True)
        ax.fill_between(z, rest - 2 * sem, rest + 2 * sem, color="C0", alpha=0.25, lw=0)
        ax.plot(z, rest, color="C0", lw=2, label="tip at rest: the seeds' mean (2 s.e.)")
        ax.plot(z, resp.mean_mm(rest=False), color="C3", lw=1.5, label="loaded tip: the seeds' mean")
        ax.axhline(0.0, color="k", lw=0.8)
        ax.axhline(0.3 * step_m * 1e3, color="k", lw=0.8, ls="--", label="30 % of the step beyond the line")
        ax.set(title=f"{name}: {len(resp.rest_runs_mm)} seeds (grey: each seed's tip at rest)",
               xlabel="depth (mm)")
        ax.legend(fontsize=8, loc="lower right")
    axes[0, 0].set(ylabel="error to the new line, x (mm)")
    fig.suptitle(title)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def _task(args: tuple[Scenario, str, float, int, float]) -> Run:
    scenario, controller, depth_m, seed, step_m = args
    logging.getLogger("device").setLevel(logging.ERROR)
    return run_once(scenario, controller, depth_m, seed, trace_every=_TRACE_EVERY, target_step_m=step_m)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="realistic")
    p.add_argument("--controllers", default="mpc,pid")
    p.add_argument("--depth-mm", type=float, default=100.0)
    p.add_argument("--step-mm", type=float, default=0.5)
    p.add_argument("--seeds", type=int, default=30)
    p.add_argument("--seed-base", type=int, default=EVALUATION_SEED_BASE)
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    p.add_argument("--plot", type=Path, help="also draw the seeds' mean response into this PNG")
    ns = p.parse_args(argv)
    scenario = load_scenario(ns.scenario)
    seeds = range(ns.seed_base, ns.seed_base + ns.seeds)
    print(f"step of {ns.step_mm} mm at half depth, scenario {scenario.name}, {ns.depth_mm:.0f} mm, "
          f"seeds {seeds[0]}-{seeds[-1]}")
    step_m = ns.step_mm / 1e3
    responses: dict[str, MeanResponse] = {}
    with ProcessPoolExecutor(max_workers=ns.jobs) as pool:
        shares = dict(zip(seeds, pool.map(share_task, [(scenario, ns.depth_mm / 1e3, s) for s in seeds]), strict=True))
        for controller in ns.controllers.split(","):
            runs = list(pool.map(_task, [(scenario, controller, ns.depth_mm / 1e3, s, step_m) for s in seeds]))
            flat = list(pool.map(_task, [(scenario, controller, ns.depth_mm / 1e3, s, 0.0) for s in seeds]))
            # a seed counts only if it reached the target both ways: the two means are of the same seeds
            kept = [(r, f) for r, f in zip(runs, flat, strict=True) if not r.faulted and not f.faulted]
            if len(kept) < 2:
                print(f"  {controller:<6} {len(kept)} seeds reached the target with and without the step: no figures")
                continue
            runs, flat = [r for r, _ in kept], [f for _, f in kept]
            print(f"  {controller} ({len(runs)} seeds reached the target with and without the step):")
            for name, share_of in (("loaded tip", lambda _seed: 0.0), ("tip at rest", shares.__getitem__)):
                over = [overshoot_pct(r, step_m, share_of(r.seed)) for r in runs]
                wander = [overshoot_pct(r, step_m, share_of(r.seed)) for r in flat]
                print(f"    {name:<11}  per run: overshoot p50 {percentile(over, 0.5):.0f} %  p95 "
                      f"{percentile(over, 0.95):.0f} %;  without the step p50 {percentile(wander, 0.5):.0f} %  p95 "
                      f"{percentile(wander, 0.95):.0f} %")
            mean, mean_flat = mean_response(runs, shares), mean_response(flat, shares)
            responses[controller] = mean
            for name, rest in (("loaded tip", False), ("tip at rest", True)):
                left = np.abs(mean_flat.mean_mm(rest=rest)).max()
                print(f"    {name:<11}  mean response: overshoot {mean.overshoot_pct(step_m, rest=rest):.0f} % "
                      f"(standard error up to {mean.largest_sem_pct(step_m, rest=rest):.0f} %); the mean without "
                      f"the step within {left:.3f} mm of the line")
            rest = [r.lateral_mm for r in runs]
            print(f"    the mean tip at rest within {SETTLED_SHARE:.0%} of the step of the new line "
                  f"{mean.settled_after_mm(step_m):.1f} mm after the step;  error at rest p50 "
                  f"{percentile(rest, 0.5):.3f}  p95 {percentile(rest, 0.95):.3f} mm", flush=True)
    print(f"  the seeds' elastic share at {ns.depth_mm:.0f} mm: {min(shares.values()):.3f}-{max(shares.values()):.3f} "
          "mm (bench.path_bound)")
    if ns.plot and responses:
        plot(responses, step_m, f"The response to a {ns.step_mm} mm step of the target at half depth, scenario "
             f"{scenario.name}, seeds {seeds[0]}-{seeds[-1]}", ns.plot)
        print(f"  the mean response drawn in {ns.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
