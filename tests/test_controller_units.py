"""The controller's parts one by one: modes vs designs, heading frame, feedforward, limits,
encoders, the mixer short-cut, and failing safe on non-finite input."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from offboard.config import load_config
from offboard.controller import (DESIGN_FOR_MODE, MODES, Controller, ControllerError, retilt, tilt_rad)
from offboard.design import design_from_config
from offboard.frames import euler_to_quat, euler_to_rot, quat_to_euler, quat_to_rot
from offboard.model import Mixer
from offboard.state import AttitudeSetpoint, RatesSetpoint, ThrustTorqueSetpoint, VehicleState
from offboard.trajectory import Hover, Reference

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
SIH = load_config(CONFIGS / "sih_quadx.toml")
SEED = load_config(CONFIGS / "seed.toml")
DESIGNS = {(cfg.path.name, k): design_from_config(cfg, k) for cfg in (SIH, SEED)
           for k in ("poles", "lqr", "dlqr", "lqi", "rates", "attitude")}
MODE_OF = {k: m for m, kinds in DESIGN_FOR_MODE.items() for k in kinds}


def ctrl(kind: str, cfg=SIH, feedforward: bool = True) -> Controller:
    return Controller(DESIGNS[(cfg.path.name, kind)], cfg.vehicle, cfg.controller, MODE_OF[kind], feedforward)


def state(pos=(0.0, 0.0, -2.0), vel=(0.0, 0.0, 0.0), euler=(0.0, 0.0, 0.0), rates=(0.0, 0.0, 0.0)) -> VehicleState:
    return VehicleState(0.0, np.array(pos, float), np.array(vel, float), euler_to_quat(*euler), np.array(rates, float))


def ref(pos=(0.0, 0.0, -2.0), vel=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0), yaw=0.0, yaw_rate=0.0) -> Reference:
    return Reference(np.array(pos, float), np.array(vel, float), np.array(acc, float), yaw, yaw_rate)


def test_every_mode_takes_exactly_its_designs():
    for kind in ("poles", "lqr", "dlqr", "lqi", "rates", "attitude"):
        for mode in MODES:
            d = DESIGNS[("sih_quadx.toml", kind)]
            if kind in DESIGN_FOR_MODE[mode]:
                Controller(d, SIH.vehicle, SIH.controller, mode)
            else:
                with pytest.raises(ValueError, match=f"design '{kind}' does not fit mode '{mode}'"):
                    Controller(d, SIH.vehicle, SIH.controller, mode)
    with pytest.raises(ValueError, match="unknown mode"):
        Controller(DESIGNS[("sih_quadx.toml", "lqr")], SIH.vehicle, SIH.controller, "position")


def test_at_the_reference_in_hover_the_command_is_the_trim():
    for kind in ("poles", "lqr", "dlqr", "lqi", "rates", "attitude"):
        c = ctrl(kind)
        sp, info = c.step(state(), ref(), 0.004)
        assert np.allclose(info.error, 0.0)
        assert info.command[0] == pytest.approx(SIH.vehicle.hover_thrust_n)
        assert np.allclose(info.command[1:], 0.0, atol=1e-12)
        assert sp.thrust == pytest.approx(SIH.vehicle.hover_thrust_n / (4 * SIH.vehicle.max_rotor_thrust_n))
        assert not info.saturated


@pytest.mark.parametrize("yaw_deg", [0.0, 90.0, -135.0, 180.0])
def test_errors_are_in_the_heading_frame_of_the_current_yaw(yaw_deg):
    yaw = math.radians(yaw_deg)
    c = ctrl("lqr")
    # 0.15 m north and 0.1 m east of the reference (inside the position-error clamp of the
    # file's tight PX4 tuning), moving 0.5 m/s north.
    _, info = c.step(state(pos=(0.15, 0.1, -2.0), vel=(0.5, 0.0, 0.0), euler=(0.0, 0.0, yaw)),
                     ref(yaw=yaw), 0.004)
    e = dict(zip(info.error_names, info.error))
    fwd = np.array([math.cos(yaw), math.sin(yaw)])
    right = np.array([-math.sin(yaw), math.cos(yaw)])
    assert e["x"] == pytest.approx(fwd @ [0.15, 0.1])
    assert e["y"] == pytest.approx(right @ [0.15, 0.1])
    assert e["vx"] == pytest.approx(fwd @ [0.5, 0.0])
    assert e["vy"] == pytest.approx(right @ [0.5, 0.0])
    assert e["psi"] == pytest.approx(0.0, abs=1e-12)


def test_yaw_error_is_wrapped():
    c = ctrl("lqr")
    _, info = c.step(state(euler=(0.0, 0.0, math.radians(-179.0))), ref(yaw=math.radians(179.0)), 0.004)
    assert dict(zip(info.error_names, info.error))["psi"] == pytest.approx(math.radians(2.0))


def test_feedforward_thrust_and_tilt_from_reference_acceleration():
    m, g = SIH.vehicle.mass_kg, SIH.vehicle.gravity_m_s2
    c = ctrl("lqr")
    _, info = c.step(state(), ref(acc=(2.0, 0.0, 0.0)), 0.004)
    assert info.thrust_ff_n == pytest.approx(m * math.hypot(2.0, g))
    assert info.theta_ref_rad == pytest.approx(math.atan2(-2.0, g))      # nose down to go north
    assert info.phi_ref_rad == pytest.approx(0.0)
    # Facing east, north is to the left: roll left.
    _, info = c.step(state(euler=(0.0, 0.0, math.pi / 2)), ref(acc=(2.0, 0.0, 0.0), yaw=math.pi / 2), 0.004)
    assert info.phi_ref_rad == pytest.approx(-math.atan2(2.0, g))
    assert info.theta_ref_rad == pytest.approx(0.0, abs=1e-12)
    # The implied thrust vector reproduces the reference acceleration: a = g e3 - T/m b3.
    for acc in ([1.0, -2.0, 0.5], [-3.0, 1.0, -1.0]):
        _, info = c.step(state(euler=(0.0, 0.0, 0.7)), ref(acc=acc, yaw=0.7), 0.004)
        b3 = euler_to_rot(info.phi_ref_rad, info.theta_ref_rad, 0.7)[:, 2]
        np.testing.assert_allclose(np.array([0, 0, g]) - info.thrust_ff_n / m * b3, acc, atol=1e-12)
    # Off: hover thrust and level, whatever the acceleration.
    c = ctrl("lqr", feedforward=False)
    _, info = c.step(state(), ref(acc=(2.0, 0.0, 0.0)), 0.004)
    assert info.thrust_ff_n == pytest.approx(m * g)
    assert info.phi_ref_rad == info.theta_ref_rad == 0.0


@pytest.mark.parametrize("yaw,yaw_rate", [(0.0, 0.0), (1.1, 0.0), (-2.0, 0.3)])
def test_feedforward_rates_are_the_derivative_of_the_feedforward_attitude(yaw, yaw_rate):
    # Along a figure-8, with the heading frame turning at the reference yaw rate: the body rates
    # fed forward equal T(phi, theta) d/dt (phi_ref, theta_ref, psi) taken numerically.
    from offboard.frames import euler_rates_matrix
    from offboard.trajectory import load_trajectory
    traj = load_trajectory("figure8", np.zeros(3), 2.0, period_s=6.0, ramp_s=1.5)
    c = ctrl("rates")
    h = 1e-5
    for t in (0.7, 2.0, 3.3, 5.0):
        out = []
        for dt in (-h, 0.0, h):
            r = traj.sample(t + dt)
            psi = yaw + yaw_rate * dt
            r = Reference(r.position_ned_m, r.velocity_ned_m_s, r.accel_ned_m_s2, psi, yaw_rate, r.jerk_ned_m_s3)
            _, info = c.step(state(euler=(0.0, 0.0, psi)), r, 0.004)
            out.append(info)
        dphi = (out[2].phi_ref_rad - out[0].phi_ref_rad) / (2 * h)
        dtheta = (out[2].theta_ref_rad - out[0].theta_ref_rad) / (2 * h)
        expected = euler_rates_matrix(out[1].phi_ref_rad, out[1].theta_ref_rad) @ [dphi, dtheta, yaw_rate]
        np.testing.assert_allclose(out[1].rates_ff_rad_s, expected, atol=1e-6)
        assert np.linalg.norm(out[1].rates_ff_rad_s) > 0.05


def test_feedforward_tilt_is_limited():
    c = ctrl("attitude")
    _, info = c.step(state(), ref(acc=(50.0, 0.0, 0.0)), 0.004)
    assert abs(info.theta_ref_rad) == pytest.approx(math.radians(SIH.controller.max_tilt_deg))


def test_rates_feedforward_carries_the_yaw_rate():
    c = ctrl("rates")
    # Turning at the reference rate (the file's design models the rate loop, so a rate error
    # would add to the feedforward), the command is the feedforward.
    sp, _ = c.step(state(rates=(0.0, 0.0, 0.4)), ref(yaw_rate=0.4), 0.004)
    assert sp.yaw_rate_rad_s == pytest.approx(0.4)
    sp, _ = ctrl("rates", feedforward=False).step(state(rates=(0.0, 0.0, 0.4)), ref(yaw_rate=0.4), 0.004)
    assert sp.yaw_rate_rad_s == pytest.approx(0.0)


def test_encoders_produce_their_setpoint_types_normalized():
    v = SIH.vehicle
    # Independent of the controller: u = u_trim - K e for an error of 5 cm north (no feedforward at
    # a hover reference, heading 0), normalised as REFERENCE.md writes it for a quad-x: thrust by
    # 4 u_max, Mx and My by 2 (l / sqrt 2) u_max, Mz by 2 sigma u_max.
    d = DESIGNS[("sih_quadx.toml", "lqr")]
    wrench = d.u_trim - d.K[:, d.state_order.index("x")] * 0.05
    u_max, arm = v.max_rotor_thrust_n, v.arm_length_m
    m_max = np.array([2 * arm / math.sqrt(2) * u_max, 2 * arm / math.sqrt(2) * u_max,
                      2 * v.torque_coefficient_m * u_max])
    sp, info = ctrl("lqr").step(state(pos=(0.05, 0.0, -2.0)), ref(), 0.004)
    assert isinstance(sp, ThrustTorqueSetpoint)
    np.testing.assert_allclose([sp.thrust, sp.roll, sp.pitch, sp.yaw],
                               [wrench[0] / (4 * u_max), *(wrench[1:] / m_max)], rtol=1e-9, atol=1e-12)
    assert sp.pitch > 0 and sp.thrust == pytest.approx(v.hover_thrust_n / (4 * u_max))   # pitch up: back south
    assert info.setpoint == (sp.thrust, sp.roll, sp.pitch, sp.yaw)
    d = DESIGNS[("sih_quadx.toml", "rates")]
    rates_cmd = d.u_trim - d.K[:, d.state_order.index("x")] * 0.05       # (T, p, q, r)
    sp, info = ctrl("rates").step(state(pos=(0.05, 0.0, -2.0)), ref(), 0.004)
    assert isinstance(sp, RatesSetpoint)
    assert sp.pitch_rate_rad_s == pytest.approx(rates_cmd[d.input_order.index("q")], rel=1e-9)
    assert sp.roll_rate_rad_s == pytest.approx(0.0, abs=1e-12) and sp.yaw_rate_rad_s == pytest.approx(0.0, abs=1e-12)
    # 5 cm north of the reference, facing north: pitch up (positive q) to go back south.
    assert sp.pitch_rate_rad_s > 0
    sp, info = ctrl("attitude").step(state(pos=(0.05, 0.0, -2.0)), ref(), 0.004)
    assert isinstance(sp, AttitudeSetpoint)
    assert np.linalg.norm(sp.attitude_quat) == pytest.approx(1.0)
    phi, theta, psi = quat_to_euler(sp.attitude_quat)
    assert theta > 0 and psi == pytest.approx(0.0, abs=1e-12)


def test_attitude_setpoint_points_the_thrust_where_the_law_wants_when_yaw_lags():
    # Vehicle at yaw 0, reference yaw 30 deg, 0.2 m east error: the setpoint carries yaw 30 deg
    # but body z must point as the law computed in the current heading frame.
    c = ctrl("attitude")
    sp, info = c.step(state(pos=(0.0, 0.2, -2.0)), ref(yaw=math.radians(30.0)), 0.004)
    b3_sp = quat_to_rot(sp.attitude_quat)[:, 2]
    b3_law = euler_to_rot(info.command[1], info.command[2], 0.0)[:, 2]
    np.testing.assert_allclose(b3_sp, b3_law, atol=1e-12)
    assert quat_to_euler(sp.attitude_quat)[2] == pytest.approx(math.radians(30.0))


@given(phi=st.floats(-1.0, 1.0), theta=st.floats(-1.0, 1.0), dpsi=st.floats(-3.0, 3.0))
def test_retilt_keeps_body_z(phi, theta, dpsi):
    psi = 0.4
    p2, t2 = retilt(phi, theta, dpsi)
    np.testing.assert_allclose(euler_to_rot(p2, t2, psi - dpsi)[:, 2], euler_to_rot(phi, theta, psi)[:, 2], atol=1e-9)
    assert tilt_rad(p2, t2) == pytest.approx(tilt_rad(phi, theta), abs=1e-9)


finite = st.floats(-50.0, 50.0, allow_nan=False)
vec3 = st.tuples(finite, finite, finite)
angles = st.tuples(st.floats(-1.2, 1.2), st.floats(-1.2, 1.2), st.floats(-math.pi, math.pi))


@settings(max_examples=60, deadline=None)
@given(kind=st.sampled_from(["poles", "lqr", "dlqr", "lqi", "rates", "attitude"]), pos=vec3, vel=vec3, euler=angles,
       rates=st.tuples(finite, finite, finite), acc=vec3, yaw=st.floats(-math.pi, math.pi))
def test_any_finite_state_gives_a_finite_setpoint_within_limits(kind, pos, vel, euler, rates, acc, yaw):
    c = ctrl(kind, cfg=SEED)
    lim = SEED.controller
    sp, info = c.step(state(pos, vel, euler, rates), ref(acc=acc, yaw=yaw), 0.004)
    values = np.array(info.setpoint)
    assert np.all(np.isfinite(values)) and np.all(np.isfinite(info.command))
    assert lim.min_thrust_frac - 1e-9 <= sp.thrust <= lim.max_thrust_frac + 1e-9
    if isinstance(sp, ThrustTorqueSetpoint):
        assert all(-1 - 1e-9 <= x <= 1 + 1e-9 for x in (sp.roll, sp.pitch, sp.yaw))
        # What is sent is achievable: the rotors mixed from it stay within [0, u_max].
        rotors = c.mixer.unsaturated(info.command)
        assert rotors.min() >= -1e-9 and rotors.max() <= SEED.vehicle.max_rotor_thrust_n + 1e-9
    elif isinstance(sp, RatesSetpoint):
        assert max(abs(sp.roll_rate_rad_s), abs(sp.pitch_rate_rad_s), abs(sp.yaw_rate_rad_s)) \
            <= math.radians(lim.max_rate_dps) + 1e-12
    else:
        assert abs(info.command[1]) <= math.radians(lim.max_tilt_deg) + 1e-12
        assert abs(info.command[2]) <= math.radians(lim.max_tilt_deg) + 1e-12


@settings(max_examples=200, deadline=None)
@given(t=st.floats(0.0, 30.0), m=st.tuples(st.floats(-2, 2), st.floats(-2, 2), st.floats(-0.5, 0.5)))
def test_mixer_short_cut_equals_the_mixer(t, m):
    c = ctrl("lqr")
    w = np.array([t, *m])
    np.testing.assert_allclose(c._mix(w), Mixer.for_vehicle(SIH.vehicle).mix(w), atol=1e-12)


def test_large_position_error_is_clamped_so_the_tilt_stays_sane():
    c = ctrl("rates")
    _, info = c.step(state(pos=(30.0, -40.0, -2.0)), ref(), 0.004)
    assert info.error_clamped
    e = dict(zip(info.error_names, info.error))
    assert abs(e["x"]) == pytest.approx(c.max_position_error_m[0])
    assert abs(e["y"]) == pytest.approx(c.max_position_error_m[1])


@pytest.mark.parametrize("field,value", [("position_ned_m", [np.nan, 0, -2]), ("velocity_ned_m_s", [0, np.inf, 0]),
                                         ("attitude_quat", [np.nan, 0, 0, 0]), ("rates_frd_rad_s", [0, 0, -np.inf])])
def test_non_finite_state_raises(field, value):
    parts = dict(position_ned_m=np.array([0, 0, -2.0]), velocity_ned_m_s=np.zeros(3),
                 attitude_quat=np.array([1.0, 0, 0, 0]), rates_frd_rad_s=np.zeros(3))
    parts[field] = np.array(value, dtype=float)
    for kind in ("lqr", "lqi", "rates", "attitude"):
        with pytest.raises(ControllerError, match="non-finite state"):
            ctrl(kind).step(VehicleState(0.0, **parts), ref(), 0.004)


def test_non_finite_reference_and_bad_quaternion_raise():
    with pytest.raises(ControllerError, match="non-finite reference"):
        ctrl("lqr").step(state(), ref(acc=(0.0, np.nan, 0.0)), 0.004)
    with pytest.raises(ControllerError, match="non-finite reference"):
        ctrl("rates").step(state(), ref(yaw=np.inf), 0.004)
    with pytest.raises(ControllerError, match="quaternion"):
        ctrl("lqr").step(VehicleState(0.0, np.zeros(3), np.zeros(3), np.zeros(4), np.zeros(3)), ref(), 0.004)
    with pytest.raises(ControllerError, match="dt_s"):
        ctrl("lqi").step(state(), ref(), math.nan)


def test_hover_reference_object_is_reused_and_step_does_not_change_it():
    h = Hover([1.0, 2.0, -3.0], 0.5, 5.0)
    r0 = h.sample(0.0)
    ctrl("lqr").step(state(), r0, 0.004)
    assert h.sample(4.0) is r0
    np.testing.assert_array_equal(r0.position_ned_m, [1.0, 2.0, -3.0])


@settings(max_examples=60, deadline=None)
@given(kind=st.sampled_from(["lqr", "lqi", "rates", "attitude"]),
       q=st.tuples(*[st.floats(-1.0, 1.0)] * 4).filter(lambda v: sum(x * x for x in v) > 0.1))
def test_any_attitude_even_upside_down_gives_a_finite_setpoint(kind, q):
    quat = np.array(q) / np.linalg.norm(q)
    s = VehicleState(0.0, np.array([0.0, 0.0, -2.0]), np.zeros(3), quat, np.zeros(3))
    sp, info = ctrl(kind).step(s, ref(), 0.004)
    assert np.all(np.isfinite(info.setpoint)) and np.all(np.isfinite(info.command))
