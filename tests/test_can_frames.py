"""The CAN frame layout and the CiA 402 decoding shared by device and sim."""

from __future__ import annotations

import math

import pytest

from protocol import can_frames as cf
from protocol.cia402 import STATUSWORD, DriveState, drive_state
from protocol.errors import CanFrameError


def test_drive_rpdo_round_trip() -> None:
    cmd = cf.DriveCommand(0x000F, -250, 123_456)
    data = cf.pack_drive_rpdo1(cmd)
    assert len(data) == 8 and cf.unpack_drive_rpdo1(data) == cmd
    sp = cf.DriveSetpoint(-42, 9)
    assert cf.unpack_drive_rpdo2(cf.pack_drive_rpdo2(sp)) == sp


def test_out_of_range_commands_raise_instead_of_wrapping() -> None:
    with pytest.raises(CanFrameError):
        cf.pack_drive_rpdo1(cf.DriveCommand(0x0F, 40_000, 0))
    with pytest.raises(CanFrameError):
        cf.pack_drive_rpdo1(cf.DriveCommand(0x0F, 0, 2**31))
    with pytest.raises(CanFrameError):
        cf.pack_drive_rpdo1(cf.DriveCommand(0x0F, 0, math.nan))  # type: ignore[arg-type]


def test_feedback_saturates_rather_than_wraps() -> None:
    sw, pos, tq = cf.unpack_drive_tpdo1(cf.pack_drive_tpdo1(0x37, 1e12, -1e9))
    assert (sw, pos, tq) == (0x37, 2**31 - 1, -32768)


def test_wrong_lengths_are_frame_errors() -> None:
    for unpack in (cf.unpack_drive_rpdo1, cf.unpack_drive_tpdo1, cf.unpack_drive_tpdo2, cf.unpack_nmt):
        with pytest.raises(CanFrameError):
            unpack(b"\x00\x01\x02")
    with pytest.raises(CanFrameError):
        cf.unpack_ft_tpdo(b"\x00" * 7, cf.FT_FORCE_N_PER_COUNT)
    with pytest.raises(CanFrameError):
        cf.unpack_heartbeat(b"\x33")


def test_ft_scaling_resolution_and_saturation_flag() -> None:
    (fx, fy, fz), status, counter = cf.unpack_ft_tpdo(
        cf.pack_ft_tpdo((0.0123, -1.5, 0.0004), cf.FT_FORCE_N_PER_COUNT, 0, 17), cf.FT_FORCE_N_PER_COUNT)
    assert (fx, fy, fz) == pytest.approx((0.012, -1.5, 0.0), abs=6e-4)
    assert status == 0 and counter == 17
    (_, _, fz), status, _ = cf.unpack_ft_tpdo(cf.pack_ft_tpdo((0, 0, -50.0), cf.FT_FORCE_N_PER_COUNT, 0, 1),
                                              cf.FT_FORCE_N_PER_COUNT)
    assert fz == pytest.approx(-32.768) and status & cf.FT_STATUS_SATURATED


def test_units() -> None:
    assert cf.rail_counts_to_m(cf.rail_m_to_counts(0.0601)) == pytest.approx(0.0601)
    assert cf.rotation_rad_to_counts(2 * math.pi) == pytest.approx(65536)


def test_sync_counter_wraps_at_240() -> None:
    assert cf.next_sync_counter(240) == 1 and cf.next_sync_counter(1) == 2
    with pytest.raises(CanFrameError):
        cf.pack_sync(0)


@pytest.mark.parametrize("state", list(DriveState))
def test_statusword_of_every_state_decodes_to_that_state(state: DriveState) -> None:
    assert drive_state(STATUSWORD[state]) is state
    assert drive_state(STATUSWORD[state] | 0x0400 | 0x0200) is state  # target reached, remote bits ignored


def test_expedited_sdo_requests_are_cia_301s_bytes() -> None:
    # command byte: ccs 1 (download) | n unused bytes << 2 | expedited | size indicated; index LE; sub-index
    assert cf.pack_sdo_download(0x1016, 1, (0x7F << 16) | 500, 4) == bytes.fromhex("23161001f4017f00")
    assert cf.pack_sdo_download(0x6007, 0, 3, 2) == bytes.fromhex("2b07600003000000")
    assert cf.pack_sdo_download(0x6060, 0, -3, 1) == bytes.fromhex("2f606000fd000000")  # two's complement
    assert cf.pack_sdo_upload(0x6007, 0) == bytes.fromhex("4007600000000000")
    assert cf.sdo_request_id(2) == 0x602 and cf.sdo_response_id(2) == 0x582


def test_expedited_sdo_answers_decode_and_anything_else_is_a_frame_error() -> None:
    assert cf.unpack_sdo_response(bytes.fromhex("6007600000000000")) == cf.SdoResponse(0x6007, 0)
    assert cf.unpack_sdo_response(bytes.fromhex("4b07600003000000")).value == 3  # 2 bytes
    assert cf.unpack_sdo_response(bytes.fromhex("43161001f4017f00")).value == (0x7F << 16) | 500
    assert cf.unpack_sdo_response(bytes.fromhex("4f606000fdffffff")).value == 0xFD  # 1 byte; the rest is padding
    aborted = cf.unpack_sdo_response(bytes.fromhex("8016100100000206"))
    assert aborted.abort == 0x06020000 and "object does not exist" in aborted.abort_reason
    assert "unknown abort code" in cf.unpack_sdo_response(bytes.fromhex("8016100178563412")).abort_reason
    with pytest.raises(CanFrameError, match="not an expedited answer"):
        cf.unpack_sdo_response(bytes.fromhex("4108100014000000"))  # a segmented upload's start
    with pytest.raises(CanFrameError, match="expected 8 data bytes"):
        cf.unpack_sdo_response(bytes.fromhex("600760"))
    with pytest.raises(CanFrameError, match="does not fit in 2 bytes"):
        cf.pack_sdo_download(0x6007, 0, 70_000, 2)
    with pytest.raises(CanFrameError, match="size 3"):
        cf.pack_sdo_download(0x6007, 0, 1, 3)


def test_frame_bits_are_iso_11898s_with_worst_case_stuffing() -> None:
    # 47 + 8n bits (the 3-bit intermission included); the worst case adds floor((33 + 8n) / 4): 55 + 10n
    assert [cf.frame_bits(n, worst_case=False) for n in (0, 1, 8)] == [47, 55, 111]
    assert [cf.frame_bits(n) for n in range(9)] == [55 + 10 * n for n in range(9)]
    with pytest.raises(CanFrameError, match="0..8 data bytes, not 9"):
        cf.frame_bits(9)
    t = cf.bus_time(1_000_000)  # one blocking frame, a SYNC and six TPDOs; then 2 + 2 RPDOs, 4 heartbeats
    assert t.sync_answer_s == pytest.approx((135 + 65 + 6 * 135) * 1e-6)
    assert t.period_s == pytest.approx((65 + 10 * 135 + 4 * 65) * 1e-6)
    assert cf.bus_time(250_000).period_s == pytest.approx(4 * t.period_s)
    with pytest.raises(CanFrameError, match="must be positive"):
        cf.bus_time(0)


def test_each_frame_of_a_period_has_one_group_of_the_bus_budget_and_any_other_has_none() -> None:
    groups = (*cf.SYNC_ANSWER, *cf.PERIOD_COMMANDS)
    ids = [cob for g in groups for cob in g.cob_ids]
    assert len(ids) == len(set(ids))  # no COB-ID counted twice
    assert cf.frame_group(cf.SYNC_ID) is cf.SYNC_ANSWER[0]
    for node in cf.DRIVE_NODES:
        assert cf.frame_group(cf.tpdo2_id(node)).what == "drive TPDO1 and TPDO2"  # type: ignore[union-attr]
        assert cf.frame_group(cf.rpdo2_id(node)).what == "drive RPDO2 (a change of mode)"  # type: ignore[union-attr]
    assert cf.frame_group(cf.tpdo1_id(cf.FT_NODE)).what == "F/T TPDO1 and TPDO2"  # type: ignore[union-attr]
    assert cf.frame_group(cf.heartbeat_id(cf.MASTER_NODE)).what == "heartbeats"  # type: ignore[union-attr]
    # an SDO, an EMCY and the heartbeat of a node the robot does not have are in no period's budget
    assert [cf.frame_group(i) for i in (0x600 + cf.DRIVE_NODES[0], 0x081, cf.heartbeat_id(0x30))] == [None] * 3
    assert sum(g.count for g in cf.SYNC_ANSWER) == 1 + 2 * len(cf.DRIVE_NODES) + 2
