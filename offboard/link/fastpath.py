"""A lean MAVLink 2 codec for the few messages on the control loop's hot path.

pymavlink decodes every frame through a generic byte-by-byte parser and builds a message object
(about 25 µs per frame here); the loop needs two frames in (ATTITUDE_QUATERNION,
LOCAL_POSITION_NED) and one out (SET_ATTITUDE_TARGET or SET_ACTUATOR_CONTROL_TARGET) per step.
This module decodes those two and encodes those with ``struct`` and a table CRC, byte for byte what pymavlink produces and
accepts (tests/test_fastpath.py checks it against pymavlink). Anything else — another message,
a signed frame, MAVLink 1, a bad CRC or length — is not decoded here: the caller hands it to
pymavlink, which counts and drops garbage as before.

Units are the wire's: quaternion (w, x, y, z), body rates FRD rad/s, position NED m, velocity
NED m/s, time_boot_ms in ms.
"""
from __future__ import annotations

import struct

STX_V2 = 0xFD
STX_V1 = 0xFE
HEADER_LEN = 10
HEADER_LEN_V1 = 6
SIGNATURE_LEN = 13
IFLAG_SIGNED = 0x01           # MAVLink 2 incompat flag: a signature follows the checksum
MSG_ID_ATTITUDE_QUATERNION = 31
MSG_ID_LOCAL_POSITION_NED = 32
MSG_ID_SET_ATTITUDE_TARGET = 82
MSG_ID_SET_ACTUATOR_CONTROL_TARGET = 139
CRC_EXTRA = {MSG_ID_ATTITUDE_QUATERNION: 246, MSG_ID_LOCAL_POSITION_NED: 185, MSG_ID_SET_ATTITUDE_TARGET: 49,
             MSG_ID_SET_ACTUATOR_CONTROL_TARGET: 168}

# Payloads in wire order (pymavlink's ordered fields); MAVLink 2 trims trailing zero bytes, so a
# received payload is padded back to the full length before unpacking.
_ATTQ = struct.Struct("<Ifffffff4f")        # time_boot_ms, q1..q4, rates, repr_offset_q (extension)
_ATTQ_BASE_LEN = 32                          # without the extension
_LPN = struct.Struct("<Iffffff")             # time_boot_ms, x y z, vx vy vz
_SAT = struct.Struct("<I4fffffBBB")          # time_boot_ms, q, roll/pitch/yaw rate, thrust, sys, comp, mask
_SACT = struct.Struct("<Q8fBBB")             # time_usec, controls[8], group_mlx, sys, comp
_HDR = struct.Struct("<BBBBBBBHB")           # stx len incompat compat seq sys comp msgid(lo16) msgid(hi8)


def _crc_table() -> tuple[int, ...]:
    # The X.25 step for a byte depends on the byte only through i = (crc ^ byte) & 0xFF:
    # crc' = (crc >> 8) ^ T[i].
    table = []
    for i in range(256):
        tmp = (i ^ (i << 4)) & 0xFF
        table.append(((tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF)
    return tuple(table)


_TABLE = _crc_table()


def x25_crc_table(data: bytes, crc: int = 0xFFFF) -> int:
    """MAVLink's CRC-16/MCRF4XX (X.25) over ``data``, continuing from ``crc`` (pure Python)."""
    t = _TABLE
    for b in data:
        crc = (crc >> 8) ^ t[(crc ^ b) & 0xFF]
    return crc


try:  # pymavlink's own accelerator (a dependency of pymavlink 2.4.50), when installed
    from fastcrc.crc16 import mcrf4xx as _mcrf4xx

    def x25_crc(data: bytes, crc: int = 0xFFFF) -> int:
        """MAVLink's CRC-16/MCRF4XX (X.25) over ``data``, continuing from ``crc``."""
        return _mcrf4xx(bytes(data), crc)
except ImportError:  # pragma: no cover - depends on the environment
    x25_crc = x25_crc_table


_EXTRA_BYTE = tuple(bytes((i,)) for i in range(256))


def frame_crc(header_and_payload: bytes, crc_extra: int) -> int:
    """The checksum of a frame: X.25 over everything after the STX byte, then ``crc_extra``."""
    return x25_crc(header_and_payload[1:] + _EXTRA_BYTE[crc_extra])


def _checked_payload(frame: bytes, msg_id: int) -> bytes | None:
    """The payload of an unsigned MAVLink 2 frame of ``msg_id`` whose length and CRC are right."""
    n = len(frame)
    if n < HEADER_LEN + 2 or frame[0] != STX_V2 or frame[2] != 0:
        return None
    ln = frame[1]
    if n != HEADER_LEN + ln + 2:
        return None
    crc = x25_crc(frame[1:HEADER_LEN + ln] + _EXTRA_BYTE[CRC_EXTRA[msg_id]])
    if crc != frame[-2] | (frame[-1] << 8):
        return None
    return frame[HEADER_LEN:HEADER_LEN + ln]


def frame_msg_id(frame: bytes, at: int = 0) -> int:
    """The message id of the MAVLink frame (2 or 1) that starts at byte ``at`` of ``frame``, from
    its header; -1 when no frame header starts there. The one reader of a frame's id."""
    n = len(frame) - at
    if n >= HEADER_LEN and frame[at] == STX_V2:
        return frame[at + 7] | (frame[at + 8] << 8) | (frame[at + 9] << 16)
    if n >= HEADER_LEN_V1 and frame[at] == STX_V1:
        return frame[at + 5]
    return -1


def frame_ids(buf: bytes) -> list[int]:
    """The message ids of the MAVLink frames (2 and 1) back to back in ``buf``, up to the first
    byte that does not start one."""
    ids, i = [], 0
    while (msg_id := frame_msg_id(buf, i)) >= 0:
        ids.append(msg_id)
        if buf[i] == STX_V2:
            i += HEADER_LEN + 2 + buf[i + 1] + (SIGNATURE_LEN if buf[i + 2] & IFLAG_SIGNED else 0)
        else:
            i += HEADER_LEN_V1 + 2 + buf[i + 1]
    return ids


def frame_source(frame: bytes) -> tuple[int, int]:
    """(system id, component id) of a MAVLink 2 frame."""
    return frame[5], frame[6]


def decode_attitude_quaternion(frame: bytes):
    """(time_boot_ms, (q1, q2, q3, q4), (rollspeed, pitchspeed, yawspeed)) or None."""
    p = _checked_payload(frame, MSG_ID_ATTITUDE_QUATERNION)
    if p is None or len(p) > _ATTQ.size:
        return None
    if len(p) < _ATTQ_BASE_LEN:
        p = p + bytes(_ATTQ_BASE_LEN - len(p))
    t, q1, q2, q3, q4, p_, q_, r_ = struct.unpack_from("<Ifffffff", p)
    return t, (q1, q2, q3, q4), (p_, q_, r_)


def decode_local_position_ned(frame: bytes):
    """(time_boot_ms, (x, y, z), (vx, vy, vz)) or None."""
    p = _checked_payload(frame, MSG_ID_LOCAL_POSITION_NED)
    if p is None or len(p) > _LPN.size:
        return None
    if len(p) < _LPN.size:
        p = p + bytes(_LPN.size - len(p))
    t, x, y, z, vx, vy, vz = _LPN.unpack(p)
    return t, (x, y, z), (vx, vy, vz)


def encode_frame(msg_id: int, payload: bytes, seq: int, sysid: int, compid: int) -> bytes:
    """An unsigned MAVLink 2 frame, the payload's trailing zeros trimmed as pymavlink does."""
    payload = payload.rstrip(b"\0") or payload[:1]
    hdr = _HDR.pack(STX_V2, len(payload), 0, 0, seq & 0xFF, sysid, compid, msg_id & 0xFFFF, msg_id >> 16)
    body = hdr + payload
    crc = frame_crc(body, CRC_EXTRA[msg_id])
    return body + bytes((crc & 0xFF, crc >> 8))


def encode_set_attitude_target(time_boot_ms: int, target_system: int, target_component: int,
                               type_mask: int, quat_wxyz, roll_rate_rad_s: float,
                               pitch_rate_rad_s: float, yaw_rate_rad_s: float, thrust: float,
                               seq: int, sysid: int, compid: int) -> bytes:
    """SET_ATTITUDE_TARGET (82) as pymavlink 2.4.50's common dialect packs it (no thrust_body)."""
    q0, q1, q2, q3 = quat_wxyz
    payload = _SAT.pack(time_boot_ms & 0xFFFFFFFF, q0, q1, q2, q3, roll_rate_rad_s, pitch_rate_rad_s,
                        yaw_rate_rad_s, thrust, target_system, target_component, type_mask)
    return encode_frame(MSG_ID_SET_ATTITUDE_TARGET, payload, seq, sysid, compid)


def encode_set_actuator_control_target(time_usec: int, group_mlx: int, target_system: int,
                                       target_component: int, controls, seq: int, sysid: int,
                                       compid: int) -> bytes:
    """SET_ACTUATOR_CONTROL_TARGET (139) as pymavlink 2.4.50's common dialect packs it."""
    payload = _SACT.pack(time_usec & 0xFFFFFFFFFFFFFFFF, *controls, group_mlx, target_system, target_component)
    return encode_frame(MSG_ID_SET_ACTUATOR_CONTROL_TARGET, payload, seq, sysid, compid)
