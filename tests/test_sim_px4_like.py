"""sim_bridge's PX4-like estimate: drifts with the statistics of EKF2 on SIH, per seed; the
[sim] table of configs/sih_quadx.toml; the vehicle's drag in the plant."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from offboard.config import ConfigError, load_config
from sim_bridge.plant import BodyState, EstimateParams, Estimator
from sim_bridge.sim_config import parse_sim_table, plant_params

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
SIH = load_config(CONFIGS / "sih_quadx.toml")


def drift_samples(seed: int, n: int = 125 * 300) -> np.ndarray:
    e = Estimator(EstimateParams(position_drift_m=0.08, velocity_drift_m_s=0.15, drift_time_constant_s=1.3),
                  seed=seed)
    out = []
    for k in range(n):
        s = e.update(BodyState(t_s=k / 125.0))
        out.append((s.north_m, s.east_m, s.vn_m_s))
    return np.array(out)


def test_drift_has_ekf2s_size_and_smoothness():
    x = drift_samples(1)
    std, step = x.std(axis=0), np.diff(x, axis=0).std(axis=0)
    # EKF2 on SIH (ULog, estimate - ground truth): 0.06-0.1 m, 0.1-0.2 m/s; sample-to-sample
    # change of the position error 0.6-0.8 mm at 125 Hz.
    assert 0.05 < std[0] < 0.11 and 0.05 < std[1] < 0.11 and 0.09 < std[2] < 0.21
    assert step[0] < 1e-3 and step[1] < 1e-3
    # Correlated over about the time constant, not white.
    a = x[:, 0] - x[:, 0].mean()
    lag = int(1.3 * 125)
    assert np.corrcoef(a[:-lag], a[lag:])[0, 1] > 0.4


def test_attitude_drift_has_ekf2s_size_and_moves_only_the_attitude():
    e = Estimator(EstimateParams(attitude_drift_rad=(0.021, 0.015, 0.07), drift_time_constant_s=1.3), seed=2)
    out = []
    for k in range(125 * 300):
        s = e.update(BodyState(t_s=k / 125.0))
        out.append((2 * s.qx, 2 * s.qy, 2 * s.qz, s.north_m, s.vn_m_s, s.p_rad_s))
    x = np.array(out)
    std = x.std(axis=0)
    # EKF2 on SIH (ULog, vehicle_attitude against vehicle_attitude_groundtruth): about 1 degree of
    # tilt, a few of heading, slow; the position, the velocity and the gyro stay the truth.
    assert 0.014 < std[0] < 0.03 and 0.01 < std[1] < 0.022 and 0.045 < std[2] < 0.1
    assert np.diff(x[:, 0]).std() < 1e-3
    assert not x[:, 3:].any()


def test_drift_is_deterministic_per_seed():
    assert np.array_equal(drift_samples(3, 500), drift_samples(3, 500))
    assert not np.array_equal(drift_samples(3, 500), drift_samples(4, 500))


def test_sih_sim_table_and_drag():
    sim = parse_sim_table(SIH.path, SIH.raw["sim"])
    assert sim.max_stream_rate_hz == 125.0 and sim.position_drift_m > 0 and sim.velocity_drift_m_s > 0
    p = plant_params(SIH.vehicle, sim)
    assert p.drag_linear_n_per_m_s == 1.0 and p.drag_rotational_nm_per_rad_s == 0.025
    heavier = parse_sim_table(SIH.path, {**SIH.raw["sim"], "drag_linear": 2.0})
    assert plant_params(SIH.vehicle, heavier).drag_linear_n_per_m_s == 2.0
    with pytest.raises(ConfigError, match=r"sim\.max_stream_rate_hz: must be in"):
        parse_sim_table(SIH.path, {"max_stream_rate_hz": 0.0})
