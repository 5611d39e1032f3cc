"""The device configuration: typed, validated at start, loaded from TOML.

Every field has a safe default for the simulated robot, so a config file names only what it changes
(see ``device/configs/robot.toml`` for the real robot). An unknown or out-of-range field fails at
start with the field's dotted name.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from device.errors import ConfigError
from protocol import settings
from protocol.messages import ReasonCode


class _Section(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class CanConfig(_Section):
    """How the device reaches the drives and the F/T sensor (any python-can interface)."""

    interface: str = Field("socketcand", description="socketcand (sim), socketcan (robot), virtual (tests)")
    channel: str = "pin0"
    host: str | None = Field("127.0.0.1", description="socketcand only")
    port: int | None = Field(29536, ge=1, le=65535, description="socketcand only")
    bitrate: int | None = Field(None, ge=10_000, le=1_000_000)
    node_start_timeout_s: float = Field(5.0, gt=0.0, le=60.0, description="wait for every node's heartbeat")
    pdo_deadline_fraction: float = Field(
        0.6, gt=0.05, lt=1.0, description="wait for TPDOs at most this fraction of a period after SYNC"
    )
    heartbeat_period_s: float = Field(0.1, gt=0.0, le=1.0, description="the device's own heartbeat")

    def bus_kwargs(self) -> dict[str, Any]:
        kwargs: dict[str, Any] = {"interface": self.interface, "channel": self.channel}
        if self.interface == "socketcand":
            kwargs.update(host=self.host, port=self.port, tcp_tune=True)
        if self.bitrate is not None:
            kwargs["bitrate"] = self.bitrate
        return kwargs


class LoopConfig(_Section):
    period_s: float = Field(0.002, ge=0.0005, le=0.05, description="control period (SYNC period)")
    max_missed_cycles: int = Field(3, ge=1, le=100, description="consecutive incomplete CAN cycles before FAULT")
    arm_timeout_s: float = Field(1.0, gt=0.0, le=10.0)
    realtime_priority: int | None = Field(
        20, ge=1, le=99, description="SCHED_FIFO priority of the control thread (None: normal scheduling)")


class PidConfig(_Section):
    """The skeleton's steering controller: lateral error -> bevel direction, depth error -> speed."""

    lookahead_m: float = Field(0.01, ge=0.0, le=0.1, description="weight of the tip heading (derivative)")
    integral_per_m: float = Field(0.0, ge=0.0, le=1000.0)
    deadband_m: float = Field(2e-5, ge=0.0, le=1e-3, description="below it the needle spins to go straight")
    spin_rad_s: float = Field(12.566, ge=0.0, le=100.0, description="spin rate inside the deadband")
    phi_gain_per_s: float = Field(25.0, gt=0.0, le=1000.0)
    depth_gain_per_s: float = Field(5.0, gt=0.0, le=100.0)
    min_speed_m_s: float = Field(5e-4, gt=0.0, le=0.01)
    depth_tolerance_m: float = Field(1e-5, gt=0.0, le=1e-3)


class LimitsConfig(_Section):
    max_depth_m: float = Field(0.12, gt=0.0, le=0.2)
    max_insertion_speed_m_s: float = Field(0.01, gt=0.0, le=0.05, description="robots run 1-10 mm/s")
    max_rotation_speed_rad_s: float = Field(12.566, gt=0.0, le=63.0, description="2 rev/s")
    max_axial_force_n: float = Field(10.0, gt=0.0, le=20.0)


class SafetyConfig(_Section):
    """Watchdogs and the safe action per cause (see device/supervisor.py and the README's safety section)."""

    on_monitor_lost: Literal["hold", "abort", "ignore"] = Field(
        "hold", description="when the last monitoring station's liveliness token goes away")
    require_monitor: bool = Field(True, description="refuse arm and insert while no monitor is connected")
    retract_on: tuple[str, ...] = Field(
        (), description="reason codes whose safe action is stop-and-retract instead of stop-and-hold")
    retract_speed_m_s: float = Field(0.001, gt=0.0, le=0.005)
    retract_to_m: float = Field(0.0005, ge=0.0, le=0.01, description="retraction ends at this depth")
    node_heartbeat_timeout_s: float = Field(0.35, gt=0.0, le=5.0, description="a node silent this long: FAULT")
    max_overrun_streak: int = Field(10, ge=1, le=10_000, description="consecutive late periods before FAULT")
    max_lateral_m: float = Field(0.005, gt=0.0, le=0.05, description="tip off the line by more: FAULT")
    max_bending_force_n: float = Field(1.0, gt=0.0, le=20.0, description="lateral force at the needle base")
    overspeed_factor: float = Field(1.5, ge=1.0, le=5.0, description="measured speed over the limit by this ...")
    overspeed_s: float = Field(0.05, ge=0.0, le=1.0, description="... for this long: a runaway (puncture jolts pass)")

    @model_validator(mode="after")
    def _codes(self) -> SafetyConfig:
        unknown = [c for c in self.retract_on if c not in ReasonCode.__members__]
        if unknown:
            raise ValueError(f"safety.retract_on: unknown reason codes {unknown}")
        return self


class ZenohConfig(_Section):
    imaging_max_age_s: float = Field(0.5, gt=0.0, le=10.0, description="older tip measurements are not used")


class DeviceConfig(_Section):
    robot_id: str = Field("r1", pattern=r"^[A-Za-z0-9_-]{1,64}$")
    controller: Literal["pid", "open-loop", "flip", "duty-cycle"] = "pid"
    can: CanConfig = CanConfig()
    loop: LoopConfig = LoopConfig()
    pid: PidConfig = PidConfig()
    limits: LimitsConfig = LimitsConfig()
    safety: SafetyConfig = SafetyConfig()
    zenoh: ZenohConfig = ZenohConfig()

    @model_validator(mode="after")
    def _deadline_fits(self) -> DeviceConfig:
        if self.pid.spin_rad_s > self.limits.max_rotation_speed_rad_s:
            raise ValueError("pid.spin_rad_s exceeds limits.max_rotation_speed_rad_s")
        return self


def load_config(path: Path | None = None, overrides: dict[str, Any] | None = None) -> DeviceConfig:
    """Load a device config from TOML, apply dotted overrides (``{"can.port": 1234}``), validate.

    Raises:
        ConfigError: If the file is unreadable or any field is unknown or out of range; the message
            names the field.
    """
    try:
        data = settings.read_toml_file(path) if path is not None else {}
        settings.apply_overrides(data, overrides)
        return settings.validate(DeviceConfig, data, what=f"device config{f' {path}' if path else ''}")
    except settings.SettingsError as exc:
        raise ConfigError(str(exc)) from exc
