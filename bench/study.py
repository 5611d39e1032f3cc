"""The accuracy study: the device's own controller against the sim, in lockstep, faster than real time.

    python -m bench.study --scenario paper|realistic|stress|FILE [--depths-mm 40,50,...,100]
        [--controllers mpc,mpc-no-rotation,pid,open-loop,flip,duty-cycle] [--seeds N] [--jobs J]
        [--device-config FILE] --json OUT.json [--plots DIR]

The same code as the live loop (``device.loop.ControlLoop`` with its CAN master, supervisor,
estimator and controller) runs against the emulated hardware (``sim.hardware.EmulatedHardware``: the
plant, the CANopen nodes, the sensors) over python-can's in-process ``virtual`` bus, so frame
encoding and quantisation are part of it. Lockstep: every SYNC the device sends is handled by the
nodes before the device reads the bus, and both sides' clocks are the plant's time. Every controller
sees the same seeds (the plant randomisation of physics.md's protocol). Errors are the true tip
minus the (moving) target, taken once the tip has come to rest after the insertion (SETTLE_S).

OUT.json holds one record per (controller, depth): controller, depth_mm, seeds, mean_mm and sd_mm
(x, y, z), mean_abs_lateral_mm, rms_lateral_mm, p95_lateral_mm, max_lateral_mm (over the seeds'
final errors), path_max_lateral_mm (largest deviation during the insertion), final_heading_deg,
flips (half turns of the bevel), peak_force_n, peak_torque_nm (the drives' efforts),
lateral_force_energy_mj (tissue trauma proxy), mpc_solve_p50_ms / mpc_solve_p99_ms (the
controller's compute time in the periods it solved), faults. Next to it, OUT.md holds the table
(the paper's figures side by side) and the plots directory figures like the paper's Figs 4-7.
"""


from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time
import uuid
from collections import defaultdict
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import can

from device.canbus import CanMaster
from device.config import DeviceConfig, load_config
from device.controller import make_controller
from device.estimator import NeedleEstimator
from device.loop import ControlLoop
from device.supervisor import Supervisor
from device.telemetry import InlineTelemetry, PhaseLog, TelemetryBuilder
from protocol.codec import Decoder
from protocol.messages import CommandKind, ControllerStatus, DeviceState, ImagingTip, Message
from sim.hardware import EmulatedHardware, HardwareConfig
from sim.scenario import Scenario, load_scenario

SETTLE_S = 0.3  # after the insertion ends, before the tip error is taken
PAPER_MM = {"x": -0.09, "y": 0.19, "z": 0.12, "sd": 0.13}


class NullNode:
    """The publishing surface of ``device.node.DeviceNode`` without Zenoh: keeps compute times only."""

    robot_id = "r1"

    def __init__(self) -> None:
        self.decoder = Decoder()
        self._seq: dict[str, int] = defaultdict(int)
        self.compute_s: list[float] = []

    def next_seq(self, topic: str) -> int:
        self._seq[topic] += 1
        return self._seq[topic] - 1

    @property
    def rejected(self) -> int:
        return self.decoder.rejected

    def publish(self, _topic: object, msg: Message) -> None:
        if isinstance(msg, ControllerStatus) and msg.status == "ok" and msg.iterations > 0:
            self.compute_s.append(msg.compute_time_s)  # the MPC's solves (the held periods cost nothing)


class Lockstep:
    """The device's bus: each frame it sends is handled by the emulated nodes before it reads again."""

    def __init__(self, hw: EmulatedHardware, sim_bus: can.BusABC, dev_bus: can.BusABC) -> None:
        self.hw, self._sim, self._dev = hw, sim_bus, dev_bus
        self.channel_info = "lockstep virtual bus"

    def time(self) -> float:
        return self.hw.plant.st.time_s

    def pump(self) -> None:
        while (msg := self._sim.recv(0)) is not None:
            self.hw.handle(msg.arbitration_id, bytes(msg.data), self.time())

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._dev.send(msg)
        self.pump()
        self.hw.tick_timers(self.time())  # the nodes' heartbeats on the plant's clock

    def recv(self, timeout: float | None = None) -> can.Message | None:
        self.pump()
        return self._dev.recv(0)

    def shutdown(self) -> None:
        self._sim.shutdown()
        self._dev.shutdown()


@dataclass
class Run:
    controller: str
    depth_mm: float
    seed: int
    error_mm: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    path_max_lateral_mm: float = 0.0
    final_heading_deg: float = 0.0
    half_turns: float = 0.0
    peak_force_n: float = 0.0
    peak_torque_nm: float = 0.0
    lateral_energy_mj: float = 0.0
    compute_s: list[float] = field(default_factory=list)
    state: str = ""
    reason: str = ""
    wall_s: float = 0.0
    trace: dict[str, list[float]] = field(default_factory=dict)

    @property
    def lateral_mm(self) -> float:
        return math.hypot(self.error_mm[0], self.error_mm[1])


class LockstepRig:
    """The device's loop (CAN master, supervisor, estimator, controller) and the emulated hardware on
    one in-process virtual bus, stepped together: what a study run, and a test, drives."""

    def __init__(self, scenario: Scenario, controller: str, depth_m: float, seed: int,
                 device_config: DeviceConfig | None = None) -> None:
        sc = scenario.model_copy(update={
            "noise": scenario.noise.model_copy(update={"seed": seed}),
            "target": scenario.target.model_copy(update={"depth_mm": depth_m * 1e3}),
        })
        base = device_config or load_config()
        self.config = config = base.model_copy(update={
            "controller": controller, "loop": base.loop.model_copy(update={"realtime_priority": None})})
        self.depth_m = depth_m
        channel = f"study-{uuid.uuid4().hex}"
        sim_bus = can.Bus(interface="virtual", channel=channel)
        dev_bus = can.Bus(interface="virtual", channel=channel)
        self.estimator = NeedleEstimator(config.needle, config.estimator)

        def imaging(msg: ImagingTip) -> None:  # as the device's node does: the age from the capture stamp
            p = msg.position_m
            age_s = max(0.0, (msg.t_ns - msg.captured_t_ns) / 1e9)
            self.estimator.on_imaging(p.x, p.y, p.z, self.hw.plant.st.time_s - age_s, quality=msg.quality)

        self.hw = EmulatedHardware(sim_bus, HardwareConfig(sync_period_s=config.loop.period_s, scenario=sc),
                                   publish_imaging=imaging)
        self.bus = Lockstep(self.hw, sim_bus, dev_bus)
        try:
            self.hw.boot()
            master = CanMaster(config.can, period_s=config.loop.period_s, bus=self.bus,  # type: ignore[arg-type]
                               clock=self.bus.time, wait_clock=lambda: 0.0)  # all PDOs are in when SYNC returns
            master.start_nodes()
            self.sup = Supervisor(max_depth_m=config.limits.max_depth_m,
                                  max_target_offset_m=config.safety.max_lateral_m / 2)
            self.node = NullNode()
            self.controller = make_controller(config)
            phases = PhaseLog()
            telemetry = InlineTelemetry(TelemetryBuilder(self.node, self.sup, controller=self.controller.name,
                                                         period_s=config.loop.period_s, phases=phases))
            self.loop = ControlLoop(config, master=master, supervisor=self.sup, controller=self.controller,
                                    estimator=self.estimator, telemetry=telemetry, phases=phases,
                                    clock=self.bus.time)
        except BaseException:
            self.bus.shutdown()
            raise

    def arm(self) -> None:
        self.sup.handle_command(CommandKind.ARM, target_depth_m=None, issuer="study")
        for _ in range(500):
            self.loop.tick()
            if self.sup.state is DeviceState.ARMED:
                return

    def close(self) -> None:
        self.bus.shutdown()


TRACE_FIELDS = ("depth_mm", "x_mm", "y_mm", "heading_x_deg", "heading_y_deg", "phi_rad", "fx_n", "fy_n", "fz_n",
                "mx_nmm", "my_nmm", "mz_nmm", "ref_x_mm", "ref_y_mm")


def run_once(scenario: Scenario, controller: str, depth_m: float, seed: int,
             device_config: DeviceConfig | None = None, *, trace_every: int = 0,
             target_step_m: float = 0.0) -> Run:
    """One insertion of ``controller`` to ``depth_m`` in ``scenario`` drawn for ``seed``.

    ``trace_every``: keep the true tip, heading and base wrench every that many periods (0: none).
    ``target_step_m``: at half depth the station re-plans the target sideways (x) by this much, with a
    new insert command (the only way a target reaches the device): the step response of Fig. 7b.
    """
    t_wall = time.perf_counter()
    rig = LockstepRig(scenario, controller, depth_m, seed, device_config)
    hw, loop, sup, config = rig.hw, rig.loop, rig.sup, rig.config
    step = [0.0]
    run = Run(controller, depth_m * 1e3, seed)
    try:
        rig.arm()
        sup.handle_command(CommandKind.INSERT, target_depth_m=depth_m, issuer="study")
        limit_s = hw.plant.st.time_s + depth_m / config.limits.max_insertion_speed_m_s * 2 + 5
        phi_prev = hw.plant.st.phi
        turned = 0.0
        ticks = 0
        trace: dict[str, list[float]] = {k: [] for k in TRACE_FIELDS} if trace_every else {}
        while sup.state is DeviceState.INSERTING and hw.plant.st.time_s < limit_s:
            loop.tick()
            out, st = hw.plant.outputs, hw.plant.st
            if target_step_m and st.s >= depth_m / 2 and not step[0]:
                step[0] = target_step_m
                sup.handle_command(CommandKind.INSERT, target_depth_m=depth_m, issuer="study",
                                   target_lateral_m=(target_step_m, 0.0))
            tx, ty, _tz = hw.plant.target_m(depth_m)
            tx += step[0]
            ticks += 1
            if trace_every and ticks % trace_every == 0:
                f, m = out.base_force_body_n, out.base_torque_body_nm
                c, sn = math.cos(st.phi), math.sin(st.phi)  # the sensor turns with the needle: world axes
                for k, v in zip(TRACE_FIELDS, (
                        st.s * 1e3, out.tip_m[0] * 1e3, out.tip_m[1] * 1e3, math.degrees(math.atan(out.heading[0])),
                        math.degrees(math.atan(out.heading[1])), st.phi, c * f[0] - sn * f[1], sn * f[0] + c * f[1],
                        f[2], (c * m[0] - sn * m[1]) * 1e3, (sn * m[0] + c * m[1]) * 1e3, m[2] * 1e3,
                        tx * 1e3, ty * 1e3), strict=True):
                    trace[k].append(v)
            run.path_max_lateral_mm = max(run.path_max_lateral_mm,
                                          math.hypot(out.tip_m[0] - tx, out.tip_m[1] - ty) * 1e3)
            run.peak_force_n = max(run.peak_force_n, abs(hw.rail_servo.effort))
            run.peak_torque_nm = max(run.peak_torque_nm, abs(hw.rotation_servo.effort))
            run.lateral_energy_mj = max(run.lateral_energy_mj, out.lateral_force_energy_j * 1e3)
            turned += abs(st.phi - phi_prev)
            phi_prev = st.phi
        # the seed is placed where the tip comes to rest: hold for a while after the insertion ends
        t_end = hw.plant.st.time_s + SETTLE_S
        while hw.plant.st.time_s < t_end:
            loop.tick()
        out = hw.plant.outputs
        tx, ty, tz = hw.plant.target_m(depth_m)
        tx += step[0]
        run.trace = trace
        run.error_mm = ((out.tip_m[0] - tx) * 1e3, (out.tip_m[1] - ty) * 1e3, (out.tip_m[2] - tz) * 1e3)
        run.final_heading_deg = math.degrees(math.atan(math.hypot(*out.heading)))
        run.half_turns = turned / math.pi
        run.compute_s = rig.node.compute_s
        run.state = sup.state.value
        run.reason = sup.snapshot()[1]
    finally:
        rig.close()
    run.wall_s = time.perf_counter() - t_wall
    return run


def _pct(values: list[float], q: float) -> float:
    v = sorted(values)
    return v[min(len(v) - 1, round(q * (len(v) - 1)))]


def aggregate(runs: list[Run]) -> dict[str, object]:
    """One record per (controller, depth) over its seeds."""
    errs = [r.error_mm for r in runs]
    lateral = [r.lateral_mm for r in runs]
    compute = [c for r in runs for c in r.compute_s]

    def axis(i: int) -> list[float]:
        return [e[i] for e in errs]

    return {
        "controller": runs[0].controller, "depth_mm": runs[0].depth_mm, "seeds": len(runs),
        "rms_lateral_mm": math.sqrt(statistics.fmean(v * v for v in lateral)),
        "mean_mm": {k: statistics.fmean(axis(i)) for i, k in enumerate("xyz")},
        "sd_mm": {k: statistics.stdev(axis(i)) if len(runs) > 1 else 0.0 for i, k in enumerate("xyz")},
        "mean_abs_lateral_mm": statistics.fmean(lateral), "p95_lateral_mm": _pct(lateral, 0.95),
        "max_lateral_mm": max(lateral), "path_max_lateral_mm": max(r.path_max_lateral_mm for r in runs),
        "final_heading_deg": statistics.fmean(r.final_heading_deg for r in runs),
        "flips": statistics.fmean(r.half_turns for r in runs),
        "peak_force_n": max(r.peak_force_n for r in runs), "peak_torque_nm": max(r.peak_torque_nm for r in runs),
        "lateral_force_energy_mj": statistics.fmean(r.lateral_energy_mj for r in runs),
        "mpc_solve_p50_ms": _pct(compute, 0.5) * 1e3 if compute else None,
        "mpc_solve_p99_ms": _pct(compute, 0.99) * 1e3 if compute else None,
        "fault_reasons": sorted({r.reason for r in runs if r.state != "TARGET_REACHED"}),
        "faults": sum(r.state != "TARGET_REACHED" for r in runs),
    }


def _run_task(task: tuple[Scenario, str, float, int, DeviceConfig | None]) -> Run:
    return run_once(*task)


def table(records: list[dict[str, object]], scenario: str, seeds: int) -> str:
    """The study as a Markdown table, the paper's figures first."""
    lines = [
        f"# Accuracy study: scenario {scenario}, {seeds} seeds per cell (the same seeds for every controller)",
        "",
        f"Paper (MPC, 4-10 cm, text of Sec. 4): mean x {PAPER_MM['x']:+.2f}, y {PAPER_MM['y']:+.2f}, "
        f"z {PAPER_MM['z']:+.2f} mm, SD {PAPER_MM['sd']:.2f} mm.",
        "",
        "| controller | depth mm | mean x ± SD | mean y ± SD | mean z ± SD | mean abs lat | p95 | max | path max "
        "| heading deg | half-turns | peak F_u N | peak M_u N mm | trauma mJ | solve p50/p99 ms | faults |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in records:
        m, sd = r["mean_mm"], r["sd_mm"]
        solve = (f"{r['mpc_solve_p50_ms']:.2f} / {r['mpc_solve_p99_ms']:.2f}"
                 if r["mpc_solve_p99_ms"] is not None else "-")
        lines.append(
            f"| {r['controller']} | {r['depth_mm']:.0f} | {m['x']:+.3f} ± {sd['x']:.3f} | "  # type: ignore[index]
            f"{m['y']:+.3f} ± {sd['y']:.3f} | {m['z']:+.3f} ± {sd['z']:.3f} | "  # type: ignore[index]
            f"{r['mean_abs_lateral_mm']:.3f} | {r['p95_lateral_mm']:.3f} | {r['max_lateral_mm']:.3f} | "
            f"{r['path_max_lateral_mm']:.2f} | {r['final_heading_deg']:.2f} | {r['flips']:.1f} | "
            f"{r['peak_force_n']:.2f} | {r['peak_torque_nm'] * 1e3:.1f} | {r['lateral_force_energy_mj']:.3f} | "  # type: ignore[operator]
            f"{solve} | {r['faults']} |")
    by: dict[str, list[float]] = defaultdict(list)
    for r in records:
        by[str(r["controller"])].append(float(r["mean_abs_lateral_mm"]))  # type: ignore[arg-type]
    lines += ["", "Mean absolute lateral error over all depths (mm): " + ", ".join(
        f"{c} {statistics.fmean(v):.3f}" for c, v in by.items())]
    if "mpc" in by and "pid" in by:
        lines.append(f"MPC / PID: {statistics.fmean(by['mpc']) / statistics.fmean(by['pid']):.2f}")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", required=True, help="paper, realistic, stress or a TOML file")
    p.add_argument("--depths-mm", default="40,50,60,70,80,90,100")
    p.add_argument("--controllers", default="mpc,mpc-no-rotation,pid,open-loop,flip,duty-cycle")
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="parallel worker processes")
    p.add_argument("--device-config", type=Path, help="device config TOML (default: the shipped defaults)")
    p.add_argument("--json", type=Path, required=True)
    p.add_argument("--plots", type=Path, help="directory for the figures (default: next to the JSON; 'none': skip)")
    ns = p.parse_args(argv)
    scenario = load_scenario(ns.scenario)
    depths = [float(d) for d in ns.depths_mm.split(",")]
    controllers = ns.controllers.split(",")
    config = load_config(ns.device_config)
    for c in controllers:
        load_config(ns.device_config, {"controller": c})  # an unknown controller fails here, naming it
    if any(c.startswith("mpc") for c in controllers):
        make_controller(config.model_copy(update={"controller": "mpc"}))  # compile once before the workers start
    t0 = time.perf_counter()
    tasks = [(scenario, c, d / 1e3, seed, config) for c in controllers for d in depths for seed in range(ns.seeds)]
    cells: dict[tuple[str, float], list[Run]] = defaultdict(list)
    with ProcessPoolExecutor(max_workers=max(1, ns.jobs)) as pool:
        for run in pool.map(_run_task, tasks, chunksize=1):
            cells[(run.controller, run.depth_mm)].append(run)
    records = []
    for c in controllers:
        for d in depths:
            r = aggregate(cells[(c, d)])
            records.append(r)
            print(f"{scenario.name:<10} {c:<15} {d:5.0f} mm  mean x {r['mean_mm']['x']:+.3f} "  # type: ignore[index]
                  f"y {r['mean_mm']['y']:+.3f} z {r['mean_mm']['z']:+.3f}  SD x {r['sd_mm']['x']:.3f} "  # type: ignore[index]
                  f"y {r['sd_mm']['y']:.3f}  |lat| mean {r['mean_abs_lateral_mm']:.3f} p95 "
                  f"{r['p95_lateral_mm']:.3f} max {r['max_lateral_mm']:.3f} mm  path max {r['path_max_lateral_mm']:.2f}"
                  f"  heading {r['final_heading_deg']:.2f} deg  half-turns {r['flips']:.1f}  "
                  f"F_u {r['peak_force_n']:.2f} N  M_u {r['peak_torque_nm'] * 1e3:.1f} N mm  faults {r['faults']}",
                  flush=True)
    ns.json.parent.mkdir(parents=True, exist_ok=True)
    ns.json.write_text(json.dumps({"scenario": scenario.name, "seeds": ns.seeds, "paper_mm": PAPER_MM,
                                   "settle_s": SETTLE_S, "wall_s": time.perf_counter() - t0,
                                   "records": records}, indent=2))
    ns.json.with_suffix(".md").write_text(table(records, scenario.name, ns.seeds))
    if str(ns.plots) != "none":
        from bench.study_plots import plot_study

        plots = ns.plots or ns.json.parent / f"{ns.json.stem}-plots"
        written = plot_study(scenario, records, config, plots, depth_m=max(depths) / 1e3, controllers=controllers)
        print(f"{len(written)} figures in {plots}", file=sys.stderr)
    print(f"paper (Sec. 4 text): mean x {PAPER_MM['x']} y {PAPER_MM['y']} z {PAPER_MM['z']} mm, "
          f"SD {PAPER_MM['sd']} mm; {len(records)} records in {time.perf_counter() - t0:.0f} s -> {ns.json}, "
          f"{ns.json.with_suffix('.md')}",
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
