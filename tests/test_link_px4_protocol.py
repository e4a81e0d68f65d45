"""What PX4 does on the wire that offboard must handle, checked against a small vehicle written
here over real UDP: its own messages decode (the dialect), an id nobody knows is 'unknown' and
never another sender, DO_SET_MODE's second (the commander's) ACK wins, a vehicle's capabilities
decide the output mode, and EVENTs are put into words from libevents metadata."""
from __future__ import annotations

import struct
import time

import pytest
from pymavlink import mavutil

from offboard.link import dialect, open_link
from offboard.link.events import EventMetadata, format_message
from offboard.link.ftp import pack_payload, unpack_payload
from offboard.link.px4 import (CAP_SET_ACTUATOR_TARGET, CAP_SET_ATTITUDE_TARGET, MAV_AUTOPILOT_PX4, OFFBOARD,
                               mode_refusal, version_string)
from offboard.cli.demo import free_udp_port
from waiting import until

M = dialect.mavlink


def test_px4_messages_have_mavlinks_crc_extras_and_round_trip():
    # CRC extras as MAVLink's generated C headers have them (MAVLINK_MSG_ID_*_CRC).
    want = {8: 117, 380: 232, 395: 0, 397: 182, 410: 160, 411: 106, 412: 33, 413: 77}
    assert {i: c.crc_extra for i, c in dialect.PX4_MESSAGES.items()} == want
    ev = dialect.PX4_MESSAGES[410](0, 0, 0x1234567, 99, 7, 0x66, list(range(40)))
    mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
    back = M.MAVLink(None).parse_char(ev.pack(mav))
    assert back.get_type() == "EVENT" and back.id == 0x1234567 and back.sequence == 7
    assert list(back.arguments) == list(range(40)) and back.get_srcSystem() == 1


class Vehicle:
    """Sends to the link's port as PX4 SITL does; answers DO_SET_MODE twice like PX4 (ACCEPTED
    from the receiver, then ``commander_answer``)."""

    def __init__(self, port: int, commander_answer: int, capabilities: int):
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1,
                                               dialect=dialect.NAME)
        self.commander_answer, self.capabilities = commander_answer, capabilities

    def pump(self) -> None:
        self.conn.mav.heartbeat_send(2, MAV_AUTOPILOT_PX4, 1, 0, 4, 3)
        while (m := self.conn.recv_match(blocking=False)) is not None:
            if m.get_type() != "COMMAND_LONG":
                continue
            if m.command == 176:
                self.conn.mav.command_ack_send(176, 0)
                time.sleep(0.005)
                self.conn.mav.command_ack_send(176, self.commander_answer)
            elif m.command == 512 and int(m.param1) == 148:
                self.conn.mav.command_ack_send(512, 0)
                self.conn.mav.autopilot_version_send(self.capabilities, 0x010E0000, 0, 0, 0, [0] * 8, [0] * 8,
                                                     [0] * 8, 0, 0, 0)

    def close(self) -> None:
        self.conn.close()


@pytest.fixture
def px4_like():
    port = free_udp_port()
    link = open_link("pymavlink", f"udpin:127.0.0.1:{port}")
    v = Vehicle(port, commander_answer=4, capabilities=CAP_SET_ATTITUDE_TARGET)
    _while_pumping(v, lambda: link.connect(5.0))
    yield link, v
    link.close()
    v.close()


def _while_pumping(v: Vehicle, fn):
    import threading
    out = {}
    t = threading.Thread(target=lambda: out.setdefault("r", fn()))
    t.start()
    until(lambda: (v.pump(), not t.is_alive())[1], 10.0, every_s=0.002)
    t.join()
    return out["r"]


def test_set_mode_takes_the_commanders_final_ack_not_the_receivers(px4_like):
    link, v = px4_like
    res = _while_pumping(v, lambda: link.set_mode(OFFBOARD, retries=1))
    assert res.result == 4 and not res.ok                # FAILED, the second ACK, not the first ACCEPTED
    assert link.counters.acks_superseded >= 1


def test_autopilot_version_is_asked_for_and_decides_the_mode(px4_like):
    link, v = px4_like
    av = _while_pumping(v, lambda: link.autopilot_version(3.0))
    assert av is not None and av.capabilities == CAP_SET_ATTITUDE_TARGET
    why = mode_refusal("thrust-torque", av.capabilities, MAV_AUTOPILOT_PX4, version_string(av.flight_sw_version))
    assert "thrust-torque" in why and "SET_ACTUATOR_CONTROL_TARGET" in why and why.endswith("use --mode rates")
    assert "v1.14.0" in why
    assert mode_refusal("rates", av.capabilities, MAV_AUTOPILOT_PX4) is None
    assert mode_refusal("thrust-torque", CAP_SET_ACTUATOR_TARGET | CAP_SET_ATTITUDE_TARGET, MAV_AUTOPILOT_PX4) is None


def test_an_unknown_message_id_is_counted_unknown_not_wrong_peer(px4_like):
    link, v = px4_like
    frame = bytearray(M.MAVLink_heartbeat_message(2, 12, 1, 0, 4, 3).pack(v.conn.mav))
    frame[7:10] = (9999).to_bytes(3, "little")          # an id no dialect has (its CRC cannot be checked)
    before = link.counters.wrong_peer
    for _ in range(5):
        v.conn.write(bytes(frame))
    assert until(lambda: link.counters.unknown >= 5, 5.0)
    assert link.counters.wrong_peer == before and link.counters.by_type.get("unknown.9999") == 5


DOC = {"components": {"1": {"namespace": "px4", "enums": {
    "reason_t": {"type": "uint8_t", "entries": {"4": {"name": "command_external", "description": "external command"}}},
    "modes_t": {"type": "uint32_t", "is_bitfield": True, "entries": {"1": {"name": "manual", "description": "Manual"},
                                                                    "4": {"name": "pos", "description": "Position"}}}},
    "event_groups": {"default": {"events": {
        "100": {"name": "armed_by", "message": "Armed by {1}", "arguments": [{"name": "r", "type": "px4::reason_t"}]},
        "101": {"name": "low", "message": "Altitude {2:.1m} too low <param>X</param> {1}",
                "arguments": [{"name": "m", "type": "modes_t"}, {"name": "a", "type": "float"}]}}},
        "arming_check": {"events": {"102": {"name": "check_x", "message": "No offboard signal"}}}}}}}


def test_events_in_words_with_enums_bitfields_units_and_markup():
    md = EventMetadata(DOC)
    t = md.describe((1 << 24) | 100, 0x66, [4] + [0] * 39)
    assert (t.level, t.text, t.group) == ("info", "Armed by external command", "default")
    args = struct.pack("<If", 5, 2.25) + bytes(32)
    assert md.describe((1 << 24) | 101, 0x33, args).text == "Altitude 2.2 m too low X Manual, Position"
    assert md.describe((1 << 24) | 102, 0x33, bytes(40)).group == "arming_check"
    assert "not in the vehicle's metadata" in md.describe((1 << 24) | 999, 0x66, bytes(40)).text
    assert format_message('a <profile name="dev">hidden</profile>b \\< c', []) == "a b < c"


def test_ftp_payload_layout():
    p = pack_payload(7, 3, 5, offset=478, data=b"", size=239)
    assert len(p) == 251 and unpack_payload(p) == (7, 3, 5, 239, 0, 478, bytes(239))
    assert unpack_payload(pack_payload(1, 0, 4, data=b"etc/x"))[6] == b"etc/x"
