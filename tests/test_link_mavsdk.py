"""The MAVSDK link over real UDP against the tiny pymavlink vehicle of test_link_pymavlink.

What is checked on the wire: MAVSDK identifies as our onboard controller, its telemetry gives
the state, its action/offboard plugins arm and start offboard, each setpoint maps to the right
message, and MAVSDK's own 20 Hz re-sends never reach the vehicle.
"""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

from offboard.frames import euler_to_quat, quat_to_euler
from offboard.link import open_link
from offboard.link.px4 import OFFBOARD
from offboard.state import AttitudeSetpoint, RatesSetpoint, ThrustTorqueSetpoint
from test_link_pymavlink import TinyVehicle, free_udp_port, wait_for


@pytest.fixture
def pair():
    port = free_udp_port()
    frames = []
    link = open_link("mavsdk", f"udpin://127.0.0.1:{port}", on_frame=lambda raw, t: frames.append(raw))
    vehicle = TinyVehicle(port)
    yield link, vehicle, frames
    link.close()
    vehicle.close()


def test_mavsdk_link_flies_the_protocol_and_keeps_its_resends_off_the_wire(pair):
    link, vehicle, frames = pair
    st = link.connect(5.0)
    assert (st.system_id, st.component_id) == (1, 1)
    assert wait_for(lambda: vehicle.of_type("HEARTBEAT"))
    hb = vehicle.of_type("HEARTBEAT")[0]
    assert (hb.type, hb.autopilot, hb.get_srcComponent()) == (18, 8, 191)

    assert all(s.result.ok for s in link.request_streams(100.0))
    s = link.wait_fresh(None, 2.0)
    assert s is not None
    np.testing.assert_allclose(s.state.position_ned_m, [1, 2, -3])
    assert s.state.euler_rad[2] == pytest.approx(0.5, abs=1e-5)
    assert s.vehicle_time_s > 0

    for _ in range(5):
        link.send_setpoint(RatesSetpoint(0.3, 0.1, 0.0, 0.2), 100)
    assert link.arm(True).ok and vehicle.armed
    assert link.set_mode(OFFBOARD).ok and vehicle.mode == OFFBOARD

    # Stall the controller for 0.6 s (the stall is the stimulus): MAVSDK would re-send the last
    # setpoint about 12 times.
    before = len(vehicle.of_type("SET_ATTITUDE_TARGET"))
    time.sleep(0.6)
    assert wait_for(lambda: link.counters.backend_resends_suppressed >= 5)
    # Two more re-sends tried and kept back after that: any that had got out has reached the vehicle.
    k = link.counters.backend_resends_suppressed
    assert wait_for(lambda: link.counters.backend_resends_suppressed >= k + 2)
    assert len(vehicle.of_type("SET_ATTITUDE_TARGET")) == before
    sent = link.counters.setpoints_sent
    assert len(vehicle.of_type("SET_ATTITUDE_TARGET")) <= sent

    link.send_setpoint(RatesSetpoint(0.4, 0.1, -0.2, 0.3), 200)
    assert wait_for(lambda: len(vehicle.of_type("SET_ATTITUDE_TARGET")) == before + 1)
    m = vehicle.of_type("SET_ATTITUDE_TARGET")[-1]
    assert m.type_mask & 128 and m.thrust == pytest.approx(0.4)
    assert (m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate) == pytest.approx((0.1, -0.2, 0.3), abs=1e-5)

    q = euler_to_quat(0.1, -0.05, 0.5)
    link.send_setpoint(AttitudeSetpoint(0.55, q), 300)
    assert wait_for(lambda: any(not (x.type_mask & 128) for x in vehicle.of_type("SET_ATTITUDE_TARGET")))
    att = [x for x in vehicle.of_type("SET_ATTITUDE_TARGET") if not (x.type_mask & 128)][-1]
    assert quat_to_euler(np.array(att.q)) == pytest.approx((0.1, -0.05, 0.5), abs=1e-4)
    assert att.thrust == pytest.approx(0.55)

    link.send_setpoint(ThrustTorqueSetpoint(0.5, 0.1, -0.2, 0.05), 400)
    assert wait_for(lambda: vehicle.of_type("SET_ACTUATOR_CONTROL_TARGET"))
    act = vehicle.of_type("SET_ACTUATOR_CONTROL_TARGET")[-1]
    assert act.group_mlx == 0
    np.testing.assert_allclose(act.controls[:4], [0.1, -0.2, 0.05, 0.5], atol=1e-6)

    with pytest.raises(ValueError):
        link.send_setpoint(RatesSetpoint(math.nan, 0, 0, 0), 500)
    link.stop_setpoints()
    n = len(vehicle.received)
    time.sleep(0.3)          # a window for setpoints that must not come (nothing to wait for)
    assert not any(x.get_type() in ("SET_ATTITUDE_TARGET", "SET_ACTUATOR_CONTROL_TARGET")
                   for x in vehicle.received[n:])
    assert link.hold().ok and vehicle.mode.name == "AUTO.LOITER"
    assert len(frames) > 100, "every frame in and out reaches the log sink"
