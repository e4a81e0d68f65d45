"""Drag in the model and the designs, LQI for the rates and attitude designs, the flight stack's
inner loop as a lag, the estimate conditioning and the hover-point thrust mapping."""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import control
import numpy as np
import pytest

from offboard.config import ConfigError, load_config
from offboard.controller import Controller
from offboard.design import attitude_model, augment_integral, design, rates_model
from offboard.estimate import EstimateConditioner
from offboard.frames import euler_to_quat
from offboard.model import QuadModel
from offboard.state import VehicleState
from offboard.trajectory import Reference

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
SEED = load_config(CONFIGS / "seed.toml")
SIH = load_config(CONFIGS / "sih_quadx.toml")
DRAG = dataclasses.replace(SEED.vehicle, drag_linear_n_per_m_s=0.7, drag_rotational_nm_per_rad_s=3e-4)


def test_sih_file_carries_sih_drag_and_the_seed_none():
    assert SIH.vehicle.drag_linear_n_per_m_s == 1.0          # SIH_KDV
    assert SIH.vehicle.drag_rotational_nm_per_rad_s == 0.025  # SIH_KDW
    assert SEED.vehicle.drag_linear_n_per_m_s == 0.0 and SEED.vehicle.drag_rotational_nm_per_rad_s == 0.0


@pytest.mark.parametrize("vehicle", [DRAG, SIH.vehicle], ids=["seed+drag", "sih"])
def test_drag_linearization_equals_numeric_jacobians(vehicle):
    model = QuadModel(vehicle)
    A, B = model.hover_linearization()
    An, Bn = model.numeric_linearization(np.zeros(12), model.hover_wrench())
    assert np.allclose(A, An, atol=1e-7) and np.allclose(B, Bn, rtol=1e-6, atol=1e-7)
    m, I = vehicle.mass_kg, vehicle.inertia_kg_m2
    assert np.allclose(np.diag(A)[6:9], -vehicle.drag_linear_n_per_m_s / m)
    assert np.allclose(np.diag(A)[9:12], -vehicle.drag_rotational_nm_per_rad_s / np.asarray(I))
    # Drag-free, A is the seed's again.
    A0, _ = QuadModel(dataclasses.replace(vehicle, drag_linear_n_per_m_s=0.0,
                                          drag_rotational_nm_per_rad_s=0.0)).hover_linearization()
    assert np.allclose(A - A0, np.diag(np.diag(A - A0)))


def test_drag_is_a_world_force_against_the_velocity():
    model = QuadModel(DRAG)
    z = np.zeros(12)
    z[4] = 0.3                              # pitched: the drag still points against the world velocity
    z[6:9] = [1.0, -2.0, 0.5]
    z[9:12] = [0.4, -0.1, 0.2]
    w = model.hover_wrench()
    drag_free = QuadModel(dataclasses.replace(DRAG, drag_linear_n_per_m_s=0.0, drag_rotational_nm_per_rad_s=0.0))
    d = model.f_wrench(z, w) - drag_free.f_wrench(z, w)
    assert np.allclose(d[6:9], -0.7 * z[6:9] / DRAG.mass_kg)
    assert np.allclose(d[9:12], -3e-4 * z[9:12] / np.asarray(DRAG.inertia_kg_m2))


def test_drag_keys_are_validated(tmp_path):
    text = (CONFIGS / "seed.toml").read_text().replace("[vehicle]", "[vehicle]\ndrag_linear = -1.0", 1)
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=r"vehicle\.drag_linear: must be >= 0"):
        load_config(p)


@pytest.mark.parametrize("kind", ["rates", "attitude"])
def test_lqi_rates_and_attitude_are_python_controls_integral_action(kind):
    ccfg = dataclasses.replace(SEED.controller, integral=True)
    d = design(SEED.vehicle, ccfg, kind)
    plain = design(SEED.vehicle, SEED.controller, kind)
    n = len(plain.state_order)
    ints = ("int_x", "int_y", "int_z", "int_psi") if kind == "rates" else ("int_x", "int_y", "int_z")
    assert d.state_order == plain.state_order + ints
    # The same K as an LQR on the model augmented by hand with the same weights.
    A, B = augment_integral(plain.A, plain.B, plain.state_order)
    assert np.allclose(d.A, A) and np.allclose(d.B, B)
    Q = np.diag([1.0 / d.spec["max_state"][s] ** 2 for s in d.state_order])
    R = np.diag([1.0 / d.spec["max_input"][u] ** 2 for u in d.input_order])
    K_ref, _, _ = control.lqr(A, B, Q, R)
    assert np.allclose(d.K, K_ref, rtol=1e-6, atol=1e-9)
    assert np.all(d.poles.real < 0) and d.controllability.controllable
    assert not d.warnings and np.any(d.K[:, n:] != 0)


def test_inner_loop_lag_models():
    A, B, states = rates_model(SEED.vehicle, 0.08)
    assert states[9:] == ("p", "q", "r")
    assert np.allclose(A[9:12, 9:12], -np.eye(3) / 0.08) and np.allclose(B[9:12, 1:4], np.eye(3) / 0.08)
    assert np.allclose(A[3:6, 9:12], np.eye(3)) and not B[3:6].any()
    A, B, states = attitude_model(SEED.vehicle, 0.2)
    assert states == ("x", "y", "z", "phi", "theta", "vx", "vy", "vz")
    assert A[5, 4] == pytest.approx(-SEED.vehicle.gravity_m_s2) and A[6, 3] == pytest.approx(SEED.vehicle.gravity_m_s2)
    assert A[3, 3] == A[4, 4] == pytest.approx(-5.0) and B[3, 1] == B[4, 2] == pytest.approx(5.0)
    for kind in ("rates", "attitude"):
        d = design(SIH.vehicle, SIH.controller, kind)       # lags, drag and integrators
        assert d.controllability.controllable and np.all(d.poles.real < 0), kind


def _state(pos, vel, yaw=0.0):
    return VehicleState(0.0, np.array(pos, float), np.array(vel, float), euler_to_quat(0.0, 0.0, yaw), np.zeros(3))


def test_velocity_bias_is_taken_from_the_position():
    c = EstimateConditioner(velocity_bias_tau_s=0.5)
    dt, v_true, bias = 0.008, 1.0, 0.3
    for k in range(1000):
        vx, _, _, jump = c.update(v_true * k * dt, 0.0, 0.0, v_true + bias, 0.0, 0.0, dt)
        assert jump is None
    assert vx == pytest.approx(v_true, abs=1e-3)
    off = EstimateConditioner()
    assert off.update(0.0, 0.0, 0.0, 1.3, 0.0, 0.0, dt)[0] == 1.3


def test_an_estimator_reset_moves_the_reference_not_the_vehicle():
    ccfg = dataclasses.replace(SIH.controller, velocity_bias_tau_s=0.0)
    ctl = Controller(design(SIH.vehicle, ccfg, "rates"), SIH.vehicle, ccfg, "rates")
    ref = Reference(np.array([0.0, 0.0, -2.0]), np.zeros(3), np.zeros(3), 0.0)
    ctl.step(_state((0.05, 0.0, -2.0), (0.0, 0.0, 0.0)), ref, 0.008)
    before = ctl.step(_state((0.05, 0.0, -2.0), (0.0, 0.0, 0.0)), ref, 0.008)[1]
    # EKF2 re-anchors: the estimate jumps 3 m east, the vehicle has not moved.
    after = ctl.step(_state((0.05, 3.0, -2.0), (0.0, 0.0, 0.0)), ref, 0.008)[1]
    assert ctl.conditioner.resets == 1 and ctl.ref_offset_m[1] == pytest.approx(3.0)
    # The command goes on as before (only the x integrator moved, by one step).
    assert np.allclose(after.command, before.command, atol=0.02)
    assert not after.error_clamped
    # Without reset detection the same jump is a 3 m error: a kick to the side.
    plain = dataclasses.replace(ccfg, estimate_jump_m=0.0)
    kick = Controller(design(SIH.vehicle, plain, "rates"), SIH.vehicle, plain, "rates")
    kick.step(_state((0.05, 0.0, -2.0), (0.0, 0.0, 0.0)), ref, 0.008)
    kicked = kick.step(_state((0.05, 3.0, -2.0), (0.0, 0.0, 0.0)), ref, 0.008)[1]
    assert kicked.error_clamped and abs(kicked.command[1]) > 0.5
    # Flying on, the path stays moved with the estimate.
    later = ctl.step(_state((0.05, 3.0, -2.0), (0.0, 0.0, 0.0)), ref, 0.008)[1]
    assert dict(zip(later.error_names, later.error))["y"] == pytest.approx(0.0, abs=1e-9)


def _hover_flight(c, n, dt=0.008, y=0.0, counter=0, v=0.3, bias=0.1):
    """n samples of a flight north at v m/s (reported velocity off by ``bias``) through the
    conditioner ``c``, the estimate ``y`` m east; the jumps it returned."""
    jumps = []
    for _ in range(n):
        c.t += dt
        out = c.update(v * c.t, y, -2.0, v + bias, 0.0, 0.0, dt, counter)
        if out[3] is not None:
            jumps.append((out[3], c.jump_age_s))
    return jumps


@pytest.mark.parametrize("order", ["counter_after_jump", "counter_before_jump"])
def test_a_reset_counter_makes_a_small_jump_a_reset(order):
    """0.2 m (below estimate_jump_m) is flown as a move, unless the estimator's reset counter
    changed around it: then it is the reset's jump, whichever of the two streams came first, and
    the velocity-bias filter does not take the jump as a velocity."""
    c = EstimateConditioner(velocity_bias_tau_s=0.3, jump_m=0.5)
    c.t = 0.0
    assert _hover_flight(c, 300, counter=11) == []
    bias = list(c.bias)
    if order == "counter_after_jump":       # LOCAL_POSITION_NED jumped, ODOMETRY says so 5 samples on
        assert _hover_flight(c, 1, y=0.2, counter=11) == []
        assert _hover_flight(c, 4, y=0.2, counter=11) == []
        (jump, age), = _hover_flight(c, 1, y=0.2, counter=12)
        assert age == pytest.approx(5 * 0.008)
    else:                                   # ODOMETRY first, the position's jump 3 samples later
        assert _hover_flight(c, 3, counter=12) == []
        (jump, age), = _hover_flight(c, 1, y=0.2, counter=12)
        assert age == 0.0
    assert jump[1] == pytest.approx(0.2, abs=1e-6) and abs(jump[0]) < 0.01 and c.resets == 1
    assert np.allclose(c.bias, bias, atol=0.01)          # the jump did not kick the velocity bias
    assert _hover_flight(c, 100, y=0.2, counter=12) == []   # and nothing more is taken as one
    # Without a counter change the same 0.2 m is not a reset.
    plain = EstimateConditioner(velocity_bias_tau_s=0.3, jump_m=0.5)
    plain.t = 0.0
    _hover_flight(plain, 300, counter=11)
    assert _hover_flight(plain, 50, y=0.2, counter=11) == [] and plain.resets == 0


def test_a_late_reset_counter_takes_the_jump_back_from_the_integrators():
    ccfg = dataclasses.replace(SIH.controller, velocity_bias_tau_s=0.0)
    ref = Reference(np.array([0.0, 0.0, -2.0]), np.zeros(3), np.zeros(3), 0.0)

    def fly(states):
        ctl = Controller(design(SIH.vehicle, ccfg, "rates"), SIH.vehicle, ccfg, "rates")
        for pos, counter in states:
            info = ctl.step(_state(pos, (0.0, 0.0, 0.0))._replace(estimate_resets=counter), ref, 0.008)[1]
        return ctl, info

    before = [((0.05, 0.0, -2.0), 3)] * 10
    ctl, info = fly(before + [((0.05, 0.2, -2.0), 3)] * 4 + [((0.05, 0.2, -2.0), 4)])
    calm, calm_info = fly(before + [((0.05, 0.0, -2.0), 3)] * 5)
    assert ctl.conditioner.resets == 1 and ctl.ref_offset_m[1] == pytest.approx(0.2)
    # Re-anchored: the error and the sideways integrator are those of the flight without the
    # jump; the x integrator only missed the steps the jump's command saturated (5 x 8 ms of 5 cm).
    assert ctl.integral[1] == pytest.approx(calm.integral[1], abs=1e-12)
    assert abs(ctl.integral[0] - calm.integral[0]) <= 5 * 0.008 * 0.05 + 1e-12
    plain = [i for i, n in enumerate(info.error_names) if not n.startswith("int_")]
    assert np.allclose(info.error[plain], calm_info.error[plain], atol=1e-9)
    assert np.allclose(info.command, calm_info.command, atol=0.05)
    # Unknown as a reset (no counter change), the same 0.2 m stays a 0.2 m error.
    kicked, kicked_info = fly(before + [((0.05, 0.2, -2.0), 3)] * 5)
    assert dict(zip(kicked_info.error_names, kicked_info.error))["y"] == pytest.approx(0.2)


@pytest.mark.parametrize("mode", ["rates", "attitude"])
def test_hover_thrust_maps_newtons_through_the_hover_point(mode):
    ctl = Controller(design(SIH.vehicle, SIH.controller, mode), SIH.vehicle, SIH.controller, mode)
    ref = Reference(np.array([0.0, 0.0, -2.0]), np.zeros(3), np.zeros(3), 0.0)
    hover = _state((0.0, 0.0, -2.0), (0.0, 0.0, 0.0))
    # The file's rotor curve: T / (4 u_max).
    assert ctl.step(hover, ref, 0.0)[0].thrust == pytest.approx(SIH.vehicle.hover_thrust_n / 20.0)
    ctl.set_hover_thrust(0.61)
    sp, info = ctl.step(hover, ref, 0.0)
    assert sp.thrust == pytest.approx(0.61) and info.command[0] == pytest.approx(SIH.vehicle.hover_thrust_n)
    assert ctl.thrust_n(0.61) == pytest.approx(SIH.vehicle.hover_thrust_n)
    assert ctl.t_max_n * ctl.thrust_per_n == pytest.approx(SIH.controller.max_thrust_frac)
    with pytest.raises(ValueError):
        ctl.set_hover_thrust(1.2)


def test_drag_feedforward_holds_a_steady_velocity():
    """At a constant reference velocity the thrust leans into the drag: k_v v = m g tan(tilt)."""
    ctl = Controller(design(SIH.vehicle, SIH.controller, "attitude"), SIH.vehicle, SIH.controller, "attitude")
    ref = Reference(np.array([0.0, 0.0, -2.0]), np.array([2.0, 0.0, 0.0]), np.zeros(3), 0.0)
    info = ctl.step(_state((0.0, 0.0, -2.0), (2.0, 0.0, 0.0)), ref, 0.0)[1]
    m, g = SIH.vehicle.mass_kg, SIH.vehicle.gravity_m_s2
    assert math.tan(-info.theta_ref_rad) == pytest.approx(2.0 / (m * g))
    assert info.thrust_ff_n == pytest.approx(math.hypot(2.0, m * g))


def test_hover_thrust_estimator_finds_a_heavier_vehicles_hover():
    """A vehicle 25 % heavier than its file hovers at 0.61, not the file's 0.49: the filter finds
    it from the thrust sent and the vertical velocity (differenced, with EKF2-like jitter)."""
    from offboard.hover_thrust import HoverThrustEstimator

    g, h_true, dt = 9.80665, 0.613, 0.008
    est = HoverThrustEstimator(0.49, g)
    rng = np.random.default_rng(0)
    vz = 0.0
    for k in range(125 * 20):
        t = h_true * (1.0 + 0.05 * math.sin(0.8 * k * dt))      # climbing and sinking a little
        vz -= (g * t / h_true - g) * dt                            # NED: down positive
        est.update(t, vz + rng.normal(0.0, 0.005), dt)
    assert est.h == pytest.approx(h_true, abs=0.02) and est.fused > 1000


def test_hover_thrust_remap_keeps_the_wire_thrust_continuous():
    ccfg = dataclasses.replace(SIH.controller, hover_thrust_estimate=True)
    ctl = Controller(design(SIH.vehicle, ccfg, "rates"), SIH.vehicle, ccfg, "rates")
    ref = Reference(np.array([0.0, 0.0, -2.0]), np.zeros(3), np.zeros(3), 0.0)
    sp0, _ = ctl.step(_state((0.0, 0.0, -2.0), (0.0, 0.0, 0.0)), ref, 0.008)
    ctl._remap_thrust(0.6)
    sp1, info = ctl.step(_state((0.0, 0.0, -2.0), (0.0, 0.0, 0.0)), ref, 0.0)
    assert ctl.thrust_per_n * SIH.vehicle.hover_thrust_n == pytest.approx(0.6)
    assert sp1.thrust == pytest.approx(sp0.thrust, abs=1e-9)      # the z integrator took the difference
    assert info.integral[2] != 0.0


def test_lift_off_is_level_whatever_the_estimate_says_sideways():
    ctl = Controller(design(SIH.vehicle, SIH.controller, "rates"), SIH.vehicle, SIH.controller, "rates")
    ctl.reset(on_ground=True)
    ref = Reference(np.array([0.0, 0.0, -0.5]), np.zeros(3), np.zeros(3), 0.0)
    # On its legs, the estimate drifted 0.2 m north and 0.3 m/s east: no tilt asked for.
    for _ in range(5):
        sp, info = ctl.step(_state((0.2, 0.0, 0.0), (0.0, 0.3, 0.0)), ref, 0.008)
    assert sp.roll_rate_rad_s == pytest.approx(0.0, abs=1e-12) and sp.pitch_rate_rad_s == pytest.approx(0.0, abs=1e-12)
    assert ctl.integral[0] == 0.0 and ctl.integral[1] == 0.0     # nor does it integrate sideways
    # In the air the same errors are flown.
    sp, _ = ctl.step(_state((0.2, 0.0, -0.5), (0.0, 0.3, 0.0)), ref, 0.008)
    assert abs(sp.pitch_rate_rad_s) > 0.1 and abs(sp.roll_rate_rad_s) > 0.1
