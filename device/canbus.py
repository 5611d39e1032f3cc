"""The device's CANopen master: NMT, SYNC, heartbeat, and the PDOs of two drives and the F/T sensor.

It speaks :mod:`protocol.can_frames` over any python-can bus, so only the config decides whether the
other end is the robot (``socketcan`` on ``can0``) or the emulated hardware (``socketcand``). The
control thread polls the bus itself (no Notifier thread): control.md measured polling in the control
thread as what makes a 500 Hz - 1 kHz cycle hold its deadline in Python.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import can

from device.config import CanConfig
from device.errors import BusError, NodeConfigError, NodeMissingError
from protocol import can_frames as cf
from protocol.cia402 import (
    ABORT_CONNECTION_OPTION_INDEX,
    FAULT_REACTION_OPTION_INDEX,
    QUICK_STOP_DECELERATION_INDEX,
    AbortConnectionOption,
    DriveState,
    FaultReactionOption,
    drive_state,
)
from protocol.errors import CanFrameError

logger = logging.getLogger(__name__)

NODE_NAMES = {cf.RAIL_NODE: "rail drive", cf.ROTATION_NODE: "rotation drive", cf.FT_NODE: "F/T sensor"}


def node_names(nodes: Iterable[int]) -> str:
    """The nodes by name, in the order given ("rail drive, F/T sensor"; an unknown node by its id)."""
    return ", ".join(NODE_NAMES.get(n, str(n)) for n in nodes)

#: How long a node is given to report OPERATIONAL after an NMT start before it is sent another
_NMT_RETRY_S = 0.5
#: The six TPDOs each SYNC must bring back.
_EXPECTED = frozenset(
    [cf.tpdo1_id(n) for n in (*cf.DRIVE_NODES, cf.FT_NODE)] + [cf.tpdo2_id(n) for n in (*cf.DRIVE_NODES, cf.FT_NODE)]
)


@dataclass
class DriveReading:
    statusword: int = 0
    position: float = 0.0  # m or rad
    velocity: float = 0.0  # m/s or rad/s
    effort: float = 0.0  # N or N m
    mode: int = 0

    @property
    def state(self) -> DriveState:
        return drive_state(self.statusword)


@dataclass
class Measurements:
    """Everything one SYNC cycle brought back, in SI units."""

    rail: DriveReading = field(default_factory=DriveReading)
    rotation: DriveReading = field(default_factory=DriveReading)
    force_n: tuple[float, float, float] = (0.0, 0.0, 0.0)
    torque_nm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ft_status: int = 0
    complete: bool = False
    missing: tuple[int, ...] = ()
    stale_counter: tuple[int, ...] = ()  # nodes whose sample counter did not advance (frozen data)
    sync_counter: int = 0
    t_ns: int = 0


@dataclass(frozen=True)
class DriveOutput:
    controlword: int
    velocity: float  # m/s (rail) or rad/s (rotation)


class CanMaster:
    """Owns the bus; every method is called from the control thread only.

    Example::

        with CanMaster(config.can, period_s=0.002) as master:
            master.start_nodes()
            meas = master.cycle()
            master.command(rail=DriveOutput(0x0F, 0.005), rotation=DriveOutput(0x0F, 0.0))
    """

    def __init__(self, config: CanConfig, *, period_s: float, bus: can.BusABC | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 wait_clock: Callable[[], float] = time.monotonic) -> None:
        """``bus``: an already open bus (tests, studies); ``clock``: what heartbeats are timed by;
        ``wait_clock``: what the PDO deadline is timed by (a lockstep study stops it: read until empty)."""
        self._clock = clock
        self._wait_clock = wait_clock
        self._counters: dict[int, int] = {}
        self._previous_counters: dict[int, int] = {}
        self._config = config
        self._period_s = period_s
        self._bus = bus
        self._owns_bus = bus is None
        self._sync_counter = 0
        self._last = Measurements()
        self._last_heartbeat_sent = 0.0
        self._modes_sent: dict[int, int] = {}
        self.bad_frames = 0
        self.emergencies: list[tuple[int, int]] = []
        self.heartbeat_at: dict[int, float] = {}
        self.nmt_states: dict[int, cf.NmtState] = {}  # as each node's last heartbeat reported it
        #: nodes whose boot-up message came after start_nodes: their object dictionary is the factory's
        self.rebooted: set[int] = set()
        self._started = False
        self._told_rebooted: set[int] = set()
        #: each node's identity (0x1018) as read at start: a node that reboots must come back as itself
        self.identities: dict[int, cf.NodeIdentity] = {}
        self._restart_sent_at: dict[int, float] = {}

    def open(self) -> CanMaster:
        if self._bus is None:
            try:
                self._bus = can.Bus(**self._config.bus_kwargs())
            except (can.CanError, OSError, TimeoutError, ValueError) as exc:
                raise BusError(f"cannot open CAN bus {self._config.bus_kwargs()}: {exc}") from exc
        logger.info("CAN bus open: %s", getattr(self._bus, "channel_info", self._config.channel))
        return self

    def close(self) -> None:
        if self._bus is not None and self._owns_bus:
            self._bus.shutdown()
        self._bus = None

    def __enter__(self) -> CanMaster:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- low level ----------------------------------------------------------------------------

    def _send(self, can_id: int, data: bytes) -> None:
        if self._bus is None:
            raise BusError("bus not open")
        try:
            self._bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
        except (can.CanError, OSError) as exc:
            raise BusError(f"send failed id=0x{can_id:03x}: {exc}") from exc

    def _recv(self, timeout_s: float) -> can.Message | None:
        if self._bus is None:
            raise BusError("bus not open")
        try:
            return self._bus.recv(timeout=max(0.0, timeout_s))
        except (can.CanError, OSError) as exc:
            raise BusError(f"receive failed: {exc}") from exc

    # --- start-up -----------------------------------------------------------------------------

    def start_nodes(self) -> None:
        """Put every node in OPERATIONAL and wait until each one's heartbeat says it is, then give the
        drives their watch on this master (:meth:`configure_drives`), before any SYNC or RPDO is sent.

        A node that missed the NMT start (it booted later, or the frame was lost) still sends
        heartbeats, from PRE-OPERATIONAL, and no PDOs: the start is repeated until every node reports
        OPERATIONAL. A drive that does not take its watch sends every node back to PRE-OPERATIONAL.

        Raises:
            NodeMissingError: If a node is silent, or not OPERATIONAL, after ``node_start_timeout_s``.
            NodeConfigError: If a drive does not take its watch on the master.
        """
        self._send(cf.NMT_ID, cf.pack_nmt(cf.NmtCommand.START, 0))
        deadline = time.monotonic() + self._config.node_start_timeout_s
        next_nmt = time.monotonic() + _NMT_RETRY_S

        def operational() -> set[int]:
            return {n for n, s in self.nmt_states.items() if s is cf.NmtState.OPERATIONAL}

        while operational() != set(NODE_NAMES):
            now = time.monotonic()
            if now > deadline:
                silent = sorted(set(NODE_NAMES) - set(self.heartbeat_at))
                waiting = sorted(set(self.heartbeat_at) - operational())
                what = "; ".join(filter(None, (
                    "no heartbeat from " + ", ".join(f"node {n} ({NODE_NAMES[n]})" for n in silent) if silent else "",
                    ", ".join(f"node {n} ({NODE_NAMES[n]}) in {self.nmt_states[n].name}" for n in waiting)
                    + " after NMT start" if waiting else "")))
                raise NodeMissingError(
                    f"{what} within {self._config.node_start_timeout_s:.1f} s on "
                    f"{self._config.interface}:{self._config.channel}: is the robot (or pin-sim hardware) up?"
                )
            if now > next_nmt:  # a node that booted after our first NMT start needs another
                self._send(cf.NMT_ID, cf.pack_nmt(cf.NmtCommand.START, 0))
                next_nmt = now + _NMT_RETRY_S
            msg = self._recv(0.05)
            if msg is not None:
                self._dispatch(msg, self._last)
        try:
            self.identities = {node: self.read_identity(node) for node in NODE_NAMES}
            self.configure_drives()
        except NodeConfigError:
            self._send(cf.NMT_ID, cf.pack_nmt(cf.NmtCommand.PRE_OPERATIONAL, 0))
            raise
        self._started = True
        logger.info("all CAN nodes answered: %s",
                    "; ".join(f"{NODE_NAMES[n]} ({ident})" for n, ident in self.identities.items()))

    def read_identity(self, node: int) -> cf.NodeIdentity:
        """The node's identity object (0x1018:1-4), by SDO.

        Raises:
            NodeConfigError: If the node refuses a read or does not answer within ``can.sdo_timeout_s``.
        """
        def read(sub: int) -> int:
            value = self._sdo(node, cf.pack_sdo_upload(cf.IDENTITY_INDEX, sub), cf.IDENTITY_INDEX, sub).value
            if value is None:
                raise NodeConfigError(f"{NODE_NAMES[node]} (node {node}) object 0x1018:{sub}: no value in its answer")
            return value

        return cf.NodeIdentity(vendor_id=read(1), product_code=read(2), revision=read(3), serial=read(4))

    def restart_fallen(self) -> list[int]:
        """NMT start each node whose last heartbeat reports PRE-OPERATIONAL or STOPPED, at most once every
        ``_NMT_RETRY_S`` per node, and return those started now. Call it with the drives off: the SDOs of
        a drive configured again hold this thread for a few ms.

        Such a node either kept its configuration (a drive's error behaviour after it lost this master,
        0x1029; someone else's NMT command) or booted since :meth:`start_nodes` (a power cycle; its
        boot-up message seen), with the factory's: a rebooted node must answer with the identity (0x1018)
        it had at start, and a rebooted drive is given its watch on this master and its ramps again
        (:meth:`configure_drives`), before it is started; one that fails either stays PRE-OPERATIONAL,
        sending no PDOs, so the start interlock refuses an arm (logged once per node).
        """
        now = self._clock()
        started = []
        for node, state in sorted(self.nmt_states.items()):
            if state not in (cf.NmtState.PRE_OPERATIONAL, cf.NmtState.STOPPED):
                continue
            if now - self._restart_sent_at.get(node, -math.inf) < _NMT_RETRY_S:
                continue
            self._restart_sent_at[node] = now
            if node in self.rebooted:
                try:
                    self._check_identity(node)
                    if node in cf.DRIVE_NODES:
                        self.configure_drives((node,))
                except NodeConfigError as exc:
                    if node not in self._told_rebooted:
                        self._told_rebooted.add(node)
                        logger.error("node %d (%s) rebooted and is not started, left in %s: %s",
                                     node, NODE_NAMES[node], state.name, exc)
                    continue
                logger.warning("node %d (%s) rebooted since the start: %s", node, NODE_NAMES[node],
                               "configured again" if node in cf.DRIVE_NODES else "the same identity")
                self.rebooted.discard(node)
                self._told_rebooted.discard(node)
            logger.warning("node %d (%s) is in %s: NMT start", node, NODE_NAMES[node], state.name)
            self._send(cf.NMT_ID, cf.pack_nmt(cf.NmtCommand.START, node))
            started.append(node)
        return started

    def _check_identity(self, node: int) -> None:
        """Raise NodeConfigError if ``node`` is not the device that answered there at start (a swapped
        drive: another product, revision or serial number)."""
        now, then = self.read_identity(node), self.identities.get(node)
        if then is not None and now != then:
            raise NodeConfigError(f"{NODE_NAMES[node]} (node {node}) came back as another device: {now}; at start: "
                                  f"{then}")

    def configure_drives(self, nodes: tuple[int, ...] = cf.DRIVE_NODES) -> None:
        """Give each drive of ``nodes`` a watch on this master of its own and the ramp of its own stops, and
        read them back: 0x1016:1 (consumer heartbeat time: this node's heartbeat, ``can.drive_master_timeout_s``),
        0x6007 (abort connection option code: ``can.drive_on_master_lost``), 0x1029:1 (error behaviour:
        PRE-OPERATIONAL, so that a drive that lost its master takes no RPDO until :meth:`restart_fallen`),
        0x6085 (quick stop deceleration: ``can.drive_quick_stop_rail_m_s2``,
        ``can.drive_quick_stop_rotation_rad_s2``) and 0x605E (fault reaction option code: the quick stop
        ramp, so that a fault stops on that one too).

        A drive leaves the factory watching no one, and then goes on at the last velocity it was sent
        after this process dies (kill -9, a crash, a cut cable): the drive's own watchdog is the stop
        that needs no master, and its quick stop ramp how far the needle moves in that stop (a factory
        value of the drive's otherwise). The loop's watchdogs cover everything else.

        Raises:
            NodeConfigError: If a drive refuses a write (an SDO abort), does not answer within
                ``can.sdo_timeout_s``, or reads back another value than it was given.
        """
        cfg = self._config
        timeout_ms = round(cfg.drive_master_timeout_s * 1e3)
        every_drive = ((cf.CONSUMER_HEARTBEAT_INDEX, 1, cf.pack_consumer_heartbeat(cf.MASTER_NODE, timeout_ms), 4),
                       (ABORT_CONNECTION_OPTION_INDEX, 0, AbortConnectionOption[cfg.drive_on_master_lost.upper()], 2),
                       (cf.ERROR_BEHAVIOUR_INDEX, 1, cf.ErrorBehaviour.PRE_OPERATIONAL, 1),
                       (FAULT_REACTION_OPTION_INDEX, 0, FaultReactionOption.QUICK_STOP_RAMP, 2))
        ramps = {cf.RAIL_NODE: round(cf.rail_m_to_counts(cfg.drive_quick_stop_rail_m_s2)),
                 cf.ROTATION_NODE: round(cf.rotation_rad_to_counts(cfg.drive_quick_stop_rotation_rad_s2))}
        for node in nodes:
            for index, subindex, value, size in (*every_drive, (QUICK_STOP_DECELERATION_INDEX, 0, ramps[node], 4)):
                self._sdo(node, cf.pack_sdo_download(index, subindex, value, size), index, subindex)
                read = self._sdo(node, cf.pack_sdo_upload(index, subindex), index, subindex).value
                if read != value:
                    raise NodeConfigError(f"{NODE_NAMES[node]} (node {node}) object 0x{index:04x}:{subindex}: "
                                          f"wrote {value:#x}, read back {read if read is None else hex(read)}")
        logger.info("%s watch the device's heartbeat: silent %d ms, then %s; own stops ramp down at %g m/s^2 (rail) "
                    "and %g rad/s^2 (rotation)", node_names(nodes), timeout_ms,
                    cfg.drive_on_master_lost.replace("_", " "), cfg.drive_quick_stop_rail_m_s2,
                    cfg.drive_quick_stop_rotation_rad_s2)

    def _sdo(self, node: int, request: bytes, index: int, subindex: int) -> cf.SdoResponse:
        """One expedited SDO request to ``node`` and its answer; the frames that arrive meanwhile are
        dispatched as usual (the nodes' heartbeats)."""
        what = f"{NODE_NAMES[node]} (node {node}) object 0x{index:04x}:{subindex}"
        timeout_s = self._config.sdo_timeout_s
        self._send(cf.sdo_request_id(node), request)
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            msg = self._recv(left)
            if msg is None:
                break
            if msg.arbitration_id != cf.sdo_response_id(node):
                self._dispatch(msg, self._last)
                continue
            try:
                answer = cf.unpack_sdo_response(bytes(msg.data))
            except CanFrameError as exc:
                raise NodeConfigError(f"{what}: {exc}") from exc
            if (answer.index, answer.subindex) != (index, subindex):
                continue  # an answer to an earlier request
            if answer.abort is not None:
                raise NodeConfigError(f"{what}: the drive refused it: {answer.abort_reason}")
            return answer
        raise NodeConfigError(f"{what}: no SDO answer within {timeout_s * 1e3:.0f} ms")

    # --- the cycle ----------------------------------------------------------------------------

    def cycle(self) -> Measurements:
        """Send SYNC and collect the nodes' TPDOs until this SYNC's burst has ended or the PDO deadline.

        Every frame that arrives is applied in order (a frame of an earlier SYNC that arrives late is
        newer than what we had). The cycle is *complete* when every expected PDO arrived at least once;
        a node whose sample counter repeats the previous cycle's is *stale* (frozen data).

        The deadline judges the nodes, not this thread: if this thread itself was held past it (its
        CPU taken), the frames already received are read, and those the bus stamped before the
        deadline count as on time; a node that really answered late still counts as missing.
        """
        self._sync_counter = cf.next_sync_counter(self._sync_counter)
        t_sync = self._wait_clock()
        window = self._config.pdo_deadline_fraction * self._period_s
        deadline_wall = time.time() + window  # the bus stamps frames on this clock (kernel or hub)
        self._send(cf.SYNC_ID, cf.pack_sync(self._sync_counter))
        deadline = t_sync + window
        meas = Measurements(
            rail=DriveReading(**vars(self._last.rail)),
            rotation=DriveReading(**vars(self._last.rotation)),
            force_n=self._last.force_n,
            torque_nm=self._last.torque_nm,
        )
        meas.sync_counter = self._sync_counter
        self._counters = {}
        got: set[int] = set()
        burst_end = cf.tpdo2_id(cf.FT_NODE)  # the last PDO the nodes send after a SYNC
        while True:
            remaining = deadline - self._wait_clock()
            if remaining <= 0:
                self._take_in_time(meas, got, deadline_wall)
                break
            msg = self._recv(remaining)
            if msg is None:
                break
            can_id = self._dispatch(msg, meas)
            if can_id in _EXPECTED:
                got.add(can_id)
                if can_id == burst_end and self._counters.get(cf.FT_NODE) == self._sync_counter and got == _EXPECTED:
                    break
        meas.complete = got == _EXPECTED
        meas.missing = tuple(sorted(_EXPECTED - got))
        meas.stale_counter = tuple(sorted(
            n for n, c in self._counters.items() if self._previous_counters.get(n) == c))
        self._previous_counters.update(self._counters)
        meas.t_ns = time.time_ns()
        self._last = meas
        return meas

    def _take_in_time(self, meas: Measurements, got: set[int], deadline_wall: float) -> None:
        """Past the deadline: apply what has been received already; count the PDOs stamped in time."""
        for _ in range(4 * len(_EXPECTED)):  # bounded: a flooded bus cannot hold the cycle here
            msg = self._recv(0.0)
            if msg is None:
                return
            can_id = self._dispatch(msg, meas)
            if can_id in _EXPECTED and msg.timestamp <= deadline_wall:
                got.add(can_id)

    def _dispatch(self, msg: can.Message, meas: Measurements) -> int:
        can_id, data = msg.arbitration_id, bytes(msg.data)
        try:
            if can_id in (cf.tpdo1_id(cf.RAIL_NODE), cf.tpdo1_id(cf.ROTATION_NODE)):
                sw, pos, tq = cf.unpack_drive_tpdo1(data)
                if can_id == cf.tpdo1_id(cf.RAIL_NODE):
                    meas.rail.statusword, meas.rail.position = sw, cf.rail_counts_to_m(pos)
                    meas.rail.effort = tq * cf.RAIL_RATED_FORCE_N / 1000.0
                else:
                    meas.rotation.statusword, meas.rotation.position = sw, cf.rotation_counts_to_rad(pos)
                    meas.rotation.effort = tq * cf.ROTATION_RATED_TORQUE_NM / 1000.0
            elif can_id in (cf.tpdo2_id(cf.RAIL_NODE), cf.tpdo2_id(cf.ROTATION_NODE)):
                vel, mode, counter = cf.unpack_drive_tpdo2(data)
                self._check_counter(can_id - cf.TPDO2_BASE, counter, meas)
                if can_id == cf.tpdo2_id(cf.RAIL_NODE):
                    meas.rail.velocity, meas.rail.mode = cf.rail_counts_to_m(vel), mode
                else:
                    meas.rotation.velocity, meas.rotation.mode = cf.rotation_counts_to_rad(vel), mode
            elif can_id == cf.tpdo1_id(cf.FT_NODE):
                meas.force_n, status, counter = cf.unpack_ft_tpdo(data, cf.FT_FORCE_N_PER_COUNT)
                meas.ft_status |= status
                self._check_counter(cf.FT_NODE, counter, meas)
            elif can_id == cf.tpdo2_id(cf.FT_NODE):
                meas.torque_nm, status, counter = cf.unpack_ft_tpdo(data, cf.FT_TORQUE_NM_PER_COUNT)
                meas.ft_status |= status
                self._check_counter(cf.FT_NODE, counter, meas)
            elif cf.HEARTBEAT_BASE < can_id <= cf.HEARTBEAT_BASE + 0x7F:
                node = can_id - cf.HEARTBEAT_BASE
                state = cf.unpack_heartbeat(data)
                if node in NODE_NAMES:
                    self.heartbeat_at[node] = self._clock()
                    self.nmt_states[node] = state
                    if state is cf.NmtState.BOOT_UP and self._started:
                        self.rebooted.add(node)
            elif cf.EMCY_BASE < can_id <= cf.EMCY_BASE + 0x7F and len(data) == 8:
                code = int.from_bytes(data[:2], "little")
                self.emergencies.append((can_id - cf.EMCY_BASE, code))
                logger.error("EMCY from node %d: error code 0x%04x", can_id - cf.EMCY_BASE, code)
        except CanFrameError as exc:
            self.bad_frames += 1
            if self.bad_frames == 1 or self.bad_frames % 1000 == 0:  # counted always, logged sparingly
                logger.warning("dropped bad frame 0x%03x (%d so far): %s", can_id, self.bad_frames, exc)
            return -1  # a malformed PDO does not count as received
        return can_id

    def _check_counter(self, node: int, counter: int, meas: Measurements) -> None:
        self._counters[node] = counter

    def silent_nodes(self, timeout_s: float) -> list[int]:
        """Nodes whose heartbeat has not been heard for ``timeout_s``."""
        now = self._clock()
        return [n for n in NODE_NAMES if now - self.heartbeat_at.get(n, now) > timeout_s]

    def command(self, *, rail: DriveOutput, rotation: DriveOutput, mode: int) -> None:
        """Send both drives' RPDO1 (controlword + target velocity); RPDO2 (mode) when it changes."""
        for node, out, to_counts in (
            (cf.RAIL_NODE, rail, cf.rail_m_to_counts),
            (cf.ROTATION_NODE, rotation, cf.rotation_rad_to_counts),
        ):
            if self._modes_sent.get(node) != mode:
                self._send(cf.rpdo2_id(node), cf.pack_drive_rpdo2(cf.DriveSetpoint(0, mode)))
                self._modes_sent[node] = mode
            self._send(
                cf.rpdo1_id(node),
                cf.pack_drive_rpdo1(cf.DriveCommand(out.controlword, 0, round(to_counts(out.velocity)))),
            )
        now = self._clock()
        if now - self._last_heartbeat_sent >= self._config.heartbeat_period_s:
            self._send(cf.heartbeat_id(cf.MASTER_NODE), cf.pack_heartbeat(cf.NmtState.OPERATIONAL))
            self._last_heartbeat_sent = now

    def resend_mode(self) -> None:
        """Forget which mode was sent, so the next command sends RPDO2 again (after a fault reset)."""
        self._modes_sent.clear()
