"""The controller closes the loop on the nonlinear model, in every mode and design.

A small pure simulation here: RK4 of offboard.model.QuadModel at the loop rate, the setpoint
decoded from its wire values (so the encoders are in the loop). thrust-torque: the normalized
wrench, through a first-order motor lag, drives the rigid body. rates / attitude: the flight
stack's inner loop is taken as ideal, a fast first-order lag on body rates or Euler angles.
Bounds are the errors measured with these models, with margin (the measured values are in the
comments).
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from offboard.config import load_config
from offboard.controller import Controller
from offboard.design import design_from_config
from offboard.frames import euler_rates_matrix, euler_to_quat, euler_to_rot, quat_to_euler, wrap_pi
from offboard.model import QuadModel, max_collective_n, max_torques
from offboard.state import AttitudeSetpoint, RatesSetpoint, ThrustTorqueSetpoint, VehicleState
from offboard.trajectory import Hover, Trajectory, load_trajectory

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
INNER_TAU_S = 0.03      # ideal inner loop of the flight stack (rates or attitude), s


@dataclass
class SimResult:
    t_s: np.ndarray
    z: np.ndarray              # (n, 12) true state
    ref_pos: np.ndarray        # (n, 3)
    infos: list
    setpoints: list

    def position_error(self, t_from_s: float = 0.0) -> np.ndarray:
        m = self.t_s >= t_from_s
        return np.linalg.norm(self.z[m, 0:3] - self.ref_pos[m], axis=1)

    def rms(self, t_from_s: float = 0.0) -> float:
        return float(np.sqrt(np.mean(self.position_error(t_from_s) ** 2)))

    def max(self, t_from_s: float = 0.0) -> float:
        return float(self.position_error(t_from_s).max())


def rigid_body_f(model: QuadModel, z: np.ndarray, w: np.ndarray, r: np.ndarray | None = None) -> np.ndarray:
    """QuadModel.f_wrench written out with scalar math (np.cross is slow for 3-vectors); the
    test below checks that it equals the model."""
    phi, theta, psi = z[3], z[4], z[5]
    p, q, rr = z[9], z[10], z[11]
    R = euler_to_rot(phi, theta, psi)
    fx, fy, fz = (0.0, 0.0, -w[0]) if r is None else (r[0], r[1], r[2] - w[0])
    ix, iy, iz = model.vehicle.inertia_kg_m2
    cf, sf, ct, tt = math.cos(phi), math.sin(phi), math.cos(theta), math.tan(theta)
    d = np.empty(12)
    d[0:3] = z[6:9]
    d[3] = p + sf * tt * q + cf * tt * rr
    d[4] = cf * q - sf * rr
    d[5] = (sf * q + cf * rr) / ct
    m = model.m
    kv, kw = model.vehicle.drag_linear_n_per_m_s, model.vehicle.drag_rotational_nm_per_rad_s
    d[6] = (R[0, 0] * fx + R[0, 1] * fy + R[0, 2] * fz - kv * z[6]) / m
    d[7] = (R[1, 0] * fx + R[1, 1] * fy + R[1, 2] * fz - kv * z[7]) / m
    d[8] = model.g + (R[2, 0] * fx + R[2, 1] * fy + R[2, 2] * fz - kv * z[8]) / m
    d[9] = (w[1] - kw * p - (q * iz * rr - rr * iy * q)) / ix
    d[10] = (w[2] - kw * q - (rr * ix * p - p * iz * rr)) / iy
    d[11] = (w[3] - kw * rr - (p * iy * q - q * ix * p)) / iz
    return d


def test_rigid_body_f_is_the_model():
    rng = np.random.default_rng(3)
    cfg = load_config(CONFIGS / "sih_quadx.toml")
    model = QuadModel(cfg.vehicle)
    for _ in range(50):
        z = rng.normal(size=12) * 0.5
        w = np.array([rng.uniform(0, 20), *rng.normal(size=3) * 0.3])
        r = rng.normal(size=3)
        np.testing.assert_allclose(rigid_body_f(model, z, w, r), model.f_wrench(z, w, r), rtol=1e-12, atol=1e-12)


def measure(t: float, z: np.ndarray) -> VehicleState:
    return VehicleState(t, z[0:3].copy(), z[6:9].copy(), euler_to_quat(*z[3:6]), z[9:12].copy())


def simulate(ctrl: Controller, traj: Trajectory, t_end_s: float, z0: np.ndarray,
             wind_world_n: np.ndarray | None = None, rate_hz: float | None = None) -> SimResult:
    """Fly ``ctrl`` along ``traj`` from true state ``z0`` for ``t_end_s`` on the nonlinear model."""
    v = ctrl.vehicle
    model = QuadModel(v)
    rate_hz = rate_hz or ctrl.design.rate_hz
    dt = 1.0 / rate_hz
    t_max, m_max = max_collective_n(v), max_torques(v)
    motor_a = 1.0 - math.exp(-dt / v.motor_time_constant_s) if v.motor_time_constant_s > 0 else 1.0
    # The flight stack's inner loop: the lag the design models, else a fast ideal one.
    rate_tau = ctrl.ccfg.rate_lag_s or INNER_TAU_S
    att_tau = ctrl.ccfg.attitude_lag_s or INNER_TAU_S
    z = np.array(z0, dtype=float)
    w_act = model.hover_wrench()
    n = int(round(t_end_s * rate_hz))
    ts, zs, refs, infos, sps = np.zeros(n), np.zeros((n, 12)), np.zeros((n, 3)), [], []
    for k in range(n):
        t = k * dt
        ref = traj.sample(t)
        sp, info = ctrl.step(measure(t, z), ref, dt)
        ts[k], zs[k], refs[k] = t, z, ref.position_ned_m
        infos.append(info)
        sps.append(sp)
        r = None if wind_world_n is None else euler_to_rot(*z[3:6]).T @ wind_world_n
        if isinstance(sp, ThrustTorqueSetpoint):
            w_cmd = np.array([sp.thrust * t_max, sp.roll * m_max[0], sp.pitch * m_max[1], sp.yaw * m_max[2]])
            w_act = w_act + motor_a * (w_cmd - w_act)
            w = w_act.copy()

            def f(zz):
                return rigid_body_f(model, zz, w, r)
        elif isinstance(sp, RatesSetpoint):
            rates = np.array([sp.roll_rate_rad_s, sp.pitch_rate_rad_s, sp.yaw_rate_rad_s])
            w = np.array([sp.thrust * t_max, 0.0, 0.0, 0.0])

            def f(zz):
                d = rigid_body_f(model, zz, w, r)
                d[9:12] = (rates - zz[9:12]) / rate_tau
                return d
        else:
            target = np.array(quat_to_euler(sp.attitude_quat))
            w = np.array([sp.thrust * t_max, 0.0, 0.0, 0.0])

            def f(zz):
                d = rigid_body_f(model, zz, w, r)
                err = target - zz[3:6]
                err[2] = wrap_pi(err[2])
                d[3:6] = err / att_tau
                d[9:12] = 0.0
                return d
        k1 = f(z)
        k2 = f(z + 0.5 * dt * k1)
        k3 = f(z + 0.5 * dt * k2)
        k4 = f(z + dt * k3)
        z = z + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        z[5] = wrap_pi(z[5])
        if isinstance(sp, AttitudeSetpoint):
            err = target - z[3:6]
            err[2] = wrap_pi(err[2])
            z[9:12] = euler_rates_matrix(z[3], z[4]) @ (err / att_tau)
    return SimResult(ts, zs, refs, infos, sps)


def make(config: str, kind: str, mode: str, feedforward: bool = True) -> Controller:
    cfg = load_config(CONFIGS / config)
    return Controller(design_from_config(cfg, kind), cfg.vehicle, cfg.controller, mode, feedforward=feedforward)


def hover_state(north=0.0, east=0.0, down=-2.0, yaw=0.0) -> np.ndarray:
    z = np.zeros(12)
    z[0:3] = north, east, down
    z[5] = yaw
    return z


@functools.lru_cache(maxsize=None)
def figure8_flight(config: str, kind: str, mode: str, feedforward: bool = True) -> SimResult:
    """The default figure-8 (4 m x 2 m, 12 s, 2 m up) plus 2 s at rest; shared between tests."""
    traj = load_trajectory("figure8", np.zeros(3), 2.0)
    return simulate(make(config, kind, mode, feedforward), traj, traj.duration_s + 2.0, hover_state())


# (config, design, mode, figure-8 RMS bound m, max bound m); measured RMS / max in the comment.
CASES = [
    ("seed.toml", "poles", "thrust-torque", 0.04, 0.08),      # 0.0182 / 0.0367
    ("seed.toml", "lqr", "thrust-torque", 0.002, 0.004),      # 0.0003 / 0.0006
    ("seed.toml", "dlqr", "thrust-torque", 0.002, 0.004),     # 0.0003 / 0.0007
    ("seed.toml", "lqi", "thrust-torque", 0.002, 0.004),      # 0.0003 / 0.0006
    ("seed.toml", "rates", "rates", 0.003, 0.006),            # 0.0009 / 0.0019
    ("seed.toml", "attitude", "attitude", 0.01, 0.02),        # 0.0044 / 0.0083 (inner-loop lag)
    ("sih_quadx.toml", "lqr", "thrust-torque", 0.004, 0.008),  # 0.0015 / 0.0032 (motor lag 0.05 s)
    ("sih_quadx.toml", "lqi", "thrust-torque", 0.004, 0.008),  # 0.0014 / 0.0032
    ("sih_quadx.toml", "rates", "rates", 0.002, 0.004),       # 0.0006 / 0.0012
    ("sih_quadx.toml", "attitude", "attitude", 0.006, 0.012),  # 0.0026 / 0.0053
]


@pytest.mark.parametrize("config,kind,mode,rms_bound,max_bound", CASES,
                         ids=[f"{c[0].split('.')[0]}-{c[1]}" for c in CASES])
def test_figure8_tracking_within_bounds(config, kind, mode, rms_bound, max_bound):
    traj = load_trajectory("figure8", np.zeros(3), 2.0)
    res = figure8_flight(config, kind, mode)
    assert res.rms() < rms_bound
    assert res.max() < max_bound
    # It ends where the trajectory ends, at rest.
    assert np.linalg.norm(res.z[-1, 0:3] - traj.sample(traj.duration_s).position_ned_m) < 0.05


@pytest.mark.parametrize("config,kind,mode", [("seed.toml", "lqr", "thrust-torque"),
                                              ("sih_quadx.toml", "rates", "rates"),
                                              ("sih_quadx.toml", "attitude", "attitude")])
def test_feedforward_reduces_figure8_error(config, kind, mode):
    with_ff = figure8_flight(config, kind, mode, True)
    without = figure8_flight(config, kind, mode, False)
    # Measured RMS with / without: 0.0003 / 0.185 (seed lqr), 0.0006 / 0.118 (rates),
    # 0.0026 / 0.071 (attitude).
    assert without.rms() > 10.0 * with_ff.rms()
    assert without.max() > 10.0 * with_ff.max()
    assert without.rms() > 0.05


@pytest.mark.parametrize("config,kind,mode", [("seed.toml", "lqr", "thrust-torque"),
                                              ("seed.toml", "lqi", "thrust-torque"),
                                              ("sih_quadx.toml", "rates", "rates"),
                                              ("sih_quadx.toml", "attitude", "attitude")])
def test_hover_at_yaw_90_with_north_offset_converges(config, kind, mode):
    yaw = math.radians(90.0)
    ctrl = make(config, kind, mode)
    target = np.array([0.0, 0.0, -2.0])
    res = simulate(ctrl, Hover(target, yaw, 12.0), 12.0, hover_state(north=1.0, yaw=yaw))
    err = res.position_error()
    assert err[-1] < 0.01
    assert err.max() < 1.05                   # no excursion beyond the initial offset
    assert abs(wrap_pi(res.z[-1, 5] - yaw)) < 0.01
    # It moved along north (straight back), not around: east stays small.
    assert np.abs(res.z[:, 1]).max() < 0.1


def test_hover_converges_across_the_yaw_wrap():
    # Reference yaw 179 deg, vehicle at -179 deg: the error is 2 deg, not 358.
    ctrl = make("sih_quadx.toml", "lqr", "thrust-torque")
    res = simulate(ctrl, Hover([0.5, -0.5, -2.0], math.radians(179.0), 8.0), 8.0,
                   hover_state(yaw=math.radians(-179.0)))
    yaw_path = np.unwrap(res.z[:, 5])
    assert abs(yaw_path[-1] - yaw_path[0]) < math.radians(3.0)
    assert res.position_error()[-1] < 0.01


def test_lqi_rejects_a_constant_force_lqr_does_not():
    wind = np.array([0.6, -0.4, 0.5])          # N, world NED, on the 1 kg SIH vehicle
    traj = Hover([0.0, 0.0, -2.0], 0.0, 25.0)
    lqr = simulate(make("sih_quadx.toml", "lqr", "thrust-torque"), traj, 25.0, hover_state(), wind)
    lqi = simulate(make("sih_quadx.toml", "lqi", "thrust-torque"), traj, 25.0, hover_state(), wind)
    # Measured at 20-25 s: LQR holds a steady offset, LQI removes it.
    lqr_offset = lqr.position_error(20.0).mean()
    lqi_offset = lqi.position_error(20.0).mean()
    assert lqr_offset > 0.05
    assert lqi_offset < 0.01
    assert lqi_offset < 0.1 * lqr_offset
    assert lqi.infos[-1].integrating


def test_lqi_antiwindup_stops_integrating_while_saturated():
    ctrl = make("seed.toml", "lqi", "thrust-torque")
    # Far below the reference: the thrust saturates at max, so the integrators must not run.
    far = measure(0.0, hover_state(down=5.0))
    for _ in range(200):
        _, info = ctrl.step(far, Hover([0.0, 0.0, -2.0]).sample(0.0), 0.004)
    assert info.thrust_saturated and not info.integrating
    assert ctrl.integral[2] == 0.0
    # A modest error integrates, and the integrators stay within their clamps.
    near = measure(0.0, hover_state(north=0.05, down=-1.95))
    for _ in range(2000):
        _, info = ctrl.step(near, Hover([0.0, 0.0, -2.0]).sample(0.0), 0.05)
    assert np.all(np.abs(ctrl.integral) <= ctrl.max_integral + 1e-12)
    assert ctrl.integral[0] > 0.0
    ctrl.reset()
    assert np.all(ctrl.integral == 0.0)


def test_waypoints_and_circle_tracked():
    ctrl = make("sih_quadx.toml", "rates", "rates")
    circle = load_trajectory("circle", np.zeros(3), 2.0, radius_m=1.5, speed_m_s=1.0)
    res = simulate(ctrl, circle, circle.duration_s + 1.0, hover_state())
    assert res.rms() < 0.05                     # measured about 0.01
    ctrl.reset()
    wps = load_trajectory("hover", np.zeros(3), 2.0, duration_s=2.0)
    res = simulate(ctrl, wps, 2.0, hover_state(north=0.3, east=-0.2, down=-1.8))
    assert res.position_error()[-1] < res.position_error()[0]
