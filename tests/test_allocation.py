"""Allocation and mixing for both geometries (REFERENCE.md), and the saturation priorities."""
import math

import numpy as np
import pytest

from offboard.config import Rotor, VehicleParams
from offboard.model import Mixer, allocation_matrix, max_torques

L, S, UMAX = 0.25, 0.016, 8.0


def vehicle(geometry, rotors=()):
    return VehicleParams(mass_kg=2.0, inertia_kg_m2=(0.0217, 0.0217, 0.04), arm_length_m=L,
                         torque_coefficient_m=S, max_rotor_thrust_n=UMAX, geometry=geometry, rotors=rotors)


def test_plus_allocation_is_reference_md():
    u = np.array([1.0, 2.0, 3.0, 4.0])
    T, Mx, My, Mz = allocation_matrix(vehicle("plus")) @ u
    assert T == pytest.approx(u.sum())
    assert Mx == pytest.approx(L * (u[1] - u[3]))
    assert My == pytest.approx(L * (u[0] - u[2]))
    assert Mz == pytest.approx(S * (-u[0] + u[1] - u[2] + u[3]))


def test_x_allocation_is_px4_quad_x():
    G = allocation_matrix(vehicle("x"))
    a = L / math.sqrt(2)
    # 1 front-right, 2 rear-left, 3 front-left, 4 rear-right; 1 and 2 CCW seen from above
    assert np.allclose(G[1], [-a, a, a, -a])        # roll: the left rotors (2, 3) roll right
    assert np.allclose(G[2], [a, -a, a, -a])        # pitch: the front rotors (1, 3) pitch up
    assert np.allclose(G[3], [S, S, -S, -S])        # CCW rotors push the body clockwise (+yaw)


def test_max_torques_follow_the_normalization_rule():
    assert np.allclose(max_torques(vehicle("plus")), [L * UMAX, L * UMAX, 2 * S * UMAX])
    a = L / math.sqrt(2)
    assert np.allclose(max_torques(vehicle("x")), [2 * a * UMAX, 2 * a * UMAX, 2 * S * UMAX])


@pytest.mark.parametrize("geometry", ["plus", "x"])
def test_a_torque_command_comes_back_through_the_mixer(geometry):
    v = vehicle(geometry)
    mixer = Mixer.for_vehicle(v)
    rng = np.random.default_rng(0)
    for _ in range(200):
        w = np.array([rng.uniform(8, 24), *rng.uniform(-0.3, 0.3, 2), rng.uniform(-0.05, 0.05)])
        u = mixer.mix(w)
        assert np.all(u >= 0) and np.all(u <= UMAX)
        assert np.allclose(mixer.G @ u, w, atol=1e-9)


def test_custom_hexacopter_allocation():
    rotors = tuple(Rotor(0.3 * math.cos(k * math.pi / 3), 0.3 * math.sin(k * math.pi / 3), 1 if k % 2 else -1)
                   for k in range(6))
    v = vehicle("custom", rotors)
    mixer = Mixer.for_vehicle(v)
    w = np.array([30.0, 0.2, -0.1, 0.05])
    assert np.allclose(mixer.G @ mixer.mix(w), w)


def test_roll_pitch_keep_priority_over_collective():
    v = vehicle("x")
    mixer = Mixer.for_vehicle(v)
    # full thrust plus a large roll torque: collective gives way, roll is kept
    w = np.array([4 * UMAX, 2.0, 0.0, 0.0])
    out = mixer.G @ mixer.mix(w)
    assert out[1] == pytest.approx(2.0)
    assert out[0] < 4 * UMAX
    # near-zero thrust plus roll: collective is raised so that the torque exists
    out = mixer.G @ mixer.mix(np.array([0.0, 1.0, 0.0, 0.0]))
    assert out[1] == pytest.approx(1.0) and out[0] > 0


def test_roll_pitch_beyond_reach_are_scaled_together():
    mixer = Mixer.for_vehicle(vehicle("x"))
    w = np.array([16.0, 10.0, 5.0, 0.0])          # beyond max_torques (2.83 N m)
    out = mixer.G @ mixer.mix(w)
    assert out[1] / out[2] == pytest.approx(2.0, rel=1e-6)   # direction kept
    assert out[1] < 10.0


def test_yaw_is_cut_before_collective():
    mixer = Mixer.for_vehicle(vehicle("x"))
    w = np.array([4 * UMAX * 0.97, 0.0, 0.0, 0.5])
    out = mixer.G @ mixer.mix(w)
    assert out[0] == pytest.approx(w[0])           # collective kept
    assert 0 <= out[3] < 0.5                       # yaw reduced


def test_closed_form_scale_equals_bisection():
    mixer = Mixer.for_vehicle(vehicle("x"))
    rng = np.random.default_rng(5)
    d = mixer.G_pinv[:, 0]
    for _ in range(200):
        b = mixer.G_pinv[:, 1:3] @ rng.uniform(-20, 20, 2)
        alpha = mixer._largest_fitting_scale(b, d)
        lo, hi = mixer._shift_interval(alpha * b, d)
        assert lo <= hi + 1e-9                                   # it fits
        if alpha < 1:
            lo, hi = mixer._shift_interval((alpha + 1e-6) * b, d)
            assert lo > hi                                       # and no larger one does
