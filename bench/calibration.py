"""The sim's calibration against physics.md: the tip deflection at 100 mm for a bevel force of 0.1 and 0.3 N.

    python -m bench.calibration [--depth-mm 100] [--set tissue.stiffness_n_per_mm2=0.015 ...]

physics.md (calibration [D], guide at 20 mm): F_b = 0.1 N gives 2.0-2.6 mm of tip deflection at
100 mm, 0.3 N gives 6-7.8 mm. Each case is one straight insertion (the device's "open-loop"
controller: the depth loop only, the bevel held at 0) into the default scenario's tissue, not
randomised, the template hole on the line, through the lockstep harness; the device's lateral
safety limit is lifted so the bevel can bend the needle as far as it will. Printed: the tip's
deflection while it cuts at the depth (the bevel loaded) and at rest after the insertion stops
(the bevel's elastic share sprung back), against the published range; and that elastic share per
newton of bevel force, the floor of any cut path that is steered while cutting: the loaded tip sits
that far from the shaft, in the bevel's direction, whichever way the bevel points.
"""

from __future__ import annotations

import argparse
import sys

from bench.lockstep import run_once
from device.config import load_config
from sim.scenario import Scenario, load_scenario

#: physics.md: bevel force (N) -> tip deflection range at 100 mm (mm)
PUBLISHED_MM = {0.1: (2.0, 2.6), 0.3: (6.0, 7.8)}


def straight_insertion_mm(scenario: Scenario, depth_m: float, seed: int = 1) -> tuple[float, float]:
    """(while cutting at the depth, at rest after it): the tip's distance from the line for one straight
    insertion to ``depth_m`` in ``scenario``'s plant drawn for ``seed``, the bevel held at angle 0, no
    entry offset, the depth loop alone and the lateral safety limit lifted (the bevel bends the needle
    its way)."""
    straight = scenario.model_copy(update={
        "tip": scenario.tip.model_copy(update={"bevel_angle_deg": 0.0}),
        "template": scenario.template.model_copy(update={"offset_mm": 0.0}),
    })
    run = run_once(straight, "open-loop", depth_m, seed, load_config(None, {"safety.max_lateral_m": 0.03}))
    if run.faulted or not run.cut_path_mm:
        raise RuntimeError(f"seed {seed}: the straight insertion did not reach {depth_m * 1e3:.0f} mm: {run.reason}")
    return run.cut_path_mm[-1], run.lateral_mm


def deflection_mm(bevel_force_n: float, depth_m: float = 0.1, overrides: dict[str, object] | None = None
                  ) -> tuple[float, float]:
    """(while cutting at the depth, at rest after it) for one straight insertion with the bevel at 0."""
    scenario = load_scenario(None, {"tip.bevel_force_n": bevel_force_n, "randomize.enabled": False,
                                    **(overrides or {})})
    return straight_insertion_mm(scenario, depth_m)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--depth-mm", type=float, default=100.0)
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="a scenario field override")
    ns = p.parse_args(argv)
    overrides = {k: float(v) for k, v in (item.split("=", 1) for item in ns.set)}
    sc = load_scenario(None, overrides)
    layers = [layer.stiffness_factor for layer in sc.tissue.layers]
    print(f"tissue k_t {sc.tissue.stiffness_n_per_mm2} N/mm2 (layers x {layers}), "
          f"relaxation {sc.tissue.relaxation_s} s, "
          f"guide at {sc.template.guide_distance_mm} mm, {sc.needle.modes} modes")
    shares = []
    for force, (lo, hi) in PUBLISHED_MM.items():
        cutting, rest = deflection_mm(force, ns.depth_mm / 1e3, overrides)
        shares.append((cutting - rest) / force)
        print(f"F_b {force:.1f} N at {ns.depth_mm:.0f} mm: while cutting {cutting:.2f} mm, at rest {rest:.2f} mm; "
              f"physics.md {lo}-{hi} mm")
    share = sum(shares) / len(shares)
    print(f"elastic share of the loaded tip: {share:.2f} mm per N of bevel force")
    for name in ("realistic", "stress"):
        world = load_scenario(name)
        f_hi = world.tip.bevel_force_n * (1 + world.randomize.bevel_force_pct / 100)
        print(f"  {name}: F_b {world.tip.bevel_force_n} N nominal: {share * world.tip.bevel_force_n:.2f} mm; "
              f"at the randomisation's top ({f_hi:.3f} N): {share * f_hi:.2f} mm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
