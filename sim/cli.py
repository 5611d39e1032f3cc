"""``pin-sim``: the emulated robot hardware (``pin-sim hardware``) and the one-command demo (``pin-sim demo``)."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path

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
    p.add_argument("--rt-priority", type=int, default=20,
                   help="SCHED_FIFO priority of the bus and hub threads, as drive firmware has (0: off)")


def _parser() -> argparse.ArgumentParser:
    from protocol import transport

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
    return p


def _hardware(ns: argparse.Namespace, stop: threading.Event) -> int:
    import can
    import zenoh

    from protocol import keys, transport
    from protocol.codec import decode, encode
    from protocol.errors import DecodeError
    from protocol.messages import ImagingTip, SimFault
    from protocol.runtime import set_realtime
    from sim.canhub import CanHub
    from sim.errors import HubError, SimError
    from sim.hardware import EmulatedHardware, HardwareConfig
    from sim.replay import forces_from_session
    from sim.scenario import load_scenario

    try:
        scenario = load_scenario(ns.scenario, {"noise.seed": ns.seed} if ns.seed is not None else None)
        config = HardwareConfig(robot_id=ns.robot_id, sync_period_s=ns.sync_period_ms / 1e3, scenario=scenario)
        zargs = transport.zenoh_args_from(ns)
        forces = forces_from_session(ns.forces) if ns.forces else None
    except (SimError, ValueError) as exc:
        print(f"pin-sim hardware: {exc}", file=sys.stderr)
        return 2
    hub = None
    if not ns.no_can_hub:
        try:
            hub = CanHub(host=ns.can_host, port=ns.can_port, rt_priority=ns.rt_priority or None).start()
        except HubError as exc:
            logger.error("%s", exc)
            return 3
    zconf = zenoh.Config.from_file(zargs.config_file) if zargs.config_file else zenoh.Config()
    for path, value in transport.session_settings(zargs):
        zconf.insert_json5(path, value)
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

            def publish(msg: ImagingTip) -> None:
                pub.put(encode(msg), encoding=encoding)

            bus = can.Bus(interface="socketcand", host=ns.can_host, port=hub.port if hub else ns.can_port,
                          channel=ns.can_channel, tcp_tune=True)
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
                    query.reply(query.key_expr, b"ok")

            injector = session.declare_queryable(keys.sim_inject_key(config.robot_id), on_inject)
            try:
                hw = EmulatedHardware(bus, config, publish_imaging=publish, forces_by_depth=forces)
                hardware.append(hw)
                set_realtime(ns.rt_priority or None, "hardware bus thread")
                logger.info("hardware ready: CAN socketcand %s:%d channel %s, %s, imaging %.0f Hz%s",
                            ns.can_host, hub.port if hub else ns.can_port, ns.can_channel,
                            transport.describe(zargs), scenario.imaging.rate_hz,
                            f", axial forces replayed from {ns.forces}" if forces else "")
                hw.run(stop)
                truth = hw.truth()
                if ns.truth_out:
                    import json

                    ns.truth_out.write_text(json.dumps(truth))
                logger.info("hardware stopped after %d SYNCs; true tip x %.3f mm y %.3f mm depth %.3f mm",
                            hw.counters.syncs, truth["tip_x_m"] * 1e3, truth["tip_y_m"] * 1e3, truth["depth_m"] * 1e3)
            finally:
                injector.undeclare()
                bus.shutdown()
                pub.undeclare()
    finally:
        if hub is not None:
            hub.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    stop = threading.Event()

    def _on_signal(_signum: int, _frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    ns = _parser().parse_args(argv)
    logging.basicConfig(level=ns.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)  # "incomplete message" chatter
    if ns.command == "hardware":
        return _hardware(ns, stop)
    from sim.demo import run_demo

    return run_demo(ns, stop)


if __name__ == "__main__":
    sys.exit(main())
