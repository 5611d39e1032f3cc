"""The device's own checks beneath the router's access control (issue 11, "defence in depth").

The device's node runs on a real Zenoh session; other sessions play the stations, the imager and a
rogue, all over a real loopback router. No control loop runs: these are the node's decisions, and the
supervisor's state shows each one (an abort's "drives stopped" wait simply times out).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from dataclasses import dataclass

import pytest
import zenoh

from bench.stack import liveliness_present
from device.config import DeviceConfig, SecurityConfig
from device.estimator import NeedleEstimator
from device.node import DeviceNode
from device.supervisor import Supervisor
from monitor.operator import Operator
from protocol import codec, keys
from protocol.messages import Command, CommandAck, CommandKind, DeviceState, ImagingTip, ReasonCode, Vector3
from tests.conftest import READY_WAIT_S, accepted, free_port, insert_with_forged_fixes, wait_for, zenoh_config

S = DeviceState


@dataclass
class Rig:
    node: DeviceNode
    sup: Supervisor
    estimator: NeedleEstimator
    device: zenoh.Session
    other: zenoh.Session  # a second client: stations, imager, rogue
    endpoint: str


def _node(device: zenoh.Session) -> tuple[DeviceNode, Supervisor, NeedleEstimator]:
    """The device's node on ``device``, its supervisor and estimator (not yet announced)."""
    cfg = DeviceConfig()
    sup = Supervisor(max_depth_m=0.1, max_target_offset_m=0.0025)
    estimator = NeedleEstimator(cfg.needle, cfg.estimator)
    node = DeviceNode(device, robot_id="r1", supervisor=sup, estimator=estimator, abort_ack_timeout_s=0.02,
                      security=SecurityConfig(command_max_age_s=2.0, command_max_future_s=0.5,
                                               remembered_commands=64))
    return node, sup, estimator


@pytest.fixture()
def rig() -> Iterator[Rig]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zenoh_config(mode="router", listen=(endpoint,))), \
            zenoh.open(zenoh_config(mode="client", connect=(endpoint,))) as device, \
            zenoh.open(zenoh_config(mode="client", connect=(endpoint,))) as other:
        node, sup, estimator = _node(device)
        node.announce()
        try:
            yield Rig(node, sup, estimator, device, other, endpoint)
        finally:
            node.close()


def _token(session: zenoh.Session, station: str) -> zenoh.LivelinessToken:
    return session.liveliness().declare_token(keys.monitor_alive_key("r1", station))


def _query(session: zenoh.Session, cmd: Command, station: str | None = None) -> CommandAck | str:
    key = keys.command_key("r1", station or cmd.issuer)
    for reply in session.get(key, payload=codec.encode(cmd), timeout=2.0):
        if reply.ok is not None:
            return codec.decode(CommandAck, reply.ok.payload.to_bytes())
        return reply.err.payload.to_string()
    return "no reply"


def _ready(rig: Rig, station: str) -> Operator:
    op = Operator(rig.other, issuer=station)
    assert op.wait_for_device("r1", 10)
    wait_for(lambda: rig.node._station_present(station), 5, f"the device to see station {station}")
    return op


def test_a_station_connected_before_the_device_started_may_arm_as_soon_as_the_device_is_alive() -> None:
    """The device's token appears only once it knows the stations already connected: the liveliness
    subscriber's history is asynchronous, and an arm sent on the device's token was refused as "not
    connected" (CI, under load)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zenoh_config(mode="router", listen=(endpoint,))) as router, \
            zenoh.open(zenoh_config(mode="client", connect=(endpoint,))) as station:
        token = _token(station, "s0")
        # connected: the router has the token (its declaration, too, travels asynchronously)
        wait_for(lambda: liveliness_present(router, keys.monitor_alive_key("r1", "s0")), 5, "the station's token")
        for _ in range(5):  # five device starts against the one station
            with zenoh.open(zenoh_config(mode="client", connect=(endpoint,))) as device:
                node, sup, _estimator = _node(device)
                try:
                    node.announce()
                    assert node._station_present("s0")  # as soon as the device is alive
                    ack = _query(station, Command(robot_id="r1", t_ns=time.time_ns(), command=CommandKind.ARM,
                                                  issuer="s0"))
                    assert isinstance(ack, CommandAck) and ack.accepted, ack
                    assert sup.state is S.ARMING
                finally:
                    node.close()
        token.undeclare()


def test_a_repeated_command_id_is_acknowledged_again_and_never_run_twice(rig: Rig) -> None:
    token = _token(rig.other, "s1")
    op = _ready(rig, "s1")
    arm = Command(robot_id="r1", t_ns=time.time_ns(), command=CommandKind.ARM, issuer="s1")
    first = _query(rig.other, arm)
    assert isinstance(first, CommandAck) and first.accepted and rig.sup.state is S.ARMING
    rig.sup.advance(S.ARMED, "test")
    rig.sup.handle_command(CommandKind.RESET, target_depth_m=None, issuer="s1")  # back to IDLE, where arm runs
    again = _query(rig.other, arm)
    assert isinstance(again, CommandAck) and again == first  # the first acknowledgement, word for word
    assert rig.sup.state is S.IDLE  # not armed a second time
    events = [e.detail for e in rig.sup.drain_events()]
    assert sum("arm from s1 via query: accepted" in d for d in events) == 1
    assert any("repeat of" in d and "not run again" in d for d in events)
    op.close()
    token.undeclare()


def test_a_stale_or_future_command_is_refused_but_an_old_abort_still_stops(rig: Rig) -> None:
    token = _token(rig.other, "s1")
    op = _ready(rig, "s1")
    now = time.time_ns()
    stale = _query(rig.other, Command(robot_id="r1", t_ns=now - 5_000_000_000, command=CommandKind.ARM, issuer="s1"))
    assert isinstance(stale, CommandAck) and not stale.accepted and "stale" in stale.detail
    future = _query(rig.other, Command(robot_id="r1", t_ns=now + 3_000_000_000, command=CommandKind.ARM, issuer="s1"))
    assert isinstance(future, CommandAck) and not future.accepted and "ahead" in future.detail
    assert rig.sup.state is S.IDLE
    old_abort = _query(rig.other, Command(robot_id="r1", t_ns=now - 60_000_000_000, command=CommandKind.ABORT,
                                          issuer="s1"))
    assert isinstance(old_abort, CommandAck) and old_abort.accepted and rig.sup.state is S.ABORTED
    op.close()
    token.undeclare()


def test_only_abort_is_obeyed_as_a_plain_put(rig: Rig) -> None:
    token = _token(rig.other, "s1")
    op = _ready(rig, "s1")
    arm = Command(robot_id="r1", t_ns=time.time_ns(), command=CommandKind.ARM, issuer="s1")
    rig.other.put(keys.command_key("r1", "s1"), codec.encode(arm))
    wait_for(lambda: any("via put: refused" in e.detail for e in rig.sup.drain_events()), 5, "the refused put")
    assert rig.sup.state is S.IDLE
    abort = Command(robot_id="r1", t_ns=time.time_ns(), command=CommandKind.ABORT, issuer="s1")
    rig.other.put(keys.command_key("r1", "s1"), codec.encode(abort))
    wait_for(lambda: rig.sup.state is S.ABORTED, 5, "the abort put")
    op.close()
    token.undeclare()


def test_the_issuer_is_the_station_of_the_key_not_what_the_payload_says(rig: Rig) -> None:
    token = _token(rig.other, "s1")
    op = _ready(rig, "s1")
    before = rig.node.rejected
    forged = Command(robot_id="r1", t_ns=time.time_ns(), command=CommandKind.ARM, issuer="s1")
    answer = _query(rig.other, forged, station="s2")  # on s2's key, claiming to be s1
    assert isinstance(answer, str) and "issuer" in answer
    assert rig.sup.state is S.IDLE and rig.node.rejected == before + 1
    op.close()
    token.undeclare()


def test_arm_needs_the_issuing_stations_own_token(rig: Rig) -> None:
    other_token = _token(rig.other, "recorder")  # some other station or recorder is connected
    op = _ready(rig, "recorder")
    s1 = Operator(rig.other, issuer="s1")
    result = s1.send("r1", CommandKind.ARM)
    assert result.ack is not None and not result.ack.accepted and "station s1 is not connected" in result.ack.detail
    assert rig.sup.state is S.IDLE
    s1.close()
    op.close()
    other_token.undeclare()


def test_the_station_that_armed_owns_the_robot_and_its_loss_holds_whatever_else_stays(rig: Rig) -> None:
    with zenoh.open(zenoh_config(mode="client", connect=(rig.endpoint,))) as station1:
        t1 = _token(station1, "s1")
        t2 = _token(rig.other, "s2")  # a second station stays connected throughout
        s1 = _ready(Rig(rig.node, rig.sup, rig.estimator, rig.device, station1, rig.endpoint), "s1")
        s2 = _ready(rig, "s2")
        assert accepted(s1.send_ready("r1", CommandKind.ARM, wait_ready_s=READY_WAIT_S)) and rig.node.owner == "s1"
        rig.sup.advance(S.ARMED, "test")
        refused = s2.send("r1", CommandKind.INSERT, target_depth_m=0.05)
        assert refused.ack is not None and not refused.ack.accepted and "armed by station s1" in refused.ack.detail
        assert s1.send("r1", CommandKind.INSERT, target_depth_m=0.05, target_lateral_m=(0.001, -0.0005)).ok
        assert rig.sup.state is S.INSERTING and rig.sup.view().target_lateral_m == pytest.approx((0.001, -0.0005))
        t_lost = time.monotonic()
        t1.undeclare()  # the station that armed goes; s2 and its token remain
        wait_for(lambda: rig.sup.state is S.HOLD, 2, "HOLD on the owner's loss")
        assert time.monotonic() - t_lost < 1.0 and rig.sup.code is ReasonCode.MONITOR_LOST
        assert rig.node.monitor_present  # s2 is still there: the old "any monitor" rule would not have held
        refused = s2.send("r1", CommandKind.INSERT, target_depth_m=0.05)
        assert refused.ack is not None and not refused.ack.accepted  # s2 cannot resume s1's insertion
        assert s2.send("r1", CommandKind.ABORT).ok and rig.sup.state is S.ABORTED  # but any station may abort
        assert s2.send("r1", CommandKind.RESET).ok and rig.node.owner is None  # and reset a latched stop
        s1.close()
        s2.close()
        t2.undeclare()


def _fix(captured_t_ns: int, x_m: float = 0.0, quality: float | None = None) -> bytes:
    return codec.encode(ImagingTip(robot_id="r1", seq=0, t_ns=time.time_ns(), captured_t_ns=captured_t_ns,
                                   position_m=Vector3(x=x_m, z=0.01), quality=quality))


def test_imaging_age_comes_from_the_capture_stamp_and_is_bounded_both_ways(rig: Rig) -> None:
    key = keys.topic_key("r1", keys.Topic.IMAGING)
    wait_for(lambda: rig.other.declare_publisher(key).matching_status.matching, 5, "the imaging subscriber")
    before = rig.node.rejected
    now = time.time_ns()
    rig.other.put(key, _fix(now - 2_000_000_000))  # captured 2 s ago: older than imaging_max_age_s
    rig.other.put(key, _fix(now + 1_000_000_000))  # stamped 1 s ahead: the imager's clock is off
    rig.other.put(key, _fix(now - 50_000_000, quality=0.5))  # 50 ms old: used, with twice the calibrated sigma
    wait_for(lambda: rig.node.rejected >= before + 2, 5, "the two refused fixes")
    wait_for(lambda: len(rig.estimator._fixes) == 1, 5, "the good fix")
    fix = rig.estimator._fixes[0]
    assert fix.sigma_m == pytest.approx(2 * DeviceConfig().estimator.imaging_sigma_m)
    assert time.monotonic() - fix.imaged_at_s == pytest.approx(0.05, abs=0.04)
    assert rig.node.rejected == before + 2


def test_the_estimator_gates_4_mm_outliers_during_an_insertion_and_keeps_tracking() -> None:
    """Lockstep, realistic scenario: the sim's tracker fixes plus a forged one 4 mm off every 5th period."""
    errors_mm: list[float] = []

    def error(rig, _forged: bool) -> None:  # noqa: ANN001 - a LockstepRig
        tip, est = rig.hw.plant.outputs.tip_m, rig.estimator._history[-1]
        errors_mm.append(math.hypot(est[1] - tip[0], est[2] - tip[1]) * 1e3)

    run = insert_with_forged_fixes(lambda _k: 0.004, every_ticks=5, observe=error)
    assert run.state is S.TARGET_REACHED  # never held: the good fixes between kept the streak short
    # every forged fix the filter took in was gated (the last one may still be queued when the insertion ends)
    assert run.forged > 100 and run.rig.estimator.fixes_gated >= run.forged - 1
    assert max(errors_mm) < 0.6, max(errors_mm)  # the estimate never followed the forged fixes


def test_a_stream_of_outliers_holds_the_insertion() -> None:
    run = insert_with_forged_fixes(lambda _k: 0.004, every_ticks=1, overrides={"imaging.rate_hz": 0.0})  # no real fixes
    assert run.state is S.HOLD and run.code is ReasonCode.IMAGING_INCONSISTENT
    assert run.rig.estimator.gated_in_row >= DeviceConfig().estimator.imaging_max_rejects
