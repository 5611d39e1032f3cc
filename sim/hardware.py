"""The emulated robot hardware on a CAN bus: drives, F/T sensor and imager around the needle plant.

Each node is a ``canopen.LocalNode`` built from its EDS file (``sim/eds``): the object dictionary,
the SDO server (identity, supported modes, rated values, PDO mapping, live process values) and the
NMT slave are the canopen library's. The process data themselves are packed with
:mod:`protocol.can_frames`, whose layout the tests check against the EDS PDO mapping.

One thread polls the bus. On every SYNC from the master the nodes answer at once with their TPDOs,
the values sampled at that SYNC, as cyclic-synchronous CiA 402 drives do. The plant advances by the
nominal SYNC period in fixed steps (lockstep, so a run is a function of its scenario and seed
whatever the scheduling jitter), the drives' servo loops running at the plant step, as soon as the
period's commands are in (the rotation drive's RPDO1, the last frame the master sends in a period);
if they never come, the next SYNC advances it first with the commands held. So the physics runs in
the period's slack, never between a SYNC and its answer: the answer's latency is bounded by the
frames' own handling (issue 10), and the commands are applied over the same intervals as before.
Heartbeats run on wall time. The image-based tip tracker publishes on the ``imaging`` Zenoh key at
its rate, each frame its latency after it was imaged (plant time).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum
from importlib import resources
from typing import Any, TypeVar

import can
import canopen
import numpy as np
from canopen.sdo.exceptions import SdoAbortedError
from pydantic import BaseModel, ConfigDict, Field

from protocol import can_frames as cf
from protocol.cia402 import (
    ABORT_CONNECTION_OPTION_INDEX,
    FAULT_REACTION_OPTION_INDEX,
    QUICK_STOP_DECELERATION_INDEX,
    AbortConnectionOption,
    DriveState,
    FaultReactionOption,
)
from protocol.errors import CanFrameError
from protocol.messages import ImagingTip, SimTruth, Vector3
from protocol.runtime import CollectorPacing
from sim import kernels
from sim.canhub import PassTimes
from sim.drives import ServoLoop
from sim.needle import NeedleTissue
from sim.nodes import HEARTBEAT_ERROR, Cia402Drive
from sim.scenario import Scenario
from sim.sensors import ForceTorqueSensor, TipTracker

logger = logging.getLogger(__name__)

#: Drive states in which a lost master needs no fault reaction: the drive is not powering motion.
_SAFE_DRIVE_STATES = (DriveState.SWITCH_ON_DISABLED, DriveState.FAULT, DriveState.NOT_READY_TO_SWITCH_ON)


class HardwareConfig(BaseModel):
    """Options of the emulated hardware (SI units); the physics is the scenario's."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    robot_id: str = Field("r1", pattern=r"^[A-Za-z0-9_-]{1,64}$")
    sync_period_s: float = Field(0.002, gt=0.0, le=0.1, description="the master's nominal SYNC period")
    scenario: Scenario = Scenario()


@dataclass
class HardwareCounters:
    syncs: int = 0
    bad_frames: int = 0
    imaging_published: int = 0
    late_advances: int = 0  # periods whose commands had not come by the next SYNC (advanced there)


@dataclass(frozen=True)
class RunDraw:
    """What the seed drew for this run (logged, and kept in the truth)."""

    bevel_angle_rad: float
    guide_offset_m: tuple[float, float]
    target_drift_dir_rad: float


def draw_run(scenario: Scenario) -> tuple[Scenario, RunDraw]:
    """The per-run plant of the evaluation protocol: randomised parameters, bevel angle, template offset."""
    sc = scenario.randomized()
    rng = np.random.default_rng([scenario.noise.seed, 0xD1CE])
    bevel = (math.radians(sc.tip.bevel_angle_deg) if sc.tip.bevel_angle_deg is not None
             else float(rng.uniform(-math.pi, math.pi)))
    sigma = sc.template.offset_mm * 1e-3
    offset = (float(rng.normal(0.0, sigma)), float(rng.normal(0.0, sigma))) if sigma > 0 else (0.0, 0.0)
    return sc, RunDraw(bevel, offset, float(rng.uniform(-math.pi, math.pi)))


def eds_path(name: str) -> str:
    """Path of a shipped EDS file (``cia402_drive.eds``, ``ft_sensor.eds``)."""
    return str(resources.files("sim") / "eds" / name)


#: The emulated drives' quick stop deceleration (0x6085) as they leave the factory; the device writes
#: its own at start (device.canbus.CanMaster.configure_drives)
FACTORY_RAIL_QUICK_STOP_M_S2 = 5.0
FACTORY_ROTATION_QUICK_STOP_RAD_S2 = 1000.0

#: The emulated nodes' serial numbers (0x1018:4): each its own, as on a robot, so that a swap shows
EMULATED_SERIALS = {cf.RAIL_NODE: 2_612_001, cf.ROTATION_NODE: 2_612_002, cf.FT_NODE: 2_612_003}

_Option = TypeVar("_Option", bound=IntEnum)


def _option(options: type[_Option], value: int) -> _Option:
    """An option code written by SDO, or the abort a drive answers one it does not know with (canopen
    does not hold a write to the EDS's limits)."""
    try:
        return options(value)
    except ValueError:
        raise SdoAbortedError(0x06090030) from None  # invalid value for parameter


_NMT_STATES = {0: cf.NmtState.BOOT_UP, 4: cf.NmtState.STOPPED, 5: cf.NmtState.OPERATIONAL,
               127: cf.NmtState.PRE_OPERATIONAL}


class EmulatedHardware:
    """Drives, F/T sensor and imager answering on ``bus``.

    Args:
        bus: Any python-can bus (the sim uses socketcand through its own hub; tests use ``virtual``).
        config: Hardware options and the scenario.
        publish_imaging: Called with each tip measurement (the CLI publishes it on Zenoh).
        forces_by_depth: Recorded (depth, F_w, M_w) that replace the tissue's axial model.
    """

    def __init__(self, bus: can.BusABC, config: HardwareConfig,
                 publish_imaging: Callable[[ImagingTip], None] | None = None,
                 forces_by_depth: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> None:
        self._bus = bus
        self.config = config
        sc, self.draw = draw_run(config.scenario)
        self.scenario = sc
        # The bevel is keyed to the rotation encoder's zero (a keyed needle holder); the needle starts
        # turned to a random angle, which the encoder reads.
        self.plant = NeedleTissue(sc, bevel_angle_rad=0.0, initial_phi_rad=self.draw.bevel_angle_rad,
                                  guide_offset_m=self.draw.guide_offset_m,
                                  target_drift_dir=self.draw.target_drift_dir_rad, forces_by_depth=forces_by_depth)
        self.substeps = max(1, round(config.sync_period_s / self.plant.dt))
        kernels.warm_up()  # compiled (or loaded from the cache) now, not at the first SYNC
        d = sc.drives
        self.rail_servo = ServoLoop(self.plant.m_rail, d.rail_max_force_n, cf.RAIL_RATED_FORCE_N,
                                    d.velocity_bandwidth_hz, quick_stop_decel=FACTORY_RAIL_QUICK_STOP_M_S2)
        self.rotation_servo = ServoLoop(d.rotation_inertia_kg_m2, d.rotation_max_torque_nm,
                                        cf.ROTATION_RATED_TORQUE_NM, d.velocity_bandwidth_hz,
                                        quick_stop_decel=FACTORY_ROTATION_QUICK_STOP_RAD_S2)
        self.ft = ForceTorqueSensor(sigma_n=sc.noise.ft_sigma_n, drift_n_per_min=sc.noise.ft_drift_n,
                                    seed=sc.noise.seed)
        self.tracker = TipTracker(rate_hz=sc.imaging.rate_hz, latency_s=sc.imaging.latency_ms * 1e-3,
                                  sigma_m=sc.noise.imaging_sigma_mm * 1e-3, seed=sc.noise.seed,
                                  jitter_s=sc.imaging.latency_jitter_ms * 1e-3,
                                  outlier_rate=sc.noise.imaging_outlier_rate,
                                  outlier_sigma_m=sc.noise.imaging_outlier_mm * 1e-3)
        self.rail = Cia402Drive(cf.RAIL_NODE, "rail")
        self.rotation = Cia402Drive(cf.ROTATION_NODE, "rotation")
        self.drives = {cf.RAIL_NODE: self.rail, cf.ROTATION_NODE: self.rotation}
        self.network = canopen.Network(bus)
        self.od: dict[int, canopen.LocalNode] = {}
        self._heartbeat_s: dict[int, float] = {}
        for node_id, eds in ((cf.RAIL_NODE, "cia402_drive.eds"), (cf.ROTATION_NODE, "cia402_drive.eds"),
                             (cf.FT_NODE, "ft_sensor.eds")):
            self.od[node_id] = self._make_node(node_id, eds_path(eds))
        self.od[cf.RAIL_NODE].sdo[0x6076].raw = round(cf.RAIL_RATED_FORCE_N * 1e3)  # mN (a linear axis)
        self.od[cf.ROTATION_NODE].sdo[0x6076].raw = round(cf.ROTATION_RATED_TORQUE_NM * 1e3)  # mN m
        self.od[cf.RAIL_NODE].sdo[QUICK_STOP_DECELERATION_INDEX].raw = round(
            cf.rail_m_to_counts(FACTORY_RAIL_QUICK_STOP_M_S2))
        self.od[cf.ROTATION_NODE].sdo[QUICK_STOP_DECELERATION_INDEX].raw = round(
            cf.rotation_rad_to_counts(FACTORY_ROTATION_QUICK_STOP_RAD_S2))
        for node_id, serial in EMULATED_SERIALS.items():
            self.od[node_id].sdo[cf.IDENTITY_INDEX][4].raw = serial
        #: what a reset restores (CiA 301): each node's stored objects as it left the factory
        self._factory_store = {n: {i: dict(subs) for i, subs in node.data_store.items()} for n, node in self.od.items()}
        self._publish_imaging = publish_imaging
        self._imaging_seq = 0
        self._last_master_heartbeat: float | None = None
        self._master_lost: set[int] = set()  # the drives that reacted to this silence of the master's
        self._next_heartbeat: dict[int, float] = {}
        self.counters = HardwareCounters()
        self._lock = threading.Lock()
        #: Injected faults by node (tests and benches): silent, garbage, fault, frozen.
        self.faults: dict[int, str] = {}
        self._frozen_frames: dict[int, list[tuple[int, bytes]]] = {}
        #: where the process's garbage collection runs (``pin-sim hardware`` sets it; None: Python's own)
        self.collector: CollectorPacing | None = None
        #: how long each period's physics took (the sim logs it on exit)
        self.advance_times = PassTimes()
        #: a SYNC has been answered and the plant not yet advanced over the period it opened
        self._period_open = False
        #: the F/T sample the next SYNC reports, drawn after the period's physics
        self._ft_sample: tuple[tuple[float, float, float], tuple[float, float, float], int] | None = None
        #: the time each SYNC's answer took (s; the sim logs its percentiles on exit, bench.loop_phases prints them)
        self.sync_answer_s: list[float] = []
        logger.info("scenario %s (seed %d): k_t %.4f N/mm2, F_b %.3f N, friction %.3f N/mm, bevel %.0f deg, "
                    "template offset (%.3f, %.3f) mm, %d modes, dt %.2f ms x %d per SYNC",
                    sc.name, sc.noise.seed, sc.tissue.stiffness_n_per_mm2, sc.tip.bevel_force_n, sc.friction.n_per_mm,
                    math.degrees(self.draw.bevel_angle_rad), *(v * 1e3 for v in self.draw.guide_offset_m),
                    sc.needle.modes, self.plant.dt * 1e3, self.substeps)

    # --- bus I/O ------------------------------------------------------------------------------

    def inject(self, node: int, fault: str) -> None:
        """Make ``node`` misbehave from the next SYNC on ("clear" ends it)."""
        with self._lock:
            if fault == "clear":
                self.faults.pop(node, None)
                self._frozen_frames.pop(node, None)
            else:
                self.faults[node] = fault
                if fault == "fault" and node in self.drives:
                    self.drives[node].fault(0x5530, "injected fault")
                    self._send(cf.emcy_id(node), (0x5530).to_bytes(2, "little") + bytes([1]) + bytes(5))
        logger.warning("injected %s on node %d", fault, node)

    def _node_of(self, can_id: int) -> int | None:
        for base in (cf.TPDO1_BASE, cf.TPDO2_BASE, cf.HEARTBEAT_BASE):
            if base < can_id <= base + 0x7F:
                return can_id - base
        return None

    def _send(self, can_id: int, data: bytes) -> None:
        node = self._node_of(can_id)
        fault = self.faults.get(node) if node is not None else None
        if fault == "silent":
            return
        if fault == "garbage" and can_id < cf.HEARTBEAT_BASE:
            data = bytes((can_id + i) & 0xFF for i in range(3))  # wrong length, wrong content
        if fault == "frozen" and can_id < cf.HEARTBEAT_BASE:
            frozen = self._frozen_frames.setdefault(node, [])
            if len(frozen) < 2:
                frozen.append((can_id, data))
            data = next((d for i, d in frozen if i == can_id), data)
        self._bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def _make_node(self, node_id: int, eds: str) -> canopen.LocalNode:
        node = canopen.LocalNode(node_id, eds)
        self.network.add_node(node)
        node.tpdo.read(from_od=True)
        # Heartbeats are sent by the poll loop at the period in 0x1017, not by python-can's cyclic
        # tasks: those would write the bus from a second thread.
        node.nmt.start_heartbeat = lambda ms, node_id=node_id: self._heartbeat_s.__setitem__(node_id, ms / 1e3)
        node.nmt.stop_heartbeat = lambda node_id=node_id: self._heartbeat_s.__setitem__(node_id, 0.0)
        node.nmt.update_heartbeat = lambda: None
        self._heartbeat_s[node_id] = node.object_dictionary[0x1017].default / 1e3
        node.add_read_callback(lambda index, subindex, od, node_id=node_id: self._read_live(node_id, index, subindex))
        node.add_write_callback(lambda index, subindex, od, data, node_id=node_id:
                                self._write_live(node_id, index, od, data))
        return node

    def nmt_state(self, node_id: int) -> cf.NmtState:
        return _NMT_STATES.get(self.od[node_id].nmt._state, cf.NmtState.STOPPED)  # noqa: SLF001

    def _axis(self, drive: Cia402Drive) -> tuple[ServoLoop, Callable[[float], float], Callable[[float], float]]:
        """A drive's servo loop and its position unit's conversions: SI to counts, counts to SI (also
        per second and per second squared)."""
        if drive is self.rail:
            return self.rail_servo, cf.rail_m_to_counts, cf.rail_counts_to_m
        return self.rotation_servo, cf.rotation_rad_to_counts, cf.rotation_counts_to_rad

    def _read_live(self, node_id: int, index: int, subindex: int) -> Any:
        """Process values read by SDO are the live ones."""
        st = self.plant.st
        drive = self.drives.get(node_id)
        if drive is not None:
            servo, to_counts, _to_si = self._axis(drive)
            live = {
                0x6040: drive.inputs.controlword, 0x6041: drive.statusword, 0x6060: drive.inputs.mode,
                0x6061: drive.inputs.mode, 0x6071: drive.inputs.target_torque_permille,
                0x60FF: drive.inputs.target_velocity_counts_s, 0x607A: drive.inputs.target_position_counts,
                0x6064: round(to_counts(st.s if drive is self.rail else st.phi)),
                0x606C: round(to_counts(st.v if drive is self.rail else st.omega)),
                0x6077: round(1000.0 * servo.effort / servo.rated_effort), 0x1001: 1 if drive.error_code else 0,
            }
            return live.get(index)
        return None

    def _write_live(self, node_id: int, index: int, od: Any, data: bytes) -> None:
        """SDO downloads from the master act on the drive as its RPDOs do."""
        value = od.decode_raw(data)
        if index == 0x1017:
            self._heartbeat_s[node_id] = value / 1e3
            return
        drive = self.drives.get(node_id)
        if drive is None:
            return
        if index == cf.CONSUMER_HEARTBEAT_INDEX:
            drive.watch(value)
        elif index == ABORT_CONNECTION_OPTION_INDEX:
            drive.on_master_lost = _option(AbortConnectionOption, value)
        elif index == cf.ERROR_BEHAVIOUR_INDEX:
            drive.on_comm_error = _option(cf.ErrorBehaviour, value)
        elif index == FAULT_REACTION_OPTION_INDEX:
            if value != FaultReactionOption.QUICK_STOP_RAMP:  # the emulated drive's only fault reaction
                raise SdoAbortedError(0x06090030)  # invalid value for parameter
        elif index == QUICK_STOP_DECELERATION_INDEX:
            if value < 1:  # a drive that cannot stop by itself
                raise SdoAbortedError(0x06090032)  # value of parameter written too low
            servo, _to_counts, to_si = self._axis(drive)
            servo.quick_stop_decel = to_si(value)
        elif index == 0x6060:
            drive.inputs.mode = value
        elif index == 0x6040:
            drive.apply_controlword(value)
            drive.inputs.controlword = value
        elif index == 0x60FF:
            drive.inputs.target_velocity_counts_s = value
        elif index == 0x6071:
            drive.inputs.target_torque_permille = value

    def boot(self) -> None:
        """Power-on: every node sends its boot-up message and enters PRE-OPERATIONAL (CiA 301)."""
        for node in self.od.values():
            node.nmt.send_command(0x81)
            node.nmt.send_command(0x80)

    def run(self, stop: threading.Event) -> None:
        """Serve the bus until ``stop`` is set, polling it (a bus the nodes are not attached to, e.g. a
        remote hub or python-can's ``virtual``; on the sim's own hub they are attached: ``CanHub.attach``)."""
        self.boot()
        while not stop.is_set():
            msg = self._bus.recv(timeout=0.01)
            now = time.monotonic()
            if msg is not None and not msg.is_error_frame:
                try:
                    self.handle(msg.arbitration_id, bytes(msg.data), now)
                except CanFrameError as exc:
                    self.count_bad_frame(msg.arbitration_id, exc)
            self.tick_timers(now)

    def count_bad_frame(self, can_id: int, exc: BaseException) -> None:
        """A frame the nodes could not take: counted, logged, dropped (the nodes carry on)."""
        self.counters.bad_frames += 1
        logger.warning("dropped bad frame 0x%03x: %s", can_id, exc)

    def tick_timers(self, now: float) -> None:
        """The nodes' heartbeats, and the drives' watch on the master's heartbeat (wall time)."""
        for node_id, period in self._heartbeat_s.items():
            if period > 0 and now >= self._next_heartbeat.get(node_id, 0.0):
                self._next_heartbeat[node_id] = now + period
                self._send(cf.heartbeat_id(node_id), cf.pack_heartbeat(self.nmt_state(node_id)))
        if self._last_master_heartbeat is None:  # a consumer watches from the first heartbeat it hears
            return
        silent = now - self._last_master_heartbeat
        for node, drive in self.drives.items():
            if (drive.watched_node != cf.MASTER_NODE or silent <= drive.master_timeout_s or node in self._master_lost
                    or drive.state in _SAFE_DRIVE_STATES):
                continue
            self._master_lost.add(node)  # once per silence: the master's next heartbeat re-arms the watch
            logger.warning("drive %s: master heartbeat lost for %.0f ms: %s", drive.name, silent * 1e3,
                           drive.on_master_lost.name)
            drive.master_lost("heartbeat consumer timeout")
            self._send(cf.emcy_id(drive.node_id), HEARTBEAT_ERROR.to_bytes(2, "little") + bytes(6))
            self._after_comm_error(node, drive)

    def _after_comm_error(self, node: int, drive: Cia402Drive) -> None:
        """The NMT state 0x1029:1 names for a communication error: PRE-OPERATIONAL (from OPERATIONAL
        only) or STOPPED; either way the drive takes no more RPDOs and sends no TPDOs until a master's
        NMT start, and keeps its object dictionary."""
        if drive.on_comm_error is cf.ErrorBehaviour.PRE_OPERATIONAL and self.nmt_state(node) is cf.NmtState.OPERATIONAL:
            self.od[node].nmt.send_command(cf.NmtCommand.PRE_OPERATIONAL)
        elif drive.on_comm_error is cf.ErrorBehaviour.STOPPED:
            self.od[node].nmt.send_command(cf.NmtCommand.STOP)
        else:
            return
        logger.warning("drive %s: error behaviour %s: NMT %s", drive.name, drive.on_comm_error.name,
                       self.nmt_state(node).name)

    def handle(self, can_id: int, data: bytes, now: float) -> None:
        """Handle one frame from the bus."""
        if can_id == cf.NMT_ID:
            command, node = cf.unpack_nmt(data)
            try:
                self.network.notify(can_id, bytearray(data), now)
            except Exception as exc:  # noqa: BLE001 - as for SDO: a library fault must not stop the nodes
                raise CanFrameError(f"NMT frame rejected: {type(exc).__name__}: {exc}") from exc
            self._after_nmt(command, node)
        elif can_id == cf.SYNC_ID:
            self._on_sync(cf.unpack_sync(data))
        elif can_id == cf.heartbeat_id(cf.MASTER_NODE):
            cf.unpack_heartbeat(data)
            self._last_master_heartbeat = now
            self._master_lost.clear()
        elif 0x600 < can_id <= 0x67F:  # SDO requests: the canopen SDO servers answer
            node = can_id - 0x600
            if node in self.od and self.nmt_state(node) is cf.NmtState.STOPPED:
                return  # CiA 301: a STOPPED node serves NMT and its heartbeat only
            try:
                self.network.notify(can_id, bytearray(data), now)
            except Exception as exc:  # noqa: BLE001 - the SOUP's own faults on malformed requests (found by fuzzing)
                raise CanFrameError(f"SDO request 0x{can_id:03x} rejected: {type(exc).__name__}: {exc}") from exc
        else:
            for node, drive in self.drives.items():
                if self.nmt_state(node) is not cf.NmtState.OPERATIONAL:
                    continue
                if can_id == cf.rpdo1_id(node):
                    cmd = cf.unpack_drive_rpdo1(data)
                    drive.inputs.target_velocity_counts_s = cmd.target_velocity_counts_s
                    drive.inputs.target_torque_permille = cmd.target_torque_permille
                    drive.apply_controlword(cmd.controlword)
                    drive.inputs.controlword = cmd.controlword
                elif can_id == cf.rpdo2_id(node):
                    sp = cf.unpack_drive_rpdo2(data)
                    drive.inputs.target_position_counts = sp.target_position_counts
                    drive.inputs.mode = sp.mode
            if can_id == cf.rpdo1_id(cf.ROTATION_NODE) and self._period_open:
                self._close_period()  # the period's commands are in: run its physics now

    def _after_nmt(self, command: cf.NmtCommand, node: int) -> None:
        targets = list(self.od) if node == 0 else [node] if node in self.od else []
        for n in targets:
            if command in (cf.NmtCommand.RESET_NODE, cf.NmtCommand.STOP) and n in self.drives:
                self.drives[n].apply_controlword(0)  # the drive leaves OPERATION ENABLED
            if command in (cf.NmtCommand.RESET_NODE, cf.NmtCommand.RESET_COMMUNICATION):
                self._factory_reset(n, application=command is cf.NmtCommand.RESET_NODE)
                self.od[n].nmt.send_command(0x81)  # boot-up message, then PRE-OPERATIONAL
                self.od[n].nmt.send_command(0x80)
        logger.info("NMT %s for node(s) %s", command.name, targets)

    def _factory_reset(self, node: int, *, application: bool) -> None:
        """A reset's object dictionary (CiA 301): the communication area (0x1000-0x1FFF) as the node left
        the factory, and with a node reset the application area too; the drive's settings with them (its
        watch on the master, its error behaviour; its abort connection option and quick stop ramp)."""
        def reset(index: int) -> bool:
            return application or index < 0x2000

        store = self.od[node].data_store
        for index in [i for i in store if reset(i)]:
            del store[index]
        store.update({i: dict(subs) for i, subs in self._factory_store[node].items() if reset(i)})
        self._heartbeat_s[node] = self.od[node].object_dictionary[0x1017].default / 1e3
        drive = self.drives.get(node)
        if drive is None:
            return
        drive.watch(0)
        drive.on_comm_error = cf.ErrorBehaviour.PRE_OPERATIONAL
        if application:
            drive.on_master_lost = AbortConnectionOption.FAULT
            self._axis(drive)[0].quick_stop_decel = (FACTORY_RAIL_QUICK_STOP_M_S2 if drive is self.rail
                                                     else FACTORY_ROTATION_QUICK_STOP_RAD_S2)

    # --- the synchronous cycle ----------------------------------------------------------------

    def advance(self) -> None:
        """Advance the plant by one SYNC period with the drives' current commands."""
        plant, rail, rot = self.plant, self.rail, self.rotation
        v_rail = cf.rail_counts_to_m(rail.inputs.target_velocity_counts_s)
        v_rot = cf.rotation_counts_to_rad(rot.inputs.target_velocity_counts_s)
        with self._lock:
            for _ in range(self.substeps):
                st = plant.st
                force = self.rail_servo.effort_for(rail, v_rail, st.v, plant.dt)
                torque = self.rotation_servo.effort_for(rot, v_rot, st.omega, plant.dt)
                plant.step(force_u_n=force, torque_u_nm=torque)

    def _close_period(self) -> None:
        """Advance the plant over the period the last SYNC opened, then let the imager sample it."""
        self._period_open = False
        t0 = time.perf_counter()
        self.advance()
        self.advance_times.record(time.perf_counter() - t0)
        st, out = self.plant.st, self.plant.outputs
        # the F/T sample the coming SYNC reports, drawn now: the answer to a SYNC is only packing
        self._ft_sample = self.ft.measure(out.base_force_body_n, out.base_torque_body_nm, self.config.sync_period_s)
        self._imaging(st.time_s, out.tip_m)
        if self.collector is not None:
            self.collector.maybe_collect()  # in the period's slack, after its physics

    def _on_sync(self, counter: int) -> None:
        if self._period_open:  # the master's commands never came: the drives held the last ones
            self.counters.late_advances += 1
            self._close_period()
        t0 = time.perf_counter()
        self._answer_sync(counter)
        self.sync_answer_s.append(time.perf_counter() - t0)
        if len(self.sync_answer_s) > 100_000:
            del self.sync_answer_s[:50_000]
        self._period_open = True

    def _answer_sync(self, counter: int) -> None:
        """The nodes' TPDOs with the values sampled at this SYNC."""
        self.counters.syncs += 1
        st, out = self.plant.st, self.plant.outputs
        for drive, servo, pos, vel in (
            (self.rail, self.rail_servo, cf.rail_m_to_counts(st.s), cf.rail_m_to_counts(st.v)),
            (self.rotation, self.rotation_servo, cf.rotation_rad_to_counts(st.phi),
             cf.rotation_rad_to_counts(st.omega)),
        ):
            if self.nmt_state(drive.node_id) is not cf.NmtState.OPERATIONAL:
                continue
            self._send(cf.tpdo1_id(drive.node_id),
                       cf.pack_drive_tpdo1(drive.statusword, pos, 1000.0 * servo.effort / servo.rated_effort))
            self._send(cf.tpdo2_id(drive.node_id), cf.pack_drive_tpdo2(vel, drive.inputs.mode, counter))
        sample, self._ft_sample = self._ft_sample, None
        if self.nmt_state(cf.FT_NODE) is cf.NmtState.OPERATIONAL:
            force, torque, status = sample or self.ft.measure(out.base_force_body_n, out.base_torque_body_nm,
                                                              self.config.sync_period_s)
            if self.faults.get(cf.FT_NODE) == "fault":
                status |= cf.FT_STATUS_FAULT
            self._send(cf.tpdo1_id(cf.FT_NODE), cf.pack_ft_tpdo(force, cf.FT_FORCE_N_PER_COUNT, status, counter))
            self._send(cf.tpdo2_id(cf.FT_NODE), cf.pack_ft_tpdo(torque, cf.FT_TORQUE_NM_PER_COUNT, status, counter))

    def _imaging(self, now_s: float, tip_m: tuple[float, float, float]) -> None:
        if self._publish_imaging is None:
            return
        self.tracker.sample(now_s, tip_m, self.plant.target_m(self.scenario.target.depth_mm * 1e-3))
        fixes = self.tracker.due(now_s)
        if not fixes:
            return
        slip = self.scenario.imaging.slip_at_m(self.plant.st.s)
        for fix in fixes:
            x, y, z = fix.tip_m
            x += slip  # a registration that slipped moves every fix, whatever the tip does
            t_ns = time.time_ns()
            # what a tracker knows: when it believes its frame was captured (its own clock, its calibrated
            # latency: not the frame's jitter) and where it saw the tip; never its true noise, and never the
            # target (that comes with the station's insert)
            msg = ImagingTip(
                robot_id=self.config.robot_id, seq=self._imaging_seq, t_ns=t_ns,
                captured_t_ns=max(0, t_ns - round(self.tracker.latency_s * 1e9)),
                position_m=Vector3(x=x, y=y, z=z),
            )
            self._imaging_seq += 1
            self.counters.imaging_published += 1
            self._publish_imaging(msg)

    def truth(self) -> dict[str, float]:
        """The plant's true state, for the sim's own log (never sent to the device)."""
        with self._lock:
            out, st = self.plant.outputs, self.plant.st
            tx, ty, tz = self.plant.target_m(self.scenario.target.depth_mm * 1e-3)
            return {"depth_m": out.insertion_depth_m, "rail_m": st.s, "tip_x_m": out.tip_m[0], "tip_y_m": out.tip_m[1],
                    "tip_z_m": out.tip_m[2], "heading_x": out.heading[0], "heading_y": out.heading[1],
                    "phi_rad": math.remainder(st.phi, 2 * math.pi), "rail_speed_m_s": st.v,
                    "target_x_m": tx, "target_y_m": ty, "target_z_m": tz, "sim_time_s": st.time_s,
                    "seed": self.scenario.noise.seed}

    def truth_message(self, seq: int) -> SimTruth:
        """:meth:`truth` as the sim-only message on ``pin/<robot>/sim_truth`` (for recording and tests)."""
        t = self.truth()
        return SimTruth(robot_id=self.config.robot_id, seq=seq, t_ns=time.time_ns(), sim_time_s=t["sim_time_s"],
                        tip_m=Vector3(x=t["tip_x_m"], y=t["tip_y_m"], z=t["tip_z_m"]),
                        heading=(t["heading_x"], t["heading_y"]),
                        target_m=Vector3(x=t["target_x_m"], y=t["target_y_m"], z=t["target_z_m"]),
                        rail_m=t["rail_m"], rail_speed_m_s=t["rail_speed_m_s"], phi_rad=t["phi_rad"],
                        seed=int(t["seed"]))
