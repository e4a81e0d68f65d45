"""The lean hot-path codec against pymavlink, byte for byte, and its refusals."""
from __future__ import annotations

import os
import struct

os.environ.setdefault("MAVLINK20", "1")

import pytest  # noqa: E402
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402
from pymavlink.generator import mavcrc  # noqa: E402

from offboard.link import fastpath as fp  # noqa: E402

f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
u8 = st.integers(0, 255)
u32 = st.integers(0, 2**32 - 1)


def f32_round(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def sender(sysid=1, compid=1, seq=0) -> mavlink.MAVLink:
    m = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    m.seq = seq
    return m


@given(st.binary(max_size=300))
def test_crc_is_pymavlinks(data):
    assert fp.x25_crc(data) == mavcrc.x25crc_slow(data).crc
    assert fp.x25_crc_table(data) == mavcrc.x25crc_slow(data).crc


@settings(max_examples=300)
@given(u32, u8, u8, u8, st.tuples(f32, f32, f32, f32), f32, f32, f32, f32, u8, u8, u8)
def test_set_attitude_target_is_pymavlinks_frame(t, ts, tc, mask, q, p, qq, r, thrust, seq, sysid, compid):
    expected = mavlink.MAVLink_set_attitude_target_message(t, ts, tc, mask, list(q), p, qq, r, thrust).pack(
        sender(sysid, compid, seq))
    got = fp.encode_set_attitude_target(t, ts, tc, mask, q, p, qq, r, thrust, seq, sysid, compid)
    assert got == bytes(expected)


def test_all_zero_payload_keeps_one_byte_like_pymavlink():
    expected = mavlink.MAVLink_set_attitude_target_message(0, 0, 0, 0, [0.0] * 4, 0, 0, 0, 0).pack(sender())
    assert fp.encode_set_attitude_target(0, 0, 0, 0, (0.0,) * 4, 0, 0, 0, 0, 0, 1, 1) == bytes(expected)


@settings(max_examples=300)
@given(u32, st.tuples(f32, f32, f32, f32), st.tuples(f32, f32, f32), st.tuples(f32, f32, f32, f32), u8)
def test_attitude_quaternion_decodes_as_pymavlink(t, q, w, offset, seq):
    frame = bytes(mavlink.MAVLink_attitude_quaternion_message(t, *q, *w, list(offset)).pack(sender(seq=seq)))
    ref = mavlink.MAVLink(None).parse_buffer(frame)[0]
    got = fp.decode_attitude_quaternion(frame)
    assert got == (ref.time_boot_ms, (ref.q1, ref.q2, ref.q3, ref.q4), (ref.rollspeed, ref.pitchspeed, ref.yawspeed))
    assert fp.frame_msg_id(frame) == 31 and fp.frame_source(frame) == (1, 1)


@settings(max_examples=300)
@given(u32, st.tuples(f32, f32, f32), st.tuples(f32, f32, f32), u8, u8)
def test_local_position_ned_decodes_as_pymavlink(t, pos, vel, sysid, compid):
    frame = bytes(mavlink.MAVLink_local_position_ned_message(t, *pos, *vel).pack(sender(max(sysid, 1), compid)))
    ref = mavlink.MAVLink(None).parse_buffer(frame)[0]
    got = fp.decode_local_position_ned(frame)
    assert got == (ref.time_boot_ms, (ref.x, ref.y, ref.z), (ref.vx, ref.vy, ref.vz))
    assert got[1] == tuple(f32_round(v) for v in pos)
    assert fp.frame_source(frame) == (max(sysid, 1), compid)


def _lpn_frame() -> bytearray:
    return bytearray(mavlink.MAVLink_local_position_ned_message(1234, 1.0, -2.0, -3.5, 0.1, 0.2, -0.3).pack(sender()))


@pytest.mark.parametrize("damage", ["crc", "payload", "length", "truncated", "stx", "signed"])
def test_damaged_frames_are_refused_not_decoded(damage):
    f = _lpn_frame()
    if damage == "crc":
        f[-1] ^= 0xFF
    elif damage == "payload":
        f[12] ^= 0x01
    elif damage == "length":
        f[1] += 1
    elif damage == "truncated":
        del f[-3:]
    elif damage == "stx":
        f[0] = 0xFE
    elif damage == "signed":
        f[2] = 1
    assert fp.decode_local_position_ned(bytes(f)) is None
    robust = mavlink.MAVLink(None)
    robust.robust_parsing = True
    decoded = robust.parse_buffer(bytes(f)) or []
    assert not any(m.get_type() == "LOCAL_POSITION_NED" for m in decoded)   # pymavlink refuses it too


def test_a_frame_of_another_message_is_refused():
    frame = bytes(mavlink.MAVLink_attitude_quaternion_message(5, 1, 0, 0, 0, 0, 0, 0, [0] * 4).pack(sender()))
    assert fp.decode_local_position_ned(frame) is None      # CRC extra differs
    assert fp.frame_msg_id(b"\xfe\x00") == -1


def test_a_zero_trimmed_payload_decodes_to_zeros():
    frame = bytes(mavlink.MAVLink_local_position_ned_message(0, 0, 0, 0, 0, 0, 0).pack(sender()))
    assert frame[1] == 1                                      # pymavlink trimmed it to one byte
    assert fp.decode_local_position_ned(frame) == (0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))


u64 = st.integers(0, 2**64 - 1)


@settings(max_examples=300)
@given(u64, u8, u8, u8, st.tuples(*[f32] * 8), u8, u8, u8)
def test_set_actuator_control_target_is_pymavlinks_frame(t, group, ts, tc, controls, seq, sysid, compid):
    expected = mavlink.MAVLink_set_actuator_control_target_message(t, group, ts, tc, list(controls)).pack(
        sender(sysid, compid, seq))
    got = fp.encode_set_actuator_control_target(t, group, ts, tc, controls, seq, sysid, compid)
    assert got == bytes(expected)


def test_one_reader_of_frame_ids_for_mavlink_2_1_and_signed_frames_back_to_back():
    """The id reader the UDP admission (HEARTBEAT first?) and the MAVSDK gate (a setpoint among
    MAVSDK's bytes?) both use, against frames pymavlink packs."""
    from pymavlink.dialects.v10 import common as mavlink1
    mav2 = sender()
    hb2 = bytes(mavlink.MAVLink_heartbeat_message(2, 12, 29, 0, 3, 3).pack(mav2))
    mav1 = mavlink1.MAVLink(None, srcSystem=1, srcComponent=1)
    att1 = bytes(mavlink1.MAVLink_attitude_quaternion_message(1, 1, 0, 0, 0, 0, 0, 0).pack(mav1))
    signed = sender()
    signed.signing.secret_key = bytes(32)
    signed.signing.sign_outgoing = True
    sat = bytes(mavlink.MAVLink_set_attitude_target_message(1, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, 0.5).pack(signed))
    assert sat[2] & fp.IFLAG_SIGNED                      # really signed: 13 bytes more
    assert fp.frame_msg_id(hb2) == 0 and fp.frame_msg_id(att1) == 31 and fp.frame_msg_id(sat) == 82
    assert fp.frame_ids(hb2 + att1 + sat + hb2) == [0, 31, 82, 0]
    assert fp.frame_ids(sat + b"\x00garbage" + hb2) == [82]   # up to the first byte that starts no frame
    assert fp.frame_ids(b"") == [] and fp.frame_ids(hb2[:5]) == []
