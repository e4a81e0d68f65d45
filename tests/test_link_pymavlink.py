"""The pymavlink link over real UDP against a tiny PX4-like vehicle written here with pymavlink.

The vehicle answers commands with COMMAND_ACK, sends HEARTBEAT, ATTITUDE_QUATERNION and
LOCAL_POSITION_NED, and records what it receives, so each link duty is checked on the wire.
"""
from __future__ import annotations

import math
import os
import socket
import threading
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from offboard.link import NoHeartbeatError, normalize_url, open_link  # noqa: E402
from offboard.link.encode import NotFiniteSetpoint, TYPE_MASK_ATTITUDE, TYPE_MASK_RATES  # noqa: E402
from offboard.link.px4 import HOLD, OFFBOARD, Px4Mode  # noqa: E402
from offboard.state import AttitudeSetpoint, RatesSetpoint, ThrustTorqueSetpoint  # noqa: E402
from offboard.cli.demo import free_udp_port
from offboard.link.trust import ADMIT_HEARTBEATS  # noqa: E402
from waiting import until


class TinyVehicle:
    """Sends to 127.0.0.1:port like PX4 SITL; answers whoever talks back."""

    def __init__(self, port: int, refuse_arm_times: int = 0, state_hz: float = 100.0):
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1,
                                               source_component=1, dialect="common")
        self.refuse_arm_times = refuse_arm_times
        self.state_hz = state_hz
        self.armed = False
        self.mode = Px4Mode(4, 3)
        self.received: list = []
        self.send_state = True
        self.send_heartbeat = True
        self.garbage = False
        self._stop = threading.Event()
        self._t0 = time.monotonic()
        self.threads = [threading.Thread(target=f, daemon=True) for f in (self._tx, self._rx)]
        for t in self.threads:
            t.start()

    def close(self):
        self._stop.set()
        for t in self.threads:
            t.join(1)
        self.conn.close()

    def _ms(self) -> int:
        return int((time.monotonic() - self._t0) * 1000)

    def _tx(self):
        next_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if self.send_heartbeat and now >= next_hb:
                base = 1 | (128 if self.armed else 0)
                self.conn.mav.heartbeat_send(2, 12, base, self.mode.custom_mode, 4, 3)
                next_hb = now + 0.2
            if self.send_state:
                q = [math.cos(0.25), 0.0, 0.0, math.sin(0.25)]      # yaw 0.5 rad
                self.conn.mav.attitude_quaternion_send(self._ms(), *q, 0.01, 0.02, 0.03)
                self.conn.mav.local_position_ned_send(self._ms(), 1.0, 2.0, -3.0, 0.1, 0.2, 0.3)
            if self.garbage:
                self.conn.write(b"\xfd\x09garbage-not-mavlink\x00\x01")
            self._stop.wait(1.0 / self.state_hz)

    def _rx(self):
        while not self._stop.is_set():
            m = self.conn.recv_match(blocking=True, timeout=0.05)
            if m is None or m.get_type() == "BAD_DATA":
                continue
            self.received.append(m)
            if m.get_type() == "COMMAND_LONG":
                self._command(m)

    def _command(self, m):
        result = 0
        if m.command == 400:
            if m.param1 == 1 and self.refuse_arm_times > 0:
                self.refuse_arm_times -= 1
                result = 1
            else:
                self.armed = m.param1 == 1
        elif m.command == 176:
            self.mode = Px4Mode(int(m.param2), int(m.param3))
        elif m.command == 511:
            result = 0
        else:
            result = 3
        self.conn.mav.command_ack_send(m.command, result)

    def of_type(self, name):
        return [m for m in list(self.received) if m.get_type() == name]


def wait_for(cond, timeout_s=5.0):
    return until(cond, timeout_s, every_s=0.01)


@pytest.fixture
def pair():
    port = free_udp_port()
    frames = []
    link = open_link("pymavlink", f"udpin:127.0.0.1:{port}", on_frame=lambda raw, t: frames.append(raw))
    vehicle = TinyVehicle(port)
    yield link, vehicle, frames
    link.close()
    vehicle.close()


def test_connect_identifies_as_onboard_controller_and_finds_vehicle(pair):
    link, vehicle, frames = pair
    st = link.connect(5.0)
    assert (st.system_id, st.component_id) == (1, 1)
    assert st.mode == HOLD and not st.armed
    assert wait_for(lambda: vehicle.of_type("HEARTBEAT"))
    hb = vehicle.of_type("HEARTBEAT")[0]
    assert (hb.type, hb.autopilot, hb.get_srcComponent()) == (18, 8, 191)
    assert frames, "frames reach the log sink"


def test_no_heartbeat_gives_a_clear_error():
    port = free_udp_port()
    link = open_link("pymavlink", f"udpin:127.0.0.1:{port}")
    try:
        with pytest.raises(NoHeartbeatError, match="no HEARTBEAT .* within 0.3 s"):
            link.connect(0.3)
    finally:
        link.close()


def test_streams_requested_with_ack_and_state_assembled_with_ages(pair):
    link, vehicle, _ = pair
    link.connect(5.0)
    results = link.request_streams(200.0)
    assert [r.message for r in results] == ["ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "EXTENDED_SYS_STATE"]
    assert all(r.result.ok for r in results)
    req = {int(m.param1): m.param2 for m in vehicle.of_type("COMMAND_LONG") if m.command == 511}
    assert req[31] == pytest.approx(5000.0) and req[32] == pytest.approx(5000.0)
    s = link.wait_fresh(None, 2.0)
    assert s is not None
    np.testing.assert_allclose(s.state.position_ned_m, [1, 2, -3])
    np.testing.assert_allclose(s.state.velocity_ned_m_s, [0.1, 0.2, 0.3], rtol=1e-6)
    np.testing.assert_allclose(s.state.rates_frd_rad_s, [0.01, 0.02, 0.03], rtol=1e-6)
    assert s.state.euler_rad[2] == pytest.approx(0.5, abs=1e-6)
    assert 0 <= s.state.age_s < 1.0 and s.vehicle_time_s > 0
    s2 = link.wait_fresh(s.mark, 2.0)
    assert s2 is not None and s2.is_newer_than(s.mark)


def test_stale_state_is_never_reported_fresh(pair):
    link, vehicle, _ = pair
    link.connect(5.0)
    s = link.wait_fresh(None, 2.0)
    vehicle.send_state = False
    last = link.latest()
    for _ in range(20):      # until datagrams already on their way have landed
        newer = link.wait_fresh(last.mark, 0.2)
        if newer is None:
            break
        last = newer
    assert link.wait_fresh(last.mark, 0.2) is None
    assert link.latest().state.age_s >= 0.2
    assert s.mark <= last.mark


def test_commands_wait_for_ack_and_retry_temporary_rejection(pair):
    link, vehicle, _ = pair
    vehicle.refuse_arm_times = 1
    link.connect(5.0)
    r = link.arm(True, retries=3)
    assert r.ok and r.attempts == 2 and vehicle.armed
    r = link.set_mode(OFFBOARD)
    assert r.ok and vehicle.mode == OFFBOARD
    assert wait_for(lambda: link.status().mode == OFFBOARD and link.status().armed)
    r = link.command_long(12345, (), what="nonsense", retries=1)
    assert r.result == 3 and "UNSUPPORTED" in r.describe()


def test_setpoints_encode_per_mode_and_nan_never_leaves(pair):
    link, vehicle, _ = pair
    link.connect(5.0)
    link.send_setpoint(ThrustTorqueSetpoint(0.5, 0.1, -0.2, 0.3), 1234)
    link.send_setpoint(RatesSetpoint(0.4, 0.1, 0.2, 0.3), 1235)
    link.send_setpoint(AttitudeSetpoint(0.6, np.array([1.0, 0.0, 0.0, 0.0])), 1236)
    with pytest.raises(NotFiniteSetpoint):
        link.send_setpoint(RatesSetpoint(math.nan, 0, 0, 0), 1237)
    assert wait_for(lambda: len(vehicle.of_type("SET_ATTITUDE_TARGET")) == 2
                    and vehicle.of_type("SET_ACTUATOR_CONTROL_TARGET"))
    act = vehicle.of_type("SET_ACTUATOR_CONTROL_TARGET")[0]
    np.testing.assert_allclose(act.controls[:4], [0.1, -0.2, 0.3, 0.5], rtol=1e-6)
    assert act.group_mlx == 0
    rates, att = vehicle.of_type("SET_ATTITUDE_TARGET")
    assert rates.type_mask == TYPE_MASK_RATES == 128 and rates.thrust == pytest.approx(0.4)
    assert (rates.body_roll_rate, rates.body_pitch_rate) == pytest.approx((0.1, 0.2))
    assert att.type_mask == TYPE_MASK_ATTITUDE == 7 and att.time_boot_ms == 1236
    assert link.counters.setpoints_sent == 3


def test_garbage_on_the_wire_is_counted_and_dropped(pair):
    link, vehicle, _ = pair
    link.connect(5.0)
    vehicle.garbage = True
    assert wait_for(lambda: link.counters.rx_bad > 5)
    vehicle.garbage = False
    s = link.latest()
    assert link.wait_fresh(s.mark, 1.0) is not None


def test_url_forms():
    assert normalize_url("udpin://0.0.0.0:14540") == "udpin:0.0.0.0:14540"
    assert normalize_url("udpin:0.0.0.0:14540") == "udpin:0.0.0.0:14540"
    assert normalize_url("serial:///dev/ttyUSB0") == "/dev/ttyUSB0"


class OdometryVehicle:
    """Sends HEARTBEAT and only ODOMETRY (velocity in body FRD, as PX4's ODOMETRY does): no
    ATTITUDE_QUATERNION, no LOCAL_POSITION_NED."""

    def __init__(self, port: int, yaw_rad: float, vel_body=(1.0, 0.0, 0.0)):
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1,
                                               source_component=1, dialect="common")
        self.q = [math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2)]
        self.vel_body = vel_body
        self.reset_counter = 0          # the estimator's resets, as PX4's EKF2 counts them
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._tx, daemon=True)
        self._t.start()

    def _tx(self):
        t0, next_hb = time.monotonic(), 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                self.conn.mav.heartbeat_send(2, 12, 1, 0, 3)
                next_hb = now + 0.5
            self.conn.mav.odometry_send(int((now - t0) * 1e6), 1, 12, 4.0, -2.0, -1.5, self.q,
                                        *self.vel_body, 0.01, 0.02, 0.03, [math.nan] * 21, [math.nan] * 21,
                                        self.reset_counter, 0, 100)
            time.sleep(0.01)

    def close(self):
        self._stop.set()
        self._t.join(1)
        self.conn.close()


def test_odometry_alone_gives_the_state_with_body_velocity_turned_to_ned():
    port = free_udp_port()
    link = open_link("pymavlink", f"udpin:127.0.0.1:{port}")
    vehicle = OdometryVehicle(port, yaw_rad=math.pi / 2)     # facing east, moving forward at 1 m/s
    try:
        link.connect(5.0)
        s = link.wait_fresh(None, 3.0)
        assert s is not None, "no state from ODOMETRY alone"
        s = link.wait_fresh(s.mark, 1.0)
        assert s is not None, "ODOMETRY must keep the state fresh"
        np.testing.assert_allclose(s.state.position_ned_m, [4.0, -2.0, -1.5])
        np.testing.assert_allclose(s.state.velocity_ned_m_s, [0.0, 1.0, 0.0], atol=1e-6)   # east
        np.testing.assert_allclose(s.state.rates_frd_rad_s, [0.01, 0.02, 0.03], rtol=1e-6)
        assert s.state.euler_rad[2] == pytest.approx(math.pi / 2, abs=1e-6)
        assert link.counters.by_type.get("rx.ODOMETRY", 0) > 0
        assert s.state.estimate_resets == 0
        vehicle.reset_counter = 7       # EKF2 reset: the counter reaches the state the controller sees
        assert until(lambda: (n := link.wait_fresh(None, 1.0)) is not None and n.state.estimate_resets == 7, 3.0)
    finally:
        link.close()
        vehicle.close()


def test_a_busy_poll_reads_only_what_waits():
    """The loop's poll asks the socket first (poll(2)): nothing waiting, no read; a state's two
    datagrams, two reads and no third that fails; a truncated frame is counted and dropped."""
    port = free_udp_port()
    link = open_link("pymavlink", f"udpin:127.0.0.1:{port}", busy_poll_s=0.001)
    veh = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    veh.bind(("127.0.0.1", 0))
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    to = ("127.0.0.1", port)

    def send_state(ms):
        veh.sendto(mavlink.MAVLink_attitude_quaternion_message(ms, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3).pack(mav), to)
        veh.sendto(mavlink.MAVLink_local_position_ned_message(ms, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0).pack(mav), to)

    try:
        tr = link.transport
        tr.open()
        # What it takes to be taken for the vehicle (offboard.link.trust.PeerAdmission): HEARTBEATs
        # and state over ADMIT_WINDOW_S.
        sent = []

        def heartbeat_and_state():
            sent.append(1)
            veh.sendto(mavlink.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3).pack(mav), to)
            send_state(min(len(sent), 50))

        assert until(lambda: tr.status() is not None, 20.0, every_s=0.1, poke=heartbeat_and_state)
        assert len(sent) >= ADMIT_HEARTBEATS
        assert tr.can_pump
        # Only the pumping thread reads, as while the receive thread stands aside (PUMP_HOLD_S).
        tr._stop.set()
        for t in tr._threads:
            t.join(2.0)
        # What the receive thread had not read yet when it stopped (the last state's frames).
        assert until(lambda: tr.poll() == 0, 5.0)
        reads = []

        class CountingSocket:       # every read of the socket, whichever path makes it
            def __init__(self, sock):
                self._sock = sock

            def recv(self, *a):
                reads.append(1)
                return self._sock.recv(*a)

            def recvfrom(self, *a):
                reads.append(1)
                return self._sock.recvfrom(*a)

            def __getattr__(self, name):
                return getattr(self._sock, name)

        tr._conn.port = CountingSocket(tr._conn.port)
        assert tr.poll() == 0 and reads == []
        send_state(100)
        assert tr.poll() == 2 and len(reads) == 2
        s = link.latest()
        assert s is not None and s.vehicle_time_s == pytest.approx(0.1)
        np.testing.assert_allclose(s.state.position_ned_m, [1.0, 2.0, -3.0])
        bad = tr.counters.rx_bad
        veh.sendto(b"\xfd\x30\x00\x00\x07\x01\x01\x20\x00\x00", to)       # a header claiming 48 bytes
        send_state(101)
        for _ in range(5):
            tr.poll()
        assert tr.counters.rx_bad > bad
        assert link.latest().vehicle_time_s == pytest.approx(0.101)
    finally:
        link.close()
        veh.close()
