"""Hostile input on offboard's receive path: property tests over real loopback UDP.

One PymavlinkLink (unsigned, so every frame reaches the parser and the handlers) listens; a
vehicle (system 1, component 1) is its peer. Each example throws datagrams at the link, then a
marker STATUSTEXT from the vehicle is sent until the link has seen it, so the example's frames
have all been through the receive thread before the invariants are checked:

* the receive thread is alive and the link still takes the vehicle's state;
* no state the link offers the controller has a NaN or infinity in it;
* the counters add up (per-type counts sum to the total, frames from other peers all counted as
  wrong_peer, non-finite state messages all counted as rejected).
"""
from __future__ import annotations

import math
import socket
import struct
import threading

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from pymavlink.dialects.v20 import common as mavlink
from pymavlink.generator.mavcrc import x25crc

from offboard.link.pymavlink_link import PymavlinkLink
from test_flight_sim import free_udp_port
from test_trust_offboard_helpers import TinyVehicle
from waiting import until

FUZZ = settings(max_examples=50, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
MSGS = {name: getattr(mavlink, f"MAVLINK_MSG_ID_{name}") for name in
        ("HEARTBEAT", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "ATTITUDE", "ODOMETRY",
         "EXTENDED_SYS_STATE", "COMMAND_ACK", "STATUSTEXT", "SET_ATTITUDE_TARGET", "PARAM_VALUE")}
STATE_MSGS = ("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "ATTITUDE", "ODOMETRY")


def frame(msg_id: int, payload: bytes, sysid: int, compid: int, seq: int = 0) -> bytes:
    """A MAVLink 2 frame with a right CRC around any payload."""
    hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, seq & 0xFF, sysid, compid,
                      msg_id & 0xFFFF, msg_id >> 16)
    crc = x25crc(hdr[1:] + payload)
    crc.accumulate(bytes((mavlink.mavlink_map[msg_id].crc_extra,)))
    return hdr + payload + struct.pack("<H", crc.crc)


class Harness:
    def __init__(self):
        self.port = free_udp_port()
        self.link = PymavlinkLink(f"udpin:127.0.0.1:{self.port}")
        self.vehicle = TinyVehicle(self.port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.n_marker = 0
        done = threading.Event()

        def beat():   # until the link is up and listening
            while not done.wait(0.05):
                self.vehicle.heartbeat()
                self.vehicle.state()
        t = threading.Thread(target=beat, daemon=True)
        t.start()
        try:
            self.link.connect(5.0)
            assert self.link.wait_fresh(None, 5.0) is not None
        finally:
            done.set()
            t.join(2)

    def send(self, datagrams) -> None:
        """From the vehicle's own address (UDP source addresses are easy to forge), so that every
        datagram goes through the parser rather than being dropped for its address."""
        for d in datagrams:
            if d:
                self.vehicle.conn.port.sendto(d, ("127.0.0.1", self.port))

    def sync(self) -> None:
        """Until the link has seen a new marker from the vehicle (everything before it is through)."""
        self.n_marker += 1
        text = f"marker {self.n_marker}"
        msg = mavlink.MAVLink_statustext_message(6, text.encode())
        tr = self.link.transport
        # A truncated frame in the parser's buffer may swallow one marker: send until seen.
        for _ in range(100):
            self.vehicle.send(msg)
            if until(lambda: tr.vehicle._last_text == text, 0.05, every_s=0.001):
                return
        raise AssertionError(f"the link never saw {text!r} (last: {tr.vehicle._last_text!r})")

    def check(self) -> None:
        tr, link = self.link.transport, self.link
        assert all(t.is_alive() for t in tr._threads)
        s = link.latest()
        assert s is not None
        x = s.state
        for v in (x.position_ned_m, x.velocity_ned_m_s, x.attitude_quat, x.rates_frd_rad_s):
            assert np.all(np.isfinite(v)), x
        assert abs(float(np.linalg.norm(x.attitude_quat)) - 1.0) < 1e-6
        c = link.counters
        assert sum(v for k, v in c.by_type.items() if k.startswith("rx.")) == c.rx_messages
        st_ = link.status()
        assert st_ is not None and (st_.system_id, st_.component_id) == (1, 1)

    def close(self) -> None:
        self.sock.close()
        self.vehicle.close()
        self.link.close()


@pytest.fixture(scope="module")
def harness():
    h = Harness()
    yield h
    c = h.link.counters
    print(f"\nmeasured fuzz counters: rx {c.rx_messages} bad {c.rx_bad} rejected {c.rx_rejected} "
          f"wrong_peer {c.wrong_peer} out_of_order {c.out_of_order}")
    h.close()


def _still_takes_state(h: Harness) -> None:
    """After the example the vehicle's real state still gets through."""
    mark = h.link.latest().mark
    for _ in range(100):
        h.vehicle.heartbeat()
        h.vehicle.state()
        if h.link.wait_fresh(mark, 0.05) is not None:
            return
    raise AssertionError("the vehicle's state no longer gets through")


@FUZZ
@given(st.lists(st.binary(min_size=1, max_size=400), min_size=1, max_size=8))
def test_random_datagrams(harness, datagrams):
    harness.send(datagrams)
    harness.sync()
    harness.check()


@st.composite
def valid_frames(draw):
    name = draw(st.sampled_from(sorted(MSGS)))
    mid = MSGS[name]
    size = mavlink.mavlink_map[mid].unpacker.size
    payload = draw(st.binary(min_size=1, max_size=size))
    foreign = draw(st.booleans())
    sysid, compid = ((draw(st.sampled_from([2, 42, 255])), draw(st.integers(0, 255))) if foreign
                     else (1, draw(st.sampled_from([2, 100, 191]))))
    return frame(mid, payload, sysid, compid)


@FUZZ
@given(st.lists(valid_frames(), min_size=1, max_size=10))
def test_valid_frames_with_random_payloads_from_other_peers(harness, frames):
    """Every frame decodes (right CRC) but none is from the vehicle: all ignored, all counted."""
    before = harness.link.counters.wrong_peer
    harness.send(frames)
    harness.sync()
    harness.check()
    assert harness.link.counters.wrong_peer - before == len(frames)


def _pack_attq(t_ms, q, w):
    return struct.pack("<I7f", t_ms, *q, *w)


def _pack_lpn(t_ms, p, v):
    return struct.pack("<I6f", t_ms, *p, *v)


f32 = st.floats(width=32, allow_nan=True, allow_infinity=True)
f32_hostile = st.one_of(st.sampled_from([math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 0.0, 1e-38]), f32)


@FUZZ
@given(st.lists(st.tuples(st.sampled_from(["attq", "lpn"]), st.lists(f32_hostile, min_size=7, max_size=7)),
                min_size=1, max_size=6))
def test_nan_inf_and_huge_fields_from_the_vehicle(harness, msgs):
    """State messages from the vehicle itself with hostile numbers: the non-finite ones are counted
    and dropped before any state reaches the controller; huge finite ones pass as finite numbers
    (the envelope check is the guard against those)."""
    h = harness
    a = h.link.assembler
    before = a.rejected
    expect = 0
    out = []
    for kind, vals in msgs:
        h.vehicle.t_ms += 10                  # newer than the last: not dropped as reordered
        if kind == "attq":
            payload = _pack_attq(h.vehicle.t_ms, vals[:4], vals[4:7])
            q = np.array(vals[:4], dtype=float)
            bad = not np.all(np.isfinite(vals[:7])) or np.linalg.norm(q) < 1e-6
        else:
            payload = _pack_lpn(h.vehicle.t_ms, vals[:3], vals[3:6])
            bad = not np.all(np.isfinite(vals[:6]))
        expect += int(bad)
        mid = MSGS["ATTITUDE_QUATERNION" if kind == "attq" else "LOCAL_POSITION_NED"]
        out.append(frame(mid, payload.rstrip(b"\0") or payload[:1], 1, 1))
    h.send(out)
    h.sync()
    h.check()
    assert a.rejected - before == expect


@FUZZ
@given(st.lists(st.one_of(
    st.builds(lambda t, ap, bm, cm, ss: mavlink.MAVLink_heartbeat_message(t, ap, bm, cm, ss, 3),
              st.integers(0, 255), st.integers(0, 255), st.integers(0, 255), st.integers(0, 2**32 - 1),
              st.integers(0, 255)),
    st.builds(lambda v, l_: mavlink.MAVLink_extended_sys_state_message(v, l_), st.integers(0, 255), st.integers(0, 255)),
    st.builds(lambda f, c: mavlink.MAVLink_odometry_message(0, f, c, 0, 0, -1, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0,
                                                            [math.nan] * 21, [math.nan] * 21, 0, 0, 0),
              st.integers(0, 255), st.integers(0, 255)),
    st.builds(lambda cmd, res: mavlink.MAVLink_command_ack_message(cmd, res), st.integers(0, 65535), st.integers(0, 255)),
), min_size=1, max_size=6))
def test_out_of_range_enums_from_the_vehicle(harness, msgs):
    h = harness
    h.send([m.pack(h.vehicle.conn.mav) for m in msgs])
    h.sync()
    h.check()
    st_ = h.link.status()
    _ = st_.mode.name, st_.armed     # whatever the vehicle said, a status the flight code can read
    _still_takes_state(h)


@FUZZ
@given(st.lists(st.tuples(st.sampled_from(STATE_MSGS + ("HEARTBEAT", "COMMAND_ACK")), st.integers(0, 60)),
                min_size=2, max_size=8), st.integers(0, 3))
def test_truncated_and_concatenated_frames(harness, parts, how):
    """Real frames from the vehicle cut short and glued together in one datagram."""
    h = harness
    m = h.vehicle.conn.mav
    packed = []
    for name, cut in parts:
        h.vehicle.t_ms += 10
        msg = {"ATTITUDE_QUATERNION": lambda: mavlink.MAVLink_attitude_quaternion_message(h.vehicle.t_ms, 1, 0, 0, 0, 0, 0, 0),
               "LOCAL_POSITION_NED": lambda: mavlink.MAVLink_local_position_ned_message(h.vehicle.t_ms, 0, 0, -1, 0, 0, 0),
               "ATTITUDE": lambda: mavlink.MAVLink_attitude_message(h.vehicle.t_ms, 0, 0, 0, 0, 0, 0),
               "ODOMETRY": lambda: mavlink.MAVLink_odometry_message(h.vehicle.t_ms * 1000, 1, 12, 0, 0, -1,
                                                                    [1, 0, 0, 0], 0, 0, 0, 0, 0, 0,
                                                                    [0] * 21, [0] * 21),
               "HEARTBEAT": lambda: mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3),
               "COMMAND_ACK": lambda: mavlink.MAVLink_command_ack_message(511, 0)}[name]()
        buf = msg.pack(m)
        packed.append(buf[:max(1, len(buf) - cut)] if cut else buf)
    blob = b"".join(packed)
    if how == 0:
        h.send([blob])                            # all in one datagram
    elif how == 1:
        h.send(packed)                            # one each
    elif how == 2:
        h.send([blob[i:i + 7] for i in range(0, len(blob), 7)])   # in 7-byte pieces
    else:
        h.send([blob[::-1]])                      # reversed bytes
    h.sync()
    h.check()
    _still_takes_state(h)


# --- the two holes the fuzzing found in pymavlink's UDP handling (offboard/link/datagram.py) -------


def test_a_truncated_header_does_not_eat_the_next_datagrams(harness):
    """Three bytes claiming a 255-byte frame, then the vehicle's state in its own datagrams."""
    h = harness
    before_bad = h.link.counters.rx_bad
    mark = h.link.latest().mark
    for _ in range(20):
        h.send([b"\xfd\xff\x00"])
        h.vehicle.state(pos=(0.5, 0.0, -1.0))
    s = h.link.wait_fresh(mark, 5.0)
    assert s is not None and np.allclose(s.state.position_ned_m, (0.5, 0.0, -1.0))
    h.sync()
    assert h.link.counters.rx_bad - before_bad >= 20         # each stub dropped and counted
    assert h.link.transport._framer.truncated >= 20


def test_senders_other_than_the_vehicle_get_nothing_back(harness):
    from offboard.link.encode import idle_setpoint
    h = harness
    spy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    spy.bind(("127.0.0.1", 0))
    try:
        before = h.link.counters.wrong_address
        spy.sendto(b"hello", ("127.0.0.1", h.port))
        h.sync()                                   # the link has read the spy's datagram
        h.vehicle.state()                          # and the vehicle spoke after it
        h.sync()
        h.link.send_setpoint(idle_setpoint("rates"), 0)
        got = h.vehicle.conn.recv_match(type="SET_ATTITUDE_TARGET", blocking=True, timeout=5.0)
        assert got is not None                     # the vehicle gets our setpoint...
        spy.setblocking(False)
        with pytest.raises(BlockingIOError):       # ...sent at the same moment, and the spy nothing
            spy.recvfrom(4096)
        assert h.link.transport._conn.clients == {h.link.transport._framer.vehicle_addr}
        fr = h.link.transport._framer
        if fr.connected_to is not None:    # Linux: the kernel drops it, the socket is the vehicle's
            assert fr.connected_to == fr.vehicle_addr and h.link.counters.wrong_address == before
        else:                              # elsewhere: dropped unparsed, the vehicle talks
            assert h.link.counters.wrong_address == before + 1
    finally:
        spy.close()
