"""The emulated robot hardware on a CAN bus: drives, F/T sensor, the plant behind them, an imager.

One thread polls the bus. On every SYNC from the master it steps the plant by the nominal SYNC period
(lockstep, so a run is deterministic for a seed whatever the scheduling jitter) and answers with the
nodes' TPDOs, as cyclic-synchronous CiA 402 drives do. Heartbeats run on wall time. The image-based
tip tracker publishes on the ``imaging`` Zenoh key every ``imaging_every`` SYNCs.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import can
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from protocol import can_frames as cf
from protocol.cia402 import DriveState
from protocol.errors import CanFrameError
from protocol.messages import ImagingTip, Vector3
from sim.nodes import HEARTBEAT_ERROR, Cia402Drive
from sim.plant import Loads, NeedlePlant, PlantParams

logger = logging.getLogger(__name__)

#: Drive states in which a lost master needs no fault reaction: the drive is not powering motion.
_SAFE_DRIVE_STATES = (DriveState.SWITCH_ON_DISABLED, DriveState.FAULT, DriveState.NOT_READY_TO_SWITCH_ON)


class HardwareConfig(BaseModel):
    """Options of the emulated hardware (SI units)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    robot_id: str = Field("r1", pattern=r"^[A-Za-z0-9_-]{1,64}$")
    sync_period_s: float = Field(0.002, gt=0.0, le=0.1, description="the master's nominal SYNC period")
    heartbeat_period_s: float = Field(0.1, gt=0.0, le=10.0)
    heartbeat_consumer_s: float = Field(0.5, gt=0.0, le=10.0, description="master silent this long: drives fault")
    ft_noise_n: float = Field(0.004, ge=0.0, description="1-sigma F/T force noise")
    ft_torque_noise_nm: float = Field(2e-5, ge=0.0)
    imaging_rate_hz: float = Field(50.0, ge=0.0, le=1000.0, description="0 turns the tip tracker off")
    imaging_sigma_m: float = Field(2e-5, ge=0.0, description="paper scenario: 0.02 mm")
    seed: int = 0
    plant: PlantParams = PlantParams()


@dataclass
class HardwareCounters:
    syncs: int = 0
    bad_frames: int = 0
    imaging_published: int = 0


class EmulatedHardware:
    """Drives, F/T sensor and imager answering on ``bus``.

    Args:
        bus: Any python-can bus (the sim uses socketcand through its own hub).
        config: Hardware options.
        publish_imaging: Called with each tip measurement (the CLI publishes it on Zenoh).
    """

    def __init__(self, bus: can.BusABC, config: HardwareConfig,
                 publish_imaging: Callable[[ImagingTip], None] | None = None) -> None:
        self._bus = bus
        self.config = config
        self.plant = NeedlePlant(config.plant, seed=config.seed)
        self._rng = np.random.default_rng(config.seed + 1)
        self.rail = Cia402Drive(cf.RAIL_NODE, "rail", heartbeat_consumer_s=config.heartbeat_consumer_s)
        self.rotation = Cia402Drive(cf.ROTATION_NODE, "rotation", heartbeat_consumer_s=config.heartbeat_consumer_s)
        self.drives = {cf.RAIL_NODE: self.rail, cf.ROTATION_NODE: self.rotation}
        self.ft_nmt = cf.NmtState.PRE_OPERATIONAL
        self._publish_imaging = publish_imaging
        self._imaging_every = (
            max(1, round(1.0 / (config.imaging_rate_hz * config.sync_period_s))) if config.imaging_rate_hz > 0 else 0
        )
        self._imaging_seq = 0
        self._ft_counter = 0
        self._loads = self.plant.step(config.sync_period_s, velocity_cmd_m_s=0.0, omega_cmd_rad_s=0.0,
                                      rail_enabled=False, rotation_enabled=False)
        self._last_master_heartbeat: float | None = None
        self._next_heartbeat = 0.0
        self.counters = HardwareCounters()
        self._lock = threading.Lock()

    # --- bus I/O ------------------------------------------------------------------------------

    def _send(self, can_id: int, data: bytes) -> None:
        self._bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def boot(self) -> None:
        """Send the boot-up heartbeat of every node (CiA 301: state 0 after power-on)."""
        for node in (cf.RAIL_NODE, cf.ROTATION_NODE, cf.FT_NODE):
            self._send(cf.heartbeat_id(node), cf.pack_heartbeat(cf.NmtState.BOOT_UP))

    def run(self, stop: threading.Event) -> None:
        """Serve the bus until ``stop`` is set."""
        self.boot()
        while not stop.is_set():
            msg = self._bus.recv(timeout=0.01)
            now = time.monotonic()
            if msg is not None and not msg.is_error_frame:
                try:
                    self.handle(msg.arbitration_id, bytes(msg.data), now)
                except CanFrameError as exc:
                    self.counters.bad_frames += 1
                    logger.warning("dropped bad frame 0x%03x: %s", msg.arbitration_id, exc)
            self._tick_timers(now)

    def _tick_timers(self, now: float) -> None:
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + self.config.heartbeat_period_s
            for node, drive in self.drives.items():
                self._send(cf.heartbeat_id(node), cf.pack_heartbeat(drive.nmt))
            self._send(cf.heartbeat_id(cf.FT_NODE), cf.pack_heartbeat(self.ft_nmt))
        if self._last_master_heartbeat is not None:
            silent = now - self._last_master_heartbeat
            for drive in self.drives.values():
                if silent > drive.heartbeat_consumer_s and drive.state not in _SAFE_DRIVE_STATES:
                    logger.warning("drive %s: master heartbeat lost for %.0f ms: fault stop", drive.name, silent * 1e3)
                    drive.fault(HEARTBEAT_ERROR, "heartbeat consumer timeout")
                    self._send(cf.emcy_id(drive.node_id), HEARTBEAT_ERROR.to_bytes(2, "little") + bytes(6))

    def handle(self, can_id: int, data: bytes, now: float) -> None:
        """Handle one frame from the bus."""
        if can_id == cf.NMT_ID:
            command, node = cf.unpack_nmt(data)
            self._nmt(command, node)
        elif can_id == cf.SYNC_ID:
            counter = cf.unpack_sync(data)
            self._on_sync(counter)
        elif can_id == cf.heartbeat_id(cf.MASTER_NODE):
            cf.unpack_heartbeat(data)
            self._last_master_heartbeat = now
        else:
            for node, drive in self.drives.items():
                if drive.nmt is not cf.NmtState.OPERATIONAL:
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

    def _nmt(self, command: cf.NmtCommand, node: int) -> None:
        targets = [cf.RAIL_NODE, cf.ROTATION_NODE, cf.FT_NODE] if node == 0 else [node]
        new = {
            cf.NmtCommand.START: cf.NmtState.OPERATIONAL,
            cf.NmtCommand.STOP: cf.NmtState.STOPPED,
            cf.NmtCommand.PRE_OPERATIONAL: cf.NmtState.PRE_OPERATIONAL,
            cf.NmtCommand.RESET_NODE: cf.NmtState.PRE_OPERATIONAL,
            cf.NmtCommand.RESET_COMMUNICATION: cf.NmtState.PRE_OPERATIONAL,
        }[command]
        for n in targets:
            if n in self.drives:
                self.drives[n].nmt = new
                if command in (cf.NmtCommand.RESET_NODE, cf.NmtCommand.STOP):
                    self.drives[n].apply_controlword(0)
            elif n == cf.FT_NODE:
                self.ft_nmt = new
            if command in (cf.NmtCommand.RESET_NODE, cf.NmtCommand.RESET_COMMUNICATION):
                self._send(cf.heartbeat_id(n), cf.pack_heartbeat(cf.NmtState.BOOT_UP))
        logger.info("NMT %s for node(s) %s", command.name, targets)

    # --- the synchronous cycle ----------------------------------------------------------------

    def _on_sync(self, counter: int) -> None:
        dt = self.config.sync_period_s
        rail, rot = self.rail, self.rotation
        with self._lock:
            self._loads = self.plant.step(
                dt,
                velocity_cmd_m_s=cf.rail_counts_to_m(rail.inputs.target_velocity_counts_s),
                omega_cmd_rad_s=cf.rotation_counts_to_rad(rot.inputs.target_velocity_counts_s),
                rail_enabled=rail.enabled,
                rotation_enabled=rot.enabled,
            )
        self.counters.syncs += 1
        s, loads = self.plant.state, self._loads
        for drive, pos, vel, effort, rated in (
            (rail, cf.rail_m_to_counts(s.depth_m), cf.rail_m_to_counts(s.velocity_m_s), loads.rail_force_n,
             cf.RAIL_RATED_FORCE_N),
            (rot, cf.rotation_rad_to_counts(s.phi_rad), cf.rotation_rad_to_counts(s.omega_rad_s),
             loads.rotation_torque_nm, cf.ROTATION_RATED_TORQUE_NM),
        ):
            if drive.nmt is not cf.NmtState.OPERATIONAL:
                continue
            self._send(cf.tpdo1_id(drive.node_id), cf.pack_drive_tpdo1(drive.statusword, pos, 1000.0 * effort / rated))
            self._send(cf.tpdo2_id(drive.node_id), cf.pack_drive_tpdo2(vel, drive.inputs.mode, counter))
        if self.ft_nmt is cf.NmtState.OPERATIONAL:
            self._send_ft(loads, counter)
        if self._imaging_every and self.counters.syncs % self._imaging_every == 0:
            self._imaging()

    def _send_ft(self, loads: Loads, counter: int) -> None:
        cfg = self.config
        lever = self.plant.lever_arm_m
        fx, fy = loads.lateral_force_n
        force = (fx, fy, -loads.axial_resistance_n)
        torque = (-fy * lever, fx * lever, -loads.resist_torque_nm)
        noise_f = self._rng.normal(0.0, cfg.ft_noise_n, 3) if cfg.ft_noise_n > 0 else np.zeros(3)
        noise_t = self._rng.normal(0.0, cfg.ft_torque_noise_nm, 3) if cfg.ft_torque_noise_nm > 0 else np.zeros(3)
        f = tuple(float(v + n) for v, n in zip(force, noise_f, strict=True))
        t = tuple(float(v + n) for v, n in zip(torque, noise_t, strict=True))
        self._send(cf.tpdo1_id(cf.FT_NODE), cf.pack_ft_tpdo(f, cf.FT_FORCE_N_PER_COUNT, 0, counter))
        self._send(cf.tpdo2_id(cf.FT_NODE), cf.pack_ft_tpdo(t, cf.FT_TORQUE_NM_PER_COUNT, 0, counter))

    def _imaging(self) -> None:
        if self._publish_imaging is None:
            return
        s, sigma = self.plant.state, self.config.imaging_sigma_m
        noise = self._rng.normal(0.0, sigma, 3) if sigma > 0 else np.zeros(3)
        msg = ImagingTip(
            robot_id=self.config.robot_id,
            seq=self._imaging_seq,
            t_ns=time.time_ns(),
            position_m=Vector3(x=s.tip_x_m + noise[0], y=s.tip_y_m + noise[1], z=max(s.depth_m, 0.0) + noise[2]),
            sigma_m=sigma,
            latency_s=0.0,
        )
        self._imaging_seq += 1
        self.counters.imaging_published += 1
        self._publish_imaging(msg)

    def truth(self) -> dict[str, float]:
        """The plant's true state, for the sim's own log (never sent to the device)."""
        with self._lock:
            s = self.plant.state
            return {"depth_m": s.depth_m, "tip_x_m": s.tip_x_m, "tip_y_m": s.tip_y_m,
                    "phi_rad": math.remainder(s.phi_rad, 2 * math.pi)}

