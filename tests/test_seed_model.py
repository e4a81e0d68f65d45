"""Seed 000 pinned: the state equation, hover, A and B of (2.13)-(2.17), controllability, frames."""
import math

import numpy as np
import pytest

from offboard.config import VehicleParams
from offboard.frames import (ZUP_TO_NED_STATE, ZUP_TO_NED_WRENCH, GimbalLockError, euler_rates_matrix,
                             euler_rates_matrix_inv, euler_to_quat, euler_to_rot, quat_to_euler, quat_to_rot,
                             rot_to_euler, rot_x, rot_y, rot_z)
from offboard.model import QuadModel, allocation_matrix, controllability

G0 = 9.80665
PLUS = VehicleParams(mass_kg=0.1, inertia_kg_m2=(7e-5, 8e-5, 1.2e-4), arm_length_m=0.065,
                     torque_coefficient_m=0.006, max_rotor_thrust_n=0.6, geometry="plus")


def seed_f_zup(z, u, v: VehicleParams, r=np.zeros(3), n=np.zeros(3)):
    """Seed 000 (1.11) written out literally, z-up, FLU body, plus rotors (an independent copy)."""
    m, g, l, s = v.mass_kg, v.gravity_m_s2, v.arm_length_m, v.torque_coefficient_m
    I = np.diag(v.inertia_kg_m2)
    phi, theta, psi = z[3:6]
    omega = z[9:12]
    R = rot_z(psi) @ rot_y(theta) @ rot_x(phi)                      # (1.3)
    Tinv = np.array([[1, math.sin(phi) * math.tan(theta), math.cos(phi) * math.tan(theta)],
                     [0, math.cos(phi), -math.sin(phi)],
                     [0, math.sin(phi) / math.cos(theta), math.cos(phi) / math.cos(theta)]])  # (1.10)
    c3 = np.array([0.0, 0.0, 1.0])
    vdot = -g * c3 + R @ (sum(u) * c3) / m + R @ r / m               # (1.11c)
    M = np.array([(u[1] - u[3]) * l, (u[2] - u[0]) * l, (u[0] - u[1] + u[2] - u[3]) * s])
    wdot = np.linalg.solve(I, M + n - np.cross(omega, I @ omega))    # (1.11d)
    return np.concatenate([z[6:9], Tinv @ omega, vdot, wdot])


def seed_A_B(v: VehicleParams):
    """(2.13), (2.14), (2.16), (2.17) typed in from the seed."""
    g, m, l, s = v.gravity_m_s2, v.mass_kg, v.arm_length_m, v.torque_coefficient_m
    I11, I22, I33 = v.inertia_kg_m2
    A22 = np.zeros((6, 6))
    A22[0, 4] = g
    A22[1, 3] = -g
    A = np.block([[np.zeros((6, 6)), np.eye(6)], [A22, np.zeros((6, 6))]])
    B2 = np.array([[0, 0, 0, 0], [0, 0, 0, 0], [1 / m] * 4,
                   [0, l / I11, 0, -l / I11], [-l / I22, 0, l / I22, 0],
                   [s / I33, -s / I33, s / I33, -s / I33]])
    B = np.vstack([np.zeros((6, 4)), B2])
    return A, B


def test_hover_is_an_equilibrium_at_any_position():
    model = QuadModel(PLUS)
    u_star = model.hover_rotors()
    assert np.allclose(u_star, PLUS.mass_kg * G0 / 4)                  # u* = [1 1 1 1] m g / 4
    for pos in ([0, 0, 0], [3.0, -2.0, -10.0]):
        z = np.zeros(12)
        z[:3] = pos
        assert np.allclose(model.f(z, u_star), 0.0, atol=1e-12)        # (2.1)-(2.4)


def test_seed_A_B_in_ned_through_the_frame_map():
    model = QuadModel(PLUS)
    A, Bw = model.hover_linearization()
    B = Bw @ allocation_matrix(PLUS)                                   # rotor inputs as in (2.17)
    A_seed, B_seed = seed_A_B(PLUS)
    P = ZUP_TO_NED_STATE
    assert np.allclose(P @ A @ P, A_seed, atol=1e-12)
    assert np.allclose(P @ B, B_seed, atol=1e-12)                       # rotors keep their numbers


def test_ned_A22_is_seed_001s():
    A, _ = QuadModel(PLUS).hover_linearization()
    assert A[6, 4] == pytest.approx(-G0)                               # v_N' = -g theta
    assert A[7, 3] == pytest.approx(G0)                                # v_E' = +g phi
    assert np.count_nonzero(A[6:9, 0:6]) == 2


def test_state_equation_matches_the_seed_under_the_frame_map():
    model = QuadModel(PLUS)
    rng = np.random.default_rng(1)
    P = ZUP_TO_NED_STATE
    for _ in range(50):
        z_up = rng.normal(size=12) * [1, 1, 1, .4, .4, 2, 1, 1, 1, 2, 2, 2]
        u = rng.uniform(0, 0.6, size=4)
        r_up, n_up = rng.normal(size=3) * 0.1, rng.normal(size=3) * 1e-3
        flip = np.array([1.0, -1.0, -1.0])
        ned = model.f(P @ z_up, u, r=flip * r_up, n=flip * n_up)
        assert np.allclose(ned, P @ seed_f_zup(z_up, u, PLUS, r_up, n_up), rtol=1e-10, atol=1e-10)


def test_wrench_map_matches_state_map():
    G = allocation_matrix(PLUS)
    # seed's wrench of the same rotor thrusts, z-up: [sum u, l(u2-u4), l(u3-u1), s(u1-u2+u3-u4)]
    u = np.array([0.1, 0.2, 0.3, 0.4])
    l, s = PLUS.arm_length_m, PLUS.torque_coefficient_m
    w_up = np.array([u.sum(), l * (u[1] - u[3]), l * (u[2] - u[0]), s * (u[0] - u[1] + u[2] - u[3])])
    assert np.allclose(G @ u, ZUP_TO_NED_WRENCH @ w_up)


@pytest.mark.parametrize("geometry", ["plus", "x"])
def test_analytic_jacobians_equal_numeric_at_hover(geometry):
    v = VehicleParams(**{**PLUS.__dict__, "geometry": geometry})
    model = QuadModel(v)
    A, B = model.hover_linearization()
    An, Bn = model.numeric_linearization(np.zeros(12), model.hover_wrench())
    assert np.allclose(A, An, atol=1e-7)
    assert np.allclose(B, Bn, rtol=1e-6, atol=1e-7)


def test_numeric_linearization_predicts_the_nonlinear_model_away_from_hover():
    model = QuadModel(PLUS)
    z0 = np.array([1, 2, -3, 0.3, -0.2, 1.0, 0.5, -0.4, 0.2, 0.3, -0.5, 0.8])
    w0 = np.array([1.2, 1e-3, -2e-3, 5e-4])
    A, B = model.numeric_linearization(z0, w0)
    rng = np.random.default_rng(2)
    for _ in range(10):
        dz, dw = rng.normal(size=12) * 1e-5, rng.normal(size=4) * 1e-7
        lin = model.f_wrench(z0, w0) + A @ dz + B @ dw
        assert np.allclose(model.f_wrench(z0 + dz, w0 + dw), lin, rtol=1e-6, atol=1e-8)


def test_controllability_rank_12_and_nilpotent_A():
    A, B = seed_A_B(PLUS)
    c = controllability(A, B)
    assert c.rank == 12 and c.controllable
    for k in range(4, 12):
        assert np.allclose(np.linalg.matrix_power(A, k), 0.0)
    assert not np.allclose(np.linalg.matrix_power(A, 3), 0.0)
    # "we only need to check the first 12 columns": B, AB, A^2 B, A^3 B
    W12 = np.hstack([np.linalg.matrix_power(A, k) @ B for k in range(4)])
    assert np.linalg.matrix_rank(W12) == 12


def test_degenerate_vehicle_reports_the_lost_directions():
    v = VehicleParams(**{**PLUS.__dict__, "torque_coefficient_m": 0.0})
    model = QuadModel(v)
    A, Bw = model.hover_linearization()
    c = controllability(A, Bw @ model.G)
    assert c.rank == 10 and not c.controllable
    lost = set().union(*[d.keys() for d in c.lost_directions])
    assert lost == {"psi", "r"}
    assert "psi" in c.describe() and "NOT controllable" in c.describe()


def test_euler_rotation_is_R3_R2_R1():
    rng = np.random.default_rng(3)
    for _ in range(20):
        phi, theta, psi = rng.uniform(-1.4, 1.4, 3)
        R = euler_to_rot(phi, theta, psi)
        assert np.allclose(R, rot_z(psi) @ rot_y(theta) @ rot_x(phi))
        assert np.allclose(rot_to_euler(R), (phi, theta, psi))
        q = euler_to_quat(phi, theta, psi)
        assert np.allclose(quat_to_rot(q), R)
        assert np.allclose(quat_to_euler(q), (phi, theta, psi))


def test_T_inverse_is_1_10_and_refuses_gimbal_lock():
    for phi, theta in ((0.3, -0.4), (-1.0, 1.2)):
        assert np.allclose(euler_rates_matrix(phi, theta) @ euler_rates_matrix_inv(phi, theta), np.eye(3))
    # (1.9) in component form, with theta where the seed's slip writes gamma
    phi, theta = 0.3, -0.4
    rates = np.array([0.1, 0.2, 0.3])
    w = euler_rates_matrix(phi, theta) @ rates
    assert w[0] == pytest.approx(rates[0] - rates[2] * math.sin(theta))
    assert w[1] == pytest.approx(rates[1] * math.cos(phi) + rates[2] * math.sin(phi) * math.cos(theta))
    assert w[2] == pytest.approx(rates[2] * math.cos(phi) * math.cos(theta) - rates[1] * math.sin(phi))
    with pytest.raises(GimbalLockError, match="theta"):
        euler_rates_matrix_inv(0.0, math.pi / 2)
