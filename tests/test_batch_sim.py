"""The batch closed loop against the scalar one: sim_bridge's Plant + Estimator + FlightStack and
offboard's Controller, one trial step by step, in every output mode and on both kernels."""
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


@pytest.mark.parametrize("backend", ["numpy", "numba"])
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
