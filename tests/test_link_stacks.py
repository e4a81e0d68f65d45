"""The flight-stack profiles (offboard.link.stack): chosen from HEARTBEAT.autopilot, each naming its
modes, its handshake, its landing and what its parameters mean; and sim_bridge's ArduCopter rules.
No socket, no vehicle."""
from __future__ import annotations

import math

import numpy as np
import pytest

from offboard.flight import cancel_angle_boost
from offboard.link.ardupilot import ARDUCOPTER, GUIDED_NOGPS, LAND, CopterMode
from offboard.link.encode import TYPE_MASK_ATTITUDE, TYPE_MASK_RATES
from offboard.link.px4 import LAND as PX4_LAND, OFFBOARD, PX4_STACK, Px4Mode
from offboard.link.stacks import flight_stack, stack_named
from offboard.link.param_wire import decode_param_value
from offboard.state import RatesSetpoint


def test_the_heartbeat_autopilot_chooses_the_stack():
    assert flight_stack(3) is ARDUCOPTER and flight_stack(12) is PX4_STACK
    assert flight_stack(0) is PX4_STACK           # generic autopilots speak PX4's modes here (sim_bridge's default)
    assert stack_named("ArduCopter") is ARDUCOPTER and stack_named("PX4") is PX4_STACK


def test_modes_decode_and_encode_per_stack():
    assert ARDUCOPTER.decode_mode(20) == GUIDED_NOGPS and GUIDED_NOGPS.name == "GUIDED_NOGPS"
    assert ARDUCOPTER.decode_mode(9).name == "LAND" and CopterMode(99).name == "mode99"
    assert GUIDED_NOGPS.do_set_mode_params == (20.0, 0.0) and LAND.do_set_mode_params == (9.0, 0.0)
    assert PX4_STACK.decode_mode(OFFBOARD.custom_mode) == OFFBOARD
    assert PX4_LAND.do_set_mode_params == (4.0, 6.0) and Px4Mode(4, 6).name == "AUTO.LAND"
    assert ARDUCOPTER.offboard_mode == GUIDED_NOGPS and ARDUCOPTER.land_mode == LAND
    assert ARDUCOPTER.mode_before_arming and ARDUCOPTER.disarms_after_landing and not ARDUCOPTER.has_events
    assert not PX4_STACK.mode_before_arming and PX4_STACK.has_events and PX4_STACK.preflight_params == ("MPC_THR_HOVER",)


def test_px4_hover_thrust_comes_from_mpc_thr_hover():
    pre = PX4_STACK.preflight({"MPC_THR_HOVER": 0.55}, "rates")
    assert pre.refusal is None and pre.hover_thrust == 0.55 and not pre.cancel_angle_boost and pre.notes == ()
    assert pre.learn_hover_thrust                      # a setting: learnt in flight from there
    for bad in (None, 0.0, 1.0):           # not served, or not a hover thrust: the file's rotor curve
        pre = PX4_STACK.preflight({"MPC_THR_HOVER": bad}, "attitude")
        assert pre.refusal is None and pre.hover_thrust is None and "MPC_THR_HOVER" in pre.notes[0]
        assert not pre.learn_hover_thrust
    assert any("MPC_THR_HOVER" in n for n in PX4_STACK.readiness({"MPC_THR_HOVER": 0.5})[1])


def test_output_modes_arducopter_takes():
    assert ARDUCOPTER.output_modes(64) == {"thrust-torque": False, "rates": True, "attitude": True}
    assert ARDUCOPTER.output_modes(None)["thrust-torque"] is False       # refused even without AUTOPILOT_VERSION
    why = ARDUCOPTER.mode_refusal("thrust-torque", 64 | 1024, "v4.7.0-dev")
    assert "ArduCopter v4.7.0-dev" in why and "use --mode rates" in why
    # what encode.py sends is what GUIDED_NOGPS takes: three rates (128) or attitude (7)
    assert TYPE_MASK_RATES == 128 and TYPE_MASK_ATTITUDE == 7


def test_guid_options_decide_whether_thrust_is_thrust():
    ok = {"GUID_OPTIONS": 8.0, "GUID_TIMEOUT": 3.0, "MOT_THST_HOVER": 0.39, "MOT_THST_EXPO": 0.65,
          "ATC_ANGLE_BOOST": 1.0}
    pre = ARDUCOPTER.preflight(ok, "rates")
    assert pre.refusal is None and pre.hover_thrust == 0.39 and pre.cancel_angle_boost
    assert ARDUCOPTER.preflight(dict(ok, GUID_OPTIONS=9.0), "rates").refusal is None
    assert not ARDUCOPTER.preflight(dict(ok, ATC_ANGLE_BOOST=0.0), "rates").cancel_angle_boost
    why = ARDUCOPTER.preflight(dict(ok, GUID_OPTIONS=1.0), "rates").refusal
    assert "GUID_OPTIONS is 1" in why and "climb rate" in why and "GUID_OPTIONS = 9" in why and "--set-guid-options" in why
    assert "did not serve GUID_OPTIONS" in ARDUCOPTER.preflight(dict(ok, GUID_OPTIONS=None), "rates").refusal
    assert ARDUCOPTER.preflight_fixes(dict(ok, GUID_OPTIONS=1.0)) == {"GUID_OPTIONS": 9.0}
    assert ARDUCOPTER.preflight_fixes(ok) == {}
    assert ARDUCOPTER.preflight(dict(ok, MOT_THST_HOVER=0.0), "rates").hover_thrust is None
    assert "GUID_TIMEOUT is 3 s" in ARDUCOPTER.preflight(ok, "rates").warnings[0]       # rates keep turning
    assert ARDUCOPTER.preflight(ok, "attitude").warnings == ()
    assert ARDUCOPTER.preflight(dict(ok, GUID_TIMEOUT=0.5), "rates").warnings == ()
    problems, notes = ARDUCOPTER.readiness(dict(ok, GUID_OPTIONS=0.0))
    assert problems and "GUID_OPTIONS is 0" in problems[0] and any("GUID_TIMEOUT" in n for n in notes)


def test_parameters_cast_or_bytewise():
    import struct
    assert decode_param_value(8.0, 6, bytewise=False) == 8.0        # ArduPilot: cast
    assert decode_param_value(struct.unpack("<f", struct.pack("<i", 8))[0], 6) == 8.0   # PX4: bytewise


def test_angle_boost_is_cancelled_by_the_cosine_of_the_tilt():
    tilt = math.radians(20.0)
    q = np.array([math.cos(tilt / 2), math.sin(tilt / 2), 0.0, 0.0])        # 20 deg of roll
    sp = cancel_angle_boost(RatesSetpoint(thrust=0.4, roll_rate_rad_s=0.1, pitch_rate_rad_s=0.0,
                                          yaw_rate_rad_s=0.0), q)
    assert sp.thrust == pytest.approx(0.4 * math.cos(tilt)) and sp.roll_rate_rad_s == 0.1


def test_sim_bridge_arducopter_takes_what_guided_nogps_takes():
    from offboard.config import load_config
    from sim_bridge.ardupilot_stack import ArduCopterStack
    from sim_bridge.flight_stack import ACCEPTED, DENIED, FAILED, SetpointError
    cfg = load_config("configs/ardupilot_quad.toml")
    fs = ArduCopterStack(cfg.vehicle, {"SIM_EST_SETTLE_T": 1.0})
    assert fs.autopilot == 3 and fs.custom_mode() == 0 and not fs.bytewise("GUID_OPTIONS")
    assert fs.params["GUID_OPTIONS"] == 0.0 and fs.params["MOT_THST_HOVER"] == pytest.approx(0.39, abs=0.005)
    for mask in (TYPE_MASK_RATES, TYPE_MASK_ATTITUDE, 0):
        fs.screen_setpoint("SET_ATTITUDE_TARGET", mask)
    for mask in (3, 128 | 1, 64, 7 | 64, 128 | 7):
        with pytest.raises(SetpointError):
            fs.screen_setpoint("SET_ATTITUDE_TARGET", mask)
    for message in ("SET_ACTUATOR_CONTROL_TARGET", "SET_POSITION_TARGET_LOCAL_NED"):
        with pytest.raises(SetpointError):
            fs.screen_setpoint(message, 0)
    assert fs.command_arm(True, False) == FAILED           # estimator not ready: "PreArm: ..."
    assert fs.events[-1][1].startswith("PreArm:")
    assert fs.command_set_mode(1, 20, 0) == ACCEPTED and fs.custom_mode() == 20   # on the ground, no setpoints
    assert fs.command_set_mode(1, 77, 0) == DENIED
    fs.estimator_ready = True
    assert fs.command_arm(True, False) == ACCEPTED and fs.armed
