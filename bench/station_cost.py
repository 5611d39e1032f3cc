"""The station writer's CPU per message, and what each of its parts adds.

    python -m bench.station_cost [--robots 8] [--periods 1500] [--repeats 5]

The recorder's writer (``monitor.recorder.SessionRecorder``) is fed, in this process and on this
thread, what ``--robots`` devices publish in ``--periods`` periods (the five period keys, as
``bench.fleet``'s emulators send them), into a real MCAP file; its CPU time (``time.process_time``)
per message is printed for four set-ups, each the median of ``--repeats`` runs:

- ``bare``: validate, check the sequence, write the MCAP;
- ``+ view gate``: and the station's sink with the Rerun view's gate (``monitor.viewer.ViewGate``:
  what the station does before it hands a message to its view's process);
- ``+ Foxglove``: and the Foxglove scene, transforms and log derived and written
  (``monitor.foxglove``, 30 Hz per robot);
- ``station``: both, as ``pin-monitor record`` runs by default.

The differences are each part's cost. Zenoh's receive path, the intake thread and the view's own
process are not in it (``bench.fleet`` has the whole station's CPU).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from bench.stack import cpu_model
from monitor.foxglove import FoxgloveScene
from monitor.recorder import SessionRecorder
from monitor.viewer import ViewGate
from protocol import codec
from protocol.messages import (
    ControllerStatus,
    DeviceState,
    DeviceStatus,
    Heading,
    Message,
    Pose,
    Time,
    TipPose,
    Vector3,
    Wrench,
)


def _examples(robot: str, t_ns: int) -> list[tuple[str, Message]]:
    base = dict(robot_id=robot, seq=0, t_ns=t_ns)
    return [
        ("tip_pose", TipPose(**base, timestamp=Time.from_ns(t_ns), pose=Pose(position=Vector3(x=1e-4, z=0.05)),
                             depth_m=0.05, lateral_error_m=1e-4, source="imaging", target_depth_m=0.08)),
        ("wrench", Wrench(**base, force_n=Vector3(z=-1.5), torque_nm=Vector3())),
        ("heading", Heading(**base, heading_x_rad=0.01, heading_y_rad=0.0, deviation_rad=0.01, bevel_angle_rad=1.0)),
        ("state", DeviceStatus(**base, state=DeviceState.INSERTING, reason="insert", abort_latched=False,
                               depth_m=0.05, overruns=0, missed_can_cycles=0)),
        ("controller", ControllerStatus(**base, controller="mpc", status="ok", compute_time_s=1e-4, period_s=0.002,
                                        lateral_error_x_m=0.0, lateral_error_y_m=0.0,
                                        insertion_velocity_cmd_m_s=0.01, rotation_velocity_cmd_rad_s=0.0)),
    ]


def samples(n_robots: int, periods: int) -> list[tuple[str, bytes, int]]:
    t0 = time.time_ns()
    out = []
    for i in range(periods):
        t = t0 + i * 2_000_000
        for r in (f"f{k:02d}" for k in range(n_robots)):
            for topic, msg in _examples(r, t):
                payload = codec.encode(msg.model_copy(update={"seq": i, "t_ns": t}))
                out.append((f"pin/{r}/{topic}", payload, t + 500_000))
    return out


def cost_us(batch: list[tuple[str, bytes, int]], *, gate: bool, foxglove: bool) -> float:
    """CPU µs per message of the writer's work on ``batch`` in one set-up."""
    with tempfile.TemporaryDirectory() as tmp:
        view = ViewGate(30.0)
        rec = SessionRecorder(Path(tmp) / "s.mcap", metadata={}, fsync_period_s=None,
                              sink=(lambda _k, m, _p: view.wanted(m)) if gate else None,
                              foxglove=FoxgloveScene(rate_hz=30.0) if foxglove else None)
        rec.submit_samples(batch)  # queued before the writer starts: it then runs flat out
        c0 = time.process_time()
        rec.start()
        summary = rec.close()
        cpu = time.process_time() - c0
    if summary.messages != len(batch):
        raise RuntimeError(f"recorded {summary.messages} of {len(batch)} messages")
    return cpu / len(batch) * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", type=int, default=8)
    ap.add_argument("--periods", type=int, default=1500)
    ap.add_argument("--repeats", type=int, default=5)
    ns = ap.parse_args()
    batch = samples(ns.robots, ns.periods)
    print(f"station writer CPU per message, {len(batch)} messages of {ns.robots} robots, median of {ns.repeats} "
          f"runs, CPU {cpu_model()}:")
    setups = (("bare", False, False), ("+ view gate", True, False), ("+ Foxglove", False, True),
              ("station", True, True))
    base = None
    for name, gate, fox in setups:
        runs = [cost_us(batch, gate=gate, foxglove=fox) for _ in range(ns.repeats)]
        med = statistics.median(runs)
        base = med if base is None else base
        print(f"  {name:<12} {med:6.1f} µs/msg  (min {min(runs):.1f}, max {max(runs):.1f}; "
              f"{med - base:+.1f} over bare)")


if __name__ == "__main__":
    main()
