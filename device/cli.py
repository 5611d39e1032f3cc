"""``pin-device``: the device process on the robot PC (or against ``pin-sim hardware``).

Exit codes: 0 after a clean stop (SIGINT/SIGTERM), 2 bad configuration, 3 CAN bus or nodes
unavailable at start, 4 the control loop stopped on a bus failure.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
from pathlib import Path
from typing import Any

logger = logging.getLogger("device")


#: How long the shutdown event leads the liveliness token's end on an orderly stop. The station
#: judges the token's end by the events that reached it first (``monitor.station``), and Zenoh does
#: not promise that a put arrives before a declaration made after it (they travel at different
#: priorities). The drives are off or stopped by then.
SHUTDOWN_NOTICE_LEAD_S = 0.1
#: How long an orderly stop in IDLE waits for both drives to report SWITCH ON DISABLED (the loop
#: commands it once the device is closing: two or three periods at any rate the loop runs).
PARK_TIMEOUT_S = 0.5


def _parser() -> argparse.ArgumentParser:
    from protocol import transport

    p = argparse.ArgumentParser(prog="pin-device", description="PIN device: sensing, control and CAN actuation.")
    p.add_argument("--config", type=Path, help="device config TOML (default: the simulated robot's)")
    p.add_argument("--robot-id", help="overrides robot_id")
    p.add_argument("--can-interface", help="overrides can.interface (socketcand, socketcan, ...)")
    p.add_argument("--can-channel", help="overrides can.channel")
    p.add_argument("--can-host", help="overrides can.host (socketcand)")
    p.add_argument("--can-port", type=int, help="overrides can.port (socketcand)")
    p.add_argument("--period-ms", type=float, help="overrides loop.period_s")
    p.add_argument("--max-missed-cycles", type=int,
                   help="overrides loop.max_missed_cycles: incomplete CAN cycles in a row before FAULT (the robot: 3)")
    p.add_argument("--controller", help="overrides controller (mpc, mpc-no-rotation, pid, open-loop, flip, duty-cycle)")
    p.add_argument("--require-tls", action="store_true", default=None,
                   help="overrides security.require_tls: refuse to start unless the Zenoh session is mutual TLS")
    p.add_argument("--prepare", action="store_true",
                   help="build the controller (the MPC compiles its solver once, then it is cached) and exit")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    transport.add_zenoh_arguments(p)
    return p


def _overrides(ns: argparse.Namespace) -> dict[str, Any]:
    pairs = {
        "robot_id": ns.robot_id, "can.interface": ns.can_interface, "can.channel": ns.can_channel,
        "can.host": ns.can_host, "can.port": ns.can_port,
        "loop.period_s": ns.period_ms / 1e3 if ns.period_ms is not None else None,
        "loop.max_missed_cycles": ns.max_missed_cycles,
        "controller": ns.controller, "security.require_tls": ns.require_tls,
    }
    return {k: v for k, v in pairs.items() if v is not None}


def _single_blas_thread() -> None:
    """One BLAS thread, set before numpy loads: this process's matrices are small, and a BLAS worker
    pool spins between calls, which under SCHED_FIFO (``protocol.runtime.realtime_other_threads``)
    would starve the real-time threads."""
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")


def main(argv: list[str] | None = None) -> int:
    _single_blas_thread()
    # The signal handlers come first, so a Ctrl-C during start-up is a clean stop too.
    stop_requested = threading.Event()
    why: list[str] = []

    from protocol.runtime import stop_on_signals  # light: no zenoh, no numpy

    stop_on_signals(stop_requested, on_signal=lambda signum: why.append(signum.name))

    ns = _parser().parse_args(argv)
    logging.basicConfig(level=ns.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)

    import zenoh  # heavy imports after the handlers

    from device.canbus import CanMaster
    from device.config import load_config
    from device.controller import make_controller
    from device.errors import BusError, ConfigError, ControllerError
    from device.estimator import NeedleEstimator
    from device.loop import ControlLoop
    from device.node import DeviceNode
    from device.supervisor import Supervisor
    from device.telemetry import PhaseLog, TelemetryBuilder, ThreadedTelemetry
    from protocol import transport
    from protocol.runtime import CollectorPacing, lock_memory, realtime_other_threads

    try:
        config = load_config(ns.config, _overrides(ns))
    except ConfigError as exc:
        print(f"pin-device: {exc}", file=sys.stderr)
        return 2
    from device.rtgate import RealtimeGate, SolveWorker

    gate = RealtimeGate()  # closed during each tick: the helper threads run their Python between ticks
    worker = None
    if config.controller in ("mpc", "mpc-no-rotation") and config.mpc.solver_thread and not ns.prepare:
        worker = SolveWorker(gate, realtime_priority=config.mpc.solver_priority)
    try:
        controller = make_controller(config, worker=worker)  # the MPC compiles its solver here once (then cached)
    except ControllerError as exc:
        logger.error("controller %s: %s", config.controller, exc)
        return 2
    if ns.prepare:
        logger.info("controller %s ready", controller.name)
        return 0
    try:
        zargs = transport.zenoh_args_from(ns)
    except ValueError as exc:
        print(f"pin-device: {exc}", file=sys.stderr)
        return 2
    from protocol.errors import TransportError

    try:
        zconf = transport.build_config(zenoh.Config, zargs)
        if config.security.require_tls:
            transport.require_tls(zconf)
    except (TransportError, zenoh.ZError) as exc:
        print(f"pin-device: {exc}", file=sys.stderr)
        return 2
    logger.info("robot %s, %s, CAN %s:%s, period %.1f ms, CAN watchdog %d periods", config.robot_id,
                transport.describe(zargs), config.can.interface, config.can.channel, config.loop.period_s * 1e3,
                config.loop.max_missed_cycles)
    if config.loop.lock_memory:
        lock_memory("device")

    from protocol.messages import ReasonCode

    supervisor = Supervisor(max_depth_m=config.limits.max_depth_m,
                            retract_on=[ReasonCode(c) for c in config.safety.retract_on],
                            max_target_offset_m=config.safety.max_lateral_m / 2)
    estimator = NeedleEstimator(config.needle, config.estimator)
    loop_stop = threading.Event()
    try:
        session_cm = zenoh.open(zconf)
    except zenoh.ZError as exc:
        logger.error("cannot reach the Zenoh network (%s): %s", transport.describe(zargs), exc)
        return 3
    with session_cm as session:
        master = CanMaster(config.can, period_s=config.loop.period_s)
        try:
            master.open()
            master.start_nodes()
        except BusError as exc:
            logger.error("%s", exc)
            master.close()
            return 3
        import time

        from device.canbus import NODE_NAMES
        from protocol import __version__
        from protocol.messages import CanNode, DeviceInfo

        info = DeviceInfo(robot_id=config.robot_id, seq=0, t_ns=time.time_ns(), software_version=__version__,
                          controller=controller.name, period_s=config.loop.period_s,
                          config_json=config.model_dump_json(),
                          can_nodes=tuple(CanNode(node_id=n, name=NODE_NAMES[n], **vars(ident))
                                          for n, ident in master.identities.items()))
        node = DeviceNode(session, robot_id=config.robot_id, supervisor=supervisor, estimator=estimator,
                          imaging_max_age_s=config.zenoh.imaging_max_age_s,
                          imaging_max_future_s=config.zenoh.imaging_max_future_s,
                          security=config.security,
                          abort_ack_timeout_s=max(0.02, 5 * config.loop.period_s), info=info,
                          on_monitor_lost=config.safety.on_monitor_lost, require_monitor=config.safety.require_monitor)
        phases = PhaseLog()
        collector = CollectorPacing()
        telemetry = ThreadedTelemetry(TelemetryBuilder(node, supervisor, controller=controller.name,
                                                       period_s=config.loop.period_s, phases=phases), gate,
                                      realtime_priority=config.loop.telemetry_priority, collector=collector,
                                      between_ticks=(estimator.prefetch,)).start()
        if worker is not None:
            worker.start()
        loop = ControlLoop(config, master=master, supervisor=supervisor, controller=controller,
                           estimator=estimator, telemetry=telemetry, phases=phases, gate=gate, collector=collector)
        supervisor.set_interlock(loop.readiness)  # no arm or start of a motion while the loop is not keeping time
        thread = threading.Thread(target=loop.run, args=(loop_stop,), name="control-loop")
        thread.start()
        # Zenoh's threads (Python callbacks, log forwarding take the GIL) and the main thread: never
        # preempted by an ordinary process while holding the GIL the control loop needs next
        realtime_other_threads(config.loop.helper_priority, "device")
        # Stations see the device (and may arm it) once its loop keeps its period: its first ones run late
        c = loop.counters
        if loop.wait_warm(stop_requested):
            logger.info("control loop warm: %d periods in a row on time, %d of the first %d late",
                        c.on_time_streak, c.overruns, c.ticks)
        elif not stop_requested.is_set() and not loop.ended.is_set():
            logger.warning("control loop not warm after %.0f s (%d of %d periods late): announcing the device "
                           "anyway; its overrun watchdog judges its periods once it is armed",
                           config.loop.warmup_timeout_s, c.overruns, c.ticks)
        node.announce()
        logger.info("device ready: %s", config.robot_id)
        code = 0
        while not stop_requested.wait(0.1):
            if not thread.is_alive():
                code = 4
                break
        # A local signal takes the same path as an operator abort (stop the drives, then leave), except
        # in IDLE: the drives are off there, and a session that ended normally does not end in ABORTED.
        stop_reason = f"{why[0] if why else 'stop'} on the device"
        orderly = code == 0  # a signal; not the loop ending on a bus failure
        if orderly and supervisor.close(stop_reason, ReasonCode.LOCAL_SIGNAL):
            if not supervisor.wait_stop_sent(0.5):
                logger.error("drives were not sent a stop before shutdown")
        elif orderly:  # IDLE: the loop turns the drives' voltage off
            if loop.parked.wait(PARK_TIMEOUT_S):
                logger.info("both drives report SWITCH ON DISABLED: left so")
            else:
                logger.warning("the drives did not report their voltage off within %.1f s of the stop: left as "
                               "they are", PARK_TIMEOUT_S)
        loop_stop.set()
        thread.join(timeout=2.0)
        if orderly:  # the last event: stations then take the token's end for this stop, not for a lost device
            supervisor.announce_shutdown(stop_reason)
        telemetry.close()  # the events still queued (the stop, the abort, the shutdown) go out first
        if worker is not None:
            worker.close()
        if orderly:
            time.sleep(SHUTDOWN_NOTICE_LEAD_S)
        node.close()
        master.close()
        c = loop.counters
        logger.info("device stopped: %d periods, %d overruns, %d incomplete CAN cycles, %d rejected messages",
                    c.ticks, c.overruns, c.missed_can_cycles, node.decoder.rejected)
    return code


if __name__ == "__main__":
    sys.exit(main())
