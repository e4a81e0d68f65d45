"""The batch closed loop against the scalar one: sim_bridge's Plant + Estimator + FlightStack and
offboard's Controller, one trial step by step, in every output mode and on every kernel; and the
fused kernel against the numpy path over many noisy, delayed, gusty trials, some of which fail."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from offboard.batch_sim import (BatchClosedLoop, BatchMixer, RefTable, TrialParams, rk4_step_numpy,
                                plant_constants, rk4_steps_numba)
from offboard.config import load_config
from offboard.controller import Controller
from offboard.design import design
from offboard.model import Mixer, allocation_matrix
from offboard.trajectory import load_trajectory
from sim_bridge.closed_loop import fly
from sim_bridge.plant import EstimateParams, plant_params_from_vehicle

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
pytestmark = pytest.mark.timeout(600)    # seconds of simulated flight, scalar: slow on a busy machine
KIND = {"thrust-torque": "lqi", "rates": "rates", "attitude": "attitude"}
# The truth of the compared trial: every deviation the scalar plant models (noise off: the two
# draw their noise from different generators).
TRUTH = dict(mass_scale=1.08, inertia_scale=(1.1, 0.95, 1.05), motor_scale=0.96, tau_s=0.035,
             drag_linear=0.3, drag_quadratic=0.05, drag_rotational=0.01, force=(0.2, -0.1, 0.3),
             moment=(0.01, -0.02, 0.005), wind=(1.5, -0.7, 0.1), delay_s=0.010)


def scalar_flight(cfg, mode, traj, ticks, physics_hz=1000.0):
    """The real parts, one tick at a time: body states (ticks+1, 13), and the controller."""
    v = cfg.vehicle
    ctl = Controller(design(v, cfg.controller, KIND[mode]), v, cfg.controller, mode)
    ix, iy, iz = v.inertia_kg_m2
    sx, sy, sz = TRUTH["inertia_scale"]
    pp = plant_params_from_vehicle(
        v, mass_kg=v.mass_kg * TRUTH["mass_scale"], inertia_kg_m2=(ix * sx, iy * sy, iz * sz),
        motor_time_constant_s=TRUTH["tau_s"], motor_scale=TRUTH["motor_scale"],
        drag_linear_n_per_m_s=TRUTH["drag_linear"], drag_quadratic_n_per_m2_s2=TRUTH["drag_quadratic"],
        drag_rotational_nm_per_rad_s=TRUTH["drag_rotational"], external_force_body_n=TRUTH["force"],
        external_moment_body_nm=TRUTH["moment"], wind_ned_m_s=TRUTH["wind"], physics_rate_hz=physics_hz)
    return fly(ctl, pp, EstimateParams(delay_s=TRUTH["delay_s"]), traj, ticks), ctl


def batch_params(v, n):
    tp = TrialParams.nominal(
        v, n, mass_kg=v.mass_kg * TRUTH["mass_scale"],
        inertia_kg_m2=np.asarray(v.inertia_kg_m2) * TRUTH["inertia_scale"],
        rotor_scale=TRUTH["motor_scale"], motor_time_constant_s=TRUTH["tau_s"],
        drag_linear_n_per_m_s=TRUTH["drag_linear"], drag_quadratic_n_per_m2_s2=TRUTH["drag_quadratic"],
        drag_rotational_nm_per_rad_s=TRUTH["drag_rotational"], external_force_body_n=TRUTH["force"],
        external_moment_body_nm=TRUTH["moment"], wind_ned_m_s=TRUTH["wind"], delay_s=TRUTH["delay_s"])
    # Trial 0 is another vehicle, so a mix-up of columns would show.
    tp.mass_kg[0] *= 1.2
    tp.wind_ned_m_s[0] = (-2.0, 1.0, 0.0)
    return tp


@pytest.mark.parametrize("backend", ["numpy", "numba", "fused"])
@pytest.mark.parametrize("config,mode", [("x500.toml", "thrust-torque"), ("x500.toml", "rates"),
                                         ("sih_quadx.toml", "attitude"), ("sih_quadx.toml", "rates")])
def test_one_trial_equals_the_scalar_closed_loop(config, mode, backend):
    cfg = load_config(CONFIGS / config)
    traj = load_trajectory("figure8", (0.0, 0.0, 0.0), 2.0, period_s=6.0, ramp_s=1.0)
    ticks = 4 * 250 if backend == "numpy" else 8 * 250      # 4 s / 8 s, through the fast part of the 8
    truth, ctl = scalar_flight(cfg, mode, traj, ticks)
    loop = BatchClosedLoop(ctl, batch_params(cfg.vehicle, 2), backend=backend)
    ref = RefTable.sample(traj, np.arange(ticks + 1) / cfg.controller.rate_hz)
    res = loop.run(ref, np.random.default_rng(0), record=[1])
    got = res.trace[:, :, 0]
    assert res.failure[1] == 0
    assert np.abs(truth[:, 0:3]).max() > 0.5              # it flew somewhere
    err = np.abs(got - truth)
    # Round-off only: positions to 1e-9 m, attitude and rates to 1e-9 after seconds of flight.
    assert err.max() < 1e-9, f"largest difference {err.max():.3g} at tick {np.unravel_index(err.argmax(), err.shape)}"


@pytest.mark.parametrize("config,mode", [("x500.toml", "thrust-torque"), ("x500.toml", "rates"),
                                         ("sih_quadx.toml", "attitude")])
def test_fused_kernel_equals_the_numpy_path(config, mode):
    """Noise, bias, delays of 0-3 control periods (not the same for all), gusts, and trials that
    fail on the way (weak rotors, strong wind): the same metrics, failures, traces and draws."""
    cfg = load_config(CONFIGS / config)
    v = cfg.vehicle
    ctl = Controller(design(v, cfg.controller, KIND[mode]), v, cfg.controller, mode)
    rng = np.random.default_rng(11)
    n = 24
    rotor = rng.uniform(0.9, 1.1, (n, 4))
    rotor[3:6] *= 0.55                                 # these cannot climb: altitude failures
    wind = np.zeros((n, 3))
    wind[:, 0] = rng.uniform(0.0, 3.0, n)
    wind[6:8, 0] = 14.0                                # blown out of the envelope
    tp = TrialParams.nominal(
        v, n, mass_kg=v.mass_kg * rng.uniform(0.9, 1.3, n), rotor_scale=rotor,
        motor_time_constant_s=v.motor_time_constant_s * rng.uniform(0.9, 1.1, n),
        drag_linear_n_per_m_s=0.3, drag_quadratic_n_per_m2_s2=0.02, wind_ned_m_s=wind,
        gust_std_m_s=rng.uniform(0.0, 0.8, n), external_moment_body_nm=(0.01, -0.005, 0.0),
        position_noise_m=np.where(np.arange(n) % 3 == 0, 0.0, 0.003), velocity_noise_m_s=0.01,
        attitude_noise_rad=np.where(np.arange(n) % 4 == 0, 0.0, 0.003), rate_noise_rad_s=0.01,
        position_bias_m=(0.02, -0.01, 0.0), delay_s=rng.choice([0.0, 0.004, 0.008, 0.012], n))
    traj = load_trajectory("figure8", (0.0, 0.0, 0.0), 2.0, period_s=6.0, ramp_s=1.0)
    ticks = 4 * 250
    ref = RefTable.sample(traj, np.arange(ticks + 1) / cfg.controller.rate_hz)
    record = [0, 4, 7, 9]
    got = {b: BatchClosedLoop(ctl, tp, backend=b).run(ref, np.random.default_rng(5), record=record)
           for b in ("numpy", "fused")}
    a, f = got["numpy"], got["fused"]
    failed = a.failure != 0
    assert 3 <= failed.sum() < n - 6                   # some fail, most fly on
    assert np.array_equal(a.failure, f.failure) and a.vehicle_steps == f.vehicle_steps
    assert np.array_equal(a.failure_time_s, f.failure_time_s, equal_nan=True)
    for name in ("rms_error_m", "max_error_m", "final_error_m", "max_tilt_deg", "max_speed_m_s",
                 "saturated_fraction", "longest_saturation_s"):
        assert np.abs(getattr(a, name) - getattr(f, name)).max() < 1e-9, name
    # The traces to the failure of the trials that failed, to the end of the others.
    for j, i in enumerate(record):
        upto = ticks + 1 if not failed[i] else int(round(a.failure_time_s[i] * cfg.controller.rate_hz)) + 1
        assert np.abs(a.trace[:upto, :, j] - f.trace[:upto, :, j]).max() < 1e-9, i
    assert failed[record].any() and not failed[record].all()


def test_numba_kernel_equals_numpy_kernel():
    cfg = load_config(CONFIGS / "x500.toml")
    v = cfg.vehicle
    rng = np.random.default_rng(3)
    n = 64
    tp = TrialParams.nominal(v, n, mass_kg=rng.uniform(1.5, 2.5, n), drag_linear_n_per_m_s=rng.uniform(0, 1, n),
                             drag_quadratic_n_per_m2_s2=0.1, external_force_body_n=(0.1, 0.2, -0.3),
                             rotor_scale=rng.uniform(0.7, 1.3, (n, 4)), wind_ned_m_s=(1.0, 2.0, 0.0))
    c = plant_constants(tp, v.gravity_m_s2, 1e-3)
    x0 = np.zeros((13, n))
    x0[6] = 1.0
    x0[3:6] = rng.normal(0, 1, (3, n))
    x0[10:13] = rng.normal(0, 1, (3, n))
    cmd = rng.uniform(0, 8, (4, n))
    gust = rng.normal(0, 0.5, (3, n))
    xa, ra = x0.copy(), np.full((4, n), 4.0)
    xb, rb = x0.copy(), ra.copy()
    for _ in range(20):
        rk4_step_numpy(c, xa, ra, cmd, gust, 1e-3)
    rk4_steps_numba(c, xb, rb, cmd, gust, 1e-3, 20)
    assert np.abs(xa - xb).max() < 1e-12 and np.abs(ra - rb).max() < 1e-12


@pytest.mark.parametrize("geometry", ["x", "plus"])
def test_batch_mixer_equals_the_scalar_mixer(geometry):
    cfg = load_config(CONFIGS / ("x500.toml" if geometry == "x" else "seed.toml"))
    m = Mixer.for_vehicle(cfg.vehicle)
    rng = np.random.default_rng(1)
    umax = cfg.vehicle.max_rotor_thrust_n
    mt = np.abs(allocation_matrix(cfg.vehicle)[1:]).sum(axis=1) * umax
    W = np.stack([rng.uniform(-0.2, 4.4, 2000) * umax, *(rng.uniform(-1.5, 1.5, (3, 2000)) * mt[:, None])])
    got = BatchMixer(m).mix(W)
    want = np.stack([m.mix(w) for w in W.T], axis=1)
    assert (got != got.clip(0, umax)).sum() == 0
    assert np.abs(got - want).max() < 1e-12 * umax
