"""The simulator's plant held against seed 000: its equations (1.11) where Euler angles are
defined, the hover linearization for small motion, and the quaternion form past theta = 90 deg."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from offboard.config import ConfigError, load_config
from offboard.frames import euler_to_quat, quat_to_euler
from offboard.model import QuadModel
from sim_bridge.plant import EstimateParams, Estimator, Plant, plant_params_from_vehicle
from sim_bridge.sim_config import parse_sim_table, plant_params

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ["seed.toml", "x500.toml", "sih_quadx.toml"]


def vehicle(name: str):
    return load_config(ROOT / "configs" / name).vehicle


def ideal_plant(v, **kw) -> Plant:
    """No motor lag, no drag, no ground: exactly seed 000's rigid body."""
    return Plant(plant_params_from_vehicle(v, motor_time_constant_s=0.0, ground=False, **kw))


def plant_f(plant: Plant, z: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The plant's derivative expressed in seed 000's 12 states (Euler rates from dq/dt)."""
    q = euler_to_quat(*z[3:6])
    T, Mx, My, Mz = np.array(plant.params.alloc) @ u
    d = plant.derivative(*z[6:9], *q, *z[9:12], T, Mx, My, Mz, 0.0, 0.0, 0.0)
    dq = np.array(d[6:10])
    h = 1e-6
    qp, qm = q + h * dq, q - h * dq
    ep = np.array(quat_to_euler(qp / np.linalg.norm(qp)))
    em = np.array(quat_to_euler(qm / np.linalg.norm(qm)))
    de = (ep - em) / (2 * h)
    return np.concatenate([d[0:3], de, d[3:6], d[10:13]])


@pytest.mark.parametrize("name", CONFIGS)
def test_derivative_matches_seed_equations(name):
    v = vehicle(name)
    rng = np.random.default_rng(1)
    r = np.array([0.02, -0.01, 0.03]) * v.mass_kg
    n = np.array([1e-4, -2e-4, 5e-5]) * v.mass_kg
    model = QuadModel(v)
    plant = ideal_plant(v, external_force_body_n=tuple(r), external_moment_body_nm=tuple(n))
    for _ in range(20):
        z = np.concatenate([rng.normal(0, 3, 3), rng.uniform(-1.2, 1.2, 3) * (1, 1, 2.5),
                            rng.normal(0, 2, 3), rng.normal(0, 3, 3)])
        u = rng.uniform(0, v.max_rotor_thrust_n, 4)
        expected = model.f(z, u, r, n)
        got = plant_f(plant, z, u)
        np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-6 * (1 + np.abs(expected).max()))


@pytest.mark.parametrize("name", CONFIGS)
def test_trajectory_matches_seed_equations(name):
    """RK4 at 1 kHz against a tight adaptive solution of (1.11) over 1 s of tumbling flight."""
    v = vehicle(name)
    model = QuadModel(v)
    u = np.array([0.6, 0.4, 0.55, 0.45]) * v.max_rotor_thrust_n
    z0 = np.array([1.0, -2.0, -30.0, 0.2, -0.3, 0.5, 1.0, 0.5, -0.2, 0.4, -0.3, 0.2])
    sol = solve_ivp(lambda t, z: model.f(z, u), (0.0, 1.0), z0, rtol=1e-11, atol=1e-11)
    zf = sol.y[:, -1]
    assert abs(zf[4]) < 1.3, "keep the reference away from theta = 90 deg"
    plant = ideal_plant(v)
    plant.set_state(*z0[0:3], *z0[6:9], quat=euler_to_quat(*z0[3:6]), rates=z0[9:12], rotors_n=u)
    for _ in range(1000):
        plant.step()
    got_e = np.array(quat_to_euler(np.array([plant.qw, plant.qx, plant.qy, plant.qz])))
    np.testing.assert_allclose([plant.pn, plant.pe, plant.pd], zf[0:3], atol=1e-6)
    np.testing.assert_allclose([plant.vn, plant.ve, plant.vd], zf[6:9], atol=1e-6)
    np.testing.assert_allclose(np.angle(np.exp(1j * (got_e - zf[3:6]))), 0.0, atol=1e-7)
    np.testing.assert_allclose([plant.p, plant.q, plant.r], zf[9:12], atol=1e-7)


@pytest.mark.parametrize("name", CONFIGS)
def test_small_motion_matches_hover_linearization(name):
    v = vehicle(name)
    model = QuadModel(v)
    A, B = model.hover_linearization()
    rng = np.random.default_rng(7)
    dz0 = rng.normal(0, 1e-3, 12)
    dw = np.array([1e-3 * v.mass_kg, *(1e-3 * np.array(v.inertia_kg_m2) * rng.normal(0, 1, 3))])
    t = 0.5
    # Exact linear response to a step input: expm of the augmented system.
    n = 12
    Aug = np.zeros((n + 1, n + 1))
    Aug[:n, :n] = A
    Aug[:n, n] = B @ dw
    x_lin = (expm(Aug * t) @ np.concatenate([dz0, [1.0]]))[:n]
    hover = np.array([0.0, 0.0, -50.0] + [0.0] * 9)
    z0 = hover + dz0
    u = model.mixer.unsaturated(model.hover_wrench() + dw)
    plant = ideal_plant(v)
    plant.set_state(*z0[0:3], *z0[6:9], quat=euler_to_quat(*z0[3:6]), rates=z0[9:12], rotors_n=u)
    for _ in range(int(t * 1000)):
        plant.step()
    e = quat_to_euler(np.array([plant.qw, plant.qx, plant.qy, plant.qz]))
    x_plant = np.array([plant.pn, plant.pe, plant.pd, *e, plant.vn, plant.ve, plant.vd,
                        plant.p, plant.q, plant.r]) - hover
    scale = np.abs(x_lin).max()
    assert scale > 1e-4
    # Nonlinear terms are second order in a 1e-3 perturbation.
    np.testing.assert_allclose(x_plant, x_lin, atol=2e-3 * scale)


def test_pitch_forward_accelerates_north_and_roll_right_east():
    """NED/FRD signs of seed 001's blocks: v_N' = -g theta, v_E' = +g phi."""
    v = vehicle("x500.toml")
    model = QuadModel(v)
    hover_u = model.hover_rotors()
    for angles, idx, sign in (((0.0, 0.01, 0.0), 0, -1.0), ((0.01, 0.0, 0.0), 1, 1.0)):
        plant = ideal_plant(v)
        plant.set_state(down_m=-10.0, quat=euler_to_quat(*angles), rotors_n=hover_u)
        for _ in range(100):
            plant.step()
        accel = (plant.vn, plant.ve)[idx] / 0.1
        assert accel == pytest.approx(sign * v.gravity_m_s2 * 0.01, rel=1e-3)


def test_quaternion_survives_flips_and_theta_90():
    v = vehicle("x500.toml")
    plant = ideal_plant(v)
    w = 10.0
    # Zero thrust, spinning about the pitch axis: theta passes +-90 deg many times.
    plant.set_state(down_m=-1000.0, rates=(0.0, w, 0.0), rotors_n=[0.0] * 4)
    for _ in range(1000):
        plant.step()
    q = np.array([plant.qw, plant.qx, plant.qy, plant.qz])
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(q, [math.cos(w / 2), 0.0, math.sin(w / 2), 0.0], atol=1e-9)
    assert plant.vd == pytest.approx(v.gravity_m_s2 * 1.0, rel=1e-9)


def test_motor_lag_is_first_order():
    v = vehicle("sih_quadx.toml")
    plant = Plant(plant_params_from_vehicle(v, ground=False))
    tau = v.motor_time_constant_s
    plant.set_rotor_commands([2.0] * 4)
    for _ in range(int(round(tau * 1000))):
        plant.step()
    assert plant.rotor_n[0] == pytest.approx(2.0 * (1 - math.exp(-1.0)), rel=1e-9)
    plant.set_rotor_commands([99.0, -1.0, float("nan"), 3.0])
    assert plant.rotor_cmd_n == [v.max_rotor_thrust_n, 0.0, 0.0, 3.0]


def test_ground_holds_the_vehicle_and_hard_impact_is_a_crash():
    v = vehicle("x500.toml")
    plant = Plant(plant_params_from_vehicle(v))
    for _ in range(2000):
        plant.step()
    assert plant.pd == 0.0 and plant.on_ground and not plant.crashed
    ax, ay, az = plant.specific_force_body()
    assert az == pytest.approx(-v.gravity_m_s2) and abs(ax) < 1e-12
    # A gentle touchdown is a landing ...
    plant.set_state(down_m=-0.05, vd=1.0)
    for _ in range(200):
        plant.step()
    assert plant.on_ground and not plant.crashed and plant.pd == 0.0
    # ... a fall from 2 m at zero thrust is not.
    plant.set_state(down_m=-2.0)
    for _ in range(2000):
        plant.step()
    assert plant.crashed and "impact" in plant.crash_reason
    assert plant.pd == 0.0


def test_drag_wind_and_gusts_are_deterministic_per_seed():
    v = vehicle("x500.toml")
    params = plant_params_from_vehicle(v, ground=False, drag_linear_n_per_m_s=0.5,
                                       drag_quadratic_n_per_m2_s2=0.05, wind_ned_m_s=(3.0, 0.0, 0.0),
                                       gust_std_m_s=1.0)

    def fly(seed):
        p = Plant(params, seed=seed)
        p.set_state(down_m=-100.0, rotors_n=QuadModel(v).hover_rotors())
        for _ in range(3000):
            p.step()
        return (p.pn, p.pe, p.pd, p.vn, p.ve, p.vd, p.qw, p.qx)

    a, b, c = fly(3), fly(3), fly(4)
    assert a == b
    assert a != c
    assert a[3] > 0.5  # the wind pushes the vehicle north


def test_estimator_noise_bias_delay():
    from sim_bridge.plant import BodyState

    est = Estimator(EstimateParams(position_noise_m=0.0, position_bias_m=(1.0, 0.0, 0.0), delay_s=0.1))
    for k in range(100):
        out = est.update(BodyState(t_s=k * 0.004, north_m=k * 0.004))
    # 0.1 s late and biased by 1 m.
    assert out.north_m == pytest.approx(99 * 0.004 - 0.1 + 1.0, abs=0.0041)
    assert out.t_s == pytest.approx(99 * 0.004)
    noisy = Estimator(EstimateParams(position_noise_m=0.1), seed=5)
    xs = [noisy.update(BodyState(t_s=k * 0.004)).north_m for k in range(2000)]
    assert np.std(xs) == pytest.approx(0.1, rel=0.1)


def test_sim_table_deviations_and_errors(tmp_path):
    v = vehicle("x500.toml")
    sim = parse_sim_table(tmp_path / "v.toml", {"mass_scale": 1.2, "inertia_scale": [1.0, 2.0, 1.0],
                                                "motor_scale": 0.9, "wind": [1.0, 2.0, 0.0],
                                                "home": [10.0, 20.0, 30.0], "params": {"COM_OF_LOSS_T": 0.5}})
    p = plant_params(v, sim)
    assert p.mass_kg == pytest.approx(1.2 * v.mass_kg)
    assert p.inertia_kg_m2[1] == pytest.approx(2 * v.inertia_kg_m2[1])
    assert p.motor_scale == 0.9 and p.wind_ned_m_s == (1.0, 2.0, 0.0)
    assert sim.home_alt_m == 30.0 and sim.params == {"COM_OF_LOSS_T": 0.5}
    bad = [({"mass_scal": 1.0}, "sim.mass_scal"), ({"mass_scale": -1.0}, "sim.mass_scale"),
           ({"wind": [1, 2]}, "sim.wind"), ({"home": [95.0, 0.0, 0.0]}, "sim.home"),
           ({"params": {"NOPE": 1}}, "sim.params.NOPE"), ({"params": {"COM_OF_LOSS_T": "x"}},
                                                          "sim.params.COM_OF_LOSS_T")]
    for table, key in bad:
        with pytest.raises(ConfigError) as e:
            parse_sim_table(tmp_path / "v.toml", table)
        assert e.value.key == key and "v.toml" in str(e.value)


def test_deviated_plant_still_hovers_under_the_flight_stack():
    """The flight stack flies the design model; a heavier, weaker, draggier plant still holds."""
    from sim_bridge.bridge import SimBridge
    from sim_bridge.clock import Clock

    cfg = load_config(ROOT / "configs" / "x500.toml")
    sim = parse_sim_table(cfg.path, {"mass_scale": 1.25, "motor_scale": 0.9, "inertia_scale": [1.3, 1.3, 1.3],
                                     "drag_linear": 0.5, "wind": [2.0, -1.0, 0.0], "gust_std": 0.5,
                                     "position_noise": 0.01, "attitude_noise": 0.002, "estimate_delay": 0.01})
    b = SimBridge(cfg, sim, [], Clock(), seed=1)
    b.advance(1100)
    assert b.fs.command_arm(True, False) == 0
    assert b.fs.command_takeoff(float("nan"), 0.0) == 0
    b.advance(12000)
    assert b.fs.mode == "AUTO.LOITER"
    assert b.plant.pd == pytest.approx(-2.5, abs=0.3)
    assert math.hypot(b.plant.pn, b.plant.pe) < 0.5
    assert not b.plant.crashed

