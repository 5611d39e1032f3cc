"""Real-time factor of the emulated hardware: plant + drive servo loops per SYNC period.

    python -m bench.sim_rtf [--modes 6] [--scenario realistic] [--depth-mm 100] [--sync-ms 2]

Runs the emulated hardware's synchronous cycle (``EmulatedHardware.advance`` plus its sensors) on
one core without a bus partner, inserting at 10 mm/s while spinning at 2 rev/s, and prints the
per-SYNC compute time (median, p99, max) and the real-time factor (SYNC period / compute time).
Goal (issue 3): at least 5x real time with n = 6 at the 0.5 ms integration step.
"""

from __future__ import annotations

import argparse
import statistics
import time
import uuid

import can

from protocol import can_frames as cf
from protocol.cia402 import DriveState, Mode
from sim.hardware import EmulatedHardware, HardwareConfig
from sim.scenario import load_scenario


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--modes", type=int, default=6)
    p.add_argument("--scenario", default="realistic")
    p.add_argument("--depth-mm", type=float, default=100.0)
    p.add_argument("--sync-ms", type=float, default=2.0)
    ns = p.parse_args()
    scenario = load_scenario(ns.scenario, {"needle.modes": ns.modes})
    bus = can.Bus(interface="virtual", channel=f"rtf-{uuid.uuid4().hex}")
    try:
        hw = EmulatedHardware(bus, HardwareConfig(sync_period_s=ns.sync_ms / 1e3, scenario=scenario))
        for drive in (hw.rail, hw.rotation):  # enabled in CSV, as the device leaves them
            drive.state = DriveState.OPERATION_ENABLED
            drive.inputs.mode = Mode.CYCLIC_SYNC_VELOCITY
        hw.rail.inputs.target_velocity_counts_s = round(cf.rail_m_to_counts(0.01))
        hw.rotation.inputs.target_velocity_counts_s = round(cf.rotation_rad_to_counts(4 * 3.14159265))
        times = []
        while hw.plant.st.s < ns.depth_mm * 1e-3:
            t0 = time.perf_counter()
            hw.advance()
            out = hw.plant.outputs
            hw.ft.measure(out.base_force_body_n, out.base_torque_body_nm, ns.sync_ms / 1e3)
            times.append(time.perf_counter() - t0)
    finally:
        bus.shutdown()
    times.sort()
    med, p99 = statistics.median(times), times[int(0.99 * (len(times) - 1))]
    period = ns.sync_ms / 1e3
    print(f"sim real-time factor: scenario {scenario.name}, n = {ns.modes} modes per plane, dt "
          f"{scenario.integration.dt_ms} ms x {hw.substeps} per {ns.sync_ms} ms SYNC, {len(times)} SYNCs to "
          f"{ns.depth_mm:g} mm")
    print(f"  per SYNC: median {med * 1e3:.3f} ms, p99 {p99 * 1e3:.3f} ms, max {times[-1] * 1e3:.3f} ms")
    print(f"  real-time factor: {period / med:.1f}x at the median, {period / p99:.1f}x at p99 (goal >= 5x)")


if __name__ == "__main__":
    main()
