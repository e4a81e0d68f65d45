"""The flight stack in-process: wire normalization, the mixer, setpoint validation, PX4's
HEARTBEAT base_mode values."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from offboard.config import load_config
from offboard.model import Mixer, max_collective_n, max_torques
from sim_bridge.flight_stack import (Cascade, FlightStack, SetpointError, parse_actuator_target,
                                     parse_attitude_target, parse_position_target)
from sim_bridge.plant import BodyState

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ["seed.toml", "x500.toml", "sih_quadx.toml"]


@pytest.mark.parametrize("name", CONFIGS)
def test_float_mixer_is_offboard_mixer(name):
    v = load_config(ROOT / "configs" / name).vehicle
    cas = Cascade(v, 0.004)
    rng = np.random.default_rng(0)
    for _ in range(2000):
        w = np.array([rng.uniform(0, 4 * v.max_rotor_thrust_n),
                      *(rng.normal(0, 0.15, 3) * np.array(cas.max_torque_nm))])
        np.testing.assert_allclose(cas.mix(w[0], w[1:]), cas.mixer.mix(w), atol=1e-12)


def armed_offboard(v) -> FlightStack:
    fs = FlightStack(v)
    fs.estimator_ready = True
    fs.tick(BodyState(), True, False)
    assert fs.command_set_mode(1, 6, 0) == 0
    fs.accept_setpoint(parse_attitude_target(128, (1, 0, 0, 0), (0, 0, 0), 0.1, None, 0.0))
    assert fs.command_arm(True, False) == 0
    return fs


@pytest.mark.parametrize("name", CONFIGS)
def test_actuator_setpoint_denormalized_as_reference_says(name):
    v = load_config(ROOT / "configs" / name).vehicle
    fs = armed_offboard(v)
    fs.accept_setpoint(parse_actuator_target(0, [0.1, -0.2, 0.05, 0.5, 0, 0, 0, 0], 0.0))
    rotors = fs.tick(BodyState(t_s=0.004), True, False)
    Mmax = max_torques(v)
    wrench = np.array([0.5 * max_collective_n(v), 0.1 * Mmax[0], -0.2 * Mmax[1], 0.05 * Mmax[2]])
    np.testing.assert_allclose(rotors, Mixer.for_vehicle(v).mix(wrench), atol=1e-12)


def test_rates_thrust_is_fraction_of_four_u_max():
    v = load_config(ROOT / "configs" / "x500.toml").vehicle
    fs = armed_offboard(v)
    fs.accept_setpoint(parse_attitude_target(128, (1, 0, 0, 0), (0, 0, 0), 0.4, None, 0.0))
    rotors = fs.tick(BodyState(t_s=0.004), True, False)
    assert sum(rotors) == pytest.approx(0.4 * 4 * v.max_rotor_thrust_n)


def test_base_mode_values_match_px4():
    v = load_config(ROOT / "configs" / "x500.toml").vehicle
    fs = FlightStack(v)
    assert fs.base_mode() == 29 and fs.custom_mode() == (4 << 16) | (3 << 24)
    fs.estimator_ready = True
    fs.command_set_mode(1, 6, 0)
    assert fs.base_mode() == 17 and fs.custom_mode() == 6 << 16
    fs.accept_setpoint(parse_attitude_target(7, (1, 0, 0, 0), (0, 0, 0), 0.5, None, 0.0))
    fs.command_arm(True, False)
    assert fs.base_mode() == 145
    fs.accept_setpoint(parse_attitude_target(128, (1, 0, 0, 0), (0, 0, 0), 0.5, None, 0.0))
    assert fs.base_mode() == 129
    fs.landed = False
    fs.t_s = 5.0
    fs._state_machine()
    assert fs.failsafe and fs.mode == "AUTO.LOITER" and fs.base_mode() == 157


def test_setpoint_validation():
    nan, inf = float("nan"), float("inf")
    bad = [
        lambda: parse_attitude_target(128, (1, 0, 0, 0), (nan, 0, 0), 0.5, None, 0),
        lambda: parse_attitude_target(7, (1, 0, 0, 0), (0, 0, 0), inf, None, 0),
        lambda: parse_attitude_target(7, (2, 0, 0, 0), (0, 0, 0), 0.5, None, 0),
        lambda: parse_attitude_target(7, (1, 0, 0, 0), (0, 0, 0), 1.5, None, 0),
        lambda: parse_attitude_target(64 | 128, (1, 0, 0, 0), (0, 0, 0), 0, None, 0),
        lambda: parse_actuator_target(0, [0, 0, 0, nan, 0, 0, 0, 0], 0),
        lambda: parse_actuator_target(0, [-1.5, 0, 0, 0.5, 0, 0, 0, 0], 0),
        lambda: parse_actuator_target(1, [0, 0, 0, 0.5, 0, 0, 0, 0], 0),
        lambda: parse_position_target(1, 0, (nan, 0, 0), (0, 0, 0), (0, 0, 0), 0, 0, 0, (0, 0, 0), 0),
        lambda: parse_position_target(1, 0b111111111111, (0, 0, 0), (0, 0, 0), (0, 0, 0), 0, 0, 0, (0, 0, 0), 0),
        lambda: parse_position_target(5, 0, (0, 0, 0), (0, 0, 0), (0, 0, 0), 0, 0, 0, (0, 0, 0), 0),
    ]
    for make in bad:
        with pytest.raises(SetpointError):
            make()
    # Ignored fields may hold anything, NaN included (MAVSDK sends NaN there).
    sp = parse_position_target(1, 0b110111000111, (nan, nan, nan), (1.0, 2.0, 0.0), (nan, nan, nan),
                               nan, 0.0, 0.0, (0, 0, 0), 0.0)
    assert sp.position_ned_m is None and sp.velocity_ned_m_s == (1.0, 2.0, 0.0) and sp.yaw_rad is None
    # Body frame velocities turn with the vehicle's yaw.
    sp = parse_position_target(8, 0b110111000111, (0, 0, 0), (1.0, 0.0, 0.0), (0, 0, 0), 0, 0, 0,
                               (0, 0, 0), math.pi / 2)
    assert sp.velocity_ned_m_s == pytest.approx((0.0, 1.0, 0.0))
    q = parse_attitude_target(7, (1.01, 0, 0, 0), (0, 0, 0), 1.0, None, 0).quat
    assert q == pytest.approx((1.0, 0.0, 0.0, 0.0))


def test_hard_landing_is_a_crash_reported_and_disarmed():
    from sim_bridge.bridge import SimBridge
    from sim_bridge.clock import Clock
    from sim_bridge.sim_config import parse_sim_table

    cfg = load_config(ROOT / "configs" / "x500.toml")
    b = SimBridge(cfg, parse_sim_table(cfg.path, {"estimator_settle": 0.0}), [], Clock())
    b.advance(100)
    assert b.fs.command_arm(True, False) == 0 and b.fs.command_takeoff(float("nan"), 0.0) == 0
    b.advance(6000)
    assert b.fs.mode == "AUTO.LOITER" and b.plant.pd < -2.0
    # Motors cut in the air (forced disarm): it falls 2.5 m and hits the ground at ~7 m/s.
    assert b.fs.command_arm(False, force=True) == 0
    b.advance(2000)
    assert b.plant.crashed and b.fs.crashed and not b.fs.armed
    assert any("Crash" in text for _, text in b.fs.events)
    assert b.fs.command_arm(True, False) == 1                      # refused after a crash
    st = b.status(1.0)
    assert st.crashed and st.landed and st.position_ned_m[2] == 0.0


def test_disarmed_after_its_land_mode_it_goes_back_to_the_mode_asked_before_as_px4():
    """PX4 SITL, seen in its ULog (vehicle_status): nav_state 18 (AUTO.LAND) armed, then 14
    (OFFBOARD) disarmed in the same update, at "Disarmed by landing" (UserModeIntention::onDisarm).
    A failsafe's mode is not a user's: after its AUTO.LAND the same (PX4 SITL after the offboard
    loss's RTL: OFFBOARD, disarmed)."""
    v = load_config(ROOT / "configs" / "x500.toml").vehicle
    fs = armed_offboard(v)
    fs.landed, fs.has_flown = False, True
    assert fs.command_land() == 0 and fs.mode == "AUTO.LAND"
    said = len(fs.events)
    fs.tick(BodyState(t_s=0.004), True, False)          # on the ground: "Landing detected"
    fs.tick(BodyState(t_s=0.004 + fs.params["COM_DISARM_LAND"] + 0.01), True, False)
    assert not fs.armed and fs.mode == "OFFBOARD"
    assert [text for _, text in fs.events[said:]] == ["Landing detected", "Disarmed: landed"]
    fs = armed_offboard(v)
    fs.landed, fs.has_flown = False, True
    fs.set_mode("AUTO.LAND", "failsafe")
    fs.tick(BodyState(t_s=0.004), True, False)
    fs.tick(BodyState(t_s=0.004 + fs.params["COM_DISARM_LAND"] + 0.01), True, False)
    assert not fs.armed and fs.mode == "OFFBOARD"


def test_arducopter_stays_in_land_after_it_disarms_there():
    from sim_bridge.ardupilot_stack import ArduCopterStack
    fs = ArduCopterStack(load_config(ROOT / "configs" / "ardupilot_quad.toml").vehicle)
    fs.estimator_ready = True
    fs.tick(BodyState(), True, False)
    assert fs.command_set_mode(1, 20, 0) == 0 and fs.command_arm(True, False) == 0
    fs.landed, fs.has_flown = False, True
    assert fs.command_set_mode(1, 9, 0) == 0
    fs.tick(BodyState(t_s=0.004), True, False)
    fs.tick(BodyState(t_s=0.004 + fs.params["COM_DISARM_LAND"] + 0.01), True, False)
    assert not fs.armed and fs.mode == "AUTO.LAND"
