"""``pin-sim``: the emulated robot hardware (``pin-sim hardware``) and the one-command demo (``pin-sim demo``)."""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING

from protocol.stats import percentile

if TYPE_CHECKING:
    import zenoh

    from sim.canhub import CanHub, PassTimes
    from sim.hardware import EmulatedHardware

logger = logging.getLogger("sim")


def _add_hardware_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot-id", default="r1")
    p.add_argument("--can-host", default="127.0.0.1", help="address of the embedded CAN hub")
    p.add_argument("--can-port", type=int, default=29536, help="port of the embedded CAN hub (socketcand)")
    p.add_argument("--can-channel", default="pin0")
    p.add_argument("--no-can-hub", action="store_true", help="join an existing socketcand hub instead of starting one")
    p.add_argument("--sync-period-ms", type=float, default=2.0, help="the device's SYNC period (lockstep dt)")
    p.add_argument("--scenario", help="a shipped scenario (paper, realistic, stress) or a TOML file")
    p.add_argument("--seed", type=int, help="overrides noise.seed")
    p.add_argument("--forces", type=Path, help="drive the axial tissue forces from a recorded SESSION.mcap")
    p.add_argument("--truth-out", type=Path, help="write the plant's true final state here as JSON on exit "
                   "(tests and benches; the device never sees it)")
    p.add_argument("--truth-rate-hz", type=float, default=20.0,
                   help="publish the plant's truth on pin/<robot>/sim_truth this often (0: never); the device "
                   "never subscribes to it, the monitor records it")
    p.add_argument("--gil-switch-interval-ms", type=float, default=0.2,
                   help="the longest one of the sim's threads waits for the GIL (the hub's forwarding)")
    p.add_argument("--no-lock-memory", action="store_true",
                   help="do not mlockall (by default every page the sim touches stays in RAM)")
    p.add_argument("--rt-priority", type=int, default=30,
                   help="SCHED_FIFO priority of the hub and the nodes (0: off); above the device's loop (20), "
                   "as drive firmware runs on its own processor and is never starved by the master")


def _parser() -> argparse.ArgumentParser:
    from protocol import transport
    from sim.demo import DEVICE_MISSED_CYCLES

    p = argparse.ArgumentParser(prog="pin-sim", description="PIN simulator: emulated hardware and the demo.")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    sub = p.add_subparsers(dest="command", required=True)
    hw = sub.add_parser("hardware", help="emulated drives, F/T sensor and imager on a CAN hub")
    _add_hardware_args(hw)
    transport.add_zenoh_arguments(hw)
    demo = sub.add_parser("demo", help="sim + device + monitor on a loopback Zenoh: one simulated insertion")
    demo.add_argument("--depth-mm", type=float, default=60.0)
    demo.add_argument("--out", help="output folder (default: ./pin-session-YYYYmmdd-HHMMSS)")
    demo.add_argument("--endpoint", default=transport.DEMO_ENDPOINT, help="the embedded Zenoh router's endpoint")
    demo.add_argument("--scenario", help="a shipped scenario (paper, realistic, stress) or a TOML file")
    demo.add_argument("--seed", type=int, help="overrides noise.seed")
    demo.add_argument("--timeout-s", type=float, default=60.0, help="give up if the insertion takes longer")
    demo.add_argument("--secure", action="store_true",
                      help="mutual TLS and the router's access control, with a throwaway PKI in OUT/pki "
                      "(device.r1, station.demo, observer.demo, imager.r1)")
    demo.add_argument("--period-ms", type=float, default=10.0,
                      help="the control and SYNC period (the robot runs 2 ms; on a shared VM the host can hold the "
                      "emulated drives for tens of ms: python -m bench.host_latency)")
    demo.add_argument("--max-missed-cycles", type=int, default=DEVICE_MISSED_CYCLES,
                      help="the device's CAN watchdog: incomplete CAN cycles in a row before FAULT (the robot: 3). "
                      "The emulated drives share the vCPUs, which this platform has held for up to 48 ms")
    return p


def _hardware(ns: argparse.Namespace, stop: threading.Event) -> int:
    import time

    import can
    import zenoh

    from protocol import keys, transport
    from protocol.codec import decode, encode
    from protocol.errors import DecodeError, TransportError
    from protocol.messages import ImagingTip, SimFault
    from protocol.runtime import CollectorPacing, lock_memory, realtime_other_threads, set_realtime
    from sim.canhub import CanHub, PassTimes
    from sim.errors import HubError, SimError
    from sim.hardware import EmulatedHardware, HardwareConfig
    from sim.replay import forces_from_session
    from sim.scenario import load_scenario

    if not ns.no_lock_memory:
        lock_memory("sim")  # the emulated drives stand for processors of their own: nothing of theirs evicted
    try:
        scenario = load_scenario(ns.scenario, {"noise.seed": ns.seed} if ns.seed is not None else None)
        config = HardwareConfig(robot_id=ns.robot_id, sync_period_s=ns.sync_period_ms / 1e3, scenario=scenario)
        zargs = transport.zenoh_args_from(ns)
        zconf = transport.build_config(zenoh.Config, zargs)
        forces = forces_from_session(ns.forces) if ns.forces else None
    except (SimError, ValueError, TransportError, zenoh.ZError) as exc:
        print(f"pin-sim hardware: {exc}", file=sys.stderr)
        return 2
    # The hub's thread forwards every frame while the bus thread runs the physics: a thread waiting
    # for the GIL gets it after this long at most (Python's default 5 ms is more than two SYNC periods).
    sys.setswitchinterval(ns.gil_switch_interval_ms / 1e3)
    # The hub's port opens only once the nodes are on it (below): a device that connected earlier would
    # send its NMT start past them.
    hub = CanHub(host=ns.can_host, port=ns.can_port, rt_priority=ns.rt_priority or None) if not ns.no_can_hub \
        else None
    try:
        try:
            session_cm = zenoh.open(zconf)
        except zenoh.ZError as exc:
            logger.error("cannot reach the Zenoh network (%s): %s", transport.describe(zargs), exc)
            return 3
        with session_cm as session:
            imaging_key = keys.topic_key(config.robot_id, keys.Topic.IMAGING)
            pub = session.declare_publisher(imaging_key, encoding=zenoh.Encoding.APPLICATION_JSON,
                                            congestion_control=zenoh.CongestionControl.DROP,
                                            priority=zenoh.Priority.DATA_HIGH, express=True)
            encoding = zenoh.Encoding.APPLICATION_JSON.with_schema(ImagingTip.SCHEMA)

            put_times = PassTimes()
            truth_times = (PassTimes(), PassTimes())  # the truth thread's read of the plant, and its put

            def publish(msg: ImagingTip) -> None:
                t0 = time.perf_counter()
                pub.put(encode(msg), encoding=encoding)
                put_times.record(time.perf_counter() - t0)

            # On its own hub the nodes sit on the hub's thread; on another hub they are a socketcand client.
            bus = (hub.attach_later(ns.can_channel) if hub is not None else
                   can.Bus(interface="socketcand", host=ns.can_host, port=ns.can_port, channel=ns.can_channel,
                           tcp_tune=True))
            hardware: list[EmulatedHardware] = []

            def on_inject(query: zenoh.Query) -> None:  # tests and benches only: never on a robot
                with query:
                    try:
                        fault = decode(SimFault, query.payload.to_bytes() if query.payload else b"")
                    except DecodeError as exc:
                        query.reply_err(f"rejected: {exc}")
                        return
                    if not hardware:
                        query.reply_err("hardware not running yet")
                        return
                    hardware[0].inject(fault.node, fault.fault)
                    taken = fault.model_copy(update={"robot_id": config.robot_id, "t_ns": time.time_ns()})
                    query.reply(query.key_expr, encode(taken))

            injector = session.declare_queryable(keys.sim_inject_key(config.robot_id), on_inject)
            truth_stop = threading.Event()
            truth_thread: threading.Thread | None = None
            try:
                hw = EmulatedHardware(bus, config, publish_imaging=publish, forces_by_depth=forces)
                hardware.append(hw)
                if ns.truth_rate_hz > 0:
                    truth_thread = threading.Thread(
                        target=_publish_truth, args=(session, hw, 1.0 / ns.truth_rate_hz, truth_stop, truth_times),
                        name="sim-truth", daemon=True)
                    truth_thread.start()
                hw.collector = CollectorPacing()
                hw.collector.freeze()  # start-up's heap out of the collector's sight; collections after physics
                if hub is not None:
                    hw.boot()
                    hub.attach(hw, on_error=lambda can_id, exc: hw.count_bad_frame(can_id, exc))
                    try:
                        hub.start()
                    except HubError as exc:
                        logger.error("%s", exc)
                        return 3
                logger.info("hardware ready: CAN socketcand %s:%d channel %s (%s), %s, imaging %.0f Hz%s",
                            ns.can_host, hub.port if hub else ns.can_port, ns.can_channel,
                            "nodes on the hub's thread" if hub else "nodes as a client of that hub",
                            transport.describe(zargs), scenario.imaging.rate_hz,
                            f", axial forces replayed from {ns.forces}" if forces else "")
                if hub is not None:
                    # Zenoh's threads (they take the GIL) and this one: never preempted holding it, by an
                    # ordinary process nor by the device's threads (loop 20, solver 15): the sim stands for
                    # the drives' own processors, so every one of its threads is above the device's
                    realtime_other_threads(max(1, ns.rt_priority - 5) if ns.rt_priority else None, "sim")
                    stop.wait()
                else:
                    set_realtime(ns.rt_priority or None, "hardware bus thread")
                    hw.run(stop)
                _log_timing(hw, hub, put_times, truth_times if truth_thread is not None else None)
                truth = hw.truth()
                if ns.truth_out:
                    import json

                    ns.truth_out.write_text(json.dumps(truth))
                logger.info("hardware stopped after %d SYNCs; true tip x %.3f mm y %.3f mm depth %.3f mm",
                            hw.counters.syncs, truth["tip_x_m"] * 1e3, truth["tip_y_m"] * 1e3, truth["depth_m"] * 1e3)
            finally:
                truth_stop.set()
                if truth_thread is not None:
                    truth_thread.join(timeout=5.0)
                injector.undeclare()
                bus.shutdown()
                pub.undeclare()
    finally:
        if hub is not None:
            hub.close()
    return 0


def _publish_truth(session: zenoh.Session, hw: EmulatedHardware, period_s: float, stop: threading.Event,
                   times: tuple[PassTimes, PassTimes]) -> None:
    """The plant's truth on ``pin/<robot>/sim_truth``, off the SYNC path, until ``stop``."""
    import time

    import zenoh

    from protocol import keys
    from protocol.codec import encode
    from protocol.messages import SimTruth

    pub = session.declare_publisher(keys.topic_key(hw.config.robot_id, keys.Topic.SIM_TRUTH),
                                    encoding=zenoh.Encoding.APPLICATION_JSON.with_schema(SimTruth.SCHEMA),
                                    congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.DATA_LOW)
    seq = 0
    try:
        while not stop.wait(period_s):
            t0 = time.perf_counter()
            payload = encode(hw.truth_message(seq))
            t1 = time.perf_counter()
            pub.put(payload)
            times[0].record(t1 - t0)
            times[1].record(time.perf_counter() - t1)
            seq += 1
    except zenoh.ZError as exc:  # the session closing under it: the sim is stopping
        logger.debug("truth publisher stopped: %s", exc)
    # no undeclare here: the session's close drops the publisher. Undeclaring from this thread while the
    # main thread undeclared its own raised "Already borrowed" and the sim exited 1 (CI, secure test)


def _log_timing(hw: EmulatedHardware, hub: CanHub | None, put_times: PassTimes,
                truth_times: tuple[PassTimes, PassTimes] | None) -> None:
    """Where the emulated hardware's time went (its answer to SYNC, the physics, the hub's passes), on exit."""
    answers = sorted(hw.sync_answer_s)
    if answers:
        def pct(q: float) -> float:
            return percentile(answers, q) * 1e3
        logger.info("SYNC answer: %d SYNCs, median %.3f ms, p99 %.3f ms, max %.3f ms; periods whose commands "
                    "came after the next SYNC: %d", len(answers), pct(0.5), pct(0.99), answers[-1] * 1e3,
                    hw.counters.late_advances)
    logger.info("imaging puts: %s; physics per period: %s", put_times, hw.advance_times)
    if truth_times is not None:
        logger.info("truth publisher: reading the plant %s; puts %s", *truth_times)
    if hub is not None:
        logger.info("CAN hub: %s; %d frames forwarded, %d dropped", hub.pass_times, hub.frames_forwarded,
                    hub.frames_dropped)
        logger.info("CAN hub: the nodes' handling of a frame: %s; select late: %s; host steal meanwhile %.0f ms "
                    "(all CPUs)", hub.local_times, hub.wait_times, hub.holds.steal_since_start_s() * 1e3)
        for h in hub.holds.longest:
            logger.info("CAN hub: thread held %.1f ms until %s; the host's steal over the %.0f ms around it: %.0f ms; "
                        "since the last pass the thread was on a CPU %.1f ms, runnable waiting for one %.1f ms, asleep "
                        "%.1f ms (select's own wait included), %d major page faults", h.late_s * 1e3,
                        datetime.fromtimestamp(h.wall).strftime("%H:%M:%S.%f")[:-3], h.window_s * 1e3,
                        h.steal_s * 1e3, h.on_cpu_s * 1e3, h.waiting_s * 1e3, h.asleep_s * 1e3, h.major_faults)
        for total, frames, timers, out, io, n in hub.slow_passes:
            logger.info("CAN hub: slow pass %.3f ms: frames in %.3f, timers %.3f, bursts out %.3f (socket calls "
                        "%.3f) ms, %d events", total * 1e3, frames * 1e3, timers * 1e3, out * 1e3, io * 1e3, n)
    if hw.collector is not None:
        logger.info("garbage collection: %d young-generation collections, longest %.3f ms",
                    hw.collector.collections, hw.collector.longest_s * 1e3)


def _single_blas_thread() -> None:
    """One BLAS thread, set before numpy loads: this process's matrices are small, and a BLAS worker
    pool spins between calls, which under SCHED_FIFO (``protocol.runtime.realtime_other_threads``)
    would starve the real-time threads."""
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")


def main(argv: list[str] | None = None) -> int:
    _single_blas_thread()
    from protocol.runtime import stop_on_signals  # light: no zenoh, no numpy

    stop = threading.Event()
    stop_on_signals(stop)
    ns = _parser().parse_args(argv)
    logging.basicConfig(level=ns.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)  # "incomplete message" chatter
    if ns.command == "hardware":
        return _hardware(ns, stop)
    from sim.demo import run_demo

    return run_demo(ns, stop)


if __name__ == "__main__":
    sys.exit(main())
