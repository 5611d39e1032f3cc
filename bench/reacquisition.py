"""The F/T sensor's check on the tracker's re-acquisition: a needle the tissue threw against a tracker that moved.

    python -m bench.reacquisition [--stress-depths-mm 70,100] [--stress-seeds 1000-1015]
        [--offsets-mm 1.5,2,2.5,3] [--forged-seeds 2,3,4] [--forged-from-mm 10,30]

Lockstep (bench/lockstep.py), MPC, the plant's truth known. Both kinds of run give rows of tracker
fixes that agree with each other and not with the model:

- *thrown*: the stress scenario's calcification throws the tip sideways at 45-50 mm (evaluation
  seeds, as the study draws them);
- *moved*: from ``--forged-from-mm`` on, the realistic scenario's tracker is replaced by fixes
  offset from the true tip by a steady ``--offsets-mm`` in x, 20 times a second: what a bumped
  probe or a slipped registration gives.

Imaging alone cannot tell the two apart. For each decision the estimator makes on such a row, this
prints the F/T sensor's mean normalised innovation over the row (``last_break_ft_nis``), which the
device compares with ``estimator.imaging_reacquire_ft_nis``, and what it decided; then the range
of each kind and how its insertions ended. Only runs whose fixes formed such a row are listed.
"""

from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import dataclass, field

from bench.lockstep import LockstepRig, insert_with_forged_fixes, parse_seeds, run_once
from device.config import DeviceConfig
from sim.scenario import load_scenario

FIX_EVERY_TICKS = 25  # the forged tracker's 20 Hz at the lockstep's 500 Hz


@dataclass
class Decisions:
    """The estimator's decisions on rows of agreeing fixes in one run: (depth mm, F/T mean NIS, re-acquired)."""

    rows: list[tuple[float, float, bool]] = field(default_factory=list)

    def instrument(self, rig: LockstepRig) -> None:
        est = rig.estimator
        decide = est._ft_sees_a_break  # noqa: SLF001 - the decision itself, as the estimator makes it

        def spy() -> bool:
            accepted = decide()
            self.rows.append((rig.hw.plant.st.s * 1e3, est.last_break_ft_nis, accepted))
            return accepted

        est._ft_sees_a_break = spy  # type: ignore[method-assign]


def _line(label: str, state: str, d: Decisions) -> str:
    steps = ", ".join(f"{'re-acquired' if ok else 'refused'} at {s:.1f} mm (NIS {nis:.1f})" for s, nis, ok in d.rows)
    return f"{label:<34} {state:<15} {steps}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--stress-depths-mm", default="70,100")
    p.add_argument("--stress-seeds", default="1000-1015")
    p.add_argument("--offsets-mm", default="1.5,2,2.5,3")
    p.add_argument("--forged-seeds", default="2,3,4")
    p.add_argument("--forged-from-mm", default="10,30")
    ns = p.parse_args(argv)
    logging.getLogger("device").setLevel(logging.ERROR)  # each gated fix's warning: the decisions below say it
    limit = DeviceConfig().estimator.imaging_reacquire_ft_nis
    kinds: dict[str, list[tuple[str, Decisions]]] = {"thrown": [], "moved": []}
    stress = load_scenario("stress")
    for depth in (float(v) for v in ns.stress_depths_mm.split(",")):
        for seed in parse_seeds(ns.stress_seeds):
            d = Decisions()
            run = run_once(stress, "mpc", depth / 1e3, seed, on_rig=d.instrument)
            if d.rows:
                kinds["thrown"].append((run.state, d))
                print(_line(f"thrown: stress {depth:.0f} mm seed {seed}", run.state, d), flush=True)
    for offset in (float(v) for v in ns.offsets_mm.split(",")):
        for seed in parse_seeds(ns.forged_seeds):
            for from_mm in (float(v) for v in ns.forged_from_mm.split(",")):
                d = Decisions()
                forged = insert_with_forged_fixes(lambda _k, off=offset * 1e-3: off, every_ticks=FIX_EVERY_TICKS,
                                                  overrides={"imaging.rate_hz": 0.0}, seed=seed, depth_m=0.06,
                                                  from_depth_m=from_mm / 1e3, on_rig=d.instrument)
                if d.rows:
                    kinds["moved"].append((forged.state.value, d))
                    print(_line(f"moved: {offset:.1f} mm from {from_mm:.0f} mm, seed {seed}", forged.state.value, d),
                          flush=True)
    print(f"\nthe device re-acquires a row above a mean NIS of {limit:.1f} (estimator.imaging_reacquire_ft_nis)")
    for kind, runs in kinds.items():
        if not runs:
            print(f"{kind}: no run formed a row of agreeing fixes")
            continue
        nis = [v for _state, d in runs for _s, v, _ok in d.rows]
        first = [d.rows[0][1] for _state, d in runs]
        reacquired = sum(1 for _state, d in runs if any(ok for _s, _v, ok in d.rows))
        ends = {state: sum(1 for s, _d in runs if s == state) for state in sorted({s for s, _d in runs})}
        print(f"{kind}: {len(runs)} runs, {len(nis)} decisions, mean NIS {min(nis):.1f}-{max(nis):.1f} "
              f"(at the first decision {min(first):.1f}-{max(first):.1f}); re-acquired in {reacquired}; ended {ends}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
