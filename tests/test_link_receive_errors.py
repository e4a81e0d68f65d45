"""What the receive path does with an exception of its own (a bug) versus bad input, over real UDP.

NaN and infinity on the wire are bad input: the state assembler drops them and they count as
``not_finite``. An exception raised by our own handler or decoder is a programming error: it
must be said (``internal_errors`` and one notice naming the exception and where it was raised),
never pass for NaN input or garbage, and the receive thread must go on (it carries the ACKs a
failsafe landing needs).
"""
from __future__ import annotations

import math
import os
import struct
import warnings

import pytest

os.environ.setdefault("MAVLINK20", "1")

from offboard.cli.demo import free_udp_port  # noqa: E402
from offboard.link import fastpath  # noqa: E402
from offboard.link.assembler import MAV_FRAME_BODY_FRD, StateAssembler  # noqa: E402
from offboard.link.pymavlink_link import PymavlinkLink  # noqa: E402
from offboard.link.trust import ADMIT_HEARTBEATS  # noqa: E402
from test_trust_offboard_helpers import TinyVehicle  # noqa: E402
from waiting import until  # noqa: E402


def _linked(notices: list[str]):
    port = free_udp_port()
    link = PymavlinkLink(f"udpin:127.0.0.1:{port}", on_notice=notices.append)
    vehicle = TinyVehicle(port)
    link.transport.open()
    sent = []

    def heartbeat_and_state():              # what it takes to be taken for the vehicle, over ADMIT_WINDOW_S
        sent.append(1)
        vehicle.heartbeat()
        vehicle.state()

    assert until(lambda: link.status() is not None, 20.0, every_s=0.1, poke=heartbeat_and_state)
    assert len(sent) >= ADMIT_HEARTBEATS
    # Every HEARTBEAT sent is through (none left in the socket for the tests' own handlers).
    assert until(lambda: link.transport.counters.by_type.get("rx.HEARTBEAT", 0) >= len(sent), 10.0)
    return link, vehicle


def test_a_handler_bug_is_said_and_not_counted_as_nan_input():
    notices: list[str] = []
    link, vehicle = _linked(notices)
    tr = link.transport

    def broken(msg):
        if msg.get_type() == "HEARTBEAT":
            return None.no_such_attribute       # AttributeError: a bug, not bad input

    tr.handlers.append(broken)
    try:
        for _ in range(3):
            vehicle.heartbeat()
        assert until(lambda: tr.counters.internal_errors >= 3, 10.0), tr.counters
        assert link.counters.rx_rejected == 0
        said = [n for n in notices if "internal error" in n]
        assert len(said) == 1, notices                      # once per place and kind
        assert "HEARTBEAT handler" in said[0] and "AttributeError" in said[0]
        assert "test_link_receive_errors.py" in said[0]    # where it was raised
        # The receive thread went on: NaN state is still counted as NaN input, and good state lands.
        vehicle.state(pos=(math.nan, 0.0, -1.0))
        assert until(lambda: link.counters.rx_rejected >= 1, 10.0)
        vehicle.state(pos=(1.0, 2.0, -3.0))
        assert until(lambda: link.latest() is not None, 10.0)
        assert tr.counters.internal_errors == 3
    finally:
        link.close()
        vehicle.close()


@pytest.mark.parametrize("error", [TypeError, struct.error])
def test_a_fast_path_bug_is_said_and_not_counted_as_garbage(error):
    """A decoder that raises (even struct.error, which garbage would raise inside pymavlink) is
    our bug: said and counted as internal, never as a bad frame."""
    notices: list[str] = []
    link, vehicle = _linked(notices)
    tr = link.transport

    def broken_decoder(frame):
        raise error("a decoder bug")

    decoder, key, handler = tr.receiver._fast[fastpath.MSG_ID_LOCAL_POSITION_NED]
    tr.receiver._fast[fastpath.MSG_ID_LOCAL_POSITION_NED] = (broken_decoder, key, handler)
    try:
        bad_before = tr.counters.rx_bad
        vehicle.state()
        assert until(lambda: tr.counters.internal_errors >= 1, 10.0), tr.counters
        assert tr.counters.rx_bad == bad_before
        assert any("LOCAL_POSITION_NED decoder" in n and f"{error.__name__}: a decoder bug" in n
                   for n in notices), notices
        vehicle.heartbeat()                                  # and the receive thread went on
        n_hb = tr.counters.by_type.get("rx.HEARTBEAT", 0)
        vehicle.heartbeat()
        assert until(lambda: tr.counters.by_type.get("rx.HEARTBEAT", 0) > n_hb, 10.0)
    finally:
        link.close()
        vehicle.close()


def test_an_exception_while_dispatching_is_said_and_the_receive_thread_goes_on():
    """What runs for a frame outside the handlers (the tlog sink, tracking, admission, EVENT
    handlers) raising once must not end the receive thread (it carries the ACKs a failsafe
    landing needs): counted and said as a bug, and the next frames are taken as before."""
    notices: list[str] = []
    link, vehicle = _linked(notices)
    tr = link.transport
    failures = []

    def broken_sink(raw, _t_wall):
        if raw[0] == 0xFD and raw[6] == 1 and raw[7] == 0 and not failures:   # the vehicle's HEARTBEAT, once
            failures.append(raw)
            raise ValueError("a tlog writer bug")

    tr.log.on_frame = broken_sink
    try:
        vehicle.heartbeat()
        assert until(lambda: tr.counters.internal_errors >= 1, 10.0), tr.counters
        assert any("dispatching HEARTBEAT" in n and "ValueError: a tlog writer bug" in n for n in notices), notices
        n_hb = tr.counters.by_type.get("rx.HEARTBEAT", 0)
        vehicle.heartbeat()
        assert until(lambda: tr.counters.by_type.get("rx.HEARTBEAT", 0) > n_hb, 10.0)
        assert tr.counters.internal_errors == 1
    finally:
        link.close()
        vehicle.close()


def test_a_nan_or_infinite_state_is_dropped_without_a_numpy_warning():
    a = StateAssembler()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        a.attitude((math.nan, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1.0)
        a.attitude((1e200, 1e200, 0.0, 0.0), (0.0, 0.0, 0.0), 1.1)
        a.attitude((0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1.2)
        a.attitude((1.0, 0.0, 0.0, 0.0), (math.inf, 0.0, 0.0), 1.3)
        a.attitude_euler(math.nan, 0.0, 0.0, (0.0, 0.0, 0.0), 1.4)
        a.position((math.nan, 0.0, 0.0), (0.0, 0.0, 0.0), 1.5)
        a.position((0.0, 0.0, 0.0), (0.0, -math.inf, 0.0), 1.6)
    assert a.rejected == 7 and a.latest() is None


def test_odometry_with_a_broken_quaternion_is_dropped_whole_without_a_warning():
    # A body-frame velocity cannot be rotated with a quaternion that is NaN, infinite, zero or
    # overflows when squared: the message is dropped whole (not its attitude only, with its
    # velocity taken unrotated as NED), counted as bad input, and numpy says nothing.
    a = StateAssembler()
    bad = ([math.nan, 0, 0, 0], [math.inf, 0, 0, 0], [1e200, 1e200, 0, 0], [0, 0, 0, 0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for i, q in enumerate(bad):
            a.odometry([0, 0, 0], q, [1, 2, 3], [0, 0, 0], 1.0 + i, MAV_FRAME_BODY_FRD)
    assert a.latest() is None
    assert a.rejected == len(bad)
    # A good one, yawed 90 degrees: body forward is NED east.
    c = math.cos(math.pi / 4)
    a.odometry([0, 0, 0], [c, 0, 0, c], [1, 0, 0], [0, 0, 0], 10.0, MAV_FRAME_BODY_FRD)
    s = a.latest()
    assert s is not None
    assert abs(s.state.velocity_ned_m_s[0]) < 1e-12 and abs(s.state.velocity_ned_m_s[1] - 1.0) < 1e-12

