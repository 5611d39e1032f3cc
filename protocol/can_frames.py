"""The CAN frame layout shared by the device and the hardware (emulated or real).

CANopen (CiA 301) communication objects with the pre-defined connection set, and CiA 402 process data
for the two drives. All payloads are little-endian and packed with :mod:`struct`; this module knows
nothing of python-can (callers wrap ``(can_id, data)`` in their bus's message type).

=========  =======  ============================================================================
COB-ID     dir      payload
=========  =======  ============================================================================
0x000      dev->    NMT: command specifier u8, node id u8 (0 = all)
0x080      dev->    SYNC: counter u8 (1..240)
0x080+n    ->dev    EMCY: error code u16, error register u8, 5 manufacturer bytes
0x180+n    ->dev    drive TPDO1: statusword u16, position actual i32, torque actual i16
0x280+n    ->dev    drive TPDO2: velocity actual i32, mode display i8, SYNC counter u8, 2 pad
0x200+n    dev->    drive RPDO1: controlword u16, target torque i16, target velocity i32
0x300+n    dev->    drive RPDO2: target position i32, mode of operation i8, 3 pad
0x183      ->dev    F/T TPDO1: fx, fy, fz i16 (1 mN), status u8, SYNC counter u8
0x283      ->dev    F/T TPDO2: tx, ty, tz i16 (10 uN m), status u8, SYNC counter u8
0x600+n    dev->    SDO request (expedited only): command u8, index u16, sub-index u8, data 4 bytes
0x580+n    ->dev    SDO response: command u8, index u16, sub-index u8, data or abort code u32
0x700+n    both     heartbeat: NMT state u8
=========  =======  ============================================================================

Drive units (the drives' factor group): rail 0.1 um per count, rotation 2^16 counts per revolution,
velocities in counts/s, torque in per mille of the rated force/torque below.

What one SYNC period puts on the bus (:data:`SYNC_ANSWER`, :data:`PERIOD_COMMANDS`) and how long
that takes at a bit rate in the worst case (:func:`bus_time`): the device refuses a period its
robot's bus cannot carry (``device.config``), and ``bench.bus_load`` prints the table.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntEnum

from protocol.errors import CanFrameError

# Node ids on the bus.
RAIL_NODE = 1
ROTATION_NODE = 2
FT_NODE = 3
MASTER_NODE = 0x7F
DRIVE_NODES = (RAIL_NODE, ROTATION_NODE)

# Function codes of the pre-defined connection set.
NMT_ID = 0x000
SYNC_ID = 0x080
EMCY_BASE = 0x080
TPDO1_BASE = 0x180
RPDO1_BASE = 0x200
TPDO2_BASE = 0x280
RPDO2_BASE = 0x300
SDO_RESPONSE_BASE = 0x580
SDO_REQUEST_BASE = 0x600
HEARTBEAT_BASE = 0x700

# Scaling of drive units.
RAIL_COUNTS_PER_M = 10_000_000.0
ROTATION_COUNTS_PER_RAD = 65536.0 / (2.0 * math.pi)
RAIL_RATED_FORCE_N = 20.0
ROTATION_RATED_TORQUE_NM = 0.05
FT_FORCE_N_PER_COUNT = 1e-3
FT_TORQUE_NM_PER_COUNT = 1e-5

# F/T status bits.
FT_STATUS_SATURATED = 0x01
FT_STATUS_FAULT = 0x02

_I16 = (-32768, 32767)
_I32 = (-(2**31), 2**31 - 1)


class NmtCommand(IntEnum):
    START = 0x01
    STOP = 0x02
    PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(IntEnum):
    BOOT_UP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


def tpdo1_id(node: int) -> int:
    return TPDO1_BASE + node


def tpdo2_id(node: int) -> int:
    return TPDO2_BASE + node


def rpdo1_id(node: int) -> int:
    return RPDO1_BASE + node


def rpdo2_id(node: int) -> int:
    return RPDO2_BASE + node


def heartbeat_id(node: int) -> int:
    return HEARTBEAT_BASE + node


def emcy_id(node: int) -> int:
    return EMCY_BASE + node


#: Object index of the consumer heartbeat time (CiA 301; sub-index 1: the first producer watched)
CONSUMER_HEARTBEAT_INDEX = 0x1016


def pack_consumer_heartbeat(node: int, timeout_ms: int) -> int:
    """0x1016:n's value: the producer's node id in bits 16-23, its silence allowed in ms in bits 0-15."""
    if not (0 <= node <= 0x7F and 0 <= timeout_ms <= 0xFFFF):
        raise CanFrameError(f"consumer heartbeat: node {node} or {timeout_ms} ms outside 0..127, 0..65535")
    return (node << 16) | timeout_ms


def unpack_consumer_heartbeat(value: int) -> tuple[int, int]:
    """(node id, ms) of a 0x1016:n value; either 0 means no watch."""
    return (value >> 16) & 0xFF, value & 0xFFFF


#: Object index of the identity object (CiA 301; sub-indices 1-4: vendor id, product code, revision
#: number, serial number, each UNSIGNED32)
IDENTITY_INDEX = 0x1018


@dataclass(frozen=True)
class NodeIdentity:
    """A node's identity object (0x1018), as read by SDO: which device answers at a node id."""

    vendor_id: int
    product_code: int
    revision: int
    serial: int

    def __str__(self) -> str:
        return (f"vendor 0x{self.vendor_id:08x}, product 0x{self.product_code:08x}, revision 0x{self.revision:08x}, "
                f"serial {self.serial}")


#: Object index of the error behaviour (CiA 301; sub-index 1: the NMT state a node enters on a
#: communication error, a consumer heartbeat's timeout among them)
ERROR_BEHAVIOUR_INDEX = 0x1029


class ErrorBehaviour(IntEnum):
    """0x1029:1: where a node goes in NMT when it finds a communication error. The device writes
    PRE_OPERATIONAL (CiA 301's default, written rather than assumed): a drive that lost its master then
    takes no RPDO until a master starts it again on purpose, and keeps its configuration."""

    PRE_OPERATIONAL = 0  # only from OPERATIONAL
    NO_CHANGE = 1
    STOPPED = 2


def sdo_request_id(node: int) -> int:
    return SDO_REQUEST_BASE + node


def sdo_response_id(node: int) -> int:
    return SDO_RESPONSE_BASE + node


def _check_len(data: bytes | bytearray, size: int, what: str) -> None:
    if len(data) != size:
        raise CanFrameError(f"{what}: expected {size} data bytes, got {len(data)}")


def _to_int(value: float, lo_hi: tuple[int, int], what: str) -> int:
    if not math.isfinite(value):
        raise CanFrameError(f"{what}: not finite: {value!r}")
    n = round(value)
    if not lo_hi[0] <= n <= lo_hi[1]:
        raise CanFrameError(f"{what}: {value!r} outside [{lo_hi[0]}, {lo_hi[1]}]")
    return n


def _saturate(value: float, lo_hi: tuple[int, int]) -> int:
    if math.isnan(value):
        return 0
    return int(max(lo_hi[0], min(lo_hi[1], round(value))))


# --- NMT, SYNC, heartbeat ------------------------------------------------------------------------


def pack_nmt(command: NmtCommand, node: int = 0) -> bytes:
    return struct.pack("<BB", int(command), node)


def unpack_nmt(data: bytes | bytearray) -> tuple[NmtCommand, int]:
    _check_len(data, 2, "NMT")
    cs, node = struct.unpack("<BB", data)
    try:
        return NmtCommand(cs), node
    except ValueError:
        raise CanFrameError(f"NMT: unknown command specifier 0x{cs:02x}") from None


def pack_sync(counter: int) -> bytes:
    if not 1 <= counter <= 240:
        raise CanFrameError(f"SYNC counter {counter} outside 1..240")
    return bytes([counter])


def unpack_sync(data: bytes | bytearray) -> int:
    if len(data) == 0:
        return 0
    _check_len(data, 1, "SYNC")
    return data[0]


def next_sync_counter(counter: int) -> int:
    return 1 if counter >= 240 else counter + 1


def pack_heartbeat(state: NmtState) -> bytes:
    return bytes([int(state)])


def unpack_heartbeat(data: bytes | bytearray) -> NmtState:
    _check_len(data, 1, "heartbeat")
    try:
        return NmtState(data[0] & 0x7F)
    except ValueError:
        raise CanFrameError(f"heartbeat: unknown NMT state 0x{data[0]:02x}") from None


# --- SDO (CiA 301 7.2.4), expedited transfers of at most 4 bytes -------------------------------------

_SDO_DOWNLOAD = 0x20  # client command specifier 1: initiate download (write)
_SDO_UPLOAD = 0x40  # client command specifier 2: initiate upload (read)
_SDO_DOWNLOADED = 0x60  # server command specifier 3: download confirmed
_SDO_ABORT = 0x80
_SDO_EXPEDITED_SIZED = 0x03  # e = 1 (expedited), s = 1 (size in n)

#: CiA 301 abort codes a master meets while configuring a node, as their meaning
SDO_ABORTS = {
    0x05040000: "SDO protocol timed out",
    0x05040001: "command specifier not valid or unknown",
    0x06010000: "unsupported access to an object",
    0x06010002: "attempt to write a read only object",
    0x06020000: "object does not exist in the object dictionary",
    0x06040043: "general parameter incompatibility",
    0x06070010: "data type does not match, length of service parameter does not match",
    0x06090011: "sub-index does not exist",
    0x06090030: "invalid value for parameter",
    0x06090031: "value of parameter written too high",
    0x06090032: "value of parameter written too low",
    0x08000000: "general error",
    0x08000020: "data cannot be transferred or stored to the application",
    0x08000022: "data cannot be transferred or stored because of the present device state",
}


@dataclass(frozen=True, slots=True)
class SdoResponse:
    """A server's answer to an expedited request: ``value`` read (an upload), or the ``abort`` code."""

    index: int
    subindex: int
    value: int | None = None
    abort: int | None = None

    @property
    def abort_reason(self) -> str:
        if self.abort is None:
            return ""
        return f"abort 0x{self.abort:08x} ({SDO_ABORTS.get(self.abort, 'unknown abort code')})"


def _sdo_address(index: int, subindex: int) -> bytes:
    if not (0 <= index <= 0xFFFF and 0 <= subindex <= 0xFF):
        raise CanFrameError(f"SDO: object 0x{index:x}:{subindex} outside 0x0000..0xffff:0..255")
    return struct.pack("<HB", index, subindex)


def pack_sdo_download(index: int, subindex: int, value: int, size: int) -> bytes:
    """An expedited write of ``value`` as an unsigned or two's complement integer of ``size`` bytes."""
    if size not in (1, 2, 4):
        raise CanFrameError(f"SDO download of 0x{index:04x}:{subindex}: size {size} is not 1, 2 or 4 bytes")
    if not -(1 << (8 * size - 1)) <= value < (1 << (8 * size)):
        raise CanFrameError(f"SDO download of 0x{index:04x}:{subindex}: {value} does not fit in {size} bytes")
    command = _SDO_DOWNLOAD | ((4 - size) << 2) | _SDO_EXPEDITED_SIZED
    data = (value & ((1 << (8 * size)) - 1)).to_bytes(size, "little")
    return bytes([command]) + _sdo_address(index, subindex) + data.ljust(4, b"\0")


def pack_sdo_upload(index: int, subindex: int) -> bytes:
    return bytes([_SDO_UPLOAD]) + _sdo_address(index, subindex) + bytes(4)


def unpack_sdo_response(data: bytes | bytearray) -> SdoResponse:
    """A server's answer: a download's confirmation, an expedited upload's value (unsigned), or an
    abort. A segmented upload (an object over 4 bytes) is not an answer this master asks for."""
    _check_len(data, 8, "SDO response")
    command = data[0]
    index, subindex = struct.unpack_from("<HB", data, 1)
    payload = data[4:8]
    if command == _SDO_ABORT:
        return SdoResponse(index, subindex, abort=int.from_bytes(payload, "little"))
    if command == _SDO_DOWNLOADED:
        return SdoResponse(index, subindex)
    if command & 0xE0 == _SDO_UPLOAD and command & 0x02:  # expedited upload response
        size = 4 - ((command >> 2) & 0x03) if command & 0x01 else 4
        return SdoResponse(index, subindex, value=int.from_bytes(payload[:size], "little"))
    raise CanFrameError(f"SDO response 0x{command:02x} to 0x{index:04x}:{subindex}: not an expedited answer")


# --- drives (CiA 402) ----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class DriveCommand:
    """RPDO1 of a drive, in drive units."""

    controlword: int
    target_torque_permille: int
    target_velocity_counts_s: int


@dataclass(frozen=True, slots=True)
class DriveSetpoint:
    """RPDO2 of a drive, in drive units."""

    target_position_counts: int
    mode: int


@dataclass(frozen=True, slots=True)
class DriveFeedback:
    """TPDO1 + TPDO2 of a drive, in drive units."""

    statusword: int
    position_counts: int
    torque_permille: int
    velocity_counts_s: int = 0
    mode_display: int = 0
    sync_counter: int = 0


def pack_drive_rpdo1(cmd: DriveCommand) -> bytes:
    return struct.pack(
        "<Hhi",
        cmd.controlword & 0xFFFF,
        _to_int(cmd.target_torque_permille, _I16, "target torque"),
        _to_int(cmd.target_velocity_counts_s, _I32, "target velocity"),
    )


def unpack_drive_rpdo1(data: bytes | bytearray) -> DriveCommand:
    _check_len(data, 8, "drive RPDO1")
    cw, tq, vel = struct.unpack("<Hhi", data)
    return DriveCommand(cw, tq, vel)


def pack_drive_rpdo2(sp: DriveSetpoint) -> bytes:
    return struct.pack("<ib3x", _to_int(sp.target_position_counts, _I32, "target position"), sp.mode)


def unpack_drive_rpdo2(data: bytes | bytearray) -> DriveSetpoint:
    _check_len(data, 8, "drive RPDO2")
    pos, mode = struct.unpack("<ib3x", data)
    return DriveSetpoint(pos, mode)


def pack_drive_tpdo1(statusword: int, position_counts: float, torque_permille: float) -> bytes:
    return struct.pack(
        "<Hih", statusword & 0xFFFF, _saturate(position_counts, _I32), _saturate(torque_permille, _I16)
    )


def unpack_drive_tpdo1(data: bytes | bytearray) -> tuple[int, int, int]:
    _check_len(data, 8, "drive TPDO1")
    return struct.unpack("<Hih", data)


def pack_drive_tpdo2(velocity_counts_s: float, mode_display: int, sync_counter: int) -> bytes:
    return struct.pack("<ibB2x", _saturate(velocity_counts_s, _I32), mode_display, sync_counter & 0xFF)


def unpack_drive_tpdo2(data: bytes | bytearray) -> tuple[int, int, int]:
    _check_len(data, 8, "drive TPDO2")
    return struct.unpack("<ibB2x", data)


# --- force/torque sensor -------------------------------------------------------------------------


def pack_ft_tpdo(values: tuple[float, float, float], per_count: float, status: int, counter: int) -> bytes:
    """Pack three force (N) or torque (N m) values; values beyond int16 saturate and set the flag."""
    counts = []
    for v in values:
        c = v / per_count
        if not math.isfinite(c) or abs(c) > 32767:
            status |= FT_STATUS_SATURATED
        counts.append(_saturate(c, _I16))
    return struct.pack("<hhhBB", *counts, status & 0xFF, counter & 0xFF)


def unpack_ft_tpdo(data: bytes | bytearray, per_count: float) -> tuple[tuple[float, float, float], int, int]:
    """Return ((a, b, c) in SI, status, counter)."""
    _check_len(data, 8, "F/T TPDO")
    a, b, c, status, counter = struct.unpack("<hhhBB", data)
    return (a * per_count, b * per_count, c * per_count), status, counter


# --- bus time ----------------------------------------------------------------------------------


def frame_bits(data_bytes: int, *, worst_case: bool = True) -> int:
    """Bits on the wire of one classic CAN data frame with an 11-bit identifier (ISO 11898-1), the
    3-bit intermission that must follow it included: 47 + 8 n; ``worst_case`` adds the most stuff
    bits the frame can need, one per 4 of the 34 + 8 n bits from SOF to the CRC after the first
    (Davis, Burns, Bril and Lukkien 2007, eq. 1: 55 + 10 n in all).

    Raises:
        CanFrameError: If ``data_bytes`` is outside 0..8.
    """
    if not 0 <= data_bytes <= 8:
        raise CanFrameError(f"a classic CAN frame carries 0..8 data bytes, not {data_bytes}")
    bits = 47 + 8 * data_bytes
    return bits + (34 + 8 * data_bytes - 1) // 4 if worst_case else bits


@dataclass(frozen=True, slots=True)
class FrameGroup:
    """Frames of one kind in a period: one of ``data_bytes`` for each COB-ID in ``cob_ids``."""

    what: str
    data_bytes: int
    cob_ids: tuple[int, ...]

    @property
    def count(self) -> int:
        return len(self.cob_ids)


#: A SYNC and every TPDO the master waits for after it, the burst that must be on the bus before
#: the master's PDO deadline (device.canbus: two per drive, two of the F/T sensor)
SYNC_ANSWER = (
    FrameGroup("SYNC", 1, (SYNC_ID,)),
    FrameGroup("drive TPDO1 and TPDO2", 8, tuple(f(n) for n in DRIVE_NODES for f in (tpdo1_id, tpdo2_id))),
    FrameGroup("F/T TPDO1 and TPDO2", 8, (tpdo1_id(FT_NODE), tpdo2_id(FT_NODE))),
)
#: The rest of a period at its busiest: both drives' RPDO1 (every period), their RPDO2 (on a change of
#: mode), and the heartbeats of the master and the three nodes falling into the same period
PERIOD_COMMANDS = (
    FrameGroup("drive RPDO1", 8, tuple(rpdo1_id(n) for n in DRIVE_NODES)),
    FrameGroup("drive RPDO2 (a change of mode)", 8, tuple(rpdo2_id(n) for n in DRIVE_NODES)),
    FrameGroup("heartbeats", 1, tuple(heartbeat_id(n) for n in (MASTER_NODE, *DRIVE_NODES, FT_NODE))),
)
_GROUP_OF = {cob: g for g in (*SYNC_ANSWER, *PERIOD_COMMANDS) for cob in g.cob_ids}


def frame_group(cob_id: int) -> FrameGroup | None:
    """The group of the bus budget (SYNC_ANSWER, PERIOD_COMMANDS) a frame with ``cob_id`` belongs to;
    None: the budget has no room for it in a period."""
    return _GROUP_OF.get(cob_id)


def group_bits(groups: tuple[FrameGroup, ...], *, worst_case: bool = True) -> int:
    """Bits on the wire of every frame in ``groups`` (:func:`frame_bits`)."""
    return sum(g.count * frame_bits(g.data_bytes, worst_case=worst_case) for g in groups)


@dataclass(frozen=True, slots=True)
class BusTime:
    """Worst-case bus time of one period at ``bitrate`` (bit/s)."""

    bitrate: int
    #: the SYNC's answer, after one frame already on the wire when the SYNC was due (a frame is
    #: never preempted: the longest, an 8-byte one, blocks it)
    sync_answer_bits: int
    period_bits: int  # everything of one period at its busiest: the SYNC's answer and the commands

    @property
    def sync_answer_s(self) -> float:
        return self.sync_answer_bits / self.bitrate

    @property
    def period_s(self) -> float:
        return self.period_bits / self.bitrate


def bus_time(bitrate: int, *, worst_case: bool = True) -> BusTime:
    """The worst-case bus time of PIN's period at ``bitrate`` (``worst_case=False``: without stuff bits).

    Raises:
        CanFrameError: If ``bitrate`` is not positive.
    """
    if bitrate <= 0:
        raise CanFrameError(f"bit rate {bitrate} bit/s: must be positive")
    answer = group_bits(SYNC_ANSWER, worst_case=worst_case)
    return BusTime(bitrate, frame_bits(8, worst_case=worst_case) + answer,
                   answer + group_bits(PERIOD_COMMANDS, worst_case=worst_case))


# --- unit conversion -----------------------------------------------------------------------------


def rail_m_to_counts(x_m: float) -> float:
    return x_m * RAIL_COUNTS_PER_M


def rail_counts_to_m(counts: float) -> float:
    return counts / RAIL_COUNTS_PER_M


def rotation_rad_to_counts(x_rad: float) -> float:
    return x_rad * ROTATION_COUNTS_PER_RAD


def rotation_counts_to_rad(counts: float) -> float:
    return counts / ROTATION_COUNTS_PER_RAD
